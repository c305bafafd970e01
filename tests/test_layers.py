"""The layers import one way only: util → qp → logic → automata → rl → envs → algos → bench → cli.

The util, qp, logic, automata and rl (reward, shield) layers never import a simulator or PettingZoo.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "tltl_bench"
ORDER = ["util", "qp", "logic", "automata", "rl", "envs", "algos", "bench", "cli"]
SIMULATORS = ("mujoco", "robosuite", "pettingzoo", "gymnasium", "torchrl")


def imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def layer_of(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


@pytest.mark.parametrize("layer", ORDER[:-1])
def test_no_layer_imports_a_later_one(layer):
    later = ORDER[ORDER.index(layer) + 1 :]
    root = PACKAGE / layer
    files = sorted(root.rglob("*.py")) if root.is_dir() else [root.with_suffix(".py")]
    assert all(p.is_file() for p in files) and files, f"no layer {layer} in the package"
    for path in files:
        for name in imports_of(path):
            parts = name.split(".")
            if parts[0] == "tltl_bench" and len(parts) > 1:
                assert parts[1] not in later, (
                    f"{path.relative_to(PACKAGE)} imports {name} ({parts[1]} is above {layer})"
                )


@pytest.mark.parametrize("layer", ["util", "qp", "logic", "automata", "rl"])
def test_core_layers_never_import_a_simulator(layer):
    for path in sorted((PACKAGE / layer).rglob("*.py")):
        for name in imports_of(path):
            assert name.split(".")[0] not in SIMULATORS, f"{path.relative_to(PACKAGE)} imports {name}"


def test_importing_the_core_loads_no_simulator():
    code = (
        "import sys, tltl_bench.logic, tltl_bench.automata, tltl_bench.rl.product, tltl_bench.rl.shield;"
        f"bad = [m for m in {SIMULATORS!r} if m in sys.modules]; print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == ""


def module_graph() -> dict[str, set[str]]:
    """Every module of the package → the package modules it imports (anywhere in it, functions too):
    ``from a.b import c`` names the module ``a.b.c`` where there is one, else ``a.b``."""
    root = PACKAGE.parent

    def module_name(path: Path) -> str:
        parts = path.relative_to(root).with_suffix("").parts
        return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)

    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                edges.update(a.name for a in node.names if a.name in modules)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    edges.add(sub if sub in modules else node.module)
        graph[name] = {e for e in edges if e in modules and e != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_module_imports_one_that_imports_it_back():
    assert cycles(module_graph()) == []


def test_a_circle_of_imports_is_found():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
