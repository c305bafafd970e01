"""cook_serve-v0, path backend: env steps per second at N = 1, 256, 4096, beside the robosuite backend.

Run: ``.venv/bin/python benchmarks/bench_kitchen_path.py [--steps S] [--robosuite-steps R]``; prints a
markdown table.

Every figure is the whole `SpecCore.step` of both agents with the FSPA reward and the CBF shield on
(random actions in [−1, 1]), in env steps per second (N environments × steps / seconds); the world's
own step (the rules and the linear model, no reward, no shield) is timed beside it. The robosuite
backend (N = 1, one MuJoCo simulation) is measured in the same run, a few dozen steps. Torch runs on one
thread (the machine is shared).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tltl_bench.envs import make  # noqa: E402

SIZES = (1, 256, 4096)


def _actions(n: int, steps: int, seed: int = 0) -> list[dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    return [{a: torch.rand(n, 7, generator=g) * 2 - 1 for a in ("jaco", "baxter")} for _ in range(steps)]


def time_core(core, steps: int) -> tuple[float, float]:
    """(env steps/s of `core.step`, env steps/s of `core.world.step`) over `steps` random steps."""
    n = core.num_envs
    core.reset(seed=0)
    acts = _actions(n, min(steps, 8))
    core.step(acts[0])  # warm up (imports, first allocations)
    start = time.perf_counter()
    for i in range(steps):
        core.step(acts[i % len(acts)])
    full = n * steps / (time.perf_counter() - start)
    start = time.perf_counter()
    for i in range(steps):
        core.world.step(acts[i % len(acts)])
    world = n * steps / (time.perf_counter() - start)
    return full, world


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None, help="steps per size (default: by size)")
    parser.add_argument("--robosuite-steps", type=int, default=30)
    args = parser.parse_args(argv if argv is not None else [])
    torch.set_num_threads(1)
    rows = []
    for n in SIZES:
        steps = args.steps or {1: 100, 256: 20, 4096: 3}[n]
        core = make("cook_serve-v0", backend="path", num_envs=n, batched=True, shield=True)
        full, world = time_core(core, steps)
        rows.append((f"path, N = {n}", steps, full, world))
    core = make("cook_serve-v0", batched=True, shield=True)  # the robosuite backend
    try:
        full, world = time_core(core, args.robosuite_steps)
    finally:
        core.world.close()
    rows.append(("robosuite, N = 1", args.robosuite_steps, full, world))
    base = rows[-1][2]
    print(
        "| backend | steps | env steps/s (reward + shield) | ratio to robosuite | world step only, env steps/s |"
    )
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, steps, full, world in rows:
        print(f"| {name} | {steps} | {full:,.0f} | {full / base:.1f} | {world:,.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
