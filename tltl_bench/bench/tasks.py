"""Benchmark tasks: which environment a method trains in, and where and how it is evaluated."""

from __future__ import annotations

from dataclasses import dataclass, field

from tltl_bench.logic.errors import closest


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


# Every method, in training and in every evaluation, observes the FSPA's goal features
# (`tltl_bench.envs.core.SpecCore.goal`): a departure from the paper's observation (s, q), documented with
# its effect in the README ("Departures from the paper").
OBSERVATION = {"goal_features": True}

TIGHTEN = 0.015
"""In the kitchen each agent's automaton reads ``Reached``, ``On`` and ``Over`` tightened by 1.5 cm
(``tighten``), in training and in every evaluation, and every trial is scored on the task's own
predicates. The fingers close and open over several steps and a hand still moving drags what it grasps
or lets go: a grasp or placement learnt to hold by a hair at the path level fails in the physics
kitchen. The automaton's state is part of what the policy observes, so the tightened automaton is the
policy's; the score is not (a departure from the paper, with its measured effect in the README).

The kitchen's grippers also keep their orientation (``hold_orientation``): no kitchen task needs a
rotation (``ketchup_tilt`` is 0), and in robosuite a rotation command drags the grip site sideways, which
the path level, where the policies learn, does not model."""

CATCH_UP = 10
"""In the kitchen an agent's tightened automaton takes an edge the world's own predicates have offered
for 10 steps in a row (``catch_up``): in robosuite a grasp made while the hand still moves, or an object
that drops a little off its mark when let go, holds the task's predicate but never the tightened one,
and the tightened automaton would wait there for the rest of the episode (a departure from the paper,
with its measured effect in the README).

In evaluation only: the kitchen trains with none (``catch_up = 0`` in the task's training options). At
the path level the world does what the model says, so there catch-up fires only where a placement met
the task's predicate but not the tightened one, and a policy trained with it learnt to let go at the
task's edge (the ketchup bottle dropped 3.7 cm from the stand's centre, 3 mm inside `On`) and failed in
robosuite, where a released object drifts on by about a centimetre."""

KITCHEN = {"tighten": TIGHTEN, "catch_up": CATCH_UP, "hold_orientation": True, **OBSERVATION}
"""What every kitchen environment of the benchmark has on, in training and in evaluation (catch-up in
evaluation only: `CATCH_UP`)."""

GAIN_NOISE = 0.25
"""In training (not in evaluation), each path-kitchen episode draws each arm's end-effector gains, per
axis, from ±25 % about the fitted model (``gain_noise``). robosuite's OSC moves an arm further per unit
action along some axes and in some configurations than the fitted model does (Baxter carrying the plate, traced:
28 % further along y than the earlier scalar model); a policy trained against one exact model stops where that model
would have stopped, overshoots in robosuite and does not come back (a departure from the paper, with its
measured effect in the README)."""

TASKS: dict[str, BenchTask] = {
    "nav2d": BenchTask(
        "nav2d",
        "nav2d-v0",
        options=dict(OBSERVATION),
        evals=(EvalSpec("default", "nav2d-v0", dict(OBSERVATION)),),
    ),
    # The kitchen. Methods train on the batched path-level kitchen, in episodes of 200 steps (the
    # curriculum starts them in random stages of the task, so short episodes see many stages; the
    # paper probes Jaco's stages over 200 steps), and are evaluated from the start of the task in both
    # backends (the paper learns at the path level and executes on the robots).
    #
    # * 800 evaluation steps, not the paper's 400: the scripted expert itself needs 436-514 steps for
    #   both tasks (64 randomised path episodes), so a 400-step cut would fail every method.
    # * Each robot is evaluated with the other played by the scripted expert (partner="expert"):
    #   Baxter can serve only once a hot dog is ready, and its score must not hang on Jaco's policy.
    # * The robosuite evaluations run 10 trials per robot, not 30: a trial is up to 800 physics-kitchen
    #   steps at 10-40 steps/s (20-80 s), and every run of a suite pays it.
    # * The team evaluations ("path-team", "robosuite-team") run both learnt policies together, with no
    #   scripted partner: Baxter serves only what Jaco cooks.
    "cook_serve": BenchTask(
        "cook_serve",
        "cook_serve-v0",
        options={"backend": "path", "horizon": 200, "gain_noise": GAIN_NOISE, **KITCHEN, "catch_up": 0},
        evals=(
            EvalSpec("path", "cook_serve-v0", {"backend": "path", **KITCHEN}, partner="expert"),
            EvalSpec(
                "robosuite",
                "cook_serve-v0",
                {"backend": "robosuite", **KITCHEN},
                batch=1,
                trials=10,
                partner="expert",
            ),
            EvalSpec("path-team", "cook_serve-v0", {"backend": "path", **KITCHEN}),
            EvalSpec(
                "robosuite-team", "cook_serve-v0", {"backend": "robosuite", **KITCHEN}, batch=1, trials=10
            ),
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
