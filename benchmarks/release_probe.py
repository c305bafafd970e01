"""What a package computes, as digests: run inside one tree of the package by `compare_release.py`.

``python release_probe.py TREE [--size small|full]`` imports ``tltl_bench`` from the directory TREE (a
checkout or a ``git archive`` of any commit) and prints one JSON object: for each probe, a digest per
step of everything the step produced (observations, rewards, ends, FSPA states, barrier values, the
shield's corrections) and a digest of the whole. Two trees that print the same object computed the same
bits. The probes use only the public entry points, written so that the releases on either side of a
restructuring both run them:

- ``nav2d``: shielded nav2d with the knowledge base, random actions, 16 environments;
- ``path``: the path kitchen as the benchmark trains in it (`tltl_bench.bench.tasks`), random actions;
- ``path-expert``: the scripted expert's episode in the path kitchen (the transfer check's probe);
- ``robosuite-expert``: the same in the robosuite kitchen (``--size full`` runs the whole episode);
- ``qp``: the batched QP solver and PIQP on random problems with box and general rows;
- ``ppo``: a tiny PPO run on nav2d: its losses and its policy's actions.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import sys
import time

SIZES = {
    "small": {"steps": 20, "expert_steps": 150, "robosuite_steps": 20, "seeds": (0,), "qp": 64},
    "full": {"steps": 200, "expert_steps": 800, "robosuite_steps": 800, "seeds": (0, 1), "qp": 512},
}


def digest(*values) -> str:
    """A short hex digest of tensors, arrays, numbers and nested containers of them, bit for bit."""
    import numpy as np
    import torch

    h = hashlib.sha256()

    def feed(v):
        if isinstance(v, torch.Tensor):
            v = v.detach().contiguous().numpy()
        if isinstance(v, np.ndarray):
            h.update(f"{v.dtype}{v.shape}".encode())
            h.update(np.ascontiguousarray(v).tobytes())
        elif isinstance(v, dict):
            for k in sorted(v):
                h.update(str(k).encode())
                feed(v[k])
        elif isinstance(v, (list, tuple)):
            for x in v:
                feed(x)
        elif isinstance(v, float):
            h.update(v.hex().encode())
        else:
            h.update(repr(v).encode())

    for v in values:
        feed(v)
    return h.hexdigest()[:16]


def _make(env_id: str, **options):
    """The batched core (`SpecCore`) of `env_id`, by whichever entry point the tree has."""
    envs = importlib.import_module("tltl_bench.envs")
    if hasattr(envs, "make_parallel_env"):  # make() returns the core
        return envs.make(env_id, **options)
    return envs.make(env_id, batched=True, **options)


def _kitchen_options(eval_name: str | None = None) -> dict:
    tasks = importlib.import_module("tltl_bench.bench.tasks")
    task = tasks.get_task("cook_serve")
    if eval_name is None:
        return dict(task.options)
    return dict(next(e.options for e in task.evals if e.label == eval_name))


def _rollout(core, steps: int, seed: int) -> dict:
    """Random actions from a fixed generator; per step a digest of what the core returned."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    obs, infos = core.reset(seed=seed)
    per_step = [digest(obs, _info(infos))]
    for _ in range(steps):
        acts = {}
        for a in core.agents:
            lo, hi = core.world.action_low[a], core.world.action_high[a]
            u = torch.rand(core.num_envs, core.world.action_dim[a], generator=gen)
            acts[a] = lo + (hi - lo) * u
        obs, rew, term, trunc, infos = core.step(acts)
        per_step.append(digest(obs, rew, term, trunc, _info(infos)))
        done = {a: term[a] | trunc[a] for a in core.agents}
        ended = torch.stack([d for d in done.values()]).all(0)
        if bool(ended.any()):
            core.reset(mask=ended)
    return {"steps": per_step, "all": digest(per_step)}


def _info(infos) -> dict:
    fields = ("fspa_state", "cbf_min", "cbf_values", "shield_correction", "shield_intervened",
              "shield_fallback", "accepted", "violated")  # fmt: skip
    return {a: {f: getattr(i, f) for f in fields} for a, i in infos.items()}


def probe_nav2d(size: dict) -> dict:
    core = _make("nav2d-v0", num_envs=16, shield=True, knowledge=True, horizon=30)
    return _rollout(core, size["steps"], seed=0)


def probe_path(size: dict) -> dict:
    options = {**_kitchen_options(), "num_envs": 16, "shield": True, "knowledge": True}
    return _rollout(_make("cook_serve-v0", **options), size["steps"], seed=0)


def _expert(backend_eval: str, steps: int, seeds) -> dict:
    transfer = importlib.import_module("tltl_bench.bench.transfer")
    options = {**_kitchen_options(backend_eval), "num_envs": 1, "shield": True, "knowledge": True}
    core = _make("cook_serve-v0", **options)
    try:
        out = {}
        for seed in seeds:
            ep = transfer.run_episode(core, "expert", seed, steps)
            out[seed] = {a: {k: (v.hex() if isinstance(v, float) else v) for k, v in r.items()}
                         for a, r in ep.items()}  # fmt: skip
    finally:
        core.world.close() if hasattr(core.world, "close") else None
    return {"episodes": out, "all": digest(json.dumps(out, sort_keys=True))}


def probe_path_expert(size: dict) -> dict:
    return _expert("path", size["expert_steps"], size["seeds"])


def probe_robosuite_expert(size: dict) -> dict:
    return _expert("robosuite", size["robosuite_steps"], size["seeds"])


def probe_qp(size: dict) -> dict:
    import torch

    qp = None
    for name in ("tltl_bench.qp", "tltl_bench.rl.qp"):
        try:
            qp = importlib.import_module(name)
            break
        except ImportError:
            continue
    gen = torch.Generator().manual_seed(0)
    out = {}
    for n, m in ((2, 3), (7, 6), (14, 12)):
        b = size["qp"]
        x0 = torch.rand(b, n, generator=gen, dtype=torch.float64) - 0.5
        G = torch.randn(b, m, n, generator=gen, dtype=torch.float64)
        h = (G @ x0[..., None])[..., 0] + torch.rand(b, m, generator=gen, dtype=torch.float64)
        h[: b // 8] -= 5.0  # some infeasible
        q = torch.randn(b, n, generator=gen, dtype=torch.float64)
        P = 0.5 + torch.rand(b, n, generator=gen, dtype=torch.float64)
        lb, ub = -torch.ones(b, n, dtype=torch.float64), torch.ones(b, n, dtype=torch.float64)
        res = qp.solve_batch(G, h, lb, ub, P_diag=P, q=q)
        ref = [qp.solve_piqp(G[i], h[i], lb[i], ub[i], P_diag=P[i], q=q[i]) for i in range(min(b, 16))]
        out[f"{n}x{m}"] = digest(res.x, res.feasible, [r if r is not None else "none" for r in ref])
    return {"problems": out, "all": digest(out)}


def probe_ppo(size: dict) -> dict:
    import torch

    algos = importlib.import_module("tltl_bench.algos")
    config = algos.PPOConfig(frames=2 * 128, num_envs=8, frames_per_batch=128, hidden=(32, 32), epochs=2,
                             minibatch=64, norm_steps=4)  # fmt: skip
    seen = []
    result = algos.train_ppo("nav2d-v0", {"shield": True, "knowledge": True, "horizon": 10}, config, 0,
                             on_iteration=seen.append)  # fmt: skip
    keep = ("return", "success", "episodes", "loss_objective", "loss_critic", "cbf_min")
    losses = [{k: m["agents"]["robot"].get(k) for k in keep} for m in seen]
    x = torch.linspace(-1, 1, 5 * 14).reshape(5, 14)
    act = result.act("robot", x)
    return {"iterations": digest(losses), "policy": digest(act), "all": digest(losses, act)}


def time_path(steps: int) -> float:
    """Seconds per env step of the path kitchen at N = 4096, as the benchmark trains (shield and
    knowledge on), random actions; after a warm-up of 5 steps."""
    import torch

    core = _make(
        "cook_serve-v0", **{**_kitchen_options(), "num_envs": 4096, "shield": True, "knowledge": True}
    )
    return _time_core(core, steps, torch)


def time_robosuite(steps: int) -> float:
    """Seconds per env step of the shielded robosuite kitchen driven by the expert (both robots)."""
    import torch

    expert = importlib.import_module("tltl_bench.envs.kitchen.expert")
    options = {**_kitchen_options("robosuite"), "num_envs": 1, "shield": True, "knowledge": True}
    core = _make("cook_serve-v0", **options)
    core.reset(seed=0)
    ex = expert.KitchenExpert(core)
    with torch.no_grad():
        for _ in range(5):
            core.step(ex.actions())
        started = time.perf_counter()
        for _ in range(steps):
            core.step(ex.actions())
    return (time.perf_counter() - started) / steps


def _time_core(core, steps, torch) -> float:
    gen = torch.Generator().manual_seed(0)
    core.reset(seed=0)

    def acts():
        return {
            a: torch.rand(core.num_envs, core.world.action_dim[a], generator=gen) * 2 - 1 for a in core.agents
        }

    with torch.no_grad():
        for _ in range(5):
            core.step(acts())
        started = time.perf_counter()
        for _ in range(steps):
            core.step(acts())
    return (time.perf_counter() - started) / steps


TIMERS = {"path": time_path, "robosuite": time_robosuite}

PROBES = {
    "nav2d": probe_nav2d,
    "path": probe_path,
    "path-expert": probe_path_expert,
    "robosuite-expert": probe_robosuite_expert,
    "qp": probe_qp,
    "ppo": probe_ppo,
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("tree", help="the directory holding the tltl_bench package to probe")
    p.add_argument("--size", choices=sorted(SIZES), default="small")
    p.add_argument("--only", action="append", choices=sorted(PROBES), help="repeatable; default all")
    p.add_argument("--time", choices=sorted(TIMERS), help="print seconds per env step instead")
    p.add_argument("--time-steps", type=int, default=30)
    args = p.parse_args(argv)
    sys.path.insert(0, args.tree)
    import torch

    torch.set_num_threads(1)
    if args.time:
        print(json.dumps({"seconds_per_step": TIMERS[args.time](args.time_steps)}))
        return 0
    pkg = importlib.import_module("tltl_bench")
    out = {"package": pkg.__file__, "size": args.size, "probes": {}}
    for name in args.only or PROBES:
        torch.manual_seed(0)
        started = time.perf_counter()
        result = PROBES[name](SIZES[args.size])
        result["seconds"] = round(time.perf_counter() - started, 2)
        out["probes"][name] = result
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
