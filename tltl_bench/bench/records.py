"""Run records: one JSON file per (task, method, seed), written atomically.

A record holds everything a leaderboard needs and everything needed to trust it: the configuration,
package versions, machine, commit, the fingerprint of the code behind its numbers (`fingerprint`), seed,
training curves (return, success, minimum CBF value, shield
interventions and correction, QP fallbacks, violations) and the final evaluation. Leaderboards and
figures are computed from records only.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import os
import platform
import subprocess
import tempfile
import time
from importlib import metadata
from pathlib import Path

SCHEMA = 1
_PACKAGES = ("tltl-bench", "torch", "torchrl", "tensordict", "numpy", "mujoco", "robosuite", "pettingzoo", "dd",
             "qpsolvers", "piqp", "lark")  # fmt: skip


def write_json_atomic(path: str | Path, data: dict) -> None:
    """Write JSON so that a crash leaves either the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1, allow_nan=False, default=_jsonable)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _jsonable(x):
    if hasattr(x, "item"):
        return x.item()
    if isinstance(x, (set, tuple)):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def read_json(path: str | Path) -> dict:
    return json.loads(Path(path).read_text())


def versions() -> dict[str, str | None]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def machine() -> dict[str, object]:
    return {
        "system": platform.system(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "cpus": os.cpu_count(),
    }


NOT_CODE = (":(exclude)results", ":(exclude)*.md")
"""What `commit` does not count as a change to the code: the results (a suite re-made in place rewrites
its committed records and leaderboards as it goes) and the documentation."""


_ROOT = Path(__file__).resolve().parent.parent.parent


def code_changes() -> list[str]:
    """The tracked files whose changes `commit` counts (all but `NOT_CODE`), as ``git status --porcelain``
    lines; raises OSError or SubprocessError outside git."""
    out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", *NOT_CODE],
                         cwd=_ROOT, capture_output=True, text=True, check=True, timeout=5).stdout  # fmt: skip
    return [line for line in out.splitlines() if line.strip()]


def commit() -> str | None:
    """The git commit of the working tree (with `+dirty` if its code has changes: `code_changes`), or
    None outside git."""
    try:
        sha = subprocess.run(["git", "rev-parse", "--short=10", "HEAD"], cwd=_ROOT, capture_output=True,
                             text=True, check=True, timeout=5).stdout.strip()  # fmt: skip
        return sha + ("+dirty" if code_changes() else "")
    except (OSError, subprocess.SubprocessError):
        return None


# -- the code behind a record's numbers ------------------------------------------------------------------
NOT_NUMBERS = (
    "tltl_bench/cli/__init__.py",
    "tltl_bench/cli/runs.py",
    "tltl_bench/cli/spec.py",
    "tltl_bench/cli/usage.py",
    "tltl_bench/bench/runner.py",
    "tltl_bench/bench/ray_executor.py",
    "tltl_bench/bench/records.py",
    "tltl_bench/bench/leaderboard.py",
    "tltl_bench/bench/aggregate.py",
    "tltl_bench/bench/figures.py",
    "tltl_bench/gym.py",
    "tltl_bench/envs/pettingzoo.py",
    "tltl_bench/envs/fast.py",
    "tltl_bench/envs/kitchen/path_model.py",
)
"""The package's files that make no number of a record: the command line, the runner and its Ray
executor (they choose what runs, and where; the seeds and options they pass are in each record), the records, the leaderboard, its
aggregate statistics and the figures; the Gymnasium registrations, which no run imports
(`tests/test_gym.py`); and the PettingZoo front with its fast step and the path kitchen's N = 1 model under it, through which no run
steps (`tests/test_clients.py`).
A change to them leaves every record current."""


def _is_numbers_code(path: str, not_numbers: tuple[str, ...] = NOT_NUMBERS) -> bool:
    return path.startswith("tltl_bench/") and path not in not_numbers and "__pycache__" not in path


def _blob(data: bytes) -> str:
    """git's id of a file's content (``git hash-object``), so that a working tree and a commit compare."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def _digest(blobs: dict[str, str]) -> str | None:
    if not blobs:
        return None
    h = hashlib.sha256()
    for path in sorted(blobs):
        h.update(f"{path} {blobs[path]}\n".encode())
    return h.hexdigest()[:16]


def _fingerprint(
    blobs: dict[str, str], method: str, not_numbers: tuple[str, ...] = NOT_NUMBERS
) -> dict[str, str | None]:
    return {
        "package": _digest({p: b for p, b in blobs.items() if _is_numbers_code(p, not_numbers)}),
        "tasks": _digest({p: b for p, b in blobs.items() if p.startswith("tasks/")}),
        "method": blobs.get(f"baselines/{method}.toml"),
    }


def _tree_blobs(root: Path) -> dict[str, str]:
    out = {}
    for top in ("tltl_bench", "tasks"):
        for path in sorted((root / top).rglob("*")):
            rel = path.relative_to(root).as_posix()
            if path.is_file() and "__pycache__" not in rel and not rel.endswith(".pyc"):
                out[rel] = _blob(path.read_bytes())
    return out


def fingerprint(method: str, root: Path | None = None) -> dict[str, str | None]:
    """The fingerprint of the code a run of `method` gets its numbers from, in the working tree: content
    hashes of the package (less `NOT_NUMBERS`), of the task files (``tasks/``) and of the method's file
    (``baselines/<method>.toml``; None for a method without one)."""
    root = _ROOT if root is None else root
    blobs = _tree_blobs(root)
    method_file = root / "baselines" / f"{method}.toml"
    if method_file.is_file():
        blobs[f"baselines/{method}.toml"] = _blob(method_file.read_bytes())
    return _fingerprint(blobs, method)


@functools.lru_cache(maxsize=64)
def _commit_blobs(sha: str, root: Path) -> tuple[tuple[str, str], ...] | None:
    try:
        out = subprocess.run(["git", "ls-tree", "-r", sha, "--", "tltl_bench", "tasks", "baselines"],
                             cwd=root, capture_output=True, text=True, check=True, timeout=10).stdout  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    pairs = []
    for line in out.splitlines():
        meta, path = line.split("\t", 1)
        pairs.append((path, meta.split()[2]))
    return tuple(pairs)


@functools.lru_cache(maxsize=64)
def _not_numbers_at(sha: str, root: Path) -> tuple[str, ...] | None:
    """`NOT_NUMBERS` as commit `sha` listed it (None where it had none, or git cannot say)."""
    try:
        text = subprocess.run(["git", "show", f"{sha}:tltl_bench/bench/records.py"], cwd=root,
                              capture_output=True, text=True, check=True, timeout=10).stdout  # fmt: skip
        for node in ast.parse(text).body:
            if isinstance(node, ast.Assign) and any(
                getattr(t, "id", None) == "NOT_NUMBERS" for t in node.targets
            ):
                return tuple(ast.literal_eval(node.value))
    except (OSError, subprocess.SubprocessError, SyntaxError, ValueError):
        return None
    return None


def fingerprint_at(
    commit_id: str | None, method: str, root: Path | None = None, as_then: bool = False
) -> dict[str, str | None] | None:
    """`fingerprint` of a clean commit (as `commit` writes it), from git; None for a commit with
    uncommitted changes (``+dirty``), None, or one this clone does not have. `as_then`: with the
    `NOT_NUMBERS` of that commit, as its own code computed it (None where it had none)."""
    if not commit_id or commit_id.endswith("+dirty"):
        return None
    root = _ROOT if root is None else Path(root)
    blobs = _commit_blobs(commit_id, root)
    if blobs is None:
        return None
    if not as_then:
        return _fingerprint(dict(blobs), method)
    then = _not_numbers_at(commit_id, root)
    return None if then is None else _fingerprint(dict(blobs), method, then)


def made_by(record: dict) -> list[tuple[str | None, str, str | None, dict | None]]:
    """Every part of a record: its evaluation label (None for the training and each change of budget,
    `runner`'s ``budgets``), a name, its commit, and the fingerprint of the code that made it. A part
    written before records carried fingerprints gets its commit's (`fingerprint_at`); None where neither
    is known."""
    method = record.get("method", "")
    parts = [(None, "training", record)]
    parts += [
        (None, f"training resumed at {b.get('from_frames', 0):,} frames", b)
        for b in record.get("budgets", [])
    ]
    parts += [(e.get("label"), f"evaluation {e.get('label')}", e) for e in record.get("evaluation") or []]
    return [(label, name, part.get("commit"), part.get("code") or fingerprint_at(part.get("commit"), method))
            for label, name, part in parts]  # fmt: skip


_PARTS = {"package": "the package", "tasks": "the task files", "method": "the method file"}


def _module(path: str) -> str:
    """The dotted name a package file is imported by (``tltl_bench/rl/__init__.py`` → ``tltl_bench.rl``)."""
    return path.removesuffix(".py").removesuffix("/__init__").replace("/", ".")


def changed_since(
    sha: str, root: Path | None = None, blobs: dict[str, str] | None = None
) -> list[str] | None:
    """The package files behind a record's numbers that differ between commit `sha` and the working tree
    (`blobs`, default: read from `root`): each numbers file of the commit (less `NOT_NUMBERS`) that is
    gone or changed, and each new file that takes the import name of one of them (a package
    ``x/__init__.py`` shadows a module ``x.py``). None where the commit is unknown to this clone.

    A file added since cannot change what the commit's code computes: Python runs a module only when
    code imports it by name, the package discovers none of its modules at run time
    (`tests/test_records.py`), so code that had not changed still imports what it imported then."""
    root = _ROOT if root is None else Path(root)
    then = _commit_blobs(sha, root)
    if then is None:
        return None
    now = _tree_blobs(root) if blobs is None else blobs
    old = {p: b for p, b in then if _is_numbers_code(p)}
    names = {_module(p) for p in old}
    changed = [p for p, b in sorted(old.items()) if now.get(p) != b]
    changed += [p for p in sorted(now) if _is_numbers_code(p) and p not in old and _module(p) in names]
    return changed


def tree_blobs() -> dict[str, str]:
    """The working tree's package and task files as git blob ids (what `stale_parts` compares a
    commit's files with); read it once to check many records."""
    return _tree_blobs(_ROOT)


def stale_parts(
    record: dict, current: dict | None = None, blobs: dict[str, str] | None = None
) -> list[tuple[str | None, str]]:
    """The parts of `record` (`made_by`) not made by the code of `current` (default: the working tree's
    `fingerprint`), as (evaluation label or None for the training, why).

    A part whose package fingerprint differs is still current when it was made by a clean commit (its
    fingerprint is that commit's, `fingerprint_at`, as this code or that commit's code computes it)
    none of whose numbers files has changed since (`changed_since`): the package has only gained files,
    which its code does not import, or changed files that `NOT_NUMBERS` has come to list. `blobs`
    (`tree_blobs`) spares reading the working tree again for each record."""
    current = fingerprint(record.get("method", "")) if current is None else current
    out = []
    for label, part, sha, fp in made_by(record):
        if fp is None:
            out.append((label, f"{part} made at {sha}, with no fingerprint of its code"))
            continue
        differs = [k for k in _PARTS if fp.get(k) != current.get(k)]
        method = record.get("method", "")
        if differs == ["package"] and fp in (
            fingerprint_at(sha, method),
            fingerprint_at(sha, method, as_then=True),
        ):
            if blobs is None:
                blobs = tree_blobs()
            files = changed_since(sha, blobs=blobs)
            if files == []:
                continue
            if files:
                more = f" and {len(files) - 3} more" if len(files) > 3 else ""
                out.append((label, f"{part} made at {sha}; {', '.join(files[:3])}{more} changed since"))
                continue
        if differs:
            names = [_PARTS[k] for k in differs]
            changed = ", ".join(names[:-1]) + " and " + names[-1] if len(names) > 1 else names[0]
            out.append((label, f"{part} made at {sha}; {changed} changed since"))
    return out


def stale_reason(
    record: dict, current: dict | None = None, blobs: dict[str, str] | None = None
) -> str | None:
    """None if every part of `record` was made by the code of `current` (`stale_parts`), else why not
    (the first part that was not)."""
    stale = stale_parts(record, current, blobs)
    return stale[0][1] if stale else None


def new_record(task: str, method: str, seed: int, config: dict, command: str) -> dict:
    """A fresh record (status "running") for one run."""
    return {
        "schema": SCHEMA,
        "task": task,
        "method": method,
        "seed": seed,
        "status": "running",
        "config": config,
        "command": command,
        "versions": versions(),
        "machine": machine(),
        "commit": commit(),
        "code": fingerprint(method),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "finished": None,
        "train_seconds": 0.0,
        "curves": [],
        "evaluation": {},
    }


def load_records(root: str | Path) -> list[dict]:
    """Every finished record (`*.json` with status "done") under `root`."""
    out = []
    for path in sorted(Path(root).rglob("record.json")):
        try:
            rec = read_json(path)
        except (OSError, json.JSONDecodeError):
            continue
        if rec.get("schema") == SCHEMA and rec.get("status") == "done":
            rec["_path"] = str(path)
            out.append(rec)
    return out
