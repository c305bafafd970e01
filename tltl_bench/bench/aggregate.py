"""Aggregate statistics over seeds (with `rliable`) and an export of the records in marl-eval's layout.

Per benchmark task, the methods are compared on the evaluations (label × agent, for the kitchen e.g.
``robosuite`` × ``jaco``) that every method of the task has; each is one "task" in rliable's sense.
A method's scores are a matrix of seeds × evaluations (success rates, already in [0, 1]), and a seed
counts only where it has every one of them. From it: the interquartile mean (IQM: the mean of the
middle 50% of runs × evaluations) and the mean, each with a 95% stratified bootstrap interval
(`rliable.library.get_interval_estimates`, resampling seeds within each evaluation), and the
performance profile (the share of runs whose success exceeds τ, `performance_profiles`).

`marl_eval` writes the records as marl-eval reads them (``env → task → algorithm → run → step →
metrics``): the environment is the benchmark task, the task ``<evaluation>-<agent>``, each training
iteration a step (its ``step_count`` the frames trained, its metrics the iteration's means as
one-element lists), and ``absolute_metrics`` the final evaluation's per-trial success, robustness and
progress.
"""

from __future__ import annotations

import warnings
from collections import defaultdict

import numpy as np

BOOTSTRAP_REPS = 2000
TAUS = np.linspace(0.0, 1.0, 21)


def score_matrices(records: list[dict], task: str) -> tuple[list[tuple[str, str]], dict[str, np.ndarray]]:
    """The evaluations (label, agent) every method of `task` has, and per method its (seeds, evaluations)
    matrix of success rates (the seeds that have all of them)."""
    scores: dict[str, dict[int, dict[tuple[str, str], float]]] = defaultdict(lambda: defaultdict(dict))
    for rec in records:
        if rec["task"] != task:
            continue
        for ev in rec.get("evaluation") or []:
            for agent, res in ev["agents"].items():
                scores[rec["method"]][rec["seed"]][(ev["label"], agent)] = res["success_rate"]
    if not scores:
        return [], {}
    per_method = [set().union(*(set(s) for s in seeds.values())) for seeds in scores.values()]
    shared = sorted(set.intersection(*per_method))
    matrices = {}
    for method, seeds in sorted(scores.items()):
        rows = [[by[c] for c in shared] for _, by in sorted(seeds.items()) if all(c in by for c in shared)]
        if rows and shared:
            matrices[method] = np.asarray(rows, dtype=float)
    return shared, matrices


def aggregate_rows(records: list[dict], reps: int = BOOTSTRAP_REPS, seed: int = 0) -> list[dict]:
    """Per task and method: runs (seeds), the evaluations compared, IQM and mean success with their 95%
    stratified bootstrap intervals (seeded: the same records give the same numbers)."""
    from rliable import library, metrics

    def both(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    rows = []
    for task in sorted({r["task"] for r in records}):
        shared, matrices = score_matrices(records, task)
        if not matrices:
            continue
        for method, m in matrices.items():
            with warnings.catch_warnings():  # arch's notice that RandomState is on its way out
                warnings.simplefilter("ignore", FutureWarning)
                np.random.seed(seed)  # each method its own draws, the same on every call
                point, interval = library.get_interval_estimates(
                    {method: m}, both, reps=reps, random_state=np.random.RandomState(seed)
                )
            rows.append({
                "task": task,
                "method": method,
                "runs": int(m.shape[0]),
                "evaluations": ", ".join(f"{label} {agent}" for label, agent in shared),
                "iqm": round(float(point[method][0]), 4),
                "iqm_low": round(float(interval[method][0, 0]), 4),
                "iqm_high": round(float(interval[method][1, 0]), 4),
                "mean": round(float(point[method][1]), 4),
                "mean_low": round(float(interval[method][0, 1]), 4),
                "mean_high": round(float(interval[method][1, 1]), 4),
            })  # fmt: skip
    return rows


def performance_profiles(matrices: dict[str, np.ndarray], reps: int = BOOTSTRAP_REPS, seed: int = 0):
    """Per method, the share of runs × evaluations with success > τ for each τ of `TAUS`, and its 95%
    stratified bootstrap band."""
    from rliable import library

    np.random.seed(seed)  # the bands' bootstrap draws from numpy's global generator
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return library.create_performance_profile(matrices, TAUS, reps=reps)


def marl_eval(records: list[dict]) -> dict:
    """The records in marl-eval's JSON layout (see the module's docstring)."""
    out: dict = {}
    for rec in sorted(records, key=lambda r: (r["task"], r["method"], r["seed"])):
        for ev in rec.get("evaluation") or []:
            for agent, res in ev["agents"].items():
                run: dict = {}
                for i, point in enumerate(rec.get("curves") or []):
                    m = point.get("agents", {}).get(agent, {})
                    step = {"step_count": int(point.get("frames", 0))}
                    for name in ("return", "success", "success_from_start", "progress_from_start"):
                        if m.get(name) is not None:
                            step[name] = [float(m[name])]
                    run[f"step_{i}"] = step
                robustness = [float(x) for x in res.get("robustness", [])]
                run["absolute_metrics"] = {
                    "success": [float(x > 0) for x in robustness],
                    "robustness": robustness,
                    "progress": [float(x) for x in res.get("progress", [])],
                }
                task = out.setdefault(rec["task"], {}).setdefault(f"{ev['label']}-{agent}", {})
                task.setdefault(rec["method"], {})[f"seed_{rec['seed']}"] = run
    return out
