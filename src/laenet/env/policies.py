"""Trajectory policies behind one interface (docs/mdp.md#policies-and-the-evaluator): ``rp``, ``gh``, ``hover`` and
learned ones.

A policy declares how ``(r, P)`` are fixed per episode (``resources``: ``"arpo"`` or ``"random"``) and maps
the batched observation (plus read access to the environment's state) to actions ``(E, 3)`` in [-1, 1], for a
fleet of K UAVs ``(E, K, 3)`` (docs/fleets.md#fleet-k-uavs-beyond-the-paper); the built-ins work for any K.
Learned policies (PPO, LLaRA) and the offline planner implement the same :class:`Policy` protocol, so the
evaluator treats every method alike.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
import torch

from laenet.env.core import Allocator, BatchedUAVEnv, ResourceMode
from laenet.model import streams
from laenet.model.scenario import Scenario
from laenet.optim.resources import PathAllocator, gh_path, hover_path


@runtime_checkable
class Policy(Protocol):
    name: str
    resources: ResourceMode

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        """Actions ``(E, 3)`` (a fleet: ``(E, K, 3)``) in [-1, 1] for the current slot of every episode; the env scales
        them to at most ``alpha V_xy^max`` and ``alpha V_z^max`` metres per slot."""
        ...


class RandomPolicy:
    """RP: random ``(r, P)`` per episode and an action uniform in ``[-1, 1]^3`` every slot, for each UAV.

    Actions come from the counter-based streams keyed by the episode seed and (slot, UAV, axis), so RP is
    reproducible and shares common random numbers with the environment's fading.
    """

    name = "rp"
    resources: ResourceMode = "random"

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        k = env.num_uavs
        uav = torch.arange(k, device=env.device)[:, None]
        index = (env.t[:, None, None] * k + uav) * 3 + torch.arange(3, device=env.device)
        return env.single_or_fleet(
            2.0 * streams.uniform(env.seed[:, None, None], streams.ACTIONS, index, env.dtype) - 1.0
        )


class RandomWalkPolicy(RandomPolicy):
    """``rp-arpo``: RP's random walk with ARPO's ``(r, P)`` (a reading of RP that randomises only the
    trajectory; at zeta = 0 this is full power at the smallest feasible resolution)."""

    name = "rp-arpo"
    resources: ResourceMode = "arpo"


class HoverPolicy:
    """``hover``: ARPO's ``(r, P)`` (at the start, or path-aware with ``allocator``); the UAV stays put."""

    name = "hover"
    resources: ResourceMode = "arpo"

    def __init__(self, scenario: Scenario | None = None) -> None:
        self.allocator: Allocator | None = None
        if scenario is not None and scenario.objective.resources == "path":
            self.allocator = PathAllocator(scenario, self.path)
        self.scenario = scenario

    def path(
        self, users: np.ndarray, start: np.ndarray, batch: np.ndarray, serving: np.ndarray | None = None
    ) -> np.ndarray:
        """The positions (m) of every slot, known in advance: the start ``start`` (m)."""
        assert self.scenario is not None
        return hover_path(self.scenario, users, start)

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        return env.single_or_fleet(torch.zeros(env.num_envs, env.num_uavs, 3, dtype=env.dtype, device=env.device))


class GeometricHeuristicPolicy(HoverPolicy):
    """ARPO-GH: full speed toward the users' horizontal centroid (the last move stops on it), descending
    at full vertical speed to ``h_min``, then hovering.  In a fleet each UAV flies so to the centroid of its own
    users; a UAV that serves nobody hovers."""

    name = "gh"
    resources: ResourceMode = "arpo"

    def path(
        self, users: np.ndarray, start: np.ndarray, batch: np.ndarray, serving: np.ndarray | None = None
    ) -> np.ndarray:
        """The positions (m) of every slot, known in advance, for users at ``users`` (m) and UAVs at ``start`` (m):
        straight to (centroid, ``h_min``), each UAV of a fleet to its own users'."""
        assert self.scenario is not None
        return gh_path(self.scenario, users, start, serving=serving)

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        k, fleet, slot_s = env.num_uavs, env.fleet_pos, env.scenario.slot_s
        if k == 1:
            centroid, served = env.users[..., :2].mean(dim=1)[:, None], None
        else:
            member = (env.serving[..., None] == torch.arange(k, device=env.device)).to(env.dtype)  # (E, N, K)
            count = member.sum(dim=1)
            centroid = torch.einsum("enk,end->ekd", member, env.users[..., :2]) / count.clamp_min(1.0)[..., None]
            served = count > 0
        speed_xy, speed_z, h_min = (
            torch.tensor(
                [[getattr(uav, name) if name != "altitude" else uav.altitude[0]] for uav in env.fleet],
                dtype=env.dtype,
                device=env.device,
            )
            for name in ("max_speed_xy", "max_speed_z", "altitude")
        )
        a_xy = (centroid - fleet[..., :2]) / slot_s / speed_xy
        a_xy = a_xy / a_xy.norm(dim=-1, keepdim=True).clamp_min(1.0)
        a_z = ((h_min - fleet[..., 2:]) / (slot_s * speed_z)).clamp(-1.0, 1.0)
        action = torch.cat([a_xy, a_z], dim=-1)
        if served is not None:
            action = torch.where(served[..., None], action, 0.0)
        return env.single_or_fleet(action)


BUILTIN_POLICIES = {
    "rp": RandomPolicy,
    "rp-arpo": RandomWalkPolicy,
    "gh": GeometricHeuristicPolicy,
    "hover": HoverPolicy,
}
