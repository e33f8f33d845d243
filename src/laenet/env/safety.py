"""A separation shield for fleets (docs/fleets.md#separation-shield): joint actions made safe before a step.

The shield keeps every pair of UAVs at least ``min_separation_m`` apart after the move, given that they are at
the start of the slot: each UAV of a pair that would end too close has its action halved, up to ``halvings``
times, and in an episode still in conflict after that every UAV holds its position for the slot.  Holding is
always safe when the slot starts separated, so a fleet that starts separated is never closer than
``min_separation_m`` (the environment counts a violation with the same positions and the same test).  The
actions of UAVs in no conflict pass unchanged; a single UAV is never touched.
"""

from __future__ import annotations

import torch

from laenet.env.core import BatchedUAVEnv


def _in_conflict(env: BatchedUAVEnv, action: torch.Tensor) -> torch.Tensor:
    """``(E, K)``: the UAVs that would end the slot closer than ``min_separation_m`` to another one."""
    gap, _ = env.separation(env.next_positions(action))
    close = gap < env.min_separation_m
    close.diagonal(dim1=1, dim2=2).fill_(False)
    return close.any(dim=2)


def separation_shield(env: BatchedUAVEnv, action: torch.Tensor, halvings: int = 6) -> torch.Tensor:
    """``action`` ``(E, K, 3)`` (normalised moves in [-1, 1]; ``(E, 3)`` for one UAV, returned as given) with the
    moves that would bring two UAVs closer than the scenario's ``min_separation_m`` (m) scaled back, halving at
    most ``halvings`` times, in the environment's dtype."""
    if env.num_uavs == 1:
        return action
    joint = torch.as_tensor(action, dtype=env.dtype, device=env.device).clamp(-1.0, 1.0)
    for _ in range(halvings):
        conflict = _in_conflict(env, joint)
        if not bool(conflict.any()):
            return joint
        joint = torch.where(conflict[..., None], 0.5 * joint, joint)
    stuck = _in_conflict(env, joint).any(dim=1)
    return torch.where(stuck[:, None, None], torch.zeros_like(joint), joint)
