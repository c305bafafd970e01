"""Tests of the QP solver's tensor route (the GPU's, `tltl_bench.util.compiled.route`) against its compiled
route, on the CPU: the same kernels' results, the same solutions, and no value read back to the host."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch

from tltl_bench.qp import kernels, solve_batch, solve_piqp, tensor_kernels
from tltl_bench.util import compiled
from tltl_bench.util.syncs import HostSyncs

INF = float("inf")
NAN = float("nan")


@pytest.fixture(autouse=True)
def one_thread():
    """The tensor route's operations on these small batches take microseconds each; on a machine whose
    cores are shared, waking torch's thread pool for each of them costs far more than the work. numba's
    threading layer is started first: starting it resets the OpenMP thread count that torch's parallel
    regions use (while `torch.get_num_threads` still reports the old one)."""
    numba.get_num_threads()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal bit for bit, but for the payload of NaNs (NaN in the same places)."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if not a.is_floating_point():
        return torch.equal(a, b)
    nan = a.isnan()
    return torch.equal(nan, b.isnan()) and torch.equal(
        torch.where(nan, 0.0, a).view(torch.int64), torch.where(nan, 0.0, b).view(torch.int64)
    )


def shield_like(
    rng: np.random.Generator, N: int, n: int, m: int, *, cost: bool = False
) -> dict[str, torch.Tensor | None]:
    """Random batches of the shapes a shield poses, padded to ``m`` rows.

    Each problem has 0..m real rows (the rest masked, with garbage in them), feasible by construction
    around a point x0 except for about one in six (a row contradicting another, or outside the box);
    about a fifth of the box faces are infinite, and a few problems carry NaN. The objective is the
    shield's ``½‖x − u‖²`` (``q = −u``), or with ``cost`` a random diagonal P.
    """
    x0 = rng.normal(size=(N, n))
    G = rng.normal(size=(N, m, n))
    G[rng.uniform(size=(N, m)) < 0.05] = 0.0  # zero rows
    h = np.einsum("bmn,bn->bm", G, x0) + rng.uniform(0.0, 1.0, size=(N, m)) * (rng.uniform(size=(N, m)) > 0.3)
    h[rng.uniform(size=(N, m)) < 0.03] = INF  # vacuous rows
    lb = x0 - rng.uniform(0.1, 2.0, size=(N, n))
    ub = x0 + rng.uniform(0.1, 2.0, size=(N, n))
    lb[rng.uniform(size=(N, n)) < 0.2] = -INF
    ub[rng.uniform(size=(N, n)) < 0.2] = INF
    rows = rng.integers(0, m + 1, size=N)
    mask = np.arange(m) < rows[:, None]
    mask = np.take_along_axis(mask, np.argsort(rng.uniform(size=(N, m)), axis=1), axis=1)
    G[~mask] = rng.normal(size=(int((~mask).sum()), n)) * 1e3  # garbage in the padding
    h[~mask] = -1e3
    if m >= 2:
        first = np.argmax(mask, axis=1)
        bad = (rng.uniform(size=N) < 0.1) & (rows >= 2)
        i = np.nonzero(bad)[0]
        second = np.array([np.nonzero(mask[k])[0][1] for k in i], dtype=np.int64)
        G[i, second] = -G[i, first[i]]
        h[i, second] = -h[i, first[i]] - rng.uniform(0.1, 1.0, size=len(i))
        out = (rng.uniform(size=N) < 0.05) & (rows >= 1)  # a row the box cannot meet, where it is bounded
        j = np.nonzero(out)[0]
        G[j, first[j]] = 0.0
        G[j, first[j], 0] = -1.0
        h[j, first[j]] = -ub[j, 0] - 1.0
    if m:
        h[rng.uniform(size=N) < 0.03, 0] = NAN
    lb[rng.uniform(size=N) < 0.02, 0] = NAN
    t = {k: torch.as_tensor(v) for k, v in {"G": G, "h": h, "lb": lb, "ub": ub}.items()}
    t["mask"] = torch.as_tensor(mask)
    t["q"] = torch.as_tensor(-(x0 + rng.normal(size=(N, n))))
    t["P_diag"] = torch.as_tensor(rng.uniform(0.5, 2.0, size=(N, n))) if cost else None
    return t


def solve(p: dict, route: str, **kw):
    with compiled.forced(route):
        return solve_batch(
            p["G"], p["h"], p["lb"], p["ub"], mask=p["mask"], P_diag=p["P_diag"], q=p["q"], **kw
        )


# --- The kernels ---------------------------------------------------------------------------------


def messy_data(rng: np.random.Generator, N: int, m: int, n: int) -> dict[str, torch.Tensor]:
    """Data with every special value the kernels must treat as the compiled loops do."""

    def sprinkle(a: np.ndarray, values, p: float) -> np.ndarray:
        hit = rng.uniform(size=a.shape) < p
        a[hit] = rng.choice(values, size=int(hit.sum()))
        return a

    G = sprinkle(rng.normal(size=(N, m, n)), [NAN, INF, -INF], 0.01)
    G[rng.uniform(size=(N, m)) < 0.1] = 0.0
    h = sprinkle(rng.normal(size=(N, m)), [NAN, INF, -INF], 0.05)
    lb = sprinkle(rng.normal(size=(N, n)) - 1.0, [NAN, -INF, INF], 0.1)
    ub = sprinkle(rng.normal(size=(N, n)) + 1.0, [NAN, INF, -INF], 0.1)
    q = sprinkle(rng.normal(size=(N, n)), [NAN, INF], 0.02)
    mask = rng.uniform(size=(N, m)) < 0.7
    mask[rng.uniform(size=N) < 0.2] = False  # problems without rows
    mask = torch.as_tensor(mask)
    t = {k: torch.as_tensor(v) for k, v in {"G": G, "h": h, "lb": lb, "ub": ub, "q": q}.items()}
    return {**t, "mask": mask}


@pytest.mark.parametrize(("m", "n"), [(0, 3), (1, 1), (6, 4), (16, 8)])
def test_classify_is_the_compiled_one_bit_for_bit(m: int, n: int) -> None:
    d = messy_data(np.random.default_rng(100 + m), 400, m, n)
    args = (d["G"], d["h"], d["mask"], d["lb"], d["ub"], d["q"])
    want, got = kernels.classify(*args), tensor_kernels.classify(*args)
    for a, b in zip(want, got, strict=True):
        assert same_bits(a, b)
    kinds = set(want[0].tolist())
    if m:
        assert kinds == {kernels.INVALID, kernels.CONTRADICTORY, kernels.TRIVIAL, kernels.SOLVE}


@pytest.mark.parametrize(("m", "n"), [(0, 3), (1, 1), (6, 4), (16, 8)])
def test_accept_is_the_compiled_one_bit_for_bit(m: int, n: int) -> None:
    rng = np.random.default_rng(200 + m)
    N, B = 300, 500
    d = messy_data(rng, N, m, n)
    _, real, _ = kernels.classify(d["G"], d["h"], d["mask"], d["lb"], d["ub"], d["q"])
    real = real | torch.as_tensor(rng.uniform(size=(N, m)) < 0.05)  # rows of any kind, zero ones too
    idx = torch.as_tensor(rng.integers(0, N, size=B))
    # Points near the bounds (so that the rows' test goes both ways), some beyond them, some not finite.
    x = d["lb"].index_select(0, idx).nan_to_num(nan=0.0, posinf=1.0, neginf=-1.0) + torch.as_tensor(
        rng.normal(size=(B, n)) * 0.5
    )
    x[torch.as_tensor(rng.uniform(size=(B, n)) < 0.02)] = NAN
    x[torch.as_tensor(rng.uniform(size=(B, n)) < 0.02)] = INF
    settled = torch.as_tensor(rng.uniform(size=B) < 0.9)
    for slack in (1e-6, 0.5):
        args = (d["G"], d["h"], real, d["lb"], d["ub"], idx, x, settled, slack)
        want, got = kernels.accept(*args), tensor_kernels.accept(*args)
        for a, b in zip(want, got, strict=True):
            assert same_bits(a, b)
        assert want[1].any() and not want[1].all()


def test_active_set_takes_the_compiled_loops_steps() -> None:
    """The same status and number of steps on every problem, the same x to rounding, also when the
    iteration limit cuts the method short."""
    rng = np.random.default_rng(300)
    for n, m in [(2, 3), (4, 8), (8, 16)]:
        p = shield_like(rng, 300, n, m, cost=True)
        kind, real, _ = kernels.classify(p["G"], p["h"], p["mask"], p["lb"], p["ub"], p["q"])
        idx = (kind == kernels.SOLVE).nonzero().squeeze(1)
        for max_iter in (50, 2):
            args = (p["G"], p["h"], real, p["lb"], p["ub"], p["P_diag"], p["q"], idx, 1e-7, max_iter)
            x_c, status_c, steps_c = kernels.active_set(*args)
            x_t, status_t, steps_t = tensor_kernels.active_set(*args)
            assert torch.equal(status_c, status_t) and torch.equal(steps_c, steps_t)
            if max_iter == 50:
                assert set(status_c.tolist()) >= {kernels.OPTIMAL, kernels.INFEASIBLE}
            optimal = status_c == kernels.OPTIMAL
            torch.testing.assert_close(x_t[optimal], x_c[optimal], atol=1e-9, rtol=0)


# --- solve_batch on both routes ------------------------------------------------------------------


@pytest.mark.parametrize("n", range(2, 9))
def test_the_routes_agree(n: int) -> None:
    rng = np.random.default_rng(400 + n)
    p = shield_like(rng, 160, n, 2 * n, cost=n % 2 == 0)
    a, b = solve(p, "compiled"), solve(p, "tensor")
    assert torch.equal(a.feasible, b.feasible)
    assert 0.5 < a.feasible.float().mean() < 1.0
    scale = 1.0 + torch.maximum(a.x.abs(), b.x.abs())
    assert ((a.x - b.x).abs() <= 1e-6 * scale).all()  # the fallback too, where infeasible
    torch.testing.assert_close(b.max_violation, a.max_violation, atol=1e-6, rtol=0)
    assert b.iterations == a.iterations


@pytest.mark.parametrize("method", ["ipm", "active_set"])
def test_the_routes_agree_with_either_method_alone(method: str) -> None:
    rng = np.random.default_rng(500)
    p = shield_like(rng, 120, 4, 8)
    a, b = solve(p, "compiled", method=method), solve(p, "tensor", method=method)
    assert torch.equal(a.feasible, b.feasible)
    torch.testing.assert_close(b.x, a.x, atol=1e-6, rtol=0)
    assert b.iterations == a.iterations


def test_the_routes_agree_on_what_only_the_interior_point_method_settles() -> None:
    """Without a box the active set cannot prove infeasibility, and dependent rows stop it: the
    interior-point method's answers, kept by `torch.where` on the tensor route."""
    rng = np.random.default_rng(600)
    p = shield_like(rng, 100, 3, 6)
    p["lb"], p["ub"] = torch.full_like(p["lb"], -INF), torch.full_like(p["ub"], INF)
    p["mask"][:] = True
    p["G"][:, 1], p["h"][:, 1] = -p["G"][:, 0], -p["h"][:, 0]  # an equality: g0·x = h0
    a, b = solve(p, "compiled"), solve(p, "tensor")
    assert torch.equal(a.feasible, b.feasible) and a.feasible.any() and not a.feasible.all()
    torch.testing.assert_close(b.x, a.x, atol=1e-6, rtol=0)
    assert b.iterations == a.iterations > 0


@pytest.mark.parametrize("how", ["m0", "all_masked"])
def test_the_routes_agree_without_rows(how: str) -> None:
    rng = np.random.default_rng(700)
    p = shield_like(rng, 50, 3, 0 if how == "m0" else 4)
    p["mask"][:] = False
    a, b = solve(p, "compiled"), solve(p, "tensor")
    assert torch.equal(a.feasible, b.feasible) and torch.equal(a.x, b.x)
    assert b.iterations == a.iterations == 0


def test_the_tensor_route_matches_piqp() -> None:
    rng = np.random.default_rng(800)
    p = shield_like(rng, 40, 4, 8, cost=True)
    res = solve(p, "tensor")
    kind, real, _ = kernels.classify(p["G"], p["h"], p["mask"], p["lb"], p["ub"], p["q"])
    for i in range(40):
        if kind[i] in (kernels.INVALID, kernels.CONTRADICTORY):  # NaN, or contradictory on its face
            assert not res.feasible[i]
            continue
        rows = real[i]
        ref = solve_piqp(
            p["G"][i][rows], p["h"][i][rows], p["lb"][i], p["ub"][i], P_diag=p["P_diag"][i], q=p["q"][i]
        )
        assert bool(res.feasible[i]) == (ref is not None), i
        if ref is not None:
            np.testing.assert_allclose(res.x[i].numpy(), ref, atol=1e-5, rtol=0)


# --- No host round trip --------------------------------------------------------------------------


def test_the_tensor_route_reads_nothing_back() -> None:
    rng = np.random.default_rng(900)
    p = shield_like(rng, 64, 4, 8)
    # Every iteration runs the same code, so a few show what the methods alone do.
    for method, max_iter in (("auto", 50), ("active_set", 3), ("ipm", 3)):
        with compiled.forced("tensor"), HostSyncs() as syncs:
            res = solve_batch(
                p["G"], p["h"], p["lb"], p["ub"], mask=p["mask"], q=p["q"], method=method, max_iter=max_iter
            )
        assert syncs.count == 0, syncs.report()
        # `iterations` is still a function until read; reading it is the caller's round trip.
        assert callable(object.__getattribute__(res, "iterations"))
        assert isinstance(res.iterations, int)


def test_a_given_P_diag_is_checked_where_it_lives() -> None:
    """The one value read of the tensor route: the check of a P_diag that the caller passes, made on the
    caller's tensor (on the host, no device wait, for a constant like `recover`'s)."""
    rng = np.random.default_rng(901)
    p = shield_like(rng, 64, 4, 8, cost=True)
    with compiled.forced("tensor"), HostSyncs() as syncs:
        solve_batch(p["G"], p["h"], p["lb"], p["ub"], mask=p["mask"], P_diag=p["P_diag"], q=p["q"])
    assert syncs.count == 1 and "__bool__" in syncs.report(), syncs.report()
    with compiled.forced("tensor"), pytest.raises(ValueError, match="P_diag"):
        solve_batch(p["G"], p["h"], p["lb"], p["ub"], P_diag=torch.zeros(4))
