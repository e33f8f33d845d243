"""Resource modes (docs/model.md "Path-aware ARPO"): how ``(r, P)`` are fixed for a session.

``start`` (the paper, default): ARPO at the UAV start pose, computed by the environment.  ``path``: path-aware
ARPO (:func:`laenet.arpo.path_arpo`) on the per-slot ergodic rates of the path the UAV will fly, known in
advance for ``gh`` and ``hover`` (deterministic, whatever the fading) and for an offline plan.
:class:`PathAllocator` is the environment's allocator for such a path.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np

from laenet.arpo import BatchAllocation, SlotRates, path_arpo
from laenet.channel import ChannelParams, gain_at
from laenet.errors import LaenetError
from laenet.scenario import Scenario

ResourceChoice = Literal["start", "path"]
RESOURCE_CHOICES: tuple[ResourceChoice, ...] = ("start", "path")
# (user positions (k, N, 3), start (k, 3), batch (k,)) -> UAV positions (k, T+1, 3) of slots 0..T
PathFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def straight_path(scenario: Scenario, start: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Positions ``(k, T+1, 3)`` of flying from ``start`` ``(k, 3)`` at full speed straight to ``target``
    (xy and z independently, the last move stopping on it) and hovering there."""
    slots = np.arange(scenario.horizon_slots + 1)[:, None]
    offset = target - start
    dist_xy = np.linalg.norm(offset[:, :2], axis=-1)[:, None, None]
    heading = offset[:, None, :2] / np.maximum(dist_xy, 1e-300)
    along = np.minimum(slots * scenario.slot_s * scenario.uav.max_speed_xy, dist_xy)
    climb = np.minimum(slots * scenario.slot_s * scenario.uav.max_speed_z, np.abs(offset[:, None, 2:])) \
        * np.sign(offset[:, None, 2:])
    return np.concatenate([start[:, None, :2] + along * heading, start[:, None, 2:] + climb], axis=-1)


def gh_path(scenario: Scenario, users: np.ndarray, start: np.ndarray, batch: np.ndarray | None = None) -> np.ndarray:
    """gh's path for users ``(k, N, 3)``: straight to their horizontal centroid at ``h_min``."""
    target = np.concatenate([users[..., :2].mean(axis=1), np.full((users.shape[0], 1), scenario.uav.altitude[0])],
                            axis=-1)
    return straight_path(scenario, start, target)


def hover_path(scenario: Scenario, users: np.ndarray, start: np.ndarray, batch: np.ndarray | None = None
               ) -> np.ndarray:
    """hover's path: the start in every slot."""
    return np.repeat(start[:, None, :], scenario.horizon_slots + 1, axis=1)


def training_allocator(scenario: Scenario) -> PathAllocator | None:
    """The resources a learner trains with: ARPO at the start (``None``: the environment's own) or, with
    ``resources: path``, path-aware ARPO on gh's path (known in advance; fixed layouts, where it is solved
    once, as the path of a policy still learning is not)."""
    if scenario.objective.resources != "path":
        return None
    if scenario.layout == "random":
        raise LaenetError(f"{scenario.name}: training with 'resources: path' needs a fixed layout (random layouts "
                          "would need a path-aware ARPO solve for every new episode)")
    return PathAllocator(scenario, lambda users, start, batch: gh_path(scenario, users, start))


def path_rates(scenario: Scenario, users: dict[str, np.ndarray], positions: np.ndarray) -> SlotRates:
    """Ergodic slot rates of UAV positions ``(k, T+1, 3)`` for users ``(k, N)``: slots 0..T-1 and the tail."""
    channel = ChannelParams.from_config(scenario.channel)
    gain = np.swapaxes(gain_at(positions[:, :, None, :], users["position"][:, None], channel), 1, 2)
    horizon = scenario.horizon_slots
    return SlotRates(slot_gain=gain[..., :horizon], tail_gain=gain[..., horizon], bandwidth=users["bandwidth_hz"],
                     channel=channel, slot_s=scenario.slot_s, ergodic=True)


def allocate_on_path(scenario: Scenario, users: dict[str, np.ndarray], positions: np.ndarray) -> BatchAllocation:
    """Path-aware ARPO for k episodes whose UAV positions ``(k, T+1, 3)`` are known in advance."""
    profile = scenario.profile()
    payload = 8.0 * users["queries"][..., None] * profile.payload_bytes
    feasible = profile.accuracy >= users["min_accuracy"][..., None] - 1e-12
    return path_arpo(payload, profile.processing_time(scenario.vlm.output_tokens), feasible, users["max_power_w"],
                     users["downlink_s"], path_rates(scenario, users, positions), scenario.objective.zeta)


class PathAllocator:
    """The environment's allocator in ``path`` mode: path-aware ARPO on ``path_fn``'s positions."""

    def __init__(self, scenario: Scenario, path_fn: PathFn) -> None:
        self.scenario = scenario
        self.path_fn = path_fn

    def __call__(self, users: dict[str, np.ndarray], start: np.ndarray, seeds: np.ndarray, batch: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        positions = self.path_fn(users["position"], np.asarray(start, dtype=np.float64), batch)
        alloc = allocate_on_path(self.scenario, users, positions)
        return alloc.resolution_index, alloc.power_w
