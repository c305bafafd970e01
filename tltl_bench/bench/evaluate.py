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

from tltl_bench.logic.robustness import robustness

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
) -> dict[str, AgentEvaluation]:
    """Run `trials` episodes of at most `steps` steps in parallel and score every agent.

    Args:
        policy: maps (agent, observations) to actions, batched over the trials.
        env_id: a registered environment.
        env_options: its options (shield, knowledge, backend, ...); `horizon` is set to `steps`.
        trials, steps, seed: the protocol (seeded, so every method meets the same initial conditions).
    """
    from tltl_bench.envs import make

    options = {**dict(env_options or {}), "num_envs": trials, "batched": True, "horizon": steps}
    core = make(env_id, **options)
    obs, _ = core.reset(seed=seed)
    agents = core.agents
    traces = {a: [core.values[a].clone()] for a in agents}
    done = {a: torch.zeros(trials, dtype=torch.bool) for a in agents}
    length = {a: torch.full((trials,), steps, dtype=torch.long) for a in agents}
    stats = {a: {"accepted": 0, "violations": 0, "min_cbf": np.inf, "interventions": 0, "fallbacks": 0}
             for a in agents}  # fmt: skip
    for t in range(steps):
        with torch.no_grad():
            actions = {}
            for a in agents:
                act = policy(a, obs[a])
                actions[a] = torch.where(done[a][:, None], torch.zeros_like(act), act)
        obs, _rew, term, trunc, info = core.step(actions)
        for a in agents:
            live = ~done[a]
            i = info[a]
            traces[a].append(core.values[a].clone())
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
        if all(bool(d.all()) for d in done.values()):
            break
    results = {}
    for a in agents:
        rt = core.runtimes[a]
        keys = rt.compiled.predicates
        values = torch.stack(traces[a], dim=1).numpy()  # (trials, T + 1, P)
        task = rt.spec.task
        rhos = []
        for k in range(trials):
            n = int(length[a][k]) + 1  # states s_0 .. s_len
            trace = {key: values[k, :n, j] for j, key in enumerate(keys)}
            rhos.append(float(robustness(task, trace)))
        s = stats[a]
        results[a] = AgentEvaluation(
            trials=trials,
            successes=sum(r > 0 for r in rhos),
            robustness=rhos,
            accepted=s["accepted"],
            violations=s["violations"],
            min_cbf=s["min_cbf"],
            shield_interventions=s["interventions"],
            shield_fallbacks=s["fallbacks"],
            steps=[int(x) for x in length[a]],
        )
    return results
