"""The command line: what users see, exit codes, and no traceback ever."""

from __future__ import annotations

import json

import pytest

from tltl_bench.cli import main

from conftest import SPECS, require_system

NAV = str(SPECS / "nav2d.tltl")


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    assert "Traceback" not in out.out + out.err
    return code, out.out, out.err


def test_check_prints_task_kb_predicates_sizes_and_feasibility(capsys):
    code, out, _ = run(capsys, "check", NAV)
    assert code == 0
    assert "task `nav2d`" in out
    assert "predicates (8): In(A), In(B), In(C), In(D), Inside(east)" in out
    assert "FSPA: 4 states, 10 edges, 4 predicates [task]" in out
    assert "feasible" in out and "q0 -> q1" in out


def test_check_reports_an_infeasible_spec_with_the_conflicting_rule(capsys, tmp_path):
    spec = tmp_path / "bad.tltl"
    spec.write_text("predicates a, b\nrule never_a: !a\nfact fine: !(a & b)\ntask t: F a\n")
    code, out, _ = run(capsys, "check", str(spec))
    assert code == 3
    assert "infeasible" in out.lower()
    conflict = out.split("cannot hold together", 1)[1]
    assert "rule never_a: !a" in conflict and "fact fine" not in conflict


def test_syntax_error_exit_code_and_message(capsys, tmp_path):
    spec = tmp_path / "typo.tltl"
    spec.write_text("predicate a\ntask t: a &&& a\n")
    code, _, err = run(capsys, "check", str(spec))
    assert code == 2
    assert f"{spec}:2:11: error: unknown operator `&&&`" in err
    assert "^" in err and "hint:" in err


def test_robustness_of_a_formula_and_json(capsys, tmp_path):
    trace = tmp_path / "t.json"
    trace.write_text(json.dumps({"s_lt_4": [1.0, 3.0, 2.0]}))
    code, out, _ = run(capsys, "robustness", "--formula", "F s_lt_4", "--trace", str(trace), "--json")
    assert code == 0
    data = json.loads(out)
    assert data["steps"] == 3 and data["results"][0]["robustness"] == 3.0
    assert data["results"][0]["satisfied"] is True


def test_robustness_of_a_spec_reports_task_and_knowledge(capsys, tmp_path):
    trace = tmp_path / "t.json"
    keys = ["In(A)", "In(B)", "In(C)", "In(D)"]
    trace.write_text(json.dumps({k: [-1.0, 0.5 if k == "In(A)" else -1.0, 0.2 if k == "In(C)" else -1.0]
                                 for k in keys}))  # fmt: skip
    code, out, _ = run(capsys, "robustness", NAV, "--trace", str(trace))
    assert code == 0
    assert "task nav2d" in out and "satisfied" in out
    assert "rule walls" in out and "skipped" in out  # the trace has no wall predicates


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{not json", "not valid JSON"),
        ('["a"]', "mapping each predicate"),
        ('{"a": ["x"]}', "must all be numbers"),
        ('{"b": [1.0]}', "no values for `a`"),
    ],
)
def test_bad_traces_are_reported_plainly(capsys, tmp_path, content, message):
    trace = tmp_path / "t.json"
    trace.write_text(content)
    code, _, err = run(capsys, "robustness", "--formula", "F a", "--trace", str(trace))
    assert code == 2 and message in err


def test_fspa_json_has_the_documented_shape(capsys):
    code, out, err = run(capsys, "fspa", "--formula", "F a & G !b", "--json")
    assert code == 0
    assert "FSPA:" in err  # the size line goes to stderr when stdout is JSON
    d = json.loads(out)
    assert set(d) == {"initial", "states", "accepting", "trap", "edges"}
    for e in d["edges"]:
        assert set(e) == {"src", "dst", "guard"}
        for clause in e["guard"]:
            for pred, positive in clause:
                assert isinstance(pred, str) and isinstance(positive, bool)


def test_fspa_dot_and_text(capsys):
    code, out, _ = run(capsys, "fspa", NAV, "--dot")
    assert code == 0 and out.startswith("digraph") and "rankdir=LR" in out
    code, out, _ = run(capsys, "fspa", NAV)
    assert code == 0 and "FSPA: 4 states" in out and "q0" in out


def test_fspa_svg(capsys, tmp_path):
    require_system("dot", "graphviz")
    out_file = tmp_path / "nav.svg"
    code, _out, _ = run(capsys, "fspa", NAV, "--svg", str(out_file))
    assert code == 0 and out_file.read_text().lstrip().startswith("<?xml")


def test_usage_errors(capsys):
    code, _, err = run(capsys, "fspa")
    assert code == 2 and "give a spec FILE or --formula" in err
    code, _, err = run(capsys, "check", "nope.tltl")
    assert code == 2 and "no such spec file" in err


def test_every_shipped_spec_checks_feasible(capsys):
    specs = sorted(str(p) for p in SPECS.glob("*.tltl"))
    code, out, _ = run(capsys, "check", *specs)
    assert code == 0 and "nav2d" in out and "infeasible" not in out


def test_unknown_suite_task_and_method_names_list_the_known_ones(capsys):
    code, _, err = run(capsys, "run", "--suite", "quik")
    assert code == 2 and "known suites" in err and "quick" in err
    code, _, err = run(capsys, "run", "--method", "ppo-fsp", "--no-leaderboard")
    assert code == 2 and "known methods" in err and "ppo-fspa" in err
    code, _, err = run(capsys, "run", "--task", "nav3d", "--no-leaderboard")
    assert code == 2 and "known tasks" in err and "nav2d" in err


def test_bench_runs_its_suites_with_the_run_commands_own_arguments(capsys, tmp_path, monkeypatch):
    # `make bench` is `tltl-bench bench`: the spec check, then `tltl-bench run` for each suite with the
    # run command's defaults (a hand-built argument set once lacked one of them, and bench failed).
    import tltl_bench.bench.runner as runner

    calls = []

    def run_suite(suite, runs, **kw):
        calls.append((suite.name, runs, kw))
        return []

    monkeypatch.setattr(runner, "run_suite", run_suite)
    runs = str(tmp_path / "runs")
    assert main(["bench", "--runs", runs, "--out", runs]) == 0
    assert [(name, r) for name, r, _ in calls] == [("quick", runs), ("quick-kitchen", runs)]
    for _, _, kw in calls:
        assert (kw["evals"], kw["again"], kw["executor"]) == (None, False, "local") and kw[
            "eval_workers"
        ] >= 1
    out = capsys.readouterr().out
    assert "feasible" in out and "no finished runs" in out  # the leaderboard once, after the last suite
