"""TorchRL view of the trajectory MDP (docs/mdp.md#torchrl-adapter): :class:`BatchedUAVEnv` as an ``EnvBase``
with ``batch_size=[E]``, so TorchRL's collectors, losses and value estimators run on laenet's batched episodes.

``make_env(scenario, num_envs=E, seed=S)`` builds it (the optional extra ``torchrl``).  One UAV: keys
``"observation"`` ``(E, obs_dim)``, ``"action"`` ``(E, 3)``, ``"reward"`` ``(E, 1)``.  A fleet of K UAVs is one
agent group, as TorchRL's multi-agent envs (VMAS, PettingZoo) have it: ``("agents", "observation")``
``(E, K, obs_dim)``, ``("agents", "action")`` ``(E, K, 3)``, ``("agents", "reward")`` ``(E, K, 1)`` (the team
reward given to every UAV, or each UAV's own when the reward gives one per UAV), ``"state"`` ``(E, state_dim)``
(the global state of a centralised critic) and ``done`` / ``terminated`` / ``truncated`` both at the root
``(E, 1)`` and per agent ``(E, K, 1)``: every UAV of an episode ends with it.  The bounds of the specs are the
Gymnasium and PettingZoo adapters' spaces.

Automatic resets: the core begins an env's next episode in the step that ends the last one.  The step's
``("next", ...)`` observation is the ended episode's last one (``StepOutput.final_obs``); the ``"_reset"``
that TorchRL sends for the done envs (``step_and_maybe_reset``, what its collectors and ``rollout`` call) hands
out the first observation of the episode the core has begun, with nothing recomputed.

Seeds are laenet's (docs/mdp.md#seeds): the first ``reset()`` after ``make_env(seed=S)`` or ``set_seed(S)``
gives env i the episode seed ``S + i``, and env i then plays ``S + i + E``, ``S + i + 2E``, ..., the episodes of
``laenet evaluate --seed S --episodes E``.  A later full ``reset()`` without a new seed begins the E episodes
after every seed begun so far.  :class:`TorchRLPolicy` runs a TorchRL actor in laenet's evaluator, and
:func:`laenet.rl.torchrl_ppo.train_ppo` is TorchRL's own PPO on the adapter (MAPPO for a fleet), an outside
reference for laenet's trainer (docs/results.md).
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from laenet.env.core import BatchedUAVEnv, ResourceMode, StepOutput
from laenet.env.gym_env import action_space, observation_space, resolve_reward, resolve_scenario
from laenet.env.pettingzoo import fleet_observation_spaces, fleet_state_space
from laenet.model.rewards import RewardFn
from laenet.model.scenario import Scenario

GROUP = "agents"
DONE_KEYS = ("done", "terminated", "truncated")


class LaenetTorchRLEnv(EnvBase):
    """E episodes of one scenario in one :class:`BatchedUAVEnv` (``self.core``), behind TorchRL's ``EnvBase``.

    ``last_step`` is the core's :class:`StepOutput` of the last step (its ``episodes`` hold the latencies of
    the episodes that ended in it).  Resetting single envs whose episode has not ended is refused: the batched
    core restarts envs only at the end of their episodes; ``reset()`` restarts all of them.
    """

    def __init__(self, core: BatchedUAVEnv, seed: int) -> None:
        super().__init__(device=core.device, batch_size=torch.Size([core.num_envs]))
        self.core = core
        self.num_uavs = core.num_uavs
        self.fleet = core.num_uavs > 1
        self.last_step: StepOutput | None = None
        self._pending = torch.zeros(core.num_envs, dtype=torch.bool, device=core.device)  # (E,) envs whose next
        # episode's first observation is unread
        self._current: tuple[torch.Tensor, torch.Tensor] | None = None  # observation and state after the last step
        self._next_base: int | None = seed  # base seed of the next full reset (None: after the last ones)
        self._make_specs()

    # -------------------------------------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        e, k, device = self.core.num_envs, self.num_uavs, self.device

        def box(space: object, shape: tuple[int, ...]) -> Bounded:
            low = torch.as_tensor(space.low, device=device).expand(*shape, -1)  # type: ignore[attr-defined]
            high = torch.as_tensor(space.high, device=device).expand(*shape, -1)  # type: ignore[attr-defined]
            return Bounded(low=low.clone(), high=high.clone(), dtype=torch.float32, device=device)

        act = action_space()
        flags = {key: Categorical(n=2, shape=(e, 1), dtype=torch.bool, device=device) for key in DONE_KEYS}
        if not self.fleet:
            self.observation_spec = Composite(
                observation=box(observation_space(self.core), (e,)), shape=(e,), device=device
            )
            self.action_spec = Composite(action=box(act, (e,)), shape=(e,), device=device)
            self.reward_spec = Composite(
                reward=Unbounded(shape=(e, 1), dtype=torch.float32, device=device), shape=(e,), device=device
            )
            self.done_spec = Composite(flags, shape=(e,), device=device)
            return
        per_uav = fleet_observation_spaces(self.core)
        obs_low = torch.stack([torch.as_tensor(s.low) for s in per_uav]).to(device).expand(e, k, -1)
        obs_high = torch.stack([torch.as_tensor(s.high) for s in per_uav]).to(device).expand(e, k, -1)
        group_obs = Bounded(low=obs_low.clone(), high=obs_high.clone(), dtype=torch.float32, device=device)
        self.observation_spec = Composite(
            {
                GROUP: Composite(observation=group_obs, shape=(e, k), device=device),
                "state": box(fleet_state_space(self.core), (e,)),
            },
            shape=(e,),
            device=device,
        )
        self.action_spec = Composite(
            {GROUP: Composite(action=box(act, (e, k)), shape=(e, k), device=device)}, shape=(e,), device=device
        )
        self.reward_spec = Composite(
            {
                GROUP: Composite(
                    reward=Unbounded(shape=(e, k, 1), dtype=torch.float32, device=device), shape=(e, k), device=device
                )
            },
            shape=(e,),
            device=device,
        )
        group_flags = {key: Categorical(n=2, shape=(e, k, 1), dtype=torch.bool, device=device) for key in DONE_KEYS}
        self.done_spec = Composite(
            {**flags, GROUP: Composite(group_flags, shape=(e, k), device=device)}, shape=(e,), device=device
        )

    @property
    def observation_key(self) -> NestedKey:
        return (GROUP, "observation") if self.fleet else "observation"

    # ------------------------------------------------------------------------------------- the MDP
    def _data(
        self,
        obs: torch.Tensor,
        state: torch.Tensor,
        terminated: torch.Tensor,
        truncated: torch.Tensor,
        reward: torch.Tensor | None = None,
    ) -> TensorDict:
        """The TensorDict of one step or reset: observations (and a fleet's state), flags ``(E, 1)`` (a fleet's
        group flags the same, expanded to ``(E, K, 1)`` as views) and, after a step, the rewards."""
        flags = {"terminated": terminated[:, None], "truncated": truncated[:, None]}
        flags["done"] = flags["terminated"] | flags["truncated"]
        if not self.fleet:
            source: dict[str, object] = {"observation": obs, **flags}
            if reward is not None:
                source["reward"] = reward[:, None]
        else:
            shape = (self.core.num_envs, self.num_uavs, 1)
            group: dict[str, torch.Tensor] = {
                "observation": obs,
                **{key: value[:, None].expand(shape) for key, value in flags.items()},
            }
            if reward is not None:  # a team reward (E,) for every UAV, or each UAV's own (E, K)
                group["reward"] = reward[..., None] if reward.ndim == 2 else reward[:, None, None].expand(shape)
            source = {GROUP: TensorDict(group, batch_size=shape[:2], device=self.device), "state": state, **flags}
        return TensorDict(source, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action") if self.fleet else "action")
        out = self.core.step(action)
        self.last_step, self._current = out, (out.obs, out.state)
        self._pending = out.terminated | out.truncated
        final_state = out.final_state if self.fleet else out.final_obs
        return self._data(out.final_obs, final_state, out.terminated, out.truncated, out.reward.to(torch.float32))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: object) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None and tensordict is not None and self.fleet:
            group = tensordict.get((GROUP, "_reset"), None)
            reset = None if group is None else group.reshape(self.core.num_envs, -1).any(-1)
        reset = None if reset is None else reset.reshape(-1)
        if reset is not None and self._current is not None and bool((self._pending | ~reset).all()):
            # the episodes that ended: the core has begun their successors, hand out their first observations
            self._pending = self._pending & ~reset
            obs, state = self._current
        elif reset is None or bool(reset.all()):
            obs, state = self._full_reset()
        else:
            raise ValueError(
                "the batched laenet env restarts an env only when its episode ends (or all envs at "
                "once with reset()); a '_reset' flagged envs whose episode is under way"
            )
        no = torch.zeros(self.core.num_envs, dtype=torch.bool, device=self.device)
        return self._data(obs, state, no, no)

    def _full_reset(self) -> tuple[torch.Tensor, torch.Tensor]:
        """New episodes in every env: seed ``S + i`` after :meth:`set_seed` (or construction), else the E
        seeds after the largest one begun."""
        base = self._next_base if self._next_base is not None else int(self.core.seed.max()) + 1
        self._next_base, self.last_step = None, None
        obs = self.core.reset(seed=base)
        self._pending, self._current = torch.zeros_like(self._pending), (obs, self.core.global_state)
        return self._current

    def _set_seed(self, seed: int | None) -> None:
        """The next full reset gives env i the episode seed ``seed + i`` (no seed: the episodes after the last)."""
        self._next_base = None if seed is None else int(seed)


def make_env(
    scenario: str | Path | Scenario = "dist-i",
    num_envs: int = 64,
    seed: int = 0,
    device: str | torch.device = "cpu",
    reward: str | RewardFn | None = "bottleneck",
    fading: str | None = None,
    resources: ResourceMode = "arpo",
    dtype: torch.dtype = torch.float64,
) -> LaenetTorchRLEnv:
    """The TorchRL env of ``scenario`` (a path, a built-in name or a :class:`Scenario`) with ``num_envs``
    episodes; arguments as :class:`laenet.env.gym_env.UAVInferenceEnv`, ``seed`` the seed of env 0's first
    episode, ``dtype`` the core's (observations and rewards are float32 either way)."""
    core = BatchedUAVEnv(
        resolve_scenario(scenario, fading),
        num_envs,
        seed=seed,
        device=device,
        resources=resources,
        reward_fn=resolve_reward(reward),
        dtype=dtype,
    )
    return LaenetTorchRLEnv(core, seed)


# ----------------------------------------------------------------------------------- laenet's evaluator
class TorchRLPolicy:
    """A TorchRL actor on the adapter's keys as a :class:`laenet.env.policies.Policy`, so ``evaluate_policy`` flies
    it on the evaluator's episodes: the deterministic action (``ExplorationType.DETERMINISTIC``) with ARPO's
    ``(r, P)``."""

    resources: ResourceMode = "arpo"

    def __init__(self, name: str, actor: nn.Module, fleet: bool) -> None:
        self.name = name
        self.actor = actor
        self.fleet = fleet

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        rows = obs.shape[0]
        source: dict[str, object] = (
            {GROUP: TensorDict({"observation": obs}, batch_size=obs.shape[:2]), "state": env.global_state}
            if self.fleet
            else {"observation": obs}
        )
        data = TensorDict(source, batch_size=[rows], device=obs.device)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            self.actor(data)
        return data.get((GROUP, "action") if self.fleet else "action")
