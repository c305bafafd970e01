"""The FSPA-guided control-barrier-function shield (paper Eq. 12–16), batched.

At FSPA state q_t the guard into the trap, b(q_t, q_Tr) = ∨_i ∧_j ℓ_ij, is what must stay false. A
clause is false as soon as one of its literals is false, so each clause gets a barrier

    h_i(s) = ρ(s, ¬ℓ_ij*)        with ℓ_ij* the clause's actionable literal that is most false at s_t

(``literals="decisive"``, the default). ``literals="all"`` takes every actionable literal of the clause,
the literal reading of the paper, which asks more than needed (it also keeps true literals true, e.g. it
would push the 2D robot into both A and B at once). Clauses are chosen by ``clauses``: ``"all"`` (the
default: every trap clause, a guarantee for the whole guard) or ``"argmax"`` (the paper's i* = the clause
most likely to fire, all of them on ties). Non-actionable literals get no barrier: the agent cannot move
them.

With the linear end-effector dynamics s_{t+1} = W1 s_t + W2 (a_rl + ā) (Eq. 15), the exponential
discrete-time CBF condition h(s_{t+1}) + (α − 1) h(s_t) ≥ 0 is linearised about the state predicted
under the RL action, ŝ = W1 s_t + W2 a_rl (exact for affine h):

    ā* = argmin ‖ā‖²   s.t.   h(ŝ) + ∇_a h(ŝ) ā ≥ (1 − α) h(s_t),    a_min − a_rl ≤ ā ≤ a_max − a_rl

(applied to h − δ for a small margin δ, `ShieldConfig.margin`, so that barriers stay at least δ > 0; δ
may differ by predicate, e.g. by how far the model is off on it)

solved for the whole batch by `tltl_bench.qp.solve_batch` (checked against piqp). Environments whose
RL action already satisfies every condition are not sent to the solver (ā = 0), and only the rows sent
read the Jacobian; an environment may supply it (and the predicted values) lazily, as the kitchen does
(`tltl_bench.util.lazy`'s `LazyRows` and `LazyColumns`, such as the kitchen's `linearize.LazyJacobian` and `LazyValues`), so that it
is computed for those rows and the barriers' columns only.

**Fallback.** A QP can be infeasible (a barrier already below its margin and unable to get back within
the action bounds in one step, or a model error that has used up the margin). Then the shield
*recovers* (``fallback="recover"``, the default): it takes the correction that breaks the linearised
conditions least, the relaxed QP

    min ‖ā‖² + w‖σ‖²   s.t.   ĝ_k ā + σ_k ≥ r̂_k,  σ ≥ 0,  a_min − a_rl ≤ ā ≤ a_max − a_rl

over the conditions' rows normalised to unit length (ĝ_k = g_k / ‖g_k‖, r̂_k = r_k / ‖g_k‖, so σ is in
action units, w = `RECOVER_WEIGHT`): the action that pushes the barriers back as hard as the bounds
allow. With a carried-over velocity (the kitchen's model, ``p' = p + damping·dt·v + gain·a``) this is
braking away from the barrier, where holding still would let the momentum carry the end effector
across. ``fallback="hold"`` is the earlier rule: ā = −a_rl on the shielded dimensions (zero commanded
velocity, clipped to the bounds), which keeps h(s_{t+1}) = h(s_t) only for a model without momentum.
Every fallback is counted and reported; nothing is raised.

The shield sees only predicate values and their gradients with respect to the action: the environment
supplies them (`tltl_bench.util.autograd.linearize_by_autograd` computes them by autograd from torch predicate and dynamics functions).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from tltl_bench.rl import kernels
from tltl_bench.rl.joint import correct_jointly
from tltl_bench.util import compiled, lazy
from tltl_bench.util.lazy import DeferredFields


class TrapGuards(Protocol):
    """What the shield reads of an automaton (`tltl_bench.rl.product.CompiledFSPA` provides it): the
    clauses of the guards into the trap, b(q, q_Tr), with their literals as predicate columns.

    ``clauses`` lists every clause of every edge (C of them); ``trap_mask`` (Q, C) marks those of the
    edges from q into the trap; ``lit_index``, ``lit_sign`` and ``lit_actionable`` (C, L) give each
    clause's literals: the predicate column, +1 or −1 (0 pads a shorter clause), whether the agent can act
    on it. ``predicates`` names the P columns of the values the shield is given."""

    num_states: int
    predicates: tuple[str, ...]
    clauses: Sequence[object]
    trap_mask: torch.Tensor
    lit_index: torch.Tensor
    lit_sign: torch.Tensor
    lit_actionable: torch.Tensor
    device: torch.device
    dtype: torch.dtype

    def literal_values(self, values: torch.Tensor, clauses: torch.Tensor | None = None) -> torch.Tensor:
        """(N, K, L) the robustness of the literals of `clauses` (N, K) (padding: +RHO_MAX)."""


@dataclass
class ShieldConfig:
    """Settings of the CBF shield.

    Attributes:
        alpha: the CBF rate α ∈ (0, 1]: h may shrink by at most a factor (1 − α) per step.
        action_low, action_high: bounds of the total action a_rl + ā on the shielded dimensions.
        dims: which action dimensions the shield may correct (default: all).
        clauses: ``"all"`` trap clauses or the paper's ``"argmax"`` clause.
        literals: ``"decisive"`` (one barrier per clause) or ``"all"`` actionable literals of a clause.
        fallback: what an infeasible QP gets: ``"recover"`` (the correction that breaks the
            conditions least, pushing the barriers back as hard as the bounds allow) or ``"hold"``
            (ā = −a_rl: zero commanded velocity); see the module docstring.
        margin: the shield keeps each barrier above this small δ ≥ 0 rather than above 0, i.e. it
            enforces the CBF condition on h − δ. With δ = 0 a barrier may decay geometrically towards 0
            and, in floating point, reach it exactly (a robot pressed against a wall). A mapping gives
            δ by predicate: a predicate's key (``"Reached(red)"``) or its name (``"Apart"``, every
            predicate of that name) to δ, ``"*"`` (required) for the others (`margin_of`).
        piqp_below: when fewer QPs than this need solving in a step, each goes to piqp directly (the
            batched solver has a fixed cost of about 0.3 ms per call, piqp about 0.07-0.3 ms per problem
            with the conversions; `make perf` measures both, `benchmarks/bench_qp.py`).
        coupling: ``"joint"`` (the default): a barrier whose predicate depends on several agents'
            actions is kept by one QP over their stacked actions (`correct_jointly`, "Coupled
            barriers"), where the world gives the other agents' Jacobians; ``"per-agent"``: each
            agent's shield treats the other agents as standing still (the earlier rule). A world
            without joint predictions is shielded per agent either way.
        alone: with ``"joint"`` coupling, each agent's share of a coupled barrier must also keep its
            condition with the other agents held still (`correct_jointly`, "Each share alone"), so that
            an agent that moves less than its command (stopped by a contact, slowed at a joint limit)
            cannot leave the other's approach unguarded.
        alone_margin: the alone conditions keep a coupled barrier above this fraction of its margin δ
            (0 to 1): an agent that does not move as the stacked QP counted on lets the barrier into
            the part of its margin kept for the model's error, never to 0 by the model; and one agent
            may still make the other give way (at the rate α(1 − alone_margin)δ a step at the margin).
        lookahead: where the world predicts two steps on (the kitchen), also keep each barrier's
            condition after a further step of zero action (`correct_jointly`, "Look-ahead"), so that
            holding still stays a feasible answer at the next step.
    """

    alpha: float = 0.5
    action_low: float | Sequence[float] = -1.0
    action_high: float | Sequence[float] = 1.0
    dims: Sequence[int] | None = None
    clauses: str = "all"
    literals: str = "decisive"
    margin: float | Mapping[str, float] = 1e-3
    piqp_below: int = 8
    fallback: str = "recover"
    coupling: str = "joint"
    alone: bool = True
    alone_margin: float = 0.5
    lookahead: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.clauses not in ("all", "argmax"):
            raise ValueError(f"clauses must be 'all' or 'argmax', got {self.clauses!r}")
        if self.literals not in ("decisive", "all"):
            raise ValueError(f"literals must be 'decisive' or 'all', got {self.literals!r}")
        if self.fallback not in ("recover", "hold"):
            raise ValueError(f"fallback must be 'recover' or 'hold', got {self.fallback!r}")
        if self.coupling not in ("joint", "per-agent"):
            raise ValueError(f"coupling must be 'joint' or 'per-agent', got {self.coupling!r}")
        if not 0.0 <= self.alone_margin <= 1.0:
            raise ValueError(f"alone_margin must be in [0, 1], got {self.alone_margin}")
        margins = self.margin.values() if isinstance(self.margin, Mapping) else [self.margin]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 for v in margins):
            raise ValueError(
                f"margin must be a number >= 0 or a mapping of them by predicate, got {self.margin!r}"
            )
        if isinstance(self.margin, Mapping) and "*" not in self.margin:
            raise ValueError(
                f"a margin by predicate needs '*' (the margin of the other predicates), got {self.margin!r}"
            )

    def margin_of(self, key: str) -> float:
        """δ of the predicate `key` (``"Apart"``, ``"Reached(red)"``): `margin` by its key, else by its
        name, else ``"*"``; a number is every predicate's."""
        m = self.margin
        if not isinstance(m, Mapping):
            return float(m)
        return float(m.get(key, m.get(key.split("(")[0], m["*"])))


@dataclass
class ShieldResult(DeferredFields):
    """What the shield did for a batch of steps.

    Attributes:
        action: (N, A) the safe action a_rl + ā.
        correction: (N, A) ā.
        correction_norm: (N,) ‖ā‖.
        cbf_values: (N, K) the barrier values h(s_t) (NaN in unused slots); made when first read.
        cbf_min: (N,) the smallest barrier value (+inf where q_t has no trap edge).
        intervened: (N,) the shield changed the action.
        fallback: (N,) the QP was infeasible and the shield fell back (`ShieldConfig.fallback`).
    """

    action: torch.Tensor
    correction: torch.Tensor
    correction_norm: torch.Tensor
    cbf_values: torch.Tensor | Callable[[], torch.Tensor]
    cbf_min: torch.Tensor
    intervened: torch.Tensor
    fallback: torch.Tensor

    # The (N, K) layout of `cbf_values` is made only if it is read (a core reports the barriers at
    # s_{t+1} instead).
    _deferred = ("cbf_values",)


class CBFShield:
    """Batched CBF shield for one agent's automaton (`TrapGuards`: its compiled FSPA)."""

    def __init__(self, compiled: TrapGuards, config: ShieldConfig | None = None) -> None:
        self.compiled = compiled
        self.config = config or ShieldConfig()
        dev = compiled.device
        # Per state, the indices of its trap clauses, padded: (Q, T).
        rows = [torch.nonzero(compiled.trap_mask[q]).flatten().tolist() for q in range(compiled.num_states)]
        width = max((len(r) for r in rows), default=0) or 1
        idx = torch.zeros(compiled.num_states, width, dtype=torch.long)
        valid = torch.zeros(compiled.num_states, width, dtype=torch.bool)
        for q, r in enumerate(rows):
            idx[q, : len(r)] = torch.tensor(r, dtype=torch.long)
            valid[q, : len(r)] = True
        self.trap_clause = idx.to(dev)
        self.trap_valid = valid.to(dev)
        # A clause with no actionable literal cannot be guarded.
        act_any = compiled.lit_actionable.any(dim=1) if compiled.clauses else torch.zeros(0, dtype=torch.bool)
        if compiled.clauses:
            self.trap_valid &= act_any[self.trap_clause]
        # δ of each predicate column (`ShieldConfig.margin_of`); one number for all, where it is one
        self._delta = torch.tensor(
            [self.config.margin_of(k) for k in compiled.predicates], dtype=compiled.dtype
        )
        self._delta = self._delta.to(dev)
        self._uniform = not isinstance(self.config.margin, Mapping)
        self._compile_barriers()
        self._dims: dict[int, torch.Tensor] = {}
        self._bound_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _compile_barriers(self) -> None:
        """Per-state tables of the barriers, when which barriers exist does not depend on the state.

        With ``clauses="all"`` the barriers of q are fixed by q alone if each trap clause has at most one
        actionable literal (then the decisive one is that literal) or if ``literals="all"``. Then a
        barrier is a (column, sign) pair looked up per state, `_static` holds the tables and a step
        reads only the real barriers: (N, B) values with B the most barriers of a state, rather than
        (N, T·L) literals of padded clauses. Barrier slots keep the `_select` layout's order (clause,
        then literal), and `_pos` places them back in it for the reported (N, T·L) values.
        """
        f, cfg = self.compiled, self.config
        self._static = False
        if cfg.clauses != "all" or not f.clauses:
            return
        act = f.lit_actionable.tolist()
        clause, valid = self.trap_clause.tolist(), self.trap_valid.tolist()
        guarded = {c for cs, oks in zip(clause, valid) for c, ok in zip(cs, oks) if ok}
        if cfg.literals == "decisive" and any(sum(act[c]) > 1 for c in guarded):
            return
        width = f.lit_index.shape[1]
        idx, sign = f.lit_index.tolist(), f.lit_sign.tolist()
        entries = [
            [(t * width + j, idx[c][j], -sign[c][j])
             for t, (c, ok) in enumerate(zip(clause[q], valid[q])) if ok
             for j in range(width) if act[c][j]]
            for q in range(f.num_states)
        ]  # fmt: skip
        slots = self.trap_clause.shape[1] * width
        b = max(max(len(e) for e in entries), 1)
        col = torch.zeros(f.num_states, b, dtype=torch.long)
        sgn = torch.zeros(f.num_states, b, dtype=f.dtype)
        ok = torch.zeros(f.num_states, b, dtype=torch.bool)
        pos = torch.zeros(f.num_states, b, dtype=torch.long)
        for q, e in enumerate(entries):
            # Unused barrier slots write their NaN into a layout slot that no barrier of q uses.
            free = sorted(set(range(slots)) - {p for p, _, _ in e})
            for k in range(b):
                if k < len(e):
                    pos[q, k], col[q, k], sgn[q, k] = e[k]
                    ok[q, k] = True
                else:
                    pos[q, k] = free[0]
        dev = f.device
        self._col, self._sign, self._ok, self._pos = col.to(dev), sgn.to(dev), ok.to(dev), pos.to(dev)
        # The predicate columns any barrier reads, and each barrier's place among them: the values at
        # the predicted state are needed in these columns only.
        used = sorted({c for e in entries for _, c, _ in e}) or [0]
        self._used = torch.tensor(used, dtype=torch.long, device=dev)
        place = {c: i for i, c in enumerate(used)}
        col_used = torch.tensor([[place.get(c, 0) for c in row] for row in col.tolist()], dtype=torch.long)
        # One long and one float row per state, so that a step reads them with two lookups: the
        # barriers' columns (of the values, of `_used`) and layout slots; their signs and what an
        # unused slot adds (0 to a used one; +inf to a min, NaN to a reported value).
        self._long = torch.cat([col, col_used, pos], dim=1).to(dev)
        unused = ~ok
        self._float = (
            torch.cat([sgn, torch.where(unused, torch.inf, 0.0), torch.where(unused, torch.nan, 0.0)], dim=1)
            .to(f.dtype)
            .to(dev)
        )
        self._width = b
        self._slots = slots
        self._static = True
        self._host_tables = None  # numpy views of _long and _float, made on first use
        self._delta_used = None  # δ of the `_used` columns, as numpy in each dtype, made on first use

    def _barriers(self, q: torch.Tensor, values_t: torch.Tensor):
        """(cols, sign, sel, pos) of the barriers at q_t; pos is None in the `_select` layout."""
        if self._static:
            return (self._col.index_select(0, q), self._sign.index_select(0, q),
                    self._ok.index_select(0, q), self._pos.index_select(0, q))  # fmt: skip
        return (*self._select(q, values_t), None)

    def _layout(self, h: torch.Tensor, sel: torch.Tensor, pos: torch.Tensor | None, fill: float,
                with_mask: bool = True):  # fmt: skip
        """(N, T·L) barrier values in the `_select` layout (`fill` in unused slots), and its mask."""
        if pos is None:
            return torch.where(sel, h, fill), sel
        n = h.shape[0]
        out = torch.full((n, self._slots), fill, dtype=h.dtype, device=h.device)
        out.scatter_(1, pos, torch.where(sel, h, fill))
        if not with_mask:
            return out, None
        return out, torch.zeros(n, self._slots, dtype=torch.bool, device=h.device).scatter_(1, pos, sel)

    # -- barriers ----------------------------------------------------------------------------------
    def _select(self, q: torch.Tensor, values_t: torch.Tensor):
        """The barriers at q_t: (N, K) predicate column, sign of h (h = sign·f) and validity."""
        f = self.compiled
        cfg = self.config
        clause = self.trap_clause[q]  # (N, T)
        valid = self.trap_valid[q]  # (N, T)
        lit = f.literal_values(values_t, clause)  # (N, T, L): ρ(ℓ) of q_t's trap clauses only
        act = f.lit_actionable[clause]  # (N, T, L)
        h_lit = torch.where(act, -lit, torch.full_like(lit, -torch.inf))  # ρ(¬ℓ) for actionable literals
        if cfg.clauses == "argmax":
            crob = lit.amin(dim=-1)
            crob = torch.where(valid, crob, torch.full_like(crob, -torch.inf))
            top = crob.amax(dim=1, keepdim=True)
            valid = valid & (crob >= top - 1e-9)
        if cfg.literals == "decisive":
            pick = h_lit.argmax(dim=-1, keepdim=True)  # (N, T, 1)
            sel = torch.zeros_like(act).scatter_(-1, pick, True) & act
        else:
            sel = act.clone()
        sel &= valid[..., None]
        cols = f.lit_index[clause]  # (N, T, L)
        sign = -f.lit_sign[clause]  # h = ρ(¬ℓ) = −sign(ℓ)·f
        n = q.shape[0]
        return cols.reshape(n, -1), sign.reshape(n, -1), sel.reshape(n, -1)

    def barrier_values(self, q: torch.Tensor, values: torch.Tensor, values_t: torch.Tensor | None = None):
        """(N, K) barrier values at `values` for the barriers chosen at `values_t` (default the same)."""
        cols, sign, sel, pos = self._barriers(q, values if values_t is None else values_t)
        return self._layout(values.gather(1, cols) * sign, sel, pos, torch.nan)

    def barrier_margins(self, q: torch.Tensor, values_t: torch.Tensor) -> torch.Tensor:
        """(N, K) the margin δ of each barrier chosen at `values_t`, in `barrier_values`' layout (NaN in
        unused slots)."""
        cols, _sign, sel, pos = self._barriers(q, values_t)
        return self._layout(self._delta.to(values_t.dtype)[cols], sel, pos, torch.nan)[0]

    def barriers_at(self, q: torch.Tensor, values: torch.Tensor, lazy: bool = False):
        """`barrier_values` (NaN in unused slots) and `cbf_min` at once, each barrier read once; with
        ``lazy``, the first is a function of no argument that makes the (N, T·L) layout."""
        if self._static:
            h, cbf_min = self._values(q, values)
            layout = lambda: self._scatter_at(h, q)  # noqa: E731
        else:
            cols, sign, sel, pos = self._barriers(q, values)
            h = values.gather(1, cols) * sign
            cbf_min = torch.where(sel, h, torch.inf).amin(dim=1)
            layout = lambda: self._layout(h, sel, pos, torch.nan, with_mask=False)[0]  # noqa: E731
        return (layout if lazy else layout()), cbf_min

    def _tables(self):
        """The static layout's per-state tables as numpy arrays, for the compiled loops."""
        if self._host_tables is None:
            self._host_tables = (compiled.host(self._long), compiled.host(self._float))
        return self._host_tables

    def _values(self, q, values):
        """The static layout's (N, B) barrier values (0 in unused slots) and (N,) least, in one
        compiled pass."""
        if compiled.tensor_route(values):
            return kernels.barrier_values_tensors(q, self._long, self._float, self._width, values)
        v = compiled.host(values)
        n, b = v.shape[0], self._width
        h, cbf_min = np.empty((n, b), dtype=v.dtype), np.empty(n, dtype=v.dtype)
        kernels.barrier_values(compiled.host(q, np.int64), *self._tables(), b, v, h, cbf_min)
        return compiled.back(h, cbf_min, like=values)

    def _assemble(self, ix, q, rows, dims, rhs, lb, ub, a_sub):
        """The static layout's QPs of rows `ix`, in one compiled pass: G (B, K, D) = −sign·(the
        barriers' Jacobian rows, `rows` (B, U, A) over the barriers' columns `_used`, on the shielded
        dimensions `dims`), h (B, K) = rhs (NaN as 0), the real barriers (B, K), the bounds and the
        fallback hold = −a_rl clipped to them (B, D)."""
        if compiled.tensor_route(rows):
            return kernels.assemble_tensors(
                ix, q, self._long, self._float, self._ok, self._width, rows, dims, rhs.to(rows.dtype),
                lb.to(rows.dtype), ub.to(rows.dtype), a_sub.to(rows.dtype),
            )  # fmt: skip
        r = compiled.host(rows)
        B, b, nd = len(ix), self._width, len(dims)
        out = (
            np.empty((B, b, nd), dtype=r.dtype),
            np.empty((B, b), dtype=r.dtype),
            np.empty((B, b), dtype=np.bool_),
            np.empty((B, nd), dtype=r.dtype),
            np.empty((B, nd), dtype=r.dtype),
            np.empty((B, nd), dtype=r.dtype),
        )
        host, same = compiled.host, lambda t: compiled.host(t.to(rows.dtype))
        kernels.assemble(
            host(ix, np.int64), host(q, np.int64), *self._tables(), host(self._ok), b, r,
            host(dims, np.int64), same(rhs), same(lb), same(ub), same(a_sub), *out,
        )  # fmt: skip
        return compiled.back(*out, like=rows)

    def _test(self, q, values_t, sub, lb, ub, scale: float = 1.0):
        """The static layout's barrier test, in one compiled pass: (N, B) h(s_t) and the linearised
        condition's right side rhs (jac·ā ≥ −rhs; 0 in unused slots), and (N,) whether a row needs
        the QP (a condition broken, or the action out of its own bounds) and its smallest barrier; the
        margins δ times `scale`."""
        cfg, b = self.config, self._width
        if compiled.tensor_route(values_t):
            delta = self._delta.index_select(0, self._used).to(values_t.dtype)
            keep = float(np.asarray(1.0 - cfg.alpha, dtype=str(values_t.dtype).removeprefix("torch.")))
            return kernels.barrier_test_tensors(
                q, self._long, self._float, b, values_t, sub.to(values_t.dtype), lb, ub,
                delta * scale if scale != 1.0 else delta, keep,
            )  # fmt: skip
        vt, vp = compiled.host(values_t), compiled.host(sub.to(values_t.dtype))
        n = vt.shape[0]
        h_t, rhs = np.empty((n, b), dtype=vt.dtype), np.empty((n, b), dtype=vt.dtype)
        need, cbf_min = np.empty(n, dtype=np.bool_), np.empty(n, dtype=vt.dtype)
        one = vt.dtype.type  # the constants in the values' dtype, as the tensor formulas have them
        if self._delta_used is None or self._delta_used.dtype != vt.dtype:
            self._delta_used = compiled.host(self._delta.index_select(0, self._used).cpu()).astype(vt.dtype)
        kernels.barrier_test(
            compiled.host(q, np.int64), *self._tables(), b, vt, vp, compiled.host(lb),
            compiled.host(ub), self._delta_used * one(scale) if scale != 1.0 else self._delta_used,
            one(1.0 - cfg.alpha), h_t, rhs, need, cbf_min,
        )  # fmt: skip
        return compiled.back(h_t, rhs, need, cbf_min, like=values_t)

    def _scatter_at(self, h: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """`_scatter` of the static layout's barrier values h at states q."""
        return self._scatter(h, self._long.index_select(0, q), self._float.index_select(0, q))

    def _scatter(self, h: torch.Tensor, long: torch.Tensor, flt: torch.Tensor) -> torch.Tensor:
        """(N, T·L) the `_select` layout of per-state barrier values h (NaN in unused slots)."""
        b = self._width
        out = torch.full((h.shape[0], self._slots), torch.nan, dtype=h.dtype, device=h.device)
        return out.scatter_(1, long[:, 2 * b :], h + flt[:, 2 * b :])

    def cbf_min(self, q: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """(N,) the smallest barrier value at q (+inf where q has no trap edge to guard)."""
        cols, sign, sel, _ = self._barriers(q, values)
        h = values.gather(1, cols) * sign
        return torch.where(sel, h, torch.inf).amin(dim=1)

    # -- the QP ------------------------------------------------------------------------------------
    def correct(
        self,
        q: torch.Tensor,
        action: torch.Tensor,
        values_t: torch.Tensor,
        values_pred: torch.Tensor,
        jac_pred: torch.Tensor,
        ahead: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> ShieldResult:
        """Correct a batch of RL actions so that no trap edge can fire.

        Args:
            q: (N,) FSPA states q_t.
            action: (N, A) RL actions a_rl.
            values_t: (N, P) predicate values at s_t.
            values_pred: (N, P) predicate values at ŝ, the state predicted under a_rl.
            jac_pred: (N, P, A) their gradients with respect to the action at ŝ.
            ahead: optional (values, jacobian) at the state one step further, with zero action then
                (the look-ahead conditions, `correct_jointly`).
        """
        return correct_jointly([(self, q, action, values_t, values_pred, jac_pred, ahead)])[0]

    def _pose(self, q, action, values_t, values_pred, jac_pred, ahead=None, alone=None) -> _Posed:
        """The barrier test of every row: which rows' RL action breaks a linearised barrier condition
        (or its bounds), and what `_rows` needs to pose the QP of any row; with `ahead`, the
        look-ahead conditions too, and with `alone` the coupled barriers' conditions with the other
        agents held still (`correct_jointly`)."""
        posed = self._pose_rows(q, action, values_t, values_pred, jac_pred)
        if alone is not None:
            values_alone, jac_alone, columns = alone
            posed.alone = self._pose_rows(q, action, values_t, values_alone, jac_alone, slots=posed.slots,
                                          scale=self.config.alone_margin)  # fmt: skip
            posed.alone_columns = torch.as_tensor(columns, dtype=torch.long)
            posed.need = posed.need | posed.alone.need
        if ahead is None:
            return posed
        values_ahead, jac_ahead = ahead
        keep = 1.0 - self.config.alpha
        # h(ŝ₂) − δ ≥ (1 − α)(h(ŝ₁) − δ): the one-step prediction takes the place of s_t, and the rows'
        # gradient is ∇h(ŝ₂) − (1 − α)∇h(ŝ₁).
        if self._static:
            sub = lazy.columns(values_pred, self._used)
            first = torch.zeros(sub.shape[0], len(self.compiled.predicates), dtype=sub.dtype)
            first[:, self._used] = sub
        else:
            first = lazy.whole(values_pred)
        posed.ahead = self._pose_rows(
            q, action, first, values_ahead, lazy.RowsDifference(jac_ahead, jac_pred, keep), slots=posed.slots
        )
        posed.need = posed.need | posed.ahead.need
        return posed

    def _pose_rows(
        self, q, action, values_t, values_pred, jac_pred, slots=None, scale: float = 1.0
    ) -> _Posed:
        """`_pose` of one set of conditions; `slots` (the general layout's barriers) fixes which
        barriers they are, else they are chosen at `values_t`; the margins δ times `scale`."""
        cfg = self.config
        a_dim = action.shape[1]
        dims = self._dims.get(a_dim)
        if dims is None:
            dims = torch.arange(a_dim) if cfg.dims is None else torch.as_tensor(cfg.dims, dtype=torch.long)
            dims = self._dims.setdefault(a_dim, dims.to(action.device))
        low, high = self._bounds(len(dims), action.dtype, action.device)
        a_sub = action.index_select(1, dims)
        lb = low - a_sub
        ub = high - a_sub
        if self._static:
            # Only the barriers' columns of the predicted values are read; lazy values (an
            # environment's, e.g. the kitchen's) compute just those.
            sub = lazy.columns(values_pred, self._used)
            h_t, rhs, need, cbf_min = self._test(q, values_t, sub, lb, ub, scale)  # need: jac·ā ≥ −rhs
            h_show = lambda: self._scatter_at(h_t, q)  # noqa: E731
            slots = None
        else:
            if slots is None:
                cols, sign, sel, pos = self._barriers(q, values_t)
            else:
                (cols, sign, sel), pos = slots, None
            h_t = values_t.gather(1, cols) * sign
            h_pred = values_pred.gather(1, cols) * sign
            delta = (float(cfg.margin) if self._uniform else self._delta.to(h_t.dtype)[cols]) * scale
            rhs = (h_pred - delta) - (1.0 - cfg.alpha) * (h_t - delta)  # need: jac·ā ≥ −rhs
            need = (sel & (rhs < 0)).any(dim=1)
            # Actions out of their own bounds are clipped as part of the shield's correction.
            need |= ((lb > 0) | (ub < 0)).any(dim=1)
            cbf_min = torch.where(sel, h_t, torch.inf).amin(dim=1)
            h_show, _ = self._layout(h_t, sel, pos, torch.nan, with_mask=False)
            slots = (cols, sign, sel)
        return _Posed(self, action, dims, h_show, cbf_min, need, q, rhs, lb, ub, a_sub, jac_pred, slots)

    def _bounds(self, d: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """(d,) the bounds of the total action on the shielded dimensions, as tensors (made once per
        dtype and device: a tensor made from numbers in a step is a copy the device waits for)."""
        key = (d, dtype, device)
        got = self._bound_cache.get(key)
        if got is None:
            cfg = self.config
            got = tuple(torch.as_tensor(v, dtype=dtype, device=device).expand(d)
                        for v in (cfg.action_low, cfg.action_high))  # fmt: skip
            self._bound_cache[key] = got
        return got

    def _rows(self, posed: _Posed, ix: torch.Tensor):
        """The QPs of rows `ix`: G (B, K, D), h (B, K) with G ā ≤ h the linearised conditions on the
        shielded dimensions (the look-ahead ones after the others), the bounds lb, ub (B, D), the real
        rows of G (B, K) and the fallback hold = −a_rl clipped to the bounds (B, D); in the order
        `solve_batch` and `recover` take."""
        G, h, lb, ub, sel, hold = self._rows_of(posed, ix)
        if posed.ahead is None and posed.alone is None:
            return G, h, lb, ub, sel, hold
        Gs, hs, sels = [G], [h], [sel]
        if posed.ahead is not None:
            G2, h2, _lb, _ub, sel2, _hold = self._rows_of(posed.ahead, ix)
            Gs.append(G2), hs.append(h2), sels.append(sel2)
        if posed.alone is not None:
            G3, h3, _lb, _ub, sel3, _hold = self._rows_of(posed.alone, ix)
            # Only the coupled barriers' conditions: the others' are the first set's, repeated.
            cols = self._slots_of(posed.alone, ix)[0]
            Gs.append(G3), hs.append(h3), sels.append(sel3 & torch.isin(cols, posed.alone_columns))
        return torch.cat(Gs, dim=1), torch.cat(hs, dim=1), lb, ub, torch.cat(sels, dim=1), hold

    def _rows_of(self, posed: _Posed, ix: torch.Tensor):
        p = posed
        if self._static:
            # Only the rows posed read the Jacobian: (B, U, A) of the barrier columns. A lazy Jacobian
            # (an environment's, e.g. the kitchen's) computes just these rows and columns.
            rows = lazy.rows(p.jac, ix, self._used)
            G, h, sel, lb, ub, hold = self._assemble(ix, p.q, rows, p.dims, p.rhs, p.lb, p.ub, p.a_sub)
            return G, h, lb, ub, sel, hold
        cols, sign, sel = p.slots
        rows = lazy.rows(p.jac, ix)
        sub, sign_ix, sel_ix = (t.index_select(0, ix) for t in (cols, sign, sel))
        # The barriers' rows of the Jacobian with their signs, in one gather from [J, −J] (a
        # product broadcast over the short last axis is very slow on CPU).
        jac = rows.index_select(2, p.dims)
        flip = (sign_ix < 0).long() * jac.shape[1]
        jac = torch.cat([jac, -jac], dim=1).gather(1, (sub + flip)[..., None].expand(-1, -1, len(p.dims)))
        lb, ub = p.lb.index_select(0, ix), p.ub.index_select(0, ix)
        hold = (-p.a_sub.index_select(0, ix)).clamp(lb, ub)
        return -jac, torch.nan_to_num(p.rhs.index_select(0, ix), nan=0.0), lb, ub, sel_ix, hold

    def _barrier_slots(self, posed: _Posed, ix: torch.Tensor | None = None):
        """(predicate column, sign of h, real) (B, K) of each barrier slot of rows `ix` (all rows by
        default), in the order of `_rows`' G (the look-ahead and the alone conditions repeat the
        barriers)."""
        one = self._slots_of(posed, ix)
        times = 1 + (posed.ahead is not None) + (posed.alone is not None)
        if times == 1:
            return one
        return tuple(torch.cat([t] * times, dim=1) for t in one)

    def _slots_of(self, posed: _Posed, ix: torch.Tensor | None = None):
        if self._static:
            q = posed.q if ix is None else posed.q.index_select(0, ix)
            return self._col.index_select(0, q), self._sign.index_select(0, q), self._ok.index_select(0, q)
        if ix is None:
            return posed.slots
        return tuple(t.index_select(0, ix) for t in posed.slots)

    def _finish(
        self, posed: _Posed, corr: torch.Tensor | None, fallback: torch.Tensor | None
    ) -> ShieldResult:
        """The shield's result from the corrections `corr` (N, D) on the shielded dimensions (None: no
        row corrected) and the rows whose QP was infeasible."""
        action, dims = posed.action, posed.dims
        n = action.shape[0]
        correction = torch.zeros_like(action)
        if corr is not None:
            correction[:, dims] = corr.to(action.dtype)
            norm = torch.linalg.vector_norm(correction, dim=1)
        else:
            norm = torch.zeros(n, dtype=correction.dtype, device=action.device)
        if fallback is None:
            fallback = torch.zeros(n, dtype=torch.bool, device=action.device)
        return ShieldResult(
            action=action + correction,
            correction=correction,
            correction_norm=norm,
            cbf_values=posed.h_show,
            cbf_min=posed.cbf_min,
            intervened=norm > 1e-7,
            fallback=fallback,
        )


@dataclass
class _Posed:
    """One shield's barrier test of a step (`CBFShield._pose`): `need` (N,) the rows whose RL action
    breaks a linearised condition or its bounds, and what `CBFShield._rows` poses any row's QP from
    (the conditions' right sides `rhs`, the bounds, the action on the shielded dimensions, the
    Jacobian, and in the general layout the barriers' columns, signs and validity)."""

    shield: CBFShield
    action: torch.Tensor
    dims: torch.Tensor
    h_show: object
    cbf_min: torch.Tensor
    need: torch.Tensor
    q: torch.Tensor
    rhs: torch.Tensor
    lb: torch.Tensor
    ub: torch.Tensor
    a_sub: torch.Tensor
    jac: object
    slots: tuple | None
    ahead: _Posed | None = None
    alone: _Posed | None = None
    alone_columns: torch.Tensor | None = None

    def all_rhs(self) -> torch.Tensor:
        """(N, K) the conditions' right sides in `CBFShield._rows`' order (the look-ahead ones, then
        the alone ones, last)."""
        parts = [p.rhs for p in (self, self.ahead, self.alone) if p is not None]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
