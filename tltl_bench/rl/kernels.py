"""The shield's compiled kernels (numba, over the fixed tables of `CBFShield`): each row's barrier values,
the test of the RL action against the linearised conditions, and the assembly of the QPs of the rows
that need one. `CBFShield` calls them on the host's arrays; the general torch path computes the same.

Each has its tensor route's twin (`*_tensors`, `tltl_bench.util.compiled.route`): the same formulas as
batched tensor operations on the tables' device, bit for bit the loops' results."""

from __future__ import annotations

import numba
import numpy as np
import torch

from tltl_bench.util import compiled


@numba.njit(cache=True, nogil=True)
def barrier_values(q, long, flt, b, values, h, cbf_min):
    """Per row i at state q[i]: barrier k (slot k of q's row of `long`/`flt`: its column of the values;
    its sign; +inf after it when unused) is h = sign·value (0 in unused slots); cbf_min their least
    (+inf for none; NaN if one is NaN, as a tensor min has it)."""
    for i in range(values.shape[0]):
        qi = q[i]
        low = np.inf
        for k in range(b):
            if flt[qi, b + k] != 0:  # an unused slot
                h[i, k] = 0
                continue
            v = values[i, long[qi, k]] * flt[qi, k]
            h[i, k] = v
            if np.isnan(v) or v < low:
                low = low if np.isnan(low) else v
        cbf_min[i] = low


@numba.njit(cache=True, nogil=True)
def barrier_test(q, long, flt, b, values_t, sub, lb, ub, delta, keep, h_t, rhs, need, cbf_min):
    """`_barrier_values` at s_t, and per row i the linearised conditions: barrier k's column of `sub`
    (the predicted values' barrier columns) is in slot b + k of `long`, its margin δ there in `delta`;
    rhs = (h_pred − δ) − (1 − α)(h_t − δ) (0 in unused slots). Row i needs the QP if some rhs < 0 or its action is out of its own bounds
    (lb > 0 or ub < 0)."""
    barrier_values(q, long, flt, b, values_t, h_t, cbf_min)
    for i in range(values_t.shape[0]):
        qi = q[i]
        broken = False
        for k in range(b):
            if flt[qi, b + k] != 0:
                rhs[i, k] = 0
                continue
            s, c = flt[qi, k], long[qi, b + k]
            r = (sub[i, c] * s - delta[c]) - keep * (h_t[i, k] - delta[c])
            rhs[i, k] = r
            broken = broken or r < 0
        for d in range(lb.shape[1]):
            broken = broken or lb[i, d] > 0 or ub[i, d] < 0
        need[i] = broken


@numba.njit(cache=True, nogil=True)
def assemble(ix, q, long, flt, ok, b, rows, dims, rhs, lb, ub, a_sub, G, h, sel, lb_ix, ub_ix, hold):
    """`CBFShield._assemble`: row t is environment ix[t]; barrier k's column among `rows`' is in slot
    b + k of `long`, its sign in slot k of `flt`."""
    for t in range(len(ix)):
        i = ix[t]
        qi = q[i]
        for k in range(b):
            col, s = long[qi, b + k], flt[qi, k]
            for d in range(len(dims)):
                G[t, k, d] = -(s * rows[t, col, dims[d]])  # s = ±1: the product is exact
            r = rhs[i, k]
            h[t, k] = 0 if np.isnan(r) else r
            sel[t, k] = ok[qi, k]
        for d in range(len(dims)):
            lo, hi = lb[i, d], ub[i, d]
            v = -a_sub[i, d]
            if v < lo:  # clamp(min=lo, max=hi): hi where lo > hi, NaN stays NaN
                v = lo
            if v > hi:
                v = hi
            lb_ix[t, d], ub_ix[t, d], hold[t, d] = lo, hi, v


def barrier_values_tensors(q, long, flt, b, values):
    """`barrier_values` on tensors: (N, b) h (0 in unused slots) and (N,) cbf_min."""
    lq, fq = long.index_select(0, q), flt.index_select(0, q)
    unused = fq[:, b : 2 * b] != 0
    v = values.gather(1, lq[:, :b]) * fq[:, :b]
    h = torch.where(unused, torch.zeros_like(v), v)
    cbf_min = compiled.first_min(torch.where(unused, torch.full_like(v, torch.inf), v))  # NaN wins
    return h, cbf_min


def barrier_test_tensors(q, long, flt, b, values_t, sub, lb, ub, delta, keep):
    """`barrier_test` on tensors: (N, b) h_t and rhs, (N,) need and cbf_min; `delta` the (U,) margins
    of the predicted values' columns, `keep` = 1 − α as a number."""
    h_t, cbf_min = barrier_values_tensors(q, long, flt, b, values_t)
    lq, fq = long.index_select(0, q), flt.index_select(0, q)
    unused = fq[:, b : 2 * b] != 0
    c = lq[:, b : 2 * b]
    d = delta.index_select(0, c.reshape(-1)).reshape(c.shape)
    r = (sub.gather(1, c) * fq[:, :b] - d) - keep * (h_t - d)
    rhs = torch.where(unused, torch.zeros_like(r), r)
    need = ((rhs < 0) & ~unused).any(dim=1) | ((lb > 0) | (ub < 0)).any(dim=1)
    return h_t, rhs, need, cbf_min


def assemble_tensors(ix, q, long, flt, ok, b, rows, dims, rhs, lb, ub, a_sub):
    """`assemble` on tensors: G (B, b, D), h (B, b), the real barriers (B, b), the bounds and the
    fallback hold (B, D) of rows `ix`."""
    qi = q.index_select(0, ix)
    lq, fq = long.index_select(0, qi), flt.index_select(0, qi)
    jac = rows.index_select(2, dims)  # (B, U, D)
    g = jac.gather(1, lq[:, b : 2 * b, None].expand(-1, -1, len(dims)))
    G = -(fq[:, :b, None] * g)  # the sign is ±1: the product is exact
    h = torch.nan_to_num(rhs.index_select(0, ix), nan=0.0, posinf=torch.inf, neginf=-torch.inf)
    lo, hi = lb.index_select(0, ix), ub.index_select(0, ix)
    hold = torch.clamp(-a_sub.index_select(0, ix), lo, hi)
    return G, h, ok.index_select(0, qi), lo, hi, hold
