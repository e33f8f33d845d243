"""A candidate's reward in a process of its own: step contexts out, reward tensors back, over two pipes.

The training child never imports the candidate: its reward function is a :class:`RemoteReward`, which sends
each :class:`~laenet.model.rewards.RewardContext` to the reward child (:func:`serve_rewards`, task ``reward`` of
:mod:`laenet.design.sandbox.child`) and reads the answer back.  A message is a header ``<II`` (the lengths of a JSON
object and of the raw tensor bytes that follow), the JSON object (tensor dtypes and shapes, and the
context's numbers or the answer's component names) and the bytes.  Both sides check everything: the
trainer refuses an answer longer than :data:`MAX_META_BYTES` / :func:`max_answer_bytes`, any dtype but
the listed ones, shapes that do not add up to the bytes, and then validates the tensors as any reward's
(:func:`laenet.model.rewards.split_reward`: shape, finiteness).  Nothing is ever unpickled.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Sequence
from dataclasses import fields
from typing import Any

import numpy as np
import torch

from laenet.design.sandbox.untrusted import plain_text
from laenet.errors import LaenetError
from laenet.model.rewards import RewardContext, RewardFn, RewardOutput, split_reward

HEADER = struct.Struct("<II")
MAX_META_BYTES = 1 << 16
MAX_COMPONENTS = 32
MAX_NAME_CHARS = 64
MAX_DIMS = 4
DTYPES: dict[str, np.dtype[Any]] = {name: np.dtype(name) for name in ("float64", "float32", "int64", "bool")}
TENSOR_FIELDS = tuple(f.name for f in fields(RewardContext) if f.type in ("torch.Tensor", torch.Tensor))
NUMBER_FIELDS = tuple(f.name for f in fields(RewardContext) if f.name not in TENSOR_FIELDS)
REWARD_GONE = "the reward's process ended"


def max_answer_bytes(num_envs: int, num_uavs: int) -> int:
    """The largest answer: the rewards and :data:`MAX_COMPONENTS` components of ``(E, K)`` float64 values."""
    return (1 + MAX_COMPONENTS) * num_envs * max(1, num_uavs) * 8


def _pack(meta: dict[str, Any], tensors: Sequence[torch.Tensor]) -> bytes:
    arrays = [t.detach().cpu().numpy() for t in tensors]
    meta = {**meta, "tensors": [[str(a.dtype), list(a.shape)] for a in arrays]}
    data = b"".join(a.tobytes() for a in arrays)
    encoded = json.dumps(meta).encode("utf-8")
    return HEADER.pack(len(encoded), len(data)) + encoded + data


def _read_exactly(fd: int, size: int) -> bytes:
    chunks, left = [], size
    while left:
        chunk = os.read(fd, min(left, 1 << 20))
        if not chunk:
            raise EOFError
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _unpack(fd: int, max_data: int) -> tuple[dict[str, Any], list[torch.Tensor]]:
    """One message from ``fd``; a LaenetError for anything out of form, EOFError at the end of the pipe."""
    meta_len, data_len = HEADER.unpack(_read_exactly(fd, HEADER.size))
    if meta_len > MAX_META_BYTES or data_len > max_data:
        raise LaenetError(f"sent a message of {meta_len} + {data_len} bytes, more than its limit")
    try:
        meta = json.loads(_read_exactly(fd, meta_len).decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise LaenetError("sent a message whose header is not JSON") from None
    data = bytearray(_read_exactly(fd, data_len))  # writable, so that the tensors can share it
    specs = meta.get("tensors") if isinstance(meta, dict) else None
    if not isinstance(specs, list):
        raise LaenetError("sent a message without tensors")
    tensors, offset = [], 0
    for spec in specs:
        if not (
            isinstance(spec, list)
            and len(spec) == 2
            and spec[0] in DTYPES
            and isinstance(spec[1], list)
            and len(spec[1]) <= MAX_DIMS
            and all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= data_len for n in spec[1])
        ):
            raise LaenetError("sent a tensor of unknown dtype or shape")
        dtype, count = DTYPES[spec[0]], math.prod(spec[1])
        if offset + count * dtype.itemsize > data_len:
            raise LaenetError("sent tensors larger than its bytes")
        array = np.frombuffer(data, dtype=dtype, count=count, offset=offset).reshape(spec[1])
        tensors.append(torch.from_numpy(array))
        offset += count * dtype.itemsize
    if offset != data_len:
        raise LaenetError("sent more bytes than its tensors hold")
    return meta, tensors


# --------------------------------------------------------------------------------------- trainer side
class RemoteReward:
    """The reward function of a training whose reward runs in another process (see the module docstring)."""

    def __init__(self, contexts_fd: int, rewards_fd: int, label: str) -> None:
        self.contexts_fd = contexts_fd
        self.rewards_fd = rewards_fd
        self.__name__ = label

    def __call__(self, ctx: RewardContext) -> RewardOutput:
        numbers = {name: getattr(ctx, name) for name in NUMBER_FIELDS}
        num_envs = ctx.slot.shape[0]
        try:
            _write_all(self.contexts_fd, _pack({"numbers": numbers}, [getattr(ctx, name) for name in TENSOR_FIELDS]))
            meta, tensors = _unpack(self.rewards_fd, max_answer_bytes(num_envs, ctx.num_uavs))
        except (EOFError, BrokenPipeError):
            raise LaenetError(REWARD_GONE) from None
        except LaenetError as exc:
            raise LaenetError(f"the reward's process {exc}") from None
        error = meta.get("error")
        if error is not None:
            raise LaenetError(plain_text(error) or "the reward failed")
        names = meta.get("components")
        if not (
            isinstance(names, list)
            and len(names) == len(tensors) - 1
            and len(names) <= MAX_COMPONENTS
            and all(plain_text(n, MAX_NAME_CHARS) == n and n for n in names)
            and len(set(names)) == len(names)
        ):
            raise LaenetError("the reward's process sent an answer of unknown form")
        return tensors[0], dict(zip(names, tensors[1:]))


# ---------------------------------------------------------------------------------------- reward side
def _context(meta: dict[str, Any], tensors: list[torch.Tensor]) -> RewardContext:
    numbers = meta.get("numbers")
    if not isinstance(numbers, dict) or set(numbers) != set(NUMBER_FIELDS) or len(tensors) != len(TENSOR_FIELDS):
        raise LaenetError("a context of unknown form")
    values: dict[str, Any] = {**dict(zip(TENSOR_FIELDS, tensors)), **numbers}
    return RewardContext(**values)


def serve_rewards(reward_fn: RewardFn, contexts_fd: int, rewards_fd: int, max_context_bytes: int) -> int:
    """Answer every context that arrives on ``contexts_fd`` with ``reward_fn``'s rewards on ``rewards_fd``
    until the trainer closes it; the number of contexts answered.  A reward that fails answers its reason."""
    calls = 0
    while True:
        try:
            meta, tensors = _unpack(contexts_fd, max_context_bytes)
        except EOFError:
            return calls
        ctx = _context(meta, tensors)
        num_envs = ctx.slot.shape[0]
        try:
            rewards, components = split_reward(reward_fn(ctx), num_envs, source="reward", num_uavs=ctx.num_uavs)
            named = list(components.items())[: MAX_COMPONENTS + 1]
            if len(named) > MAX_COMPONENTS:
                raise LaenetError(f"reward returned more than {MAX_COMPONENTS} components")
            if not all(
                isinstance(name, str) and plain_text(name, MAX_NAME_CHARS) == name and name for name, _ in named
            ):
                raise LaenetError(
                    f"reward: component names must be printable strings of at most {MAX_NAME_CHARS} characters"
                )
            message = _pack(
                {"components": [name for name, _ in named]},
                [rewards.to(torch.float64), *(value.to(torch.float64) for _, value in named)],
            )
        except MemoryError:
            raise
        except Exception as exc:  # a candidate may fail in any way; its reason goes back to the trainer
            text = str(exc) if isinstance(exc, LaenetError) else f"reward raised {type(exc).__name__}: {exc}"
            message = _pack({"error": (text.splitlines() or [""])[0][:300]}, [])
        try:
            _write_all(rewards_fd, message)
        except BrokenPipeError:
            return calls
        calls += 1
