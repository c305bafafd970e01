"""Benchmark tasks: which environment a method trains in, and where and how it is evaluated.

The tasks are data: ``tasks/benchmark.toml`` (`TASK_FILE`), read by `load_tasks` with a schema, so that a
mistake names its table and key.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tltl_bench.logic.errors import closest
from tltl_bench.logic.spec import TASK_DIR


@dataclass(frozen=True)
class EvalSpec:
    """One evaluation of a trained policy: a label for the leaderboard, an environment and its options.

    ``batch``: environments run at once (None: every trial in one batched environment; 1: one trial after
    another, for a simulator that runs one world at a time). ``trials``: the task's number unless set.
    ``partner``: ``"expert"`` evaluates each agent in its own trials with the other agents played by the
    scripted expert (`tltl_bench.bench.evaluate.evaluate`).
    """

    label: str
    env_id: str
    options: dict = field(default_factory=dict)
    batch: int | None = None
    trials: int | None = None
    partner: str | None = None


@dataclass(frozen=True)
class BenchTask:
    """A task of the benchmark.

    Attributes:
        name: the leaderboard's name for it.
        env_id: the environment methods train in.
        options: options for that environment (the method adds its shield/knowledge toggles).
        evals: where the final policy is evaluated.
        trials, steps: the evaluation protocol (paper: 30 trials of 400 steps).
    """

    name: str
    env_id: str
    options: dict = field(default_factory=dict)
    evals: tuple[EvalSpec, ...] = ()
    trials: int = 30
    steps: int = 400


TASK_FILE = TASK_DIR / "benchmark.toml"
"""The benchmark's tasks (the file's comments give the reasons for each setting)."""

_TASK_KEYS = {"env": str, "shared": dict, "options": dict, "trials": int, "steps": int, "eval": list}
_EVAL_KEYS = {"label": str, "env": str, "options": dict, "batch": int, "trials": int, "partner": str}
_PARTNERS = ("expert",)


def _check(where: str, table: object, schema: Mapping[str, type], required: Sequence[str]) -> dict:
    """`table` as a dict whose keys are in `schema` and whose values have its types; `where` names it
    in the message of a mistake."""
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table, got {type(table).__name__}")
    for key, value in table.items():
        if key not in schema:
            guess = closest(key, schema)
            hint = f"; did you mean {guess!r}?" if guess else f"; known keys: {', '.join(schema)}"
            raise ValueError(f"{where}: unknown key {key!r}{hint}")
        kind = schema[key]
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise ValueError(f"{where}: {key!r} must be {kind.__name__}, got {value!r}")
        if kind is int and value < 1:
            raise ValueError(f"{where}: {key!r} must be at least 1, got {value}")
    missing = [k for k in required if k not in table]
    if missing:
        raise ValueError(f"{where}: missing {', '.join(repr(k) for k in missing)}")
    return table


def load_tasks(path: str | Path = TASK_FILE) -> dict[str, BenchTask]:
    """The tasks of a tasks file (see `TASK_FILE` for the format). A file that does not fit the schema
    raises ValueError naming the file, the table and the key."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"tasks file {path}: {err}") from None
    tasks = {}
    for name, table in data.items():
        t = _check(f"tasks file {path}: [{name}]", table, _TASK_KEYS, ("env",))
        shared = t.get("shared", {})
        evals, labels = [], set()
        for i, ev in enumerate(t.get("eval", [])):
            e = _check(f"tasks file {path}: [[{name}.eval]] #{i + 1}", ev, _EVAL_KEYS, ("label",))
            if e["label"] in labels:
                raise ValueError(f"tasks file {path}: [{name}] has two evaluations labelled {e['label']!r}")
            if e.get("partner", _PARTNERS[0]) not in _PARTNERS:
                raise ValueError(
                    f"tasks file {path}: [[{name}.eval]] {e['label']!r}: partner must be one of {_PARTNERS}"
                )
            labels.add(e["label"])
            evals.append(
                EvalSpec(
                    e["label"],
                    e.get("env", t["env"]),
                    {**shared, **e.get("options", {})},
                    batch=e.get("batch"),
                    trials=e.get("trials"),
                    partner=e.get("partner"),
                )
            )
        options = {**shared, **t.get("options", {})}
        trials, steps = t.get("trials", 30), t.get("steps", 400)
        tasks[name] = BenchTask(name, t["env"], options, tuple(evals), trials=trials, steps=steps)
    return tasks


TASKS: dict[str, BenchTask] = load_tasks()
"""The benchmark's tasks, from `TASK_FILE`."""


def get_task(name: str) -> BenchTask:
    """The task called `name`; an unknown name raises KeyError listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        guess = closest(name, TASKS)
        hint = f" Did you mean {guess!r}?" if guess else ""
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}.{hint}") from None
