"""Leaderboards come from run records only: aggregation over seeds, intervals, files and figures."""

from __future__ import annotations

import csv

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


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path):
    path = tmp_path / "r.json"
    write_json_atomic(path, {"a": 1})
    with pytest.raises(ValueError):
        write_json_atomic(path, {"a": float("nan")})  # not JSON: the write fails before the rename
    assert read_json(path) == {"a": 1}
    assert list(tmp_path.iterdir()) == [path]
