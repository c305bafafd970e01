"""Leaderboards come from run records only: aggregation over seeds, intervals, files and figures."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from tltl_bench.bench.leaderboard import COLUMNS, rows_from_records, t_interval, wilson, write_leaderboard
from tltl_bench.bench.records import load_records, new_record, read_json, write_json_atomic


def record(method: str, seed: int, successes: int, trials: int = 30, min_cbf: float = 0.01) -> dict:
    rec = new_record("nav2d", method, seed, {"frames": 1000}, "tltl-bench run --suite test")
    rec["status"] = "done"
    rec["train_seconds"] = 60.0
    rec["curves"] = [{"frames": 500, "wall_time": 30.0, "agents": {"robot": {"cbf_min": min_cbf,
                      "progress_from_start": 0.4, "success_from_start": 0.0}}},
                     {"frames": 1000, "wall_time": 60.0, "agents": {"robot": {"cbf_min": min_cbf,
                      "progress_from_start": 0.7, "success_from_start": 0.5}}}]  # fmt: skip
    stage = [2] * successes + [1] * (trials - successes)
    rec["evaluation"] = [{"label": "default", "env": "nav2d-v0", "agents": {"robot": {
        "trials": trials, "successes": successes, "success_rate": successes / trials, "min_cbf": min_cbf,
        "violations": 0, "shield_interventions": 3, "progress": [k / 2 for k in stage], "stage": stage,
        "stages": 2}}}]  # fmt: skip
    return rec


def test_rows_aggregate_over_seeds_with_a_t_interval():
    recs = [record("ppo-fspa-cbf-kb", s, k) for s, k in enumerate([27, 30, 24])]
    (row,) = rows_from_records(recs)
    assert row["seeds"] == 3 and row["success_mean"] == pytest.approx(0.9)
    assert row["success_std"] == pytest.approx(0.1)
    lo, hi = t_interval([0.9, 1.0, 0.8])
    assert (row["ci_low"], row["ci_high"]) == (round(lo, 4), round(hi, 4))
    assert row["ci_low"] < 0.9 < row["ci_high"] <= 1.0
    assert row["interval"] == "t over seeds"


def test_one_seed_uses_the_wilson_interval_of_its_trials():
    (row,) = rows_from_records([record("ppo-fspa", 0, 15)])
    lo, hi = wilson(15, 30)
    assert row["interval"].startswith("Wilson") and row["ci_low"] == round(lo, 4)
    assert 0.3 < lo < 0.5 < hi < 0.7


def test_write_leaderboard_files(tmp_path):
    runs = tmp_path / "runs"
    for method, k in (("ppo-fspa", 12), ("ppo-fspa-cbf-kb", 29)):
        for seed in (0, 1):
            write_json_atomic(runs / method / f"seed{seed}" / "record.json", record(method, seed, k - seed))
    unfinished = record("ppo-fspa-kb", 0, 30)
    unfinished["status"] = "running"
    write_json_atomic(runs / "ppo-fspa-kb" / "seed0" / "record.json", unfinished)
    assert len(load_records(runs)) == 4  # the running one is left out
    out = tmp_path / "results"
    rows = write_leaderboard(runs, out)
    assert [r["method"] for r in rows] == ["ppo-fspa", "ppo-fspa-cbf-kb"]
    with open(out / "leaderboard.csv") as f:
        reader = csv.reader(f)
        header = next(reader)
        assert header[:8] == ["task", "agent", "method", "seeds", "success_mean", "success_std", "ci_low",
                              "ci_high"]  # fmt: skip
        assert header == COLUMNS
        body = list(reader)
    assert all(0.0 <= float(r[4]) <= 1.0 for r in body)
    md = (out / "leaderboard.md").read_text()
    assert "ppo-fspa-cbf-kb" in md and "tltl-bench run --suite test" in md
    assert (out / "success.png").stat().st_size > 0 and (out / "min_cbf.png").stat().st_size > 0
    assert (out / "stages_nav2d.png").stat().st_size > 0  # the stage-survival curves
    assert (out / "progress_training.png").stat().st_size > 0  # task-start progress during training
    assert "| 2 / 2 |" in md  # the median stage of ppo-fspa-cbf-kb's trials
    # seed by seed: each seed's successes over its trials, and all seeds together
    assert "| nav2d | default | robot | ppo-fspa-cbf-kb | 29/30 | 28/30 | 57/60 (95%) |" in md
    assert "| task | eval | agent | method | seed 0 | seed 1 | all seeds |" in md
    assert "Safety and cost" in md and "IQM" in md
    with open(out / "aggregate.csv") as f:
        assert [r["method"] for r in csv.DictReader(f)] == ["ppo-fspa", "ppo-fspa-cbf-kb"]
    assert (out / "profile_nav2d.png").stat().st_size > 0
    assert set(json.loads((out / "marl_eval.json").read_text())["nav2d"]["default-robot"]) == {
        "ppo-fspa",
        "ppo-fspa-cbf-kb",
    }


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path):
    path = tmp_path / "r.json"
    write_json_atomic(path, {"a": 1})
    with pytest.raises(ValueError):
        write_json_atomic(path, {"a": float("nan")})  # not JSON: the write fails before the rename
    assert read_json(path) == {"a": 1}
    assert list(tmp_path.iterdir()) == [path]


def test_the_safety_and_cost_columns_come_from_the_trials_and_the_training():
    recs = [record("ppo-fspa-cbf-kb", s, 20) for s in range(2)]
    for rec in recs:
        res = rec["evaluation"][0]["agents"]["robot"]
        res.update(violations=3, shield_interventions=40, shield_fallbacks=2, steps=[100] * 30,
                   robustness=[0.1] * 20 + [-0.5] * 10)  # fmt: skip
        rec["curves"] = [{**c, "agents": {"robot": {**c["agents"]["robot"], "return": r}}}
                         for c, r in zip(rec["curves"], (-9.0, -1.0))]  # fmt: skip
    (row,) = rows_from_records(recs)
    assert row["violations_per_trial"] == pytest.approx(6 / 60)
    assert row["intervention_rate"] == pytest.approx(80 / 6000, abs=1e-6)
    assert row["qp_fallback_rate"] == pytest.approx(4 / 6000, abs=1e-6)
    assert row["robustness_median"] == pytest.approx(0.1)
    assert row["train_return"] == pytest.approx(-1.0)  # the last tenth of the iterations: the last one
    assert row["train_fps"] == round(1000 / 60.0)


def test_the_aggregate_is_rliables_interquartile_mean_with_a_bootstrap_interval():
    from scipy import stats

    from tltl_bench.bench.aggregate import aggregate_rows, score_matrices

    recs = [record("ppo-fspa-cbf-kb", s, k) for s, k in enumerate([30, 27, 3, 24])]
    recs += [record("ppo-fspa", s, k) for s, k in enumerate([0, 6, 15])]
    shared, matrices = score_matrices(recs, "nav2d")
    assert shared == [("default", "robot")] and matrices["ppo-fspa-cbf-kb"].shape == (4, 1)
    rows = {r["method"]: r for r in aggregate_rows(recs, reps=500)}
    rates = np.array([30, 27, 3, 24]) / 30
    assert rows["ppo-fspa-cbf-kb"]["iqm"] == pytest.approx(stats.trim_mean(rates, 0.25), abs=1e-4)  # 0.85
    assert rows["ppo-fspa-cbf-kb"]["mean"] == pytest.approx(rates.mean(), abs=1e-4)
    for r in rows.values():
        assert r["iqm_low"] <= r["iqm"] <= r["iqm_high"] and r["mean_low"] <= r["mean"] <= r["mean_high"]
    assert rows["ppo-fspa"]["runs"] == 3
    assert aggregate_rows(recs, reps=500) == aggregate_rows(recs, reps=500)  # seeded


def test_the_marl_eval_export_has_its_layout():
    from tltl_bench.bench.aggregate import marl_eval

    rec = record("ppo-fspa", 1, 15)
    rec["evaluation"][0]["agents"]["robot"]["robustness"] = [0.2] * 15 + [-0.1] * 15
    run = marl_eval([rec])["nav2d"]["default-robot"]["ppo-fspa"]["seed_1"]
    assert [run[f"step_{i}"]["step_count"] for i in range(2)] == [500, 1000]
    assert run["step_1"]["success_from_start"] == [0.5]
    assert run["absolute_metrics"]["success"] == [1.0] * 15 + [0.0] * 15
    assert len(run["absolute_metrics"]["progress"]) == 30


def test_a_run_recorded_twice_is_refused(tmp_path):
    for d in ("a", "b"):
        write_json_atomic(tmp_path / d / "r" / "record.json", record("ppo-fspa", 0, 10))
    with pytest.raises(ValueError, match="two records of nav2d / ppo-fspa / seed 0"):
        write_leaderboard([tmp_path / "a", tmp_path / "b"], tmp_path / "out")


def _check(run, traps: int, code: dict) -> dict:
    agent = {"steps": 800, "traps": traps, "cbf_min": 0.012 if not traps else -0.002, "intervention_rate": 0.1,
             "mean_correction": 0.5, "infeasible_rate": 0.0, "infeasible": 0, "episodes": 1,
             "episodes_below_zero": int(traps > 0), "episode_cbf_min": [0.012]}  # fmt: skip
    return {"scenario": "policy", "backend": "default", "episodes": 1, "num_envs": 1, "steps": 800,
            "agents": {"robot": agent}, "commit": "abc", "code": code, "run": str(run)}  # fmt: skip


def test_the_shields_check_of_each_seed_comes_from_the_safety_file(tmp_path):
    from tltl_bench.bench.leaderboard import add_shield_checks, safety_entries
    from tltl_bench.bench.records import fingerprint

    runs, out = tmp_path / "runs", tmp_path / "results"
    for seed in (0, 1):
        write_json_atomic(
            runs / "ppo-fspa-cbf-kb" / f"seed{seed}" / "record.json", record("ppo-fspa-cbf-kb", seed, 28)
        )
    code = {k: v for k, v in fingerprint("").items() if k != "method"}
    other = {**code, "package": "0" * 16}
    safety = {
        "expert/default": {**_check(None, 0, code), "scenario": "expert", "run": None},
        "policy/default/seed0": _check(runs / "ppo-fspa-cbf-kb" / "seed0", 0, code),
        "policy/default/seed1": _check(runs / "ppo-fspa-cbf-kb" / "seed1", 1, other),  # made by other code
    }
    write_json_atomic(out / "safety.json", safety)
    (row,) = write_leaderboard(runs, out)
    assert (row["shield_check_seeds"], row["shield_check_steps"], row["shield_check_traps"]) == (2, 1600, 1)
    assert row["shield_check_least_barrier"] == -0.002
    md = (out / "leaderboard.md").read_text()
    assert "2 seeds: 1 traps in 1,600 steps, least -2.0 mm" in md
    assert (
        "| expert | default | robot |" in md and "`policy/default/seed1`" in md
    )  # marked as made by other code
    current, stale = safety_entries(out / "safety.json", strict=True)  # the stale entry is left out
    assert set(current) == {"expert/default", "policy/default/seed0"} and set(stale) == {
        "policy/default/seed1"
    }
    records = load_records(runs)
    (row,) = rows_from_records(records)
    add_shield_checks([row], records, current)
    assert (row["shield_check_seeds"], row["shield_check_traps"], row["shield_check_least_barrier"]) == (
        1,
        0,
        0.012,
    )
    with open(out / "leaderboard.csv") as f:
        assert next(csv.reader(f)) == COLUMNS
    # the command line reads a safety file from elsewhere with --safety
    from tltl_bench.cli import main

    elsewhere = tmp_path / "elsewhere"
    args = ["leaderboard", "--runs", str(runs), "--out", str(elsewhere), "--quiet"]
    assert main([*args, "--safety", str(out / "safety.json")]) == 0
    assert "2 seeds: 1 traps in 1,600 steps" in (elsewhere / "leaderboard.md").read_text()
    assert main([*args, "--safety", str(tmp_path / "none.json")]) == 2


def test_the_seed_by_seed_table_marks_a_seed_a_method_has_no_record_of():
    from tltl_bench.bench.leaderboard import by_seed_table

    recs = [record("ppo-fspa", 0, 12), record("ppo-fspa", 2, 15), record("bc", 1, 30)]
    lines = by_seed_table(recs)
    assert "| task | eval | agent | method | seed 0 | seed 1 | seed 2 | all seeds |" in lines
    assert "| nav2d | default | robot | bc | — | 30/30 | — | 30/30 (100%) |" in lines
    assert "| nav2d | default | robot | ppo-fspa | 12/30 | — | 15/30 | 27/60 (45%) |" in lines
    assert by_seed_table([]) == []
