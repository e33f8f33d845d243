"""Counter-based random numbers: every draw is a pure function of (episode seed, stream, index).

The environment draws fading, random layouts and random-policy resources from these streams instead of a
stateful generator, so episode ``i`` of an evaluation sees the same fading whatever the method, the number
of parallel environments or the device (common random numbers, docs/model.md#policies-and-the-evaluator), and a plain
per-episode loop can
reproduce the batched environment exactly.  The mixer is SplitMix64's finaliser on int64 tensors.
"""

from __future__ import annotations

import torch

_GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15 as int64
_MIX1 = -4658895280553007687  # 0xBF58476D1CE4E5B9
_MIX2 = -7723592293110705685  # 0x94D049BB133111EB
_STREAM = 0x632BE59BD9B4E019

FADING, FADING_AUX, LAYOUT, RESOURCES, ACTIONS = 1, 2, 3, 4, 5


def _shift_right(x: torch.Tensor, bits: int) -> torch.Tensor:
    """Logical right shift of int64 (torch's ``>>`` is arithmetic)."""
    return (x >> bits).bitwise_and_((1 << (64 - bits)) - 1)


def _mix_(x: torch.Tensor) -> torch.Tensor:
    """SplitMix64's finaliser, in place on ``x`` (a temporary of the caller's own)."""
    x.bitwise_xor_(_shift_right(x, 30))
    x.mul_(_MIX1)
    x.bitwise_xor_(_shift_right(x, 27))
    x.mul_(_MIX2)
    return x.bitwise_xor_(_shift_right(x, 31))


def _stream_offset(stream: int) -> int:
    return (stream * _STREAM + (1 << 63)) % (1 << 64) - (1 << 63)  # wrapped to int64


def _uniform_from_key(seed_key: torch.Tensor, index: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The uniforms of the mixed (seed, stream) keys ``seed_key`` at the counters ``index``: 53 bits of
    ``mix(seed_key + index * golden)``, centred in (0, 1)."""
    key = _mix_(seed_key + index.to(torch.int64) * _GOLDEN)
    bits = key.bitwise_right_shift_(11).bitwise_and_((1 << 53) - 1)
    return bits.to(dtype).add_(0.5).mul_(2.0**-53)


def uniform(seed: torch.Tensor, stream: int, index: torch.Tensor, dtype: torch.dtype = torch.float64
            ) -> torch.Tensor:
    """Uniform numbers in (0, 1) for integer tensors ``seed`` and ``index`` (broadcast together)."""
    return _uniform_from_key(_mix_(seed.to(torch.int64) * _GOLDEN + _stream_offset(stream)), index, dtype)


def uniforms(seed: torch.Tensor, stream_ids: tuple[int, ...], index: torch.Tensor,
             dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """:func:`uniform` of several streams, stacked ``(len(stream_ids), *broadcast shape)`` and drawn in one pass
    of the mixer (Box-Muller's two uniforms of Rician fading, say)."""
    offsets = torch.tensor([_stream_offset(s) for s in stream_ids], dtype=torch.int64, device=seed.device)
    seed_key = seed.to(torch.int64)[None] * _GOLDEN + offsets.view(-1, *(1,) * seed.dim())
    return _uniform_from_key(_mix_(seed_key), index, dtype)
