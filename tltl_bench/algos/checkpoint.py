"""Checkpoints of a training run: written atomically, and resumed only by the run that wrote them.

Every trainer (`ppo`, `bc`, and GAIL through PPO) saves its state with `save_atomic` under a key
(`run_key`: environment, options, hyperparameters, seed) and a format version; `open_checkpoint`
refuses a checkpoint of another key or version with `CheckpointMismatch`, so a resumed run never mixes
two configurations.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path

import torch

from tltl_bench.algos.errors import CheckpointMismatch


def save_atomic(path: Path, state: dict) -> None:
    """Write `state` to `path` with torch.save, atomically (a temporary file, then a rename): a run
    killed while it saves leaves the previous checkpoint whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def run_key(env_id: str, env_options: Mapping, config, seed: int) -> dict:
    """What a checkpoint must match to be resumed: the environment, its options, the seed and every
    hyperparameter of `config` (a dataclass) but the budget ``frames``, which may be extended."""
    hyper = {k: v for k, v in asdict(config).items() if k != "frames"}
    if (
        hyper.get("curriculum_mix") == "uniform"
    ):  # the default before the option existed: old checkpoints resume
        del hyper["curriculum_mix"]
    if hyper.get("device") == "cpu":  # likewise
        del hyper["device"]
    return {"env_id": env_id, "env_options": dict(env_options), "config": hyper, "seed": int(seed)}


def open_checkpoint(checkpoint_path, key: str, version: int) -> tuple[Path | None, dict | None]:
    """The checkpoint's path and, if the file exists, its content; a checkpoint of another run (another
    key or format version) is refused, so a resumed run never mixes two configurations."""
    path = Path(checkpoint_path) if checkpoint_path is not None else None
    if path is None or not path.exists():
        return path, None
    saved = torch.load(path, weights_only=False)
    if saved.get("version") != version or saved["key"] != key:
        raise CheckpointMismatch(path, saved.get("key") or {}, key, saved.get("version"), version)
    return path, saved
