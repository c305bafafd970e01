"""Leaderboards and comparison figures, computed from run records only.

`results/leaderboard.csv` starts with ``task, agent, method, seeds, success_mean, success_std, ci_low,
ci_high`` (success as a fraction in [0, 1]). The 95% interval is over seeds (Student's t on the per-seed
success rates); with a single seed it is the Wilson score interval of that seed's trials, and says so in
the `interval` column.

Beside success, how far the trials got (`tltl_bench.rl.runtime.TaskProgress`): ``progress_mean`` and
``progress_std`` over seeds of each seed's mean progress, its 95% t interval (``progress_ci_low``,
``progress_ci_high``; over the trials with a single seed), and the median over every trial of the stage
reached, ``stage_median`` of ``stages``. They are empty for records made before trials recorded it.

Safety and cost, per row: ``violations_per_trial`` (a violation ends its trial in the trap, so this is also
the failure rate, the share of trials with one), the shield's ``intervention_rate`` and the QP's
``qp_fallback_rate`` (per step acted, over every trial), the median trajectory robustness
``robustness_median``, and of the training ``train_return`` (the mean episode return of the environment's
reward over the last tenth of the training iterations; empty for methods that collect no episodes) and
``train_fps`` (frames per second of wall time). `tltl_bench.bench.aggregate` adds the interquartile mean
over seeds with stratified bootstrap intervals (``aggregate.csv``), performance profiles
(``profile_<task>.png``) and an export for marl-eval (``marl_eval.json``).

The shield's own check (``tltl-bench safety``, `tltl_bench.bench.safety`), read from the safety file
beside the leaderboard (``safety.json`` in its directory): a row whose seeds' runs were checked with the
policy scenario on the row's backend gets ``shield_check_seeds``, ``shield_check_steps``,
``shield_check_traps`` (trap transitions over the shielded steps), ``shield_check_least_barrier``
(metres) and ``shield_check_qp_infeasible`` (the share of steps whose QP had no solution). The
markdown adds the file's whole table (every scenario, the expert, stress and random ones included);
entries made by other code than the checkout's are marked, and with ``strict`` left out.

``stale`` counts the seeds of a row whose record was made, in part, by other code than the checkout's
(`tltl_bench.bench.records.stale_parts`); the markdown marks those rows. With ``strict`` such records are
left out, and the markdown lists them with the reason.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from tltl_bench.bench.records import fingerprint, load_records, stale_reason, tree_blobs

SHIELD_CHECK = ["shield_check_seeds", "shield_check_steps", "shield_check_traps", "shield_check_least_barrier",
                "shield_check_qp_infeasible"]  # fmt: skip
COLUMNS = ["task", "agent", "method", "seeds", "success_mean", "success_std", "ci_low", "ci_high",
           "interval", "eval", "trials", "frames", "train_minutes", "min_cbf", "violations",
           "shield_interventions", "progress_mean", "progress_std", "progress_ci_low", "progress_ci_high",
           "stage_median", "stages", "violations_per_trial", "intervention_rate", "qp_fallback_rate",
           "robustness_median", "train_return", "train_fps", *SHIELD_CHECK, "stale", "commit", "machine"]  # fmt: skip
AGGREGATE_COLUMNS = ["task", "method", "runs", "evaluations", "iqm", "iqm_low", "iqm_high", "mean", "mean_low",
                     "mean_high"]  # fmt: skip

# Two-sided 95% Student t quantiles for 1..30 degrees of freedom (no scipy needed at run time).
_T95 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042]  # fmt: skip


def t_interval(rates: list[float]) -> tuple[float, float]:
    n = len(rates)
    mean = float(np.mean(rates))
    sd = float(np.std(rates, ddof=1))
    t = _T95[min(n - 1, len(_T95)) - 1] if n - 1 <= len(_T95) else 1.96
    half = t * sd / math.sqrt(n)
    return max(0.0, mean - half), min(1.0, mean + half)


def wilson(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _progress(items: list[tuple[dict, dict]]) -> dict:
    """The progress columns of one row from its (record, agent result) pairs ("" without progress)."""
    empty = dict.fromkeys(("progress_mean", "progress_std", "progress_ci_low", "progress_ci_high",
                           "stage_median", "stages"), "")  # fmt: skip
    per_seed = [res["progress"] for _, res in items if res.get("progress")]
    if len(per_seed) != len(items):
        return empty
    means = [float(np.mean(p)) for p in per_seed]
    sample = means if len(means) >= 2 else per_seed[0]
    lo, hi = t_interval(sample) if len(sample) >= 2 else (means[0], means[0])
    stages = [k for _, res in items for k in res["stage"]]
    return {
        "progress_mean": round(float(np.mean(means)), 4),
        "progress_std": round(float(np.std(means, ddof=1)) if len(means) >= 2 else 0.0, 4),
        "progress_ci_low": round(lo, 4),
        "progress_ci_high": round(hi, 4),
        "stage_median": float(np.median(stages)),
        "stages": max(res["stages"] for _, res in items),
    }


def rows_from_records(records: list[dict]) -> list[dict]:
    """One row per (task, evaluation, agent, method), aggregated over seeds."""
    groups: dict[tuple, list[tuple[dict, dict]]] = defaultdict(list)
    for rec in records:
        for ev in rec.get("evaluation", []):
            for agent, res in ev["agents"].items():
                groups[(rec["task"], ev["label"], agent, rec["method"])].append((rec, res))
    rows = []
    for (task, label, agent, method), items in sorted(groups.items()):
        rates = [res["success_rate"] for _, res in items]
        n = len(rates)
        mean = float(np.mean(rates))
        if n >= 2:
            lo, hi = t_interval(rates)
            interval = "t over seeds"
        else:
            res = items[0][1]
            lo, hi = wilson(res["successes"], res["trials"])
            interval = "Wilson (1 seed)"
        mins = [res["min_cbf"] for _, res in items if res.get("min_cbf") is not None]
        recs = [r for r, _ in items]
        rows.append({
            "task": task,
            "agent": agent,
            "method": method,
            "seeds": n,
            "success_mean": round(mean, 4),
            "success_std": round(float(np.std(rates, ddof=1)) if n >= 2 else 0.0, 4),
            "ci_low": round(lo, 4),
            "ci_high": round(hi, 4),
            "interval": interval,
            "eval": label,
            "trials": sum(res["trials"] for _, res in items),
            "frames": int(np.mean([r["curves"][-1]["frames"] if r.get("curves") else 0 for r in recs])),
            "train_minutes": round(float(np.mean([r.get("train_seconds", 0.0) for r in recs])) / 60, 2),
            "min_cbf": round(min(mins), 5) if mins else "",
            "violations": sum(res.get("violations", 0) for _, res in items),
            "shield_interventions": sum(res.get("shield_interventions", 0) for _, res in items),
            **_progress(items),
            **_safety(items, agent),
            "stale": sum(1 for r in recs if r.get("_stale")),
            "commit": ",".join(sorted({str(r.get("commit")) for r in recs})),
            "machine": ",".join(sorted({f"{r['machine'].get('machine')}×{r['machine'].get('cpus')}" for r in recs})),
        })  # fmt: skip
    return rows


def safety_entries(path: str | Path, strict: bool = False) -> tuple[dict, dict]:
    """The safety file's entries (``tltl-bench safety``) as ``(current, stale)``: by key, those made by
    this checkout's code, and those made by other code with the reason (left out of `current` with
    `strict`, else in both). A missing file gives two empty dicts."""
    from tltl_bench.bench.records import read_json

    path = Path(path)
    if not path.is_file():
        return {}, {}
    code = {k: v for k, v in fingerprint("").items() if k != "method"}
    current, stale = {}, {}
    for key, entry in read_json(path).items():
        if entry.get("code") != code:
            stale[key] = f"made at {entry.get('commit')} by other code than this checkout's"
            if strict:
                continue
        current[key] = entry
    return current, stale


def add_shield_checks(rows: list[dict], records: list[dict], entries: dict) -> None:
    """Fill each row's ``shield_check_*`` columns from the policy scenario's `entries` (the safety file's)
    of its seeds' runs on the row's backend ("" where no seed of the row was checked)."""
    by_run: dict[tuple[str, str], dict] = {}
    for entry in entries.values():
        if entry.get("scenario") == "policy" and entry.get("run"):
            by_run[(str(Path(entry["run"]).resolve()), entry["backend"])] = entry
    for row in rows:
        found = []
        for rec in records:
            if (rec["task"], rec["method"]) != (row["task"], row["method"]) or not rec.get("_path"):
                continue
            entry = by_run.get((str(Path(rec["_path"]).resolve().parent), row["eval"]))
            if entry and row["agent"] in entry["agents"]:
                found.append(entry["agents"][row["agent"]])
        row.update(dict.fromkeys(SHIELD_CHECK, ""))
        if not found:
            continue
        steps = sum(a["steps"] for a in found)
        lows = [a["cbf_min"] for a in found if a.get("cbf_min") is not None]
        row.update({
            "shield_check_seeds": len(found),
            "shield_check_steps": steps,
            "shield_check_traps": sum(a["traps"] for a in found),
            "shield_check_least_barrier": round(min(lows), 5) if lows else "",
            "shield_check_qp_infeasible": round(sum(a["infeasible"] for a in found) / steps, 6) if steps else "",
        })  # fmt: skip


def mark_stale(records: list[dict]) -> list[dict]:
    """Set ``_stale`` on each record: why it was made, in part, by other code than the checkout's, or
    None (`tltl_bench.bench.records.stale_reason`)."""
    current: dict[str, dict] = {}
    blobs = tree_blobs()
    for rec in records:
        method = rec.get("method", "")
        if method not in current:
            current[method] = fingerprint(method)
        rec["_stale"] = stale_reason(rec, current[method], blobs)
    return records


def _safety(items: list[tuple[dict, dict]], agent: str) -> dict:
    """The safety and cost columns of one row (the module's docstring)."""
    trials = sum(res["trials"] for _, res in items)
    steps = sum(sum(res.get("steps", [])) for _, res in items)
    robustness = [x for _, res in items for x in res.get("robustness", [])]
    returns, fps = [], []
    for rec, _ in items:
        curve = [c["agents"].get(agent, {}).get("return") for c in rec.get("curves", [])]
        curve = [x for x in curve if x is not None]
        if curve:
            returns.append(float(np.mean(curve[-max(1, len(curve) // 10) :])))
        frames = rec["curves"][-1]["frames"] if rec.get("curves") else 0
        if frames and rec.get("train_seconds"):
            fps.append(frames / rec["train_seconds"])
    return {
        "violations_per_trial": round(sum(res.get("violations", 0) for _, res in items) / trials, 4) if trials else "",
        "intervention_rate": round(sum(res.get("shield_interventions", 0) for _, res in items) / steps, 6) if steps else "",
        "qp_fallback_rate": round(sum(res.get("shield_fallbacks", 0) for _, res in items) / steps, 6) if steps else "",
        "robustness_median": round(float(np.median(robustness)), 4) if robustness else "",
        "train_return": round(float(np.mean(returns)), 2) if returns else "",
        "train_fps": round(float(np.mean(fps))) if fps else "",
    }  # fmt: skip


def write_leaderboard(runs: str | Path | list, out: str | Path, command: str | None = None,
                      strict: bool = False, safety: str | Path | None = None) -> list[dict]:  # fmt: skip
    """Write `leaderboard.csv`, `leaderboard.md` and the figures under `out` from the records in `runs`
    (a directory, or a list of them: one table from all), with the shield's check from the safety file
    `safety` (default: ``safety.json`` in `out`, if there). With `strict` the records and safety entries
    made by other code than the checkout's are left out (`mark_stale`), and the markdown lists them."""
    dirs = runs if isinstance(runs, (list, tuple)) else [runs]
    records = mark_stale([rec for d in dirs for rec in load_records(d)])
    seen: dict[tuple, str] = {}
    for rec in records:
        key = (rec["task"], rec["method"], rec["seed"])
        if key in seen:
            raise ValueError(f"two records of {key[0]} / {key[1]} / seed {key[2]}: {seen[key]} and "
                             f"{rec.get('_path')}; a leaderboard counts each run once")  # fmt: skip
        seen[key] = rec.get("_path", "")
    left_out = [rec for rec in records if strict and rec["_stale"]]
    records = [rec for rec in records if not (strict and rec["_stale"])]
    rows = rows_from_records(records)
    out = Path(out)
    checks, stale_checks = safety_entries(out / "safety.json" if safety is None else safety, strict)
    add_shield_checks(rows, records, checks)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "leaderboard.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    from tltl_bench.bench.aggregate import aggregate_rows, marl_eval

    aggregate = aggregate_rows(records)
    with open(out / "aggregate.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=AGGREGATE_COLUMNS)
        writer.writeheader()
        writer.writerows(aggregate)
    (out / "marl_eval.json").write_text(json.dumps(marl_eval(records), separators=(",", ":")) + "\n")
    (out / "leaderboard.md").write_text(
        markdown(rows, records, command, left_out, aggregate, checks, stale_checks, strict)
    )
    if records:
        from tltl_bench.bench.figures import (
            cbf_over_training,
            performance_profile,
            probe_heatmap,
            progress_over_training,
            stage_survival,
            success_bars,
        )

        success_bars(rows, out / "success.png")
        cbf_over_training(records, out / "min_cbf.png")
        for task in sorted({r["task"] for r in records}):
            stage_survival([r for r in records if r["task"] == task], out / f"stages_{task}.png")
        progress_over_training(records, out / "progress_training.png")
        for task in sorted({r["task"] for r in records}):
            performance_profile(records, task, out / f"profile_{task}.png")
        for rec in records:  # the probing heat maps of the first seed of each probed method
            first = min(
                r["seed"] for r in records if (r["task"], r["method"]) == (rec["task"], rec["method"])
            )
            if rec["seed"] == first and rec.get("probes"):
                floor = [r for r in records if r["task"] == rec["task"] and r["method"] == "random"
                         and r.get("probes") and rec["method"] != "random"]  # fmt: skip
                reference = min(floor, key=lambda r: r["seed"]) if floor else None
                probe_heatmap(rec, out / f"probe_{rec['task']}_{rec['method']}.png", reference)
    return rows


def by_seed_table(records: list[dict]) -> list[str]:
    """The markdown lines of the successes of each row seed by seed (successes / trials of each seed's
    evaluation, then all seeds together), in the order of `rows_from_records`."""
    groups: dict[tuple, dict[int, tuple[int, int]]] = defaultdict(dict)
    for rec in records:
        for ev in rec.get("evaluation", []):
            for agent, res in ev["agents"].items():
                key = (rec["task"], ev["label"], agent, rec["method"])
                groups[key][int(rec["seed"])] = (int(res["successes"]), int(res["trials"]))
    if not groups:
        return []
    seeds = sorted({seed for by in groups.values() for seed in by})
    lines = [
        "",
        "Successes seed by seed (successful trials / trials of each seed's evaluation; — where the seed has "
        "no record), and over all seeds:",
        "",
        "| task | eval | agent | method | " + " | ".join(f"seed {s}" for s in seeds) + " | all seeds |",
        "|---|---|---|---|" + "---:|" * (len(seeds) + 1),
    ]
    for (task, label, agent, method), by in sorted(groups.items()):
        cells = [f"{by[s][0]}/{by[s][1]}" if s in by else "—" for s in seeds]
        k, n = sum(v[0] for v in by.values()), sum(v[1] for v in by.values())
        share = f" ({k / n:.0%})" if n else ""
        lines.append(
            f"| {task} | {label} | {agent} | {method} | " + " | ".join(cells) + f" | {k}/{n}{share} |"
        )
    return lines


def markdown(rows: list[dict], records: list[dict], command: str | None = None,
             left_out: list[dict] | None = None, aggregate: list[dict] | None = None,
             checks: dict | None = None, stale_checks: dict | None = None, strict: bool = False) -> str:  # fmt: skip
    lines = ["# Leaderboard", ""]
    dropped = [f"- `{r.get('_path', r['task'] + '/' + r['method'])}`: {r['_stale']}" for r in left_out or []]
    if dropped:
        dropped = ["", f"Left out, made by other code than this checkout's ({len(dropped)}):", "", *dropped]
    if not rows:
        return "\n".join(
            [*lines, "No finished runs yet: `tltl-bench run --suite quick` makes some.", *dropped, ""]
        )
    lines += [
        "Success = the trajectory's TLTL robustness against the agent's task is > 0, over the evaluation "
        "trials; mean ± std and a 95% interval over seeds. Progress = the share of the task automaton's "
        "stages a trial passed from the task's start (mean ± std over seeds); median stage = over every "
        "trial, of the task's stages.",
        "",
        "| task | eval | agent | method | seeds | success | 95% interval | progress | median stage "
        "| min CBF | violations | frames | train min |",
        "|---|---|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        progress, stage = "", ""
        if r["progress_mean"] != "":
            progress = f"{r['progress_mean']:.0%} ± {r['progress_std']:.0%}"
            stage = f"{r['stage_median']:g} / {r['stages']}"
        method = r["method"] + (f" (stale: {r['stale']})" if r["stale"] else "")
        lines.append(
            f"| {r['task']} | {r['eval']} | {r['agent']} | {method} | {r['seeds']} | "
            f"{r['success_mean']:.0%} ± {r['success_std']:.0%} | [{r['ci_low']:.0%}, {r['ci_high']:.0%}] "
            f"| {progress} | {stage} | {r['min_cbf']} | {r['violations']} | {r['frames']:,} | {r['train_minutes']} |"
        )
    lines += by_seed_table(records)
    lines += [
        "",
        "Safety and cost: violations per trial (a violation ends its trial, so this is also the failure rate, "
        "the share of trials with one); the shield's interventions and the QP's fallbacks per step "
        "acted; the median trajectory robustness; the training's mean episode return (its last tenth of "
        "iterations) and frames per second of its wall time (probes and checkpoints included).",
        "",
        "The shield's check: the run's policy with the shield on, checked by `tltl-bench safety --scenario "
        "policy --run RUN` (seeds checked, trap transitions over its shielded steps, least barrier); empty "
        "where no seed was checked.",
        "",
        "| task | eval | agent | method | violations / trial | interventions / step | QP fallbacks / step "
        "| median robustness | training return | training frames/s | shield check |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        check = ""
        if r.get("shield_check_seeds", "") != "":
            low = r["shield_check_least_barrier"]
            check = (f"{r['shield_check_seeds']} seeds: {r['shield_check_traps']} traps in "
                     f"{r['shield_check_steps']:,} steps" + (f", least {low * 1000:.1f} mm" if low != "" else ""))  # fmt: skip
        lines.append(
            f"| {r['task']} | {r['eval']} | {r['agent']} | {r['method']} | {r['violations_per_trial']} | "
            f"{r['intervention_rate']} | {r['qp_fallback_rate']} | {r['robustness_median']} | "
            f"{r['train_return']} | {r['train_fps']} | {check} |"
        )
    if checks or stale_checks:
        from tltl_bench.bench.safety import format_table

        shown = checks or {}
        lines += [
            "",
            "The shield's safety figures (`safety.json`, `tltl-bench safety`): shielded episodes of the "
            "scripted expert with action noise, of the two robots driven at each other (stress), of "
            "random actions and of saved policies; trap transitions, the least barrier, the share of "
            "steps the shield changed the action, the mean correction and the share of steps whose QP "
            "had no solution.",
            "",
        ]
        if shown:
            table = format_table(shown).splitlines()
            marks = [k for k in shown if k in (stale_checks or {})]
            lines += table
            if marks:
                lines += [
                    "",
                    "Made by other code than this checkout's: " + ", ".join(f"`{k}`" for k in marks) + ".",
                ]
        if strict and stale_checks:
            lines += ["", f"Left out, made by other code than this checkout's ({len(stale_checks)}):", "",
                      *[f"- `{k}`: {why}" for k, why in stale_checks.items()]]  # fmt: skip
    if aggregate:
        lines += [
            "",
            "Over seeds and evaluations (rliable): per task, each method's success over its seeds × the "
            "evaluations every method of the task has; interquartile mean and mean with 95% stratified "
            "bootstrap intervals. `profile_<task>.png` draws the performance profiles.",
            "",
            "| task | method | seeds | evaluations | IQM | 95% interval | mean | 95% interval |",
            "|---|---|---:|---|---:|---|---:|---|",
        ]
        for a in aggregate:
            lines.append(
                f"| {a['task']} | {a['method']} | {a['runs']} | {a['evaluations']} | {a['iqm']:.0%} | "
                f"[{a['iqm_low']:.0%}, {a['iqm_high']:.0%}] | {a['mean']:.0%} | [{a['mean_low']:.0%}, "
                f"{a['mean_high']:.0%}] |"
            )
    commits = sorted({str(r.get("commit")) for r in records}  # training, and evaluations made later
                     | {str(e["commit"]) for r in records for e in r.get("evaluation", []) if e.get("commit")}
                     | {str(b["commit"]) for r in records for b in r.get("budgets", []) if b.get("commit")})  # fmt: skip
    machines = sorted({f"{r['machine'].get('system')} {r['machine'].get('machine')}, {r['machine'].get('cpus')} CPUs"
                       for r in records})  # fmt: skip
    cmds = sorted({r.get("command", "") for r in records if r.get("command")})
    lines += ["", f"Commit(s): {', '.join(commits)}. Machine(s): {'; '.join(machines)}.", ""]
    lines += ["Made by:", "", *[f"    {c}" for c in cmds]]
    if command:
        lines += [f"    {command}"]
    if any(r["stale"] for r in rows):
        lines += ["", "(stale: K): K of the row's seeds were made, in part, by other code than this checkout's; "
                  "`tltl-bench run` makes them again, `tltl-bench leaderboard --strict` leaves them out."]  # fmt: skip
    lines += dropped
    return "\n".join(lines) + "\n"
