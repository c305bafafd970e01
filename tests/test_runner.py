"""The runner end to end on nav2d: a tiny run records its curves, probes and evaluation; a saved run is
probed again from its checkpoint; the leaderboard and the probe heat map are built from the records."""

from __future__ import annotations

import json

import pytest

from tltl_bench.bench.leaderboard import write_leaderboard
from tltl_bench.bench.runner import run_one
from tltl_bench.cli import main


def test_a_tiny_run_is_recorded_probed_and_ranked(tmp_path, capsys):
    runs, out = tmp_path / "runs", tmp_path / "results"
    record = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    assert record["status"] == "done" and record["curves"] and record["evaluation"]
    probes = record["probes"]  # ppo-fspa-cbf-kb probes at the end of training ([probe] in its file)
    assert len(probes) == 1 and {r["state"] for r in probes[0]["agents"]["robot"]}
    assert json.loads((runs / "nav2d/ppo-fspa-cbf-kb/seed0/record.json").read_text())["probes"] == probes

    run_dir = runs / "nav2d" / "ppo-fspa-cbf-kb" / "seed0"
    assert main(["probe", str(run_dir), "--trials", "3"]) == 0
    saved = json.loads((run_dir / "probe_saved.json").read_text())
    assert saved["probes"][0]["frames"] == record["curves"][-1]["frames"]
    assert "leaves" in capsys.readouterr().out

    rows = write_leaderboard(runs, out)
    assert [r["method"] for r in rows] == ["ppo-fspa-cbf-kb"]
    assert (out / "probe_nav2d_ppo-fspa-cbf-kb.png").stat().st_size > 5_000
    # a finished run is not trained again
    assert run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)["finished"] == record["finished"]


def test_a_run_killed_in_its_evaluations_makes_only_the_rest(tmp_path, monkeypatch):
    from dataclasses import replace

    from tltl_bench.bench import runner, tasks

    runs = tmp_path / "runs"
    nav2d = tasks.TASKS["nav2d"]
    second = replace(nav2d.evals[0], label="second", trials=3)
    monkeypatch.setitem(tasks.TASKS, "nav2d", replace(nav2d, evals=(*nav2d.evals, second)))
    made = []

    def evaluate(*args, **kwargs):  # the real evaluation, counted; the second one is killed
        made.append(kwargs["trials"])
        if len(made) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    real = runner.evaluate
    monkeypatch.setattr(runner, "evaluate", evaluate)
    with pytest.raises(KeyboardInterrupt):
        run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    saved = json.loads((runs / "nav2d/ppo-fspa-cbf-kb/seed0/record.json").read_text())
    assert saved["status"] == "running" and [e["label"] for e in saved["evaluation"]] == ["default"]
    record = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    assert made == [nav2d.trials, 3, 3]  # the first evaluation was kept, not made again
    assert record["status"] == "done" and [e["label"] for e in record["evaluation"]] == ["default", "second"]
    assert record["evaluation"][0] == saved["evaluation"][0]


def test_probing_a_folder_that_is_not_a_run_is_a_clear_error(tmp_path, capsys):
    assert main(["probe", str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err


def test_a_checkpoint_that_is_not_the_records_is_refused(tmp_path, capsys):
    import shutil

    runs = tmp_path / "runs"
    for seed in (0, 1):
        run_one("nav2d", "ppo-fspa-cbf-kb", seed, runs, frames=256)
    run_dir = runs / "nav2d" / "ppo-fspa-cbf-kb" / "seed0"
    shutil.copy(runs / "nav2d" / "ppo-fspa-cbf-kb" / "seed1" / "checkpoint.pt", run_dir / "checkpoint.pt")
    for command in (["probe", str(run_dir), "--trials", "1"],
                    ["safety", "--run", str(run_dir), "--out", str(tmp_path / "safety.json")]):  # fmt: skip
        assert main(command) == 2
        err = capsys.readouterr().err
        assert "is not the checkpoint" in err and "record.json" in err and "Traceback" not in err
    assert not (run_dir / "probe_saved.json").exists() and not (tmp_path / "safety.json").exists()


def test_a_per_task_table_for_an_unknown_task_is_refused(tmp_path):
    import pytest

    from tltl_bench.algos.config import load_method
    from tltl_bench.bench.runner import check_method_tasks

    (tmp_path / "typo.toml").write_text(
        'algorithm = "ppo"\n[env]\nshield = true\nknowledge = true\n[ppo]\nframes = 64\n'
        "[ppo.per_task.cook_serv]\nframes = 128\n"
    )
    with pytest.raises(ValueError, match="Did you mean 'cook_serve'"):
        check_method_tasks(load_method("typo", tmp_path))
    for name in ("ppo-fspa", "ppo-fspa-cbf", "ppo-fspa-kb", "ppo-fspa-cbf-kb", "bc", "gail", "random"):
        check_method_tasks(load_method(name))


def test_a_finished_run_gains_a_new_evaluation_from_its_checkpoint(tmp_path, monkeypatch):
    from dataclasses import replace

    from tltl_bench.bench import tasks

    runs = tmp_path / "runs"
    record = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    nav2d = tasks.TASKS["nav2d"]
    extra = replace(nav2d.evals[0], label="again", trials=4)
    monkeypatch.setitem(tasks.TASKS, "nav2d", replace(nav2d, evals=(*nav2d.evals, extra)))
    again = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    labels = [ev["label"] for ev in again["evaluation"]]
    assert labels == [record["evaluation"][0]["label"], "again"]
    assert again["evaluation"][0] == record["evaluation"][0]  # kept, not made again
    assert again["evaluation"][1]["agents"]["robot"]["trials"] == 4
    assert again["curves"] == record["curves"] and again["finished"] == record["finished"]
    assert (
        json.loads((runs / "nav2d/ppo-fspa-cbf-kb/seed0/record.json").read_text())["evaluation"]
        == again["evaluation"]
    )


def test_a_finished_run_remakes_an_evaluation_whose_options_changed(tmp_path, monkeypatch):
    from dataclasses import replace

    from tltl_bench.bench import tasks

    runs = tmp_path / "runs"
    record = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    assert record["evaluation"][0]["commit"] == record["commit"]  # each evaluation names its code
    nav2d = tasks.TASKS["nav2d"]
    changed = replace(nav2d.evals[0], options={**nav2d.evals[0].options, "horizon": 50})
    monkeypatch.setitem(tasks.TASKS, "nav2d", replace(nav2d, evals=(changed,)))
    again = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    assert [ev["label"] for ev in again["evaluation"]] == [record["evaluation"][0]["label"]]
    assert again["evaluation"][0]["options"]["horizon"] == 50  # made again under the new options
    assert again["curves"] == record["curves"] and again["finished"] == record["finished"]


def test_a_finished_run_whose_training_options_changed_is_trained_again(tmp_path, monkeypatch):
    from dataclasses import replace

    from tltl_bench.bench import tasks

    runs = tmp_path / "runs"
    record = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    assert "horizon" not in record["config"]["env_options"]
    nav2d = tasks.TASKS["nav2d"]
    monkeypatch.setitem(tasks.TASKS, "nav2d", replace(nav2d, options={**nav2d.options, "horizon": 150}))
    again = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)  # the old checkpoint is another run's
    assert again["config"]["env_options"]["horizon"] == 150
    assert again["started"] != record["started"] or again["finished"] != record["finished"]
    assert again["status"] == "done" and again["curves"]


def test_evaluations_left_out_now_are_made_later_from_the_checkpoint(tmp_path):
    runs = tmp_path / "runs"
    first = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256, evals=[])
    assert first["status"] == "done" and first["evaluation"] == []
    later = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)  # the same run, the rest made now
    assert [e["label"] for e in later["evaluation"]] == ["default"]
    assert later["curves"] == first["curves"] and later["finished"] == first["finished"]
    with pytest.raises(KeyError, match="no evaluation robosuit"):
        run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256, evals=["robosuit"])


def test_again_makes_a_finished_runs_evaluations_anew_from_its_checkpoint(tmp_path, monkeypatch):
    from tltl_bench.bench import runner

    runs = tmp_path / "runs"
    record = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    monkeypatch.setattr(runner, "commit", lambda: "0123456789")  # the code as it is now
    assert run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)["evaluation"][0]["commit"] != "0123456789"
    again = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256, again=True)
    assert [ev["commit"] for ev in again["evaluation"]] == ["0123456789"]
    assert again["evaluation"][0]["agents"] == record["evaluation"][0]["agents"]  # a seeded evaluation
    assert again["curves"] == record["curves"] and again["finished"] == record["finished"]
    assert again["commit"] == record["commit"]  # the training's commit stays


def test_a_larger_budget_goes_on_from_the_checkpoint_and_keeps_the_runs_history(tmp_path):
    runs = tmp_path / "runs"
    first = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    batch = first["curves"][-1]["frames"]  # a budget of 256 trains one batch
    longer = run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=2 * batch)
    assert longer["status"] == "done" and longer["started"] == first["started"]
    assert longer["curves"][: len(first["curves"])] == first["curves"]  # the first part is kept
    assert longer["curves"][-1]["frames"] == 2 * batch
    assert longer["train_seconds"] > first["train_seconds"]
    assert [(b["from_frames"], b["frames"]) for b in longer["budgets"]] == [(batch, 2 * batch)]
    assert [e["label"] for e in longer["evaluation"]] == ["default"]  # made again, of the longer policy
    assert longer["config"]["hyperparameters"]["frames"] == 2 * batch


def test_the_kitchen_trains_without_catch_up_and_is_evaluated_with_it():
    """Catch-up is for robosuite's drift: trained with it, a path-level policy let go at the task's edge."""
    from tltl_bench.bench.tasks import get_task

    task = get_task("cook_serve")
    assert task.options["catch_up"] == 0 and task.options["tighten"] > 0
    assert task.evals and all(ev.options["catch_up"] > 0 for ev in task.evals)


def test_a_tasks_file_that_does_not_fit_the_schema_is_refused_with_its_table_and_key(tmp_path):
    from tltl_bench.bench.tasks import TASK_FILE, TASKS, load_tasks

    assert load_tasks(TASK_FILE) == TASKS
    bad = {
        '[t]\nenv = "nav2d-v0"\nstpes = 10\n': r"\[t\]: unknown key 'stpes'; did you mean 'steps'\?",
        "[t]\noptions = {}\n": r"\[t\]: missing 'env'",
        '[t]\nenv = "nav2d-v0"\ntrials = 0\n': r"'trials' must be at least 1",
        '[t]\nenv = "nav2d-v0"\n[[t.eval]]\nlabel = "a"\nbatch = "one"\n': r"#1: 'batch' must be int",
        '[t]\nenv = "nav2d-v0"\n[[t.eval]]\nlabel = "a"\n[[t.eval]]\nlabel = "a"\n': "two evaluations",
        '[t]\nenv = "nav2d-v0"\n[[t.eval]]\nlabel = "a"\npartner = "human"\n': "partner must be one of",
        "[t\nenv = 1": "tasks file",
    }
    for i, (text, message) in enumerate(bad.items()):
        path = tmp_path / f"bad{i}.toml"
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            load_tasks(path)
    good = tmp_path / "good.toml"
    good.write_text(
        '[t]\nenv = "nav2d-v0"\nshared = { horizon = 50 }\n[[t.eval]]\nlabel = "a"\noptions = { horizon = 60 }\n'
    )
    task = load_tasks(good)["t"]
    assert task.options == {"horizon": 50} and task.evals[0].options == {"horizon": 60}
    assert task.evals[0].env_id == "nav2d-v0" and (task.trials, task.steps) == (30, 400)


def test_a_change_to_the_results_or_the_docs_does_not_mark_the_code_dirty():
    """Re-making a committed suite rewrites its records as it goes: they must not mark later records'
    code as changed (`records.commit`), in any working tree."""
    import subprocess
    from pathlib import Path

    from tltl_bench.bench.records import code_changes

    root = Path(__file__).resolve().parent.parent
    try:
        code_changes()
    except (OSError, subprocess.SubprocessError):
        pytest.skip("not a git checkout")
    touched = [root / "results" / "leaderboard.md", root / "README.md"]
    texts = [p.read_text() for p in touched]
    try:
        for p, text in zip(touched, texts):
            p.write_text(text + "\n")
        changed = code_changes()
        assert not any(line.endswith(("results/leaderboard.md", "README.md")) for line in changed), changed
    finally:
        for p, text in zip(touched, texts):
            p.write_text(text)


def test_the_random_policy_is_probed_once_and_is_the_probe_maps_floor(tmp_path, monkeypatch):
    from tltl_bench.bench import figures

    runs = tmp_path / "runs"
    floor = run_one("nav2d", "random", 0, runs)
    (point,) = floor["probes"]  # nothing is trained: one probe, of the policy as it is
    assert point["frames"] == 0 and [r["state"] for r in point["agents"]["robot"]] == [0, 1]
    assert all(0.0 <= r["success"] <= 1.0 for r in point["agents"]["robot"])
    run_one("nav2d", "ppo-fspa-cbf-kb", 0, runs, frames=256)
    drawn = {}
    real = figures.probe_heatmap
    monkeypatch.setattr(figures, "probe_heatmap", lambda rec, out, reference=None: drawn.update(
        {rec["method"]: reference}) or real(rec, out, reference))  # fmt: skip
    write_leaderboard(runs, tmp_path / "results")
    assert drawn["ppo-fspa-cbf-kb"]["method"] == "random" and drawn["random"] is None
    assert (tmp_path / "results" / "probe_nav2d_ppo-fspa-cbf-kb.png").stat().st_size > 5_000


def test_a_recorded_command_names_paths_inside_the_checkout_relatively(tmp_path, monkeypatch):
    from tltl_bench.bench.runner import _portable

    monkeypatch.chdir(tmp_path)
    assert _portable(str(tmp_path / "results" / "kitchen")) == "results/kitchen"
    assert _portable("/elsewhere/runs") == "/elsewhere/runs" and _portable("--seed") == "--seed"
