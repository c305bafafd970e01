"""Figures drawn from runs of the environments (matplotlib, written to files)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass
class Rollouts:
    """Random-policy rollouts of nav2d: positions (T+1, N, 2), FSPA states (T+1, N), barrier minima
    (T, N), and per-environment masks of the steps that were still live."""

    pos: np.ndarray
    q: np.ndarray
    cbf_min: np.ndarray
    live: np.ndarray
    violated: np.ndarray
    accepting: set
    trap: set


def random_rollouts(shield: bool, episodes: int = 30, steps: int = 200, seed: int = 0, smooth: float = 0.85):
    """Roll out a smoothed random policy (a_t = smooth·a_{t−1} + noise, clipped) in nav2d.

    A smoothed random walk travels across the arena, where independent uniform actions would jitter in
    place; it is still a policy that knows nothing of the task.
    """
    from tltl_bench.envs import make

    core = make("nav2d-v0", num_envs=episodes, shield=shield, horizon=steps)
    core.reset(seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    a = torch.zeros(episodes, 2)
    pos = [core.world.pos.clone().numpy()]
    qs = [core.q["robot"].clone().numpy()]
    cbf, live, viol = [], [], []
    done = torch.zeros(episodes, dtype=torch.bool)
    for _ in range(steps):
        a = (smooth * a + (1 - smooth) * 3.0 * (torch.rand(episodes, 2, generator=gen) * 2 - 1)).clamp(-1, 1)
        _o, _r, term, trunc, info = core.step({"robot": a})
        i = info["robot"]
        live.append((~done).numpy())
        cbf.append(i.cbf_min.numpy())
        viol.append((i.violated & ~done).numpy())
        done = done | term["robot"] | trunc["robot"]
        pos.append(core.world.pos.clone().numpy())
        qs.append(core.q["robot"].clone().numpy())
    fspa = core.runtimes["robot"].fspa
    return Rollouts(np.stack(pos), np.stack(qs), np.stack(cbf), np.stack(live), np.stack(viol),
                    set(fspa.accepting), set(fspa.trap))  # fmt: skip


def nav2d_shield_figure(out: str | Path, episodes: int = 30, steps: int = 200, seed: int = 0) -> dict:
    """Paper Fig. 7 A–C for nav2d: random trajectories without and with the CBF shield, and the
    smallest barrier value over time.

    Returns the numbers the figure shows (violations, minimum barrier values, steps).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from tltl_bench.envs.nav2d import Arena

    layout = Arena()
    runs = {s: random_rollouts(s, episodes, steps, seed) for s in (False, True)}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    colours = {"A": "#78aaff", "B": "#78dc96", "C": "#ffc85a", "D": "#5a5a5a"}

    def arena(ax, title):
        for name, (cx, cy), r in zip(layout.names, layout.centres, layout.radii):
            ax.add_patch(Circle((cx, cy), r, color=colours[name], alpha=0.6, zorder=1))
            ax.text(cx, cy, name, ha="center", va="center", fontsize=14, weight="bold", zorder=5)
        ax.set_xlim(-1, 1)
        ax.set_ylim(-1, 1)
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xticks([])
        ax.set_yticks([])

    state_colour = {0: "#1f77b4", 1: "#ff7f0e"}
    summary = {}
    for ax, shield in zip(axes[:2], (False, True)):
        r = runs[shield]
        n_viol = int(r.violated.sum())
        label = "with the CBF shield" if shield else "without a shield"
        arena(ax, f"{'B' if shield else 'A'}. random policy {label}: {n_viol} violation(s)")
        for k in range(episodes):
            steps_live = int(r.live[:, k].sum())
            p, q = r.pos[: steps_live + 1, k], r.q[: steps_live + 1, k]
            for t in range(steps_live):
                qq = int(q[t])
                c = "#2ca02c" if qq in r.accepting else state_colour.get(qq, "#d62728")
                ax.plot(p[t : t + 2, 0], p[t : t + 2, 1], color=c, lw=1.0, alpha=0.8, zorder=3)
            if r.violated[:, k].any():
                t = int(np.argmax(r.violated[:, k]))
                ax.plot(*r.pos[t + 1, k], "x", color="#d62728", ms=9, mew=2.5, zorder=6)
        summary["violations_shielded" if shield else "violations_unshielded"] = n_viol
    axes[1].plot([], [], color=state_colour[0], label="q0: visit A or B (C, D blocked)")
    axes[1].plot([], [], color=state_colour[1], label="q1: visit C (D blocked)")
    axes[1].plot([], [], color="#2ca02c", label="qf: done (D blocked)")
    axes[0].plot([], [], "x", color="#d62728", label="violation (trap)")
    axes[0].legend(loc="lower left", fontsize=8)
    axes[1].legend(loc="lower left", fontsize=8)

    ax = axes[2]
    for shield, colour in ((False, "#d62728"), (True, "#1f77b4")):
        r = runs[shield]
        vals = np.where(r.live & np.isfinite(r.cbf_min), r.cbf_min, np.inf)
        lo = np.where(np.isfinite(vals).any(axis=1), vals.min(axis=1), np.nan)
        ax.plot(lo, color=colour, label=f"{'shield' if shield else 'no shield'}: min over runs")
        summary["min_cbf_shielded" if shield else "min_cbf_unshielded"] = float(np.nanmin(lo))
        summary["steps_shielded" if shield else "steps_unshielded"] = int(r.live.sum())
    ax.axhline(0, color="black", lw=0.8)
    ax.set_yscale("symlog", linthresh=1e-3)  # the shielded minimum sits just above 0
    ax.set_xlabel("step")
    ax.set_ylabel("smallest barrier value h")
    ax.set_title("C. smallest CBF value over time")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return summary


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _first(d: dict, *keys):
    for k in keys:
        if d.get(k) is not None:
            return d[k]
    return None


def success_bars(rows: list[dict], out: str | Path) -> None:
    """Success rate per method, one panel per (task, evaluation, agent) (paper Fig. 4C/D)."""
    plt = _plt()
    panels = sorted({(r["task"], r["eval"], r["agent"]) for r in rows})
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, (task, label, agent) in zip(axes[0], panels):
        sel = [r for r in rows if (r["task"], r["eval"], r["agent"]) == (task, label, agent)]
        names = [r["method"] for r in sel]
        means = np.array([r["success_mean"] for r in sel])
        err = np.array([[m - r["ci_low"], r["ci_high"] - m] for m, r in zip(means, sel)]).T
        ax.bar(range(len(sel)), means, yerr=err, capsize=4, color="#4c72b0")
        ax.set_xticks(range(len(sel)))
        ax.set_xticklabels(names, rotation=35, ha="right", fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_title(
            f"{task} / {agent}" + (f" ({label})" if label not in ("default", task) else ""), fontsize=10
        )
        ax.set_ylabel("success rate")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def stage_survival(records: list[dict], out: str | Path) -> bool:
    """Per (evaluation, agent) of one task, the share of trials that passed at least k of the task
    automaton's stages, for every k, one line per method (all seeds' trials together): a survival curve
    over the task's stages. Returns False if no record has trial progress."""
    panels: dict[tuple[str, str], dict[str, list[int]]] = {}
    total: dict[tuple[str, str], int] = {}
    for rec in records:
        for ev in rec.get("evaluation", []):
            for agent, res in ev["agents"].items():
                if not res.get("stage"):
                    continue
                key = (ev["label"], agent)
                panels.setdefault(key, {}).setdefault(rec["method"], []).extend(res["stage"])
                total[key] = max(total.get(key, 0), int(res["stages"]))
    if not panels:
        return False
    plt = _plt()
    keys = sorted(panels)
    cols = min(4, len(keys))
    rows = -(-len(keys) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.4 * rows), squeeze=False)
    methods = sorted({m for per in panels.values() for m in per})
    colours = dict(zip(methods, plt.rcParams["axes.prop_cycle"].by_key()["color"] * 3))
    for ax, key in zip(axes.flat, keys):
        ks = np.arange(total[key] + 1)
        for method, stages in sorted(panels[key].items()):
            reached = np.asarray(stages)
            share = [(reached >= k).mean() for k in ks]
            ax.step(ks, share, where="post", color=colours[method], lw=1.6,
                    label=f"{method} ({len(reached)} trials)")  # fmt: skip
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("stages passed from the task's start")
        ax.set_ylabel("share of trials")
        ax.set_title(f"{records[0]['task']} / {key[1]} ({key[0]})", fontsize=10)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(keys) :]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return True


def _curve_figure(plt, records: list[dict], panels: int):
    """A row of `panels` training-curve panels and one colour per method of `records`."""
    fig, axes = plt.subplots(1, panels, figsize=(5 * panels, 3.6), squeeze=False)
    methods = sorted({r["method"] for r in records})
    return fig, axes, dict(zip(methods, plt.rcParams["axes.prop_cycle"].by_key()["color"] * 3))


def _save(plt, fig, out: str | Path) -> None:
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def performance_profile(records: list[dict], task: str, out: str | Path) -> bool:
    """The performance profiles of one task's methods (`tltl_bench.bench.aggregate`): the share of runs ×
    evaluations with success > τ, with 95% stratified bootstrap bands. Returns False without scores."""
    from tltl_bench.bench.aggregate import TAUS, performance_profiles, score_matrices

    shared, matrices = score_matrices(records, task)
    if not matrices:
        return False
    profiles, bands = performance_profiles(matrices)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    colours = dict(zip(sorted(matrices), plt.rcParams["axes.prop_cycle"].by_key()["color"] * 3))
    for method in sorted(matrices):
        runs = matrices[method].shape[0]
        ax.plot(TAUS, profiles[method], color=colours[method], lw=1.8, label=f"{method} ({runs} seeds)")
        ax.fill_between(TAUS, bands[method][0], bands[method][1], color=colours[method], alpha=0.15)
    ax.set_xlabel("success rate τ")
    ax.set_ylabel("share of runs × evaluations with success > τ")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{task}: " + ", ".join(f"{label} {agent}" for label, agent in shared), fontsize=8)
    ax.legend(fontsize=7)
    _save(plt, fig, out)
    return True


def cbf_over_training(records: list[dict], out: str | Path) -> None:
    """Smallest CBF value seen per training iteration against training time (paper Fig. 4A/B)."""
    plt = _plt()
    panels = sorted({(r["task"], a) for r in records for c in r["curves"][:1] for a in c.get("agents", {})})
    if not panels:
        return
    fig, axes, colours = _curve_figure(plt, records, len(panels))
    for ax, (task, agent) in zip(axes[0], panels):
        for rec in (r for r in records if r["task"] == task):
            t = [c["wall_time"] / 60 for c in rec["curves"]]
            v = [_first(c["agents"].get(agent, {}), "cbf_min", "min_cbf") for c in rec["curves"]]
            v = [np.nan if x is None else x for x in v]
            ax.plot(t, v, color=colours[rec["method"]], alpha=0.8, lw=1.2,
                    label=rec["method"] if rec["seed"] == min(r["seed"] for r in records if r["method"] == rec["method"]) else None)  # fmt: skip
        ax.axhline(0, color="black", lw=0.8)
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.set_xlabel("training time (min)")
        ax.set_ylabel("minimum CBF value")
        ax.set_title(f"{task} / {agent}", fontsize=10)
        ax.legend(fontsize=7)
    _save(plt, fig, out)


def progress_over_training(records: list[dict], out: str | Path) -> bool:
    """Per (task, agent), the mean task-start progress of the training episodes that began at the task's
    start (solid) and their success (dashed) against frames, one colour per method, one line per seed:
    learning shows long before the first whole success. Returns False if no curve has it."""
    have = lambda c, a: c["agents"].get(a, {}).get("progress_from_start") is not None  # noqa: E731
    panels = sorted({(r["task"], a) for r in records for c in r["curves"] for a in c.get("agents", {})
                     if have(c, a)})  # fmt: skip
    if not panels:
        return False
    plt = _plt()
    fig, axes, colours = _curve_figure(plt, records, len(panels))
    for ax, (task, agent) in zip(axes[0], panels):
        labelled = set()
        for rec in sorted((r for r in records if r["task"] == task), key=lambda r: (r["method"], r["seed"])):
            pts = [c for c in rec["curves"] if have(c, agent)]
            if not pts:
                continue
            x = [c["frames"] / 1e6 for c in pts]
            colour, label = colours[rec["method"]], None if rec["method"] in labelled else rec["method"]
            labelled.add(rec["method"])
            ax.plot(x, [c["agents"][agent]["progress_from_start"] for c in pts], color=colour, lw=1.3,
                    alpha=0.85, label=label)  # fmt: skip
            ok = [c["agents"][agent].get("success_from_start") for c in pts]
            ax.plot(x, [np.nan if v is None else v for v in ok], color=colour, lw=1.0, ls="--", alpha=0.6)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("training frames (millions)")
        ax.set_ylabel("from the task's start: progress (—), success (- -)")
        ax.set_title(f"{task} / {agent}", fontsize=10)
        ax.legend(fontsize=7)
    _save(plt, fig, out)
    return True


def probe_heatmap(record: dict, out: str | Path, reference: dict | None = None) -> bool:
    """The probing heat map of one run (paper Fig. 5): per agent, x training time, y FSPA state with its
    guard in words, colour the mean steps to leave the state, label the success rate of leaving it
    (``still`` share for waiting states in brackets). With `reference` (the random policy's record of
    the task) its probe is the last column, "random": what leaving each state takes without learning.
    Returns False if the record has no probes."""
    probes = list(record.get("probes") or [])
    if not probes:
        return False
    labels_x = [f"{p['wall_time'] / 60:.1f}" for p in probes]
    if reference is not None and reference.get("probes"):
        probes.append(reference["probes"][-1])
        labels_x.append("random")
    plt = _plt()
    agents = list(probes[0]["agents"])
    heights = [max(2.5, 0.32 * len(probes[0]["agents"][a]) + 1.2) for a in agents]
    fig, axes = plt.subplots(
        len(agents), 1, figsize=(6.0 + 1.1 * len(probes), sum(heights)), squeeze=False,
        gridspec_kw={"height_ratios": heights},
    )  # fmt: skip
    cmap = plt.get_cmap("viridis_r").copy()
    cmap.set_bad("#d9d9d9")
    for ax, agent in zip(axes[:, 0], agents):
        rows = probes[0]["agents"][agent]
        states = [r["state"] for r in rows]
        grid = np.full((len(states), len(probes)), np.nan)
        for j, p in enumerate(probes):
            for r in p["agents"].get(agent, []):
                if r["state"] in states and r["steps"] is not None:
                    grid[states.index(r["state"]), j] = r["steps"]
        im = ax.imshow(np.ma.masked_invalid(grid), aspect="auto", cmap=cmap, vmin=0)
        for j, p in enumerate(probes):
            for r in p["agents"].get(agent, []):
                if r["state"] not in states:
                    continue
                text = f"{r['success']:.0%}" + (f" [{r['still']:.0%}]" if r.get("still") is not None else "")
                v = grid[states.index(r["state"]), j]
                dark = np.isfinite(v) and v > 0.6 * np.nanmax(grid)  # the dark end of viridis_r
                ax.text(j, states.index(r["state"]), text, ha="center", va="center", fontsize=6.5,
                        color="white" if dark else "black")  # fmt: skip
        labels = [f"q{r['state']}: {_short(r['guard'])}" + (" (wait)" if r["waiting"] else "") for r in rows]
        ax.set_yticks(range(len(states)))
        ax.set_yticklabels(labels, fontsize=6.5)
        ax.set_xticks(range(len(probes)))
        ax.set_xticklabels(labels_x, fontsize=7)
        ax.set_xlabel(
            "training time (min)" + (" · the random policy, last" if labels_x[-1] == "random" else "")
        )
        ax.set_title(f"{record['task']} / {agent} / {record['method']} seed {record['seed']}\n"
                     "colour: mean steps to leave · label: success [share holding still]", fontsize=8)  # fmt: skip
        fig.colorbar(im, ax=ax, fraction=0.03, pad=0.01)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return True


def _short(guard: str, width: int = 48) -> str:
    return guard if len(guard) <= width else guard[: width - 1] + "…"
