"""The transfer check (one controller in both kitchen backends) and sequential evaluation."""

from __future__ import annotations

import torch

from tltl_bench.bench.evaluate import evaluate
from tltl_bench.bench.transfer import format_report, transfer_check
from tltl_bench.cli import main


def test_the_expert_visits_the_same_fspa_states_in_both_backends():
    report = transfer_check(episodes=1, seed=20_000, steps=800)
    row = report["episodes"][0]
    for agent in ("jaco", "baxter"):
        assert row["robosuite"][agent]["success"] and row["path"][agent]["success"]
        assert row["same"][agent]
        assert len(row["path"][agent]["states"]) > 3
    assert "| jaco | 1/1 | 1/1 |" in format_report(report)


def test_a_robosuite_evaluation_runs_its_trials_one_by_one():
    zero = lambda agent, obs: torch.zeros(obs.shape[0], 7)  # noqa: E731
    res = evaluate(zero, "cook_serve-v0", {"backend": "robosuite"}, trials=2, steps=3, batch=1)
    for r in res.values():
        assert r.trials == 2 and len(r.robustness) == 2 and r.successes == 0 and r.steps == [3, 3]


def test_the_transfer_command_refuses_other_environments(capsys):
    assert main(["transfer", "nav2d-v0"]) == 2
    assert "cook_serve-v0" in capsys.readouterr().err


def test_with_expert_partners_each_agent_is_scored_on_its_own_trials():
    calls = []

    def zero(agent, obs):
        calls.append(agent)
        return torch.zeros(obs.shape[0], 7)

    res = evaluate(zero, "cook_serve-v0", {"backend": "path"}, trials=2, steps=20, partner="expert")
    assert res["jaco"].trials == 2 and res["baxter"].trials == 2
    assert res["jaco"].successes == 0 and res["baxter"].successes == 0  # standing still fails
    # the policy plays one robot at a time; the expert plays the other
    assert calls == ["jaco"] * 20 + ["baxter"] * 20


def test_a_saved_policy_runs_in_both_backends(tmp_path, capsys):
    import json
    from dataclasses import asdict

    from tltl_bench.algos import PPOConfig, train_ppo

    config = PPOConfig(frames=128, num_envs=2, frames_per_batch=128, hidden=(16,), epochs=1, minibatch=64)
    train_ppo("cook_serve-v0", {"backend": "path", "horizon": 10}, config, 0,
              checkpoint_path=tmp_path / "checkpoint.pt")  # fmt: skip
    hyper = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}
    (tmp_path / "record.json").write_text(
        json.dumps({"config": {"algorithm": "ppo", "hyperparameters": hyper}})
    )
    out = tmp_path / "report.json"
    argv = [
        "transfer",
        "cook_serve-v0",
        "--episodes",
        "1",
        "--steps",
        "5",
        "--run",
        str(tmp_path),
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    report = json.loads(out.read_text())
    assert report["policy"] == str(tmp_path) and report["episodes"][0]["robosuite"]["jaco"]["steps"] == 5
    # the report names the code that made it, as a run's record does
    from tltl_bench.bench.records import fingerprint

    assert report["command"].startswith("tltl-bench transfer cook_serve-v0 --episodes 1")
    assert report["commit"] and report["code"]["package"] == fingerprint("")["package"] and report["made"]
    assert "| jaco |" in capsys.readouterr().out
