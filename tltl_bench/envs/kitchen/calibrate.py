"""Fit the linear end-effector model of the shield to the robosuite scene: writes ``config/dynamics.json``.

The CBF shield predicts each agent's next end-effector position with the linear model of the paper's
Eq. 15, ``p_{t+1} = p_t + damping·dt·v_t + gain·a_t`` (v_t the end-effector velocity, a_t ∈ [-1, 1]³ the
linear-velocity action, dt the control period), per axis: robosuite's OSC is not isotropic (at steady speed, over the tasks' workspace, Jaco moves 20 %
further per unit action along y than along x and 34 % further along z; Baxter 7 % and 9 %). This script drives
both robots with random piecewise-constant actions, pulled towards targets drawn over the part of the
workspace the tasks use, and fits ``gain`` and ``damping`` per robot and axis by least squares, then
reports the residual; and the same for the velocity at the end of the step, ``v'·dt = vel_damping·v·dt +
vel_gain·a`` (the shield's look-ahead, `layout.Dynamics.ahead`). Run it after changing a controller's gains (``config/*_osc_pose.json``)::

    .venv/bin/python -m tltl_bench.envs.kitchen.calibrate --write

``--forearm`` instead prints each robot's forearm, the segment ``Apart`` keeps apart (`Layout.forearm`):
its wrist from its grip site at the reset pose, and in the grip site's frame over random motion (on the
site's approach axis, in every pose). ``--reach`` prints where Jaco's outstretched arm still follows its
commands low over the counter: the radius of ``InReach`` about its shoulder (`Layout.reach`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from tltl_bench.envs.kitchen.layout import AGENTS

OUT = Path(__file__).resolve().parent / "config" / "dynamics.json"

REACH = np.array([0.15, 0.2, 0.12])
"""Half-widths (m) of the box about each home that the pull targets are drawn from."""


HOLDS = (1, 2, 4, 8)
"""How many steps an action is held, drawn per action: from one step (a new action every step, as the
shield's corrections can be) to eight (steady motion)."""


def fit(steps: int = 4000, holds: tuple[int, ...] = HOLDS, seed: int = 0, retarget: int = 64) -> dict:
    """Fit (gain, damping) per agent and axis from `steps` random steps; returns the dynamics config.

    Each arm gets a random action plus a pull towards its current target, a point drawn every
    `retarget` steps in `REACH` about its home (the target's z never below home's less 12 cm, above the
    counter), held for a number of steps drawn from `holds`. Holding each action for several steps
    alone fits the model of steady motion, which under-predicts how fast an arm turns back when the
    action reverses from one step to the next (the shield's corrections near a barrier); a fit of
    that kind let the shield's corrections and the arm's response fall into a two-step oscillation,
    each correction braking harder than the last."""
    from tltl_bench.envs.kitchen.scene import KitchenScene

    scene = KitchenScene()
    scene.reset()
    dt = 1.0 / scene.control_freq
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {a: [] for a in AGENTS}
    home = scene.home
    target = dict(home)
    left = 0
    for t in range(steps):
        if t % retarget == 0:
            target = {a: home[a] + rng.uniform(-1, 1, 3) * REACH for a in AGENTS}
        if left == 0:
            left = int(rng.choice(holds))
            cmd = {}
            for a in AGENTS:
                # random directions, pulled towards the target so the arms sweep their workspace
                pull = np.clip((target[a] - scene.read()[f"{a}_pos"]) / 0.15, -1, 1)
                cmd[a] = np.r_[np.clip(rng.uniform(-1, 1, 3) + 0.6 * pull, -1, 1), np.zeros(3), -1.0]
        left -= 1
        before = scene.read()
        scene.step(scene.action_vector(cmd))
        after = scene.read()
        for a in AGENTS:
            rows[a].append((after[f"{a}_pos"] - before[f"{a}_pos"], before[f"{a}_vel"] * dt, cmd[a][:3],
                            after[f"{a}_vel"] * dt))  # fmt: skip
    out = {"dt": dt, "agents": {}}
    for a in AGENTS:
        d = np.array([r[0] for r in rows[a]])  # (T, 3) displacements
        v = np.array([r[1] for r in rows[a]])  # (T, 3) velocity·dt before the step
        u = np.array([r[2] for r in rows[a]])  # (T, 3) actions
        w = np.array([r[3] for r in rows[a]])  # (T, 3) velocity·dt after the step
        fits, vel_fits = [], []
        for k in range(3):
            x = np.stack([u[:, k], v[:, k]], 1)
            (gain, damping), *_ = np.linalg.lstsq(x, d[:, k], rcond=None)
            fits.append((gain, damping, d[:, k] - x @ np.array([gain, damping])))
            (vel_gain, vel_damping), *_ = np.linalg.lstsq(x, w[:, k], rcond=None)
            vel_fits.append((vel_gain, vel_damping, w[:, k] - x @ np.array([vel_gain, vel_damping])))
        # the one-step error of the whole model, as a distance (what the shield's margin must absorb)
        err = np.linalg.norm(np.stack([f[2] for f in fits], 1), axis=1)
        out["agents"][a] = {
            "gain": [round(float(f[0]), 6) for f in fits],
            "damping": [round(float(f[1]), 4) for f in fits],
            "rms_error_m": round(float(np.sqrt((err**2).mean())), 5),
            "p99_error_m": round(float(np.quantile(err, 0.99)), 5),
            "max_error_m": round(float(err.max()), 5),
            # the velocity at the step's end, v'·dt = vel_damping·v·dt + vel_gain·a (the look-ahead's model)
            "vel_gain": [round(float(f[0]), 6) for f in vel_fits],
            "vel_damping": [round(float(f[1]), 4) for f in vel_fits],
            "vel_rms_error_m": round(
                float(np.sqrt((np.stack([f[2] for f in vel_fits], 1) ** 2).sum(1).mean())), 5
            ),
        }
    out["fit"] = {
        "steps": steps,
        "holds": list(holds),
        "retarget": retarget,
        "seed": seed,
        "reach_m": REACH.tolist(),
    }
    scene.close()
    return out


def forearms(steps: int = 200, seed: int = 0) -> dict[str, dict]:
    """Per agent, its forearm as ``Apart`` reads it (`Layout.forearm`): the vector from the grip site to
    the wrist at the reset pose, and the wrist's place in the grip site's frame over `steps` random
    steps, orientation commands included (its mean and largest deviation: on the site's axis)."""
    from tltl_bench.envs.kitchen.scene import KitchenScene

    scene = KitchenScene()
    scene.reset()
    rng = np.random.default_rng(seed)
    reset = {a: v for a, (v, _local) in scene.forearms().items()}
    rows: dict[str, list] = {a: [] for a in AGENTS}
    try:
        for _ in range(steps):
            scene.step(scene.action_vector({a: np.r_[rng.uniform(-1, 1, 6), -1.0] for a in AGENTS}))
            for a, (_world, local) in scene.forearms().items():
                rows[a].append(local)
    finally:
        scene.close()
    out = {}
    for a in AGENTS:
        local = np.array(rows[a])
        out[a] = {
            "reset": reset[a],
            "local": local.mean(0),
            "deviation": float(np.abs(local - local.mean(0)).max()),
        }
    return out


REACH_RADII = (0.70, 0.74, 0.78, 0.80, 0.82, 0.84, 0.86)
REACH_ANGLES = (20.0, 30.0, 40.0, 50.0, 60.0)


def reach(
    agent: str = "jaco", radii=REACH_RADII, angles=REACH_ANGLES, steps: int = 100, sweep: int = 6
) -> list[dict]:
    """Where `agent`'s outstretched arm still follows its commands low over the counter (`Layout.reach`).

    For each direction (degrees about the shoulder from +x, towards +y) and distance from the shoulder
    (in 3-D, at the height of the box's floor + 1.5 cm), the hand is driven to the point (orientation
    held, the shield off, `steps` steps), then sent at full speed along +y and up for `sweep` steps, as a
    policy sweeping low across the counter does: per step the sag, how far the hand ends below the shield
    model's prediction (mm, the largest of the sweep), and whether the target was reached within 1 cm."""
    import torch

    from tltl_bench.envs import make
    from tltl_bench.envs.kitchen.layout import Layout

    layout = Layout()
    shoulder, _ = layout.reach[agent]
    height = layout.safe_box[agent].lo[2] + 0.015
    core = make("cook_serve-v0", stages=None, hold_orientation=True, shield=False)
    w = core.world
    idle = torch.tensor([[0, 0, 0, 0, 0, 0, -1.0]])
    rows = []
    try:
        for angle in angles:
            for r in radii:
                flat = (r**2 - (height - shoulder[2]) ** 2) ** 0.5
                a = np.deg2rad(angle)
                target = np.array([shoulder[0] + flat * np.cos(a), shoulder[1] + flat * np.sin(a), height])
                core.reset(seed=0)
                for _ in range(steps):
                    p = w.get_state().eef_pos[agent][0].numpy()
                    acts = dict.fromkeys(AGENTS, idle)
                    acts[agent] = torch.tensor([[*np.clip((target - p) / 0.02, -1, 1), 0, 0, 0, -1.0]])
                    core.step(acts)
                miss = float(np.linalg.norm(w.get_state().eef_pos[agent][0].numpy() - target))
                sag = 0.0
                for _ in range(sweep):
                    state = w.get_state()
                    act = torch.tensor([[0.0, 1.0, 1.0, 0, 0, 0, -1.0]])
                    predicted = w.predict(agent, state, act).eef_pos[agent][0, 2]
                    acts = dict.fromkeys(AGENTS, idle)
                    acts[agent] = act
                    core.step(acts)
                    sag = max(sag, float(predicted - w.get_state().eef_pos[agent][0, 2]))
                rows.append({"angle": angle, "r": r, "reached": miss < 0.01, "miss_m": miss, "sag_m": sag})
    finally:
        w.close()
    return rows


def print_reach() -> int:
    from tltl_bench.envs.kitchen.layout import Layout

    rows = reach()
    radius = Layout().reach["jaco"][1]
    radii = sorted({r["r"] for r in rows})
    print(
        f"Jaco, 1.5 cm above its floor: the hand's largest sag below the model's prediction in a full-speed"
        f" sweep (mm), or how far short of the point it stalled ('short 14 mm'); Layout.reach radius {radius:.2f} m"
    )
    print("| angle | " + " | ".join(f"{r:.2f} m" for r in radii) + " |")
    print("|---|" + "---:|" * len(radii))
    for angle in sorted({r["angle"] for r in rows}):
        cells = {r["r"]: r for r in rows if r["angle"] == angle}
        print(
            f"| {angle:.0f}° | "
            + " | ".join(
                f"{cells[x]['sag_m'] * 1000:.1f}"
                if cells[x]["reached"]
                else f"short {cells[x]['miss_m'] * 1000:.0f} mm"
                for x in radii
            )
            + " |"
        )
    return 0


def print_forearms() -> int:
    from tltl_bench.envs.kitchen.layout import Layout

    layout = Layout()
    fmt = lambda v: "(" + ", ".join(f"{x:+.4f}" for x in v) + ")"  # noqa: E731
    print(
        "| robot | wrist − grip site at reset (m) | Layout.forearm (m) | in the grip site's frame (m) | largest deviation (m) |"
    )
    print("|---|---|---|---|---:|")
    for a, f in forearms().items():
        print(
            f"| {a} | {fmt(f['reset'])} | {fmt(layout.forearm[a])} | {fmt(f['local'])} | {f['deviation']:.1e} |"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", action="store_true", help=f"write {OUT.name}")
    parser.add_argument(
        "--forearm",
        action="store_true",
        help="print each robot's forearm as Apart reads it (Layout.forearm), and stop",
    )
    parser.add_argument(
        "--reach",
        action="store_true",
        help="print where Jaco's arm follows its commands low over the counter (Layout.reach), and stop",
    )
    args = parser.parse_args(argv)
    if args.forearm:
        return print_forearms()
    if args.reach:
        return print_reach()
    result = fit(args.steps, seed=args.seed)
    print(json.dumps(result, indent=2))
    if args.write:
        OUT.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
