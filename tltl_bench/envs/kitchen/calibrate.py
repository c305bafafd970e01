"""Fit the linear end-effector model of the shield to the robosuite scene: writes ``config/dynamics.json``.

The CBF shield predicts each agent's next end-effector position with the linear model of the paper's
Eq. 15, ``p_{t+1} = p_t + damping·dt·v_t + gain·a_t`` (v_t the end-effector velocity, a_t ∈ [-1, 1]³ the
linear-velocity action, dt the control period). This script drives both robots with random
piecewise-constant actions and fits ``gain`` and ``damping`` per robot by least squares, then reports the
residual. Run it after changing a controller's gains (``config/*_osc_pose.json``)::

    .venv/bin/python -m tltl_bench.envs.kitchen.calibrate --steps 400
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from tltl_bench.envs.kitchen.layout import AGENTS

OUT = Path(__file__).resolve().parent / "config" / "dynamics.json"


def fit(steps: int = 400, hold: int = 8, seed: int = 0) -> dict:
    """Fit (gain, damping) per agent from `steps` random steps; returns the dynamics config."""
    from tltl_bench.envs.kitchen.scene import KitchenScene

    scene = KitchenScene()
    scene.reset()
    dt = 1.0 / scene.control_freq
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {a: [] for a in AGENTS}
    home = scene.home
    for t in range(steps):
        if t % hold == 0:
            cmd = {}
            for a in AGENTS:
                # random directions, pulled back towards home so the arms stay in their workspace
                pull = np.clip((home[a] - scene.read()[f"{a}_pos"]) / 0.15, -1, 1)
                cmd[a] = np.r_[np.clip(rng.uniform(-1, 1, 3) + 0.6 * pull, -1, 1), np.zeros(3), -1.0]
        before = scene.read()
        scene.step(scene.action_vector(cmd))
        after = scene.read()
        for a in AGENTS:
            rows[a].append((after[f"{a}_pos"] - before[f"{a}_pos"], before[f"{a}_vel"] * dt, cmd[a][:3]))
    out = {"dt": dt, "agents": {}}
    for a in AGENTS:
        d = np.array([r[0] for r in rows[a]]).ravel()
        x = np.stack(
            [np.array([r[2] for r in rows[a]]).ravel(), np.array([r[1] for r in rows[a]]).ravel()], 1
        )
        (gain, damping), *_ = np.linalg.lstsq(x, d, rcond=None)
        resid = d - x @ np.array([gain, damping])
        plain = (d * x[:, 0]).sum() / (x[:, 0] ** 2).sum()
        out["agents"][a] = {
            "gain": round(float(gain), 5),
            "damping": round(float(damping), 4),
            "rms_error_m": round(float(np.sqrt((resid**2).mean())), 5),
            "max_error_m": round(float(np.abs(resid).max()), 5),
            "gain_without_velocity": round(float(plain), 5),
            "rms_error_without_velocity_m": round(float(np.sqrt(((d - plain * x[:, 0]) ** 2).mean())), 5),
        }
    scene.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", action="store_true", help=f"write {OUT.name}")
    args = parser.parse_args(argv)
    result = fit(args.steps, seed=args.seed)
    print(json.dumps(result, indent=2))
    if args.write:
        OUT.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
