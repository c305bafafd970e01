"""Benchmark: batched CBF-shield QP solver versus PIQP (via qpsolvers) in a Python loop.

Run with ``.venv/bin/python benchmarks/bench_qp.py``. Prints a markdown table for batches of
N = 1, 8, 64 and 4096 problems with n = 4 variables and m = 6 rows (plus the box): the default
``method="auto"`` (the batched active-set method, the interior-point method for what it leaves)
beside ``method="ipm"`` (the interior-point method alone) and PIQP, measured side by side. The problems
look like a shield's: project a nominal action u onto the safe set,
``min ½‖x - u‖² s.t. Gx ≤ h, lb ≤ x ≤ ub``, with rows drawn so that a known point is feasible.

PIQP is timed with its default settings, one ``qpsolvers.solve_qp`` call per problem, on at most
256 problems per batch size and scaled up to the batch. Both timings are the best of several
runs. The accuracy column compares the
batched solution with :func:`tltl_bench.qp.solve_piqp` (PIQP with tight tolerances) on those
problems. torch's thread count is left at its default.

It also writes ``results/perf/bench_qp.json`` (`perf`): per N, the time per problem of each solver over
5 rounds in which the three alternate, each timing at least a second of repeated solves, and the
rounds' paired ratios (PIQP over auto, ipm over auto).
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import qpsolvers
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's package
from tltl_bench.qp import QPResult, solve_batch, solve_piqp

N_VARS = 4
N_ROWS = 6
BATCH_SIZES = (1, 8, 64, 4096)
PIQP_SUBSET = 256  # problems timed with PIQP per batch size


def make_problems(rng: np.random.Generator, N: int, n: int, m: int) -> dict[str, np.ndarray]:
    """Random shield-like problems, feasible by construction (x0 satisfies every row)."""
    x0 = rng.uniform(-0.5, 0.5, size=(N, n))
    G = rng.normal(size=(N, m, n))
    h = np.einsum("bmn,bn->bm", G, x0) + rng.uniform(0.0, 1.0, size=(N, m))
    lb, ub = np.full((N, n), -1.0), np.full((N, n), 1.0)
    u = rng.normal(size=(N, n))  # nominal action; ½‖x - u‖² = ½‖x‖² - uᵀx + const
    return {"G": G, "h": h, "lb": lb, "ub": ub, "P_diag": np.ones((N, n)), "q": -u}


def time_batched(t: dict[str, torch.Tensor], repeats: int, method: str = "auto") -> tuple[float, QPResult]:
    """Best wall time of one solve_batch call over ``repeats`` calls (after a warm-up).

    The minimum, not the mean, because on a shared machine the noise only ever adds time.
    """
    args = (t["G"], t["h"], t["lb"], t["ub"])
    kwargs = {"P_diag": t["P_diag"], "q": t["q"], "method": method}
    res = solve_batch(*args, **kwargs)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        res = solve_batch(*args, **kwargs)
        times.append(time.perf_counter() - start)
    return min(times), res


def time_piqp(p: dict[str, np.ndarray], k: int, repeats: int = 3) -> float:
    """Wall time per problem of qpsolvers/PIQP calls in a loop over the first ``k`` problems.

    Best of ``repeats`` passes, for the same reason as in `time_batched`.
    """
    n = p["lb"].shape[1]
    P = np.eye(n)
    qpsolvers.solve_qp(P, p["q"][0], p["G"][0], p["h"][0], lb=p["lb"][0], ub=p["ub"][0], solver="piqp")
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for i in range(k):
            qpsolvers.solve_qp(
                P, p["q"][i], p["G"][i], p["h"][i], lb=p["lb"][i], ub=p["ub"][i], solver="piqp"
            )
        best = min(best, time.perf_counter() - start)
    return best / k


def fmt_time(seconds: float) -> str:
    if seconds >= 1.0:
        return f"{seconds:.2f} s"
    if seconds >= 1e-3:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds * 1e6:.1f} µs"


def main() -> None:
    """Run the benchmark and print the markdown table (then `record` writes the JSON record)."""
    rng = np.random.default_rng(0)
    print(
        f"Batched QP solver (torch {torch.__version__}, {torch.get_num_threads()} threads, float64, CPU)"
        f" vs PIQP {_piqp_version()} via qpsolvers {qpsolvers.__version__}; n = {N_VARS}, m = {N_ROWS}\n"
    )
    print(
        "| N | auto: per batch | auto: per problem | iterations | ipm: per batch | ipm iterations"
        " | PIQP loop: per batch | auto vs ipm | auto vs PIQP | max abs(x_auto - x_piqp) |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for N in BATCH_SIZES:
        p = make_problems(rng, N, N_VARS, N_ROWS)
        t = {key: torch.as_tensor(v) for key, v in p.items()}
        repeats = 50 if N <= 64 else 5
        t_batch, res = time_batched(t, repeats)
        t_ipm, res_ipm = time_batched(t, repeats, method="ipm")
        k = min(N, PIQP_SUBSET)
        t_piqp = time_piqp(p, k)
        err = 0.0
        for i in range(k):
            ref = solve_piqp(p["G"][i], p["h"][i], p["lb"][i], p["ub"][i], q=p["q"][i])
            if ref is None or not bool(res.feasible[i]):
                err = float("inf")  # cannot happen: every problem is feasible by construction
                continue
            err = max(err, float(np.abs(res.x[i].numpy() - ref).max()))
        piqp_batch = t_piqp * N
        print(
            f"| {N} | {fmt_time(t_batch)} | {fmt_time(t_batch / N)} | {res.iterations} | {fmt_time(t_ipm)}"
            f" | {res_ipm.iterations} | {fmt_time(piqp_batch)}{'' if k == N else ' (scaled)'}"
            f" | {t_ipm / t_batch:.2g}x | {piqp_batch / t_batch:.2g}x | {err:.1e} |"
        )


def _piqp_version() -> str:
    import piqp

    return getattr(piqp, "__version__", "?")


def _alternated(N: int, p: dict[str, np.ndarray], rounds: int) -> dict[str, list[float]]:
    """µs per problem of auto, ipm and a PIQP loop on one batch, the three alternating in each round."""
    import perf

    t = {key: torch.as_tensor(v) for key, v in p.items()}
    args, k, P = (t["G"], t["h"], t["lb"], t["ub"]), min(N, PIQP_SUBSET), np.eye(N_VARS)

    def batched(method: str) -> int:
        solve_batch(*args, P_diag=t["P_diag"], q=t["q"], method=method)
        return N

    def piqp_loop() -> int:
        for i in range(k):
            qpsolvers.solve_qp(
                P, p["q"][i], p["G"][i], p["h"][i], lb=p["lb"][i], ub=p["ub"][i], solver="piqp"
            )
        return k

    batched("auto"), batched("ipm"), piqp_loop()  # warm-up
    times: dict[str, list[float]] = {"auto": [], "ipm": [], "piqp": []}
    for _ in range(rounds):
        times["auto"].append(1e6 / perf.rate(lambda: batched("auto")))
        times["ipm"].append(1e6 / perf.rate(lambda: batched("ipm")))
        times["piqp"].append(1e6 / perf.rate(piqp_loop))
    return times


def record(rounds: int = 5) -> None:
    """The per-problem times and ratios, the solvers in alternation, into results/perf/ (`perf`)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import perf

    rng = np.random.default_rng(0)
    figures = {}
    for N in BATCH_SIZES:
        times = _alternated(N, make_problems(rng, N, N_VARS, N_ROWS), rounds)
        for name, samples in times.items():
            figures[f"N={N}/{name} per problem"] = perf.figure(samples, "µs", quoted=True)
        for name in ("piqp", "ipm"):
            paired = [b / a for a, b in zip(times["auto"], times[name])]
            figures[f"N={N}/{name} over auto"] = perf.figure(paired, "ratio", quoted=True)
        print(f"N = {N}: auto {statistics.median(times['auto']):.1f} µs, ipm {statistics.median(times['ipm']):.1f} µs, "
              f"PIQP {statistics.median(times['piqp']):.1f} µs a problem")  # fmt: skip
    path = perf.write("bench_qp", figures, threads=torch.get_num_threads())
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
    record()
