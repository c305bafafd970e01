"""Benchmark: parsing the nav2d task, and its robustness by DP, batched DP and the direct recursive evaluator.

Run with ``.venv/bin/python benchmarks/bench_robustness.py``; it prints a markdown table, takes about
two minutes, and writes ``results/perf/bench_robustness.json`` (`perf`): the README's figures, each over
5 repeats of at least a second (the DP on one 100,000-step trace, the numpy batch of 1024 × 400, and the
direct evaluator at 2,000 steps, one call a repeat). The direct evaluator is quadratic here (the task has a top-level U), so it runs under a
time budget: each length is tried only if the fit of the previous timings says it fits in what is left of
the budget, and the others are reported as extrapolated.
"""

from __future__ import annotations

import math
import platform
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's package
from tltl_bench.logic import ast, parse, to_string
from tltl_bench.logic.reference import robustness_direct
from tltl_bench.logic.robustness import batch_robustness, robustness

try:  # the spec loader may not exist yet in every checkout: fall back to the formula's text
    from tltl_bench.logic.spec import load_spec
except ImportError:
    load_spec = None

ROOT = Path(__file__).resolve().parent.parent
TASK_FILE = ROOT / "tasks" / "nav2d.tltl"
FALLBACK_TEXT = "(F A | F B) & F C & (!C U (A | B)) & G !D"

SHORT, LONG, BATCH = 400, 100_000, 1024
DIRECT_LENGTHS = (400, 2_000, 10_000, LONG)
DIRECT_BUDGET_S = 20.0

# The running example's world (paper Fig. 7): regions of radius D_REGION in the arena [-1, 1]^2.
REGIONS = {"A": (-0.6, 0.5), "B": (0.6, 0.5), "C": (0.0, -0.6), "D": (0.0, 0.1)}
D_REGION = 0.25
WALLS = {
    "Inside(west)": (0, 1.0),
    "Inside(east)": (0, -1.0),
    "Inside(south)": (1, 1.0),
    "Inside(north)": (1, -1.0),
}


def _formula_loader() -> tuple[Callable[[], ast.Formula], str]:
    """The call that gives the task formula (timed as "parse"), and how to describe it."""
    if load_spec is not None and TASK_FILE.exists():

        def load() -> ast.Formula:
            return load_spec(TASK_FILE, require_task=True).formula()

        return load, f"load_spec({TASK_FILE.relative_to(ROOT)}).formula()"
    return (lambda: parse(FALLBACK_TEXT)), f"parse({FALLBACK_TEXT!r})"


def _random_traces(keys: tuple[str, ...], shape: tuple[int, ...], seed: int) -> dict[str, np.ndarray]:
    """Predicate values along random walks of a point robot: y = d − ‖p − p_region‖, as in the paper."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(0.0, 0.05, (*shape, 2))
    p = np.clip(np.cumsum(steps, axis=-2) + rng.uniform(-0.8, 0.8, (*shape[:-1], 1, 2)), -1.0, 1.0)
    out = {}
    for key in keys:
        m = re.fullmatch(r"(?:In\()?([A-Z])\)?", key)
        if m and m.group(1) in REGIONS:
            out[key] = D_REGION - np.linalg.norm(p - np.array(REGIONS[m.group(1)]), axis=-1)
        elif key == "InArena":
            out[key] = 1.0 - np.abs(p).max(axis=-1) + 1e-3
        elif key in WALLS:  # Inside(wall): the distance to that wall of the arena, on its inner side
            axis, sign = WALLS[key]
            out[key] = 1.0 + sign * p[..., axis] + 1e-3
        else:  # a predicate this world does not model: random values
            out[key] = rng.uniform(-1.0, 1.0, shape)
    return out


def _best_time(fn: Callable[[], object], min_total_s: float = 0.3, max_runs: int = 200) -> float:
    """Best of several runs (at least 3, until `min_total_s` is spent): the least noisy estimate."""
    best, total, runs = math.inf, 0.0, 0
    while runs < 3 or (total < min_total_s and runs < max_runs):
        start = time.perf_counter()
        fn()
        elapsed = time.perf_counter() - start
        best, total, runs = min(best, elapsed), total + elapsed, runs + 1
    return best


def _once(fn: Callable[[], object]) -> tuple[float, object]:
    start = time.perf_counter()
    value = fn()
    return time.perf_counter() - start, value


def _fmt(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:.1f} µs"
    if seconds < 1.0:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.2f} s"


def _ratio(slow: float, fast: float) -> str:
    r = slow / fast
    return f"{r:,.0f}×" if r >= 10 else f"{r:.1f}×"


def main() -> None:
    """Time parsing and the three evaluators on the nav2d task and print the results as a markdown table."""
    load, source = _formula_loader()
    parse_cold, formula = _once(load)  # nothing has parsed yet: this includes building the LALR parser
    parse_warm = _best_time(load)
    keys = ast.predicate_keys(formula)

    rows: list[tuple[str, str, str, str]] = [
        (f"parse: {source}, first call (builds the LALR parser)", "—", _fmt(parse_cold), ""),
        (f"parse: {source}, parser cached", "—", _fmt(parse_warm), ""),
    ]

    # Direct evaluator under a time budget; its timings give the exponent used to extrapolate.
    direct: dict[int, float] = {}
    extrapolated: dict[int, float] = {}
    spent = 0.0
    for n in DIRECT_LENGTHS:
        trace = {k: v.tolist() for k, v in _random_traces(keys, (n,), seed=n).items()}
        estimate = _extrapolate(direct, n)
        if estimate is not None and estimate > DIRECT_BUDGET_S - spent:
            extrapolated[n] = estimate
            continue
        elapsed, value = _once(lambda trace=trace: robustness_direct(formula, trace))
        spent += elapsed
        if elapsed < 1.0:  # short runs are noisy, and the extrapolation leans on them: best of 3
            for _ in range(2):
                again, _ = _once(lambda trace=trace: robustness_direct(formula, trace))
                spent += again
                elapsed = min(elapsed, again)
        direct[n] = elapsed
        # The reference is also the check that the fast evaluator is right on this trace.
        assert value == robustness(formula, trace), f"DP and direct disagree at n={n}"

    def direct_cell(n: int) -> tuple[str, float, bool]:
        if n in direct:
            return _fmt(direct[n]), direct[n], True
        return f"skipped (quadratic; extrapolated ≈ {_fmt(extrapolated[n])})", extrapolated[n], False

    for n in DIRECT_LENGTHS:
        trace = _random_traces(keys, (n,), seed=n)
        dp = _best_time(lambda trace=trace: robustness(formula, trace))
        text, reference, measured = direct_cell(n)
        rows.append(("direct recursive (reference.robustness_direct)", f"{n:,} steps", text, ""))
        speed = _ratio(reference, dp) + ("" if measured else " (vs extrapolated)")
        rows.append(("DP, one trace (robustness)", f"{n:,} steps", _fmt(dp), speed))

    batch = _random_traces(keys, (BATCH, SHORT), seed=7)
    batched = _best_time(lambda: batch_robustness(formula, batch))
    one_by_one = [{k: v[i] for k, v in batch.items()} for i in range(BATCH)]
    loop = _best_time(lambda: [robustness(formula, t) for t in one_by_one], min_total_s=0.0, max_runs=3)
    values = batch_robustness(formula, batch)
    assert values.tolist() == [robustness(formula, t) for t in one_by_one], "batch and per-trace disagree"
    direct_batch = BATCH * direct[SHORT]
    rows.append(("DP, loop over the traces (robustness)", f"{BATCH} × {SHORT}", _fmt(loop), ""))
    rows.append(
        (
            "batched DP, numpy (batch_robustness)",
            f"{BATCH} × {SHORT}",
            _fmt(batched),
            f"{_ratio(direct_batch, batched)} vs {BATCH} × direct; {_ratio(loop, batched)} vs the DP loop",
        )
    )
    try:
        import torch
    except ImportError:
        torch = None
    if torch is not None:
        as_torch = {k: torch.from_numpy(v) for k, v in batch.items()}
        assert batch_robustness(formula, as_torch).tolist() == values.tolist(), "torch and numpy disagree"
        threads = torch.get_num_threads()
        # Both the default thread count and one thread: on small shared machines OpenMP's threads can
        # cost more than they bring, and which wins is the machine's business, not the evaluator's.
        for n_threads in dict.fromkeys((threads, 1)):
            torch.set_num_threads(n_threads)
            batched_torch = _best_time(lambda: batch_robustness(formula, as_torch))
            rows.append(
                (
                    f"batched DP, torch CPU float64, {n_threads} thread{'s' if n_threads > 1 else ''}",
                    f"{BATCH} × {SHORT}",
                    _fmt(batched_torch),
                    f"{_ratio(direct_batch, batched_torch)} vs {BATCH} × direct",
                )
            )
        torch.set_num_threads(threads)

    print(f"Formula ({len(keys)} predicates, {ast.size(formula)} nodes): `{to_string(formula)}`\n")
    print("| what | trace | time | speed-up over direct |")
    print("|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    exponent = _exponent(direct)
    print(
        f"\nBest of several runs (direct: best of 3 below 1 s, else one run, on Python lists; DP: numpy arrays). Direct budget "
        f"{DIRECT_BUDGET_S:.0f} s; extrapolation t ∝ n^{exponent:.2f} fitted to the measured lengths. "
        f"{BATCH} × direct = {BATCH} × its {SHORT}-step time. Python {platform.python_version()}, "
        f"numpy {np.__version__}, {platform.machine()}, {sys.platform}."
    )
    _record(formula, keys)


def _record(formula: ast.Formula, keys: tuple[str, ...], repeats: int = 5) -> None:
    """The README's figures, 5 repeats of at least a second each, into results/perf/ (`perf`)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import perf

    long = _random_traces(keys, (LONG,), seed=LONG)
    batch = _random_traces(keys, (BATCH, SHORT), seed=7)
    short = {k: v.tolist() for k, v in _random_traces(keys, (2_000,), seed=2_000).items()}

    def ms(fn) -> list[float]:
        fn()
        return [1000.0 / perf.rate(lambda: (fn(), 1)[1]) for _ in range(repeats)]

    figures = {
        f"DP, one trace of {LONG:,} steps": perf.figure(
            ms(lambda: robustness(formula, long)), "ms", quoted=True
        ),
        f"batched DP, numpy, {BATCH} × {SHORT}": perf.figure(
            ms(lambda: batch_robustness(formula, batch)), "ms", quoted=True
        ),
        "direct recursive, 2,000 steps": perf.figure(
            [_once(lambda: robustness_direct(formula, short))[0] for _ in range(repeats)], "s", quoted=True
        ),
    }
    path = perf.write("bench_robustness", figures, threads=1)
    print(f"\nwrote {path}")


def _exponent(measured: dict[int, float]) -> float:
    """Growth exponent k of t ∝ n^k from the two longest measured lengths (2 if only one is known)."""
    if len(measured) < 2:
        return 2.0
    (n1, t1), (n2, t2) = sorted(measured.items())[-2:]
    return math.log(t2 / t1) / math.log(n2 / n1)


def _extrapolate(measured: dict[int, float], n: int) -> float | None:
    if not measured:
        return None
    n_last, t_last = max(measured.items())
    return t_last * (n / n_last) ** _exponent(measured)


if __name__ == "__main__":
    main()
