"""The scripted expert's episodes in ``cook_serve-v0``, counted and optionally filmed: ``tltl-bench demo``.

`run_expert` runs `tltl_bench.envs.kitchen.expert.KitchenExpert` with the shield on and counts, per
agent, the episodes whose trajectory robustness against its task is > 0; `write_gif` writes the
frames of one episode.
"""

from __future__ import annotations

import torch

from tltl_bench.envs.core import act_until_done
from tltl_bench.envs.kitchen.expert import KitchenExpert


def run_expert(
    env_id: str = "cook_serve-v0",
    episodes: int = 1,
    backend: str | None = None,
    seed: int = 0,
    noise: float = 0.0,
    video_path: str | None = None,
    horizon: int = 800,
    shield: bool = True,
    video_every: int = 4,
    video_size: tuple[int, int] = (180, 240),
    num_envs: int | None = None,
    verbose: bool = False,
    **options,
) -> dict:
    """Run the expert for `episodes` episodes; success = trajectory robustness of the agent's task > 0.

    The protocol of `tltl_bench.bench.evaluate`: the predicate values s_0 … s_T of each agent's
    trajectory (up to its termination) scored with `robustness` against its task. On the robosuite
    backend the episodes run one after another in one simulation (seeds ``seed, seed + 1, …``); on a
    batched backend (``backend="path"``) `num_envs` (default: all) run at once.

    Returns:
        ``{"successes": {agent: int}, "traps": {agent: int}, "accepted": {agent: int}, "episodes": int,
        "robustness": {agent: [float]}, "progress": {agent: [float]}, "steps": [int]}`` (progress: the
        share of the task automaton's stages each episode passed, `AgentRuntime.task_progress`).
    """
    from tltl_bench.envs import make

    opts = {"horizon": horizon, "shield": shield, **options}
    if backend not in (None, "robosuite"):
        opts["backend"] = backend
        batch = int(num_envs or episodes)
        opts["num_envs"] = batch
    else:
        batch = 1
    if video_path is not None:
        opts.setdefault("render_size", tuple(video_size))
    core = make(env_id, **opts)
    agents = core.agents
    out = {
        "episodes": 0,
        "successes": dict.fromkeys(agents, 0),
        "traps": dict.fromkeys(agents, 0),
        "accepted": dict.fromkeys(agents, 0),
        "robustness": {a: [] for a in agents},
        "progress": {a: [] for a in agents},
        "steps": [],
    }
    frames = []
    run = 0
    try:
        while out["episodes"] < episodes:
            n = min(batch, episodes - out["episodes"])
            expert = KitchenExpert(core, noise=noise, seed=seed + run)
            core.reset(seed=seed + run)
            traces = {a: [core.values[a].clone()] for a in agents}
            done = {a: torch.zeros(core.num_envs, dtype=torch.bool) for a in agents}
            length = {a: torch.full((core.num_envs,), horizon, dtype=torch.long) for a in agents}
            trapped = {a: torch.zeros(core.num_envs, dtype=torch.bool) for a in agents}
            film = video_path is not None and run == 0
            for t in range(horizon):
                if film and t % video_every == 0:
                    frames.append(core.world.render())
                with torch.no_grad():
                    _obs, _r, term, trunc, _info = core.step(act_until_done(expert.act, agents, done))
                for a in agents:
                    live = ~done[a]
                    traces[a].append(core.values[a].clone())
                    is_trap = core.runtimes[a].compiled.is_trap[core.q[a]]
                    trapped[a] |= live & is_trap
                    ended = live & (term[a] | trunc[a])
                    length[a] = torch.where(ended, torch.full_like(length[a], t + 1), length[a])
                    done[a] = done[a] | term[a] | trunc[a]
                if all(bool(d.all()) for d in done.values()):
                    break
            if film:
                frames.append(core.world.render())
            for a in agents:
                rt = core.runtimes[a]
                values = torch.stack(traces[a], dim=1)[:n]
                rhos = rt.trajectory_robustness(values, length[a][:n])
                out["progress"][a].extend(rt.task_progress(values, length[a][:n]).progress)
                for k, rho in enumerate(rhos):
                    out["robustness"][a].append(rho)
                    out["successes"][a] += int(rho > 0)
                    out["traps"][a] += int(trapped[a][k])
                    out["accepted"][a] += int(rt.compiled.accepting[core.q[a][k]])
            out["steps"].extend(int(max(length[a][k] for a in agents)) for k in range(n))
            out["episodes"] += n
            if verbose:
                last = {a: round(out["robustness"][a][-1], 4) for a in agents}
                print(f"episode {out['episodes']}: robustness {last}, steps {out['steps'][-1]}, "
                      f"q {dict((a, int(core.q[a][0])) for a in agents)}", flush=True)  # fmt: skip
            run += 1
    finally:
        close = getattr(core.world, "close", None)
        if close is not None:
            close()
    if video_path is not None and frames:
        write_gif(frames, video_path)
    return out


def write_gif(frames, path, fps: float = 10.0) -> None:
    """Write RGB frames (H, W, 3) uint8 as a GIF (imageio if installed, else Pillow)."""
    from pathlib import Path

    import numpy as np

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    try:
        import imageio.v2 as imageio

        imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    except ImportError:
        from PIL import Image

        images = [Image.fromarray(f).convert("P", palette=Image.ADAPTIVE, colors=64) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
