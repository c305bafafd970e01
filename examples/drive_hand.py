"""Drive one robot's hand at a point at full speed, the shield on, and print each step: where the hand
is, its lowest barriers and what the shield did.

    .venv/bin/python examples/drive_hand.py --agent jaco --to -0.33 -0.20 0.60
    .venv/bin/python examples/drive_hand.py --agent jaco --to -0.15 -0.15 0.60 --backend path

The kitchen is the methods' (orientation held, margins from the model's error); the other robot holds
still. The command is proportional to the distance left (full speed beyond 2 cm), so a point outside
the robot's safe box sends the hand into a face of it at full speed: the shield has to stop it there.
The run stops when the robot's automaton reaches its trap (a barrier crossed) or after `--steps`.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from trace_safety import barrier_table  # examples/, beside this script

from tltl_bench.envs import make
from tltl_bench.envs.kitchen.layout import AGENTS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", default="jaco", choices=AGENTS)
    parser.add_argument("--to", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"))
    parser.add_argument("--backend", default="robosuite", choices=("robosuite", "path"))
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    core = make("cook_serve-v0", backend=args.backend, stages=None, hold_orientation=True)
    compiled = core.runtimes[args.agent].compiled
    cols, names, signs = barrier_table(compiled)
    target = np.asarray(args.to)
    try:
        core.reset(seed=args.seed)
        for t in range(args.steps):
            p = core.world.get_state().eef_pos[args.agent][0].numpy()
            acts = {a: torch.tensor([[0, 0, 0, 0, 0, 0, -1.0]]) for a in AGENTS}
            command = np.clip((target - p) / 0.02, -1, 1)
            acts[args.agent] = torch.tensor([[*command, 0, 0, 0, -1.0]], dtype=torch.float32)
            _, _, term, _, info = core.step(acts)
            i = info[args.agent]
            now = core.world.get_state().eef_pos[args.agent][0].tolist()
            values = (core.world_values(args.agent)[0, cols] * signs).tolist()
            low = ", ".join(
                f"{names[k]} {v * 1000:.1f}" for v, k in sorted(zip(values, range(len(names))))[:2]
            )
            print(f"{t:3d}  hand ({', '.join(f'{x:+.4f}' for x in now)})  {low} mm  |  ‖ā‖ "
                  f"{float(i.shield_correction[0]):.2f} infeasible {bool(i.shield_fallback[0])}  "
                  f"q {int(i.fspa_state[0])}")  # fmt: skip
            if bool(term[args.agent][0]):
                print("trap" if bool(compiled.is_trap[core.q[args.agent]][0]) else "accepted")
                break
    finally:
        core.world.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
