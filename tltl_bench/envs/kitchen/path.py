"""The kitchen at the path level: N kitchens at once in pure torch (``make("cook_serve-v0", backend="path")``).

The paper learns at the path level: it "abstract[s] away the dynamics of the robot and use[s] a simple
linear dynamics to control the motion of the robot's end-effector frame" (Eq. 15), and executes on the
real robots. `PathKitchenWorld` is that level of the same world as `world.KitchenWorld` (the robosuite
kitchen): the same `KitchenState`, the same predicate library and actionability, the same observation
(identical layout and ``obs_dim``) and action spaces and meaning, the same reset randomisation (ranges,
rejection rule and, at N = 1, the same draws from the same seed) and the same modelling rules of
``cook_serve.py`` (rules 1, 3–9; rule 2, fingers passing through the free objects, holds trivially).

**Why pure torch rather than MuJoCo.** At the path level nothing needs physics: end effectors follow a
linear model, grasped objects follow the gripper, released objects come to rest on the surface below
them, and the switch, timers, detector and customer are rules. Every one of these is a handful of
elementwise tensor operations, so all N environments advance in one pass with no Python loop over
environments (only over the two agents), the state is already the `KitchenState` the predicates and
the shield read (no copies out of a simulator), and the cost per environment falls as N grows. N MuJoCo
models would still step one by one and simulate contacts that this level abstracts away.

Dynamics (per agent, dt = 0.05 s, the constants of ``config/dynamics.json``):

* **Position** follows exactly the model of `KitchenState.predict`:
  ``Δp = damping·dt·v + gain·a[:3]`` (per axis), ``p' = p + Δp``, ``v' = Δp / dt``; the shield's model is
  exact here, except where a held object meets the grill's body, the bun, the bottle or the counter,
  or a hand the grill's hot plate (below), and under ``gain_noise`` (each episode's gains drawn about the fitted ones, for training).
  Actions are clamped to [−1, 1] (the same bounds).
* **Orientation integrates the angular-velocity action** with the same structure,
  ``Δθ = d̄·dt·ω + ROT_SCALE·ḡ·a[3:6]`` (d̄, ḡ the means of the axes' constants), ``ω' = Δθ / dt``
  (world frame, q' = exp(Δθ) ⊗ q), ``ROT_SCALE`` = 10 rad/m, the ratio of robosuite's OSC limits
  (0.5 rad / 5 cm per step). Not
  calibrated against robosuite (orientation is in no predicate except the bottle's neck and tilt).
  With ``hold_orientation`` the angular-velocity action is ignored and the gripper keeps its
  orientation (the robosuite world holds it there with a feedback command; see `KitchenWorld`).
* **Gripper**: ``g' = clip(g + 0.25·a[6], 0, 1)``.

Rules, as in ``cook_serve.py`` (`rules.KitchenRules`, which the robosuite world shares): a grasp attaches the nearest graspable object within 4.5 cm of the grip
site when g rises through ½ (Jaco: sausage, bottle neck; Baxter: the red plate's rim point), unless it
is held by the other agent; one object in hand; a grasped red plate carries the bun and the sausage lying
on it. Attached objects translate with the grip site (the model's rule) and turn with the gripper's
rotation increments (about their own centres, not about the grip site). When g falls through ½ the
held object (with what its plate carries) is released and comes to rest at once on the highest surface
below it (the grill's plate, the bun, a plate, the counter) at the resting heights the predicates expect
(`Layout`): the robosuite objects fall there over a few steps instead. Closing at the switch dial
toggles the switch; the angle moves towards π/3 (on) or 0 (off) by π/6 per step (two steps), and the dial
centre (the knob) stays put. Cooking and ketchup timers, the hot-dog detector (latched) and the customer
(the green plate appears at the spot drawn at reset on the drawn step) follow rules 5–8, evaluated on the
state after the move as in `KitchenWorld.step`.

Four contacts of the physics kitchen are kept, because a policy learnt without them fails there (the
README's "Departures from the paper" has the robosuite trials that showed it):

* **A held object cannot pass into the grill's body, the bun or the ketchup bottle, nor below the
  counter** (`_blocked`): carried at an obstacle's side below its top, the object stops there (the hand
  stops horizontally and may still rise); coming down from above, it stops on the top (the hot plate,
  the bun). Only the object in hand is tested, as a box turned with it, against the obstacles its hand
  does not carry. (In robosuite a sausage carried low into the bun's side pushed the bun off its plate
  and jammed the arm there.)
* **A held object does not slide on the counter** (`_blocked`): with its bottom less than
  `SLIDE_LIFT` (5 mm) above the counter's top, the hand moves it up or down only. (In robosuite Baxter,
  dragging the red plate along the counter with small commands, moved it 3 cm in 120 steps.) The band
  is thinner than the height within which the tightened `On` holds (1 cm), so that a plate carried
  low can still be slid onto its spot with `On` already satisfied in height.
* **A hand cannot go down into the grill's hot plate, nor slide on it** (`_hand_on_grill`): over the
  grill's body the grip site stays `HAND_CLEARANCE` (1.1 cm) above the plate, where robosuite's
  fingertips touch it, and less than `SLIDE_LIFT` above that height it moves only up or down over the
  body, or into it from the side. (Without the first a sausage gripped on the grill rode 1.1 cm higher
  in the hand than in robosuite, and the policy, carrying it at the same hand height, pushed the bun off
  its plate there. Without the second a policy pressed the hand down on the plate while it moved it
  across: in robosuite the fingertips caught on the plate and its edge, and the hand stayed there.)
* **A sausage dropped from high rolls** (`_roll`): let go with its bottom more than `DROP_LIMIT`
  (1.5 cm) above the surface under it, it rolls `ROLL` (8 cm) across its axis, towards where the hand
  was moving, before it comes to rest (in robosuite it bounces and rolls off the hot plate or the bun).

What the path level leaves out (by design): the other contacts. End effectors pass through the counter,
the grill and each other, and held objects through the plates and the robots (the shield's safe
box, grill ellipsoid and ``Apart`` barriers are what keeps a policy out of those; without the shield
nothing stops it), released objects other than a dropped sausage do not tip, roll or bounce, and
Baxter's idle left arm is not modelled. At reset one seed gives the same layout, homes,
poses, customer and observations as the robosuite kitchen (to float32 rounding; see
``tests/test_kitchen_path.py``); from there the end effectors follow the fitted model exactly rather
than robosuite's OSC (1.2–1.5 mm rms, 99 % within 4.5 mm one-step error, ``config/dynamics.json``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np
import torch

from tltl_bench.envs.kitchen.layout import ACTION_DIM, AGENTS, OBJECTS, Layout, load_dynamics
from tltl_bench.envs.kitchen.rules import KitchenBackend, draw, object_positions
from tltl_bench.envs.kitchen.state import KitchenState
from tltl_bench.util import compiled

ROT_SCALE = 10.0
"""Orientation increment per unit of the position gain (rad/m): robosuite's OSC allows 0.5 rad / 5 cm."""

SWITCH_RATE = math.pi / 6
"""The dial turns at most this much per step towards its target (π/3 in two steps)."""

HOMES = {"jaco": (-0.20266, -0.268393, 1.007346), "baxter": (0.010387, 0.203726, 0.984809)}
"""Each end effector at its initial pose, as measured in the robosuite kitchen (`KitchenScene.home`)."""

HOME_QUATS = {
    "jaco": (0.014853, 0.710346, 0.703669, -0.006061),
    "baxter": (0.344023, 0.778242, 0.484378, -0.203386),
}
"""The grip sites' orientations (w, x, y, z) at the initial pose, measured in the robosuite kitchen."""

_BUN, _KETCHUP, _GREEN = (OBJECTS.index(name) for name in ("bun", "ketchup", "green"))

SLIDE_LIFT = 0.005
"""A held object whose bottom is less than this (metres) above the counter's top does not slide on it:
the hand moves it horizontally only once it has lifted it this far (`_blocked`). At 1 cm, the height
within which `On` holds tightened by `tighten` (2.5 − 1.5 cm), the tightened `On(red, serve)` could be
met only inside the band: a plate lowered before it was over its spot stuck there sideways, and Baxter's
policy of one seed in three never learnt to serve (stage q3 left in 0% of the probes)."""
HAND_CLEARANCE = 0.011
"""The grip site stays this far (metres) above the grill's hot plate over its body (`_hand_on_grill`):
in robosuite Jaco's fingertips touch the plate with the grip site 1.1 cm above it (the lowest it went in
the traced trials). Without it the path-level hand went down to the plate itself, so a sausage gripped
on the grill rode 1.1 cm above the grip site, where in robosuite it rode level with it: carried at the
same hand height, it was 1.1–1.7 cm lower there and pushed the bun off its plate. Less than `SLIDE_LIFT`
above this height the hand moves only up or down over the grill's body (and not into it from the side):
in robosuite a hand pressed down on the plate while it moved across caught its fingertips on the plate
and its edge, and the grip site was dragged 14 cm the other way and stayed at the edge (traced)."""


def _quat_mul(a: Sequence[torch.Tensor], b: Sequence[torch.Tensor]) -> torch.Tensor:
    """(4, ...) the Hamilton product of quaternions given by their components (w, x, y, z), each a
    tensor (broadcastable), as rows: the (4, ...) of a contiguous ``movedim(-1, 0)`` of quaternions.

    Components as contiguous rows, not the (..., 4) tensors: their ``unbind`` gives stride-4 columns,
    on which torch's CPU kernels run several times slower, and stacking along a short last dimension
    costs as much as several products. The written-out formula, so each component is the same to the
    bit however the quaternions are laid out.
    """
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _components(q: torch.Tensor) -> torch.Tensor:
    """(4, ...) the components of (..., 4) quaternions as contiguous rows (one copy)."""
    return q.movedim(-1, 0).contiguous()


def _unit_quats(parts: torch.Tensor) -> torch.Tensor:
    """(..., 4) the quaternions with components `parts` (4, ...), normalised as
    ``torch.nn.functional.normalize(·, dim=-1)`` of the contiguous (..., 4) tensor (as ever)."""
    return torch.nn.functional.normalize(parts.movedim(0, -1).contiguous(), dim=-1)


def _box_extents(quat: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """(..., 3) half extents along the world axes of boxes with body half extents `half` (..., 3) turned
    by unit quaternions `quat` (..., 4): ``|R| @ half``."""
    w, x, y, z = quat.unbind(-1)
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    hx, hy, hz = half.unbind(-1)
    return torch.stack([r0.abs() * hx + r1.abs() * hy + r2.abs() * hz for r0, r1, r2 in rows], dim=-1)


def _rotation_quat(theta: torch.Tensor) -> torch.Tensor:
    """(4, ...) the components of the unit quaternions of rotation vectors (..., 3)."""
    angle = torch.linalg.vector_norm(theta, dim=-1)
    half = 0.5 * angle
    scale = torch.where(angle > 1e-9, torch.sin(half) / angle.clamp(min=1e-9), 0.5)
    return torch.cat([torch.cos(half)[None], _components(theta) * scale])


class PathKitchenWorld(KitchenBackend):
    """N kitchens at the path level (see the module docstring); the same world as `KitchenWorld`.

    Args:
        predicate_keys: per agent, the predicate instances it needs (its spec's), in column order.
        num_envs: N.
        layout: geometry and timing (default `Layout()`).
        randomize: randomise the plates, the ketchup and the customer at each reset (else nominal).
        ketchup_tilt: the bottle must be tilted at least this much (radians) for ketchup to flow.
        hold_orientation: ignore the angular-velocity action (dimensions 3–5): the grippers keep their
            orientation.
        gain_noise: r ≥ 0. At each reset every environment draws, per agent and axis, a factor from
            U[1 − r, 1 + r] that its end-effector gain is multiplied by until the next reset (drawn
            after the layout, so the layout draws are unchanged). The shield, the goal features and
            the expert keep the fitted model (`predict`), as they do in robosuite, whose response to
            an action varies with the arm's configuration by more than a fitted model can follow.
    """

    def __init__(
        self,
        predicate_keys: Mapping[str, Sequence[str]],
        num_envs: int = 1,
        layout: Layout | None = None,
        *,
        randomize: bool = True,
        ketchup_tilt: float = 0.0,
        hold_orientation: bool = False,
        gain_noise: float = 0.0,
    ) -> None:
        if not 0.0 <= gain_noise < 1.0:
            raise ValueError(f"gain_noise must be in [0, 1), got {gain_noise}")
        self.gain_noise = float(gain_noise)
        self.randomize = bool(randomize)
        self.hold_orientation = bool(hold_orientation)
        self.num_envs = n = int(num_envs)
        if n < 1:
            raise ValueError(f"num_envs must be ≥ 1, got {num_envs}")
        lay = layout or Layout()
        # The path level's velocity is each step's mean (v' = Δp/dt): its look-ahead uses that rule,
        # not robosuite's fitted velocity model (`Dynamics.ahead`).
        dynamics = {a: replace(d, vel_gain=None, vel_damping=None) for a, d in load_dynamics().items()}
        self._set_up(predicate_keys, lay, {a: np.array(HOMES[a]) for a in AGENTS}, dynamics, ketchup_tilt)
        self._constants_key = None  # see `_dynamics_constants`
        f32 = lambda v: torch.tensor(v, dtype=torch.float32)  # noqa: E731
        self._home = {a: f32(HOMES[a]) for a in AGENTS}
        self._home_quat = {a: f32(HOME_QUATS[a]) for a in AGENTS}
        knob = self.rules.grill.knob_offset
        self._knob = f32([lay.grill_pos[i] + knob[i] for i in range(3)])
        self._stacks = {}  # see `_stacked`
        self._customer_spot = torch.zeros(n, 2, dtype=torch.float32)
        self._switch_target = torch.zeros(n)
        self._ang_vel = {a: torch.zeros(n, 3) for a in AGENTS}
        self._gain_scale = torch.ones(len(AGENTS), n, 3)  # see `gain_noise`
        self._state = self._initial(n)
        self.reset(torch.ones(n, dtype=torch.bool), None)
        self.obs_dim = {a: int(self.observe(a).shape[1]) for a in AGENTS}

    # -- reset ---------------------------------------------------------------------------------------
    def _initial(self, n: int) -> KitchenState:
        k = len(OBJECTS)
        z = lambda *shape: torch.zeros(*shape, dtype=torch.float32)  # noqa: E731
        quat = torch.zeros(n, k, 4)
        quat[..., 0] = 1.0
        return KitchenState(
            eef_pos={a: self._home[a].expand(n, 3).clone() for a in AGENTS},
            eef_quat={a: self._home_quat[a].expand(n, 4).clone() for a in AGENTS},
            eef_vel={a: z(n, 3) for a in AGENTS},
            gripper={a: z(n) for a in AGENTS},
            attached={a: z(n, k) for a in AGENTS},
            held={a: torch.full((n,), -1, dtype=torch.long) for a in AGENTS},
            obj_pos=z(n, k, 3),
            obj_quat=quat,
            switch_angle=z(n),
            knob_pos=self._knob.expand(n, 3).clone(),
            stand_pos=z(n, 3),
            cook_time=z(n),
            ketchup_time=z(n),
            hotdog_ready=z(n),
            customer_time=z(n),
            t=z(n),
        )

    def reset(self, mask: torch.Tensor, generator: torch.Generator | None) -> None:
        mask = torch.as_tensor(mask, dtype=torch.bool).reshape(-1)
        idx = torch.nonzero(mask).flatten()
        m = len(idx)
        if m == 0:
            return
        xy, arrival, spot = draw(self.layout, m, generator if self.randomize else None)
        pos = object_positions(self.layout, xy.to(torch.float32))
        fresh = self._initial(m)
        fresh = KitchenState(
            **{
                **{f: getattr(fresh, f) for f in fresh.__dataclass_fields__ if f != "origin"},
                "obj_pos": pos,
                "stand_pos": pos[:, _KETCHUP].clone(),
                "customer_time": arrival,
            }
        )
        old = self._state

        def put(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            a = a.clone()
            a[idx] = b.to(a.dtype)
            return a

        values = {}
        for name in old.__dataclass_fields__:
            if name == "origin":
                continue
            v, w = getattr(old, name), getattr(fresh, name)
            values[name] = {a: put(v[a], w[a]) for a in v} if isinstance(v, Mapping) else put(v, w)
        self._state = KitchenState(**values)
        self._customer_spot = put(self._customer_spot, spot.to(torch.float32))
        self._switch_target = put(self._switch_target, torch.zeros(m))
        self._ang_vel = {a: put(self._ang_vel[a], torch.zeros(m, 3)) for a in AGENTS}
        if self.gain_noise > 0:  # (2, N, 3): after the layout's draws, so those stay the same
            r = self.gain_noise
            u = torch.rand(len(AGENTS), m, 3, generator=generator, dtype=torch.float64)
            scale = self._gain_scale.clone()
            scale[:, idx] = (1.0 - r + 2.0 * r * u).to(torch.float32)
            self._gain_scale = scale

    # -- step ----------------------------------------------------------------------------------------
    def step(self, actions: Mapping[str, torch.Tensor]) -> None:
        """Advance every environment one step (the rules of the module docstring).

        Why it is written the way it is: at N in the thousands a step costs per tensor op more than per
        element, and most rules concern a few rows per step (a gripper crosses ½ in ~1 % of the
        environments and is rarely within reach of anything then, objects are attached in a few, the
        customer arrives once per episode). So the two agents' end-effector models run as one
        (2, N, ...) pass (on the (2, N, ...) tensors of the last step where the state still holds their
        views, see `_stacked`), and the rules run on the rows they concern (`torch.nonzero`, compute,
        `index_copy` back) or are skipped. Every row still computes exactly what the dense formulas give
        it (the rows a rule leaves out would get ``x + 0`` or ``where(False, ·, x)``), so the results
        are the same to the bit. Tensors of the old state are never written in place (callers keep
        states): the rules that change the object poses write new tensors, and a pose no rule changes
        is shared with the old state.

        On the tensor route (a GPU, `tltl_bench.util.compiled.route`) nothing is gathered or skipped on
        what the values say (the host would wait for the device to say it): each rule runs on every
        row, and a select keeps its result in the rows it concerns, the same numbers to the bit.
        """
        lay, s, n = self.layout, self._state, self.num_envs
        dense = compiled.tensor_route(s.t)
        act = torch.stack(
            [torch.as_tensor(actions[a], dtype=torch.float32).reshape(n, -1)[:, :ACTION_DIM] for a in AGENTS]
        ).clamp(-1.0, 1.0)  # (2, N, A)
        if self.hold_orientation:
            act[..., 3:6] = 0.0  # a new tensor (the clamp's): the callers' actions are untouched
        # the gripper, then rule 1: grasps, the switch and releases act before the move (Jaco's first)
        g0 = self._stacked("gripper", s.gripper)
        g1 = torch.clamp(g0 + lay.gripper_rate * act[..., 6], 0.0, 1.0)
        # closing with a full hand does nothing: only empty hands grasp or toggle
        closing = (g0 < 0.5) & (g1 >= 0.5) & (torch.stack([s.held[a] for a in AGENTS]) < 0)
        opening = (g1 < 0.5) & (g0 >= 0.5)
        any_opening = [True] * len(AGENTS) if dense else opening.any(dim=1).tolist()
        grip, held, attached = self._split("gripper", g1), dict(s.held), dict(s.attached)
        carrying = {}  # per agent, (N,) where its hand moves objects (its attached row is nonzero)
        obj_pos, obj_quat = s.obj_pos, s.obj_quat
        target = self._switch_target
        # the environments where some hand closes, and the old state there (both grasps read it)
        cand = torch.arange(n, device=s.t.device) if dense else torch.nonzero(closing.any(dim=0)).flatten()
        before = s.rows(cand) if len(cand) else None
        for i, a in enumerate(AGENTS):
            carry = attached[a].any(dim=1)
            if len(cand):
                closed = self.rules.grasp(
                    a, before, cand, closing[i].index_select(0, cand), held, attached, target
                )
                if closed is not None:
                    held[a], attached[a], target = closed
                    carry = carry.index_copy(0, cand, attached[a].index_select(0, cand).any(dim=1))
            if any_opening[i]:  # the held object (and what its plate carries) comes to rest
                lets_go = opening[i] & carry
                if dense:  # every row, kept where a hand lets go
                    settled = self.rules.settle(obj_pos, attached, a, cand, s, where=lets_go)
                    obj_pos = torch.where(lets_go[:, None, None], settled, obj_pos)
                    attached[a] = attached[a].masked_fill(lets_go[:, None], 0.0)
                    carry = carry & ~lets_go
                else:
                    rows = torch.nonzero(lets_go).flatten()
                    if len(rows):  # the other opening hands hold nothing: their attached rows are 0 already
                        obj_pos = self.rules.settle(obj_pos, attached, a, rows, s)
                        attached[a] = attached[a].index_fill(0, rows, 0.0)
                        carry = carry.index_fill(0, rows, False)
                held[a] = held[a].masked_fill(opening[i], -1)
            carrying[a] = carry
        # the linear end-effector model (exactly `KitchenState.predict`), both agents at once
        carry_over, gain, rot_carry, rot_gain, dt = self._dynamics_constants()
        if self.gain_noise > 0:
            gain = gain * self._gain_scale
        delta = carry_over * self._stacked("eef_vel", s.eef_vel) + gain * act[..., :3]
        delta = self._blocked(delta, obj_pos, obj_quat, held, attached, carrying)
        eef_pos = self._stacked("eef_pos", s.eef_pos)
        delta = self._hand_on_grill(delta, eef_pos)
        eef_pos = eef_pos + delta
        eef_vel = delta / dt
        dtheta = rot_carry * self._stacked("ang_vel", self._ang_vel) + rot_gain * act[..., 3:6]
        ang_vel = dtheta / dt
        rot = _rotation_quat(dtheta)  # (4, 2, N) components
        eef_quat = _unit_quats(_quat_mul(rot, _components(self._stacked("eef_quat", s.eef_quat))))
        self._ang_vel = self._split("ang_vel", ang_vel)
        obj_pos, obj_quat = self._follow(obj_pos, obj_quat, attached, carrying, delta, rot)
        # the switch: the dial turns towards its target, π/6 per step
        angle = s.switch_angle + (target - s.switch_angle).clamp(-SWITCH_RATE, SWITCH_RATE)
        t = s.t + 1
        # the green plate put down where the customer arrives
        rows, green = self.rules.arrivals(t, s.customer_time, self._customer_spot, obj_pos if dense else None)
        if len(rows):
            obj_pos = obj_pos.index_put((rows, torch.full_like(rows, _GREEN)), green)
        new = KitchenState(
            eef_pos=self._split("eef_pos", eef_pos),
            eef_quat=self._split("eef_quat", eef_quat),
            eef_vel=self._split("eef_vel", eef_vel),
            gripper=grip,
            attached=attached,
            held=held,
            obj_pos=obj_pos,
            obj_quat=obj_quat,
            switch_angle=angle,
            knob_pos=s.knob_pos,
            stand_pos=s.stand_pos,
            cook_time=s.cook_time,
            ketchup_time=s.ketchup_time,
            hotdog_ready=s.hotdog_ready,
            customer_time=s.customer_time,
            t=t,
        )
        cook, ketchup, ready = self.rules.timers(new)  # rules 5-7 on the state after the move
        self._switch_target = target
        self._state = replace(new, cook_time=cook, ketchup_time=ketchup, hotdog_ready=ready)

    def _dynamics_constants(self) -> tuple[torch.Tensor, ...]:
        """Per agent, for the two agents' model as one pass: (2, 1, 3) damping·dt and gain per axis,
        (2, 1, 1) the orientation's damping·dt and ROT_SCALE·gain (means over the axes) and dt.
        float32, as `KitchenState.predict` makes them, so the results are its formulas' to the bit;
        remade if `dynamics` changes."""
        ds = [self.dynamics[a] for a in AGENTS]
        key = tuple((d.damping, d.dt, d.gain) for d in ds)
        if self._constants_key != key:
            rows = lambda v: torch.tensor(v, dtype=torch.float32).view(len(ds), 1, -1)  # noqa: E731
            self._constants = (
                rows([d.carry_over for d in ds]),
                rows([d.gain for d in ds]),
                rows([d.rotation_carry_over for d in ds]),
                rows([ROT_SCALE * d.rotation_gain for d in ds]),
                rows([d.dt for d in ds]),
            )
            self._constants_key = key
        return self._constants

    def _stacked(self, name: str, per_agent: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(2, N, ...) the two agents' tensors `per_agent` stacked, for one pass over both.

        The step leaves each per-agent field of the state as the two views of one (2, N, ...) tensor
        (`_split`); while the state still holds those very views, that tensor is what a stack would
        copy (the views share its memory, so even in-place writes to them show), and it is reused."""
        stacked, views = self._stacks.get(name, (None, ()))
        if len(views) == len(AGENTS) and all(per_agent[a] is v for a, v in zip(AGENTS, views)):
            return stacked
        return torch.stack([per_agent[a] for a in AGENTS])

    def _split(self, name: str, stacked: torch.Tensor) -> dict[str, torch.Tensor]:
        """The per-agent views of a (2, N, ...) tensor, remembered for `_stacked`."""
        views = tuple(stacked)
        self._stacks[name] = (stacked, views)
        return dict(zip(AGENTS, views))

    def _blocked(self, delta, obj_pos, obj_quat, held, attached, carrying):
        """`delta` (2, N, 3) with the moves a held object cannot make taken out: it cannot pass into the
        grill's body, the bun or the ketchup bottle (coming from the side, the hand stops horizontally
        and may still rise; from above, the object stops on the top) nor below the counter's top, and it
        does not slide on the counter (less than `SLIDE_LIFT` above it, it moves only up or down). Only
        the object in hand is tested (not what a plate carries), as an axis-aligned box turned with the
        object, against the obstacles its hand does not carry (a bun on Baxter's plate is not one)."""
        lay = self.layout
        out = delta
        dense = compiled.tensor_route(delta)  # every row, kept where the hand carries
        for i, a in enumerate(AGENTS):
            rows = (
                torch.arange(delta.shape[1], device=delta.device)
                if dense
                else torch.nonzero(carrying[a]).flatten()
            )
            if len(rows) == 0:
                continue
            k = held[a].index_select(0, rows).clamp(min=0)
            m = torch.arange(len(rows))
            here = obj_pos.index_select(0, rows)  # (M, K, 3)
            quats = obj_quat.index_select(0, rows)  # (M, K, 4)
            p = here[m, k]  # (M, 3)
            ext = _box_extents(quats[m, k], self.rules.body_half[k])
            d = delta[i].index_select(0, rows)
            free = attached[a].index_select(0, rows) == 0  # (M, K)
            obstacles = [(self.rules.grill_xy, self.rules.grill_body_half, self.rules.grill_top, None)]
            for j in (_BUN, _KETCHUP):
                half = _box_extents(quats[:, j], self.rules.body_half[j])
                obstacles.append((here[:, j, :2], half[:, :2], here[:, j, 2] + half[:, 2], free[:, j]))
            for centre, half, top, active in obstacles:
                q = p + d
                reach = half + ext[:, :2]
                inside_now = ((p[:, :2] - centre).abs() < reach).all(dim=1) & (p[:, 2] - ext[:, 2] < top)
                over = ((q[:, :2] - centre).abs() < reach).all(dim=1)
                hit = over & (q[:, 2] - ext[:, 2] < top) & ~inside_now
                if active is not None:
                    hit = hit & active
                from_above = p[:, 2] - ext[:, 2] >= top - 1e-4
                dz = torch.where(hit & from_above, top + ext[:, 2] - p[:, 2], d[:, 2])
                dxy = torch.where((hit & ~from_above)[:, None], torch.zeros_like(d[:, :2]), d[:, :2])
                d = torch.cat([dxy, dz[:, None]], dim=1)
            bottom = p[:, 2] - ext[:, 2]
            dz = torch.maximum(d[:, 2], lay.table_top + ext[:, 2] - p[:, 2]).where(
                bottom >= lay.table_top - 1e-4, d[:, 2]
            )  # the counter (an object already below it, from a snapshot, may move)
            # friction: an object on the counter is lifted before it moves sideways
            sliding = (bottom < lay.table_top + SLIDE_LIFT) & (bottom >= lay.table_top - 1e-4)
            dxy = d[:, :2].masked_fill(sliding[:, None], 0.0)
            d = torch.cat([dxy, dz[:, None]], dim=1)
            if out is delta:
                out = delta.clone()
            if dense:
                d = torch.where(carrying[a][:, None], d, delta[i])
            out[i].index_copy_(0, rows, d)
        return out

    def _hand_on_grill(self, delta: torch.Tensor, eef_pos: torch.Tensor) -> torch.Tensor:
        """`delta` (2, N, 3) with the hands kept `HAND_CLEARANCE` above the grill's hot plate over its
        body: a hand coming down there stops at that height (one already below, from a snapshot, is
        left alone), and a hand less than `SLIDE_LIFT` above that height (or below it) moves only up or
        down over the body or into it from the side: its fingertips catch on the plate."""
        floor = self.rules.grill_top + HAND_CLEARANCE

        def over_body(p: torch.Tensor) -> torch.Tensor:
            return ((p[..., :2] - self.rules.grill_xy).abs() < self.rules.grill_body_half).all(dim=-1)

        q = eef_pos + delta
        low = eef_pos[..., 2] < floor + SLIDE_LIFT
        stuck = low & (over_body(eef_pos) | over_body(q))
        dense = compiled.tensor_route(
            delta
        )  # no test read back: the selects leave the other rows as they are
        if dense or bool(stuck.any()):
            delta = torch.cat([delta[..., :2].masked_fill(stuck[..., None], 0.0), delta[..., 2:]], dim=-1)
            q = eef_pos + delta
        stop = over_body(q) & (eef_pos[..., 2] >= floor - 1e-4) & (q[..., 2] < floor)
        if not dense and not bool(stop.any()):
            return delta
        dz = torch.where(stop, floor - eef_pos[..., 2], delta[..., 2])
        return torch.cat([delta[..., :2], dz[..., None]], dim=-1)

    def _follow(self, obj_pos, obj_quat, attached, carrying, delta, rot):
        """Attached objects translate with their gripper (`delta`, (2, N, 3)) and turn with its rotation
        increment (`rot`, (4, 2, N) components), in the environments where some hand carries; returns
        the new object positions and orientations (the old ones where no hand carries anything).

        Both hands in one pass over the rows either concerns, with the arithmetic of one pass per hand,
        Jaco's first: a position gets ``(p + a_j·δ_j) + a_b·δ_b`` (the term of the hand that does not
        hold the object is ``0·δ``, which leaves it unchanged), an orientation is turned by the hand
        that holds it; only an object attached to both hands (no rule makes one) is turned twice."""
        moving = carrying["jaco"] | carrying["baxter"]
        dense = compiled.tensor_route(delta)  # every row, kept where a hand carries
        rows = torch.arange(len(moving), device=delta.device) if dense else torch.nonzero(moving).flatten()
        if len(rows) == 0:
            return obj_pos, obj_quat
        att = torch.stack([attached[a].index_select(0, rows) for a in AGENTS])  # (2, M, K)
        d = delta.index_select(1, rows)[:, :, None, :]  # (2, M, 1, 3)
        pos = obj_pos.index_select(0, rows) + att[0, ..., None] * d[0] + att[1, ..., None] * d[1]
        on = att > 0
        quat = obj_quat.index_select(0, rows)  # (M, K, 4)
        r = rot.index_select(2, rows)[..., None]  # (4, 2, M, 1)
        if dense or bool((on[0] & on[1]).any()):  # (one hand's turn leaves the rows of the other's alone)
            for i in range(len(AGENTS)):
                turned = _unit_quats(_quat_mul(r[:, i], _components(quat)))
                quat = torch.where(on[i][..., None], turned, quat)
        else:
            r = torch.where(on[0], r[:, 0], r[:, 1])  # (4, M, K) the rotation of each object's hand
            turned = _unit_quats(_quat_mul(r, _components(quat)))
            quat = torch.where((on[0] | on[1])[..., None], turned, quat)
        if dense:
            pos = torch.where(moving[:, None, None], pos, obj_pos)  # `+ 0·δ` would turn a −0 into +0
        return obj_pos.index_copy(0, rows, pos), obj_quat.index_copy(0, rows, quat)

    # -- snapshots (mid-task starts, `tltl_bench.envs.stages`) -----------------------------------------
    def snapshot(self) -> dict[str, torch.Tensor]:
        """The whole state of every environment: `KitchenState` fields (``field`` or ``field/agent``)
        and the switch target, customer spot and angular velocities; each entry (N, ...)."""
        s, out = self._state, {}
        for name in s.__dataclass_fields__:
            if name == "origin":
                continue
            v = getattr(s, name)
            if isinstance(v, Mapping):
                out.update({f"{name}/{a}": v[a].clone() for a in AGENTS})
            else:
                out[name] = v.clone()
        out["switch_target"] = self._switch_target.clone()
        out["customer_spot"] = self._customer_spot.clone()
        out.update({f"ang_vel/{a}": self._ang_vel[a].clone() for a in AGENTS})
        return out

    def restore(self, mask: torch.Tensor, rows: Mapping[str, torch.Tensor]) -> None:
        """Set the environments in `mask` (in order) to snapshot `rows` (each (mask.sum(), ...))."""
        idx = torch.nonzero(torch.as_tensor(mask, dtype=torch.bool).reshape(-1)).flatten()

        def put(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            a = a.clone()
            a[idx] = b.to(a.dtype)
            return a

        s, values = self._state, {}
        for name in s.__dataclass_fields__:
            if name == "origin":
                continue
            v = getattr(s, name)
            if isinstance(v, Mapping):
                values[name] = {a: put(v[a], rows[f"{name}/{a}"]) for a in AGENTS}
            else:
                values[name] = put(v, rows[name])
        self._state = KitchenState(**values)
        self._switch_target = put(self._switch_target, rows["switch_target"])
        self._customer_spot = put(self._customer_spot, rows["customer_spot"])
        self._ang_vel = {a: put(self._ang_vel[a], rows[f"ang_vel/{a}"]) for a in AGENTS}

    @staticmethod
    def at_rest(rows: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Snapshot `rows` with the hands' linear and angular velocities zero (the objects move only
        with a hand here)."""
        still = ("eef_vel/", "ang_vel/")
        return {k: torch.zeros_like(v) if k.startswith(still) else v for k, v in rows.items()}

    def render(self, i: int = 0, size: int = 256) -> np.ndarray:
        """A top-down RGB image of environment i (counter, grill, serve region, objects, end effectors)."""
        lay = self.layout
        (tx, ty, _) = lay.table_size
        scale = size / max(tx, ty)
        h, w = int(ty * scale), int(tx * scale)
        ys, xs = np.mgrid[0:h, 0:w]
        px = (xs + 0.5) / scale - tx / 2
        py = ty / 2 - (ys + 0.5) / scale
        img = np.full((h, w, 3), 200, dtype=np.uint8)
        (cx, cy), (hx, hy) = lay.serve_centre, lay.serve_half
        img[(abs(px - cx) < hx) & (abs(py - cy) < hy)] = (240, 220, 90)
        gx, gy, _ = lay.grill_pos
        img[(abs(px - gx) < 0.10) & (abs(py - gy) < 0.12)] = (60, 60, 65)
        s = self._state
        colours = {
            "red": (220, 60, 60),
            "blue": (70, 110, 230),
            "green": (70, 190, 90),
            "bun": (230, 180, 110),
            "sausage": (150, 60, 40),
            "ketchup": (200, 20, 20),
        }
        size_of = {"red": 0.08, "blue": 0.08, "green": 0.08, "bun": 0.035, "sausage": 0.02, "ketchup": 0.025}
        for name in ("red", "blue", "green", "bun", "ketchup", "sausage"):
            x, y, _ = s.obj(name)[i].tolist()
            img[(px - x) ** 2 + (py - y) ** 2 < size_of[name] ** 2] = colours[name]
        for a, col in zip(AGENTS, ((30, 30, 30), (250, 250, 250))):
            x, y, _ = s.eef_pos[a][i].tolist()
            img[(px - x) ** 2 + (py - y) ** 2 < 0.015**2] = col
        return img

    def close(self) -> None:
        """Nothing to release (no simulator)."""


__all__ = ["HOMES", "HOME_QUATS", "PathKitchenWorld"]
