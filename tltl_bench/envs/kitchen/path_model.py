"""The path kitchen at N = 1 on NumPy arrays: `PathKitchenWorld`'s step, predicates and observation.

`PathKitchenModel` holds one environment of a `PathKitchenWorld` (``load`` reads environment 0,
``store`` writes it back as new tensors) and advances it with the world's rules (`path.py`, `rules.py`)
and reads the predicate library (`predicates.py`) and the observation (`state.observation`) on it, in
compiled loops (numba) with the batched world's float32 arithmetic: the same operations in the same
order, each rounded where torch rounds it. Where torch's CPU kernels round differently from a plain
loop, the loop does as they do (`tltl_bench.envs.fast.norm` and `_norm` here: ‖v‖ of up to three
components by fused multiply-adds, of four to seven the first four squares added plainly and the rest
by fused multiply-adds; ``addcmul`` fused). The two transcendental functions of a step, the sine and
cosine of the hands' rotation increments, are torch's own (one call each on a (2,) tensor): its
vectorised kernels' values are neither the C library's nor correctly rounded. The ketchup bottle's tilt
(an arccosine) is taken with torch too, and only when ``ketchup_tilt`` is not 0 (the tilt of any
bottle is ≥ 0).

`tests/test_path_model.py` steps the model beside the world over seeded episodes that grasp, carry,
release, drop, toggle, cook, pour and serve, and compares every field of the state, every predicate of
both agents and both observations bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numba
import numpy as np
import torch

from tltl_bench.envs.kitchen import path as path_level
from tltl_bench.envs.kitchen.layout import AGENTS, GRASP, OBJECTS
from tltl_bench.envs.kitchen.path import PathKitchenWorld
from tltl_bench.envs.kitchen.predicates import (
    _ON_RADIUS,
    _ON_TOL_Z,
    _OVER_HIGH,
    _OVER_LOW,
    _OVER_RADIUS,
    BOUND,
)
from tltl_bench.envs.kitchen.rules import DROP_LIMIT, ROLL
from tltl_bench.envs.kitchen.state import KitchenState
from tltl_bench.logic.ast import parse_key

_F32 = np.float32
_K = len(OBJECTS)
_SAUSAGE, _BUN, _KETCHUP, _RED, _BLUE, _GREEN = range(_K)
_SURFACES = np.array([_RED, _BLUE, _GREEN, _BUN], dtype=np.int64)
_LOAD = np.array([OBJECTS.index(o) for o in ("bun", "sausage")], dtype=np.int64)  # `CARRIED_BY["red"]`

# scalars of the world (`_Scalars.index`): one float32 array, so that a step is one compiled call
_ANGLE, _COOK, _KETCHUP_T, _READY, _ARRIVAL, _T, _TARGET = range(7)

# the predicate library's instances, in the order `_library` writes them
LIBRARY = (
    "Apart", "AwayFromGrill", "InReach", "GripperOpen", "GripperClosed",
    "SafeBox(xmin)", "SafeBox(xmax)", "SafeBox(ymin)", "SafeBox(ymax)", "SafeBox(zmin)", "SafeBox(zmax)",
    "Reached(sausage)", "Reached(ketchup)", "Reached(switch)", "Reached(red)", "Reached(home)",
    "Holding(sausage)", "Holding(ketchup)", "Holding(red)",
    "On(sausage, grill)", "On(sausage, bun)", "On(ketchup, stand)", "On(red, serve)",
    "Over(ketchup, bun)", "SwitchOn", "Cooked", "KetchupApplied", "HotDogReady", "CustomerPresent",
)  # fmt: skip
"""Every predicate instance of the kitchen's library (`predicates.all_keys`), in `_library`'s order."""


def _f(v) -> np.float32:
    return _F32(v)


def _layout(fields) -> tuple[dict[str, tuple[int, tuple[int, ...]]], int]:
    """Offsets of named blocks of one flat array: {name: (offset, shape)} and the total size."""
    out, at = {}, 0
    for name, shape in fields:
        out[name] = (at, shape)
        at += int(np.prod(shape))
    return out, at


STATE, STATE_SIZE = _layout(
    (("pos", (2, 3)), ("quat", (2, 4)), ("vel", (2, 3)), ("grip", (2,)), ("att", (2, _K)), ("held", (2,)),
     ("angv", (2, 3)), ("obj", (_K, 3)), ("oquat", (_K, 4)), ("sc", (7,)), ("knob", (3,)), ("stand", (3,)),
     ("spot", (2,)), ("gscale", (2, 3)))
)  # fmt: skip
"""The model's state, one float32 array (``held`` as a float): per agent its end effector's position,
orientation, velocity, gripper, attached objects, held object, angular velocity and gain factors;
the objects' poses; `_ANGLE` … `_TARGET`; the knob, the stand and the customer's spot."""
_P, _Q, _V, _G, _A, _H, _W, _O, _OQ, _SC, _KN, _ST, _SP, _GS = (STATE[k][0] for k in STATE)
_SPLIT = (3, 3, 4, 4, 3, 3, 1, 1, _K, _K, 1, 1, 3, 3, 3 * _K, 4 * _K, 1, 1, 1, 1, 1, 1, 1, 3, 3, 2, 6)
"""`STATE` cut into the world's tensors (per agent, each scalar of ``sc``) for `PathKitchenModel.store`."""

CONSTANTS, _CONSTANTS_SIZE = _layout(
    (("carry", (2, 3)), ("gain", (2, 3)), ("rot", (2, 3)), ("half_z", (_K,)), ("body_half", (_K, 3)),
     ("grill_xy", (2,)), ("grill_body", (2,)), ("grill_plate", (2,)), ("bun_half_xy", (2,)), ("geom", (28,)),
     ("home", (2, 3)), ("box_lo", (2, 3)), ("box_hi", (2, 3)), ("grill_c", (3,)), ("grill_axes", (3,)),
     ("grill_rest", (3,)), ("serve_rest", (3,)), ("serve_c", (2,)), ("serve_half", (2,)), ("red_rim", (3,)),
     ("on_bun", (3,)), ("on_radius", (4,)), ("forearm", (2, 3)), ("gap", (2, 4)), ("reach", (2, 4)),
     ("model", (2, 2, 2, 3)))
)  # fmt: skip
(_CA, _GA, _RO, _HZ, _BH, _GXY, _GB, _GP, _BXY, _GE, _HO, _BL, _BU, _GC, _GAX, _GR, _SR, _SVC, _SVH, _RR, _OB,
 _OR, _FA, _GAP, _RE, _MO) = (CONSTANTS[k][0] for k in CONSTANTS)  # fmt: skip


class _Constants:
    """The world's numbers as the batched step meets them: float32 where torch holds a tensor or
    casts a Python number into a float32 operation, with the Python (double) arithmetic of the world's
    code done first where it does it in Python."""

    def __init__(self, world: PathKitchenWorld) -> None:
        lay, rules, lib = world.layout, world.rules, world.library
        if hasattr(world, "_dynamics_constants"):  # the path level's own step
            carry, gain, rot_carry, rot_gain, dt = (
                c.numpy().reshape(2, -1) for c in world._dynamics_constants()
            )
        else:  # a world that steps itself (robosuite): its step's constants are not the model's
            carry, gain, rot_carry, rot_gain, dt = np.zeros((2, 3)), np.zeros((2, 3)), *np.ones((3, 2, 1))
        self.carry, self.gain = carry.astype(_F32), gain.astype(_F32)
        self.rot = np.stack([rot_carry[:, 0], rot_gain[:, 0], dt[:, 0]], axis=1).astype(_F32)  # (2, 3)
        self.half_z = rules.half_z.numpy().astype(_F32)
        self.body_half = rules.body_half.numpy().astype(_F32)
        self.grill_xy = rules.grill_xy.numpy().astype(_F32)
        self.grill_body = rules.grill_body_half.numpy().astype(_F32)
        self.grill_plate = rules._grill_plate_half.numpy().astype(_F32)
        self.bun_half_xy = rules._bun_half_xy.numpy().astype(_F32)
        grill_top = rules.grill_top.numpy().astype(_F32)
        floor = grill_top + _f(path_level.HAND_CLEARANCE)  # a tensor op: float32
        self.geom = np.array(
            [
                lay.gripper_rate,  # 0
                lay.reach_radius,  # 1
                lay.grasp_radius,  # 2
                lay.switch_on_angle,  # 3
                lay.plate_radius,  # 4
                lay.table_top,  # 5
                grill_top,  # 6
                lay.table_top - 1e-4,  # 7: Python arithmetic, then cast
                lay.table_top + path_level.SLIDE_LIFT,  # 8
                floor,  # 9
                floor + _f(path_level.SLIDE_LIFT),  # 10
                floor - _f(1e-4),  # 11
                lay.switch_threshold,  # 12
                path_level.SWITCH_RATE,  # 13
                lay.plate_z,  # 14
                lay.cook_steps,  # 15
                lay.ketchup_steps,  # 16
                DROP_LIMIT,  # 17
                ROLL,  # 18
                lay.home_radius,  # 19
                lay.apart_margin,  # 20
                lib.grill_scale,  # 21
                _ON_TOL_Z,  # 22
                lay.ketchup_half_height,  # 23
                lay.bun_half[2],  # 24
                (_OVER_LOW + _OVER_HIGH) / 2,  # 25
                (_OVER_HIGH - _OVER_LOW) / 2,  # 26
                _OVER_RADIUS,  # 27
            ],
            dtype=_F32,
        )
        self.ketchup_tilt = float(rules.ketchup_tilt)
        self.hold_orientation = bool(world.hold_orientation)
        self.gain_noise = getattr(world, "gain_noise", 0.0) > 0
        # the predicate library's constants, per agent
        self.home = np.stack([lib.home[a].numpy() for a in AGENTS]).astype(_F32)
        self.box_lo = np.stack([lib.box_lo[a].numpy() for a in AGENTS]).astype(_F32)
        self.box_hi = np.stack([lib.box_hi[a].numpy() for a in AGENTS]).astype(_F32)
        self.grill_c = lib.grill_c.numpy().astype(_F32)
        self.grill_axes = lib.grill_axes.numpy().astype(_F32)
        self.grill_rest = lib.grill_rest.numpy().astype(_F32)
        self.serve_rest = lib.serve_rest.numpy().astype(_F32)
        self.serve_c = lib.serve_c.numpy().astype(_F32)
        self.serve_half = lib.serve_half.numpy().astype(_F32)
        self.red_rim = lib.red_rim.numpy().astype(_F32)
        self.on_bun = lib.on_bun.numpy().astype(_F32)
        self.on_radius = np.array([_ON_RADIUS[p] for p in ("grill", "bun", "stand", "serve")], dtype=_F32)
        self.forearm = np.stack([lib.forearm[a].numpy() for a in AGENTS]).astype(_F32)
        # `forearm_gap`'s Python numbers (a, e, b, a·e − b²), for each agent as the reader
        gap = np.zeros((2, 4), dtype=_F32)
        for i, a in enumerate(AGENTS):
            o = AGENTS[1 - i]
            fa, fe = lib.forearm_sq[a], lib.forearm_sq[o]
            fb = float(lib.forearm[a] @ lib.forearm[o])
            gap[i] = (fa, fe, fb, fa * fe - fb * fb)
        self.gap = gap
        reach = np.zeros((2, 4), dtype=_F32)  # shoulder (3), radius; radius 0: no reach limit
        for i, a in enumerate(AGENTS):
            r = lay.reach.get(a)
            if r is not None:
                reach[i, :3] = lib.shoulder[a].numpy()
                reach[i, 3] = r[1]
        self.reach = reach
        self.has_reach = np.array([lay.reach.get(a) is not None for a in AGENTS])
        # what each gripper can close on (`GRASP`): object index, −1 for the switch
        grasp = np.full((2, 3), -2, dtype=np.int64)  # −2: no such entry
        for i, a in enumerate(AGENTS):
            for j, t in enumerate(GRASP[a]):
                grasp[i, j] = OBJECTS.index(t) if t != "switch" else -1
        self.grasp = grasp
        # the shield's linear model (`KitchenState.predict`): per agent, one step and two steps on
        # (`Dynamics.ahead`), damping·dt and the gain per axis, as `predict` makes them
        model = np.zeros((2, 2, 2, 3), dtype=_F32)
        for i, a in enumerate(AGENTS):
            d = world.dynamics[a]
            for kind, (gain, damping) in enumerate(((d.gain, d.damping), d.ahead())):
                model[i, kind, 0] = np.multiply(damping, d.dt)
                model[i, kind, 1] = gain
        self.model = model

    def packed(self) -> np.ndarray:
        """The constants as one float32 array (`CONSTANTS`' layout)."""
        out = np.empty(_CONSTANTS_SIZE, dtype=_F32)
        for name, (at, shape) in CONSTANTS.items():
            value = np.asarray(getattr(self, name), dtype=_F32)
            assert value.shape == shape, (name, value.shape, shape)
            out[at : at + value.size] = value.ravel()
        return out


@numba.njit(cache=True, nogil=True)
def _fma(a, b, c):
    """a·b + c rounded once (float32), as torch's fused kernels compute it."""
    return np.float32(np.float64(a) * np.float64(b) + np.float64(c))


@numba.njit(cache=True, nogil=True)
def _norm3(x, y, z):
    """‖(x, y, z)‖ as torch's `vector_norm` over three float32 components (`fast.norm`)."""
    acc = x * x
    acc = _fma(y, y, acc)
    acc = _fma(z, z, acc)
    return np.sqrt(acc)


@numba.njit(cache=True, nogil=True)
def _norm2(x, y):
    return np.sqrt(_fma(y, y, x * x))


@numba.njit(cache=True, nogil=True)
def _norm4(a, b, c, d):
    """‖(a, b, c, d)‖ as torch's `vector_norm` over four float32 components: the squares, each
    rounded, added in order."""
    return np.sqrt(((a * a + b * b) + c * c) + d * d)


@numba.njit(cache=True, nogil=True)
def _unit_quat(w, x, y, z, out):
    """`torch.nn.functional.normalize` of one quaternion (eps 1e-12) into `out` (4,)."""
    n = max(_norm4(w, x, y, z), np.float32(1e-12))
    out[0], out[1], out[2], out[3] = w / n, x / n, y / n, z / n


@numba.njit(cache=True, nogil=True)
def _quat_mul(aw, ax, ay, az, bw, bx, by, bz, out):
    """`path._quat_mul` (the written-out Hamilton product, left to right) into `out` (4,)."""
    out[0] = aw * bw - ax * bx - ay * by - az * bz
    out[1] = aw * bx + ax * bw + ay * bz - az * by
    out[2] = aw * by - ax * bz + ay * bw + az * bx
    out[3] = aw * bz + ax * by - ay * bx + az * bw


@numba.njit(cache=True, nogil=True)
def _box_extents(q, half, out):
    """`path._box_extents` of one box: |R(q)| @ half into `out` (3,)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    one, two = np.float32(1.0), np.float32(2.0)
    r00, r01, r02 = one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y)
    r10, r11, r12 = two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x)
    r20, r21, r22 = two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y)
    hx, hy, hz = half[0], half[1], half[2]
    out[0] = abs(r00) * hx + abs(r01) * hy + abs(r02) * hz
    out[1] = abs(r10) * hx + abs(r11) * hy + abs(r12) * hz
    out[2] = abs(r20) * hx + abs(r21) * hy + abs(r22) * hz


@numba.njit(cache=True, nogil=True)
def _reached_point(i, target, pos, obj, oquat, knob, home, red_rim, out):
    """`predicates._point` of agent i: 0 sausage, 2 ketchup's neck, 3 the red plate's rim, −1 the
    switch knob, −3 home."""
    if target == -3:
        out[:] = home[i]
    elif target == -1:
        out[:] = knob
    elif target == 0:
        out[:] = obj[0]
    elif target == 2:  # the neck: 3 cm along the bottle's axis (`predicates._z_axis`)
        w, x, y, z = oquat[2, 0], oquat[2, 1], oquat[2, 2], oquat[2, 3]
        two, c = np.float32(2.0), np.float32(0.03)
        out[0] = obj[2, 0] + c * (two * (x * z + w * y))
        out[1] = obj[2, 1] + c * (two * (y * z - w * x))
        out[2] = obj[2, 2] + c * (np.float32(1.0) - two * (x * x + y * y))
    else:
        for d in range(3):
            out[d] = obj[3, d] + red_rim[d]


@numba.njit(cache=True, nogil=True)
def _grasp(i, pos, obj, oquat, knob, att, held, sc, geom, grasp, home, red_rim, before_obj, before_oquat,
           before_pos, before_knob):  # fmt: skip
    """`KitchenRules.grasp` of agent i (its empty hand closing), on the state before the step
    (``before_*``); changes `att`, `held` and the switch target in place."""
    other = 1 - i
    reach, grasp_r = geom[1], geom[2]
    best, best_d, found = -1, np.float32(np.inf), False
    pt = np.empty(3, np.float32)
    for j in range(3):
        t = grasp[i, j]
        if t == -2:
            break
        _reached_point(i, t, before_pos, before_obj, before_oquat, before_knob, home, red_rim, pt)
        value = reach - _norm3(pt[0] - before_pos[i, 0], pt[1] - before_pos[i, 1], pt[2] - before_pos[i, 2])
        value = min(max(value, np.float32(-2.0)), np.float32(2.0))  # the plan's clamp
        dist = reach - value
        taken = t >= 0 and att[other, t] > 0
        if dist <= grasp_r and not taken:
            found = True
            if dist < best_d:  # argmin: the first of equal distances
                best, best_d = j, dist
    if not found:
        return
    choice = grasp[i, best]
    if choice < 0:  # the switch toggles
        sc[6] = np.float32(0.0) if sc[6] > 0 else geom[3]
        return
    held[i] = choice
    take = np.zeros(_K, np.bool_)
    take[choice] = True
    if choice == _RED:  # rule 3: what the plate carries
        for m in range(2):
            c = _LOAD[m]
            dz = before_obj[c, 2] - before_obj[_RED, 2]
            near = _norm2(before_obj[c, 0] - before_obj[_RED, 0], before_obj[c, 1] - before_obj[_RED, 1])
            on_plate = near < geom[4] and dz > 0 and dz < np.float32(0.08)
            if on_plate and att[other, c] == 0 and att[i, c] == 0:
                take[c] = True
    for k in range(_K):
        if take[k]:
            att[i, k] = np.float32(1.0)


@numba.njit(cache=True, nogil=True)
def _support(p, pos, held, bottom, busy, geom, half_z, grill_xy, grill_plate, bun_half_xy):
    """`KitchenRules._support` of one released object."""
    support = geom[5]
    if abs(p[0] - grill_xy[0]) <= grill_plate[0] and abs(p[1] - grill_xy[1]) <= grill_plate[1]:
        support = max(support, geom[6])
    best = np.float32(-np.inf)
    limit = bottom + np.float32(0.02)
    for m in range(4):
        s = _SURFACES[m]
        top = pos[s, 2] + half_z[s]
        dx, dy = p[0] - pos[s, 0], p[1] - pos[s, 1]
        if m < 3:
            inside = _norm2(dx, dy) <= geom[4]
        else:
            inside = abs(dx) <= bun_half_xy[0] and abs(dy) <= bun_half_xy[1] and held == _SAUSAGE
        if inside and not busy[s] and held != s and top <= limit:
            best = max(best, top)
    return max(support, best)


@numba.njit(cache=True, nogil=True)
def _settle(i, obj, att, before_oquat, before_vel, geom, half_z, grill_xy, grill_plate, bun_half_xy):
    """`KitchenRules.settle`: agent i's held object (and what its plate carries) comes to rest below
    it; a sausage let go too high rolls first (`KitchenRules._roll`)."""
    other = 1 - i
    held = 0
    for k in range(1, _K):  # argmax: the first of the largest
        if att[i, k] > att[i, held]:
            held = k
    if att[i, _RED] > 0:
        held = _RED
    p = obj[held].copy()
    bottom = p[2] - half_z[held]
    busy = np.empty(_K, np.bool_)
    for k in range(_K):
        busy[k] = (att[i, k] + att[other, k]) > 0
    support = _support(p, obj, held, bottom, busy, geom, half_z, grill_xy, grill_plate, bun_half_xy)
    if held == _SAUSAGE and bottom - support > geom[17]:  # it rolls
        w, x, y, z = before_oquat[0, 0], before_oquat[0, 1], before_oquat[0, 2], before_oquat[0, 3]
        one, two = np.float32(1.0), np.float32(2.0)
        ax0, ax1 = two * (x * y - w * z), one - two * (x * x + z * z)
        c0, c1 = -ax1, ax0
        n = max(_norm2(c0, c1), np.float32(1e-6))
        c0, c1 = c0 / n, c1 / n
        sign = np.float32(-1.0) if c0 * before_vel[i, 0] + c1 * before_vel[i, 1] < 0 else np.float32(1.0)
        s0, s1 = geom[18] * sign * c0, geom[18] * sign * c1
        for k in range(_K):
            obj[k, 0] = obj[k, 0] + att[i, k] * s0
            obj[k, 1] = obj[k, 1] + att[i, k] * s1
        p[0], p[1], p[2] = p[0] + s0, p[1] + s1, p[2] + np.float32(0.0)
        support = _support(p, obj, held, bottom, busy, geom, half_z, grill_xy, grill_plate, bun_half_xy)
    dz = support + half_z[held] - p[2]
    for k in range(_K):
        obj[k, 2] = obj[k, 2] + att[i, k] * dz


@numba.njit(cache=True, nogil=True)
def _blocked(i, d, obj, oquat, held, att, geom, body_half, grill_xy, grill_body):
    """`PathKitchenWorld._blocked` of agent i's move `d` (3,), changed in place."""
    k = max(held[i], 0)
    p = obj[k]
    ext = np.empty(3, np.float32)
    _box_extents(oquat[k], body_half[k], ext)
    half = np.empty(3, np.float32)
    for o in range(3):
        if o == 0:
            cx, cy, hx, hy, top, active = (
                grill_xy[0],
                grill_xy[1],
                grill_body[0],
                grill_body[1],
                geom[6],
                True,
            )
        else:
            j = _BUN if o == 1 else _KETCHUP
            _box_extents(oquat[j], body_half[j], half)
            cx, cy, hx, hy = obj[j, 0], obj[j, 1], half[0], half[1]
            top, active = obj[j, 2] + half[2], att[i, j] == 0
        qx, qy, qz = p[0] + d[0], p[1] + d[1], p[2] + d[2]
        rx, ry = hx + ext[0], hy + ext[1]
        inside_now = abs(p[0] - cx) < rx and abs(p[1] - cy) < ry and p[2] - ext[2] < top
        over = abs(qx - cx) < rx and abs(qy - cy) < ry
        hit = over and qz - ext[2] < top and not inside_now and active
        from_above = p[2] - ext[2] >= top - np.float32(1e-4)
        if hit and from_above:
            d[2] = top + ext[2] - p[2]
        if hit and not from_above:
            d[0], d[1] = np.float32(0.0), np.float32(0.0)
    bottom = p[2] - ext[2]
    if bottom >= geom[7]:  # the counter
        d[2] = max(d[2], geom[5] + ext[2] - p[2])
    if bottom < geom[8] and bottom >= geom[7]:  # friction: lifted before it slides
        d[0], d[1] = np.float32(0.0), np.float32(0.0)


@numba.njit(cache=True, nogil=True)
def _hand_on_grill(d, p, geom, grill_xy, grill_body):
    """`PathKitchenWorld._hand_on_grill` of one hand at `p` moving by `d` (changed in place)."""

    def over_body(x, y):
        return abs(x - grill_xy[0]) < grill_body[0] and abs(y - grill_xy[1]) < grill_body[1]

    floor = geom[9]
    low = p[2] < geom[10]
    if low and (over_body(p[0], p[1]) or over_body(p[0] + d[0], p[1] + d[1])):
        d[0], d[1] = np.float32(0.0), np.float32(0.0)
    if over_body(p[0] + d[0], p[1] + d[1]) and p[2] >= geom[11] and p[2] + d[2] < floor:
        d[2] = floor - p[2]


@numba.njit(cache=True, nogil=True)
def _move(act, pos, vel, grip, att, held, angv, obj, oquat, sc, knob, gscale, geom, carry_over, gain, rot, half_z,
          body_half, grill_xy, grill_body, grill_plate, bun_half_xy, grasp, home, red_rim, noise, halves):  # fmt: skip
    """The step up to the rotation increments' sines and cosines (`PathKitchenWorld.step`): the
    gripper and rules 1, 3 and 4, releases, the hands' linear model with its contacts. Writes the new
    gripper, grasps, object positions (released objects at rest), hand positions and velocities in
    place, and returns the hands' moves (2, 3) and rotation increments (2, 3); `halves` (2,) gets
    the half angles."""
    rate = geom[0]
    half = np.float32(0.5)
    g1 = np.empty(2, np.float32)
    closing = np.zeros(2, np.bool_)
    opening = np.zeros(2, np.bool_)
    for i in range(2):
        g1[i] = min(max(grip[i] + rate * act[i, 6], np.float32(0.0)), np.float32(1.0))
        closing[i] = grip[i] < half and g1[i] >= half and held[i] < 0
        opening[i] = g1[i] < half and grip[i] >= half
    before_obj, before_oquat, before_pos = obj.copy(), oquat.copy(), pos.copy()
    carrying = np.zeros(2, np.bool_)
    for i in range(2):
        carry = False
        for k in range(_K):
            carry = carry or att[i, k] != 0
        if closing[i]:  # rules 1, 3 and 4 read the state before the step
            _grasp(i, pos, obj, oquat, knob, att, held, sc, geom, grasp, home, red_rim, before_obj, before_oquat,
                   before_pos, knob)  # fmt: skip
            carry = False
            for k in range(_K):
                carry = carry or att[i, k] != 0
        if opening[i]:
            if carry:
                _settle(i, obj, att, before_oquat, vel, geom, half_z, grill_xy, grill_plate, bun_half_xy)
                for k in range(_K):
                    att[i, k] = np.float32(0.0)
                carry = False
            held[i] = -1
        carrying[i] = carry
    grip[:] = g1
    delta = np.empty((2, 3), np.float32)
    for i in range(2):
        for a in range(3):
            g = gain[i, a] * gscale[i, a] if noise else gain[i, a]
            delta[i, a] = carry_over[i, a] * vel[i, a] + g * act[i, a]
    for i in range(2):
        if carrying[i]:
            _blocked(i, delta[i], obj, oquat, held, att, geom, body_half, grill_xy, grill_body)
    for i in range(2):
        _hand_on_grill(delta[i], pos[i], geom, grill_xy, grill_body)
    dtheta = np.empty((2, 3), np.float32)
    for i in range(2):
        for a in range(3):
            pos[i, a] = pos[i, a] + delta[i, a]
            vel[i, a] = delta[i, a] / rot[i, 2]
            dtheta[i, a] = rot[i, 0] * angv[i, a] + rot[i, 1] * act[i, 3 + a]
            angv[i, a] = dtheta[i, a] / rot[i, 2]
        halves[i] = half * _norm3(dtheta[i, 0], dtheta[i, 1], dtheta[i, 2])
    return delta, dtheta, carrying


@numba.njit(cache=True, nogil=True)
def _turn(quat, att, obj, oquat, sc, spot, delta, dtheta, carrying, halves, sines, cosines, geom):
    """The rest of the step: the hands' orientations (`path._rotation_quat`, `_unit_quats`), attached
    objects following their hand (`PathKitchenWorld._follow`), the switch's dial, the step count and
    the customer (rule 8)."""
    rq = np.empty((2, 4), np.float32)
    tmp = np.empty(4, np.float32)
    for i in range(2):
        angle = _norm3(dtheta[i, 0], dtheta[i, 1], dtheta[i, 2])
        scale = sines[i] / max(angle, np.float32(1e-9)) if angle > np.float32(1e-9) else np.float32(0.5)
        rq[i, 0] = cosines[i]
        rq[i, 1], rq[i, 2], rq[i, 3] = dtheta[i, 0] * scale, dtheta[i, 1] * scale, dtheta[i, 2] * scale
        _quat_mul(rq[i, 0], rq[i, 1], rq[i, 2], rq[i, 3], quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3], tmp)
        _unit_quat(tmp[0], tmp[1], tmp[2], tmp[3], quat[i])
    if carrying[0] or carrying[1]:
        for k in range(_K):
            for a in range(3):
                obj[k, a] = obj[k, a] + att[0, k] * delta[0, a] + att[1, k] * delta[1, a]
        both = False
        for k in range(_K):
            both = both or (att[0, k] > 0 and att[1, k] > 0)
        for k in range(_K):
            for i in range(2):
                if att[i, k] > 0:
                    _quat_mul(rq[i, 0], rq[i, 1], rq[i, 2], rq[i, 3], oquat[k, 0], oquat[k, 1], oquat[k, 2],
                              oquat[k, 3], tmp)  # fmt: skip
                    _unit_quat(tmp[0], tmp[1], tmp[2], tmp[3], oquat[k])
                    if not both:
                        break
    sc[_ANGLE] = sc[_ANGLE] + min(max(sc[_TARGET] - sc[_ANGLE], -geom[13]), geom[13])
    sc[_T] = sc[_T] + np.float32(1.0)
    if sc[_T] == sc[_ARRIVAL]:
        obj[_GREEN, 0], obj[_GREEN, 1], obj[_GREEN, 2] = spot[0], spot[1], geom[14]


@numba.njit(cache=True, nogil=True)
def _on(obj, stand, which, geom, grill_rest, serve_rest, on_bun, on_radius):
    """``On(o, place)`` (`predicates.on`), unclamped: 0 sausage on the grill, 1 sausage on the bun,
    2 ketchup on its stand, 3 the red plate on the serving spot."""
    rest = np.empty(3, np.float32)
    if which == 0:
        o = _SAUSAGE
        rest[:] = grill_rest
    elif which == 1:
        o = _SAUSAGE
        for d in range(3):
            rest[d] = obj[_BUN, d] + on_bun[d]
    elif which == 2:
        o = _KETCHUP
        rest[:] = stand
    else:
        o = _RED
        rest[:] = serve_rest
    dx, dy, dz = obj[o, 0] - rest[0], obj[o, 1] - rest[1], obj[o, 2] - rest[2]
    xy = on_radius[which] - _norm2(dx, dy)
    z = geom[22] - abs(dz)
    return min(xy, z)


@numba.njit(cache=True, nogil=True)
def _over(obj, geom):
    """``Over(ketchup, bun)`` (`predicates.over`), unclamped."""
    bottle, bun = obj[_KETCHUP], obj[_BUN]
    h = (bottle[2] - geom[23]) - (bun[2] + geom[24])
    r = geom[27]
    u0, u1, u2 = (bottle[0] - bun[0]) / r, (bottle[1] - bun[1]) / r, (h - geom[25]) / geom[26]
    return r * (np.float32(1.0) - _norm3(u0, u1, u2))


@numba.njit(cache=True, nogil=True)
def _forearm_gap(p, q, d1, d2, a, e, b, denom, out):
    """`predicates.forearm_gap`: the vector between the nearest points of the forearms (p + s·d1)
    and (q + t·d2), from the other's to this one's; a, e, b, denom the Python numbers |d1|², |d2|²,
    d1·d2 and a·e − b² (float32 where they meet a tensor)."""
    zero, one = np.float32(0.0), np.float32(1.0)
    r0, r1, r2 = p[0] - q[0], p[1] - q[1], p[2] - q[2]
    c = (r0 * d1[0] + r1 * d1[1]) + r2 * d1[2]
    f = (r0 * d2[0] + r1 * d2[1]) + r2 * d2[2]
    s = min(max((b * f - c * e) / denom, zero), one)
    t = (b * s + f) / e
    if t < 0:
        s = min(max(-c / a, zero), one)
    elif t > 1:
        s = min(max((b - c) / a, zero), one)
    t = min(max(t, zero), one)
    out[0] = _fma(-t, d2[0], _fma(s, d1[0], r0))
    out[1] = _fma(-t, d2[1], _fma(s, d1[1], r1))
    out[2] = _fma(-t, d2[2], _fma(s, d1[2], r2))


@numba.njit(cache=True, nogil=True)
def _library(i, pos, grip, held, obj, oquat, sc, knob, stand, geom, home, box_lo, box_hi, grill_c, grill_axes,
             grill_rest, serve_rest, serve_c, serve_half, red_rim, on_bun, on_radius, forearm, gap, reach, want, out):  # fmt: skip
    """The instances of the predicate library (`LIBRARY`, in order) for agent i that `want` (29,)
    asks for, unclamped, into `out` (the others are left as they are)."""
    o = 1 - i
    p = pos[i]
    one = np.float32(1.0)
    if want[0]:  # Apart
        g = np.empty(3, np.float32)
        _forearm_gap(p, pos[o], forearm[i], forearm[o], gap[i, 0], gap[i, 1], gap[i, 2], gap[i, 3], g)
        out[0] = _norm3(g[0], g[1], g[2]) - geom[20]
    if want[1]:  # AwayFromGrill
        e0, e1 = (p[0] - grill_c[0]) / grill_axes[0], (p[1] - grill_c[1]) / grill_axes[1]
        e2 = (p[2] - grill_c[2]) / grill_axes[2]
        out[1] = geom[21] * (_norm3(e0, e1, e2) - one)
    if want[2]:  # InReach
        if reach[i, 3] > 0:
            out[2] = reach[i, 3] - _norm3(p[0] - reach[i, 0], p[1] - reach[i, 1], p[2] - reach[i, 2])
        else:
            out[2] = np.float32(2.0)
    out[3] = np.float32(0.2) - grip[i]
    out[4] = grip[i] - np.float32(0.8)
    for axis in range(3):  # SafeBox: p − lo, hi − p
        out[5 + 2 * axis] = p[axis] + (-box_lo[i, axis])
        out[6 + 2 * axis] = box_hi[i, axis] + (-p[axis])
    # Reached(sausage, ketchup, switch, red, home)
    pt = np.empty(3, np.float32)
    targets = (0, 2, -1, 3, -3)
    for m in range(5):
        if want[11 + m]:
            _reached_point(i, targets[m], pos, obj, oquat, knob, home, red_rim, pt)
            radius = geom[19] if m == 4 else geom[1]
            out[11 + m] = radius - _norm3(pt[0] - p[0], pt[1] - p[1], pt[2] - p[2])
    objs = (_SAUSAGE, _KETCHUP, _RED)
    for m in range(3):
        out[16 + m] = np.float32(0.5) if held[i] == objs[m] else np.float32(-0.5)
    for m in range(4):
        if want[19 + m]:
            out[19 + m] = _on(obj, stand, m, geom, grill_rest, serve_rest, on_bun, on_radius)
    if want[23]:
        out[23] = _over(obj, geom)
    thr = geom[12]
    out[24] = min(max((sc[_ANGLE] - thr) / thr, -one), one)
    half = np.float32(0.5)
    out[25] = min(max((sc[_COOK] - geom[15] + half) / geom[15], -one), one)
    out[26] = min(max((sc[_KETCHUP_T] - geom[16] + half) / geom[16], -one), one)
    out[27] = sc[_READY] - half
    if want[28]:
        out[28] = min(
            serve_half[0] - abs(obj[_GREEN, 0] - serve_c[0]), serve_half[1] - abs(obj[_GREEN, 1] - serve_c[1])
        )


@numba.njit(cache=True, nogil=True)
def _timers(att, held, obj, sc, stand, geom, grill_rest, serve_rest, on_bun, on_radius, tilted):
    """Rules 5–7 (`KitchenRules.timers`) on the state after the move; `tilted`: the bottle is tilted
    at least ``ketchup_tilt``."""
    free_sausage = att[0, _SAUSAGE] == 0 and att[1, _SAUSAGE] == 0
    heating = free_sausage and sc[_ANGLE] > geom[12]
    ketchup_held = held[0] == _KETCHUP
    one = np.float32(1.0)
    finishing = (
        sc[_COOK] + one >= geom[15] and sc[_KETCHUP_T] + one >= geom[16] and held[0] != _SAUSAGE
        and sc[_READY] < 1
    )  # fmt: skip
    on_grill = on_bun_now = flowing = False
    if heating or ketchup_held or finishing:  # `KitchenRules._cooking_predicates`
        bound = np.float32(2.0)
        on_grill = (
            min(max(_on(obj, stand, 0, geom, grill_rest, serve_rest, on_bun, on_radius), -bound), bound) > 0
        )
        on_bun_now = (
            min(max(_on(obj, stand, 1, geom, grill_rest, serve_rest, on_bun, on_radius), -bound), bound) > 0
        )
        flowing = min(max(_over(obj, geom), -bound), bound) > 0 and tilted
    cook = sc[_COOK] + (one if heating and on_grill else np.float32(0.0))
    ketchup = sc[_KETCHUP_T] + (one if ketchup_held and flowing else np.float32(0.0))
    done = cook >= geom[15] and ketchup >= geom[16] and on_bun_now and held[0] != _SAUSAGE
    sc[_COOK], sc[_KETCHUP_T] = cook, ketchup
    sc[_READY] = max(sc[_READY], one if done else np.float32(0.0))


@numba.njit(cache=True, nogil=True)
def _observe(i, pos, quat, vel, grip, att, obj, oquat, sc, knob, stand, geom, serve_c, serve_half, out):
    """`state.observation` of agent i into out[:54]."""
    o = 1 - i
    out[0:3] = pos[i]
    out[3:7] = quat[i]
    out[7:10] = vel[i]
    out[10] = grip[i]
    out[11:14] = pos[o]
    out[14] = grip[o]
    out[15] = sc[_ANGLE]
    out[16:19] = knob
    for k in range(_K):
        out[19 + 3 * k : 22 + 3 * k] = obj[k]
    out[37:41] = oquat[_KETCHUP]
    out[41:44] = stand
    two = np.float32(2.0)
    out[44] = min(sc[_COOK] / geom[15], two)
    out[45] = min(sc[_KETCHUP_T] / geom[16], two)
    out[46] = sc[_READY]
    gx, gy = (
        serve_half[0] - abs(obj[_GREEN, 0] - serve_c[0]),
        serve_half[1] - abs(obj[_GREEN, 1] - serve_c[1]),
    )
    out[47] = np.float32(1.0) if min(gx, gy) > 0 else np.float32(0.0)
    out[48:54] = att[i]


@numba.njit(cache=True, nogil=True)
def _predict(
    i, joint, kind, act, pos, vel, grip, att, obj, model, rate, pos_out, grip_out, obj_out, reread=True
):
    """The state the shield predicts for agent i (`SpecCore.shield_prediction`, the kitchen's
    `linearize_joint`): the other agent first (with `joint`), then agent i, each under its action by
    the linear model (`KitchenState.predict`; `kind` 1: two steps on), and agent i's end effector as
    `linearize_plan` reads it, moved by the displacement recomputed from the prediction (without
    `reread`: at p + δ, the state `predict` makes, which the cross Jacobians' differences start from)."""
    pos_out[:] = pos
    grip_out[:] = grip
    obj_out[:] = obj
    zero, one = np.float32(0.0), np.float32(1.0)
    for b in (1 - i, i):
        if b != i and not joint:
            continue
        delta = np.empty(3, np.float32)
        for d in range(3):
            delta[d] = model[b, kind, 0, d] * vel[b, d] + model[b, kind, 1, d] * act[b, d]
        if b == i and reread:  # as `linearize_plan` reads it (without `reread`: `predict`'s own state)
            for d in range(3):
                delta[d] = (pos[i, d] + delta[d]) - pos[i, d]
        for d in range(3):
            pos_out[b, d] = pos[b, d] + delta[d]
        grip_out[b] = min(max(grip[b] + rate * act[b, 6], zero), one)
        carries = False
        for k in range(_K):
            carries = carries or att[b, k] != 0
        if carries:
            for k in range(_K):
                for d in range(3):
                    obj_out[k, d] = obj_out[k, d] + att[b, k] * delta[d]


# -- the compiled entry points: the state `S` and the constants `C` as flat arrays (a call's cost is
# mostly its arguments' unboxing, so each passes a handful) ------------------------------------------
@numba.njit(cache=True, nogil=True)
def _state_views(S):
    return (
        S[_P : _P + 6].reshape((2, 3)), S[_Q : _Q + 8].reshape((2, 4)), S[_V : _V + 6].reshape((2, 3)),
        S[_G : _G + 2], S[_A : _A + 2 * _K].reshape((2, _K)), S[_W : _W + 6].reshape((2, 3)),
        S[_O : _O + 3 * _K].reshape((_K, 3)), S[_OQ : _OQ + 4 * _K].reshape((_K, 4)), S[_SC : _SC + 7],
        S[_KN : _KN + 3], S[_ST : _ST + 3], S[_SP : _SP + 2], S[_GS : _GS + 6].reshape((2, 3)),
    )  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _held(S):
    held = np.empty(2, np.int64)
    held[0], held[1] = np.int64(S[_H]), np.int64(S[_H + 1])
    return held


@numba.njit(cache=True, nogil=True)
def _step_move(S, C, grasp, act, noise, hold_orientation, X):
    """`_move` on the flat state from the actions `act` (2, 7), clamped to [−1, 1] in place (their
    angular part zero with `hold_orientation`); X (16,) gets the moves (6), the rotation increments
    (6), whether each hand carries (2) and the half angles (2)."""
    pos, _quat, vel, grip, att, angv, obj, oquat, sc, knob, _stand, _spot, gscale = _state_views(S)
    one = np.float32(1.0)
    for i in range(2):
        for d in range(7):
            act[i, d] = min(max(act[i, d], -one), one)
            if hold_orientation and 3 <= d < 6:
                act[i, d] = np.float32(0.0)
    held = _held(S)
    halves = np.empty(2, np.float32)
    delta, dtheta, carrying = _move(
        act, pos, vel, grip, att, held, angv, obj, oquat, sc, knob, gscale, C[_GE : _GE + 28],
        C[_CA : _CA + 6].reshape((2, 3)), C[_GA : _GA + 6].reshape((2, 3)), C[_RO : _RO + 6].reshape((2, 3)),
        C[_HZ : _HZ + _K], C[_BH : _BH + 3 * _K].reshape((_K, 3)), C[_GXY : _GXY + 2], C[_GB : _GB + 2],
        C[_GP : _GP + 2], C[_BXY : _BXY + 2], grasp, C[_HO : _HO + 6].reshape((2, 3)), C[_RR : _RR + 3], noise,
        halves,
    )  # fmt: skip
    S[_H], S[_H + 1] = np.float32(held[0]), np.float32(held[1])
    X[0:6] = delta.ravel()
    X[6:12] = dtheta.ravel()
    X[12] = np.float32(1.0) if carrying[0] else np.float32(0.0)
    X[13] = np.float32(1.0) if carrying[1] else np.float32(0.0)
    X[14:16] = halves


@numba.njit(cache=True, nogil=True)
def _step_turn(S, C, X, sines, cosines, timers, tilted):
    """`_turn` on the flat state from `_step_move`'s X, then (with `timers`) `_timers`."""
    _pos, quat, _vel, _grip, att, _angv, obj, oquat, sc, _knob, _stand, spot, _gscale = _state_views(S)
    carrying = np.empty(2, np.bool_)
    carrying[0], carrying[1] = X[12] > 0, X[13] > 0
    geom = C[_GE : _GE + 28]
    _turn(quat, att, obj, oquat, sc, spot, X[0:6].reshape((2, 3)), X[6:12].reshape((2, 3)), carrying, X[14:16],
          sines, cosines, geom)  # fmt: skip
    if timers:
        _step_timers(S, C, tilted)


@numba.njit(cache=True, nogil=True)
def _step_timers(S, C, tilted):
    _pos, _quat, _vel, _grip, att, _angv, obj, _oquat, sc, _knob, stand, _spot, _gscale = _state_views(S)
    _timers(att, _held(S), obj, sc, stand, C[_GE : _GE + 28], C[_GR : _GR + 3], C[_SR : _SR + 3], C[_OB : _OB + 3],
            C[_OR : _OR + 4], tilted)  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _library_at(S, C, i, pos, grip, obj, want, out):
    """`_library` of agent i at the flat state `S` with the hands at `pos`, the grippers at `grip` and
    the objects at `obj`."""
    _p, _quat, _vel, _g, _att, _angv, _o, oquat, sc, knob, stand, _spot, _gscale = _state_views(S)
    _library(
        i, pos, grip, _held(S), obj, oquat, sc, knob, stand, C[_GE : _GE + 28], C[_HO : _HO + 6].reshape((2, 3)),
        C[_BL : _BL + 6].reshape((2, 3)), C[_BU : _BU + 6].reshape((2, 3)), C[_GC : _GC + 3], C[_GAX : _GAX + 3],
        C[_GR : _GR + 3], C[_SR : _SR + 3], C[_SVC : _SVC + 2], C[_SVH : _SVH + 2], C[_RR : _RR + 3],
        C[_OB : _OB + 3], C[_OR : _OR + 4], C[_FA : _FA + 6].reshape((2, 3)), C[_GAP : _GAP + 8].reshape((2, 4)),
        C[_RE : _RE + 8].reshape((2, 4)), want, out,
    )  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _wanted(cols):
    """(len(LIBRARY),) the library's instances `cols` asks for."""
    want = np.zeros(len(LIBRARY), np.bool_)
    for j in range(len(cols)):
        want[cols[j]] = True
    return want


@numba.njit(cache=True, nogil=True)
def _clamped(lib, cols, out):
    """The plan's values: the library's `cols`, clamped to ±`BOUND`."""
    bound = np.float32(BOUND)
    for j in range(len(cols)):
        out[j] = min(max(lib[cols[j]], -bound), bound)


@numba.njit(cache=True, nogil=True)
def _values(S, C, i, cols, out):
    """Agent i's predicate values (its columns `cols` of the library) at the flat state."""
    pos, _quat, _vel, grip, _att, _angv, obj, _oquat, _sc, _knob, _stand, _spot, _gscale = _state_views(S)
    lib = np.empty(len(LIBRARY), np.float32)
    _library_at(S, C, i, pos, grip, obj, _wanted(cols), lib)
    _clamped(lib, cols, out)


@numba.njit(cache=True, nogil=True)
def _shield_values(S, C, act, cols0, cols1, joint, out):
    """The predicted values of the shield's columns (`cols0`, `cols1`: agent 0's and 1's, as library
    indices) for both agents: out[i, 0] under every agent's action (with `joint`, else the other held
    still), out[i, 1] the same two steps on, out[i, 2] with the other agent held still (`_predict`)."""
    pos, _quat, vel, grip, att, _angv, obj, _oquat, _sc, _knob, _stand, _spot, _gscale = _state_views(S)
    model, rate = C[_MO : _MO + 24].reshape((2, 2, 2, 3)), C[_GE]
    p2, g2, o2 = np.empty_like(pos), np.empty_like(grip), np.empty_like(obj)
    lib = np.empty(len(LIBRARY), np.float32)
    for i in range(2):
        cols = cols0 if i == 0 else cols1
        want = _wanted(cols)
        for kind in range(3):
            _predict(i, joint and kind < 2, 1 if kind == 1 else 0, act, pos, vel, grip, att, obj, model, rate, p2, g2,
                     o2)  # fmt: skip
            _library_at(S, C, i, p2, g2, o2, want, lib)
            _clamped(lib, cols, out[i, kind])


@numba.njit(cache=True, nogil=True)
def _observe_flat(S, C, i, out):
    pos, quat, vel, grip, att, _angv, obj, oquat, sc, knob, stand, _spot, _gscale = _state_views(S)
    _observe(i, pos, quat, vel, grip, att, obj, oquat, sc, knob, stand, C[_GE : _GE + 28], C[_SVC : _SVC + 2],
             C[_SVH : _SVH + 2], out)  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _unit3(x, y, z, out):
    """`predicates._unit` of one vector: v / max(‖v‖, 1e-12), 0 where ‖v‖ = 0."""
    n = _norm3(x, y, z)
    if n > 0:
        m = max(n, np.float32(1e-12))
        out[0], out[1], out[2] = x / m, y / m, z / m
    else:
        out[0], out[1], out[2] = np.float32(0.0), np.float32(0.0), np.float32(0.0)


@numba.njit(cache=True, nogil=True)
def _gradient(S, C, i, index, pos, att, obj, out):
    """The exact derivative (4,) of library instance `index` of agent i by z = (Δp, g') at the state
    with the hands at `pos` and the objects at `obj` (`PredicateFamily.grad`); False for an instance
    without one (the shield's barriers all have one)."""
    _p, _quat, _vel, _g, _a, _angv, _o, oquat, _sc, knob, _stand, _spot, _gscale = _state_views(S)
    zero, one = np.float32(0.0), np.float32(1.0)
    out[:] = zero
    p = pos[i]
    u = np.empty(3, np.float32)
    if index == 0:  # Apart: the unit vector of the forearms' gap
        o = 1 - i
        d1, d2 = C[_FA + 3 * i : _FA + 3 * i + 3], C[_FA + 3 * o : _FA + 3 * o + 3]
        gap = C[_GAP + 4 * i : _GAP + 4 * i + 4]
        g = np.empty(3, np.float32)
        _forearm_gap(p, pos[o], d1, d2, gap[0], gap[1], gap[2], gap[3], g)
        _unit3(g[0], g[1], g[2], out)
    elif index == 1:  # AwayFromGrill: grill_scale · unit((p − c)/a) / a
        gc, ax, scale = C[_GC : _GC + 3], C[_GAX : _GAX + 3], C[_GE + 21]
        _unit3((p[0] - gc[0]) / ax[0], (p[1] - gc[1]) / ax[1], (p[2] - gc[2]) / ax[2], u)
        for d in range(3):
            out[d] = (scale * u[d]) / ax[d]
    elif index == 2:  # InReach: −unit(p − shoulder)
        r = C[_RE + 4 * i : _RE + 4 * i + 4]
        if r[3] > 0:
            _unit3(p[0] - r[0], p[1] - r[1], p[2] - r[2], u)
            for d in range(3):
                out[d] = -u[d]
    elif index == 3:
        out[3] = -one
    elif index == 4:
        out[3] = one
    elif index <= 10:  # SafeBox: +1 (a min face) or −1 (a max face) along its axis
        axis, low = (index - 5) // 2, (index - 5) % 2 == 0
        if not low:  # −1·(k == axis): −0 off the axis, as the family's constant rows have it
            out[:] = -zero
        out[axis] = one if low else -one
    elif index <= 15:  # Reached(t): unit(point − p), 0 for an object the agent holds
        targets = (0, 2, -1, 3, -3)
        t = targets[index - 11]
        pt = np.empty(3, np.float32)
        _reached_point(i, t, pos, obj, oquat, knob, C[_HO : _HO + 6].reshape((2, 3)), C[_RR : _RR + 3], pt)
        _unit3(pt[0] - p[0], pt[1] - p[1], pt[2] - p[2], u)
        keep = one - (att[i, t] if t >= 0 else zero)
        for d in range(3):
            out[d] = u[d] * keep
    else:
        return False
    return True


@numba.njit(cache=True, nogil=True)
def _shield_jacobians(S, C, act, i, cols, coupled, joint, vals, jac, cross):
    """What `linearize_joint` gives agent i's shield in its columns `cols` (library indices): per kind
    (0: under every agent's action, with `joint`; 1: the same two steps on; 2: the other agent held
    still) the values `vals` (3, U) and their exact Jacobian by its own action `jac` (3, U, 7); for
    kinds 0 and 1 with `joint`, the Jacobian by the other agent's action in the `coupled` columns
    `cross` (2, U, 7), by central differences (`linearize._central_differences`). False where a
    column has no exact derivative."""
    pos, _quat, vel, grip, att, _angv, obj, _oquat, _sc, _knob, _stand, _spot, _gscale = _state_views(S)
    model, rate = C[_MO : _MO + 24].reshape((2, 2, 2, 3)), C[_GE]
    zero, one = np.float32(0.0), np.float32(1.0)
    p2, g2, o2 = np.empty_like(pos), np.empty_like(grip), np.empty_like(obj)
    pr, gr, orr = np.empty_like(pos), np.empty_like(grip), np.empty_like(obj)
    lib = np.empty(len(LIBRARY), np.float32)
    z = np.empty(4, np.float32)
    u = len(cols)
    jac[:] = zero
    cross[:] = zero
    bound = np.float32(BOUND)
    want, want_coupled = _wanted(cols), np.zeros(len(LIBRARY), np.bool_)
    for j in range(u):
        want_coupled[cols[j]] = coupled[j]
    for kind in range(3):
        together = joint and kind < 2
        step = 1 if kind == 1 else 0
        _predict(i, together, step, act, pos, vel, grip, att, obj, model, rate, p2, g2, o2)
        _library_at(S, C, i, p2, g2, o2, want, lib)
        _clamped(lib, cols, vals[kind])
        clamped = False
        for j in range(u):
            clamped = clamped or not (vals[kind, j] > -bound and vals[kind, j] < bound)
        raw = grip[i] + rate * act[i, 6]
        slope = rate * (one if raw > 0 and raw < 1 else zero)
        for j in range(u):
            if not _gradient(S, C, i, cols[j], p2, att, o2, z):
                return False
            if clamped and not abs(vals[kind, j]) < bound:
                z[:] = zero * z  # (0 · grad, as the plan's mask multiplies)
            for d in range(3):
                jac[kind, j, d] = z[d] * model[i, step, 1, d]
            jac[kind, j, 6] = z[3] * slope
        if not together:
            continue
        # the other agent's z ± FD_STEP at the state `predict` made (its hand at p + δ)
        o = 1 - i
        _predict(i, True, step, act, pos, vel, grip, att, obj, model, rate, pr, gr, orr, False)
        raw_o = grip[o] + rate * act[o, 6]
        slope_o = rate * (one if raw_o > 0 and raw_o < 1 else zero)
        h, two_h = np.float32(1e-3), np.float32(2e-3)
        plus, minus = np.empty(u, np.float32), np.empty(u, np.float32)
        carries = False
        for k in range(_K):
            carries = carries or att[o, k] != 0
        pm, gm, om = pr.copy(), gr.copy(), orr.copy()
        for axis in range(4):
            for sign in range(2):
                pm[:], gm[:], om[:] = pr, gr, orr
                for d in range(3):
                    dz = (h if sign == 0 else -h) if d == axis else zero
                    dz = zero + dz
                    pm[o, d] = pr[o, d] + dz
                    if carries:
                        for k in range(_K):
                            om[k, d] = orr[k, d] + att[o, k] * dz
                gm[o] = gr[o] + ((h if sign == 0 else -h) if axis == 3 else zero)
                _library_at(S, C, i, pm, gm, om, want_coupled, lib)
                _clamped(lib, cols, plus if sign == 0 else minus)
            for j in range(u):
                if coupled[j]:
                    slope_j = (plus[j] - minus[j]) / two_h
                    if axis < 3:
                        cross[kind, j, axis] = slope_j * model[o, step, 1, axis]
                    else:
                        cross[kind, j, 6] = slope_j * slope_o
    return True


@numba.njit(cache=True, nogil=True)
def _releases(S, C, a0, a1):
    """`PathKitchenModel.releases`."""
    rate, zero, one, half = C[_GE], np.float32(0.0), np.float32(1.0), np.float32(0.5)
    for i in range(2):
        a = a0 if i == 0 else a1
        g0 = S[_G + i]
        g1 = min(max(g0 + rate * min(max(a[6], -one), one), zero), one)
        holds = False
        for k in range(_K):
            holds = holds or S[_A + _K * i + k] != 0
        if g0 >= half and g1 < half and holds:
            return True
    return False


class _Cut:
    """A copy of the model's state, cut into the world's tensors when first asked (`_Stored`)."""

    def __init__(self, S: np.ndarray) -> None:
        self.S = S
        self._fields: dict | None = None

    def field(self, name: str):
        if self._fields is None:
            S = self.S
            parts = torch.from_numpy(S)[None].split(_SPLIT, dim=1)
            (p0, p1, q0, q1, v0, v1, g0, g1, a0, a1, _h0, _h1, _w0, _w1, obj, oquat, angle, cook, ketchup, ready,
             arrival, t, _target, knob, stand, _spot, _gscale) = parts  # fmt: skip
            h0, h1 = torch.from_numpy(S[_H : _H + 2].astype(np.int64)).split(1)
            pair = lambda x, y: {AGENTS[0]: x, AGENTS[1]: y}  # noqa: E731
            self._fields = {
                "eef_pos": pair(p0, p1),
                "eef_quat": pair(q0, q1),
                "eef_vel": pair(v0, v1),
                "gripper": pair(g0.view(1), g1.view(1)),
                "attached": pair(a0, a1),
                "held": pair(h0, h1),
                "obj_pos": obj.view(1, _K, 3),
                "obj_quat": oquat.view(1, _K, 4),
                "switch_angle": angle.view(1),
                "knob_pos": knob,
                "stand_pos": stand,
                "cook_time": cook.view(1),
                "ketchup_time": ketchup.view(1),
                "hotdog_ready": ready.view(1),
                "customer_time": arrival.view(1),
                "t": t.view(1),
            }
        return self._fields[name]


@dataclass(frozen=True)
class _Stored(KitchenState):
    """The state `PathKitchenModel.store` gives its world: a `KitchenState` whose tensors are made when
    first read, from a copy of the model's state (the fast front reads none of them). Made by `of`,
    without its fields: a field's first read finds none (`__getattr__`) and sets it from the copy.
    Made the dataclass way (`dataclasses.replace`), it is a plain state."""

    @classmethod
    def of(cls, cut: _Cut) -> _Stored:
        state = object.__new__(cls)
        object.__setattr__(state, "_cut", cut)
        object.__setattr__(state, "origin", None)
        return state

    def __getattr__(self, name: str):
        if name in _STATE_FIELDS and "_cut" in self.__dict__:
            value = self.__dict__["_cut"].field(name)
            object.__setattr__(self, name, value)
            return value
        raise AttributeError(name)


_STATE_FIELDS = frozenset(f for f in KitchenState.__dataclass_fields__ if f != "origin")


class PathKitchenModel:
    """One environment of a `PathKitchenWorld` (`tltl_bench.envs.fast.WorldModel`): its state as one
    float32 array (`STATE`), stepped and read with the world's arithmetic (see the module docstring)."""

    def __init__(self, world: PathKitchenWorld) -> None:
        c = _Constants(world)
        self._c = c
        self.C = c.packed()
        self.grasp = c.grasp
        self.noise = bool(c.gain_noise)
        self.columns = {}
        for a in AGENTS:
            keys = world.predicate_keys[a]
            unknown = [k for k in keys if _library_key(k) not in LIBRARY]
            if unknown:
                raise ValueError(f"no N = 1 model of the kitchen's predicates {unknown}")
            self.columns[a] = np.array([LIBRARY.index(_library_key(k)) for k in keys], dtype=np.int64)
        self.S = np.zeros(STATE_SIZE, dtype=_F32)
        self._stored_target, self._stored_target_tensor = None, None  # see `store`
        self._views = {
            k: self.S[at : at + math.prod(shape)].reshape(shape) for k, (at, shape) in STATE.items()
        }
        self._X = np.empty(16, dtype=_F32)
        self._act = np.empty((2, 7), dtype=_F32)
        self._proposed = np.empty((2, 7), dtype=_F32)  # the actions the shield predicts under
        self._halves = torch.from_numpy(self._X[14:16])  # the rotations' half angles, shared
        self._sines, self._cosines = np.empty(2, dtype=_F32), np.empty(2, dtype=_F32)
        self._sin_out, self._cos_out = torch.from_numpy(self._sines), torch.from_numpy(self._cosines)
        self._shield_cols = None  # see `shield_values`
        self.load(world)

    def view(self, name: str) -> np.ndarray:
        """The block `name` of the state (`STATE`), a view."""
        return self._views[name]

    # -- state -----------------------------------------------------------------------------------------
    def load(self, world: PathKitchenWorld) -> None:
        s = world._state
        per = lambda d: (d[AGENTS[0]][0], d[AGENTS[1]][0])  # noqa: E731
        parts = (
            *per(s.eef_pos), *per(s.eef_quat), *per(s.eef_vel), *per(s.gripper),
            *per(s.attached), *(h.to(torch.float32) for h in per(s.held)), *per(world._ang_vel), s.obj_pos[0],
            s.obj_quat[0], s.switch_angle[0], s.cook_time[0], s.ketchup_time[0], s.hotdog_ready[0],
            s.customer_time[0], s.t[0], world._switch_target[0], s.knob_pos[0], s.stand_pos[0],
            world._customer_spot[0], world._gain_scale[:, 0],
        )  # fmt: skip
        self.S[:] = torch.cat([p.reshape(-1) for p in parts]).numpy()

    def _load_kitchen_state(self, s: KitchenState) -> None:
        """Read a `KitchenState` (environment 0) alone: the path level's own fields (its angular
        velocities, switch target, customer spot, gain factors) are left as they are."""
        per = lambda d: (d[AGENTS[0]][0], d[AGENTS[1]][0])  # noqa: E731
        head = (*per(s.eef_pos), *per(s.eef_quat), *per(s.eef_vel), *per(s.gripper), *per(s.attached),
                *(h.to(torch.float32) for h in per(s.held)))  # fmt: skip
        self.S[:_W] = torch.cat([p.reshape(-1) for p in head]).numpy()
        tail = (s.obj_pos[0], s.obj_quat[0], s.switch_angle[0], s.cook_time[0], s.ketchup_time[0],
                s.hotdog_ready[0], s.customer_time[0], s.t[0])  # fmt: skip
        self.S[_O : _SC + _TARGET] = torch.cat([p.reshape(-1) for p in tail]).numpy()
        self.S[_KN:_SP] = torch.cat([s.knob_pos[0], s.stand_pos[0]]).numpy()

    def store(self, world: PathKitchenWorld) -> None:
        """Write the state into environment 0 of `world` as a new state (the world's own step never
        writes into a state's tensors; callers keep states): a copy of the state, whose tensors are
        made when first read (`_Stored`)."""
        S = self.S.copy()
        world._state = _Stored.of(_Cut(S))
        target = float(S[_SC + _TARGET])
        if target != self._stored_target or world._switch_target is not self._stored_target_tensor:
            # the world replaces it, never writes into it: the one it holds stays while it is the same
            world._switch_target = torch.from_numpy(S[_SC + _TARGET : _SC + _TARGET + 1])
            self._stored_target, self._stored_target_tensor = target, world._switch_target
        w = S[_W : _W + 6].reshape(2, 1, 3)
        world._ang_vel = {AGENTS[0]: torch.from_numpy(w[0]), AGENTS[1]: torch.from_numpy(w[1])}

    def state_of(self, world: PathKitchenWorld) -> KitchenState:
        return world._state

    # -- the step ----------------------------------------------------------------------------------------
    def step(self, actions: Mapping[str, np.ndarray]) -> None:
        """`PathKitchenWorld.step` of the one environment, from each agent's float32 action."""
        act = self._act
        act[0], act[1] = actions[AGENTS[0]][:7], actions[AGENTS[1]][:7]
        X = self._X
        _step_move(self.S, self.C, self.grasp, act, self.noise, self._c.hold_orientation, X)
        sines, cosines = self._sines, self._cosines
        if X[14] != 0 or X[15] != 0:  # torch's sine and cosine (see the module docstring)
            torch.sin(self._halves, out=self._sin_out)
            torch.cos(self._halves, out=self._cos_out)
        else:
            sines[:], cosines[:] = 0.0, 1.0
        if self._c.ketchup_tilt == 0.0:  # a tilt is ≥ 0
            _step_turn(self.S, self.C, X, sines, cosines, True, True)
            return
        _step_turn(self.S, self.C, X, sines, cosines, False, False)
        _step_timers(self.S, self.C, self._tilted())

    def _tilted(self) -> bool:
        """The bottle is tilted at least ``ketchup_tilt`` (`KitchenRules.tilt`, torch's arccosine)."""
        q = self.view("oquat")[_KETCHUP]
        one, two = _F32(1.0), _F32(2.0)
        cos = one - two * (q[1] * q[1] + q[2] * q[2])
        tilt = torch.acos(torch.tensor([cos], dtype=torch.float32).clamp(-1.0, 1.0))
        return bool(tilt[0] >= self._c.ketchup_tilt)

    # -- what the core reads --------------------------------------------------------------------------------
    def library(self, agent: str) -> np.ndarray:
        """(len(LIBRARY),) every predicate instance of `agent`, unclamped."""
        out = np.empty(len(LIBRARY), dtype=_F32)
        pos, grip, obj = self.view("pos"), self.view("grip"), self.view("obj")
        _library_at(self.S, self.C, AGENTS.index(agent), pos, grip, obj, np.ones(len(LIBRARY), np.bool_), out)
        return out

    def predicates(self, agent: str) -> np.ndarray:
        """(P,) `agent`'s predicate values in its columns' order (the plan's, clamped to ±`BOUND`)."""
        cols = self.columns[agent]
        out = np.empty(len(cols), dtype=_F32)
        _values(self.S, self.C, AGENTS.index(agent), cols, out)
        return out

    def shield_values(
        self, actions: Mapping[str, np.ndarray], used: Mapping[str, np.ndarray], joint: bool = True
    ) -> np.ndarray:
        """(2, 3, U) the values of each agent's predicate columns `used` at the states its shield
        predicts under the proposed `actions` (`SpecCore.shield_prediction`): [i, 0] under every
        agent's action (`joint`; else with the other agent held still), [i, 1] the same two steps on
        (the look-ahead), [i, 2] with the other agent held still."""
        if self._shield_cols is None or self._shield_cols[0] is not used:
            lib = [self.columns[a][used[a]] for a in AGENTS]
            self._shield_cols = (used, lib, np.empty((2, 3, max(len(c) for c in lib)), dtype=_F32))
        _, lib, out = self._shield_cols
        act = self._proposed
        act[0], act[1] = actions[AGENTS[0]], actions[AGENTS[1]]
        _shield_values(self.S, self.C, act, lib[0], lib[1], bool(joint), out)
        return out

    def shield_jacobians(
        self,
        agent: str,
        actions: Mapping[str, np.ndarray],
        used: np.ndarray,
        coupled: np.ndarray,
        joint: bool = True,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the kitchen's `linearize_joint` gives `agent`'s shield in its predicate columns `used`
        under the proposed `actions`: (3, U) values and (3, U, 7) their Jacobian by its own action, at
        the state predicted under every agent's action (`joint`; else with the other held still), the
        same two steps on, and with the other held still; (2, U, 7) the Jacobian by the other agent's
        action in the `coupled` columns ((U,) bool), for the first two."""
        i, cols = AGENTS.index(agent), self.columns[agent][used]
        act = self._proposed
        act[0], act[1] = actions[AGENTS[0]], actions[AGENTS[1]]
        u = len(cols)
        vals, jac, cross = np.empty((3, u), _F32), np.empty((3, u, 7), _F32), np.empty((2, u, 7), _F32)
        if not _shield_jacobians(self.S, self.C, act, i, cols, coupled, bool(joint), vals, jac, cross):
            raise ValueError(f"no exact derivative of one of {agent}'s barriers")
        return vals, jac, cross

    def releases(self, executed: Mapping[str, np.ndarray]) -> bool:
        """Whether some gripper lets go of what it holds under the `executed` actions (where the
        world's release guard, `KitchenBackend.release_guard`, acts)."""
        return bool(_releases(self.S, self.C, executed[AGENTS[0]], executed[AGENTS[1]]))

    def observe(self, agent: str, out: np.ndarray) -> None:
        _observe_flat(self.S, self.C, AGENTS.index(agent), out)


class RobosuiteKitchenModel(PathKitchenModel):
    """The robosuite kitchen's one environment (`world.KitchenWorld`) for the fast front: MuJoCo steps
    it (the world's own `step`, its state read back after), and its predicates, observation and
    shield predictions are `PathKitchenModel`'s compiled ones on that state (the same library, the
    same linear model with the world's own fitted dynamics)."""

    def __init__(self, world) -> None:
        self.world = world
        super().__init__(world)

    def load(self, world) -> None:
        self._load_kitchen_state(world._state)

    def store(self, world) -> None:
        """Nothing to write: the world holds its own state (`step` reads it back)."""

    def step(self, actions: Mapping[str, np.ndarray]) -> None:
        self.world.step({a: torch.from_numpy(np.array(actions[a], dtype=_F32)[None]) for a in AGENTS})
        self._load_kitchen_state(self.world._state)


def _library_key(key: str) -> str:
    """`key` as `LIBRARY` spells it (``On(sausage,grill)`` → ``On(sausage, grill)``)."""
    name, args = parse_key(key)
    return f"{name}({', '.join(args)})" if args else name


__all__ = ["LIBRARY", "PathKitchenModel", "RobosuiteKitchenModel"]
