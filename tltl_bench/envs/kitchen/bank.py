"""Mid-task starts in the kitchen: a stage bank recorded with the FSPA-derived expert, cached on disk.

``make("cook_serve-v0", stages="expert")`` (the default) gives the core a `StageBank` factory: the first
reset that asks for an FSPA state (``reset(options={"fspa_state": {"jaco": 7}})``, the PPO curriculum,
probing) records the bank by running `KitchenExpert` in a separate kitchen of the same backend and
options (path: 64 randomised kitchens at once, a few seconds; robosuite: 3 episodes one after another,
about a minute), snapshotting the world at every entry into a new joint FSPA state and every 20 steps
within one. Restoring a snapshot restores everything the world is made of (robosuite: MuJoCo's physics
state, the welds of held objects, the switch spring, the grippers' command smoothing, and the rules'
timers and flags; path: the whole batched state), so a start in "sausage on the grill, wait" has the
grill on, the sausage on it and its cooking timer running, and the other robot where it was.

Banks are cached in ``$TLTL_BENCH_CACHE/stages`` (default ``~/.cache/tltl-bench/stages``) under a key
that hashes everything they depend on: the backend, both agents' compiled automata (so the specs and the
knowledge toggle), the layout and options, and the source of the world, the expert and the predicates.
A change to any of them records a new bank.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

import torch

from tltl_bench.envs.stages import StageBank

HERE = Path(__file__).resolve().parent
PACKAGE = HERE.parent.parent
SOURCES = (
    *(f"envs/kitchen/{name}" for name in (
        "bank.py", "expert.py", "layout.py", "linearize.py", "path.py", "predicates.py", "rules.py", "scene.py",
        "state.py", "world.py", "cook_serve.py",
    )),
    "envs/kitchen/config", "envs/kitchen/assets", "envs/stages.py", "envs/base.py", "envs/core.py", "rl", "qp",
    "util",
)  # fmt: skip
"""Files and folders (relative to the package) whose content enters the cache key: the world, its
physics and controllers, the expert, the recording, and the FSPA stepping and shield it runs under."""
PACKAGES = ("torch", "mujoco", "robosuite")
"""Whose versions enter the cache key (a robosuite bank stores raw MuJoCo state)."""

RECORDING = {"path": {"num_envs": 64, "rounds": 1}, "robosuite": {"num_envs": 1, "rounds": 3}}
"""How many kitchens and resets each backend records the bank over."""

STEPS = 1_000
"""Steps of each recorded episode, whatever the horizon of the kitchen that asks (the expert needs
about 440-520 steps for both tasks)."""

SEED = 9_000
"""The layouts the bank is recorded on (seeds SEED, SEED + 1, ...); evaluation uses 10,000 and up."""


def cache_dir() -> Path:
    root = os.environ.get("TLTL_BENCH_CACHE") or Path.home() / ".cache" / "tltl-bench"
    return Path(root) / "stages"


def cache_key(core, backend: str, options: dict) -> str:
    """A hash of everything a bank recorded for `core` depends on."""
    h = hashlib.sha256()
    h.update(backend.encode())
    h.update(json.dumps(options, sort_keys=True, default=repr).encode())
    h.update(repr(core.world.layout).encode())
    for a in core.agents:
        h.update(json.dumps(core.runtimes[a].fspa.to_dict(), sort_keys=True, default=repr).encode())
    for name in SOURCES:
        path = PACKAGE / name
        for f in sorted(path.rglob("*")) if path.is_dir() else [path]:
            if f.is_file() and f.suffix in (".py", ".json", ".xml"):
                h.update(f.relative_to(PACKAGE).as_posix().encode())
                h.update(f.read_bytes())
    for pkg in PACKAGES:
        try:
            h.update(f"{pkg}=={metadata.version(pkg)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{pkg} missing".encode())
    return h.hexdigest()[:16]


def expert_bank(backend: str, options: dict, make_kitchen: Callable[..., object]):
    """A factory for `SpecCore(stages=...)`: loads or records the bank for the core it is given.

    Args:
        backend: the kitchen's backend.
        make_kitchen: the kitchen's factory (`cook_serve.make_cook_serve`), for the twin core that
            records the bank.
        options: the `make` options of the kitchen (shield, knowledge, layout timing, specs, ...),
            without ``num_envs``/``batched``/``stages``/``render_*`` (``horizon`` is ignored: the bank
            is recorded over `STEPS` steps and serves kitchens of any horizon).
    """

    options = {k: v for k, v in options.items() if k != "horizon"}  # recorded over STEPS, any horizon

    def build(core) -> StageBank:
        key = cache_key(core, backend, options)
        path = cache_dir() / f"cook_serve-{backend}-{key}.pt"
        if path.exists():
            try:
                bank = StageBank.load(path)
            except Exception:  # a truncated or foreign file: record again
                bank = None
            if bank is not None and _fits(bank, key, core):
                return bank
        from tltl_bench.envs.kitchen.expert import KitchenExpert

        rec = RECORDING[backend]
        print(
            f"cook_serve-v0: recording the stage bank ({backend}, {rec['rounds']} × {rec['num_envs']} "
            f"expert episodes) into {path}",
            file=sys.stderr,
            flush=True,
        )
        extra = {"backend": backend, "num_envs": rec["num_envs"]} if backend == "path" else {}
        twin = make_kitchen(**options, **extra, horizon=STEPS, stages=None)
        try:
            expert = KitchenExpert(twin)
            bank = StageBank.record(
                twin, expert.actions, rounds=rec["rounds"], seed=SEED, meta={"key": key, "backend": backend}
            )
        finally:
            twin.world.close()
        bank.save(path)
        return bank

    return build


def _fits(bank: StageBank, key: str, core) -> bool:
    """Whether a cached bank was recorded under `key` and restores into `core`'s world (same snapshot
    entries and shapes, states of its automata)."""
    if bank.meta.get("key") != key or bank.agents != tuple(core.agents):
        return False
    snap = core.world.snapshot()
    if set(snap) != set(bank.rows) or any(snap[k].shape[1:] != bank.rows[k].shape[1:] for k in snap):
        return False
    sizes = torch.tensor([core.runtimes[a].num_states for a in bank.agents])
    return bool(((bank.q >= 0) & (bank.q < sizes)).all())


__all__ = ["cache_dir", "cache_key", "expert_bank"]
