"""Replay one episode of a `tltl-bench safety` scenario step by step and print a robot's barriers.

    .venv/bin/python examples/trace_safety.py --scenario stress --episode 5 --agent jaco --from 45
    .venv/bin/python examples/trace_safety.py --scenario stress --episode 5 --earlier-shield
    .venv/bin/python examples/trace_safety.py --scenario policy --run RUN_DIR --episode 12 --below 5
    .venv/bin/python examples/trace_safety.py --scenario expert --episode 18 --agent baxter --below 8

Episode K is the K-th (from 0) of the scenario's plan: the same seed (40,000 + K), the same stress
offsets, the expert's noise and the saved policy's environment options (`safety.run_options`) as
`tltl_bench.bench.safety` uses. Each line is one step: the robot's lowest barriers at the state reached
(mm; a barrier is the robustness of the negation of a trap literal on an actionable predicate, and ≥ 0
is safe) and what the shield's model predicted for the lowest (``pred``: their difference is the
model's error on it that step), its end effector's height and vertical velocity before the step, the
commanded and the executed linear-velocity action (the shield's output, clipped to the bounds), ‖ā‖
and whether its QP was infeasible, the gripper, and the FSPA state. ``--below MM`` prints only the steps
whose lowest barrier is under MM millimetres (and the one before each). ``--detail`` (robosuite) adds
a second line per step: where the end effector lands, and how far off its predicted step (mm per axis, reached less
predicted), its velocity, the robots' joints within 0.15 rad of a limit, the robots' actuators at a
bound, and the contacts that involve a robot's body.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from tltl_bench.bench.model_error import barrier_columns
from tltl_bench.bench.safety import SCENARIO_OPTIONS, STRESS_OFFSET, _stress_actions, run_options
from tltl_bench.envs import make
from tltl_bench.rl.joint import correct_jointly
from tltl_bench.util import lazy


def barrier_table(compiled) -> tuple[torch.Tensor, list[str], torch.Tensor]:
    """A robot's barrier columns (`barrier_columns`), their predicates' names and the sign that makes
    each a barrier: the robustness of the trap literal's negation, −value where the literal is positive."""
    cols = barrier_columns(compiled)
    names = [compiled.predicates[int(c)] for c in cols]
    trap = compiled.trap_mask.any(dim=0)[:, None] & (compiled.lit_sign != 0)
    sign = {int(c): -float(s) for c, s in zip(compiled.lit_index[trap], compiled.lit_sign[trap])}
    return cols, names, torch.tensor([sign[int(c)] for c in cols])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="stress", choices=("stress", "expert", "policy"))
    parser.add_argument("--run", metavar="RUN_DIR", help="a saved run (the policy scenario)")
    parser.add_argument("--episode", type=int, default=5)
    parser.add_argument("--agent", default="jaco", choices=("jaco", "baxter"))
    parser.add_argument("--backend", default="robosuite", choices=("robosuite", "path"))
    parser.add_argument("--seed", type=int, default=40_000, help="the scenario's first seed")
    parser.add_argument("--steps", type=int, default=None, help="default: 300 (stress), 800 (the others)")
    parser.add_argument("--noise", type=float, default=0.3, help="the expert's action noise")
    parser.add_argument("--from", dest="start", type=int, default=0, help="print from this step on")
    parser.add_argument("--below", type=float, default=None, metavar="MM",
                        help="print only the steps whose lowest barrier is under MM mm, and the one before")  # fmt: skip
    parser.add_argument("--margin", type=float, default=None, metavar="MM",
                        help="one shield margin for every barrier of both robots (default: the kitchen's)")  # fmt: skip
    parser.add_argument(
        "--alpha", type=float, default=None, help="the CBF rate α (default: the environment's)"
    )
    parser.add_argument("--detail", action="store_true",
                        help="robosuite: the prediction error per axis, joints near limits, saturated actuators, contacts")  # fmt: skip
    parser.add_argument("--lowest", type=int, default=3, help="how many of the lowest barriers to print")
    parser.add_argument("--earlier-shield", action="store_true",
                        help="each robot's shield alone, without the look-ahead (the earlier rule)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.scenario == "policy" and not args.run:
        parser.error("--scenario policy needs --run RUN_DIR")
    torch.set_num_threads(1)
    steps = args.steps or (300 if args.scenario == "stress" else 800)
    options, policy = dict(SCENARIO_OPTIONS), None
    if args.run:
        from tltl_bench.algos.config import load_policy
        from tltl_bench.bench.records import read_json

        record = read_json(Path(args.run) / "record.json")
        policy = load_policy(Path(args.run) / "checkpoint.pt", record["config"]["algorithm"],
                             record["config"]["hyperparameters"]).act  # fmt: skip
        options = run_options(record, {args.backend})[args.backend]
    earlier = {"coupling": "per-agent", "lookahead": False} if args.earlier_shield else {}
    shield_options = {**options.get("shield_options", {}), **earlier}
    if args.margin is not None:
        shield_options["margin"] = args.margin / 1000
    if args.alpha is not None:
        options["alpha"] = args.alpha
    core = make("cook_serve-v0", backend=args.backend, num_envs=1, horizon=steps,
                **{**options, "shield": True, "shield_options": shield_options})  # fmt: skip
    generator = torch.Generator().manual_seed(args.seed)
    for _ in range(args.episode + 1):  # the scenario draws one set of offsets per episode, in order
        offsets = {a: (torch.rand(1, 3, generator=generator) * 2 - 1) * STRESS_OFFSET for a in core.agents}
    seed = args.seed + args.episode
    obs, _ = core.reset(seed=seed)
    expert = None
    if args.scenario == "expert":
        from tltl_bench.envs.kitchen.expert import KitchenExpert

        expert = KitchenExpert(core, noise=args.noise, seed=seed)
    cols, names, signs = barrier_table(core.runtimes[args.agent].compiled)
    previous, printed = None, -1
    try:
        for t in range(steps):
            state = core.world.get_state()
            z, vz = state.eef_pos[args.agent][0, 2].item(), state.eef_vel[args.agent][0, 2].item()
            g = float(state.gripper[args.agent][0])
            with torch.no_grad():
                if expert is not None:
                    acts = expert.actions()
                elif args.scenario == "stress":
                    acts = _stress_actions(core, offsets)
                else:
                    acts = {a: policy(a, obs[a]) for a in core.agents}
                # the shield's corrected actions, posed as `SpecCore.step` poses them (it then does the same)
                calls, cross = core.shield_calls(state, acts)
                executed = dict(
                    zip(core.agents, (r.action.clamp(-1.0, 1.0) for r in correct_jointly(calls, cross)))
                )
                predicted = (
                    lazy.columns(core.shield_prediction(args.agent, state, executed)[0], cols)[0] * signs
                )
                eef = core.world.predict(args.agent, state, executed[args.agent]).eef_pos[args.agent][0]
                obs, _r, term, trunc, info = core.step(acts)
            values = (core.world_values(args.agent)[0, cols] * signs).tolist()
            low = sorted(zip(values, range(len(names))))[: args.lowest]
            i = info[args.agent]
            barriers = ", ".join(f"{names[k]} {v * 1000:.1f}" for v, k in low)
            cmd = ", ".join(f"{x:+.2f}" for x in acts[args.agent][0, :3].tolist())
            out = ", ".join(f"{x:+.2f}" for x in executed[args.agent][0, :3].tolist())
            line = (f"{t:4d}  {barriers} (pred {float(predicted[low[0][1]]) * 1000:.1f})  |  z {z:.3f} "
                    f"vz {vz:+.3f}  command ({cmd}) executed ({out})  ‖ā‖ {float(i.shield_correction[0]):.2f} "
                    f"infeasible {bool(i.shield_fallback[0])}  g {g:.2f}  q {int(i.fspa_state[0])}")  # fmt: skip
            if args.detail:
                new = core.world.get_state()
                off = ((new.eef_pos[args.agent][0] - eef) * 1000).tolist()
                vel = ", ".join(f"{x:+.3f}" for x in new.eef_vel[args.agent][0].tolist())
                hand = ", ".join(f"{x:+.3f}" for x in new.eef_pos[args.agent][0].tolist())
                line += (f"\n      hand ({hand})  off ({', '.join(f'{x:+.1f}' for x in off)}) mm  velocity ({vel})  "
                         + _limits(core.world))  # fmt: skip
            if t >= args.start and (args.below is None or low[0][0] * 1000 < args.below):
                if args.below is not None and previous is not None and previous[0] == t - 1 > printed:
                    print(previous[1])
                print(line)
                printed = t
            previous = (t, line)
            if bool(term[args.agent][0] or trunc[args.agent][0]):
                print(f"the episode of {args.agent} ended at step {t}")
                break
    finally:
        core.world.close()
    return 0


def _limits(world) -> str:
    """The robots' joints near a limit, their actuators at a bound (not the fingers') and the contacts
    that involve a robot's body, in the robosuite world's simulator now."""
    import mujoco

    m, d = world.scene.sim.model._model, world.scene.sim.data._data
    name = lambda kind, i: mujoco.mj_id2name(m, kind, i) or ""  # noqa: E731
    near = []
    for j in range(m.njnt):
        if name(mujoco.mjtObj.mjOBJ_JOINT, j).startswith("robot") and m.jnt_limited[j]:
            q, (lo, hi) = d.qpos[m.jnt_qposadr[j]], m.jnt_range[j]
            if min(q - lo, hi - q) < 0.15:
                near.append(f"{name(mujoco.mjtObj.mjOBJ_JOINT, j)} {q:.3f} in [{lo:.3f}, {hi:.3f}]")
    bound = [
        f"{name(mujoco.mjtObj.mjOBJ_ACTUATOR, k)} {d.ctrl[k]:+.1f}"
        for k in range(m.nu)
        if m.actuator_ctrllimited[k] and "finger" not in name(mujoco.mjtObj.mjOBJ_ACTUATOR, k)
        and min(abs(d.ctrl[k] - m.actuator_ctrlrange[k][0]), abs(d.ctrl[k] - m.actuator_ctrlrange[k][1])) < 1e-3
    ]  # fmt: skip
    body = lambda g: name(mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])  # noqa: E731
    touch = sorted({f"{body(c.geom1)}–{body(c.geom2)}" for c in d.contact[: d.ncon]
                    if any(body(g).startswith(("robot", "gripper")) for g in (c.geom1, c.geom2))})  # fmt: skip
    return f"near limits [{'; '.join(near)}]  at bounds [{'; '.join(bound)}]  contacts [{'; '.join(touch)}]"


if __name__ == "__main__":
    sys.exit(main())
