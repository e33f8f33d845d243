"""Imports run one way: every module of ``src/laenet`` imports only from its own layer or the layers below,
and the modules import no cycle, counting imports inside functions (docs/beyond-the-paper.md#layers-and-imports).

The commands (``laenet.commands``, ``laenet.cli``) import most of laenet inside their functions so that
``laenet --help`` stays fast; they are the top layer, so those imports cannot point upwards, and they are left
out of the cycle check.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

import laenet

ROOT = Path(laenet.__file__).parent

# lowest first; a module belongs to the layer of the longest prefix naming it or a package above it: the layers
# are the package's folders, and within design/ the sandbox lies below the designers, and both below the loop
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("base", ("laenet", "laenet.errors", "laenet.files", "laenet.parallel", "laenet.progress")),
    ("model", ("laenet.model",)),
    ("optim", ("laenet.optim",)),
    ("env", ("laenet.env",)),
    ("offline", ("laenet.offline",)),
    ("rl", ("laenet.rl",)),
    ("design.sandbox", ("laenet.design.sandbox",)),
    ("design.designers", ("laenet.design.designers",)),
    ("design", ("laenet.design",)),
    ("experiments", ("laenet.experiments",)),
    ("commands", ("laenet.commands", "laenet.cli")),
]
MAX_MODULE_LINES = 700
LAZY_OK = ("laenet.commands", "laenet.cli")  # lazy imports keep --help fast; left out of the cycle check


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in sorted(ROOT.rglob("*.py"))}


def within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def names(module: str, prefix: str) -> bool:
    """Whether ``prefix`` of :data:`LAYERS` names ``module`` (``laenet`` names only the package itself)."""
    return module == prefix if prefix == "laenet" else within(module, prefix)


def layer_of(module: str) -> int:
    """Index of the module's layer: the longest prefix that names it decides."""
    matches = [(len(p), i) for i, (_, prefixes) in enumerate(LAYERS) for p in prefixes if names(module, p)]
    if not matches:
        raise AssertionError(f"{module} belongs to no layer: add it to LAYERS in tests/test_imports.py")
    return max(matches)[1]


def imports(module: str) -> Iterator[tuple[str, int, bool]]:
    """``(imported laenet module, line, inside a function)`` for every import statement of ``module``."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    inside: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            inside.update(id(child) for child in ast.walk(node) if child is not node)
    for node in ast.walk(tree):
        lazy = id(node) in inside
        if isinstance(node, ast.Import):
            for alias in node.names:
                if within(alias.name, "laenet"):
                    yield alias.name, node.lineno, lazy
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            if not within(base, "laenet"):
                continue
            for alias in node.names:  # ``from laenet.model import streams`` imports a module
                sub = f"{base}.{alias.name}"
                yield (sub if sub in MODULES else base), node.lineno, lazy


GRAPH = {module: list(imports(module)) for module in MODULES}


def test_the_walk_sees_imports_inside_functions() -> None:
    found = {(target, lazy) for target, _, lazy in GRAPH["laenet.model.scenario"]}
    assert ("laenet.model.streams", True) in found and ("laenet.errors", False) in found
    assert all(target in MODULES for edges in GRAPH.values() for target, _, _ in edges)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down_the_layers(module: str) -> None:
    mine = layer_of(module)
    upward = [
        f"line {line}: {target} ({LAYERS[layer_of(target)][0]})"
        for target, line, _ in GRAPH[module]
        if layer_of(target) > mine
    ]
    assert not upward, f"{module} ({LAYERS[mine][0]}) imports from a layer above it: {'; '.join(upward)}"


def find_cycle(edges: dict[str, list[str]]) -> list[str] | None:
    """One cycle of the directed graph ``edges`` (``[a, b, ..., a]``), or None (depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in edges.get(node, []):
            if state.get(target) == 1:
                return path[path.index(target) :] + [target]
            if target not in state and (cycle := visit(target)) is not None:
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def cycle_edges(graph: dict[str, list[tuple[str, int, bool]]]) -> dict[str, list[str]]:
    """The import graph the cycle check walks: every import, but the lazy ones of the commands."""
    return {
        module: sorted(
            {t for t, _, lazy in edges if t != module and not (lazy and any(within(module, p) for p in LAZY_OK))}
        )
        for module, edges in graph.items()
    }


def test_no_import_cycle() -> None:
    cycle = find_cycle(cycle_edges(GRAPH))
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_checks_find_a_lazy_cycle_and_an_upward_import() -> None:
    """The checks themselves, on a made-up graph: scenario importing env.core inside a function (a cycle, as
    env.core imports scenario) and gym_env importing the experiments."""
    graph = {
        "laenet.model.scenario": [("laenet.env.core", 1, True)],
        "laenet.env.core": [("laenet.model.scenario", 1, False)],
        "laenet.commands.train": [("laenet.cli", 1, True)],
        "laenet.cli": [("laenet.commands.train", 1, True)],
    }
    assert find_cycle(cycle_edges(graph)) == ["laenet.env.core", "laenet.model.scenario", "laenet.env.core"]
    del graph["laenet.model.scenario"]
    assert find_cycle(cycle_edges(graph)) is None  # the commands' lazy imports are left out
    assert layer_of("laenet.env.gym_env") < layer_of("laenet.experiments.common")
    assert layer_of("laenet.rl.trainer") == layer_of("laenet.rl.methods") < layer_of("laenet.design.sandbox.child")
    assert (
        layer_of("laenet.design.sandbox.check")
        < layer_of("laenet.design.designers.evolve")
        < layer_of("laenet.design.loop")
    )
    assert layer_of("laenet.env") > layer_of("laenet")
    for unknown in ("elsewhere.module", "laenet.new_module"):
        with pytest.raises(AssertionError, match="belongs to no layer"):
            layer_of(unknown)


def test_every_module_of_the_package_lies_in_a_layer_folder() -> None:
    """The package root holds only the base modules and the command line's entry point; every other module lives
    in the folder of its layer."""
    root = {*LAYERS[0][1], "laenet.cli"}
    loose = [m for m in MODULES if m.count(".") == 1 and MODULES[m].name != "__init__.py" and m not in root]
    assert not loose, f"modules at the package root outside the base layer: {', '.join(loose)}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_module_is_longer_than_700_lines(module: str) -> None:
    lines = len(MODULES[module].read_text(encoding="utf-8").splitlines())
    assert lines <= MAX_MODULE_LINES, f"{module} has {lines} lines: split it by concern"
