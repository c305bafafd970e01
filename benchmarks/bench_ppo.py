"""PPO training speed on nav2d, and (``--ablations``) the four ablations trained and evaluated.

Default (`make perf`): training frames per second of `train_ppo` with the hyperparameters of
`baselines/ppo-fspa-cbf-kb.toml`, at a few numbers of environments N, with the shield on and off. Each row
is two short iterations of 32 steps per environment; the second one is timed (the first pays for
warm-up), split into collection (environment, reward, shield, policy) and update (GAE and the PPO epochs).

``--ablations``: trains each of the four ablations with its method file's budget (one seed) and
evaluates the final policy with the paper's protocol (`tltl_bench.bench.evaluate`: 30 trials of 400
steps, success iff the trajectory's TLTL robustness is > 0), printing success and wall time. This takes
the methods' whole budget four times over (minutes).
"""

from __future__ import annotations

import argparse
import time

import torch

from tltl_bench.algos import load_method, train_ppo

ABLATIONS = ("ppo-fspa", "ppo-fspa-cbf", "ppo-fspa-kb", "ppo-fspa-cbf-kb")


def speed(num_envs: tuple[int, ...] = (16, 64, 256), steps: int = 32) -> None:
    """Print the frames/s table."""
    method = load_method("ppo-fspa-cbf-kb")
    print("| N | shield | frames/iteration | collect frames/s | update s | training frames/s |")
    print("|---:|:---:|---:|---:|---:|---:|")
    for n in num_envs:
        for shield in (True, False):
            config = method.config(frames=2 * steps * n, num_envs=n, frames_per_batch=steps * n)
            history = []
            train_ppo(
                "nav2d-v0", {**method.env_options(), "shield": shield}, config, 0, on_iteration=history.append
            )
            last = history[-1]
            frames = config.frames_per_batch
            print(f"| {n} | {'on' if shield else 'off'} | {frames} | {frames / last['collect_time']:,.0f} | "
                  f"{last['update_time']:.2f} | {last['fps']:,.0f} |")  # fmt: skip


def ablations(seed: int = 0, trials: int = 30, steps: int = 400) -> None:
    """Train and evaluate the four ablations on nav2d; print one row each."""
    from tltl_bench.bench.evaluate import evaluate

    print("| method | frames | train s | training frames/s | success (eval) | violations | min CBF |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name in ABLATIONS:
        method = load_method(name)
        start = time.perf_counter()
        result = train_ppo("nav2d-v0", method.env_options(), method.config(), seed)
        train_s = time.perf_counter() - start
        ev = evaluate(result.act, "nav2d-v0", method.env_options(), trials=trials, steps=steps)["robot"]
        print(f"| {name} | {result.frames:,} | {train_s:.0f} | {result.frames / train_s:,.0f} | "
              f"{ev.success_rate:.0%} ({ev.successes}/{ev.trials}) | {ev.violations} | {ev.min_cbf:.3g} |", flush=True)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ablations", action="store_true", help="train and evaluate the four ablations")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.ablations:
        ablations(args.seed)
    else:
        speed()
    print(f"\ntorch threads: {torch.get_num_threads()}")


if __name__ == "__main__":
    main()
