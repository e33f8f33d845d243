"""PettingZoo view of the fleet MDP (docs/fleets.md#fleet-k-uavs-beyond-the-paper): the K UAVs of one episode
as the agents of a ``ParallelEnv``, over :class:`laenet.env.core.BatchedUAVEnv` with one env.

``parallel_env(scenario=...)`` builds it.  Agents ``uav_0 ... uav_{K-1}`` act at once, each with its own
observation of the core (its view of all N users, the other UAVs, ``t / T``) and an action in ``[-1, 1]^3``.
The reward of the fleet goes to every agent (a reward per UAV, shape (E, K), goes to its own agent); all
agents terminate together (every user done uploading) or are truncated together at the horizon, and then
leave ``agents``.  ``state()`` is the global state of the centralised critic.

Seeds as in :class:`laenet.env.gym_env.UAVInferenceEnv`: ``reset(seed=s)`` plays the episode with seed ``s``,
a plain ``reset()`` the next one, ``s + 1`` (a random first seed if none was ever given).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from laenet.env.core import BatchedUAVEnv, ResourceMode, StepOutput
from laenet.env.gym_env import (
    SEED_BOUND,
    USER_FEATURES_HIGH,
    USER_FEATURES_LOW,
    action_space,
    observation_space,
    resolve_reward,
    resolve_scenario,
    row_info,
    step_info,
)
from laenet.model.rewards import RewardFn
from laenet.model.scenario import Scenario

AgentID = str


def agent_name(uav: int) -> AgentID:
    return f"uav_{uav}"


def _box(low: list[float], high: list[float]) -> spaces.Box:
    return spaces.Box(np.array(low, dtype=np.float32), np.array(high, dtype=np.float32), dtype=np.float32)


def fleet_observation_spaces(env: BatchedUAVEnv) -> list[spaces.Box]:
    """The observation space of each UAV (docs/fleets.md#fleet-k-uavs-beyond-the-paper).  One UAV: the
    single-UAV space.  A fleet, UAV k: per user the single-UAV features (bounds as there) and the
    served-by-me flag in {0, 1}; the other UAVs' offsets over (area size, area size, ``h_max`` of UAV k), whose
    height lies within +-max_j ``h_max`` of UAV j over ``h_max`` of UAV k; then ``t / T``."""
    if env.num_uavs == 1:
        return [observation_space(env)]
    tops = [uav.altitude[1] for uav in env.scenario.fleet]
    boxes = []
    for top in tops:
        height = max(tops) / top
        others_low, others_high = [-1.0, -1.0, -height] * (env.num_uavs - 1), [1.0, 1.0, height] * (env.num_uavs - 1)
        boxes.append(
            _box(
                [*USER_FEATURES_LOW, 0.0] * env.num_users + others_low + [0.0],
                [*USER_FEATURES_HIGH, 1.0] * env.num_users + others_high + [1.0],
            )
        )
    return boxes


def fleet_state_space(env: BatchedUAVEnv) -> spaces.Box:
    """The global state's space: the observation for one UAV; for a fleet per user the single-UAV features
    relative to its serving UAV and a one-hot of that UAV, every UAV's offset from the centre of the area over
    (area size, area size, its ``h_max``) (x, y in [-1/2, 1/2], z in [0, 1]), then ``t / T``."""
    if env.num_uavs == 1:
        return observation_space(env)
    k = env.num_uavs
    return _box(
        [*USER_FEATURES_LOW, *[0.0] * k] * env.num_users + [-0.5, -0.5, 0.0] * k + [0.0],
        [*USER_FEATURES_HIGH, *[1.0] * k] * env.num_users + [0.5, 0.5, 1.0] * k + [1.0],
    )


class FleetParallelEnv(ParallelEnv[AgentID, np.ndarray, np.ndarray]):
    """The K UAVs of one scenario as PettingZoo agents; arguments as :class:`laenet.env.gym_env.UAVInferenceEnv`
    (``render_mode="ansi"`` describes the slot in text)."""

    metadata: dict[str, Any] = {"name": "laenet_fleet_v0", "render_modes": ["ansi"], "is_parallelizable": True}

    def __init__(
        self,
        scenario: str | Path | Scenario = "fleet-2",
        reward: str | RewardFn | None = "bottleneck",
        fading: str | None = None,
        render_mode: str | None = None,
        resources: ResourceMode = "arpo",
        device: str = "cpu",
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.scenario = resolve_scenario(scenario, fading)
        self.render_mode = render_mode
        self.core = BatchedUAVEnv(
            self.scenario, 1, resources=resources, reward_fn=resolve_reward(reward), device=device
        )
        self.possible_agents = [agent_name(k) for k in range(self.core.num_uavs)]
        self.agents: list[AgentID] = []
        self.observation_spaces = dict(zip(self.possible_agents, fleet_observation_spaces(self.core)))
        self.action_spaces = {a: action_space() for a in self.possible_agents}  # seeded one by one
        self.state_space = fleet_state_space(self.core)
        self._np_random: np.random.Generator | None = None
        self._episode_seed: int | None = None
        self._next: tuple[torch.Tensor, torch.Tensor] | None = None  # first (obs, state) of the episode begun
        self._state = self.core.global_state[0]  # of the slot played last
        self._fleet = self.core.fleet_pos[0]

    def observation_space(self, agent: AgentID) -> spaces.Box:
        self._check_agent(agent)
        return self.observation_spaces[agent]

    def action_space(self, agent: AgentID) -> spaces.Box:
        self._check_agent(agent)
        return self.action_spaces[agent]

    def _check_agent(self, agent: AgentID) -> None:
        if agent not in self.possible_agents:
            raise KeyError(f"no agent {agent!r} (agents: {', '.join(self.possible_agents)})")

    @property
    def episode_seed(self) -> int | None:
        """Seed of the episode being played (fading, random layout, RP's resources)."""
        return self._episode_seed

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[AgentID, np.ndarray], dict[AgentID, dict[str, Any]]]:
        """Episode ``seed``, else the episode after the last one."""
        if seed is not None:
            self._np_random, _ = seeding.np_random(seed)
            obs = self._reset_core(seed)
        elif self._episode_seed is None:
            if self._np_random is None:
                self._np_random, _ = seeding.np_random()
            obs = self._reset_core(int(self._np_random.integers(SEED_BOUND)))
        elif self._next is not None:  # the core began the next episode when the last one ended
            (obs, self._state), self._episode_seed = self._next, int(self.core.seed[0])
        else:
            obs = self._reset_core(self._episode_seed + 1)
        self._next, self._fleet = None, self.core.fleet_pos[0]
        self.agents = list(self.possible_agents)
        info = {"episode_seed": self._episode_seed, "batch_index": int(self.core.batch[0])}
        return self._per_agent(obs), {a: dict(info) for a in self.agents}

    def _reset_core(self, seed: int) -> torch.Tensor:
        self._episode_seed = seed
        obs = self.core.reset(seed=seed)[0]
        self._state = self.core.global_state[0]
        return obs

    def _per_agent(self, obs: torch.Tensor) -> dict[AgentID, np.ndarray]:
        """Observation rows ``(K, obs_dim)`` of the one env as one array per agent."""
        rows = obs.reshape(self.core.num_uavs, -1).cpu().numpy()
        return {agent_name(k): rows[k] for k in range(self.core.num_uavs)}

    def step(
        self, actions: dict[AgentID, np.ndarray]
    ) -> tuple[
        dict[AgentID, np.ndarray],
        dict[AgentID, float],
        dict[AgentID, bool],
        dict[AgentID, bool],
        dict[AgentID, dict[str, Any]],
    ]:
        """One slot for every UAV (docs/fleets.md#fleet-k-uavs-beyond-the-paper).  Every agent's info carries
        :func:`laenet.env.gym_env.step_info`'s keys and ``slot_separation_violations`` (pairs of UAVs closer
        than ``min_separation_m`` after this move); when the episode ends also its keys, the episode's
        ``separation_violations`` and the agent's own ``uav_latency_s`` and ``uav_users``."""
        if not self.agents:
            raise RuntimeError("call reset() before step() and after an episode ends")
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.possible_agents]
        if missing or unknown:
            raise ValueError(
                f"step() needs one action per agent ({', '.join(self.agents)}); "
                + (f"missing {', '.join(missing)}" if missing else f"unknown {', '.join(unknown)}")
            )
        joint = np.stack([np.asarray(actions[a], dtype=np.float64).reshape(3) for a in self.possible_agents])
        out = self.core.step(torch.as_tensor(joint[None], device=self.core.device))
        terminated, truncated = bool(out.terminated[0]), bool(out.truncated[0])
        rewards = self._rewards(out)
        info = {
            **row_info(step_info(self.core, out), 0),
            "slot_separation_violations": int(out.ctx.separation_violations[0]),
        }
        infos = {a: dict(info) for a in self.agents}
        agents, self._state, self._fleet = self.agents, out.final_state[0], out.ctx.fleet_after[0]
        if out.episodes is not None:
            ep = out.episodes
            for k, agent in enumerate(self.possible_agents):
                infos[agent].update(
                    separation_violations=int(ep.separation_violations[0]),
                    uav_latency_s=float(ep.uav_latency_s[0, k]),
                    uav_users=int(ep.uav_users[0, k]),
                )
            self._next, self.agents = (out.obs[0], out.state[0]), []
        return (
            self._per_agent(out.final_obs[0]),
            rewards,
            dict.fromkeys(agents, terminated),
            dict.fromkeys(agents, truncated),
            infos,
        )

    def _rewards(self, out: StepOutput) -> dict[AgentID, float]:
        """The team reward ``(E,)`` for every agent, or a reward per UAV ``(E, K)`` for each its own."""
        reward = out.reward[0].reshape(-1).cpu().numpy()
        if reward.shape[0] == 1:
            return dict.fromkeys(self.agents, float(reward[0]))
        return {agent_name(k): float(reward[k]) for k in range(self.core.num_uavs)}

    def state(self) -> np.ndarray:
        """The global state of the slot played last (every user, every UAV, ``t / T``; the observation for one
        UAV), what a centralised critic sees."""
        return self._state.cpu().numpy()

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        poses = "; ".join(
            f"{agent_name(k)} at ({x:.1f}, {y:.1f}, {z:.1f})" for k, (x, y, z) in enumerate(self._fleet.tolist())
        )
        backlog = ", ".join(f"{b / 1e6:.2f}" for b in self.core.backlog[0].tolist())
        return f"slot {int(self.core.t[0])}: {poses} m, backlog [{backlog}] Mbit"

    def close(self) -> None:
        """Nothing to release: the core holds tensors only."""


def parallel_env(**kwargs: Any) -> FleetParallelEnv:
    """The PettingZoo entry point: ``parallel_env(scenario="fleet-2", reward="bottleneck", ...)``."""
    return FleetParallelEnv(**kwargs)


__all__ = ["FleetParallelEnv", "agent_name", "parallel_env"]
