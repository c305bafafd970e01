"""The commands on spec files: ``check``, ``check-all``, ``robustness`` and ``fspa``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tltl_bench.cli.usage import UsageError
from tltl_bench.logic.errors import SpecError


def _load_formula(args):
    """(name, formula with rules, knowledge base, spec or None) from FILE or --formula."""
    from tltl_bench.logic import parse
    from tltl_bench.logic.kb import KnowledgeBase
    from tltl_bench.logic.spec import load_spec

    if getattr(args, "formula", None):
        if getattr(args, "file", None):
            raise UsageError("give a spec FILE or --formula TEXT, not both")
        return "formula", parse(args.formula, file="--formula"), KnowledgeBase(), None
    if not getattr(args, "file", None):
        raise UsageError("give a spec FILE or --formula TEXT")
    spec = load_spec(args.file, require_task=True)
    return spec.name, spec.task, spec.knowledge, spec


def _print_spec(spec, out) -> None:
    from tltl_bench.logic import to_string

    print(f"{spec.path}: task `{spec.name}`", file=out)
    if spec.task is not None:
        print(f"  task: {to_string(spec.task)}", file=out)
    kb = spec.knowledge
    print(f"  knowledge base: {len(kb.facts)} fact(s), {len(kb.rules)} rule(s)", file=out)
    for item in kb.items:
        print(f"    {item.kind} {item.name or ''}: {to_string(item.formula)}".replace("  :", ":"), file=out)
    keys = spec.predicate_keys()
    print(f"  predicates ({len(keys)}): {', '.join(keys)}", file=out)
    if spec.templates:
        print(f"  templates ({len(spec.templates)}): {', '.join(sorted(spec.templates))}", file=out)
    if len(spec.files) > 1:
        print(f"  includes: {', '.join(spec.files[1:])}", file=out)


def cmd_check(args) -> int:
    """Parse, expand and analyse spec files: what they use, their FSPA sizes, and feasibility."""
    from tltl_bench.logic.spec import load_spec

    status = 0
    for file in args.files:
        spec = load_spec(file)
        _print_spec(spec, sys.stdout)
        if spec.task is None:
            print("  (no task: a knowledge-base file)")
            continue
        status |= _report_automaton(spec)
        print()
    return status


def _report_automaton(spec) -> int:
    try:
        from tltl_bench.automata import build_fspa, check_feasibility
    except ImportError:  # pragma: no cover - the automata layer is part of the package
        return 0
    plain = build_fspa(spec.task)
    full = build_fspa(spec.task, spec.knowledge) if spec.knowledge else plain
    print(f"  {plain.summary()} [task]")
    if spec.knowledge:
        print(f"  {full.summary()} [task and knowledge base]")
    result = check_feasibility(spec.task, spec.knowledge)
    print("  " + result.describe().replace("\n", "\n  "))
    return 0 if result.feasible else 3


def cmd_robustness(args) -> int:
    """Robustness of a spec (or a formula) against a trace read from JSON."""
    from tltl_bench.logic import Always, predicate_keys, to_string
    from tltl_bench.logic.robustness import robustness

    name, task, kb, _spec = _load_formula(args)
    trace = _read_trace(args.trace)
    rows = [{"what": f"task {name}", "formula": to_string(task), "robustness": robustness(task, trace)}]
    skipped = []
    for item in kb.items:
        f = Always(item.formula)
        label = f"{item.kind} {item.name or ''}".strip()
        missing = [k for k in predicate_keys(f) if k not in trace]
        if missing:  # the task was evaluable; a KB item about other predicates is reported, not fatal
            skipped.append({"what": label, "missing": missing})
            continue
        rows.append({"what": label, "formula": to_string(f), "robustness": robustness(f, trace)})
    steps = len(next(iter(trace.values()))) if trace else 0
    for row in rows:
        row["satisfied"] = row["robustness"] > 0
    if args.json:
        json.dump({"steps": steps, "results": rows, "skipped": skipped}, sys.stdout, indent=2)
        print()
        return 0
    print(f"trace: {steps} steps, {len(trace)} predicates")
    width = max(len(r["what"]) for r in rows)
    for r in rows:
        verdict = "satisfied" if r["satisfied"] else "violated"
        print(f"  {r['what']:<{width}}  ρ = {r['robustness']:+.6g}  ({verdict})   {r['formula']}")
    for r in skipped:
        print(f"  {r['what']:<{width}}  skipped: the trace has no values for {', '.join(r['missing'])}")
    return 0


def _read_trace(path: str) -> dict[str, list[float]]:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(f"no such trace file: {path}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise SpecError(f"{path}:{err.lineno}:{err.colno}: the trace is not valid JSON ({err.msg})") from None
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        raise SpecError(
            f"{path}: a trace is a JSON object mapping each predicate to its values per step",
            hint='for example {"In(A)": [-1.0, 0.5], "In(C)": [-2.0, -1.5]}',
        )
    for key, values in data.items():
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            raise SpecError(f"{path}: the values of `{key}` must all be numbers")
    return data


def cmd_fspa(args) -> int:
    """Compile a spec (task ∧ knowledge base) or a formula to its FSPA, and export it."""
    from tltl_bench.automata import build_fspa, render

    _name, task, kb, _spec = _load_formula(args)
    fspa = build_fspa(task, None if args.no_kb else kb)
    machine = args.json or args.dot
    size_out = sys.stderr if machine else sys.stdout
    if machine or args.svg or args.png:
        print(fspa.summary(), file=size_out)  # the size line, on every run
    if args.json:
        json.dump(fspa.to_dict(), sys.stdout, indent=2)
        print()
    if args.dot:
        print(fspa.to_dot())
    for fmt in ("svg", "png"):
        out = getattr(args, fmt)
        if out:
            render(fspa, out, fmt=fmt)
            print(f"wrote {out}", file=size_out)
    if not machine and not args.svg and not args.png:
        print(fspa.describe())
    return 0


def cmd_check_all(args) -> int:
    """Check every spec under a folder."""
    root = Path(args.tasks)
    files = sorted(p for p in root.glob("*") if p.suffix in (".tltl", ".kb"))
    if not files:
        raise UsageError(f"no spec files (*.tltl, *.kb) under {root}")
    return cmd_check(argparse.Namespace(files=[str(f) for f in files]))
