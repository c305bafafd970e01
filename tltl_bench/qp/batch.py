"""The batched solver for the small quadratic programs of a control-barrier-function shield.

A CBF shield projects every proposed action onto the set of safe actions, one small QP per
agent and environment::

    minimise  ½ xᵀ P x + qᵀ x        (P diagonal, positive)
    s.t.      G x ≤ h                (m rows, some of which may be padding)
              lb ≤ x ≤ ub            (actuator box)

With thousands of vectorised environments, calling a general-purpose solver once per problem
costs far more than the problems themselves, so :func:`solve_batch` solves the whole batch at
once: first with the dual active-set method of Goldfarb and Idnani (a shield's QP has a handful of
variables and few active rows, so it ends in a few exact steps; a loop over problems compiled with
numba, in `tltl_bench.qp.kernels`), then, for the rare problems that method cannot settle, with a
primal-dual interior-point method (`tltl_bench.qp.ipm`).

On a GPU (the tensor route of `tltl_bench.util.compiled.route`) the same methods run as batched
tensor operations (`tltl_bench.qp.tensor_kernels`, `tltl_bench.qp.ipm.interior_point_fixed`) with no
value read back to the host: every problem goes through every stage for a fixed number of steps, and
each problem's answer is chosen from the stages' by ``torch.where`` (`_solve_dense`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from tltl_bench.qp import kernels, tensor_kernels
from tltl_bench.qp.ipm import interior_point, interior_point_fixed
from tltl_bench.util import compiled
from tltl_bench.util.lazy import DeferredFields

__all__ = ["QPResult", "max_violation", "solve_batch"]

# Everything is computed in float64: the normal equations become ill-conditioned near the
# solution (z/s spans many orders of magnitude) and float32 would cap the accuracy around 1e-4.
_WORK_DTYPE = torch.float64

# The feasibility test on the returned point allows this multiple of the solver tolerance, to
# absorb the final clamp to the box.
_FEAS_SLACK = 10.0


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
            methods where both ran; 0 when no problem needed an iterative solver). On the tensor
            route it is computed when first read, since it needs values on the host.
        max_violation: ``(N,)`` ``max(Gx - h, lb - x, x - ub, 0)`` over real rows at the returned
            ``x`` (``inf`` for problems whose data contain NaN); computed when first read.
    """

    x: torch.Tensor
    feasible: torch.Tensor
    iterations: int | Callable[[], int]
    max_violation: torch.Tensor | Callable[[], torch.Tensor]

    _deferred = ("iterations", "max_violation")  # the shield reads neither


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
            On the tensor route every method runs all of them, finished problems held as they are.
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
    tensor = compiled.tensor_route(lb_in)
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
    if P_diag is not None:
        # A modelling error rather than a property of one problem: the method needs strict convexity.
        # Raising needs the values on the host, so the check reads them where the caller keeps them,
        # before they are moved; on the tensor route once per tensor (`compiled.check_once`), so that
        # a constant passed step after step (`recover`'s, the shield's only P_diag) is read back once.
        compiled.check_once(torch.as_tensor(P_diag), _check_positive)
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
    kind, real, row_norm = (tensor_kernels if tensor else kernels).classify(G_w, h_w, mask_b, lb_w, ub_w, q_w)
    invalid = kind == kernels.INVALID
    trivial = kind == kernels.TRIVIAL
    need_ipm = kind == kernels.SOLVE
    if tensor:
        x_sol, feasible, iterations = _solve_dense(
            G_w, h_w, real, row_norm, lb_w, ub_w, Pd, q_w, trivial, need_ipm, tol, max_iter, method
        )
        return _result(x_sol, feasible, iterations, fb, out_dtype, invalid, G_w, h_w, lb_w, ub_w, mask_b)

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
            x_i, status, steps = kernels.active_set(G_w, h_w, real, lb_w, ub_w, Pd, q_w, idx, tol, max_iter)
            iterations = int(steps.max())
            converged, certified = status == kernels.OPTIMAL, status == kernels.INFEASIBLE
            # What the active-set method could not settle (near-dependent rows, the iteration limit,
            # infeasibility without a bounded box to prove it) goes to the interior-point method.
            unsettled = status == kernels.UNSETTLED
            rest = unsettled.nonzero().squeeze(1) if method == "auto" and bool(unsettled.any()) else rest[:0]
        if rest.numel():
            j = idx[rest]
            A, b, w = _stack_constraints(G_w[j], h_w[j], lb_w[j], ub_w[j], real[j], row_norm[j])
            x_r, conv_r, cert_r, steps_r = interior_point(
                A, b, w, m, lb_w[j], ub_w[j], Pd[j], q_w[j], tol, max_iter
            )
            x_i[rest], converged[rest], certified[rest] = x_r, conv_r, cert_r
            iterations += int(steps_r.max())
        # Clamp to the box (the shield's actuator limits then hold exactly; the change is within the
        # solver tolerance for a converged problem), and accept only points that really satisfy the
        # constraints (rows of unit norm).
        x_i, ok = kernels.accept(
            G_w, h_w, real, lb_w, ub_w, idx, x_i, converged & ~certified, _FEAS_SLACK * tol
        )
        x_sol[idx] = torch.where(ok.unsqueeze(1), x_i, 0.0)
        feasible[idx] = ok

    return _result(x_sol, feasible, iterations, fb, out_dtype, invalid, G_w, h_w, lb_w, ub_w, mask_b)


# --- Internals ------------------------------------------------------------------------------------


def _result(
    x_sol: torch.Tensor,
    feasible: torch.Tensor,
    iterations: int | Callable[[], int],
    fb: torch.Tensor,
    out_dtype: torch.dtype,
    invalid: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    lb: torch.Tensor,
    ub: torch.Tensor,
    mask: torch.Tensor,
) -> QPResult:
    """The `QPResult` of the solutions: the fallback where infeasible, the violation when read."""
    x_out = torch.where(feasible.unsqueeze(1), x_sol, fb).to(out_dtype)

    def violation() -> torch.Tensor:
        viol = max_violation(x_out.to(_WORK_DTYPE), G, h, lb, ub, mask=mask)
        return torch.where(invalid, float("inf"), viol).to(out_dtype)

    return QPResult(x=x_out, feasible=feasible, iterations=iterations, max_violation=violation)


def _solve_dense(
    G: torch.Tensor,
    h: torch.Tensor,
    real: torch.Tensor,
    row_norm: torch.Tensor,
    lb: torch.Tensor,
    ub: torch.Tensor,
    Pd: torch.Tensor,
    q: torch.Tensor,
    trivial: torch.Tensor,
    solve: torch.Tensor,
    tol: float,
    max_iter: int,
    method: str,
) -> tuple[torch.Tensor, torch.Tensor, Callable[[], int] | int]:
    """The tensor route of `solve_batch`: ``(x, feasible, iterations)`` with no value read back.

    The compiled route selects the problems of each stage (``nonzero``) and skips the stages no
    problem needs, which needs the host to look at the data. Here every problem goes through every
    stage: the closed form, the active-set method (`tensor_kernels.active_set`), the interior-point
    method (`interior_point_fixed`, run on all problems and kept where the active set left a problem
    unsettled) and the acceptance test; each problem's answer is picked by ``torch.where``. Only the
    shapes decide what runs. The rows of problems that are not to be solved take no part, so that
    their data (NaN, an empty box) stay out of the arithmetic of the others' stages. ``iterations``
    is a function of no argument: its value is on the device.
    """
    N, m, n = G.shape
    free_min = (-q / Pd).clamp(min=lb).clamp(max=ub)  # the closed form of the problems without rows
    x_sol = torch.where(trivial.unsqueeze(1), free_min, 0.0)
    if N == 0 or m == 0:  # no problem has a row: nothing is iterative
        return x_sol, trivial, 0
    dev = G.device
    idx = torch.arange(N, device=dev)
    real = real & solve.unsqueeze(1)
    x = torch.zeros(N, n, dtype=_WORK_DTYPE, device=dev)
    converged = certified = torch.zeros(N, dtype=torch.bool, device=dev)
    unsettled = torch.ones(N, dtype=torch.bool, device=dev)
    no_steps = torch.zeros(N, dtype=torch.long, device=dev)
    as_steps = ipm_steps = no_steps
    if method in ("auto", "active_set"):
        x, status, as_steps = tensor_kernels.active_set(G, h, real, lb, ub, Pd, q, idx, tol, max_iter)
        converged, certified = status == kernels.OPTIMAL, status == kernels.INFEASIBLE
        unsettled = status == kernels.UNSETTLED
        as_steps = torch.where(solve, as_steps, 0)
    if method in ("auto", "ipm"):
        A, b, w = _stack_constraints(G, h, lb, ub, real, row_norm)
        x_r, conv_r, cert_r, steps_r = interior_point_fixed(A, b, w, m, lb, ub, Pd, q, tol, max_iter)
        x = torch.where(unsettled.unsqueeze(1), x_r, x)
        converged = torch.where(unsettled, conv_r, converged)
        certified = torch.where(unsettled, cert_r, certified)
        ipm_steps = torch.where(unsettled & solve, steps_r, 0)
    # As on the compiled route: clamped to the box, and accepted only where the rows really hold.
    x, ok = tensor_kernels.accept(G, h, real, lb, ub, idx, x, converged & ~certified, _FEAS_SLACK * tol)
    ok = ok & solve
    x_sol = torch.where(ok.unsqueeze(1), x, x_sol)

    def iterations() -> int:
        return int(as_steps.max()) + int(ipm_steps.max())

    return x_sol, trivial | ok, iterations


def _check_positive(P: torch.Tensor) -> None:
    if not bool(torch.all(torch.isfinite(P) & (P > 0))):
        raise ValueError("P_diag must be finite and positive")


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
