"""FSPA build time and size for the paper's examples and for larger template-style specs.

Run: ``.venv/bin/python benchmarks/bench_fspa.py [--repeats N]``; prints a markdown table and writes
``results/perf/bench_fspa.json`` (`perf`). Build time is the median over N repeats (default 5) of the
mean time of `build_fspa` in each repeat, a repeat building the spec again for at least a second
(parsing excluded: formulas are parsed once).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
QUOTED = ("nav2d spec file, facts + rule", "21-step `then` chain")  # the README's Performance table

from tltl_bench.automata import build_fspa  # noqa: E402
from tltl_bench.automata._bdd import BACKEND  # noqa: E402
from tltl_bench.logic import ast, parse  # noqa: E402
from tltl_bench.logic.kb import KnowledgeBase  # noqa: E402
from tltl_bench.logic.spec import load_spec  # noqa: E402


@dataclass(frozen=True)
class Case:
    name: str
    task: ast.Formula
    knowledge: KnowledgeBase | None = None


def grasped(i: int) -> str:
    """The paper's Grasped template over its own predicates R_i (reached), O_i (open), C_i (closed)."""
    return f"(F (R{i} & O{i}) & F C{i} & (!C{i} U (R{i} & O{i})))"


def grasped_conjunction(k: int) -> Case:
    """k independent Grasped tasks at once (3k predicates), with the fact !(O_i & C_i) for each: the
    product of k small automata, the worst case for FSPA size."""
    task = parse(" & ".join(grasped(i) for i in range(k)))
    kb = KnowledgeBase.of(facts=[parse(f"!(O{i} & C{i})") for i in range(k)])
    return Case(f"{k} × Grasped, facts ({3 * k} predicates)", task, kb)


def cook_like() -> Case:
    """A cooking recipe in the paper's style: 14 steps chained with `then`, 16 predicates, two facts
    about the gripper and the switch, and three safety rules."""
    steps = [
        "Reached(switch) & SwitchOn",
        "Reached(sausage) & Open",
        "Closed & Holding(sausage)",
        "Reached(grill) & Open",
        "Reached(home)",
        "TimePassed",
        "Reached(sausage) & Open",
        "Closed & Holding(sausage)",
        "Reached(bun) & Open",
        "Reached(ketchup) & Open",
        "Closed & Holding(ketchup)",
        "KetchupApplied",
        "Reached(switch) & SwitchOff",
        "Reached(home)",
    ]
    task = parse("F(" + " T (".join(f"({s})" for s in steps) + ")" * (len(steps) - 1) + ")")
    kb = KnowledgeBase.of(
        facts=[parse("!(Open & Closed)"), parse("!(SwitchOn & SwitchOff)")],
        rules=[parse("InSafeBox"), parse("AwayFromGrill"), parse("!(Holding(sausage) & Holding(ketchup))")],
    )
    return Case("cook-like recipe, facts + rules", task, kb)


def cases() -> list[Case]:
    nav = load_spec(ROOT / "tasks" / "nav2d.tltl", require_task=True)
    chain = "F(" + " T (".join(f"a{i}" for i in range(21)) + ")" * 20 + ")"
    return [
        Case("nav2d (Fig. 7 formula)", parse("(F A | F B) & F C & (!C U (A | B)) & G !D")),
        Case("nav2d spec file, facts + rule", nav.task, nav.knowledge),
        Case("21-step `then` chain", parse(chain)),
        cook_like(),
        grasped_conjunction(4),
        grasped_conjunction(5),
        grasped_conjunction(6),
    ]


def measure(case: Case, repeats: int) -> dict:
    from perf import rate

    fspa = build_fspa(case.task, case.knowledge)
    times = [1.0 / rate(lambda: (build_fspa(case.task, case.knowledge), 1)[1]) for _ in range(repeats)]
    return {
        "spec": case.name,
        "predicates": len(fspa.predicates),
        "states": len(fspa.states),
        "edges": len(fspa.edges),
        "trap": "yes" if fspa.trap else "no",
        "median_ms": 1000 * statistics.median(times),
        "samples_ms": [1000 * t for t in times],
        "repeats": repeats,
    }


def table(rows: list[dict]) -> str:
    head = (
        "| spec | predicates | states | edges | trap | build time (median) |\n|---|---:|---:|---:|:-:|---:|"
    )
    body = [
        f"| {r['spec']} | {r['predicates']} | {r['states']} | {r['edges']} | {r['trap']} | "
        f"{r['median_ms']:.1f} ms |"
        for r in rows
    ]
    return "\n".join([head, *body])


def main(argv: list[str] | None = None) -> int:
    """Print the FSPA benchmark table (markdown)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="repeats per spec (the median is reported)")
    parser.add_argument(
        "--out", type=Path, default=None, help="the JSON record (default results/perf/bench_fspa.json)"
    )
    args = parser.parse_args(argv)
    import perf

    build_fspa(parse("F a"))  # warm up imports and the BDD library outside the timings
    rows = [measure(c, args.repeats) for c in cases()]
    print(f"FSPA build ({BACKEND} BDDs, Python {platform.python_version()}, {platform.machine()}):\n")
    print(table(rows))
    figures = {
        r["spec"]: perf.figure(
            r["samples_ms"], "ms", quoted=r["spec"] in QUOTED, states=r["states"], edges=r["edges"]
        )
        for r in rows
    }
    path = perf.write("bench_fspa", figures, threads=1, out=args.out)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
