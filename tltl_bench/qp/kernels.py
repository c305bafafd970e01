"""The compiled loops of `tltl_bench.qp.solve_batch`: the classification of the problems' data, the
dual active-set method of Goldfarb and Idnani (1983), and the acceptance test of a solution.

Each problem is::

    minimise ½ xᵀ diag(P) x + qᵀ x   s.t.  G x ≤ h (the rows marked real),  lb ≤ x ≤ ub

With ``y = √P x + q/√P`` it is the projection of the origin onto ``G̃ y ≤ h̃`` and a box (the box stays
a box). The method starts at the unconstrained minimiser with no active row and keeps the KKT
conditions of the active rows (equalities, multipliers ≥ 0) while it repairs the most violated row
p (a row of G̃ or a face of the box): it moves along ``-z``, ``z`` the part of ``ã_p`` orthogonal to
the active rows, while the multipliers change at the rates ``r = (N Nᵀ)⁻¹ N ã_p`` (N the active
rows), until either p is satisfied (it joins the active set) or an active multiplier reaches 0
(that row leaves). With no direction and no multiplier to drop, ``(−r, 1)`` is a Farkas
certificate: checked against the box, it proves the problem infeasible. When no row is violated
the point is optimal. A shield's QP has a handful of variables and few active rows, so most
problems end after 1-3 exact steps.

A problem is a few hundred floating-point operations, so the batch is a loop over problems compiled
with numba (split across as many threads as torch uses for large batches, `tltl_bench.util.compiled`),
not a sequence of batched tensor passes: on CPU those are bound by the number of passes over memory,
not by arithmetic. The compiled code is cached beside this file after the first call. Divisions follow
IEEE (``error_model="numpy"``: x/0 is ±inf or NaN, never an exception); every one is guarded.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from tltl_bench.util import compiled

# Outcomes, per problem.
_RUNNING, OPTIMAL, INFEASIBLE, UNSETTLED = 0, 1, 2, 3

# A row joins the active set only if it is this far (squared, rows of unit norm) from the span of
# the active rows, so that the active rows stay linearly independent with room to spare.
_ADD_MIN = 1e-12

# A multiplier limits the dual step only where its rate exceeds this (a rate of rounding size is 0).
_RATE_MIN = 1e-12

# Relative rounding margin of the infeasibility certificate.
_CERT_MARGIN = 1e-9

# Batches at least this large are split across threads (`tltl_bench.util.compiled`).
_PARALLEL_MIN = 256


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _solve_range(G, h, real, lb, ub, Pd, q, idx, tol, max_iter, x, status, steps, start, stop):
    """Problems ``idx[start:stop]`` of the batch; their results go to ``x``, ``status`` and ``steps``
    at ``start:stop``. Every array is C-contiguous float64 (``real`` bool, ``idx`` int64)."""
    _, m, n = G.shape
    M = m + 2 * n  # the rows of G, then the upper faces x_k ≤ ub_k, then the lower ones −x_k ≤ −lb_k
    # Work arrays, reused from problem to problem.
    A = np.zeros((M, n))  # all rows in y, of unit norm
    b = np.zeros(M)
    btol = np.zeros(M)  # a row is violated where ã·y exceeds this
    pick_ok = np.zeros(M, dtype=np.bool_)  # rows that may be picked: present and not active
    D = np.zeros(n)
    c = np.zeros(n)
    y = np.zeros(n)
    y_max = np.zeros(n)
    Nr = np.zeros((n, n))  # the active rows (at most n, independent), one per slot (0: free slot)
    gram = np.zeros((n, n))  # Nr Nrᵀ, with an identity row for each free slot
    L = np.zeros((n, n))  # its Cholesky factor
    used = np.zeros(n, dtype=np.bool_)
    slot = np.zeros(n, dtype=np.int64)  # the active rows' indices
    lam = np.zeros(n)  # their multipliers
    b_act = np.zeros(n)
    na = np.zeros(n)
    r = np.zeros(n)
    u = np.zeros(n)
    z = np.zeros(n)
    a_p = np.zeros(n)
    for t_out in range(start, stop):
        i = idx[t_out]
        bounded = True  # |y_k| ≤ y_max_k on the box, the scale of the Farkas test
        for k in range(n):
            D[k] = np.sqrt(Pd[i, k])
            c[k] = q[i, k] / D[k]
        # A row g·x ≤ h in y = D x + c: (g/D)·y ≤ h + (g/D)·c, scaled to unit norm.
        for j in range(m):
            live = real[i, j]
            if live:
                nrm = 0.0
                bj = h[i, j]
                for k in range(n):
                    g = G[i, j, k] / D[k]
                    A[j, k] = g
                    bj += g * c[k]
                    nrm += g * g
                nrm = np.sqrt(nrm)
                if nrm > 0:
                    for k in range(n):
                        A[j, k] /= nrm
                    bj /= nrm
                else:
                    live = False
            if not live:
                for k in range(n):
                    A[j, k] = 0.0
                bj = 0.0
            b[j] = bj
            pick_ok[j] = live
        for k in range(n):
            lo = D[k] * lb[i, k] + c[k]
            hi = D[k] * ub[i, k] + c[k]
            ju, jl = m + k, m + n + k
            for kk in range(n):
                A[ju, kk] = 0.0
                A[jl, kk] = 0.0
            A[ju, k] = 1.0
            A[jl, k] = -1.0
            fu, fl = np.isfinite(hi), np.isfinite(lo)
            b[ju] = hi if fu else 0.0
            b[jl] = -lo if fl else 0.0
            pick_ok[ju], pick_ok[jl] = fu, fl
            ym = max(abs(lo), abs(hi))
            if np.isfinite(ym):
                y_max[k] = ym
            else:
                y_max[k] = 0.0
                bounded = False
        for j in range(M):
            btol[j] = b[j] + tol * (1.0 + abs(b[j]))
        for k in range(n):
            y[k] = 0.0
            used[k] = False
            lam[k] = 0.0
            b_act[k] = 0.0
            slot[k] = 0
            for kk in range(n):
                Nr[k, kk] = 0.0
                gram[k, kk] = 0.0
            gram[k, k] = 1.0
        st = _RUNNING
        it = 0
        p = -1
        b_p = 0.0
        lam_p = 0.0
        while True:
            if p < 0:
                worst = -np.inf
                arg = -1
                for j in range(M):
                    if pick_ok[j]:
                        v = -btol[j]
                        for k in range(n):
                            v += A[j, k] * y[k]
                        if v > worst:
                            worst, arg = v, j
                if not worst > 0:
                    st = OPTIMAL
                    break
                p = arg
                for k in range(n):
                    a_p[k] = A[p, k]
                b_p = b[p]
            if it >= max_iter:
                break
            it += 1
            # The multipliers' rates r = gram⁻¹ (Nr ã_p), by Cholesky; ok: every pivot positive.
            ok = True
            for k in range(n):
                v = 0.0
                for kk in range(n):
                    v += Nr[k, kk] * a_p[kk]
                na[k] = v
            for jj in range(n):
                d = gram[jj, jj]
                for ii in range(jj):
                    d -= L[jj, ii] * L[jj, ii]
                if not d > 0:
                    ok = False
                    d = 2.2250738585072014e-308
                L[jj, jj] = np.sqrt(d)
                for ii in range(jj + 1, n):
                    v = gram[ii, jj]
                    for cc in range(jj):
                        v -= L[ii, cc] * L[jj, cc]
                    L[ii, jj] = v / L[jj, jj]
            for ii in range(n):
                v = na[ii]
                for cc in range(ii):
                    v -= L[ii, cc] * u[cc]
                u[ii] = v / L[ii, ii]
            for ii in range(n - 1, -1, -1):
                v = u[ii]
                for cc in range(ii + 1, n):
                    v -= L[cc, ii] * r[cc]
                r[ii] = v / L[ii, ii]
            zz = 0.0
            s_p = -b_p
            for kk in range(n):
                v = a_p[kk]
                for k in range(n):
                    v -= r[k] * Nr[k, kk]
                z[kk] = v
                zz += v * v
                s_p += a_p[kk] * y[kk]
            t_add = s_p / zz if zz > _ADD_MIN else np.inf
            t_drop = np.inf
            jd = 0
            any_free = False
            first_free = -1
            for k in range(n):
                if used[k] and r[k] > _RATE_MIN:
                    ratio = lam[k] / r[k]
                    if ratio < t_drop:
                        t_drop, jd = ratio, k
                if not used[k]:
                    any_free = True
                    if first_free < 0:
                        first_free = k
            t = min(t_add, t_drop)
            full = t_add <= t_drop
            stuck = np.isinf(t)
            fail = (not ok) or (not np.isfinite(s_p)) or (full and not stuck and not any_free)
            if stuck:
                # No step: μ = (−r, 1) ≥ 0 combines the rows into Ãᵀμ ≈ 0 with b̃ᵀμ < 0. For feasible
                # y, μᵀÃy ≤ μᵀb̃ and μᵀÃy ≥ −Σ|Ãᵀμ|·y_max, so this proves infeasibility on the box.
                btmu = b_p
                mag = abs(b_p)
                for k in range(n):
                    mu = max(-r[k], 0.0) if used[k] else 0.0
                    u[k] = mu
                    btmu += mu * b_act[k]
                    mag += abs(mu * b_act[k])
                acc = btmu
                for kk in range(n):
                    v = a_p[kk]
                    for k in range(n):
                        v += u[k] * Nr[k, kk]
                    acc += abs(v) * y_max[kk]
                proof = bounded and acc < -_CERT_MARGIN * (mag + 1.0)
                st = INFEASIBLE if proof and not fail else UNSETTLED
                break
            if fail:
                st = UNSETTLED
                break
            for k in range(n):
                y[k] -= t * z[k]
                lam[k] = max((lam[k] - t * r[k]) if used[k] else 0.0, 0.0)
            lam_p += t
            if full:  # p joins the first free slot
                k = first_free
                for kk in range(n):
                    Nr[k, kk] = a_p[kk]
                    gram[k, kk] = na[kk]
                    gram[kk, k] = na[kk]
                gram[k, k] = 1.0
                lam[k] = lam_p
                b_act[k] = b_p
                slot[k] = p
                used[k] = True
                pick_ok[p] = False
                p = -1
                lam_p = 0.0
            else:  # the row in slot jd leaves; p is still being added
                for kk in range(n):
                    Nr[jd, kk] = 0.0
                    gram[jd, kk] = 0.0
                    gram[kk, jd] = 0.0
                gram[jd, jd] = 1.0
                lam[jd] = 0.0
                pick_ok[slot[jd]] = True
                used[jd] = False
        if st == _RUNNING:
            st = UNSETTLED
        status[t_out] = st
        steps[t_out] = it
        for k in range(n):
            x[t_out, k] = (y[k] - c[k]) / D[k]


@numba.njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def _solve_parallel(G, h, real, lb, ub, Pd, q, idx, tol, max_iter, x, status, steps, chunks):
    per = (len(idx) + chunks - 1) // chunks
    for ch in numba.prange(chunks):
        start = ch * per
        stop = min(len(idx), start + per)
        if start < stop:
            _solve_range(G, h, real, lb, ub, Pd, q, idx, tol, max_iter, x, status, steps, start, stop)


def active_set(
    G: torch.Tensor,
    h: torch.Tensor,
    real: torch.Tensor,
    lb: torch.Tensor,
    ub: torch.Tensor,
    Pd: torch.Tensor,
    q: torch.Tensor,
    idx: torch.Tensor,
    tol: float,
    max_iter: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The problems ``idx`` of a batch, by the dual active-set method.

    Args:
        G: ``(N, m, n)`` rows (any nonzero norm; finite where ``real``).
        h: ``(N, m)`` right-hand sides (finite where ``real``).
        real: ``(N, m)`` bool, the rows that take part (nonzero rows only).
        lb, ub: ``(N, n)`` the box (``±inf`` for no bound), ``lb ≤ ub``.
        Pd: ``(N, n)`` positive diagonal of P; q: ``(N, n)`` linear cost.
        idx: ``(B,)`` the problems to solve.
        tol: a row counts as violated where it exceeds its bound by ``tol (1 + |bound|)``.
        max_iter: steps allowed (one per row added or dropped).

    Returns:
        ``(x, status, steps)`` for the ``B`` problems, on the device of ``G``: ``status`` is
        `OPTIMAL`, `INFEASIBLE` (certified) or `UNSETTLED` (nearly dependent active rows, the
        iteration limit, or infeasibility that an unbounded box cannot prove).
    """
    data = (_f64(G), _f64(h), _bool(real), _f64(lb), _f64(ub), _f64(Pd), _f64(q), _i64(idx))
    B, n = len(idx), G.shape[2]
    x = np.zeros((B, n))
    status = np.zeros(B, dtype=np.int8)
    steps = np.zeros(B, dtype=np.int64)
    threads = compiled.chunks(B, _PARALLEL_MIN)
    if threads > 1:
        _solve_parallel(*data, tol, max_iter, x, status, steps, threads)
    else:
        _solve_range(*data, tol, max_iter, x, status, steps, 0, B)
    return compiled.back(x, status, steps, like=G)


# What `classify` finds a problem to be.
INVALID, CONTRADICTORY, TRIVIAL, SOLVE = 0, 1, 2, 3


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _classify(G, h, mask, lb, ub, q, kind, real, row_norm):
    N, m, n = G.shape
    for i in range(N):
        invalid, contradictory, any_real = False, False, False
        for k in range(n):
            lo, hi = lb[i, k], ub[i, k]
            if np.isnan(lo) or np.isnan(hi) or not np.isfinite(q[i, k]):
                invalid = True
            if lo > hi or lo == np.inf or hi == -np.inf:
                contradictory = True
        for j in range(m):
            v = 0.0
            for k in range(n):
                g = G[i, j, k]
                if mask[i, j] and not np.isfinite(g):
                    invalid = True
                v += g * g
            row_norm[i, j] = np.sqrt(v)
            hj = h[i, j]
            live = mask[i, j]
            if live and np.isnan(hj):
                invalid = True
            if live and (hj == -np.inf or (row_norm[i, j] == 0 and hj < 0)):
                contradictory = True
            real[i, j] = live and row_norm[i, j] != 0 and hj < np.inf  # (NaN h: the comparison is False)
            any_real = any_real or real[i, j]
        if invalid:
            kind[i] = INVALID
        elif contradictory:
            kind[i] = CONTRADICTORY
        else:
            kind[i] = SOLVE if any_real else TRIVIAL


def classify(
    G: torch.Tensor, h: torch.Tensor, mask: torch.Tensor, lb: torch.Tensor, ub: torch.Tensor, q: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What each problem of a batch is, from its data alone, in one pass.

    Returns:
        ``kind`` ``(N,)``: `INVALID` (NaN in the bounds, h or a real row of G, an infinite entry in a
        real row of G, or a non-finite q), else `CONTRADICTORY` (an empty box, an infinite bound on
        the wrong side, h = −inf, or a zero row with h < 0), else `SOLVE` if it has a row that takes
        part, else `TRIVIAL`; ``real`` ``(N, m)`` the rows that take part (real, nonzero, h < +inf,
        not NaN); ``row_norm`` ``(N, m)`` the rows' Euclidean norms (float64).
    """
    N, m = h.shape
    kind = np.zeros(N, dtype=np.int8)
    real = np.zeros((N, m), dtype=np.bool_)
    row_norm = np.zeros((N, m))
    _classify(_f64(G), _f64(h), _bool(mask), _f64(lb), _f64(ub), _f64(q), kind, real, row_norm)
    return compiled.back(kind, real, row_norm, like=G)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _accept(G, h, real, lb, ub, idx, x, settled, slack, ok):
    _, m, n = G.shape
    for t in range(len(idx)):
        i = idx[t]
        good = settled[t]
        for k in range(n):
            v = min(max(x[t, k], lb[i, k]), ub[i, k])
            x[t, k] = v
            if not np.isfinite(v):
                good = False
        for j in range(m):
            if real[i, j] and good:
                nrm, gx = 0.0, 0.0
                for k in range(n):
                    nrm += G[i, j, k] * G[i, j, k]
                    gx += G[i, j, k] * x[t, k]
                nrm = np.sqrt(nrm)
                hn = h[i, j] / nrm
                if gx / nrm - hn > slack * (1.0 + abs(hn)):
                    good = False
        ok[t] = good


def accept(
    G: torch.Tensor,
    h: torch.Tensor,
    real: torch.Tensor,
    lb: torch.Tensor,
    ub: torch.Tensor,
    idx: torch.Tensor,
    x: torch.Tensor,
    settled: torch.Tensor,
    slack: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The solutions ``x`` ``(B, n)`` of the problems ``idx``, clamped to their box, and ``ok``:
    ``settled`` and every real row, scaled to unit norm, holds to within ``slack (1 + |h|)``."""
    xs = np.array(x.detach().cpu().numpy(), dtype=np.float64, order="C")  # a copy: clamped in place
    ok = np.zeros(len(idx), dtype=np.bool_)
    _accept(_f64(G), _f64(h), _bool(real), _f64(lb), _f64(ub), _i64(idx), xs, _bool(settled), slack, ok)
    return compiled.back(xs, ok, like=G)


def _f64(t: torch.Tensor) -> np.ndarray:
    return compiled.host(t, np.float64)


def _bool(t: torch.Tensor) -> np.ndarray:
    return compiled.host(t, np.bool_)


def _i64(t: torch.Tensor) -> np.ndarray:
    return compiled.host(t, np.int64)
