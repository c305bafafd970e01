"""The shield's safety figures in the kitchen, measured the same way each time: ``tltl-bench safety``.

The paper's promise for the CBF shield is that no transition reaches the trap. This module counts, for
shielded episodes of a scenario, per robot:

- ``traps``: steps whose FSPA transition reached the trap (a specification violation);
- ``cbf_min``: the least barrier value of the trap guard at any state reached (≥ 0 is safe), and per
  episode its least value (``episode_cbf_min``);
- ``intervention_rate``: the share of steps the shield changed the action; ``mean_correction``: the mean
  ‖ā‖ over the steps it did;
- ``infeasible_rate``: the share of steps whose QP was infeasible, where the shield fell back
  (`tltl_bench.rl.shield.ShieldConfig.fallback`).

Scenarios (`SCENARIOS`), all with both robots moving at once and the shield on:

- ``expert``: the scripted expert (`KitchenExpert`) with Gaussian noise of standard deviation `noise`
  on its linear velocity, the task as it is;
- ``stress``: the two end effectors driven at each other: each robot's target is the other's end effector
  (offset by up to 3 cm, drawn per episode), so that, unshielded, they would pass well within the
  ``Apart`` margin; the test of the coupled barrier;
- ``random``: uniform random actions over the action box, many kitchens at once (the path backend's
  long run); an environment restarts once both robots' episodes are over;
- ``policy``: a saved run's deterministic policy (``run=RUN_DIR``), in the environment options of that
  run's evaluation on the backend (`run_options`).

The scripted scenarios run the kitchen with `SCENARIO_OPTIONS`: the grippers keep their orientation, as
in every environment of the benchmark's kitchen (its ``shared`` options in ``tasks/benchmark.toml``),
and so the shield has the margins measured for that rule (`tltl_bench.envs.kitchen.cook_serve.shield_margins`).

Results go to one JSON file (default ``results/safety.json``) keyed by scenario and backend, each entry
stamped with the command, the commit and the fingerprint of the code that made it; `measure` with an
`out` file skips an entry that the file already holds for the same code and size.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import torch

SCENARIOS = ("expert", "stress", "random", "policy")
SCENARIO_OPTIONS = {"hold_orientation": True}
"""The environment options of the scripted scenarios (expert, stress, random): the benchmark kitchen's
orientation rule."""
STRESS_OFFSET = 0.03
"""The largest offset (metres, per axis) of each robot's stress target from the other's end effector."""
STRESS_GAIN = 10.0
"""The stress scenario's P gain from position error (metres) to the linear velocity action."""


class Tally:
    """Per-agent counts over shielded steps (see the module docstring)."""

    def __init__(self) -> None:
        self.steps = self.traps = self.interventions = self.infeasible = 0
        self.correction = 0.0
        self.cbf_min = math.inf
        self.episode_cbf_min: list[float] = []

    def add(self, info, active: torch.Tensor, trap: torch.Tensor) -> None:
        """One step's `AgentStepInfo` over the environments where the agent's episode was running."""
        if not bool(active.any()):
            return
        self.steps += int(active.sum())
        self.traps += int((trap & active).sum())
        hit = info.shield_intervened & active
        self.interventions += int(hit.sum())
        self.correction += float(info.shield_correction[hit].sum())
        self.infeasible += int((info.shield_fallback & active).sum())
        low = info.cbf_min[active]
        low = low[torch.isfinite(low)]
        if len(low):
            self.cbf_min = min(self.cbf_min, float(low.min()))

    def summary(self) -> dict:
        steps = max(self.steps, 1)
        return {
            "steps": self.steps,
            "traps": self.traps,
            "cbf_min": None if math.isinf(self.cbf_min) else self.cbf_min,
            "intervention_rate": self.interventions / steps,
            "mean_correction": self.correction / max(self.interventions, 1),
            "infeasible_rate": self.infeasible / steps,
            "infeasible": self.infeasible,
            "episodes": len(self.episode_cbf_min),
            "episodes_below_zero": sum(v < 0 for v in self.episode_cbf_min),
            "episode_cbf_min": self.episode_cbf_min,
        }


def _stress_actions(core, offsets: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Each robot's end effector driven at the other's (plus its offset), the gripper open."""
    state = core.world.get_state()
    a, b = core.agents
    out = {}
    for me, other in ((a, b), (b, a)):
        p = state.eef_pos[me]
        target = state.eef_pos[other] + offsets[me]
        act = torch.zeros(core.num_envs, core.world.action_dim[me])
        act[:, :3] = ((target - p) * STRESS_GAIN).clamp(-1.0, 1.0)
        act[:, 6] = -1.0
        out[me] = act
    return out


def _random_actions(core, generator: torch.Generator) -> dict[str, torch.Tensor]:
    out = {}
    for a in core.agents:
        low, high = float(core.world.action_low[a]), float(core.world.action_high[a])
        out[a] = low + (high - low) * torch.rand(core.num_envs, core.world.action_dim[a], generator=generator)
    return out


def measure(
    scenario: str,
    *,
    backend: str = "robosuite",
    episodes: int = 30,
    num_envs: int = 1,
    steps: int = 800,
    noise: float = 0.3,
    seed: int = 40_000,
    policy: Callable[[str, torch.Tensor], torch.Tensor] | None = None,
    progress: Callable[[int, dict], None] | None = None,
    **options,
) -> dict:
    """Run `episodes` shielded episodes of `scenario` (each up to `steps` steps) in ``cook_serve-v0``'s
    `backend` with `num_envs` kitchens at once (``random`` counts an episode per environment restart)
    and return ``{"scenario", "backend", "episodes", "num_envs", "steps", "agents": {agent: summary}}``
    (`Tally.summary`) and the environment ``options``. `options` go to `make` (``knowledge``, ...), over
    `SCENARIO_OPTIONS` in a scripted scenario; the shield is always on."""
    from tltl_bench.envs import make

    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
    if scenario == "policy" and policy is None:
        raise ValueError("the policy scenario needs a policy (a saved run)")
    if scenario != "policy":
        options = {**SCENARIO_OPTIONS, **options}
    core = make("cook_serve-v0", backend=backend, num_envs=num_envs, horizon=steps,
                **{**options, "shield": True})  # fmt: skip
    agents = core.agents
    tallies = {a: Tally() for a in agents}
    generator = torch.Generator().manual_seed(seed)
    started = time.perf_counter()
    try:
        if scenario == "random":
            _random_run(core, tallies, episodes, generator, seed, progress)
        else:
            for k in range(episodes):
                _episode(core, scenario, tallies, seed + k, steps, noise, generator, policy)
                if progress:
                    progress(k, {a: t.episode_cbf_min[-1] for a, t in tallies.items()})
    finally:
        core.world.close()
    return {
        "scenario": scenario,
        "backend": backend,
        "episodes": episodes,
        "num_envs": num_envs,
        "steps": steps,
        "noise": noise if scenario == "expert" else None,
        "seed": seed,
        "seconds": time.perf_counter() - started,
        "agents": {a: t.summary() for a, t in tallies.items()},
        "options": options,
    }


def _step(core, acts, tallies, done, low):
    """One shielded step of `acts` (zero where an agent's episode is over), counted into `tallies`; `done`
    and each environment's least barrier `low` are updated in place. Returns the observations."""
    acts = {a: torch.where(done[a][:, None], torch.zeros_like(v), v) for a, v in acts.items()}
    obs, _r, term, trunc, info = core.step(acts)
    for a in core.agents:
        active = ~done[a]
        tallies[a].add(info[a], active, core.runtimes[a].compiled.is_trap[info[a].fspa_state])
        low[a] = torch.where(active, torch.minimum(low[a], info[a].cbf_min), low[a])
        done[a] |= term[a] | trunc[a]
    return obs


def _episode(core, scenario, tallies, seed, steps, noise, generator, policy) -> None:
    from tltl_bench.envs.kitchen.expert import KitchenExpert

    obs, _ = core.reset(seed=seed)
    agents = core.agents
    n = core.num_envs
    expert = KitchenExpert(core, noise=noise, seed=seed) if scenario == "expert" else None
    offsets = {a: (torch.rand(n, 3, generator=generator) * 2 - 1) * STRESS_OFFSET for a in agents}
    done = {a: torch.zeros(n, dtype=torch.bool) for a in agents}
    low = {a: torch.full((n,), math.inf) for a in agents}
    for _ in range(steps):
        with torch.no_grad():
            if expert is not None:
                acts = expert.actions()
            elif scenario == "stress":
                acts = _stress_actions(core, offsets)
            else:
                acts = {a: policy(a, obs[a]) for a in agents}
            obs = _step(core, acts, tallies, done, low)
        if all(bool(d.all()) for d in done.values()):
            break
    for a in agents:
        tallies[a].episode_cbf_min += [float(v) for v in low[a]]


def _random_run(core, tallies, episodes, generator, seed, progress) -> None:
    """Random actions in `core`'s kitchens until `episodes` episodes have ended; a kitchen restarts once
    both robots' episodes are over."""
    agents = core.agents
    n = core.num_envs
    core.reset(seed=seed)
    done = {a: torch.zeros(n, dtype=torch.bool) for a in agents}
    low = {a: torch.full((n,), math.inf) for a in agents}
    ended = 0
    while ended < episodes:
        with torch.no_grad():
            _step(core, _random_actions(core, generator), tallies, done, low)
        over = torch.stack([done[a] for a in agents]).all(dim=0)
        if bool(over.any()):
            ended += int(over.sum())
            for a in agents:
                tallies[a].episode_cbf_min += [float(v) for v in low[a][over]]
                low[a][over] = math.inf
                done[a][over] = False
            core.reset(mask=over)
            if progress:
                progress(ended - 1, {a: t.cbf_min for a, t in tallies.items()})


RUN_OPTION_DROP = ("backend", "shield", "horizon", "num_envs", "batched")
"""Options of a run's evaluation that the safety scenario sets itself."""
PATH_ONLY = ("gain_noise",)
"""Training options that only the path backend takes (`run_options`)."""


def run_options(record: dict, backends) -> dict[str, dict]:
    """By backend, the environment options a saved run's policy was evaluated with there (its record's
    evaluation entries: the observation it reads, ``goal_features``, the automata's ``tighten`` and
    ``catch_up``, ``hold_orientation``, the knowledge base), less those the scenario sets itself
    (`RUN_OPTION_DROP`); where no evaluation has them, the training options (less the path level's
    own, `PATH_ONLY`, on another backend)."""
    out = {}
    for backend in backends:
        found = [e.get("options", {}) for e in record.get("evaluation", [])
                 if e.get("options", {}).get("backend", "robosuite") == backend]  # fmt: skip
        options = found[0] if found else record.get("config", {}).get("env_options", {})
        drop = RUN_OPTION_DROP + (PATH_ONLY if not found and backend != "path" else ())
        out[backend] = {k: v for k, v in options.items() if k not in drop}
    return out


def entry_key(scenario: str, backend: str, run: str | None = None) -> str:
    return f"{scenario}/{backend}" + (f"/{Path(run).as_posix()}" if run else "")


def write_entry(out: str | Path, key: str, entry: dict) -> None:
    """Merge one scenario's entry into the safety file `out` (atomically; other entries are kept)."""
    from tltl_bench.bench.records import read_json, write_json_atomic

    path = Path(out)
    data = read_json(path) if path.is_file() else {}
    data[key] = entry
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, dict(sorted(data.items())))


def format_table(data: dict) -> str:
    """The safety file as a markdown table: one row per entry and robot."""
    lines = [
        "| scenario | backend | robot | episodes | steps | trap transitions | least barrier | episodes below 0"
        " | interventions | mean correction | QP infeasible |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, e in data.items():
        for a, s in e["agents"].items():
            cbf = "—" if s["cbf_min"] is None else f"{s['cbf_min'] * 1000:.1f} mm"
            lines.append(
                f"| {key.split('/')[0]} | {e['backend']} | {a} | {s['episodes']} | {s['steps']:,} | {s['traps']}"
                f" | {cbf} | {s['episodes_below_zero']} | {s['intervention_rate']:.1%}"
                f" | {s['mean_correction']:.3f} | {s['infeasible_rate']:.3%} |"
            )
    return "\n".join(lines)


PLAN = (
    # (scenario, backend, episodes, num_envs, steps)
    ("expert", "robosuite", 30, 1, 800),
    ("stress", "robosuite", 30, 1, 300),
    ("expert", "path", 30, 1, 800),
    ("stress", "path", 30, 1, 300),
    ("random", "path", 7 * 4096, 4096, 400),
)
"""`tltl-bench safety`'s default plan: 30 robosuite episodes of the expert with noise and of the stress
scenario, the same in the path kitchen, and 7 × 4,096 random path episodes of 400 steps (about 11.5 M
shielded steps of each robot)."""


def run_plan(
    plan,
    out: str | Path,
    *,
    command: str,
    noise: float = 0.3,
    seed: int = 40_000,
    policy=None,
    run=None,
    env_options: dict[str, dict] | None = None,
    echo: Callable[[str], None] = print,
) -> dict:
    """Measure each (scenario, backend, episodes, num_envs, steps) of `plan` into the safety file `out`,
    skipping an entry the file holds for the same code and size; returns the file's data. `env_options`
    (by backend) go to `make`: a saved policy's environment options (`run_options`)."""
    from tltl_bench.bench.records import commit, fingerprint, read_json, versions

    path = Path(out)
    for scenario, backend, episodes, num_envs, steps in plan:
        key = entry_key(scenario, backend, run)
        code = {k: v for k, v in fingerprint("").items() if k != "method"}
        size = {"episodes": episodes, "num_envs": num_envs, "steps": steps, "seed": seed,
                "noise": noise if scenario == "expert" else None}  # fmt: skip
        old = (read_json(path) if path.is_file() else {}).get(key)
        if old and old.get("code") == code and all(old.get(k) == v for k, v in size.items()):
            echo(f"{key}: kept (made at {old.get('commit')} by this code)")
            continue
        echo(f"{key}: {episodes} episodes, {num_envs} at once, up to {steps} steps")
        made_at = commit()

        def progress(k, lows, key=key, episodes=episodes):
            text = ", ".join(
                f"{a} {v * 1000:.1f} mm" if math.isfinite(v) else f"{a} —" for a, v in lows.items()
            )
            echo(f"  {key}: {min(k + 1, episodes)}/{episodes} episodes; least barrier {text}")

        options = dict((env_options or {}).get(backend, {}))
        entry = measure(scenario, backend=backend, episodes=episodes, num_envs=num_envs, steps=steps,
                        noise=noise, seed=seed, policy=policy, progress=progress, **options)  # fmt: skip
        entry.update({"command": command, "commit": made_at, "code": code, "versions": versions(),
                      "made": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "run": run})  # fmt: skip
        write_entry(path, key, entry)
        echo(format_table({key: entry}))
    return read_json(path) if path.is_file() else {}
