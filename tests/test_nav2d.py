"""nav2d-v0 through the registry: the PettingZoo API, seeding, info from reset, starting states."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

from tltl_bench.envs import make, make_parallel_env, registered

INFO_KEYS = {
    "fspa_state", "cbf_values", "cbf_min", "shield_correction", "shield_intervened", "shield_fallback",
    "accepted", "violation",
}  # fmt: skip


def test_registry_lists_nav2d_and_rejects_unknown_ids():
    assert "nav2d-v0" in registered()
    with pytest.raises(KeyError, match="nav2d-v0"):
        make("nav2d-v1")


@pytest.mark.parametrize("shield", [True, False])
def test_parallel_api(shield):
    parallel_api_test(make_parallel_env("nav2d-v0", shield=shield), num_cycles=200)


def test_parallel_seed():
    parallel_seed_test(lambda: make_parallel_env("nav2d-v0"), num_cycles=50)


def rollout(seed: int, steps: int = 60):
    env = make_parallel_env("nav2d-v0")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs["robot"]]
    for _ in range(steps):
        if not env.agents:
            break
        obs, rew, *_ = env.step({"robot": rng.uniform(-1, 1, 2).astype(np.float32)})
        out.append(np.append(obs["robot"], rew["robot"]))
    return out


def test_two_runs_with_one_seed_are_identical():
    a, b = rollout(3), rollout(3)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(rollout(4)[0], a[0])


def test_info_from_reset_on_and_one_hot_fspa_state():
    env = make_parallel_env("nav2d-v0")
    obs, info = env.reset(seed=0)
    assert set(info["robot"]) >= INFO_KEYS
    q = info["robot"]["fspa_state"]
    one_hot = obs["robot"][-env.core.runtimes["robot"].num_states :]
    assert one_hot[q] == 1 and one_hot.sum() == 1
    _obs, _r, _te, _tr, info = env.step({"robot": np.zeros(2, dtype=np.float32)})
    assert set(info["robot"]) >= INFO_KEYS
    assert isinstance(env.explain("robot"), str) and "reward_explanation" not in info["robot"]


def test_reaching_a_then_c_is_accepted_with_the_shield_on():
    env = make_parallel_env("nav2d-v0")
    env.reset(seed=0)
    world = env.core.world
    target_a, target_c = world.centres[0], world.centres[2]
    accepted, steps = False, 0
    for goal in (target_a, target_c):
        while env.agents and steps < 400:
            p = world.pos[0]
            d = goal - p
            if float(d.norm()) < 0.05:
                break
            _o, _r, term, _tr, info = env.step({"robot": (d / max(float(d.norm()), 1e-6)).numpy()})
            steps += 1
            assert not info["robot"]["violation"]
            accepted = info["robot"]["accepted"]
            if term["robot"]:
                break
    assert accepted


def test_start_in_a_given_fspa_state():
    env = make_parallel_env("nav2d-v0")
    _obs, info = env.reset(seed=0, options={"fspa_state": {"robot": 1}})
    assert info["robot"]["fspa_state"] == 1


def test_render_rgb_array():
    env = make_parallel_env("nav2d-v0", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8


def test_batched_core_matches_the_pettingzoo_front():
    """The PettingZoo front is the batched core with one environment: the same seed gives the same
    observations, rewards, terminations and FSPA states, step by step."""
    front = make_parallel_env("nav2d-v0")
    core = make("nav2d-v0")  # another batched core, stepped directly
    obs_front, _ = front.reset(seed=5)
    obs_core, _ = core.reset(seed=5)
    assert obs_core["robot"].shape == (1, core.obs_dim("robot"))
    np.testing.assert_array_equal(obs_front["robot"], obs_core["robot"][0].numpy())
    rng = np.random.default_rng(0)
    for _ in range(30):
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        o1, r1, t1, tr1, i1 = front.step({"robot": action})
        o2, r2, t2, tr2, _ = core.step({"robot": torch.as_tensor(action)[None]})
        assert r2["robot"].shape == (1,) and t2["robot"].dtype == torch.bool
        np.testing.assert_array_equal(o1["robot"], o2["robot"][0].numpy())
        assert r1["robot"] == pytest.approx(float(r2["robot"][0]), abs=1e-6)
        assert (t1["robot"], tr1["robot"]) == (bool(t2["robot"][0]), bool(tr2["robot"][0]))
        assert i1["robot"]["fspa_state"] == int(core.q["robot"][0])
        if t1["robot"] or tr1["robot"]:
            break
