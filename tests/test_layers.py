"""The package's layering, read from its source (ast), so that it stays visible and checked.

Layers, bottom to top: the maths (the top-level modules), ``avoid``, ``robots``, ``io``,
``jobs``. A module may import its own layer and the layers below it, never above; the
maths imports nothing from any wing. There is no import cycle between modules, and no
module is longer than ~600 lines.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchpromp"
# What each layer may import (besides itself and the maths).
ALLOWED = {
    "maths": set(),
    "avoid": set(),
    "robots": {"avoid"},
    "io": {"avoid", "robots"},
    "jobs": {"avoid", "robots", "io"},
}
MAX_LINES = 600


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) > 2 or (len(parts) == 2 and parts[1] in ALLOWED):
        return parts[1]
    return "maths"  # torchpromp itself and its top-level modules


def _imports(module: str, path: Path) -> set[str]:
    """Every torchpromp module ``module`` imports, at any depth of its body (lazy
    imports inside functions count: they are still dependencies)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    # imports for type checkers only are not dependencies at run time
    typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
                   and ast.unparse(block.test).endswith("TYPE_CHECKING")
                   for stmt in block.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "torchpromp"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "torchpromp":
                continue
            # `from . import robots` names a module, `from .promp import ProMP` a symbol
            found.add(target)
            found |= {f"{target}.{a.name}" for a in node.names}
    known = _modules()
    return {m for m in found if m in known and m != module}


MODULES = _modules()
GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def test_the_walker_sees_the_wings():
    layers = {_layer(m) for m in MODULES}
    assert layers == set(ALLOWED), layers
    assert "torchpromp.promp" in GRAPH["torchpromp.contextual"]
    assert "torchpromp.avoid.result" in GRAPH["torchpromp.avoid.api"]


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m != "torchpromp"))
def test_module_imports_only_its_layer_and_below(module):
    layer = _layer(module)
    bad = sorted(dep for dep in GRAPH[module]
                 if (dep_layer := _layer(dep)) != layer and dep_layer != "maths"
                 and dep_layer not in ALLOWED[layer] and dep != "torchpromp")
    assert not bad, f"{module} ({layer}) imports {bad} from a layer above it"


def test_the_package_root_imports_wings_lazily():
    """``import torchpromp`` must not load pytorch-kinematics, lerobot or the jobs: the
    root imports the maths and ``avoid`` only (the rest through ``__getattr__``)."""
    eager = {_layer(d) for d in GRAPH["torchpromp"]}
    assert eager <= {"maths", "avoid"}, eager


def test_no_import_cycle():
    graph = {m: {d for d in deps if d != "torchpromp"} for m, deps in GRAPH.items()
             if m != "torchpromp"}
    # a package's __init__ re-exporting its own modules is not a cycle with them
    for m in graph:
        graph[m] = {d for d in graph[m] if not d.startswith(m + ".")}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                cycle = [*stack[stack.index(d):], d]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_module_is_short_enough_to_read(module):
    n = len(MODULES[module].read_text().splitlines())
    assert n <= MAX_LINES, f"{module} has {n} lines (limit {MAX_LINES}): split it by concept"
