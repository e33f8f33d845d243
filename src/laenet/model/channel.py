"""Air-to-ground channel (eqs. 3-9, docs/model.md#22-channel-iii-c-channel-modeling), written once for numpy arrays
and torch tensors.

Every function takes arrays of one library (numpy or torch) and returns arrays of the same library, so ARPO
(numpy), the batched environment (torch, CPU or CUDA) and the offline planner (torch autograd) all share
this code.  Shapes broadcast: a UAV position of shape ``(..., 1, 3)`` against users ``(..., N, 3)``.
The module does not import torch (ARPO and ``laenet solve`` run without it): :func:`xp_of` recognises a tensor
through the torch that made it, and the torch-only fading draws live in :mod:`laenet.model.fading`.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from functools import lru_cache
from types import ModuleType
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np
import scipy.special

from laenet.model.scenario import Channel

if TYPE_CHECKING:
    import torch

Array = TypeVar("Array", np.ndarray, "torch.Tensor")

REFERENCE_DISTANCE_M = 500.0  # distance whose LoS gain centres the observation's channel feature
# (docs/mdp.md#trajectory-mdp-and-environment)


def xp_of(x: Any) -> ModuleType:
    """The array namespace of ``x``: ``torch`` for tensors, ``numpy`` otherwise.

    A tensor exists only once torch is imported, so torch is looked up among the loaded modules, not imported.
    """
    torch = sys.modules.get("torch")
    return torch if torch is not None and isinstance(x, torch.Tensor) else np


@dataclass(frozen=True)
class ChannelParams:
    """Channel constants in linear SI units, derived from a scenario's ``channel`` section."""

    los_a: float
    los_b: float
    exp_los: float
    exp_nlos: float
    excess_los: float  # 10**(-eta_los_db/10)
    excess_nlos: float
    beta0: float  # reference gain at d0 = 1 m, linear
    sigma2: float  # noise power, W
    fading: str  # rayleigh | rician | none
    rician_k: float  # linear K factor

    @classmethod
    def from_config(cls, ch: Channel) -> ChannelParams:
        assert ch.los_a is not None and ch.los_b is not None
        assert ch.eta_los_db is not None and ch.eta_nlos_db is not None
        return cls(
            los_a=ch.los_a,
            los_b=ch.los_b,
            exp_los=ch.pathloss_exp_los,
            exp_nlos=ch.pathloss_exp_nlos,
            excess_los=10.0 ** (-ch.eta_los_db / 10.0),
            excess_nlos=10.0 ** (-ch.eta_nlos_db / 10.0),
            beta0=10.0 ** (ch.beta0_db / 10.0),
            sigma2=10.0 ** (ch.noise_dbm / 10.0) / 1000.0,
            fading=ch.fading,
            rician_k=10.0 ** (ch.rician_k_db / 10.0),
        )

    def reference_gain_db(self) -> float:
        """LoS large-scale gain (dB) at ``REFERENCE_DISTANCE_M`` (500 m), the centre of the observation's gain
        feature."""
        return 10.0 * math.log10(self.beta0 * REFERENCE_DISTANCE_M ** (-self.exp_los) * self.excess_los)


def geometry(uav: Array, users: Array) -> tuple[Array, Array]:
    """Eq. 3: 3-D distance ``d_n`` (m) and elevation ``theta_n`` in degrees (Al-Hourani's fit uses degrees) of a
    UAV position ``uav`` (..., 1, 3) against user positions ``users`` (..., N, 3), both in m."""
    return offset_geometry(uav - users)


def offset_geometry(offset: Array) -> tuple[Array, Array]:
    """:func:`geometry` of the UAV-user offsets ``(q - w_n, z - h_n)`` (..., 3) in m: ``(distance m, elevation deg)``.

    The sums of squares are accumulated in place (``+=`` works on arrays, tensors and scalars alike), so the
    step of the batched environment makes fewer temporaries; the arithmetic is the same.
    """
    xp = xp_of(offset)
    horizontal = offset[..., 0] ** 2
    horizontal += offset[..., 1] ** 2
    horizontal = xp.sqrt(horizontal)
    vertical = offset[..., 2]
    distance = horizontal**2
    distance += vertical**2
    elevation_deg = xp.rad2deg(xp.arctan2(vertical, horizontal))
    return xp.sqrt(distance), elevation_deg


def los_probability(elevation_deg: Array, a: float, b: float) -> Array:
    """Eq. 4: ``P_LoS = 1 / (1 + a exp(-b (theta - a)))`` with the elevation theta in degrees, ``a`` (dimensionless)
    and ``b`` (1/degree) the fit's parameters; computed in place on its temporaries."""
    xp = xp_of(elevation_deg)
    exponent = elevation_deg - a
    exponent *= -b
    denominator = a * xp.exp(exponent)
    denominator += 1.0
    return xp.reciprocal(denominator)


def average_gain(distance: Array, elevation_deg: Array, p: ChannelParams) -> Array:
    """Eq. 5: LoS-averaged large-scale power gain ``beta_bar = P_LoS beta_LoS + (1 - P_LoS) beta_NLoS`` (linear,
    not dB) at ``distance`` (m) and ``elevation_deg`` (degrees).

    ``beta_NLoS`` reuses ``beta_LoS`` when both links have the same exponent and excess loss (the paper's preset),
    and a factor of 1 (0 dB excess loss) is not multiplied: the values are the same, with fewer operations.
    """
    p_los = los_probability(elevation_deg, p.los_a, p.los_b)
    beta_los = _large_scale_gain(distance, p.beta0, p.exp_los, p.excess_los)
    beta_nlos = (
        beta_los
        if (p.exp_nlos, p.excess_nlos) == (p.exp_los, p.excess_los)
        else _large_scale_gain(distance, p.beta0, p.exp_nlos, p.excess_nlos)
    )
    mean = p_los * beta_los
    mean += (1.0 - p_los) * beta_nlos
    return mean


def _large_scale_gain(distance: Array, beta0: float, exponent: float, excess: float) -> Array:
    """Eq. 5's ``beta0 d^-gamma eta`` of one link, evaluated left to right."""
    gain = beta0 * distance ** (-exponent)
    if excess != 1.0:
        gain *= excess
    return gain


def gain_at(uav: Array, users: Array, p: ChannelParams) -> Array:
    """``beta_bar_n`` (linear power gain, the mean of ``|h_n|^2``, eq. 6) for a UAV position ``uav`` (..., 1, 3)
    against every user ``users`` (..., N, 3), positions in m."""
    distance, elevation = geometry(uav, users)
    return average_gain(distance, elevation, p)


def snr(power: Array, gain: Array, sigma2: float) -> Array:
    """Eq. 8: ``SNR = P |h|^2 / sigma^2`` (linear) for a power ``power`` (W), a power gain ``gain`` (linear) and
    the noise power ``sigma2`` (W)."""
    return power * gain / sigma2


def rate(power: Array, gain: Array, bandwidth: Array, sigma2: float) -> Array:
    """Eq. 9: ``R = B log2(1 + SNR)`` in bit/s for a power ``power`` (W), an instantaneous power gain
    ``gain = |h|^2`` (linear), a band ``bandwidth`` (Hz) and the noise power ``sigma2`` (W)."""
    xp = xp_of(gain)
    return bandwidth * xp.log2(1.0 + snr(power, gain, sigma2))


@lru_cache(maxsize=8)
def _rician_nodes(k: float, order: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Hermite nodes and weights (sum 1) for the fading power of a unit-mean Rician channel."""
    t, w = np.polynomial.hermite.hermgauss(order)
    s = math.sqrt(1.0 / (k + 1.0))
    re = math.sqrt(k / (k + 1.0)) + s * t[:, None]
    im = s * t[None, :]
    return (re**2 + im**2).ravel(), (w[:, None] * w[None, :]).ravel() / math.pi


@lru_cache(maxsize=1)
def _rayleigh_autograd(torch_module: ModuleType) -> Any:
    """The autograd function ``E_g[ln(1 + s g)] = e^{1/s} E1(1/s)`` for g ~ Exp(1), with its derivative, built on
    the torch module of the tensors it is handed (so this module never imports torch)."""
    function: Any = torch_module.autograd.Function  # a base class from a module known only at run time

    class RayleighErgodic(function):
        @staticmethod
        def forward(ctx: Any, snr_mean: torch.Tensor) -> torch.Tensor:
            value = snr_mean.new_tensor(_rayleigh_ln(snr_mean.detach().cpu().double().numpy()))
            ctx.save_for_backward(snr_mean, value)
            return value

        @staticmethod
        def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
            s, value = ctx.saved_tensors
            # d/ds E[ln(1 + s g)] = E[g / (1 + s g)] = (1 - f/s) / s with f = e^{1/s}E1(1/s); for small s
            # (1/s >= 600, where the forward uses the asymptotic series) the series 1 - 2s + 6s^2 - 24s^3
            # avoids the cancellation in 1 - f/s.
            safe = torch_module.where(s > 0, s, torch_module.ones_like(s))
            exact = (1.0 - value / safe) / safe
            series = 1.0 - 2.0 * s + 6.0 * s**2 - 24.0 * s**3
            return grad * torch_module.where(s * 600.0 > 1.0, exact, series)

    return RayleighErgodic


def _rayleigh_ln(s: np.ndarray) -> np.ndarray:
    x = 1.0 / np.maximum(np.asarray(s, dtype=np.float64), 1e-300)
    small = x < 600.0
    clipped = np.minimum(x, 600.0)
    exact = np.exp(clipped) * scipy.special.exp1(clipped)
    if small.all():  # the usual case: no SNR below 1/600, the series is not needed
        return np.asarray(exact)
    asymptotic = (1.0 - 1.0 / x + 2.0 / x**2 - 6.0 / x**3) / x
    return np.where(small, exact, asymptotic)


def ergodic_spectral_efficiency(snr_mean: Array, p: ChannelParams) -> Array:
    """``E_g[log2(1 + SNR_mean g)]`` in bit/s/Hz over the fading model of ``p`` (closed form for Rayleigh) for a
    mean SNR (linear, not dB)."""
    xp = xp_of(snr_mean)
    if p.fading == "none":
        return xp.log2(1.0 + snr_mean)
    if xp is np:
        return cast(Array, _ergodic_efficiency_numpy(np.asarray(snr_mean), p))
    return cast(Array, _ergodic_efficiency_torch(cast("torch.Tensor", snr_mean), xp, p))


def _ergodic_efficiency_numpy(snr_mean: np.ndarray, p: ChannelParams) -> np.ndarray:
    if p.fading == "rayleigh":
        return _rayleigh_ln(snr_mean) / math.log(2.0)
    nodes, weights = _rician_nodes(p.rician_k)
    return (np.log2(1.0 + snr_mean[..., None] * nodes) * weights).sum(-1)


def _ergodic_efficiency_torch(snr_mean: torch.Tensor, torch_module: ModuleType, p: ChannelParams) -> torch.Tensor:
    if p.fading == "rayleigh":
        return _rayleigh_autograd(torch_module).apply(snr_mean) / math.log(2.0)
    nodes, weights = _rician_nodes(p.rician_k)  # the rule in the tensor's dtype and on its device
    return (
        torch_module.log2(1.0 + snr_mean[..., None] * snr_mean.new_tensor(nodes)) * snr_mean.new_tensor(weights)
    ).sum(-1)


def ergodic_rate(power: Array, mean_gain: Array, bandwidth: Array, p: ChannelParams) -> Array:
    """``R_bar = E_g[B log2(1 + P beta_bar g / sigma^2)]`` in bit/s for a power ``power`` (W), a mean power gain
    ``mean_gain`` (linear) and a band ``bandwidth`` (Hz), averaged over the fading of ``p``
    (docs/model.md#23-uplink-iii-c-uplink-transmission-time, unfinished users)."""
    return bandwidth * ergodic_spectral_efficiency(snr(power, mean_gain, p.sigma2), p)
