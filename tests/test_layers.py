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
