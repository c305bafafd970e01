"""The interior-point stage of `tltl_bench.qp.solve_batch`: a batched Mehrotra predictor-corrector.

The problems the dual active-set method (`tltl_bench.qp.kernels`) cannot settle come here. Every problem
keeps its own iterate, step and termination test; only the loop over iterations is in Python. The
n×n normal equations are factorised with batched Cholesky, or by QR of their square root where forming
them would lose too many digits (`_factor`). Everything is float64.

Two drivers run the same steps: `interior_point` (the compiled route's, on the CPU) retires problems
from the batch as they finish and stops when none is left; `interior_point_fixed` (the tensor route's,
`tltl_bench.util.compiled.route`) runs a fixed number of iterations with finished problems frozen in
place, so that it never reads a value back to the host.
"""

from __future__ import annotations

import torch

# Fraction of the distance to the boundary of s, z > 0 that a step may cover; keeps the iterate
# strictly interior so that the divisions by s stay finite.
_STEP_TO_BOUNDARY = 0.99

# Relative tolerance of the Farkas certificate of infeasibility (see `interior_point`). An approximate
# certificate with this tolerance proves that every feasible point has ‖x‖₁ ≥ 1 / tol, so it can
# only misfire on problems whose feasible points all lie beyond 1e8, far outside any actuator box.
_FARKAS_TOL = 1e-8

# Relative rounding margin of the exact (box) infeasibility certificate.
_CERT_MARGIN = 1e-9

# Ratio max(z/s) / min(P) beyond which the normal equations are factorised by QR (see `_factor`).
_QR_SWITCH = 1e8

# Iterative-refinement steps of the corrector's Newton solve (see `_newton`).
_REFINE_STEPS = 1

# Finite stand-in for infinity in the iteration (bounds, masked maxima).
_HUGE = 1e300

# Sufficient decrease of the complementarity gap demanded of a step (Armijo-like), and the
# fraction of the maximal step taken when no step achieves it (see `_safeguarded_step`).
_GAP_DECREASE = 0.01
_SHORT_STEP = 0.1


def interior_point(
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
    G, live, dead, hu, hl, b, n_real, row_tol, lb, ub, lb_c, ub_c, Pd, sqrt_P, q, q_inf, x, s, z = _start(
        A, b, w, m, lb, ub, Pd, q, tol
    )
    # The approximate Farkas test is only needed where the box does not bound x.
    unbounded = bool((~torch.isfinite(lb) | ~torch.isfinite(ub)).any())
    stalled = torch.zeros(B, dtype=torch.bool, device=dev)

    # Results, filled in as problems leave the working set; `wid` maps working columns to problems.
    x_out = torch.zeros(n, B, dtype=dt, device=dev)
    conv_out = torch.zeros(B, dtype=torch.bool, device=dev)
    cert_out = torch.zeros(B, dtype=torch.bool, device=dev)
    steps_out = torch.zeros(B, dtype=torch.long, device=dev)
    wid = torch.arange(B, device=dev)
    it = 0
    while True:
        rp, rd, conv, cert = _tests(G, hu, hl, b, Pd, q, q_inf, row_tol, lb_c, ub_c, x, s, z, tol, unbounded)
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

        dx, ds, dz, alpha, bad = _direction(G, live, dead, hu, hl, n_real, Pd, sqrt_P, s, z, rp, rd)
        # A non-finite direction (overflow in a hopeless problem) freezes the problem; the next
        # check retires it as neither converged nor certified.
        if bool(bad.any()):
            stalled = stalled | bad
            alpha = torch.where(bad, 0.0, alpha)
            dx, ds, dz = (torch.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0) for d in (dx, ds, dz))
        x = x + alpha * dx
        s = s + alpha * ds
        z = z + alpha * dz

    return x_out.t(), conv_out, cert_out, steps_out


def interior_point_fixed(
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
    """`interior_point` without a value read back to the host: the formulation of the tensor route
    (`tltl_bench.util.compiled.route`), same arguments and results.

    Every problem stays in the batch for all ``max_iter`` iterations. One that converges, is
    certified infeasible or stalls is frozen from then on (its iterate no longer moves, by
    ``torch.where``), and its results are those of the iteration where it finished, as in
    `interior_point`; the end of the loop is fixed instead of waiting for the last problem, which
    would need the host to look. The choice between Cholesky and QR (`_factor`) and the approximate
    Farkas test (here per problem, where its box leaves x unbounded) are masks instead of branches.
    """
    B = A.shape[0]
    dev = A.device
    G, live, dead, hu, hl, b, n_real, row_tol, lb, ub, lb_c, ub_c, Pd, sqrt_P, q, q_inf, x, s, z = _start(
        A, b, w, m, lb, ub, Pd, q, tol, every_qr=True
    )
    unbounded = (~torch.isfinite(lb) | ~torch.isfinite(ub)).any(0)
    stalled = torch.zeros(B, dtype=torch.bool, device=dev)
    running = torch.ones(B, dtype=torch.bool, device=dev)
    x_out = torch.zeros_like(x)
    conv_out = torch.zeros(B, dtype=torch.bool, device=dev)
    cert_out = torch.zeros(B, dtype=torch.bool, device=dev)
    steps_out = torch.zeros(B, dtype=torch.long, device=dev)
    for it in range(max_iter + 1):
        rp, rd, conv, cert = _tests(G, hu, hl, b, Pd, q, q_inf, row_tol, lb_c, ub_c, x, s, z, tol, unbounded)
        finished = running if it == max_iter else running & (conv | cert | stalled)
        x_out = torch.where(finished, x, x_out)
        conv_out = torch.where(finished, conv, conv_out)
        cert_out = torch.where(finished, cert, cert_out)
        steps_out = torch.where(finished, it, steps_out)
        running = running & ~finished
        if it == max_iter:
            break
        dx, ds, dz, alpha, bad = _direction(
            G, live, dead, hu, hl, n_real, Pd, sqrt_P, s, z, rp, rd, every_qr=True
        )
        # As in `interior_point`, a non-finite direction freezes the problem (the next test retires
        # it); a frozen problem keeps its iterate exactly.
        stalled = stalled | bad
        move = running & ~bad
        x = torch.where(move, x + alpha * dx, x)
        s = torch.where(move, s + alpha * ds, s)
        z = torch.where(move, z + alpha * dz, z)
    return x_out.t(), conv_out, cert_out, steps_out


# The steps both formulations share, batch-last: vectors are (rows, B), G is (m, n, B).


def _start(
    A: torch.Tensor,
    b: torch.Tensor,
    w: torch.Tensor,
    m: int,
    lb: torch.Tensor,
    ub: torch.Tensor,
    Pd: torch.Tensor,
    q: torch.Tensor,
    tol: float,
    *,
    every_qr: bool = False,
) -> tuple[torch.Tensor, ...]:
    """The data in batch-last layout, then the initial point ``x, s, z`` (`every_qr`: see `_factor`)."""
    n = A.shape[2]
    dt = A.dtype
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
    Pd, q = Pd.t().contiguous(), q.t().contiguous()
    sqrt_P = Pd.sqrt()
    q_inf = q.abs().amax(0)

    # Initial point (as in CVXOPT): the least-squares solution of the KKT system without
    # complementarity, then s and z shifted into the positive orthant where needed.
    Li = _factor(G, live, Pd, sqrt_P, m, every_qr=every_qr)
    x = _solve(Li, _At_mul(G, b_init, m, n) - q)
    r = _A_mul(G, hu, hl, x) - b
    worst_s = (r - _HUGE * dead).amax(0)  # max over existing rows of -s
    worst_z = (-r - _HUGE * dead).amax(0)
    s = (-r + (worst_s >= 0).to(dt) * (1.0 + worst_s)) * live + dead
    z = (r + (worst_z >= 0).to(dt) * (1.0 + worst_z)) * live
    return G, live, dead, hu, hl, b, n_real, row_tol, lb, ub, lb_c, ub_c, Pd, sqrt_P, q, q_inf, x, s, z


def _tests(
    G: torch.Tensor,
    hu: torch.Tensor,
    hl: torch.Tensor,
    b: torch.Tensor,
    Pd: torch.Tensor,
    q: torch.Tensor,
    q_inf: torch.Tensor,
    row_tol: torch.Tensor,
    lb_c: torch.Tensor,
    ub_c: torch.Tensor,
    x: torch.Tensor,
    s: torch.Tensor,
    z: torch.Tensor,
    tol: float,
    unbounded: bool | torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(rp, rd, converged, certified)``: the primal and dual residuals at the iterate and the two
    termination tests. ``unbounded`` says where the approximate Farkas test applies: everywhere
    (``True``), nowhere (``False``), or a (B,) mask."""
    m, n = G.shape[0], G.shape[1]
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
    if isinstance(unbounded, torch.Tensor) or unbounded:
        bty = (b * z).sum(0)
        farkas = (bty < 0) & (Atz.abs().amax(0) <= _FARKAS_TOL * -bty)
        cert |= unbounded & farkas if isinstance(unbounded, torch.Tensor) else farkas
    cert &= ~conv
    return rp, rd, conv, cert


def _direction(
    G: torch.Tensor,
    live: torch.Tensor,
    dead: torch.Tensor,
    hu: torch.Tensor,
    hl: torch.Tensor,
    n_real: torch.Tensor,
    Pd: torch.Tensor,
    sqrt_P: torch.Tensor,
    s: torch.Tensor,
    z: torch.Tensor,
    rp: torch.Tensor,
    rd: torch.Tensor,
    *,
    every_qr: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(dx, ds, dz, alpha, bad)``: the predictor-corrector direction, its safeguarded step and
    where either is not finite (`every_qr`: see `_factor`)."""
    m = G.shape[0]
    dt = s.dtype
    W = z / s
    Li = _factor(G, W, Pd, sqrt_P, m, every_qr=every_qr)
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
    bad = ~torch.isfinite(alpha + dx.sum(0) + g1 + g2)
    return dx, ds, dz, alpha, bad


# Batch-last helpers of `interior_point`: vectors are (rows, B), G is (m, n, B), triangular factors (n, n, B).


def _A_mul(G: torch.Tensor, hu: torch.Tensor, hl: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``A x`` for ``A = [G; I; -I]``, with absent box rows zeroed by the masks ``hu``, ``hl``."""
    return torch.cat([(G * x.unsqueeze(0)).sum(1), x * hu, -x * hl], dim=0)


def _At_mul(G: torch.Tensor, v: torch.Tensor, m: int, n: int) -> torch.Tensor:
    """``Aᵀ v`` for ``v`` that vanishes on absent rows (true of z, dz and the Newton right sides)."""
    return (G * v[:m].unsqueeze(1)).sum(0) + v[m : m + n] - v[m + n :]


def _factor(
    G: torch.Tensor,
    W: torch.Tensor,
    Pd: torch.Tensor,
    sqrt_P: torch.Tensor,
    m: int,
    *,
    every_qr: bool = False,
) -> torch.Tensor:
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
    if every_qr:
        # The tensor route cannot ask which problems need it without reading `redo` back: every
        # problem is factorised both ways, and the QR kept where it is needed.
        L = torch.where(redo, _root_factor(G, W, sqrt_P, m), L)
    elif bool(redo.any()):
        idx = redo.nonzero().squeeze(1)
        L[:, :, idx] = _root_factor(G[:, :, idx], W[:, idx], sqrt_P[:, idx], m)
    return _tri_inv(L)


def _root_factor(G: torch.Tensor, W: torch.Tensor, sqrt_P: torch.Tensor, m: int) -> torch.Tensor:
    """The triangular factor of ``H`` (batch-last, (n, n, B)) from the QR of its square root ``C``."""
    n = G.shape[1]
    Wi = W.sqrt().t()  # (B, M), batch-first for torch.linalg.qr
    C = torch.cat(
        [
            torch.diag_embed(sqrt_P.t()),
            Wi[:, :m].unsqueeze(-1) * G.permute(2, 0, 1),
            torch.diag_embed(Wi[:, m : m + n]),
            torch.diag_embed(Wi[:, m + n :]),
        ],
        dim=1,
    )
    R = torch.linalg.qr(C, mode="r")[1]  # (B, n, n), Rᵀ R = H
    # A negative diagonal in R is harmless: Rᵀ is still a triangular factor of H.
    return R.permute(2, 1, 0)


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
