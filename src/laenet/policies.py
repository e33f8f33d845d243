"""Trajectory policies behind one interface (SPEC §9): ``rp``, ``gh``, ``hover`` and learned ones.

A policy declares how ``(r, P)`` are fixed per episode (``resources``: ``"arpo"`` or ``"random"``) and maps
the batched observation (plus read access to the environment's state) to actions ``(E, 3)`` in [-1, 1].
Learned policies (PPO, LLaRA) and the offline planner implement the same :class:`Policy` protocol, so the
evaluator treats every method alike.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import torch

from laenet import streams
from laenet.env.core import BatchedUAVEnv, ResourceMode
from laenet.errors import LaenetError, did_you_mean
from laenet.scenario import Scenario


@runtime_checkable
class Policy(Protocol):
    name: str
    resources: ResourceMode

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        """Actions ``(E, 3)`` in [-1, 1] for the current slot of every episode."""
        ...


class RandomPolicy:
    """RP: random ``(r, P)`` per episode and an action uniform in ``[-1, 1]^3`` every slot.

    Actions come from the counter-based streams keyed by the episode seed and slot, so RP is reproducible
    and shares common random numbers with the environment's fading.
    """

    name = "rp"
    resources: ResourceMode = "random"

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        index = env.t[:, None] * 3 + torch.arange(3, device=env.device)
        return 2.0 * streams.uniform(env.seed[:, None], streams.ACTIONS, index, env.dtype) - 1.0


class HoverPolicy:
    """``hover``: ARPO's ``(r, P)``; the UAV stays at its start."""

    name = "hover"
    resources: ResourceMode = "arpo"

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        return torch.zeros(env.num_envs, 3, dtype=env.dtype, device=env.device)


class GeometricHeuristicPolicy:
    """ARPO-GH: full speed toward the users' horizontal centroid (the last move stops on it), descending
    at full vertical speed to ``h_min``, then hovering."""

    name = "gh"
    resources: ResourceMode = "arpo"

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        centroid = env.users[..., :2].mean(dim=1)
        offset = centroid - env.pos[:, :2]
        a_xy = offset / env.scenario.slot_s / env.scenario.uav.max_speed_xy
        a_xy = a_xy / a_xy.norm(dim=1, keepdim=True).clamp_min(1.0)
        h_min = env.scenario.uav.altitude[0]
        a_z = ((h_min - env.pos[:, 2]) / (env.scenario.slot_s * env.scenario.uav.max_speed_z)).clamp(-1.0, 1.0)
        return torch.cat([a_xy, a_z[:, None]], dim=1)


BUILTIN_POLICIES = {"rp": RandomPolicy, "gh": GeometricHeuristicPolicy, "hover": HoverPolicy}


def make_policy(spec: str, scenario: Scenario) -> Policy:
    """A policy by name (``rp``, ``gh``, ``hover``, ``offline``) or a training run directory."""
    if spec in BUILTIN_POLICIES:
        return BUILTIN_POLICIES[spec]()
    if spec == "offline":
        from laenet.offline import OfflinePolicy

        return OfflinePolicy.plan(scenario)
    path = Path(spec)
    if path.is_dir():
        from laenet.ppo import load_policy

        return load_policy(path)
    hint = did_you_mean(spec, [*BUILTIN_POLICIES, "offline"])
    raise LaenetError(f"unknown policy '{spec}'{hint} (built-in: {', '.join([*BUILTIN_POLICIES, 'offline'])}, "
                      "or a training run directory)")
