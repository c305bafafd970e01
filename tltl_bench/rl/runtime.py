"""One agent's specification at run time: its FSPA, reward and shield, batched over N environments.

`AgentRuntime` is what an environment holds per agent. It knows nothing of the world: the environment
passes predicate values (and, for the shield, their gradients with respect to the action).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from tltl_bench.automata import build_fspa
from tltl_bench.logic.kb import KnowledgeBase
from tltl_bench.logic.spec import Spec
from tltl_bench.rl.product import Actionable, CompiledFSPA, RewardInfo
from tltl_bench.rl.shield import CBFShield, ShieldConfig, ShieldResult
from tltl_bench.util.lazy import DeferredFields


@dataclass
class TaskProgress:
    """How far trajectories got through the task's automaton from the task's start.

    The automaton is the task's with the knowledge base's facts and without its rules (the same for
    every method, as success is: a fact holds in every world, and without them a task can finish several
    stages on one edge, e.g. three regions visited in one step), run on the trajectory's predicate
    values from its initial state. A trajectory's *stage* is the number of edges it gained towards
    acceptance at its deepest (the state nearest to acceptance it reached, by
    `CompiledFSPA.steps_to_acceptance`; the trap does not count). Its *progress* is the stage over
    `stages`, the initial state's distance (1.0 for an accepted trajectory, and where that distance is
    0).

    Attributes:
        progress: per trajectory, in [0, 1].
        stage: per trajectory, the edges gained.
        stages: the initial state's distance to acceptance.
        entered: per trajectory, each automaton state it entered and the first step t at which it was in
            it (after reading s_0 … s_t).
    """

    progress: list[float]
    stage: list[int]
    stages: int
    entered: list[dict[int, int]]


@dataclass
class StepResult(DeferredFields):
    """One batched step of an agent's product MDP.

    Attributes:
        q_next: (N,) FSPA state after the step.
        edge: (N,) the FSPA edge taken.
        reward: (N,) reward (Eq. 11; at an unshielded violation, the most negative CBF value).
        info: the reward's explanation data.
        accepted: (N,) q_next is accepting.
        violated: (N,) q_next is the trap (a specification-violating transition happened).
        cbf_values: (N, K) the barriers of q_t's trap guard at s_{t+1} (NaN in unused slots): all > 0
            iff no trap edge fired; made when first read.
        cbf_min: (N,) their minimum (+inf where q_t has no trap edge).
    """

    q_next: torch.Tensor
    edge: torch.Tensor
    reward: torch.Tensor
    info: RewardInfo
    accepted: torch.Tensor
    violated: torch.Tensor
    cbf_values: torch.Tensor | Callable[[], torch.Tensor]
    cbf_min: torch.Tensor

    _deferred = ("cbf_values",)  # a batched trainer reads cbf_min only


class AgentRuntime:
    """An agent's FSPA-augmented MDP and CBF shield.

    Args:
        spec: the agent's loaded spec.
        predicates: the order of the predicate-value columns the environment provides.
        actionable: which predicate instances the agent can act on (see `CompiledFSPA`).
        knowledge: use the knowledge base (rules conjoined, facts pruning the automaton).
        shield: a `ShieldConfig` to shield actions, or None for none (CBF values are still reported).
        device: where the tensors live (default: torch's default device, as for `CompiledFSPA`).
    """

    def __init__(
        self,
        spec: Spec,
        predicates,
        actionable: Actionable | None = None,
        knowledge: bool = True,
        shield: ShieldConfig | None = None,
        device: torch.device | str | None = None,
        shield_defaults: ShieldConfig | None = None,
    ) -> None:
        if spec.task is None:
            raise ValueError(f"{spec.path or spec.name} defines no task")
        self.spec = spec
        self.knowledge = knowledge
        self.fspa = build_fspa(spec.task, spec.knowledge if knowledge else None)
        task = spec.predicate_keys(with_knowledge=False)
        self.compiled = CompiledFSPA(self.fspa, actionable, predicates, device=device, task=task)
        self.shield = CBFShield(self.compiled, shield or shield_defaults or ShieldConfig())
        self._task_compiled: CompiledFSPA | None = None  # task ∧ facts (`task_progress`)

    @property
    def num_states(self) -> int:
        return self.compiled.num_states

    def one_hot(self, q: torch.Tensor) -> torch.Tensor:
        """(N, Q) one-hot encoding of FSPA states, the automaton part of an observation."""
        out = torch.zeros(q.shape[0], self.num_states, dtype=torch.float32, device=q.device)
        return out.scatter_(1, q[:, None], 1.0)

    def filter(self, q, action, values_t, values_pred, jac_pred) -> ShieldResult:
        """The shield's correction of an action (call only when `shielded`)."""
        return self.shield.correct(q, action, values_t, values_pred, jac_pred)

    def step(self, q: torch.Tensor, values_next: torch.Tensor, action: torch.Tensor) -> StepResult:
        """Advance the product MDP on the predicate values of s_{t+1}, given the executed action."""
        c = self.compiled
        info, q_next, edge = c.advance(q, values_next, action)
        violated = c.is_trap.index_select(0, q_next) & ~c.is_trap.index_select(0, q)
        h, cbf_min = self.shield.barriers_at(q, values_next, lazy=True)
        reward = info.reward
        # A violation ends the episode with the most negative barrier value as its reward.
        penalty = torch.where(torch.isfinite(cbf_min), cbf_min, -1.0).clamp(max=0.0)
        reward = torch.where(violated, penalty, reward)
        return StepResult(
            q_next=q_next,
            edge=edge,
            reward=reward,
            info=info,
            accepted=c.accepting.index_select(0, q_next),
            violated=violated,
            cbf_values=h,
            cbf_min=cbf_min,
        )

    def task_progress(self, values: torch.Tensor, lengths) -> TaskProgress:
        """The `TaskProgress` of each trajectory: `values` and `lengths` as in `trajectory_robustness`."""
        if self._task_compiled is None:
            kb = self.spec.knowledge
            facts = KnowledgeBase(facts=kb.facts) if kb is not None and kb.facts else None
            task_only = build_fspa(self.spec.task, facts)
            self._task_compiled = CompiledFSPA(task_only, predicates=self.compiled.predicates)
        c = self._task_compiled
        dist = c.steps_to_acceptance()
        n, steps = values.shape[0], values.shape[1]
        lengths = torch.as_tensor(lengths, dtype=torch.long).reshape(n)
        q = c.initial(n)
        total = int(dist[c.fspa.initial])
        best = torch.full((n,), float(total))
        first = torch.full((n, c.num_states), -1, dtype=torch.long)
        rows = torch.arange(n)
        for t in range(min(steps, int(lengths.max()) + 1) if n else 0):
            live = lengths >= t
            q = torch.where(live, c.step(q, values[:, t].to(c.dtype))[0], q)
            new = live & (first[rows, q] < 0)
            first[rows[new], q[new]] = t
            d = dist[q]
            best = torch.where(live & torch.isfinite(d), torch.minimum(best, d), best)
        stage = (total - best).to(torch.long)
        progress = stage.float() / total if total > 0 else torch.ones(n)
        entered = [
            {int(k): int(first[i, k]) for k in torch.nonzero(first[i] >= 0).flatten()} for i in range(n)
        ]
        return TaskProgress(progress.tolist(), stage.tolist(), total, entered)

    def trajectory_robustness(self, values: torch.Tensor, lengths) -> list[float]:
        """The TLTL robustness of each trajectory against the agent's task (the benchmark's success
        criterion: > 0): `values` (n, T + 1, P) the predicate values of s_0 … s_T in the columns of
        `compiled.predicates`, `lengths` (n,) the steps of each trajectory (it reads s_0 … s_len)."""
        from tltl_bench.logic.robustness import robustness

        keys = self.compiled.predicates
        array = values.detach().cpu().numpy()
        out = []
        for k, m in enumerate(torch.as_tensor(lengths).tolist()):
            trace = {key: array[k, : int(m) + 1, j] for j, key in enumerate(keys)}
            out.append(float(robustness(self.spec.task, trace)))
        return out
