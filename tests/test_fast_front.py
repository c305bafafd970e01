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


def _episodes(options: dict, episodes: int, seed: int, reset_options=None, spread: float = 1.0, cores=None):
    """Step a fast front and a batched-core front side by side with the same actions, comparing
    everything each returns; counts of what the steps did."""
    fast, core = cores or (
        SpecParallelEnv(make("nav2d-v0", **options)),
        SpecParallelEnv(make("nav2d-v0", **options), fast=False),
    )
    assert fast.fast and not core.fast
    rng = np.random.default_rng(seed)
    counts = dict.fromkeys(("steps", "intervened", "fallback", "violation", "accepted", "waiting"), 0)
    for ep in range(episodes):
        _same(fast.reset(seed=ep, options=reset_options), core.reset(seed=ep, options=reset_options), "reset")
        while core.agents:
            # half of the actions head for the middle of the arena (the obstacle), so that the shield works
            act = rng.uniform(-spread, spread, 2).astype(np.float32)
            if rng.random() < 0.5:
                act = np.clip(-core.core.world.pos[0].numpy() * 3, -spread, spread).astype(np.float32)
            step = {"robot": act}
            got, want = fast.step(step), core.step(step)
            _same(got, want, f"episode {ep} step {counts['steps']}")
            assert fast.agents == core.agents
            explained = core.explain("robot")
            assert fast.explain("robot") == explained
            info = want[4]["robot"]
            counts["steps"] += 1
            counts["waiting"] += "reward −‖a‖" in explained and not info["accepted"]
            for key in ("intervened", "fallback"):
                counts[key] += info[f"shield_{key}"]
            for key in ("violation", "accepted"):
                counts[key] += info[key]
        # the core under the fast front is as the core's own steps left it
        assert fast.core.world.pos.equal(core.core.world.pos)
        assert fast.core.q["robot"].equal(core.core.q["robot"])
        assert fast.core.values["robot"].equal(core.core.values["robot"])
        assert fast.core.t.equal(core.core.t)
    return counts


def test_shielded_steps_are_the_cores():
    counts = _episodes({"shield": True}, episodes=6, seed=0)
    assert counts["intervened"] > 20 and counts["violation"] == 0


@pytest.mark.parametrize(
    "options, spread",
    [
        ({"shield_options": {"piqp_below": 0}}, 1.0),  # the batched solver, not piqp
        ({"shield_options": {"literals": "all"}}, 1.0),
        ({}, 3.0),  # actions out of their bounds: clipped, and the shield's bound conditions
    ],
    ids=["batched-solver", "all-literals", "out-of-bounds"],
)
def test_the_shields_options_are_the_cores(options, spread):
    counts = _episodes({"horizon": 80, **options}, episodes=4, seed=4, spread=spread)
    assert counts["intervened"] > 10


@pytest.mark.parametrize("fallback", ["recover", "hold"])
def test_infeasible_qps_fall_back_as_the_cores(fallback):
    # barriers kept far from their predicates' zero with α = 1: many QPs cannot keep them
    margins = {"*": 1e-3, "In(D)": 0.4, "Inside": 0.3}
    options = {"alpha": 1.0, "horizon": 60, "shield_options": {"margin": margins, "fallback": fallback}}
    counts = _episodes(options, episodes=3, seed=5)
    assert counts["fallback"] > 0


def test_unshielded_steps_are_the_cores_violations_included():
    counts = _episodes({"shield": False, "horizon": 60}, episodes=10, seed=1)
    assert counts["violation"] > 0


def test_mid_task_starts_are_the_cores():
    _episodes(
        {"shield": True, "horizon": 50}, episodes=4, seed=2, reset_options={"fspa_state": {"robot": "random"}}
    )


def _waiting_core():
    """nav2d with In(A) and In(B) the environment's (not actionable): the first state waits (−‖a‖)."""
    from tltl_bench.envs.core import SpecCore
    from tltl_bench.envs.nav2d import Nav2dWorld
    from tltl_bench.logic.spec import load_spec, task_path

    world = Nav2dWorld()
    world.actionable = {"robot": {k: k not in ("In(A)", "In(B)") for k in world.predicate_keys["robot"]}}
    return SpecCore(world, {"robot": load_spec(task_path("nav2d.tltl"), require_task=True)}, horizon=60)


def test_the_waiting_reward_is_the_cores():
    cores = SpecParallelEnv(_waiting_core()), SpecParallelEnv(_waiting_core(), fast=False)
    counts = _episodes({}, episodes=3, seed=6, cores=cores)
    assert counts["waiting"] > 10


def test_a_state_set_between_steps_is_the_next_steps_start():
    import torch

    fast, core = SpecParallelEnv(make("nav2d-v0")), SpecParallelEnv(make("nav2d-v0"), fast=False)
    act = {"robot": np.array([0.3, -0.2], dtype=np.float32)}
    for env in (fast, core):
        env.reset(seed=0)
        env.step(act)
        env.core.world.set_state(torch.tensor([[0.9, -0.9]]))
    _same(fast.step(act), core.step(act), "after set_state")
    for env in (fast, core):
        env.core.reset(seed=7)  # the core's own reset, under the front
    _same(fast.step(act), core.step(act), "after the core's reset")


def test_the_shield_switched_mid_episode_and_render():
    fast = SpecParallelEnv(make("nav2d-v0"), render_mode="rgb_array", fast=True)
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
    from tltl_bench.envs.core import SpecCore

    assert unsupported(make("nav2d-v0")) is None
    assert unsupported(make("nav2d-v0", goal_features=True)) == "goal features"
    assert unsupported(make("nav2d-v0", num_envs=2)) is not None
    assert unsupported(make("nav2d-v0", shield_options={"clauses": "argmax"})) is not None
    core = make("nav2d-v0")
    core.__class__ = type("MyCore", (SpecCore,), {})
    assert "not SpecCore" in unsupported(core)
    assert unsupported(make("cook_serve-v0", backend="path")) is None
    kitchen = make("cook_serve-v0", backend="path", goal_features=True)
    assert unsupported(kitchen) == "goal features"
    assert not SpecParallelEnv(kitchen).fast  # the front steps the batched core there, as before
    with pytest.raises(ValueError, match="fast=True"):
        SpecParallelEnv(kitchen, fast=True)
    with pytest.raises(ValueError, match="fast must be"):
        SpecParallelEnv(make("nav2d-v0"), fast="yes")


def test_norm_sums_as_torch_does():
    import torch

    from tltl_bench.envs.fast import MAX_NORM_DIM

    x = torch.randn(3000, MAX_NORM_DIM)
    for k in range(1, MAX_NORM_DIM + 1):
        for row in x[:, :k]:  # one row at a time, as the core's tensors at N = 1
            assert np.array_equal(
                norm(row[None].numpy()), torch.linalg.vector_norm(row[None], dim=-1).numpy()
            )


# -- the path kitchen: coupled and look-ahead barriers, the release guard, 7-D actions --------------------
def _kitchen(options: dict, episodes: int, steps: int, seed: int, policy: str):
    """Step a fast and a batched-core kitchen front side by side (`_episodes` for the kitchen) with
    the actions of `policy`: ``"meet"`` drives each hand at the other's (the coupled ``Apart``
    barriers, shared by joint QPs), ``"expert"`` is the FSPA expert with noise (grasps, carries,
    releases: the release guard's steps, which the batched core takes)."""
    from tltl_bench.envs.kitchen.expert import KitchenExpert

    kw = {"backend": "path", **options}
    fast = SpecParallelEnv(make("cook_serve-v0", **kw))
    core = SpecParallelEnv(make("cook_serve-v0", **kw), fast=False)
    assert fast.fast and not core.fast
    expert = KitchenExpert(core.core, noise=0.3, seed=seed)
    rng = np.random.default_rng(seed)
    counts = dict.fromkeys(("steps", "intervened", "fallback", "violation", "accepted"), 0)
    for ep in range(episodes):
        _same(fast.reset(seed=ep), core.reset(seed=ep), "reset")
        for n in range(steps):
            if not core.agents:
                break
            state = core.core.world.get_state()
            chosen = expert.actions() if policy == "expert" else None
            step = {}
            for a in core.agents:
                act = rng.uniform(-1, 1, 7).astype(np.float32)
                if policy == "meet":
                    other = state.eef_pos["baxter" if a == "jaco" else "jaco"][0].numpy()
                    act *= np.float32(0.3)
                    act[:3] += np.clip(8.0 * (other - state.eef_pos[a][0].numpy()), -1, 1).astype(np.float32)
                elif rng.random() < 0.95:
                    act = chosen[a][0].numpy().astype(np.float32)
                    act[3:6] += rng.normal(0.0, 0.3, 3).astype(np.float32)
                step[a] = act
            got, want = fast.step(step), core.step(step)
            _same(got, want, f"episode {ep} step {n}")
            assert fast.agents == core.agents
            for a, info in want[4].items():
                assert fast.explain(a) == core.explain(a)
                counts["intervened"] += info["shield_intervened"]
                counts["fallback"] += info["shield_fallback"]
                counts["violation"] += info["violation"]
                counts["accepted"] += info["accepted"]
            counts["steps"] += 1
    counts.update(fast._fast.solved, delegated=fast._fast.delegated)
    return counts


def test_the_path_kitchens_joint_qps_are_the_cores():
    counts = _kitchen({}, episodes=2, steps=90, seed=0, policy="meet")
    assert counts["own"] > 10 and counts["joint"] > 50 and counts["violation"] == 0


def test_the_path_kitchens_release_guard_and_task_are_the_cores():
    counts = _kitchen({"horizon": 700}, episodes=1, steps=700, seed=1, policy="expert")
    assert counts["delegated"] > 0 and counts["own"] > 0 and counts["accepted"] > 0


def test_the_path_kitchens_fallbacks_are_the_cores():
    # Apart kept 40 cm from its zero with α = 1: the robots driven together cannot keep it
    options = {"alpha": 1.0, "shield_options": {"margin": {"*": 0.005, "Apart": 0.4}}}
    counts = _kitchen(options, episodes=1, steps=60, seed=2, policy="meet")
    assert counts["fallback"] > 0


def test_the_path_kitchen_unshielded_and_with_actions_not_finite():
    counts = _kitchen({"shield": False}, episodes=2, steps=60, seed=3, policy="meet")
    assert counts["violation"] > 0
    fast = SpecParallelEnv(make("cook_serve-v0", backend="path"))
    core = SpecParallelEnv(make("cook_serve-v0", backend="path"), fast=False)
    _same(fast.reset(seed=0), core.reset(seed=0), "reset")
    step = {"jaco": np.full(7, np.nan, dtype=np.float32), "baxter": np.zeros(7, dtype=np.float32)}
    _same(fast.step(step), core.step(step), "a NaN action")  # the batched core's step
    assert fast._fast.delegated == 1


def test_the_robosuite_kitchens_fast_step_is_the_cores():
    # MuJoCo steps both worlds; the fast step's predicates, shield (its joint QPs) and reward are the core's
    fast, core = SpecParallelEnv(make("cook_serve-v0")), SpecParallelEnv(make("cook_serve-v0"), fast=False)
    assert fast.fast and not core.fast
    rng = np.random.default_rng(0)
    _same(fast.reset(seed=0), core.reset(seed=0), "reset")
    for n in range(30):
        state = core.core.world.get_state()
        step = {}
        for a, other in (("jaco", "baxter"), ("baxter", "jaco")):
            act = rng.uniform(-1, 1, 7).astype(np.float32) * np.float32(0.3)
            act[:3] += np.clip(8.0 * (state.eef_pos[other][0].numpy() - state.eef_pos[a][0].numpy()), -1, 1)
            step[a] = act
        _same(fast.step(step), core.step(step), f"step {n}")
        for a in step:
            assert fast.explain(a) == core.explain(a)
    assert fast._fast.solved["joint"] > 5
    fast.close(), core.close()
