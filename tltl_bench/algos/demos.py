"""Expert demonstrations: record them with a scripted expert, save them, read them back.

`record_demos("nav2d-v0", 200)` runs the environment's FSPA-derived scripted expert
(`tltl_bench.envs.nav2d_expert.Nav2dExpert`, `tltl_bench.envs.kitchen.expert.KitchenExpert`) with the
CBF shield on and keeps, per agent, only the episodes whose trajectory robustness against the agent's
task specification is > 0 (the protocol of `tltl_bench.bench.evaluate`), until every agent has
``episodes`` of them or ``max_tries`` episodes were run. `save_demos(demos, DIR)` writes a dataset,
`load_demos(DIR)` reads it back. The command line: ``tltl-bench demos ENV_ID --episodes N --out DIR``.

**Format** (a directory)::

    DIR/meta.json    what was recorded: format version, env id and options, seed, noise, command,
                     per agent episodes kept and tried and the kept episodes' robustness, package
                     versions, and the sha256 of the data (`data_sha256`)
    DIR/data/        a `tensordict` memory-mapped TensorDict (`TensorDict.memmap`): one sub-TensorDict
                     per agent, each a flat batch of T transitions (its kept episodes one after another)

with, per agent (T transitions; D the observation size, A the action size), TorchRL's key convention::

    observation          (T, D) float32  the environment's observation at s_t (world features, then the
                                         one-hot FSPA state q_t), as the core gives it (not clipped)
    action               (T, A) float32  the expert's action (before the shield, which rarely corrects it)
    fspa_state           (T,)   int64    q_t
    episode              (T,)   int64    index of the kept episode (0 .. episodes − 1)
    step                 (T,)   int64    t within the episode
    next/observation     (T, D) float32  the observation at s_{t+1}
    next/fspa_state      (T,)   int64    q_{t+1}
    next/reward          (T,)   float32  the Eq. 11 reward of the step
    next/done            (T,)   bool     the agent's episode ended here (terminated or truncated)
    next/terminated      (T,)   bool     ended at acceptance or in the trap
    next/truncated       (T,)   bool     ended at the horizon
    next/shield_correction (T,) float32  ‖ā‖, the shield's correction of the action

Any tool reads it with ``TensorDict.load_memmap(DIR / "data")`` (or numpy: each leaf is a ``.memmap``
file with its dtype and shape in ``meta.json`` files alongside). `load_demos` also checks the sha256.

`demos_for_run` caches a training run's demonstrations beside its checkpoint (the imitation algorithms
record their own).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

from tltl_bench.envs.core import act_until_done

DEMO_FORMAT = 1
"""Version of the demonstration dataset's format (this module's docstring)."""


# -- experts ---------------------------------------------------------------------------------------------
def _nav2d_expert():
    from tltl_bench.envs.nav2d_expert import Nav2dExpert

    return Nav2dExpert, {}


def _kitchen_expert():
    from tltl_bench.envs.kitchen.expert import KitchenExpert

    return KitchenExpert, {"backend": "path", "horizon": 800}


EXPERTS: dict[str, Callable[[], tuple[type, dict]]] = {
    "nav2d-v0": _nav2d_expert,
    "cook_serve-v0": _kitchen_expert,
}
"""Env id → (expert class, default env options); the expert is ``cls(core, noise=, seed=)`` with
``act(agent) -> (N, A)``."""


@dataclass
class DemoSet:
    """A demonstration dataset: per agent a flat TensorDict of transitions (the format: this module).

    Attributes:
        data: agent → TensorDict of batch (T,).
        meta: what was recorded (the dataset's ``meta.json``).
    """

    data: dict[str, TensorDict]
    meta: dict

    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(self.data)

    def kept(self, agent: str) -> int:
        return int(self.meta["agents"][agent]["kept"])


def record_demos(
    env_id: str,
    episodes: int,
    *,
    backend: str | None = None,
    noise: float = 0.0,
    seed: int = 0,
    path: str | os.PathLike | None = None,
    max_tries: int | None = None,
    num_envs: int | None = None,
    command: str = "",
    **env_options,
) -> DemoSet:
    """Record `episodes` successful expert episodes per agent.

    Episodes run in batches of `num_envs` environments (one at a time on the robosuite backend), batch
    k reset with seed ``seed + k`` and the expert's noise seeded the same way. An agent's episode is
    kept iff the robustness of its trajectory s_0 … s_T (up to its termination) against its task is > 0.

    Args:
        env_id: an environment with a scripted expert (`EXPERTS`).
        episodes: successful episodes wanted per agent.
        backend: the environment's backend (cook_serve-v0: ``"path"`` by default, or ``"robosuite"``).
        noise: standard deviation of Gaussian noise on the expert's actions.
        seed: seeds the resets and the noise.
        path: if given, the dataset is saved there (`save_demos`).
        max_tries: most episodes to run (default ``10 · episodes``); the meta data say whether every
            agent got its `episodes` (``complete``).
        num_envs: environments per batch (default ``min(episodes, 128)``).
        command: the command line, for the meta data.
        **env_options: the environment's options (``knowledge``, ``horizon``, ...); ``shield`` is on
            unless given.

    Raises:
        KeyError: for an environment without a scripted expert (the message lists those with one).
    """
    from tltl_bench.envs import make

    if env_id not in EXPERTS:
        raise KeyError(f"no scripted expert for {env_id!r}; environments with one: {', '.join(EXPERTS)}")
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    expert_cls, defaults = EXPERTS[env_id]()
    options = {**defaults, "shield": True, **env_options}
    if backend is not None:
        options["backend"] = backend
    for key in ("num_envs", "batched"):
        options.pop(key, None)
    one_at_a_time = "backend" in defaults and options.get("backend") in (None, "robosuite")
    batch = 1 if one_at_a_time else int(num_envs or min(episodes, 128))
    max_tries = int(max_tries or 10 * episodes)
    core = make(env_id, num_envs=batch, **options)
    agents = core.agents
    kept: dict[str, list[TensorDict]] = {a: [] for a in agents}
    rhos: dict[str, list[float]] = {a: [] for a in agents}
    tried, run, start = 0, 0, time.perf_counter()
    looked = dict.fromkeys(agents, 0)
    try:
        while any(len(kept[a]) < episodes for a in agents) and tried < max_tries:
            expert = expert_cls(core, noise=noise, seed=seed + run)
            obs, infos = core.reset(seed=seed + run)
            q = {a: infos[a].fspa_state.clone() for a in agents}
            traces = {a: [core.world_values(a).clone()] for a in agents}
            steps = {a: [] for a in agents}
            done = {a: torch.zeros(batch, dtype=torch.bool) for a in agents}
            length = {a: torch.full((batch,), core.horizon, dtype=torch.long) for a in agents}
            for t in range(core.horizon):
                with torch.no_grad():
                    acts = act_until_done(expert.act, agents, done)
                    nxt, rew, term, trunc, info = core.step(acts)
                for a in agents:
                    live = ~done[a]
                    traces[a].append(core.world_values(a).clone())
                    steps[a].append({
                        "observation": obs[a], "action": acts[a], "fspa_state": q[a],
                        "next_observation": nxt[a], "next_fspa_state": info[a].fspa_state.clone(),
                        "reward": rew[a], "terminated": term[a] & live, "truncated": trunc[a] & ~term[a] & live,
                        "shield_correction": info[a].shield_correction,
                    })  # fmt: skip
                    ended = live & (term[a] | trunc[a])
                    length[a] = torch.where(ended, torch.full_like(length[a], t + 1), length[a])
                    done[a] = done[a] | term[a] | trunc[a]
                    q[a] = info[a].fspa_state.clone()
                obs = nxt
                if all(bool(d.all()) for d in done.values()):
                    break
            n = min(batch, max_tries - tried)
            for a in agents:
                rhos_a = core.runtimes[a].trajectory_robustness(
                    torch.stack(traces[a], dim=1)[:n], length[a][:n]
                )
                stacked = {k: torch.stack([s[k] for s in steps[a]], dim=1) for k in steps[a][0]}
                for k in range(n):
                    if len(kept[a]) >= episodes:
                        break
                    looked[a] += 1  # episodes examined until this agent had enough
                    m, rho = int(length[a][k]), rhos_a[k]
                    if rho > 0:
                        kept[a].append(_episode(stacked, k, m, len(kept[a])))
                        rhos[a].append(rho)
            tried += n
            run += 1
    finally:
        close = getattr(core.world, "close", None)
        if close is not None:
            close()
    data = {a: torch.cat(kept[a]) if kept[a] else _empty(core, a) for a in agents}
    meta = {
        "format": DEMO_FORMAT,
        "env_id": env_id,
        "env_options": _plain(options),
        "seed": int(seed),
        "noise": float(noise),
        "episodes": int(episodes),
        "max_tries": max_tries,
        "command": command or " ".join(sys.argv),
        "complete": all(len(kept[a]) >= episodes for a in agents),
        "agents": {
            a: {
                "kept": len(kept[a]),
                "tried": looked[a],
                "transitions": int(data[a].shape[0]),
                "robustness": rhos[a],
            }
            for a in agents
        },
        "seconds": time.perf_counter() - start,
        "versions": _versions(),
    }
    demos = DemoSet(data, meta)
    if path is not None:
        save_demos(demos, path)
    return demos


def _episode(stacked: dict[str, torch.Tensor], k: int, m: int, index: int) -> TensorDict:
    """Environment k's first m steps of a batch, as a flat TensorDict of transitions."""
    s = {key: v[k, :m] for key, v in stacked.items()}
    return TensorDict(
        {
            "observation": s["observation"].to(torch.float32),
            "action": s["action"].to(torch.float32),
            "fspa_state": s["fspa_state"].to(torch.int64),
            "episode": torch.full((m,), index, dtype=torch.int64),
            "step": torch.arange(m, dtype=torch.int64),
            "next": {
                "observation": s["next_observation"].to(torch.float32),
                "fspa_state": s["next_fspa_state"].to(torch.int64),
                "reward": s["reward"].to(torch.float32),
                "done": s["terminated"] | s["truncated"] | (torch.arange(m) == m - 1),
                "terminated": s["terminated"],
                "truncated": s["truncated"] | ((torch.arange(m) == m - 1) & ~s["terminated"]),
                "shield_correction": s["shield_correction"].to(torch.float32),
            },
        },
        batch_size=[m],
    )


def _empty(core, agent: str) -> TensorDict:
    d, a = core.obs_dim(agent), core.world.action_dim[agent]
    f, i, b = torch.float32, torch.int64, torch.bool
    return TensorDict({
        "observation": torch.zeros(0, d, dtype=f), "action": torch.zeros(0, a, dtype=f),
        "fspa_state": torch.zeros(0, dtype=i), "episode": torch.zeros(0, dtype=i),
        "step": torch.zeros(0, dtype=i),
        "next": {"observation": torch.zeros(0, d, dtype=f), "fspa_state": torch.zeros(0, dtype=i),
                 "reward": torch.zeros(0, dtype=f), "done": torch.zeros(0, dtype=b),
                 "terminated": torch.zeros(0, dtype=b), "truncated": torch.zeros(0, dtype=b),
                 "shield_correction": torch.zeros(0, dtype=f)},
    }, batch_size=[0])  # fmt: skip


def data_sha256(data: Mapping[str, TensorDict]) -> str:
    """sha256 over every tensor of the dataset (key, dtype, shape and bytes, keys sorted)."""
    h = hashlib.sha256()
    for agent in sorted(data):
        td = data[agent]
        for key in sorted(td.keys(include_nested=True, leaves_only=True), key=str):
            value = td.get(key).contiguous()
            h.update(f"{agent}/{key}/{value.dtype}/{tuple(value.shape)};".encode())
            h.update(value.numpy().tobytes())
    return h.hexdigest()


def save_demos(demos: DemoSet, path: str | os.PathLike) -> Path:
    """Write `demos` to the directory `path` (replacing a dataset there); returns the path."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        TensorDict(dict(demos.data), batch_size=[]).memmap(tmp / "data")
        meta = {**demos.meta, "data_sha256": data_sha256(demos.data)}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
        shutil.rmtree(path, ignore_errors=True)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    demos.meta = meta
    return path


def load_demos(path: str | os.PathLike) -> DemoSet:
    """Read a dataset written by `save_demos` (in memory; the sha256 is checked).

    Raises:
        FileNotFoundError: no dataset there.
        ValueError: an unknown format version or data that do not match their sha256.
    """
    path = Path(path)
    meta_path = path / "meta.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"no demonstration dataset at {path} (no meta.json)")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != DEMO_FORMAT:
        raise ValueError(f"{path}: demonstration format {meta.get('format')!r}, expected {DEMO_FORMAT}")
    loaded = TensorDict.load_memmap(path / "data").to_tensordict()
    data = {a: loaded.get(a) for a in meta["agents"]}
    if meta.get("data_sha256") != data_sha256(data):
        raise ValueError(f"{path}: the data do not match the sha256 in meta.json")
    return DemoSet(data, meta)


def _plain(options: Mapping) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()}


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for pkg in ("tltl_bench", "torch", "torchrl", "tensordict", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def demos_for_run(env_id: str, env_options: Mapping, episodes: int, noise: float, backend: str, seed: int,
                  checkpoint_path: str | os.PathLike | None) -> DemoSet:  # fmt: skip
    """The demonstrations of one training run: cached in ``<checkpoint's folder>/demos/`` (a resumed run
    reuses them), recorded with the training env's options but with the shield on and the expert's
    episode length (the expert's settings: a method may train without the shield or in short episodes,
    its demonstrations are whole, safe episodes)."""
    options = {k: v for k, v in env_options.items() if k != "horizon"}
    options["shield"] = True
    env_backend = options.pop("backend", None)
    backend = backend or env_backend
    cache = Path(checkpoint_path).parent / "demos" if checkpoint_path is not None else None
    if cache is not None and (cache / "meta.json").is_file():
        demos = load_demos(cache)
        m = demos.meta
        want = {**EXPERTS[env_id]()[1], **options}
        if backend is not None:
            want["backend"] = backend
        if (m["env_id"], m["episodes"], m["noise"], m["seed"], m["env_options"]) == (
            env_id, episodes, noise, seed, _plain(want)
        ):  # fmt: skip
            return demos
    return record_demos(env_id, episodes, backend=backend, noise=noise, seed=seed, path=cache, **options)


__all__ = [
    "DEMO_FORMAT", "EXPERTS", "DemoSet", "data_sha256", "demos_for_run", "load_demos", "record_demos",
    "save_demos",
]  # fmt: skip
