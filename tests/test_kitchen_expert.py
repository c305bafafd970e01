"""The FSPA-derived scripted expert of cook_serve-v0 (`tltl_bench.envs.kitchen.expert`).

The unit tests run the expert over hand-set kitchen states in a stub world (the predicate library and
the real specs and automata, no simulator). The episode tests run it in the robosuite kitchen and, when
it exists, in the batched path backend.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from tltl_bench.bench.expert_episodes import run_expert
from tltl_bench.envs.base import BatchedWorld
from tltl_bench.envs.core import SpecCore
from tltl_bench.envs.kitchen.expert import BOX_INSET, KitchenExpert
from tltl_bench.envs.kitchen.layout import AGENTS, OBJECTS, Layout
from tltl_bench.envs.kitchen.predicates import PredicateLibrary, is_actionable
from tltl_bench.envs.kitchen.state import KitchenState
from tltl_bench.logic.spec import load_spec

from conftest import SPECS

HOMES = {"jaco": (-0.203, -0.268, 1.007), "baxter": (0.010, 0.204, 0.985)}
KNOB = (-0.175, -0.33, 0.826)


def nominal_state(n: int = 1) -> KitchenState:
    """N copies of the kitchen at reset, with the ranges' centres (both robots at home, grill off)."""
    lay = Layout()
    centre = lambda r: [(r[0][0] + r[0][1]) / 2, (r[1][0] + r[1][1]) / 2]  # noqa: E731
    red, blue, ketchup, green = (centre(r) for r in (lay.red_range, lay.blue_range, lay.ketchup_range, lay.green_park_range))  # fmt: skip
    top = lay.table_top + 2 * lay.plate_half_height
    pos = {
        "sausage": [*blue, top + lay.sausage_radius],
        "bun": [*red, lay.bun_z],
        "ketchup": [*ketchup, lay.ketchup_z],
        "red": [*red, lay.plate_z],
        "blue": [*blue, lay.plate_z],
        "green": [*green, lay.plate_z],
    }
    rep = lambda v: torch.tensor(v, dtype=torch.float32).expand(n, *torch.tensor(v).shape).clone()  # noqa: E731
    k = len(OBJECTS)
    return KitchenState(
        eef_pos={a: rep(HOMES[a]) for a in AGENTS},
        eef_quat={a: rep([0.0, 1.0, 0.0, 0.0]) for a in AGENTS},
        eef_vel={a: torch.zeros(n, 3) for a in AGENTS},
        gripper={a: torch.zeros(n) for a in AGENTS},
        attached={a: torch.zeros(n, k) for a in AGENTS},
        held={a: torch.full((n,), -1) for a in AGENTS},
        obj_pos=rep([pos[o] for o in OBJECTS]),
        obj_quat=rep([[1.0, 0.0, 0.0, 0.0]] * k),
        switch_angle=torch.zeros(n),
        knob_pos=rep(KNOB),
        stand_pos=rep(pos["ketchup"]),
        cook_time=torch.zeros(n),
        ketchup_time=torch.zeros(n),
        hotdog_ready=torch.zeros(n),
        customer_time=torch.full((n,), 100.0),
        t=torch.zeros(n),
    )


class StubWorld(BatchedWorld):
    """A kitchen world whose state the test sets by hand (no simulator)."""

    def __init__(self, keys, n: int) -> None:
        self.agents = AGENTS
        self.num_envs = n
        self.layout = Layout()
        self.library = PredicateLibrary(self.layout, HOMES)
        self.predicate_keys = {a: tuple(keys[a]) for a in AGENTS}
        self.actionable = {a: {k: is_actionable(k) for k in keys[a]} for a in AGENTS}
        self.action_dim = dict.fromkeys(AGENTS, 7)
        self.obs_dim = dict.fromkeys(AGENTS, 1)
        self.action_low = dict.fromkeys(AGENTS, -1.0)
        self.action_high = dict.fromkeys(AGENTS, 1.0)
        self.shield_dims = dict.fromkeys(AGENTS, (0, 1, 2, 6))
        self.state = nominal_state(n)

    def reset(self, mask, generator) -> None:
        pass

    def get_state(self) -> KitchenState:
        return self.state

    def predicates(self, agent, state):
        return self.library.evaluate(state, agent, self.predicate_keys[agent])

    def predict(self, agent, state, action):
        return state.predict(agent, action, gain=0.004, damping=0.7, dt=0.05, gripper_rate=0.25)

    def observe(self, agent):
        return torch.zeros(self.num_envs, 1)


@pytest.fixture(scope="module")
def specs():
    return {"jaco": load_spec(SPECS / "cook.tltl"), "baxter": load_spec(SPECS / "serve.tltl")}


def stub_core(specs, n: int = 1) -> SpecCore:
    keys = {a: s.predicate_keys(with_knowledge=True) for a, s in specs.items()}
    core = SpecCore(StubWorld(keys, n), specs, horizon=10)
    core.reset(seed=0)
    return core


def edge_of(core, agent, i=0):
    expert = KitchenExpert(core)
    e = int(expert.edge(agent)[i])
    edge = core.runtimes[agent].compiled.edges[e]
    return edge.src, edge.dst


def test_every_chosen_edge_leaves_the_current_state_towards_a_non_trap_state(specs):
    # one environment per FSPA state: the chosen edge starts there and leads on, never to the trap
    for agent in AGENTS:
        compiled = stub_core(specs).runtimes[agent].compiled
        states = [
            q for q in range(compiled.num_states) if not compiled.is_trap[q] and not compiled.accepting[q]
        ]
        core = stub_core(specs, n=len(states))
        core.q[agent] = torch.tensor(states)
        expert = KitchenExpert(core)
        edges = expert.edge(agent)
        assert (edges >= 0).all()
        for q, e in zip(states, edges.tolist()):
            edge = compiled.edges[e]
            assert edge.src == q and edge.dst != q and edge.dst not in compiled.fspa.trap
        assert expert.act(agent).shape == (len(states), 7)
        accepting = int(compiled.accepting.nonzero()[0, 0])
        core.q[agent] = torch.full((len(states),), accepting)
        assert (expert.edge(agent) == -1).all() and (expert.act(agent) == 0).all()  # nothing left to do


def test_the_expert_turns_the_grill_on_first(specs):
    core = stub_core(specs)
    assert int(core.q["jaco"][0]) == 0
    assert edge_of(core, "jaco") == (0, 1)  # Approached(switch)
    a = KitchenExpert(core).act("jaco")[0]
    toward = torch.tensor(KNOB) - torch.tensor(HOMES["jaco"])
    assert float(a[:3] @ toward) > 0 and a[6] == 0  # towards the dial; the gripper waits (it is open)
    # at the dial with the gripper open: close it there (Gripped(switch)), without moving; the dial lies
    # at Jaco's floor, so the expert's goal is the point above it inside its box (`BOX_INSET`)
    s = core.world.state
    floor = Layout().safe_box["jaco"].lo[2] + BOX_INSET
    at_dial = torch.tensor([[KNOB[0], KNOB[1], max(KNOB[2], floor)]])
    core.world.state = replace(s, eef_pos={**s.eef_pos, "jaco": at_dial})
    core.q["jaco"] = torch.tensor([1])
    a = KitchenExpert(core).act("jaco")[0]
    assert edge_of(core, "jaco") == (1, 2) and a[6] == 1 and a[:3].abs().max() < 1e-4


def test_the_expert_goes_over_the_top_to_the_sausage_and_carries_it_to_the_grill(specs):
    core = stub_core(specs)
    core.q["jaco"] = torch.tensor([3])  # the grill is on: Approached(sausage)
    s = core.world.state
    low = torch.tensor([[-0.25, -0.30, 0.86]])  # low and away from the sausage: rise first
    core.world.state = replace(s, eef_pos={**s.eef_pos, "jaco": low})
    a = KitchenExpert(core).act("jaco")[0]
    assert edge_of(core, "jaco") == (3, 4) and a[2] > 0.9 and a[:2].abs().max() < 1e-6
    # holding the sausage (Carried(sausage, grill)): the action heads for the grill
    k = OBJECTS.index("sausage")
    attached = torch.zeros(1, len(OBJECTS))
    attached[0, k] = 1.0
    lift = torch.tensor([0.0, 0.0, 0.15])  # lifted above the blue plate, at travel height
    sausage = s.obj_pos[:, k]
    obj_pos = s.obj_pos.clone()
    obj_pos[:, k] += lift
    core.world.state = replace(
        s,
        obj_pos=obj_pos,
        eef_pos={**s.eef_pos, "jaco": sausage + lift},
        gripper={**s.gripper, "jaco": torch.ones(1)},
        attached={**s.attached, "jaco": attached},
        held={**s.held, "jaco": torch.tensor([k])},
    )
    core.q["jaco"] = torch.tensor([5])
    a = KitchenExpert(core).act("jaco")[0]
    grill = torch.tensor(Layout().grill_centre)
    assert edge_of(core, "jaco") == (5, 6) and a[6] == 0  # it stays closed until the sausage is there
    assert float(a[:2] @ (grill - sausage[0])[:2]) > 0


def test_an_object_in_hand_off_its_grasp_point_is_let_go_and_gripped_again(specs):
    """Gripped(sausage) with the sausage in hand but pushed off its grasp point (the physics kitchen's
    fingers): moving cannot bring it closer (it moves with the hand), so the expert holds still and
    opens; with the sausage in hand at its grasp point it holds still and closes."""
    core = stub_core(specs)
    s = core.world.state
    k = OBJECTS.index("sausage")
    attached = torch.zeros(1, len(OBJECTS))
    attached[0, k] = 1.0
    sausage = s.obj_pos[:, k]
    held = dict(gripper={**s.gripper, "jaco": torch.full((1,), 0.6)}, attached={**s.attached, "jaco": attached},
                held={**s.held, "jaco": torch.tensor([k])})  # fmt: skip
    core.q["jaco"] = torch.tensor([4])  # Approached(sausage) held: Gripped(sausage) next
    off = sausage + torch.tensor([0.0, 0.05, 0.02])  # 5 cm off its grasp point, the sausage in hand
    core.world.state = replace(s, eef_pos={**s.eef_pos, "jaco": off}, **held)
    assert edge_of(core, "jaco") == (4, 5)
    a = KitchenExpert(core).act("jaco")[0]
    assert a[6] == -1 and a[:3].abs().max() < 1e-6
    at = sausage + torch.tensor([0.0, 0.0, 0.02])  # above its floor (`BOX_INSET`)
    core.world.state = replace(s, eef_pos={**s.eef_pos, "jaco": at}, **held)
    a = KitchenExpert(core).act("jaco")[0]
    assert a[6] == 1 and a[:3].abs().max() < 1e-6


def test_waiting_states_wait_and_ketchup_is_held_over_the_bun(specs):
    core = stub_core(specs)
    core.q["jaco"] = torch.tensor([8])  # home: wait until the sausage is cooked
    assert (KitchenExpert(core).act("jaco") == 0).all()
    # Baxter before a hot dog is ready: stays put (its best clause keeps it away from the plate)
    assert int(core.q["baxter"][0]) == 0 and (KitchenExpert(core).act("baxter") == 0).all()
    # Squeezed: KetchupApplied is the environment's, but Over(ketchup, bun) is driven to
    s = core.world.state
    k = OBJECTS.index("ketchup")
    attached = torch.zeros(1, len(OBJECTS))
    attached[0, k] = 1.0
    core.world.state = replace(
        s,
        eef_pos={**s.eef_pos, "jaco": s.obj_pos[:, k] + torch.tensor([0.0, 0.0, 0.03])},
        gripper={**s.gripper, "jaco": torch.ones(1)},
        attached={**s.attached, "jaco": attached},
        held={**s.held, "jaco": torch.tensor([k])},
    )
    core.q["jaco"] = torch.tensor([15])
    a = KitchenExpert(core).act("jaco")[0]
    assert edge_of(core, "jaco") == (15, 16) and a[:3].abs().max() > 0.5 and a[6] == 0


def test_baxter_serves_once_its_automaton_lets_it(specs):
    core = stub_core(specs)
    s = core.world.state
    core.world.state = replace(s, hotdog_ready=torch.ones(1))
    core.q["baxter"] = torch.tensor([1])  # hot dog ready, customer present: Approached(red)
    a = KitchenExpert(core).act("baxter")[0]
    assert edge_of(core, "baxter") == (1, 2) and a[6] == 0 and a[:3].abs().max() > 0.5


def test_noise_is_seeded(specs):
    core = stub_core(specs)
    # Jaco near the switch's knob, its first goal: a reach below full speed, so the noise shows
    s = core.world.state
    core.world.state = replace(s, eef_pos={**s.eef_pos, "jaco": torch.tensor([KNOB]) + 0.01})
    a, b = KitchenExpert(core, noise=0.3, seed=1), KitchenExpert(core, noise=0.3, seed=1)
    assert torch.equal(a.act("jaco"), b.act("jaco"))
    assert not torch.equal(a.act("jaco"), KitchenExpert(core).act("jaco"))


# -- episodes ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_one_expert_episode_in_the_robosuite_kitchen_completes_both_tasks_with_the_shield_on():
    r = run_expert("cook_serve-v0", episodes=1, seed=3)
    assert r["successes"] == {"jaco": 1, "baxter": 1}
    assert r["traps"] == {"jaco": 0, "baxter": 0}


def test_expert_episodes_on_the_path_backend_complete_both_tasks():
    r = run_expert("cook_serve-v0", episodes=8, backend="path", seed=1)
    assert r["successes"] == {"jaco": 8, "baxter": 8} and r["traps"] == {"jaco": 0, "baxter": 0}
    assert r["progress"] == {"jaco": [1.0] * 8, "baxter": [1.0] * 8}  # every stage of both tasks


@pytest.mark.slow
def test_many_expert_episodes_on_the_path_backend():
    r = run_expert("cook_serve-v0", episodes=64, backend="path", seed=0)
    assert all(r["successes"][a] == 64 for a in AGENTS), r["successes"]  # README: 64/64 both tasks
    assert all(r["traps"][a] == 0 for a in AGENTS)


def test_the_unshielded_expert_keeps_inside_its_safe_box():
    """`model_error` measures the model on the expert's motion with the shield off: the expert has to
    stay inside the safe boxes itself (its goals inset, `BOX_INSET`, and braked, `BRAKE`), Jaco's
    grasp points at its floor included; what it leaves to the shield is the robots' `Apart`."""
    from tltl_bench.bench.model_error import barrier_columns
    from tltl_bench.envs import make
    from tltl_bench.logic.ast import parse_key

    core = make("cook_serve-v0", backend="path", num_envs=16, shield=False)
    core.reset(seed=1)
    expert = KitchenExpert(core, seed=1)
    seen = {a: torch.zeros(16, dtype=torch.bool) for a in AGENTS}
    causes = []
    for _ in range(800):
        core.step(expert.actions())
        for a in AGENTS:
            c = core.runtimes[a].compiled
            cols = barrier_columns(c)
            trap = c.is_trap[core.q[a]]
            for i in torch.nonzero(trap & ~seen[a]).flatten().tolist():
                lowest = cols[int(torch.argmin(core.world_values(a)[i, cols]))]
                causes.append(parse_key(c.predicates[int(lowest)])[0])
            seen[a] |= trap
    assert "SafeBox" not in causes, causes
