"""Batched solver for the small quadratic programs of a control-barrier-function shield.

A CBF shield projects every proposed action onto the set of safe actions, one small QP per
agent and environment::

    minimise  ½ xᵀ P x + qᵀ x        (P diagonal, positive)
    s.t.      G x ≤ h                (m rows, some of which may be padding)
              lb ≤ x ≤ ub            (actuator box)

With thousands of vectorised environments, calling a general-purpose solver once per problem
costs far more than the problems themselves, so :func:`solve_batch` solves the whole batch at
once with a primal-dual interior-point method (Mehrotra predictor-corrector) written in plain
torch. Every problem keeps its own iterate, step length and termination test; only the loop over
iterations is in Python. :func:`solve_piqp` solves one problem with PIQP through ``qpsolvers``
and is the reference the batched solver is tested and benchmarked against.

This module depends on torch and numpy only (``qpsolvers`` is imported lazily by the reference),
so it can be used without the simulators.
"""

from __future__ import annotations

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

# Backtracking factors tried by the step-length safeguard, largest step first.
_BACKTRACK = tuple(0.8**k for k in range(12))
# Sufficient decrease of the complementarity gap demanded of a step (Armijo-like).
_GAP_DECREASE = 0.01

# The feasibility test on the returned point allows this multiple of the solver tolerance, to
# absorb the final clamp to the box.
_FEAS_SLACK = 10.0


@dataclass
class QPResult:
    """Solutions of a batch of QPs.

    Attributes:
        x: ``(N, n)`` solutions, in the dtype of the inputs. For problems that are not
            ``feasible`` this is the fallback.
        feasible: ``(N,)`` bool, ``True`` where the solver converged (primal and dual residuals
            and duality gap below ``tol``) to a point that satisfies the constraints.
        iterations: number of interior-point iterations run for the batch (the slowest problem's
            count; 0 when no problem needed the iterative solver).
        max_violation: ``(N,)`` ``max(Gx - h, lb - x, x - ub, 0)`` over real rows at the returned
            ``x`` (``inf`` for problems whose data contain NaN).
    """

    x: torch.Tensor
    feasible: torch.Tensor
    iterations: int
    max_violation: torch.Tensor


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
    return torch.nan_to_num(viol, nan=float("inf"))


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
) -> QPResult:
    """Solve a batch of small convex QPs with box constraints.

    Each problem ``i`` is ``min ½ xᵀ diag(P_diag[i]) x + q[i]ᵀ x`` subject to
    ``G[i, j] x ≤ h[i, j]`` for the rows ``j`` with ``mask[i, j]`` and ``lb[i] ≤ x ≤ ub[i]``.
    Masked-out rows play no part at all, so a padded problem is the same problem as the unpadded
    one. Problems without real rows are solved in closed form (the box projection of the
    unconstrained minimiser ``-q / P_diag``); the rest by a batched Mehrotra predictor-corrector
    interior-point method whose n×n normal equations are factorised with batched Cholesky.

    Problems are flagged infeasible (and get the fallback) when their data are contradictory
    outright (``lb > ub``, a zero row with ``h < 0``, ``h = -inf``), when the dual iterate becomes
    a Farkas certificate of infeasibility, or when the iteration has not converged after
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
        tol: relative tolerance on the primal and dual residuals and the duality gap.
        max_iter: iteration limit of the interior-point method.

    Returns:
        A :class:`QPResult`; ``x`` and ``max_violation`` have the floating dtype of the inputs
        (float64 for integer inputs) and live on the device of ``lb``.

    Raises:
        ValueError: if shapes are inconsistent, or ``P_diag`` is not finite and positive.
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
    invalid = (
        torch.isnan(lb_w).any(1)
        | torch.isnan(ub_w).any(1)
        | ~torch.isfinite(q_w).all(1)
        | (mask_b.unsqueeze(-1) & ~torch.isfinite(G_w)).any(2).any(1)
        | (mask_b & torch.isnan(h_w)).any(1)
    )
    # Data that are contradictory on their own: an empty box, h = -inf, or a zero row with h < 0.
    row_norm = torch.linalg.vector_norm(torch.nan_to_num(G_w, nan=0.0, posinf=0.0, neginf=0.0), dim=2)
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
        A, b, w = _stack_constraints(
            G_w[idx], h_w[idx], lb_w[idx], ub_w[idx], real[idx], row_norm[idx]
        )
        x_i, converged, certified, steps = _ipm(A, b, w, Pd[idx], q_w[idx], tol, max_iter)
        iterations = int(steps.max())
        # Clamp to the box: the shield's actuator limits then hold exactly, and the change is
        # within the solver tolerance for a converged problem.
        x_i = x_i.clamp(min=lb_w[idx]).clamp(max=ub_w[idx])
        # Accept only points that really satisfy the (row-normalised) constraints.
        viol = ((A @ x_i.unsqueeze(-1)).squeeze(-1) - b).mul(w).amax(1).clamp_min(0.0)
        b_scale = 1.0 + (b.abs() * w).amax(1)
        ok = converged & ~certified & (viol <= _FEAS_SLACK * tol * b_scale) & torch.isfinite(x_i).all(1)
        x_sol[idx] = torch.where(ok.unsqueeze(1), x_i, 0.0)
        feasible[idx] = ok

    x_out = torch.where(feasible.unsqueeze(1), x_sol, fb).to(out_dtype)
    viol_out = max_violation(x_out.to(_WORK_DTYPE), G_w, h_w, lb_w, ub_w, mask=mask_b)
    viol_out = torch.where(invalid, float("inf"), viol_out).to(out_dtype)
    return QPResult(x=x_out, feasible=feasible, iterations=iterations, max_violation=viol_out)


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
    # Tighter than PIQP's defaults (1e-8 absolute) so that the reference is not the limiting
    # accuracy when the batched solver is compared to it.
    x = qpsolvers.solve_qp(
        P, q_np, G_np, h_np, lb=lb_np, ub=ub_np, solver="piqp", eps_abs=1e-10, eps_rel=1e-10
    )
    if x is None or not np.all(np.isfinite(x)):
        return None
    return np.asarray(x, dtype=np.float64)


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


def _batched_vector(
    v: Any, default: float, N: int, n: int, device: torch.device, name: str
) -> torch.Tensor:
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
    Pd: torch.Tensor,
    q: torch.Tensor,
    tol: float,
    max_iter: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Mehrotra predictor-corrector for ``min ½xᵀPx + qᵀx s.t. Ax + s = b, s ≥ 0`` (batched).

    Rows with ``w = 0`` are held at ``s = 1, z = 0`` with zero directions, i.e. absent.

    Returns:
        ``(x, converged, certified_infeasible, steps)`` where ``steps`` is the ``(B,)`` number of
        iterations each problem took.
    """
    B, _, n = A.shape
    At = A.transpose(1, 2)
    n_real = w.sum(1).clamp_min(1.0)
    live = w > 0
    b_scale = 1.0 + (b.abs() * w).amax(1)

    def mv(mat: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return (mat @ v.unsqueeze(-1)).squeeze(-1)

    def factor(row_weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        H = At @ (row_weight.unsqueeze(-1) * A)
        H.diagonal(dim1=1, dim2=2).add_(Pd)
        # cholesky_ex: a failed factorisation is reported per problem instead of raising.
        return torch.linalg.cholesky_ex(H)

    def solve(L: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
        return torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)

    # Initial point (as in CVXOPT): the least-squares solution of the KKT system without
    # complementarity, then s and z shifted into the positive orthant where needed.
    L0, _ = factor(w)
    x = solve(L0, -q + mv(At, b))
    r = mv(A, x) - b
    s, z = -r, r.clone()
    neg_inf = torch.tensor(-float("inf"), dtype=A.dtype, device=A.device)
    for v in (s, z):
        worst = torch.where(live, -v, neg_inf).amax(1, keepdim=True)
        v.copy_(torch.where(worst >= 0, v + 1.0 + worst, v))
    s = torch.where(live, s, 1.0)
    z = torch.where(live, z, 0.0)

    def step_to_boundary(v: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
        ratio = torch.where(live & (dv < 0), -v / dv, float("inf"))
        return ratio.amin(1)

    converged = torch.zeros(B, dtype=torch.bool, device=A.device)
    certified = torch.zeros_like(converged)
    stalled = torch.zeros_like(converged)
    steps = torch.zeros(B, dtype=torch.long, device=A.device)
    it = 0
    while True:
        rp = (mv(A, x) + s - b) * w
        Atz = mv(At, z)
        Px = Pd * x
        rd = Px + q + Atz
        mu = (s * z * w).sum(1) / n_real
        d_scale = 1.0 + torch.maximum(torch.maximum(q.abs().amax(1), Px.abs().amax(1)), Atz.abs().amax(1))
        # Complementarity is tested row by row: each row must be either tight (s ≤ tol) or have a
        # negligible multiplier (z ≤ tol). Then x is the exact solution of a QP whose b and q
        # differ from the true ones by O(tol), so x is accurate to O(tol) as well. The usual
        # average-gap test (μ ≤ tol) is not enough: a row with s = 1e-3 and z = 1e-4 passes it and
        # still moves x by 1e-4.
        row_done = (s <= tol * b_scale.unsqueeze(1)) | (z <= tol * d_scale.unsqueeze(1)) | ~live
        converged |= (
            (rp.abs().amax(1) <= tol * b_scale) & (rd.abs().amax(1) <= tol * d_scale) & row_done.all(1)
        )
        # Farkas: y ≥ 0 with Aᵀy = 0 and bᵀy < 0 proves {Ax ≤ b} empty. On an infeasible problem
        # the dual iterate grows along such a y while Aᵀz stays bounded, so z itself becomes one.
        y = z * w
        bty = (b * y).sum(1)
        certified |= ~converged & (bty < 0) & (mv(At, y).abs().amax(1) <= _FARKAS_TOL * -bty)
        active = ~(converged | certified | stalled)
        if it >= max_iter or not bool(active.any()):
            break
        it += 1

        L, info = factor(w * z / s)
        stalled |= info != 0
        active &= info == 0
        steps += active

        def newton(rc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            # Eliminate ds = -rp - A dx and dz = (Z (rp + A dx) - rc) / S from the KKT system;
            # what is left is the n×n system (P + Aᵀ S⁻¹Z A) dx = -rd - Aᵀ S⁻¹ (Z rp - rc).
            dx = solve(L, -rd - mv(At, (z * rp - rc) / s))
            Adx = mv(A, dx)
            ds = (-rp - Adx) * w
            dz = (z * (rp + Adx) - rc) / s * w
            return dx, ds, dz

        # Predictor: the pure Newton (affine-scaling) direction.
        dx, ds, dz = newton(s * z * w)
        alpha = torch.minimum(step_to_boundary(s, ds), step_to_boundary(z, dz)).clamp(max=1.0)
        a = alpha.unsqueeze(1)
        mu_aff = ((s + a * ds) * (z + a * dz) * w).sum(1) / n_real
        sigma = (mu_aff / mu.clamp_min(torch.finfo(A.dtype).tiny)).clamp(0.0, 1.0) ** 3
        # Corrector: centre by σμ and cancel the second-order term of the predictor.
        rc = (s * z + ds * dz - (sigma * mu).unsqueeze(1)) * w
        dx, ds, dz = newton(rc)
        alpha_max = torch.minimum(step_to_boundary(s, ds), step_to_boundary(z, dz))
        alpha = _safeguarded_step((_STEP_TO_BOUNDARY * alpha_max).clamp(max=1.0), s, ds, z, dz, w, mu, n_real)
        # torch.where, not multiplication by 0, so that NaN from a failed factorisation is dropped.
        alpha = torch.where(active, alpha, 0.0).unsqueeze(1)
        keep = active.unsqueeze(1)
        x = torch.where(keep, x + alpha * dx, x)
        s = torch.where(keep, s + alpha * ds, s)
        z = torch.where(keep, z + alpha * dz, z)

    return x, converged, certified, steps


def _safeguarded_step(
    alpha0: torch.Tensor,
    s: torch.Tensor,
    ds: torch.Tensor,
    z: torch.Tensor,
    dz: torch.Tensor,
    w: torch.Tensor,
    mu: torch.Tensor,
    n_real: torch.Tensor,
) -> torch.Tensor:
    """Largest step ``alpha0 · 0.8ᵏ`` along which the complementarity gap decreases enough.

    Plain Mehrotra can cycle on QPs: unlike in LPs, ``dsᵀdz = dxᵀ P dx ≥ 0`` along a feasible
    Newton direction, so a long step can raise the gap ``sᵀz`` and the iterates can jump between
    two regions indefinitely (seen on about 1 in 3000 random 2-variable problems). Requiring
    ``μ(α) ≤ (1 - 0.01 α) μ`` removes that. The candidates are evaluated at once, for the whole
    batch; if none qualifies, the shortest one is taken.
    """
    factors = torch.tensor(_BACKTRACK, dtype=s.dtype, device=s.device)
    cand = alpha0.unsqueeze(1) * factors  # (B, K)
    a = cand.unsqueeze(2)
    mu_c = ((s.unsqueeze(1) + a * ds.unsqueeze(1)) * (z.unsqueeze(1) + a * dz.unsqueeze(1)) * w.unsqueeze(1)).sum(
        2
    ) / n_real.unsqueeze(1)
    ok = mu_c <= (1.0 - _GAP_DECREASE * cand) * mu.unsqueeze(1)
    k = len(_BACKTRACK)
    first = torch.where(ok, torch.arange(k, device=s.device), k - 1).amin(1, keepdim=True)
    return cand.gather(1, first).squeeze(1)
