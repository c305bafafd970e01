"""The FSPA-augmented MDP: automaton transitions and the Eq. 11 reward, batched over N environments.

An FSPA is compiled once into tensors (one row per DNF clause of every edge), so that a step for N
environments is a handful of tensor operations whatever the automaton's size:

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

import torch

from tltl_bench.logic.robustness import RHO_MAX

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
        device, dtype: where the tensors live.
    """

    def __init__(
        self,
        fspa,
        actionable: Actionable | None = None,
        predicates: Iterable[str] | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        self.fspa = fspa
        self.device = torch.device(device)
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
        self._compile_out_tables()

    def _compile_out_tables(self) -> None:
        """Per-state gather tables of the literals of the clauses out of each state (see `advance`).

        A step needs, per environment and out clause of its state, the min of the clause's actionable
        literals (the reward), the min of its non-actionable ones (the clause is open when it is > 0) and
        the min of all (the transition: the smaller of the two, and RHO_MAX where `literal_values` pads).
        Both kinds of literal come from one gather of the columns of ``[values, −values, +inf]`` by a
        per-state table, so signs and masks cost no pass of their own. Each kind has its own layout: the
        clauses with several literals of that kind, padded to the longest and stored literal-major (their
        min is then a chain of elementwise minima: a short inner reduction is far slower on CPU), then a
        slot for each clause with one literal of the kind (most: a trap guard's clauses, the environment
        part of a clause), then one +inf slot shared by the clauses with none. A step thus reads about the
        real literals rather than (K, L) padded rows. `_out_perm` puts the clause values back in
        `out_clause` order, so that ties go to the same clause as with `literal_values`.
        """
        P, Q, K = len(self.predicates), self.num_states, self.out_clause.shape[1]
        inf_col = 2 * P
        width = self.lit_index.shape[1]
        idx, sign, act = self.lit_index.tolist(), self.lit_sign.tolist(), self.lit_actionable.tolist()
        out, valid = self.out_clause.tolist(), self.out_valid.tolist()

        def literals(c: int, actionable: bool) -> list[tuple[int, int]]:
            """(column of ±values, position in the clause) of the literals of one kind of clause c."""
            return [(idx[c][j] + (P if sign[c][j] < 0 else 0), j)
                    for j in range(width) if sign[c][j] != 0 and act[c][j] == actionable]  # fmt: skip

        tables, perms, layouts = [], [], []
        for actionable in (True, False):
            lits = [
                [literals(out[q][k], actionable) if valid[q][k] else [] for k in range(K)] for q in range(Q)
            ]
            multi = [[k for k in range(K) if len(lits[q][k]) > 1] for q in range(Q)]
            km = max(len(m) for m in multi)
            lm = max((len(lits[q][k]) for q in range(Q) for k in multi[q]), default=0)
            # Clauses with one literal of the kind get a slot each; those with none share the last slot
            # (a +inf column).
            one = [[k for k in range(K) if len(lits[q][k]) == 1] for q in range(Q)]
            ks = max(len(o) for o in one) + 1
            table = torch.full((Q, km * lm + ks), inf_col, dtype=torch.long)
            perm = torch.full((Q, K), km + ks - 1, dtype=torch.long)
            where = torch.zeros(Q, km + ks, max(lm, 1), dtype=torch.long)  # layout slot → clause position
            for q in range(Q):
                singles = one[q]
                for slot, k in enumerate(multi[q]):
                    perm[q, k] = slot
                    for i, (col, j) in enumerate(lits[q][k]):
                        table[q, i * km + slot] = col  # literal-major: literal i of every clause
                        where[q, slot, i] = j
                for slot, k in enumerate(singles):
                    perm[q, k] = km + slot
                    for col, j in lits[q][k]:
                        table[q, km * lm + slot] = col
                        where[q, km + slot, 0] = j
            tables.append(table)
            perms.append(perm)
            layouts.append((km, lm, km * lm + ks))
            if actionable:
                self._act_where = where.reshape(-1).to(self.device)
        n_lit = (self.lit_sign != 0).sum(dim=1)
        dev = self.device
        self._out_layouts = layouts
        self._out_table = torch.cat(tables, dim=1).to(dev)
        clause = self.out_clause
        if self.clauses:
            edge = self.clause_edge[clause]
            progress = self.progress_mask.gather(1, clause) & self.out_valid
            # `literal_values` pads a clause shorter than the widest with RHO_MAX, which its min sees.
            pad = torch.where(n_lit[clause] < width, RHO_MAX, torch.inf)
        else:
            edge = torch.zeros_like(clause)
            progress = self.out_valid.clone()
            pad = torch.full(clause.shape, RHO_MAX)
        # Per state, the clause slots of the actionable and the environment literals in the concatenated
        # layouts, and one float row: what the min of all literals is
        # floored by (−inf for absent clauses, so the transition skips them) and what the environment
        # part is (−inf outside D(q): a clause that cannot give reward counts as closed).
        slots = layouts[0][2] - layouts[0][0] * layouts[0][1] + layouts[0][0]
        self._out_perm = torch.cat([perms[0], perms[1] + slots], dim=1).to(dev)
        # Read only at the chosen clause, by flat index q·K + k.
        self._out_edge = edge.reshape(-1).to(dev)
        self._out_clause = clause.reshape(-1).to(dev)
        self._out_slot = perms[0].reshape(-1).to(dev)
        floor = torch.where(self.out_valid, pad, -torch.inf)
        gate = torch.where(progress, torch.inf, -torch.inf)
        self._out_float = torch.cat([floor, gate], dim=1).to(self.dtype).to(dev)

    def _out_clause_values(self, q: torch.Tensor, values: torch.Tensor):
        """Per out clause of q (N, K, in `out_clause` order): the min of all its literals as
        `literal_values` pads them (−inf for absent clauses), the min of its actionable ones (+inf for
        none), the min of its non-actionable ones (+inf for none; −inf outside D(q)); then q·K (the
        offset of each environment's clauses in the flattened per-state tables) and the actionable
        multi-literal block (for `_literal_position`)."""
        n, k = q.shape[0], self.out_clause.shape[1]
        ext = torch.cat([values, -values, torch.full((n, 1), torch.inf, dtype=values.dtype)], dim=1)
        lit = ext.gather(1, self._out_table.index_select(0, q))
        parts, start, act_block = [], 0, None
        for kind, (km, lm, w) in enumerate(self._out_layouts):
            block = lit[:, start : start + w]
            start += w
            if km:
                # Literal-major (lm, km): the min is a chain of elementwise minima over lm column blocks.
                multi = block[:, : km * lm].view(n, lm, km)
                mins = multi[:, 0]
                for i in range(1, lm):
                    mins = torch.minimum(mins, multi[:, i])
                parts.append(mins)
                act_block = multi if kind == 0 else act_block
            parts.append(block[:, km * lm :])
        vals = torch.cat(parts, dim=1).gather(1, self._out_perm.index_select(0, q))
        act_min, env_min = vals[:, :k], vals[:, k:]
        bound = self._out_float.index_select(0, q).to(values.dtype)
        all_min = torch.minimum(torch.minimum(act_min, env_min), bound[:, :k])
        return all_min, act_min, torch.minimum(env_min, bound[:, k:]), q * k, act_block

    def _literal_position(self, flat: torch.Tensor, act_block, best: torch.Tensor) -> torch.Tensor:
        """(N,) the position within its clause of the actionable min of out clause `best` (N,), the
        clauses of environment i being entries flat[i] + k of the flattened per-state tables."""
        km, lm, w = self._out_layouts[0]
        slots = w - km * lm + km
        slot = self._out_slot[flat + best]  # the clause's slot in the actionable layout
        if act_block is None:
            j = torch.zeros_like(slot)
        else:
            # The first actionable literal of the clause at its min (single-literal slots: position 0).
            row = act_block.gather(2, slot.clamp(max=km - 1)[:, None, None].expand(-1, lm, 1)).squeeze(2)
            j = row.min(dim=1).indices * (slot < km)
        k = self.out_clause.shape[1]
        return self._act_where[((flat // k) * slots + slot) * max(lm, 1) + j]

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
    def initial(self, n: int) -> torch.Tensor:
        """(n,) the initial FSPA state."""
        return torch.full((n,), self.fspa.initial, dtype=torch.long, device=self.device)

    def step(self, q: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Take one FSPA edge per environment.

        Args:
            q: (N,) current states.
            values: (N, P) predicate values at the state just reached, in `self.predicates` order.

        Returns:
            (N,) next states and (N,) the index of the edge taken.
        """
        all_min, _, _, flat, _ = self._out_clause_values(q, values)
        return self._transition(all_min, flat)

    def _transition(self, all_min: torch.Tensor, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # The clause of largest robustness belongs to the edge of largest guard robustness (max of maxes).
        edge = self._out_edge[flat + all_min.max(dim=1).indices]
        return self.edge_dst[edge], edge

    def reward(self, q: torch.Tensor, values_next: torch.Tensor, action: torch.Tensor) -> RewardInfo:
        """The Eq. 11 reward for (s_t, q_t) → s_{t+1}.

        Args:
            q: (N,) the FSPA state q_t before the transition.
            values_next: (N, P) predicate values at s_{t+1}.
            action: (N, A) the action a_t (for −‖a‖ while waiting).
        """
        _, act_min, env_min, flat, act_block = self._out_clause_values(q, values_next)
        return self._reward(act_min, env_min, flat, act_block, action, values_next.dtype)

    def advance(
        self, q: torch.Tensor, values_next: torch.Tensor, action: torch.Tensor
    ) -> tuple[RewardInfo, torch.Tensor, torch.Tensor]:
        """`reward` and `step` together, reading the literals once: (info, next states, edges)."""
        all_min, act_min, env_min, flat, act_block = self._out_clause_values(q, values_next)
        q_next, edge = self._transition(all_min, flat)
        return self._reward(act_min, env_min, flat, act_block, action, values_next.dtype), q_next, edge

    def _reward(self, act_min, env_min, flat, act_block, action, dtype) -> RewardInfo:
        # Only the clauses of D(q_t) count (env_min is −inf elsewhere), and only the open ones: those
        # whose environment literals hold (env_min > 0). The gate is +inf on open clauses and −inf on
        # the others, from float operations only (`where` and comparisons on (N, K) cost far more).
        gate = (torch.sign(env_min) - 0.5) * torch.inf
        best, best_k = torch.minimum(act_min, gate).max(dim=1)
        # An open clause of D(q) has an actionable literal, so a finite value: −inf means none is open.
        waiting = best == -torch.inf
        effort = -torch.linalg.vector_norm(action.to(dtype), dim=-1)
        reward = torch.where(waiting, effort, best)
        literal = self._literal_position(flat, act_block, best_k)
        best_clause = self._out_clause[flat + best_k]
        return RewardInfo(
            reward=reward,
            waiting=waiting,
            clause=torch.where(waiting, -1, best_clause),
            literal=torch.where(waiting, -1, literal),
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
