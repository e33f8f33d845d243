"""Channel, rate and latency (paper eqs. 3-11, 17-18, 22, docs/model.md#2-system-model-iii) against hand-worked numbers.

Every expected value here is computed independently of :mod:`laenet.model.channel` / :mod:`laenet.model.latency`:
with ``math`` from the formulas, by a plain slot-by-slot loop, by numerical integration or by Monte Carlo.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.special
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from properties import examples

from laenet.model.channel import (
    ChannelParams,
    average_gain,
    ergodic_rate,
    ergodic_spectral_efficiency,
    gain_at,
    geometry,
    los_probability,
    rate,
    snr,
)
from laenet.model.fading import sample_fading
from laenet.model.latency import slot_transmission, static_uplink_time, total_latency, uplink_time
from laenet.model.scenario import Channel


def params(**fields: object) -> ChannelParams:
    return ChannelParams.from_config(Channel(**fields))


# --------------------------------------------------------------------------------------------------
# Hand-worked example: UAV at (0, 0, 100), user at (100, 0, 0)
# --------------------------------------------------------------------------------------------------

UAV = np.array([0.0, 0.0, 100.0])
USER = np.array([[100.0, 0.0, 0.0]])


def test_distance_and_elevation_by_hand() -> None:
    distance, elevation = geometry(UAV[None, :], USER)
    assert distance[0] == pytest.approx(141.42135623730951, rel=1e-14)  # 100 * sqrt(2)
    assert elevation[0] == pytest.approx(45.0, rel=1e-14)  # degrees, not pi/4


def test_elevation_is_in_degrees_so_a_45_degree_link_is_line_of_sight() -> None:
    # Al-Hourani's fit with (a, b) = (4.88, 0.43) takes degrees: at 45 deg the link is LoS with
    # P = 1 / (1 + 4.88 exp(-0.43 * 40.12)) = 1 - 1.5709e-7.  Fed radians (0.785) it would be 0.034.
    _, elevation = geometry(UAV[None, :], USER)
    p_los = los_probability(elevation, 4.88, 0.43)[0]
    assert p_los == pytest.approx(1.0 / (1.0 + 4.88 * math.exp(-0.43 * (45.0 - 4.88))), rel=1e-14)
    assert p_los == pytest.approx(1.0 - 1.5709e-7, abs=1e-11)
    radians_value = 1.0 / (1.0 + 4.88 * math.exp(-0.43 * (math.pi / 4 - 4.88)))
    assert radians_value < 0.04 < 0.99 < p_los


def test_los_probability_at_a_low_angle_by_hand() -> None:
    # UAV at 10 m over a user 100 m away: theta = atan(0.1) = 5.7106 deg,
    # P_LoS = 1 / (1 + 4.88 exp(-0.43 (5.7106 - 4.88))) = 1 / (1 + 4.88 * 0.69992) = 0.22653
    distance, elevation = geometry(np.array([[0.0, 0.0, 10.0]]), USER)
    assert elevation[0] == pytest.approx(5.710593137499643, rel=1e-12)
    assert distance[0] == pytest.approx(math.sqrt(100.0**2 + 10.0**2), rel=1e-14)
    p_los = los_probability(elevation, 4.88, 0.43)[0]
    assert p_los == pytest.approx(0.22653, abs=1e-5)


def test_gain_snr_and_rate_by_hand_paper_preset() -> None:
    # paper preset: beta0 = -50 dB, exponents 2/2, no excess loss -> beta_bar = 1e-5 / d^2 = 1e-5 / 20000
    p = params()
    gain = gain_at(UAV[None, :], USER, p)[0]
    assert gain == pytest.approx(5.0e-10, rel=1e-12)
    assert p.sigma2 == pytest.approx(1e-13, rel=1e-12)  # -100 dBm
    # SNR = 0.1 W * 5e-10 / 1e-13 = 500; R = 1 MHz * log2(501) = 8.968666793 Mbit/s
    assert snr(0.1, gain, p.sigma2) == pytest.approx(500.0, rel=1e-12)
    r = rate(0.1, gain, 1.0e6, p.sigma2)
    assert r == pytest.approx(8.968666793195208e6, rel=1e-12)
    # one 384 px RGB image, 8 * 3 * 384^2 = 3 538 944 bits: T_up = D / R = 0.394590 s; with
    # T_proc = 10 / 23.8 s and T_down = 0.1 s the total is 0.914758 s
    up = static_uplink_time(3538944.0, 1.0e6, 0.1, gain, p.sigma2)
    assert up == pytest.approx(3538944.0 / 8.968666793195208e6, rel=1e-12)
    assert total_latency(up, 10.0 / 23.8, 0.1) == pytest.approx(0.394590 + 0.420168 + 0.1, abs=2e-6)


def test_average_gain_mixes_los_and_nlos_with_excess_loss() -> None:
    # suburban: eta 0.1 dB (LoS) / 21 dB (NLoS); at the low angle above P_LoS = 0.2265
    p = params(preset="suburban")
    distance, elevation = geometry(np.array([[0.0, 0.0, 10.0]]), USER)
    d = math.sqrt(10100.0)
    theta = math.degrees(math.atan2(10.0, 100.0))
    p_los = 1.0 / (1.0 + 4.88 * math.exp(-0.43 * (theta - 4.88)))
    expected = p_los * 1e-5 / d**2 * 10 ** (-0.01) + (1 - p_los) * 1e-5 / d**2 * 10 ** (-2.1)
    assert average_gain(distance, elevation, p)[0] == pytest.approx(expected, rel=1e-12)
    # different exponents: gamma_LoS = 2, gamma_NLoS = 3
    p3 = params(preset="urban", pathloss_exp_nlos=3.0)
    theta_u = 45.0
    p_los_u = 1.0 / (1.0 + 9.61 * math.exp(-0.16 * (theta_u - 9.61)))
    d_u = 100.0 * math.sqrt(2.0)
    expected_u = p_los_u * 1e-5 / d_u**2 * 10 ** (-0.1) + (1 - p_los_u) * 1e-5 / d_u**3 * 10 ** (-2.0)
    assert gain_at(UAV[None, :], USER, p3)[0] == pytest.approx(expected_u, rel=1e-12)


def test_reference_gain_is_los_gain_at_500_m() -> None:
    p = params(preset="suburban")
    assert p.reference_gain_db() == pytest.approx(-50.0 - 20.0 * math.log10(500.0) - 0.1, rel=1e-12)


# --------------------------------------------------------------------------------------------------
# numpy and torch give the same numbers
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["paper", "suburban", "highrise"])
def test_numpy_and_torch_agree(preset: str) -> None:
    rng = np.random.default_rng(3)
    uav = np.column_stack([rng.uniform(-500, 500, 64), rng.uniform(-500, 500, 64), rng.uniform(50, 300, 64)])
    users = np.column_stack([rng.uniform(-500, 500, (64, 5, 2)).reshape(-1, 2), np.zeros(320)]).reshape(64, 5, 3)
    power = rng.uniform(0.01, 0.1, (64, 5))
    band = rng.uniform(1e5, 1e7, (64, 5))
    p = params(preset=preset, pathloss_exp_nlos=2.7)
    d_np, th_np = geometry(uav[:, None, :], users)
    d_t, th_t = geometry(torch.from_numpy(uav)[:, None, :], torch.from_numpy(users))
    np.testing.assert_allclose(d_t.numpy(), d_np, rtol=1e-14)
    np.testing.assert_allclose(th_t.numpy(), th_np, rtol=1e-13)
    g_np = gain_at(uav[:, None, :], users, p)
    g_t = gain_at(torch.from_numpy(uav)[:, None, :], torch.from_numpy(users), p)
    assert isinstance(g_t, torch.Tensor) and isinstance(g_np, np.ndarray)
    np.testing.assert_allclose(g_t.numpy(), g_np, rtol=1e-13)
    r_np = rate(power, g_np, band, p.sigma2)
    r_t = rate(torch.from_numpy(power), g_t, torch.from_numpy(band), p.sigma2)
    np.testing.assert_allclose(r_t.numpy(), r_np, rtol=1e-13)
    for fading in ("rayleigh", "rician", "none"):
        pf = params(fading=fading)
        s = power * g_np / p.sigma2
        e_np = ergodic_spectral_efficiency(s, pf)
        e_t = ergodic_spectral_efficiency(torch.from_numpy(s), pf)
        np.testing.assert_allclose(e_t.numpy(), e_np, rtol=1e-12)


# --------------------------------------------------------------------------------------------------
# Uplink time with a partially used last slot (eq. 11, zero-based;
# docs/model.md#23-uplink-iii-c-uplink-transmission-time)
# --------------------------------------------------------------------------------------------------


def loop_uplink_time(
    rates: list[float], payload: float, slot_s: float, final_ergodic_rate: float
) -> tuple[float, bool, float]:
    """The slot-by-slot rule of docs/model.md#23-uplink-iii-c-uplink-transmission-time written as plainly as possible:
    (T_up, finished, bits sent)."""
    sent = 0.0
    for k, r in enumerate(rates):
        if sent + slot_s * r >= payload:
            return slot_s * k + (payload - sent) / r, True, sent
        sent += slot_s * r
    return slot_s * len(rates) + (payload - sent) / final_ergodic_rate, False, sent


def test_uplink_time_by_hand() -> None:
    # alpha = 1 s, D = 6 Mbit, rates 2, 3, 4 Mbit/s: 2 + 3 = 5 Mbit after two slots, the last 1 Mbit
    # takes 1/4 s of slot 2 -> T_up = 2.25 s
    t_up, finished = uplink_time(np.array([2e6, 3e6, 4e6]), np.array(6e6), 1.0, np.array(1.0))
    assert t_up == pytest.approx(2.25, rel=1e-15) and bool(finished)
    # alpha = 0.5 s: slots carry 1, 1.5, 2 Mbit = 4.5 < 6 -> unfinished; 1.5 Mbit left at the
    # ergodic rate 3 Mbit/s -> T_up = 0.5 * 3 + 0.5 = 2.0 s
    t_up, finished = uplink_time(np.array([2e6, 3e6, 4e6]), np.array(6e6), 0.5, np.array(3e6))
    assert t_up == pytest.approx(2.0, rel=1e-15) and not bool(finished)
    # finishing exactly at a slot boundary counts as finished in that slot
    t_up, finished = uplink_time(np.array([2e6, 4e6, 4e6]), np.array(6e6), 1.0, np.array(1.0))
    assert t_up == pytest.approx(2.0, rel=1e-15) and bool(finished)


def test_slot_transmission_partial_slot() -> None:
    bits, after, used = slot_transmission(np.array([5e6, 1e6, 0.0, 3e6]), np.array([2e6, 4e6, 4e6, 0.0]), 1.0)
    np.testing.assert_array_equal(bits, [2e6, 1e6, 0.0, 0.0])
    np.testing.assert_array_equal(after, [3e6, 0.0, 0.0, 3e6])
    np.testing.assert_allclose(used, [1.0, 0.25, 0.0, 1.0])


rate_lists = st.lists(st.one_of(st.just(0.0), st.floats(1e3, 2e7)), min_size=1, max_size=12)


@settings(max_examples=examples(300), deadline=None)
@given(
    users=st.lists(st.tuples(rate_lists, st.floats(1e4, 1e8), st.floats(1e3, 1e7)), min_size=1, max_size=5),
    slot_s=st.sampled_from([0.1, 0.5, 1.0, 1.7]),
    use_torch=st.booleans(),
)
def test_uplink_time_matches_slot_loop(
    users: list[tuple[list[float], float, float]], slot_s: float, use_torch: bool
) -> None:
    horizon = min(len(u[0]) for u in users)
    rates = np.array([u[0][:horizon] for u in users])
    payload = np.array([u[1] for u in users])
    final = np.array([u[2] for u in users])
    if use_torch:
        t_up, finished = uplink_time(
            torch.from_numpy(rates), torch.from_numpy(payload), slot_s, torch.from_numpy(final)
        )
        t_up, finished = t_up.numpy(), finished.numpy()
    else:
        t_up, finished = uplink_time(rates, payload, slot_s, final)
    for n in range(len(users)):
        expected, done, sent = loop_uplink_time(rates[n].tolist(), payload[n], slot_s, final[n])
        # T_up is continuous where the upload ends exactly on a slot boundary, the flag is not:
        # compare the flag only away from such ties
        near_tie = any(
            abs(slot_s * rates[n][:k].sum() - payload[n]) <= 1e-9 * payload[n] for k in range(1, horizon + 1)
        )
        if not near_tie:
            assert bool(finished[n]) == done
        assert t_up[n] == pytest.approx(expected, rel=1e-9)
        if done:
            assert t_up[n] <= slot_s * horizon * (1 + 1e-12)
        else:
            assert t_up[n] >= slot_s * horizon


def test_unfinished_user_uses_the_ergodic_rate_at_the_final_position() -> None:
    # 10 slots of 1 Mbit/s against 20 Mbit: 10 Mbit left at R_bar = 2.5 Mbit/s -> 10 + 4 = 14 s
    t_up, finished = uplink_time(np.full((1, 10), 1e6), np.array([20e6]), 1.0, np.array([2.5e6]))
    assert t_up[0] == pytest.approx(14.0, rel=1e-15) and not finished[0]
    # and the ergodic rate itself: none -> B log2(1 + P beta / sigma2)
    p = params(fading="none")
    assert ergodic_rate(0.1, 5e-10, 1e6, p) == pytest.approx(8.968666793195208e6, rel=1e-12)


# --------------------------------------------------------------------------------------------------
# Ergodic rate and fading
# --------------------------------------------------------------------------------------------------


def mc_spectral_efficiency(s: float, p: ChannelParams, n: int = 1_000_000, seed: int = 0) -> float:
    g = sample_fading((n,), p, torch.Generator().manual_seed(seed))
    return float(torch.log2(1.0 + s * g).mean())


@pytest.mark.parametrize("s", [0.3, 5.0, 500.0])
def test_rayleigh_closed_form_matches_integral_and_monte_carlo(s: float) -> None:
    p = params(fading="rayleigh")
    closed = float(ergodic_spectral_efficiency(np.array(s), p))
    integral, _ = scipy.integrate.quad(
        lambda g: math.log2(1.0 + s * g) * math.exp(-g), 0, math.inf, epsabs=1e-13, epsrel=1e-12
    )
    assert closed == pytest.approx(integral, rel=1e-9)
    assert closed == pytest.approx(mc_spectral_efficiency(s, p), rel=0.01)
    # and fading costs rate (Jensen): E log2(1 + s g) < log2(1 + s)
    assert closed < math.log2(1.0 + s)


@pytest.mark.parametrize(
    "k_db,quad_rtol",
    [
        (10.0, 1e-6),  # the default K: 24-point Gauss-Hermite is exact to ~1e-7 at every SNR
        (0.0, 5e-3),  # small K and high SNR: the fixed quadrature is off by up to 0.2 % (documented)
    ],
)
@pytest.mark.parametrize("s", [0.3, 5.0, 500.0])
def test_rician_quadrature_matches_integral_and_monte_carlo(k_db: float, quad_rtol: float, s: float) -> None:
    p = params(fading="rician", rician_k_db=k_db)
    k = 10 ** (k_db / 10)
    quad = float(ergodic_spectral_efficiency(np.array(s), p))

    # independent reference: the unit-mean Rician power density, a scaled non-central chi-square
    # f(g) = (K+1) exp(-K - (K+1) g) I0(2 sqrt(K (K+1) g))
    def density(g: float) -> float:
        x = 2.0 * math.sqrt(k * (k + 1.0) * g)
        return (k + 1.0) * math.exp(-k - (k + 1.0) * g + x) * scipy.special.i0e(x)

    mass, _ = scipy.integrate.quad(density, 0, 80, limit=500)
    assert mass == pytest.approx(1.0, rel=1e-10)
    integral, _ = scipy.integrate.quad(
        lambda g: math.log2(1.0 + s * g) * density(g), 0, 80, limit=500, points=[1.0 / s, 10.0 / s]
    )
    assert quad == pytest.approx(integral, rel=quad_rtol)
    assert integral == pytest.approx(mc_spectral_efficiency(s, p, seed=1), rel=0.01)
    assert quad == pytest.approx(mc_spectral_efficiency(s, p, seed=1), rel=0.01)
    assert quad < math.log2(1.0 + s)


def test_no_fading_is_plain_log() -> None:
    p = params(fading="none")
    s = np.array([0.0, 0.5, 10.0, 1e4])
    np.testing.assert_allclose(ergodic_spectral_efficiency(s, p), np.log2(1.0 + s), rtol=1e-15)
    assert float(sample_fading((5,), p, torch.Generator().manual_seed(0)).sum()) == 5.0


@pytest.mark.parametrize("s0", [1e-5, 1e-3, 0.05, 0.7, 3.0, 80.0, 1e4])
def test_rayleigh_autograd_matches_finite_difference(s0: float) -> None:
    p = params(fading="rayleigh")
    s = torch.tensor([s0], dtype=torch.float64, requires_grad=True)
    ergodic_spectral_efficiency(s, p).sum().backward()
    h = 1e-5 * s0
    plus = float(ergodic_spectral_efficiency(np.array(s0 + h), p))
    minus = float(ergodic_spectral_efficiency(np.array(s0 - h), p))
    assert s.grad is not None
    assert float(s.grad[0]) == pytest.approx((plus - minus) / (2 * h), rel=1e-6)
    # and the derivative of E log2(1 + s g) is E[g / (1 + s g)] / ln 2, by quadrature
    expected, _ = scipy.integrate.quad(lambda g: g / (1.0 + s0 * g) * math.exp(-g), 0, math.inf, epsrel=1e-12)
    assert float(s.grad[0]) == pytest.approx(expected / math.log(2.0), rel=1e-6)


def test_gradient_flows_through_the_ergodic_rate_to_positions() -> None:
    p = params(fading="rayleigh")
    uav = torch.tensor([[0.0, 0.0, 100.0]], dtype=torch.float64, requires_grad=True)
    users = torch.tensor([[300.0, 0.0, 0.0]], dtype=torch.float64)
    r = ergodic_rate(0.1, gain_at(uav, users, p), 1e6, p).sum()
    r.backward()
    assert uav.grad is not None
    # moving toward the user (+x) increases the rate, and a finite difference agrees
    h = 1e-3

    def at(x: float) -> float:
        u = torch.tensor([[x, 0.0, 100.0]], dtype=torch.float64)
        return float(ergodic_rate(0.1, gain_at(u, users, p), 1e6, p).sum())

    fd = (at(h) - at(-h)) / (2 * h)
    assert float(uav.grad[0, 0]) > 0
    assert float(uav.grad[0, 0]) == pytest.approx(fd, rel=1e-5)


@pytest.mark.parametrize(
    "fading,k_db,second_moment",
    [
        ("rayleigh", 10.0, 2.0),  # Exp(1): E g^2 = 2
        ("rician", 10.0, (2 + 4 * 10.0 + 10.0**2) / 11.0**2),  # unit-mean Rician: (2 + 4K + K^2) / (K+1)^2
        ("rician", 0.0, (2 + 4 + 1) / 4.0),
        ("none", 10.0, 1.0),
    ],
)
def test_sample_fading_moments(fading: str, k_db: float, second_moment: float) -> None:
    p = params(fading=fading, rician_k_db=k_db)
    g = sample_fading((1_000_000,), p, torch.Generator().manual_seed(11))
    assert g.dtype == torch.float64 and g.shape == (1_000_000,)
    assert bool((g >= 0).all())
    assert float(g.mean()) == pytest.approx(1.0, abs=5e-3)
    assert float((g**2).mean()) == pytest.approx(second_moment, rel=2e-2)


def test_sample_fading_is_reproducible_and_iid() -> None:
    p = params(fading="rayleigh")
    a = sample_fading((4, 1000), p, torch.Generator().manual_seed(5))
    b = sample_fading((4, 1000), p, torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    corr = np.corrcoef(a.numpy())
    assert np.abs(corr[~np.eye(4, dtype=bool)]).max() < 0.1
