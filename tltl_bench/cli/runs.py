"""The commands on runs and results: ``run``, ``leaderboard``, ``figure``, ``demo``, ``demos``,
``plot``, ``probe``, ``transfer`` and ``safety``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from tltl_bench.cli.usage import UsageError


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
                  cpus_per_run=getattr(args, "cpus_per_run", None),
                  vectorize_seeds=getattr(args, "vectorize_seeds", False))  # fmt: skip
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
