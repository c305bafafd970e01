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
    to_string,
)
from tltl_bench.logic.errors import SpecError
from tltl_bench.logic.parser import parse
from tltl_bench.logic.robustness import RHO_MAX, batch_robustness, robustness, robustness_signal, satisfies
from tltl_bench.logic.spec import Spec, load_spec, loads_spec

__all__ = [
    "FALSE",
    "RHO_MAX",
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
    "Spec",
    "SpecError",
    "Then",
    "Until",
    "atoms",
    "batch_robustness",
    "conjunction",
    "disjunction",
    "load_spec",
    "loads_spec",
    "parse",
    "predicate_keys",
    "robustness",
    "robustness_signal",
    "satisfies",
    "to_string",
]
