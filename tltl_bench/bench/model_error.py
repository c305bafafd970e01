"""How far the shield's model is off, per robot and backend: writes the kitchen's
``envs/kitchen/config/model_error.json``, beside the fitted model (``dynamics.json``).

The CBF shield predicts the barrier values at the next state from the world's model (the linear
end-effector model of `calibrate`, the path level's rules for objects) and keeps them above its margin
δ. What the world then does differs from the prediction by the model's one-step error, and a barrier
that the model says stays at δ can end as low as δ − e. This module measures e where it matters: for
each robot, the predicted minus the reached value of every barrier column (the predicates of its trap
guard: ``SafeBox``, ``AwayFromGrill``, ``Apart``, ...), positive where the model was optimistic, over
two kinds of motion with both robots moving at once:

- ``expert``: the scripted expert (`KitchenExpert`) with action noise (the task's own motion);
- ``random``: uniform random actions (the motion of an untrained policy).

Each is measured twice: with the grippers free to turn (``backends``: the environment's default, where
random motion commands rotations) and with their orientation held (``held``: ``hold_orientation``, as
every environment of the benchmark's kitchen runs; the angular-velocity action is ignored). A rotation
command drags robosuite's grip site sideways, which the model does not predict, so the two differ
several-fold there; the shield's margins for each come from its own figures (`cook_serve.shield_margins`).

The model is the one the shield uses (`SpecCore.shield_prediction` at the executed actions: both
robots predicted at once, as the shield's coupled barriers are); the shield is off while measuring, so
that the actions are the ones given. Per robot, backend and kind of motion it
reports the largest and the 99th-percentile optimistic error over steps (each step's worst barrier),
in the barriers' units (metres), overall and per predicate family:

    .venv/bin/python -m tltl_bench.bench.model_error --write
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from tltl_bench.logic.ast import parse_key
from tltl_bench.util import lazy

OUT = Path(__file__).resolve().parent.parent / "envs" / "kitchen" / "config" / "model_error.json"
KINDS = ("expert", "random")
ORIENTATIONS = {"backends": {}, "held": {"hold_orientation": True}}
"""The environment options of each measurement, by the key it is written under."""


def barrier_columns(compiled) -> torch.Tensor:
    """The actionable predicate columns of the clauses into the trap: what the shield's barriers are
    made of (a robot's actions move them; ``HotDogReady`` and the like are the world's)."""
    trap = compiled.trap_mask.any(dim=0)[:, None] & (compiled.lit_sign != 0)
    cols = compiled.lit_index[trap].unique()
    actionable = torch.as_tensor([bool(compiled.actionable[int(c)]) for c in cols], dtype=torch.bool)
    return cols[actionable]


def measure(backend: str, kind: str, steps: int = 2400, noise: float = 0.3, seed: int = 0,
            horizon: int = 400, joint: bool = True, options: dict | None = None):  # fmt: skip
    """Per agent, each step's worst optimistic barrier error (predicted − reached, metres) over `steps`
    steps of `kind` motion in `backend` (episodes of up to `horizon` steps, restarted as they end), and
    the same per predicate family ({agent: {family: errors}}). With `joint` (the shield's default,
    `ShieldConfig.coupling`) the state is predicted under both robots' actions, else under each
    robot's own (the other held still). `options`: more environment options (``hold_orientation``)."""
    from tltl_bench.envs import make
    from tltl_bench.envs.kitchen.expert import KitchenExpert

    core = make("cook_serve-v0", backend=backend, num_envs=1, horizon=horizon, shield=False,
                **(options or {}))  # fmt: skip
    agents = core.agents
    cols = {a: barrier_columns(core.runtimes[a].compiled) for a in agents}
    generator = torch.Generator().manual_seed(seed)
    errors: dict[str, list[float]] = {a: [] for a in agents}
    by_family: dict[str, dict[str, list[float]]] = {a: {} for a in agents}
    families: dict[str, dict[str, torch.Tensor]] = {}  # per agent: family → its places among cols
    for a in agents:
        keys = [core.runtimes[a].compiled.predicates[int(c)] for c in cols[a]]
        names = [parse_key(k)[0] for k in keys]
        families[a] = {
            f: torch.tensor([i for i, n in enumerate(names) if n == f]) for f in sorted(set(names))
        }
    episode = 0
    try:
        core.reset(seed=seed)
        expert = KitchenExpert(core, noise=noise, seed=seed) if kind == "expert" else None
        done = dict.fromkeys(agents, False)
        for _ in range(steps):
            with torch.no_grad():
                if expert is not None:
                    acts = expert.actions()
                else:
                    acts = {
                        a: torch.rand(1, core.world.action_dim[a], generator=generator) * 2 - 1
                        for a in agents
                    }
                acts = {a: torch.zeros_like(v) if done[a] else v.clamp(-1.0, 1.0) for a, v in acts.items()}
                state = core.world.get_state()
                predicted = {
                    a: lazy.columns(core.shield_prediction(a, state, acts, joint=joint)[0], cols[a]).clone()
                    for a in agents
                }
                _obs, _r, term, trunc, _info = core.step(acts)
            for a in agents:
                if not done[a]:
                    reached = core.values[a][:, cols[a]]
                    err = (predicted[a] - reached).nan_to_num(0.0, 0.0, 0.0)[0]
                    errors[a].append(float(err.max()))
                    for fam, k in families[a].items():
                        by_family[a].setdefault(fam, []).append(float(err[k].max()))
                done[a] = done[a] or bool(term[a][0] or trunc[a][0])
            # random motion often ends an episode at once (the shield is off): restart as soon as one ends
            if all(done.values()) or (expert is None and any(done.values())):
                episode += 1
                core.reset(seed=seed + episode)
                if expert is not None:
                    expert = KitchenExpert(core, noise=noise, seed=seed + episode)
                done = dict.fromkeys(agents, False)
    finally:
        core.world.close()
    return errors, by_family


def summarise(errors: list[float]) -> dict[str, float]:
    e = torch.tensor(errors, dtype=torch.float64).clamp(min=0.0)
    return {"steps": len(errors), "max_m": round(float(e.max()), 5),
            "p99_m": round(float(torch.quantile(e, 0.99)), 5), "mean_m": round(float(e.mean()), 6)}  # fmt: skip


def measure_all(backends=("robosuite", "path"), steps: int = 2400, noise: float = 0.3, seed: int = 0) -> dict:
    """`measure` for every backend, kind of motion and orientation rule: ``{"backends": {backend:
    {agent: {kind: summary, "all": summary, "families": {family: {kind: summary, "all": summary}}}}},
    "held": {the same, with hold_orientation}, ...}``."""
    out: dict = {"steps": steps, "noise": noise, "seed": seed, "kinds": list(KINDS),
                 "options": {key: opts for key, opts in ORIENTATIONS.items()}}  # fmt: skip
    for key, opts in ORIENTATIONS.items():
        out[key] = {backend: measure_backend(backend, steps, noise, seed, opts) for backend in backends}
    return out


def measure_backend(backend: str, steps: int, noise: float, seed: int, options: dict) -> dict:
    """One backend's figures per agent (`measure_all`'s ``{agent: ...}``) under `options`."""
    per: dict[str, dict] = {}
    pooled: dict[str, list[float]] = {}
    fams: dict[str, dict[str, list[float]]] = {}
    for kind in KINDS:
        errors, by_family = measure(backend, kind, steps, noise, seed, options=options)
        for agent, errs in errors.items():
            per.setdefault(agent, {})[kind] = summarise(errs)
            pooled.setdefault(agent, []).extend(errs)
            for fam, e in by_family[agent].items():
                per[agent].setdefault("families", {}).setdefault(fam, {})[kind] = summarise(e)
                fams.setdefault(agent, {}).setdefault(fam, []).extend(e)
    for agent, errs in pooled.items():
        per[agent]["all"] = summarise(errs)
        for fam, e in fams.get(agent, {}).items():
            per[agent]["families"][fam]["all"] = summarise(e)
    return per


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2400, help="steps of each kind of motion per backend")
    parser.add_argument("--noise", type=float, default=0.3, help="the expert's action noise")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", action="append", choices=("robosuite", "path"))
    parser.add_argument("--write", action="store_true", help=f"write {OUT.name}")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    from tltl_bench.bench.records import commit, fingerprint

    made_at, code = commit(), fingerprint("")
    result = measure_all(tuple(args.backend or ("robosuite", "path")), args.steps, args.noise, args.seed)
    words = sys.argv[1:] if argv is None else argv
    result.update({"command": "python -m tltl_bench.bench.model_error " + " ".join(words),
                   "commit": made_at, "package": code["package"], "made": time.strftime("%Y-%m-%dT%H:%M:%S%z")})  # fmt: skip
    print(json.dumps(result, indent=1))
    if args.write:
        OUT.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
