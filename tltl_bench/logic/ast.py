"""Abstract syntax of TLTL formulas.

Nodes are frozen dataclasses, so formulas are hashable values: two formulas are equal iff they have the
same tree. Source positions are kept on every node for error messages but take no part in equality.
Binary nodes stay binary: `a & b & c` is `And(And(a, b), c)` (``&`` and ``|`` associate to the left;
``->``, ``U`` and ``T`` to the right), so printing and parsing back gives the same tree.

Operations over formulas (printing, robustness, automaton construction) live in their own modules.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Span:
    """Where a piece of text sits in its source: 1-based line and column, and the file name if any."""

    line: int
    column: int
    end_line: int | None = None
    end_column: int | None = None
    file: str | None = None

    def __str__(self) -> str:
        where = f"{self.file}:" if self.file else ""
        return f"{where}{self.line}:{self.column}"


def _span_field() -> Span | None:
    return field(default=None, compare=False, hash=False, repr=False)


@dataclass(frozen=True)
class Formula:
    """Base class of every TLTL formula node."""

    # Subclasses declare their own fields; `span` is added to each so that it comes last.

    @property
    def children(self) -> tuple[Formula, ...]:
        return ()

    def __and__(self, other: Formula) -> Formula:
        return And(self, other)

    def __or__(self, other: Formula) -> Formula:
        return Or(self, other)

    def __invert__(self) -> Formula:
        return Not(self)

    def __str__(self) -> str:
        from tltl_bench.logic.printer import to_string

        return to_string(self)


@dataclass(frozen=True)
class Constant(Formula):
    """`true` or `false`; robustness +ρmax or −ρmax."""

    value: bool
    span: Span | None = _span_field()


@dataclass(frozen=True)
class Atom(Formula):
    """A predicate instance `Name` or `Name(arg, ...)`; its robustness is the predicate's value f(s_t)."""

    name: str
    args: tuple[str, ...] = ()
    span: Span | None = _span_field()

    @property
    def key(self) -> str:
        """The instance's name as traces and automata spell it: `Reached(sausage, grill)`, `GripperOpen`."""
        if not self.args:
            return self.name
        return f"{self.name}({', '.join(self.args)})"


@dataclass(frozen=True)
class _Unary(Formula):
    arg: Formula
    span: Span | None = _span_field()

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.arg,)


@dataclass(frozen=True)
class _Binary(Formula):
    left: Formula
    right: Formula
    span: Span | None = _span_field()

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.left, self.right)


# Equality compares the class too, so `Not(a) != Next(a)` although both hold one `arg`.


@dataclass(frozen=True)
class Not(_Unary):
    """¬φ: robustness −ρ(φ)."""


@dataclass(frozen=True)
class Next(_Unary):
    """Strong next: false at the last position of a trace."""


@dataclass(frozen=True)
class Eventually(_Unary):
    """F φ: max over the rest of the trace."""


@dataclass(frozen=True)
class Always(_Unary):
    """G φ: min over the rest of the trace."""


@dataclass(frozen=True)
class And(_Binary):
    """φ ∧ ψ: min."""


@dataclass(frozen=True)
class Or(_Binary):
    """φ ∨ ψ: max."""


@dataclass(frozen=True)
class Implies(_Binary):
    """φ → ψ: max(−ρ(φ), ρ(ψ))."""


@dataclass(frozen=True)
class Until(_Binary):
    """φ U ψ: ψ at some step, φ at every step before it."""


@dataclass(frozen=True)
class Then(_Binary):
    """`φ T ψ` = φ ∧ X F ψ: φ now, and ψ at some later step."""


TRUE = Constant(True)
FALSE = Constant(False)

Unary = Not | Next | Eventually | Always
Binary = And | Or | Implies | Until | Then


def atoms(formula: Formula) -> tuple[Atom, ...]:
    """The distinct predicate instances of a formula, in order of first appearance (spans ignored)."""
    seen: dict[Atom, None] = {}
    stack = [formula]
    order: list[Atom] = []
    while stack:
        node = stack.pop()
        if isinstance(node, Atom):
            bare = Atom(node.name, node.args)
            if bare not in seen:
                seen[bare] = None
                order.append(bare)
        else:
            stack.extend(reversed(node.children))
    return tuple(order)


def predicate_keys(formula: Formula) -> tuple[str, ...]:
    """The trace keys (`Atom.key`) a formula reads, in order of first appearance."""
    return tuple(a.key for a in atoms(formula))


_KEY = re.compile(r"^\s*([A-Za-z_]\w*)\s*(?:\((.*)\))?\s*$")


def parse_key(key: str) -> tuple[str, tuple[str, ...]]:
    """A trace key split back into its predicate and arguments (the inverse of `Atom.key`):
    ``"On(sausage, grill)"`` → ``("On", ("sausage", "grill"))``, ``"GripperOpen"`` → ``("GripperOpen", ())``."""
    m = _KEY.match(key)
    if m is None:
        raise ValueError(f"not a predicate instance: {key!r}")
    args = tuple(a.strip() for a in m.group(2).split(",")) if m.group(2) else ()
    return m.group(1), args


def format_key(name: str, args: tuple[str, ...]) -> str:
    """`Atom.key` of a predicate and its arguments."""
    return f"{name}({', '.join(args)})" if args else name


def conjunction(*formulas: Formula) -> Formula:
    """`f1 & f2 & ...` (left-associated); `true` for no formula."""
    if not formulas:
        return TRUE
    result = formulas[0]
    for f in formulas[1:]:
        result = And(result, f)
    return result


def disjunction(*formulas: Formula) -> Formula:
    """`f1 | f2 | ...` (left-associated); `false` for no formula."""
    if not formulas:
        return FALSE
    result = formulas[0]
    for f in formulas[1:]:
        result = Or(result, f)
    return result


def size(formula: Formula) -> int:
    """Number of nodes in the formula tree."""
    return 1 + sum(size(c) for c in formula.children)


def strip_spans(formula: Formula) -> Formula:
    """The same formula without source positions (equality already ignores them; this drops the data)."""
    if isinstance(formula, Constant):
        return Constant(formula.value)
    if isinstance(formula, Atom):
        return Atom(formula.name, formula.args)
    kids = tuple(strip_spans(c) for c in formula.children)
    return type(formula)(*kids)
