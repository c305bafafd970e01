"""The `tltl-bench` command line.

Every command turns a user's mistake into a message with a position and a hint (exit status 2); an
unexpected failure prints one line and asks for a report (exit status 1). `--debug` shows tracebacks.
"""

from __future__ import annotations

import argparse
import os
import sys

from tltl_bench.cli.runs import (
    cmd_demo,
    cmd_demos,
    cmd_figure,
    cmd_leaderboard,
    cmd_plot,
    cmd_probe,
    cmd_run,
    cmd_safety,
    cmd_transfer,
)
from tltl_bench.cli.spec import cmd_check, cmd_check_all, cmd_fspa, cmd_robustness
from tltl_bench.cli.usage import UsageError
from tltl_bench.logic.errors import SpecError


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
        default=None,
        metavar="K",
        help="with --executor ray: CPUs (torch threads) a run, for every run (default: each method's "
        "[resources] num_cpus, 1 where it has none)",
    )
    p.add_argument(
        "--vectorize-seeds",
        action="store_true",
        help="train the seeds of each (task, method) together in this process, the networks' passes "
        "batched over the seeds; each seed's numbers are those of its separate run (PPO methods; others "
        "run one seed after another)",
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
