"""The static rules of a code candidate (stage 2 of :mod:`laenet.design.sandbox`): :func:`static_check`
parses it with :mod:`ast` and applies an allow-list of imports, module attributes, tensor methods,
:class:`~laenet.rewards.RewardContext` fields and builtins, and of the syntax a reward needs (no dunder
names, private attributes, classes, lambdas, ``try``/``with``, f-strings, ``global``/``nonlocal``; only
imports, constants and functions at the top level, and a function ``reward`` with one argument).

They are the first, cheap filter with precise feedback for the model; the isolation of
:mod:`laenet.design.isolation` is the security boundary. They run in the check child, never in laenet's
own process.
"""

from __future__ import annotations

import ast
import builtins
from dataclasses import fields

from laenet.rewards import RewardContext

MAX_ANSWER_CHARS = 65_536  # an answer (and so its code) beyond this is refused before it is parsed
CANDIDATE_FILE = "<candidate>"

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
