"""The FSPA's goal features (`SpecCore.goal`): the reward clause's least literals and their action gradients."""

from __future__ import annotations

import pytest
import torch
from pettingzoo.test import parallel_api_test
from torchrl.envs import check_env_specs

from tltl_bench.envs import make, make_parallel_env
from tltl_bench.envs.core import GOAL_LITERALS
from tltl_bench.envs.torchrl import make_torch_env


def test_nav2d_goal_points_at_the_region_the_reward_reads():
    core = make("nav2d-v0", num_envs=64, goal_features=True)
    core.reset(seed=3)
    world = core.world
    g = core.goal("robot").reshape(64, GOAL_LITERALS, 1 + 2)
    keys = world.predicate_keys["robot"]
    values = core.values["robot"]
    # At q0 the reward reads the open clause of D(q0) with the largest actionable minimum; its least
    # literal is In(A) or In(B) (the clause that also avoids C is preferred only if it is better).
    rho = g[:, 0, 0]
    candidates = torch.stack([values[:, keys.index(f"In({r})")] for r in ("A", "B", "C")], dim=1)
    assert torch.isclose(rho[:, None], candidates, atol=1e-6).any(dim=1).all()
    # The gradient of In(r) = d − ‖p − c_r‖ by the action points from the robot at the region's centre.
    names = world.layout.names
    for i in range(64):
        r = int(torch.isclose(rho[i], candidates[i], atol=1e-6).float().argmax())
        centre = torch.as_tensor(world.layout.centres[names.index("ABC"[r])], dtype=torch.float32)
        towards = centre - world.pos[i]
        assert torch.dot(g[i, 0, 1:], towards) > 0
        assert torch.allclose(g[i, 0, 1:].norm(), torch.tensor(world.step_size), rtol=1e-3)


def test_kitchen_goal_at_the_start_is_the_switch_and_zero_while_cooking():
    core = make("cook_serve-v0", backend="path", num_envs=8, goal_features=True)
    core.reset(seed=0)
    g = core.goal("jaco").reshape(8, GOAL_LITERALS, -1)
    keys = core.world.predicate_keys["jaco"]
    values = core.values["jaco"]
    # Approached(switch) = Reached(switch) ∧ GripperOpen: the hand is far from the dial, so Reached(switch)
    # decides, and its gradient points from the hand towards the dial.
    assert torch.allclose(g[:, 0, 0], values[:, keys.index("Reached(switch)")])
    state = core.world.get_state()
    towards = state.knob_pos - state.eef_pos["jaco"]
    assert (torch.einsum("nk,nk->n", g[:, 0, 1:4], towards) > 0).all()
    # Baxter waits for a hot dog and a customer; what it can act on there already holds: keep off the plate.
    gb = core.goal("baxter").reshape(8, GOAL_LITERALS, -1)
    bkeys = core.world.predicate_keys["baxter"]
    assert torch.allclose(gb[:, 0, 0], -core.values["baxter"][:, bkeys.index("Reached(red)")])
    assert (gb[:, 0, 0] > 0).all()
    # Waiting for the sausage to cook (q8) leaves nothing to do: the features are zero.
    core.reset(seed=0, initial_states={"jaco": 8}, strict=True)
    assert (core.goal("jaco") == 0).all()


def test_goal_features_extend_the_observation_and_its_spaces():
    core = make("cook_serve-v0", backend="path", num_envs=4, goal_features=True)
    plain = make("cook_serve-v0", backend="path", num_envs=4)
    for a in core.agents:
        extra = GOAL_LITERALS * (1 + core.world.action_dim[a])
        assert core.obs_dim(a) == plain.obs_dim(a) + extra
        obs, _ = core.reset(seed=1)
        assert obs[a].shape == (4, core.obs_dim(a))
        ref, _ = plain.reset(seed=1)
        w = core.world.obs_dim[a]
        assert torch.equal(obs[a][:, :w], ref[a][:, :w])  # world features unchanged
        assert torch.equal(
            obs[a][:, -core.runtimes[a].num_states :], ref[a][:, -plain.runtimes[a].num_states :]
        )
    check_env_specs(make_torch_env("cook_serve-v0", num_envs=4, backend="path", goal_features=True, seed=0))


@pytest.mark.parametrize("env_id", ["nav2d-v0"])
def test_the_pettingzoo_front_with_goal_features_passes_the_api_test(env_id):
    parallel_api_test(make_parallel_env(env_id, goal_features=True), num_cycles=30)


def test_nav2d_closed_form_jacobian_is_autograds():
    from tltl_bench.util.autograd import linearize_by_autograd

    world = make("nav2d-v0", num_envs=32).world
    world.reset(torch.ones(32, dtype=torch.bool), torch.Generator().manual_seed(0))
    action = torch.rand(32, 2) * 2 - 1
    values, jac = world.linearize("robot", world.pos, action)
    ref_values, ref_jac = linearize_by_autograd(
        lambda s: world.predicates("robot", s), lambda s, u: world.predict("robot", s, u), world.pos, action
    )
    torch.testing.assert_close(values, ref_values)
    torch.testing.assert_close(jac, ref_jac)


def test_while_the_ketchup_time_runs_the_goal_is_the_bun():
    # In q15 (the bottle gripped) the only way on is Over(ketchup, bun) ∧ KetchupApplied: no clause is
    # open until the ketchup time has passed, and that time runs only while the bottle is over the bun, so
    # the goal describes Over(ketchup, bun) rather than nothing.
    core = make("cook_serve-v0", backend="path", num_envs=4, goal_features=True)
    core.reset(seed=0, initial_states={"jaco": 15}, strict=True)
    keys = core.world.predicate_keys["jaco"]
    g = core.goal("jaco").reshape(4, GOAL_LITERALS, -1)
    assert torch.allclose(g[:, 0, 0], core.values["jaco"][:, keys.index("Over(ketchup, bun)")])
    assert (g[:, 0, 1:4].abs().sum(dim=1) > 0).all()


def test_a_partial_reset_gives_the_goal_features_of_a_whole_one():
    # The core computes a partial reset's goal features for the reset rows alone and keeps the others.
    core = make("cook_serve-v0", backend="path", num_envs=16, goal_features=True)
    core.reset(seed=2)
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        core.step({a: torch.rand(16, 7, generator=gen) * 2 - 1 for a in core.agents})
    mask = torch.zeros(16, dtype=torch.bool)
    mask[[1, 5, 6, 11]] = True
    obs, _ = core.reset(mask=mask, initial_states={"jaco": torch.full((16,), 13)})
    for a in core.agents:
        whole = core.observe(a)
        assert torch.equal(obs[a], whole)
