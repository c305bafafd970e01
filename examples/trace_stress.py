"""Replay one episode of `tltl-bench safety`'s stress scenario step by step and print a robot's barriers.

    .venv/bin/python examples/trace_stress.py --episode 5 --agent jaco --from 45 [--earlier-shield]

Episode K is the K-th (from 0) of the scenario's plan: the same seed (40,000 + K) and the same
target offsets as `tltl_bench.bench.safety` draws. Each line is one step: the robot's lowest barriers
at the state reached (mm; a barrier is the robustness of the negation of a trap literal on an
actionable predicate, and ≥ 0 is safe), its end effector's height and vertical velocity before the
step, the commanded and the executed linear-velocity action (the shield's output, clipped to the
bounds), ‖ā‖ and whether its QP was infeasible, and the FSPA state.
"""

from __future__ import annotations

import argparse

import torch

from tltl_bench.bench.model_error import barrier_columns
from tltl_bench.bench.safety import STRESS_OFFSET, _stress_actions
from tltl_bench.envs import make
from tltl_bench.rl.shield import correct_jointly


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episode", type=int, default=5)
    parser.add_argument("--agent", default="jaco", choices=("jaco", "baxter"))
    parser.add_argument("--backend", default="robosuite", choices=("robosuite", "path"))
    parser.add_argument("--seed", type=int, default=40_000, help="the scenario's first seed")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--from", dest="start", type=int, default=0, help="print from this step on")
    parser.add_argument("--lowest", type=int, default=3, help="how many of the lowest barriers to print")
    parser.add_argument("--earlier-shield", action="store_true",
                        help="each robot's shield alone, without the look-ahead (the earlier rule)")  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(1)
    options = {"coupling": "per-agent", "lookahead": False} if args.earlier_shield else {}
    core = make("cook_serve-v0", backend=args.backend, batched=True, num_envs=1, horizon=args.steps,
                shield=True, shield_options=options)  # fmt: skip
    generator = torch.Generator().manual_seed(args.seed)
    for _ in range(args.episode + 1):  # the scenario draws one set of offsets per episode, in order
        offsets = {a: (torch.rand(1, 3, generator=generator) * 2 - 1) * STRESS_OFFSET for a in core.agents}
    core.reset(seed=args.seed + args.episode)
    compiled = core.runtimes[args.agent].compiled
    cols = barrier_columns(compiled)
    names = [compiled.predicates[int(c)] for c in cols]
    # a barrier is the robustness of the trap literal's negation: −value where the literal is positive
    trap = compiled.trap_mask.any(dim=0)[:, None] & (compiled.lit_sign != 0)
    sign = {int(c): -float(s) for c, s in zip(compiled.lit_index[trap], compiled.lit_sign[trap])}
    signs = torch.tensor([sign[int(c)] for c in cols])
    try:
        for t in range(args.steps):
            state = core.world.get_state()
            z, vz = state.eef_pos[args.agent][0, 2].item(), state.eef_vel[args.agent][0, 2].item()
            with torch.no_grad():
                acts = _stress_actions(core, offsets)
                # the shield's corrected actions, posed as `SpecCore.step` poses them (it then does the same)
                calls, cross = core.shield_calls(state, acts)
                executed = dict(
                    zip(core.agents, (r.action.clamp(-1.0, 1.0) for r in correct_jointly(calls, cross)))
                )
                _obs, _r, term, trunc, info = core.step(acts)
            values = (core.world_values(args.agent)[0, cols] * signs).tolist()
            low = sorted(zip(values, names))[: args.lowest]
            i = info[args.agent]
            if t >= args.start:
                barriers = ", ".join(f"{n} {v * 1000:.1f}" for v, n in low)
                cmd = ", ".join(f"{x:+.2f}" for x in acts[args.agent][0, :3].tolist())
                out = ", ".join(f"{x:+.2f}" for x in executed[args.agent][0, :3].tolist())
                print(f"{t:4d}  {barriers}  |  z {z:.3f} vz {vz:+.3f}  command ({cmd}) executed ({out})"
                      f"  ‖ā‖ {float(i.shield_correction[0]):.2f} infeasible {bool(i.shield_fallback[0])}"
                      f"  q {int(i.fspa_state[0])}")  # fmt: skip
            if bool(term[args.agent][0] or trunc[args.agent][0]):
                print(f"the episode of {args.agent} ended at step {t}")
                break
    finally:
        core.world.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
