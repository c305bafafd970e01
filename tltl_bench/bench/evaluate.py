"""The evaluation protocol: trials of a fixed length, success iff the trajectory's TLTL robustness > 0.

The paper's protocol: each final policy runs 30 trials of 400 steps with randomised initial conditions;
a trial succeeds iff the robustness of its trajectory s_0..s_T against the agent's task specification is
positive. That is the TLTL robustness of the recorded predicate values, not only FSPA acceptance. An
agent's trajectory ends where its episode ends (acceptance, the trap, or the last step).

Success is all or nothing; each trial also records how far it got (`tltl_bench.rl.runtime.TaskProgress`):
the task automaton's stages it passed from the task's start, and the first step it entered each state.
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
    progress: list[float] = field(default_factory=list)
    stage: list[int] = field(default_factory=list)
    stages: int = 0
    entered: list[dict[int, int]] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return self.successes / self.trials if self.trials else 0.0

    @property
    def mean_progress(self) -> float:
        return float(np.mean(self.progress)) if self.progress else 0.0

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
            "progress": self.progress,
            "mean_progress": self.mean_progress,
            "stage": self.stage,
            "stages": self.stages,
            "entered": [{str(q): t for q, t in e.items()} for e in self.entered],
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
    workers: int = 1,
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
        workers: with ``batch`` < ``trials``, run the batches in this many processes at once (the
            robosuite kitchen steps one world on one core). Each process builds its own environment and
            runs whole batches from their own seeds, so the results are those of one process; `policy`
            must then pickle (a trained policy's ``act`` does).
    """
    if partner not in (None, "expert"):
        raise ValueError(f"partner must be None or 'expert', got {partner!r}")
    if partner == "expert":
        from tltl_bench.algos.demos import EXPERTS

        if env_id not in EXPERTS:
            raise ValueError(f"{env_id} has no scripted expert to play the partners")
        from tltl_bench.envs import make as _make

        probe_core = _make(env_id, **{**dict(env_options or {}), "num_envs": 1})
        agents = probe_core.agents
        close = getattr(probe_core.world, "close", None)
        if close is not None:
            close()
        if len(agents) > 1:
            if workers > 1 and batch is not None and batch < trials:  # every agent's trials in one pool
                jobs = [(a, s, limit) for a in agents for s, limit in _batches(trials, batch, seed)]
                options = _options(env_options, batch, steps)
                runs = _in_workers(policy, env_id, options, steps, jobs, workers)
                return {a: _score([r[a] for (b, _, _), r in zip(jobs, runs) if b == a]) for a in agents}
            out = {}
            for agent in agents:
                res = evaluate(policy, env_id, env_options, trials=trials, steps=steps, seed=seed,
                               batch=batch, partner=None, workers=workers, _alone=agent)  # fmt: skip
                out[agent] = res[agent]
            return out
    batch = trials if batch is None else max(1, min(int(batch), trials))
    options = _options(env_options, batch, steps)
    if workers > 1 and batch < trials:
        jobs = [(_alone, s, limit) for s, limit in _batches(trials, batch, seed)]
        runs = _in_workers(policy, env_id, options, steps, jobs, workers)
        agents = tuple(runs[0])
    else:
        core, policy = _core_and_policy(env_id, options, policy, _alone)
        agents = core.agents
        runs = []
        try:
            if batch == trials:
                runs.append(_episodes(core, policy, steps, seed))
            else:
                from tqdm import tqdm

                batches = _batches(trials, batch, seed)
                for s, limit in tqdm(
                    batches, desc=f"  evaluate {env_id}", unit="trial", leave=False, disable=None
                ):
                    runs.append(_episodes(core, policy, steps, s, limit=limit))
        finally:
            _close(core)
    return {a: _score([r[a] for r in runs]) for a in agents}


def _options(env_options: Mapping[str, object] | None, batch: int, steps: int) -> dict:
    return {**dict(env_options or {}), "num_envs": batch, "horizon": steps}


def _batches(trials: int, batch: int, seed: int) -> list[tuple[int, int]]:
    """(seed, trials) of each batch: batch k·`batch` is reset with ``seed + k·batch``."""
    return [(seed + k, min(batch, trials - k)) for k in range(0, trials, batch)]


def _score(stats: list[dict]) -> AgentEvaluation:
    """One agent's `AgentEvaluation` from the `_episodes` counters of its batches."""
    return AgentEvaluation(
        trials=sum(len(x["rhos"]) for x in stats),
        successes=sum(sum(r > 0 for r in x["rhos"]) for x in stats),
        robustness=[r for x in stats for r in x["rhos"]],
        accepted=sum(x["accepted"] for x in stats),
        violations=sum(x["violations"] for x in stats),
        min_cbf=min(x["min_cbf"] for x in stats),
        shield_interventions=sum(x["interventions"] for x in stats),
        shield_fallbacks=sum(x["fallbacks"] for x in stats),
        steps=[n for x in stats for n in x["steps"]],
        progress=[p for x in stats for p in x["progress"].progress],
        stage=[k for x in stats for k in x["progress"].stage],
        stages=stats[0]["progress"].stages if stats else 0,
        entered=[e for x in stats for e in x["progress"].entered],
    )


def _core_and_policy(env_id: str, options: Mapping[str, object], policy: Policy, alone: str | None):
    """The evaluation's environment, and the policy that plays it: `policy` for every agent, or for
    `alone` only with the scripted expert playing everyone else."""
    from tltl_bench.envs import make

    core = make(env_id, **options)
    if alone is None:
        return core, policy
    from tltl_bench.algos.demos import EXPERTS

    expert = EXPERTS[env_id]()[0](core)

    def play(agent, obs):
        return policy(agent, obs) if agent == alone else expert.act(agent)

    return core, play


def _close(core) -> None:
    close = getattr(core.world, "close", None)
    if close is not None:
        close()


_WORKER: dict = {}  # in an evaluation worker process: its environments and policies, by `alone`


def _worker_init(policy: Policy, env_id: str, options: dict) -> None:
    torch.set_num_threads(1)  # one world per core
    _WORKER.update(policy=policy, env_id=env_id, options=options, cores={})


def _worker_batch(alone: str | None, steps: int, seed: int, limit: int) -> dict:
    cores = _WORKER["cores"]
    if alone not in cores:
        cores[alone] = _core_and_policy(_WORKER["env_id"], _WORKER["options"], _WORKER["policy"], alone)
    core, policy = cores[alone]
    return _episodes(core, policy, steps, seed, limit=limit)


def _in_workers(policy: Policy, env_id: str, options: Mapping[str, object], steps: int,
                jobs: list[tuple[str | None, int, int]], workers: int) -> list[dict]:  # fmt: skip
    """`_episodes` of each job ``(alone, seed, limit)`` (see `evaluate`), in `workers` spawned
    processes; the results in the jobs' order."""
    import multiprocessing
    import pickle
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    try:
        pickle.dumps(policy)
    except Exception as exc:  # a lambda or a closure
        raise ValueError(f"evaluating in {workers} processes needs a policy that pickles: {exc}") from None
    context = multiprocessing.get_context("spawn")  # no fork of a process that holds torch threads
    workers = min(workers, len(jobs))
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init,
                             initargs=(policy, env_id, dict(options))) as pool:  # fmt: skip
        futures = [pool.submit(_worker_batch, alone, steps, s, limit) for alone, s, limit in jobs]
        results = []
        with tqdm(total=len(futures), desc=f"  evaluate {env_id} ({workers} processes)", unit="trial",
                  leave=False, disable=None) as bar:  # fmt: skip
            for fut in futures:  # in order; the bar advances as each finishes
                results.append(fut.result())
                bar.update(1)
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
        stats[a]["progress"] = core.runtimes[a].task_progress(values, length[a][:limit])
        stats[a]["steps"] = [int(x) for x in length[a][:limit]]
    return stats
