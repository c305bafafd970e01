"""The FSPA-augmented MDP: automaton transitions and the Eq. 11 reward, batched over N environments.

An FSPA is compiled once into tables (one row per DNF clause of every edge; per state, the clauses out of
it), so that a step for N environments is one pass over the literals of the clauses out of each
environment's current state, whatever the automaton's size (a loop over environments compiled with
numba: on CPU, a sequence of batched gathers and minima costs many passes over memory):

- clause robustness: min over the clause's literals of ±f(s) (a negated literal has robustness −f(s));
  a guard's robustness is the max over its clauses;
- transition: among the current state's outgoing edges, the one with the largest guard robustness, found
  as the edge of the most robust clause out of the state (for a deterministic FSPA exactly one guard is
  satisfied; the max also settles values that sit exactly on 0). Only the clauses out of each
  environment's current state are read.

**Reward** (paper Eq. 9–11). At state q let D(q) be the disjunction of the guards of the edges from q to
non-trap states other than q. The reward for (s_t, q_t) → s_{t+1} is

    r = max_i min_j ρ(s_{t+1}, ℓ_ij)     over the clauses i of D(q_t), j over the clause's ACTIONABLE literals

so non-actionable literals (the environment's: a customer is present) are filtered out of each clause's
min. (The paper writes L(p)·ρ with L(p) = 0 for a non-actionable predicate; taken literally that would
pin such a clause's min to 0, so we read it as filtering.) A clause whose non-actionable literals do not
all hold at s_{t+1} is *closed*: the agent cannot make it fire, whatever it does, so it takes no part.
If no clause of D(q_t) is open and has an actionable literal (q_t waits on the environment, or accepts),
then r = −‖a_t‖: stay put while waiting. (Without the gate, Baxter waiting for "a hot dog is ready and a
customer is present, and the plate untouched" would be paid for keeping away from the plate rather than
for keeping still.)

Every reward comes with an explanation: the edge it heads for, the clause, and the literal that decided it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numba
import numpy as np
import torch

from tltl_bench.logic.robustness import RHO_MAX
from tltl_bench.util import compiled

# Batches of at least this many environments are split across threads (`tltl_bench.util.compiled`).
_PARALLEL_MIN = 1024

Actionable = Mapping[str, bool] | Iterable[str] | Callable[[str], bool]


def _actionable_fn(actionable: Actionable | None) -> Callable[[str], bool]:
    if actionable is None:
        return lambda key: True
    if callable(actionable):
        return actionable
    if isinstance(actionable, Mapping):
        return lambda key: bool(actionable.get(key, False))
    names = set(actionable)
    return lambda key: key in names or key.split("(")[0] in names


@dataclass
class RewardInfo:
    """The reward of a batch of steps and why.

    Attributes:
        reward: (N,) the Eq. 11 reward.
        waiting: (N,) bool, True where the reward was −‖a‖ (no open clause with an actionable literal).
        clause: (N,) index of the deciding clause in `CompiledFSPA.clauses` (−1 when waiting).
        literal: (N,) position of the deciding literal within that clause (−1 when waiting).
    """

    reward: torch.Tensor
    waiting: torch.Tensor
    clause: torch.Tensor
    literal: torch.Tensor


class CompiledFSPA:
    """An FSPA as tensors, for batched transitions, rewards and explanations.

    Args:
        fspa: the automaton (`tltl_bench.automata.FSPA`).
        actionable: which predicate instances the agent can act on: a mapping key → bool, a set of keys
            or predicate names (``{"In"}`` covers ``In(A)``), or a function of the key. Default: all.
        predicates: the order of the predicate-value columns the caller will pass (default: the FSPA's
            own, sorted). Predicates the FSPA does not use may be included; they are ignored.
        device, dtype: where the tensors live (default: torch's default device, which
            `tltl_bench.envs.make(..., device=...)` sets while it builds an environment).
        task: the predicate instances the task formula itself names (default: all). Actionable ones are
            the agent's *task literals*: what a state's best task clause (`_advance_range`) is ranked
            by; a predicate only the knowledge base's rules name (a safe box) is the shield's to keep.
    """

    def __init__(
        self,
        fspa,
        actionable: Actionable | None = None,
        predicates: Iterable[str] | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        task: Iterable[str] | None = None,
    ) -> None:
        self.fspa = fspa
        self.device = torch.get_default_device() if device is None else torch.device(device)
        self.dtype = dtype
        self.predicates = tuple(predicates) if predicates is not None else tuple(fspa.predicates)
        col = {k: i for i, k in enumerate(self.predicates)}
        missing = [k for k in fspa.predicates if k not in col]
        if missing:
            raise ValueError(
                f"predicate columns missing for {missing}; columns given: {list(self.predicates)}"
            )
        is_act = _actionable_fn(actionable)
        self.actionable = tuple(bool(is_act(k)) for k in self.predicates)
        named = set(self.predicates if task is None else task)
        #: (P,) the agent's task literals' columns: actionable predicates the task formula names.
        self.task_column = torch.tensor(
            [a and k in named for k, a in zip(self.predicates, self.actionable)], dtype=torch.bool
        )

        self.num_states = len(fspa.states)
        self.trap = sorted(fspa.trap)
        edges = list(fspa.edges)
        self.edges = edges
        clauses: list[tuple] = []
        clause_edge: list[int] = []
        for e_idx, edge in enumerate(edges):
            for clause in edge.guard:
                clauses.append(tuple(clause))
                clause_edge.append(e_idx)
        self.clauses = clauses
        width = max((len(c) for c in clauses), default=0) or 1
        C = len(clauses)
        idx = torch.zeros(C, width, dtype=torch.long)
        sign = torch.zeros(C, width, dtype=dtype)
        act = torch.zeros(C, width, dtype=torch.bool)
        for i, clause in enumerate(clauses):
            for j, lit in enumerate(clause):
                idx[i, j] = col[lit.predicate]
                sign[i, j] = 1.0 if lit.positive else -1.0
                act[i, j] = self.actionable[col[lit.predicate]]
        self.lit_index = idx.to(self.device)
        self.lit_sign = sign.to(self.device)  # 0 marks padding
        self.lit_actionable = act.to(self.device)
        self.clause_edge = torch.tensor(clause_edge, dtype=torch.long, device=self.device)
        self.edge_src = torch.tensor([e.src for e in edges], dtype=torch.long, device=self.device)
        self.edge_dst = torch.tensor([e.dst for e in edges], dtype=torch.long, device=self.device)
        self.num_edges = len(edges)

        trap = set(fspa.trap)
        clause_src = self.edge_src[self.clause_edge] if C else torch.zeros(0, dtype=torch.long)
        clause_dst = self.edge_dst[self.clause_edge] if C else torch.zeros(0, dtype=torch.long)
        to_trap = torch.tensor(
            [int(d) in trap for d in clause_dst.tolist()], dtype=torch.bool, device=self.device
        )
        leaves = clause_dst != clause_src
        has_act = self.lit_actionable.any(dim=1)
        states = torch.arange(self.num_states, device=self.device)
        at = clause_src[None, :] == states[:, None]  # (Q, C): clause belongs to an edge out of q
        #: (Q, C) clauses of D(q) that carry an actionable literal: the clauses that give reward.
        self.progress_mask = at & leaves[None] & ~to_trap[None] & has_act[None]
        #: (Q, C) clauses of the guard into the trap: the ones the CBF shield keeps false.
        self.trap_mask = at & to_trap[None]
        #: (Q,) states with no clause the agent could ever act on: their reward is always −‖a‖.
        self.waits = ~self.progress_mask.any(dim=1)
        self.accepting = torch.zeros(self.num_states, dtype=torch.bool, device=self.device)
        self.accepting[list(fspa.accepting)] = True
        self.is_trap = torch.zeros(self.num_states, dtype=torch.bool, device=self.device)
        if self.trap:
            self.is_trap[self.trap] = True
        # Per state, the clauses of its outgoing edges, padded: a step reads only these, (N, K, L) values
        # instead of (N, C, L) for the whole automaton (C is in the hundreds for the cooking task).
        rows = [torch.nonzero(at[q]).flatten() for q in range(self.num_states)] if C else []
        width = max((len(r) for r in rows), default=0) or 1
        self.out_clause = torch.zeros(self.num_states, width, dtype=torch.long, device=self.device)
        self.out_valid = torch.zeros(self.num_states, width, dtype=torch.bool, device=self.device)
        for q, r in enumerate(rows):
            self.out_clause[q, : len(r)] = r
            self.out_valid[q, : len(r)] = True
        self._compile_kernel_tables()

    def _compile_kernel_tables(self) -> None:
        """The tables `_advance_range` reads: per state and out clause (`out_clause` order) the clause,
        its edge, whether it exists and whether it belongs to D(q) (gives reward); the literals of every
        clause, flattened; and each edge's destination."""
        clause = self.out_clause
        if self.clauses:
            edge = self.clause_edge[clause]
            progress = self.progress_mask.gather(1, clause) & self.out_valid
        else:
            edge = torch.zeros_like(clause)
            progress = torch.zeros_like(self.out_valid)
        # The literals of every clause, flattened (clause c's are lit_start[c]:lit_start[c + 1], in order).
        n_lit = (self.lit_sign != 0).sum(dim=1).tolist() if self.clauses else []
        width = self.lit_index.shape[1]
        cols = [int(i) for c, m in enumerate(n_lit) for i in self.lit_index[c, :m].tolist()]
        neg = [s < 0 for c, m in enumerate(n_lit) for s in self.lit_sign[c, :m].tolist()]
        act = [bool(a) for c, m in enumerate(n_lit) for a in self.lit_actionable[c, :m].tolist()]
        task = [bool(self.task_column[i]) for i in cols]
        host = compiled.host
        # The same tables for the tensor route (`_advance_tensors`), with each clause's literals padded
        # to the widest, on the automaton's device.
        real = self.lit_sign != 0
        task_lit = self.task_column.to(self.device)[self.lit_index] & real
        self._tensor_tables = (
            clause,
            edge,
            self.out_valid,
            progress,
            self.lit_index,
            self.lit_sign < 0,
            self.lit_actionable & real,
            ~self.lit_actionable & real,
            task_lit,
            task_lit & (self.lit_sign > 0),
            torch.tensor([m < width for m in n_lit], dtype=torch.bool, device=self.device),
            self.edge_dst if self.num_edges else torch.zeros(1, dtype=torch.long, device=self.device),
        )
        self._kernel_tables = (
            host(clause),
            host(edge),
            host(self.out_valid),
            host(progress),
            np.cumsum([0, *n_lit], dtype=np.int64),
            np.array(cols, dtype=np.int64),
            np.array(neg, dtype=np.bool_),
            np.array(act, dtype=np.bool_),
            # `literal_values` pads a clause shorter than the widest with RHO_MAX, which its min sees.
            np.array([m < width for m in n_lit], dtype=np.bool_),
            host(self.edge_dst if self.num_edges else torch.zeros(1, dtype=torch.long)),
            np.array(task, dtype=np.bool_),
        )

    def _advance(self, q: torch.Tensor, values: torch.Tensor):
        """One pass over the literals of the clauses out of q: (next states, edges, the best open
        clause's actionable min (−inf: none is open), that clause, its deciding literal, and the best
        task clause of D(q), open or not (the one whose least task literal is largest: the way out a
        waiting state is rewarded for), with that least literal, its position, and whether the clause
        has a positive task literal)."""
        if compiled.tensor_route(values):
            rho_max = float(np.asarray(RHO_MAX, dtype=str(values.dtype).removeprefix("torch.")))
            return _advance_tensors(values, q, self._tensor_tables, rho_max)
        vals = compiled.host(values)
        n = vals.shape[0]
        q_next, edge = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
        best, task_best = np.empty(n, dtype=vals.dtype), np.empty(n, dtype=vals.dtype)
        clause, literal = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
        task_clause, task_literal = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
        task_positive = np.empty(n, dtype=np.bool_)
        rho_max = float(np.asarray(RHO_MAX, dtype=vals.dtype))  # the pad as the values' dtype has it
        q_np = compiled.host(q, np.int64)
        out = (q_next, edge, best, clause, literal, task_clause, task_best, task_literal, task_positive)
        threads = compiled.chunks(n, _PARALLEL_MIN)
        if threads > 1:
            _advance_parallel(vals, q_np, self._kernel_tables, rho_max, out, threads)
        else:
            _advance_range(vals, q_np, self._kernel_tables, rho_max, out, 0, n)
        return compiled.back(*out, like=values)

    # -- robustness of literals, clauses and guards ---------------------------------------------------
    def literal_values(self, values: torch.Tensor, clauses: torch.Tensor | None = None) -> torch.Tensor:
        """Robustness of the literals of clauses (padding: +RHO_MAX).

        Args:
            values: (N, P) predicate values.
            clauses: (N, K) clause indices per environment, or None for every clause.

        Returns:
            (N, C, L) for every clause, or (N, K, L) for the given ones.
        """
        if clauses is None:
            lit = values[:, self.lit_index] * self.lit_sign
            sign = self.lit_sign
        else:
            n = clauses.shape[0]
            idx = self.lit_index[clauses]  # (N, K, L)
            sign = self.lit_sign[clauses]
            lit = values.gather(1, idx.reshape(n, -1)).reshape(idx.shape) * sign
        return torch.where(sign != 0, lit, torch.full_like(lit, RHO_MAX))

    # -- the product MDP ---------------------------------------------------------------------------------
    def steps_to_acceptance(self) -> torch.Tensor:
        """(Q,) the fewest edges from each state to an accepting state (inf where none is reachable: the
        trap)."""
        dist = torch.where(self.accepting, 0.0, torch.inf)
        src, dst = self.edge_src, self.edge_dst
        for _ in range(self.num_states):  # Bellman–Ford over unit-length edges
            relaxed = dist.clone().scatter_reduce(0, src, dist[dst] + 1, reduce="amin")
            if torch.equal(relaxed, dist):
                break
            dist = relaxed
        return dist

    def initial(self, n: int) -> torch.Tensor:
        """(n,) the initial FSPA state."""
        return torch.full((n,), self.fspa.initial, dtype=torch.long, device=self.device)

    def step(self, q: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Take one FSPA edge per environment: the edge of the out clause of q of largest robustness
        (the clause's min over its literals; ties go to the first clause in `out_clause` order).

        Args:
            q: (N,) current states.
            values: (N, P) predicate values at the state just reached, in `self.predicates` order.

        Returns:
            (N,) next states and (N,) the index of the edge taken.
        """
        q_next, edge, *_ = self._advance(q, values)
        return q_next, edge

    def advance(
        self, q: torch.Tensor, values_next: torch.Tensor, action: torch.Tensor
    ) -> tuple[RewardInfo, torch.Tensor, torch.Tensor]:
        """The Eq. 11 reward for (s_t, q_t) → s_{t+1} (`RewardInfo`) and `step` together, reading the
        literals once: (info, next states, edges). `q` is q_t, `values_next` the (N, P) predicate values
        at s_{t+1}, `action` the (N, A) action a_t (for −‖a‖ while waiting)."""
        q_next, edge, *rest = self._advance(q, values_next)
        return self._reward(*rest, action), q_next, edge

    def goal_clause(self, q: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """(N,) the clause the reward reads at (s, q), and where none is open the best task clause
        (`_advance`; −1 where D(q) has no task literal): the clause the goal features describe."""
        _, _, best, clause, _, task_clause, _, _, _ = self._advance(q, values)
        return torch.where(best > -torch.inf, clause, task_clause)

    def _reward(
        self, best, clause, literal, task_clause, task_best, task_literal, task_positive, action
    ) -> RewardInfo:
        # Only the clauses of D(q_t) count, and only the open ones: those whose environment literals
        # hold. An open clause of D(q) has an actionable literal, so a finite value: −inf means none
        # is open, and the agent waits (−‖a‖)... unless the best clause of D(q) by its task literals
        # (`_advance`) still has one to make true, or has one to keep true while the
        # environment's literal comes (Over(ketchup, bun) while the ketchup time runs): then the
        # least such literal's robustness is the reward, as if the clause were open. Only a clause
        # whose task literals are all negative and hold (stay away from the plate until the hot dog
        # is ready) leaves the agent waiting.
        waiting = best == -torch.inf
        use = waiting & (task_clause >= 0) & ((task_best <= 0) | task_positive)
        reward = torch.where(use, task_best, best)
        clause = torch.where(use, task_clause, clause)
        literal = torch.where(use, task_literal, literal)
        waiting = waiting & ~use
        effort = -torch.linalg.vector_norm(action.to(best.dtype), dim=-1)
        return RewardInfo(
            reward=torch.where(waiting, effort, reward), waiting=waiting, clause=clause, literal=literal
        )

    # -- explanations ------------------------------------------------------------------------------------
    def explain(self, q: int, info: RewardInfo, i: int, values_next: torch.Tensor | None = None) -> str:
        """One environment's reward in words: which edge, which clause, which literal decided it."""
        r = float(info.reward[i])
        if bool(info.waiting[i]):
            if bool(self.accepting[q]):
                return f"q{q} accepts: nothing left to do, reward −‖a‖ = {r:+.4g}"
            outs = [e for e in self.fspa.out_edges(q) if e.dst != q and e.dst not in self.fspa.trap]
            guards = " | ".join(self.fspa.guard_text(e) for e in outs) or "false"
            return f"q{q} waits on the environment ({guards}): reward −‖a‖ = {r:+.4g}"
        c = int(info.clause[i])
        edge = self.edges[int(self.clause_edge[c])]
        clause = self.clauses[c]
        lit = clause[int(info.literal[i])]
        lit_text = ("" if lit.positive else "!") + lit.predicate
        clause_text = " & ".join(("" if x.positive else "!") + x.predicate for x in clause) or "true"
        value = ""
        if values_next is not None:
            value = f" = {float(values_next[i, self.predicates.index(lit.predicate)] * (1 if lit.positive else -1)):+.4g}"
        return (
            f"q{q} → q{edge.dst} via clause `{clause_text}`: reward {r:+.4g} is ρ({lit_text}){value}, "
            "its least satisfied actionable literal"
        )

    def describe_state(self, q: int) -> str:
        """What state q is waiting for, in words (its outgoing non-trap guards)."""
        outs = [e for e in self.fspa.out_edges(q) if e.dst != q and e.dst not in self.fspa.trap]
        return " | ".join(self.fspa.guard_text(e) for e in outs) or "—"


@numba.njit(cache=True, nogil=True)
def _advance_range(values, q, tables, rho_max, out, start, stop):
    """Environments start:stop. Per environment i, over the out clauses k of q[i]: the transition (the
    edge of the clause of largest robustness: its min over literals, floored by RHO_MAX where
    `literal_values` pads it), the reward's best open clause of D(q) (largest min over actionable
    literals among the clauses whose environment literals hold) with the position of its least
    satisfied actionable literal, and the best clause of D(q) by its task literals, open or not
    (largest min over them) with that min and its position. Ties go to the first
    clause and literal, as ``max``/``min`` indices do."""
    (
        out_clause,
        out_edge,
        out_valid,
        out_progress,
        lit_start,
        lit_col,
        lit_neg,
        lit_act,
        padded,
        edge_dst,
        lit_task,
    ) = tables
    q_next, edge, best, clause, literal, task_clause, task_best, task_literal, task_positive = out
    K = out_clause.shape[1]
    for i in range(start, stop):
        qi = q[i]
        top, k_top = -np.inf, 0
        win, k_win, j_win = -np.inf, 0, 0
        t_win, k_t, j_t, t_pos = -np.inf, -1, -1, False
        for k in range(K):
            if not out_valid[qi, k]:
                continue
            c = out_clause[qi, k]
            act_min, env_min, task_min = np.inf, np.inf, np.inf
            all_min = rho_max if padded[c] else np.inf
            j_min, j_first, j_task = -1, -1, -1
            pos = False
            first = lit_start[c]
            for j in range(lit_start[c + 1] - first):
                v = values[i, lit_col[first + j]]
                if lit_neg[first + j]:
                    v = -v
                if lit_act[first + j]:
                    if j_first < 0:
                        j_first = j
                    if v < act_min:
                        act_min, j_min = v, j
                elif v < env_min:
                    env_min = v
                if lit_task[first + j]:
                    pos = pos or not lit_neg[first + j]
                    if v < task_min:
                        task_min, j_task = v, j
            all_min = min(all_min, act_min, env_min)
            if all_min > top:
                top, k_top = all_min, k
            if out_progress[qi, k] and env_min > 0 and act_min > win:
                win, k_win = act_min, k
                j_win = j_min if j_min >= 0 else max(j_first, 0)
            if out_progress[qi, k] and j_task >= 0 and task_min > t_win:
                t_win, k_t, j_t, t_pos = task_min, k, j_task, pos
        e = out_edge[qi, k_top]
        edge[i] = e
        q_next[i] = edge_dst[e]
        best[i] = win
        if win == -np.inf:
            clause[i], literal[i] = -1, -1
        else:
            clause[i], literal[i] = out_clause[qi, k_win], j_win
        task_best[i] = t_win
        task_positive[i] = t_pos
        if k_t < 0:
            task_clause[i], task_literal[i] = -1, -1
        else:
            task_clause[i], task_literal[i] = out_clause[qi, k_t], j_t


@numba.njit(cache=True, nogil=True, parallel=True)
def _advance_parallel(values, q, tables, rho_max, out, chunks):
    n = values.shape[0]
    per = (n + chunks - 1) // chunks
    for ch in numba.prange(chunks):
        start = ch * per
        stop = min(n, start + per)
        if start < stop:
            _advance_range(values, q, tables, rho_max, out, start, stop)


def _scan(x: torch.Tensor, mask: torch.Tensor, lowest: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """What a loop over the last axis keeps when it takes an entry of `mask` strictly below (`lowest`)
    or above the least (greatest) so far, starting from +inf (−inf): that value and its index, the
    first of equal ones (+inf (−inf) and −1 where no entry qualifies; NaN never does). The value is read
    at the index, so that the sign of a zero is the loop's."""
    start = torch.inf if lowest else -torch.inf
    ok = mask & ((x < start) if lowest else (x > start))  # NaN and the start value never qualify
    masked = torch.where(ok, x, start)
    extreme = masked.amin(dim=-1, keepdim=True) if lowest else masked.amax(dim=-1, keepdim=True)
    at = compiled.first_index(ok & (masked == extreme))
    value = x.gather(-1, at.clamp(min=0)[..., None])[..., 0]
    return torch.where(at >= 0, value, start), at


def _pick(t: torch.Tensor, at: torch.Tensor) -> torch.Tensor:
    """t[i, at[i]] for (N, K) t and (N,) at ≥ 0."""
    return t.gather(1, at[:, None])[:, 0]


def _advance_tensors(values, q, tables, rho_max):
    """`_advance_range` as batched tensor formulas over every environment at once (the tensor route:
    no value leaves the device), with the same results bit for bit: the same mins and maxes, the same
    ties (the first clause and literal), the same NaN rule (a NaN literal is passed over)."""
    (out_clause, out_edge, out_valid, out_progress, lit_col, lit_neg, lit_act, lit_env, lit_task,
     lit_pos, padded, edge_dst) = tables  # fmt: skip
    n, (K, L) = values.shape[0], (out_clause.shape[1], lit_col.shape[1])
    c = out_clause.index_select(0, q)  # (N, K) the clauses out of each environment's state
    flat = c.reshape(-1)

    def per_literal(table: torch.Tensor) -> torch.Tensor:
        return table.index_select(0, flat).reshape(n, K, L)

    v = values.gather(1, per_literal(lit_col).reshape(n, K * L)).reshape(n, K, L)
    v = torch.where(per_literal(lit_neg), -v, v)
    act, env, task = per_literal(lit_act), per_literal(lit_env), per_literal(lit_task)
    act_min, j_min = _scan(v, act, lowest=True)  # (N, K)
    env_min, _ = _scan(v, env, lowest=True)
    task_min, j_task = _scan(v, task, lowest=True)
    j_first = compiled.first_index(act)
    positive = per_literal(lit_pos).any(dim=-1)
    pad = torch.where(padded.index_select(0, flat).reshape(n, K), rho_max, torch.inf).to(v.dtype)
    all_min = torch.minimum(torch.minimum(pad, act_min), env_min)
    valid = out_valid.index_select(0, q)
    progress = out_progress.index_select(0, q)
    _, k_top = _scan(all_min, valid, lowest=False)
    win, k_win = _scan(act_min, progress & (env_min > 0), lowest=False)
    t_win, k_t = _scan(task_min, progress & (j_task >= 0), lowest=False)
    k_top, kw, kt = k_top.clamp(min=0), k_win.clamp(min=0), k_t.clamp(min=0)
    edge = _pick(out_edge.index_select(0, q), k_top)
    q_next = edge_dst.index_select(0, edge)
    j_at = _pick(j_min, kw)
    j_win = torch.where(j_at >= 0, j_at, _pick(j_first, kw).clamp(min=0))
    none = k_win < 0
    clause = torch.where(none, -1, _pick(c, kw))
    literal = torch.where(none, -1, j_win)
    no_task = k_t < 0
    task_clause = torch.where(no_task, -1, _pick(c, kt))
    task_literal = torch.where(no_task, -1, _pick(j_task, kt))
    task_positive = ~no_task & _pick(positive, kt)
    return q_next, edge, win, clause, literal, task_clause, t_win, task_literal, task_positive
