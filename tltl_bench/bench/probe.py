"""Probing a policy FSPA state by FSPA state (paper Fig. 5): can it leave each stage, and how fast?

For each agent and each FSPA state q that is neither the trap nor accepting (and that the environment
can start in: `SpecCore.start_states`), `probe` starts `trials` randomised episodes in q with the world
consistent with it (the stage bank of `tltl_bench.envs.stages`) and at rest (a snapshot the expert left
mid-motion would otherwise carry the hand on, and a policy that does nothing could leave q by the
expert's momentum), runs the policy for `steps` steps
(paper: 200 for Jaco, 100 for Baxter) and records

* **success**: the share of trials that leave q for a state other than the trap, i.e. where the
  disjunction of q's outgoing non-trap guards has robustness > 0 at some step (the automaton's edge
  fires exactly when its guard's robustness is > 0);
* **steps**: the mean number of steps to leave, over the trials that did;
* for a **waiting state** (every clause of every outgoing non-trap guard needs a positive literal of
  the environment, a predicate the agent cannot act on, such as ``Cooked``), **still**: the share of
  trials whose mean control effort ‖a‖ over the steps spent in q stayed below `effort_threshold`.
  Waiting well is holding still while the environment brings the exit.

Every state of one agent is probed in one batched environment of (states × trials) kitchens. The other
agents act with the same policy. `tltl-bench plot probe RECORD.json` draws the heat map.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch

Policy = Callable[[str, torch.Tensor], torch.Tensor]

STEPS = {"jaco": 200, "baxter": 100}
"""Steps per probe trial by agent (the paper's); other agents get `DEFAULT_STEPS`."""
DEFAULT_STEPS = 200


def probe(
    policy: Policy,
    env_id: str,
    env_options: Mapping[str, object] | None = None,
    *,
    agents: tuple[str, ...] | None = None,
    trials: int = 30,
    steps: Mapping[str, int] | None = None,
    seed: int = 30_000,
    effort_threshold: float = 0.1,
) -> dict[str, list[dict]]:
    """Probe `policy` in every startable non-trap, non-accepting FSPA state of each agent.

    Returns ``{agent: [{"state": q, "guard": text, "waiting": bool, "success": rate, "steps": mean or
    None, "still": share or None}, ...]}``.
    """
    from tltl_bench.envs import make

    steps = {**STEPS, **dict(steps or {})}
    options = {k: v for k, v in dict(env_options or {}).items() if k not in ("num_envs", "batched")}
    probe_core = make(env_id, **options, num_envs=1)
    out: dict[str, list[dict]] = {}
    try:
        for agent in agents or probe_core.agents:
            states = [q for q in probe_core.start_states(agent)]
            if not states:
                out[agent] = []
                continue
            n = len(states) * trials
            horizon = steps.get(agent, DEFAULT_STEPS)
            core = make(env_id, **{**options, "horizon": horizon}, num_envs=n)
            try:
                out[agent] = _probe_agent(
                    core, policy, agent, states, trials, horizon, seed, effort_threshold
                )
            finally:
                close = getattr(core.world, "close", None)
                if close is not None:
                    close()
    finally:
        close = getattr(probe_core.world, "close", None)
        if close is not None:
            close()
    return out


def _probe_agent(core, policy, agent, states, trials, horizon, seed, effort_threshold) -> list[dict]:
    compiled = core.runtimes[agent].compiled
    n = core.num_envs
    start = torch.tensor(states, dtype=torch.long).repeat_interleave(trials)
    obs, _ = core.reset(seed=seed, initial_states={agent: start}, strict=True, at_rest=True)
    left_at = torch.full((n,), -1, dtype=torch.long)
    effort = torch.zeros(n)
    inside = torch.zeros(n)
    for t in range(horizon):
        with torch.no_grad():
            actions = {a: policy(a, obs[a]) for a in core.agents}
        obs, *_ = core.step(actions)
        here = left_at == -1  # still in q (−2: fell to the trap, which ends the trial)
        effort += here * torch.linalg.vector_norm(actions[agent], dim=1)
        inside += here.float()
        q = core.q[agent]
        left = here & (q != start) & ~compiled.is_trap[q]
        left_at = torch.where(left, torch.full_like(left_at, t + 1), left_at)
        stuck = here & compiled.is_trap[q]  # fell to the trap: never leaves (a failure)
        left_at = torch.where(stuck, torch.full_like(left_at, -2), left_at)
        if not bool((left_at == -1).any()):
            break
    out_mask, env_clause = _exits(compiled)
    rows = []
    for k, q in enumerate(states):
        sel = slice(k * trials, (k + 1) * trials)
        ok = left_at[sel] > 0
        exits = out_mask[q]
        waiting = bool(exits.any()) and bool(env_clause[exits].all())
        mean_effort = effort[sel] / inside[sel].clamp(min=1)
        rows.append(
            {
                "state": int(q),
                "guard": _guard_text(compiled, exits),
                "waiting": waiting,
                "success": float(ok.float().mean()),
                "steps": float(left_at[sel][ok].float().mean()) if bool(ok.any()) else None,
                "still": float((mean_effort < effort_threshold).float().mean()) if waiting else None,
            }
        )
    return rows


def _exits(compiled) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q, C) the clauses of each state's outgoing non-trap guards, and (C,) whether a clause needs a
    positive literal the agent cannot act on (an environment event)."""
    src = compiled.edge_src[compiled.clause_edge]
    dst = compiled.edge_dst[compiled.clause_edge]
    states = torch.arange(compiled.num_states)
    out_mask = (src[None] == states[:, None]) & (dst != src)[None] & ~compiled.is_trap[dst][None]
    env_clause = ((compiled.lit_sign > 0) & ~compiled.lit_actionable).any(dim=1)
    return out_mask, env_clause


def _guard_text(compiled, exits: torch.Tensor) -> str:
    """The disjunction of the clauses in `exits` (C,), safety literals left out, in words."""
    parts = []
    for i in torch.nonzero(exits).flatten().tolist():
        lits = [lit for lit in compiled.clauses[i] if lit.predicate.split("(")[0] not in _SAFETY]
        words = [("" if lit.positive else "not ") + lit.predicate for lit in lits]
        parts.append(" and ".join(words) if words else "true")
    return " or ".join(dict.fromkeys(parts)) if parts else "(none)"


_SAFETY = frozenset({"SafeBox", "AwayFromGrill", "Apart", "InReach", "Safe", "Inside"})
"""Predicates of the knowledge base's safety rules, left out of the guard labels (every clause has them)."""


__all__ = ["STEPS", "probe"]
