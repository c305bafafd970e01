"""The kitchen's modelling rules and interface, written once for both backends over a batched `KitchenState`.

The task's rules (``cook_serve.py``, rules 1 and 3–8) are functions of the state here, batched over N
environments: where a reset puts the objects and when and where the customer comes (`draw`, `object_positions`,
`KitchenRules.arrivals`), what a closing hand grasps or toggles and what a lifted plate carries
(`grasp`), where a released object comes to rest (`settle`), and how the cooking and ketchup counts and
the hot-dog detector advance (`timers`). Each backend only moves the world and carries out their effects:

* the robosuite world (`world.KitchenWorld`) is the state at N = 1, read from MuJoCo; a grasp there
  welds the object to the hand, a toggle moves the switch's spring target, the customer's plate is put
  down in the simulator, and a released object falls under physics (`settle` is the shield's prediction
  of where it lands, as the linear model is of the arm's motion);
* the path level (`path.PathKitchenWorld`) moves the state itself: the end-effector model, objects
  following their hand, and the contacts it keeps from the physics kitchen.

`KitchenBackend` is what the two backends share besides: the predicate plans and their actionability,
the linear model (`predict`), the shield's linearisations, the release guard and the observation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np
import torch

from tltl_bench.envs.base import BatchedWorld
from tltl_bench.envs.kitchen.layout import (
    ACTION_DIM,
    AGENTS,
    CARRIED_BY,
    GRASP,
    OBJECTS,
    OBS_BOUND,
    SHIELD_DIMS,
    Dynamics,
    Layout,
    load_grill,
)
from tltl_bench.envs.kitchen.linearize import coupled_columns, linearize_joint, linearize_plan
from tltl_bench.envs.kitchen.predicates import PredicateLibrary, is_actionable
from tltl_bench.envs.kitchen.state import KitchenState, observation
from tltl_bench.util import compiled

DROP_LIMIT = 0.015
"""A sausage let go with its bottom more than this (metres) above the surface below it rolls (`ROLL`)."""
ROLL = 0.08
"""How far a dropped sausage rolls across its axis before it comes to rest (metres)."""

_SAUSAGE, _BUN, _KETCHUP, _RED, _BLUE, _GREEN = range(len(OBJECTS))
_PLATES = (_RED, _BLUE, _GREEN)


# -- reset: where the objects stand, when and where the customer comes ---------------------------------
def draw(
    layout: Layout, n: int, generator: torch.Generator | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(n, 4, 2) plate and bottle centres (red, blue, ketchup, green), (n,) arrival steps, (n, 2)
    spots, all float64 (arrival float32): uniform in their ranges without overlaps (the discs keep
    2 cm apart, by rejection), or, with no `generator`, the ranges' centres and the middle step.

    Each attempt draws 8 uniforms per environment still rejected (in that order), then the arrival
    steps and the spots: one seed gives the same layout at N = 1 in every backend.
    """
    lay = layout
    ranges = torch.tensor(
        [lay.red_range, lay.blue_range, lay.ketchup_range, lay.green_park_range], dtype=torch.float64
    )  # (4, 2 axes, 2 ends)
    lo, span = ranges[..., 0], ranges[..., 1] - ranges[..., 0]
    radius = torch.tensor(
        [lay.plate_radius, lay.plate_radius, lay.ketchup_radius, lay.plate_radius], dtype=torch.float64
    )
    clear = radius[:, None] + radius[None, :] + 0.02
    pairs = torch.triu(torch.ones(4, 4, dtype=torch.bool), diagonal=1)
    lo_c, hi_c = lay.customer_steps
    if generator is None:
        centre = (ranges[..., 0] + ranges[..., 1]) / 2
        return (
            centre.expand(n, 4, 2).clone(),
            torch.full((n,), float((lo_c + hi_c) // 2)),
            torch.tensor([sum(r) / 2 for r in lay.customer_range], dtype=torch.float64).expand(n, 2),
        )
    xy = torch.empty(n, 4, 2, dtype=torch.float64)
    todo = torch.arange(n)
    for _ in range(100):  # rejection sampling
        cand = lo + span * torch.rand(len(todo), 8, generator=generator, dtype=torch.float64).view(-1, 4, 2)
        xy[todo] = cand
        d = torch.linalg.vector_norm(cand[:, :, None] - cand[:, None, :], dim=-1)
        bad = ((d <= clear) & pairs).flatten(1).any(dim=1)
        todo = todo[bad]
        if len(todo) == 0:
            break
    arrival = torch.randint(lo_c, hi_c + 1, (n,), generator=generator).to(torch.float32)
    (x0, x1), (y0, y1) = lay.customer_range
    u = torch.rand(n, 2, generator=generator, dtype=torch.float64)
    spot = torch.stack([x0 + (x1 - x0) * u[:, 0], y0 + (y1 - y0) * u[:, 1]], dim=1)
    return xy, arrival, spot


def object_positions(layout: Layout, xy: torch.Tensor) -> torch.Tensor:
    """(n, K, 3) the objects at a reset, in `xy`'s dtype, from `draw`'s centres (n, 4, 2): the bun
    on the red plate, the sausage lying on the blue one, the bottle on its stand, the green plate
    parked."""
    lay = layout
    col = lambda v: torch.full((len(xy), 1), float(v), dtype=xy.dtype)  # noqa: E731
    top = lay.table_top + 2 * lay.plate_half_height
    return torch.stack(
        [
            torch.cat([xy[:, 1], col(top + lay.sausage_radius)], dim=1),  # sausage on the blue plate
            torch.cat([xy[:, 0], col(lay.bun_z)], dim=1),  # bun on the red plate
            torch.cat([xy[:, 2], col(lay.ketchup_z)], dim=1),
            torch.cat([xy[:, 0], col(lay.plate_z)], dim=1),
            torch.cat([xy[:, 1], col(lay.plate_z)], dim=1),
            torch.cat([xy[:, 3], col(lay.plate_z)], dim=1),
        ],
        dim=1,
    )


class KitchenRules:
    """The modelling rules of the kitchen over a batched `KitchenState` (see the module docstring).

    Args:
        layout: geometry and timing.
        library: the predicate library the rules' predicates (``On``, ``Over``, ``Reached``) come from.
        ketchup_tilt: the bottle must be tilted at least this much (radians) for ketchup to flow.
    """

    def __init__(self, layout: Layout, library: PredicateLibrary, ketchup_tilt: float = 0.0) -> None:
        self.layout = lay = layout
        self.ketchup_tilt = float(ketchup_tilt)
        self.grill = load_grill()
        self.cooking = library.plan(["On(sausage, grill)", "On(sausage, bun)", "Over(ketchup, bun)"])
        self.reach = {a: library.plan([f"Reached({t})" for t in GRASP[a]]) for a in AGENTS}
        self._reach_obj = {
            a: torch.tensor([OBJECTS.index(t) if t != "switch" else -1 for t in GRASP[a]]) for a in AGENTS
        }
        self._reach_slot = {a: o.clamp(min=0) for a, o in self._reach_obj.items()}  # the switch: a dummy
        self._reach_is_obj = {a: o >= 0 for a, o in self._reach_obj.items()}
        self._object_ids = torch.arange(len(OBJECTS))
        self._plate_load = torch.tensor([OBJECTS.index(o) for o in CARRIED_BY["red"]])
        self._surfaces = torch.tensor([*_PLATES, _BUN])  # what a released object can come to rest on
        f32 = lambda v: torch.tensor(v, dtype=torch.float32)  # noqa: E731
        self.half_z = f32(
            [
                lay.sausage_radius,
                lay.bun_half[2],
                lay.ketchup_half_height,
                lay.plate_half_height,
                lay.plate_half_height,
                lay.plate_half_height,
            ]
        )
        """(K,) each object's half height as it rests (the sausage lying down)."""
        r, p = lay.ketchup_radius, lay.plate_radius
        self.body_half = f32(
            [
                (lay.sausage_radius, lay.sausage_half_length, lay.sausage_radius),  # lying along y
                lay.bun_half,
                (r, r, lay.ketchup_half_height),
                (p, p, lay.plate_half_height),
                (p, p, lay.plate_half_height),
                (p, p, lay.plate_half_height),
            ]
        )
        """(K, 3) each object's half extents in its own frame."""
        self.grill_xy = f32(lay.grill_pos[:2])
        self.grill_top = f32(lay.grill_top)
        self.grill_body_half = f32(self.grill.body_half)
        self._grill_plate_half = f32(self.grill.plate_half)
        self._bun_half_xy = f32(lay.bun_half[:2])

    # -- the customer (rule 8) ----------------------------------------------------------------------
    def arrivals(
        self,
        t: torch.Tensor,
        customer_time: torch.Tensor,
        spot: torch.Tensor,
        obj_pos: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rule 8: the rows (M,) where the customer arrives at step `t`, and where the green plate goes
        down there ((M, 3), in `spot`'s dtype: the spot drawn at reset, on the counter). Given the
        objects' positions `obj_pos` (the tensor route's way), every row, with the green plate where it
        is in the rows the customer does not arrive in."""
        arrive = t == customer_time
        rows = (
            torch.arange(len(t), device=t.device) if obj_pos is not None else torch.nonzero(arrive).flatten()
        )
        spot = spot.index_select(0, rows)
        green = torch.cat([spot, torch.full((len(rows), 1), self.layout.plate_z, dtype=spot.dtype)], 1)
        if obj_pos is not None:
            green = torch.where(arrive[:, None], green, obj_pos[:, _GREEN].to(green.dtype))
        return rows, green

    # -- rules 1, 3 and 4: grasps and the switch -----------------------------------------------------
    def grasp(self, agent, before, rows, closing, held, attached, target):
        """Rules 1, 3 and 4 in the environments `rows` (`before`: the state there before the step);
        where `agent`'s empty hand closes (`closing`, on those rows), grasp the nearest available object
        within reach, or toggle the switch. `held` and `attached` map each agent to its (N,) held index
        and (N, K) attached mask as they stand (the other agent's grasp this step included), `target`
        is the (N,) switch target angle. Returns the agent's new held index, attached mask and the switch
        target, all (N, ...): only `rows` are computed, the others are copied. Returns None where no
        closing hand is within reach of anything (most steps: then all three stay as they are), and
        skips the rules the agent cannot trigger (only Jaco reaches the switch, only Baxter lifts the
        red plate)."""
        lay = self.layout
        other = AGENTS[1 - AGENTS.index(agent)]
        att_other = attached[other].index_select(0, rows)
        dist = lay.reach_radius - self.reach[agent](before, agent)  # (M, R) distances to the grasp points
        objs, slots, is_obj = self._reach_obj[agent], self._reach_slot[agent], self._reach_is_obj[agent]
        taken = (att_other.index_select(1, slots) > 0) & is_obj  # held by the other agent (or on its plate)
        ok = (dist <= lay.grasp_radius) & ~taken
        act = closing & ok.any(dim=1)  # the nearest available point is within reach
        if not compiled.tensor_route(act) and not bool(act.any()):  # (the tensor route computes it all)
            return None
        best = torch.where(ok, dist, math.inf).argmin(dim=1)
        choice = objs[best]  # (M,)
        if "switch" in GRASP[agent]:
            toggle = act & (choice < 0)
            on = lay.switch_on_angle
            tgt = target.index_select(0, rows)
            tgt = torch.where(toggle, torch.where(tgt > 0, 0.0, on), tgt)
            target = target.index_copy(0, rows, tgt)
        grasp = act & (choice >= 0)
        k = choice.clamp(min=0)
        new_held = torch.where(grasp, k, held[agent].index_select(0, rows))
        att = attached[agent].index_select(0, rows)
        take = grasp[:, None] & (self._object_ids == k[:, None])  # the grasped object
        if "red" in GRASP[agent]:
            # rule 3: what a grasped red plate carries, the bun (if on it) and the sausage (if on the bun
            # or the plate), both tested at once
            carried = self._plate_load
            plate = before.obj_pos[:, _RED, None]  # (M, 1, 3)
            q = before.obj_pos.index_select(1, carried)  # (M, 2, 3)
            dz = q[..., 2] - plate[..., 2]
            on_plate = (torch.linalg.vector_norm(q[..., :2] - plate[..., :2], dim=-1) < lay.plate_radius) & (
                (dz > 0.0) & (dz < 0.08)
            )
            free = (att_other.index_select(1, carried) == 0) & (att.index_select(1, carried) == 0)
            take[:, carried] |= (grasp & (k == _RED))[:, None] & on_plate & free
        new_att = torch.where(take, 1.0, att)
        return (
            held[agent].index_copy(0, rows, new_held),
            attached[agent].index_copy(0, rows, new_att),
            target,
        )

    # -- a release: where the object comes to rest ---------------------------------------------------
    def settle(self, obj_pos, attached, agent, rows, state: KitchenState, where: torch.Tensor | None = None):
        """The object `agent` releases in the environments `rows`, and what moves with it, comes to rest
        on the surface below it (computed on those rows only; returns `obj_pos` with those rows
        changed, a new tensor), on the highest usable surface (`_support`); a sausage let go more than
        `DROP_LIMIT` above it rolls first (`_roll`, in the direction of the hand's motion in `state`,
        the state before the step). `where` (on `rows`): the rows that really let go, where `rows` are
        more (the tensor route's every row); the others' results are to be thrown away."""
        other = AGENTS[1 - AGENTS.index(agent)]
        pos = obj_pos.index_select(0, rows)
        att = attached[agent].index_select(0, rows)
        # the held object: the red plate if attached (it carries the others), else the one attached
        held = att.argmax(dim=1)
        held = torch.where(att[:, _RED] > 0, torch.full_like(held, _RED), held)
        m = len(rows)
        p = pos[torch.arange(m), held]  # (M, 3)
        bottom = p[:, 2] - self.half_z[held]
        busy = (att + attached[other].index_select(0, rows)) > 0  # moving objects support nothing
        support = self._support(p, pos, held, bottom, busy)
        drops = (held == _SAUSAGE) & (bottom - support > DROP_LIMIT)
        if where is not None:  # the rows of `where` as if only they were `rows`: rolled where one drops
            rolled = self._roll(p, pos, att, drops, rows, agent, state)
            some = (drops & where).any()
            p, pos = torch.where(some, rolled[0], p), torch.where(some, rolled[1], pos)
            support = torch.where(some, self._support(p, pos, held, bottom, busy), support)
        elif bool(drops.any()):  # it rolls, and comes to rest on what lies under it there
            p, pos = self._roll(p, pos, att, drops, rows, agent, state)
            support = self._support(p, pos, held, bottom, busy)
        dz = support + self.half_z[held] - p[:, 2]
        pos[..., 2] = pos[..., 2] + att * dz[:, None]
        return obj_pos.index_copy(0, rows, pos)

    def _support(self, p, pos, held, bottom, busy):
        """(M,) the height of the highest usable surface under held objects at `p` (M, 3) with bottoms
        `bottom`, in the rows' object positions `pos` (M, K, 3): the counter, the grill's hot plate,
        the three plates, the bun (for the sausage only), tested at once as a sequence of maxima;
        `busy` (M, K) objects (moving) support nothing."""
        lay = self.layout
        support = torch.full((len(p),), lay.table_top)
        in_grill = ((p[:, :2] - self.grill_xy).abs() <= self._grill_plate_half).all(dim=1)
        support = torch.where(in_grill, torch.maximum(support, self.grill_top), support)
        tol = 0.02
        surfaces = self._surfaces
        q = pos.index_select(1, surfaces)  # (M, 4, 3)
        top = q[..., 2] + self.half_z[surfaces]
        d = p[:, None, :2] - q[..., :2]
        on_plate = torch.linalg.vector_norm(d[:, :3], dim=-1) <= lay.plate_radius
        on_bun = (d[:, 3].abs() <= self._bun_half_xy).all(dim=1) & (held == _SAUSAGE)
        inside = torch.cat([on_plate, on_bun[:, None]], dim=1)
        usable = (
            inside
            & ~busy.index_select(1, surfaces)
            & (held[:, None] != surfaces)
            & (top <= (bottom + tol)[:, None])
        )
        return torch.maximum(support, torch.where(usable, top, -math.inf).amax(dim=1))

    def _roll(self, p, pos, att, drops, rows, agent, state):
        """The sausages let go too high (`drops`, (M,)) roll `ROLL` across their axis, towards where the
        hand was moving; returns the held object's position (M, 3) and the rows' object positions,
        moved."""
        w, x, y, z = state.obj_quat.index_select(0, rows)[:, _SAUSAGE].unbind(-1)
        axis = torch.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z)], dim=1)  # R·(0, 1, 0), in xy
        across = torch.stack([-axis[:, 1], axis[:, 0]], dim=1)
        across = across / torch.linalg.vector_norm(across, dim=1, keepdim=True).clamp(min=1e-6)
        vel = state.eef_vel[agent].index_select(0, rows)[:, :2]
        sign = torch.where((across * vel).sum(dim=1) < 0, -1.0, 1.0)
        shift = torch.where(drops[:, None], ROLL * sign[:, None] * across, torch.zeros_like(across))
        pos = pos.clone()
        pos[..., :2] = pos[..., :2] + att[..., None] * shift[:, None, :]
        return p + torch.cat([shift, torch.zeros_like(shift[:, :1])], dim=1), pos

    # -- rules 5-7: cooking, ketchup, the hot dog ----------------------------------------------------
    def timers(self, new: KitchenState) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rules 5–7 on `new`, the state after the move (grasps and releases done, counts not yet
        advanced): (N,) the cooking count (one more where the grill is on and a free sausage lies on
        it), the ketchup count (one more where Jaco holds the bottle over the bun, tilted enough) and the
        hot-dog detector (latched: a cooked sausage with ketchup on the bun, not in Jaco's hand)."""
        lay = self.layout
        held_jaco = new.held["jaco"]
        free_sausage = (new.attached["jaco"][:, _SAUSAGE] == 0) & (new.attached["baxter"][:, _SAUSAGE] == 0)
        heating = free_sausage & (new.switch_angle > lay.switch_threshold)
        ketchup_held = held_jaco == _KETCHUP
        on_grill, on_bun, flowing = self._cooking_predicates(new, heating, ketchup_held, held_jaco)
        cook = new.cook_time + (heating & on_grill).float()
        ketchup = new.ketchup_time + (ketchup_held & flowing).float()
        done = (cook >= lay.cook_steps) & (ketchup >= lay.ketchup_steps) & on_bun & (held_jaco != _SAUSAGE)
        return cook, ketchup, torch.maximum(new.hotdog_ready, done.float())

    def _cooking_predicates(self, new, heating, ketchup_held, held_jaco):
        """(N,) booleans On(sausage, grill), On(sausage, bun) and "ketchup flows" (Over(ketchup, bun) with
        the bottle tilted enough), each evaluated where it can matter and False elsewhere.

        The cooking count needs the first where the grill heats a free sausage, the ketchup count the
        third where Jaco holds the bottle, and the hot dog the second where both counts can reach their
        totals this step (and it is not done yet, nor the sausage in hand). That is usually a small part
        of the batch, and the predicate plan on a few rows costs a fraction of the plan on all N.
        """
        lay, n = self.layout, new.num_envs
        finishing = (
            (new.cook_time + 1 >= lay.cook_steps)
            & (new.ketchup_time + 1 >= lay.ketchup_steps)
            & (held_jaco != _SAUSAGE)
            & (new.hotdog_ready < 1)
        )
        dense = compiled.tensor_route(heating)  # the tensor route: every row, nothing read back
        rows = None if dense else torch.nonzero(heating | ketchup_held | finishing).flatten()
        if dense or len(rows) > n // 2:  # most of the batch: the plan on all rows is cheaper than indexing
            rules = self.cooking(new, "jaco")
            tilted = self.tilt(new.obj_quat) >= self.ketchup_tilt
            return rules[:, 0] > 0, rules[:, 1] > 0, (rules[:, 2] > 0) & tilted
        none = torch.zeros(n, dtype=torch.bool)
        if len(rows) == 0:
            return none, none, none
        sub = new.rows(rows)
        rules = self.cooking(sub, "jaco")
        tilted = self.tilt(sub.obj_quat) >= self.ketchup_tilt
        values = (rules[:, 0] > 0, rules[:, 1] > 0, (rules[:, 2] > 0) & tilted)
        return tuple(none.index_copy(0, rows, v) for v in values)

    @staticmethod
    def tilt(obj_quat: torch.Tensor) -> torch.Tensor:
        """(N,) the ketchup bottle's tilt from upright (radians), from the objects' (N, K, 4) orientations."""
        q = obj_quat[:, _KETCHUP]
        cos = 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2)
        return torch.acos(cos.clamp(-1.0, 1.0))


class KitchenBackend(BatchedWorld):
    """What every backend of the kitchen shares: its rules (`KitchenRules`), the agents' predicate plans,
    spaces and bounds, the linear model (`predict`), the shield's linearisations and release guard, and
    the observation. A backend calls `_set_up` in its constructor and keeps its current state in
    ``_state``."""

    render_fps = 20  # the control rate: one env step is 0.05 s

    def _set_up(
        self,
        predicate_keys: Mapping[str, Sequence[str]],
        layout: Layout,
        homes: Mapping[str, np.ndarray],
        dynamics: Mapping[str, Dynamics],
        ketchup_tilt: float,
    ) -> None:
        self.layout = layout
        self.agents = AGENTS
        self.homes = homes
        self.library = PredicateLibrary(layout, homes)
        self.dynamics = dict(dynamics)
        self.rules = KitchenRules(layout, self.library, ketchup_tilt)
        self.predicate_keys = {a: tuple(predicate_keys[a]) for a in AGENTS}
        self.plans = {a: self.library.plan(self.predicate_keys[a]) for a in AGENTS}
        self.actionable = {a: {k: is_actionable(k) for k in self.predicate_keys[a]} for a in AGENTS}
        self.action_dim = dict.fromkeys(AGENTS, ACTION_DIM)
        self.action_low = dict.fromkeys(AGENTS, -1.0)
        self.action_high = dict.fromkeys(AGENTS, 1.0)
        self.shield_dims = dict.fromkeys(AGENTS, SHIELD_DIMS)
        self.obs_low = dict.fromkeys(AGENTS, -OBS_BOUND)
        self.obs_high = dict.fromkeys(AGENTS, OBS_BOUND)

    @property
    def ketchup_tilt(self) -> float:
        return self.rules.ketchup_tilt

    def get_state(self) -> KitchenState:
        return self._state

    def state_rows(self, state: KitchenState, index: torch.Tensor) -> KitchenState:
        return state.rows(index)

    def predicates(self, agent: str, state: KitchenState) -> torch.Tensor:
        return self.plans[agent](state, agent)

    def predict(self, agent: str, state: KitchenState, action: torch.Tensor) -> KitchenState:
        d = self.dynamics[agent]
        return state.predict(agent, action, d.gain, d.damping, d.dt, self.layout.gripper_rate)

    def linearize(
        self, agent: str, state: KitchenState, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """What `tltl_bench.util.autograd.linearize_by_autograd` computes for this world, without its per-predicate loop:
        (N, P) values at the state predicted under `action` and (N, P, A) their action Jacobian, from one
        batched evaluation (`linearize.linearize_plan`)."""
        return linearize_plan(self.plans[agent], self.predict(agent, state, action.detach()), agent)

    def coupled_columns(self, agent: str) -> dict[str, torch.Tensor]:
        """The predicate columns of `agent` that depend on another robot's action (``Apart``)."""
        cols = coupled_columns(self.plans[agent])
        return {b: cols for b in self.agents if b != agent}

    def linearize_joint(
        self, agent: str, state: KitchenState, actions, ahead: bool = False, joint: bool = True
    ):
        """`linearize` at the state predicted under every robot's action, with the Jacobians by the
        other robots' actions (`linearize.linearize_joint`: the shield's coupled barriers; with
        `ahead`, two steps on, for its look-ahead)."""
        return linearize_joint(self, agent, state, actions, ahead=ahead, joint=joint)

    def release_guard(self, agent: str, state: KitchenState, action: torch.Tensor):
        """What letting go would do, for the shield (`BatchedWorld.release_guard`).

        The shield's linear model carries a held object with the hand and cannot see it let go: where
        `action` opens `agent`'s gripper through ½ with something in hand, this returns ``(rows,
        released, kept, keep)``: those environments, the state `predict` gives there once the object
        (and what its plate carries) has come to rest (`KitchenRules.settle`: straight down onto the
        highest surface under it, as the path level puts it and as robosuite's physics lets it fall),
        the state it gives with the gripper held instead, and that action (the gripper command 0, the
        rest unchanged), and (M,) which of the rows let go: all of them, but on the tensor route, where
        the rows are every environment's (and their results are to be used only where they let go).
        None where nothing is let go."""
        act = torch.as_tensor(action, dtype=torch.float32).clamp(-1.0, 1.0)
        g0 = state.gripper[agent]
        g1 = (g0 + self.layout.gripper_rate * act[:, 6]).clamp(0.0, 1.0)
        lets_go = (g0 >= 0.5) & (g1 < 0.5) & state.attached[agent].any(dim=1)
        dense = compiled.tensor_route(lets_go)
        rows = (
            torch.arange(len(lets_go), device=lets_go.device) if dense else torch.nonzero(lets_go).flatten()
        )
        if not len(rows):
            return None
        attached = dict(state.attached)
        obj_pos = self.rules.settle(
            state.obj_pos, attached, agent, rows, state, where=lets_go if dense else None
        )
        attached[agent] = attached[agent].index_fill(0, rows, 0.0)
        held = {**state.held, agent: state.held[agent].index_fill(0, rows, -1)}
        let_go = replace(state, obj_pos=obj_pos, attached=attached, held=held).rows(rows)
        act = act.index_select(0, rows)
        keep = act.clone()
        keep[:, 6] = 0.0
        released = self.predict(agent, let_go, act)
        return (
            rows,
            released,
            self.predict(agent, state.rows(rows), keep),
            keep,
            lets_go.index_select(0, rows),
        )

    def observe(self, agent: str) -> torch.Tensor:
        """(N, obs_dim) the agent's world features: `state.observation`, shared by every backend."""
        return observation(self.library, self._state, agent)


__all__ = ["DROP_LIMIT", "ROLL", "KitchenBackend", "KitchenRules", "draw", "object_positions"]
