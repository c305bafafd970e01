"""cook_serve-v0 with ``backend="path"``: the batched torch kitchen (`tltl_bench.envs.kitchen.path`).

The same world as the robosuite kitchen (spaces, reset draws, rules), N environments at once; these tests
need no simulator (one compares the constants with `world.py`, which imports robosuite).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test
from torchrl.envs import check_env_specs

from tltl_bench.envs import make, make_parallel_env
from tltl_bench.envs.kitchen.layout import AGENTS, FACES, OBJECTS, load_grill
from tltl_bench.envs.kitchen.path import PathKitchenWorld
from tltl_bench.envs.torchrl import make_torch_env
from tltl_bench.util.lazy import whole

GRILL = load_grill()
SAFE_BOX = [f"SafeBox({f})" for f in FACES]


def path_core(num_envs: int = 1, **options):
    return make("cook_serve-v0", backend="path", num_envs=num_envs, **options)


def up(z: float) -> torch.Tensor:
    return torch.tensor([0.0, 0.0, z])


class Driver:
    """Drives one agent's end effector to waypoints ((N, 3) or (3,): a dead-beat law for the linear
    model) in every environment while the other holds its place (where its last waypoint left it: the
    joint shield may push it aside to make room, and it goes back); records each environment's FSPA
    states."""

    def __init__(self, core) -> None:
        self.core, self.world = core, core.world
        self.grip = dict.fromkeys(AGENTS, -1.0)
        self.visited = {a: [[] for _ in range(core.num_envs)] for a in AGENTS}
        self.steps = 0
        self.place = {a: self.state().eef_pos[a].clone() for a in AGENTS}

    def state(self):
        return self.world.get_state()

    def step(self, agent: str | None = None, target: torch.Tensor | None = None) -> None:
        st, n = self.state(), self.core.num_envs
        acts = {}
        for a in AGENTS:
            d = self.world.dynamics[a]
            carry = torch.tensor(d.carry_over) * st.eef_vel[a]
            err = (target if a == agent else self.place[a]) - st.eef_pos[a]
            v = ((0.7 * err - carry) / torch.tensor(d.gain)).clamp(-1, 1)
            acts[a] = torch.cat([v, torch.zeros(n, 3), torch.full((n, 1), self.grip[a])], dim=1)
        _, _, _, _, info = self.core.step(acts)
        self.steps += 1
        for a in AGENTS:
            for i, q in enumerate(info[a].fspa_state.tolist()):
                if not self.visited[a][i] or self.visited[a][i][-1] != q:
                    self.visited[a][i].append(q)

    def go(self, agent: str, target, grip: float, hold: int = 0, limit: int = 80) -> None:
        """Move to `target` with the gripper commanded to `grip` (±1); stop once there (3 mm), the
        gripper at its end, and at least `hold` steps taken."""
        self.grip[agent] = grip
        target = torch.as_tensor(target, dtype=torch.float32)
        for i in range(limit):
            st = self.state()
            there = bool(((st.eef_pos[agent] - target).norm(dim=-1) < 3e-3).all())
            g = st.gripper[agent]
            if there and bool((g == (1.0 if grip > 0 else 0.0)).all()) and i >= hold:
                break
            self.step(agent, target)
        self.place[agent] = target.expand_as(self.place[agent]).clone()


def cook_and_serve(core) -> Driver:
    """The recipe of tasks/cook.tltl by Jaco, then tasks/serve.tltl by Baxter, by waypoints."""
    dr, w = Driver(core), core.world
    lay = w.layout
    jaco = lambda *args, **kw: dr.go("jaco", *args, **kw)  # noqa: E731
    baxter = lambda *args, **kw: dr.go("baxter", *args, **kw)  # noqa: E731
    home = torch.tensor(w.homes["jaco"], dtype=torch.float32)
    bhome = torch.tensor(w.homes["baxter"], dtype=torch.float32)
    # Baxter waits 12 cm further back than its home: over the bun Jaco's hand comes within the robots'
    # 15 cm of Baxter's home, and the shield would keep them apart.
    baxter(bhome + torch.tensor([0.0, 0.12, 0.0]), -1)
    knob = dr.state().knob_pos
    for _ in range(2):  # the switch on, later off
        jaco(knob + up(0.05), -1)
        jaco(knob, -1)
        jaco(knob, 1)
        jaco(knob + up(0.05), -1)
        if _ == 1:
            break
        sausage = dr.state().obj("sausage")  # sausage to the grill
        jaco(sausage + up(0.08), -1)
        jaco(sausage, -1)
        jaco(sausage, 1)
        grill = torch.tensor(lay.grill_centre)
        jaco(sausage + up(0.1), 1)
        jaco(grill + up(0.08), 1)
        jaco(grill + up(0.005), 1)
        jaco(grill + up(0.005), -1)
        jaco(grill + up(0.08), -1)
        jaco(home, -1)
        while bool((dr.state().cook_time < lay.cook_steps).any()):  # wait at home
            dr.step("jaco", home)
        sausage = dr.state().obj("sausage")  # sausage to the bun
        jaco(sausage + up(0.08), -1)
        jaco(sausage, -1)
        jaco(sausage, 1)
        rest = dr.state().obj("bun") + up(lay.bun_half[2] + lay.sausage_radius)
        jaco(sausage + up(0.08), 1)
        jaco(rest + up(0.08), 1)
        jaco(rest + up(0.005), 1)
        jaco(rest + up(0.005), -1)
        jaco(rest + up(0.08), -1)
        neck = dr.state().obj("ketchup") + up(0.03)  # ketchup
        jaco(neck + up(0.08), -1)
        jaco(neck, -1)
        jaco(neck, 1)
        jaco(neck + up(0.15), 1)
        over = rest + up(0.09 + lay.ketchup_half_height + 0.03)
        jaco(over, 1)
        for _ in range(2 * lay.ketchup_steps):  # held over the bun until the ketchup time is up
            if bool((dr.state().ketchup_time >= lay.ketchup_steps).all()):
                break
            dr.step("jaco", over)
        stand = dr.state().stand_pos + up(0.03)  # the bottle back
        jaco(stand + up(0.1), 1)
        jaco(stand + up(0.005), 1)
        jaco(stand + up(0.005), -1)
        jaco(stand + up(0.1), -1)
    jaco(home, -1)
    while bool((w.library.evaluate(dr.state(), "baxter", ["CustomerPresent"]) <= 0).any()):
        dr.step("baxter", bhome)
    rim = dr.state().obj("red") + w.library.red_rim
    spot = torch.tensor([*lay.serve_spot, lay.plate_z]) + w.library.red_rim
    baxter(rim + up(0.06), -1)
    baxter(rim, -1)
    baxter(rim, 1)
    baxter(rim + up(0.05), 1)
    baxter(spot + up(0.05), 1)
    baxter(spot + up(0.002), 1)
    baxter(spot + up(0.002), -1)
    baxter(spot + up(0.06), -1)
    baxter(bhome, -1)
    return dr


# -- API ---------------------------------------------------------------------------------------------------
def test_one_seed_gives_the_robosuite_kitchens_reset():
    robosuite = make("cook_serve-v0")  # builds the MuJoCo scene: about 3 s
    path = path_core(1)
    try:
        for seed in (0, 7):
            obs_r, info_r = robosuite.reset(seed=seed)
            obs_p, info_p = path.reset(seed=seed)
            for a in AGENTS:
                assert obs_p[a].shape == obs_r[a].shape
                assert torch.allclose(obs_p[a], obs_r[a], atol=1e-6)  # the same layout, homes and poses
                assert torch.equal(info_p[a].fspa_state, info_r[a].fspa_state)
            sr, sp = robosuite.world.get_state(), path.world.get_state()
            assert float(sr.customer_time[0]) == float(sp.customer_time[0])
            assert torch.allclose(sr.obj_quat, sp.obj_quat) and torch.allclose(sr.stand_pos, sp.stand_pos)
        assert np.allclose(robosuite.world.homes["jaco"], path.world.homes["jaco"], atol=1e-6)
    finally:
        robosuite.world.close()


def test_make_returns_the_batched_core_and_the_parallel_env():
    core = path_core(5)
    assert isinstance(core.world, PathKitchenWorld) and core.num_envs == 5
    assert core.world.obs_dim == {"jaco": 54, "baxter": 54}  # the robosuite kitchen's layout
    obs, _ = core.reset(seed=0)
    assert obs["jaco"].shape == (5, core.obs_dim("jaco"))
    env = make_parallel_env("cook_serve-v0", backend="path")
    assert env.possible_agents == ["jaco", "baxter"] and env.action_space("jaco").shape == (7,)
    env = make_parallel_env("cook_serve-v0", backend="path", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.ndim == 3 and img.dtype == np.uint8 and img.std() > 5  # a top-down sketch
    with pytest.raises(ValueError, match="backend"):
        make("cook_serve-v0", backend="mujoco")


def test_parallel_api():
    env = make_parallel_env("cook_serve-v0", backend="path")
    parallel_api_test(env, num_cycles=12)
    parallel_seed_test(lambda: make_parallel_env("cook_serve-v0", backend="path"), num_cycles=4)


def test_torchrl_specs():
    env = make_torch_env("cook_serve-v0", num_envs=8, backend="path", seed=0)
    assert tuple(env.batch_size) == (8,)
    check_env_specs(env, seed=0)


def test_one_seed_one_run_and_the_layout_is_randomised():
    def run(seed):
        core = path_core(4)
        obs, _ = core.reset(seed=seed)
        g = torch.Generator().manual_seed(seed)
        out = [torch.cat([obs[a] for a in AGENTS], dim=1)]
        for _ in range(15):
            acts = {a: torch.rand(4, 7, generator=g) * 2 - 1 for a in AGENTS}
            obs, rew, *_ = core.step(acts)
            out.append(torch.cat([*(obs[a] for a in AGENTS), *(rew[a][:, None] for a in AGENTS)], dim=1))
        return out

    a, b = run(11), run(11)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not torch.equal(run(12)[0], a[0])
    pos = path_core(64).world.get_state().obj_pos  # nominal until a seeded reset
    core = path_core(64)
    core.reset(seed=3)
    drawn = core.world.get_state().obj_pos
    assert not torch.equal(drawn, pos) and len({tuple(r) for r in drawn[:, 0].tolist()}) == 64
    lay = core.world.layout
    for k, rng in ((OBJECTS.index("red"), lay.red_range), (OBJECTS.index("ketchup"), lay.ketchup_range)):
        for axis in (0, 1):
            v = drawn[:, k, axis]
            assert (v >= rng[axis][0] - 1e-6).all() and (v <= rng[axis][1] + 1e-6).all()
    t = core.world.get_state().customer_time
    assert (t >= lay.customer_steps[0]).all() and (t <= lay.customer_steps[1]).all()


def test_partial_reset_touches_only_the_masked_environments():
    core = path_core(6)
    core.reset(seed=1)
    before = core.world.get_state()
    core.step({a: torch.ones(6, 7) for a in AGENTS})
    moved = core.world.get_state()
    mask = torch.tensor([True, False, True, False, False, False])
    core.reset(mask=mask)
    after = core.world.get_state()
    assert torch.equal(after.eef_pos["jaco"][mask], before.eef_pos["jaco"][mask])
    assert torch.equal(after.eef_pos["jaco"][~mask], moved.eef_pos["jaco"][~mask])
    assert torch.equal(after.t[~mask], moved.t[~mask]) and (after.t[mask] == 0).all()


# -- dynamics and rules ------------------------------------------------------------------------------------
def test_end_effectors_follow_the_shields_model_exactly():
    core = path_core(16)
    core.reset(seed=0)
    w = core.world
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        acts = {a: torch.rand(16, 7, generator=g) * 2 - 1 for a in AGENTS}
        s = w.get_state()
        pred = {a: w.predict(a, s, acts[a]) for a in AGENTS}
        w.step(acts)
        for a in AGENTS:
            assert torch.equal(w.get_state().eef_pos[a], pred[a].eef_pos[a])
            assert torch.equal(w.get_state().gripper[a], pred[a].gripper[a])
    q = w.get_state().eef_quat["jaco"]
    assert torch.allclose(q.norm(dim=1), torch.ones(16))
    assert not torch.allclose(q, w._home_quat["jaco"].expand(16, 4))  # ω integrates


def test_the_model_is_per_axis_and_a_scalar_constant_applies_to_every_axis(tmp_path):
    from tltl_bench.envs.kitchen.layout import load_dynamics

    d = load_dynamics()["jaco"]
    assert len(d.gain) == 3 and len(set(d.gain)) == 3  # robosuite's OSC is not isotropic
    path = tmp_path / "dynamics.json"
    path.write_text('{"dt": 0.05, "agents": {"jaco": {"gain": 0.004, "damping": [0.7, 0.6, 0.5]}}}')
    one = load_dynamics(path)["jaco"]
    assert one.gain == (0.004,) * 3 and one.carry_over == pytest.approx((0.035, 0.03, 0.025))
    # a fresh arm (no velocity) moves gain·a along each axis, and the shield's model predicts it
    core = path_core(2, stages=None)
    core.reset(seed=0)
    w = core.world
    a = torch.tensor([[1.0, 1.0, 1.0, 0, 0, 0, 0], [-0.5, 0.25, 1.0, 0, 0, 0, 0]])
    before = w.get_state()
    w.step({"jaco": a, "baxter": torch.zeros(2, 7)})
    moved = w.get_state().eef_pos["jaco"] - before.eef_pos["jaco"]
    assert torch.allclose(moved, a[:, :3] * torch.tensor(d.gain), atol=1e-6)


def test_gain_noise_draws_each_episodes_gains_and_leaves_the_layout_draws_alone():
    plain, noisy = path_core(64, stages=None), path_core(64, stages=None, gain_noise=0.25)
    plain.reset(seed=3)
    noisy.reset(seed=3)
    for a in AGENTS:  # the same layout from the same seed
        assert torch.equal(plain.world.get_state().eef_pos[a], noisy.world.get_state().eef_pos[a])
    assert torch.equal(plain.world.get_state().obj_pos, noisy.world.get_state().obj_pos)
    scale = noisy.world._gain_scale
    assert scale.shape == (2, 64, 3) and float(scale.min()) >= 0.75 and float(scale.max()) <= 1.25
    assert float(scale.std()) > 0.1  # drawn, per agent, environment and axis
    act = torch.tensor([[1.0, -1.0, 0.5, 0, 0, 0, 0]]).repeat(64, 1)
    state = noisy.world.get_state()
    predicted = noisy.world.predict("jaco", state, act)  # the shield's model is the fitted one
    noisy.world.step({"jaco": act, "baxter": torch.zeros(64, 7)})
    moved = noisy.world.get_state().eef_pos["jaco"] - state.eef_pos["jaco"]
    fitted = predicted.eef_pos["jaco"] - state.eef_pos["jaco"]
    assert torch.allclose(moved, fitted * scale[0], atol=1e-6)  # float32 positions about 1 m
    # a partial reset draws new factors for the environments it resets only
    mask = torch.zeros(64, dtype=torch.bool)
    mask[:8] = True
    noisy.world.reset(mask, torch.Generator().manual_seed(1))
    assert torch.equal(noisy.world._gain_scale[:, 8:], scale[:, 8:])
    assert not torch.equal(noisy.world._gain_scale[:, :8], scale[:, :8])
    assert torch.equal(plain.world._gain_scale, torch.ones(2, 64, 3))
    with pytest.raises(ValueError, match="backend='path'"):
        make("cook_serve-v0", backend="robosuite", gain_noise=0.25)


def test_held_orientation_ignores_the_angular_velocity_action():
    core = path_core(4, hold_orientation=True, stages=None)
    core.reset(seed=0)
    w = core.world
    acts = {a: torch.tensor([[0.5, -0.2, 0.1, 1.0, -1.0, 0.7, 0.0]]).repeat(4, 1) for a in AGENTS}
    for _ in range(5):
        w.step(acts)
    for a in AGENTS:
        assert torch.allclose(w.get_state().eef_quat[a], w._home_quat[a].expand(4, 4), atol=1e-6)
    assert float(acts["jaco"][0, 3]) == 1.0  # the caller's action is untouched
    with pytest.raises(ValueError, match="ketchup_tilt"):
        path_core(1, hold_orientation=True, ketchup_tilt=0.3)


def test_a_grasp_attaches_and_the_object_follows_then_rests_on_the_grill():
    core = path_core(1, randomize=False)
    core.reset(seed=0)
    dr, lay = Driver(core), core.world.layout
    sausage = dr.state().obj("sausage")
    dr.go("jaco", sausage + up(0.06), -1)
    dr.go("jaco", sausage + up(0.06), 1)  # closing 6 cm away grasps nothing
    assert int(dr.state().held["jaco"][0]) == -1
    dr.go("jaco", sausage + up(0.06), -1)
    dr.go("jaco", sausage + up(0.01), -1)
    dr.go("jaco", sausage + up(0.01), 1)
    s = dr.state()
    k = OBJECTS.index("sausage")
    assert int(s.held["jaco"][0]) == k and s.attached["jaco"][0, k] == 1
    grill = torch.tensor(lay.grill_centre)
    dr.go("jaco", grill + up(0.06), 1)
    s = dr.state()
    assert torch.allclose(s.obj("sausage")[0] - s.eef_pos["jaco"][0], -up(0.01), atol=2e-3)
    dr.go("jaco", grill + up(0.02), 1)
    dr.go("jaco", grill + up(0.02), -1)  # released 1 cm above the plate: it comes to rest on it
    s = dr.state()
    assert int(s.held["jaco"][0]) == -1 and s.attached["jaco"].sum() == 0
    assert (
        torch.allclose(s.obj("sausage")[0][2], grill[2])
        and float((s.obj("sausage")[0] - grill)[:2].norm()) < 0.01
    )


def _holding_the_sausage(core):
    """A driver whose Jaco holds the sausage 1 cm below its end effector, lifted 6 cm off its plate."""
    core.reset(seed=0)
    dr = Driver(core)
    sausage = dr.state().obj("sausage")
    dr.go("jaco", sausage + up(0.01), -1)
    dr.go("jaco", sausage + up(0.01), 1)
    dr.go("jaco", sausage + up(0.07), 1)
    assert int(dr.state().held["jaco"][0]) == OBJECTS.index("sausage")
    return dr


def test_a_sausage_dropped_from_high_rolls_across_its_axis():
    """Let go 3 cm above the hot plate, the sausage (lying along y) rolls ROLL in x, towards
    where the hand was moving; 1 cm above, it rests where it was let go (the test above)."""
    from tltl_bench.envs.kitchen.rules import ROLL

    core = path_core(1, randomize=False)
    dr = _holding_the_sausage(core)
    grill = torch.tensor(core.world.layout.grill_centre)
    dr.go("jaco", grill + up(0.04), 1)
    before = dr.state().obj("sausage")[0].clone()
    st = dr.state()
    d = core.world.dynamics["jaco"]
    push = torch.tensor([[0.2, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]])  # moving +x as the fingers open
    for _ in range(3):
        core.step({"jaco": push, "baxter": torch.zeros(1, 7)})
    st = dr.state()
    assert int(st.held["jaco"][0]) == -1
    after = st.obj("sausage")[0]
    moved = after - before
    hand = 3 * d.gain[0] * 0.2  # about how far the hand carried it while the fingers opened
    assert float(moved[0]) > ROLL and float(moved[0]) < ROLL + 2 * hand + 0.01
    assert abs(float(moved[1])) < 0.01  # the roll is across the axis (x); y is the hand's drift


def test_a_held_sausage_cannot_pass_into_the_grills_body():
    """Carried low towards the grill's side, the sausage stops at the side (the hand stops
    horizontally), and rises freely; over the top, it then passes."""

    core = path_core(1, randomize=False)
    dr = _holding_the_sausage(core)
    lay = core.world.layout
    low = torch.tensor([lay.grill_pos[0], lay.grill_pos[1], lay.grill_top - 0.01])
    side = torch.tensor([lay.grill_pos[0], 0.0, lay.grill_top + 0.01])  # in front of the grill
    side[1] = lay.grill_pos[1] + GRILL.body_half[1] + 0.08
    dr.go("jaco", side + up(0.1), 1)
    dr.go("jaco", side, 1)
    dr.go("jaco", low, 1, limit=60)  # straight at the side, below the top
    s = dr.state().obj("sausage")[0]
    front = lay.grill_pos[1] + GRILL.body_half[1] + lay.sausage_half_length
    assert float(s[1]) >= front - 1e-3  # stopped at the side
    dr.go("jaco", side + up(0.08), 1)
    dr.go("jaco", torch.tensor(lay.grill_centre) + up(0.03), 1)  # over the top, then down onto it
    s = dr.state().obj("sausage")[0]
    assert float((s[:2] - torch.tensor(lay.grill_centre)[:2]).norm()) < 0.01
    assert float(s[2] - lay.sausage_radius) >= lay.grill_top - 1e-4


def test_a_hand_stops_above_the_grills_hot_plate_where_the_fingertips_touch_it():
    from tltl_bench.envs.kitchen.path import HAND_CLEARANCE

    core = path_core(1, randomize=False)
    core.reset(seed=0)
    dr, lay = Driver(core), core.world.layout
    centre = torch.tensor([lay.grill_pos[0], lay.grill_pos[1], lay.grill_top + 0.08])
    dr.go("jaco", centre, -1)
    dr.go("jaco", centre - up(0.078), -1, limit=60)  # down towards the plate itself
    z = float(dr.state().eef_pos["jaco"][0, 2])
    assert z == pytest.approx(lay.grill_top + HAND_CLEARANCE, abs=1e-4)
    beside = centre.clone()  # beside the grill the hand goes lower
    beside[0] = lay.grill_pos[0] + GRILL.body_half[0] + 0.06  # past the grill ellipsoid too (the shield)
    dr.go("jaco", beside, -1)
    dr.go("jaco", beside - up(0.1), -1, limit=60)
    assert float(dr.state().eef_pos["jaco"][0, 2]) < lay.grill_top


def test_a_hand_on_the_grills_plate_moves_only_up_or_down_until_it_is_lifted():
    """Within `SLIDE_LIFT` of its floor over the grill the hand does not slide (robosuite's fingertips
    catch on the plate), nor does a hand that low come in over the body from the side; lifted, it moves."""
    from tltl_bench.envs.kitchen.path import HAND_CLEARANCE, SLIDE_LIFT

    core = path_core(1, randomize=False)
    core.reset(seed=0)
    dr, lay = Driver(core), core.world.layout
    floor = lay.grill_top + HAND_CLEARANCE
    centre = torch.tensor([lay.grill_pos[0], lay.grill_pos[1], floor + 0.05])
    dr.go("jaco", centre, -1)
    dr.go("jaco", centre - up(0.06), -1, limit=60)  # pressed down on the plate
    pressed = dr.state().eef_pos["jaco"][0].clone()
    assert float(pressed[2]) == pytest.approx(floor, abs=1e-4)
    dr.go("jaco", pressed + torch.tensor([0.05, 0.03, 0.0]), -1, limit=20)  # across, still pressed
    assert torch.allclose(dr.state().eef_pos["jaco"][0, :2], pressed[:2], atol=1e-6)
    dr.go("jaco", pressed + up(SLIDE_LIFT + 0.005), -1)  # lifted, it moves across
    dr.go("jaco", pressed + torch.tensor([0.05, 0.03, SLIDE_LIFT + 0.005]), -1)
    assert float((dr.state().eef_pos["jaco"][0, :2] - pressed[:2] - torch.tensor([0.05, 0.03])).norm()) < 0.01
    beside = torch.tensor([lay.grill_pos[0] + GRILL.body_half[0] + 0.04, lay.grill_pos[1], floor])
    dr.go("jaco", beside + up(0.05), -1)
    dr.go("jaco", beside, -1)
    dr.go("jaco", beside - torch.tensor([0.08, 0.0, 0.0]), -1, limit=30)  # in from the side, low
    assert float(dr.state().eef_pos["jaco"][0, 0]) >= lay.grill_pos[0] + GRILL.body_half[0] - 1e-4


def test_a_held_sausage_cannot_pass_into_the_bun_but_comes_to_rest_on_it():
    """Carried low into the bun's side, the sausage stops there (in robosuite it pushed the bun off its
    plate); brought down from above, it stops on the bun's top, and lies on it when let go."""
    core = path_core(1, randomize=False)
    dr = _holding_the_sausage(core)
    lay = core.world.layout
    bun = dr.state().obj("bun")[0].clone()
    side = bun - torch.tensor([lay.bun_half[0] + lay.sausage_radius + 0.05, 0.0, 0.0])
    dr.go("jaco", side + up(0.08), 1)
    dr.go("jaco", side, 1)
    dr.go("jaco", bun, 1, limit=60)  # straight at the side, below the top
    s = dr.state().obj("sausage")[0]
    assert float(s[0]) <= float(bun[0]) - lay.bun_half[0] - lay.sausage_radius + 1e-3  # stopped at the side
    assert torch.equal(dr.state().obj("bun")[0], bun)
    dr.go("jaco", side + up(0.08), 1)
    dr.go("jaco", bun + up(0.06), 1)
    dr.go("jaco", bun, 1, limit=40)  # down onto it
    s = dr.state().obj("sausage")[0]
    assert float(s[2] - lay.sausage_radius) >= float(bun[2]) + lay.bun_half[2] - 1e-4
    dr.go("jaco", s, -1, limit=4)
    assert core.world_values("jaco")[0, core.world.predicate_keys["jaco"].index("On(sausage, bun)")] > 0


def _baxter_to(w, target, grip: float, steps: int) -> None:
    """Step the path world alone for `steps` steps, Baxter's hand driven to `target` (a dead-beat law for the
    linear model) with its gripper commanded to `grip`, Jaco holding still."""
    d = w.dynamics["baxter"]
    for _ in range(steps):
        st = w.get_state()
        carry = torch.tensor(d.carry_over) * st.eef_vel["baxter"]
        v = ((0.7 * (target - st.eef_pos["baxter"]) - carry) / torch.tensor(d.gain)).clamp(-1, 1)
        act = torch.cat([v, torch.zeros(1, 3), torch.full((1, 1), grip)], dim=1)
        w.step({"baxter": act, "jaco": torch.zeros(1, 7)})


def test_a_held_plate_does_not_slide_on_the_counter_until_it_is_lifted():
    core = path_core(1, randomize=False, stages=None)
    core.reset(seed=0)
    w = core.world

    def go(target, grip, steps=40):  # the world alone: Baxter may not touch the plate in its task yet
        _baxter_to(w, target, grip, steps)

    rim = w.get_state().obj("red")[0] + w.library.red_rim
    go(rim + up(0.05), -1)
    go(rim, -1)
    go(rim, 1, steps=8)  # grasped: the plate (with the bun) rests on the counter
    assert int(w.get_state().held["baxter"][0]) == OBJECTS.index("red")
    plate, hand = w.get_state().obj("red")[0].clone(), w.get_state().eef_pos["baxter"][0].clone()
    bun = w.get_state().obj("bun")[0].clone()
    go(hand + torch.tensor([0.1, 0.1, 0.0]), 1)  # sideways, along the counter: held fast
    assert torch.equal(w.get_state().obj("red")[0], plate)
    go(hand + up(0.003), 1)  # lifted by less than SLIDE_LIFT: still held fast sideways
    go(hand + torch.tensor([0.1, 0.1, 0.003]), 1)
    assert torch.equal(w.get_state().obj("red")[0, :2], plate[:2])
    # lifted past SLIDE_LIFT, still within the height where the tightened On(red, serve) holds: it moves
    go(hand + up(0.008), 1)
    go(hand + torch.tensor([0.1, 0.1, 0.008]), 1)
    moved = w.get_state().obj("red")[0] - plate
    assert torch.allclose(moved, torch.tensor([0.1, 0.1, 0.008]), atol=2e-3)
    assert torch.allclose(w.get_state().obj("bun")[0] - bun, moved, atol=1e-5)  # the plate carries the bun


def test_the_switch_toggles_in_two_steps_and_the_timer_cooks_only_on_the_hot_grill():
    core = path_core(1, randomize=False)
    core.reset(seed=0)
    w, dr = core.world, Driver(core)
    lay = w.layout
    # the sausage on the cold grill does not cook
    grill = torch.tensor(lay.grill_centre)
    s = w.get_state()
    pos = s.obj_pos.clone()
    pos[0, OBJECTS.index("sausage")] = grill
    w._state = replace(s, obj_pos=pos)
    knob = s.knob_pos[0]
    at = knob.clone()  # the dial lies at Jaco's floor: the hand works from 1 cm above it
    at[2] = max(float(at[2]), lay.safe_box["jaco"].lo[2] + 0.01)
    dr.go("jaco", at, -1)
    assert float(w.get_state().cook_time[0]) == 0
    angles = []
    dr.grip["jaco"] = 1.0
    for _ in range(4):
        dr.step("jaco", at)
        angles.append(float(w.get_state().switch_angle[0]))
    # g: 0.25, 0.5 (closes: toggles), then the dial turns π/6 a step to π/3
    assert angles[0] == 0 and angles[1] == pytest.approx(lay.switch_on_angle / 2)
    assert angles[2] == pytest.approx(lay.switch_on_angle) and angles[3] == angles[2]
    assert torch.equal(w.get_state().knob_pos[0], knob)  # the knob stays put
    cooked = float(w.get_state().cook_time[0])
    assert cooked == 2  # counted from the step the angle passed π/6
    dr.step("jaco", at)
    assert float(w.get_state().cook_time[0]) == cooked + 1
    # taken off the grill, the timer stops
    s = w.get_state()
    pos = s.obj_pos.clone()
    pos[0, OBJECTS.index("sausage")] = grill + up(0.2)
    w._state = replace(s, obj_pos=pos)
    dr.step("jaco", at)
    assert float(w.get_state().cook_time[0]) == cooked + 1
    # closing again at the dial turns it off
    dr.go("jaco", at, -1)
    dr.go("jaco", at, 1, hold=3)
    assert float(w.get_state().switch_angle[0]) == 0


def test_the_customer_arrives_at_the_drawn_step():
    core = path_core(3, customer_steps=(5, 9))
    core.reset(seed=0)
    w = core.world
    arrival = w.get_state().customer_time.clone()
    present = lambda: w.library.evaluate(w.get_state(), "baxter", ["CustomerPresent"])[:, 0] > 0  # noqa: E731
    zero = {a: torch.zeros(3, 7) for a in AGENTS}
    for t in range(1, 11):
        assert torch.equal(present(), arrival < t)
        core.step(zero)
    assert present().all()


def test_scripted_waypoints_reach_acceptance_for_both_agents():
    n = 2  # two random layouts at once, shield on
    core = path_core(n, customer_steps=(60, 120), horizon=2000)
    core.reset(seed=0)
    dr = cook_and_serve(core)
    for a in AGENTS:
        compiled = core.runtimes[a].compiled
        for visited in dr.visited[a]:
            assert bool(compiled.accepting[visited[-1]]), (a, visited)
            assert not any(bool(compiled.is_trap[q]) for q in visited)
            assert visited == sorted(visited)  # stage after stage
    s = dr.state()
    assert (s.hotdog_ready == 1).all() and (s.switch_angle == 0).all()
    lib = core.world.library
    assert lib.evaluate(s, "baxter", ["On(red, serve)", "On(sausage, bun)"]).gt(0).all()  # served with it


def test_apart_is_the_distance_between_the_two_forearms():
    """``Apart`` + 15 cm is the least distance between the two forearms (`Layout.forearm`: grip site to
    wrist), checked against a dense sampling of both segments, and its gradient is that of the gap's
    length; hands 17 cm apart with one at the other's wrist are not apart (the robosuite contact that
    pressed Jaco's hand through its floor)."""
    from tltl_bench.envs.kitchen.predicates import FAMILIES

    n = 32
    core = path_core(n, shield=False)
    core.reset(seed=0)
    lib = core.world.library
    s = core.world.get_state()
    g = torch.Generator().manual_seed(0)
    pos = {a: s.eef_pos[a] + (torch.rand(n, 3, generator=g) - 0.5) * 0.6 for a in AGENTS}
    s = replace(s, eef_pos=pos)
    fine = torch.linspace(0, 1, 401)
    seg = {a: pos[a][:, None, :] + fine[None, :, None] * lib.forearm[a] for a in AGENTS}  # (N, 401, 3)
    brute = torch.cdist(seg["jaco"], seg["baxter"]).flatten(1).amin(1)
    for a in AGENTS:
        value = lib.evaluate(s, a, ["Apart"])[:, 0] + lib.layout.apart_margin
        assert torch.allclose(value, brute, atol=1.5e-3), (value - brute).abs().max()
        grad = FAMILIES["Apart"].grad(lib, s, a, [()])[:, 0, :3]
        eps = 1e-3
        for k in range(3):
            step = torch.zeros(3)
            step[k] = eps
            hi = lib.evaluate(replace(s, eef_pos={**pos, a: pos[a] + step}), a, ["Apart"])[:, 0]
            lo = lib.evaluate(replace(s, eef_pos={**pos, a: pos[a] - step}), a, ["Apart"])[:, 0]
            assert torch.allclose((hi - lo) / (2 * eps), grad[:, k], atol=2e-2)
    # Baxter's hand at Jaco's wrist, 17 cm from Jaco's hand: apart by the hands, not by the forearms
    jaco = s.eef_pos["jaco"][:1]
    wrist = jaco + lib.forearm["jaco"] * (0.17 / float(lib.forearm["jaco"].norm()))
    one = core.world.state_rows(s, torch.tensor([0]))
    one = replace(one, eef_pos={"jaco": jaco, "baxter": wrist})
    assert float(torch.linalg.vector_norm(wrist - jaco)) > lib.layout.apart_margin
    assert float(lib.evaluate(one, "baxter", ["Apart"])[0, 0]) < -0.1


def test_in_reach_is_jacos_distance_inside_its_reach_sphere():
    """``InReach`` is R − ‖p − shoulder‖ for Jaco (`Layout.reach`), with the gradient of that distance;
    Baxter, whose arm follows its commands over its whole box, has none: always true."""
    from tltl_bench.envs.kitchen.predicates import BOUND, FAMILIES

    core = path_core(16, shield=False)
    core.reset(seed=0)
    lib = core.world.library
    s = core.world.get_state()
    g = torch.Generator().manual_seed(1)
    pos = {a: s.eef_pos[a] + (torch.rand(16, 3, generator=g) - 0.5) * 0.6 for a in AGENTS}
    s = replace(s, eef_pos=pos)
    shoulder, radius = lib.layout.reach["jaco"]
    want = radius - torch.linalg.vector_norm(pos["jaco"] - torch.tensor(shoulder), dim=1)
    assert torch.allclose(lib.evaluate(s, "jaco", ["InReach"])[:, 0], want, atol=1e-5)
    grad = FAMILIES["InReach"].grad(lib, s, "jaco", [()])[:, 0, :3]
    assert torch.allclose(grad, -(pos["jaco"] - torch.tensor(shoulder)) / (radius - want)[:, None], atol=1e-5)
    assert lib.layout.reach["baxter"] is None
    assert (lib.evaluate(s, "baxter", ["InReach"]) == BOUND).all()
    assert (FAMILIES["InReach"].grad(lib, s, "baxter", [()]) == 0).all()
    # every start of the kitchen is in reach, and the bun's far corner with the sausage on it too
    lay = lib.layout
    far = torch.tensor([[lay.red_range[0][1], lay.red_range[1][1], 0.857]])
    assert float(radius - torch.linalg.vector_norm(far - torch.tensor(shoulder))) > 0.01
    assert (lib.evaluate(core.world.get_state(), "jaco", ["InReach"]) > 0).all()


def test_the_shield_keeps_both_robots_in_their_safe_boxes_under_a_random_policy():
    def run(shield: bool) -> dict[str, float]:
        n = 24
        core = path_core(n, shield=shield)
        core.reset(seed=0)
        g = torch.Generator().manual_seed(0)
        bias = {a: torch.rand(n, 7, generator=g) * 2 - 1 for a in AGENTS}  # a random drift per env
        low = dict.fromkeys(AGENTS, np.inf)
        for _ in range(60):
            acts = {a: (bias[a] + torch.rand(n, 7, generator=g) - 0.5).clamp(-1, 1) for a in AGENTS}
            core.step(acts)
            s = core.world.get_state()
            for a in AGENTS:
                low[a] = min(low[a], float(core.world.library.evaluate(s, a, SAFE_BOX).min()))
        return low

    assert all(v > 0 for v in run(True).values())
    assert all(v < 0 for v in run(False).values())


def _wandered(seed: int, draws: int, steps: int, n: int = 64):
    """A path world of n environments reset with `seed` and moved by `steps` random actions (drawn from
    a generator seeded with `draws`): (the world, the generator, its state)."""
    core = path_core(n)
    core.reset(seed=seed)
    g = torch.Generator().manual_seed(draws)
    for _ in range(steps):
        core.world.step({a: torch.rand(n, 7, generator=g) * 2 - 1 for a in AGENTS})
    return core.world, g, core.world.get_state()


def test_the_lazy_jacobian_gives_the_same_rows_alone_as_whole():
    # `linearize` defers the Jacobian; the shield reads only the rows it corrects. Those rows must be
    # the whole Jacobian's rows exactly; it is not a tensor, so arithmetic on it is refused.
    w, g, state = _wandered(seed=3, draws=0, steps=3)
    for a in AGENTS:
        act = torch.rand(64, 7, generator=g) * 2 - 1
        values, jac = w.linearize(a, state, act)
        ix = torch.tensor([0, 5, 17, 63])
        part = jac.rows(ix)
        assert type(part) is torch.Tensor
        whole = jac.materialize()
        assert torch.equal(part, whole[ix]) and torch.equal(jac.rows(ix), part)
        assert type(whole) is torch.Tensor and jac.shape == whole.shape == (64, values.shape[1], 7)
        with pytest.raises(TypeError):
            jac * 1.0
        assert whole.abs().sum() > 0


def test_exact_predicate_derivatives_match_central_differences():
    # The families the shield reads (and the grippers') have exact derivatives by z = (Δp, g'); they
    # must agree with central differences, including a target the hand holds (it moves with it: 0).
    from tltl_bench.envs.kitchen.linearize import _central_differences
    from tltl_bench.envs.kitchen.predicates import FAMILIES, all_keys

    w, _, s = _wandered(seed=5, draws=2, steps=15)
    held = {a: s.attached[a].clone() for a in AGENTS}
    held["baxter"][::2, OBJECTS.index("red")] = 1.0  # Baxter holds the plate in every other env
    held["jaco"][1::4, OBJECTS.index("ketchup")] = 1.0
    s = replace(s, attached=held)
    keys = [k for k in all_keys() if FAMILIES[k.split("(")[0]].grad is not None]
    assert {"SafeBox(xmin)", "AwayFromGrill", "Apart", "Reached(red)"} <= set(keys)
    for a in AGENTS:
        plan = w.library.plan(keys)
        assert plan.exact_gradient
        exact = plan.gradient(s, a)
        z = torch.cat([torch.zeros(64, 3), s.gripper[a][:, None]], dim=1)
        numeric = _central_differences(plan, s, a, z, torch.arange(64), True)
        assert exact.shape == numeric.shape == (64, len(keys), 4)
        torch.testing.assert_close(exact, numeric, atol=5e-3, rtol=0)  # FD: O(h²/d²) near a target
        red = keys.index("Reached(red)")
        if a == "baxter":
            assert exact[::2, red].abs().max() == 0 and exact[1::2, red].abs().max() > 0.5


def test_the_lazy_linearisation_is_read_through_the_protocol_helpers():
    from tltl_bench.util.lazy import LazyColumns, LazyRows, columns, less_margin, rows

    core = make("cook_serve-v0", backend="path", num_envs=3, stages=None)
    core.reset(seed=0)
    values, jac = core.world.linearize("jaco", core.world.get_state(), torch.zeros(3, 7))
    assert isinstance(values, LazyColumns) and isinstance(jac, LazyRows)
    plain, plain_jac = whole(values), jac.materialize()
    assert type(plain) is torch.Tensor and plain.shape == values.shape
    cols, ix = torch.tensor([2, 0]), torch.tensor([1])
    assert torch.equal(columns(values, cols), plain.index_select(1, cols))
    assert torch.equal(rows(jac, ix, cols), plain_jac[ix][:, cols])
    margin = torch.linspace(0.0, 0.1, values.shape[1])
    assert torch.equal(whole(less_margin(values, margin)), plain - margin)
    with pytest.raises(TypeError):
        values + 1.0


def test_tighten_lowers_reached_on_and_over_where_that_only_makes_the_task_harder():
    """``tighten``: the automaton, reward and shield read Reached, On and Over less the margin, except
    Baxter's Reached(red), which a guard into its trap names (its task forbids it before a hot dog is
    ready); the world's own predicates are untouched; an unknown family is refused."""
    from tltl_bench.envs.core import SpecCore

    plain, tight = path_core(4), path_core(4, tighten=0.015)
    plain.reset(seed=3)
    tight.reset(seed=3)
    for agent in AGENTS:
        keys = plain.runtimes[agent].compiled.predicates
        shift = torch.tensor(
            [
                0.015 if k.startswith(("Reached(", "On(", "Over(")) and k != "Reached(red)" else 0.0
                for k in keys
            ]
        )
        assert shift.sum() > 0
        state = tight.world.get_state()
        assert torch.allclose(tight.values[agent], plain.values[agent] - shift)
        assert torch.allclose(tight.predicates(agent, state), tight.world.predicates(agent, state) - shift)
        values, jac = tight._linearize(agent, state, torch.zeros(4, 7))
        values0, jac0 = plain._linearize(agent, plain.world.get_state(), torch.zeros(4, 7))
        assert torch.allclose(whole(values), whole(values0) - shift)
        assert torch.allclose(whole(jac), whole(jac0))
    assert "Reached(red)" in tight.runtimes["baxter"].compiled.predicates
    with pytest.raises(ValueError, match="Onn"):
        SpecCore(tight.world, {a: tight.runtimes[a].spec for a in AGENTS}, tighten={"Onn": 0.01})


@pytest.mark.parametrize("k", [0, 10])
def test_catch_up_takes_the_edge_the_world_has_offered_for_k_steps(k):
    """``catch_up``: Jaco's tightened automaton, held 2.2 cm from the switch's grasp point (inside
    Reached's 3 cm, outside the tightened 1.5 cm), takes the edge of Approached(switch) after the world's
    own predicates have offered it for K steps in a row; without catch-up it waits there for good."""
    core = path_core(1, randomize=False, tighten=0.015, catch_up=k, stages=None)
    core.reset(seed=0)
    dr = Driver(core)
    col = core.runtimes["jaco"].compiled.predicates.index("Reached(switch)")
    near = dr.state().knob_pos + torch.tensor([0.022, 0.0, 0.0])
    dr.grip["jaco"] = -1.0
    q0, offered = int(core.q["jaco"][0]), 0
    for _ in range(60):
        dr.step("jaco", near)
        if int(core.q["jaco"][0]) != q0:
            break
        world = float(core.world_values("jaco")[0, col])
        offered = offered + 1 if world > 0 else 0
    assert 0.0 < world < 0.015 and float(core.values["jaco"][0, col]) < 0  # held where only the world's holds
    if k == 0:
        assert int(core.q["jaco"][0]) == q0 and offered > 30
    else:
        assert int(core.q["jaco"][0]) != q0 and offered == k - 1  # the K-th offer takes the edge
        assert (
            core.runtimes["jaco"].compiled.steps_to_acceptance()[core.q["jaco"][0]]
            < (core.runtimes["jaco"].compiled.steps_to_acceptance()[q0])
        )


def test_the_shield_keeps_hold_where_letting_go_would_break_a_barrier():
    """The linear model carries a held plate with the hand: letting go of it is the world's rule. In q0
    Baxter may not reach the red plate; held from 3.7 cm below its grasp point (within the grasp
    radius, outside the barrier's) and lifted, the plate would fall to rest with its grasp point at
    the hand. The core keeps hold there; the world alone lets go into `Reached(red)`."""
    core = path_core(1, randomize=False, stages=None)
    core.reset(seed=0)
    w = core.world

    def go(target, grip, steps=40):  # the world alone, as in the test above
        _baxter_to(w, target, grip, steps)

    grasp = w.get_state().obj("red")[0] + w.library.red_rim
    below = grasp + torch.tensor([-0.02, 0.0, -0.031])
    go(below + torch.tensor([-0.06, 0.0, 0.0]), -1)
    go(below, -1)
    go(below, 1, steps=8)
    assert int(w.get_state().held["baxter"][0]) == OBJECTS.index("red")
    go(below + up(0.03), 1)  # lifted 3 cm: let go, the grasp point would fall 3 cm towards the hand
    reached = w.library.plan(["Reached(red)"])
    assert float(reached(w.get_state(), "baxter")[0, 0]) < -0.005  # outside the barrier's margin
    snapshot = w.snapshot()
    let_go = torch.tensor([[0.0] * 6 + [-1.0]])
    kept = []
    for _ in range(6):  # the gripper would pass ½ on the third step
        _, _, term, _, info = core.step({"baxter": let_go, "jaco": torch.zeros(1, 7)})
        assert int(w.get_state().held["baxter"][0]) == OBJECTS.index("red")  # held fast
        assert not bool(term["baxter"][0]) and float(info["baxter"].cbf_min[0]) > 0
        kept.append(bool(info["baxter"].shield_intervened[0]))
    assert kept[2:] == [True] * 4  # from the step it would let go
    assert float(w.get_state().gripper["baxter"][0]) == 0.5
    w.restore(torch.ones(1, dtype=torch.bool), snapshot)
    for _ in range(3):
        w.step({"baxter": let_go, "jaco": torch.zeros(1, 7)})  # the world alone lets go
    assert int(w.get_state().held["baxter"][0]) == -1
    assert float(reached(w.get_state(), "baxter")[0, 0]) > 0
