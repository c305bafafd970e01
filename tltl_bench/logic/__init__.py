"""TLTL: the specification language (grammar, AST, printing, spec files, robustness).

This layer sees only predicate values: it never imports a simulator.
"""

from tltl_bench.logic.ast import (
    FALSE,
    TRUE,
    Always,
    And,
    Atom,
    Constant,
    Eventually,
    Formula,
    Implies,
    Next,
    Not,
    Or,
    Span,
    Then,
    Until,
    atoms,
    conjunction,
    disjunction,
    predicate_keys,
)
from tltl_bench.logic.errors import SpecError
from tltl_bench.logic.parser import parse
from tltl_bench.logic.printer import to_string

__all__ = [
    "FALSE",
    "TRUE",
    "Always",
    "And",
    "Atom",
    "Constant",
    "Eventually",
    "Formula",
    "Implies",
    "Next",
    "Not",
    "Or",
    "Span",
    "SpecError",
    "Then",
    "Until",
    "atoms",
    "conjunction",
    "disjunction",
    "parse",
    "predicate_keys",
    "to_string",
]
