"""ARPO (paper §IV, Algorithm 1, Proposition 1) against independent references.

References: scipy's SLSQP on P2 (:func:`laenet.optim.arpo.generic_power_allocation`), the paper's own KKT
expression ``sum_n zeta / g_n(P_n) = 1``, closed-form latencies written out with ``math``, and brute-force
enumeration of resolution vectors.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from properties import examples

from laenet.errors import InfeasibleError
from laenet.model.channel import ChannelParams
from laenet.model.scenario import Channel, load_scenario, users_to_arrays
from laenet.model.vlm import BUILTIN_PROFILES, profile_from_rows
from laenet.optim.arpo import (
    ResourceProblem,
    allocate_power,
    allocate_power_single,
    arpo,
    candidate_resolutions,
    exact_solve,
    generic_power_allocation,
    select_resolutions,
)

SIGMA2 = 1e-13


def latency(payload: float, bandwidth: float, gain: float, power: float, gamma: float) -> float:
    """T_n(P) = D / (B log2(1 + P h / sigma^2)) + Gamma, written out (eqs. 22-23)."""
    return payload / (bandwidth * math.log2(1.0 + power * gain / SIGMA2)) + gamma


def paper_g(payload: float, bandwidth: float, gain: float, power: float) -> float:
    """The paper's g_n(P_n) = |dT_n/dP_n| (the expression under Proposition 1)."""
    x = gain * power / SIGMA2
    return payload * gain / (bandwidth * SIGMA2 * (1.0 + x) * math.log(2.0) * math.log2(1.0 + x) ** 2)


# one instance of P2: N users with payload D (bits), bandwidth B, SNR at full power, P^max, Gamma
user_strategy = st.tuples(
    st.floats(1e5, 1e8),  # D_n
    st.floats(1e5, 1e7),  # B_n
    st.floats(-1.0, 6.0),  # log10 SNR at P^max
    st.floats(-2.0, 0.5),  # log10 P^max
    st.floats(0.0, 2.0),  # Gamma_n
)
# zeta in [0, 2000]; hypothesis draws the end points (zeta = 0: full power) often by itself
instances = st.tuples(st.lists(user_strategy, min_size=1, max_size=6), st.floats(0.0, 2000.0))


def unpack(users: list[tuple[float, ...]]) -> tuple[np.ndarray, ...]:
    arr = np.array(users, dtype=np.float64)
    payload, bandwidth, log_snr, log_pmax, gamma = arr.T
    max_power = 10.0**log_pmax
    gain = 10.0**log_snr * SIGMA2 / max_power
    return payload, bandwidth, gain, gamma, max_power


@settings(max_examples=examples(300), deadline=None)
@given(instances)
def test_proposition_1_matches_slsqp(instance: tuple[list[tuple[float, ...]], float]) -> None:
    users, zeta = instance
    payload, bandwidth, gain, gamma, max_power = unpack(users)
    tau, power = allocate_power_single(
        payload.tolist(), bandwidth.tolist(), gain.tolist(), SIGMA2, gamma.tolist(), max_power.tolist(), zeta
    )
    ref_tau, ref_power = generic_power_allocation(payload, bandwidth, gain, SIGMA2, gamma, max_power, zeta)
    objective = tau + zeta * sum(power)
    ref_objective = ref_tau + zeta * float(ref_power.sum())
    # ARPO's point is feasible: every latency within tau, every power within P^max
    for n in range(len(users)):
        assert 0.0 < power[n] <= max_power[n]
        assert latency(payload[n], bandwidth[n], gain[n], power[n], gamma[n]) <= tau * (1 + 1e-9)
    # SLSQP's (repaired) point is feasible too, so ARPO, the optimum, is never worse ...
    assert objective <= ref_objective * (1 + 1e-9)
    # ... and the two agree on the objective and on tau
    assert ref_objective <= objective * (1 + 1e-6)
    assert tau == pytest.approx(ref_tau, rel=1e-6)


@settings(max_examples=examples(60), deadline=None)
@given(st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_batched_allocation_equals_single(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    batch = 50
    payload = rng.uniform(1e5, 1e8, (batch, n))
    bandwidth = rng.uniform(1e5, 1e7, (batch, n))
    max_power = 10.0 ** rng.uniform(-2, 0.5, (batch, n))
    gain = 10.0 ** rng.uniform(-1, 6, (batch, n)) * SIGMA2 / max_power
    gamma = rng.uniform(0, 2, (batch, n))
    zeta = np.where(rng.random(batch) < 0.2, 0.0, rng.uniform(0, 2000, batch))
    sol = allocate_power(payload, bandwidth, gain, SIGMA2, gamma, max_power, zeta)
    assert sol.tau.shape == (batch,) and sol.power.shape == (batch, n) and sol.objective.shape == (batch,)
    for b in range(batch):
        tau, power = allocate_power_single(
            payload[b].tolist(),
            bandwidth[b].tolist(),
            gain[b].tolist(),
            SIGMA2,
            gamma[b].tolist(),
            max_power[b].tolist(),
            float(zeta[b]),
        )
        assert sol.tau[b] == pytest.approx(tau, rel=1e-8)
        np.testing.assert_allclose(sol.power[b], power, rtol=1e-6)
        assert sol.objective[b] == pytest.approx(tau + zeta[b] * sum(power), rel=1e-8)


def test_zeta_zero_gives_full_power_and_tau_min() -> None:
    payload = np.array([3e6, 2.5e7, 6e5])
    bandwidth = np.array([1e6, 2e6, 5e5])
    gain = np.array([2e-11, 5e-12, 1e-10])
    gamma = np.array([0.6, 0.52, 0.9])
    max_power = np.array([0.1, 0.2, 0.05])
    tau, power = allocate_power_single(
        payload.tolist(), bandwidth.tolist(), gain.tolist(), SIGMA2, gamma.tolist(), max_power.tolist(), 0.0
    )
    assert power == max_power.tolist()
    assert tau == pytest.approx(
        max(latency(*args) for args in zip(payload, bandwidth, gain, max_power, gamma)), rel=1e-14
    )
    sol = allocate_power(payload, bandwidth, gain, SIGMA2, gamma, max_power, 0.0)
    np.testing.assert_array_equal(sol.power, max_power)
    assert float(sol.tau) == pytest.approx(tau, rel=1e-14)


def power_slope(payload: float, bandwidth: float, gain: float, gamma: float, tau: float) -> float:
    """``|P_n'(tau)|`` of the least power meeting deadline tau, ``P_n(tau) = sigma^2/h (2^(a/s) - 1)``,
    ``a = D/B``, ``s = tau - Gamma`` (eq. 23 solved for P, eq. 31a), differentiated by hand."""
    a, s = payload / bandwidth, tau - gamma
    return SIGMA2 / gain * math.log(2.0) * 2.0 ** (a / s) * a / s**2


@settings(max_examples=examples(40), deadline=None)
@given(st.lists(user_strategy, min_size=1, max_size=6))
def test_larger_zeta_lowers_every_power_and_raises_tau(users: list[tuple[float, ...]]) -> None:
    payload, bandwidth, gain, gamma, max_power = unpack(users)
    zetas = np.concatenate([[0.0], np.geomspace(1e-3, 1e4, 40)])
    sol = allocate_power(np.broadcast_to(payload, (41, len(users))), bandwidth, gain, SIGMA2, gamma, max_power, zetas)
    assert np.all(np.diff(sol.tau) >= -1e-9 * sol.tau[1:])
    assert np.all(np.diff(sol.power, axis=0) <= 1e-9 * sol.power[1:])
    assert np.all(sol.power <= max_power)
    # F(tau) = tau + zeta sum_n P_n(tau) is convex with F'(tau_min) = 1 - zeta S, S = sum_n |P_n'(tau_min)|:
    # tau leaves tau_min (and every power drops strictly below P^max) exactly when zeta S > 1; on the
    # boundary zeta S = 1 neither claim is decided, so a band of 1e-6 around it is left out
    tau_min = sol.tau[0]
    slope = sum(power_slope(*args, tau_min) for args in zip(payload, bandwidth, gain, gamma))
    for zeta, tau, power in zip(zetas, sol.tau, sol.power):
        if zeta * slope > 1.0 + 1e-6:
            assert tau > tau_min and np.all(power < max_power)
        elif zeta * slope < 1.0 - 1e-6:
            assert tau == pytest.approx(tau_min, rel=1e-12)
            assert np.any(np.isclose(power, max_power, rtol=1e-12, atol=0.0))  # the bottleneck keeps full power


def test_paper_example_power_decreases_strictly_with_zeta() -> None:
    sc = load_scenario("dist-i").with_users(bandwidth_hz=2e6)
    problem = ResourceProblem.from_scenario(sc)
    results = [arpo(problem, z) for z in (100, 200, 400, 700, 1000)]
    taus = [r.tau_s for r in results]
    powers = np.array([r.power_w for r in results])
    assert all(a < b for a, b in zip(taus, taus[1:]))
    assert np.all(np.diff(powers, axis=0) < 0)


@settings(max_examples=examples(100), deadline=None)
@given(instances)
def test_kkt_condition_at_interior_solution(instance: tuple[list[tuple[float, ...]], float]) -> None:
    users, zeta = instance
    payload, bandwidth, gain, gamma, max_power = unpack(users)
    tau, power = allocate_power_single(
        payload.tolist(), bandwidth.tolist(), gain.tolist(), SIGMA2, gamma.tolist(), max_power.tolist(), zeta
    )
    tau_min = max(latency(*args) for args in zip(payload, bandwidth, gain, max_power, gamma))
    if zeta == 0:
        assert tau == pytest.approx(tau_min, rel=1e-14)
        return
    # the paper's condition sum_n omega_n = sum_n zeta / g_n(P_n(tau)) = 1 (omega_n = zeta / g_n)
    multipliers = sum(zeta / paper_g(payload[n], bandwidth[n], gain[n], power[n]) for n in range(len(users)))
    if tau > tau_min * (1 + 1e-9):
        assert multipliers == pytest.approx(1.0, abs=1e-6)
        # interior: every deadline is met with equality, every power below its maximum
        for n in range(len(users)):
            assert latency(payload[n], bandwidth[n], gain[n], power[n], gamma[n]) == pytest.approx(tau, rel=1e-9)
            assert power[n] < max_power[n]
    else:
        # corner: the marginal saving of power cannot pay for more latency
        assert multipliers <= 1.0 + 1e-6


def test_kkt_hand_example_one_user() -> None:
    # one user: F(tau) = tau + zeta P(tau) with P(tau) = sigma2/h (2^(a/s) - 1), s = tau - Gamma;
    # check tau* on a fine grid of F, computed here from the closed form of P(tau)
    d, b, h, gamma, pmax, zeta = 2e7, 1e6, 1e-11, 0.5, 0.1, 300.0
    tau, (power,) = allocate_power_single([d], [b], [h], SIGMA2, [gamma], [pmax], zeta)
    tau_min = latency(d, b, h, pmax, gamma)
    grid = np.linspace(tau_min, tau_min + zeta * pmax, 2_000_001)
    cost = grid + zeta * SIGMA2 / h * (2.0 ** (d / (b * (grid - gamma))) - 1.0)
    assert tau == pytest.approx(grid[np.argmin(cost)], abs=2 * (grid[1] - grid[0]))
    assert tau > tau_min
    assert power == pytest.approx(SIGMA2 / h * (2.0 ** (d / (b * (tau - gamma))) - 1.0), rel=1e-12)
    assert zeta / paper_g(d, b, h, power) == pytest.approx(1.0, abs=1e-9)


# --------------------------------------------------------------------------------------------------
# Resolutions: smallest feasible (ARPO) vs exact enumeration
# --------------------------------------------------------------------------------------------------


def test_arpo_on_dist_i_by_hand() -> None:
    sc = load_scenario("dist-i")
    alloc = arpo(ResourceProblem.from_scenario(sc), 0.0)
    # A_min 0.67 -> 1024 px (0.6711); A_min 0.60 -> 768 px (0.6436; 384 px has only 0.5963)
    assert alloc.resolution_side.tolist() == [1024, 1024, 768, 768]
    assert alloc.power_w.tolist() == [0.1] * 4
    # user 1 at (-250, 450, 0), UAV at (-500, -500, 150): d^2 = 250^2 + 950^2 + 150^2 = 987500,
    # beta = 1e-5 / d^2 (paper preset), D = 8 * 3 * 1024^2 * 2 bits, T_proc = 10 / 19.7 s, T_down = 0.1 s
    lat = []
    for (x, y), m, side, speed in [
        ((-400, 350), 2, 1024, 19.7),
        ((-250, 450), 2, 1024, 19.7),
        ((-350, -300), 1, 768, 19.9),
        ((-200, -400), 1, 768, 19.9),
    ]:
        d2 = (x + 500.0) ** 2 + (y + 500.0) ** 2 + 150.0**2
        lat.append(latency(8 * 3 * side**2 * m, 1e6, 1e-5 / d2, 0.1, 10.0 / speed + 0.1))
    np.testing.assert_allclose(alloc.latency_s, lat, rtol=1e-12)
    assert alloc.tau_s == pytest.approx(max(lat), rel=1e-12)
    assert alloc.tau_s == pytest.approx(15.0876, abs=1e-4)


@pytest.mark.parametrize("profile", sorted(BUILTIN_PROFILES))
@pytest.mark.parametrize("scenario", ["dist-i", "dist-ii", "multi-batch"])
@pytest.mark.parametrize("zeta", [0.0, 50.0, 1000.0])
def test_exact_solver_equals_arpo_on_builtin_tables(profile: str, scenario: str, zeta: float) -> None:
    sc = load_scenario(scenario).with_updates(vlm={"profile": profile, "output_tokens": 10})
    for users in sc.fixed_user_sets:
        problem = ResourceProblem.from_scenario(sc, users=users)
        a, e = arpo(problem, zeta), exact_solve(problem, zeta)
        np.testing.assert_array_equal(a.resolution_index, e.resolution_index)
        assert e.objective == pytest.approx(a.objective, rel=1e-12)


def test_exact_solver_is_exhaustive_on_builtin_tables() -> None:
    # every feasible resolution vector tried by brute force (zeta = 0: objective = max latency)
    sc = load_scenario("dist-ii")
    problem = ResourceProblem.from_scenario(sc)
    users = users_to_arrays(sc.fixed_user_sets[0])
    best = math.inf
    for vector in itertools.product(*[np.flatnonzero(problem.feasible[n]) for n in range(problem.n)]):
        tau = max(
            latency(
                problem.payload_bits[n, j],
                users.bandwidth_hz[n],
                problem.gain[n],
                users.max_power_w[n],
                problem.processing_s[j] + users.downlink_s[n],
            )
            for n, j in enumerate(vector)
        )
        best = min(best, tau)
    assert exact_solve(problem, 0.0).objective == pytest.approx(best, rel=1e-12)
    assert arpo(problem, 0.0).objective == pytest.approx(best, rel=1e-12)


def non_monotone_problem() -> ResourceProblem:
    # 512 px is the smallest side meeting A_min = 0.6 but decodes at 0.5 tokens/s (20 s for 10 tokens);
    # 768 px costs 1.77 MB more upload and 19.5 s less processing
    profile = profile_from_rows(
        [
            {"side": 384, "accuracy": 0.55, "tokens_per_s": 30.0, "payload_bytes": 3 * 384**2},
            {"side": 512, "accuracy": 0.62, "tokens_per_s": 0.5, "payload_bytes": 3 * 512**2},
            {"side": 768, "accuracy": 0.64, "tokens_per_s": 20.0, "payload_bytes": 3 * 768**2},
            {"side": 1024, "accuracy": 0.70, "tokens_per_s": 15.0, "payload_bytes": 3 * 1024**2},
        ],
        name="non-monotone",
    )
    sc = load_scenario("dist-i")
    users = users_to_arrays(sc.fixed_user_sets[0])
    users = type(users)(**{**users.__dict__, "min_accuracy": np.array([0.67, 0.6, 0.6, 0.5])})
    return ResourceProblem.at_pose(
        users, profile, 10.0, ChannelParams.from_config(Channel()), np.array([-300.0, -100.0, 150.0])
    )


@pytest.mark.parametrize("zeta", [0.0, 100.0])
def test_exact_solver_beats_arpo_on_non_monotone_table(zeta: float) -> None:
    problem = non_monotone_problem()
    a, e = arpo(problem, zeta), exact_solve(problem, zeta)
    assert a.resolution_side.tolist() == [1024, 512, 512, 384]
    assert e.resolution_side.tolist() == [1024, 768, 768, 384]
    assert e.objective < a.objective - 5.0  # ARPO waits 20 s for the slow 512 px decoder
    if zeta == 0:
        # by hand: ARPO's bottleneck is the 512 px user with 10 / 0.5 + 0.1 = 20.1 s plus its upload
        assert a.tau_s > 20.1
        assert e.tau_s == pytest.approx(max(e.latency_s), rel=1e-12)
    # the optimum over all feasible vectors, enumerated here with the batched power solve
    best = math.inf
    for vector in itertools.product(*[np.flatnonzero(problem.feasible[n]) for n in range(problem.n)]):
        v = np.array(vector)
        sol = allocate_power(
            problem.payload(v),
            problem.bandwidth_hz,
            problem.gain,
            problem.sigma2,
            problem.gamma(v),
            problem.max_power_w,
            zeta,
        )
        best = min(best, float(sol.objective))
    assert e.objective == pytest.approx(best, rel=1e-9)


def test_dominance_pruning_keeps_only_useful_resolutions() -> None:
    keep = candidate_resolutions(non_monotone_problem())
    # user 1 (A_min 0.6): 512 (small payload, slow) and 768 (fast) are incomparable; 1024 is dominated by 768
    assert [k.tolist() for k in keep] == [[3], [1, 2], [1, 2], [0]]


def test_no_feasible_resolution_names_the_user() -> None:
    problem = non_monotone_problem()
    feasible = problem.feasible.copy()
    feasible[2] = False
    bad = ResourceProblem(**{**problem.__dict__, "feasible": feasible})
    with pytest.raises(InfeasibleError, match=r"user 2: .*best on offer: 0\.7000 at 1024 px"):
        select_resolutions(bad)
    with pytest.raises(InfeasibleError, match="user 2"):
        exact_solve(bad, 0.0)
