"""Training speed: env only, collection (env + policy) and full PPO training, in frames per second.

Run: ``.venv/bin/python benchmarks/bench_train.py [--task cook_serve|nav2d|all] [--repeats R]
[--rounds K] [--baseline DIR | --baseline-set KEY=VALUE ... | --seeds S ... [--iterations I]]
[--threads T] [--device D] [--out FILE]``; prints a markdown table and writes ``results/perf/bench_train.json``
(with ``--seeds``: ``bench_train_seeds.json``; `perf`).

Each task is measured at its default configuration: the `ppo-fspa-cbf-kb` method file's budget, batch
shape and networks for the task (``baselines/ppo-fspa-cbf-kb.toml`` of the checkout being timed) and the
benchmark task's environment options (`tltl_bench.bench.tasks`: for the kitchen the path backend, both
agents, the FSPA reward and the CBF shield on). Three figures, each the median of its repeats (``--repeats``
in each of ``--rounds`` fresh processes, after one untimed warm-up; each env-only and collection repeat
runs for at least a second, each training repeat is one iteration of about a second):

* **env only**: `step_and_maybe_reset` of the TorchRL front with random actions, N environments a step;
* **collection**: one batch (``frames_per_batch``) of TorchRL's `Collector` with the method's policies
  (the observation normalisation included), as the trainer collects it;
* **full training**: the frames per second of whole training iterations of `train_ppo` (collection,
  GAE and the PPO update of every agent), the trainer's own ``fps``.

``--seeds S [S ...]`` measures instead the speed-up of training S seeds together in one process
(`tltl_bench.algos.ppo_seeds.train_ppo_seeds`, ``tltl-bench run --vectorize-seeds``) over the same S
seeds trained one after another by `train_ppo` (as ``tltl-bench run`` trains them): each side trains
``--iterations`` iterations a seed at the task's default configuration, setup included, in a fresh
process per round after an untimed warm-up run; the two sides alternate, and each round's ratio of the
sides' frames per second is one sample (written to ``results/perf/bench_train_seeds.json``).

``--baseline DIR`` measures another checkout (``git worktree add /tmp/prev <rev>``) with the same code
in a subprocess, at *its* default configuration, the two in alternation (this, baseline, this, ...: one
process each per round), and prints both side by side with the median and the range of the rounds'
paired ratios (this round's median over the baseline's). ``--baseline-set KEY=VALUE`` (repeatable) makes
the baseline this checkout with those values of the method's configuration for the task instead
(``--baseline-set epochs=2 --baseline-set minibatch=8192``: a lever, timed against the default in the
same way). The machine's speed drifts, so only figures of one run compare.

``--device cuda`` measures on a GPU: the environments, the policies and the updates run there (the
method's ``device``, `tltl_bench.algos.ppo.PPOConfig`), the baseline too; the card's name goes into the
record's notes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TASKS = ("cook_serve", "nav2d")
FIGURES = {"env": "env only", "collect": "collection", "train": "full training"}


def measure(task_name: str, repeats: int, threads: int, overrides: dict | None = None) -> dict:
    """The three figures for one task, in the checkout on ``sys.path`` (this one or a baseline), with
    `overrides` of the method's configuration for the task."""
    import torch

    from tltl_bench.algos.config import load_method
    from tltl_bench.bench.tasks import get_task

    torch.set_num_threads(threads)
    method = load_method("ppo-fspa-cbf-kb")
    task = get_task(task_name)
    config = method.config(task_name)
    for key, value in (overrides or {}).items():
        if not hasattr(config, key):
            raise SystemExit(f"--baseline-set: the configuration has no {key!r}")
        setattr(config, key, value)
    options = {**task.options, **method.env_options()}
    device = getattr(config, "device", "cpu")
    if device != "cpu":
        from tltl_bench.envs.core import on_device

        with on_device(device):
            return _measured(task, config, options, repeats, device)
    return _measured(task, config, options, repeats, device)


def _measured(task, config, options: dict, repeats: int, device: str) -> dict:
    """`measure`'s figures, in the device's context."""
    import torch
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector

    from tltl_bench.algos.ppo import make_actor, train_ppo
    from tltl_bench.envs.torchrl import make_torch_env

    n = config.num_envs
    placed = {"device": device} if device != "cpu" else {}
    env = make_torch_env(task.env_id, num_envs=n, curriculum=config.curriculum, seed=0, **placed, **options)

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from perf import rate

    def done() -> None:  # what was queued on the device is finished before the clock is read
        if device != "cpu":
            torch.cuda.synchronize(device)

    def timed(fn, frames: int) -> list[float]:
        fn()  # warm-up: compilation, caches, the stage bank
        return [rate(lambda: (fn(), done(), frames)[2]) for _ in range(repeats)]

    steps = max(1, min(32, config.frames_per_batch // n))
    state = {"td": env.reset()}

    def env_only() -> None:
        td = state["td"]
        for _ in range(steps):
            td = env.step_and_maybe_reset(env.rand_action(td))[1]
        state["td"] = td

    policy = TensorDictSequential(*[make_actor(env, a, config) for a in env.agents])
    collector = Collector(env, policy, frames_per_batch=config.frames_per_batch, total_frames=-1)
    batches = iter(collector)
    collect = timed(lambda: next(batches), config.frames_per_batch)
    collector.shutdown()
    env_rate = timed(env_only, steps * n)

    config.frames = config.frames_per_batch * (repeats + 1)
    history = train_ppo(task.env_id, options, config, 0).history
    train = [h["fps"] for h in history[1:]]  # the first iteration compiles and warms up
    return {
        "config": f"N={n}, batch={config.frames_per_batch:,}, hidden={'-'.join(map(str, config.hidden))}, "
        f"epochs={config.epochs}, minibatch={config.minibatch:,}",
        "env": env_rate,
        "collect": collect,
        "train": train,
    }


def measure_seeds(task_name: str, seeds: int, iterations: int, threads: int, together: bool) -> float:
    """Frames per second of training `seeds` seeds `iterations` iterations each at the task's default
    configuration: together (`train_ppo_seeds`) or one after another (`train_ppo`), setup included,
    after one untimed warm-up iteration (compilation, caches)."""
    import time

    import torch

    from tltl_bench.algos.config import load_method
    from tltl_bench.algos.ppo import train_ppo
    from tltl_bench.algos.ppo_seeds import train_ppo_seeds
    from tltl_bench.bench.tasks import get_task

    torch.set_num_threads(threads)
    method = load_method("ppo-fspa-cbf-kb")
    task = get_task(task_name)
    config = method.config(task_name)
    options = {**task.options, **method.env_options()}
    config.frames = config.frames_per_batch
    train_ppo(task.env_id, options, config, 100)  # warm-up
    config.frames = config.frames_per_batch * iterations
    start = time.perf_counter()
    if together:
        train_ppo_seeds(task.env_id, options, config, range(seeds))
    else:
        for seed in range(seeds):
            train_ppo(task.env_id, options, config, seed)
    return seeds * config.frames / (time.perf_counter() - start)


def _seeds_in_process(task: str, seeds: int, iterations: int, threads: int, together: bool) -> float:
    """`measure_seeds` in a fresh process."""
    call = f"bench_train.measure_seeds({task!r}, {seeds}, {iterations}, {threads}, {together})"
    return _in_fresh_process(ROOT, call, f"{seeds} seeds of {task}")


def main_seeds(tasks, counts: list[int], iterations: int, rounds: int, threads: int, out) -> None:
    """The ``--seeds`` table: per task and seed count, both sides' frames/s and the paired speed-up."""
    import perf

    print(f"training frames/s of S seeds, {iterations} iterations a seed, median over {rounds} rounds "
          f"(the two sides in alternation), {threads} torch threads\n")  # fmt: skip
    print("| task | seeds | one after another | together | speed-up |\n|---|---:|---:|---:|---:|")
    figures: dict[str, dict] = {}
    for task in tasks:
        for count in counts:
            apart, together = [], []
            for _ in range(rounds):
                apart.append(_seeds_in_process(task, count, iterations, threads, False))
                together.append(_seeds_in_process(task, count, iterations, threads, True))
            ratio = perf.figure([t / a for t, a in zip(together, apart)], "ratio", quoted=True,
                                config=f"{count} seeds, {iterations} iterations a seed")  # fmt: skip
            figures[f"{task}/seeds{count}/speedup"] = ratio
            print(f"| {task} | {count} | {statistics.median(apart):,.0f} | {statistics.median(together):,.0f} | "
                  f"{ratio['median']:.2f}× (rounds {ratio['min']:.2f}–{ratio['max']:.2f}) |", flush=True)  # fmt: skip
    path = perf.write("bench_train_seeds", figures, threads, out=out)
    print(f"\nwrote {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")


def _run_checkout(root: Path, task: str, repeats: int, threads: int, overrides: dict | None = None) -> dict:
    """`measure` in a fresh process importing the checkout at `root`."""
    return _in_fresh_process(
        root, f"bench_train.measure({task!r}, {repeats}, {threads}, {overrides!r})", str(root)
    )


def _in_fresh_process(root: Path, call: str, what: str):
    """The value of `call` (an expression on the module ``bench_train``, JSON-serialisable) computed in a
    fresh Python process that imports the checkout at `root`."""
    code = (
        f"import sys, json; sys.path.insert(0, {str(root)!r}); sys.path.insert(0, {str(ROOT / 'benchmarks')!r}); "
        f"import bench_train; print('RESULT', json.dumps({call}))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=False)
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    raise RuntimeError(f"measuring {what} failed:\n{out.stderr[-3000:]}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", choices=(*TASKS, "all"), default="all")
    parser.add_argument("--repeats", type=int, default=1, help="repeats of each figure per round")
    parser.add_argument("--rounds", type=int, default=5, help="fresh processes per checkout, in alternation")
    parser.add_argument(
        "--threads", type=int, default=2, help="torch threads (default 2: this machine's cores)"
    )
    parser.add_argument("--baseline", type=Path, default=None, help="another checkout, timed in the same run")
    parser.add_argument("--baseline-set", action="append", default=[], metavar="KEY=VALUE",
                        help="the baseline is this checkout with KEY=VALUE in the task's configuration")  # fmt: skip
    parser.add_argument(
        "--out", type=Path, default=None, help="the JSON record (default results/perf/bench_train.json)"
    )
    parser.add_argument("--device", default="cpu", help="where to train (cuda: a GPU; the baseline too)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, metavar="S",
                        help="time S seeds trained together against one after another (3 5: both)")  # fmt: skip
    parser.add_argument("--iterations", type=int, default=4, help="with --seeds: iterations a seed")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import perf

    if args.seeds:
        if args.baseline is not None or args.baseline_set:
            parser.error("--seeds times two ways of training this checkout; leave out --baseline")
        main_seeds(TASKS if args.task == "all" else (args.task,), args.seeds, args.iterations, args.rounds,
                   args.threads, args.out)  # fmt: skip
        return

    overrides = {}
    for item in args.baseline_set:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--baseline-set takes KEY=VALUE, got {item!r}")
        overrides[key.strip()] = json.loads(value)
    if overrides and args.baseline is not None:
        parser.error("--baseline-set times this checkout against itself; leave out --baseline")
    if overrides:
        args.baseline = ROOT

    placed = {"device": args.device} if args.device != "cpu" else {}
    card = ""
    if placed:
        import torch

        card = torch.cuda.get_device_name(torch.device(args.device))
        print(f"device: {args.device} ({card})")
    tasks = TASKS if args.task == "all" else (args.task,)
    print(f"frames/s: median over {args.rounds} rounds × {args.repeats} repeats, {args.threads} torch threads"
          + (", this checkout and the baseline in alternation" if args.baseline else "") + "\n")  # fmt: skip
    cols = " | ".join(FIGURES.values())
    if args.baseline is None:
        print(f"| task | configuration | {cols} |\n|---|---|---:|---:|---:|")
    else:
        print(f"| task | checkout | configuration | {cols} |\n|---|---|---|---:|---:|---:|")
    figures: dict[str, dict] = {}
    for task in tasks:
        sides = {"this": [], "baseline": []}
        for _ in range(args.rounds):
            sides["this"].append(_run_checkout(ROOT, task, args.repeats, args.threads, placed or None))
            if args.baseline is not None:
                sides["baseline"].append(_run_checkout(args.baseline.resolve(), task, args.repeats, args.threads,
                                                       {**placed, **overrides} or None))  # fmt: skip
        for side, runs in sides.items():
            if not runs:
                continue
            for key in FIGURES:
                samples = [x for r in runs for x in r[key]]
                figures[f"{task}/{side}/{key}"] = perf.figure(
                    samples, "frames/s", quoted=side == "this" or key == "train", config=runs[0]["config"]
                )
        if sides["baseline"]:
            for key in FIGURES:
                paired = [statistics.median(t[key]) / statistics.median(b[key])
                          for t, b in zip(sides["this"], sides["baseline"])]  # fmt: skip
                figures[f"{task}/ratio/{key}"] = perf.figure(paired, "ratio", quoted=key == "train")

        def figs(side: str, task: str = task) -> str:
            return " | ".join(f"{figures[f'{task}/{side}/{k}']['median']:,.0f}" for k in FIGURES)

        config = sides["this"][0]["config"]
        if args.baseline is None:
            print(f"| {task} | {config} | {figs('this')} |", flush=True)
            continue
        ratio = " | ".join(
            f"{figures[f'{task}/ratio/{k}']['median']:.2f}× "
            f"(rounds {figures[f'{task}/ratio/{k}']['min']:.2f}–{figures[f'{task}/ratio/{k}']['max']:.2f})"
            for k in FIGURES
        )
        print(f"| {task} | this | {config} | {figs('this')} |")
        print(f"| {task} | baseline | {sides['baseline'][0]['config']} | {figs('baseline')} |")
        print(f"| {task} | ratio | | {ratio} |", flush=True)
    notes = f"baseline: {args.baseline}" if args.baseline else ""
    if overrides:
        notes = "baseline: this checkout with " + ", ".join(f"{k}={v}" for k, v in overrides.items())
    if card:
        notes = "; ".join(x for x in (f"device: {args.device} ({card})", notes) if x)
    path = perf.write("bench_train", figures, args.threads, notes=notes, out=args.out)
    print(f"\nwrote {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")


if __name__ == "__main__":
    main()
