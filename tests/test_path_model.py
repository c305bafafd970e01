"""The path kitchen at N = 1 on NumPy arrays (`tltl_bench.envs.kitchen.path_model`) is `PathKitchenWorld`,
bit for bit: its step (grasps, carries, releases, drops, the switch, the timers, the customer), every
predicate of both agents, both observations, and what the shield reads (the predicted values and their
Jacobians, the coupled ones included), over seeded episodes of the FSPA expert with noise and random
actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tltl_bench.envs import make
from tltl_bench.envs.kitchen.expert import KitchenExpert
from tltl_bench.envs.kitchen.layout import AGENTS
from tltl_bench.envs.kitchen.path_model import STATE, PathKitchenModel
from tltl_bench.util import lazy


def _bits(x) -> np.ndarray:
    x = np.asarray(x)
    return x.view(np.int32) if x.dtype == np.float32 else x


def _same(a, b, where: str) -> None:
    assert a.shape == b.shape and np.array_equal(_bits(a), _bits(b)), (where, a, b)


def _check_state(model: PathKitchenModel, world, where: str) -> None:
    fresh = PathKitchenModel(world)  # the world's state, read again
    for name in STATE:
        _same(model.view(name), fresh.view(name), f"{where}: {name}")
    for a in AGENTS:
        _same(
            model.predicates(a),
            world.predicates(a, world.get_state())[0].numpy(),
            f"{where}: {a}'s predicates",
        )
        obs = np.zeros(world.obs_dim[a], dtype=np.float32)
        model.observe(a, obs)
        _same(obs, world.observe(a)[0].numpy(), f"{where}: {a}'s observation")


def _check_shield(model: PathKitchenModel, core, actions: dict, where: str) -> None:
    """The values and Jacobians of each agent's barrier columns at its shield's three predictions."""
    state, ix = core.world.get_state(), torch.tensor([0])
    proposed = {a: actions[a][0].numpy() for a in AGENTS}
    for i, a in enumerate(AGENTS):
        used, other = core.runtimes[a].shield._used, AGENTS[1 - i]
        coupled = core._coupled[a][other]
        mask = torch.isin(used, coupled).numpy()
        shown = model.shield_values(proposed, {b: core.runtimes[b].shield._used.numpy() for b in AGENTS})
        vals, jac, cross = model.shield_jacobians(a, proposed, used.numpy(), mask)
        for kind, (joint, ahead) in enumerate(((True, False), (True, True), (False, False))):
            v, j, others = core.shield_prediction(a, state, actions, joint=joint, ahead=ahead)
            want = lazy.columns(v, used)[0].numpy()
            _same(vals[kind], want, f"{where}: {a} values {kind}")
            _same(shown[i, kind, : len(used)], want, f"{where}: {a} shown values {kind}")
            _same(jac[kind], lazy.rows(j, ix, used)[0].numpy(), f"{where}: {a} Jacobian {kind}")
            if joint:
                got = lazy.rows(others[other], ix, coupled)[0].numpy()
                _same(cross[kind][mask], got, f"{where}: {a} cross Jacobian {kind}")


def _episodes(options: dict, seed: int, steps: int, shield_every: int = 1) -> dict:
    """Step the world (through its core, the shield on) and the model side by side, the model from
    the actions the world was stepped with; counts of what happened."""
    core = make("cook_serve-v0", backend="path", **options)
    world, taken = core.world, []
    step = world.step

    def recording(actions):
        taken.append({a: torch.as_tensor(actions[a]).reshape(-1).numpy().astype(np.float32) for a in AGENTS})
        return step(actions)

    world.step = recording
    expert = KitchenExpert(core, noise=0.3, seed=seed)
    rng = np.random.default_rng(seed)
    core.reset(seed=seed)
    model = PathKitchenModel(world)
    counts = dict.fromkeys(("grasps", "releases", "cooked", "ketchup", "ready", "customer"), 0)
    for t in range(steps):
        actions = expert.actions()
        for a in AGENTS:
            act = actions[a].clone()
            act[:, 3:6] += torch.from_numpy(rng.normal(0.0, 0.3, (1, 3)).astype(np.float32))
            if rng.random() < 0.1:  # now and then anything, out of bounds too
                act = torch.from_numpy(rng.uniform(-1.3, 1.3, (1, 7)).astype(np.float32))
            actions[a] = act
        if t % shield_every == 0:
            _check_shield(model, core, actions, f"step {t}")
        held, sc = model.view("held").copy(), model.view("sc").copy()
        _obs, _rew, term, trunc, _info = core.step(actions)
        model.step(taken[-1])
        _check_state(model, world, f"step {t}")
        now = model.view("held")
        counts["grasps"] += int(((held < 0) & (now >= 0)).sum())
        counts["releases"] += int(((held >= 0) & (now < 0)).sum())
        new = model.view("sc")
        counts["cooked"] += int(new[1] > sc[1])
        counts["ketchup"] += int(new[2] > sc[2])
        counts["ready"] += int(new[3] > sc[3])
        counts["customer"] += int(new[5] == new[4])
        if any(bool(term[a][0]) or bool(trunc[a][0]) for a in AGENTS):
            core.reset()
            model.load(world)
    return counts


def test_the_model_steps_and_reads_as_the_world():
    counts = _episodes({}, seed=2, steps=600, shield_every=8)
    assert counts["grasps"] >= 3 and counts["releases"] >= 3
    assert counts["cooked"] > 0 and counts["ketchup"] > 0 and counts["ready"] == 1 and counts["customer"] == 1


@pytest.mark.parametrize(
    "options",
    [{"gain_noise": 0.3}, {"hold_orientation": True}, {"ketchup_tilt": 0.2}],
    ids=["gain-noise", "hold-orientation", "ketchup-tilt"],
)
def test_the_worlds_options_are_the_models(options):
    counts = _episodes(options, seed=0, steps=160, shield_every=8)
    assert counts["grasps"] >= 1
