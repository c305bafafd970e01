"""Print formulas as text that parses back to the same tree, with as few parentheses as that needs."""

from __future__ import annotations

from functools import singledispatch

from tltl_bench.logic import ast

# Binding strength, loosest first; U and T share a level.
_PREC = {ast.Implies: 1, ast.Or: 2, ast.And: 3, ast.Until: 4, ast.Then: 4}
_RIGHT_ASSOC = (ast.Implies, ast.Until, ast.Then)
_UNARY_PREC = 5
_ATOM_PREC = 6

_SYMBOLS = {
    "ascii": {
        ast.Not: "!", ast.Next: "X ", ast.Eventually: "F ", ast.Always: "G ",
        ast.And: " & ", ast.Or: " | ", ast.Implies: " -> ", ast.Until: " U ", ast.Then: " T ",
    },
    "english": {
        ast.Not: "not ", ast.Next: "next ", ast.Eventually: "eventually ", ast.Always: "always ",
        ast.And: " and ", ast.Or: " or ", ast.Implies: " implies ", ast.Until: " until ", ast.Then: " then ",
    },
    "unicode": {
        ast.Not: "¬", ast.Next: "X ", ast.Eventually: "F ", ast.Always: "G ",
        ast.And: " ∧ ", ast.Or: " ∨ ", ast.Implies: " → ", ast.Until: " U ", ast.Then: " T ",
    },
}  # fmt: skip


def _prec(node: ast.Formula) -> int:
    if isinstance(node, (ast.Atom, ast.Constant)):
        return _ATOM_PREC
    if isinstance(node, (ast.Not, ast.Next, ast.Eventually, ast.Always)):
        return _UNARY_PREC
    return _PREC[type(node)]


def to_string(formula: ast.Formula, style: str = "ascii") -> str:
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
def _print(node: ast.Formula, sym: dict) -> str:
    raise TypeError(f"not a formula node: {node!r}")


@_print.register
def _(node: ast.Constant, sym: dict) -> str:
    return "true" if node.value else "false"


@_print.register
def _(node: ast.Atom, sym: dict) -> str:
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


for _cls in (ast.Not, ast.Next, ast.Eventually, ast.Always):
    _print.register(_cls, _unary)
for _cls in (ast.And, ast.Or, ast.Implies, ast.Until, ast.Then):
    _print.register(_cls, _binary)
