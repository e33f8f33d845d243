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
from laenet.scenario import Scenario

ResourceChoice = Literal["start", "path"]
RESOURCE_CHOICES: tuple[ResourceChoice, ...] = ("start", "path")
# (user positions (k, N, 3), start (k, 3), batch (k,)) -> UAV positions (k, T+1, 3) of slots 0..T
PathFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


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
