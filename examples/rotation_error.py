"""How much of the kitchen model's one-step error under random motion comes from the rotation commands.

The shield's end-effector model predicts the position from the linear-velocity action alone. This
drives both robosuite robots with uniform random actions, once as they are and once with the three
rotation actions zeroed, the shield off, and prints the one-step position error of the model per robot
(rms, 99th percentile and largest, mm):

    .venv/bin/python examples/rotation_error.py --steps 300
"""

from __future__ import annotations

import argparse

import torch

from tltl_bench.envs import make


def errors(rotation: bool, steps: int, seed: int) -> dict[str, torch.Tensor]:
    core = make("cook_serve-v0", backend="robosuite", num_envs=1, horizon=400, shield=False)
    core.reset(seed=seed)
    generator = torch.Generator().manual_seed(seed)
    out: dict[str, list[float]] = {a: [] for a in core.agents}
    try:
        for t in range(steps):
            acts = {a: torch.rand(1, 7, generator=generator) * 2 - 1 for a in core.agents}
            if not rotation:
                for a in acts:
                    acts[a][:, 3:6] = 0
            state = core.world.get_state()
            predicted = {a: core.world.predict(a, state, acts[a]).eef_pos[a] for a in core.agents}
            _obs, _r, term, trunc, _info = core.step(acts)
            reached = core.world.get_state()
            for a in core.agents:
                out[a].append(float((predicted[a] - reached.eef_pos[a]).norm()))
            if any(bool(term[a] | trunc[a]) for a in core.agents):
                core.reset(seed=seed + t + 1)
    finally:
        core.world.close()
    return {a: torch.tensor(v) for a, v in out.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| rotation actions | robot | rms (mm) | p99 (mm) | max (mm) |\n|---|---|---:|---:|---:|")
    for rotation in (False, True):
        for a, e in errors(rotation, args.steps, args.seed).items():
            mm = [float(x) * 1000 for x in (e.pow(2).mean().sqrt(), e.quantile(0.99), e.max())]
            print(f"| {'random' if rotation else 'zero'} | {a} | {mm[0]:.1f} | {mm[1]:.1f} | {mm[2]:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
