"""The random policy, the leaderboard's floor: uniform in the bounds, a fixed function of the
observation, and a method the runner trains (nothing), evaluates and ranks like the others."""

from __future__ import annotations

import pickle

import pytest
import torch

from tltl_bench.algos.config import load_method
from tltl_bench.algos.random_policy import RandomConfig, train_random
from tltl_bench.bench.leaderboard import rows_from_records
from tltl_bench.bench.runner import run_one


def test_actions_are_uniform_in_the_bounds_and_a_function_of_the_observation():
    policy = train_random("nav2d-v0", {}, RandomConfig(), seed=0)
    obs = torch.randn(2000, 14)
    a = policy.act("robot", obs)
    assert a.shape == (2000, 2) and bool((a.abs() <= 1).all())
    assert abs(float(a.mean())) < 0.05 and float(a.std()) == pytest.approx(1 / 3**0.5, abs=0.03)
    assert torch.equal(policy.act("robot", obs[:7]), a[:7])  # the same observation, the same action
    assert torch.equal(policy.act("robot", obs[3]), a[3])
    other = train_random("nav2d-v0", {}, RandomConfig(), seed=1)
    assert not torch.equal(other.act("robot", obs[:7]), a[:7])  # another seed, other actions
    clone = pickle.loads(pickle.dumps(policy.act))  # evaluation workers receive it pickled
    assert torch.equal(clone("robot", obs[:7]), a[:7])
    with pytest.raises(ValueError, match="trains nothing"):
        RandomConfig(frames=10)


def test_the_runner_records_and_ranks_the_random_policy(tmp_path):
    method = load_method("random")
    assert method.algorithm == "random" and method.shield and method.knowledge
    record = run_one("nav2d", "random", 0, tmp_path / "runs")
    assert record["status"] == "done" and record["curves"] == []
    (ev,) = record["evaluation"]
    robot = ev["agents"]["robot"]
    assert robot["trials"] == 30 and len(robot["progress"]) == 30 and robot["violations"] == 0  # shielded
    (row,) = rows_from_records([record])
    assert row["method"] == "random" and row["frames"] == 0 and "progress_mean" in row
