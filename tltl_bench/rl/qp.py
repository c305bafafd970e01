"""Batched solver for the small quadratic programs of a control-barrier-function shield.

A CBF shield projects every proposed action onto the set of safe actions, one small QP per
agent and environment::

    minimise  ½ xᵀ P x + qᵀ x        (P diagonal, positive)
    s.t.      G x ≤ h                (m rows, some of which may be padding)
              lb ≤ x ≤ ub            (actuator box)

With thousands of vectorised environments, calling a general-purpose solver once per problem
costs far more than the problems themselves, so :func:`solve_batch` solves the whole batch at
once, in plain torch: first with the dual active-set method of Goldfarb and Idnani (a shield's
QP has a handful of variables and few active rows, so it ends in a few exact steps), then, for the
rare problems that method cannot settle, with a primal-dual interior-point method (Mehrotra
predictor-corrector). Every problem keeps its own iterate, step and termination test; only the
loop over iterations is in Python. :func:`solve_piqp` solves one problem with PIQP through ``qpsolvers``
and is the reference the batched solver is tested and benchmarked against.

This module depends on torch and numpy only (``qpsolvers`` is imported lazily by the reference),
so it can be used without the simulators.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

__all__ = ["QPResult", "max_violation", "solve_batch", "solve_piqp"]

# Everything is computed in float64: the normal equations become ill-conditioned near the
# solution (z/s spans many orders of magnitude) and float32 would cap the accuracy around 1e-4.
_WORK_DTYPE = torch.float64

# Fraction of the distance to the boundary of s, z > 0 that a step may cover; keeps the iterate
# strictly interior so that the divisions by s stay finite.
_STEP_TO_BOUNDARY = 0.99

# Relative tolerance of the Farkas certificate of infeasibility (see `_ipm`). An approximate
# certificate with this tolerance proves that every feasible point has ‖x‖₁ ≥ 1 / tol, so it can
# only misfire on problems whose feasible points all lie beyond 1e8, far outside any actuator box.
_FARKAS_TOL = 1e-8

# Relative rounding margin of the exact (box) infeasibility certificate.
_CERT_MARGIN = 1e-9

# Ratio max(z/s) / min(P) beyond which the normal equations are factorised by QR (see `_factor`).
_QR_SWITCH = 1e8

# Iterative-refinement steps of the corrector's Newton solve (see `_newton`).
_REFINE_STEPS = 1

# Sufficient decrease of the complementarity gap demanded of a step (Armijo-like), and the
# fraction of the maximal step taken when no step achieves it (see `_safeguarded_step`).
_GAP_DECREASE = 0.01
_SHORT_STEP = 0.1

# Finite stand-in for infinity in the iteration (bounds, masked maxima).
_HUGE = 1e300

# PIQP settings of the reference solver (see solve_piqp).
_PIQP_TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "eps_duality_gap_abs": 1e-14, "eps_duality_gap_rel": 1e-14}

# The feasibility test on the returned point allows this multiple of the solver tolerance, to
# absorb the final clamp to the box.
_FEAS_SLACK = 10.0


class DeferredFields:
    """A dataclass mixin: the fields named in `_deferred` may be given as functions of no argument,
    called when the field is first read (so that a caller who never reads one does not pay for it)."""

    _deferred: tuple[str, ...] = ()

    def __getattribute__(self, name: str):
        value = object.__getattribute__(self, name)
        if name in type(self)._deferred and callable(value):
            value = value()
            object.__setattr__(self, name, value)
        return value


@dataclass
class QPResult(DeferredFields):
    """Solutions of a batch of QPs.

    Attributes:
        x: ``(N, n)`` solutions, in the dtype of the inputs. For problems that are not
            ``feasible`` this is the fallback.
        feasible: ``(N,)`` bool, ``True`` where the solver converged (primal and dual residuals
            and the complementarity of every row below ``tol``) to a point that satisfies the
            constraints to within ``10 tol`` (relative to the scale of ``h`` and the box).
        iterations: number of iterations run for the batch (the slowest problem's count, of both
            methods where both ran; 0 when no problem needed an iterative solver).
        max_violation: ``(N,)`` ``max(Gx - h, lb - x, x - ub, 0)`` over real rows at the returned
            ``x`` (``inf`` for problems whose data contain NaN); computed when first read.
    """

    x: torch.Tensor
    feasible: torch.Tensor
    iterations: int
    max_violation: torch.Tensor | Callable[[], torch.Tensor]

    _deferred = ("max_violation",)  # the shield never reads it


def max_violation(
    x: torch.Tensor,
    G: torch.Tensor | None,
    h: torch.Tensor | None,
    lb: torch.Tensor,
    ub: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Largest constraint violation of each point of a batch.

    Args:
        x: ``(N, n)`` points.
        G: ``(N, m, n)`` inequality rows, or ``None`` for none.
        h: ``(N, m)`` right-hand sides, or ``None`` for none.
        lb: ``(N, n)`` lower bounds (``-inf`` allowed).
        ub: ``(N, n)`` upper bounds (``+inf`` allowed).
        mask: ``(N, m)`` bool, ``True`` for the rows that are real; default all.

    Returns:
        ``(N,)`` tensor ``max(Gx - h, lb - x, x - ub, 0)``; NaN (from NaN data) is reported as
        ``inf``.
    """
    x = torch.as_tensor(x)
    lb = torch.as_tensor(lb, dtype=x.dtype, device=x.device)
    ub = torch.as_tensor(ub, dtype=x.dtype, device=x.device)
    viol = torch.maximum((lb - x).amax(1), (x - ub).amax(1)).clamp_min(0.0)
    if G is not None and h is not None and torch.as_tensor(G).shape[1] > 0:
        G = torch.as_tensor(G, dtype=x.dtype, device=x.device)
        h = torch.as_tensor(h, dtype=x.dtype, device=x.device)
        row_viol = (G @ x.unsqueeze(-1)).squeeze(-1) - h
        if mask is not None:
            row_viol = torch.where(torch.as_tensor(mask, device=x.device), row_viol, 0.0)
        viol = torch.maximum(viol, row_viol.amax(1))
    # inf - inf (e.g. an infinite bound met by an infinite fallback) must not surface as NaN.
    return torch.nan_to_num(viol, nan=float("inf"), posinf=float("inf"))


@torch.no_grad()
def solve_batch(
    G: torch.Tensor | None,
    h: torch.Tensor | None,
    lb: torch.Tensor,
    ub: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    P_diag: torch.Tensor | None = None,
    q: torch.Tensor | None = None,
    fallback: torch.Tensor | None = None,
    tol: float = 1e-7,
    max_iter: int = 50,
    method: str = "auto",
) -> QPResult:
    """Solve a batch of small convex QPs with box constraints.

    Each problem ``i`` is ``min ½ xᵀ diag(P_diag[i]) x + q[i]ᵀ x`` subject to
    ``G[i, j] x ≤ h[i, j]`` for the rows ``j`` with ``mask[i, j]`` and ``lb[i] ≤ x ≤ ub[i]``.
    Masked-out rows play no part at all, so a padded problem is the same problem as the unpadded
    one. Problems without real rows are solved in closed form (the box projection of the
    unconstrained minimiser ``-q / P_diag``); the rest (with the default ``method="auto"``) by a
    batched Goldfarb-Idnani dual active-set method, which is exact after one step per row added
    or dropped, and whatever it leaves unsettled by a batched Mehrotra predictor-corrector
    interior-point method whose n×n normal equations are factorised with batched Cholesky (by QR
    of their square root for the problems where forming them would lose too many digits). The
    computation is float64 whatever the input dtype, and is not differentiable.

    Problems are flagged infeasible (and get the fallback) when their data are contradictory
    outright (``lb > ub``, a zero row with ``h < 0``, ``h = -inf``), when a Farkas certificate of
    infeasibility is found (by either method), or when the iteration has not converged after
    ``max_iter`` iterations. Infeasible problems never raise and never produce NaN. Data with NaN
    (or an infinite entry in a real row of ``G``) mark only their own problem as infeasible.

    Args:
        G: ``(N, m, n)`` inequality rows (``m`` may be 0), or ``None`` for none.
        h: ``(N, m)`` right-hand sides (``+inf`` makes a row vacuous), or ``None`` for none.
        lb: ``(N, n)`` lower bounds (``-inf`` for none).
        ub: ``(N, n)`` upper bounds (``+inf`` for none).
        mask: ``(N, m)`` bool, ``True`` for real rows; default all rows are real.
        P_diag: ``(N, n)`` or ``(n,)`` positive diagonal of ``P``; default ones.
        q: ``(N, n)`` or ``(n,)`` linear cost; default zeros (so the default objective is
            ``½‖x‖²``).
        fallback: ``(N, n)`` or ``(n,)`` point returned for infeasible problems; default zeros
            clipped to the box.
        tol: relative tolerance on the primal and dual residuals and on the complementarity of
            each row; the solution is accurate to about ``tol`` (relative). Below ~1e-10 float64
            rounding makes it unattainable on some degenerate problems, which are then reported
            infeasible.
        max_iter: iteration limit of each method (interior point: 15-25 iterations are typical
            for n ≤ 8, m ≤ 16; active set: one per row added or dropped, 1-6 typical for a shield).
        method: ``"active_set"`` (the batched Goldfarb-Idnani dual method, exact in a few steps
            when few rows are active), ``"ipm"`` (the interior-point method), or ``"auto"``:
            the active-set method, then the interior-point method for the problems it leaves
            unsettled (nearly dependent active rows, the iteration limit, or infeasibility it cannot
            prove because the box is unbounded).

    Returns:
        A :class:`QPResult`; ``x`` and ``max_violation`` have the floating dtype of the inputs
        (float64 for integer inputs) and live on the device of ``lb``.

    Raises:
        ValueError: if shapes are inconsistent, ``P_diag`` is not finite and positive, ``tol``
            is not positive or ``max_iter`` is negative.
    """
    lb_in = torch.as_tensor(lb)
    device = lb_in.device
    if lb_in.ndim != 2:
        raise ValueError(f"lb must be (N, n), got shape {tuple(lb_in.shape)}")
    N, n = lb_in.shape
    if n == 0:
        raise ValueError("problems must have at least one variable")
    if max_iter < 0:
        raise ValueError(f"max_iter must be >= 0, got {max_iter}")
    if not tol > 0:
        raise ValueError(f"tol must be positive, got {tol}")
    if method not in ("auto", "active_set", "ipm"):
        raise ValueError(f"method must be 'auto', 'active_set' or 'ipm', got {method!r}")
    raw = [t for t in (G, h, lb, ub) if t is not None]
    out_dtype = _output_dtype([torch.as_tensor(t) for t in raw])

    def work(t: Any) -> torch.Tensor:
        return torch.as_tensor(t, device=device).to(_WORK_DTYPE)

    lb_w, ub_w = work(lb), work(ub)
    if ub_w.shape != (N, n):
        raise ValueError(f"ub must have shape {(N, n)}, got {tuple(ub_w.shape)}")
    if (G is None) != (h is None):
        raise ValueError("G and h must both be given or both be None")
    if G is None:
        G_w = torch.zeros(N, 0, n, dtype=_WORK_DTYPE, device=device)
        h_w = torch.zeros(N, 0, dtype=_WORK_DTYPE, device=device)
    else:
        G_w, h_w = work(G), work(h)
    if G_w.ndim != 3 or G_w.shape[0] != N or G_w.shape[2] != n:
        raise ValueError(f"G must have shape (N={N}, m, n={n}), got {tuple(G_w.shape)}")
    m = G_w.shape[1]
    if h_w.shape != (N, m):
        raise ValueError(f"h must have shape {(N, m)}, got {tuple(h_w.shape)}")
    if mask is None:
        mask_b = torch.ones(N, m, dtype=torch.bool, device=device)
    else:
        mask_b = torch.as_tensor(mask, device=device).to(torch.bool)
        if mask_b.shape != (N, m):
            raise ValueError(f"mask must have shape {(N, m)}, got {tuple(mask_b.shape)}")
    Pd = _batched_vector(P_diag, 1.0, N, n, device, "P_diag")
    if not bool(torch.all(torch.isfinite(Pd) & (Pd > 0))):
        # A modelling error rather than a property of one problem: the method needs strict convexity.
        raise ValueError("P_diag must be finite and positive")
    q_w = _batched_vector(q, 0.0, N, n, device, "q")
    if fallback is None:
        # Zeros clipped to the box (clamp gives ub where lb > ub); infinite bounds cannot leak in.
        fb = torch.zeros(N, n, dtype=_WORK_DTYPE, device=device).clamp(min=lb_w).clamp(max=ub_w)
        fb = torch.where(torch.isfinite(fb), fb, 0.0)
    else:
        fb = _batched_vector(fallback, 0.0, N, n, device, "fallback")

    # --- Per-problem classification of the data -------------------------------------------------
    # NaN anywhere (or ±inf in a real row of G) makes the problem meaningless: flag it, don't raise,
    # since one corrupted environment must not take down a whole vectorised rollout.
    # G is the one big array: it is checked entry by entry only when it has a non-finite entry.
    # (A sum is finite iff every entry is, unless it overflows: then the entry by entry check runs.)
    G_finite = bool(torch.isfinite(G_w.sum()))
    invalid = (
        torch.isnan(lb_w).any(1)
        | torch.isnan(ub_w).any(1)
        | ~torch.isfinite(q_w).all(1)
        | (mask_b & torch.isnan(h_w)).any(1)
    )
    if not G_finite:
        invalid |= (mask_b.unsqueeze(-1) & ~torch.isfinite(G_w)).any(2).any(1)
        G_w = torch.nan_to_num(G_w, nan=0.0, posinf=0.0, neginf=0.0)  # those problems are out anyway
    # Batch-last (m, n, B), as the active-set method works: products over the short n axis are then
    # elementwise passes over contiguous length-B vectors (one transposing copy here).
    G_t = G_w.permute(1, 2, 0).contiguous()
    # Data that are contradictory on their own: an empty box, h = -inf, or a zero row with h < 0.
    row_norm = _rows_dot(G_t * G_t, torch.ones(n, N, dtype=_WORK_DTYPE, device=device)).sqrt().t()
    zero_row = mask_b & (row_norm == 0)
    data_infeasible = (
        (lb_w > ub_w).any(1)
        | (lb_w == float("inf")).any(1)
        | (ub_w == -float("inf")).any(1)
        | (mask_b & (h_w == -float("inf"))).any(1)
        | (zero_row & (h_w < 0)).any(1)
    ) & ~invalid
    # Rows the interior-point method sees: zero rows are constants (handled above) and h = +inf
    # rows are vacuous; dropping both keeps the normal equations well posed.
    real = mask_b & ~zero_row & (h_w < float("inf")) & ~torch.isnan(h_w)
    trivial = ~invalid & ~data_infeasible & ~real.any(1)
    need_ipm = ~invalid & ~data_infeasible & real.any(1)

    x_sol = torch.zeros(N, n, dtype=_WORK_DTYPE, device=device)
    feasible = torch.zeros(N, dtype=torch.bool, device=device)

    # Without real rows the QP is separable (P is diagonal): the box projection of -q/P is exact.
    if bool(trivial.any()):
        free_min = (-q_w / Pd).clamp(min=lb_w).clamp(max=ub_w)
        x_sol = torch.where(trivial.unsqueeze(1), free_min, x_sol)
        feasible = feasible | trivial

    iterations = 0
    if bool(need_ipm.any()):
        idx = need_ipm.nonzero().squeeze(1)
        if idx.numel() == N:  # the usual case: no copies
            G_i, h_i, real_i, lb_i, ub_i, norm_i = G_t, h_w, real, lb_w, ub_w, row_norm
        else:
            G_i = G_t.index_select(2, idx)
            h_i, real_i, lb_i, ub_i, norm_i = (t[idx] for t in (h_w, real, lb_w, ub_w, row_norm))
        # Rows of unit norm: the same constraints, scale-free tolerances (G is finite here).
        inv = torch.where(real_i, 1.0 / torch.where(real_i, norm_i, 1.0), 0.0)
        G_n = G_i * inv.t().unsqueeze(1)
        h_n = torch.where(real_i, h_i * inv, 0.0)
        B = idx.numel()
        x_i = torch.zeros(B, n, dtype=_WORK_DTYPE, device=device)
        converged = torch.zeros(B, dtype=torch.bool, device=device)
        certified = torch.zeros(B, dtype=torch.bool, device=device)
        rest = torch.arange(B, device=device)
        if method in ("auto", "active_set"):
            x_a, status, steps = _active_set(G_n, h_n, real_i, lb_i, ub_i, Pd[idx], q_w[idx], tol, max_iter)
            iterations = int(steps.max())
            x_i, converged, certified = x_a, status == _OPTIMAL, status == _INFEASIBLE
            # What the active-set method could not settle (near-dependent rows, the iteration limit,
            # infeasibility without a bounded box to prove it) goes to the interior-point method.
            rest = (status == _UNSETTLED).nonzero().squeeze(1) if method == "auto" else rest[:0]
        if rest.numel():
            j = idx[rest]
            A, b, w = _stack_constraints(G_w[j], h_w[j], lb_w[j], ub_w[j], real[j], row_norm[j])
            x_r, conv_r, cert_r, steps_r = _ipm(A, b, w, m, lb_w[j], ub_w[j], Pd[j], q_w[j], tol, max_iter)
            x_i[rest], converged[rest], certified[rest] = x_r, conv_r, cert_r
            iterations += int(steps_r.max())
        # Clamp to the box: the shield's actuator limits then hold exactly, and the change is
        # within the solver tolerance for a converged problem.
        x_i = x_i.clamp(min=lb_i).clamp(max=ub_i)
        # Accept only points that really satisfy the (row-normalised) constraints.
        excess = _rows_dot(G_n, x_i.t()).t() - h_n - _FEAS_SLACK * tol * (1.0 + h_n.abs())
        excess = torch.where(real_i, excess, -torch.inf)
        ok = converged & ~certified & ~(excess.amax(1) > 0) & torch.isfinite(x_i).all(1)
        x_sol[idx] = torch.where(ok.unsqueeze(1), x_i, 0.0)
        feasible[idx] = ok

    x_out = torch.where(feasible.unsqueeze(1), x_sol, fb).to(out_dtype)

    def violation() -> torch.Tensor:
        viol = max_violation(x_out.to(_WORK_DTYPE), G_w, h_w, lb_w, ub_w, mask=mask_b)
        return torch.where(invalid, float("inf"), viol).to(out_dtype)

    return QPResult(x=x_out, feasible=feasible, iterations=iterations, max_violation=violation)


def solve_piqp(
    G: np.ndarray | torch.Tensor | None,
    h: np.ndarray | torch.Tensor | None,
    lb: np.ndarray | torch.Tensor,
    ub: np.ndarray | torch.Tensor,
    *,
    P_diag: np.ndarray | torch.Tensor | None = None,
    q: np.ndarray | torch.Tensor | None = None,
) -> np.ndarray | None:
    """Solve one QP with PIQP through ``qpsolvers`` (the reference for :func:`solve_batch`).

    Args:
        G: ``(m, n)`` inequality rows (``m`` may be 0), or ``None``.
        h: ``(m,)`` right-hand sides, or ``None``.
        lb: ``(n,)`` lower bounds (``-inf`` allowed).
        ub: ``(n,)`` upper bounds (``+inf`` allowed).
        P_diag: ``(n,)`` positive diagonal of ``P``; default ones.
        q: ``(n,)`` linear cost; default zeros.

    Returns:
        The ``(n,)`` float64 solution, or ``None`` if PIQP reports the problem infeasible (or
        otherwise fails to solve it).
    """
    # Imported here so that importing this module does not load the solver stack.
    import qpsolvers

    lb_np, ub_np = _np(lb), _np(ub)
    n = lb_np.shape[0]
    P = np.diag(_np(P_diag)) if P_diag is not None else np.eye(n)
    q_np = _np(q) if q is not None else np.zeros(n)
    G_np = _np(G) if G is not None else None
    h_np = _np(h) if h is not None else None
    if G_np is not None and G_np.shape[0] == 0:
        G_np = h_np = None
    # PIQP's default tolerances stop on the average duality gap, which leaves x off by up to
    # ~1e-5 when a row is nearly active; the tight settings make the reference accurate to ~1e-10.
    # If they cannot be met (degenerate problems), fall back to the defaults before giving up.
    for settings in (_PIQP_TIGHT, {}):
        x = qpsolvers.solve_qp(P, q_np, G_np, h_np, lb=lb_np, ub=ub_np, solver="piqp", **settings)
        if x is not None and np.all(np.isfinite(x)):
            return np.asarray(x, dtype=np.float64)
    return None


# --- Internals ------------------------------------------------------------------------------------


def _np(a: Any) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=np.float64)


def _output_dtype(tensors: list[torch.Tensor]) -> torch.dtype:
    dtype: torch.dtype | None = None
    for t in tensors:
        if t.is_floating_point():
            dtype = t.dtype if dtype is None else torch.promote_types(dtype, t.dtype)
    return _WORK_DTYPE if dtype is None else dtype


def _batched_vector(v: Any, default: float, N: int, n: int, device: torch.device, name: str) -> torch.Tensor:
    if v is None:
        return torch.full((N, n), default, dtype=_WORK_DTYPE, device=device)
    t = torch.as_tensor(v, device=device).to(_WORK_DTYPE)
    if t.shape not in ((N, n), (n,)):
        raise ValueError(f"{name} must have shape {(N, n)} or {(n,)}, got {tuple(t.shape)}")
    return t.expand(N, n)


def _stack_constraints(
    G: torch.Tensor,
    h: torch.Tensor,
    lb: torch.Tensor,
    ub: torch.Tensor,
    real: torch.Tensor,
    row_norm: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Write rows and box as one system ``A x ≤ b`` with a 0/1 weight per row.

    Rows of G are scaled to unit norm (the same constraint, better conditioned normal equations
    and scale-free tolerances). Rows that are not real (masked, vacuous, or an infinite bound) get
    weight 0 and zero coefficients, so they contribute nothing anywhere in the iteration.
    """
    B, _, n = G.shape
    scale = torch.where(real, row_norm, 1.0)
    Gn = torch.where(real.unsqueeze(-1), G / scale.unsqueeze(-1), 0.0)
    hn = torch.where(real, h / scale, 0.0)
    eye = torch.eye(n, dtype=G.dtype, device=G.device).expand(B, n, n)
    has_ub, has_lb = torch.isfinite(ub), torch.isfinite(lb)
    A = torch.cat([Gn, eye * has_ub.unsqueeze(-1), -eye * has_lb.unsqueeze(-1)], dim=1)
    b = torch.cat([hn, torch.where(has_ub, ub, 0.0), torch.where(has_lb, -lb, 0.0)], dim=1)
    w = torch.cat([real, has_ub, has_lb], dim=1).to(G.dtype)
    return A, b, w


def _ipm(
    A: torch.Tensor,
    b: torch.Tensor,
    w: torch.Tensor,
    m: int,
    lb: torch.Tensor,
    ub: torch.Tensor,
    Pd: torch.Tensor,
    q: torch.Tensor,
    tol: float,
    max_iter: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mehrotra predictor-corrector for ``min ½xᵀPx + qᵀx s.t. Ax + s = b, s ≥ 0`` (batched).

    ``A`` (B, M, n) is laid out by `_stack_constraints`: ``m`` normalised rows of G, then ``I``
    (upper bounds) and ``-I`` (lower bounds); ``w`` marks the rows that exist. Rows with ``w = 0``
    are absent: they are held at ``A = 0, b = 1, s = 1, z = 0``, where their residual and Newton
    directions vanish identically.

    Internally every array is stored batch-last, e.g. ``s`` as (M, B) and ``G`` as (m, n, B): the
    matrices are tiny, so each operation is then an elementwise pass over contiguous length-B
    vectors (reductions over rows become vector adds), which on CPU is several times faster than
    batched small-matrix kernels; boolean masks and ``torch.where`` are kept out of the loop for
    the same reason. Only the G block of A is stored; the box blocks are applied elementwise.
    Problems leave the working set as soon as they converge or are certified infeasible.

    Returns:
        ``(x, converged, certified_infeasible, steps)`` in batch-first layout, where ``steps`` is
        the ``(B,)`` number of iterations each problem took.
    """
    B, _, n = A.shape
    dev, dt = A.device, A.dtype
    G = A[:, :m].permute(1, 2, 0).contiguous()  # (m, n, B)
    live = w.t().contiguous()  # (M, B), 1.0 for rows that exist
    dead = 1.0 - live
    hu, hl = live[m : m + n], live[m + n :]  # (n, B) box-row masks
    b_init = b.t().contiguous()  # zero on absent rows
    b = b_init + dead  # absent rows: b = 1, so that s = 1 gives a zero residual
    n_real = live.sum(0).clamp_min(1.0)
    # Slack and primal residual of each row are measured against that row's own scale.
    row_tol = tol * (1.0 + b.abs())
    lb, ub = lb.t().contiguous(), ub.t().contiguous()
    # Finite stand-ins for infinite bounds in the box certificate (c·(-1e300) stays "no proof"
    # without producing 0·inf = NaN).
    lb_c, ub_c = lb.clamp(min=-_HUGE), ub.clamp(max=_HUGE)
    # The approximate Farkas test is only needed where the box does not bound x.
    unbounded = bool((~torch.isfinite(lb) | ~torch.isfinite(ub)).any())
    Pd, q = Pd.t().contiguous(), q.t().contiguous()
    sqrt_P = Pd.sqrt()
    q_inf = q.abs().amax(0)

    # Initial point (as in CVXOPT): the least-squares solution of the KKT system without
    # complementarity, then s and z shifted into the positive orthant where needed.
    Li = _factor(G, live, Pd, sqrt_P, m)
    x = _solve(Li, _At_mul(G, b_init, m, n) - q)
    r = _A_mul(G, hu, hl, x) - b
    worst_s = (r - _HUGE * dead).amax(0)  # max over existing rows of -s
    worst_z = (-r - _HUGE * dead).amax(0)
    s = (-r + (worst_s >= 0).to(dt) * (1.0 + worst_s)) * live + dead
    z = (r + (worst_z >= 0).to(dt) * (1.0 + worst_z)) * live
    stalled = torch.zeros(B, dtype=torch.bool, device=dev)

    # Results, filled in as problems leave the working set; `wid` maps working columns to problems.
    x_out = torch.zeros(n, B, dtype=dt, device=dev)
    conv_out = torch.zeros(B, dtype=torch.bool, device=dev)
    cert_out = torch.zeros(B, dtype=torch.bool, device=dev)
    steps_out = torch.zeros(B, dtype=torch.long, device=dev)
    wid = torch.arange(B, device=dev)
    it = 0
    while True:
        rp = _A_mul(G, hu, hl, x) + s - b
        zG = z[:m]
        GTz = (G * zG.unsqueeze(1)).sum(0)  # (n, B)
        Atz = GTz + z[m : m + n] - z[m + n :]
        Px = Pd * x
        rd = Px + q + Atz
        td = tol * (1.0 + torch.maximum(torch.maximum(q_inf, Px.abs().amax(0)), Atz.abs().amax(0)))
        # Complementarity is tested row by row: each row must be either tight (s ≤ tol) or have a
        # negligible multiplier (z ≤ tol). Then x is the exact solution of a QP whose b and q
        # differ from the true ones by O(tol), so x is accurate to O(tol) as well. The usual
        # average-gap test (μ ≤ tol) is not enough: a row with s = 1e-3 and z = 1e-4 passes it and
        # still moves x by 1e-4.
        conv = (
            ((rp.abs() - row_tol).amax(0) <= 0)
            & (rd.abs().amax(0) <= td)
            & (torch.minimum(s - row_tol, z - td).amax(0) <= 0)
        )
        # Infeasibility certificates. On an infeasible problem the dual iterate z grows along a
        # Farkas direction, so z itself soon proves infeasibility:
        # (1) exact, with the box: for y ≥ 0, every x with Gx ≤ h has yᵀGx ≤ yᵀh, so if the
        #     minimum over the box of (Gᵀy)ᵀx exceeds yᵀh, no point of the box satisfies Gx ≤ h;
        # (2) approximate, for unbounded boxes: y ≥ 0 with ‖Aᵀy‖ ≤ ε(-bᵀy) (see _FARKAS_TOL).
        box_min = GTz.clamp(min=0.0) * lb_c + GTz.clamp(max=0.0) * ub_c
        yh = zG * b[:m]
        # The margin covers rounding in the two sums; the proof is otherwise exact.
        margin = _CERT_MARGIN * (box_min.abs().sum(0) + yh.abs().sum(0))
        cert = box_min.sum(0) - yh.sum(0) > margin
        if unbounded:
            bty = (b * z).sum(0)
            cert |= (bty < 0) & (Atz.abs().amax(0) <= _FARKAS_TOL * -bty)
        cert &= ~conv
        finished = conv | cert | stalled
        if it >= max_iter:
            finished = torch.ones_like(finished)
        if bool(finished.any()):
            done = finished.nonzero().squeeze(1)
            ids = wid[done]
            x_out[:, ids] = x[:, done]
            conv_out[ids] = conv[done]
            cert_out[ids] = cert[done]
            steps_out[ids] = it
            if done.numel() == wid.numel():
                break
            keep = (~finished).nonzero().squeeze(1)
            wid = wid[keep]
            G, live, dead, hu, hl, b, n_real, row_tol, lb_c, ub_c, Pd, sqrt_P, q, q_inf = (
                t.index_select(-1, keep)
                for t in (G, live, dead, hu, hl, b, n_real, row_tol, lb_c, ub_c, Pd, sqrt_P, q, q_inf)
            )
            x, s, z, rp, rd, stalled = (t.index_select(-1, keep) for t in (x, s, z, rp, rd, stalled))
        it += 1

        W = z / s
        Li = _factor(G, W, Pd, sqrt_P, m)
        z_den = z + dead  # absent rows have z = dz = 0; keeps -dz/z finite there
        # Predictor: the pure Newton (affine-scaling) direction, rc = s∘z (passed as rc / s).
        dx, ds, dz = _newton(Li, G, hu, hl, Pd, W, rp, rd, z, refine=0)
        alpha_aff = _max_step(s, z_den, ds, dz).clamp(max=1.0)
        mu, g1, g2 = _gap_poly(s, z, ds, dz, n_real)
        mu_aff = mu + alpha_aff * (g1 + alpha_aff * g2)
        sigma = (mu_aff / mu.clamp_min(torch.finfo(dt).tiny)).clamp(0.0, 1.0) ** 3
        # Corrector: centre by σμ and cancel the predictor's second-order term, i.e.
        # rc = s∘z + ds∘dz - σμ (σμ on existing rows only, so absent rows keep zero directions).
        rc_over_s = z + (ds * dz - (sigma * mu) * live) / s
        dx, ds, dz = _newton(Li, G, hu, hl, Pd, W, rp, rd, rc_over_s, refine=_REFINE_STEPS)
        alpha0 = (_STEP_TO_BOUNDARY * _max_step(s, z_den, ds, dz)).clamp(max=1.0)
        _, g1, g2 = _gap_poly(s, z, ds, dz, n_real)
        alpha = _safeguarded_step(alpha0, mu, g1, g2)
        # A non-finite direction (overflow in a hopeless problem) freezes the problem; the next
        # check retires it as neither converged nor certified.
        bad = ~torch.isfinite(alpha + dx.sum(0) + g1 + g2)
        if bool(bad.any()):
            stalled = stalled | bad
            alpha = torch.where(bad, 0.0, alpha)
            dx, ds, dz = (torch.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0) for d in (dx, ds, dz))
        x = x + alpha * dx
        s = s + alpha * ds
        z = z + alpha * dz

    return x_out.t(), conv_out, cert_out, steps_out


# Outcomes of `_active_set`, per problem.
_RUNNING, _OPTIMAL, _INFEASIBLE, _UNSETTLED = 0, 1, 2, 3

# A row joins the active set only if it is this far (squared, rows of unit norm) from the span of
# the active rows, so that the active rows stay linearly independent with room to spare.
_ADD_MIN = 1e-12

# A multiplier limits the dual step only where its rate exceeds this (a rate of rounding size is 0).
_RATE_MIN = 1e-12


def _active_set(
    G: torch.Tensor,
    h: torch.Tensor,
    real: torch.Tensor,
    lb: torch.Tensor,
    ub: torch.Tensor,
    Pd: torch.Tensor,
    q: torch.Tensor,
    tol: float,
    max_iter: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The dual active-set method of Goldfarb and Idnani (1983), batched.

    With ``y = √P x + q/√P`` the problem is the projection of the origin onto ``G̃ y ≤ h̃`` and a box
    (the box stays a box). The method starts at the unconstrained minimiser with no active row and
    keeps the KKT conditions of the active rows (equalities, multipliers ≥ 0) while it repairs the
    most violated row p (a row of G̃ or a face of the box): it moves along ``-z``, ``z`` the part of
    ``ã_p`` orthogonal to the active rows, while the multipliers change at the rates
    ``r = (N Nᵀ)⁻¹ N ã_p`` (N the active rows), until either p is satisfied (it joins the active
    set) or an active multiplier reaches 0 (that row leaves). With no direction and no multiplier to
    drop, ``(−r, 1)`` is a Farkas certificate: checked against the box, it proves the problem
    infeasible. When no row is violated the point is optimal.

    Every problem makes one such step per iteration. The active rows, at most n and linearly
    independent, are kept in n slots with their Gram matrix (updated as rows come and go; a free
    slot holds an identity row), solved by Cholesky written out entry by entry. As in `_ipm`,
    arrays are batch-last, so that every operation is an elementwise pass over contiguous length-B
    vectors, and problems leave the working set as they finish.

    ``G`` is batch-last, (m, n, B), with rows of unit norm (zero where ``real`` is False).

    Returns:
        ``(x, status, steps)``: ``status`` is ``_OPTIMAL``, ``_INFEASIBLE`` (certified) or
        ``_UNSETTLED`` (the caller's interior-point method takes over), ``steps`` the iterations.
    """
    m, n, B = G.shape
    M = m + 2 * n  # the rows of G, then the upper faces x_k ≤ ub_k, then the lower ones −x_k ≤ −lb_k
    dev, dt = G.device, G.dtype
    Gt = G
    ht = h.t()
    live = real.t()
    plain = bool((Pd == 1).all()) and not bool(q.any())
    if plain:  # the default objective ½‖x‖²: y = x
        D = c = None
        lo, hi = lb.t(), ub.t()
    else:
        D, c = Pd.sqrt().t(), (q / Pd.sqrt()).t()
        Gt = Gt / D
        ht = ht + _rows_dot(Gt, c)
        norm = _rows_dot(Gt * Gt, torch.ones_like(c)).sqrt()
        live = live & (norm > 0)
        scale = torch.where(live, norm, 1.0)
        Gt, ht = Gt / scale.unsqueeze(1), ht / scale
        lo, hi = D * lb.t() + c, D * ub.t() + c
    bt = torch.cat([ht, hi, -lo])  # (M, B)
    live = torch.cat([live, torch.isfinite(hi), torch.isfinite(lo)])
    bt = torch.where(live, bt, 0.0)
    bt_tol = bt + tol * (1.0 + bt.abs())  # a row is violated where ã·y exceeds this
    # |y_i| is at most y_max on the box (inf if unbounded): the scale of the Farkas test.
    y_max = torch.maximum(lo.abs(), hi.abs())
    bounded = torch.isfinite(y_max).all(0)
    y_max = torch.where(torch.isfinite(y_max), y_max, 0.0)

    # Results, filled in as problems finish; `wid` maps working columns to problems.
    y_out = torch.zeros(n, B, dtype=dt, device=dev)
    status_out = torch.full((B,), _UNSETTLED, dtype=torch.long, device=dev)
    steps_out = torch.zeros(B, dtype=torch.long, device=dev)
    wid = torch.arange(B, device=dev)

    y = torch.zeros(n, B, dtype=dt, device=dev)
    N = torch.zeros(n, n, B, dtype=dt, device=dev)  # the active rows, one per slot (0: free slot)
    eye = torch.eye(n, dtype=dt, device=dev).unsqueeze(-1)
    gram = eye.expand(n, n, B).clone()  # N Nᵀ, with an identity row for each free slot
    used = torch.zeros(n, B, dtype=torch.bool, device=dev)
    slot = torch.zeros(n, B, dtype=torch.long, device=dev)  # their row indices
    lam = torch.zeros(n, B, dtype=dt, device=dev)  # their multipliers
    b_act = torch.zeros(n, B, dtype=dt, device=dev)
    # 0 for rows that may be picked, −inf for the active and absent ones (row M: a dummy target).
    pen = torch.cat([torch.where(live, 0.0, -torch.inf), torch.zeros(1, B, dtype=dt, device=dev)])
    p = torch.full((B,), -1, dtype=torch.long, device=dev)  # the row being added (−1: none)
    a_p = torch.zeros(n, B, dtype=dt, device=dev)
    b_p = torch.zeros(B, dtype=dt, device=dev)
    lam_p = torch.zeros(B, dtype=dt, device=dev)
    status = torch.full((B,), _RUNNING, dtype=torch.long, device=dev)
    steps = torch.zeros(B, dtype=torch.long, device=dev)
    axes = torch.arange(n, device=dev).unsqueeze(1)
    it = 0
    first = True
    while True:
        run = status == _RUNNING
        # The most violated row, where none is being added; none violated: optimal.
        pick = run & (p < 0)
        if bool(pick.any()):
            viol = torch.cat([_rows_dot(Gt, y), y, -y]) - bt_tol + pen[:M]
            worst, arg = viol.max(0)
            optimal = pick & ~(worst > 0)
            status = torch.where(optimal, _OPTIMAL, status)
            new = pick & ~optimal
            p = torch.where(new, arg, p)
            # The row itself: one of G̃, or ±e_k for a face of the box.
            face = torch.where(arg < m + n, 1.0, -1.0).to(dt) * (axes == (arg - m) % n)
            if m:
                face = torch.where(arg < m, Gt.gather(0, arg.clamp(max=m - 1).expand(1, n, -1))[0], face)
            a_p = torch.where(new, face, a_p)
            b_p = torch.where(new, bt.gather(0, arg.unsqueeze(0))[0], b_p)
            run = status == _RUNNING
            if first and max_iter > 0:
                # The first step in closed form: with no active row, p joins slot 0 at y = −s_p ã_p
                # (ã_p of unit norm), its multiplier s_p > 0.
                first = False
                it += 1
                s_p = torch.where(run, (a_p * y).sum(0) - b_p, 0.0)
                y = y - s_p * a_p
                N[0] = torch.where(run, a_p, 0.0)
                used[0], slot[0], lam[0], b_act[0] = run, p.clamp(min=0), s_p, torch.where(run, b_p, 0.0)
                pen.scatter_(0, torch.where(run, p, M).unsqueeze(0), -torch.inf)
                pen[M] = 0.0
                p = torch.where(run, -1, p)
                steps = steps + run.long()
                continue
        n_run = int(run.sum())
        if n_run == 0 or it >= max_iter:
            break
        if n_run <= wid.numel() // 2:  # retire the finished problems from the working set
            done = (~run).nonzero().squeeze(1)
            ids = wid[done]
            y_out[:, ids], status_out[ids], steps_out[ids] = y[:, done], status[done], steps[done]
            keep = run.nonzero().squeeze(1)
            wid = wid[keep]
            Gt, bt, bt_tol, y_max, bounded, y, N, gram, used, slot, lam, b_act, pen, p, a_p, b_p, lam_p, status, steps = (
                t.index_select(-1, keep)
                for t in (Gt, bt, bt_tol, y_max, bounded, y, N, gram, used, slot, lam, b_act, pen, p, a_p,
                          b_p, lam_p, status, steps)
            )  # fmt: skip
            run = torch.ones(wid.numel(), dtype=torch.bool, device=dev)
        it += 1
        steps = steps + run.long()
        free = ~used
        na = _rows_dot(N, a_p)  # (slots, B): each active row · ã_p
        r, ok = _spd_solve(gram, na)
        z = a_p - (r.unsqueeze(1) * N).sum(0)
        zz = (z * z).sum(0)
        s_p = (a_p * y).sum(0) - b_p  # > 0: p is violated
        t_add = torch.where(zz > _ADD_MIN, s_p / zz, torch.inf)
        ratio = torch.where(used & (r > _RATE_MIN), lam / r, torch.inf)
        t_drop, j = ratio[0], torch.zeros_like(p)
        for k in range(1, n):  # the smallest ratio and its slot (unrolled: n is small)
            less = ratio[k] < t_drop
            t_drop, j = torch.where(less, ratio[k], t_drop), torch.where(less, k, j)
        t = torch.minimum(t_add, t_drop)
        full = t_add <= t_drop
        stuck = torch.isinf(t)
        fail = ~ok | ~torch.isfinite(s_p) | (full & ~stuck & ~free.any(0))
        if bool((run & stuck).any()):
            # No step: μ = (−r, 1) ≥ 0 combines the rows into Ãᵀμ ≈ 0 with b̃ᵀμ < 0. For feasible
            # y, μᵀÃy ≤ μᵀb̃ and μᵀÃy ≥ −Σ|Ãᵀμ|·y_max, so this proves infeasibility on the box.
            mu = (-r).clamp(min=0.0) * used
            resid = a_p + (mu.unsqueeze(1) * N).sum(0)
            btmu = b_p + (mu * b_act).sum(0)
            margin = _CERT_MARGIN * (b_p.abs() + (mu * b_act).abs().sum(0) + 1.0)
            proof = bounded & (btmu + (resid.abs() * y_max).sum(0) < -margin)
            status = torch.where(run & stuck & proof & ~fail, _INFEASIBLE, status)
            fail = fail | (stuck & ~proof)
        status = torch.where(run & fail, _UNSETTLED, status)
        go = run & ~stuck & ~fail
        tg = torch.where(go, t, 0.0)
        y = y - tg * z
        lam = ((lam - tg * r) * used).clamp(min=0.0)
        lam_p = lam_p + tg
        # A full step: p joins the first free slot. A partial one: the row in slot j leaves.
        add = go & full
        seen = torch.zeros_like(add)
        into = []
        for k in range(n):
            into.append(add & free[k] & ~seen)
            seen = seen | free[k]
        into = torch.stack(into)
        out = (go & ~full) & (axes == j)
        N = torch.where(into.unsqueeze(1), a_p, torch.where(out.unsqueeze(1), 0.0, N))
        # The Gram matrix: the new row's products with the others (na), 1 on its diagonal; a freed
        # slot becomes an identity row.
        gram = torch.where(into.unsqueeze(1), na.unsqueeze(0), gram)
        gram = torch.where(into.unsqueeze(0), na.unsqueeze(1), gram)
        gram = torch.where(into.unsqueeze(1) & into.unsqueeze(0), 1.0, gram)
        gram = torch.where(out.unsqueeze(1) | out.unsqueeze(0), eye, gram)
        lam = torch.where(into, lam_p, torch.where(out, 0.0, lam))
        b_act = torch.where(into, b_p, b_act)
        leaving = slot.gather(0, j.unsqueeze(0))
        pen.scatter_(0, torch.where(go & ~full, leaving[0], M).unsqueeze(0), 0.0)
        slot = torch.where(into, p, slot)
        used = (used | into) & ~out
        pen.scatter_(0, torch.where(add, p, M).unsqueeze(0), -torch.inf)
        pen[M] = 0.0
        p = torch.where(add, -1, p)
        lam_p = torch.where(add, 0.0, lam_p)
    y_out[:, wid], status_out[wid], steps_out[wid] = y, status, steps
    status_out = torch.where(status_out == _RUNNING, _UNSETTLED, status_out)
    x = y_out if plain else (y_out - c) / D
    return x.t().contiguous(), status_out, steps_out


def _rows_dot(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(k, B) the products of batch-last rows R (k, n, B) with vectors v (n, B): a sum of n
    elementwise products (a reduction over a short middle axis is several times slower on CPU)."""
    out = R[:, 0] * v[0]
    for i in range(1, R.shape[1]):
        out = out + R[:, i] * v[i]
    return out


def _spd_solve(M: torch.Tensor, rhs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve batch-last (k, k, B) symmetric positive definite systems for (k, B) right sides by a
    Cholesky factorisation written out entry by entry (k ≤ 8, each step over the batch); ``ok`` is
    False where a pivot is not positive."""
    k = M.shape[0]
    L: list[list[torch.Tensor]] = [[None] * k for _ in range(k)]  # type: ignore[list-item]
    ok = torch.ones(M.shape[-1], dtype=torch.bool, device=M.device)
    for j in range(k):
        d = M[j, j]
        for i in range(j):
            d = d - L[j][i] * L[j][i]
        ok = ok & (d > 0)
        L[j][j] = d.clamp_min(torch.finfo(M.dtype).tiny).sqrt()
        for i in range(j + 1, k):
            v = M[i, j]
            for c in range(j):
                v = v - L[i][c] * L[j][c]
            L[i][j] = v / L[j][j]
    u: list[torch.Tensor] = []
    for i in range(k):
        v = rhs[i]
        for c in range(i):
            v = v - L[i][c] * u[c]
        u.append(v / L[i][i])
    x: list[torch.Tensor] = [None] * k  # type: ignore[list-item]
    for i in reversed(range(k)):
        v = u[i]
        for c in range(i + 1, k):
            v = v - L[c][i] * x[c]
        x[i] = v / L[i][i]
    return torch.stack(x), ok


# Batch-last helpers of `_ipm`: vectors are (rows, B), G is (m, n, B), triangular factors (n, n, B).


def _A_mul(G: torch.Tensor, hu: torch.Tensor, hl: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``A x`` for ``A = [G; I; -I]``, with absent box rows zeroed by the masks ``hu``, ``hl``."""
    return torch.cat([(G * x.unsqueeze(0)).sum(1), x * hu, -x * hl], dim=0)


def _At_mul(G: torch.Tensor, v: torch.Tensor, m: int, n: int) -> torch.Tensor:
    """``Aᵀ v`` for ``v`` that vanishes on absent rows (true of z, dz and the Newton right sides)."""
    return (G * v[:m].unsqueeze(1)).sum(0) + v[m : m + n] - v[m + n :]


def _factor(G: torch.Tensor, W: torch.Tensor, Pd: torch.Tensor, sqrt_P: torch.Tensor, m: int) -> torch.Tensor:
    """``L⁻¹`` for the Cholesky factor ``L Lᵀ = H = P + Aᵀ diag(W) A`` (batch-last, (n, n, B)).

    With ``A = [G; I; -I]``, ``H = Gᵀ diag(W_G) G + diag(P + W_ub + W_lb)``. The factorisation is
    written out column by column (n ≤ 8), each step vectorised over the batch.
    """
    n = G.shape[1]
    GW = G * W[:m].unsqueeze(1)
    diag = Pd + W[m : m + n] + W[m + n :]
    L = torch.zeros(n, n, G.shape[2], dtype=G.dtype, device=G.device)
    min_pivot = torch.full_like(diag[0], float("inf"))
    for j in range(n):
        # Column j of the lower triangle of H, then the usual left-looking update.
        col = (GW[:, j:] * G[:, j : j + 1]).sum(0)  # H[j:, j] without the diagonal term
        col[0] += diag[j]
        if j:
            col = col - (L[j:, :j] * L[j, :j].unsqueeze(0)).sum(1)
        min_pivot = torch.minimum(min_pivot, col[0])
        ljj = col[0].clamp_min(torch.finfo(G.dtype).tiny).sqrt()
        L[j:, j] = col / ljj
    # Forming H squares the condition number: once z/s exceeds ~1e8·P, its rounding error swamps
    # P in the directions the nearly active rows do not span, and on degenerate problems (e.g.
    # two opposite rows, i.e. an equality) the Newton steps go wrong and the dual residual grows.
    # For those problems (and any with a non-positive pivot) factorise the square root instead:
    # H = CᵀC with C = [√P; √W_G G; √W_ub I; √W_lb I], and the R of a QR of C is the same
    # triangular factor computed without squaring. QR is dearer, so it is used only where needed.
    redo = ~(min_pivot > 0) | (W.amax(0) > _QR_SWITCH * Pd.amin(0))
    if bool(redo.any()):
        idx = redo.nonzero().squeeze(1)
        Wi = W[:, idx].sqrt().t()  # (b, M), batch-first for torch.linalg.qr
        C = torch.cat(
            [
                torch.diag_embed(sqrt_P[:, idx].t()),
                Wi[:, :m].unsqueeze(-1) * G[:, :, idx].permute(2, 0, 1),
                torch.diag_embed(Wi[:, m : m + n]),
                torch.diag_embed(Wi[:, m + n :]),
            ],
            dim=1,
        )
        R = torch.linalg.qr(C, mode="r")[1]  # (b, n, n), Rᵀ R = H
        # A negative diagonal in R is harmless: Rᵀ is still a triangular factor of H.
        L[:, :, idx] = R.permute(2, 1, 0)
    return _tri_inv(L)


def _tri_inv(L: torch.Tensor) -> torch.Tensor:
    """Inverse of a batch-last lower-triangular ``L`` by forward substitution, row by row."""
    n = L.shape[0]
    X = torch.zeros_like(L)
    inv_d = 1.0 / L.diagonal(dim1=0, dim2=1).t()  # (n, B)
    for i in range(n):
        X[i, i] = inv_d[i]
        if i:
            X[i, :i] = -(L[i, :i].unsqueeze(1) * X[:i, :i]).sum(0) * inv_d[i]
    return X


def _solve(Li: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """``H⁻¹ r = L⁻ᵀ (L⁻¹ r)`` from ``Li = L⁻¹`` ((n, n, B) and (n, B))."""
    y = (Li * r.unsqueeze(0)).sum(1)
    return (Li * y.unsqueeze(1)).sum(0)


def _newton(
    Li: torch.Tensor,
    G: torch.Tensor,
    hu: torch.Tensor,
    hl: torch.Tensor,
    Pd: torch.Tensor,
    W: torch.Tensor,
    rp: torch.Tensor,
    rd: torch.Tensor,
    rc_over_s: torch.Tensor,
    refine: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Newton direction of the KKT system for complementarity residual ``rc`` (given as rc / s).

    Eliminating ``ds = -rp - A dx`` and ``dz = (Z (rp + A dx) - rc) / S`` leaves the n×n system
    ``(P + Aᵀ W A) dx = -rd - Aᵀ (W rp - rc / s)`` with ``W = z / s``.
    """
    m, n = G.shape[0], G.shape[1]
    dx = _solve(Li, -rd - _At_mul(G, W * rp - rc_over_s, m, n))
    Adx = _A_mul(G, hu, hl, dx)
    ds = -rp - Adx
    dz = W * (rp + Adx) - rc_over_s
    for _ in range(refine):
        # Iterative refinement on the first KKT block: near the solution z/s ~ 1e15, and the
        # rounding error of A dx, amplified by z/s in dz, would otherwise leave P dx + Aᵀ dz ≠ -rd
        # and make the dual residual grow instead of shrink.
        cx = _solve(Li, -rd - Pd * dx - _At_mul(G, dz, m, n))
        Acx = _A_mul(G, hu, hl, cx)
        dx = dx + cx
        ds = ds - Acx
        dz = dz + W * Acx
    return dx, ds, dz


def _max_step(s: torch.Tensor, z_den: torch.Tensor, ds: torch.Tensor, dz: torch.Tensor) -> torch.Tensor:
    """Largest ``α`` with ``s + α ds ≥ 0`` and ``z + α dz ≥ 0`` (huge when nothing limits it)."""
    ratio = torch.maximum((-ds / s).amax(0), (-dz / z_den).amax(0))
    return 1.0 / ratio.clamp_min(1.0 / _HUGE)


def _gap_poly(
    s: torch.Tensor, z: torch.Tensor, ds: torch.Tensor, dz: torch.Tensor, n_real: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Coefficients of ``μ(α) = μ + g1 α + g2 α²``, the mean complementarity along a direction."""
    mu = (s * z).sum(0) / n_real
    g1 = (s * dz + z * ds).sum(0) / n_real
    g2 = (ds * dz).sum(0) / n_real
    return mu, g1, g2


def _safeguarded_step(
    alpha0: torch.Tensor, mu: torch.Tensor, g1: torch.Tensor, g2: torch.Tensor
) -> torch.Tensor:
    """Longest step ``α ≤ alpha0`` along which the complementarity gap decreases enough.

    Plain Mehrotra can cycle on QPs: unlike in LPs, ``dsᵀdz = dxᵀ P dx ≥ 0`` along a feasible
    Newton direction, so a long step can raise the gap ``sᵀz`` and the iterates can jump between
    two regions indefinitely (seen on about 1 in 3000 random 2-variable problems). Requiring
    ``μ(α) ≤ (1 - κ α) μ`` (κ = _GAP_DECREASE) removes that. With ``μ(α) = μ + g1 α + g2 α²`` exact,
    the condition is ``g2 α ≤ -(g1 + κ μ)``, solved in closed form; where no ``α ≤ alpha0``
    satisfies it, a short step ``_SHORT_STEP · alpha0`` is taken.
    """
    c = g1 + _GAP_DECREASE * mu
    ok0 = g2 * alpha0 <= -c  # the full step already qualifies
    # Otherwise the largest qualifying step, when g2 > 0 and c < 0: α = -c / g2 (< alpha0 here).
    cut = -c / g2.clamp_min(torch.finfo(mu.dtype).tiny)
    can_cut = (g2 > 0) & (c < 0) & (cut >= _SHORT_STEP * alpha0)
    short = _SHORT_STEP * alpha0
    return torch.where(ok0, alpha0, torch.where(can_cut, cut.clamp(max=1.0) * (1.0 - 1e-12), short))
