"""cook_serve-v0, path backend: env steps per second at N = 1, 256, 4096, beside the robosuite backend.

Run: ``.venv/bin/python benchmarks/bench_kitchen_path.py [--steps S] [--warmup W] [--robosuite-steps R]
[--baseline DIR [--pairs K]] [--threads T]``; prints markdown tables. ``--baseline`` times another
checkout (``git worktree add /tmp/prev <rev>``) with the same loop, size by size, in the same run;
``--pairs K`` instead alternates K timings of both at one size (``--pairs-size``, default 4096) and
prints their spread.

Every figure is the whole `SpecCore.step` of both agents with the FSPA reward and the CBF shield on
(random actions in [−1, 1]), in env steps per second (N environments × steps / seconds), timed after
`WARMUP` random steps from reset: by then the end effectors have wandered to the edges of their safe
boxes and the shield corrects a share of the actions (printed beside each figure) close to what it does
over an episode. The world's own step (the rules and the linear model, no reward, no shield) is timed
beside it. The robosuite backend (N = 1, one MuJoCo simulation) is measured in the same run, a few dozen
steps. Torch runs on one thread (the machine is shared; ``--threads T`` for more), and so do the
compiled loops of the FSPA step and the QP solver, which take as many threads as torch.

A second table splits a step at N = 4096 into its parts (the same calls `SpecCore.step` makes, timed one
by one, both agents summed): the world's step, the predicates at s_{t+1}, the reward and FSPA step, the
shield's linearisation (`world.linearize`: the kitchen defers the values at the predicted state and
their Jacobian, so their cost shows in the QP part, which reads only the barriers' columns and the
corrected rows) and the shield's QP (selecting barriers, the feasibility test of a_rl, one solve for
both agents' rows that need it). Each part is the median over the steps of its wall-clock time;
"other" is the rest of the median `SpecCore.step` (observations, bookkeeping). ``--breakdown-only``
prints just that table.

``--record`` instead writes ``results/perf/bench_kitchen_path.json`` (`perf`): for each N and for the
robosuite backend, in this checkout, 5 repeats of at least a second each of whole steps after the
warm-up.

``--device cuda [--sizes N ...]`` times the path backend on a GPU (the tensor route,
`tltl_bench.util.compiled.route`), by default at N = 4096, 16,384 and 65,536: whole steps after the
warm-up, 5 repeats of at least a second each (the device finishes its queue before the clock is read),
and writes ``results/perf/bench_kitchen_path_<card>.json`` with the card's name.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
make = None  # `tltl_bench.envs.make` of the checkout being timed (see `_load`)


def _load(root: Path) -> None:
    """Import the library from the checkout at `root` (this one, or a `--baseline`)."""
    global make
    sys.path.insert(0, str(root))
    from tltl_bench.envs import make as make_env

    make = make_env


SIZES = (1, 256, 4096)
WARMUP = 100
"""Random steps before timing: half the 200-step horizon. By then the end effectors have wandered
to the edges of the workspace and the shield corrects a share of the actions close to what it does
over a whole episode; at reset it corrects almost none, so timing the first steps flatters it."""


def _actions(n: int, steps: int, seed: int = 0) -> list[dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    return [{a: torch.rand(n, 7, generator=g) * 2 - 1 for a in ("jaco", "baxter")} for _ in range(steps)]


def warm_up(core, steps: int, acts) -> None:
    """Reset, then `steps` random steps: the end effectors wander off their homes and towards the
    edges of the workspace, where the shield has QPs to solve (at the start it has almost none)."""
    core.reset(seed=0)
    for i in range(max(steps, 1)):
        core.step(acts[i % len(acts)])


def time_core(core, steps: int, warm: int) -> tuple[float, float, float]:
    """(env steps/s of `core.step`, env steps/s of `core.world.step`, share of the agents' steps that
    the shield corrected) over `steps` random steps after `warm` of them."""
    n = core.num_envs
    acts = _actions(n, 8)
    warm_up(core, warm, acts)
    corrected = 0.0
    start = time.perf_counter()
    for i in range(steps):
        _, _, _, _, info = core.step(acts[i % len(acts)])
        corrected += sum(float(v.shield_intervened.float().mean()) for v in info.values())
    full = n * steps / (time.perf_counter() - start)
    start = time.perf_counter()
    for i in range(steps):
        core.world.step(acts[i % len(acts)])
    world = n * steps / (time.perf_counter() - start)
    return full, world, corrected / (steps * len(core.agents))


PARTS = ("world step", "predicates", "reward + FSPA step", "shield linearisation", "shield QP")


def breakdown(core, steps: int, warm: int) -> dict[str, float]:
    """Seconds per step of each part of `SpecCore.step` (both agents): the median over `steps` random
    steps of each part's wall-clock time (with more than one thread, CPU time would miss the other
    threads' share). The machine is shared: the median keeps most of a neighbour's load out, which
    totals cannot."""
    from tltl_bench.rl.joint import correct_jointly

    n, world = core.num_envs, core.world
    acts = _actions(n, 9, seed=1)
    warm_up(core, warm, acts)
    whole = []
    for i in range(steps):
        start = time.perf_counter()
        core.step(acts[i % (len(acts) - 1)])
        whole.append(time.perf_counter() - start)
    times = {k: [0.0] * steps for k in PARTS}

    def timed(i, part, fn, *args):
        start = time.perf_counter()
        out = fn(*args)
        times[part][i] += time.perf_counter() - start
        return out

    for i in range(steps):
        state = world.get_state()
        executed = {}
        calls, cross = timed(i, "shield linearisation", core.shield_calls, state, acts[i % (len(acts) - 1)])
        results = timed(i, "shield QP", correct_jointly, calls, cross)  # both agents' QPs in one solve
        for a, res in zip(core.agents, results):
            low = torch.as_tensor(world.action_low[a], dtype=res.action.dtype)
            high = torch.as_tensor(world.action_high[a], dtype=res.action.dtype)
            executed[a] = torch.clamp(res.action, low, high)
        timed(i, "world step", world.step, executed)
        new_state = world.get_state()
        for a in core.agents:
            values = timed(i, "predicates", world.predicates, a, new_state)
            out = timed(i, "reward + FSPA step", core.runtimes[a].step, core.q[a], values, executed[a])
            core.q[a], core.values[a] = out.q_next, values
    per_step = {k: statistics.median(v) for k, v in times.items()}
    per_step["whole step"] = statistics.median(whole)
    per_step["other"] = max(per_step["whole step"] - sum(per_step[k] for k in PARTS), 0.0)
    per_step["whole step"] = per_step.pop("whole step")
    return per_step


def print_breakdown(n: int, parts: dict[str, float]) -> None:
    whole = parts["whole step"]
    print(f"\nParts of one step at N = {n} (both agents):\n")
    print("| part | ms per step | share | env steps/s if it were all |")
    print("| --- | ---: | ---: | ---: |")
    for name, sec in parts.items():
        rate = f"{n / sec:,.0f}" if sec > 0 else "—"
        print(f"| {name} | {sec * 1e3:.2f} | {sec / whole:.0%} | {rate} |")


def _in_process(root: Path, n: int, steps: int, warm: int, threads: int) -> float:
    """env steps/s of the checkout at `root` (`time_core`), timed in a fresh process."""
    cmd = [sys.executable, __file__, "--root", str(root.resolve()), "--threads", str(threads),
           "--worker", str(n), str(steps), str(warm)]  # fmt: skip
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])[0]


def print_pairs(n: int, baseline: Path, pairs: int, steps: int, warm: int, threads: int) -> None:
    """Alternate `pairs` timings of this checkout and `baseline` at N = n (this one first, each in a
    fresh process) and print the spread of each and of the paired ratios: on a shared machine whose
    speed drifts, one pair is a sample, not a figure."""
    mine, theirs = [], []
    for _ in range(pairs):
        mine.append(_in_process(ROOT, n, steps, warm, threads))
        theirs.append(_in_process(baseline, n, steps, warm, threads))
    ratios = [a / b for a, b in zip(mine, theirs)]
    print(f"N = {n}, {pairs} alternating pairs of {steps} steps after {warm}, {threads} torch thread(s):\n")
    print("| | min | median | max |")
    print("| --- | ---: | ---: | ---: |")
    for name, v in (("this checkout, env steps/s", mine), (f"{baseline}, env steps/s", theirs)):
        print(f"| {name} | {min(v):,.0f} | {statistics.median(v):,.0f} | {max(v):,.0f} |")
    print(f"| paired ratio | {min(ratios):.2f} | {statistics.median(ratios):.2f} | {max(ratios):.2f} |")


def record(warm: int, threads: int, repeats: int = 5) -> None:
    """Env steps/s at each N and of the robosuite backend, `repeats` repeats of at least a second each
    after `warm` random steps, into results/perf/ (`perf`)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import perf

    def stepping(core) -> list[float]:
        torch.set_num_threads(threads)  # building a world may leave torch's count as it found it
        acts, i = _actions(core.num_envs, 8), [0]
        warm_up(core, warm if core.world.__class__.__name__ == "PathKitchenWorld" else 1, acts)

        def step() -> int:
            core.step(acts[i[0] % len(acts)])
            i[0] += 1
            return core.num_envs

        return [perf.rate(step) for _ in range(repeats)]

    figures = {}
    for n in SIZES:
        core = make("cook_serve-v0", backend="path", num_envs=n, shield=True)
        figures[f"path, N = {n}"] = perf.figure(stepping(core), "env steps/s", quoted=True)
        del core
    core = make("cook_serve-v0", shield=True)  # the robosuite backend
    try:
        figures["robosuite, N = 1"] = perf.figure(stepping(core), "env steps/s")
    finally:
        core.world.close()
    for name, fig in figures.items():
        print(f"{name}: {fig['median']:,.0f} env steps/s ({fig['min']:,.0f}–{fig['max']:,.0f})")
    print(f"wrote {perf.write('bench_kitchen_path', figures, threads=threads)}")


DEVICE_SIZES = (4096, 16_384, 65_536)


def device_record(device: str, sizes, warm: int, threads: int, repeats: int = 5) -> None:
    """Env steps/s of the path backend on `device` at each N in `sizes` (`record`'s figures, on a GPU),
    into ``results/perf/bench_kitchen_path_<card>.json``."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import perf

    card = torch.cuda.get_device_name(torch.device(device))
    print(f"device: {device} ({card}), after {warm} random steps\n")
    print("| N | env steps/s (reward + shield) | repeats |\n| ---: | ---: | ---: |")
    figures = {}
    for n in sizes:
        core = make("cook_serve-v0", backend="path", num_envs=n, shield=True, device=device)
        with torch.device(device):
            acts = [{a: t.to(device) for a, t in act.items()} for act in _actions(n, 8)]
        warm_up(core, warm, acts)
        i = [0]

        def steps(k: int = 10, core=core, acts=acts, i=i, n=n) -> int:
            for _ in range(k):
                core.step(acts[i[0] % len(acts)])
                i[0] += 1
            torch.cuda.synchronize(device)  # the queue is done before the clock is read
            return k * n

        samples = [perf.rate(steps) for _ in range(repeats)]
        figures[f"path, N = {n}"] = perf.figure(samples, "env steps/s", quoted=True)
        print(f"| {n:,} | {statistics.median(samples):,.0f} | {repeats} |", flush=True)
        del core
    slug = "".join(c if c.isalnum() else "_" for c in card).strip("_").lower()
    path = perf.write(f"bench_kitchen_path_{slug}", figures, threads, notes=f"device: {device} ({card})")
    print(f"\nwrote {path}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None, help="steps per size (default: by size)")
    parser.add_argument("--warmup", type=int, default=WARMUP, help="random steps before timing")
    parser.add_argument("--robosuite-steps", type=int, default=30)
    parser.add_argument("--breakdown-steps", type=int, default=5, help="steps of the N = 4096 breakdown")
    parser.add_argument("--breakdown-only", action="store_true", help="print only the breakdown table")
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        help="another checkout (e.g. `git worktree add /tmp/prev <rev>`) timed by the same loop, size by "
        "size in the same run",
    )
    parser.add_argument(
        "--pairs",
        type=int,
        default=0,
        help="with --baseline: only time one size (--pairs-size), alternating K times this checkout and the "
        "baseline, each in a fresh process, and print the spread of both and of their ratio (the machine's "
        "speed drifts)",
    )
    parser.add_argument("--pairs-size", type=int, default=SIZES[-1], help="N of --pairs (default 4096)")
    parser.add_argument(
        "--worker", nargs=3, type=int, metavar=("N", "STEPS", "WARMUP"), help=argparse.SUPPRESS
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads, which the compiled loops follow (default 1: the machine is shared)",
    )
    parser.add_argument("--root", type=Path, default=ROOT, help=argparse.SUPPRESS)
    parser.add_argument("--record", action="store_true", help="write results/perf/bench_kitchen_path.json")
    parser.add_argument("--device", default="cpu", help="cuda: time the path backend on a GPU (see above)")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="with --device: the N to time")
    args = parser.parse_args(argv if argv is not None else [])
    torch.set_num_threads(args.threads)
    _load(args.root)
    if args.device != "cpu":
        device_record(args.device, args.sizes or DEVICE_SIZES, args.warmup, args.threads)
        return 0
    if args.worker:  # one timing in this process, for a --baseline run: print it as JSON
        n, steps, warm = args.worker
        core = make("cook_serve-v0", backend="path", num_envs=n, shield=True)
        print(json.dumps(time_core(core, steps, warm)))
        return 0
    if args.record:
        record(args.warmup, args.threads)
        return 0
    big = SIZES[-1]
    if args.pairs:
        if args.baseline is None:
            parser.error("--pairs needs --baseline")
        steps = args.steps or {1: 100, 256: 20}.get(args.pairs_size, 20)
        print_pairs(args.pairs_size, args.baseline, args.pairs, steps, args.warmup, args.threads)
        return 0
    if args.breakdown_only:
        core = make("cook_serve-v0", backend="path", num_envs=big, shield=True)
        print_breakdown(big, breakdown(core, args.breakdown_steps, args.warmup))
        return 0
    rows, baseline = [], {}
    for n in SIZES:
        steps = args.steps or {1: 100, 256: 20, 4096: 10}[n]
        core = make("cook_serve-v0", backend="path", num_envs=n, shield=True)
        rows.append((f"path, N = {n}", steps, *time_core(core, steps, args.warmup)))
        del core
        if args.baseline is not None:
            baseline[n] = _in_process(args.baseline, n, steps, args.warmup, args.threads)
    core = make("cook_serve-v0", shield=True)  # the robosuite backend
    try:
        rows.append(("robosuite, N = 1", args.robosuite_steps, *time_core(core, args.robosuite_steps, 1)))
    finally:
        core.world.close()
    base = rows[-1][2]
    print(f"After {args.warmup} random steps (the robosuite backend: 1), {args.threads} torch thread(s):\n")
    print(
        "| backend | steps | env steps/s (reward + shield) | ratio to robosuite | world step only, env steps/s "
        "| agent steps corrected by the shield |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, steps, full, world, corrected in rows:
        print(f"| {name} | {steps} | {full:,.0f} | {full / base:.1f} | {world:,.0f} | {corrected:.0%} |")
    if baseline:
        print(f"\nThe same loop on {args.baseline}, in the same run:\n")
        print("| backend | env steps/s, this checkout | env steps/s, baseline | ratio |")
        print("| --- | ---: | ---: | ---: |")
        for (name, _, full, _, _), n in zip(rows, SIZES):
            print(f"| {name} | {full:,.0f} | {baseline[n]:,.0f} | {full / baseline[n]:.1f} |")
    core = make("cook_serve-v0", backend="path", num_envs=big, shield=True)
    print_breakdown(big, breakdown(core, args.breakdown_steps, args.warmup))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
