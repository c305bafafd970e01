"""Probing a policy FSPA state by FSPA state (paper Fig. 5)."""

from __future__ import annotations

import json

import torch

from tltl_bench.bench.probe import probe
from tltl_bench.cli import main


def still(agent, obs):
    return torch.zeros(obs.shape[0], 7)


def test_a_policy_that_stands_still_leaves_only_the_states_the_environment_ends(tmp_path):
    rows = probe(still, "cook_serve-v0", {"backend": "path"}, agents=("jaco",), trials=4)["jaco"]
    by_guard = {r["guard"]: r for r in rows}
    cooked = by_guard["Cooked"]  # wait for the sausage to cook: the timer runs while the robot holds still
    assert cooked["waiting"] and cooked["success"] == 1.0 and cooked["still"] == 1.0
    assert cooked["steps"] is not None and cooked["steps"] > 0
    motion = [r for r in rows if "Reached(sausage)" in r["guard"] or "On(sausage, bun)" in r["guard"]]
    assert motion and all(r["success"] == 0.0 and r["steps"] is None for r in motion)
    assert all(not r["waiting"] for r in motion)

    record = {"task": "cook_serve", "method": "still", "seed": 0,
              "probes": [{"iteration": 1, "frames": 10, "wall_time": 6.0, "agents": {"jaco": rows}}]}  # fmt: skip
    path = tmp_path / "record.json"
    path.write_text(json.dumps(record))
    out = tmp_path / "probe.png"
    assert main(["plot", "probe", str(path), "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000


def test_probing_during_training_gets_the_current_policy():
    from tltl_bench.algos import PPOConfig, train_ppo

    seen = []

    def on_policy(metrics, act):
        seen.append(probe(act, "nav2d-v0", {}, trials=3, steps={"robot": 20}))

    config = PPOConfig(frames=256, num_envs=4, frames_per_batch=128, hidden=(16,), epochs=1, minibatch=64)
    train_ppo("nav2d-v0", {}, config, 0, on_policy=on_policy)
    assert len(seen) == 2
    rows = seen[-1]["robot"]
    assert rows and all(0.0 <= r["success"] <= 1.0 for r in rows)


def test_plotting_a_record_without_probes_is_a_clear_error(tmp_path, capsys):
    path = tmp_path / "record.json"
    path.write_text(json.dumps({"task": "nav2d", "method": "x", "seed": 0}))
    assert main(["plot", "probe", str(path)]) == 2
    assert "no probes" in capsys.readouterr().err
