"""Checking LLM-written reward candidates before they are trained.

A candidate goes through three stages, and the first problem ends it with a reason written for the LLM:

1. ``extract`` (in this process): an answer longer than :data:`MAX_ANSWER_CHARS` is refused unread;
   :func:`extract_code` takes the code from a fenced ```` ```python ```` block (the one that defines
   ``reward``) or from a JSON object ``{"code": ...}``.
2. ``static``: :func:`static_check` parses it with :mod:`ast` and applies an allow-list: imports of
   ``math``, ``torch`` and ``torch.nn.functional`` only; attributes of those modules only from explicit
   lists of functions and constants; attributes of anything else only from the tensor methods, the
   :class:`~laenet.rewards.RewardContext` fields and a few result fields; of the builtins only
   :data:`ALLOWED_BUILTINS`; no dunder names, no private attributes, no assignment to attributes, no
   classes, lambdas, ``try``/``with``, generators' ``yield``, f-strings, ``global``/``nonlocal``; only
   imports, constants and functions at the top level, and a function ``reward`` with one argument.
3. ``runtime``: the module is run and ``reward`` is called on the synthetic contexts of
   :func:`laenet.design.samples.sample_contexts` (a copy each, so it cannot change them), and the output
   checked: a float tensor of shape ``(E,)`` (or ``(rewards, components)`` with components of that shape),
   finite, and the context left unmodified.

Stages 2 and 3 run in an isolated child (:mod:`laenet.design.isolation`, task ``check`` of
:mod:`laenet.design.child`): this process never parses the candidate, and it takes from the child only a
verdict of fixed form (``ok``, ``stage``, a reason of at most :data:`MAX_REASON_CHARS` printable
characters), or its own view of how the child ended (timed out, killed by a signal).  The static rules are
the first, cheap filter with precise feedback for the model; the isolation is the security boundary.

:func:`check_response` / :func:`check_responses` run all three stages and return :class:`CheckResult`;
:func:`write_reward_module` saves an accepted candidate so that ``load_reward("FILE.py:reward")`` loads it.
"""

from __future__ import annotations

import ast
import builtins
import json
import os
import re
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields, replace
from functools import lru_cache
from pathlib import Path

import torch

from laenet.design.isolation import ChildLimits, Isolation
from laenet.design.samples import sample_contexts
from laenet.design.untrusted import plain_text
from laenet.errors import LaenetError
from laenet.rewards import RewardContext

MAX_ANSWER_CHARS = 65_536  # an answer (and so its code) beyond this is refused before it is parsed
MAX_REASON_CHARS = 300
CANDIDATE_FILE = "<candidate>"
STAGES = ("static", "runtime", "passed")
ALLOWED_IMPORTS = {"math": "math", "torch": "torch", "torch.nn": "torch.nn", "torch.nn.functional": "F"}
TORCH_NAMES = frozenset(
    {
        "abs",
        "amax",
        "amin",
        "arange",
        "argmax",
        "argmin",
        "argsort",
        "as_tensor",
        "atan2",
        "broadcast_to",
        "cat",
        "ceil",
        "clamp",
        "clamp_max",
        "clamp_min",
        "clip",
        "cos",
        "count_nonzero",
        "cummax",
        "cumsum",
        "diff",
        "div",
        "exp",
        "expm1",
        "finfo",
        "flatten",
        "floor",
        "full",
        "full_like",
        "gather",
        "hypot",
        "isfinite",
        "isinf",
        "isnan",
        "linspace",
        "log",
        "log10",
        "log1p",
        "log2",
        "logical_and",
        "logical_not",
        "logical_or",
        "logsumexp",
        "max",
        "maximum",
        "mean",
        "median",
        "min",
        "minimum",
        "nan_to_num",
        "norm",
        "ones",
        "ones_like",
        "pow",
        "prod",
        "quantile",
        "reciprocal",
        "relu",
        "remainder",
        "round",
        "rsqrt",
        "sigmoid",
        "sign",
        "sin",
        "softmax",
        "sort",
        "sqrt",
        "square",
        "stack",
        "std",
        "sub",
        "sum",
        "tanh",
        "tensor",
        "topk",
        "var",
        "where",
        "zeros",
        "zeros_like",
        "Tensor",
        "bool",
        "float",
        "float16",
        "float32",
        "float64",
        "double",
        "int32",
        "int64",
        "long",
        "pi",
        "e",
        "inf",
        "nn",
    }
)
NN_NAMES = frozenset({"functional"})
FUNCTIONAL_NAMES = frozenset(
    {
        "elu",
        "gelu",
        "hardtanh",
        "leaky_relu",
        "log_softmax",
        "logsigmoid",
        "normalize",
        "relu",
        "relu6",
        "sigmoid",
        "silu",
        "softmax",
        "softplus",
        "softsign",
        "tanh",
    }
)
MATH_NAMES = frozenset(
    {
        "atan2",
        "ceil",
        "copysign",
        "cos",
        "e",
        "erf",
        "exp",
        "expm1",
        "fabs",
        "floor",
        "hypot",
        "inf",
        "isclose",
        "isfinite",
        "isinf",
        "isnan",
        "log",
        "log10",
        "log1p",
        "log2",
        "pi",
        "pow",
        "sin",
        "sqrt",
        "tan",
        "tanh",
        "tau",
    }
)
TENSOR_NAMES = frozenset(
    {
        "T",
        "abs",
        "add",
        "all",
        "amax",
        "amin",
        "any",
        "argmax",
        "argmin",
        "argsort",
        "bool",
        "ceil",
        "clamp",
        "clamp_max",
        "clamp_min",
        "clip",
        "clone",
        "cos",
        "count_nonzero",
        "cumsum",
        "detach",
        "device",
        "diff",
        "dim",
        "div",
        "double",
        "dtype",
        "eq",
        "exp",
        "expand",
        "expand_as",
        "expm1",
        "fill_",
        "flatten",
        "float",
        "floor",
        "gather",
        "ge",
        "gt",
        "int",
        "is_floating_point",
        "isfinite",
        "isinf",
        "isnan",
        "item",
        "le",
        "log",
        "log10",
        "log1p",
        "log2",
        "logical_and",
        "logical_not",
        "logical_or",
        "logsumexp",
        "long",
        "lt",
        "masked_fill",
        "max",
        "maximum",
        "mean",
        "median",
        "min",
        "minimum",
        "mul",
        "nan_to_num",
        "ndim",
        "ne",
        "neg",
        "new_full",
        "new_ones",
        "new_tensor",
        "new_zeros",
        "norm",
        "numel",
        "pow",
        "prod",
        "quantile",
        "reciprocal",
        "relu",
        "remainder",
        "reshape",
        "round",
        "rsqrt",
        "shape",
        "sigmoid",
        "sign",
        "sin",
        "size",
        "softmax",
        "sort",
        "sqrt",
        "square",
        "squeeze",
        "std",
        "sub",
        "sum",
        "tanh",
        "to",
        "tolist",
        "topk",
        "type_as",
        "unsqueeze",
        "var",
        "view",
        "where",
        "zero_",
        "values",
        "indices",
        "eps",
        "tiny",
        "items",
        "keys",
        "get",
        "append",  # results, finfo, dicts and lists
    }
)
CONTEXT_FIELDS = frozenset(f.name for f in fields(RewardContext))
ALLOWED_BUILTINS = frozenset(
    {
        "abs",
        "all",
        "any",
        "bool",
        "dict",
        "divmod",
        "enumerate",
        "float",
        "int",
        "len",
        "list",
        "map",
        "max",
        "min",
        "pow",
        "range",
        "reversed",
        "round",
        "sorted",
        "str",
        "sum",
        "tuple",
        "zip",
        "True",
        "False",
        "None",
    }
)
RANDOM_NAMES = frozenset(
    {
        "rand",
        "rand_like",
        "randn",
        "randn_like",
        "randint",
        "randint_like",
        "randperm",
        "bernoulli",
        "multinomial",
        "normal",
        "poisson",
        "random",
        "distributions",
        "Generator",
        "uniform_",
        "normal_",
        "random_",
        "exponential_",
        "geometric_",
        "cauchy_",
        "log_normal_",
        "bernoulli_",
        "manual_seed",
        "seed",
    }
)
ALLOWED_NODES = (
    ast.Module,
    ast.Expr,
    ast.Import,
    ast.ImportFrom,
    ast.alias,
    ast.FunctionDef,
    ast.arguments,
    ast.arg,
    ast.Return,
    ast.Assign,
    ast.AugAssign,
    ast.AnnAssign,
    ast.For,
    ast.While,
    ast.If,
    ast.Pass,
    ast.Break,
    ast.Continue,
    ast.Assert,
    ast.BoolOp,
    ast.BinOp,
    ast.UnaryOp,
    ast.Compare,
    ast.Call,
    ast.keyword,
    ast.IfExp,
    ast.Attribute,
    ast.Subscript,
    ast.Slice,
    ast.Name,
    ast.Constant,
    ast.List,
    ast.Tuple,
    ast.Dict,
    ast.Set,
    ast.ListComp,
    ast.DictComp,
    ast.SetComp,
    ast.GeneratorExp,
    ast.comprehension,
    ast.Starred,
    ast.expr_context,
    ast.boolop,
    ast.operator,
    ast.unaryop,
    ast.cmpop,
)
TOP_LEVEL = (ast.Import, ast.ImportFrom, ast.FunctionDef, ast.Assign, ast.AnnAssign)
_FENCE = re.compile(r"```[ \t]*([\w+-]*)[^\n]*\n(.*?)(?:```|\Z)", re.S)
_DEFINES_REWARD = re.compile(r"^def\s+reward\s*\(", re.M)


@dataclass(frozen=True)
class SandboxLimits:
    """Limits and sample sizes of the runtime check; ``num_users`` should be the scenario's N.

    ``static_rules=False`` skips stage 2, so that tests can show that the isolation holds on its own.
    """

    time_s: float = 2.0  # wall time for the static rules, running the module and every call, once ready
    memory_mb: int = 512  # address space the candidate may add to the ready process
    startup_s: float = 300.0  # for starting the process (importing torch), not charged to the candidate
    num_envs: int = 8
    num_users: int = 4
    seed: int = 0
    static_rules: bool = True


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


# ---------------------------------------------------------------------------------------------- static
def _is_dunder(name: str) -> bool:
    return name.startswith("__") and name.endswith("__") and len(name) > 4


def _names_problem(names: frozenset[str], attr: str, owner: str, line: int | str) -> str | None:
    """Why ``owner.attr`` is not allowed, or None: private, random, or not in the owner's list."""
    if attr.startswith("_"):
        return f"private or dunder attribute '{attr}' (line {line}) is not allowed"
    if attr in RANDOM_NAMES:
        return f"random numbers ('{attr}', line {line}): the reward must be deterministic"
    allowed = attr in names or (attr.endswith("_") and attr[:-1] in names and owner == "a tensor")
    if not allowed:
        return (
            f"forbidden attribute '{attr}' (line {line}): only listed functions of math, torch and "
            f"torch.nn.functional, tensor methods and ctx fields may be used, and '{attr}' is not one of "
            f"them for {owner}"
        )
    return None


class _Rules(ast.NodeVisitor):
    """The allow-list; ``modules`` maps the names the code binds to a module (``torch``, ``F``, ...)."""

    OWNERS = {
        "torch": (TORCH_NAMES, "torch"),
        "torch.nn": (NN_NAMES, "torch.nn"),
        "F": (FUNCTIONAL_NAMES, "torch.nn.functional"),
        "math": (MATH_NAMES, "math"),
    }

    def __init__(self) -> None:
        self.modules: dict[str, str] = {}
        self.problem: str | None = None

    def fail(self, problem: str) -> None:
        if self.problem is None:
            self.problem = problem

    def module_of(self, node: ast.expr) -> str | None:
        """The module an expression names (``torch``, ``torch.nn``, ``F``, ``math``), or None."""
        if isinstance(node, ast.Name):
            return self.modules.get(node.id)
        if isinstance(node, ast.Attribute):
            parent = self.module_of(node.value)
            if parent == "torch" and node.attr == "nn":
                return "torch.nn"
            if parent == "torch.nn" and node.attr == "functional":
                return "F"
        return None

    def generic_visit(self, node: ast.AST) -> None:
        if self.problem is not None:
            return
        line = getattr(node, "lineno", "?")
        if not isinstance(node, ALLOWED_NODES):
            what = {
                ast.Global: "'global' statement",
                ast.Nonlocal: "'nonlocal' statement",
                ast.JoinedStr: "f-string",
                ast.Lambda: "lambda",
                ast.ClassDef: "class definition",
                ast.Yield: "yield",
                ast.YieldFrom: "yield",
                ast.Try: "try statement",
                ast.With: "with statement",
            }.get(type(node), f"'{type(node).__name__}'")
            return self.fail(f"{what} (line {line}) is not allowed in a reward")
        for name in (getattr(node, key, None) for key in ("id", "name", "arg", "asname")):
            if isinstance(name, str) and _is_dunder(name):
                return self.fail(f"dunder name '{name}' (line {line}) is not allowed")
        super().generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:  # noqa: N802 (ast.NodeVisitor's naming)
        for alias in node.names:
            if alias.name not in ALLOWED_IMPORTS:
                self._forbidden_import(alias.name, node.lineno)
                return
            if alias.asname is not None:
                self.modules[alias.asname] = ALLOWED_IMPORTS[alias.name]
            else:
                self.modules[alias.name.split(".")[0]] = ALLOWED_IMPORTS[alias.name.split(".")[0]]
        self.generic_visit(node)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:  # noqa: N802
        if node.module == "__future__" and node.level == 0:
            return
        module = "." * node.level + (node.module or "")
        if node.level or module not in ALLOWED_IMPORTS:
            self._forbidden_import(module, node.lineno)
            return
        names, owner = self.OWNERS[ALLOWED_IMPORTS[module]]
        for alias in node.names:
            if alias.name == "*":
                return self.fail(f"star import (line {node.lineno}): import the names you use")
            if problem := _names_problem(names, alias.name, owner, node.lineno):
                return self.fail(problem)
            bound = alias.asname or alias.name
            submodule = {("torch", "nn"): "torch.nn", ("torch.nn", "functional"): "F"}.get(
                (ALLOWED_IMPORTS[module], alias.name)
            )
            if submodule is not None:
                self.modules[bound] = submodule
        self.generic_visit(node)

    def _forbidden_import(self, module: str, line: int) -> None:
        top = module.split(".")[0]
        if top in ("torch", "math") and module not in ALLOWED_IMPORTS:
            names, owner = self.OWNERS["torch" if top == "torch" else "math"]
            attr = module.split(".")[1] if "." in module else module
            self.fail(
                _names_problem(names, attr, owner, line)
                or f"forbidden import '{module}' (line {line}): import math, torch or torch.nn.functional"
            )
            return
        self.fail(f"forbidden import '{module}' (line {line}): only math and torch may be imported")

    def visit_Name(self, node: ast.Name) -> None:  # noqa: N802
        if _is_dunder(node.id):
            return self.fail(f"dunder name '{node.id}' (line {node.lineno}) is not allowed")
        builtin = hasattr(builtins, node.id) and node.id not in self.modules
        if builtin and node.id not in ALLOWED_BUILTINS and isinstance(node.ctx, ast.Load):
            return self.fail(
                f"forbidden name '{node.id}' (line {node.lineno}): of the builtins only "
                f"{', '.join(sorted(ALLOWED_BUILTINS - {'True', 'False', 'None'}))} may be used"
            )
        self.generic_visit(node)

    def visit_Attribute(self, node: ast.Attribute) -> None:  # noqa: N802
        if not isinstance(node.ctx, ast.Load):
            return self.fail(f"assignment to attribute '{node.attr}' (line {node.lineno}) is not allowed")
        self.generic_visit(node)  # the innermost attribute of a chain first
        module = self.module_of(node.value)
        names, owner = self.OWNERS[module] if module else (TENSOR_NAMES | CONTEXT_FIELDS, "a tensor")
        if problem := _names_problem(names, node.attr, owner, node.lineno):
            self.fail(problem)


def _reward_problem(tree: ast.Module) -> str | None:
    defs = [s for s in tree.body if isinstance(s, (ast.FunctionDef, ast.AsyncFunctionDef)) and s.name == "reward"]
    if not defs:
        return "no top-level function named 'reward'"
    func = defs[-1]
    args = func.args
    positional = len(args.posonlyargs) + len(args.args)
    required = positional - len(args.defaults)
    if positional < 1 or required > 1 or any(d is None for d in args.kw_defaults):
        return f"'reward' must take exactly one argument (ctx), line {func.lineno}"
    return None


def static_check(code: str) -> str | None:
    """The first rule the code breaks, as a reason for the LLM, or None if it passes."""
    if len(code) > MAX_ANSWER_CHARS:
        return f"the code is {len(code)} characters long, more than the limit of {MAX_ANSWER_CHARS}"
    try:
        tree = ast.parse(code, filename=CANDIDATE_FILE)
    except SyntaxError as exc:
        return f"syntax error line {exc.lineno}: {exc.msg}"
    except (ValueError, RecursionError, MemoryError) as exc:
        return f"cannot be parsed: {type(exc).__name__}: {exc}"
    rules = _Rules()
    try:
        rules.visit(tree)
    except RecursionError:
        return "the code is nested too deeply"
    if rules.problem:
        return rules.problem
    for statement in tree.body:
        is_docstring = isinstance(statement, ast.Expr) and isinstance(statement.value, ast.Constant)
        if not isinstance(statement, TOP_LEVEL) and not is_docstring:
            return (
                f"top-level '{type(statement).__name__}' statement (line {statement.lineno}) is not allowed: "
                "only imports, constants and function definitions"
            )
    return _reward_problem(tree)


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
    if len(response) > MAX_ANSWER_CHARS:
        return CheckResult(
            False,
            f"the answer is {len(response)} characters long, more than the limit of "
            f"{MAX_ANSWER_CHARS}: write only the reward",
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


def write_reward_module(code: str, path: str | Path, header: str = "") -> Path:
    """Save checked code as a standalone module (``header`` as comment lines); returns the path.

    The file is loadable with ``laenet.rewards.load_reward(f"{path}:reward")``.  Code that breaks a static
    rule is refused (the code is at most :data:`MAX_ANSWER_CHARS` long, so parsing it here is bounded).
    """
    if problem := static_check(code):
        raise LaenetError(f"refusing to write a reward that fails the checks: {problem}")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    comment = "".join(f"# {line}".rstrip() + "\n" for line in header.splitlines())
    target.write_text(comment + ("\n" if comment else "") + code.strip() + "\n", encoding="utf-8")
    return target
