"""The knowledge base: facts and safety rules, each a Boolean formula over predicates that holds at every step.

Two kinds of item, treated differently by the automaton (see `tltl_bench.automata`):

- a **fact** is a truth about the world that the environment guarantees (``the gripper cannot be open and
  closed at once``). The FSPA assumes it: letters that contradict a fact never occur, so edges whose guard
  contradicts the facts are pruned and the remaining guards are simplified with the facts as don't-cares.
- a **rule** is a safety requirement the agent must keep (``stay inside the safe box``). It is conjoined
  into the task as ``G(rule)``: breaking it leads to the trap state, and the CBF shield guards against it.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from tltl_bench.logic import ast


@dataclass(frozen=True)
class KBItem:
    """One knowledge-base formula with where it came from, so reports can quote the user's own words."""

    kind: str  # "fact" or "rule"
    formula: ast.Formula
    name: str | None = None
    span: ast.Span | None = field(default=None, compare=False)
    text: str | None = field(default=None, compare=False)  # the statement's source text

    def describe(self) -> str:
        """`file:line: <the statement as written>` (or the printed formula when there is no source)."""
        where = f"{self.span.file or '<spec>'}:{self.span.line}: " if self.span else ""
        if self.text:
            return f"{where}{self.text}"
        label = f"{self.kind} {self.name}" if self.name else self.kind
        return f"{where}{label}: {ast.to_string(self.formula)}"


@dataclass(frozen=True)
class KnowledgeBase:
    """Facts and rules (see the module docstring for how each is used)."""

    facts: tuple[KBItem, ...] = ()
    rules: tuple[KBItem, ...] = ()

    @classmethod
    def of(cls, facts: Iterable[ast.Formula] = (), rules: Iterable[ast.Formula] = ()) -> KnowledgeBase:
        """A knowledge base from bare formulas."""
        return cls(
            tuple(KBItem("fact", f) for f in facts),
            tuple(KBItem("rule", r) for r in rules),
        )

    @property
    def items(self) -> tuple[KBItem, ...]:
        return self.facts + self.rules

    def __bool__(self) -> bool:
        return bool(self.facts or self.rules)

    def fact_formula(self) -> ast.Formula:
        """The conjunction of the facts (`true` if none)."""
        return ast.conjunction(*(i.formula for i in self.facts))

    def rule_formula(self) -> ast.Formula:
        """The conjunction of the rules (`true` if none)."""
        return ast.conjunction(*(i.formula for i in self.rules))

    def without(self, item: KBItem) -> KnowledgeBase:
        """The same knowledge base less one item (used to find a minimal conflicting subset)."""
        return KnowledgeBase(
            tuple(i for i in self.facts if i is not item), tuple(i for i in self.rules if i is not item)
        )

    def restricted_to(self, items: Iterable[KBItem]) -> KnowledgeBase:
        keep = list(items)
        return KnowledgeBase(
            tuple(i for i in self.facts if any(i is k for k in keep)),
            tuple(i for i in self.rules if any(i is k for k in keep)),
        )


def is_propositional(formula: ast.Formula) -> bool:
    """True iff the formula has no temporal operator (knowledge-base items must be propositional)."""
    if isinstance(formula, (ast.Next, ast.Eventually, ast.Always, ast.Until, ast.Then)):
        return False
    return all(is_propositional(c) for c in formula.children)
