"""Latency of every user: uplink with a partially used last slot, VLM processing, downlink (eqs. 10-11, 18, 22).

Like :mod:`laenet.model.channel`, each function works on numpy arrays and torch tensors alike.  The batched
environment calls :func:`slot_transmission` once per slot; :func:`uplink_time` runs the same rule over a
whole rate sequence and is the reference the tests compare with a slot-by-slot loop.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, TypeVar

import numpy as np

from laenet.model.channel import rate, xp_of

if TYPE_CHECKING:
    import torch

Array = TypeVar("Array", np.ndarray, "torch.Tensor")


def slot_transmission(backlog: Array, rate: Array, slot_s: float) -> tuple[Array, Array, Array]:
    """One slot of uplink: ``bits = min(d_n[t], alpha R_n[t])`` for a ``backlog`` d_n[t] (bit), a ``rate``
    R_n[t] (bit/s) and the slot length ``slot_s`` alpha (s) (docs/model.md#23-uplink-iii-c-uplink-transmission-time).

    Returns ``(bits_sent, backlog_after, time_used)`` where ``time_used`` is the part of the slot the user
    spends transmitting: ``alpha`` while data remain after the slot, ``d_n[t] / R_n[t]`` in the slot that
    completes the upload (the partial last slot of eq. 11), and 0 once finished.  Backlogs are bits, so
    ``>= 0``: a user done in this slot has ``backlog_after = backlog - backlog = 0`` exactly, and one that sends
    nothing at rate 0 has ``backlog = 0`` and uses ``0 / 1 = 0`` s.
    """
    xp = xp_of(backlog)
    capacity = slot_s * rate
    bits_sent = xp.minimum(backlog, capacity)
    done_now = backlog <= capacity
    partial = backlog / xp.where(rate > 0, rate, 1.0)
    return bits_sent, backlog - bits_sent, xp.where(done_now, partial, slot_s)


def unfinished_uplink_time(backlog: Array, ergodic_rate: Array, horizon_slots: int, slot_s: float) -> Array:
    """docs/model.md#23-uplink-iii-c-uplink-transmission-time: a user still uploading at the horizon gets ``alpha T +
    d_n[T] / R_bar_n`` seconds, for its ``backlog`` d_n[T] (bit), its ``ergodic_rate`` R_bar_n (bit/s) at the final
    position, ``horizon_slots`` T slots of ``slot_s`` alpha (s)."""
    return slot_s * horizon_slots + backlog / ergodic_rate


def uplink_time(rates: Array, payload: Array, slot_s: float, final_ergodic_rate: Array) -> tuple[Array, Array]:
    """Eq. 11 (zero-based) over a rate sequence ``rates[..., t]`` (bit/s), t = 0 .. T-1, for a ``payload`` D_n
    (bit), slots of ``slot_s`` alpha (s) and the ``final_ergodic_rate`` (bit/s) of the unfinished.

    ``T_up = alpha k + (D_n - sum_{tau<k} alpha R_n[tau]) / R_n[k]`` with k the first slot where the
    cumulative bits reach ``D_n``; users not done by the horizon follow :func:`unfinished_uplink_time`.
    Returns ``(T_up, finished)``, ``T_up`` in seconds.
    """
    xp = xp_of(rates)
    horizon = rates.shape[-1]
    backlog = payload + 0.0 * rates[..., 0]
    elapsed = xp.zeros_like(backlog)
    for t in range(horizon):
        _, backlog, used = slot_transmission(backlog, rates[..., t], slot_s)
        elapsed = elapsed + used
    finished = backlog <= 0
    tail = unfinished_uplink_time(backlog, final_ergodic_rate, horizon, slot_s)
    return xp.where(finished, elapsed, tail), finished


def delivered_bits(rates: Array, tail_rate: Array, elapsed_s: Array, slot_s: float) -> Array:
    """Bits sent in the first ``elapsed_s`` seconds at rates ``rates[..., t]`` (bit/s; then ``tail_rate`` past the
    horizon), slots of ``slot_s`` (s):
    ``sum_t clip(elapsed - alpha t, 0, alpha) R[t] + max(elapsed - alpha T, 0) R_tail``.

    The inverse view of :func:`uplink_time`: an upload of ``D`` bits ends by ``elapsed_s`` exactly when this is
    at least ``D`` (the rates being positive); path-aware ARPO searches powers with it.
    """
    xp = xp_of(rates)
    horizon = rates.shape[-1]
    start = slot_s * xp.arange(horizon)
    weight = xp.clip(elapsed_s[..., None] - start, 0.0, slot_s)
    tail = xp.clip(elapsed_s - slot_s * horizon, 0.0, None)
    return (weight * rates).sum(-1) + tail * tail_rate


def static_uplink_time(payload: Array, bandwidth: Array, power: Array, gain: Array, sigma2: float) -> Array:
    """Eq. 22: ``D_n / (B_n log2(1 + P_n |h_n|^2 / sigma^2))`` in seconds for a channel held constant: ``payload``
    (bit), ``bandwidth`` (Hz), ``power`` (W), ``gain`` (linear power gain), ``sigma2`` (noise power, W)."""
    return payload / rate(power, gain, bandwidth, sigma2)


def total_latency(uplink: Array, processing: Array, downlink: Array) -> Array:
    """Eq. 18: ``T_total = T_up + T_proc + T_down``, all in seconds."""
    return uplink + processing + downlink
