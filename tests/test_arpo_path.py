"""Path-aware ARPO (docs/beyond-the-paper.md "Path-aware ARPO"): against Proposition 1 where the path is a point,
against a dense grid of deadlines on a moving path, the least-power brackets against eq. 11 itself, and gh's
known path against the path the environment flies."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from laenet.env.core import BatchedUAVEnv
from laenet.env.policies import GeometricHeuristicPolicy
from laenet.model.channel import ChannelParams, gain_at
from laenet.model.latency import delivered_bits, uplink_time
from laenet.model.scenario import load_scenario, users_to_arrays
from laenet.optim.arpo import ResourceProblem, allocate_power, select_resolutions
from laenet.optim.arpo_path import SEARCH_RTOL, SlotRates, least_power, path_power
from laenet.optim.resources import gh_path, path_rates

HORIZON = 50


def no_fading(name: str = "dist-i", **objective: float):
    base = load_scenario(name)
    return base.with_updates(
        channel={**base.channel.model_dump(), "fading": "none"}, objective={**base.objective.model_dump(), **objective}
    )


def static_case(scale: float, fading: str = "none"):
    scenario = no_fading()
    channel = ChannelParams.from_config(scenario.channel.model_copy(update={"fading": fading}))
    problem = ResourceProblem.from_scenario(scenario)
    res = select_resolutions(problem)
    gain = problem.gain * scale
    rates = SlotRates(np.repeat(gain[:, None], HORIZON, axis=1), gain, problem.bandwidth_hz, channel, 1.0, ergodic=True)
    return problem, rates, problem.payload(res), problem.gamma(res), gain, channel


@settings(max_examples=8, deadline=None)
@given(zeta=st.floats(1.0, 2000.0), scale=st.floats(0.05, 20.0))
def test_constant_path_is_proposition_1(zeta: float, scale: float) -> None:
    """A path that never moves and no fading: T_up = D / R in every case (tail included), so the search
    must find Proposition 1's optimum (Lambert-W bracketed root), and its certified bound lies below it."""
    problem, rates, payload, gamma, gain, channel = static_case(scale)
    found = path_power(rates, payload, gamma, problem.max_power_w, zeta)
    exact = allocate_power(payload, problem.bandwidth_hz, gain, channel.sigma2, gamma, problem.max_power_w, zeta)
    assert found.objective >= exact.objective * (1 - 1e-9)
    assert found.objective <= exact.objective * (1 + 1e-6)
    assert found.bound <= exact.objective * (1 + 1e-12)
    assert found.bound >= exact.objective * (1 - 2e-4)


@settings(max_examples=4, deadline=None)
@given(
    zeta=st.floats(5.0, 1500.0),
    fading=st.sampled_from(["none", "rayleigh"]),
    queries=st.lists(st.integers(1, 3), min_size=4, max_size=4),
)
def test_moving_path_against_dense_grid(zeta: float, fading: str, queries: list[int]) -> None:
    """On gh's path the objective is not convex in tau (slot boundaries); the search must be no worse than a
    dense grid of 3000 deadlines up to its stopping tolerance (it stops once its certified lower bound is within
    SEARCH_RTOL of its best value) and its bound no higher than the grid."""
    scenario = no_fading()
    scenario = scenario.with_updates(
        channel={**scenario.channel.model_dump(), "fading": fading},
        users=[{**u.model_dump(), "queries": q} for u, q in zip(scenario.users, queries)],
    )
    fields = {k: v[None] for k, v in vars(users_to_arrays(scenario.users)).items()}
    positions = gh_path(scenario, fields["position"], np.asarray([scenario.uav.start]))
    rates = path_rates(scenario, fields, positions)
    problem = ResourceProblem.from_scenario(scenario)
    res = select_resolutions(problem)
    payload, gamma, p_max = problem.payload(res)[None], problem.gamma(res)[None], problem.max_power_w[None]
    found = path_power(rates, payload, gamma, p_max, zeta)
    tau_min = float((rates.uplink_time(p_max, payload) + gamma).max())
    taus = np.linspace(tau_min, tau_min + zeta * float(p_max.sum()), 3_000)
    _, hi = least_power(rates, payload, taus[:, None, None] - gamma, p_max)
    grid = taus + zeta * hi.sum(axis=-1)[:, 0]
    assert found.objective[0] <= grid.min() * (1 + SEARCH_RTOL)
    assert found.bound[0] <= grid.min()
    # the returned powers meet the returned deadline on eq. 11 itself
    assert np.all(rates.uplink_time(found.power, payload) + gamma <= found.tau[:, None] * (1 + 1e-9))


@settings(max_examples=10, deadline=None)
@given(deadline=st.floats(0.5, 120.0), scale=st.floats(0.01, 10.0), fading=st.sampled_from(["none", "rayleigh"]))
def test_least_power_brackets_eq_11(deadline: float, scale: float, fading: str) -> None:
    """hi meets the deadline on :func:`uplink_time`, lo misses it, and they are 1e-9 apart (relative)."""
    problem, rates, payload, gamma, gain, channel = static_case(scale, fading)
    slots = np.linspace(0.3, 2.0, HORIZON)  # a channel that changes from slot to slot
    rates = SlotRates(gain[:, None] * slots, gain * 2.0, problem.bandwidth_hz, channel, 1.0, ergodic=True)
    lo, hi = least_power(rates, payload, np.full(payload.shape, deadline), problem.max_power_w)
    for n in range(payload.shape[0]):
        if not np.isfinite(hi[n]):
            assert rates.uplink_time(problem.max_power_w, payload)[n] > deadline
            continue
        assert rates.uplink_time(np.where(np.arange(4) == n, hi[n], 1.0), payload)[n] <= deadline * (1 + 1e-9)
        if lo[n] > 0:
            assert rates.uplink_time(np.where(np.arange(4) == n, lo[n], 1.0), payload)[n] >= deadline * (1 - 1e-9)
            assert hi[n] <= lo[n] * (1 + 1e-8)


@settings(max_examples=40, deadline=None)
@given(elapsed=st.floats(0.0, 80.0), payload=st.floats(1e3, 1e8))
def test_delivered_bits_inverts_uplink_time(elapsed: float, payload: float) -> None:
    rng = np.random.default_rng(int(payload) % 1000)
    rates = rng.uniform(1e4, 2e6, size=30)
    tail = 5e5
    t_up, _ = uplink_time(rates[None], np.array([payload]), 1.0, np.array([tail]))
    sent = delivered_bits(rates[None], np.array([tail]), np.array([elapsed]), 1.0)[0]
    if elapsed >= t_up[0] * (1 + 1e-9):
        assert sent >= payload * (1 - 1e-9)
    elif elapsed <= t_up[0] * (1 - 1e-9):
        assert sent <= payload * (1 + 1e-9)


def test_gh_path_is_the_path_gh_flies() -> None:
    scenario = load_scenario("dist-i")
    env = BatchedUAVEnv(scenario, 1, seed=0, record_trajectory=True)
    policy = GeometricHeuristicPolicy(scenario)
    obs = env.reset()
    for _ in range(12):
        obs = env.step(policy.act(obs, env)).obs
    flown = env.trajectory[0, :13].numpy()
    users = np.array([[u.position for u in scenario.users]])
    planned = gh_path(scenario, users, np.asarray([scenario.uav.start]))[0, :13]
    np.testing.assert_allclose(flown, planned, atol=1e-9)


def test_path_gains_are_the_channel_at_each_slot() -> None:
    scenario = load_scenario("dist-ii")
    fields = {k: v[None] for k, v in vars(users_to_arrays(scenario.users)).items()}
    positions = gh_path(scenario, fields["position"], np.asarray([scenario.uav.start]))
    rates = path_rates(scenario, fields, positions)
    channel = ChannelParams.from_config(scenario.channel)
    for t in (0, 3, 17):
        expected = gain_at(torch.as_tensor(positions[0, t])[None], torch.as_tensor(fields["position"][0]), channel)
        np.testing.assert_allclose(rates.slot_gain[0, :, t], expected.numpy(), rtol=1e-12)
    assert rates.slot_gain.shape == (1, 4, scenario.horizon_slots)


def test_rp_arpo_flies_rp_with_arpo_resources() -> None:
    from laenet.env.evaluation import evaluate_policy
    from laenet.rl.methods import make_policy

    scenario = load_scenario("dist-i")
    rp = evaluate_policy(scenario, make_policy("rp", scenario), episodes=4)
    walk = evaluate_policy(scenario, make_policy("rp-arpo", scenario), episodes=4)
    np.testing.assert_allclose(walk.sum_power_w, 0.4)  # zeta = 0: ARPO's full power
    assert np.all(rp.sum_power_w < 0.4)
    slots = min(len(rp.trajectory), len(walk.trajectory))
    np.testing.assert_allclose(walk.trajectory[:slots], rp.trajectory[:slots])  # the same random walk
