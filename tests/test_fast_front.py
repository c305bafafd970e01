"""The PettingZoo front's fast step (`tltl_bench.envs.fast`) gives the batched core's numbers: every
observation, reward, termination, truncation, info and explanation, bit for bit, over seeded random
episodes with the shield on (its QPs included) and off (its violations included)."""

from __future__ import annotations

import numpy as np
import pytest

from tltl_bench.envs import make
from tltl_bench.envs.fast import norm, unsupported
from tltl_bench.envs.pettingzoo import SpecParallelEnv


def _same(x, y, where: str) -> None:
    if isinstance(x, dict):
        assert x.keys() == y.keys(), where
        for k in x:
            _same(x[k], y[k], f"{where}/{k}")
        return
    if isinstance(x, tuple):
        assert len(x) == len(y), where
        for k, (a, b) in enumerate(zip(x, y)):
            _same(a, b, f"{where}[{k}]")
        return
    assert type(x) is type(y), (where, type(x), type(y))
    if isinstance(x, np.ndarray):
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True), (where, x, y)
    else:
        assert x == y or (x != x and y != y), (where, x, y)


def _episodes(options: dict, episodes: int, seed: int, reset_options=None) -> dict:
    fast = SpecParallelEnv(make("nav2d-v0", **options))
    core = SpecParallelEnv(make("nav2d-v0", **options), fast=False)
    assert fast.fast and not core.fast
    rng = np.random.default_rng(seed)
    counts = {"steps": 0, "intervened": 0, "violations": 0, "accepted": 0}
    for ep in range(episodes):
        _same(fast.reset(seed=ep, options=reset_options), core.reset(seed=ep, options=reset_options), "reset")
        while core.agents:
            # actions drawn towards the obstacle half of the time, so that the shield has work
            act = rng.uniform(-1, 1, 2).astype(np.float32)
            if rng.random() < 0.5:
                act = np.clip(-core.core.world.pos[0].numpy() * 3, -1, 1).astype(np.float32)
            step = {"robot": act}
            got, want = fast.step(step), core.step(step)
            _same(got, want, f"episode {ep} step {counts['steps']}")
            assert fast.agents == core.agents
            assert fast.explain("robot") == core.explain("robot")
            info = want[4]["robot"]
            counts["steps"] += 1
            counts["intervened"] += info["shield_intervened"]
            counts["violations"] += info["violation"]
            counts["accepted"] += info["accepted"]
        # the core under the fast front is up to date with its steps
        assert fast.core.world.pos.equal(core.core.world.pos)
        assert fast.core.q["robot"].equal(core.core.q["robot"])
        assert fast.core.values["robot"].equal(core.core.values["robot"])
        assert fast.core.t.equal(core.core.t)
    assert np.array_equal(fast.render(), core.render()) if fast.render_mode else True
    return counts


def test_shielded_steps_are_the_cores():
    counts = _episodes({"shield": True}, episodes=6, seed=0)
    assert counts["intervened"] > 20 and counts["violations"] == 0


def test_unshielded_steps_are_the_cores_violations_included():
    counts = _episodes({"shield": False, "horizon": 60}, episodes=10, seed=1)
    assert counts["violations"] > 0


def test_mid_task_starts_are_the_cores():
    _episodes(
        {"shield": True, "horizon": 50}, episodes=4, seed=2, reset_options={"fspa_state": {"robot": "random"}}
    )


def test_the_shield_switched_mid_episode_and_render():
    fast = SpecParallelEnv(make("nav2d-v0"), render_mode="rgb_array")
    core = SpecParallelEnv(make("nav2d-v0"), render_mode="rgb_array", fast=False)
    fast.reset(seed=3), core.reset(seed=3)
    rng = np.random.default_rng(3)
    for t in range(40):
        if t == 20:
            fast.core.shield_on = core.core.shield_on = False
        act = {"robot": rng.uniform(-1, 1, 2).astype(np.float32)}
        _same(fast.step(act), core.step(act), f"step {t}")
    assert np.array_equal(fast.render(), core.render())


def test_where_the_fast_step_does_not_apply():
    assert unsupported(make("nav2d-v0")) is None
    assert unsupported(make("nav2d-v0", goal_features=True)) == "goal features"
    assert unsupported(make("nav2d-v0", num_envs=2)) is not None
    kitchen = make("cook_serve-v0", backend="path")
    assert unsupported(kitchen) is not None
    assert not SpecParallelEnv(kitchen).fast  # the front steps the batched core there, as before
    with pytest.raises(ValueError, match="fast=True"):
        SpecParallelEnv(kitchen, fast=True)


def test_norm_sums_as_torch_does():
    import torch

    x = torch.randn(5000, 3)
    for k in (1, 2, 3):
        assert np.array_equal(norm(x[:, :k].numpy()), torch.linalg.vector_norm(x[:, :k], dim=-1).numpy())
