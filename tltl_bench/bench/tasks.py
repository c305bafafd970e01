"""Benchmark tasks: which environment a method trains in, and where and how it is evaluated."""

from __future__ import annotations

from dataclasses import dataclass, field

from tltl_bench.logic.errors import closest


@dataclass(frozen=True)
class EvalSpec:
    """One evaluation of a trained policy: a label for the leaderboard, an environment and its options."""

    label: str
    env_id: str
    options: dict = field(default_factory=dict)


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


TASKS: dict[str, BenchTask] = {
    "nav2d": BenchTask("nav2d", "nav2d-v0", evals=(EvalSpec("default", "nav2d-v0"),)),
}


def get_task(name: str) -> BenchTask:
    """The task called `name`; an unknown name raises KeyError listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        guess = closest(name, TASKS)
        hint = f" Did you mean {guess!r}?" if guess else ""
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}.{hint}") from None
