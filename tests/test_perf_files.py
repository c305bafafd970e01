"""The README's speed figures come from the committed benchmark records (`results/perf/*.json`, written
by `make perf`): each file has its command, machine, versions and commit, each figure its median, min
and max over its repeats, and every figure a file marks as quoted appears in the README's Performance
section as the file gives it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from perf import quoted_text  # noqa: E402

FILES = sorted((ROOT / "results" / "perf").glob("*.json"))


def _performance_section() -> str:
    text = (ROOT / "README.md").read_text()
    start = text.index("\n## Performance")
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else None]


def test_there_are_benchmark_records():
    assert FILES, "results/perf/ holds no benchmark record: `make perf` writes them"


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_a_benchmark_record_says_how_it_was_made_and_how_much_it_spread(path):
    rec = json.loads(path.read_text())
    assert rec["command"] and rec["commit"] and rec["versions"]["torch"]
    assert not rec["commit"].endswith("+dirty"), "made with uncommitted changes: its code is not on record"
    assert rec["code"]["package"] and rec["code"]["tasks"], "no fingerprint of the code it timed"
    assert rec["machine"]["cores"] >= 1 and rec["machine"]["torch_threads"] >= 1
    for name, fig in rec["figures"].items():
        assert fig["min"] <= fig["median"] <= fig["max"], name
        if fig["unit"] == "bool":  # a check, not a timing: one yes or no (compare_release's identity)
            assert fig["repeats"] == len(fig["samples"]) == 1 and fig["samples"][0] in (0.0, 1.0), name
            continue
        assert fig["repeats"] == len(fig["samples"]) >= (3 if fig["unit"] == "ratio" else 5), name


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_the_readme_quotes_the_benchmark_records(path):
    section = _performance_section()
    rec = json.loads(path.read_text())
    missing = [f"{name}: {quoted_text(fig)}" for name, fig in rec["figures"].items()
               if fig["quoted"] and quoted_text(fig) not in section]  # fmt: skip
    assert not missing, f"the README's Performance section does not give {missing} (from {path.name})"
