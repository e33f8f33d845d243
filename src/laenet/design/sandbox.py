"""Checking LLM-written reward candidates before they are trained.

A candidate goes through three stages, and the first problem ends it with a reason written for the LLM:

1. ``extract``: :func:`extract_code` takes the code from a fenced ```` ```python ```` block (the one that
   defines ``reward``) or from a JSON object ``{"code": ...}``.
2. ``static``: :func:`static_check` parses it with :mod:`ast` and applies the rules: imports of ``math`` and
   ``torch`` only, no file, network, process or global-state access (``torch.load``, ``torch.hub``,
   ``set_*``, ...), no random numbers, no ``exec``/``eval``/``open``/``getattr``/... , no dunder names and no
   private attributes, no ``global``/``nonlocal``, only imports, constants and functions at the top level,
   and a function ``reward`` with one argument.
3. ``runtime``: :func:`run_check` runs the module and calls ``reward`` on the synthetic contexts of
   :func:`laenet.design.samples.sample_contexts` in a separate process with a wall-time limit and an
   address-space limit, and checks the output: a float tensor of shape ``(E,)`` (or ``(rewards, components)``
   with components of that shape), finite, and the context left unmodified.

The rules stop the accidents an LLM makes and the obvious ways out of the process; they are not a security
boundary against code written to escape (Python cannot be sandboxed by inspection alone).  The separate
process needs Linux (``forkserver`` start method, ``/proc``, ``RLIMIT_AS``).

:func:`check_response` / :func:`check_responses` run all three stages and return :class:`CheckResult`;
:func:`write_reward_module` saves an accepted candidate so that ``load_reward("FILE.py:reward")`` loads it.
"""

from __future__ import annotations

import ast
import json
import math
import multiprocessing
import os
import re
import resource
import signal
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields
from functools import lru_cache
from multiprocessing.connection import Connection
from pathlib import Path

import torch

from laenet.design.samples import sample_contexts
from laenet.errors import LaenetError
from laenet.rewards import RewardContext

ALLOWED_MODULES = frozenset({"math", "torch"})
FORBIDDEN_NAMES = frozenset({
    "exec", "eval", "compile", "open", "__import__", "globals", "locals", "getattr", "setattr", "delattr",
    "vars", "dir", "input", "breakpoint", "exit", "quit", "help", "print",
})
# torch (and tensor) attributes that reach files, the network, other processes, devices or global state
FORBIDDEN_ATTRIBUTES = frozenset({
    "load", "save", "from_file", "hub", "distributed", "multiprocessing", "utils", "ops", "jit", "compile",
    "classes", "library", "backends", "cuda", "mps", "xpu", "package", "onnx", "export", "fx", "profiler",
    "serialization", "storage", "untyped_storage", "numpy", "tofile", "manual_seed", "seed", "initial_seed",
    "use_deterministic_algorithms",
})
RANDOM_ATTRIBUTES = frozenset({
    "rand", "rand_like", "randn", "randn_like", "randint", "randint_like", "randperm", "bernoulli",
    "multinomial", "normal", "poisson", "random", "distributions", "Generator", "uniform_", "normal_",
    "random_", "exponential_", "geometric_", "cauchy_", "log_normal_", "bernoulli_",
})
FORKSERVER_PRELOAD = ("laenet.design.sandbox", "laenet.design.evaluation")
TOP_LEVEL = (ast.Import, ast.ImportFrom, ast.FunctionDef, ast.Assign, ast.AnnAssign)
CANDIDATE_FILE = "<candidate>"
_FENCE = re.compile(r"```[ \t]*([\w+-]*)[^\n]*\n(.*?)(?:```|\Z)", re.S)
_DEFINES_REWARD = re.compile(r"^def\s+reward\s*\(", re.M)


@dataclass(frozen=True)
class SandboxLimits:
    """Limits and sample sizes of the runtime check; ``num_users`` should be the scenario's N."""

    time_s: float = 2.0  # wall time for running the module and every call, after the process is ready
    memory_mb: int = 512  # address space the candidate may add to the ready process
    startup_s: float = 120.0  # for starting the process (importing torch), not charged to the candidate
    num_envs: int = 8
    num_users: int = 4
    seed: int = 0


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
    for candidate in (text.strip(), text[start:end + 1] if 0 <= start < end else ""):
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


# ---------------------------------------------------------------------------------------------- static
def _is_dunder(name: str) -> bool:
    return name.startswith("__") and name.endswith("__") and len(name) > 4


def _import_problem(node: ast.Import | ast.ImportFrom) -> str | None:
    if isinstance(node, ast.ImportFrom):
        if node.module == "__future__":
            return None
        module = "." * node.level + (node.module or "")
        if node.level or module.split(".")[0] not in ALLOWED_MODULES:
            return f"forbidden import '{module}' (line {node.lineno}): only math and torch may be imported"
        parts = module.split(".")[1:] + [alias.name for alias in node.names]
    else:
        for alias in node.names:
            if alias.name.split(".")[0] not in ALLOWED_MODULES:
                return f"forbidden import '{alias.name}' (line {node.lineno}): only math and torch may be imported"
        parts = [part for alias in node.names for part in alias.name.split(".")[1:]]
    for part in parts:
        if part == "*":
            return f"star import (line {node.lineno}): import the names you use"
        if problem := _attribute_problem(part, node.lineno):
            return problem
    return None


def _attribute_problem(attr: str, line: int | str) -> str | None:
    if attr.startswith("_"):
        return f"private or dunder attribute '{attr}' (line {line}) is not allowed"
    if attr in FORBIDDEN_ATTRIBUTES or attr.startswith("set_"):
        return f"forbidden attribute '{attr}' (line {line}): no file, network, process, device or global-state access"
    if attr in RANDOM_ATTRIBUTES:
        return f"random numbers ('{attr}', line {line}): the reward must be deterministic"
    return None


def _node_problem(node: ast.AST) -> str | None:
    line = getattr(node, "lineno", "?")
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        return _import_problem(node)
    if isinstance(node, (ast.Global, ast.Nonlocal)):
        return f"'{type(node).__name__.lower()}' statement (line {line}) is not allowed"
    if isinstance(node, ast.Attribute):
        return _attribute_problem(node.attr, line)
    if isinstance(node, ast.Name) and node.id in FORBIDDEN_NAMES:
        return f"forbidden name '{node.id}' (line {line})"
    for name in (getattr(node, key, None) for key in ("id", "name", "arg", "asname")):
        if isinstance(name, str) and _is_dunder(name):
            return f"dunder name '{name}' (line {line}) is not allowed"
    return None


def _reward_problem(tree: ast.Module) -> str | None:
    defs = [s for s in tree.body if isinstance(s, (ast.FunctionDef, ast.AsyncFunctionDef)) and s.name == "reward"]
    if not defs:
        return "no top-level function named 'reward'"
    func = defs[-1]
    if isinstance(func, ast.AsyncFunctionDef):
        return "'reward' must be a plain function, not async"
    args = func.args
    positional = len(args.posonlyargs) + len(args.args)
    required = positional - len(args.defaults)
    if positional < 1 or required > 1 or any(d is None for d in args.kw_defaults):
        return f"'reward' must take exactly one argument (ctx), line {func.lineno}"
    return None


def static_check(code: str) -> str | None:
    """The first rule the code breaks, as a reason for the LLM, or None if it passes."""
    try:
        tree = ast.parse(code, filename=CANDIDATE_FILE)
    except SyntaxError as exc:
        return f"syntax error line {exc.lineno}: {exc.msg}"
    except (ValueError, RecursionError, MemoryError) as exc:
        return f"cannot be parsed: {type(exc).__name__}: {exc}"
    for node in ast.walk(tree):
        if problem := _node_problem(node):
            return problem
    for statement in tree.body:
        is_docstring = isinstance(statement, ast.Expr) and isinstance(statement.value, ast.Constant)
        if not isinstance(statement, TOP_LEVEL) and not is_docstring:
            return (f"top-level '{type(statement).__name__}' statement (line {statement.lineno}) is not allowed: "
                    "only imports, constants and function definitions")
    return _reward_problem(tree)


# --------------------------------------------------------------------------------------------- runtime
def _check_contexts(limits: SandboxLimits) -> dict[str, RewardContext]:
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
    components: object = {}
    if isinstance(output, tuple):
        if len(output) != 2:
            return f"returned a tuple of {len(output)} items, expected (rewards, components)"
        output, components = output
        if not isinstance(components, dict):
            return f"returned components of type {type(components).__name__}, expected a dict of tensors"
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


def _exercise(code: str, contexts: dict[str, RewardContext]) -> str:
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
        before = {f.name: getattr(ctx, f.name).clone() for f in fields(ctx)
                  if isinstance(getattr(ctx, f.name), torch.Tensor)}
        try:
            output = func(ctx)
        except BaseException as exc:
            _raise_if_out_of_memory(exc)
            return f"raised {_describe(exc)} on the '{label}' sample (E={num_envs}, N={num_users})"
        if problem := _output_problem(output, num_envs):
            return f"{problem} on the '{label}' sample (E={num_envs}, N={num_users})"
        for name, value in before.items():
            if not torch.equal(value, getattr(ctx, name)):
                return f"modified ctx.{name} in place"
    return ""


def _limit_resources(memory_mb: int, time_s: float) -> None:
    """Cap the address space at its current size plus ``memory_mb``, and the CPU time a little above ``time_s``
    (which ends the process should its parent die before killing it); no core files, no file writes."""
    with open("/proc/self/statm") as statm:
        current = int(statm.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    limit = current + memory_mb * 2**20
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = math.ceil(usage.ru_utime + usage.ru_stime + time_s) + 1
    resource.setrlimit(resource.RLIMIT_CPU, (cpu_s, cpu_s + 1))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write then fails with an error instead of a kill
    resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))


def _child_main(conn: Connection, code: str, limits: SandboxLimits) -> None:
    """Body of the sandbox process: prepare, report ready, then run the candidate and send the verdict."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    torch.set_num_threads(1)
    contexts = _check_contexts(limits)
    _limit_resources(limits.memory_mb, limits.time_s)
    conn.send("ready")
    try:
        verdict = _exercise(code, contexts)
    except MemoryError:  # leaving the handler frees the candidate's frames and their memory
        verdict = None
    conn.send(f"exceeded the memory limit of {limits.memory_mb} MB" if verdict is None else verdict)


@lru_cache(maxsize=1)
def forkserver_context() -> multiprocessing.context.BaseContext:
    """``forkserver`` with torch, this module and the training worker of :mod:`laenet.design.evaluation`
    preloaded, so that each check and each training process forks in milliseconds instead of importing them."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    return context


def _crash_reason(exitcode: int | None, memory_mb: int) -> str:
    if exitcode is not None and exitcode < 0:
        name = signal.Signals(-exitcode).name
        hint = f" (possibly the memory limit of {memory_mb} MB)" if name in ("SIGABRT", "SIGKILL", "SIGSEGV") else ""
        return f"crashed with signal {name}{hint}"
    return f"crashed with exit code {exitcode}"


def run_check(code: str, limits: SandboxLimits = SandboxLimits()) -> str:
    """Run ``code`` in a separate limited process on the sample contexts; ``""`` if it passes, else why not.

    Raises :class:`LaenetError` only when the sandbox itself cannot start.
    """
    context = forkserver_context()
    receiver, sender = context.Pipe(duplex=False)
    process = context.Process(target=_child_main, args=(sender, code, limits), daemon=True)
    ready = False
    try:
        process.start()
        sender.close()
        if not receiver.poll(limits.startup_s):
            raise LaenetError(f"the reward sandbox did not start within {limits.startup_s:g} s")
        ready = receiver.recv() == "ready"
        if not receiver.poll(limits.time_s):
            return f"timed out after {limits.time_s:g} s"
        return str(receiver.recv())
    except EOFError:
        process.join(5.0)
        if not ready:
            raise LaenetError(f"the reward sandbox process failed to start (exit code {process.exitcode})") from None
        return _crash_reason(process.exitcode, limits.memory_mb)
    finally:
        if process.is_alive():
            process.kill()
        process.join()
        receiver.close()


# ------------------------------------------------------------------------------------------- combined
def check_code(code: str, limits: SandboxLimits = SandboxLimits()) -> CheckResult:
    """Static rules, then the runtime check, for code that has already been extracted."""
    if problem := static_check(code):
        return CheckResult(False, problem, code, "static")
    if problem := run_check(code, limits):
        return CheckResult(False, problem, code, "runtime")
    return CheckResult(True, "", code, "passed")


def check_response(response: str, limits: SandboxLimits = SandboxLimits()) -> CheckResult:
    """All three stages for one LLM answer."""
    code = extract_code(response)
    if code is None:
        return CheckResult(False, 'no code found: expected one ```python block or a JSON object {"code": ...}',
                           "", "extract")
    return check_code(code, limits)


def check_responses(responses: Sequence[str], limits: SandboxLimits = SandboxLimits(),
                    workers: int | None = None) -> list[CheckResult]:
    """:func:`check_response` for a round of answers, ``workers`` sandbox processes at a time (default: CPUs)."""
    if not responses:
        return []
    workers = workers or min(len(responses), os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda response: check_response(response, limits), responses))


def write_reward_module(code: str, path: str | Path, header: str = "") -> Path:
    """Save checked code as a standalone module (``header`` as comment lines); returns the path.

    The file is loadable with ``laenet.rewards.load_reward(f"{path}:reward")``.  Code that breaks a static
    rule is refused.
    """
    if problem := static_check(code):
        raise LaenetError(f"refusing to write a reward that fails the checks: {problem}")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    comment = "".join(f"# {line}".rstrip() + "\n" for line in header.splitlines())
    target.write_text(comment + ("\n" if comment else "") + code.strip() + "\n", encoding="utf-8")
    return target
