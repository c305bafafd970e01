"""Where a robot's hand can go in the robosuite kitchen with its orientation held, and where its joints
near their limits: a grid over its safe box, one line per (x, y), one column per height.

    .venv/bin/python examples/reach_map.py --agent jaco
    .venv/bin/python examples/reach_map.py --agent baxter --steps 80 --near 0.15

Each point is driven to from the robot's home (the shield off, a proportional command, `--steps`
steps) and read: ``ok`` where the hand ends within `--tol` mm of it, else ``miss`` and by how far;
then the joints within `--near` rad of a limit (``j2s7s300_joint_6:0.04``: Jaco's joint 6, 0.04 rad from it). With the
orientation held (as every kitchen method runs) a joint at its limit leaves the hand where the
operational-space controller cannot move it as the shield's linear model says.
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np
import torch

from tltl_bench.envs import make
from tltl_bench.envs.kitchen.layout import AGENTS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", default="jaco", choices=AGENTS)
    parser.add_argument("--points", type=int, nargs=3, default=(5, 6, 3), metavar=("NX", "NY", "NZ"))
    parser.add_argument("--steps", type=int, default=60, help="steps to drive to each point")
    parser.add_argument("--tol", type=float, default=10.0, help="mm: a point is reached within this")
    parser.add_argument("--near", type=float, default=0.25, help="rad: report joints this near a limit")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    core = make("cook_serve-v0", stages=None, hold_orientation=True, shield=False)
    w = core.world
    m, d = w.scene.sim.model._model, w.scene.sim.data._data
    robot = w.scene.robots[AGENTS.index(args.agent)]
    names = [n for n in robot.robot_joints if "_left_" not in n]  # Baxter's idle left arm is not the agent's
    joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
    idle = torch.tensor([[0, 0, 0, 0, 0, 0, -1.0]])
    box = w.layout.safe_box[args.agent]
    inset = 0.02  # the grid stays 2 cm inside the box's faces
    axes = [np.linspace(lo + inset, hi - inset, n) for lo, hi, n in zip(box.lo, box.hi, args.points)]
    try:
        for x in axes[0]:
            for y in axes[1]:
                cells = []
                for z in axes[2]:
                    core.reset(seed=0)
                    target = np.array([x, y, z])
                    for _ in range(args.steps):
                        p = w.get_state().eef_pos[args.agent][0].numpy()
                        acts = dict.fromkeys(AGENTS, idle)
                        cmd = np.clip((target - p) / 0.02, -1, 1)
                        acts[args.agent] = torch.tensor([[*cmd, 0, 0, 0, -1.0]], dtype=torch.float32)
                        core.step(acts)
                    miss = float(np.linalg.norm(w.get_state().eef_pos[args.agent][0].numpy() - target)) * 1000
                    near = []
                    for name, j in zip(names, joints):
                        if m.jnt_limited[j]:
                            q, (lo, hi) = float(d.qpos[m.jnt_qposadr[j]]), m.jnt_range[j]
                            if min(q - lo, hi - q) < args.near:
                                near.append(f"{name.split('_', 1)[1]}:{min(q - lo, hi - q):.2f}")
                    reach = "ok" if miss < args.tol else f"miss {miss:.0f} mm"
                    cells.append(f"z {z:.2f} {reach} {' '.join(near)}".rstrip())
                print(f"x {x:+.2f} y {y:+.2f} | " + " | ".join(cells), flush=True)
    finally:
        w.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
