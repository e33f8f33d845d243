"""The static rules of a code candidate (stage 2 of :mod:`laenet.design.sandbox.check`): :func:`static_check`
parses it with :mod:`ast` and applies an allow-list of imports, module attributes, tensor methods,
:class:`~laenet.model.rewards.RewardContext` fields and builtins, and of the syntax a reward needs (no dunder
names, private attributes, classes, lambdas, ``try``/``with``, f-strings, ``global``/``nonlocal``; only
imports, constants and functions at the top level, and a function ``reward`` with one argument).

Names resolve the same in every scope, so that each rule sees what the code will call: a builtin's name is
never bound (assigned, imported, a parameter, a function), and a name an import binds is bound to that one
module and nothing else.  Top-level values and parameter defaults are immutable constants (numbers,
strings, tuples and ``math`` of them), so a reward keeps no state from one call to the next.

They are the first, cheap filter with precise feedback for the model; the isolation of
:mod:`laenet.design.sandbox.isolation` is the security boundary. They run in the check child, never in laenet's
own process.
"""

from __future__ import annotations

import ast
import builtins
from collections.abc import Iterator
from dataclasses import fields

from laenet.model.rewards import PROVENANCE_MARK, RewardContext

MAX_CODE_ANSWER_CHARS = 65_536  # an answer (and so its code) beyond this is refused before it is parsed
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


BUILTIN_NAMES = frozenset(vars(builtins))  # the names that resolve to a builtin wherever they are not bound
MATH_CONSTANTS = frozenset({"pi", "e", "inf", "tau"})  # module attributes a top-level constant may name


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


def _imported_module(node: ast.Import | ast.ImportFrom, alias: ast.alias) -> str | None:
    """The module (a key of :attr:`_Rules.OWNERS`) that ``alias`` binds, or None for a function or a class."""
    if isinstance(node, ast.Import):
        top = alias.name if alias.asname is not None else alias.name.split(".")[0]
        return ALLOWED_IMPORTS.get(top)
    module = ALLOWED_IMPORTS.get(node.module or "")
    return {("torch", "nn"): "torch.nn", ("torch.nn", "functional"): "F"}.get((module or "", alias.name))


def _bindings(tree: ast.AST) -> Iterator[tuple[str, int, str | None, str]]:
    """Every name the code binds: ``(name, line, module, how)``, ``module`` the module an import binds it to
    (None for every other binding)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and not isinstance(node.ctx, ast.Load):
            yield node.id, node.lineno, None, "assigned"
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            yield node.name, node.lineno, None, "defined"
        elif isinstance(node, ast.arg):
            yield node.arg, node.lineno, None, "a parameter"
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            if isinstance(node, ast.ImportFrom) and node.module == "__future__":
                continue
            for alias in node.names:
                bound = alias.asname or alias.name.split(".")[0]
                yield bound, node.lineno, _imported_module(node, alias), "imported"


def _binding_problem(tree: ast.AST) -> tuple[str | None, dict[str, str]]:
    """Why the code's names would not resolve the same in every scope, or None, and the module of each
    name an import binds."""
    modules: dict[str, tuple[str | None, int]] = {}
    others: dict[str, tuple[int, str]] = {}
    for name, line, module, how in _bindings(tree):
        if name in BUILTIN_NAMES:
            return (
                f"the builtin name '{name}' is {how} (line {line}): a builtin's name may not be rebound "
                "anywhere in the file; choose another name",
                {},
            )
        if how == "imported":
            previous = modules.setdefault(name, (module, line))
            if previous[0] != module:
                return f"'{name}' is imported as two different things (lines {previous[1]} and {line})", {}
        else:
            others.setdefault(name, (line, how))
    for name, (_, line) in modules.items():
        if name in others:
            other_line, how = others[name]
            return (
                f"'{name}' is both imported (line {line}) and {how} (line {other_line}): an imported name may "
                "not be bound to anything else",
                {},
            )
    return None, {name: module for name, (module, _) in modules.items() if module is not None}


def _constant_problem(node: ast.expr, constants: set[str], modules: dict[str, str], where: str) -> str | None:
    """Why ``node`` is not an immutable constant (a number, a string, a tuple, ``math`` of them), or None."""
    if isinstance(node, ast.Constant):
        return None
    if isinstance(node, ast.Tuple):
        return next((p for e in node.elts if (p := _constant_problem(e, constants, modules, where))), None)
    if isinstance(node, ast.UnaryOp):
        return _constant_problem(node.operand, constants, modules, where)
    if isinstance(node, ast.BinOp):
        return _constant_problem(node.left, constants, modules, where) or _constant_problem(
            node.right, constants, modules, where
        )
    if isinstance(node, ast.Name) and node.id in constants:
        return None
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
        if modules.get(node.value.id) in ("math", "torch") and node.attr in MATH_CONSTANTS:
            return None
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and isinstance(node.func.value, ast.Name):
        if modules.get(node.func.value.id) == "math" and not node.keywords:
            return next((p for a in node.args if (p := _constant_problem(a, constants, modules, where))), None)
    return (
        f"{where} (line {node.lineno}) must be an immutable constant (a number, a string, a tuple, math of them): "
        "a reward keeps no state between calls"
    )


def _state_problem(tree: ast.Module, modules: dict[str, str]) -> str | None:
    """Why the module could keep state between calls (a mutable top-level value or parameter default)."""
    constants: set[str] = set()
    for statement in tree.body:
        if isinstance(statement, (ast.Assign, ast.AnnAssign)) and statement.value is not None:
            if problem := _constant_problem(statement.value, constants, modules, "a top-level value"):
                return problem
            targets = statement.targets if isinstance(statement, ast.Assign) else [statement.target]
            constants |= {t.id for t in targets if isinstance(t, ast.Name)}
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef):
            defaults = [*node.args.defaults, *(d for d in node.args.kw_defaults if d is not None)]
            for default in defaults:
                if problem := _constant_problem(default, constants, modules, "a parameter's default"):
                    return problem
    return None


class _Rules(ast.NodeVisitor):
    """The allow-list; ``modules`` maps the names the imports bind to a module (``torch``, ``F``, ...), the
    same in every scope (:func:`_binding_problem`)."""

    OWNERS = {
        "torch": (TORCH_NAMES, "torch"),
        "torch.nn": (NN_NAMES, "torch.nn"),
        "F": (FUNCTIONAL_NAMES, "torch.nn.functional"),
        "math": (MATH_NAMES, "math"),
    }

    def __init__(self, modules: dict[str, str]) -> None:
        self.modules = modules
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
        if node.id in BUILTIN_NAMES and node.id not in ALLOWED_BUILTINS and isinstance(node.ctx, ast.Load):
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
    if len(code) > MAX_CODE_ANSWER_CHARS:
        return f"the code is {len(code)} characters long, more than the limit of {MAX_CODE_ANSWER_CHARS}"
    if PROVENANCE_MARK in code:
        return f"the text '{PROVENANCE_MARK}' is laenet's own mark of who wrote a file and may not appear in a reward"
    try:
        tree = ast.parse(code, filename=CANDIDATE_FILE)
    except SyntaxError as exc:
        return f"syntax error line {exc.lineno}: {exc.msg}"
    except (ValueError, RecursionError, MemoryError) as exc:
        return f"cannot be parsed: {type(exc).__name__}: {exc}"
    try:
        binding, modules = _binding_problem(tree)
        rules = _Rules(modules)
        rules.visit(tree)
    except RecursionError:
        return "the code is nested too deeply"
    if rules.problem or binding:  # the allow-list's reason first: it names the forbidden thing itself
        return rules.problem or binding
    for statement in tree.body:
        is_docstring = isinstance(statement, ast.Expr) and isinstance(statement.value, ast.Constant)
        if not isinstance(statement, TOP_LEVEL) and not is_docstring:
            return (
                f"top-level '{type(statement).__name__}' statement (line {statement.lineno}) is not allowed: "
                "only imports, constants and function definitions"
            )
    return _state_problem(tree, modules) or _reward_problem(tree)
