"""Small-scale fading draws for torch (docs/model.md#22-channel-iii-c-channel-modeling): the fading power
``g = |h_hat|^2`` of eq. 6 that multiplies :func:`laenet.model.channel.gain_at`'s mean gain.

The formulas shared with numpy (gain, rate, ergodic rate) live in :mod:`laenet.model.channel`; this module holds
only what draws random numbers from torch streams or generators, so that ARPO and ``laenet solve`` run
without importing torch.
"""

from __future__ import annotations

import math

import torch

from laenet.model import streams
from laenet.model.channel import ChannelParams


def fading_from_uniforms(u1: torch.Tensor, u2: torch.Tensor, p: ChannelParams) -> torch.Tensor:
    """Small-scale fading power ``g = |h_hat|^2`` (mean 1) from two independent U(0, 1) tensors.

    rayleigh: ``g = -ln u1 ~ Exp(1)``; rician with factor K: ``|sqrt(K/(K+1)) + w|^2`` with
    ``w ~ CN(0, 1/(K+1))`` by Box-Muller; none: ``g = 1``.
    """
    if p.fading == "none":
        return torch.ones_like(u1)
    if p.fading == "rayleigh":
        return torch.log(u1).neg_()
    radius = torch.log(u1).neg_().div_(p.rician_k + 1.0).sqrt_()
    angle = 2.0 * math.pi * u2
    in_phase = radius * torch.cos(angle)
    in_phase += math.sqrt(p.rician_k / (p.rician_k + 1.0))
    quadrature = angle.sin_().mul_(radius)
    return in_phase.square_().add_(quadrature.square_())


def episode_fading(
    seed: torch.Tensor, key: torch.Tensor, p: ChannelParams, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """Fading power (linear, mean 1) of the episodes ``seed`` at ``key = t * N + n`` (slot t, user n), from the
    counter-based streams: the same numbers for every method, batch size and device (common random numbers,
    docs/mdp.md#policies-and-the-evaluator)."""
    if p.fading == "none":
        return torch.ones(torch.broadcast_shapes(seed.shape, key.shape), dtype=dtype, device=key.device)
    u1 = streams.uniform(seed, streams.FADING, key, dtype)
    u2 = streams.uniform(seed, streams.FADING_AUX, key, dtype) if p.fading == "rician" else u1
    return fading_from_uniforms(u1, u2, p)


_FADING_STREAMS = {"none": (), "rayleigh": (streams.FADING,), "rician": (streams.FADING, streams.FADING_AUX)}


def fading_keys(seed: torch.Tensor, p: ChannelParams) -> torch.Tensor:
    """The per-episode part of the fading streams of the episodes ``seed`` (R,): :func:`laenet.model.streams.seed_keys`
    ``(streams, R)`` of the streams the fading model draws from (none without fading, two for Rician)."""
    return streams.seed_keys(seed, _FADING_STREAMS[p.fading])


def slot_fading(
    keys: torch.Tensor, slot: torch.Tensor, num_users: int, p: ChannelParams, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """:func:`episode_fading` at their slots ``slot`` (R,) of the episodes whose :func:`fading_keys` are ``keys``,
    all ``num_users`` users: ``(R, num_users)`` at the keys ``slot * N + n``, drawn as one block of the streams
    (Rician's two uniforms together)."""
    if p.fading == "none":
        return torch.ones(*slot.shape, num_users, dtype=dtype, device=slot.device)
    u = streams.uniform_block(keys, slot * num_users, num_users, dtype)
    return fading_from_uniforms(u[0], u[-1], p)


def sample_fading(
    shape: tuple[int, ...],
    p: ChannelParams,
    generator: torch.Generator,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """i.i.d. fading powers (linear, mean 1) of the given shape drawn from a torch generator (see
    :func:`fading_from_uniforms`)."""
    u = torch.rand((2, *shape), device=device, dtype=dtype, generator=generator).clamp_min(1e-300)
    return fading_from_uniforms(u[0], u[1], p)
