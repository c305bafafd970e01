"""cook_serve-v0: env steps per second against bare robosuite, and the per-step cost of its parts.

Run: ``.venv/bin/python benchmarks/bench_kitchen.py [--steps N] [--rounds R]``; prints markdown tables.

*Bare robosuite* is the kitchen's robosuite scene itself (the same Jaco, Baxter, objects and OSC
controllers), stepped with the same random actions through ``scene.step`` and nothing else. The
environment adds the modelling rules, the state read-out, the predicates, the FSPA reward and (when on)
the CBF shield, and the PettingZoo front. Both are timed in alternating rounds in one run, so that the
ratio holds on a shared, noisy machine; each figure is the median over the rounds (5, each block of 60
steps a second or more), and ``results/perf/bench_kitchen.json`` holds them with the rounds' paired
ratios (`perf`).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tltl_bench.envs import make_parallel_env  # noqa: E402
from tltl_bench.envs.pettingzoo import single_threaded  # noqa: E402


def _actions(rng: np.random.Generator, agents) -> dict[str, np.ndarray]:
    return {a: (rng.uniform(-1, 1, 7) * 0.5).astype(np.float32) for a in agents}


def time_env(env, steps: int, seed: int, shield: bool) -> float:
    """Steps per second of the PettingZoo env over `steps` random steps (resetting when all are done)."""
    env.core.shield_on = shield
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    for _ in range(steps):
        if not env.agents:
            env.reset()
        env.step(_actions(rng, env.agents))
    return steps / (time.perf_counter() - start)


def time_bare(env, steps: int, seed: int) -> float:
    """Steps per second of the robosuite scene alone, with the same random actions."""
    scene = env.core.world.scene
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    for _ in range(steps):
        scene.step(scene.action_vector(_actions(rng, env.possible_agents)))
    return steps / (time.perf_counter() - start)


def _per_call(fn, reps: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - start) / reps


def part_costs(env, reps: int = 200) -> dict[str, float]:
    """Seconds per env step spent in each part, both agents together, at a mid-episode state."""
    core, world = env.core, env.core.world
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        env.step(_actions(rng, env.agents))
    state = world.get_state()
    act = {a: torch.as_tensor(_actions(rng, [a])[a])[None] for a in core.agents}
    values = {a: world.predicates(a, state).detach() for a in core.agents}

    def predicates():
        for a in core.agents:
            world.predicates(a, state)

    def reward():
        for a in core.agents:
            core.runtimes[a].step(core.q[a], values[a], act[a])

    lin = {}

    def linearise():
        for a in core.agents:
            lin[a] = world.linearize(a, state, act[a])

    def qp():
        for a in core.agents:
            core.runtimes[a].filter(core.q[a], act[a], values[a], *lin[a])

    def rules_and_state():
        world._build_state()

    with single_threaded():
        return {
            "predicates (s_{t+1}, both agents)": _per_call(predicates, reps),
            "FSPA reward + transition": _per_call(reward, reps),
            "CBF shield: linearise (the world's batched Jacobian)": _per_call(linearise, reps),
            "CBF shield: QP (correct the action)": _per_call(qp, reps),
            "state read-out": _per_call(rules_and_state, reps),
        }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60, help="steps per timed block")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args(argv if argv is not None else [])
    build = time.perf_counter()
    env = make_parallel_env("cook_serve-v0")
    build = time.perf_counter() - build
    bare, shielded, plain = [], [], []
    for r in range(args.rounds):
        bare.append(time_bare(env, args.steps, seed=r))
        shielded.append(time_env(env, args.steps, seed=r, shield=True))
        plain.append(time_env(env, args.steps, seed=r, shield=False))
    env.core.shield_on = True
    b, s, p = (statistics.median(x) for x in (bare, shielded, plain))
    print(f"robosuite {__import__('robosuite').__version__}, mujoco {__import__('mujoco').__version__}, "
          f"torch threads {torch.get_num_threads()} (one inside the env's step); build {build:.1f} s; "
          f"{args.rounds} rounds × {args.steps} steps, medians\n")  # fmt: skip
    print("| what | steps/s | ratio to bare robosuite |")
    print("| --- | ---: | ---: |")
    print(f"| bare robosuite (scene.step) | {b:.1f} | 1.00 |")
    print(f"| cook_serve-v0, shield on | {s:.1f} | {s / b:.2f} |")
    print(f"| cook_serve-v0, shield off | {p:.1f} | {p / b:.2f} |")
    print()
    costs = part_costs(env)
    step_ms = 1e3 / s
    print(f"| part of an env step (shield on, {step_ms:.1f} ms a step) | ms | share |")
    print("| --- | ---: | ---: |")
    for name, sec in costs.items():
        print(f"| {name} | {sec * 1e3:.2f} | {sec * 1e3 / step_ms:.0%} |")
    print(f"| robosuite step (1 / bare rate) | {1e3 / b:.2f} | {1e3 / b / step_ms:.0%} |")
    env.close()
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import perf

    figures = {
        "bare robosuite": perf.figure(bare, "steps/s"),
        "cook_serve-v0, shield on": perf.figure(shielded, "steps/s"),
        "cook_serve-v0, shield off": perf.figure(plain, "steps/s"),
        "shield on over bare": perf.figure([x / y for x, y in zip(shielded, bare)], "ratio", quoted=True),
        "shield off over bare": perf.figure([x / y for x, y in zip(plain, bare)], "ratio", quoted=True),
    }
    print(f"\nwrote {perf.write('bench_kitchen', figures, threads=torch.get_num_threads())}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
