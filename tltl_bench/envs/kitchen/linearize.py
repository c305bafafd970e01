"""The shield's linearisation of the kitchen's predicates: values at a predicted state and their Jacobian.

`linearize_plan` gives a plan's values at a state `KitchenState.predict` made and their derivatives by the
action, exact where the families have derivatives (`PredicateFamily.grad`) and by central differences
elsewhere; `linearize_joint` adds the derivatives by the other robots' actions in the columns that
couple them (``Apart``). Both are lazy (`LazyValues`, `LazyJacobian`): the shield reads only its
barriers' columns, and only the rows it poses a QP for.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import torch

from tltl_bench.envs.kitchen.predicates import FAMILIES, PredicatePlan
from tltl_bench.envs.kitchen.state import KitchenState, Prediction
from tltl_bench.logic.ast import parse_key
from tltl_bench.util import compiled

FD_STEP = 1e-3
"""The central-difference step of `linearize_plan`: 1 mm of end-effector displacement, 0.001 of gripper."""


class _Lazy:
    """An (N, ...) tensor computed only when read, whole (`materialize`) or in parts (the subclasses):
    the protocols `tltl_bench.util.lazy.LazyColumns` and `LazyRows`, read through that module's
    helpers (`columns`, `rows`, `whole`). Not a tensor: an operation on it is an error, not a silent
    evaluation of the whole."""

    def __init__(self, shape: tuple[int, ...], dtype: torch.dtype, compute) -> None:
        self.shape = torch.Size(shape)
        self.dtype = dtype
        self._compute = compute
        self._full: torch.Tensor | None = None

    def materialize(self) -> torch.Tensor:
        """The whole tensor as a plain tensor (computed once)."""
        if self._full is None:
            self._full = self._compute(None)
        return self._full

    def __repr__(self) -> str:
        return f"{type(self).__name__}({tuple(self.shape)}, {self.dtype})"


class LazyJacobian(_Lazy):
    """An (N, P, A) Jacobian whose rows are computed when read (`LazyRows`).

    The CBF shield reads the Jacobian only for the environments whose RL action breaks a linearised
    barrier condition, and only in its barriers' columns; `rows` computes just those. Each entry is
    computed on its own, so `rows(ix, cols)` equals the whole tensor's entries.
    """

    def rows(self, ix: torch.Tensor, cols: torch.Tensor | None = None) -> torch.Tensor:
        """(len(ix), P, A) the Jacobian of environments `ix`, a plain tensor; with `cols`, (len(ix),
        len(cols), A): just the derivatives of those predicate columns."""
        if self._full is not None:
            out = self._full.index_select(0, ix)
            return out if cols is None else out.index_select(1, cols)
        return self._compute(ix, cols)


class LazyValues(_Lazy):
    """(N, P) predicate values whose columns can be computed alone (`LazyColumns`).

    The CBF shield reads the values at the predicted state only in the columns of its barriers (the
    safe box, the grill, the other robot); `columns` evaluates just those predicates' families. Each
    predicate is computed on its own, so `columns(cols)` equals the whole tensor's columns `cols`.
    """

    def columns(self, cols: torch.Tensor) -> torch.Tensor:
        """(N, len(cols)) the values of predicate columns `cols`, a plain tensor."""
        return self._full.index_select(1, cols) if self._full is not None else self._compute(cols)

    def less_margin(self, margin: torch.Tensor) -> LazyValues:
        """These values less `margin` (P,), still computed by column when read (the same numbers as
        ``values - margin``, entry by entry)."""

        def compute(cols: torch.Tensor | None) -> torch.Tensor:
            if cols is None:
                return self.materialize() - margin
            return self.columns(cols) - margin.index_select(0, cols)

        return LazyValues(self.shape, self.dtype, compute)


def linearize_plan(plan: PredicatePlan, state: KitchenState, agent: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, P) predicate values at a predicted state and (N, P, A) their derivatives by the action.

    The state must come from `KitchenState.predict` (its `origin` says how). The Jacobian with respect
    to z = (Δp, g') (see `Prediction`) is exact where every family of the predicates asked for has
    exact derivatives (`PredicateFamily.grad`: the shield's barriers do), else taken by central
    differences, the plan evaluated on copies of the state with z ± `FD_STEP` along each axis; it is
    chained to the action. The values are exact; the
    derivatives are exact for the affine predicates (the safe box, the gripper, each face of `On`) up to
    float32 rounding (≈ 1e-5), within O(FD_STEP²) for the distances, and an average of the one-sided
    slopes within `FD_STEP` of a kink (a min, an |·|).

    Both are computed when used: the values are `LazyValues` (the shield reads only its barriers'
    columns), the Jacobian a `LazyJacobian` (the shield reads only the rows of the environments it
    corrects, in its barriers' columns; 8 evaluations of those predicates per row). Used as tensors,
    `tltl_bench.util.lazy.whole` computes them whole.
    """
    pred: Prediction = state.origin
    base, n, p = pred.base, state.num_envs, len(plan.keys)
    a_dim = pred.action.shape[1]
    with torch.no_grad():
        dp = state.eef_pos[agent] - base.eef_pos[agent]
        grip = state.gripper[agent].detach()
    moved_state = _moved(base, agent, dp, grip)
    grip_slope = pred.grip_slope.detach()
    dtype = plan.library.dtype

    known: dict[tuple[int, ...], torch.Tensor] = {}  # values computed by column set (the shield's barriers)

    def compute_columns(cols: torch.Tensor | None) -> torch.Tensor:
        with torch.no_grad():
            if cols is None:
                return plan(moved_state, agent)
            key = compiled.key_of(cols)
            if key not in known:
                known[key] = plan.subplan(cols)(moved_state, agent)
            return known[key]

    def compute_rows(ix: torch.Tensor | None, cols: torch.Tensor | None = None) -> torch.Tensor:
        ix = torch.arange(n) if ix is None else ix
        cols = torch.arange(p) if cols is None else cols
        b = ix.shape[0]
        if b == 0:
            return torch.zeros(b, len(cols), a_dim, dtype=dtype)
        whole = b == n
        part = plan.subplan(cols)
        with torch.no_grad():
            if part.exact_gradient:  # a few operations on every row beat 8 evaluations on b of them
                g = part.gradient(moved_state, agent, known.get(compiled.key_of(cols)))
                jz = g if whole else g.index_select(0, ix)
            else:
                jz = torch.zeros(b, len(cols), 4, dtype=dtype)
                at_exact = plan.exact.index_select(0, cols)
                if bool(at_exact.any()):
                    k = torch.nonzero(at_exact).flatten()
                    g = plan.subplan(cols.index_select(0, k)).gradient(moved_state, agent)
                    jz[:, k] = g if whole else g.index_select(0, ix)
                k = torch.nonzero(~at_exact).flatten()
                z = torch.cat([dp, grip[:, None]], dim=1)
                jz[:, k] = _central_differences(
                    plan.subplan(cols.index_select(0, k)), base, agent, z, ix, whole
                )
            slope = grip_slope if whole else grip_slope.index_select(0, ix)
            jac = torch.zeros(b, len(cols), a_dim, dtype=dtype)
            torch.mul(jz[..., :3], pred.gain, out=jac[..., :3])  # written in place: no temporaries
            torch.mul(jz[..., 3], slope[:, None], out=jac[..., 6])
        return jac

    return LazyValues((n, p), dtype, compute_columns), LazyJacobian((n, p, a_dim), dtype, compute_rows)


def _central_differences(
    part: PredicatePlan,
    base: KitchenState,
    agent: str,
    z: torch.Tensor,
    ix: torch.Tensor,
    whole: bool,
    reader: str | None = None,
) -> torch.Tensor:
    """(b, P, 4) the derivatives of `part` (evaluated for `reader`, default `agent`) by `agent`'s z at
    rows `ix`: the plan evaluated on 8 copies of those rows with z ± `FD_STEP` along each axis."""
    b, p = ix.shape[0], len(part.keys)
    sub = base if whole else base.map(lambda x: x.index_select(0, ix))
    zb = z if whole else z.index_select(0, ix)
    step = torch.eye(4, dtype=z.dtype) * FD_STEP
    offsets = torch.cat([step, -step])  # (8, 4), copies offset-major: copy k of row i is k·b + i
    zs = (zb[None] + offsets[:, None, :]).reshape(8 * b, 4)
    if b == 1:  # a view, not a copy
        rep = sub.map(lambda x: x.expand(8, *x.shape[1:]))
    else:
        rep = sub.map(lambda x: x.repeat(8, *([1] * (x.dim() - 1))))
    moved = part(_moved(rep, agent, zs[:, :3], zs[:, 3]), reader or agent).reshape(8, b, p)
    return ((moved[:4] - moved[4:]) / (2 * FD_STEP)).permute(1, 2, 0)


def _moved(base: KitchenState, agent: str, dp: torch.Tensor, grip: torch.Tensor) -> KitchenState:
    """`base` with the agent's end effector displaced by dp (attached objects too, computed on the rows
    that hold anything: `KitchenState.carried`) and its gripper at `grip`."""
    return replace(
        base,
        eef_pos={**base.eef_pos, agent: base.eef_pos[agent] + dp},
        gripper={**base.gripper, agent: grip},
        obj_pos=base.carried(base.attached[agent], dp),
    )


def coupled_columns(plan: PredicatePlan) -> torch.Tensor:
    """The columns of `plan` whose family couples the robots (`PredicateFamily.couples`)."""
    flags = [FAMILIES[parse_key(k)[0]].couples for k in plan.keys]
    return torch.tensor([i for i, f in enumerate(flags) if f], dtype=torch.long)


def linearize_joint(
    world, agent: str, state: KitchenState, actions: Mapping[str, torch.Tensor], ahead: bool = False,
    joint: bool = True,
):  # fmt: skip
    """`agent`'s predicates at the state predicted under every robot's action, their Jacobian by its own
    action, and by each other robot's action in the columns that couple them.

    The other robots are predicted first (their linear models, `world.dynamics`), then `agent`, so the
    values and the own Jacobian are `linearize_plan`'s at that joint prediction. The cross Jacobians are
    taken by central differences in the other robot's z (its displacement, which what it holds
    shares, and its gripper; see `linearize_plan`) and chained to its action; they are computed when read
    (`LazyJacobian`: the shield reads the rows of the environments it corrects jointly, in the
    coupled columns). With `ahead`, every robot is predicted two steps on, its action and then a step
    of zero action (`Dynamics.ahead`: the shield's look-ahead). Without `joint`, the other robots are
    held still (the per-agent rule) and there are no cross Jacobians.
    Returns ``(values, jacobian, {other: cross_jacobian})``.
    """

    def constants(a):
        d = world.dynamics[a]
        gain, damping = d.ahead() if ahead else (d.gain, d.damping)
        return gain, damping, d.dt, world.layout.gripper_rate

    others = [b for b in world.agents if b != agent] if joint else []
    base, slopes = state, {}
    for b in others:
        base = base.predict(b, actions[b].detach(), *constants(b))
        slopes[b] = (base.origin.gain, base.origin.grip_slope.detach())
    predicted = base.predict(agent, actions[agent].detach(), *constants(agent))
    plan = world.plans[agent]
    values, jac = linearize_plan(plan, predicted, agent)
    n, p = predicted.num_envs, len(plan.keys)
    cross = {}
    for b in others:
        a_dim = actions[b].shape[1]
        gain, slope = slopes[b]

        def compute_rows(ix, cols=None, b=b, a_dim=a_dim, gain=gain, slope=slope):
            ix = torch.arange(n) if ix is None else ix
            cols = torch.arange(p) if cols is None else cols
            out = torch.zeros(len(ix), len(cols), a_dim, dtype=plan.library.dtype)
            if len(ix) == 0 or len(cols) == 0:
                return out
            with torch.no_grad():
                z = torch.cat([torch.zeros(n, 3, dtype=out.dtype), predicted.gripper[b][:, None]], dim=1)
                jz = _central_differences(plan.subplan(cols), predicted, b, z, ix, len(ix) == n, reader=agent)
                torch.mul(jz[..., :3], gain, out=out[..., :3])
                torch.mul(jz[..., 3], slope.index_select(0, ix)[:, None], out=out[..., 6])
            return out

        cross[b] = LazyJacobian((n, p, a_dim), plan.library.dtype, compute_rows)
    return values, jac, cross


__all__ = ["FD_STEP", "LazyJacobian", "LazyValues", "coupled_columns", "linearize_joint", "linearize_plan"]
