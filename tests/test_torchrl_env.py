"""The native TorchRL front (`SpecTorchEnv`): specs, partial resets, seeding, the curriculum, episode ends."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import check_env_specs

from tltl_bench.envs.torchrl import INFO_KEYS, SpecTorchEnv, make_torch_env


@pytest.mark.parametrize("shield", [True, False])
def test_check_env_specs(shield):
    env = make_torch_env("nav2d-v0", num_envs=4, shield=shield, curriculum=0.5, seed=0)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td.batch_size == torch.Size([4])
    assert td["robot", "observation"].shape == (4, 1, env.core.obs_dim("robot"))
    assert set(td["robot", "info"].keys()) == set(INFO_KEYS)
    assert ("robot", "action") in env.full_action_spec.keys(True, True)


def test_check_env_specs_with_two_agents_on_the_path_kitchen():
    env = make_torch_env("cook_serve-v0", backend="path", num_envs=2, curriculum=0.5, seed=0)
    assert env.agents == ("jaco", "baxter")
    check_env_specs(env, seed=0)


def test_the_observation_ends_with_the_one_hot_fspa_state():
    env = make_torch_env("nav2d-v0", num_envs=4, curriculum=1.0, seed=1)
    td = env.reset()
    q = env.core.runtimes["robot"].num_states
    one_hot = td["robot", "observation"][:, 0, -q:]
    assert torch.equal(one_hot.argmax(-1), td["robot", "info", "fspa_state"][:, 0])
    assert torch.equal(one_hot.sum(-1), torch.ones(4))


def test_partial_reset_resets_only_the_masked_environments():
    env = make_torch_env("nav2d-v0", num_envs=4, seed=0)
    td = env.reset()
    for _ in range(3):
        td = env.rand_step(td)
        td = td["next"]
    before = td["robot", "observation"].clone()
    reset = torch.tensor([True, False, True, False])
    td.set("_reset", reset[:, None])
    out = env.reset(td)
    assert torch.equal(env.core.t, torch.tensor([0, 3, 0, 3]))
    after = out["robot", "observation"]
    assert torch.equal(after[~reset], before[~reset])
    assert not torch.equal(after[reset], before[reset])


def test_episodes_end_at_the_horizon_and_a_rollout_restarts_them():
    env = make_torch_env("nav2d-v0", num_envs=3, horizon=5, seed=0)

    def stand_still(td):
        return td.set(("robot", "action"), torch.zeros(3, 1, 2))

    data = env.rollout(12, stand_still, break_when_any_done=False)
    nxt = data["next"]
    assert torch.equal(
        nxt["done"][:, :, 0].any(0), torch.tensor([False] * 4 + [True] + [False] * 4 + [True] + [False] * 2)
    )
    assert bool(nxt["truncated"][:, 4].all()) and not bool(nxt["terminated"].any())
    assert bool(nxt["robot", "truncated"][:, 4].all()) and not bool(nxt["robot", "mask"][:, 4].any())
    assert bool(data["robot", "mask"][:, 5].all())  # restarted
    assert int(env.core.t.max()) <= 5


def test_two_environments_with_one_seed_give_the_same_episodes():
    def run(seed):
        env = make_torch_env("nav2d-v0", num_envs=4, curriculum=0.5, seed=seed)
        torch.manual_seed(123)  # the random actions
        return env.rollout(30, break_when_any_done=False)

    a, b, c = run(7), run(7), run(8)
    for key in (("robot", "observation"), ("next", "robot", "reward"), ("robot", "info", "fspa_state")):
        assert torch.equal(a[key], b[key])
    assert not torch.equal(a["robot", "observation"], c["robot", "observation"])


def test_the_curriculum_starts_in_non_trap_non_accepting_states():
    env = make_torch_env("nav2d-v0", num_envs=256, curriculum=1.0, seed=0)
    compiled = env.core.runtimes["robot"].compiled
    q = env.reset()["robot", "info", "fspa_state"].flatten()
    assert not bool(compiled.is_trap[q].any()) and not bool(compiled.accepting[q].any())
    assert set(q.tolist()) == set(torch.nonzero(~compiled.is_trap & ~compiled.accepting).flatten().tolist())
    plain = make_torch_env("nav2d-v0", num_envs=256, curriculum=0.0, seed=0)
    assert set(plain.reset()["robot", "info", "fspa_state"].flatten().tolist()) == {compiled.fspa.initial}


def test_the_curriculum_resets_the_world_through_its_consistent_reset_hook():
    env = make_torch_env("nav2d-v0", num_envs=8, curriculum=1.0, seed=0)
    world = env.core.world
    calls = []
    plain_reset = world.reset

    def consistent_reset(mask, generator, agent_states):
        calls.append(agent_states["robot"].clone())
        plain_reset(mask, generator)

    world.consistent_reset = consistent_reset
    td = env.reset()
    assert len(calls) == 1 and torch.equal(calls[0], td["robot", "info", "fspa_state"][:, 0])


def test_a_done_agent_stands_still_until_every_agent_is_done():
    env = make_torch_env("nav2d-v0", num_envs=2, seed=0)
    env.reset()
    # as if env 0's robot had accepted, in a world where another agent still acts
    env._terminated["robot"][0] = env._done["robot"][0] = True
    pos = env.core.world.pos.clone()
    out = env.step(TensorDict({"robot": TensorDict({"action": torch.ones(2, 1, 2)}, [2, 1])}, [2]))
    moved = (env.core.world.pos - pos).norm(dim=-1)
    assert moved[0] == 0 and moved[1] > 0
    assert out["next", "robot", "reward"][0].item() == 0.0
    assert not bool(out["next", "robot", "mask"][0])


def test_bad_options_are_refused():
    core = make_torch_env("nav2d-v0", num_envs=2).core
    with pytest.raises(ValueError, match="curriculum"):
        SpecTorchEnv(core, curriculum=1.5)
    with pytest.raises(ValueError, match="done_mode"):
        SpecTorchEnv(core, done_mode="some")


def test_the_adaptive_curriculum_favours_the_start_states_episodes_fail_to_leave():
    env = make_torch_env("nav2d-v0", num_envs=512, curriculum=1.0, curriculum_mix="adaptive", seed=0)
    env.reset()
    mix, compiled = env.adaptive, env.core.runtimes["robot"].compiled
    starts = mix.starts["robot"]
    k = len(starts)
    assert k >= 2 and torch.allclose(
        mix.probabilities("robot"), torch.full((k,), 1.0 / k, dtype=torch.float64)
    )
    # Episodes from the first start state leave it (the automaton moves to another non-trap state),
    # the others end where they began: the first state's share falls to its uniform half.
    start = env.core.q["robot"].clone()
    first = start == starts[0]
    other = int(next(q for q in torch.nonzero(~compiled.is_trap).flatten().tolist() if q != int(starts[0])))
    env.core.q["robot"] = torch.where(first, torch.full_like(start, other), start)
    env.adaptive.stepped({"robot": ~first})
    assert float(mix.episodes["robot"].sum()) == pytest.approx(512.0)
    assert float(mix.leaves["robot"][0]) == pytest.approx(float(first.sum()))
    p = mix.probabilities("robot")
    assert float(p.sum()) == pytest.approx(1.0)
    assert float(p[0]) < 1.0 / k and bool((p[1:] > 1.0 / k).all())
    # the draws follow the mix, and the counts survive a checkpoint
    env.core.q["robot"] = start
    drawn = env.reset()["robot", "info", "fspa_state"].flatten()
    assert float((drawn == starts[0]).float().mean()) < 0.75 / k
    again = make_torch_env("nav2d-v0", num_envs=512, curriculum=1.0, curriculum_mix="adaptive", seed=0)
    again.load_curriculum_state(env.curriculum_state())
    again.reset()
    assert torch.allclose(again.adaptive.probabilities("robot"), env.adaptive.probabilities("robot"))


def test_an_unknown_curriculum_mix_is_refused():
    with pytest.raises(ValueError, match="curriculum_mix"):
        make_torch_env("nav2d-v0", num_envs=2, curriculum=0.5, curriculum_mix="greedy")


def test_task_start_progress_rises_to_one_at_acceptance_and_is_zero_for_curriculum_starts():
    """``task_start`` and ``progress``: the expert's episodes from the task's start reach 1.0 when
    accepted and rise monotonically on the way; curriculum starts are flagged and read 0."""
    from tltl_bench.envs.nav2d_expert import Nav2dExpert

    env = make_torch_env("nav2d-v0", num_envs=8, seed=3)
    expert = Nav2dExpert(env.core)
    td = env.reset()
    info = td["robot", "info"]
    assert bool(info["task_start"].all()) and float(info["progress"].max()) < 1.0
    last = info["progress"].flatten().clone()
    ended = torch.zeros(8, dtype=torch.bool)
    for _ in range(200):
        td["robot", "action"] = expert.act("robot")[:, None]
        nxt = env.step(td)["next"]
        progress = nxt["robot", "info", "progress"].flatten()
        assert bool((progress >= last - 1e-6).all())  # the deepest state so far never gets shallower
        last = progress.clone()
        accepted = nxt["robot", "info", "accepted"].flatten()
        assert torch.equal(progress[accepted], torch.ones(int(accepted.sum())))
        ended |= nxt["robot", "done"].flatten()
        if bool(ended.all()):
            break
        td = nxt
    assert bool(ended.all()) and float(last.min()) == 1.0

    drawn = make_torch_env("nav2d-v0", num_envs=64, curriculum=1.0, seed=0).reset()["robot", "info"]
    assert not bool(drawn["task_start"].any()) and float(drawn["progress"].abs().max()) == 0.0
