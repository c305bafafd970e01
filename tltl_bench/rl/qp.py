"""Batched solver for the small quadratic programs of a control-barrier-function shield.

A CBF shield projects every proposed action onto the set of safe actions, one small QP per
agent and environment::

    minimise  ½ xᵀ P x + qᵀ x        (P diagonal, positive)
    s.t.      G x ≤ h                (m rows, some of which may be padding)
              lb ≤ x ≤ ub            (actuator box)

With thousands of vectorised environments, calling a general-purpose solver once per problem
costs far more than the problems themselves, so :func:`solve_batch` solves the whole batch at
once: first with the dual active-set method of Goldfarb and Idnani (a shield's QP has a handful of
variables and few active rows, so it ends in a few exact steps; a loop over problems compiled with
numba, in `tltl_bench.rl.qp_kernels`), then, for the rare problems that method cannot settle, with a
primal-dual interior-point method (Mehrotra predictor-corrector) in batched torch, where every problem
keeps its own iterate, step and termination test and only the loop over iterations is in Python.
:func:`solve_piqp` solves one problem with PIQP through ``qpsolvers`` and is the reference the
batched solver is tested and benchmarked against.

This module depends on torch, numpy and numba only (``qpsolvers`` is imported lazily by the
reference), so it can be used without the simulators.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from tltl_bench.rl import qp_kernels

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
    if P_diag is not None and not bool(torch.all(torch.isfinite(Pd) & (Pd > 0))):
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
    # NaN anywhere (or ±inf in a real row of G) makes the problem meaningless: it is flagged, not
    # raised, since one corrupted environment must not take down a whole vectorised rollout. Data that
    # are contradictory on their own (an empty box, h = -inf, a zero row with h < 0) are infeasible.
    # The iterative methods see only the real rows: zero rows are constants (handled here) and
    # h = +inf rows are vacuous; dropping both keeps the normal equations well posed.
    G_w = G_w.contiguous()
    kind, real, row_norm = qp_kernels.classify(G_w, h_w, mask_b, lb_w, ub_w, q_w)
    invalid = kind == qp_kernels.INVALID
    trivial = kind == qp_kernels.TRIVIAL
    need_ipm = kind == qp_kernels.SOLVE

    x_sol = torch.zeros(N, n, dtype=_WORK_DTYPE, device=device)
    feasible = torch.zeros(N, dtype=torch.bool, device=device)

    # Without real rows the QP is separable (P is diagonal): the box projection of -q/P is exact.
    if bool(trivial.any()):
        free_min = (-q_w / Pd).clamp(min=lb_w).clamp(max=ub_w)
        x_sol = torch.where(trivial.unsqueeze(1), free_min, x_sol)
        feasible = feasible | trivial

    iterations = 0
    idx = need_ipm.nonzero().squeeze(1)
    if idx.numel():
        B = idx.numel()
        x_i = torch.zeros(B, n, dtype=_WORK_DTYPE, device=device)
        converged = torch.zeros(B, dtype=torch.bool, device=device)
        certified = torch.zeros(B, dtype=torch.bool, device=device)
        rest = torch.arange(B, device=device)
        if method in ("auto", "active_set"):
            x_i, status, steps = qp_kernels.active_set(
                G_w, h_w, real, lb_w, ub_w, Pd, q_w, idx, tol, max_iter
            )
            iterations = int(steps.max())
            converged, certified = status == qp_kernels.OPTIMAL, status == qp_kernels.INFEASIBLE
            # What the active-set method could not settle (near-dependent rows, the iteration limit,
            # infeasibility without a bounded box to prove it) goes to the interior-point method.
            unsettled = status == qp_kernels.UNSETTLED
            rest = unsettled.nonzero().squeeze(1) if method == "auto" and bool(unsettled.any()) else rest[:0]
        if rest.numel():
            j = idx[rest]
            A, b, w = _stack_constraints(G_w[j], h_w[j], lb_w[j], ub_w[j], real[j], row_norm[j])
            x_r, conv_r, cert_r, steps_r = _ipm(A, b, w, m, lb_w[j], ub_w[j], Pd[j], q_w[j], tol, max_iter)
            x_i[rest], converged[rest], certified[rest] = x_r, conv_r, cert_r
            iterations += int(steps_r.max())
        # Clamp to the box (the shield's actuator limits then hold exactly; the change is within the
        # solver tolerance for a converged problem), and accept only points that really satisfy the
        # constraints (rows of unit norm).
        x_i, ok = qp_kernels.accept(
            G_w, h_w, real, lb_w, ub_w, idx, x_i, converged & ~certified, _FEAS_SLACK * tol
        )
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
