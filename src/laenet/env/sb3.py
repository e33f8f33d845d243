"""Stable-Baselines3 ``VecEnv`` over the batched core, so that ``PPO("MlpPolicy", venv)`` trains on it as is.

SB3's conventions: ``step_wait`` returns ``(obs, rewards, dones, infos)`` with one info dict per env; an env
whose episode ended has already begun the next one (its observation is the new first one), and its info
carries ``terminal_observation``, ``TimeLimit.truncated`` (the horizon cut the episode short) and, as SB3's
``Monitor`` writes it, ``episode = {"r": return, "l": length, "t": seconds since creation}``, besides the
keys of :func:`laenet.env.gym_env.row_info` (``latency_s``, per-user ``uplink_s``/``total_s``, ...).
Seeds: :meth:`seed(s)` makes the next ``reset()`` give env i the episode seed ``s + i``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from laenet.env.core import BatchedUAVEnv, ResourceMode
from laenet.env.gym_env import (
    action_space,
    observation_space,
    require_single_uav,
    resolve_reward,
    resolve_scenario,
    row_info,
    step_info,
)
from laenet.model.rewards import RewardFn
from laenet.model.scenario import Scenario


class SB3UAVVecEnv(VecEnv):
    """``num_envs`` episodes of one scenario in one :class:`BatchedUAVEnv`, behind SB3's ``VecEnv`` API.

    Arguments as :class:`laenet.env.gym_env.UAVInferenceEnv`; ``seed`` (optional) is passed to :meth:`seed`.
    There are no per-env Python objects: :meth:`get_attr` reads an attribute of this adapter or of the core
    (per-env tensors give one row per env), :meth:`set_attr` sets it for all envs at once and
    :meth:`env_method` calls a method of the core once and returns its result for each requested env.
    """

    def __init__(
        self,
        scenario: str | Path | Scenario = "dist-i",
        num_envs: int = 8,
        reward: str | RewardFn | None = "bottleneck",
        fading: str | None = None,
        resources: ResourceMode = "arpo",
        seed: int | None = None,
        device: str = "cpu",
    ) -> None:
        self.scenario = require_single_uav(resolve_scenario(scenario, fading), "the Stable-Baselines3 VecEnv")
        self.core = BatchedUAVEnv(
            self.scenario, num_envs, resources=resources, reward_fn=resolve_reward(reward), device=device
        )
        self.render_mode: str | None = None
        super().__init__(num_envs, observation_space(self.core), action_space())
        self._actions: np.ndarray | None = None
        self._returns = np.zeros(num_envs)
        self._t_start = time.time()
        if seed is not None:
            self.seed(seed)

    def reset(self) -> np.ndarray:
        base = self._seeds[0] if self._seeds[0] is not None else int(np.random.randint(0, np.iinfo(np.int32).max))
        obs = self.core.reset(seed=base)
        self._reset_seeds()
        self._reset_options()
        self._returns[:] = 0.0
        self.reset_infos = [{"episode_seed": int(s)} for s in self.core.seed.tolist()]
        return obs.cpu().numpy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 3)

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_async() must come before step_wait()"
        out = self.core.step(torch.as_tensor(self._actions, device=self.core.device))
        self._actions = None
        rewards = out.reward.cpu().numpy()
        terminated, truncated = out.terminated.cpu().numpy(), out.truncated.cpu().numpy()
        dones = terminated | truncated
        arrays = step_info(self.core, out)
        infos = [row_info(arrays, i) for i in range(self.num_envs)]
        self._returns += rewards
        if dones.any():
            terminal = out.final_obs.cpu().numpy()
            elapsed = round(time.time() - self._t_start, 6)
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = terminal[i]
                infos[i]["TimeLimit.truncated"] = bool(truncated[i])
                infos[i]["episode"] = {"r": float(self._returns[i]), "l": int(arrays["length"][i]), "t": elapsed}
                self._returns[i] = 0.0
        return out.obs.cpu().numpy(), rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        """Nothing to release: the core holds tensors only."""

    def _attribute(self, attr_name: str) -> Any:
        if hasattr(self, attr_name):
            return getattr(self, attr_name)
        if hasattr(self.core, attr_name):
            return getattr(self.core, attr_name)
        raise AttributeError(f"neither the SB3 adapter nor BatchedUAVEnv has an attribute '{attr_name}'")

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = self._attribute(attr_name)
        rows = list(self._get_indices(indices))
        if isinstance(value, torch.Tensor) and value.ndim > 0 and value.shape[0] == self.num_envs:
            return [value[i].cpu().numpy() for i in rows]
        return [value for _ in rows]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        if sorted(self._get_indices(indices)) != list(range(self.num_envs)):
            raise ValueError("the batched core shares its attributes: set_attr works on all envs at once")
        setattr(self.core if hasattr(self.core, attr_name) else self, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        result = getattr(self.core, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]
