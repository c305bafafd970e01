"""The reference QP solver: one problem at a time with PIQP through ``qpsolvers``.

`solve_piqp` is what `tltl_bench.qp.solve_batch` is tested and benchmarked against, and what the shield
uses for a batch of a few problems (`tltl_bench.rl.shield`). ``qpsolvers`` is imported on the first
call, so that importing the package does not load the solver stack.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

# PIQP settings of the reference solver (see solve_piqp).
_PIQP_TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "eps_duality_gap_abs": 1e-14, "eps_duality_gap_rel": 1e-14}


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


def _np(a: Any) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=np.float64)
