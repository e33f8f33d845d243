"""Path-aware ARPO (beyond the paper, docs/beyond-the-paper.md "Path-aware ARPO"): ``(r, P)`` chosen for the per-slot
rates of a known path (:class:`SlotRates`, eq. 11), with a certified 1-D search over the deadline
(:func:`minimise_deadline_objective`); :func:`path_arpo` is the entry point, :func:`least_power` the power
that meets a deadline on a path.

Units as in :mod:`laenet.optim.arpo`: payloads in bit, bandwidths in Hz, gains linear, powers in W, times in s,
zeta in s/W.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from laenet.model.channel import ChannelParams, ergodic_rate, rate
from laenet.model.latency import delivered_bits, uplink_time
from laenet.optim.arpo import BatchAllocation

POWER_SPAN = 1e-15  # bisection on ln P over [POWER_SPAN P^max, P^max]; below it a user counts as needing ~0 W
POWER_BISECTIONS = 6  # first halvings of the power bracket, then regula falsi ...
POWER_ITERATIONS = 60  # ... until the bracket of ln P is POWER_XTOL wide
POWER_XTOL = 1e-10
DEADLINE_GRID = 48  # first grid of the deadline search, denser near tau_min
REFINE_INTERVALS = 8  # intervals refined per round (those of least lower bound) ...
REFINE_SPLIT = 4  # ... each cut into this many
REFINE_ROUNDS = 40
SEARCH_RTOL = 1e-4  # the search stops once its lower bound is within this (relative) of its best value


@dataclass(frozen=True)
class SlotRates:
    """The channel of a known path for eq. 11: slot gains ``(..., N, T)`` and the tail gain ``(..., N)``.

    ``ergodic``: slot t's rate is the ergodic rate at the mean gain ``beta_bar(q[t])`` (path-aware ARPO);
    otherwise it is ``B log2(1 + P g / sigma^2)`` at the given instantaneous gain (the objective bound).
    The tail rule of an upload unfinished at the horizon uses the ergodic rate at ``tail_gain``.
    """

    slot_gain: np.ndarray
    tail_gain: np.ndarray
    bandwidth: np.ndarray  # (..., N)
    channel: ChannelParams
    slot_s: float
    ergodic: bool

    def rates(self, power: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Slot rates ``(..., N, T)`` and tail rate ``(..., N)`` for powers ``(..., N)``."""
        p = np.asarray(power, dtype=np.float64)
        bandwidth = self.bandwidth[..., None]
        slot = (
            ergodic_rate(p[..., None], self.slot_gain, bandwidth, self.channel)
            if self.ergodic
            else rate(p[..., None], self.slot_gain, bandwidth, self.channel.sigma2)
        )
        return slot, ergodic_rate(p, self.tail_gain, self.bandwidth, self.channel)

    def uplink_time(self, power: np.ndarray, payload: np.ndarray) -> np.ndarray:
        """``T_up`` (eq. 11 and its tail rule, :func:`laenet.model.latency.uplink_time`) for powers ``(..., N)``."""
        slot, tail = self.rates(power)
        return uplink_time(slot, np.broadcast_to(payload, tail.shape), self.slot_s, tail)[0]


def least_power(
    rates: SlotRates, payload: np.ndarray, uplink_deadline: np.ndarray, max_power: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``P_n(tau)``: the least power in ``(0, P^max]`` (W) whose uplink of ``payload`` bits ends by
    ``uplink_deadline`` (s) (..., N), on the path's ``rates``; ``max_power`` in W.

    The bits sent by the deadline grow with P, so ``x = ln(P / P^max)`` is bracketed: a few bisections,
    then the Illinois variant of regula falsi on ``ln bits(x) - ln D`` (smooth in x), always keeping a
    bracket; returns ``(lo, hi)`` with ``hi`` meeting the deadline and ``lo`` not (``lo = 0`` when even
    ``POWER_SPAN P^max`` meets it), relative width ``POWER_XTOL``; both ``inf`` where ``P^max`` misses it.
    """
    deadline = np.maximum(np.asarray(uplink_deadline, dtype=np.float64), 0.0)
    shape = np.broadcast_shapes(deadline.shape, np.shape(max_power), np.shape(payload))
    p_max = np.broadcast_to(max_power, shape)
    log_need = np.log(np.broadcast_to(payload, shape))

    def excess(x: np.ndarray) -> np.ndarray:
        slot, tail = rates.rates(p_max * np.exp(x))
        return np.log(np.maximum(delivered_bits(slot, tail, deadline, rates.slot_s), 1e-300)) - log_need

    lo, hi = np.full(shape, math.log(POWER_SPAN)), np.zeros(shape)
    f_lo, f_hi = excess(lo), excess(hi)
    feasible, tiny = f_hi >= -1e-12, f_lo >= 0
    last_up = np.zeros(shape, dtype=bool)
    for i in range(POWER_ITERATIONS):
        if np.all((hi - lo <= POWER_XTOL) | ~feasible | tiny):
            break
        if i < POWER_BISECTIONS:
            x = 0.5 * (lo + hi)
        else:  # regula falsi inside the bracket, kept away from its ends
            x = lo - f_lo * (hi - lo) / np.where(f_hi > f_lo, f_hi - f_lo, 1.0)
            x = np.clip(x, lo + 1e-3 * POWER_XTOL, hi - 1e-3 * POWER_XTOL)
        f = excess(x)
        up = f >= 0
        # Illinois: when the same end moves twice running, halve the value kept at the other end
        again = (up == last_up) & (i > POWER_BISECTIONS)
        f_lo = np.where(up, np.where(again, 0.5 * f_lo, f_lo), f)
        f_hi = np.where(up, f, np.where(again, 0.5 * f_hi, f_hi))
        lo, hi, last_up = np.where(up, lo, x), np.where(up, x, hi), up
    upper = np.where(tiny, p_max * POWER_SPAN, p_max * np.exp(hi))
    lower = np.where(tiny, 0.0, p_max * np.exp(lo))
    return np.where(feasible, lower, np.inf), np.where(feasible, upper, np.inf)


@dataclass(frozen=True)
class DeadlineSearch:
    """The certified minimum of ``F(tau) = tau + zeta sum_n P_n(tau)`` for a batch ``(...,)``.

    ``tau`` attains ``objective`` with the feasible powers ``power`` (..., N); ``bound`` is a lower bound on
    ``min F`` (``bound <= objective``, within ``SEARCH_RTOL`` once converged).
    """

    tau: np.ndarray
    power: np.ndarray
    objective: np.ndarray
    bound: np.ndarray


def minimise_deadline_objective(
    power_of: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    tau_min: np.ndarray,
    tau_max: np.ndarray,
    zeta: float,
) -> DeadlineSearch:
    """Global 1-D search of ``F(tau) = tau + zeta sum_n P_n(tau)`` over ``[tau_min, tau_max]`` (s) per instance,
    ``zeta`` in s/W.

    ``power_of(tau (G, ...))`` returns the brackets ``(lo, hi)`` ``(G, ..., N)`` of every ``P_n(tau)``.
    ``F`` need not be convex (slot boundaries make kinks), but every ``P_n`` is non-increasing, so on an
    interval ``[a, b]`` ``F >= a + zeta sum_n P_n^lo(b)``: a grid gives upper values at its points and lower
    bounds on its intervals, and the intervals of least lower bound are cut finer until the least lower
    bound is within ``SEARCH_RTOL`` of the best value (branch and bound on a monotone decomposition).
    Beyond ``tau_max = F(tau_min)`` nothing can be better, as ``F(tau) >= tau``.
    """
    span = (tau_max - tau_min)[None]
    points = tau_min[None] + span * np.linspace(0.0, 1.0, DEADLINE_GRID).reshape(-1, *([1] * tau_min.ndim)) ** 2
    lo, hi = power_of(points)
    for _ in range(REFINE_ROUNDS):
        order = np.argsort(points, axis=0)
        points, lo, hi = (
            np.take_along_axis(x, order if x.ndim == order.ndim else order[..., None], axis=0) for x in (points, lo, hi)
        )
        upper = points + zeta * hi.sum(axis=-1)
        best = upper.min(axis=0)
        interval_bound = points[:-1] + zeta * lo[1:].sum(axis=-1)
        if np.all(np.minimum(interval_bound.min(axis=0), best) >= best * (1.0 - SEARCH_RTOL)):
            break
        chosen = np.argsort(interval_bound, axis=0)[:REFINE_INTERVALS]  # (K, ...)
        left = np.take_along_axis(points[:-1], chosen, axis=0)
        right = np.take_along_axis(points[1:], chosen, axis=0)
        fractions = np.linspace(0.0, 1.0, REFINE_SPLIT + 1)[1:-1].reshape(-1, *([1] * left.ndim))
        new = (left[None] + (right - left)[None] * fractions).reshape(-1, *left.shape[1:])
        new_lo, new_hi = power_of(new)
        points, lo, hi = (np.concatenate([a, b]) for a, b in ((points, new), (lo, new_lo), (hi, new_hi)))
    order = np.argsort(points, axis=0)
    points, lo, hi = (
        np.take_along_axis(x, order if x.ndim == order.ndim else order[..., None], axis=0) for x in (points, lo, hi)
    )
    upper = points + zeta * hi.sum(axis=-1)
    pick = upper.argmin(axis=0)
    objective = np.take_along_axis(upper, pick[None], axis=0)[0]
    bound = np.minimum((points[:-1] + zeta * lo[1:].sum(axis=-1)).min(axis=0), objective)
    return DeadlineSearch(
        tau=np.take_along_axis(points, pick[None], axis=0)[0],
        power=np.take_along_axis(hi, pick[None, ..., None], axis=0)[0],
        objective=objective,
        bound=bound,
    )


def path_power(
    rates: SlotRates, payload: np.ndarray, gamma: np.ndarray, max_power: np.ndarray, zeta: float
) -> DeadlineSearch:
    """Powers (W) for fixed resolutions on a known path: the minimum of ``tau + zeta sum_n P_n(tau)``, for
    ``payload`` (bit), ``gamma`` (s), ``max_power`` (W) and ``zeta`` (s/W).

    ``tau_min = max_n (T_up,n(P^max) + Gamma_n)``; ``zeta = 0`` gives ``P^max`` and ``tau_min`` (as in the
    start mode), otherwise :func:`minimise_deadline_objective` with :func:`least_power`.
    """
    tau_min = (rates.uplink_time(max_power, payload) + gamma).max(axis=-1)
    if zeta <= 0:
        return DeadlineSearch(
            tau=tau_min, power=np.broadcast_to(max_power, payload.shape).copy(), objective=tau_min, bound=tau_min
        )
    tau_max = tau_min * (1.0 + 1e-9) + zeta * np.broadcast_to(max_power, payload.shape).sum(axis=-1)

    def power_of(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return least_power(rates, payload, tau[..., None] - gamma, max_power)

    return minimise_deadline_objective(power_of, tau_min, tau_max, zeta)


def path_arpo(
    payload_bits: np.ndarray,
    processing_s: np.ndarray,
    feasible: np.ndarray,
    max_power: np.ndarray,
    downlink: np.ndarray,
    rates: SlotRates,
    zeta: float,
) -> BatchAllocation:
    """Path-aware ARPO for a batch: the smallest feasible resolutions (as at the start pose), then the
    powers of :func:`path_power` on the path's per-slot rates.  Tables ``(B, N, J)``, per user ``(B, N)``:
    ``payload_bits`` (bit), ``processing_s`` and ``downlink`` (s), ``max_power`` (W), ``zeta`` (s/W)."""
    resolution = feasible.argmax(axis=-1)
    payload = np.take_along_axis(payload_bits, resolution[..., None], axis=-1)[..., 0]
    sol = path_power(rates, payload, processing_s[resolution] + downlink, max_power, zeta)
    return BatchAllocation(
        resolution_index=resolution, power_w=sol.power, tau_s=sol.tau, objective=sol.tau + zeta * sol.power.sum(axis=-1)
    )
