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

(applied to h − δ for a small margin δ, `ShieldConfig.margin`, so that barriers stay at least δ > 0)

solved for the whole batch by `tltl_bench.rl.qp.solve_batch` (checked against piqp). Environments whose
RL action already satisfies every condition are not sent to the solver (ā = 0).

**Fallback.** A QP can be infeasible (a barrier already negative and unable to recover within the
action bounds). Then the shield *holds*: ā = −a_rl on the shielded dimensions (zero commanded
end-effector velocity, clipped to the bounds), which under Eq. 15's dynamics keeps h(s_{t+1}) = h(s_t),
so no barrier gets worse. Every fallback is counted and reported; nothing is raised.

The shield sees only predicate values and their gradients with respect to the action: the environment
supplies them (`linearize` computes them by autograd from torch predicate and dynamics functions).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from tltl_bench.rl.product import CompiledFSPA
from tltl_bench.rl.qp import solve_batch, solve_piqp


@dataclass
class ShieldConfig:
    """Settings of the CBF shield.

    Attributes:
        alpha: the CBF rate α ∈ (0, 1]: h may shrink by at most a factor (1 − α) per step.
        action_low, action_high: bounds of the total action a_rl + ā on the shielded dimensions.
        dims: which action dimensions the shield may correct (default: all).
        clauses: ``"all"`` trap clauses or the paper's ``"argmax"`` clause.
        literals: ``"decisive"`` (one barrier per clause) or ``"all"`` actionable literals of a clause.
        margin: the shield keeps each barrier above this small δ ≥ 0 rather than above 0, i.e. it
            enforces the CBF condition on h − δ. With δ = 0 a barrier may decay geometrically towards 0
            and, in floating point, reach it exactly (a robot pressed against a wall).
        piqp_below: when fewer QPs than this need solving in a step, each goes to piqp directly (the
            batched solver has a fixed cost of a few ms per step, about 40-80 µs per problem for piqp;
            `make perf` measures the crossover, `benchmarks/bench_qp.py`).
    """

    alpha: float = 0.5
    action_low: float | Sequence[float] = -1.0
    action_high: float | Sequence[float] = 1.0
    dims: Sequence[int] | None = None
    clauses: str = "all"
    literals: str = "decisive"
    margin: float = 1e-3
    piqp_below: int = 128

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.clauses not in ("all", "argmax"):
            raise ValueError(f"clauses must be 'all' or 'argmax', got {self.clauses!r}")
        if self.literals not in ("decisive", "all"):
            raise ValueError(f"literals must be 'decisive' or 'all', got {self.literals!r}")


@dataclass
class ShieldResult:
    """What the shield did for a batch of steps.

    Attributes:
        action: (N, A) the safe action a_rl + ā.
        correction: (N, A) ā.
        correction_norm: (N,) ‖ā‖.
        cbf_values: (N, K) the barrier values h(s_t) (NaN in unused slots).
        cbf_min: (N,) the smallest barrier value (+inf where q_t has no trap edge).
        intervened: (N,) the shield changed the action.
        fallback: (N,) the QP was infeasible and the shield held instead.
    """

    action: torch.Tensor
    correction: torch.Tensor
    correction_norm: torch.Tensor
    cbf_values: torch.Tensor
    cbf_min: torch.Tensor
    intervened: torch.Tensor
    fallback: torch.Tensor


class CBFShield:
    """Batched CBF shield for one agent's compiled FSPA."""

    def __init__(self, compiled: CompiledFSPA, config: ShieldConfig | None = None) -> None:
        self.fspa = compiled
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

    # -- barriers ----------------------------------------------------------------------------------
    def _select(self, q: torch.Tensor, values_t: torch.Tensor):
        """The barriers at q_t: (N, K) predicate column, sign of h (h = sign·f) and validity."""
        f = self.fspa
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
        cols, sign, sel = self._select(q, values if values_t is None else values_t)
        h = values.gather(1, cols) * sign
        return torch.where(sel, h, torch.full_like(h, torch.nan)), sel

    def cbf_min(self, q: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """(N,) the smallest barrier value at q (+inf where q has no trap edge to guard)."""
        h, sel = self.barrier_values(q, values)
        return torch.where(sel, h, torch.full_like(h, torch.inf)).amin(dim=1)

    # -- the QP ------------------------------------------------------------------------------------
    def correct(
        self,
        q: torch.Tensor,
        action: torch.Tensor,
        values_t: torch.Tensor,
        values_pred: torch.Tensor,
        jac_pred: torch.Tensor,
    ) -> ShieldResult:
        """Correct a batch of RL actions so that no trap edge can fire.

        Args:
            q: (N,) FSPA states q_t.
            action: (N, A) RL actions a_rl.
            values_t: (N, P) predicate values at s_t.
            values_pred: (N, P) predicate values at ŝ, the state predicted under a_rl.
            jac_pred: (N, P, A) their gradients with respect to the action at ŝ.
        """
        cfg = self.config
        n, a_dim = action.shape
        dims = torch.arange(a_dim, device=action.device) if cfg.dims is None else torch.as_tensor(cfg.dims)
        cols, sign, sel = self._select(q, values_t)
        h_t = values_t.gather(1, cols) * sign
        h_pred = values_pred.gather(1, cols) * sign
        jac = jac_pred.gather(1, cols[..., None].expand(-1, -1, a_dim)) * sign[..., None]  # (N, K, A)
        jac = jac[..., dims]
        delta = cfg.margin
        rhs = (h_pred - delta) - (1.0 - cfg.alpha) * (h_t - delta)  # need: jac·ā ≥ −rhs
        dtype = action.dtype
        low = torch.as_tensor(cfg.action_low, dtype=dtype, device=action.device).expand(len(dims))
        high = torch.as_tensor(cfg.action_high, dtype=dtype, device=action.device).expand(len(dims))
        a_sub = action[:, dims]
        lb = low - a_sub
        ub = high - a_sub
        violated = sel & (rhs < 0)
        need = violated.any(dim=1)
        # Actions out of their own bounds are clipped as part of the shield's correction.
        out_of_box = ((lb > 0) | (ub < 0)).any(dim=1)
        need |= out_of_box
        corr = torch.zeros_like(a_sub)
        fallback = torch.zeros(n, dtype=torch.bool, device=action.device)
        if bool(need.any()):
            ix = torch.nonzero(need).flatten()
            hold = (-a_sub[ix]).clamp(lb[ix], ub[ix])
            G, h = -jac[ix], torch.nan_to_num(rhs[ix], nan=0.0)
            if len(ix) < cfg.piqp_below:
                x, ok = _solve_each(G, h, lb[ix], ub[ix], sel[ix], hold)
            else:
                res = solve_batch(G, h, lb[ix], ub[ix], mask=sel[ix], fallback=hold)
                x, ok = res.x, res.feasible
            corr[ix] = x.to(dtype)
            fallback[ix] = ~ok
        correction = torch.zeros_like(action)
        correction[:, dims] = corr
        h_show = torch.where(sel, h_t, torch.full_like(h_t, torch.nan))
        cbf_min = torch.where(sel, h_t, torch.full_like(h_t, torch.inf)).amin(dim=1)
        norm = torch.linalg.vector_norm(correction, dim=1)
        return ShieldResult(
            action=action + correction,
            correction=correction,
            correction_norm=norm,
            cbf_values=h_show,
            cbf_min=cbf_min,
            intervened=norm > 1e-7,
            fallback=fallback,
        )


def _solve_each(G, h, lb, ub, mask, hold, tol: float = 1e-6):
    """piqp on each problem in turn; infeasible (or inaccurate) answers fall back to `hold`."""
    xs, oks = [], []
    for i in range(G.shape[0]):
        rows = mask[i]
        Gi, hi = G[i][rows].double(), h[i][rows].double()
        x = solve_piqp(Gi, hi, lb[i].double(), ub[i].double())
        ok = x is not None
        if ok:
            xt = torch.from_numpy(x.copy())
            viol = max(float((Gi @ xt - hi).max()) if rows.any() else 0.0,
                       float((lb[i] - xt).max()), float((xt - ub[i]).max()))  # fmt: skip
            ok = viol <= tol
        xs.append(torch.from_numpy(x.copy()).to(hold.dtype) if ok else hold[i])
        oks.append(ok)
    return torch.stack(xs), torch.tensor(oks, dtype=torch.bool)


def linearize(
    predicates: Callable[[object], torch.Tensor],
    dynamics: Callable[[object, torch.Tensor], object],
    state: object,
    action: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Predicate values at the predicted next state and their gradients with respect to the action.

    Args:
        predicates: state → (N, P) predicate values (torch, differentiable).
        dynamics: (state, action) → predicted next state (the linear end-effector model of Eq. 15).
        state: the current state (any structure `dynamics` accepts).
        action: (N, A) the RL action.

    Returns:
        (N, P) values at ŝ and (N, P, A) ∂values/∂action. Environments are independent, so one
        backward pass per predicate over the batch sum gives every environment's gradient.
    """
    a = action.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        values = predicates(dynamics(state, a))
        grads = []
        for p in range(values.shape[1]):
            (g,) = torch.autograd.grad(
                values[:, p].sum(), a, retain_graph=p + 1 < values.shape[1], allow_unused=True
            )
            grads.append(torch.zeros_like(a) if g is None else g)
    return values.detach(), torch.stack(grads, dim=1)
