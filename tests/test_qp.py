"""Tests of the batched CBF-shield QP solver against PIQP (via qpsolvers)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numba
import numpy as np
import pytest
import torch

import tltl_bench.qp as qp_package
from tltl_bench.qp import QPResult, max_violation, solve_batch, solve_piqp
from tltl_bench.qp import kernels as qp_kernels

XTOL = 1e-5  # agreement with PIQP required by the shield


def random_feasible(
    rng: np.random.Generator, N: int, n: int, m: int, *, cost: bool = True
) -> dict[str, np.ndarray]:
    """Random problems that are feasible by construction.

    A point x0 is drawn first; the rows are random with h = G x0 + slack (slack ≥ 0, some rows
    exactly tight at x0) and the box contains x0. With ``cost`` the objective is a random
    ½ xᵀ diag(P) x + qᵀ x, otherwise the default ½‖x‖².
    """
    x0 = rng.normal(size=(N, n))
    G = rng.normal(size=(N, m, n))
    slack = rng.uniform(0.0, 1.0, size=(N, m)) * (rng.uniform(size=(N, m)) > 0.2)
    h = np.einsum("bmn,bn->bm", G, x0) + slack
    lb = x0 - rng.uniform(0.1, 2.0, size=(N, n))
    ub = x0 + rng.uniform(0.1, 2.0, size=(N, n))
    P = rng.uniform(0.5, 2.0, size=(N, n)) if cost else np.ones((N, n))
    q = rng.normal(size=(N, n)) * 2.0 if cost else np.zeros((N, n))
    return {"G": G, "h": h, "lb": lb, "ub": ub, "P_diag": P, "q": q}


def batch(p: dict[str, np.ndarray], **kw) -> QPResult:
    t = {k: torch.as_tensor(v) for k, v in p.items()}
    return solve_batch(t["G"], t["h"], t["lb"], t["ub"], P_diag=t["P_diag"], q=t["q"], **kw)


def reference(p: dict[str, np.ndarray], i: int) -> np.ndarray | None:
    return solve_piqp(p["G"][i], p["h"][i], p["lb"][i], p["ub"][i], P_diag=p["P_diag"][i], q=p["q"][i])


def assert_no_nan(res: QPResult) -> None:
    assert torch.isfinite(res.x).all()
    assert not torch.isnan(res.max_violation).any()


# --- The reference itself ------------------------------------------------------------------------


def test_piqp_hand_solved_cases() -> None:
    big = np.full(2, 10.0)
    # min ‖x‖² s.t. x0 ≥ 1  →  (1, 0)
    x = solve_piqp(np.array([[-1.0, 0.0]]), np.array([-1.0]), -big, big)
    np.testing.assert_allclose(x, [1.0, 0.0], atol=1e-8)
    # min ‖x‖² s.t. x0 + x1 ≥ 2  →  (1, 1)
    x = solve_piqp(np.array([[-1.0, -1.0]]), np.array([-2.0]), -big, big)
    np.testing.assert_allclose(x, [1.0, 1.0], atol=1e-8)
    # 1-D, box only: min ½x² + 2x on [-1, 1]  →  -1 (the unconstrained minimiser -2, clipped)
    x = solve_piqp(None, None, np.array([-1.0]), np.array([1.0]), q=np.array([2.0]))
    np.testing.assert_allclose(x, [-1.0], atol=1e-8)
    # min ½(2 x0² + x1²) - 2 x0 - x1  →  (1, 1) unconstrained, and the row x0 ≤ 0.5 makes it (0.5, 1)
    x = solve_piqp(
        np.array([[1.0, 0.0]]),
        np.array([0.5]),
        -big,
        big,
        P_diag=np.array([2.0, 1.0]),
        q=np.array([-2.0, -1.0]),
    )
    np.testing.assert_allclose(x, [0.5, 1.0], atol=1e-8)
    # contradictory rows x0 ≤ -1 and -x0 ≤ -1
    assert solve_piqp(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0]), -big, big) is None


# --- Agreement with the reference ----------------------------------------------------------------


METHODS = ("auto", "active_set", "ipm")


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(
    ("n", "m", "cost"),
    [(4, 6, False), (4, 6, True), (2, 3, True), (8, 16, True), (1, 1, True)],
)
def test_matches_piqp_on_random_feasible(n: int, m: int, cost: bool, method: str) -> None:
    rng = np.random.default_rng(1000 * n + m + cost)
    N = 80
    p = random_feasible(rng, N, n, m, cost=cost)
    res = batch(p, method=method)
    assert res.x.shape == (N, n) and res.x.dtype == torch.float64
    assert res.feasible.all()
    assert res.max_violation.max() <= 1e-6
    assert res.iterations <= 30
    for i in range(N):
        ref = reference(p, i)
        assert ref is not None
        np.testing.assert_allclose(res.x[i].numpy(), ref, atol=XTOL, rtol=0)


@pytest.mark.parametrize("method", METHODS)
def test_matches_piqp_without_box(method: str) -> None:
    rng = np.random.default_rng(7)
    N, n, m = 50, 3, 5
    p = random_feasible(rng, N, n, m)
    p["lb"] = np.full((N, n), -np.inf)
    p["ub"] = np.full((N, n), np.inf)
    res = batch(p, method=method)
    assert res.feasible.all()
    for i in range(N):
        np.testing.assert_allclose(res.x[i].numpy(), reference(p, i), atol=XTOL, rtol=0)


@pytest.mark.parametrize("method", ("auto", "ipm"))
def test_matches_piqp_on_degenerate_problems(method: str) -> None:
    """Duplicated rows and equalities written as two opposite rows (dependent active rows)."""
    rng = np.random.default_rng(11)
    N, n, m = 60, 4, 6
    p = random_feasible(rng, N, n, m)
    p["G"][:, 1], p["h"][:, 1] = p["G"][:, 0], p["h"][:, 0]  # duplicate
    p["G"][:, 3], p["h"][:, 3] = -p["G"][:, 2], -p["h"][:, 2]  # g2·x = h2
    res = batch(p, method=method)
    for i in range(N):
        ref = reference(p, i)
        assert bool(res.feasible[i]) == (ref is not None)
        if ref is not None:
            np.testing.assert_allclose(res.x[i].numpy(), ref, atol=XTOL, rtol=0)


def test_row_scaling_does_not_matter() -> None:
    rng = np.random.default_rng(3)
    p = random_feasible(rng, 40, 4, 6)
    scaled = dict(p)
    scale = 10.0 ** rng.uniform(-3, 3, size=(40, 6, 1))
    scaled["G"], scaled["h"] = p["G"] * scale, p["h"] * scale[..., 0]
    a, b = batch(p), batch(scaled)
    assert a.feasible.all() and b.feasible.all()
    torch.testing.assert_close(a.x, b.x, atol=1e-6, rtol=0)


# --- Infeasible problems -------------------------------------------------------------------------


def test_contradictory_rows_are_infeasible() -> None:
    G = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]], dtype=torch.float64)  # x0 ≤ -1 and x0 ≥ 1
    h = torch.tensor([[-1.0, -1.0]], dtype=torch.float64)
    lb, ub = torch.full((1, 2), -5.0, dtype=torch.float64), torch.full((1, 2), 5.0, dtype=torch.float64)
    res = solve_batch(G, h, lb, ub)
    assert not res.feasible.any()
    assert_no_nan(res)
    torch.testing.assert_close(res.x, torch.zeros(1, 2, dtype=torch.float64))  # default fallback
    fb = torch.tensor([[0.25, -0.5]], dtype=torch.float64)
    res = solve_batch(G, h, lb, ub, fallback=fb)
    torch.testing.assert_close(res.x, fb)
    # max_violation is reported at the fallback: x0 = 0.25 violates x0 ≥ 1 by 0.75
    torch.testing.assert_close(res.max_violation, torch.tensor([1.25], dtype=torch.float64))


def test_infeasible_also_without_box() -> None:
    G = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]], dtype=torch.float64)
    h = torch.tensor([[-1.0, -1.0]], dtype=torch.float64)
    inf = torch.full((1, 2), float("inf"), dtype=torch.float64)
    res = solve_batch(G, h, -inf, inf)
    assert not res.feasible.any()
    assert_no_nan(res)


def test_various_infeasible_kinds_never_raise() -> None:
    n = 2
    lb = torch.full((5, n), -1.0, dtype=torch.float64)
    ub = torch.full((5, n), 1.0, dtype=torch.float64)
    G = torch.zeros(5, 2, n, dtype=torch.float64)
    h = torch.ones(5, 2, dtype=torch.float64)
    G[0, 0, 0], h[0, 0] = -1.0, -2.0  # row x0 ≥ 2 outside the box x0 ≤ 1
    lb[1, 1], ub[1, 1] = 0.5, -0.5  # empty box
    h[2, 1] = -1.0  # zero row 0 ≤ -1
    G[3, 0] = torch.tensor([1.0, 1.0])  # x0 + x1 ≤ -2 - 1e-3: just outside the box corner
    h[3, 0] = -2.0 - 1e-3
    G[4, 0] = torch.tensor([1.0, 1.0])  # x0 + x1 ≤ -2 + 1e-3: just inside (feasible)
    h[4, 0] = -2.0 + 1e-3
    res = solve_batch(G, h, lb, ub)
    assert res.feasible.tolist() == [False, False, False, False, True]
    assert_no_nan(res)
    # a lower bound of +inf cannot be met: infeasible, finite fallback, infinite violation
    lb[0, 0], ub[0, 0] = float("inf"), float("inf")
    res = solve_batch(G, h, lb, ub)
    assert not res.feasible[0] and torch.isfinite(res.x).all()
    assert res.max_violation[0] == float("inf")


def test_nan_data_mark_only_their_problem() -> None:
    rng = np.random.default_rng(5)
    p = random_feasible(rng, 6, 3, 4)
    t = {k: torch.as_tensor(v).clone() for k, v in p.items()}
    t["G"][1, 2, 0] = float("nan")
    t["h"][3, 0] = float("nan")
    t["lb"][4, 1] = float("nan")
    res = solve_batch(t["G"], t["h"], t["lb"], t["ub"], P_diag=t["P_diag"], q=t["q"])
    assert res.feasible.tolist() == [True, False, True, False, False, True]
    assert torch.isfinite(res.x).all()
    assert torch.isinf(res.max_violation[[1, 3, 4]]).all()
    clean = batch(p)
    torch.testing.assert_close(res.x[[0, 2, 5]], clean.x[[0, 2, 5]])


@pytest.mark.parametrize("method", METHODS)
def test_mixed_batch(method: str) -> None:
    rng = np.random.default_rng(9)
    N, n, m = 64, 4, 6
    p = random_feasible(rng, N, n, m)
    bad = rng.uniform(size=N) < 0.4
    # Make the first row contradict the second: g1 = -g0 and h1 < -h0.
    p["G"][bad, 1] = -p["G"][bad, 0]
    p["h"][bad, 1] = -p["h"][bad, 0] - rng.uniform(0.1, 1.0, size=bad.sum())
    fallback = torch.as_tensor(rng.normal(size=(N, n)))
    res = batch(p, fallback=fallback, method=method)
    assert_no_nan(res)
    assert res.feasible.numpy().tolist() == (~bad).tolist()
    torch.testing.assert_close(res.x[torch.as_tensor(bad)], fallback[torch.as_tensor(bad)])
    for i in range(N):
        ref = reference(p, i)
        if bad[i]:
            assert ref is None
        else:
            np.testing.assert_allclose(res.x[i].numpy(), ref, atol=XTOL, rtol=0)


# --- Masking and the box-only case ---------------------------------------------------------------


def test_masked_rows_are_ignored() -> None:
    rng = np.random.default_rng(13)
    N, n, m, pad = 50, 4, 5, 3
    p = random_feasible(rng, N, n, m)
    G = np.concatenate([p["G"], rng.normal(size=(N, pad, n))], axis=1)
    h = np.concatenate([p["h"], np.full((N, pad), -100.0)], axis=1)  # contradictory if active
    h[:, m] = np.nan  # garbage in padding must not matter either
    G[:, m + 1, 0] = np.inf
    mask = np.zeros((N, m + pad), dtype=bool)
    mask[:, :m] = True
    # shuffle the real rows among the padding, per problem
    perm = np.argsort(rng.uniform(size=(N, m + pad)), axis=1)
    G = np.take_along_axis(G, perm[..., None], axis=1)
    h = np.take_along_axis(h, perm, axis=1)
    mask = np.take_along_axis(mask, perm, axis=1)
    t = {k: torch.as_tensor(v) for k, v in p.items()}
    padded = solve_batch(
        torch.as_tensor(G),
        torch.as_tensor(h),
        t["lb"],
        t["ub"],
        mask=torch.as_tensor(mask),
        P_diag=t["P_diag"],
        q=t["q"],
    )
    plain = batch(p)
    assert padded.feasible.all() and plain.feasible.all()
    torch.testing.assert_close(padded.x, plain.x, atol=1e-9, rtol=0)
    torch.testing.assert_close(padded.max_violation, plain.max_violation, atol=1e-9, rtol=0)


@pytest.mark.parametrize("how", ["m0", "none", "all_masked"])
def test_box_only_is_projection_of_unconstrained_minimiser(how: str) -> None:
    rng = np.random.default_rng(17)
    N, n = 100, 3
    lb = torch.as_tensor(rng.uniform(-2, 0, size=(N, n)))
    ub = lb + torch.as_tensor(rng.uniform(0, 2, size=(N, n)))
    ub[0, 0] = float("inf")
    lb[1, 1] = -float("inf")
    P = torch.as_tensor(rng.uniform(0.5, 2, size=(N, n)))
    q = torch.as_tensor(rng.normal(size=(N, n)) * 3)
    if how == "m0":
        G, h, mask = torch.zeros(N, 0, n, dtype=torch.float64), torch.zeros(N, 0, dtype=torch.float64), None
    elif how == "none":
        G = h = mask = None
    else:
        G = torch.as_tensor(rng.normal(size=(N, 2, n)))
        h = torch.full((N, 2), -1e3, dtype=torch.float64)
        mask = torch.zeros(N, 2, dtype=torch.bool)
    res = solve_batch(G, h, lb, ub, mask=mask, P_diag=P, q=q)
    expected = torch.minimum(torch.maximum(-q / P, lb), ub)
    assert res.feasible.all()
    assert res.iterations == 0
    torch.testing.assert_close(res.x, expected, atol=0, rtol=0)
    for i in range(5):
        ref = solve_piqp(None, None, lb[i], ub[i], P_diag=P[i], q=q[i])
        np.testing.assert_allclose(res.x[i].numpy(), ref, atol=XTOL)


# --- Dtypes, options and API ---------------------------------------------------------------------


def test_float32_input() -> None:
    rng = np.random.default_rng(19)
    p = random_feasible(rng, 64, 4, 6)
    t32 = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in p.items()}
    res = solve_batch(t32["G"], t32["h"], t32["lb"], t32["ub"], P_diag=t32["P_diag"], q=t32["q"])
    assert res.x.dtype == torch.float32 and res.max_violation.dtype == torch.float32
    assert res.feasible.all()
    # Same problems, rounded to float32 and solved in float64, agree to float32 precision.
    p64 = {k: v.astype(np.float32).astype(np.float64) for k, v in p.items()}
    torch.testing.assert_close(res.x.double(), batch(p64).x, atol=1e-6, rtol=1e-6)
    assert res.max_violation.max() <= 1e-5


def test_default_objective_is_min_norm() -> None:
    # min ‖x‖² s.t. x0 ≥ 1  →  (1, 0); and x0 + x1 ≥ 2  →  (1, 1)
    G = torch.tensor([[[-1.0, 0.0]], [[-1.0, -1.0]]], dtype=torch.float64)
    h = torch.tensor([[-1.0], [-2.0]], dtype=torch.float64)
    lb, ub = torch.full((2, 2), -10.0, dtype=torch.float64), torch.full((2, 2), 10.0, dtype=torch.float64)
    res = solve_batch(G, h, lb, ub)
    torch.testing.assert_close(
        res.x, torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=torch.float64), atol=1e-6, rtol=0
    )
    assert res.feasible.all()


def test_broadcast_cost_and_tolerance() -> None:
    rng = np.random.default_rng(23)
    p = random_feasible(rng, 30, 4, 6, cost=False)
    t = {k: torch.as_tensor(v) for k, v in p.items()}
    q = torch.tensor([0.5, -1.0, 0.0, 2.0], dtype=torch.float64)
    loose = solve_batch(t["G"], t["h"], t["lb"], t["ub"], q=q, tol=1e-5)
    tight = solve_batch(t["G"], t["h"], t["lb"], t["ub"], q=q.expand(30, 4), tol=1e-9)
    assert loose.feasible.all() and tight.feasible.all()
    assert loose.iterations <= tight.iterations
    for i in range(30):
        ref = solve_piqp(p["G"][i], p["h"][i], p["lb"][i], p["ub"][i], q=q.numpy())
        np.testing.assert_allclose(tight.x[i].numpy(), ref, atol=1e-7, rtol=0)
        np.testing.assert_allclose(loose.x[i].numpy(), ref, atol=1e-3, rtol=0)


def test_max_iter_zero_never_claims_convergence() -> None:
    rng = np.random.default_rng(29)
    p = random_feasible(rng, 10, 3, 4)
    res = batch(p, max_iter=0)
    assert not res.feasible.any()
    assert res.iterations == 0
    assert_no_nan(res)


def _active_set_status(p: dict[str, np.ndarray]) -> torch.Tensor:
    t = {k: torch.as_tensor(v) for k, v in p.items()}
    real = torch.ones(t["h"].shape, dtype=torch.bool)
    idx = torch.arange(t["G"].shape[0])
    _, status, _ = qp_kernels.active_set(
        t["G"], t["h"], real, t["lb"], t["ub"], t["P_diag"], t["q"], idx, 1e-7, 50
    )
    return status


def test_active_set_settles_shield_sized_problems_and_proves_infeasibility() -> None:
    """On problems of a shield's size the active-set method settles every problem itself (exactly, in
    a few steps): the feasible ones optimal, the contradictory ones with a checked Farkas proof."""
    rng = np.random.default_rng(31)
    N, n, m = 200, 4, 10
    p = random_feasible(rng, N, n, m, cost=False)
    bad = rng.uniform(size=N) < 0.3
    p["G"][bad, 1] = -p["G"][bad, 0]
    p["h"][bad, 1] = -p["h"][bad, 0] - rng.uniform(0.1, 1.0, size=bad.sum())
    status = _active_set_status(p)
    assert (status[torch.as_tensor(~bad)] == qp_kernels.OPTIMAL).all()
    assert (status[torch.as_tensor(bad)] == qp_kernels.INFEASIBLE).all()
    res = batch(p, method="active_set")
    assert res.iterations <= 2 * n + 2
    for i in range(N):
        if not bad[i]:
            np.testing.assert_allclose(res.x[i].numpy(), reference(p, i), atol=1e-8, rtol=0)


def test_auto_hands_what_the_active_set_cannot_prove_to_the_interior_point_method() -> None:
    # Contradictory rows and no box: no bound to check a Farkas certificate against.
    G = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]], dtype=torch.float64)
    h = torch.tensor([[-1.0, -1.0]], dtype=torch.float64)
    inf = torch.full((1, 2), float("inf"), dtype=torch.float64)
    p = {"G": G.numpy(), "h": h.numpy(), "lb": (-inf).numpy(), "ub": inf.numpy(),
         "P_diag": np.ones((1, 2)), "q": np.zeros((1, 2))}  # fmt: skip
    assert int(_active_set_status(p)[0]) == qp_kernels.UNSETTLED
    assert not solve_batch(G, h, -inf, inf, method="active_set").feasible.any()
    res = solve_batch(G, h, -inf, inf)  # auto: the interior-point method certifies it
    assert not res.feasible.any() and res.iterations > 0


def test_unknown_method_raises() -> None:
    lb, ub = torch.zeros(1, 2), torch.ones(1, 2)
    with pytest.raises(ValueError, match="method"):
        solve_batch(None, None, lb, ub, method="simplex")


def test_max_violation_helper() -> None:
    x = torch.tensor([[0.0, 2.0]], dtype=torch.float64)
    G = torch.tensor([[[1.0, 1.0], [1.0, -1.0]]], dtype=torch.float64)
    h = torch.tensor([[1.0, 10.0]], dtype=torch.float64)
    lb, ub = torch.full((1, 2), -1.0, dtype=torch.float64), torch.full((1, 2), 1.5, dtype=torch.float64)
    torch.testing.assert_close(max_violation(x, G, h, lb, ub), torch.tensor([1.0], dtype=torch.float64))
    mask = torch.tensor([[False, True]])
    torch.testing.assert_close(
        max_violation(x, G, h, lb, ub, mask=mask), torch.tensor([0.5], dtype=torch.float64)
    )


def test_invalid_arguments_raise() -> None:
    lb, ub = torch.zeros(2, 3), torch.ones(2, 3)
    G, h = torch.zeros(2, 1, 3), torch.ones(2, 1)
    with pytest.raises(ValueError, match="P_diag"):
        solve_batch(G, h, lb, ub, P_diag=torch.tensor([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="G must have shape"):
        solve_batch(torch.zeros(2, 1, 4), h, lb, ub)
    with pytest.raises(ValueError, match="h must have shape"):
        solve_batch(G, torch.ones(2, 2), lb, ub)
    with pytest.raises(ValueError, match="mask"):
        solve_batch(G, h, lb, ub, mask=torch.ones(2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="both"):
        solve_batch(G, None, lb, ub)


def test_the_package_stands_alone() -> None:
    # In a fresh interpreter, the QP package loads no simulator and no other part of tltl_bench than the
    # shared helpers (`tltl_bench.util`).
    code = (
        "import sys, tltl_bench.qp\n"
        "bad = [m for m in ('mujoco', 'robosuite', 'pettingzoo', 'torchrl', 'qpsolvers') if m in sys.modules]\n"
        "bad += [m for m in sys.modules if m.startswith('tltl_bench.')\n"
        "        and not m.startswith(('tltl_bench.qp', 'tltl_bench.util'))]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(qp_package.__file__).parents[2])


def test_threads_split_the_batch_without_changing_it() -> None:
    # Large batches are split into one chunk per thread (as many as torch uses); every chunk boundary
    # must leave the results exactly as one thread gives them.
    if numba.get_num_threads() < 2:
        pytest.skip("numba has one thread here: nothing is split")
    rng = np.random.default_rng(37)
    p = random_feasible(rng, 1001, 4, 6)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = batch(p)
        torch.set_num_threads(2)
        two = batch(p)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one.x, two.x) and torch.equal(one.feasible, two.feasible)
    assert one.feasible.all()
