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


def _committed_copy(tmp_path: Path) -> tuple[Path, str]:
    """A copy of the package, tasks and methods as the one commit of a new git repository, and its id."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    root = _copy_tree(tmp_path)

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=root, check=True, capture_output=True, text=True).stdout

    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "tree")
    return root, git("rev-parse", "--short=10", "HEAD").strip()


def test_a_commits_fingerprint_is_the_fingerprint_of_its_tree(tmp_path):
    root, sha = _committed_copy(tmp_path)
    assert fingerprint_at(sha, "ppo-fspa", root=root) == fingerprint("ppo-fspa", root=root)
    assert fingerprint_at(sha + "+dirty", "ppo-fspa", root=root) is None  # its changes are unknown
    assert fingerprint_at("0123456789", "ppo-fspa", root=root) is None  # not in this clone
    assert fingerprint_at(None, "ppo-fspa", root=root) is None


def test_a_file_added_to_the_package_leaves_a_commits_records_current_and_a_changed_one_does_not(tmp_path):
    root, sha = _committed_copy(tmp_path)
    assert records.changed_since(sha, root=root) == []
    assert records.changed_since("0123456789", root=root) is None  # not in this clone
    (root / "tltl_bench" / "algos" / "new_method.py").write_text("X = 1\n")  # new code nothing imports
    assert records.changed_since(sha, root=root) == []
    assert (
        fingerprint("ppo-fspa", root=root)["package"] != fingerprint_at(sha, "ppo-fspa", root=root)["package"]
    )
    (root / "tltl_bench" / "rl" / "shield").mkdir()  # a package that shadows the module rl/shield.py
    (root / "tltl_bench" / "rl" / "shield" / "__init__.py").write_text("")
    assert records.changed_since(sha, root=root) == ["tltl_bench/rl/shield/__init__.py"]
    shutil.rmtree(root / "tltl_bench" / "rl" / "shield")
    _touch(root / "tltl_bench" / "rl" / "product.py")
    (root / "tltl_bench" / "logic" / "kb.py").unlink()
    assert records.changed_since(sha, root=root) == ["tltl_bench/logic/kb.py", "tltl_bench/rl/product.py"]
    _touch(root / "tltl_bench" / "cli" / "runs.py")  # not numbers code
    assert records.changed_since(sha, root=root) == ["tltl_bench/logic/kb.py", "tltl_bench/rl/product.py"]


def test_a_file_that_joins_not_numbers_leaves_the_records_of_a_commit_that_counted_it_current(
    tmp_path, monkeypatch
):
    # A commit that still counted the PettingZoo front as numbers code made a record; the front then
    # joined NOT_NUMBERS and changed. The record's fingerprint is its commit's as that commit computed it.
    front = "tltl_bench/envs/pettingzoo.py"
    assert front in records.NOT_NUMBERS
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    root = _copy_tree(tmp_path)
    rec_py = root / "tltl_bench" / "bench" / "records.py"
    rec_py.write_text(rec_py.read_text().replace(f'    "{front}",\n', ""))
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    for args in (["init", "-q"], ["add", "."], ["commit", "-q", "-m", "then"]):
        subprocess.run([*git, *args], cwd=root, check=True, capture_output=True)
    sha = subprocess.run(["git", "rev-parse", "--short=10", "HEAD"], cwd=root, check=True,
                         capture_output=True, text=True).stdout.strip()  # fmt: skip
    then = fingerprint_at(sha, "ppo-fspa", root=root, as_then=True)
    assert then is not None and then != fingerprint_at(sha, "ppo-fspa", root=root)  # it counted the front
    rec_py.write_text((ROOT / "tltl_bench" / "bench" / "records.py").read_text())  # the front joins the list
    _touch(root / front)
    monkeypatch.setattr(records, "_ROOT", root)
    rec = {"method": "ppo-fspa", "commit": sha, "code": then}
    assert stale_parts(rec, fingerprint("ppo-fspa", root=root)) == []
    _touch(root / "tltl_bench" / "rl" / "shield.py")
    assert stale_parts(rec, fingerprint("ppo-fspa", root=root)) == [
        (None, f"training made at {sha}; tltl_bench/rl/shield.py changed since")
    ]


def test_a_part_made_by_a_commit_whose_files_are_all_unchanged_is_current(monkeypatch):
    # the checkout's package has gained a file since the record's commit: still current
    now = fingerprint("ppo-fspa")
    then = {**now, "package": "1" * 16}
    rec = {"method": "ppo-fspa", "commit": "abc", "code": then}
    monkeypatch.setattr(
        records,
        "fingerprint_at",
        lambda sha, method, root=None, as_then=False: then if sha == "abc" else None,
    )
    monkeypatch.setattr(records, "changed_since", lambda sha, root=None, blobs=None: [])
    assert stale_parts(rec) == []
    monkeypatch.setattr(records, "changed_since", lambda sha, root=None, blobs=None: ["tltl_bench/rl/qp.py"])
    assert stale_parts(rec) == [(None, "training made at abc; tltl_bench/rl/qp.py changed since")]
    # a fingerprint that is not its commit's (made with uncommitted changes) is not vouched for by the commit
    rec["code"] = {**now, "package": "2" * 16}
    assert stale_parts(rec) == [(None, "training made at abc; the package changed since")]
    # nor is a change to the task files or the method file, whatever the package
    rec["code"] = {**then, "tasks": "3" * 16}
    assert "the package and the task files changed" in stale_reason(rec)


def test_the_package_discovers_none_of_its_modules_at_run_time():
    # What lets a file added to the package leave records current (`records.changed_since`): a module
    # runs only when code names it in an import statement.
    import ast

    loaders = {"import_module", "iter_modules", "walk_packages", "run_module", "run_path",
               "spec_from_file_location", "module_from_spec"}  # fmt: skip
    builtins = {"__import__", "exec", "eval", "compile"}
    found = []
    for path in sorted((ROOT / "tltl_bench").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                func = node.func
                name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
                if name in loaders or (isinstance(func, ast.Name) and name in builtins):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} {name}")
            elif isinstance(node, (ast.Import, ast.ImportFrom)) and {
                *(a.name for a in node.names),
                getattr(node, "module", None),
            } & {"pkgutil", "runpy"}:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {ast.unparse(node)}")
    assert found == []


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
