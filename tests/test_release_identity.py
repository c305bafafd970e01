"""This code computes, bit for bit, what the reference release computed (`benchmarks/compare_release.py`).

The small probes (`benchmarks/release_probe.py`) run in this checkout and in the reference commit's tree,
each in a process of its own: shielded nav2d and path-kitchen steps, the scripted expert's episode in
both kitchens, the batched QP solver and PIQP, and a tiny PPO run. A restructuring that changes one bit
of what any of them returns fails here, with the first step that differs.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import compare_release  # noqa: E402


def _history_has(ref: str) -> bool:
    if shutil.which("git") is None:
        return False
    out = subprocess.run(["git", "cat-file", "-e", f"{ref}^{{commit}}"], cwd=ROOT, capture_output=True)
    return out.returncode == 0


def test_the_probes_compute_what_the_reference_release_computed():
    if not _history_has(compare_release.REFERENCE):
        pytest.skip(f"the reference commit {compare_release.REFERENCE} is not in this checkout's history")
    result = compare_release.compare(compare_release.REFERENCE, "small")
    assert set(result["probes"]) == {"nav2d", "path", "path-expert", "robosuite-expert", "qp", "ppo"}
    assert result["identical"], f"differs from {compare_release.REFERENCE}: {result['differences']}"


def test_a_changed_bit_is_found_at_its_step():
    ours = {"nav2d": {"steps": ["a", "b", "c"], "all": "x"}, "qp": {"problems": {"2x3": "p"}, "all": "q"}}
    theirs = {"nav2d": {"steps": ["a", "b", "d"], "all": "y"}, "qp": {"problems": {"2x3": "r"}, "all": "s"}}
    assert compare_release.differences(ours, theirs) == {
        "nav2d": "step 2 differs",
        "qp": "differs in problems",
    }
    assert compare_release.differences(ours, ours) == {}
    assert compare_release.differences(ours, {"nav2d": ours["nav2d"]}) == {"qp": "missing in the reference"}
