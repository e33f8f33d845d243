"""Rewards of the fleet ablation (docs/results/set-network.md#what-ppo-was-given-to-learn-from): the uplink time of the
slot, a reward whose sum over an episode is the episode's upload completion time.

    python benchmarks/fleet_points.py --points 1x16 --policy train:100000 \
        --reward benchmarks/fleet_rewards.py:uplink_time

Per slot, ``-max_n used_n / slot_s`` with ``used_n`` the part of the slot user n spends uploading (``slot_s``
while data remain after it, the partial last slot, 0 once done; :func:`laenet.model.latency.slot_transmission`):
every slot before the last upload ends costs 1, the last one its used fraction, so the undiscounted sum is
``-max_n uplink_n / slot_s`` (the latency without the users' processing and downlink times, which the
trajectory does not change).  ``uplink_time_per_uav`` is the same per UAV over its own users, ``(E, K)``.
Both subtract the scenario's separation penalty as ``uav_bottleneck`` does.
"""

from __future__ import annotations

import torch

from laenet.model.latency import slot_transmission
from laenet.model.rewards import RewardContext


def _used(ctx: RewardContext) -> torch.Tensor:
    """``(E, N)``: each user's uploading time in the slot over the slot length."""
    return slot_transmission(ctx.backlog_before, ctx.rate, ctx.slot_s)[2] / ctx.slot_s


def uplink_time(ctx: RewardContext) -> torch.Tensor:
    """``(E,)``: minus the slot's uploading time of the fleet, minus the separation penalty per violation."""
    used = _used(ctx).amax(dim=-1)
    return -used - ctx.separation_penalty * ctx.separation_violations.to(used.dtype)


def uplink_time_per_uav(ctx: RewardContext) -> torch.Tensor:
    """``(E, K)``: per UAV, minus the slot's uploading time of its own users and its separation penalty."""
    own = ctx.per_uav_max(_used(ctx))
    return -own - ctx.separation_penalty * ctx.uav_violations.to(own.dtype)
