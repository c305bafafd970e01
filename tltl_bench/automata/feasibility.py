"""Is ``task ∧ G(KB)`` satisfiable by some non-empty trace? If so, how; if not, which KB items are to blame.

Satisfiability is decided on the automaton itself: a trace exists iff an accepting state is reachable
from the initial state over guards that some fact-consistent letter satisfies. Facts and rules both hold
at every step, so for this question they act alike; they differ only in how the FSPA prints them.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from tltl_bench.automata.fspa import (
    FSPA,
    Edge,
    Knowledge,
    as_formula,
    as_knowledge,
    compile_spec,
    spec_keys,
    to_fspa,
)
from tltl_bench.automata.translate import Compiler
from tltl_bench.logic import ast
from tltl_bench.logic.kb import KBItem


@dataclass(frozen=True)
class Feasibility:
    """The answer of `check_feasibility`.

    Attributes:
        feasible: some non-empty trace satisfies the task and the knowledge base.
        witness: when feasible, a shortest path of edges from the initial state to an accepting one
            (one edge per step: any letter satisfying each guard in turn gives a satisfying trace).
        conflict: when infeasible because of the knowledge base, an irreducible set of its items that
            the task cannot meet together (dropping any one of them makes the task feasible).
        task_alone: when infeasible, whether the task is unsatisfiable even without any knowledge.
        fspa: the automaton the witness runs on (feasible case only).
    """

    feasible: bool
    witness: tuple[Edge, ...] = ()
    conflict: tuple[KBItem, ...] = ()
    task_alone: bool = False
    fspa: FSPA | None = field(default=None, repr=False, compare=False)

    def describe(self, style: str = "ascii") -> str:
        """Human text for the CLI: the witness guards one per line, or the conflicting items."""
        if self.feasible:
            assert self.fspa is not None
            n = len(self.witness)
            lines = [f"feasible: a shortest satisfying run takes {n} step{'s' if n != 1 else ''}:"]
            lines += [
                f"  step {t}: q{e.src} -> q{e.dst} on {self.fspa.guard_text(e, style)}"
                for t, e in enumerate(self.witness)
            ]
            return "\n".join(lines)
        if self.task_alone:
            return (
                "infeasible: the task itself is unsatisfiable (no non-empty trace satisfies it, "
                "whatever the knowledge base says)"
            )
        lines = ["infeasible: the task cannot hold together with these knowledge-base items:"]
        lines += [f"  {item.describe()}" for item in self.conflict]
        lines.append("(each one is needed: drop any of them and the task becomes feasible)")
        return "\n".join(lines)


def check_feasibility(task: ast.Formula | str, knowledge: Knowledge = None) -> Feasibility:
    """Check that the task can be satisfied given the knowledge base, before any training.

    Args:
        task: the bare task formula (or text); rules are conjoined here as G(rule).
        knowledge: a `KnowledgeBase`, or an iterable of formulas taken as facts.

    Returns:
        A `Feasibility`: a shortest witness when feasible; otherwise an irreducible conflicting subset
        of the knowledge base (found by deletion: drop items one at a time while it stays infeasible),
        or ``task_alone=True`` with an empty conflict when the task is unsatisfiable by itself.
    """
    formula = as_formula(task)
    kb = as_knowledge(knowledge)
    # One manager for every check: the formulas and their expansions are shared between the trials.
    compiler = Compiler(spec_keys(formula, kb.items))

    def satisfiable(items: list[KBItem]) -> bool:
        phi, care = compile_spec(
            compiler, formula, [i for i in items if i.kind == "fact"], [i for i in items if i.kind != "fact"]
        )
        return compiler.explore(phi, care, stop_at_accepting=True).found_accepting

    items = list(kb.items)
    if satisfiable(items):
        phi, care = compile_spec(compiler, formula, kb.facts, kb.rules)
        fspa = to_fspa(compiler, phi, care)
        return Feasibility(True, witness=_shortest_accepting_path(fspa), fspa=fspa)
    if not items or not satisfiable([]):
        return Feasibility(False, task_alone=True)
    conflict = list(items)
    for item in items:
        trial = [i for i in conflict if i is not item]
        if not satisfiable(trial):
            conflict = trial
    return Feasibility(False, conflict=tuple(conflict))


def _shortest_accepting_path(fspa: FSPA) -> tuple[Edge, ...]:
    """BFS over edges (their guards are satisfiable modulo the facts by construction)."""
    parent: dict[int, Edge | None] = {fspa.initial: None}
    queue = deque([fspa.initial])
    while queue:
        q = queue.popleft()
        for e in fspa.out_edges(q):
            if e.dst in fspa.accepting:  # the initial state never accepts: at least one step is needed
                path = [e]
                p = q
                while parent[p] is not None:
                    path.append(parent[p])
                    p = parent[p].src
                return tuple(reversed(path))
            if e.dst not in parent:
                parent[e.dst] = e
                queue.append(e.dst)
    return ()
