"""The grammar: operators, keywords, precedence and associativity, and print → parse round trips."""

from __future__ import annotations

import pytest
from hypothesis import given, settings

from tltl_bench.logic import (
    FALSE,
    TRUE,
    Always,
    And,
    Atom,
    Eventually,
    Implies,
    Next,
    Not,
    Or,
    SpecError,
    Then,
    Until,
    parse,
    to_string,
)

from strategies import formulas

a, b, c, d = Atom("a"), Atom("b"), Atom("c"), Atom("d")


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        # unary binds tightest
        ("!a & b", And(Not(a), b)),
        ("F a | b", Or(Eventually(a), b)),
        ("G a U b", Until(Always(a), b)),
        ("X a T b", Then(Next(a), b)),
        ("F G X !a", Eventually(Always(Next(Not(a))))),
        # U and T bind tighter than &
        ("a U b & c", And(Until(a, b), c)),
        ("a & b U c", And(a, Until(b, c))),
        ("a T b & c", And(Then(a, b), c)),
        # & binds tighter than |
        ("a | b & c", Or(a, And(b, c))),
        ("a & b | c", Or(And(a, b), c)),
        # | binds tighter than ->
        ("a | b -> c", Implies(Or(a, b), c)),
        ("a -> b | c", Implies(a, Or(b, c))),
        # associativity: & and | to the left; ->, U and T to the right
        ("a & b & c", And(And(a, b), c)),
        ("a | b | c", Or(Or(a, b), c)),
        ("a -> b -> c", Implies(a, Implies(b, c))),
        ("a U b U c", Until(a, Until(b, c))),
        ("a T b T c", Then(a, Then(b, c))),
        ("a U b T c", Until(a, Then(b, c))),
        # parentheses override
        ("(a | b) & c", And(Or(a, b), c)),
        ("!(a & b)", Not(And(a, b))),
        ("(a -> b) -> c", Implies(Implies(a, b), c)),
        # constants
        ("true & !false", And(TRUE, Not(FALSE))),
    ],
)
def test_precedence_table(text, expected):
    assert parse(text) == expected


@pytest.mark.parametrize(
    ("ascii_text", "other"),
    [
        ("!a & b | c -> d", "not a and b or c implies d"),
        ("X a U F b T G c", "next a until eventually b then always c"),
        ("a && b || c", "a & b | c"),
        ("a -> b", "a => b"),
        ("!a & b | c -> d", "¬a ∧ b ∨ c → d"),
    ],
)
def test_keywords_and_aliases(ascii_text, other):
    assert parse(ascii_text) == parse(other)


def test_atoms_with_arguments():
    f = parse("Reached(sausage, grill) & GripperOpen & Near(x1, 0.5)")
    assert f == And(
        And(Atom("Reached", ("sausage", "grill")), Atom("GripperOpen")), Atom("Near", ("x1", "0.5"))
    )
    assert Atom("Reached", ("sausage", "grill")).key == "Reached(sausage, grill)"


def test_keyword_prefixes_are_names():
    # `Fire`, `Xylophone`, `notice` and `Then2` are predicates, not operators applied to something
    f = parse("Fire & Xylophone | notice U Then2")
    assert f == Or(And(Atom("Fire"), Atom("Xylophone")), Until(Atom("notice"), Atom("Then2")))


def test_spans_are_kept_but_ignored_by_equality():
    f = parse("a &\n  F b")
    assert f.span.line == 1 and f.span.column == 1
    assert f.right.span.line == 2 and f.right.span.column == 3
    assert f == parse("a & F b")


@settings(max_examples=300, deadline=None)
@given(formulas(max_leaves=10, args=True))
def test_round_trip_ascii(f):
    assert parse(to_string(f)) == f


@settings(max_examples=150, deadline=None)
@given(formulas(max_leaves=10))
def test_round_trip_english_and_unicode(f):
    assert parse(to_string(f, style="english")) == f
    assert parse(to_string(f, style="unicode")) == f


def test_to_string_uses_minimal_parentheses():
    assert to_string(parse("((a & b)) | (c)")) == "a & b | c"
    assert to_string(parse("a & (b & c)")) == "a & (b & c)"
    assert to_string(parse("F(a0 T (a1 T a2))")) == "F (a0 T a1 T a2)"


def test_empty_formula_is_an_error():
    with pytest.raises(SpecError, match="empty formula"):
        parse("   ")
