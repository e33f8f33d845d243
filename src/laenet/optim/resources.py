"""Resource modes (docs/beyond-the-paper.md "Path-aware ARPO"): how ``(r, P)`` are fixed for a session.

``start`` (the paper, default): ARPO at the UAV start pose, computed by the environment.  ``path``: path-aware
ARPO (:func:`laenet.optim.arpo_path.path_arpo`) on the per-slot ergodic rates of the path the UAV will fly, known in
advance for ``gh`` and ``hover`` (deterministic, whatever the fading) and for an offline plan.
:class:`PathAllocator` is the environment's allocator for such a path.  For a fleet
(docs/fleets.md#fleet-k-uavs-beyond-the-paper) paths are ``(k, T+1, K, 3)`` and each user's rates come from its
serving UAV's path.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np

from laenet.errors import LaenetError
from laenet.model.channel import ChannelParams, gain_at
from laenet.model.scenario import UAV, Scenario
from laenet.optim.arpo import BatchAllocation
from laenet.optim.arpo_path import SlotRates, path_arpo

ResourceChoice = Literal["start", "path"]
RESOURCE_CHOICES: tuple[ResourceChoice, ...] = ("start", "path")
# (user positions (k, N, 3), start (k, 3), batch (k,)) -> UAV positions (k, T+1, 3) of slots 0..T; for a fleet
# also serving=(k, N), with starts (k, K, 3) and positions (k, T+1, K, 3)
PathFn = Callable[..., np.ndarray]


def straight_path(scenario: Scenario, start: np.ndarray, target: np.ndarray, uav: UAV | None = None) -> np.ndarray:
    """Positions ``(k, T+1, 3)`` (m) of flying from ``start`` ``(k, 3)`` (m) at full speed (of ``uav``, by default the
    scenario's) straight to ``target`` (xy and z independently, the last move stopping on it) and hovering."""
    uav = uav or scenario.uav
    slots = np.arange(scenario.horizon_slots + 1)[:, None]
    offset = target - start
    dist_xy = np.linalg.norm(offset[:, :2], axis=-1)[:, None, None]
    heading = offset[:, None, :2] / np.maximum(dist_xy, 1e-300)
    along = np.minimum(slots * scenario.slot_s * uav.max_speed_xy, dist_xy)
    climb = np.minimum(slots * scenario.slot_s * uav.max_speed_z, np.abs(offset[:, None, 2:])) * np.sign(
        offset[:, None, 2:]
    )
    return np.concatenate([start[:, None, :2] + along * heading, start[:, None, 2:] + climb], axis=-1)


def gh_path(
    scenario: Scenario,
    users: np.ndarray,
    start: np.ndarray,
    batch: np.ndarray | None = None,
    serving: np.ndarray | None = None,
) -> np.ndarray:
    """gh's path (m) for users at ``(k, N, 3)`` (m) from ``start`` (m): straight to their horizontal centroid at
    ``h_min``; a fleet's UAV (``serving`` given, starts ``(k, K, 3)``) to its own users' centroid at its ``h_min``,
    or hovering if it
    serves nobody."""
    if serving is None:
        target = np.concatenate(
            [users[..., :2].mean(axis=1), np.full((users.shape[0], 1), scenario.uav.altitude[0])], axis=-1
        )
        return straight_path(scenario, start, target)
    paths = []
    for k, uav in enumerate(scenario.fleet):
        mine = (serving == k)[..., None]
        count = mine.sum(axis=1)
        centroid = (mine * users[..., :2]).sum(axis=1) / np.maximum(count, 1)
        target = np.where(
            count > 0,
            np.concatenate([centroid, np.full_like(count, uav.altitude[0], dtype=float)], axis=-1),
            start[:, k],
        )
        paths.append(straight_path(scenario, start[:, k], target, uav))
    return np.stack(paths, axis=2)


def hover_path(
    scenario: Scenario,
    users: np.ndarray,
    start: np.ndarray,
    batch: np.ndarray | None = None,
    serving: np.ndarray | None = None,
) -> np.ndarray:
    """hover's path: the start (m) in every slot (``(k, T+1, 3)``, for a fleet ``(k, T+1, K, 3)``)."""
    return np.repeat(start[:, None], scenario.horizon_slots + 1, axis=1)


def training_allocator(scenario: Scenario) -> PathAllocator | None:
    """The resources a learner trains with: ARPO at the start (``None``: the environment's own) or, with
    ``resources: path``, path-aware ARPO on gh's path (known in advance; fixed layouts, where it is solved
    once, as the path of a policy still learning is not)."""
    if scenario.objective.resources != "path":
        return None
    if scenario.layout == "random":
        raise LaenetError(
            f"{scenario.name}: training with 'resources: path' needs a fixed layout (random layouts "
            "would need a path-aware ARPO solve for every new episode)"
        )
    return PathAllocator(
        scenario, lambda users, start, batch, serving=None: gh_path(scenario, users, start, serving=serving)
    )


def path_rates(scenario: Scenario, users: dict[str, np.ndarray], positions: np.ndarray) -> SlotRates:
    """Ergodic slot rates (bit/s) of UAV positions ``(k, T+1, 3)`` (m) for users ``(k, N)``: slots 0..T-1 and the
    tail; a fleet's positions ``(k, T+1, K, 3)`` give each user the path of its serving UAV (``users["serving"]``)."""
    channel = ChannelParams.from_config(scenario.channel)
    own = (
        positions[:, :, None, :]
        if positions.ndim == 3
        else np.take_along_axis(positions, users["serving"][:, None, :, None], axis=2)
    )  # (k, T+1, N or 1, 3)
    gain = np.swapaxes(gain_at(own, users["position"][:, None], channel), 1, 2)
    horizon = scenario.horizon_slots
    return SlotRates(
        slot_gain=gain[..., :horizon],
        tail_gain=gain[..., horizon],
        bandwidth=users["bandwidth_hz"],
        channel=channel,
        slot_s=scenario.slot_s,
        ergodic=True,
    )


def allocate_on_path(scenario: Scenario, users: dict[str, np.ndarray], positions: np.ndarray) -> BatchAllocation:
    """Path-aware ARPO (powers W, deadlines s) for k episodes whose UAV positions ``(k, T+1, 3)`` (m) are known in
    advance."""
    profile = scenario.profile()
    payload = profile.payload_bits(users["queries"])
    feasible = profile.feasible(users["min_accuracy"])
    return path_arpo(
        payload,
        profile.processing_time(scenario.vlm.output_tokens),
        feasible,
        users["max_power_w"],
        users["downlink_s"],
        path_rates(scenario, users, positions),
        scenario.objective.zeta,
    )


class PathAllocator:
    """The environment's allocator in ``path`` mode: path-aware ARPO on ``path_fn``'s positions."""

    def __init__(self, scenario: Scenario, path_fn: PathFn) -> None:
        self.scenario = scenario
        self.path_fn = path_fn

    def __call__(
        self, users: dict[str, np.ndarray], start: np.ndarray, seeds: np.ndarray, batch: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        fleet = {"serving": users["serving"]} if "serving" in users else {}
        positions = self.path_fn(users["position"], np.asarray(start, dtype=np.float64), batch, **fleet)
        alloc = allocate_on_path(self.scenario, users, positions)
        return alloc.resolution_index, alloc.power_w
