"""FSPA construction: the automaton agrees with the robustness semantics, and has the promised shape."""

from __future__ import annotations

import itertools
import json
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tltl_bench.automata import (
    FSPA,
    Edge,
    GraphvizNotFoundError,
    Literal,
    build_fspa,
    check_feasibility,
    guard_text,
    render,
)
from tltl_bench.automata import fspa as fspa_module
from tltl_bench.logic import ast, parse
from tltl_bench.logic.kb import KBItem, KnowledgeBase
from tltl_bench.logic.robustness import robustness
from tltl_bench.logic.spec import load_spec

import strategies
from conftest import SPECS, require_system

NAV2D = "(F A | F B) & F C & (!C U (A | B)) & G !D"
GRASPED = "F(Reached & Open) & F Closed & (!Closed U (Reached & Open))"
CHAIN21 = "F(" + " T (".join(f"a{i}" for i in range(21)) + ")" * 20 + ")"

PROPERTY = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def letters(keys):
    """Every truth assignment of `keys`."""
    for values in itertools.product([False, True], repeat=len(keys)):
        yield dict(zip(keys, values))


def holds(formula: ast.Formula, letter: dict[str, bool]) -> bool:
    """A propositional formula's truth value on one letter (the test's own evaluator)."""
    if isinstance(formula, ast.Constant):
        return formula.value
    if isinstance(formula, ast.Atom):
        return letter[formula.key]
    if isinstance(formula, ast.Not):
        return not holds(formula.arg, letter)
    if isinstance(formula, ast.And):
        return holds(formula.left, letter) and holds(formula.right, letter)
    if isinstance(formula, ast.Or):
        return holds(formula.left, letter) or holds(formula.right, letter)
    if isinstance(formula, ast.Implies):
        return not holds(formula.left, letter) or holds(formula.right, letter)
    raise AssertionError(f"not propositional: {formula}")


def trace_of(word: list[dict[str, bool]], keys) -> dict[str, list[float]]:
    return {k: [1.0 if letter[k] else -1.0 for letter in word] for k in keys}


def edge(fspa: FSPA, src: int, dst: int) -> Edge | None:
    return next((e for e in fspa.out_edges(src) if e.dst == dst), None)


def true_on(fspa: FSPA, guard, keys) -> set[tuple[bool, ...]]:
    """The letters (as tuples over `keys`) on which a guard holds."""
    return {tuple(x[k] for k in keys) for x in letters(keys) if Edge(0, 0, guard).holds(x)}


def nerode_classes(fspa: FSPA, alphabet: list[dict[str, bool]]) -> int:
    """The number of language-equivalence classes of states, by explicit Moore refinement (independent of
    the BDD code)."""
    block = {q: (q in fspa.accepting) for q in fspa.states}
    while True:
        sig = {q: (block[q], tuple(block[fspa.step(q, x)] for x in alphabet)) for q in fspa.states}
        if len(set(sig.values())) == len(set(block.values())):
            return len(set(sig.values()))
        block = sig


def meaning(guard, alphabet) -> frozenset[int]:
    """The letters of the alphabet (by index) on which a guard holds."""
    return frozenset(i for i, x in enumerate(alphabet) if Edge(0, 0, guard).holds(x))


def check_guards_prime_irredundant(fspa: FSPA, alphabet: list[dict[str, bool]]) -> None:
    """No clause and no literal of any guard can be dropped without changing it on the alphabet."""
    for e in fspa.edges:
        sem = meaning(e.guard, alphabet)
        for i, clause in enumerate(e.guard):
            assert meaning(e.guard[:i] + e.guard[i + 1 :], alphabet) != sem, (e, "redundant clause")
            for j in range(len(clause)):
                wider = (*e.guard[:i], clause[:j] + clause[j + 1 :], *e.guard[i + 1 :])
                assert meaning(wider, alphabet) != sem, (e, "redundant literal")


def check_shape(fspa: FSPA, alphabet: list[dict[str, bool]]) -> None:
    """Deterministic, complete, minimal, reachable, one trap with a true self-loop, no other dead state,
    prime and irredundant guards (all over the letters of `alphabet`)."""
    check_guards_prime_irredundant(fspa, alphabet)
    assert fspa.is_deterministic() and fspa.is_complete()
    for q in fspa.states:
        for x in alphabet:
            assert sum(e.holds(x) for e in fspa.out_edges(q)) == 1
    assert nerode_classes(fspa, alphabet) == len(fspa.states)
    assert fspa.initial == 0 and fspa.states == tuple(range(len(fspa.states)))
    assert len({(e.src, e.dst) for e in fspa.edges}) == len(fspa.edges)
    assert all(e.guard for e in fspa.edges)  # false edges are dropped
    reach, todo = {fspa.initial}, [fspa.initial]
    while todo:
        q = todo.pop()
        for e in fspa.out_edges(q):
            if e.dst not in reach:
                reach.add(e.dst)
                todo.append(e.dst)
    assert reach == set(fspa.states)
    for t in fspa.trap:
        assert t == max(fspa.states)
        assert fspa.out_edges(t) == (Edge(t, t, ((),)),)
    # every non-trap state can still reach acceptance
    alive = set(fspa.accepting)
    changed = True
    while changed:
        changed = False
        for e in fspa.edges:
            if e.dst in alive and e.src not in alive:
                alive.add(e.src)
                changed = True
    assert alive | set(fspa.trap) == set(fspa.states)


# ---- semantics ------------------------------------------------------------------------------------


@PROPERTY
@given(strategies.formulas(), strategies.traces())
def test_fspa_accepts_iff_robustness_positive(formula, trace):
    fspa = build_fspa(formula)
    assert fspa.accepts(trace) == (robustness(formula, trace) > 0)


@settings(max_examples=100, deadline=None)
@given(strategies.formulas(max_leaves=6))
def test_random_fspa_is_deterministic_complete_minimal(formula):
    fspa = build_fspa(formula)
    keys = fspa.predicates
    check_shape(fspa, list(letters(keys)))


FACTS = ["!(a & b)", "a | b", "a -> c", "!(a & b) & !(b & c)", "a"]


@st.composite
def fact_and_word(draw):
    fact = parse(draw(st.sampled_from(FACTS)))
    consistent = [x for x in letters(strategies.ATOM_NAMES) if holds(fact, x)]
    word = draw(st.lists(st.sampled_from(consistent), min_size=1, max_size=6))
    return fact, consistent, word


@settings(max_examples=150, deadline=None)
@given(strategies.formulas(max_leaves=6), fact_and_word())
def test_facts_preserve_the_language_on_consistent_traces(formula, fact_word):
    fact, consistent, word = fact_word
    fspa = build_fspa(formula, [fact])
    trace = trace_of(word, strategies.ATOM_NAMES)
    assert fspa.accepts(trace) == (robustness(formula, trace) > 0)
    assert fspa.is_deterministic() and fspa.is_complete()
    keys = fspa.predicates
    alphabet = [{k: x[k] for k in keys} for x in consistent]
    check_shape(fspa, alphabet)


@settings(max_examples=100, deadline=None)
@given(strategies.formulas(max_leaves=5), st.sampled_from(FACTS), strategies.traces())
def test_rules_enter_as_always(formula, rule, trace):
    kb = KnowledgeBase.of(rules=[parse(rule)])
    fspa = build_fspa(formula, kb)
    assert fspa.accepts(trace) == (robustness(ast.And(formula, ast.Always(parse(rule))), trace) > 0)


def test_zero_counts_as_false():
    fspa = build_fspa("F a")
    assert not fspa.accepts({"a": [0.0, 0.0]})
    assert fspa.accepts({"a": [0.0, 1e-9]})
    assert build_fspa("G !a").accepts({"a": [0.0]})  # the automaton's test is strict: 0 makes `a` false


def test_empty_trace_and_strong_next():
    assert not build_fspa("true").accepts({})
    assert build_fspa("true").accepts({"x": [1.0]})
    x = build_fspa("X a")
    assert not x.accepts({"a": [1.0]})  # strong next: false at the last step
    assert x.accepts({"a": [-1.0, 1.0]})
    assert build_fspa("!X a").accepts({"a": [1.0]})
    assert build_fspa("G false").states == (0,) and build_fspa("G false").trap == {0}


def test_cudd_and_autoref_agree():
    for text in [NAV2D, GRASPED, "G(a -> X (b U c)) & F c", "!(a U b) | X X G c"]:
        assert build_fspa(text, backend="autoref") == build_fspa(text, backend="cudd")


# ---- the paper's examples ---------------------------------------------------------------------------


def test_nav2d_fig7_has_the_papers_four_states_and_guards():
    fspa = build_fspa(NAV2D)
    keys = ("A", "B", "C", "D")
    assert len(fspa.states) == 4 and len(fspa.accepting) == 1 and len(fspa.trap) == 1
    (qf,), (tr,) = fspa.accepting, fspa.trap
    q0 = fspa.initial
    (q1,) = set(fspa.states) - {q0, qf, tr}
    assert (q0, q1, qf, tr) == (0, 1, 2, 3)
    want = {
        (q0, q0): "!A & !B & !C & !D",
        (q0, q1): "(A | B) & !C & !D",
        (q0, qf): "(A | B) & C & !D",
        (q0, tr): "D | (C & !A & !B)",
        (q1, q1): "!C & !D",
        (q1, qf): "C & !D",
        (q1, tr): "D",
        (qf, qf): "!D",
        (qf, tr): "D",
        (tr, tr): "true",
    }
    assert {(e.src, e.dst) for e in fspa.edges} == set(want)
    for (src, dst), text in want.items():
        expected = {tuple(x[k] for k in keys) for x in letters(keys) if holds(parse(text), x)}
        assert true_on(fspa, edge(fspa, src, dst).guard, keys) == expected, (src, dst)
    check_shape(fspa, list(letters(keys)))


def test_nav2d_guards_print_compactly():
    fspa = build_fspa(NAV2D)
    assert guard_text(edge(fspa, 1, 3)) == "D"
    assert guard_text(edge(fspa, 2, 2)) == "!D"
    assert guard_text(edge(fspa, 3, 3)) == "true"
    assert fspa.to_dict()["edges"][-1]["guard"] == [[]]
    check_guards_prime_irredundant(fspa, list(letters(fspa.predicates)))


def test_guard_text_parses_back():
    fspa = build_fspa(GRASPED)
    for style in ("ascii", "english"):
        for e in fspa.edges:
            back = parse(guard_text(e, style))
            assert true_on(fspa, e.guard, fspa.predicates) == {
                tuple(x[k] for k in fspa.predicates) for x in letters(fspa.predicates) if holds(back, x)
            }
    assert "¬" in guard_text(edge(fspa, 0, 0), "unicode")
    assert guard_text(()) == "false"


def test_fig_s1_fact_prunes_the_q0_to_final_edge():
    plain = build_fspa(GRASPED)
    (qf,) = plain.accepting
    shortcut = edge(plain, 0, qf)
    assert shortcut is not None
    assert true_on(plain, shortcut.guard, ("Reached", "Open", "Closed")) == {(True, True, True)}

    fact = parse("!(Open & Closed)")
    known = build_fspa(GRASPED, [fact])
    (qf,) = known.accepting
    assert edge(known, 0, qf) is None
    assert len(known.states) == len(plain.states)
    assert known.is_deterministic() and known.is_complete()
    # guards are simplified with the fact as a don't-care: Closed alone now leads to the trap
    (tr,) = known.trap
    assert guard_text(known.trap_edge(0)) == "Closed" and known.trap_edge(0).dst == tr
    assert guard_text(edge(known, 0, 1)) == "Reached & Open"
    # the same with the fact in a KnowledgeBase
    assert build_fspa(GRASPED, KnowledgeBase.of(facts=[fact])) == known
    # a letter that breaks the fact is refused rather than silently mapped
    with pytest.raises(ValueError, match="contradicts the facts"):
        known.step(0, {"Reached": True, "Open": True, "Closed": True})


def test_chain_of_21_then_steps_is_linear_and_fast():
    start = time.perf_counter()
    fspa = build_fspa(CHAIN21)
    elapsed = time.perf_counter() - start
    assert len(fspa.predicates) == 21
    assert len(fspa.states) == 22 and len(fspa.edges) == 43
    assert not fspa.trap and fspa.accepting == {21}
    for q in range(21):  # q --a_q--> q+1, otherwise stay
        assert guard_text(edge(fspa, q, q + 1)) == f"a{q}"
        assert guard_text(edge(fspa, q, q)) == f"!a{q}"
    assert elapsed < 2.0
    word = {f"a{i}": [1.0 if t == i else -1.0 for t in range(21)] for i in range(21)}
    assert fspa.accepts(word)
    word["a20"][20] = -1.0
    assert not fspa.accepts(word)


def test_nav2d_spec_file_with_knowledge():
    spec = load_spec(SPECS / "nav2d.tltl", require_task=True)
    fspa = build_fspa(spec.task, spec.knowledge)
    assert len(fspa.states) == 4
    (qf,) = fspa.accepting
    assert edge(fspa, 0, qf) is None  # regions are disjoint: A (or B) and C never hold together
    assert fspa.is_deterministic() and fspa.is_complete()
    # breaking a rule leads to the trap from every state, on every letter the facts allow
    (tr,) = fspa.trap
    facts, rules = spec.knowledge.fact_formula(), spec.knowledge.rule_formula()
    breaking = [x for x in letters(fspa.predicates) if holds(facts, x) and not holds(rules, x)]
    assert breaking
    for q in fspa.states:
        assert all(fspa.step(q, x) == tr for x in breaking)


# ---- the value type ---------------------------------------------------------------------------------


def test_to_dict_shape_and_round_trip():
    fspa = build_fspa(NAV2D)
    d = json.loads(json.dumps(fspa.to_dict()))
    assert set(d) == {"initial", "states", "accepting", "trap", "edges"}
    assert d["initial"] == 0 and d["states"] == [0, 1, 2, 3] and d["accepting"] == [2] and d["trap"] == [3]
    for e in d["edges"]:
        assert set(e) == {"src", "dst", "guard"}
        for clause in e["guard"]:
            for lit in clause:
                assert isinstance(lit[0], str) and isinstance(lit[1], bool) and len(lit) == 2
    assert {"src": 1, "dst": 3, "guard": [[["D", True]]]} in d["edges"]
    assert FSPA.from_dict(d) == fspa
    assert FSPA.from_dict(d).to_dict() == fspa.to_dict()
    with pytest.raises(ValueError, match="not an FSPA dict"):
        FSPA.from_dict({"edges": []})


def test_run_step_and_trap_edge():
    fspa = build_fspa(NAV2D)
    trace = {"A": [-1, 1, -1, -1], "B": [-1, -1, -1, -1], "C": [-1, -1, -1, 1], "D": [-1, -1, -1, -1]}
    assert fspa.run(trace) == [0, 1, 1, 2]
    assert fspa.accepts(trace)
    assert fspa.trap_edge(1) == Edge(1, 3, ((Literal("D", True),),))
    assert fspa.trap_edge(3) is None
    assert fspa.summary() == "FSPA: 4 states, 10 edges, 4 predicates"
    with pytest.raises(KeyError, match="D"):
        fspa.step(0, {"A": True, "B": False, "C": False})
    with pytest.raises(KeyError, match="D"):
        fspa.run({"A": [1.0], "B": [1.0], "C": [1.0]})


def test_to_dot_layout():
    dot = build_fspa(NAV2D).to_dot()
    assert "rankdir=LR" in dot and "__start -> q0;" in dot
    assert 'q2 [label="q2", shape=doublecircle];' in dot
    assert "q3 [" in dot and "color=red" in dot.split("q3 [", 1)[1].split("\n", 1)[0]
    assert 'q0 -> q0 [label="!A & !B & !C & !D"];' in dot
    assert 'q3 -> q3 [label="true"' in dot


def test_render_without_graphviz_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setattr(fspa_module.shutil, "which", lambda name: None)
    with pytest.raises(GraphvizNotFoundError) as err:
        render(build_fspa("F a"), tmp_path / "a.svg")
    assert "apt-get install graphviz" in str(err.value) and "brew install graphviz" in str(err.value)


def test_render_svg(tmp_path):
    require_system("dot", "graphviz")
    out = render(build_fspa(NAV2D), tmp_path / "nav2d.svg")
    assert out.read_text().lstrip().startswith("<")


# ---- feasibility ------------------------------------------------------------------------------------


def test_feasible_nav2d_has_a_shortest_witness():
    spec = load_spec(SPECS / "nav2d.tltl", require_task=True)
    result = check_feasibility(spec.task, spec.knowledge)
    assert result.feasible and not result.conflict
    assert len(result.witness) == 2  # A (or B), then C: the fact forbids both at once
    assert result.witness[0].src == 0 and result.witness[-1].dst in result.fspa.accepting
    # any letters satisfying the witness guards (and the facts) make a satisfying trace
    keys = result.fspa.predicates
    word = []
    for e in result.witness:
        clause = e.guard[0]
        word.append({k: any(lit.predicate == k and lit.positive for lit in clause) for k in keys})
    assert robustness(spec.formula(), trace_of(word, keys)) > 0
    text = result.describe().splitlines()
    assert text[0].startswith("feasible") and len(text) == 3
    assert "In(C)" in text[2] and guard_text(result.witness[1]) in text[2]
    assert len(check_feasibility(NAV2D).witness) == 1  # without the fact, A & C at once will do


def test_g_false_is_infeasible_because_traces_are_not_empty():
    result = check_feasibility("G false")
    assert not result.feasible and result.task_alone and result.conflict == ()
    assert "unsatisfiable" in result.describe()
    assert check_feasibility("G false", KnowledgeBase.of(facts=[parse("a")])).task_alone


def test_rule_conflicting_with_the_task_is_reported():
    rule = KBItem("rule", parse("!a"), name="never_a", text="rule never_a: !a")
    result = check_feasibility("F a", KnowledgeBase(rules=(rule,)))
    assert not result.feasible and not result.task_alone
    assert result.conflict == (rule,)
    assert "rule never_a: !a" in result.describe()


def test_minimal_conflict_among_three_items():
    f1 = KBItem("fact", parse("!(c & d)"), name="cd")
    r1 = KBItem("rule", parse("!b"), name="no_b")
    f2 = KBItem("fact", parse("a -> !c"), name="ac")
    result = check_feasibility("F a & F b", KnowledgeBase(facts=(f1, f2), rules=(r1,)))
    assert result.conflict == (r1,)


def test_conflict_that_needs_two_items():
    f1 = KBItem("fact", parse("a -> b"), name="ab")
    r1 = KBItem("rule", parse("!b"), name="no_b")
    f2 = KBItem("fact", parse("!(c & d)"), name="cd")
    result = check_feasibility("F a & F c", KnowledgeBase(facts=(f1, f2), rules=(r1,)))
    assert set(result.conflict) == {f1, r1}
    assert "each one is needed" in result.describe()


def test_facts_must_be_boolean():
    with pytest.raises(ValueError, match="Boolean"):
        build_fspa("F a", [parse("F b")])
