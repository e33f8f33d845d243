"""Lower bounds of the evaluated latency and objective, and the gaps reported against them.

:func:`latency_bound` is a per-episode lower bound on the evaluated latency of any trajectory and any
feasible ``(r, P)``: every user served, in every slot, with the best mean gain of any position the UAV can
have reached by then (directly above at ``h_min`` once it can be there), with that episode's own fading
draws and full power.  :func:`objective_bound` bounds ``latency + zeta sum P`` likewise.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from laenet.errors import LaenetError
from laenet.model.channel import ChannelParams, los_probability
from laenet.model.fading import episode_fading
from laenet.model.scenario import Scenario, random_layout, users_to_arrays
from laenet.optim.arpo_path import SlotRates, least_power, minimise_deadline_objective
from laenet.optim.association import session_association

GAIN_CELLS = 64  # altitude cells of the lower bound's gain envelope
BOUND_ROUNDING = 1e-12  # relative: a plan that attains the bound (full speed at the bottleneck user) stays above it


def reachable_gain_bound(
    channel: ChannelParams,
    users: np.ndarray,
    start: np.ndarray,
    elapsed_s: np.ndarray,
    max_speed_xy: float,
    max_speed_z: float,
    altitude: tuple[float, float],
    cells: int = GAIN_CELLS,
) -> np.ndarray:
    """An upper bound on ``beta_bar_n`` over every UAV position reachable from ``start`` within ``elapsed_s``.

    Users ``(..., N, 3)``, ``elapsed_s`` broadcasting against ``(..., N, S)`` (``inf``: anywhere in the
    altitude range); returns ``(..., N, S)``.  The UAV is at least ``rho_min = max(0, rho_0 - V_xy t)``
    away horizontally, at an altitude in ``[max(h_min, z_0 - V_z t), min(h_max, z_0 + V_z t)]``; the
    altitude range is cut into ``cells`` intervals ``[z_a, z_b]``, and on each the elevation is at most
    ``theta(z_b, rho_min)`` and the distance at least ``d(z_a, rho_min)``.  ``beta_bar`` is linear in
    ``P_LoS`` and both gains decrease with distance, so ``max(beta_NLoS(d_lo), P_hi beta_LoS(d_lo) +
    (1 - P_hi) beta_NLoS(d_lo))`` bounds the cell.
    """
    height = users[..., 2:]
    if np.any(height >= altitude[0]):
        raise LaenetError("lower bound: every user must lie below the lowest UAV altitude h_min")
    rho = np.maximum(
        np.linalg.norm(users[..., :2] - start[..., None, :2], axis=-1, keepdims=True) - max_speed_xy * elapsed_s, 0.0
    )
    z_lo = np.maximum(altitude[0], start[..., None, 2:] - max_speed_z * elapsed_s)
    z_hi = np.minimum(altitude[1], start[..., None, 2:] + max_speed_z * elapsed_s)
    edges = z_lo[..., None] + (z_hi - z_lo)[..., None] * np.linspace(0.0, 1.0, cells + 1)
    rho, height = rho[..., None], height[..., None]
    d_lo = np.sqrt(rho**2 + (edges[..., :-1] - height) ** 2)
    p_hi = los_probability(np.degrees(np.arctan2(edges[..., 1:] - height, rho)), channel.los_a, channel.los_b)
    los = channel.beta0 * d_lo ** (-channel.exp_los) * channel.excess_los
    nlos = channel.beta0 * d_lo ** (-channel.exp_nlos) * channel.excess_nlos
    return np.maximum(nlos, p_hi * los + (1.0 - p_hi) * nlos).max(axis=-1)


def fleet_gain_bound(
    scenario: Scenario,
    channel: ChannelParams,
    fields: dict[str, np.ndarray],
    elapsed_s: np.ndarray,
    sample_seeds: np.ndarray,
    batch: np.ndarray,
) -> np.ndarray:
    """:func:`reachable_gain_bound` ``(K, N, T+1)`` of every sample's users, each from the UAV that serves it.

    One UAV: from the scenario start.  A fleet (docs/fleets.md#fleet-k-uavs-beyond-the-paper): a first batch's
    users are associated at the fleet's starts as the environment does, and each user's envelope is its serving
    UAV's (that UAV's start, speeds and altitudes); a later batch's association depends on where the method's
    UAVs ended, so its users get the largest envelope of any UAV (from anywhere, as for one UAV)."""
    fleet = scenario.fleet
    envelopes = np.stack(
        [
            reachable_gain_bound(
                channel,
                fields["position"],
                np.asarray(uav.start, dtype=np.float64),
                elapsed_s,
                uav.max_speed_xy,
                uav.max_speed_z,
                uav.altitude,
            )
            for uav in fleet
        ]
    )  # (UAVs, K, N, T+1)
    if len(fleet) == 1:
        return envelopes[0]
    starts = np.broadcast_to(
        np.asarray([uav.start for uav in fleet], dtype=np.float64), (len(sample_seeds), len(fleet), 3)
    )
    serving = session_association(
        scenario,
        scenario.profile(),
        fields["queries"],
        fields["min_accuracy"],
        fields["position"],
        starts,
        np.asarray(sample_seeds),
    )
    own = np.take_along_axis(envelopes, serving[None, ..., None], axis=0)[0]
    return np.where((batch == 0)[:, None, None], own, envelopes.max(axis=0))


def evaluation_samples(scenario: Scenario, episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode seed and batch index of every sample of :func:`laenet.env.evaluation.evaluate_policy`, in its
    order: run i's batch b is env i's (b+1)-th episode, whose seed is ``seed + i + b * episodes``."""
    num_batches = max(len(scenario.fixed_user_sets), 1)
    run, batch = np.divmod(np.arange(episodes * num_batches), num_batches)
    return seed + run + batch * episodes, batch


@dataclasses.dataclass(frozen=True)
class BoundChannel:
    """The envelope of every evaluation sample: user fields ``(K, N)`` and :class:`SlotRates` on the best
    reachable mean gains times the sample's own fading draws (docs/beyond-the-paper.md)."""

    fields: dict[str, np.ndarray]
    rates: SlotRates


def bound_channel(scenario: Scenario, episodes: int, seed: int) -> BoundChannel:
    """The channel of :func:`latency_bound` and :func:`objective_bound` for the evaluation samples."""
    sample_seeds, batch = evaluation_samples(scenario, episodes, seed)
    if scenario.layout == "random":
        fields = random_layout(scenario, torch.as_tensor(sample_seeds))
    else:
        sets = [vars(users_to_arrays(users)) for users in scenario.fixed_user_sets]
        fields = {name: np.stack([sets[b][name] for b in batch]) for name in sets[0]}
    channel = ChannelParams.from_config(scenario.channel)
    n, horizon = fields["position"].shape[1], scenario.horizon_slots
    slots = np.arange(horizon + 1)
    elapsed = np.where(batch[:, None, None] == 0, scenario.slot_s * slots, np.inf)  # (K, 1, T+1)
    gain = fleet_gain_bound(scenario, channel, fields, elapsed, sample_seeds, batch)  # (K, N, T+1)
    index = torch.arange(horizon)[None, :] * n + torch.arange(n)[:, None]  # (N, T): slot * N + user
    seeds = torch.as_tensor(sample_seeds)[:, None, None]
    fading = episode_fading(seeds, index[None], channel).numpy()  # (K, N, T)
    return BoundChannel(
        fields=fields,
        rates=SlotRates(
            slot_gain=gain[..., :horizon] * fading,
            tail_gain=gain[..., horizon],
            bandwidth=fields["bandwidth_hz"],
            channel=channel,
            slot_s=scenario.slot_s,
            ergodic=False,
        ),
    )


Table = tuple[np.ndarray, np.ndarray, np.ndarray]  # payload (bit), processing + downlink (s), feasible (bool)


def _resolution_tables(scenario: Scenario, fields: dict[str, np.ndarray]) -> list[Table]:
    """Per resolution not dominated by a no less accurate one with no larger payload and processing time:
    ``(payload (K, N), Gamma (K, N), feasible (K, N))``; the bound's minimum over resolutions needs no other."""
    profile = scenario.profile()
    processing = profile.processing_time(scenario.vlm.output_tokens)
    feasible = profile.feasible(fields["min_accuracy"])
    acc, size = profile.accuracy, profile.payload_bytes
    tables: list[Table] = []
    for j in range(profile.num_resolutions):
        dominated = np.any(
            (acc >= acc[j])
            & (size <= size[j])
            & (processing <= processing[j])
            & ((acc > acc[j]) | (size < size[j]) | (processing < processing[j]))
        )
        if not dominated:
            tables.append((8.0 * fields["queries"] * size[j], processing[j] + fields["downlink_s"], feasible[..., j]))
    return tables


def latency_bound(scenario: Scenario, episodes: int, seed: int = 0) -> np.ndarray:
    """Per evaluation sample, a latency no trajectory and no feasible ``(r, P)`` can beat (docs/beyond-the-paper.md).

    In slot t user n's rate is at most ``B log2(1 + P^max G_n[t] g_n[t] / sigma^2)``: ``G_n[t]`` bounds the
    mean gain over the positions reachable by slot t (:func:`reachable_gain_bound`; from the scenario start,
    and from anywhere for later batches, whose start depends on the method) and ``g_n[t]`` is the episode's
    own fading draw, keyed by (episode seed, ``t N + n``) whatever the trajectory.  More rate in every slot
    never completes an upload later, so eq. 11 on these rates
    (docs/model.md#23-uplink-iii-c-uplink-transmission-time's tail with ``G_n[T]``), minimised
    over the feasible resolutions, bounds ``T_total_n``, and its max over users bounds the episode latency.
    """
    env = bound_channel(scenario, episodes, seed)
    p_max = env.fields["max_power_w"]
    best = np.full(p_max.shape, np.inf)
    for payload, gamma, feasible in _resolution_tables(scenario, env.fields):
        best = np.where(feasible, np.minimum(best, env.rates.uplink_time(p_max, payload) + gamma), best)
    return best.max(axis=1) * (1.0 - BOUND_ROUNDING)


def objective_bound(scenario: Scenario, episodes: int, seed: int = 0) -> np.ndarray:
    """Per evaluation sample, an objective ``latency + zeta sum_n P_n`` no trajectory and no feasible
    ``(r, P)`` can beat: ``min_tau [tau + zeta sum_n P_n^LB(tau)]`` (docs/beyond-the-paper.md "Objective bound").

    ``P_n^LB(tau)`` is the least power with which user n could finish by tau on :func:`bound_channel`'s
    envelope (the least over its feasible resolutions): a method with latency L and powers P has
    ``T_n(P_n) <= L`` on rates no higher than the envelope's, so ``P_n >= P_n^LB(L)``.  The minimum over tau
    is the certified lower end of :func:`laenet.optim.arpo_path.minimise_deadline_objective`.  ``zeta = 0`` gives
    :func:`latency_bound`.
    """
    zeta = scenario.objective.zeta
    latency = latency_bound(scenario, episodes, seed)
    if zeta <= 0:
        return latency
    env = bound_channel(scenario, episodes, seed)
    p_max = env.fields["max_power_w"]
    tables = _resolution_tables(scenario, env.fields)
    tau_min = latency / (1.0 - BOUND_ROUNDING)

    def power_of(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo = hi = np.full((*tau.shape, p_max.shape[-1]), np.inf)
        for payload, gamma, feasible in tables:
            lo_j, hi_j = least_power(env.rates, payload, tau[..., None] - gamma, p_max)
            lo, hi = np.where(feasible, np.minimum(lo, lo_j), lo), np.where(feasible, np.minimum(hi, hi_j), hi)
        return lo, hi

    search = minimise_deadline_objective(power_of, tau_min, tau_min * (1.0 + 1e-9) + zeta * p_max.sum(axis=-1), zeta)
    return search.bound * (1.0 - BOUND_ROUNDING)


# ------------------------------------------------------------------------------------------------ reporting
def gap_to_offline(method_latency_s: float, offline_latency_s: float) -> float:
    """How much longer a method's mean latency is than the offline plan's, as a fraction (0.1 = 10 % longer;
    negative when the method beats the open-loop plan, which closed-loop policies may)."""
    return method_latency_s / offline_latency_s - 1.0


def gap_to_bound(method_latency_s: float, bound_s: float) -> float:
    """How much longer a method's mean latency is than the lower bound, as a fraction (never negative)."""
    return method_latency_s / bound_s - 1.0
