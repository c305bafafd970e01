"""Behaviour cloning: it imitates a handful of nav2d demonstrations, resumes, and loads as a method."""

from __future__ import annotations

import pytest
import torch

from tltl_bench.algos import BCConfig, load_method, train_bc
from tltl_bench.algos.demos import record_demos
from tltl_bench.bench.evaluate import evaluate

OPTIONS = {"shield": False, "knowledge": True}


def tiny(frames: int = 256 * 1000) -> BCConfig:
    return BCConfig(
        frames=frames, demos=20, hidden=(64, 64), minibatch=256, steps_per_iteration=500, eval_envs=4
    )


@pytest.fixture(scope="module")
def demos():
    return record_demos("nav2d-v0", 20, seed=0, **OPTIONS)


def test_bc_on_a_few_nav2d_demos_beats_a_random_policy(demos):
    seen = []
    result = train_bc("nav2d-v0", OPTIONS, tiny(), 0, demos=demos, on_iteration=seen.append)
    assert [m["iteration"] for m in seen] == [1, 2] and seen[-1]["frames"] == 256 * 1000
    robot = seen[-1]["agents"]["robot"]
    assert robot["loss_bc"] < seen[0]["agents"]["robot"]["loss_bc"]
    assert {"return", "success", "episodes", "demo_transitions"} <= set(robot)
    bc = evaluate(result.act, "nav2d-v0", OPTIONS, trials=10, steps=200, seed=10_000)["robot"]

    def random_policy(agent, obs):
        return torch.rand(obs.shape[0], 2) * 2 - 1

    rand = evaluate(random_policy, "nav2d-v0", OPTIONS, trials=10, steps=200, seed=10_000)["robot"]
    assert bc.success_rate >= 0.6 > rand.success_rate
    assert bc.success_rate > rand.success_rate + 0.5


def test_bc_resumes_and_caches_its_demonstrations(tmp_path):
    ckpt = tmp_path / "run" / "checkpoint.pt"
    config = BCConfig(
        frames=64 * 20, demos=2, hidden=(16,), minibatch=64, steps_per_iteration=10, eval_envs=0
    )
    first = train_bc("nav2d-v0", OPTIONS, config, 1, checkpoint_path=ckpt)
    assert (tmp_path / "run" / "demos" / "meta.json").is_file() and first.frames == 64 * 20
    stamp = (tmp_path / "run" / "demos" / "meta.json").stat().st_mtime_ns
    config.frames = 64 * 30
    seen = []
    second = train_bc("nav2d-v0", OPTIONS, config, 1, checkpoint_path=ckpt, on_iteration=seen.append)
    assert [m["iteration"] for m in seen] == [3] and second.frames == 64 * 30
    assert (tmp_path / "run" / "demos" / "meta.json").stat().st_mtime_ns == stamp  # reused
    with pytest.raises(ValueError, match="another run"):
        train_bc("nav2d-v0", OPTIONS, config, 2, checkpoint_path=ckpt)


def test_the_bc_method_file_loads():
    method = load_method("bc")
    assert method.algorithm == "bc" and method.env_options() == {"shield": False, "knowledge": True}
    trainer = method.trainer(frames=1000)
    assert trainer.config.frames == 1000 and trainer.config.demos == 200
    assert trainer.describe()["algorithm"] == "bc"
    with pytest.raises(ValueError, match="unknown"):
        type(method).from_dict({"name": "x", "algorithm": "bc", "env": {"shield": False, "knowledge": True},
                                "bc": {"frames": 10, "epochs": 3}})  # fmt: skip
