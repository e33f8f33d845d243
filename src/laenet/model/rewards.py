"""Reward API of the trajectory MDP (docs/llara.md#rewards-v-c-eq-44) and the built-in rewards.

A reward is ``def reward(ctx: RewardContext) -> Tensor | tuple[Tensor, dict[str, Tensor]]``: it receives a
batched step context and returns rewards of shape ``(E,)``, optionally with named components of shape
``(E,)`` that training logs (mean per episode).  The context is public API: user and LLM-written rewards are
written against it.  Bits are converted to Mbit and distances stay in metres in the built-ins.
"""

from __future__ import annotations

import hashlib
import math
import re
import types
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from laenet.errors import LaenetError, did_you_mean
from laenet.files import read_text_file

Components = dict[str, torch.Tensor]
RewardOutput = torch.Tensor | tuple[torch.Tensor, Components]
RewardFn = Callable[["RewardContext"], RewardOutput]

MBIT = 1.0e6
NO_TENSOR = torch.empty(0)  # default of the fleet fields; replaced by their single-UAV values on construction


@dataclass(frozen=True)
class RewardContext:
    """One slot of E parallel episodes with N users, torch tensors with a leading env dimension, SI units.

    A fleet of K > 1 UAVs (docs/fleets.md#fleet-k-uavs-beyond-the-paper) gives ``uav_before`` / ``uav_after``
    a UAV axis, ``(E, K, 3)``; ``fleet_before`` / ``fleet_after`` are ``(E, K, 3)`` for every K.  The user
    fields stay per user, ``dist_*`` to the serving UAV.
    """

    backlog_before: torch.Tensor  # (E, N) bits still to upload at the start of the slot, d_n[t]
    backlog_after: torch.Tensor  # (E, N) bits still to upload at the end of the slot, d_n[t+1]
    bits_sent: torch.Tensor  # (E, N) min(d_n[t], alpha R_n[t])
    rate: torch.Tensor  # (E, N) R_n[t], bit/s
    payload: torch.Tensor  # (E, N) D_n, bits
    finished: torch.Tensor  # (E, N) bool, upload complete at the end of the slot
    uav_before: torch.Tensor  # (E, 3) UAV position at the start of the slot
    uav_after: torch.Tensor  # (E, 3) UAV position at the end of the slot
    users: torch.Tensor  # (E, N, 3) user positions
    dist_before: torch.Tensor  # (E, N) 3-D UAV-user distance at the start of the slot, m
    dist_after: torch.Tensor  # (E, N) 3-D UAV-user distance at the end of the slot, m
    slot: torch.Tensor  # (E,) slot index t
    slot_s: float
    horizon_slots: int
    max_speed_xy: float
    max_speed_z: float
    num_uavs: int = 1  # K, UAVs in the fleet; uav_before / uav_after are (E, 3) for K = 1, (E, K, 3) for K > 1
    min_separation_m: float = 10.0  # least allowed 3-D distance between two UAVs, m
    separation_penalty: float = 1.0  # what the built-in rewards subtract per separation violation
    serving: torch.Tensor = NO_TENSOR  # (E, N) long, index of the UAV serving each user (all 0 for K = 1)
    uav_gap: torch.Tensor = NO_TENSOR  # (E, K, K) 3-D distance between every two UAVs at the end of the slot, m
    separation_violations: torch.Tensor = NO_TENSOR  # (E,) pairs of UAVs closer than min_separation_m after the move

    def __post_init__(self) -> None:
        e, n = self.backlog_after.shape
        device = self.backlog_after.device
        if self.serving is NO_TENSOR:
            object.__setattr__(self, "serving", torch.zeros(e, n, dtype=torch.int64, device=device))
        if self.uav_gap is NO_TENSOR:
            object.__setattr__(self, "uav_gap", torch.zeros(e, 1, 1, dtype=self.backlog_after.dtype, device=device))
        if self.separation_violations is NO_TENSOR:
            object.__setattr__(self, "separation_violations", torch.zeros(e, dtype=torch.int64, device=device))

    @property
    def fleet_before(self) -> torch.Tensor:
        """(E, K, 3) positions of every UAV at the start of the slot, for every K."""
        return self.uav_before if self.uav_before.ndim == 3 else self.uav_before[:, None, :]

    @property
    def fleet_after(self) -> torch.Tensor:
        """(E, K, 3) positions of every UAV at the end of the slot, for every K."""
        return self.uav_after if self.uav_after.ndim == 3 else self.uav_after[:, None, :]

    def per_uav_max(self, values: torch.Tensor) -> torch.Tensor:
        """(E, K) the largest of the non-negative per-user ``values`` (E, N) over each UAV's own users, 0 for a
        UAV that serves nobody."""
        own = values.new_zeros(values.shape[0], self.num_uavs)
        return own.scatter_reduce_(1, self.serving, values, reduce="amax")

    @property
    def uav_violations(self) -> torch.Tensor:
        """(E, K) long: the other UAVs closer than ``min_separation_m`` to each UAV after the move (a pair counts
        for both of its UAVs)."""
        others = ~torch.eye(self.num_uavs, dtype=torch.bool, device=self.uav_gap.device)
        return ((self.uav_gap < self.min_separation_m) & others).sum(dim=2)


def bottleneck_reward(ctx: RewardContext) -> tuple[torch.Tensor, Components]:
    """ARPO-PPO's hand-made reward: ``-max_n d_n[t+1]`` in Mbit (docs/llara.md#rewards-v-c-eq-44); a fleet
    subtracts ``ctx.separation_penalty`` per separation violation (docs/fleets.md#fleet-k-uavs-beyond-the-paper)."""
    backlog = ctx.backlog_after.amax(dim=-1).neg_().div_(MBIT)
    if ctx.num_uavs == 1:
        return backlog, {"max_backlog": backlog}
    separation = -ctx.separation_penalty * ctx.separation_violations.to(backlog.dtype)
    return backlog + separation, {"max_backlog": backlog, "separation": separation}


def uav_bottleneck_reward(ctx: RewardContext) -> tuple[torch.Tensor, Components]:
    """The bottleneck reward per UAV (docs/fleets.md#rewards-per-uav): UAV k gets ``-max d_n[t+1]`` over its own
    users in Mbit (0 once they are all done), minus ``ctx.separation_penalty`` per separation violation it is
    part of; ``(E, K)`` for a fleet, the bottleneck reward itself for one UAV.  A user's latency depends on its
    serving UAV only, so each UAV's column is the part of the team objective its moves decide."""
    if ctx.num_uavs == 1:
        return bottleneck_reward(ctx)
    backlog = ctx.per_uav_max(ctx.backlog_after).neg_().div_(MBIT)
    separation = -ctx.separation_penalty * ctx.uav_violations.to(backlog.dtype)
    return backlog + separation, {"max_backlog": backlog, "separation": separation}


def value_at_risk(values: torch.Tensor, q: float) -> torch.Tensor:
    """Empirical q-quantile ``inf{tau : (1/N) sum_n 1{v_n <= tau} >= q}`` along the last axis."""
    n = values.shape[-1]
    k = max(1, math.ceil(q * n - 1e-12))
    return values.sort(dim=-1).values[..., k - 1]


def risk_aware_reward(
    ctx: RewardContext, q: float = 0.75, mu: float = 0.5, gamma_d: float = 0.1
) -> tuple[torch.Tensor, Components]:
    """Eq. 44, the paper's LLM-designed reward.

    ``-VaR_q(d[t+1]) + mu * sum_n min(d_n[t], alpha R_n[t]) + gamma_d * Delta dist[t]`` with backlogs in
    Mbit and ``Delta dist`` the decrease of the 3-D distance to the user with the largest ``d_n[t]`` (m, to
    its serving UAV); a fleet subtracts ``ctx.separation_penalty`` per separation violation.
    """
    tail = -value_at_risk(ctx.backlog_after, q) / MBIT
    throughput = mu * ctx.bits_sent.sum(dim=-1) / MBIT
    worst = ctx.backlog_before.argmax(dim=-1, keepdim=True)
    approach = gamma_d * (ctx.dist_before.gather(-1, worst) - ctx.dist_after.gather(-1, worst))[..., 0]
    components = {"tail_backlog": tail, "throughput": throughput, "approach": approach}
    if ctx.num_uavs == 1:
        return tail + throughput + approach, components
    separation = -ctx.separation_penalty * ctx.separation_violations.to(tail.dtype)
    return tail + throughput + approach + separation, {**components, "separation": separation}


BUILTIN_REWARDS: dict[str, RewardFn] = {
    "bottleneck": bottleneck_reward,
    "risk_aware": risk_aware_reward,
    "uav_bottleneck": uav_bottleneck_reward,
}
# the parameters of the built-in rewards (``reward.q`` etc. in ``laenet sweep``) and their admissible ranges
REWARD_PARAMETERS: dict[str, dict[str, tuple[float, float]]] = {
    "risk_aware": {"q": (1e-9, 1.0), "mu": (0.0, math.inf), "gamma_d": (0.0, math.inf)},
}


def with_parameters(name: str, **parameters: float) -> RewardFn:
    """A built-in reward with some parameters changed (eq. 44's ``q``, ``mu``, ``gamma_d``), checked."""
    allowed = REWARD_PARAMETERS.get(name, {})
    for key, value in parameters.items():
        if key not in allowed:
            raise LaenetError(f"reward '{name}' has no parameter '{key}' (parameters: {', '.join(allowed) or 'none'})")
        low, high = allowed[key]
        if not (isinstance(value, int | float) and low <= value <= high):
            raise LaenetError(f"reward '{name}': {key} must be a number in [{low:g}, {high:g}], got {value!r}")
    base = BUILTIN_REWARDS[name]
    if not parameters:
        return base

    def reward(ctx: RewardContext) -> RewardOutput:
        return base(ctx, **parameters)

    reward.__name__ = f"{name}({', '.join(f'{k}={v:g}' for k, v in sorted(parameters.items()))})"
    return reward


MAX_REWARD_BYTES = 256 * 1024  # a reward file beyond this is refused unread (4 bytes per character of the
# longest answer design-reward accepts, 65,536 characters, so every reward it writes loads)

PROVENANCE_MARK = "laenet-provenance:"  # the first line of every reward file laenet writes
MODEL_WRITTEN = "model-written"  # code a language model wrote (a code answer of design-reward)
LAENET_WRITTEN = "laenet-written"  # code laenet wrote from its own blocks (the reward language, the baseline)
TRUST_OPTION = "--trust-model-code"
_PROVENANCE = re.compile(rf"# {PROVENANCE_MARK} ({MODEL_WRITTEN}|{LAENET_WRITTEN}) sha256=([0-9a-f]{{64}})")


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def with_provenance(body: str, kind: str) -> str:
    """``body`` as a reward file's text: the provenance line (``kind``, the SHA-256 of ``body``), then ``body``
    (docs/trust-boundary.md#trust-boundary)."""
    if kind not in (MODEL_WRITTEN, LAENET_WRITTEN):
        raise ValueError(f"unknown provenance {kind!r}")
    return f"# {PROVENANCE_MARK} {kind} sha256={_sha256(body)}\n{body}"


@dataclass(frozen=True)
class Provenance:
    """Who wrote a reward file, from its first line: ``kind`` and whether the text below the line is still the
    one hashed there (``intact``); :func:`provenance_of` gives None for a file laenet did not write."""

    kind: str
    intact: bool
    body: str

    @property
    def untrusted(self) -> bool:
        """Model-written, or laenet-written and changed since: such code runs only isolated, unless trusted."""
        return self.kind == MODEL_WRITTEN or not self.intact

    def describe(self) -> str:
        if self.kind == MODEL_WRITTEN:
            return "it holds code written by a language model"
        return "it was written by laenet and changed since (its hash no longer matches)"


def provenance_of(source: str) -> Provenance | None:
    """The provenance of a reward file's text (see :func:`with_provenance`), or None without the line."""
    first, _, body = source.partition("\n")
    match = _PROVENANCE.fullmatch(first.rstrip("\r"))
    if match is None:
        return None
    return Provenance(match.group(1), _sha256(body) == match.group(2), body)


@dataclass(frozen=True)
class RewardRef:
    """A user reward ``FILE.py:FUNC``: the function ``function`` of the Python file ``file``.

    The one parser of such references (:meth:`parse`) and the one reader of their file (:meth:`read`, at
    most :data:`MAX_REWARD_BYTES`, UTF-8); every error is a :class:`LaenetError` of one line naming the file.
    """

    file: Path
    function: str

    @staticmethod
    def is_ref(spec: str) -> bool:
        """Whether ``spec`` names a user file (``FILE.py:FUNC``) rather than a built-in reward."""
        return ":" in spec

    @classmethod
    def parse(cls, spec: str) -> RewardRef:
        """``FILE.py:FUNC`` split at its last colon (a Windows drive letter stays in the file name)."""
        file_name, _, function = spec.rpartition(":")
        if not file_name or not function.isidentifier():
            raise LaenetError(f"reward '{spec}': expected FILE.py:FUNC with FUNC a Python function name")
        return cls(Path(file_name), function)

    def __str__(self) -> str:
        return f"{self.file}:{self.function}"

    @property
    def label(self) -> str:
        """The reference without the file's directories, as reports show it."""
        return f"{self.file.name}:{self.function}"

    def absolute(self) -> RewardRef:
        """The same reference with an absolute file path (valid from any working directory)."""
        return RewardRef(self.file.resolve(), self.function)

    def read(self) -> str:
        """The file's source: it must exist, hold at most :data:`MAX_REWARD_BYTES` and be UTF-8."""
        source = f"reward file '{self.file}'"
        if not self.file.is_file():
            raise LaenetError(f"{source} does not exist")
        return read_text_file(self.file, source, MAX_REWARD_BYTES)

    def provenance(self) -> Provenance | None:
        """Who wrote the file (:func:`provenance_of`)."""
        return provenance_of(self.read())

    def load(self, trust_model_code: bool = False) -> RewardFn:
        """The function, from the file's module executed in this process (after :meth:`read`'s checks).

        A file whose provenance is untrusted (model-written, or laenet-written and changed since) is refused
        unless ``trust_model_code``: model-written code runs only in the isolated children of
        :mod:`laenet.design` (docs/trust-boundary.md#trust-boundary)."""
        source = self.read()
        provenance = provenance_of(source)
        if provenance is not None and provenance.untrusted and not trust_model_code:
            raise LaenetError(
                f"reward file '{self.file}': {provenance.describe()}, which runs only isolated "
                f"(laenet train does so by default); {TRUST_OPTION} (trust_model_code=True in Python) runs it in "
                "this process with your permissions"
            )
        module = types.ModuleType(f"laenet_user_reward_{self.file.stem}")
        module.__file__ = str(self.file)
        try:
            exec(compile(source, str(self.file), "exec"), module.__dict__)
        except Exception as exc:  # a user file may fail in any way; report it as the user's error
            raise LaenetError(f"reward file '{self.file}' failed to load: {type(exc).__name__}: {exc}") from None
        func = getattr(module, self.function, None)
        if not callable(func):
            raise LaenetError(f"reward file '{self.file}' has no function '{self.function}'")
        return func


def load_reward(spec: str, trust_model_code: bool = False) -> RewardFn:
    """A built-in reward by name, or ``FILE.py:FUNC`` from a user file (:class:`RewardRef`; a model-written
    file only with ``trust_model_code``); errors name the problem."""
    if spec in BUILTIN_REWARDS:
        return BUILTIN_REWARDS[spec]
    if not RewardRef.is_ref(spec):
        raise LaenetError(
            f"reward '{spec}'{did_you_mean(spec, BUILTIN_REWARDS)}: expected one of "
            f"{', '.join(BUILTIN_REWARDS)} or FILE.py:FUNC"
        )
    return RewardRef.parse(spec).load(trust_model_code)


def reward_label(spec: str) -> str:
    """The name of a reward in reports: the built-in name, or ``FILE.py:FUNC`` without directories."""
    return RewardRef.parse(spec).label if RewardRef.is_ref(spec) else spec


def split_reward(
    output: RewardOutput, num_envs: int, source: str = "reward", num_uavs: int = 1
) -> tuple[torch.Tensor, Components]:
    """Normalise a reward's output to ``(rewards, components)`` and check shapes and finiteness: team rewards
    ``(E,)``, or per UAV ``(E, K)`` for a fleet of K > 1 (components likewise)."""
    shapes = [(num_envs,)] + ([(num_envs, num_uavs)] if num_uavs > 1 else [])

    def expected() -> str:
        return " or ".join(str(shape) for shape in shapes)

    rewards, components = output if isinstance(output, tuple) else (output, {})
    if not isinstance(rewards, torch.Tensor):
        raise LaenetError(f"{source} returned {type(rewards).__name__}, expected a torch tensor of shape {expected()}")
    if tuple(rewards.shape) not in shapes:
        raise LaenetError(f"{source} returned shape {tuple(rewards.shape)}, expected {expected()}")
    if not _all_finite(rewards):
        raise LaenetError(f"{source} returned NaN or inf")
    if not isinstance(components, dict):
        raise LaenetError(f"{source}: components must be a dict of tensors, got {type(components).__name__}")
    for name, value in components.items():
        if not isinstance(value, torch.Tensor) or tuple(value.shape) not in shapes:
            raise LaenetError(f"{source}: component '{name}' must be a tensor of shape {expected()}")
    return rewards, components


def _all_finite(values: torch.Tensor) -> bool:
    """Whether every value is finite: a finite sum proves it (a NaN or an infinity makes the sum NaN or
    infinite), and only a sum that overflows needs the elementwise test."""
    return math.isfinite(values.sum().item()) or bool(torch.isfinite(values).all())
