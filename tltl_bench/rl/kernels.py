"""The shield's compiled kernels (numba, over the fixed tables of `CBFShield`): each row's barrier values,
the test of the RL action against the linearised conditions, and the assembly of the QPs of the rows
that need one. `CBFShield` calls them on the host's arrays; the general torch path computes the same."""

from __future__ import annotations

import numba
import numpy as np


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
