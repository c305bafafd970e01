"""Reward and shield cost per environment-step on nav2d, at N = 1, 64 and 4096 environments.

Rows: the FSPA transition + Eq. 11 reward (`CompiledFSPA`), the barrier linearisation (autograd), the CBF
shield with its QPs (the batched solver, piqp below `piqp_below`), and a whole `SpecCore.step`
(world, reward, shield, bookkeeping). Random positions over the arena, random actions, so that a share
of the environments need a correction. Times are medians of 5 repeats, each of at least a second, in µs
per environment-step; ``results/perf/bench_shield.json`` holds them with their spread (`perf`).
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's package
sys.path.insert(0, str(Path(__file__).resolve().parent))
import perf

from tltl_bench.envs import make
from tltl_bench.util.autograd import linearize_by_autograd

FIGURES: dict[str, dict] = {}


def _time(fn, repeat: int, name: str, n: int) -> float:
    """Seconds per call: the median of `repeat` repeats of at least a second; records µs per env-step."""
    fn()  # warm-up
    samples = [1.0 / perf.rate(lambda: (fn(), 1)[1]) for _ in range(repeat)]
    FIGURES[f"N={n}/{name}"] = perf.figure([1e6 * x / n for x in samples], "µs")
    return statistics.median(samples)


def main() -> None:
    torch.manual_seed(0)
    print("| N | reward + transition | linearise | shield QP | whole env step | share corrected |")
    print("|---:|---:|---:|---:|---:|---:|")
    for n in (1, 64, 4096):
        core = make("nav2d-v0", num_envs=n)
        core.reset(seed=0)
        world = core.world
        rt = core.runtimes["robot"]
        world.pos = (torch.rand(n, 2) * 2 - 1) * 0.95
        action = torch.rand(n, 2) * 2 - 1
        state = world.get_state()
        values = world.predicates("robot", state)
        q = rt.compiled.initial(n)

        def lin(world=world, state=state, action=action):
            return linearize_by_autograd(
                lambda s: world.predicates("robot", s),
                lambda s, u: world.predict("robot", s, u),
                state,
                action,
            )

        def reward(rt=rt, q=q, values=values, action=action):
            return rt.compiled.advance(q, values, action)

        vp, jac = lin()

        def shield(rt=rt, q=q, action=action, values=values, vp=vp, jac=jac):
            return rt.filter(q, action, values, vp, jac)

        def env_step(core=core, action=action):
            core.step({"robot": action})
            core.reset(seed=1)

        repeat = 5
        t_reward = _time(reward, repeat, "reward + transition", n)
        t_lin = _time(lin, repeat, "linearise", n)
        t_shield = _time(shield, repeat, "shield QP", n)
        corrected = float(shield().intervened.float().mean())
        t_env = _time(env_step, repeat, "whole env step", n)
        per = 1e6 / n
        print(f"| {n} | {t_reward * per:.2f} µs | {t_lin * per:.2f} µs | {t_shield * per:.2f} µs | "
              f"{t_env * per:.2f} µs | {corrected:.0%} |")  # fmt: skip
    print(f"\ntorch threads: {torch.get_num_threads()}")
    print(f"wrote {perf.write('bench_shield', FIGURES, threads=torch.get_num_threads())}")


if __name__ == "__main__":
    main()
