"""Learning regressions: the shipped configuration learns, within budgets that train in under a minute.

These tests train for real (TorchRL PPO on the batched worlds, the shield and the FSPA reward on) and so
take most of a minute each; they guard the trainer, the reward and the observation against changes that
would silently stop learning. Their budgets are fixed in frames (1,048,576 on nav2d, 655,360 in the
kitchen: 40-60 s each on this project's 2-core machine at its usual speed). The time is not asserted:
the host's speed drifts by up to 4x, and speed is measured side by side in `benchmarks/bench_train.py`.
"""

from __future__ import annotations

import torch

from tltl_bench.algos.config import load_method
from tltl_bench.algos.ppo import train_ppo
from tltl_bench.bench.evaluate import evaluate
from tltl_bench.bench.probe import probe
from tltl_bench.bench.tasks import get_task


def _setup(task_name: str, frames: int):
    method = load_method("ppo-fspa-cbf-kb")
    task = get_task(task_name)
    return method.config(task_name, frames=frames), {**task.options, **method.env_options()}, task


def test_nav2d_ppo_fspa_cbf_kb_reaches_90_percent_within_a_minute():
    torch.set_num_threads(2)
    config, options, task = _setup("nav2d", frames=1_048_576)
    result = train_ppo(task.env_id, options, config, seed=0)
    ev = evaluate(result.act, task.env_id, {**task.evals[0].options, **options}, trials=30, steps=task.steps)
    assert ev["robot"].success_rate >= 0.9, ev["robot"].success_rate
    assert ev["robot"].violations == 0


def test_a_short_kitchen_training_lifts_a_probed_stage_above_a_random_policy():
    torch.set_num_threads(2)
    config, options, task = _setup("cook_serve", frames=655_360)
    result = train_ppo(task.env_id, options, config, seed=0)
    gen = torch.Generator().manual_seed(0)

    def random_policy(agent, obs):
        return torch.rand(obs.shape[0], 7, generator=gen) * 2 - 1

    kw = {"agents": ("jaco",), "trials": 20, "steps": {"jaco": 60}, "seed": 1}
    trained = {r["state"]: r["success"] for r in probe(result.act, task.env_id, options, **kw)["jaco"]}
    chance = {r["state"]: r["success"] for r in probe(random_policy, task.env_id, options, **kw)["jaco"]}
    lift = {q: trained[q] - chance[q] for q in trained}
    best = max(lift, key=lift.get)
    assert lift[best] >= 0.5, f"best lift {lift[best]:.2f} at q{best}; trained {trained}, random {chance}"
