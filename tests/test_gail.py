"""GAIL: the discriminator separates expert from random transitions; the method file loads."""

from __future__ import annotations

import pytest
import torch

from tltl_bench.algos import GAILConfig, load_method, train_gail
from tltl_bench.algos.demos import record_demos
from tltl_bench.envs import make

OPTIONS = {"shield": False, "knowledge": True}


def tiny(frames: int = 3 * 512) -> GAILConfig:
    return GAILConfig(frames=frames, num_envs=8, frames_per_batch=512, hidden=(32, 32), epochs=2, minibatch=128,
                      norm_steps=4, curriculum=0.0, disc_hidden=(64, 64), disc_steps=30, disc_minibatch=128,
                      disc_lr=1e-3, demos=10)  # fmt: skip


def test_the_discriminator_separates_expert_from_random_transitions(tmp_path):
    demos = record_demos("nav2d-v0", 10, seed=0, **OPTIONS)
    held_out = record_demos("nav2d-v0", 5, seed=100, **OPTIONS).data["robot"]
    seen = []
    result = train_gail("nav2d-v0", OPTIONS, tiny(), 0, demos=demos, on_iteration=seen.append,
                        checkpoint_path=tmp_path / "checkpoint.pt")  # fmt: skip
    assert [m["iteration"] for m in seen] == [1, 2, 3]
    robot = seen[-1]["agents"]["robot"]
    assert {"disc_loss", "expert_accuracy", "policy_accuracy", "gail_reward", "return", "success"} <= set(
        robot
    )
    assert robot["disc_loss"] < seen[0]["agents"]["robot"]["disc_loss"]
    core = make("nav2d-v0", num_envs=256, shield=False)
    obs, _ = core.reset(seed=5)
    random_d = result.discriminate("robot", obs["robot"], torch.rand(256, 2) * 2 - 1)
    expert_d = result.discriminate("robot", held_out["observation"], held_out["action"])
    accuracy = ((random_d < 0.5).float().mean() + (expert_d > 0.5).float().mean()) / 2
    assert accuracy > 0.75
    action = result.act("robot", obs["robot"][:3])
    assert action.shape == (3, 2) and bool((action.abs() <= 1).all())
    # a finished run returns at once from its checkpoint, discriminators included
    again = train_gail(
        "nav2d-v0", OPTIONS, tiny(), 0, demos=demos, checkpoint_path=tmp_path / "checkpoint.pt"
    )
    assert again.frames == result.frames
    assert torch.allclose(again.discriminate("robot", obs["robot"], torch.zeros(256, 2)),
                          result.discriminate("robot", obs["robot"], torch.zeros(256, 2)))  # fmt: skip


def test_the_gail_method_file_loads_with_the_ablations_budget():
    method = load_method("gail")
    ppo = load_method("ppo-fspa-kb")
    assert method.algorithm == "gail" and method.env_options() == {"shield": False, "knowledge": True}
    config = method.config()
    assert config.frames == ppo.config().frames == 1_048_576 and config.demos == 200
    for task in (None, "cook_serve"):
        for name in ("frames", "num_envs", "frames_per_batch", "hidden", "epochs", "minibatch", "lr", "clip"):
            assert getattr(method.config(task), name) == getattr(ppo.config(task), name), (task, name)
    assert method.trainer().describe()["algorithm"] == "gail"


def test_gail_refuses_an_fspa_progress_bonus():
    with pytest.raises(ValueError, match="progress_bonus"):
        GAILConfig(frames=10, num_envs=1, progress_bonus=1.0)
