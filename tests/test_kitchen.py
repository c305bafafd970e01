"""cook_serve-v0: the kitchen's predicates, specs, shield model, modelling rules and PettingZoo API.

The predicate and spec tests need no simulator. The environment tests share one robosuite kitchen (a
build takes seconds) and keep their rollouts short; the long ones are marked `slow`.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test
from torchrl.envs import check_env_specs

from tltl_bench.automata import build_fspa, check_feasibility
from tltl_bench.envs import make, make_parallel_env, registered
from tltl_bench.envs.kitchen.layout import AGENTS, OBJECTS, Layout
from tltl_bench.envs.kitchen.linearize import linearize_plan
from tltl_bench.envs.kitchen.predicates import (
    BOUND,
    FAMILIES,
    PredicateLibrary,
    all_keys,
    is_actionable,
)
from tltl_bench.envs.kitchen.state import KitchenState
from tltl_bench.envs.torchrl import SpecTorchEnv
from tltl_bench.logic.spec import load_spec
from tltl_bench.util.autograd import linearize_by_autograd
from tltl_bench.util.lazy import whole

from conftest import SPECS

HOMES = {"jaco": (-0.203, -0.268, 1.007), "baxter": (0.010, 0.204, 0.985)}
NON_ACTIONABLE = {"Holding", "Cooked", "KetchupApplied", "HotDogReady", "CustomerPresent"}


def random_state(n: int, seed: int = 0, held: int = -1) -> KitchenState:
    """A batch of plausible kitchen states (positions over the counter, unit quaternions)."""
    g = torch.Generator().manual_seed(seed)
    u = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
    box = lambda *shape: torch.tensor([-0.4, -0.6, 0.8]) + u(*shape, 3) * torch.tensor([0.8, 1.2, 0.5])  # noqa: E731
    quat = lambda *shape: torch.nn.functional.normalize(u(*shape, 4) * 2 - 1, dim=-1)  # noqa: E731
    k = len(OBJECTS)
    attached = torch.zeros(n, k)
    if held >= 0:
        attached[:, held] = 1.0
    return KitchenState(
        eef_pos={a: box(n) for a in AGENTS},
        eef_quat={a: quat(n) for a in AGENTS},
        eef_vel={a: (u(n, 3) - 0.5) * 0.4 for a in AGENTS},
        gripper={a: u(n) for a in AGENTS},
        attached={"jaco": attached, "baxter": torch.zeros(n, k)},
        held={"jaco": torch.full((n,), held), "baxter": torch.full((n,), -1)},
        obj_pos=box(n, k),
        obj_quat=quat(n, k),
        switch_angle=u(n) * 1.3,
        knob_pos=box(n),
        stand_pos=box(n),
        cook_time=(u(n) * 80).round(),
        ketchup_time=(u(n) * 20).round(),
        hotdog_ready=(u(n) > 0.5).float(),
        customer_time=torch.full((n,), 100.0),
        t=(u(n) * 500).round(),
    )


@pytest.fixture(scope="module")
def library() -> PredicateLibrary:
    return PredicateLibrary(Layout(), HOMES)


# -- predicates ----------------------------------------------------------------------------------------
def test_every_predicate_is_finite_bounded_and_batched(library):
    keys = all_keys()
    state = random_state(7)
    for agent in AGENTS:
        values = library.evaluate(state, agent, keys)
        assert values.shape == (7, len(keys))
        assert torch.isfinite(values).all()
        assert (values.abs() <= BOUND).all()
        # one instance at a time gives the same columns as the whole plan
        for j in (0, len(keys) // 2, len(keys) - 1):
            assert torch.equal(library.evaluate(state, agent, [keys[j]])[:, 0], values[:, j])
    assert {name for name, f in FAMILIES.items() if not f.actionable} == NON_ACTIONABLE


def test_predicates_mean_what_the_knowledge_base_says(library):
    lay = library.layout
    s = random_state(1)
    at_home = replace(
        s,
        eef_pos={**s.eef_pos, "jaco": torch.tensor([HOMES["jaco"]])},
        gripper={**s.gripper, "jaco": torch.zeros(1)},
    )
    v = dict(zip(("home", "open", "closed"), library.evaluate(at_home, "jaco", ["Reached(home)", "GripperOpen", "GripperClosed"])[0].tolist()))  # fmt: skip
    assert v["home"] == pytest.approx(lay.home_radius) and v["open"] > 0 > v["closed"]
    # the switch is on past π/6, in both directions of the threshold
    for angle, on in ((lay.switch_threshold + 0.05, True), (lay.switch_threshold - 0.05, False)):
        s2 = replace(s, switch_angle=torch.tensor([angle]))
        assert (library.evaluate(s2, "jaco", ["SwitchOn"])[0, 0] > 0) == on
    # the sausage resting on the grill's plate is On(sausage, grill), and not On(sausage, bun)
    pos = s.obj_pos.clone()
    pos[0, OBJECTS.index("sausage")] = torch.tensor(lay.grill_centre)
    on = library.evaluate(replace(s, obj_pos=pos), "jaco", ["On(sausage, grill)", "On(sausage, bun)"])[0]
    assert on[0] > 0 > on[1]
    # the safe box: inside it every face is positive; outside one face is negative
    inside = torch.tensor(
        [[(lo + hi) / 2 for lo, hi in zip(lay.safe_box["jaco"].lo, lay.safe_box["jaco"].hi)]]
    )
    faces = [f"SafeBox({f})" for f in ("xmin", "xmax", "ymin", "ymax", "zmin", "zmax")]
    assert (library.evaluate(replace(s, eef_pos={**s.eef_pos, "jaco": inside}), "jaco", faces) > 0).all()
    below = inside.clone()
    below[0, 2] = lay.safe_box["jaco"].lo[2] - 0.01
    box = library.evaluate(replace(s, eef_pos={**s.eef_pos, "jaco": below}), "jaco", faces)[0]
    assert box[4] < 0 and (box[[0, 1, 2, 3, 5]] > 0).all()


def test_unknown_predicate_names_the_known_ones(library):
    with pytest.raises(KeyError, match=r"Reached\(sausage\)"):
        library.plan(["Reached(fridge)"])


def test_fast_linearisation_matches_autograd_through_the_plain_graph(library):
    # central differences in float32: the affine predicates (the gripper, the safe box) within 1e-5
    for held in (-1, OBJECTS.index("sausage")):
        state = random_state(3, seed=5, held=held)
        keys = all_keys()
        plan = library.plan(keys)
        action = torch.rand(3, 7, generator=torch.Generator().manual_seed(1)) * 2 - 1
        predict = lambda s, a: s.predict("jaco", a, gain=0.004, damping=0.7, dt=0.05, gripper_rate=0.25)  # noqa: E731
        fast = [whole(x) for x in linearize_plan(plan, predict(state, action), "jaco")]
        plain = linearize_by_autograd(lambda s, plan=plan: plan(s, "jaco"), predict, state, action)
        assert torch.allclose(fast[0], plain[0]) and torch.allclose(fast[1], plain[1], atol=1e-4)
        assert fast[1][..., 3:6].abs().max() == 0  # the angular velocity moves no predicate of the model


# -- specs ---------------------------------------------------------------------------------------------
SIZES = {"cook.tltl": ((23, 45), (24, 69)), "serve.tltl": ((8, 16), (8, 22))}
"""(states, edges) of each kitchen automaton, of the task alone and with the knowledge base (README)."""


@pytest.mark.parametrize("name", ["cook.tltl", "serve.tltl"])
def test_specs_are_feasible_and_use_only_kitchen_predicates(name, library):
    spec = load_spec(SPECS / name, require_task=True)
    assert check_feasibility(spec.task, spec.knowledge).feasible
    keys = spec.predicate_keys()
    library.plan(keys)  # every instance exists
    assert all(is_actionable(k) == (k.split("(")[0] not in NON_ACTIONABLE) for k in keys)
    plain, full = build_fspa(spec.task), build_fspa(spec.task, spec.knowledge)
    sizes = tuple((len(f.states), len(f.edges)) for f in (plain, full))
    assert sizes == SIZES[name], sizes


# -- the environment ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def env():
    e = make_parallel_env(
        "cook_serve-v0", render_mode="rgb_array", render_size=(48, 64), customer_steps=(5, 5)
    )
    yield e
    e.close()


def rollout(env, seed: int, steps: int):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [np.concatenate([obs[a] for a in AGENTS])]
    for _ in range(steps):
        acts = {a: rng.uniform(-1, 1, 7).astype(np.float32) for a in env.agents}
        obs, rew, *_ = env.step(acts)
        out.append(np.concatenate([*(obs[a] for a in sorted(obs)), [rew[a] for a in sorted(rew)]]))
    return out


def test_world_linearize_matches_the_shields(env):
    env.reset(seed=4)
    w = env.core.world
    state = w.get_state()
    action = torch.rand(1, 7, generator=torch.Generator().manual_seed(0)) * 2 - 1
    for agent in AGENTS:
        values, jac = (whole(x) for x in w.linearize(agent, state, action))
        ref = linearize_by_autograd(
            lambda s, a=agent: w.predicates(a, s), lambda s, u, a=agent: w.predict(a, s, u), state, action
        )
        assert torch.equal(values, ref[0]) and torch.allclose(jac, ref[1], atol=1e-4)


def test_linearize_joint_has_the_other_robots_jacobian_in_the_coupled_columns(env):
    """The shield's coupled barriers: agent a's predicates at the state predicted under both robots'
    actions, with their Jacobian by each robot's action, equal autograd through both predictions."""
    env.reset(seed=4)
    w = env.core.world
    state = w.get_state()
    g = torch.Generator().manual_seed(1)
    actions = {a: torch.rand(1, 7, generator=g) * 2 - 1 for a in AGENTS}
    for agent in AGENTS:
        other = AGENTS[1 - AGENTS.index(agent)]
        values, jac, cross = w.linearize_joint(agent, state, actions)
        cols = w.coupled_columns(agent)[other]
        assert [w.plans[agent].keys[int(c)] for c in cols] == ["Apart"]
        a_me = actions[agent].clone().requires_grad_(True)
        a_other = actions[other].clone().requires_grad_(True)
        ref = w.plans[agent](w.predict(agent, w.predict(other, state, a_other), a_me), agent)
        assert torch.allclose(whole(values), ref.detach(), atol=1e-6)
        d_me, d_other = torch.autograd.grad(ref[0, cols].sum(), (a_me, a_other))
        assert torch.allclose(jac.rows(torch.tensor([0]), cols)[0, 0], d_me[0], atol=1e-4)
        got = cross[other].rows(torch.tensor([0]), cols)[0, 0]
        assert torch.allclose(got, d_other[0], atol=1e-4) and float(got.abs().max()) > 1e-3
        # every other column reads this robot's own state alone
        rest = torch.tensor([c for c in range(len(w.plans[agent].keys)) if c not in cols.tolist()])
        assert float(cross[other].rows(torch.tensor([0]), rest).abs().max()) == 0.0


def test_registered_and_parallel_api(env):
    assert "cook_serve-v0" in registered()
    assert env.possible_agents == ["jaco", "baxter"]
    assert env.action_space("jaco").shape == (7,)
    parallel_api_test(env, num_cycles=12)


def test_torchrl_specs(env):
    check_env_specs(SpecTorchEnv(env.core, seed=0), seed=0)


def test_parallel_seed():
    parallel_seed_test(lambda: make_parallel_env("cook_serve-v0", render_size=(48, 64)), num_cycles=4)


def test_two_runs_with_one_seed_are_identical(env):
    other = make_parallel_env("cook_serve-v0", render_size=(48, 64), customer_steps=(5, 5))
    try:
        a, b = rollout(env, 11, 15), rollout(other, 11, 15)
    finally:
        other.close()
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(rollout(env, 12, 0)[0], a[0])  # another seed, another layout


def test_observation_holds_world_features_and_the_fspa_state(env):
    obs, info = env.reset(seed=0)
    w = env.core.world
    for agent in AGENTS:
        assert obs[agent].shape == env.observation_space(agent).shape
        assert np.allclose(obs[agent][:3], w.get_state().eef_pos[agent][0].numpy(), atol=1e-6)
        q = info[agent]["fspa_state"]
        one_hot = obs[agent][w.obs_dim[agent] :]
        assert one_hot[q] == 1 and one_hot.sum() == 1
        assert env.explain(agent).startswith(f"q{q} at reset")


def test_customer_arrives_and_render_works_headless(env):
    env.reset(seed=2)
    w = env.core.world
    lib = w.library
    present = lambda: float(lib.evaluate(w.get_state(), "baxter", ["CustomerPresent"])[0, 0])  # noqa: E731
    assert present() < 0
    for _ in range(5):
        env.step({a: np.zeros(7, np.float32) for a in env.agents})
    assert present() > 0
    img = env.render()
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 5


def up(z: float) -> np.ndarray:
    return np.array([0.0, 0.0, z])


def drive(env, agent, target, grip, steps):
    w = env.core.world
    for _ in range(steps):
        p = w.get_state().eef_pos[agent][0].numpy()
        acts = {a: np.r_[np.zeros(6), -1.0].astype(np.float32) for a in env.agents}
        acts[agent] = np.r_[np.clip((target - p) / 0.02, -1, 1), np.zeros(3), grip].astype(np.float32)
        env.step(acts)
    return w.get_state()


def test_the_path_level_starts_each_hand_where_robosuite_does(env):
    """`path.HOMES` and `path.HOME_QUATS` are measured in the robosuite kitchen: they must follow its
    layout (a robot's base moved moves its home)."""
    from tltl_bench.envs.kitchen.path import HOME_QUATS, HOMES

    env.reset(seed=0)
    scene = env.core.world.scene
    reading = scene.read()
    for a in AGENTS:
        np.testing.assert_allclose(scene.home[a], HOMES[a], atol=1e-5)
        np.testing.assert_allclose(reading[f"{a}_quat"], HOME_QUATS[a], atol=1e-5)


def test_the_forearms_apart_reads_are_the_robots_own(env):
    """`Layout.forearm` is measured in this scene: at reset each robot's wrist body lies there from its
    grip site, and in every pose on the grip site's approach axis (so the held orientation keeps it)."""
    env.reset(seed=0)
    layout = env.core.world.layout
    for a, (world, local) in env.core.world.scene.forearms().items():
        np.testing.assert_allclose(world, layout.forearm[a], atol=2e-4)
        np.testing.assert_allclose(local[:2], 0.0, atol=1e-6)


def test_jacos_reach_sphere_is_centred_on_its_shoulder(env):
    """`Layout.reach`'s centre is Jaco's second joint (link 2's origin, on its base's vertical axis), a
    fixed point: where it is at reset and after the arm has moved."""
    import mujoco

    w = env.core.world
    m, d = w.scene.sim.model._model, w.scene.sim.data._data
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot0_j2s7s300_link_2")
    env.reset(seed=0)
    np.testing.assert_allclose(d.xpos[body], w.layout.reach["jaco"][0], atol=2e-4)
    drive(env, "jaco", np.asarray(w.homes["jaco"]) + np.array([0.1, 0.15, -0.05]), -1.0, 20)
    np.testing.assert_allclose(d.xpos[body], w.layout.reach["jaco"][0], atol=1e-3)  # within a millimetre


def _drive_jaco_at(core, target: np.ndarray):
    """One step of Jaco's hand sent at `target` at full speed (proportional within 2 cm), orientation
    and gripper still, Baxter holding still; returns the step's info."""
    p = core.world.get_state().eef_pos["jaco"][0].numpy()
    acts = {a: torch.tensor([[0, 0, 0, 0, 0, 0, -1.0]]) for a in AGENTS}
    acts["jaco"] = torch.tensor([[*np.clip((target - p) / 0.02, -1, 1), 0, 0, 0, -1.0]], dtype=torch.float32)
    return core.step(acts)[4]


def test_the_shield_stops_jacos_hand_before_its_fingers_meet_the_counter():
    """Jaco's fingertips reach about 2 cm below its grip site; its safe box's floor keeps them off the
    counter (a learnt policy pressed them on it, and under that friction the arm moved where the
    shield's model did not say). A hand sent down at full speed is stopped by the shield above the
    floor, with no finger touching the counter."""
    import mujoco

    core = make("cook_serve-v0", stages=None, hold_orientation=True)
    w = core.world
    m, d = w.scene.sim.model._model, w.scene.sim.data._data
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_collision")
    fingers = {
        mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in w.scene.robots[0].gripper["right"].bodies
    }
    floor = w.layout.safe_box["jaco"].lo[2]
    target = np.array([-0.15, -0.15, 0.60])  # under the counter
    try:
        core.reset(seed=0)
        lowest = np.inf
        for _ in range(70):
            p = w.get_state().eef_pos["jaco"][0].numpy()
            _drive_jaco_at(core, target)
            touching = [
                c for c in d.contact[: d.ncon] if table in (c.geom1, c.geom2)
                and {int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])} & fingers
            ]  # fmt: skip
            assert not touching, f"Jaco's fingers touch the counter with its grip site at z = {p[2]:.3f}"
            lowest = min(lowest, float(w.get_state().eef_pos["jaco"][0, 2]))
        assert floor <= lowest < floor + 0.02  # driven to its floor, and held there
    finally:
        w.close()


def test_a_full_speed_drive_into_jacos_back_corner_stays_inside_its_box():
    """Sent down and back at full speed into the corner of its safe box's back face and floor, Jaco's
    hand is stopped inside (the promise: every barrier ≥ 0 at every step). With the orientation held
    at the position's stiffness the wrist's torque saturated low at that face and the hand kept moving
    back under the shield's forward correction, crossing `SafeBox(xmin)` at step 17."""
    core = make("cook_serve-v0", stages=None, hold_orientation=True)
    w = core.world
    compiled = core.runtimes["jaco"].compiled
    target = np.array([-0.33, -0.20, 0.60])  # behind the back face, under the counter
    try:
        core.reset(seed=0)
        least = np.inf
        for _ in range(30):
            info = _drive_jaco_at(core, target)
            least = min(least, float(info["jaco"].cbf_min[0]))
            assert not bool(compiled.is_trap[core.q["jaco"]][0]), f"a barrier crossed: {least * 1000:.1f} mm"
        assert 0.0 <= least < 0.01  # driven to the corner, and held inside it
    finally:
        w.close()


def test_held_orientation_turns_the_grippers_back_to_their_reset_orientation():
    core = make("cook_serve-v0", shield=False, stages=None, hold_orientation=True)
    w = core.world

    def error(a: str) -> float:  # degrees from the orientation at reset
        q = w.get_state().eef_quat[a][0].double().numpy()
        return float(np.degrees(2 * np.arccos(min(1.0, abs(float(q @ w._hold_quat[a]))))))

    try:
        core.reset(seed=3)
        spin = torch.tensor([[0.0, 0.0, 0.0, 0.7, -0.4, 0.0, -1.0]])
        w.hold_orientation = False
        for _ in range(8):
            core.step(dict.fromkeys(AGENTS, spin))
        turned = {a: error(a) for a in AGENTS}
        assert min(turned.values()) > 10.0
        w.hold_orientation = True  # the same rotation command is now ignored
        for _ in range(20):
            core.step(dict.fromkeys(AGENTS, spin))
        for a in AGENTS:
            assert error(a) < 3.0 < turned[a] / 3
    finally:
        w.close()


def test_closing_the_gripper_at_the_knob_turns_the_grill_on(env):
    env.reset(seed=0)
    w = env.core.world
    knob = w.get_state().knob_pos[0].numpy()
    s = drive(env, "jaco", knob, -1.0, 30)
    assert np.linalg.norm(s.eef_pos["jaco"][0].numpy() - knob) < w.layout.reach_radius
    assert float(s.switch_angle[0]) < w.layout.switch_threshold
    s = drive(env, "jaco", knob, 1.0, 6)
    assert float(s.switch_angle[0]) > w.layout.switch_threshold
    assert int(env.core.q["jaco"][0]) == 3  # approached, gripped, switched on: the first three stages


@pytest.mark.slow
def test_a_grasp_welds_the_sausage_and_the_hot_grill_cooks_it(env):
    env.reset(seed=0)
    w = env.core.world
    knob = w.get_state().knob_pos[0].numpy()
    drive(env, "jaco", knob, -1.0, 30)
    drive(env, "jaco", knob, 1.0, 6)
    sausage = w.get_state().obj("sausage")[0].numpy()
    drive(env, "jaco", sausage + up(0.08), -1.0, 40)
    drive(env, "jaco", sausage, -1.0, 40)
    s = drive(env, "jaco", sausage, 1.0, 5)
    assert int(s.held["jaco"][0]) == OBJECTS.index("sausage")
    grill = np.array(w.layout.grill_centre)
    drive(env, "jaco", sausage + up(0.1), 1.0, 30)
    drive(env, "jaco", grill + up(0.08), 1.0, 60)
    s = drive(env, "jaco", grill + up(0.005), 1.0, 30)
    assert np.linalg.norm(s.obj("sausage")[0].numpy()[:2] - grill[:2]) < 0.03  # it moved with the gripper
    s = drive(env, "jaco", grill + up(0.005), -1.0, 10)
    assert int(s.held["jaco"][0]) == -1
    cooked = float(s.cook_time[0])
    assert cooked > 0 and math.isclose(
        float(drive(env, "jaco", grill + up(0.1), -1.0, 5).cook_time[0]), cooked + 5
    )


def push(env, steps: int) -> dict[str, float]:
    """Jaco pushes down into its safe box's floor, Baxter out through its +y face, at full speed."""
    env.reset(seed=3)
    low = {a: math.inf for a in AGENTS}
    for _ in range(steps):
        if not env.agents:
            break
        acts = {"jaco": np.r_[0, 0, -1.0, 0, 0, 0, -1], "baxter": np.r_[0, 1.0, 0, 0, 0, 0, -1]}
        _obs, _r, _te, _tr, info = env.step({a: acts[a].astype(np.float32) for a in env.agents})
        for a, i in info.items():
            low[a] = min(low[a], i["cbf_min"])
    return low


def test_the_shield_keeps_both_robots_inside_their_safe_boxes(env):
    assert all(h > 0 for h in push(env, 60).values())
    env.core.shield_on = False
    try:
        assert any(h < 0 for h in push(env, 60).values())  # without it, the pushes cross the faces
    finally:
        env.core.shield_on = True


def head_on(env, steps: int = 60) -> float:
    """Both robots driven at each other at full speed through the PettingZoo front; returns the worst
    shortfall (metres) of the CBF condition on ``Apart``: how much faster than the shield allows,
    (1 − α)(h_t − δ) − (h_{t+1} − δ), the gap between the forearms closed in one step."""
    env.reset(seed=0)
    core = env.core
    cfg = core.runtimes["jaco"].shield.config
    delta = max(core.runtimes[a].shield.config.margin_of("Apart") for a in AGENTS)
    gap = lambda s: float(core.world.library.evaluate(s, "jaco", ["Apart"])[0, 0])  # noqa: E731
    worst = -math.inf
    for _ in range(steps):
        s = core.world.get_state()
        h = gap(s)
        acts = {}
        for me, other in (("jaco", "baxter"), ("baxter", "jaco")):
            drive = ((s.eef_pos[other] - s.eef_pos[me])[0] * 10).clamp(-1, 1).numpy()
            acts[me] = np.r_[drive, 0, 0, 0, -1].astype(np.float32)
        env.step(acts)
        worst = max(worst, (1 - cfg.alpha) * (h - delta) - (gap(core.world.get_state()) - delta))
    return worst


@pytest.mark.parametrize("coupling", ["joint", "per-agent"])
def test_robots_driven_head_on_close_their_gap_no_faster_than_the_shield_allows(coupling):
    """The coupled barrier ``Apart``, in robosuite: with the joint shield (the default) the gap closes
    no faster than the CBF condition allows, within the model's one-step error; each robot's own shield,
    holding the other still, lets each close the gap at the full rate, so together they close it faster."""
    env = make_parallel_env("cook_serve-v0", render_size=(48, 64), shield_options={"coupling": coupling})
    try:
        worst = head_on(env)
    finally:
        env.close()
    if coupling == "joint":
        assert worst < 0.004, worst
    else:
        assert worst > 0.006, worst  # the test above fails with the per-agent rule


def test_the_robosuite_shield_predicts_where_a_released_plate_comes_to_rest():
    """robosuite's shield sees a release with the path level's rule (`KitchenWorld.release_guard`): the
    plate let go falls straight down, and its physics puts it within a centimetre of that."""
    core = make("cook_serve-v0", shield=False, stages=None, hold_orientation=True, randomize=False)
    w = core.world
    zero = torch.tensor([[0.0] * 6 + [-1.0]])

    def go(target, grip, steps):
        for _ in range(steps):
            p = w.get_state().eef_pos["baxter"][0]
            act = torch.cat([((target - p) / 0.02).clamp(-1, 1), torch.zeros(3), torch.tensor([grip])])
            core.step({"jaco": zero, "baxter": act[None]})

    try:
        core.reset(seed=0)
        grasp = w.get_state().obj("red")[0] + w.library.red_rim
        go(grasp + torch.tensor([0.0, 0.0, 0.06]), -1.0, 40)
        go(grasp, -1.0, 40)
        go(grasp, 1.0, 6)
        assert int(w.get_state().held["baxter"][0]) == OBJECTS.index("red")
        go(grasp + torch.tensor([0.0, 0.0, 0.04]), 1.0, 30)
        let_go = torch.tensor([[0.0] * 6 + [-1.0]])
        for _ in range(2):  # the gripper opens to ½: the next step lets go
            assert w.release_guard("baxter", w.get_state(), let_go) is None
            core.step({"jaco": zero, "baxter": let_go})
        state = w.get_state()
        lifted = state.obj("red")[0].clone()
        assert float(lifted[2]) > float(grasp[2] - w.library.red_rim[2]) + 0.025  # in the air
        assert w.release_guard("baxter", state, torch.tensor([[0.0] * 7])) is None  # still held
        rows, released, kept, keep, lets_go = w.release_guard("baxter", state, let_go)
        assert lets_go.all()
        assert rows.tolist() == [0] and keep[0, 6] == 0.0
        predicted = released.obj("red")[0]
        assert float(predicted[2]) < float(lifted[2]) - 0.025  # down on the counter
        assert torch.allclose(kept.obj("red")[0], lifted, atol=0.01)  # kept, it stays with the hand
        for _ in range(3):
            core.step({"jaco": zero, "baxter": let_go})
        go(w.get_state().eef_pos["baxter"][0] + torch.tensor([0.0, 0.0, 0.05]), -1.0, 20)
        assert int(w.get_state().held["baxter"][0]) == -1
        rest = w.get_state().obj("red")[0]
        assert float(torch.linalg.vector_norm(rest - predicted)) < 0.01, (rest, predicted)
    finally:
        w.close()
