"""The PettingZoo front's step at N = 1 without the batched core's per-step overhead.

A step of the batched core (`SpecCore.step`) is a few hundred torch operations on tensors of one row:
at N = 1 their dispatch, not their arithmetic, is the step's cost. `FastStep` takes the same step on
NumPy arrays of one environment, with the core's own compiled loops (numba) for the automaton's edge and
reward (`CompiledFSPA`'s tables), the shield's barrier test and the assembly of its QP (`CBFShield`'s
tables), and the core's own QP solves (`tltl_bench.rl.joint`) in the steps where the shield corrects the
action. The world's part is a `WorldModel`: the world's dynamics, predicates, their action Jacobian and
its observation for one environment, in NumPy, with the batched world's arithmetic (float32, the same
operations in the same order).

The numbers are the core's: `tests/test_fast_front.py` steps both over seeded random episodes and
compares every observation, reward, termination and info. Resets go through the core itself (they are
one step in two hundred), after which the fast step reads the core's state (``load``); after each step
it writes its state back (``store``), so that the core and its world stay as the step left them, and a
state set on the core between steps (its own reset, a world state set) is read again before the next.
The core's ``shield_on`` and ``horizon`` are read every step; the shield's and the world's settings (α,
the margins, the action bounds, the arena) when the fast step is made.

A core is stepped this way when `unsupported` finds nothing it lacks: a world with a model
(`MODELS`: nav2d's `Nav2dModel`, the path kitchen's `PathKitchenModel`), actions of at most
`MAX_NORM_DIM` components, and none of the core's options that the fast step does not carry out (goal
features, tightened predicates, barriers chosen by the values). Otherwise the front steps the batched
core, as it always has.

**Coupled and look-ahead barriers** (the kitchen's). The model gives the values of each agent's barrier
columns at the three states its shield predicts (under every agent's action, the same two steps on,
and with the other agents held still: `SpecCore.shield_calls`) and, in the steps where a condition
breaks, their Jacobians by each agent's action; `_Posed3` poses the conditions and `_solve_coupled`
decides and solves the QPs as `correct_jointly` does (each agent's own QP, the joint QP over the stacked
actions where a coupled condition breaks, before or after the own corrections, and the fallbacks), with
the same kernels and solver calls. A step in which the world's release guard acts (a gripper letting go
of what it holds, about one step in a hundred under the expert), or whose actions are not all finite,
is left to the batched core: `FastStep.step` returns None and the front takes the core's step.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

import numba
import numpy as np
import torch

from tltl_bench.envs.core import SpecCore
from tltl_bench.envs.kitchen.path import PathKitchenWorld
from tltl_bench.envs.kitchen.path_model import PathKitchenModel, RobosuiteKitchenModel
from tltl_bench.envs.nav2d import Nav2dWorld
from tltl_bench.logic.robustness import RHO_MAX
from tltl_bench.qp import solve_piqp
from tltl_bench.rl import kernels
from tltl_bench.rl.joint import _solve, recover
from tltl_bench.rl.product import RewardInfo, _advance_range

_F32 = np.float32
_NO_CORRECTION = _F32(0.0)
_INTERVENED = _F32(1e-7)
"""‖ā‖ above this is an intervention (`CBFShield._finish`, a float32 comparison)."""
MAX_NORM_DIM = 7
"""`norm` sums as torch does up to this many components (measured: torch 2.13 on x86-64 with AVX2;
`tests/test_fast_front.py` checks it); a world whose actions have more is stepped by the batched core
(`unsupported`)."""


@contextlib.contextmanager
def single_threaded():
    """Run torch on one intra-op thread inside the block, then restore the caller's setting.

    The front's tensors have one row: parallel kernels gain nothing, and on a busy machine an OpenMP
    region can stall for a scheduler slice (a (1, 70, 12) ``min(dim=-1)`` took 12 ms on two threads and
    11 µs on one). Switching costs about 30 µs a step.
    """
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def norm(v: np.ndarray) -> np.ndarray:
    """‖v‖ over the last axis of a float32 array as torch's `vector_norm` computes it on CPU (up to
    `MAX_NORM_DIM` components): of two or three, v₀² then each further vᵢ² added by a fused
    multiply-add (rounded once); of four to seven, the first four squares, each rounded, added in
    order, then each further one by a fused multiply-add."""
    d = v.shape[-1]
    if d > MAX_NORM_DIM:
        raise ValueError(f"norm: torch's order is known for up to {MAX_NORM_DIM} components, got {d}")
    acc = v[..., 0] * v[..., 0]
    plain = 4 if d >= 4 else 1
    for k in range(1, plain):
        acc = acc + v[..., k] * v[..., k]
    for k in range(plain, d):
        x = v[..., k].astype(np.float64)
        acc = (acc.astype(np.float64) + x * x).astype(_F32)
    return np.sqrt(acc)


@numba.njit(cache=True, nogil=True)
def _norm(v):
    """`norm` of one float32 vector, compiled."""
    d = v.shape[0]
    acc = v[0] * v[0]
    plain = 4 if d >= 4 else 1
    for k in range(1, plain):
        acc = acc + v[k] * v[k]
    for k in range(plain, d):
        acc = np.float32(np.float64(acc) + np.float64(v[k]) * np.float64(v[k]))
    return np.sqrt(acc)


class WorldModel(Protocol):
    """One environment of a batched world in NumPy, with the world's arithmetic.

        ``load`` reads environment 0 of the world's state and ``store`` writes it back; between them the
        model holds the state. ``state_of`` is the object that holds the world's state, compared by
        identity with the one ``store`` left (a state set on the world since is read again). Arrays are float32: ``predicates`` (P,) in the world's column order,
        ``linearize`` the (P,) values at the state predicted under the agent's action (the other agents held
    still: the fast step has no coupled barriers) and their (P, A) Jacobian by it,
        ``observe`` writes the world's (obs_dim,) features of an agent into the start of `out`."""

    def load(self, world) -> None: ...

    def store(self, world) -> None: ...

    def state_of(self, world) -> object: ...

    def step(self, actions: Mapping[str, np.ndarray]) -> None: ...

    def predicates(self, agent: str) -> np.ndarray: ...

    def linearize(self, agent: str, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def observe(self, agent: str, out: np.ndarray) -> None: ...


class Nav2dModel:
    """`Nav2dWorld` at N = 1 (`WorldModel`): a point robot, p' = p + step_size · a; predicates and
    their Jacobian in one compiled pass (`_nav2d_values`)."""

    def __init__(self, world: Nav2dWorld) -> None:
        self.step_size = _F32(world.step_size)
        self.centres = world.centres.numpy().astype(_F32)
        self.radii = world.radii.numpy().astype(_F32)
        self.half = _F32(world.layout.half_size)
        self.pos = np.zeros(2, dtype=_F32)
        p = len(self.radii) + 4
        self._jac = np.empty((p, 2), dtype=_F32)
        self._still = np.zeros(2, dtype=_F32)

    def load(self, world: Nav2dWorld) -> None:
        self.pos = world.pos[0].numpy().astype(_F32)

    def store(self, world: Nav2dWorld) -> None:
        world.pos = torch.from_numpy(self.pos[None])  # no copy: `step` makes a new array

    def state_of(self, world: Nav2dWorld) -> torch.Tensor:
        return world.pos

    def step(self, actions: Mapping[str, np.ndarray]) -> None:
        self.pos = self.pos + self.step_size * actions["robot"]

    def predicates(self, agent: str) -> np.ndarray:
        values = np.empty(len(self.radii) + 4, dtype=_F32)
        _nav2d_values(self.pos, self._still, self.step_size, self.centres, self.radii, self.half, values,
                      self._jac, False)  # fmt: skip
        return values

    def linearize(self, agent: str, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        values = np.empty(len(self.radii) + 4, dtype=_F32)
        jac = np.empty_like(self._jac)
        _nav2d_values(
            self.pos, action, self.step_size, self.centres, self.radii, self.half, values, jac, True
        )
        return values, jac

    def observe(self, agent: str, out: np.ndarray) -> None:
        _nav2d_observe(self.pos, self.centres, out)


@numba.njit(cache=True, nogil=True)
def _nav2d_observe(pos, centres, out):
    """`Nav2dWorld.observe`: the position, then the offset to each region's centre."""
    out[0], out[1] = pos[0], pos[1]
    for k in range(centres.shape[0]):
        out[2 + 2 * k], out[3 + 2 * k] = centres[k, 0] - pos[0], centres[k, 1] - pos[1]


@numba.njit(cache=True, nogil=True)
def _nav2d_values(pos, action, step, centres, radii, half, values, jac, predicted):
    """`Nav2dWorld.predicates` at p (``predicted`` False) or, with `Nav2dWorld.linearize`'s Jacobian,
    at p + step·a: In(r) = d_r − ‖p − c_r‖ (the norm as torch's, `norm`), then the four walls."""
    x, y = pos[0], pos[1]
    if predicted:
        x, y = x + step * action[0], y + step * action[1]
    r = len(radii)
    for k in range(r):
        dx, dy = x - centres[k, 0], y - centres[k, 1]
        acc = np.float32(np.float64(dx * dx) + np.float64(dy) * np.float64(dy))
        dist = np.sqrt(acc)
        values[k] = radii[k] - dist
        if predicted:
            if dist > 0:
                scale = max(dist, np.float32(1e-12))
                jac[k, 0], jac[k, 1] = step * (-dx / scale), step * (-dy / scale)
            else:
                jac[k, 0], jac[k, 1] = np.float32(0), np.float32(0)
    values[r], values[r + 1], values[r + 2], values[r + 3] = half + x, half - x, half + y, half - y
    if predicted:
        zero = np.float32(0)
        jac[r, 0], jac[r, 1], jac[r + 1, 0], jac[r + 1, 1] = step, zero, -step, zero
        jac[r + 2, 0], jac[r + 2, 1], jac[r + 3, 0], jac[r + 3, 1] = zero, step, zero, -step


MODELS: dict[type, Callable[[object], WorldModel]] = {
    Nav2dWorld: Nav2dModel,
    PathKitchenWorld: PathKitchenModel,
}
"""World class → its `WorldModel`'s factory (of the world); `register_model` adds one."""


def register_model(world_type: type, factory: Callable[[object], WorldModel]) -> None:
    """Let the PettingZoo front step worlds of `world_type` with `FastStep` (`factory(world)` makes
    the model)."""
    MODELS[world_type] = factory


NAMED_MODELS: dict[str, Callable[[object], WorldModel]] = {
    "tltl_bench.envs.kitchen.world.KitchenWorld": RobosuiteKitchenModel
}
"""World classes given by name (``module.Class``) → their `WorldModel`'s factory: worlds whose module
this one does not import (the robosuite kitchen's imports robosuite)."""


def model_of(world_type: type) -> Callable[[object], WorldModel] | None:
    """The `WorldModel` factory of a world class (`MODELS`, then `NAMED_MODELS`), or None."""
    return MODELS.get(world_type) or NAMED_MODELS.get(f"{world_type.__module__}.{world_type.__qualname__}")


def unsupported(core: SpecCore) -> str | None:
    """Why `FastStep` cannot step `core` (None: it can)."""
    if type(core) is not SpecCore:
        return f"{type(core).__name__} is not SpecCore itself"
    if core.num_envs != 1:
        return "the fast step runs one environment"
    if max(core.world.action_dim.values()) > MAX_NORM_DIM:
        return f"actions of more than {MAX_NORM_DIM} components (‖a‖ is summed in another order)"
    if model_of(type(core.world)) is None:
        return f"no N = 1 model of {type(core.world).__name__}"
    if core.goal_features:
        return "goal features"
    if core.tighten or core.catch_up:
        return "tightened predicates"
    model = model_of(type(core.world))
    if (core._coupled is not None or core._ahead) and not hasattr(model, "shield_values"):
        return "coupled or look-ahead barriers"
    if getattr(core.world, "release_guard", None) is not None and not hasattr(model, "releases"):
        return "a release guard"
    if not all(rt.shield._static for rt in core.runtimes.values()):
        return "a shield whose barriers depend on the values"
    return None


@dataclass
class FastInfo:
    """One agent's step as `FastStep` took it: the `info` of the PettingZoo front, and what
    `SpecCore.explain` reads (the state before the step, the reward's explanation, the values at
    s_{t+1})."""

    info: dict
    q_prev: int
    reward_info: tuple[float, bool, int, int]
    values_next: np.ndarray

    def explain(self, core: SpecCore, agent: str) -> str:
        reward, waiting, clause, literal = self.reward_info
        info = RewardInfo(
            reward=torch.tensor([reward]),
            waiting=torch.tensor([waiting]),
            clause=torch.tensor([clause]),
            literal=torch.tensor([literal]),
        )
        values = torch.from_numpy(self.values_next[None])
        return core.runtimes[agent].compiled.explain(self.q_prev, info, 0, values)


class _Agent:
    """One agent's tables for `FastStep`, as NumPy arrays (from its `AgentRuntime`)."""

    def __init__(self, core: SpecCore, agent: str) -> None:
        rt = core.runtimes[agent]
        c, sh, w = rt.compiled, rt.shield, core.world
        self.fspa_tables = c._kernel_tables
        self.is_trap = c.is_trap.numpy()
        self.accepting = c.accepting.numpy()
        self.num_states = c.num_states
        self.features = w.obs_dim[agent]
        self.action_dim = w.action_dim[agent]
        self.low = np.broadcast_to(np.asarray(w.action_low[agent], dtype=_F32), (self.action_dim,))
        self.high = np.broadcast_to(np.asarray(w.action_high[agent], dtype=_F32), (self.action_dim,))
        cfg = sh.config
        self.shield = sh
        self.long, self.flt = sh._tables()
        self.width = sh._width
        self.slots = sh._slots
        self.used = sh._used.numpy()
        self.delta = sh._delta.index_select(0, sh._used).numpy().astype(_F32)
        self.keep = _F32(1.0 - cfg.alpha)
        # the coupled barriers' conditions with the other agents held still (`correct_jointly`)
        self.alone = core._coupled is not None and cfg.alone
        self.delta_alone = self.delta * _F32(cfg.alone_margin)
        self.num_predicates = len(c.predicates)
        coupled = [cols for cols in (core._coupled or {}).get(agent, {}).values()]
        self.coupled_columns = (
            torch.unique(torch.cat(coupled)) if coupled else torch.zeros(0, dtype=torch.long)
        )
        self.coupled_used = np.isin(self.used, self.coupled_columns.numpy())
        # per state, each barrier slot's predicate column, the sign of its h and whether it is real
        self.col, self.sign, self.ok_slot = sh._col.numpy(), sh._sign.numpy().astype(_F32), sh._ok.numpy()
        coupled_cols = self.coupled_columns.numpy()
        # each coupled column's row among the shield's columns `used` (`FastStep._Posed3.cross_block`)
        self.coupled_rows = np.array(
            [int(np.nonzero(self.used == c)[0][0]) for c in coupled_cols], dtype=np.int64
        )
        self._slots: dict[int, tuple] = {}
        dims = np.arange(self.action_dim) if cfg.dims is None else np.asarray(cfg.dims, dtype=np.int64)
        self.dims = dims
        self.s_low = np.broadcast_to(np.asarray(cfg.action_low, dtype=_F32), (len(dims),))
        self.s_high = np.broadcast_to(np.asarray(cfg.action_high, dtype=_F32), (len(dims),))
        self.rho_max = float(np.asarray(RHO_MAX, dtype=_F32))
        b, i64 = self.width, np.int64
        # buffers of the compiled passes, reused every step
        self.q_buf = np.zeros(1, dtype=i64)
        self.adv = (
            np.empty(1, i64), np.empty(1, i64), np.empty(1, _F32), np.empty(1, i64), np.empty(1, i64),
            np.empty(1, i64), np.empty(1, _F32), np.empty(1, i64), np.empty(1, np.bool_),
        )  # fmt: skip
        self.h = np.empty((1, b), _F32)
        self.rhs = np.empty((1, b), _F32)
        self.need = np.empty(1, np.bool_)
        self.zero = np.zeros(1, dtype=i64)
        self.ok = sh._ok.numpy()
        self.low_buf = np.empty(1, _F32)
        self.ints = np.empty(6, i64)
        self.floats = np.empty(3, _F32)

    def slots_at(self, q: int) -> tuple:
        """At FSPA state q, per barrier slot: (its column is coupled, and the slot is real too, its
        place among the coupled columns or −1, and whether `joint._cross_block` keeps its term (K, 1))."""
        out = self._slots.get(q)
        if out is None:
            cols, real, coupled = self.col[q], self.ok_slot[q], self.coupled_columns.numpy()
            is_coupled = np.isin(cols, coupled)
            where = np.array([int(np.nonzero(coupled == c)[0][0]) if c in coupled else -1 for c in cols])
            out = self._slots[q] = (is_coupled, is_coupled & real, where, ((where >= 0) & real)[:, None])
        return out

    def after(self, q: int, values: np.ndarray, action: np.ndarray):
        """`AgentRuntime.step` at one environment and the front's barrier report, in one compiled pass
        (`_after_step`): (q_{t+1}, reward, violated, accepted, cbf_min, cbf_values, and the reward's
        explanation (the Eq. 11 reward, waiting, clause, literal))."""
        self.q_buf[0] = q
        cbf = np.empty(self.slots, _F32)
        ints, floats = self.ints, self.floats
        _after_step(
            values[None], self.q_buf, action, self.fspa_tables, self.rho_max, self.adv, self.long, self.flt,
            self.width, self.is_trap, self.accepting, self.h, self.low_buf, cbf, ints, floats,
        )  # fmt: skip
        q_next, waiting, clause, literal, violated, accepted = ints.tolist()
        reward, eq11, cbf_min = floats.tolist()
        return (
            q_next,
            reward,
            bool(violated),
            bool(accepted),
            cbf_min,
            cbf,
            (eq11, bool(waiting), clause, literal),
        )


@numba.njit(cache=True, nogil=True)
def _after_step(values, q, action, tables, rho_max, adv, long, flt, b, is_trap, accepting, h, low, cbf, ints,
                floats):  # fmt: skip
    """One environment's `CompiledFSPA.advance` (`_advance_range`, then `CompiledFSPA._reward`), the
    violation's penalty of `AgentRuntime.step`, the barriers of q_t at s_{t+1} (`kernels.barrier_values`)
    and the front's report of them (`tltl_bench.envs.pettingzoo.info_dict`: the layout's posed values in
    slot order, then +inf). Writes ints (q_next, waiting, clause, literal, violated, accepted) and floats
    (reward, the Eq. 11 reward, cbf_min)."""
    _advance_range(values, q, tables, rho_max, adv, 0, 1)
    q_next, _edge, best, clause, literal, task_clause, task_best, task_literal, task_positive = adv
    qt, qn = q[0], q_next[0]
    waiting = best[0] == -np.inf
    use = waiting and task_clause[0] >= 0 and (task_best[0] <= 0 or task_positive[0])
    reward, c, j = best[0], clause[0], literal[0]
    if use:
        reward, c, j = task_best[0], task_clause[0], task_literal[0]
    waiting = waiting and not use
    if waiting:  # −‖a‖, summed as torch's `vector_norm` does (`norm`)
        reward = -_norm(action)
    eq11 = reward
    kernels.barrier_values(q, long, flt, b, values, h, low)
    violated = is_trap[qn] and not is_trap[qt]
    if violated:
        penalty = low[0] if np.isfinite(low[0]) else np.float32(-1.0)
        reward = min(penalty, np.float32(0.0))
    # the reported layout: slot long[q, 2b + k] holds barrier k (NaN where unused)
    slots = cbf.shape[0]
    layout = np.full(slots, np.nan, dtype=np.float32)
    for k in range(b):
        layout[long[qt, 2 * b + k]] = h[0, k] + flt[qt, 2 * b + k]
    m = 0
    for s in range(slots):
        if not np.isnan(layout[s]):
            cbf[m] = layout[s]
            m += 1
    for s in range(m, slots):
        cbf[s] = np.inf
    ints[0], ints[1], ints[2], ints[3] = qn, waiting, c, j
    ints[4], ints[5] = violated, accepting[qn]
    floats[0], floats[1], floats[2] = reward, eq11, low[0]


@numba.njit(cache=True, nogil=True)
def _coupled_need(q, long, flt, b, values_t, predicted, used, action, dims, s_low, s_high, delta, delta_alone, keep,
                  ahead, alone, h, rhs, need, low):  # fmt: skip
    """`FastStep._needs_qp` of one agent: `kernels.barrier_test` of its own conditions (the values
    `predicted[0]` at the joint prediction), of the look-ahead ones (`predicted[1]` against
    `predicted[0]`) and of the coupled ones with the others held still (`predicted[2]`, margins
    `delta_alone`)."""
    nd = len(dims)
    lb, ub = np.empty((1, nd), np.float32), np.empty((1, nd), np.float32)
    for d in range(nd):
        lb[0, d], ub[0, d] = s_low[d] - action[dims[d]], s_high[d] - action[dims[d]]
    u = len(used)
    kernels.barrier_test(
        q, long, flt, b, values_t, predicted[0:1, :u], lb, ub, delta, keep, h, rhs, need, low
    )
    if need[0]:
        return True
    if ahead:  # h(ŝ₂) − δ ≥ (1 − α)(h(ŝ₁) − δ)
        first = np.zeros_like(values_t)
        for j in range(u):
            first[0, used[j]] = predicted[0, j]
        kernels.barrier_test(
            q, long, flt, b, first, predicted[1:2, :u], lb, ub, delta, keep, h, rhs, need, low
        )
        if need[0]:
            return True
    if alone:
        kernels.barrier_test(q, long, flt, b, values_t, predicted[2:3, :u], lb, ub, delta_alone, keep, h, rhs, need,
                             low)  # fmt: skip
        if need[0]:
            return True
    return False


class _Posed3:
    """One agent's shield conditions of one step with coupled and look-ahead barriers, posed as
    `CBFShield._pose` poses them at one environment: the own conditions at the joint prediction, the
    look-ahead ones (Jacobian ∇h(ŝ₂) − (1 − α)∇h(ŝ₁)) and the coupled ones with the other agents held
    still, in that order (the slots of `CBFShield._barrier_slots`)."""

    def __init__(self, fast: FastStep, agent: str, proposed: Mapping[str, np.ndarray]) -> None:
        self.g = g = fast._agents[agent]
        self.fallback = g.shield.config.fallback
        q = fast.q[agent]
        g.q_buf[0] = q
        vals, jac, jac_b = fast.model.shield_jacobians(agent, proposed, g.used, g.coupled_used, fast._joint)
        a_sub = proposed[agent][g.dims]
        self.a_sub, self.lb, self.ub = a_sub, g.s_low - a_sub, g.s_high - a_sub
        lb, ub = self.lb[None], self.ub[None]
        values_t = fast.values[agent][None]
        keep = g.keep
        sets, need = [], False  # (rhs (1, b), Jacobian rows (U, A)), alone last
        need |= fast._test(g, values_t, vals[0][None], lb, ub, g.delta)
        sets.append((g.rhs.copy(), jac[0]))
        cross = [jac_b[0]]
        if fast._ahead:
            first = np.zeros_like(values_t)
            first[0, g.used] = vals[0]
            need |= fast._test(g, first, vals[1][None], lb, ub, g.delta)
            sets.append((g.rhs.copy(), jac[1] - keep * jac[0]))
            cross.append(jac_b[1] - keep * jac_b[0])
        self.alone = g.alone
        if g.alone:
            need |= fast._test(g, values_t, vals[2][None], lb, ub, g.delta_alone)
            sets.append((g.rhs.copy(), jac[2]))
            cross.append(None)  # the other agents held still: no terms in their corrections
        self.need, self.sets, self.cross = need, sets, cross
        self.cols, self.sign, self.real = g.col[q], g.sign[q], g.ok_slot[q]
        self.slots = g.slots_at(q)
        self.rhs = np.concatenate([r[0] for r, _ in sets])
        self.coupled = np.tile(self.slots[1], len(sets))
        self.agent = agent
        self._problem = None

    def problem(self):
        """`CBFShield._rows` of the one environment: G (1, K, D), h (1, K), lb, ub (1, D), the real rows
        (1, K) and the hold (1, D)."""
        if self._problem is None:
            g, b, nd = self.g, self.g.width, len(self.g.dims)
            Gs, hs, sels = [], [], []
            for k, (rhs, rows) in enumerate(self.sets):
                out = (
                    np.empty((1, b, nd), _F32), np.empty((1, b), _F32), np.empty((1, b), np.bool_),
                    np.empty((1, nd), _F32), np.empty((1, nd), _F32), np.empty((1, nd), _F32),
                )  # fmt: skip
                kernels.assemble(
                    g.zero, g.q_buf, g.long, g.flt, g.ok, b, np.ascontiguousarray(rows[None]), g.dims, rhs,
                    self.lb[None], self.ub[None], self.a_sub[None], *out,
                )  # fmt: skip
                G, h, sel, lb, ub, hold = out
                if self.alone and k == len(self.sets) - 1:
                    sel = sel & self.slots[0][None]
                Gs.append(G), hs.append(h), sels.append(sel)
            self._problem = (np.concatenate(Gs, axis=1), np.concatenate(hs, axis=1), lb, ub,
                             np.concatenate(sels, axis=1), hold)  # fmt: skip
        return self._problem

    def cross_block(self, other: _Posed3) -> np.ndarray:
        """`joint._cross_block`: (1, K, D_other) the terms of these conditions in the other agent's
        correction: −sign·∂h/∂a_other of each coupled barrier, 0 elsewhere."""
        g, d = self.g, len(other.g.dims)
        _coupled, _real_coupled, where, keep = self.slots
        blocks = []
        for jac in self.cross:
            if jac is None:
                blocks.append(np.zeros((len(self.cols), d), dtype=_F32))
                continue
            got = jac[g.coupled_rows][:, other.g.dims]  # (C, D): the coupled columns' rows
            rows = got[np.maximum(where, 0)]
            blocks.append(np.where(keep, (-self.sign)[:, None] * rows, np.zeros_like(rows)))
        return np.concatenate(blocks)[None]


class FastStep:
    """`SpecCore.step` of a one-environment core (`unsupported` says which), on NumPy arrays.

    ``load`` reads the core's state (after a reset); ``step`` takes a step from the agents' float32
    actions and returns what the PettingZoo front returns, with a `FastInfo` per agent; ``store`` writes
    the state back into the core."""

    def __init__(self, core: SpecCore) -> None:
        why = unsupported(core)
        if why is not None:
            raise ValueError(f"FastStep cannot step this core: {why}")
        self.core = core
        self.model = model_of(type(core.world))(core.world)
        self.agents = tuple(core.agents)
        # Coupled and look-ahead barriers (`correct_jointly`): the fast step tests them, and leaves the
        # steps whose actions break one to the batched core (`step` returns None), as it does the
        # steps in which the world's release guard acts.
        self._joint = core._coupled is not None
        self._ahead = core._ahead
        self._delegates = self._joint or self._ahead
        self._guard = getattr(core.world, "release_guard", None) is not None
        self.delegated = 0  # steps left to the batched core (`step`), counted
        self.solved = dict.fromkeys(("own", "joint", "fallback"), 0)  # the coupled QPs, by kind
        self._agents = {a: _Agent(core, a) for a in self.agents}
        self._used = {a: self._agents[a].used for a in self.agents}
        self.q = dict.fromkeys(self.agents, 0)
        self.values = {}
        self.t = 0
        self._held: tuple = ()  # what `store` last put into the core (`_moved`)
        self._longs: dict[int, torch.Tensor] = {}

    def load(self) -> None:
        """Read the core's state (FSPA states, predicate values at s_t, the step count, the world's)."""
        core = self.core
        self.model.load(core.world)
        for a in self.agents:
            self.q[a] = int(core.q[a][0])
            self.values[a] = core.values[a][0].numpy().astype(_F32)
        self.t = int(core.t[0])
        self.store()

    def store(self) -> None:
        """Write the state back into the core, as the core's own step leaves it."""
        core = self.core
        self.model.store(core.world)
        for a in self.agents:
            core.q[a] = self._long(self.q[a])
            core.values[a] = torch.from_numpy(self.values[a][None])  # a new array every step
        core.t = self._long(self.t)
        self._held = self._holding()

    def _long(self, v: int) -> torch.Tensor:
        """A (1,) long tensor of `v`, one per value (the core replaces its state tensors, never writes
        into them)."""
        t = self._longs.get(v)
        if t is None:
            t = self._longs[v] = torch.tensor([v], dtype=torch.long)
        return t

    def _holding(self) -> tuple:
        core = self.core
        return (self.model.state_of(core.world), core.t, *core.q.values(), *core.values.values())

    def _moved(self) -> bool:
        """Whether the core's state was set by someone else since `store` (a reset of the core itself,
        a world state set): then the next step starts from it, as the core's would."""
        return len(self._held) == 0 or any(x is not y for x, y in zip(self._holding(), self._held))

    # -- the shield --------------------------------------------------------------------------------
    def _pose(self, a: str, action: np.ndarray):
        """The barrier test of the action (`CBFShield._pose_rows`, static layout): whether it needs the
        QP, and what the QP is posed from."""
        g = self._agents[a]
        a_sub = action[g.dims]
        lb, ub = g.s_low - a_sub, g.s_high - a_sub
        vals_pred, jac = self.model.linearize(a, action)
        g.q_buf[0] = self.q[a]
        rhs = g.rhs
        kernels.barrier_test(
            g.q_buf, g.long, g.flt, g.width, self.values[a][None], vals_pred[g.used][None], lb[None], ub[None],
            g.delta, g.keep, g.h, rhs, g.need, g.low_buf,
        )  # fmt: skip
        if not g.need[0]:
            return False, None
        return True, (jac, rhs.copy(), lb, ub, a_sub)

    def _problem(self, a: str, posed):
        """`CBFShield._rows` of the one row (`kernels.assemble`): G (1, K, D), h (1, K), the real rows
        (1, K), lb, ub and the fallback hold (1, D)."""
        g = self._agents[a]
        jac, rhs, lb, ub, a_sub = posed
        b, nd = g.width, len(g.dims)
        out = (
            np.empty((1, b, nd), _F32), np.empty((1, b), _F32), np.empty((1, b), np.bool_),
            np.empty((1, nd), _F32), np.empty((1, nd), _F32), np.empty((1, nd), _F32),
        )  # fmt: skip
        kernels.assemble(
            g.zero, g.q_buf, g.long, g.flt, g.ok, b, np.ascontiguousarray(jac[g.used][None]), g.dims, rhs,
            lb[None], ub[None], a_sub[None], *out,
        )  # fmt: skip
        G, h, sel, lb_ix, ub_ix, hold = out
        return G, h, lb_ix, ub_ix, sel, hold

    def _test(self, g: _Agent, values_t: np.ndarray, sub: np.ndarray, lb, ub, delta) -> bool:
        """`kernels.barrier_test` of one set of conditions: whether the action breaks one (or its
        bounds)."""
        kernels.barrier_test(
            g.q_buf, g.long, g.flt, g.width, values_t, sub, lb, ub, delta, g.keep, g.h, g.rhs, g.need, g.low_buf
        )  # fmt: skip
        return bool(g.need[0])

    def _needs_qp(self, proposed: Mapping[str, np.ndarray]) -> bool:
        """Whether some agent's shield must solve a QP this step with coupled or look-ahead barriers
        (`CBFShield._pose`: its own conditions at the joint prediction, the look-ahead ones, and the
        coupled ones with the others held still, each as `correct_jointly` poses it; `_coupled_need`)."""
        predicted = self.model.shield_values(proposed, self._used, self._joint)  # (agents, 3, U)
        for i, a in enumerate(self.agents):
            g = self._agents[a]
            g.q_buf[0] = self.q[a]
            if _coupled_need(
                g.q_buf, g.long, g.flt, g.width, self.values[a][None], predicted[i], g.used, proposed[a], g.dims,
                g.s_low, g.s_high, g.delta, g.delta_alone, g.keep, self._ahead, g.alone, g.h, g.rhs, g.need,
                g.low_buf,
            ):  # fmt: skip
                return True
        return False

    def _solve_coupled(self, proposed: Mapping[str, np.ndarray]) -> dict[str, tuple[np.ndarray, float, bool]]:
        """`correct_jointly` of one environment with coupled and look-ahead barriers, on NumPy arrays:
        each agent's conditions posed (`_Posed3`), its own QP where a condition breaks and no coupled
        one does, the joint QP where a coupled condition is broken by the RL actions or by the own
        corrections added together, the fallbacks; each agent's action, ‖ā‖ and whether it fell back."""
        agents, t = self.agents, torch.from_numpy
        posed = [_Posed3(self, a, proposed) for a in agents]
        below = min(self._agents[a].shield.config.piqp_below for a in agents)
        joint = any(bool((p.coupled & (p.rhs < 0)).any()) for p in posed)
        corr: list[np.ndarray | None] = [None] * len(agents)
        fell = [False] * len(agents)
        todo = [k for k, p in enumerate(posed) if p.need and not joint]
        for k in todo:
            x, ok = self._solve_one(posed[k].problem(), below, len(todo), posed[k].fallback)
            corr[k], fell[k] = x, not ok
            self.solved["own"] += 1
            self.solved["fallback"] += not ok
        if not joint:  # `_broken_by_corrections`: the own corrections, added, may break a coupled one
            for i, p in enumerate(posed):
                partners = [j for j in range(len(agents)) if j != i and corr[j] is not None]
                if not partners or not any(bool(np.abs(corr[j]).max() > 0) for j in partners):
                    continue
                if not p.coupled.any():
                    continue
                G, h, _lb, _ub, sel, _hold = (t(v) for v in p.problem())
                lhs = torch.zeros_like(h)
                if corr[i] is not None:
                    lhs = lhs + (G @ t(corr[i])[None, :, None])[..., 0]
                for j in partners:
                    g = t(p.cross_block(posed[j]))
                    lhs = lhs + (g @ t(corr[j])[None, :, None])[..., 0]
                if bool((sel & (lhs > h + 1e-6)).any()):
                    joint = True
        if joint:  # `_solve_joint`: one QP over the stacked corrections
            parts = [p.problem() for p in posed]
            widths, dims = [part[0].shape[1] for part in parts], [len(p.g.dims) for p in posed]
            G = np.zeros((1, sum(widths), sum(dims)), dtype=_F32)
            r0 = 0
            for i, p in enumerate(posed):
                c0 = 0
                for j, other in enumerate(posed):
                    block = parts[i][0] if i == j else p.cross_block(other)
                    G[:, r0 : r0 + widths[i], c0 : c0 + dims[j]] = block
                    c0 += dims[j]
                r0 += widths[i]
            problem = (G, *(np.concatenate([part[k] for part in parts], axis=1) for k in range(1, 6)))
            fallback = "recover" if any(p.fallback == "recover" for p in posed) else "hold"
            x, ok = self._solve_one(problem, below, 1, fallback)
            self.solved["joint"] += 1
            self.solved["fallback"] += not ok
            c0 = 0
            for i in range(len(agents)):
                corr[i], fell[i] = x[c0 : c0 + dims[i]], not ok
                c0 += dims[i]
        out = {}
        for k, a in enumerate(agents):
            g = self._agents[a]
            correction = np.zeros(g.action_dim, dtype=_F32)
            if corr[k] is not None:
                correction[g.dims] = corr[k]
            out[a] = (
                proposed[a] + correction,
                norm(correction) if corr[k] is not None else _NO_CORRECTION,
                fell[k],
            )
        return out

    @staticmethod
    def _solve_one(problem, below: int, rows: int, fallback: str) -> tuple[np.ndarray, bool]:
        """One problem solved as `joint._solve` (piqp below `below` rows in all, else the batched
        solver) and `joint._recovered` solve it."""
        t = torch.from_numpy
        if rows < below:
            x, ok = _piqp(*problem)
        else:
            xs, oks = _solve([tuple(t(v) for v in problem)], 0)
            x, ok = xs[0].numpy(), bool(oks[0])
        if not ok and fallback == "recover":
            x = recover(*(t(v) for v in problem))[0].numpy()
        return x.astype(_F32), ok

    def _shield(self, proposed: Mapping[str, np.ndarray]) -> dict[str, tuple[np.ndarray, float, bool]] | None:
        """Each agent's corrected action, ‖ā‖ and whether its QP fell back (`correct_jointly` without
        coupled barriers); None where coupled or look-ahead barriers need a QP (`_needs_qp`)."""
        if self._delegates:
            if self._needs_qp(proposed):
                with single_threaded():
                    return self._solve_coupled(proposed)
            return {a: (proposed[a] + _F32(0.0), _NO_CORRECTION, False) for a in self.agents}
        posed = {a: self._pose(a, proposed[a]) for a in self.agents}
        todo = [a for a in self.agents if posed[a][0]]
        out = {a: (proposed[a], _NO_CORRECTION, False) for a in self.agents}
        if not todo:
            return out
        with single_threaded():
            return self._solve(proposed, posed, todo, out)

    def _solve(self, proposed, posed, todo, out):
        """The QPs of the agents `todo`, solved as `correct_jointly` solves them (piqp on each below
        ``piqp_below`` rows in all, else the batched solver); `out` with their corrected actions."""
        below = min(self._agents[a].shield.config.piqp_below for a in self.agents)
        problems = {}
        for a in todo:
            self._agents[a].q_buf[0] = self.q[a]
            problems[a] = self._problem(a, posed[a][1])
        t = torch.from_numpy
        if len(todo) < below:  # `_solve_each`, on NumPy arrays
            solved = {a: _piqp(*problems[a]) for a in todo}
        else:
            by_width: dict[int, list[str]] = {}
            for a in todo:
                by_width.setdefault(problems[a][0].shape[2], []).append(a)
            solved = {}
            for group in by_width.values():
                x, ok = _solve([tuple(t(v) for v in problems[a]) for a in group], 0)
                solved.update({a: (x[k].numpy(), bool(ok[k])) for k, a in enumerate(group)})
        for a in todo:
            g = self._agents[a]
            x, ok = solved[a]
            if not ok and g.shield.config.fallback == "recover":
                x = recover(*(t(v) for v in problems[a]))[0].numpy()
            correction = np.zeros(g.action_dim, dtype=_F32)
            correction[g.dims] = x.astype(_F32)
            out[a] = (proposed[a] + correction, norm(correction), not ok)
        return out

    # -- the step ----------------------------------------------------------------------------------
    def step(self, actions: Mapping[str, np.ndarray]):
        """One step from every agent's (A,) float32 action: per agent the world features followed by
        the one-hot FSPA state, the reward, terminated, truncated and a `FastInfo` (dicts by agent).
        None, with nothing changed, where the step is the batched core's to take: a step in which the
        world's release guard acts (`SpecCore._keep_hold`), or, with a model of compiled rules (the
        kitchen's), an action that is not finite."""
        if self._moved():
            self.load()
        if all(np.isfinite(a).all() for a in actions.values()):
            return self._step(actions)
        if self._delegates:
            self.delegated += 1
            return None
        with np.errstate(all="ignore"):  # as torch: an inf or NaN action propagates without a warning
            return self._step(actions)

    def _step(self, actions: Mapping[str, np.ndarray]):
        core, model = self.core, self.model
        shielded = self._shield(actions) if core.shield_on else None
        if core.shield_on and shielded is None:
            self.delegated += 1
            return None
        executed = {}
        for a in self.agents:
            g = self._agents[a]
            act = actions[a] if shielded is None else shielded[a][0]
            executed[a] = np.minimum(np.maximum(act, g.low), g.high)
        if core.shield_on and self._guard and model.releases(executed):
            self.delegated += 1
            return None
        model.step(executed)
        self.t += 1
        obs, rewards, terminated, truncated, infos = {}, {}, {}, {}, {}
        for a in self.agents:
            g = self._agents[a]
            values = model.predicates(a)
            q = self.q[a]
            q_next, reward, violated, accepted, cbf_min, cbf, explained = g.after(q, values, executed[a])
            _, size, fell = shielded[a] if shielded is not None else (None, _NO_CORRECTION, False)
            info = {
                "fspa_state": q_next,
                "cbf_values": cbf,
                "cbf_min": math.inf if math.isnan(cbf_min) else cbf_min,
                "shield_correction": float(size),
                "shield_intervened": bool(size > _INTERVENED),  # in float32, as the core's test
                "shield_fallback": fell,
                "accepted": accepted,
                "violation": violated,
            }
            infos[a] = FastInfo(info, q, explained, values)
            self.q[a], self.values[a] = q_next, values
            rewards[a] = reward
            terminated[a] = accepted or bool(g.is_trap[q_next])
            truncated[a] = self.t >= core.horizon and not terminated[a]
            o = np.zeros(g.features + g.num_states, dtype=_F32)
            model.observe(a, o)
            o[g.features + q_next] = 1
            obs[a] = o
        return obs, rewards, terminated, truncated, infos


def _piqp(G, h, lb, ub, sel, hold, tol: float = 1e-6) -> tuple[np.ndarray, bool]:
    """`tltl_bench.rl.joint._solve_each` of one problem (arrays with a leading 1): piqp's answer, or the
    hold where piqp finds none or one that breaks the constraints by more than `tol`."""
    rows = sel[0]
    Gi, hi = G[0][rows].astype(np.float64), h[0][rows].astype(np.float64)
    x = solve_piqp(Gi, hi, lb[0].astype(np.float64), ub[0].astype(np.float64))
    if x is None:
        return hold[0], False
    t = torch.from_numpy
    viol = max(
        float((t(Gi) @ t(x.copy()) - t(hi)).max())
        if rows.any()
        else 0.0,  # torch's matmul, as the core's test
        float((lb[0] - x).max()),
        float((x - ub[0]).max()),
    )
    return (x.astype(_F32), True) if viol <= tol else (hold[0], False)
