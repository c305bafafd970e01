"""The tensor route's formulations of the kernels of `tltl_bench.qp.kernels`: the classification of the
problems' data, the dual active-set method of Goldfarb and Idnani, and the acceptance test of a solution.

Each function takes the arguments of its namesake in `kernels` and gives the same results, as batched
torch operations on the device of the tensors (`tltl_bench.util.compiled.route`: on a GPU), with no
value read back to the host: no ``.item()``, no ``bool()`` of a tensor, no ``nonzero`` or boolean-mask
indexing, and no branch or early exit that depends on the data. The active-set method therefore runs
all ``max_iter`` of its steps on every problem; a problem that has finished (optimal, certified
infeasible, or unsettled) keeps its state from then on, by ``torch.where``. Everything is float64.

`classify` and `accept` repeat the compiled loops' arithmetic in the same order, with a correctly
rounded square root (`_sqrt`), so their results are the same bit for bit. `active_set` makes the same choices (the most violated row first, the first of
equal candidates, the same thresholds) and ends with the same status on ordinary problems; its sums
and its Cholesky solves are batched library calls, so ``x`` agrees to rounding, not bit for bit.
"""

from __future__ import annotations

import torch

from tltl_bench.qp.kernels import (
    _ADD_MIN,
    _CERT_MARGIN,
    _RATE_MIN,
    _RUNNING,
    CONTRADICTORY,
    INFEASIBLE,
    INVALID,
    OPTIMAL,
    SOLVE,
    TRIVIAL,
    UNSETTLED,
)

__all__ = ["accept", "active_set", "classify"]

_F64 = torch.float64
_INF = float("inf")


def classify(
    G: torch.Tensor, h: torch.Tensor, mask: torch.Tensor, lb: torch.Tensor, ub: torch.Tensor, q: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What each problem of a batch is, from its data alone: `tltl_bench.qp.kernels.classify`.

    Returns:
        ``kind`` ``(N,)`` int8 (`INVALID`, `CONTRADICTORY`, `TRIVIAL` or `SOLVE`), ``real`` ``(N, m)``
        the rows that take part, ``row_norm`` ``(N, m)`` the rows' Euclidean norms (float64).
    """
    G, h, lb, ub, q = (t.to(_F64) for t in (G, h, lb, ub, q))
    mask = mask.to(torch.bool)
    N, m, n = G.shape
    # The squares summed in the compiled loop's order (from 0.0, k ascending): the same bits.
    sq = torch.zeros(N, m, dtype=_F64, device=G.device)
    for k in range(n):
        sq = sq + G[..., k] * G[..., k]
    row_norm = _sqrt(sq)
    invalid = (lb.isnan() | ub.isnan() | ~q.isfinite()).any(1)
    invalid = invalid | (mask.unsqueeze(-1) & ~G.isfinite()).flatten(1).any(1) | (mask & h.isnan()).any(1)
    contradictory = ((lb > ub) | (lb == _INF) | (ub == -_INF)).any(1)
    contradictory = contradictory | (mask & ((h == -_INF) | ((row_norm == 0) & (h < 0)))).any(1)
    real = mask & (row_norm != 0) & (h < _INF)  # (NaN h: the comparison is False)
    kind = torch.where(real.any(1), SOLVE, TRIVIAL)
    kind = torch.where(contradictory, CONTRADICTORY, kind)
    kind = torch.where(invalid, INVALID, kind).to(torch.int8)
    return kind, real, row_norm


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
    ``settled`` and every real row, scaled to unit norm, holds to within ``slack (1 + |h|)``
    (`tltl_bench.qp.kernels.accept`)."""
    G, h, lb, ub = (t.to(_F64).index_select(0, idx) for t in (G, h, lb, ub))
    real = real.to(torch.bool).index_select(0, idx)
    B, m, n = G.shape
    x = x.to(_F64)
    # The compiled loop's min(max(x, lb), ub), with Python's rule for NaN: max(a, b) is b only where
    # b > a, min(a, b) is b only where b < a.
    v = torch.where(lb > x, lb, x)
    v = torch.where(ub < v, ub, v)
    good = settled.to(torch.bool) & v.isfinite().all(1)
    nrm = torch.zeros(B, m, dtype=_F64, device=G.device)
    gx = torch.zeros(B, m, dtype=_F64, device=G.device)
    for k in range(n):  # the compiled loop's order of the sums
        nrm = nrm + G[..., k] * G[..., k]
        gx = gx + G[..., k] * v[:, k : k + 1]
    nrm = _sqrt(nrm)
    hn = h / nrm
    broken = real & (gx / nrm - hn > slack * (1.0 + hn.abs()))  # (NaN: the comparison is False)
    return v, good & ~broken.any(1)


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
    """The problems ``idx`` of a batch, by the dual active-set method (`tltl_bench.qp.kernels`).

    The arguments and results are those of `tltl_bench.qp.kernels.active_set`; the method is the
    same (see there). Every problem takes part in all ``max_iter`` steps: each step first picks the
    most violated row for the problems that are not adding one (none violated: optimal), then moves
    every running problem; a final pick after the last step settles the problems it made optimal.
    A problem's ``steps`` counts the steps it was running in, as the compiled loop's does.

    The state is batch-first: the active rows are kept in n slots (``Nr``, one row per slot, zero
    in a free slot) with their Gram matrix (an identity row for a free slot), whose systems are
    solved by batched Cholesky (`torch.linalg.cholesky_ex`, which reports a failed pivot instead of
    raising).
    """
    G, h, lb, ub, Pd, q = (t.to(_F64).index_select(0, idx) for t in (G, h, lb, ub, Pd, q))
    real = real.to(torch.bool).index_select(0, idx)
    B, m, n = G.shape
    M = m + 2 * n  # the rows of G, then the upper faces x_k ≤ ub_k, then the lower ones −x_k ≤ −lb_k
    dev = G.device

    # The problem in y = D x + c: a row g·x ≤ h becomes (g/D)·y ≤ h + (g/D)·c, scaled to unit norm.
    D = Pd.sqrt()
    c = q / D
    Gt = G / D.unsqueeze(1)
    bj, sq = h, torch.zeros(B, m, dtype=_F64, device=dev)
    for k in range(n):  # the compiled loop's order of the sums
        bj = bj + Gt[..., k] * c[:, k : k + 1]
        sq = sq + Gt[..., k] * Gt[..., k]
    nrm = sq.sqrt()
    live = real & (nrm > 0)
    rows_g = torch.where(live.unsqueeze(-1), Gt / nrm.unsqueeze(-1), 0.0)
    lo, hi = D * lb + c, D * ub + c
    fu, fl = hi.isfinite(), lo.isfinite()
    eye = torch.eye(n, dtype=_F64, device=dev).expand(B, n, n)
    A = torch.cat([rows_g, eye, -eye], dim=1)  # (B, M, n)
    b = torch.cat([torch.where(live, bj / nrm, 0.0), torch.where(fu, hi, 0.0), torch.where(fl, -lo, 0.0)], 1)
    btol = b + tol * (1.0 + b.abs())  # a row is violated where ã·y exceeds this
    pick_ok = torch.cat([live, fu, fl], dim=1)  # rows that may be picked: present and not active
    # |y_k| ≤ y_max_k on the box: the scale of the Farkas test, which needs a bounded box.
    y_max = torch.where(hi.abs() > lo.abs(), hi.abs(), lo.abs())
    bounded = y_max.isfinite().all(1)
    y_max = torch.where(y_max.isfinite(), y_max, 0.0)

    y = torch.zeros(B, n, dtype=_F64, device=dev)
    Nr = torch.zeros(B, n, n, dtype=_F64, device=dev)
    gram = eye.clone()
    used = torch.zeros(B, n, dtype=torch.bool, device=dev)
    slot = torch.zeros(B, n, dtype=torch.long, device=dev)  # the active rows' indices
    lam = torch.zeros(B, n, dtype=_F64, device=dev)  # their multipliers
    b_act = torch.zeros(B, n, dtype=_F64, device=dev)
    p = torch.full((B,), -1, dtype=torch.long, device=dev)  # the row being added (−1: none)
    a_p = torch.zeros(B, n, dtype=_F64, device=dev)
    b_p = torch.zeros(B, dtype=_F64, device=dev)
    lam_p = torch.zeros(B, dtype=_F64, device=dev)
    status = torch.full((B,), _RUNNING, dtype=torch.int8, device=dev)
    steps = torch.zeros(B, dtype=torch.long, device=dev)
    row_ids = torch.arange(M, device=dev)
    slot_ids = torch.arange(n, device=dev)

    def pick(y, pick_ok, status, p, a_p, b_p):
        """The most violated row for the running problems without one; optimal where there is none."""
        want = (status == _RUNNING) & (p < 0)
        v = (A * y.unsqueeze(1)).sum(-1) - btol
        v = torch.where(pick_ok & ~v.isnan(), v, -_INF)  # (the compiled loop never picks NaN)
        worst, arg = v.max(1)  # the first of equal maxima, as in the compiled loop
        new = want & (worst > 0)
        status = torch.where(want & ~(worst > 0), OPTIMAL, status)
        p = torch.where(new, arg, p)
        a_p = torch.where(new.unsqueeze(1), A.gather(1, arg.view(B, 1, 1).expand(B, 1, n)).squeeze(1), a_p)
        b_p = torch.where(new, b.gather(1, arg.unsqueeze(1)).squeeze(1), b_p)
        return status, p, a_p, b_p

    for _ in range(max_iter):
        status, p, a_p, b_p = pick(y, pick_ok, status, p, a_p, b_p)
        run = status == _RUNNING
        steps = steps + run.long()
        # The multipliers' rates r = gram⁻¹ (Nr ã_p); ok: the factorisation had every pivot positive.
        na = (Nr * a_p.unsqueeze(1)).sum(-1)
        L, info = torch.linalg.cholesky_ex(gram)
        ok = info == 0
        r = torch.cholesky_solve(na.unsqueeze(-1), L).squeeze(-1)
        z = a_p - (r.unsqueeze(-1) * Nr).sum(1)
        zz = (z * z).sum(-1)
        s_p = (a_p * y).sum(-1) - b_p
        t_add = torch.where(zz > _ADD_MIN, s_p / zz, _INF)
        ratio = torch.where(used & (r > _RATE_MIN), lam / r, _INF)
        t_drop, jd = ratio.min(1)  # the first of equal minima (slot 0 when none limits the step)
        free = ~used
        first_free = free.to(torch.int8).argmax(1)
        t = torch.where(t_drop < t_add, t_drop, t_add)
        full = t_add <= t_drop
        stuck = t.isinf()
        fail = ~ok | ~s_p.isfinite() | (full & ~stuck & ~free.any(1))
        # No step: μ = (−r, 1) ≥ 0 combines the rows into Ãᵀμ ≈ 0 with b̃ᵀμ < 0. For feasible y,
        # μᵀÃy ≤ μᵀb̃ and μᵀÃy ≥ −Σ|Ãᵀμ|·y_max, so this proves infeasibility on the box.
        mu = torch.where(used, (-r).clamp_min(0.0), 0.0)
        btmu = b_p + (mu * b_act).sum(-1)
        mag = b_p.abs() + (mu * b_act).abs().sum(-1)
        acc = btmu + ((a_p + (mu.unsqueeze(-1) * Nr).sum(1)).abs() * y_max).sum(-1)
        proof = bounded & (acc < -_CERT_MARGIN * (mag + 1.0))
        status = torch.where(run & stuck, torch.where(proof & ~fail, INFEASIBLE, UNSETTLED), status)
        status = torch.where(run & ~stuck & fail, UNSETTLED, status)
        go = run & ~stuck & ~fail
        go1 = go.unsqueeze(1)
        y = torch.where(go1, y - t.unsqueeze(1) * z, y)
        lam = torch.where(go1, torch.where(used, lam - t.unsqueeze(1) * r, 0.0).clamp_min(0.0), lam)
        lam_p = torch.where(go, lam_p + t, lam_p)
        # A full step: p joins the first free slot. A partial one: the row in slot jd leaves.
        add, drop = go & full, go & ~full
        into = add.unsqueeze(1) & (slot_ids == first_free.unsqueeze(1))  # (B, n)
        out = drop.unsqueeze(1) & (slot_ids == jd.unsqueeze(1))
        Nr = torch.where(into.unsqueeze(-1), a_p.unsqueeze(1), torch.where(out.unsqueeze(-1), 0.0, Nr))
        # The Gram matrix: the new row's products with the others (na), 1 on its diagonal; a freed
        # slot becomes an identity row.
        gram = torch.where(into.unsqueeze(-1), na.unsqueeze(1), gram)
        gram = torch.where(into.unsqueeze(1), na.unsqueeze(-1), gram)
        gram = torch.where(into.unsqueeze(-1) & into.unsqueeze(1), 1.0, gram)
        gram = torch.where(out.unsqueeze(-1) | out.unsqueeze(1), eye, gram)
        lam = torch.where(into, lam_p.unsqueeze(1), torch.where(out, 0.0, lam))
        b_act = torch.where(into, b_p.unsqueeze(1), b_act)
        leaving = slot.gather(1, jd.unsqueeze(1))
        pick_ok = (pick_ok & ~(add.unsqueeze(1) & (row_ids == p.unsqueeze(1)))) | (
            drop.unsqueeze(1) & (row_ids == leaving)
        )
        slot = torch.where(into, p.unsqueeze(1), slot)
        used = (used | into) & ~out
        p = torch.where(add, -1, p)
        lam_p = torch.where(add, 0.0, lam_p)
    status, p, a_p, b_p = pick(y, pick_ok, status, p, a_p, b_p)
    status = torch.where(status == _RUNNING, UNSETTLED, status)
    return (y - c) / D, status, steps


def _sqrt(x: torch.Tensor) -> torch.Tensor:
    """The correctly rounded square root of ``x ≥ 0`` (or NaN), as the compiled loops' ``np.sqrt``.

    CUDA's double-precision ``sqrt`` is correctly rounded, but torch's on the CPU is MKL's vector
    square root, whose "high accuracy" mode is one ulp off for about one value in a hundred. On the
    CPU the root is taken as the Cholesky factor of 1×1 matrices instead: LAPACK's ``potrf`` takes
    the processor's own (IEEE) square root of the pivot, and leaves 0 and NaN as they are; its report
    of a non-positive pivot is not needed here.
    """
    if x.device.type != "cpu":
        return x.sqrt()
    return torch.linalg.cholesky_ex(x.reshape(-1, 1, 1))[0].reshape(x.shape)
