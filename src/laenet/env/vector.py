"""Gymnasium ``VectorEnv`` over the batched core: E episodes of the trajectory MDP per call, numpy in and out.

The core resets an episode in the step that ends it, which is Gymnasium's ``SAME_STEP`` autoreset mode:
for an env whose episode ended, the returned observation is the first one of its next episode and
``infos["final_obs"]`` (an object array, ``None`` elsewhere, with the mask ``infos["_final_obs"]``) holds the
terminal observation.  ``infos`` follows the Gymnasium vector convention, every key with a boolean mask
``"_" + key``: the per-slot keys of :func:`laenet.env.gym_env.step_info` for every env, the episode keys
(``latency_s``, ...) for the envs whose episode ended, and ``final_info`` with the same for those envs.
Vector wrappers that accept only ``NEXT_STEP`` (e.g. ``NormalizeObservation``) refuse this env;
``RecordEpisodeStatistics`` and ``ClipAction`` work.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from laenet.env.core import BatchedUAVEnv, ResourceMode
from laenet.env.gym_env import (
    EPISODE_KEYS,
    SEED_BOUND,
    action_space,
    observation_space,
    require_single_uav,
    resolve_reward,
    resolve_scenario,
    step_info,
)
from laenet.model.rewards import RewardFn
from laenet.model.scenario import Scenario


def consecutive_base_seed(seed: int | list[int] | None, num_envs: int) -> int | None:
    """The base seed of a batched reset: env i plays seed ``base + i``, so a list must be consecutive."""
    if seed is None or isinstance(seed, (int, np.integer)):
        return None if seed is None else int(seed)
    seeds = [int(s) for s in seed]
    if len(seeds) != num_envs or seeds != list(range(seeds[0], seeds[0] + num_envs)):
        raise ValueError(f"the batched environment gives env i the seed base + i; got seeds {seeds}")
    return seeds[0]


class UAVVectorEnv(VectorEnv):
    """``num_envs`` episodes of one scenario stepped at once by :class:`BatchedUAVEnv` (SAME_STEP autoreset).

    Arguments as :class:`laenet.env.gym_env.UAVInferenceEnv`; ``reset(seed=s)`` gives env i the episode
    seed ``s + i`` (a list of seeds must be ``[s, s + 1, ...]``) and the env then plays ``s + i + E``, ...
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        scenario: str | Path | Scenario = "dist-i",
        num_envs: int = 8,
        reward: str | RewardFn | None = "bottleneck",
        fading: str | None = None,
        resources: ResourceMode = "arpo",
        device: str = "cpu",
        dtype: torch.dtype = torch.float64,
    ) -> None:
        self.scenario = require_single_uav(resolve_scenario(scenario, fading), "the Gymnasium vector environment")
        self.core = BatchedUAVEnv(
            self.scenario, num_envs, resources=resources, reward_fn=resolve_reward(reward), device=device, dtype=dtype
        )
        self.num_envs = num_envs
        self.single_observation_space = observation_space(self.core)
        self.single_action_space = action_space()
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        base = consecutive_base_seed(seed, self.num_envs)
        super().reset(seed=base)
        if base is None:
            base = int(self.np_random.integers(SEED_BOUND))
        obs = self.core.reset(seed=base)
        every = np.ones(self.num_envs, dtype=bool)
        return obs.cpu().numpy(), {"episode_seed": self.core.seed.cpu().numpy(), "_episode_seed": every}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        out = self.core.step(torch.as_tensor(np.asarray(actions, dtype=np.float64), device=self.core.device))
        arrays = step_info(self.core, out)
        ended = arrays.pop("ended")
        every = np.ones(self.num_envs, dtype=bool)
        infos: dict[str, Any] = {}
        for key, value in arrays.items():
            infos[key], infos[f"_{key}"] = value, ended if key in EPISODE_KEYS else every
        if ended.any():
            final_obs = np.full(self.num_envs, None, dtype=object)
            terminal = out.final_obs.cpu().numpy()
            for i in np.flatnonzero(ended):
                final_obs[i] = terminal[i]
            infos["final_obs"], infos["_final_obs"] = final_obs, ended
            final_info: dict[str, np.ndarray] = {}
            for key, value in arrays.items():
                final_info[key], final_info[f"_{key}"] = value, ended
            infos["final_info"], infos["_final_info"] = final_info, ended
        return (
            out.obs.cpu().numpy(),
            out.reward.cpu().numpy(),
            out.terminated.cpu().numpy(),
            out.truncated.cpu().numpy(),
            infos,
        )
