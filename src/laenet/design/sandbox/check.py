"""Checking LLM-written reward candidates before they are trained.

A candidate goes through three stages, and the first problem ends it with a reason written for the LLM:

1. ``extract`` (in this process): an answer that is no valid Unicode text (a lone surrogate) or is longer
   than :data:`MAX_CODE_ANSWER_CHARS` is refused unread;
   :func:`extract_code` takes the code from a fenced ```` ```python ```` block (the one that defines
   ``reward``) or from a JSON object ``{"code": ...}``.
2. ``static``: the allow-list of :mod:`laenet.design.sandbox.static_rules` (:func:`static_check`): imports,
   module attributes, tensor methods, context fields and builtins from explicit lists, and only the syntax
   a reward needs.
3. ``runtime``: the module is run and ``reward`` is called on the synthetic contexts of
   :func:`laenet.design.sandbox.samples.sample_contexts` (a copy each, so it cannot change them), and the output
   checked: a float tensor of shape ``(E,)`` (or ``(rewards, components)`` with components of that shape),
   finite, and the context left unmodified.

Stages 2 and 3 run in an isolated child (:mod:`laenet.design.sandbox.isolation`, task ``check`` of
:mod:`laenet.design.sandbox.child`): this process never parses the candidate, and it takes from the child only a
verdict of fixed form (``ok``, ``stage``, a reason of at most :data:`MAX_REASON_CHARS` printable
characters), or its own view of how the child ended (timed out, killed by a signal).  The static rules are
the first, cheap filter with precise feedback for the model; the isolation is the security boundary.

:func:`check_response` / :func:`check_responses` run all three stages and return :class:`CheckResult`;
:func:`write_reward_module` saves an accepted candidate so that ``load_reward("FILE.py:reward")`` loads it.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields, replace
from functools import lru_cache
from pathlib import Path

import torch

from laenet.design.sandbox.isolation import ChildLimits, Isolation
from laenet.design.sandbox.limits import SandboxLimits
from laenet.design.sandbox.samples import sample_contexts
from laenet.design.sandbox.static_rules import CANDIDATE_FILE, MAX_CODE_ANSWER_CHARS, static_check
from laenet.design.sandbox.untrusted import plain_text, unicode_problem
from laenet.errors import LaenetError
from laenet.files import atomic_write_text
from laenet.model.rewards import RewardContext, with_provenance

MAX_REASON_CHARS = 300
STAGES = ("static", "runtime", "passed")
_FENCE = re.compile(r"```[ \t]*([\w+-]*)[^\n]*\n(.*?)(?:```|\Z)", re.S)
_DEFINES_REWARD = re.compile(r"^def\s+reward\s*\(", re.M)


@dataclass(frozen=True)
class CheckResult:
    """The verdict on one candidate: ``stage`` is the stage that rejected it, or ``"passed"``."""

    ok: bool
    reason: str  # empty when ok
    code: str  # the extracted code, empty when none was found
    stage: str  # "extract" | "static" | "runtime" | "passed"


# --------------------------------------------------------------------------------------------- extract
def _python_blocks(text: str) -> list[str]:
    return [body for lang, body in _FENCE.findall(text) if lang.lower() in ("", "python", "py", "python3")]


def _defining_reward(blocks: list[str]) -> str | None:
    return next((body for body in blocks if _DEFINES_REWARD.search(body)), None)


def _json_code(text: str) -> str | None:
    """``code`` of the JSON object that is the whole text or spans its outermost braces."""
    start, end = text.find("{"), text.rfind("}")
    for candidate in (text.strip(), text[start : end + 1] if 0 <= start < end else ""):
        try:
            data = json.loads(candidate)
        except ValueError:
            continue
        if isinstance(data, dict) and isinstance(data.get("code"), str):
            code = data["code"]
            return _defining_reward(_python_blocks(code)) or code  # some models fence the code inside the JSON
    return None


def extract_code(response: str) -> str | None:
    """The code of an answer, or None: the fenced Python block that defines ``reward``, else the ``code`` of
    a JSON object, else the first fenced Python block (the static check then names what is missing)."""
    blocks = _python_blocks(response)
    code = _defining_reward(blocks) or _json_code(response) or (blocks[0] if blocks else None)
    return code.strip() + "\n" if code and code.strip() else None


# --------------------------------------------------------------------------------------------- runtime
def read_only_copy(ctx: RewardContext) -> RewardContext:
    """The context with a clone of every tensor: what a reward does to it cannot reach the simulation."""
    return replace(
        ctx,
        **{f.name: getattr(ctx, f.name).clone() for f in fields(ctx) if isinstance(getattr(ctx, f.name), torch.Tensor)},
    )


def check_contexts(limits: SandboxLimits) -> dict[str, RewardContext]:
    contexts = sample_contexts(limits.num_envs, limits.num_users, limits.seed)
    contexts["single env"] = sample_contexts(1, limits.num_users, limits.seed + 1)["mid-episode"]
    return contexts


def _tensor_problem(value: object, num_envs: int, subject: str) -> str | None:
    if not isinstance(value, torch.Tensor):
        return f"{subject} {type(value).__name__}, expected a torch tensor of shape ({num_envs},)"
    if tuple(value.shape) != (num_envs,):
        return f"{subject} shape {tuple(value.shape)}, expected ({num_envs},)"
    if not value.is_floating_point():
        return f"{subject} dtype {value.dtype}, expected a floating-point tensor"
    if torch.isnan(value).any():
        return f"{subject} NaN"
    if torch.isinf(value).any():
        return f"{subject} inf"
    return None


def _output_problem(output: object, num_envs: int) -> str | None:
    """What is wrong with a reward's output for a batch of ``num_envs`` episodes, or None."""
    components: dict[object, object] = {}
    if isinstance(output, tuple):
        if len(output) != 2:
            return f"returned a tuple of {len(output)} items, expected (rewards, components)"
        output, returned = output
        if not isinstance(returned, dict):
            return f"returned components of type {type(returned).__name__}, expected a dict of tensors"
        components = returned
    if problem := _tensor_problem(output, num_envs, "returned"):
        return problem
    for name, value in components.items():
        if not isinstance(name, str):
            return f"component name {name!r} is not a string"
        if problem := _tensor_problem(value, num_envs, f"component '{name}' returned"):
            return problem
    return None


def _describe(exc: BaseException) -> str:
    """``Type: message (line n)`` with the candidate's innermost line in the traceback."""
    line = None
    tb = exc.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code.co_filename == CANDIDATE_FILE:
            line = tb.tb_lineno
        tb = tb.tb_next
    message = (str(exc).strip().splitlines() or [""])[0][:300]
    return f"{type(exc).__name__}: {message}" + (f" (line {line})" if line is not None else "")


def _raise_if_out_of_memory(exc: BaseException) -> None:
    if isinstance(exc, MemoryError) or (isinstance(exc, RuntimeError) and "can't allocate memory" in str(exc)):
        raise MemoryError from None


def exercise(code: str, contexts: dict[str, RewardContext]) -> str:
    """Run the module and call ``reward`` on every context; the first problem, or ``""``."""
    namespace: dict[str, object] = {"__name__": "laenet_candidate"}
    try:
        exec(compile(code, CANDIDATE_FILE, "exec"), namespace)  # noqa: S102 (the point of the sandbox)
    except BaseException as exc:  # candidate code may fail in any way; the reason goes back to the LLM
        _raise_if_out_of_memory(exc)
        return f"failed when its module ran: {_describe(exc)}"
    func = namespace.get("reward")
    if not callable(func):
        return "'reward' is not a function"
    for label, ctx in contexts.items():
        num_envs, num_users = ctx.backlog_after.shape
        given = read_only_copy(ctx)
        try:
            output = func(given)
        except BaseException as exc:
            _raise_if_out_of_memory(exc)
            return f"raised {_describe(exc)} on the '{label}' sample (E={num_envs}, N={num_users})"
        if problem := _output_problem(output, num_envs):
            return f"{problem} on the '{label}' sample (E={num_envs}, N={num_users})"
        for f in fields(ctx):
            if isinstance(getattr(ctx, f.name), torch.Tensor) and not torch.equal(
                getattr(ctx, f.name), getattr(given, f.name)
            ):
                return f"modified ctx.{f.name} in place"
    return ""


def run_check(
    code: str, limits: SandboxLimits = SandboxLimits(), isolation: Isolation | None = None
) -> tuple[str, str]:
    """The static rules and the runtime check of ``code`` in an isolated child: ``("passed", "")`` or the
    rejecting stage and why.  Raises :class:`LaenetError` only when the child itself cannot start."""
    isolation = isolation or default_isolation()
    child = ChildLimits(time_s=limits.time_s, memory_mb=limits.memory_mb, file_mb=1, startup_s=limits.startup_s)
    request = {
        "code": code,
        "num_envs": limits.num_envs,
        "num_users": limits.num_users,
        "seed": limits.seed,
        "static_rules": limits.static_rules,
    }
    end = isolation.run("check", request, child)
    if not end.ready:
        raise end.start_problem("reward check")
    if end.timed_out:
        return "runtime", f"timed out after {limits.time_s:g} s"
    answer = end.answer
    if isinstance(answer, dict) and set(answer) == {"stage", "reason"} and answer["stage"] in STAGES:
        reason = plain_text(answer["reason"], MAX_REASON_CHARS)
        if reason is not None and (answer["stage"] == "passed") == (reason == ""):
            return answer["stage"], reason
    if end.returncode == 0:
        return "runtime", f"its check process gave no valid verdict ({end.answer_problem or 'unknown fields'})"
    hint = end.limit_hit(child) or (
        f"possibly the memory limit of {limits.memory_mb} MB"
        if end.cause() in ("signal SIGABRT", "signal SIGKILL", "signal SIGSEGV")
        else ""
    )
    return "runtime", f"crashed with {end.cause()}" + (f" ({hint})" if hint else "")


@lru_cache(maxsize=1)
def default_isolation() -> Isolation:
    """bubblewrap isolation, required (a LaenetError says how to install it)."""
    return Isolation.require()


# ------------------------------------------------------------------------------------------- combined
def check_code(code: str, limits: SandboxLimits = SandboxLimits(), isolation: Isolation | None = None) -> CheckResult:
    """Static rules, then the runtime check, for code that has already been extracted (both isolated)."""
    stage, reason = run_check(code, limits, isolation)
    return CheckResult(stage == "passed", reason, code, stage)


def check_response(
    response: str, limits: SandboxLimits = SandboxLimits(), isolation: Isolation | None = None
) -> CheckResult:
    """All three stages for one LLM answer."""
    if problem := unicode_problem(response):
        return CheckResult(False, problem, "", "extract")
    if len(response) > MAX_CODE_ANSWER_CHARS:
        return CheckResult(
            False,
            f"the answer is {len(response)} characters long, more than the limit of "
            f"{MAX_CODE_ANSWER_CHARS}: write only the reward",
            "",
            "extract",
        )
    code = extract_code(response)
    if code is None:
        return CheckResult(
            False, 'no code found: expected one ```python block or a JSON object {"code": ...}', "", "extract"
        )
    return check_code(code, limits, isolation)


def check_responses(
    responses: Sequence[str],
    limits: SandboxLimits = SandboxLimits(),
    workers: int | None = None,
    isolation: Isolation | None = None,
) -> list[CheckResult]:
    """:func:`check_response` for a round of answers, ``workers`` check processes at a time (default: CPUs)."""
    if not responses:
        return []
    workers = workers or min(len(responses), os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda response: check_response(response, limits, isolation), responses))


def write_reward_module(code: str, path: str | Path, provenance: str, header: str = "") -> Path:
    """Save checked code as a standalone module, its first line the ``provenance`` (``MODEL_WRITTEN`` or
    ``LAENET_WRITTEN``, :func:`laenet.model.rewards.with_provenance`), then ``header`` as comment lines; returns the
    path.

    The file is loadable with ``laenet.model.rewards.load_reward(f"{path}:reward")``, a model-written one only with
    ``trust_model_code`` (``laenet train`` trains it isolated).  Code that breaks a static rule is refused (the
    code is at most :data:`MAX_CODE_ANSWER_CHARS` long, so parsing it here is bounded; nothing is run).
    """
    if problem := static_check(code):
        raise LaenetError(f"refusing to write a reward that fails the checks: {problem}")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    comment = "".join(f"# {line}".rstrip() + "\n" for line in header.splitlines())
    body = comment + ("\n" if comment else "") + code.strip() + "\n"
    atomic_write_text(target, with_provenance(body, provenance))
    return target
