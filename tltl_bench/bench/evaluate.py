"""The evaluation protocol: trials of a fixed length, success iff the trajectory's TLTL robustness > 0.

The paper's protocol: each final policy runs 30 trials of 400 steps with randomised initial conditions;
a trial succeeds iff the robustness of its trajectory s_0..s_T against the agent's task specification is
positive. That is the TLTL robustness of the recorded predicate values, not only FSPA acceptance. An
agent's trajectory ends where its episode ends (acceptance, the trap, or the last step).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import torch

from tltl_bench.envs.core import act_until_done

Policy = Callable[[str, torch.Tensor], torch.Tensor]  # (agent, obs (N, D)) -> action (N, A)


@dataclass
class AgentEvaluation:
    """One agent's results over the trials."""

    trials: int
    successes: int
    robustness: list[float]
    accepted: int
    violations: int
    min_cbf: float
    shield_interventions: int
    shield_fallbacks: int
    steps: list[int] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return self.successes / self.trials if self.trials else 0.0

    def to_dict(self) -> dict:
        return {
            "trials": self.trials,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "robustness": self.robustness,
            "accepted": self.accepted,
            "violations": self.violations,
            "min_cbf": self.min_cbf if np.isfinite(self.min_cbf) else None,
            "shield_interventions": self.shield_interventions,
            "shield_fallbacks": self.shield_fallbacks,
            "steps": self.steps,
        }


def evaluate(
    policy: Policy,
    env_id: str,
    env_options: Mapping[str, object] | None = None,
    *,
    trials: int = 30,
    steps: int = 400,
    seed: int = 10_000,
    batch: int | None = None,
    partner: str | None = None,
    _alone: str | None = None,
) -> dict[str, AgentEvaluation]:
    """Run `trials` episodes of at most `steps` steps and score every agent.

    Args:
        policy: maps (agent, observations) to actions, batched over the trials.
        env_id: a registered environment.
        env_options: its options (shield, knowledge, backend, ...); `horizon` is set to `steps`.
        trials, steps, seed: the protocol (seeded, so every method meets the same initial conditions).
        batch: environments run at once (default: all trials in one batched environment, reset with
            `seed`). ``batch=1`` runs the trials one after another in one environment reset with seeds
            ``seed, seed + 1, …`` (an environment that simulates one world at a time: the robosuite
            kitchen), with a progress bar on a terminal.
        partner: None (every agent runs `policy` at once) or ``"expert"``: each agent is evaluated in
            its own trials with the other agents played by the environment's scripted expert
            (`tltl_bench.algos.demos.EXPERTS`), so that one agent's score does not hang on another's
            (Baxter can serve only once Jaco has cooked).
    """
    if partner not in (None, "expert"):
        raise ValueError(f"partner must be None or 'expert', got {partner!r}")
    if partner == "expert":
        from tltl_bench.algos.demos import EXPERTS

        if env_id not in EXPERTS:
            raise ValueError(f"{env_id} has no scripted expert to play the partners")
        from tltl_bench.envs import make as _make

        probe_core = _make(env_id, **{**dict(env_options or {}), "num_envs": 1, "batched": True})
        agents = probe_core.agents
        close = getattr(probe_core.world, "close", None)
        if close is not None:
            close()
        if len(agents) > 1:
            out = {}
            for agent in agents:
                res = evaluate(policy, env_id, env_options, trials=trials, steps=steps, seed=seed,
                               batch=batch, partner=None, _alone=agent)  # fmt: skip
                out[agent] = res[agent]
            return out
    from tltl_bench.envs import make

    batch = trials if batch is None else max(1, min(int(batch), trials))
    options = {**dict(env_options or {}), "num_envs": batch, "batched": True, "horizon": steps}
    core = make(env_id, **options)
    if _alone is not None:  # `_alone` runs `policy`, the expert plays everyone else
        from tltl_bench.algos.demos import EXPERTS

        expert = EXPERTS[env_id]()[0](core)
        own = policy

        def policy(agent, obs):
            return own(agent, obs) if agent == _alone else expert.act(agent)

    runs = []
    try:
        if batch == trials:
            runs.append(_episodes(core, policy, steps, seed))
        else:
            from tqdm import tqdm

            starts = range(0, trials, batch)
            for k in tqdm(starts, desc=f"  evaluate {env_id}", unit="trial", leave=False, disable=None):
                runs.append(_episodes(core, policy, steps, seed + k, limit=min(batch, trials - k)))
    finally:
        close = getattr(core.world, "close", None)
        if close is not None:
            close()
    results = {}
    for a in core.agents:
        stats = [r[a] for r in runs]
        results[a] = AgentEvaluation(
            trials=trials,
            successes=sum(sum(r > 0 for r in x["rhos"]) for x in stats),
            robustness=[r for x in stats for r in x["rhos"]],
            accepted=sum(x["accepted"] for x in stats),
            violations=sum(x["violations"] for x in stats),
            min_cbf=min(x["min_cbf"] for x in stats),
            shield_interventions=sum(x["interventions"] for x in stats),
            shield_fallbacks=sum(x["fallbacks"] for x in stats),
            steps=[n for x in stats for n in x["steps"]],
        )
    return results


def _episodes(core, policy: Policy, steps: int, seed: int, limit: int | None = None) -> dict[str, dict]:
    """One batch of episodes from ``core.reset(seed)``; per agent the robustness of each of the first
    `limit` trajectories and the counters of `AgentEvaluation`."""
    n = core.num_envs
    limit = n if limit is None else limit
    obs, _ = core.reset(seed=seed)
    agents = core.agents
    # the world's own predicate values: a core that tightens predicates for its agents' automata
    # (`SpecCore` ``tighten``) is still scored on the task's predicates
    traces = {a: [core.world_values(a).clone()] for a in agents}
    done = {a: torch.zeros(n, dtype=torch.bool) for a in agents}
    length = {a: torch.full((n,), steps, dtype=torch.long) for a in agents}
    live_rows = torch.arange(n) < limit
    stats = {a: {"accepted": 0, "violations": 0, "min_cbf": np.inf, "interventions": 0, "fallbacks": 0}
             for a in agents}  # fmt: skip
    for t in range(steps):
        with torch.no_grad():
            actions = act_until_done(lambda a, obs=obs: policy(a, obs[a]), agents, done)
        obs, _rew, term, trunc, info = core.step(actions)
        for a in agents:
            live = ~done[a] & live_rows
            i = info[a]
            traces[a].append(core.world_values(a).clone())
            s = stats[a]
            s["accepted"] += int((i.accepted & live & term[a]).sum())
            s["violations"] += int((i.violated & live).sum())
            cbf = i.cbf_min[live]
            if cbf.numel():
                s["min_cbf"] = min(s["min_cbf"], float(cbf.min()))
            s["interventions"] += int((i.shield_intervened & live).sum())
            s["fallbacks"] += int((i.shield_fallback & live).sum())
            ended = live & (term[a] | trunc[a])
            length[a] = torch.where(ended, torch.full_like(length[a], t + 1), length[a])
            done[a] = done[a] | term[a] | trunc[a]
        if all(bool(d[live_rows].all()) for d in done.values()):
            break
    for a in agents:
        values = torch.stack(traces[a], dim=1)[:limit]  # (limit, T + 1, P)
        stats[a]["rhos"] = core.runtimes[a].trajectory_robustness(values, length[a][:limit])
        stats[a]["steps"] = [int(x) for x in length[a][:limit]]
    return stats
