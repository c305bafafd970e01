"""The PettingZoo front at N = 1: steps per second with its fast step and through the batched core.

Run: ``.venv/bin/python benchmarks/bench_fronts.py [--steps N] [--rounds R]``; prints a markdown table.

Each environment is made twice, one front with `FastStep` (``fast=None``, the default: where the core
allows it) and one with ``fast=False``, which steps the batched core as every earlier release's front
did. Both take the same pre-drawn random actions (an agent whose episode ended is given none; an ended
episode is reset, as a client's loop does) in alternating rounds (ABAB…), so that the ratio holds on a
shared, noisy machine; each figure is the median over the rounds, and ``results/perf/bench_fronts.json``
holds them with the rounds' paired ratios (`perf`) and, for a fast front, the share of its steps it
left to the batched core (the kitchen's release-guard steps). The robosuite kitchen's front
(its fast step too, MuJoCo stepping its world) is timed against bare robosuite by `bench_kitchen.py`.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's package
sys.path.insert(0, str(Path(__file__).resolve().parent))
import perf

from tltl_bench.envs import make
from tltl_bench.envs.pettingzoo import SpecParallelEnv

CASES = {
    "nav2d-v0, shield on": ("nav2d-v0", {"shield": True}),
    "nav2d-v0, shield off": ("nav2d-v0", {"shield": False}),
    "cook_serve-v0 path, shield on": ("cook_serve-v0", {"backend": "path"}),
}
QUOTED = ("nav2d-v0, shield on", "cook_serve-v0 path, shield on")


def steps_per_second(env: SpecParallelEnv, actions: list[dict], seed: int) -> float:
    """Steps per second of `env` over `actions` (resetting where every agent is done)."""
    env.reset(seed=seed)
    start = time.perf_counter()
    for act in actions:
        if not env.agents:
            env.reset()
        env.step({a: act[a] for a in env.agents})
    return len(actions) / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="steps per timed block (nav2d)")
    parser.add_argument("--kitchen-steps", type=int, default=1000, help="steps per timed block (kitchen)")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args(argv if argv is not None else [])
    figures: dict[str, dict] = {}
    print(f"torch threads {torch.get_num_threads()}; {args.rounds} alternating rounds, medians\n")
    print("| environment | fast step | steps/s | batched core | steps/s | speed-up |")
    print("| --- | --- | ---: | --- | ---: | ---: |")
    for name, (env_id, options) in CASES.items():
        fast = SpecParallelEnv(make(env_id, **options))
        core = SpecParallelEnv(make(env_id, **options), fast=False)
        rng = np.random.default_rng(0)
        steps = args.kitchen_steps if env_id.startswith("cook") else args.steps
        actions = [
            {
                a: rng.uniform(-1, 1, fast.action_space(a).shape).astype(np.float32)
                for a in fast.possible_agents
            }
            for _ in range(steps)
        ]
        steps_per_second(fast, actions[:50], seed=99)  # warm-up: compiled kernels, caches
        steps_per_second(core, actions[:50], seed=99)
        a_runs, b_runs = [], []
        left = fast._fast.delegated if fast.fast else 0
        for r in range(args.rounds):
            a_runs.append(steps_per_second(fast, actions, seed=r))
            b_runs.append(steps_per_second(core, actions, seed=r))
        ratios = [x / y for x, y in zip(a_runs, b_runs)]
        # the share of the fast front's steps it left to the batched core (`FastStep.step`)
        share = (fast._fast.delegated - left) / (steps * args.rounds) if fast.fast else None
        a, b, s = statistics.median(a_runs), statistics.median(b_runs), statistics.median(ratios)
        print(
            f"| {name} | {'yes' if fast.fast else 'no (not supported)'} | {a:,.0f} | | {b:,.0f} | {s:.2f}× |"
        )
        extra = {} if share is None else {"left_to_the_core": round(share, 4)}
        figures[f"{name}: front"] = perf.figure(
            a_runs, "steps/s", quoted=name in QUOTED, fast=fast.fast, **extra
        )
        figures[f"{name}: batched core"] = perf.figure(b_runs, "steps/s")
        figures[f"{name}: speed-up"] = perf.figure(ratios, "ratio")
        fast.close(), core.close()
    print(f"\nwrote {perf.write('bench_fronts', figures, threads=torch.get_num_threads())}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
