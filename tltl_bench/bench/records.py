"""Run records: one JSON file per (task, method, seed), written atomically.

A record holds everything a leaderboard needs and everything needed to trust it: the configuration,
package versions, machine, commit, seed, training curves (return, success, minimum CBF value, shield
interventions and correction, QP fallbacks, violations) and the final evaluation. Leaderboards and
figures are computed from records only.
"""

from __future__ import annotations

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
