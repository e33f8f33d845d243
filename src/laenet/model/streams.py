"""Counter-based random numbers: every draw is a pure function of (episode seed, stream, index).

The environment draws fading, random layouts and random-policy resources from these streams instead of a
stateful generator, so episode ``i`` of an evaluation sees the same fading whatever the method, the number
of parallel environments or the device (common random numbers, docs/mdp.md#policies-and-the-evaluator), and a plain
per-episode loop can
reproduce the batched environment exactly.  The mixer is SplitMix64's finaliser on int64 tensors.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

_GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15 as int64
_MIX1 = -4658895280553007687  # 0xBF58476D1CE4E5B9
_MIX2 = -7723592293110705685  # 0x94D049BB133111EB
_STREAM = 0x632BE59BD9B4E019
_MIX1_U64, _MIX2_U64 = np.uint64(_MIX1 % (1 << 64)), np.uint64(_MIX2 % (1 << 64))

FADING, FADING_AUX, LAYOUT, RESOURCES, ACTIONS = 1, 2, 3, 4, 5
ASSOCIATION = 6  # the k-means seeding of a fleet's association (laenet.optim.association)


def _shift_right(x: torch.Tensor, bits: int) -> torch.Tensor:
    """Logical right shift of int64 (torch's ``>>`` is arithmetic)."""
    return (x >> bits).bitwise_and_((1 << (64 - bits)) - 1)


def _splitmix64_(x: Any, shift_right: Callable[[Any, int], Any], mix1: Any, mix2: Any) -> Any:
    """SplitMix64's finaliser, in place on ``x``, with the arithmetic of its library."""
    x ^= shift_right(x, 30)
    x *= mix1
    x ^= shift_right(x, 27)
    x *= mix2
    x ^= shift_right(x, 31)
    return x


def _mix_(x: torch.Tensor) -> torch.Tensor:
    """SplitMix64's finaliser, in place on the int64 tensor ``x`` (a temporary of the caller's own).

    On the CPU it runs on a uint64 numpy view of the same memory: numpy's ``>>`` of unsigned integers is the
    logical shift, so each step is one operation fewer, each at a fraction of torch's per-call cost.  The bits
    are the same (integer arithmetic modulo 2**64 either way).
    """
    if x.device.type == "cpu":
        _splitmix64_(x.numpy().view(np.uint64), _shift_right_unsigned, _MIX1_U64, _MIX2_U64)
        return x
    return _splitmix64_(x, _shift_right, _MIX1, _MIX2)


def _shift_right_unsigned(x: np.ndarray, bits: int) -> np.ndarray:
    return x >> np.uint64(bits)


def _keep_bits_(x: torch.Tensor) -> torch.Tensor:
    """The top 53 of the 64 bits, in place (a logical shift by 11)."""
    if x.device.type == "cpu":
        x.numpy().view(np.uint64).__irshift__(np.uint64(11))
        return x
    return x.bitwise_right_shift_(11).bitwise_and_((1 << 53) - 1)


def _stream_offset(stream: int) -> int:
    return (stream * _STREAM + (1 << 63)) % (1 << 64) - (1 << 63)  # wrapped to int64


def seed_keys(seed: torch.Tensor, stream_ids: tuple[int, ...]) -> torch.Tensor:
    """The mixed (seed, stream) keys, ``(len(stream_ids), *seed.shape)``: the part of a draw that depends on the
    episode only, so a caller drawing every slot of long-lived episodes (the batched environment) computes it
    once per episode and hands it to :func:`uniform_block`."""
    seed = seed.to(torch.int64)
    if len(stream_ids) == 1:
        return _mix_(seed * _GOLDEN + _stream_offset(stream_ids[0]))[None]
    offsets = torch.tensor([_stream_offset(s) for s in stream_ids], dtype=torch.int64, device=seed.device)
    return _mix_(seed[None] * _GOLDEN + offsets.view(-1, *(1,) * seed.dim()))


def _to_unit(key: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``key = seed_key + index * golden`` (a temporary, mixed in place) to its uniform: 53 bits, centred in (0, 1)."""
    bits = _keep_bits_(_mix_(key))
    return bits.to(dtype).add_(0.5).mul_(2.0**-53)


def uniform(seed: torch.Tensor, stream: int, index: torch.Tensor, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Uniform numbers in (0, 1) for integer tensors ``seed`` and ``index`` (broadcast together)."""
    return _to_unit(seed_keys(seed, (stream,))[0] + index.to(torch.int64) * _GOLDEN, dtype)


def uniform_block(
    keys: torch.Tensor, first: torch.Tensor, width: int, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """:func:`uniform` at the counters ``first + j``, ``j < width``, of the episodes whose :func:`seed_keys` (for
    some streams) are ``keys`` ``(streams, *S)``, ``first`` of shape ``S``: ``(streams, *S, width)``, all streams
    in one pass of the mixer.

    ``(first + j) * golden = first * golden + j * golden`` modulo 2**64, so the per-row part is computed on ``S``
    and only one addition and the mixer run on the whole block (the fading of all users of a slot, say).
    """
    row_key = keys + first.to(torch.int64) * _GOLDEN
    column = torch.arange(width, dtype=torch.int64, device=first.device) * _GOLDEN
    return _to_unit(row_key[..., None] + column, dtype)
