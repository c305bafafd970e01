"""Benchmark tasks: which environment a method trains in, and where and how it is evaluated."""

from __future__ import annotations

from dataclasses import dataclass, field

from tltl_bench.logic.errors import closest


@dataclass(frozen=True)
class EvalSpec:
    """One evaluation of a trained policy: a label for the leaderboard, an environment and its options.

    ``batch``: environments run at once (None: every trial in one batched environment; 1: one trial after
    another, for a simulator that runs one world at a time). ``trials``: the task's number unless set.
    """

    label: str
    env_id: str
    options: dict = field(default_factory=dict)
    batch: int | None = None
    trials: int | None = None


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
    # The kitchen: methods train on the batched path-level kitchen and are evaluated there and in the
    # robosuite kitchen (the paper learns at the path level and executes on the robots). 800 steps, not
    # the paper's 400: the scripted expert itself needs 436-514 steps for both tasks (Baxter serves after
    # Jaco has cooked; 64 randomised path episodes), so a 400-step cut would fail every method. The
    # robosuite evaluation runs 10 trials, not 30: one trial is up to 800 physics-kitchen steps at about
    # 40 steps/s, 20 s, and every run of a suite pays it.
    "cook_serve": BenchTask(
        "cook_serve",
        "cook_serve-v0",
        options={"backend": "path"},
        evals=(
            EvalSpec("path", "cook_serve-v0", {"backend": "path"}),
            EvalSpec("robosuite", "cook_serve-v0", {"backend": "robosuite"}, batch=1, trials=10),
        ),
        steps=800,
    ),
}


def get_task(name: str) -> BenchTask:
    """The task called `name`; an unknown name raises KeyError listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        guess = closest(name, TASKS)
        hint = f" Did you mean {guess!r}?" if guess else ""
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}.{hint}") from None
