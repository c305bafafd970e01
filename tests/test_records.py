"""Records know the code behind their numbers: the fingerprint follows the package, the task files and
the method file (not the command line, the records, the leaderboard or the figures); a commit's
fingerprint is its working tree's; a record made in part by other code is stale, and the runner and the
leaderboard act on that."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from tltl_bench.bench import records
from tltl_bench.bench.leaderboard import write_leaderboard
from tltl_bench.bench.records import fingerprint, fingerprint_at, stale_parts, stale_reason
from tltl_bench.bench.runner import run_one

ROOT = Path(__file__).resolve().parent.parent


def _copy_tree(dst: Path) -> Path:
    for top in ("tltl_bench", "tasks", "baselines"):
        shutil.copytree(ROOT / top, dst / top, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def _touch(path: Path) -> None:
    path.write_text(path.read_text() + "\n# an edit\n")


def test_the_fingerprint_follows_the_code_that_makes_the_numbers_and_nothing_else(tmp_path):
    root = _copy_tree(tmp_path)
    first = fingerprint("ppo-fspa", root=root)
    assert first == fingerprint("ppo-fspa") and all(first.values())
    for rel in records.NOT_NUMBERS:  # the command line, the runner, records, leaderboard and figures
        _touch(root / rel)
    (root / "tltl_bench" / "rl" / "__pycache__").mkdir(exist_ok=True)
    (root / "tltl_bench" / "rl" / "__pycache__" / "shield.cpython-311.pyc").write_bytes(b"\0")
    assert fingerprint("ppo-fspa", root=root) == first
    _touch(root / "tltl_bench" / "rl" / "shield.py")
    second = fingerprint("ppo-fspa", root=root)
    assert second["package"] != first["package"] and second["tasks"] == first["tasks"]
    _touch(root / "tasks" / "nav2d.tltl")
    third = fingerprint("ppo-fspa", root=root)
    assert third["tasks"] != second["tasks"] and third["method"] == first["method"]
    _touch(root / "baselines" / "ppo-fspa.toml")
    fourth = fingerprint("ppo-fspa", root=root)
    assert fourth["method"] != first["method"] and fourth["package"] == third["package"]
    assert fingerprint("ppo-fspa-kb", root=root)["method"] == fingerprint("ppo-fspa-kb")["method"]


def test_a_commits_fingerprint_is_the_fingerprint_of_its_tree(tmp_path):
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    root = _copy_tree(tmp_path)

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=root, check=True, capture_output=True, text=True).stdout

    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "tree")
    sha = git("rev-parse", "--short=10", "HEAD").strip()
    assert fingerprint_at(sha, "ppo-fspa", root=root) == fingerprint("ppo-fspa", root=root)
    assert fingerprint_at(sha + "+dirty", "ppo-fspa", root=root) is None  # its changes are unknown
    assert fingerprint_at("0123456789", "ppo-fspa", root=root) is None  # not in this clone
    assert fingerprint_at(None, "ppo-fspa", root=root) is None


def test_a_record_is_stale_where_any_part_of_it_was_made_by_other_code():
    now = fingerprint("ppo-fspa")
    old = {**now, "package": "0" * 16}
    rec = {"method": "ppo-fspa", "commit": "abc", "code": now,
           "evaluation": [{"label": "path", "commit": "abc", "code": now}]}  # fmt: skip
    assert stale_parts(rec) == [] and stale_reason(rec) is None
    rec["evaluation"].append({"label": "robosuite", "commit": "def", "code": old})
    assert stale_parts(rec) == [("robosuite", "evaluation robosuite made at def; the package changed since")]
    rec["budgets"] = [{"from_frames": 1024, "commit": "abc", "code": {**now, "method": "x", "tasks": "y"}}]
    (label, why), _ = stale_parts(rec)
    assert label is None and "resumed at 1,024 frames" in why and "the task files and the method file" in why
    unknown = {"method": "ppo-fspa", "commit": "abc1234567+dirty"}  # no fingerprint and uncommitted changes
    assert "no fingerprint" in stale_reason(unknown)


def test_the_runner_makes_again_what_other_code_made_unless_told_to_keep_it(tmp_path):
    runs, heard = tmp_path / "runs", []
    first = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    assert first["code"] == fingerprint("ppo-fspa-cbf-kb") and first["evaluation"][0]["code"] == first["code"]
    path = runs / "nav2d" / "ppo-fspa-cbf-kb" / "seed0" / "record.json"

    def rewrite(change) -> None:
        rec = json.loads(path.read_text())
        change(rec)
        path.write_text(json.dumps(rec))

    # an evaluation made by other code is made again from the checkpoint; the training stays
    rewrite(lambda rec: rec["evaluation"][0].update(code={**rec["code"], "package": "0" * 16}, commit="x"))
    again = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256, notice=heard.append)
    assert again["started"] == first["started"] and again["curves"] == first["curves"]
    assert again["evaluation"][0]["code"] == first["code"] and again["evaluation"][0]["commit"] != "x"
    assert heard and "evaluation(s) default made again" in heard[-1]

    # a training made by other code: kept when asked, else made again from the start
    rewrite(lambda rec: rec.update(code={**rec["code"], "tasks": "0" * 16}))
    kept = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256, keep_stale=True, notice=heard.append)
    assert kept["finished"] == again["finished"] and "kept" in heard[-1]
    rows = write_leaderboard(runs, tmp_path / "marked")
    assert rows and all(r["stale"] == 1 for r in rows)
    assert "ppo-fspa-cbf-kb (stale: 1)" in (tmp_path / "marked" / "leaderboard.md").read_text()
    assert write_leaderboard(runs, tmp_path / "strict", strict=True) == []
    md = (tmp_path / "strict" / "leaderboard.md").read_text()
    assert "Left out, made by other code" in md and "the task files changed since" in md

    remade = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256, notice=heard.append)
    assert "made again from the start" in heard[-1] and remade["code"] == first["code"]
    assert remade["status"] == "done" and "budgets" not in remade
    assert stale_reason(json.loads(path.read_text())) is None
