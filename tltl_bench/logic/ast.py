"""Abstract syntax of TLTL formulas.

Nodes are frozen dataclasses, so formulas are hashable values: two formulas are equal iff they have the
same tree. Source positions are kept on every node for error messages but take no part in equality.
Binary nodes stay binary: `a & b & c` is `And(And(a, b), c)` (``&`` and ``|`` associate to the left;
``->``, ``U`` and ``T`` to the right), so printing and parsing back gives the same tree.

`to_string` (at the end) prints a formula as text that parses back to the same tree; the other
operations over formulas (robustness, automaton construction) live in their own modules.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import singledispatch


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


# --- Printing: text that parses back to the same tree, with as few parentheses as that needs -------------

# Binding strength, loosest first; U and T share a level.
_PREC = {Implies: 1, Or: 2, And: 3, Until: 4, Then: 4}
_RIGHT_ASSOC = (Implies, Until, Then)
_UNARY_PREC = 5
_ATOM_PREC = 6

_SYMBOLS = {
    "ascii": {
        Not: "!", Next: "X ", Eventually: "F ", Always: "G ",
        And: " & ", Or: " | ", Implies: " -> ", Until: " U ", Then: " T ",
    },
    "english": {
        Not: "not ", Next: "next ", Eventually: "eventually ", Always: "always ",
        And: " and ", Or: " or ", Implies: " implies ", Until: " until ", Then: " then ",
    },
    "unicode": {
        Not: "¬", Next: "X ", Eventually: "F ", Always: "G ",
        And: " ∧ ", Or: " ∨ ", Implies: " → ", Until: " U ", Then: " T ",
    },
}  # fmt: skip


def _prec(node: Formula) -> int:
    if isinstance(node, (Atom, Constant)):
        return _ATOM_PREC
    if isinstance(node, (Not, Next, Eventually, Always)):
        return _UNARY_PREC
    return _PREC[type(node)]


def to_string(formula: Formula, style: str = "ascii") -> str:
    """The formula as text; ``parse(to_string(f)) == f`` for every formula.

    Args:
        formula: the formula to print.
        style: ``"ascii"`` (`! X F G & | -> U T`), ``"english"`` (`not next eventually ...`) or
            ``"unicode"`` (`¬ ∧ ∨ →`).
    """
    if style not in _SYMBOLS:
        raise ValueError(f"unknown style {style!r}; choose one of {sorted(_SYMBOLS)}")
    return _print(formula, _SYMBOLS[style])


def _wrap(text: str, yes: bool) -> str:
    return f"({text})" if yes else text


@singledispatch
def _print(node: Formula, sym: dict) -> str:
    raise TypeError(f"not a formula node: {node!r}")


@_print.register
def _(node: Constant, sym: dict) -> str:
    return "true" if node.value else "false"


@_print.register
def _(node: Atom, sym: dict) -> str:
    return node.key


def _unary(node, sym: dict) -> str:
    op = sym[type(node)]
    inner = _print(node.arg, sym)
    inner = _wrap(inner, _prec(node.arg) < _UNARY_PREC)
    if op.endswith(" ") or not op.strip().isalpha():
        return op + inner
    return op + " " + inner


def _binary(node, sym: dict) -> str:
    p = _prec(node)
    right_assoc = isinstance(node, _RIGHT_ASSOC)
    lp, rp = _prec(node.left), _prec(node.right)
    left = _wrap(_print(node.left, sym), lp < p or (lp == p and right_assoc))
    right = _wrap(_print(node.right, sym), rp < p or (rp == p and not right_assoc))
    return left + sym[type(node)] + right


for _cls in (Not, Next, Eventually, Always):
    _print.register(_cls, _unary)
for _cls in (And, Or, Implies, Until, Then):
    _print.register(_cls, _binary)
