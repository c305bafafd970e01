"""Training speed: env only, collection (env + policy) and full PPO training, in frames per second.

Run: ``.venv/bin/python benchmarks/bench_train.py [--task cook_serve|nav2d|all] [--repeats R]
[--baseline DIR] [--threads T]``; prints a markdown table.

Each task is measured at its default configuration: the `ppo-fspa-cbf-kb` method file's budget, batch
shape and networks for the task (``baselines/ppo-fspa-cbf-kb.toml`` of the checkout being timed) and the
benchmark task's environment options (`tltl_bench.bench.tasks`: for the kitchen the path backend, both
agents, the FSPA reward and the CBF shield on). Three figures, each the median of ``--repeats`` timings
after one untimed warm-up:

* **env only**: `step_and_maybe_reset` of the TorchRL front with random actions, N environments a step;
* **collection**: one batch (``frames_per_batch``) of TorchRL's `Collector` with the method's policies
  (the observation normalisation included), as the trainer collects it;
* **full training**: the frames per second of whole training iterations of `train_ppo` (collection,
  GAE and the PPO update of every agent), the trainer's own ``fps``.

``--baseline DIR`` measures another checkout (``git worktree add /tmp/prev <rev>``) with the same code
in a subprocess, at *its* default configuration, in the same run, and prints both side by side with
their ratio. The machine's speed drifts, so only figures of one run compare.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TASKS = ("cook_serve", "nav2d")


def measure(task_name: str, repeats: int, threads: int) -> dict:
    """The three figures for one task, in the checkout on ``sys.path`` (this one or a baseline)."""
    import torch
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector

    from tltl_bench.algos.config import load_method
    from tltl_bench.algos.ppo import make_actor, train_ppo
    from tltl_bench.bench.tasks import get_task
    from tltl_bench.envs.torchrl import make_torch_env

    torch.set_num_threads(threads)
    method = load_method("ppo-fspa-cbf-kb")
    task = get_task(task_name)
    config = method.config(task_name)
    options = {**task.options, **method.env_options()}
    n = config.num_envs
    env = make_torch_env(task.env_id, num_envs=n, curriculum=config.curriculum, seed=0, **options)

    def timed(fn, frames: int) -> float:
        fn()  # warm-up: compilation, caches, the stage bank
        rates = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            rates.append(frames / (time.perf_counter() - start))
        return statistics.median(rates)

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

    iterations = repeats + 1
    config.frames = config.frames_per_batch * iterations
    history = train_ppo(task.env_id, options, config, 0).history
    train = statistics.median(h["fps"] for h in history[1:])  # the first iteration compiles and warms up
    return {
        "config": f"N={n}, batch={config.frames_per_batch:,}, hidden={'-'.join(map(str, config.hidden))}, "
        f"epochs={config.epochs}, minibatch={config.minibatch:,}",
        "env": env_rate,
        "collect": collect,
        "train": train,
    }


def _run_checkout(root: Path, task: str, repeats: int, threads: int) -> dict:
    """`measure` in a fresh process importing the checkout at `root`."""
    code = (
        f"import sys, json; sys.path.insert(0, {str(root)!r}); sys.path.insert(0, {str(ROOT / 'benchmarks')!r}); "
        f"import bench_train; print('RESULT', json.dumps(bench_train.measure({task!r}, {repeats}, {threads})))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=False)
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    raise RuntimeError(f"measuring {root} failed:\n{out.stderr[-3000:]}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", choices=(*TASKS, "all"), default="all")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--threads", type=int, default=2, help="torch threads (default 2: this machine's cores)"
    )
    parser.add_argument("--baseline", type=Path, default=None, help="another checkout, timed in the same run")
    args = parser.parse_args(argv)
    tasks = TASKS if args.task == "all" else (args.task,)
    cols = ["env only", "collection", "full training"]
    print(f"frames/s, median of {args.repeats}, {args.threads} torch threads\n")
    if args.baseline is None:
        print("| task | configuration | " + " | ".join(cols) + " |\n|---|---|---:|---:|---:|")
    else:
        print("| task | checkout | configuration | " + " | ".join(cols) + " |\n|---|---|---|---:|---:|---:|")
    for task in tasks:
        this = _run_checkout(ROOT, task, args.repeats, args.threads)
        figs = lambda r: " | ".join(f"{r[k]:,.0f}" for k in ("env", "collect", "train"))  # noqa: E731
        if args.baseline is None:
            print(f"| {task} | {this['config']} | {figs(this)} |", flush=True)
            continue
        base = _run_checkout(args.baseline.resolve(), task, args.repeats, args.threads)
        ratio = " | ".join(f"{this[k] / base[k]:.2f}×" for k in ("env", "collect", "train"))
        print(f"| {task} | this | {this['config']} | {figs(this)} |")
        print(f"| {task} | baseline | {base['config']} | {figs(base)} |")
        print(f"| {task} | ratio | | {ratio} |", flush=True)


if __name__ == "__main__":
    main()
