"""Hypothesis strategies shared by the tests: random formulas and random traces."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from tltl_bench.logic import ast

ATOM_NAMES = ("a", "b", "c")


def atoms_st(names=ATOM_NAMES):
    plain = st.sampled_from([ast.Atom(n) for n in names])
    with_args = st.builds(
        ast.Atom,
        st.sampled_from(["Reached", "Holding"]),
        st.lists(st.sampled_from(["sausage", "grill", "bun", "x1"]), min_size=1, max_size=2).map(tuple),
    )
    return plain | with_args


def formulas(names=ATOM_NAMES, max_leaves: int = 8, constants: bool = True, args: bool = False):
    """Random formulas over the given atom names (and, optionally, atoms with arguments)."""
    leaves = st.sampled_from([ast.Atom(n) for n in names])
    if args:
        leaves = atoms_st(names)
    if constants:
        leaves = leaves | st.sampled_from([ast.TRUE, ast.FALSE])

    def extend(children):
        unary = st.sampled_from([ast.Not, ast.Next, ast.Eventually, ast.Always])
        binary = st.sampled_from([ast.And, ast.Or, ast.Implies, ast.Until, ast.Then])
        return st.builds(lambda op, x: op(x), unary, children) | st.builds(
            lambda op, x, y: op(x, y), binary, children, children
        )

    return st.recursive(leaves, extend, max_leaves=max_leaves)


@st.composite
def traces(draw, names=ATOM_NAMES, min_len: int = 1, max_len: int = 6, nonzero: bool = True):
    """A trace {name: [values]} with values in [-2, 2]; `nonzero` keeps values away from the 0 boundary."""
    n = draw(st.integers(min_len, max_len))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    out = {}
    for name in names:
        v = rng.uniform(-2.0, 2.0, size=n)
        if nonzero:
            v = np.where(np.abs(v) < 1e-3, 0.5, v)
        out[name] = v.tolist()
    return out
