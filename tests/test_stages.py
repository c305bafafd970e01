"""Mid-task starts: stage banks recorded by the expert, snapshots, restores and the curriculum."""

from __future__ import annotations

import pytest
import torch

from tltl_bench.envs import make, make_parallel_env
from tltl_bench.envs.kitchen.expert import KitchenExpert
from tltl_bench.envs.stages import StageBank


@pytest.fixture(scope="module")
def path_core(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("TLTL_BENCH_CACHE", str(tmp_path_factory.mktemp("cache")))
    core = make("cook_serve-v0", backend="path", num_envs=8)
    assert len(core.stage_bank) > 0  # records the bank into the temporary cache
    yield core
    mp.undo()


def _mid_states(core, agent):
    c = core.runtimes[agent].compiled
    return torch.nonzero(~c.is_trap & ~c.accepting).flatten().tolist()


def test_the_bank_covers_every_stage_the_expert_passes(path_core):
    bank = path_core.stage_bank
    for agent in path_core.agents:
        assert bank.states(agent) == _mid_states(path_core, agent)
    assert len(bank) > 100


def test_every_start_agrees_with_the_world(path_core):
    core = path_core
    c = core.runtimes["jaco"].compiled
    for q in core.stage_bank.states("jaco"):
        _obs, info = core.reset(seed=1, initial_states={"jaco": torch.tensor(q)}, strict=True)
        assert info["jaco"].fspa_state.tolist() == [q] * core.num_envs
        # the automaton, stepped on the restored world, stays in q or moves on: it never falls to its trap
        q1, _ = c.step(core.q["jaco"], core.values["jaco"])
        assert not bool(c.is_trap[q1].any())


def test_a_start_in_the_cooking_wait_has_the_sausage_on_a_hot_grill(path_core):
    core = path_core
    c = core.runtimes["jaco"].compiled
    keys = list(c.predicates)
    cooked = [
        i
        for i, clause in enumerate(c.clauses)
        if any(lit.predicate == "Cooked" and lit.positive for lit in clause)
    ]
    waiting = [q for q in core.stage_bank.states("jaco") if bool(c.progress_mask[q, cooked].any())]
    assert waiting  # the stage that waits for the sausage to cook
    for q in waiting:
        core.reset(seed=4, initial_states={"jaco": torch.tensor(q)}, strict=True)
        v = core.values["jaco"]
        assert bool((v[:, keys.index("SwitchOn")] > 0).all())
        assert bool((v[:, keys.index("On(sausage, grill)")] > 0).all())
        assert bool((core.world.get_state().cook_time > 0).all())


def test_the_expert_finishes_the_task_from_any_stage(path_core):
    core = path_core
    for q in (3, 9, 15, 20):
        core.reset(seed=2, initial_states={"jaco": torch.tensor(q)}, strict=True)
        expert = KitchenExpert(core)
        for _ in range(600):
            core.step(expert.actions())
            if bool(core.done["jaco"].all()):
                break
        c = core.runtimes["jaco"].compiled
        assert bool(c.accepting[core.q["jaco"]].all()), (q, core.q["jaco"])


def test_a_start_at_rest_leaves_the_hands_where_the_expert_left_them_but_still(path_core):
    core = path_core
    moving = 0
    for q in core.stage_bank.states("jaco"):
        core.reset(seed=2, initial_states={"jaco": torch.tensor(q)}, strict=True)
        moving += sum(int((core.world.get_state().eef_vel[a].norm(dim=1) > 1e-3).sum()) for a in core.agents)
        core.reset(seed=2, initial_states={"jaco": torch.tensor(q)}, strict=True, at_rest=True)
        before = core.world.get_state()
        assert all(float(before.eef_vel[a].abs().max()) == 0.0 for a in core.agents)
        core.step({a: torch.zeros(core.num_envs, core.world.action_dim[a]) for a in core.agents})
        after = core.world.get_state()
        for a in core.agents:  # nothing commanded, nothing carried on: the hands hold still
            assert torch.allclose(after.eef_pos[a], before.eef_pos[a], atol=1e-6)
    assert moving > 0  # the bank's snapshots do move: the start at rest is what stills them


def test_snapshot_and_restore_round_trip(path_core):
    core = path_core
    core.reset(seed=3)
    snap = core.world.snapshot()
    before = {a: core.world.predicates(a, core.world.get_state()).clone() for a in core.agents}
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        core.step({a: torch.rand(core.num_envs, 7, generator=g) * 2 - 1 for a in core.agents})
    core.world.restore(torch.ones(core.num_envs, dtype=torch.bool), snap)
    for a in core.agents:
        torch.testing.assert_close(core.world.predicates(a, core.world.get_state()), before[a])


def test_an_unrecorded_state_is_a_clear_error(path_core):
    with pytest.raises(ValueError, match="the agents can start in"):
        path_core.reset(seed=0, initial_states={"jaco": torch.tensor(22)}, strict=True)


def test_a_strict_start_honours_every_requested_state_or_refuses(path_core):
    # Baxter picks up the plate only after Jaco has cooked: no recorded world has Jaco at its start
    with pytest.raises(ValueError, match="no world state recorded with jaco in 0, baxter in 3"):
        path_core.reset(
            seed=0, initial_states={"jaco": torch.tensor(0), "baxter": torch.tensor(3)}, strict=True
        )
    bank = path_core.stage_bank
    jaco = int(bank.q[bank.q[:, 1] == 3][0, 0])
    _obs, info = path_core.reset(
        seed=0, initial_states={"jaco": torch.tensor(jaco), "baxter": torch.tensor(3)}, strict=True
    )
    assert info["jaco"].fspa_state.tolist() == [jaco] * 8 and info["baxter"].fspa_state.tolist() == [3] * 8


def test_the_bank_is_cached_and_loads(path_core, tmp_path):
    path = tmp_path / "bank.pt"
    bank = path_core.stage_bank
    bank.save(path)
    again = StageBank.load(path)
    assert again.agents == bank.agents and torch.equal(again.q, bank.q)
    assert all(torch.equal(again.rows[k], bank.rows[k]) for k in bank.rows)
    twin = make("cook_serve-v0", backend="path", num_envs=2)
    assert len(twin.stage_bank) == len(bank)  # read from the cache, not recorded again


def test_random_start_state_through_pettingzoo(path_core):
    env = make_parallel_env("cook_serve-v0", backend="path")
    seen = set()
    for seed in range(6):
        _obs, info = env.reset(seed=seed, options={"fspa_state": {"jaco": "random"}})
        seen.add(info["jaco"]["fspa_state"])
    _obs, again = env.reset(seed=5, options={"fspa_state": {"jaco": "random"}})
    assert again["jaco"]["fspa_state"] == info["jaco"]["fspa_state"]  # seeded
    assert len(seen) > 1


def test_the_curriculum_starts_from_the_bank(path_core):
    from tltl_bench.envs.torchrl import SpecTorchEnv

    env = SpecTorchEnv(path_core, curriculum=1.0, seed=0)
    td = env.reset()
    q = td["jaco", "info", "fspa_state"].flatten()
    assert len(set(q.tolist())) > 1
    assert set(q.tolist()) <= set(path_core.stage_bank.states("jaco"))


def test_robosuite_restore_is_exact_after_a_reset():
    core = make("cook_serve-v0", stages=None)
    try:
        core.reset(seed=1)
        expert = KitchenExpert(core)
        for _ in range(60):
            core.step(expert.actions())
        snap, action = core.world.snapshot(), expert.actions()
        core.world.step(action)
        after = core.world.snapshot()
        core.reset(seed=7)  # another world first: the controllers' cached state must not leak through
        core.world.restore(torch.ones(1, dtype=torch.bool), snap)
        core.world.step(action)
        again = core.world.snapshot()
        assert all(torch.equal(again[k], after[k]) for k in after)
        assert float(after["sim/qvel"].abs().max()) > 0.0
        core.world.restore(torch.ones(1, dtype=torch.bool), core.world.at_rest(after))
        still = core.world.get_state()
        assert all(float(still.eef_vel[a].abs().max()) == 0.0 for a in core.agents)
    finally:
        core.world.close()


def test_robosuite_mid_task_start_is_consistent():
    env = make_parallel_env("cook_serve-v0")
    try:
        _obs, info = env.reset(seed=3, options={"fspa_state": {"jaco": 12}})
        assert info["jaco"]["fspa_state"] == 12
        core = env.core
        expert = KitchenExpert(core)
        for _ in range(500):
            core.step(expert.actions())
            if bool(core.done["jaco"].all()):
                break
        assert bool(core.runtimes["jaco"].compiled.accepting[core.q["jaco"]].all())
    finally:
        env.close()
