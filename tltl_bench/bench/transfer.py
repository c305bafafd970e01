"""The transfer check: one controller in both kitchen backends from matched initial conditions.

Policies train on the path-level kitchen and are evaluated in the robosuite one (the paper learns at the
path level and executes on the robots). `transfer_check` runs the scripted expert, or any policy, in
``cook_serve-v0`` with ``backend="robosuite"`` and ``backend="path"`` from the same seeds (at N = 1 one
seed gives both backends the same layout, customer and initial observations), and reports per episode
and agent the sequence of FSPA states visited (consecutive repeats removed), success (trajectory
robustness against the agent's task > 0) and whether the two sequences are equal.

``tltl-bench transfer cook_serve-v0 --episodes 30`` prints the table.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch

Policy = Callable[[str, torch.Tensor], torch.Tensor]


def run_episode(core, policy: Policy | str, seed: int, steps: int) -> dict[str, dict]:
    """One episode of `policy` (or ``"expert"``) in a N = 1 core: per agent its FSPA-state sequence,
    robustness, success, whether it reached its trap, and its length."""
    obs, _ = core.reset(seed=seed)
    expert = None
    if policy == "expert":
        from tltl_bench.envs.kitchen.expert import KitchenExpert

        expert = KitchenExpert(core)
    agents = core.agents
    seq = {a: [int(core.q[a][0])] for a in agents}
    traces = {a: [core.world_values(a)[0].clone()] for a in agents}
    done = dict.fromkeys(agents, False)
    trapped = dict.fromkeys(agents, False)
    for _ in range(steps):
        with torch.no_grad():
            acts = expert.actions() if expert is not None else {a: policy(a, obs[a]) for a in agents}
            acts = {a: torch.zeros_like(v) if done[a] else v for a, v in acts.items()}
            obs, _r, term, trunc, _info = core.step(acts)
        for a in agents:
            if done[a]:
                continue
            q = int(core.q[a][0])
            if q != seq[a][-1]:
                seq[a].append(q)
            traces[a].append(core.world_values(a)[0].clone())
            trapped[a] |= bool(core.runtimes[a].compiled.is_trap[q])
            done[a] = bool(term[a][0] or trunc[a][0])
        if all(done.values()):
            break
    out = {}
    for a in agents:
        values = torch.stack(traces[a])[None]  # (1, T + 1, P)
        rho = core.runtimes[a].trajectory_robustness(values, [len(traces[a]) - 1])[0]
        out[a] = {"states": seq[a], "robustness": rho, "success": rho > 0, "trap": trapped[a],
                  "steps": len(traces[a]) - 1}  # fmt: skip
    return out


def transfer_check(
    policy: Policy | str = "expert",
    *,
    episodes: int = 30,
    seed: int = 20_000,
    steps: int = 800,
    backends: Iterable[str] = ("robosuite", "path"),
    progress: Callable[[int, dict], None] | None = None,
    **options,
) -> dict:
    """Run `policy` for `episodes` matched episodes in each backend (seeds ``seed, seed + 1, …``).

    Returns ``{"episodes": [{"seed": s, backend: {agent: {...}}, "same": {agent: bool}}], "summary":
    {agent: {"success": {backend: int}, "same_states": int}}}``.
    """
    from tltl_bench.envs import make

    backends = tuple(backends)
    cores = {b: make("cook_serve-v0", backend=b, horizon=steps, **options) for b in backends}
    agents = cores[backends[0]].agents
    rows = []
    try:
        for k in range(episodes):
            row: dict = {"seed": seed + k}
            for b, core in cores.items():
                row[b] = run_episode(core, policy, seed + k, steps)
            row["same"] = {a: all(row[b][a]["states"] == row[backends[0]][a]["states"] for b in backends)
                           for a in agents}  # fmt: skip
            rows.append(row)
            if progress:
                progress(k, row)
    finally:
        for core in cores.values():
            core.world.close()
    summary = {
        a: {
            "success": {b: sum(r[b][a]["success"] for r in rows) for b in backends},
            "traps": {b: sum(r[b][a]["trap"] for r in rows) for b in backends},
            "same_states": sum(r["same"][a] for r in rows),
        }
        for a in agents
    }
    return {"episodes": rows, "summary": summary, "backends": list(backends), "seed": seed, "steps": steps}


__all__ = ["run_episode", "transfer_check"]


def format_report(report: dict) -> str:
    """A markdown summary of `transfer_check`'s report: per agent, successes in each backend and the
    number of episodes whose FSPA-state sequences agree; then each disagreement."""
    backends = report["backends"]
    n = len(report["episodes"])
    lines = [
        "| agent | "
        + " | ".join(f"success ({b})" for b in backends)
        + " | traps | same FSPA-state sequence |",
        "|---|" + "---|" * len(backends) + "---|---|",
    ]
    for a, s in report["summary"].items():
        succ = " | ".join(f"{s['success'][b]}/{n}" for b in backends)
        traps = ", ".join(f"{b} {s['traps'][b]}" for b in backends)
        lines.append(f"| {a} | {succ} | {traps} | {s['same_states']}/{n} |")
    diffs = [
        f"- seed {r['seed']}, {a}: " + "; ".join(f"{b} {r[b][a]['states']}" for b in backends)
        for r in report["episodes"]
        for a in r["same"]
        if not r["same"][a]
    ]
    if diffs:
        lines += ["", "Episodes whose sequences differ:", *diffs]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m tltl_bench.bench.transfer [--episodes N] [--seed S] [--out FILE.json] [--run RUN_DIR]``:
    the transfer check of the expert or of a saved run's policy (``tltl-bench transfer`` runs the same)."""
    import argparse
    import json
    import shlex
    import sys
    from pathlib import Path

    parser = argparse.ArgumentParser(description="the expert in both kitchen backends, matched episodes")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=20_000)
    parser.add_argument("--steps", type=int, default=800)
    parser.add_argument("--out", default=None, help="write the full report as JSON here")
    parser.add_argument("--run", default=None, help="a saved run's folder: its policy instead of the expert")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    policy, options = "expert", {}
    if args.run:
        from tltl_bench.algos.config import load_policy

        record = json.loads((Path(args.run) / "record.json").read_text())
        result = load_policy(Path(args.run) / "checkpoint.pt", record["config"]["algorithm"],
                             record["config"]["hyperparameters"])  # fmt: skip
        policy = result.act
        options = {k: v for k, v in result.env_options.items() if k in ("shield", "knowledge")}

    def progress(k, row):
        same = ", ".join(f"{a} {'same' if v else 'DIFFERENT'}" for a, v in row["same"].items())
        ok = "; ".join(
            f"{b}: " + ", ".join(f"{a} {'ok' if row[b][a]['success'] else 'FAIL'}" for a in row["same"])
            for b in ("robosuite", "path")
        )
        print(f"episode {k + 1}/{args.episodes} (seed {row['seed']}): {ok}; {same}", flush=True)

    report = transfer_check(policy, episodes=args.episodes, seed=args.seed, steps=args.steps, progress=progress,
                            **options)  # fmt: skip
    report["policy"] = args.run or "expert"
    report["command"] = "python -m tltl_bench.bench.transfer " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])
    )
    print(format_report(report))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
