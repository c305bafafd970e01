"""The `tltl-bench` command line.

Every command turns a user's mistake into a message with a position and a hint (exit status 2); an
unexpected failure prints one line and asks for a report (exit status 1). `--debug` shows tracebacks.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from tltl_bench.logic.errors import SpecError


class UsageError(Exception):
    """A command was called wrongly; the message says how to call it."""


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


def cmd_run(args) -> int:
    """Train and evaluate tasks × methods × seeds, resumably, writing one JSON record per run."""
    import torch

    from tltl_bench.bench.runner import get_suite, run_suite

    torch.set_num_threads(args.threads)
    try:
        suite = get_suite(args.suite)
        run_suite(suite, args.runs, tasks=args.task, methods=args.method, seeds=args.seed, frames=args.frames,
                  eval_workers=args.eval_workers, evals=args.eval, again=args.again,
                  keep_stale=getattr(args, "keep_stale", False), executor=getattr(args, "executor", "local"),
                  address=getattr(args, "address", None), max_parallel=getattr(args, "max_parallel", None),
                  cpus_per_run=getattr(args, "cpus_per_run", 1))  # fmt: skip
    except KeyError as err:
        raise UsageError(err.args[0]) from None
    except RuntimeError as err:
        from tltl_bench.bench.ray_executor import SuiteFailed

        if isinstance(err, SuiteFailed):
            print(str(err), file=sys.stderr)
            return 1
        if "needs Ray" in str(err):
            raise UsageError(str(err)) from None
        raise
    if not args.no_leaderboard:
        return cmd_leaderboard(argparse.Namespace(runs=args.runs, out=args.out, quiet=False, strict=False))
    return 0


def cmd_leaderboard(args) -> int:
    """Build results/leaderboard.{md,csv} and the comparison figures from the run records."""
    from tltl_bench.bench.leaderboard import write_leaderboard

    runs = args.runs if isinstance(args.runs, list) else [args.runs or "runs"]
    try:
        safety = getattr(args, "safety", None)
        if safety and not Path(safety).is_file():
            raise UsageError(f"no safety file at {safety} (`tltl-bench safety` makes one)")
        rows = write_leaderboard(runs, args.out, strict=getattr(args, "strict", False), safety=safety)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if not rows:
        print(
            f"no finished runs under {', '.join(map(str, runs))}: `tltl-bench run --suite quick` makes some"
        )
        return 0
    if not args.quiet:
        print((Path(args.out) / "leaderboard.md").read_text())
    print(f"wrote {Path(args.out) / 'leaderboard.md'}, leaderboard.csv, success.png, min_cbf.png")
    return 0


def cmd_bench(args) -> int:
    """The main job: check every spec, then run the `quick` and `quick-kitchen` suites and print the leaderboard."""
    status = cmd_check_all(args)
    if status:
        return status
    names = [name for name in args.suite.split(",") if name]
    for i, name in enumerate(names):
        last = i == len(names) - 1
        # `tltl-bench run`'s own arguments, defaults and all, as the command line would give them
        argv = ["run", "--suite", name, "--runs", args.runs, "--out", args.out]
        argv += ["--threads", str(args.threads)] + ([] if last else ["--no-leaderboard"])
        status = cmd_run(build_parser().parse_args(argv))
        if status:
            return status
    return 0


def cmd_figure(args) -> int:
    """Draw one of the project's figures from fresh runs."""
    import torch

    from tltl_bench.bench.figures import nav2d_shield_figure

    torch.set_num_threads(1)  # small tensors: one thread is fastest
    summary = nav2d_shield_figure(args.out, episodes=args.episodes, steps=args.steps, seed=args.seed)
    print(f"wrote {args.out}")
    for k, v in summary.items():
        print(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
    return 0


def cmd_demo(args) -> int:
    """Run the FSPA-derived scripted expert and print per-agent success counts."""
    import torch

    from tltl_bench.bench.expert_episodes import run_expert

    torch.set_num_threads(1)
    if args.env != "cook_serve-v0":
        raise UsageError(f"the scripted expert knows cook_serve-v0 only, not {args.env!r}")
    try:
        r = run_expert(args.env, episodes=args.episodes, backend=args.backend, seed=args.seed,
                       noise=args.noise, video_path=args.video, horizon=args.horizon,
                       shield=not args.no_shield, verbose=args.verbose)  # fmt: skip
    except (KeyError, TypeError, ValueError) as err:
        raise UsageError(str(err)) from None
    n = r["episodes"]
    for a, k in r["successes"].items():
        print(f"{a}: {k}/{n} successes (trajectory robustness > 0), {r['accepted'][a]} accepted, "
              f"{r['traps'][a]} reached a trap")  # fmt: skip
    both = sum(all(r["robustness"][a][i] > 0 for a in r["robustness"]) for i in range(n))
    print(f"both tasks: {both}/{n}")
    if args.video:
        print(f"wrote {args.video}")
    return 0


def cmd_demos(args) -> int:
    """Record successful scripted-expert demonstrations and save them as a dataset."""
    import shlex

    import torch

    from tltl_bench.algos.demos import EXPERTS, record_demos

    torch.set_num_threads(1)
    if args.env not in EXPERTS:
        from tltl_bench.logic.errors import closest

        guess = closest(args.env, list(EXPERTS))
        hint = f" Did you mean {guess!r}?" if guess else ""
        raise UsageError(
            f"no scripted expert for {args.env!r}; environments with one: {', '.join(EXPERTS)}.{hint}"
        )
    if args.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
    out = args.out or f"demos/{args.env}"
    options = {}
    if args.horizon is not None:
        options["horizon"] = args.horizon
    if args.no_kb:
        options["knowledge"] = False
    command = "tltl-bench " + " ".join(shlex.quote(a) for a in (args.argv or []))
    from tltl_bench.bench.records import commit, fingerprint, read_json, write_json_atomic

    made_at, code = commit(), fingerprint("")  # the code as the recording starts, as a record's parts have it
    try:
        demos = record_demos(args.env, args.episodes, backend=args.backend, noise=args.noise, seed=args.seed,
                             path=out, max_tries=args.max_tries, command=command, **options)  # fmt: skip
    except (KeyError, TypeError, ValueError) as err:
        raise UsageError(str(err.args[0] if isinstance(err, KeyError) else err)) from None
    meta = demos.meta
    stamped = read_json(Path(out) / "meta.json")
    stamped.update({"commit": made_at, "code": {k: v for k, v in code.items() if k != "method"}})
    write_json_atomic(Path(out) / "meta.json", stamped)  # the data's sha256 is unchanged
    for a, m in meta["agents"].items():
        print(f"{a}: kept {m['kept']}/{m['tried']} episodes (trajectory robustness > 0), "
              f"{m['transitions']} transitions")  # fmt: skip
    if not meta["complete"]:
        print(f"warning: stopped after {meta['max_tries']} episodes (--max-tries) before every agent had "
              f"{args.episodes}", file=sys.stderr)  # fmt: skip
    print(f"wrote {out} ({meta['seconds']:.1f} s)")
    return 0 if meta["complete"] else 3


def cmd_plot(args) -> int:
    """Draw a figure from a run record: ``probe`` (the FSPA-state probing heat map, paper Fig. 5)."""

    from tltl_bench.bench.figures import probe_heatmap

    path = Path(args.record)
    if path.is_dir():
        path = path / "record.json"
    if not path.is_file():
        raise UsageError(f"no run record at {args.record} (give a record.json or its run folder)")
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise UsageError(f"{path} is not a JSON run record: {err}") from None
    out = args.out or f"probe_{record.get('task')}_{record.get('method')}_seed{record.get('seed')}.png"
    if not probe_heatmap(record, out):
        raise UsageError(f"{path} has no probes (a method with a [probe] table records them)")
    print(f"wrote {out}")
    return 0


def _saved_run(run_dir) -> tuple[dict, Path]:
    """A run folder's record and the path of its checkpoint, checked to belong together: the checkpoint's
    last iteration (its frames and training wall time) is the record's last curve point. A checkpoint of
    another run, or of the same run at another point (copied over, or trained on after the record was
    written), is refused rather than measured under the record's name."""
    import torch

    from tltl_bench.bench.records import read_json

    run = Path(run_dir)
    rec_path, ckpt = run / "record.json", run / "checkpoint.pt"
    if not rec_path.is_file() or not ckpt.is_file():
        raise UsageError(f"{run} is not a run folder with record.json and checkpoint.pt")
    record = read_json(rec_path)
    saved = torch.load(ckpt, weights_only=False, map_location="cpu")
    curves = record.get("curves") or []
    if curves and "frames" in saved:
        last = curves[-1]
        if (saved["frames"], saved.get("wall_time")) != (last.get("frames"), last.get("wall_time")):
            raise UsageError(
                f"{ckpt} is not the checkpoint {rec_path} was written from: it holds "
                f"{saved['frames']:,} frames after {saved.get('wall_time') or 0:.1f} s of training, the "
                f"record's training ended at {last.get('frames') or 0:,} frames after "
                f"{last.get('wall_time') or 0:.1f} s (copy the checkpoint from the folder the run was made in)"
            )
    return record, ckpt


def cmd_probe(args) -> int:
    """Probe a saved policy FSPA state by FSPA state; write the probe and its heat map."""
    import torch

    from tltl_bench.algos.config import load_policy
    from tltl_bench.bench.figures import probe_heatmap
    from tltl_bench.bench.probe import probe
    from tltl_bench.bench.records import write_json_atomic

    torch.set_num_threads(1)
    run = Path(args.run)
    record, ckpt = _saved_run(run)
    result = load_policy(ckpt, record["config"]["algorithm"], record["config"]["hyperparameters"])
    rows = probe(result.act, result.env_id, result.env_options, trials=args.trials, seed=args.seed)
    point = {"iteration": len(result.history), "frames": result.frames, "wall_time": result.wall_time,
             "agents": rows}  # fmt: skip
    out = {"task": record.get("task"), "method": record.get("method"), "seed": record.get("seed"),
           "probes": [point], "command": "tltl-bench " + " ".join(args.argv)}  # fmt: skip
    write_json_atomic(run / "probe_saved.json", out)
    for agent, agent_rows in rows.items():
        for r in agent_rows:
            steps = "-" if r["steps"] is None else f"{r['steps']:.0f}"
            still = "" if r["still"] is None else f", still {r['still']:.0%}"
            print(f"{agent} q{r['state']}: leaves {r['success']:.0%}, steps {steps}{still}  ({r['guard']})")
    png = args.out or str(run / "probe_saved.png")
    probe_heatmap(out, png)
    print(f"wrote {run / 'probe_saved.json'} and {png}")
    return 0


def cmd_transfer(args) -> int:
    """The scripted expert in both kitchen backends from matched initial conditions."""
    from tltl_bench.bench.transfer import main as transfer_main

    if args.env != "cook_serve-v0":
        raise UsageError(f"the transfer check runs on cook_serve-v0 (two backends), got {args.env!r}")
    if args.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
    argv = ["--episodes", str(args.episodes), "--seed", str(args.seed), "--steps", str(args.steps)]
    argv += ["--out", args.out] if args.out else []
    argv += ["--run", args.run] if args.run else []
    if args.run:
        _saved_run(args.run)
    from tltl_bench.bench.records import commit, fingerprint, read_json, versions, write_json_atomic

    made_at, code = commit(), fingerprint("")  # the code as the check starts, as a record's parts have it
    status = transfer_main(argv)
    if args.out and status == 0:  # the report names the code that made it, as the run records do
        report = read_json(args.out)
        report.update({"command": "tltl-bench transfer " + " ".join([args.env, *argv]), "commit": made_at,
                       "code": {k: v for k, v in code.items() if k != "method"}, "versions": versions(),
                       "made": time.strftime("%Y-%m-%dT%H:%M:%S%z")})  # fmt: skip
        write_json_atomic(args.out, report)
    return status


def cmd_safety(args) -> int:
    """The shield's safety figures in the kitchen (`tltl_bench.bench.safety`)."""
    from tltl_bench.bench import safety

    if args.episodes is not None and args.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
    record, ckpt = _saved_run(args.run) if args.run else (None, None)
    if "policy" in (args.scenario or []) and not args.run:
        raise UsageError("--scenario policy needs --run RUN_DIR (a saved run)")
    scenarios = args.scenario or (["policy"] if args.run else None)
    if scenarios is None:  # the default plan, on the backends asked for
        base = [entry for entry in safety.PLAN if not args.backend or entry[1] in args.backend]
    else:  # 30 episodes of each scenario asked for, on each backend asked for (default robosuite)
        base = [
            (s, b, 30, 1, 300 if s == "stress" else 800)
            for s in scenarios
            for b in args.backend or ["robosuite"]
        ]
    plan = [(s, b, args.episodes or e, args.num_envs or n, args.steps or t) for s, b, e, n, t in base]
    policy, options = None, None
    if args.run:
        from tltl_bench.algos.config import load_policy

        policy = load_policy(ckpt, record["config"]["algorithm"],
                             record["config"]["hyperparameters"]).act  # fmt: skip
        options = safety.run_options(record, {entry[1] for entry in plan})  # the policy's observation
    data = safety.run_plan(plan, args.out, command="tltl-bench " + " ".join(args.argv), noise=args.noise,
                           seed=args.seed, policy=policy, run=args.run, env_options=options)  # fmt: skip
    print(f"\n{safety.format_table(data)}\n\nwrote {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tltl-bench",
        description="A benchmark for formally specified, safe, multi-agent reinforcement learning.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("check", help="check spec files: predicates, FSPA sizes, feasibility")
    p.add_argument("files", nargs="+", metavar="FILE")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("robustness", help="robustness of a spec or formula against a trace")
    p.add_argument("file", nargs="?", metavar="FILE")
    p.add_argument("--formula", metavar="TEXT", help="a formula instead of a spec file")
    p.add_argument("--trace", required=True, metavar="TRACE.json",
                   help='{"predicate instance": [values per step], ...}')  # fmt: skip
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_robustness)

    p = sub.add_parser("fspa", help="compile to a finite-state predicate automaton and export it")
    p.add_argument("file", nargs="?", metavar="FILE")
    p.add_argument("--formula", metavar="TEXT", help="a formula instead of a spec file")
    p.add_argument("--no-kb", action="store_true", help="leave the knowledge base out")
    p.add_argument("--json", action="store_true", help="print the automaton as JSON")
    p.add_argument("--dot", action="store_true", help="print Graphviz dot")
    p.add_argument("--svg", metavar="PATH", help="render to SVG (needs Graphviz)")
    p.add_argument("--png", metavar="PATH", help="render to PNG (needs Graphviz)")
    p.set_defaults(func=cmd_fspa)

    p = sub.add_parser("figure", help="draw a figure from fresh runs (nav2d-shield: paper Fig. 7)")
    p.add_argument("name", choices=["nav2d-shield"])
    p.add_argument("--out", default="results/nav2d_shield.png")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_figure)

    p = sub.add_parser("run", help="train and evaluate a suite of tasks × methods × seeds (resumable)")
    p.add_argument("--suite", default="quick", help="a suite in baselines/suites.toml (default: quick)")
    p.add_argument("--task", action="append", help="only this task (repeatable)")
    p.add_argument("--method", action="append", help="only this method (repeatable)")
    p.add_argument("--seed", action="append", type=int, help="only this seed (repeatable)")
    p.add_argument("--frames", type=int, help="override every method's training budget")
    p.add_argument("--runs", default="runs", help="where records and checkpoints go (default: runs)")
    p.add_argument("--out", default="results", help="where the leaderboard goes (default: results)")
    p.add_argument(
        "--threads",
        type=int,
        default=2,
        help="torch threads (default 2: the large batches of the default methods gain from both cores)",
    )
    p.add_argument(
        "--eval-workers",
        type=int,
        default=os.cpu_count() or 1,
        metavar="K",
        help="processes for the evaluations that run one world at a time, robosuite's (default: one per "
        "core; the results do not depend on it)",
    )
    p.add_argument(
        "--eval",
        action="append",
        metavar="LABEL",
        help="make only this evaluation now (repeatable; e.g. path): the same command without it makes "
        "the others later, from the checkpoint",
    )
    p.add_argument(
        "--again",
        action="store_true",
        help="make finished runs' evaluations (those of --eval, or all) again from their checkpoints, with "
        "the code as it is now (each evaluation records the commit that made it)",
    )
    p.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: the runs one after another in this process (default); ray: each run a Ray task, on a "
        "local Ray instance or the cluster at --address (needs the ray extra)",
    )
    p.add_argument("--address", default=None, help="with --executor ray: a running Ray cluster to join")
    p.add_argument(
        "--max-parallel", type=int, default=None, metavar="K", help="with --executor ray: runs at once"
    )
    p.add_argument(
        "--cpus-per-run",
        type=int,
        default=1,
        metavar="K",
        help="with --executor ray: CPUs (torch threads) a run",
    )
    p.add_argument(
        "--keep-stale",
        action="store_true",
        help="keep records made by other code than the checkout's (a changed package, task or method "
        "file) instead of making them again; the leaderboard marks them",
    )
    p.add_argument("--no-leaderboard", action="store_true", help="do not rebuild the leaderboard")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("leaderboard", help="build leaderboard tables and figures from run records")
    p.add_argument("--runs", action="append", metavar="DIR",
                   help="a runs directory (repeatable: one table from all of them; default: runs)")  # fmt: skip
    p.add_argument("--out", default="results")
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--strict",
        action="store_true",
        help="leave out records made by other code than the checkout's (listed under the table)",
    )
    p.add_argument("--safety", metavar="FILE.json",
                   help="the safety file of the shield's checks (default: safety.json in --out)")  # fmt: skip
    p.set_defaults(func=cmd_leaderboard, runs=None)

    p = sub.add_parser(
        "bench",
        help="the main job: check every spec, run the quick suites (nav2d and a short kitchen run), print the leaderboard",
    )
    p.add_argument("--tasks", default="tasks", help="folder of spec files (default: tasks)")
    p.add_argument("--suite", default="quick,quick-kitchen", help="suites to run, comma-separated")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--runs", default="runs", help="records and checkpoints (default: runs)")
    p.add_argument(
        "--out", default="runs", help="leaderboard (default: runs; results/ holds the committed one)"
    )
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("demo", help="run the scripted expert (cook_serve-v0); print success counts")
    p.add_argument("env", metavar="ENV", help="cook_serve-v0")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--backend", default=None, help="robosuite (default) or path")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=0.0, help="std of noise on the linear velocity action")
    p.add_argument("--horizon", type=int, default=800)
    p.add_argument("--no-shield", action="store_true", help="turn the CBF shield off")
    p.add_argument("--video", metavar="OUT.gif", help="write a GIF of the first episode")
    p.add_argument("--verbose", action="store_true", help="print each episode's result")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("demos", help="record successful scripted-expert demonstrations as a dataset")
    p.add_argument("env", metavar="ENV_ID", help="nav2d-v0 or cook_serve-v0")
    p.add_argument("--episodes", type=int, default=200, help="successful episodes per agent (default 200)")
    p.add_argument("--backend", default=None, help="cook_serve-v0: path (default) or robosuite")
    p.add_argument("--noise", type=float, default=0.0, help="std of Gaussian noise on the expert's actions")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=int, default=None, help="episode length (default: the expert's)")
    p.add_argument("--no-kb", action="store_true", help="leave the knowledge base out of the automaton")
    p.add_argument(
        "--max-tries", type=int, default=None, help="most episodes to run (default 10 x --episodes)"
    )
    p.add_argument("--out", default=None, metavar="DIR", help="dataset directory (default demos/ENV_ID)")
    p.set_defaults(func=cmd_demos)

    p = sub.add_parser("plot", help="draw a figure from a run record (probe: the FSPA-state heat map)")
    p.add_argument("kind", choices=["probe"])
    p.add_argument("record", metavar="RECORD", help="a run's record.json or its folder")
    p.add_argument("--out", metavar="OUT.png")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("probe", help="probe a saved policy in every FSPA state (paper Fig. 5)")
    p.add_argument("run", metavar="RUN_DIR", help="a run folder (record.json + checkpoint.pt)")
    p.add_argument("--trials", type=int, default=30)
    p.add_argument("--seed", type=int, default=30_000)
    p.add_argument("--out", metavar="OUT.png")
    p.set_defaults(func=cmd_probe)

    p = sub.add_parser("transfer", help="the expert in the robosuite and the path kitchen, matched episodes")
    p.add_argument("env", metavar="ENV", help="cook_serve-v0")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=20_000, help="first episode's seed (then +1, +2, ...)")
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--out", metavar="FILE.json", help="write the full report (every FSPA-state sequence)")
    p.add_argument("--run", metavar="RUN_DIR", help="a saved run: its policy instead of the expert")
    p.set_defaults(func=cmd_transfer)

    p = sub.add_parser(
        "safety", help="the shield's safety figures in the kitchen (trap transitions, barriers, QP)"
    )
    p.add_argument("--scenario", action="append", choices=("expert", "stress", "random", "policy"),
                   help="expert (with --noise), stress (the robots driven at each other), random, policy "
                   "(--run); repeatable; default: the full plan (30 robosuite episodes of expert and stress, "
                   "the same in the path kitchen, about 11.5 M random path steps)")  # fmt: skip
    p.add_argument("--backend", action="append", choices=("robosuite", "path"), help="repeatable")
    p.add_argument("--episodes", type=int, default=None, help="episodes per scenario (default: the plan's)")
    p.add_argument("--num-envs", type=int, default=None, help="kitchens at once (default: the plan's)")
    p.add_argument("--steps", type=int, default=None, help="steps per episode at most (default: the plan's)")
    p.add_argument("--noise", type=float, default=0.3, help="the expert's action noise (standard deviation)")
    p.add_argument("--seed", type=int, default=40_000, help="first episode's seed (then +1, +2, ...)")
    p.add_argument("--run", metavar="RUN_DIR", help="a saved run: its policy (the policy scenario)")
    p.add_argument("--out", default="results/safety.json", metavar="FILE.json",
                   help="the safety file; entries made by this code at the same size are kept")  # fmt: skip
    p.set_defaults(func=cmd_safety)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return args.func(args)
    except SpecError as err:
        print(err.render(), file=sys.stderr)
        return 2
    except UsageError as err:
        print(f"tltl-bench {args.command}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `tltl-bench fspa --json | head`
        return 0
    except Exception as err:
        if args.debug:
            raise
        if getattr(err, "user_error", False):  # e.g. `CheckpointMismatch`: the message says what to do
            print(f"tltl-bench {args.command}: {err}", file=sys.stderr)
            return 2
        print(
            f"tltl-bench {args.command}: internal error: {type(err).__name__}: {err}\n"
            "(run again with --debug for the traceback, and please report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
