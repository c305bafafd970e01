"""How far a trial gets: the stages of the task's automaton it passes from the task's start."""

from __future__ import annotations

import pytest
import torch

from tltl_bench.algos.demos import EXPERTS
from tltl_bench.bench.evaluate import _episodes, evaluate
from tltl_bench.bench.leaderboard import rows_from_records
from tltl_bench.envs import make
from tltl_bench.logic.spec import loads_spec
from tltl_bench.rl.runtime import AgentRuntime

SEQUENCE = """
predicate In(region) "inside the region"
fact apart: not (In(A) and In(B)) and not (In(A) and In(C)) and not (In(B) and In(C))
rule never_d: not In(D)
task visit: eventually (In(A) and eventually (In(B) and eventually In(C)))
"""


@pytest.fixture(scope="module")
def runtime():
    return AgentRuntime(loads_spec(SEQUENCE, require_task=True), ("In(A)", "In(B)", "In(C)", "In(D)"))


def _trace(visits: dict[int, int], steps: int = 10) -> torch.Tensor:
    """(T + 1, 4) predicate values: region j's value is positive at step visits[j] only."""
    values = -torch.ones(steps + 1, 4)
    for region, t in visits.items():
        values[t, region] = 1.0
    return values


def test_the_knowledge_bases_facts_keep_the_stages_apart_and_its_rules_do_not_count(runtime):
    # Without the fact, one step in A, B and C at once would pass all three stages on one edge; the
    # rule (a trap for In(D)) is the shield's, not a stage of the task.
    assert runtime.task_progress(torch.stack([_trace({})]), [10]).stages == 3
    assert runtime._task_compiled.num_states == 4  # no trap: the rule is left out


def test_a_trace_that_stops_after_stage_k_has_passed_k_of_the_stages(runtime):
    visits = [{}, {0: 2}, {0: 2, 1: 4}, {0: 2, 1: 4, 2: 6}]
    values = torch.stack([_trace(v) for v in visits])
    got = runtime.task_progress(values, [10] * 4)
    assert got.stages == 3
    assert got.stage == [0, 1, 2, 3]
    assert got.progress == pytest.approx([0.0, 1 / 3, 2 / 3, 1.0])
    # the first step in each state: the initial state from s_0, then one state per visit
    assert got.entered[0] == {0: 0}
    assert list(got.entered[3].values()) == [0, 2, 4, 6]
    assert len(set(got.entered[3])) == 4
    # out of order, B before A counts only A's stage; a trial cut before its last visit does not get it
    late = runtime.task_progress(torch.stack([_trace({1: 1, 0: 3}), _trace({0: 2, 1: 4, 2: 6})]), [10, 5])
    assert late.stage == [1, 2]


def test_a_policy_that_stands_still_passes_only_the_stages_the_world_passes_alone():
    # Jaco still beside the scripted Baxter: Jaco's task needs it to move, so none of its stages pass.
    still = lambda agent, obs: torch.zeros(len(obs), 7)  # noqa: E731
    options = {"backend": "path", "hold_orientation": True, "goal_features": True}
    res = evaluate(still, "cook_serve-v0", options, trials=2, steps=40, seed=4, partner="expert")
    assert res["jaco"].stage == [0, 0] and res["jaco"].stages == 22
    # Baxter still beside the scripted Jaco: the world alone ends Baxter's wait for the hot dog and the
    # customer (its automaton leaves the initial state), which brings it no nearer to acceptance.
    core = make("cook_serve-v0", num_envs=1, horizon=700, **options)
    expert = EXPERTS["cook_serve-v0"]()[0](core)
    play = lambda agent, obs: still(agent, obs) if agent == "baxter" else expert.act(agent)  # noqa: E731
    got = _episodes(core, play, 700, seed=4)["baxter"]["progress"]
    dist = core.runtimes["baxter"]._task_compiled.steps_to_acceptance()
    (entered,) = got.entered
    assert len(entered) > 1  # the wait ended
    assert got.stage == [int(got.stages - min(dist[q] for q in entered))] == [0]


def test_the_leaderboard_gives_progress_over_seeds_and_the_median_stage():
    from tltl_bench.bench.records import new_record

    def rec(seed: int, stages: list[int]) -> dict:
        r = new_record("nav2d", "m", seed, {"frames": 1}, "")
        r["status"], r["curves"] = "done", [{"frames": 1, "wall_time": 1.0, "agents": {}}]
        r["evaluation"] = [{"label": "default", "env": "nav2d-v0", "agents": {"robot": {
            "trials": len(stages), "successes": stages.count(4), "success_rate": stages.count(4) / len(stages),
            "progress": [k / 4 for k in stages], "stage": stages, "stages": 4}}}]  # fmt: skip
        return r

    (row,) = rows_from_records([rec(0, [4, 2, 0, 2]), rec(1, [4, 4, 2, 2])])
    assert row["progress_mean"] == pytest.approx((0.5 + 0.75) / 2)
    assert row["stage_median"] == 2.0 and row["stages"] == 4
    assert row["progress_ci_low"] < row["progress_mean"] < row["progress_ci_high"]
    old = rec(2, [4])
    del old["evaluation"][0]["agents"]["robot"]["progress"]
    (row,) = rows_from_records([old])
    assert row["progress_mean"] == "" and row["stage_median"] == ""
