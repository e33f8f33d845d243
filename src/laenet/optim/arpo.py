"""ARPO: Alternating Resolution and Power Optimisation (§IV, Algorithm 1, Proposition 1,
docs/model.md#3-arpo-iv-algorithm-1-proposition-1).

Problem P1 at a fixed UAV pose: choose a resolution ``r_n`` and a power ``P_n`` per user to minimise
``tau + zeta * sum_n P_n`` subject to ``T_n(r_n, P_n) <= tau``, ``A(r_n) >= A_n^min`` and ``P_n <= P_n^max``.

* :func:`select_resolutions`: the smallest resolution meeting each user's accuracy (the paper's B&B result
  for a monotone table).
* :func:`allocate_power`: Proposition 1 for a batch of instances at once (arrays ``(..., N)``).
* :func:`arpo`: both steps; :func:`exact_solve`: every non-dominated resolution vector with the same convex
  power solve, the certificate for ARPO and the right answer for non-monotone tables.
* :func:`generic_power_allocation`: P2 handed to scipy's SLSQP, the independent reference.
* the path-aware variant (beyond the paper) is :mod:`laenet.optim.arpo_path`.

Units everywhere: payloads D_n in bit, bandwidths B_n in Hz, gains h_n = beta_bar_n as linear power gains,
the noise power sigma^2 and powers P_n in W, latencies, deadlines tau and Gamma_n = T_proc + T_down in s,
zeta in s/W (the objective ``tau + zeta sum_n P_n`` is in s), rates in bit/s.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from laenet.errors import InfeasibleError
from laenet.model.channel import ChannelParams, gain_at
from laenet.model.latency import static_uplink_time, total_latency
from laenet.model.scenario import Scenario, UserArrays, users_to_arrays
from laenet.model.vlm import VLMProfile

LN2 = math.log(2.0)
RTOL = 1e-9
MAX_ENUMERATION = 2_000_000


@dataclass(frozen=True)
class ResourceProblem:
    """P1 at one UAV pose: per-user tables over the J resolutions, SI units (bit, s, Hz, W; gains linear)."""

    payload_bits: np.ndarray  # (N, J)  D_n(r)
    processing_s: np.ndarray  # (J,)    T_proc(r)
    feasible: np.ndarray  # (N, J)  A(r) >= A_n^min
    bandwidth_hz: np.ndarray  # (N,)
    max_power_w: np.ndarray  # (N,)
    downlink_s: np.ndarray  # (N,)
    gain: np.ndarray  # (N,)    h_n = beta_bar_n at the pose (mean fading power 1)
    sigma2: float
    profile: VLMProfile

    @classmethod
    def at_pose(
        cls, users: UserArrays, profile: VLMProfile, output_tokens: float, channel: ChannelParams, pose: np.ndarray
    ) -> ResourceProblem:
        """P1 with the gains at ``pose`` ``(3,)`` (m), or at one pose per user ``(N, 3)`` (a fleet's serving UAVs);
        ``output_tokens`` is the expected answer length (tokens)."""
        pose = np.asarray(pose, dtype=np.float64)
        return cls(
            payload_bits=profile.payload_bits(users.queries),
            processing_s=profile.processing_time(output_tokens),
            feasible=profile.feasible(users.min_accuracy),
            bandwidth_hz=users.bandwidth_hz,
            max_power_w=users.max_power_w,
            downlink_s=users.downlink_s,
            gain=gain_at(pose[None, :] if pose.ndim == 1 else pose, users.position, channel),
            sigma2=channel.sigma2,
            profile=profile,
        )

    @classmethod
    def from_scenario(
        cls, scenario: Scenario, users: tuple | None = None, pose: np.ndarray | None = None
    ) -> ResourceProblem:
        """P1 for a scenario's users (the first user set unless given) at the UAV start pose, or at ``pose``; a
        fleet needs ``pose`` ``(N, 3)``, each user's serving UAV start
        (:func:`laenet.optim.association.serving_starts`)."""
        if pose is None and scenario.num_uavs > 1:
            raise ValueError(f"{scenario.name}: a fleet's resource problem needs every user's serving UAV pose")
        chosen = users if users is not None else scenario.fixed_user_sets[0]
        return cls.at_pose(
            users_to_arrays(chosen),
            scenario.profile(),
            scenario.vlm.output_tokens,
            ChannelParams.from_config(scenario.channel),
            np.asarray(scenario.uav.start if pose is None else pose, dtype=np.float64),
        )

    @property
    def n(self) -> int:
        return int(self.gain.shape[0])

    def gamma(self, resolution: np.ndarray) -> np.ndarray:
        """``Gamma_n = T_proc(r_n) + T_down_n`` (s), the part of the latency that power cannot change, for a
        resolution vector (indices) of shape (N,)."""
        return self.processing_s[resolution] + self.downlink_s

    def payload(self, resolution: np.ndarray) -> np.ndarray:
        """``D_n(r_n)`` (bit) for a resolution vector (indices) of shape (N,)."""
        return self.payload_bits[np.arange(self.n), resolution]


@dataclass(frozen=True)
class Allocation:
    """The solution of P1 (or P2 for fixed resolutions) at one pose; arrays over the N users."""

    resolution_index: np.ndarray
    resolution_side: np.ndarray
    power_w: np.ndarray
    latency_s: np.ndarray  # T_n^total(r_n, P_n) at the pose, no fading
    tau_s: float
    objective: float
    zeta: float

    @property
    def sum_power_w(self) -> float:
        return float(self.power_w.sum())


@dataclass(frozen=True)
class PowerSolution:
    """Proposition 1 for a batch: ``tau (...,)``, ``power (..., N)``, ``objective (...,)``."""

    tau: np.ndarray
    power: np.ndarray
    objective: np.ndarray


def select_resolutions(problem: ResourceProblem) -> np.ndarray:
    """C1 with the smallest feasible resolution per user; raises InfeasibleError naming the user."""
    feasible = problem.feasible
    best = int(problem.profile.accuracy.argmax())
    for n in np.flatnonzero(~feasible.any(axis=1)):
        raise InfeasibleError(
            f"user {n}: no resolution meets the required accuracy (best on offer: "
            f"{problem.profile.accuracy[best]:.4f} at {int(problem.profile.side[best])} px)"
        )
    return feasible.argmax(axis=1)


def min_latency(
    payload: np.ndarray,
    bandwidth: np.ndarray,
    gain: np.ndarray,
    sigma2: float,
    gamma: np.ndarray,
    max_power: np.ndarray,
) -> np.ndarray:
    """``tau_min = max_n T_n(P_n^max)`` (s): the smallest achievable worst latency, shape (...,); ``payload`` D_n
    (bit), ``bandwidth`` B_n (Hz), ``gain`` h_n (linear power gain), ``sigma2`` (W), ``gamma`` Gamma_n (s),
    ``max_power`` P_n^max (W)."""
    return (static_uplink_time(payload, bandwidth, max_power, gain, sigma2) + gamma).max(axis=-1)


def power_for_deadline(
    tau: np.ndarray, payload: np.ndarray, bandwidth: np.ndarray, gain: np.ndarray, sigma2: float, gamma: np.ndarray
) -> np.ndarray:
    """``P_n(tau) = sigma^2 / h_n (2^{D_n / (B_n (tau - Gamma_n))} - 1)`` (W, eq. 31a): the least power meeting a
    deadline ``tau`` (s); ``payload`` D_n (bit), ``bandwidth`` B_n (Hz), ``gain`` h_n (linear power gain), ``sigma2``
    (W), ``gamma`` Gamma_n (s)."""
    return sigma2 / gain * np.expm1(LN2 * payload / (bandwidth * (tau[..., None] - gamma)))


def _log_marginal(
    tau: np.ndarray, a: np.ndarray, log_c: np.ndarray, gamma: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``L(tau) = ln(zeta sum_n |P_n'(tau)|)`` and ``dL/dtau``; L is convex and decreasing in tau."""
    s = tau[..., None] - gamma
    terms = log_c + LN2 * a / s - 2.0 * np.log(s)
    peak = terms.max(axis=-1, keepdims=True)
    weights = np.exp(terms - peak)
    total = weights.sum(axis=-1)
    value = peak[..., 0] + np.log(total)
    slope = (weights * (-LN2 * a / s**2 - 2.0 / s)).sum(axis=-1) / total
    return value, slope


def _single_term_root(a: np.ndarray, log_c: np.ndarray, shift: float) -> np.ndarray:
    """``s`` solving ``log_c + ln2 a / s - 2 ln s + shift = 0`` in closed form: ``s = a ln2 / (2 W(z))``
    with ``z = (a ln2 / 2) exp(-(log_c + shift) / 2)`` and W the principal Lambert function, computed
    from ``ln z`` by Newton's method on ``w + ln w = ln z`` so that huge z cannot overflow."""
    log_z = np.log(0.5 * LN2 * a) - 0.5 * (log_c + shift)
    w = np.where(log_z > 1.0, log_z - np.log(np.maximum(log_z, 1.0)), np.exp(np.minimum(log_z, 1.0)))
    for _ in range(8):
        w = w - (w + np.log(w) - log_z) / (1.0 + 1.0 / w)
    return 0.5 * LN2 * a / w


def _root_of_log_marginal(
    a: np.ndarray, log_c: np.ndarray, gamma: np.ndarray, tau_min: np.ndarray, rtol: float, max_iter: int
) -> np.ndarray:
    """``tau`` with ``L(tau) = 0`` for instances ``(B, N)`` where ``L(tau_min) > 0``.

    Each term of the log-sum-exp bounds L: ``max_n term_n <= L <= max_n term_n + ln N``, so the
    single-term roots (closed form, :func:`_single_term_root`) bracket ``tau*``.  Newton steps from the
    left end (L is convex, so they never pass the root) with bisection as the safeguard, iterating only on
    the instances not yet converged.
    """
    lo = np.maximum(tau_min, (gamma + _single_term_root(a, log_c, 0.0)).max(axis=-1))
    hi = (gamma + _single_term_root(a, log_c, math.log(a.shape[-1]))).max(axis=-1) * (1.0 + 4.0 * rtol)
    tau = lo.copy()
    value, slope = _log_marginal(tau, a, log_c, gamma)
    active = np.flatnonzero(value > 0)
    for _ in range(max_iter):
        if not active.size:
            break
        t, v, d, lo_a, hi_a = tau[active], value[active], slope[active], lo[active], hi[active]
        candidate = t - v / d
        candidate = np.where(
            np.isfinite(candidate) & (candidate > lo_a) & (candidate < hi_a), candidate, 0.5 * (lo_a + hi_a)
        )
        new_value, new_slope = _log_marginal(candidate, a[active], log_c[active], gamma[active])
        below = new_value > 0
        lo[active] = np.where(below, candidate, lo_a)
        hi[active] = np.where(below, hi_a, candidate)
        tau[active], value[active], slope[active] = candidate, new_value, new_slope
        converged = (np.abs(candidate - t) <= rtol * candidate) | (hi[active] - lo[active] <= rtol * lo[active])
        active = active[~converged]
    return tau


def allocate_power(
    payload: np.ndarray,
    bandwidth: np.ndarray,
    gain: np.ndarray,
    sigma2: float,
    gamma: np.ndarray,
    max_power: np.ndarray,
    zeta: float | np.ndarray,
    rtol: float = RTOL,
    max_iter: int = 200,
) -> PowerSolution:
    """Proposition 1 for fixed resolutions, for a batch of instances (arrays ``(..., N)``): ``payload`` D_n (bit),
    ``bandwidth`` B_n (Hz), ``gain`` h_n (linear power gain), ``sigma2`` (W), ``gamma`` Gamma_n (s),
    ``max_power`` (W), ``zeta`` (s/W); ``rtol`` is relative.

    ``zeta = 0`` gives ``P = P^max`` and ``tau = tau_min``.  Otherwise ``F(tau) = tau + zeta sum_n P_n(tau)``
    is convex on ``[tau_min, inf)`` and ``tau*`` solves ``zeta sum_n |P_n'(tau)| = 1`` (the paper's
    ``sum_n zeta / g_n = 1``), or is ``tau_min`` when the left side is already <= 1 there.  The root is
    bracketed (see :func:`_root_of_log_marginal`) and found by bisection accelerated with Newton steps on
    the log of the left side (convex, so a Newton step from the left never passes the root); steps that
    leave the bracket fall back to plain bisection.  ``P* = min(P_n(tau*), P^max)``.
    """
    payload, bandwidth, gain, gamma, max_power = np.broadcast_arrays(
        *(np.asarray(x, dtype=np.float64) for x in (payload, bandwidth, gain, gamma, max_power))
    )
    zeta_arr = np.broadcast_to(np.asarray(zeta, dtype=np.float64), payload.shape[:-1])
    tau_min = min_latency(payload, bandwidth, gain, sigma2, gamma, max_power)
    positive = zeta_arr > 0
    a = payload / bandwidth
    # the log of zeta apart: zeta * sigma2 underflows to 0 for a tiny (but positive) zeta
    log_c = np.log(np.where(positive, zeta_arr, 1.0))[..., None] + np.log(sigma2 / gain * LN2 * a)
    tau = tau_min.copy()
    value, _ = _log_marginal(tau, a, log_c, gamma)
    todo = np.flatnonzero(positive & (value > 0))
    flat = tau.reshape(-1)
    if todo.size:
        shape = (-1, a.shape[-1])
        flat[todo] = _root_of_log_marginal(
            a.reshape(shape)[todo], log_c.reshape(shape)[todo], gamma.reshape(shape)[todo], flat[todo], rtol, max_iter
        )
    tau = flat.reshape(tau_min.shape)
    tau = np.where(positive, tau, tau_min)
    power = np.where(
        positive[..., None],
        np.minimum(power_for_deadline(tau, payload, bandwidth, gain, sigma2, gamma), max_power),
        max_power,
    )
    return PowerSolution(tau=tau, power=power, objective=tau + zeta_arr * power.sum(axis=-1))


def allocate_power_single(
    payload: list[float],
    bandwidth: list[float],
    gain: list[float],
    sigma2: float,
    gamma: list[float],
    max_power: list[float],
    zeta: float,
    rtol: float = RTOL,
    max_iter: int = 200,
) -> tuple[float, list[float]]:
    """:func:`allocate_power` for one instance on Python floats (the same units): the same bracketed
    Newton-bisection; returns ``(tau s, powers W)``.

    Numpy's per-call overhead dominates for a handful of users; this path solves one instance in tens of
    microseconds and is checked against the batched one in the tests.  Returns ``(tau*, P*)``.
    """
    users = range(len(payload))
    a = [payload[n] / bandwidth[n] for n in users]
    tau_min = max(a[n] / math.log2(1.0 + max_power[n] * gain[n] / sigma2) + gamma[n] for n in users)
    if zeta <= 0:
        return tau_min, list(max_power)
    log_c = [math.log(zeta) + math.log(sigma2 / gain[n] * LN2 * a[n]) for n in users]

    def log_marginal(tau: float) -> tuple[float, float]:
        terms, slopes = [], []
        for n in users:
            s_n = tau - gamma[n]
            terms.append(log_c[n] + LN2 * a[n] / s_n - 2.0 * math.log(s_n))
            slopes.append(-LN2 * a[n] / (s_n * s_n) - 2.0 / s_n)
        peak = max(terms)
        weights = [math.exp(t - peak) for t in terms]
        total = sum(weights)
        return peak + math.log(total), sum(w * d for w, d in zip(weights, slopes)) / total

    tau, (value, slope) = tau_min, log_marginal(tau_min)
    lo, hi = tau_min, math.inf
    for _ in range(max_iter if value > 0 else 0):
        candidate = tau - value / slope
        if not lo < candidate < hi:
            candidate = 0.5 * (lo + hi) if hi < math.inf else 2.0 * tau - tau_min + 1e-3 * tau_min
        new_value, new_slope = log_marginal(candidate)
        if new_value > 0:
            lo = candidate
        else:
            hi = candidate
        converged = abs(candidate - tau) <= rtol * candidate or hi - lo <= rtol * lo
        tau, value, slope = candidate, new_value, new_slope
        if converged:
            break
    power = [min(sigma2 / gain[n] * math.expm1(LN2 * a[n] / (tau - gamma[n])), max_power[n]) for n in users]
    return tau, power


def _allocation(problem: ResourceProblem, resolution: np.ndarray, zeta: float) -> Allocation:
    payload = problem.payload(resolution)
    gamma = problem.gamma(resolution)
    tau, power_list = allocate_power_single(
        payload.tolist(),
        problem.bandwidth_hz.tolist(),
        problem.gain.tolist(),
        problem.sigma2,
        gamma.tolist(),
        problem.max_power_w.tolist(),
        zeta,
    )
    power = np.array(power_list)
    latency = total_latency(
        static_uplink_time(payload, problem.bandwidth_hz, power, problem.gain, problem.sigma2),
        problem.processing_s[resolution],
        problem.downlink_s,
    )
    return Allocation(
        resolution_index=resolution,
        resolution_side=problem.profile.side[resolution],
        power_w=power,
        latency_s=latency,
        tau_s=tau,
        objective=tau + zeta * float(power.sum()),
        zeta=float(zeta),
    )


def arpo(problem: ResourceProblem, zeta: float) -> Allocation:
    """Algorithm 1: smallest feasible resolutions, then Proposition 1 for the powers; ``zeta`` in s/W."""
    return _allocation(problem, select_resolutions(problem), zeta)


@dataclass(frozen=True)
class BatchAllocation:
    """ARPO for B instances at once: resolution indices and powers ``(B, N)``, ``tau`` ``(B,)``."""

    resolution_index: np.ndarray
    power_w: np.ndarray
    tau_s: np.ndarray
    objective: np.ndarray


def arpo_batch(
    payload_bits: np.ndarray,
    processing_s: np.ndarray,
    feasible: np.ndarray,
    bandwidth: np.ndarray,
    max_power: np.ndarray,
    downlink: np.ndarray,
    gain: np.ndarray,
    sigma2: float,
    zeta: float,
) -> BatchAllocation:
    """Algorithm 1 for a batch: tables ``(B, N, J)``, ``processing_s (J,)``, per-user arrays ``(B, N)``:
    ``payload_bits`` (bit), ``processing_s`` and ``downlink`` (s), ``bandwidth`` (Hz), ``max_power`` and ``sigma2``
    (W), ``gain`` (linear power gain), ``zeta`` (s/W).

    Every user must have a feasible resolution (checked when the scenario is loaded).
    """
    resolution = feasible.argmax(axis=-1)
    payload = np.take_along_axis(payload_bits, resolution[..., None], axis=-1)[..., 0]
    gamma = processing_s[resolution] + downlink
    sol = allocate_power(payload, bandwidth, gain, sigma2, gamma, max_power, zeta)
    return BatchAllocation(resolution_index=resolution, power_w=sol.power, tau_s=sol.tau, objective=sol.objective)


def candidate_resolutions(problem: ResourceProblem) -> list[np.ndarray]:
    """Per user, the feasible resolutions not dominated in (payload, processing time).

    The objective of P1 is non-decreasing in ``D_n`` and in ``Gamma_n``, so a resolution with no smaller
    payload and no shorter processing than another feasible one can never be needed.
    """
    select_resolutions(problem)
    keep = []
    for n in range(problem.n):
        idx = np.flatnonzero(problem.feasible[n])
        d, p = problem.payload_bits[n, idx], problem.processing_s[idx]
        dominated = [(np.any((d <= d[i]) & (p <= p[i]) & ((d < d[i]) | (p < p[i])))) for i in range(len(idx))]
        keep.append(idx[~np.array(dominated)])
    return keep


def exact_solve(problem: ResourceProblem, zeta: float) -> Allocation:
    """Global optimum of P1: every non-dominated resolution vector, each with the exact power solve; ``zeta`` in
    s/W."""
    choices = candidate_resolutions(problem)
    count = math.prod(len(c) for c in choices)
    if count > MAX_ENUMERATION:
        raise InfeasibleError(f"exact solver: {count} resolution vectors exceed the limit of {MAX_ENUMERATION}")
    vectors = np.array(list(itertools.product(*choices)), dtype=np.int64).reshape(count, problem.n)
    users = np.arange(problem.n)
    payload = problem.payload_bits[users, vectors]
    gamma = problem.processing_s[vectors] + problem.downlink_s
    sol = allocate_power(payload, problem.bandwidth_hz, problem.gain, problem.sigma2, gamma, problem.max_power_w, zeta)
    best = int(np.argmin(sol.objective))
    return _allocation(problem, vectors[best], zeta)


def generic_power_allocation(
    payload: np.ndarray,
    bandwidth: np.ndarray,
    gain: np.ndarray,
    sigma2: float,
    gamma: np.ndarray,
    max_power: np.ndarray,
    zeta: float,
) -> tuple[float, np.ndarray]:
    """P2 solved by scipy's SLSQP: the independent reference for Proposition 1; ``payload`` D_n (bit), ``bandwidth``
    B_n (Hz), ``gain`` h_n (linear power gain), ``sigma2`` (W), ``gamma`` Gamma_n (s), ``max_power`` (W),
    ``zeta`` (s/W); returns ``(tau s, powers W)``.

    Optimal powers span many orders of magnitude, so the variables are ``u_n = ln(P_n / P_n^max)`` and
    ``t = tau / tau_min``, with the objective divided by ``tau_min``.  The latency constraint ``T_n(P_n) <=
    tau`` is handed over in the equivalent relative form ``ln ln(1 + c_n P_n) + ln(tau - Gamma_n) - ln(ln2
    D_n / B_n) >= 0`` (``c_n = h_n / sigma^2``), which is concave in ``(u, t)``, so the problem stays convex.
    Objective and constraints come with analytic gradients.  ``t`` lies in ``[t_lo, 2 + zeta sum P^max /
    tau_min]`` (``F(tau) >= tau`` and ``F(tau_min) <= tau_min + zeta sum P^max``, so the upper bound is
    never active; ``t_lo < 1`` keeps ``tau > Gamma_n``).  SLSQP runs from eight starts; each answer has its
    powers lowered to the least power meeting its tau and tau raised to ``max_n T_n(P_n)``, so every
    candidate is feasible and its objective bounds the optimum from above; the best one is returned.
    Raises ``RuntimeError`` when no start ends within 1e-6 (relative) of feasible.  Returns ``(tau, P)``.
    """
    payload, bandwidth, gain, gamma, max_power = (
        np.asarray(x, dtype=np.float64) for x in (payload, bandwidth, gain, gamma, max_power)
    )
    n = payload.shape[0]
    tau0 = float(min_latency(payload, bandwidth, gain, sigma2, gamma, max_power))
    t_lo = float((gamma + 0.5 * (tau0 - gamma).min()).max()) / tau0
    t_hi = 2.0 + zeta * float(max_power.sum()) / tau0  # generous: never active, even at zeta = 0
    k = gain * max_power / sigma2  # SNR at full power
    log_need = np.log(LN2 * payload / bandwidth)
    weight = zeta * max_power / tau0

    def constraint(y: np.ndarray) -> np.ndarray:
        return np.log(np.log1p(k * np.exp(y[:n]))) + np.log(y[n] * tau0 - gamma) - log_need

    def constraint_jac(y: np.ndarray) -> np.ndarray:
        snr_now = k * np.exp(y[:n])
        jac = np.zeros((n, n + 1))
        jac[np.arange(n), np.arange(n)] = snr_now / ((1.0 + snr_now) * np.log1p(snr_now))
        jac[:, n] = tau0 / (y[n] * tau0 - gamma)
        return jac

    def solve(start: np.ndarray) -> scipy.optimize.OptimizeResult:
        return scipy.optimize.minimize(
            lambda y: y[n] + float(np.dot(weight, np.exp(y[:n]))),
            start,
            jac=lambda y: np.append(weight * np.exp(y[:n]), 1.0),
            method="SLSQP",
            bounds=[(-100.0, 0.0)] * n + [(t_lo, t_hi)],
            constraints=[{"type": "ineq", "fun": constraint, "jac": constraint_jac}],
            options={"ftol": 1e-12, "maxiter": 2000},
        )

    def finish(y: np.ndarray) -> tuple[float, np.ndarray, float]:
        """``(tau, P, relative violation)`` of an SLSQP point, polished and repaired."""
        tau = float(y[n]) * tau0
        power = np.exp(np.minimum(y[:n], 0.0)) * max_power
        # Polish: for the found tau each user needs only the least power meeting its own deadline (the
        # objective grows with every P_n): the inverse of T_n(P) = tau, P = sigma^2/h (2^{D/(B(tau-Gamma))} - 1).
        # In log variables the objective is flat for tiny powers, and SLSQP leaves such users a little slack.
        least = sigma2 / gain * np.expm1(LN2 * payload / (bandwidth * (tau - gamma)))
        power = np.minimum(power, np.where(least > 0, least, power))
        worst = float((static_uplink_time(payload, bandwidth, power, gain, sigma2) + gamma).max())
        # repair: raise tau to the worst latency, so the point is exactly feasible
        return max(tau, worst), power, (worst - tau) / tau

    # SLSQP statuses accepted when the point it stops at is feasible: 0 (converged), 8 ("positive
    # directional derivative in line search": out of precision at the optimum) and 4 ("inequality
    # constraints incompatible": the linearised subproblem is degenerate, e.g. at the corner tau = tau_min
    # with several users tied on the bottleneck, where a power bound and a latency constraint are active
    # for each).  Degenerate instances (duplicated users) can also stall SLSQP at its start, so it runs from
    # two starts, each followed by one restart from its answer (a fresh quasi-Newton matrix polishes it),
    # and the best feasible point wins.  Every returned point is feasible, so its objective bounds the
    # optimum from above.
    # With a large weight (zeta sum P^max >> tau_min) the optimum lies far out in t, where the two starts near
    # t = 1 can stall; further starts along t, each at the least powers meeting its deadline (feasible),
    # cover the whole range of t.
    def least_power_start(t: float) -> np.ndarray:
        least = sigma2 / gain * np.expm1(LN2 * payload / (bandwidth * (t * tau0 - gamma)))
        return np.append(np.clip(np.log(least / max_power), -100.0, 0.0), t)

    starts = [np.append(np.full(n, u0), t0) for u0, t0 in ((0.0, 1.01), (-0.1, 1.2))]
    starts += [least_power_start(t) for t in np.geomspace(2.0, max(t_hi / 2, 4.0), 6)]
    accepted = (0, 4, 8)
    best: tuple[float, np.ndarray] | None = None
    messages = []
    for start in starts:
        result = solve(start)
        if result.status in accepted:
            polished = solve(result.x)
            if polished.status in accepted:
                result = polished
        tau, power, violation = finish(result.x)
        messages.append(f"{result.message} (relative constraint violation {violation:.3g})")
        if result.status in accepted and violation <= 1e-6:
            if best is None or tau + zeta * power.sum() < best[0] + zeta * best[1].sum():
                best = (tau, power)
    if best is None:
        raise RuntimeError(f"SLSQP failed on P2: {'; '.join(messages)}")
    return best
