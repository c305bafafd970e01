"""Spec files: declarations, template expansion, includes, and errors a user can act on."""

from __future__ import annotations

import textwrap

import pytest

from tltl_bench.logic import Atom, SpecError, parse
from tltl_bench.logic.spec import load_spec, loads_spec

from conftest import SPECS

KITCHEN_KB = """\
predicate Reached(obj) "the end effector is at obj"
predicates GripperOpen, GripperClosed
template Grasped(obj) := F (Reached(obj) & GripperOpen) & F GripperClosed
                         & (!GripperClosed U (Reached(obj) & GripperOpen))
fact gripper: !(GripperOpen & GripperClosed)
"""


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_nav2d_spec_loads():
    spec = load_spec(SPECS / "nav2d.tltl", require_task=True)
    assert spec.name == "nav2d"
    assert spec.task == parse("(F In(A) | F In(B)) & F In(C) & (!In(C) U (In(A) | In(B))) & G !In(D)")
    assert spec.predicate_keys(with_knowledge=False) == ("In(A)", "In(B)", "In(C)", "In(D)")
    assert [i.name for i in spec.knowledge.facts] == ["disjoint"]
    assert [i.name for i in spec.knowledge.rules] == ["walls"]
    walls = "Inside(west) & Inside(east) & Inside(south) & Inside(north)"
    assert spec.formula() == parse(
        f"(F In(A) | F In(B)) & F In(C) & (!In(C) U (In(A) | In(B))) & G !In(D) & G ({walls})"
    )


def test_template_expansion_with_nested_templates():
    spec = loads_spec(
        """
        predicate Reached(obj)
        predicates Open, Closed
        template Grasped(o) := F (Reached(o) & Open) & F Closed
        template PickedAndPlaced(o, goal) := Grasped(o) & F Reached(goal)
        task pp: PickedAndPlaced(sausage, grill)
        """
    )
    assert spec.task == parse("F (Reached(sausage) & Open) & F Closed & F Reached(grill)")
    assert spec.name == "pp"


def test_include_shares_a_knowledge_base(tmp_path):
    write(tmp_path, "kitchen.kb", KITCHEN_KB)
    task = write(tmp_path, "cook.tltl", 'include "kitchen.kb"\ntask cook: Grasped(sausage)\n')
    spec = load_spec(task)
    assert spec.task.left.left == parse("F (Reached(sausage) & GripperOpen)")
    assert [i.name for i in spec.knowledge.facts] == ["gripper"]
    assert spec.knowledge.facts[0].text == "fact gripper: !(GripperOpen & GripperClosed)"
    assert len(spec.files) == 2


def test_diamond_includes_are_read_once(tmp_path):
    write(tmp_path, "base.kb", "predicate P\n")
    write(tmp_path, "left.kb", 'include "base.kb"\ntemplate L := F P\n')
    write(tmp_path, "right.kb", 'include "base.kb"\ntemplate R := G P\n')
    spec = load_spec(write(tmp_path, "t.tltl", 'include "left.kb"\ninclude "right.kb"\ntask t: L & R\n'))
    assert spec.task == parse("F P & G P")


def test_kb_only_file_has_no_task(tmp_path):
    spec = load_spec(write(tmp_path, "kitchen.kb", KITCHEN_KB))
    assert spec.task is None
    with pytest.raises(SpecError, match="defines no task"):
        load_spec(tmp_path / "kitchen.kb", require_task=True)


def test_comments_and_multiline_statements():
    spec = loads_spec("predicates a, b  # two\ntask t:\n  a   # first\n  U b\n")
    assert spec.task == parse("a U b")


# Each malformed spec: (text, message fragment, hint fragment or None, line, column).
MALFORMED = [
    ("predicate a\ntask t: a &&& a\n", "unknown operator `&&&`", "write `&`", 2, 11),
    ("predicate a\ntask t: a = a\n", "unknown operator `=`", "TLTL has no `=`", 2, 11),
    ("predicate a\ntask t: a == a\n", "unknown operator `==`", "comparison belongs in a predicate", 2, 11),
    ("predicate a\ntask t: a < 3\n", "unknown operator `<`", "no comparisons", 2, 11),
    ("predicate a\ntask t: (a & (a | a)\n", "a `(` is never closed", "add the missing `)`", 2, 9),
    ("predicate a\ntask t: a & a)\n", "no matching `(`", "remove it", 2, 14),
    ("predicate a\ntask t: eventualy a\n", "after `eventualy`", "did you mean `eventually`", 2, 9),
    ("predicate a\ntask t: a &\n", "ends in the middle", "needs a formula", 2, 11),
    ("predicate a\ntask t: a a\n", "unexpected name `a`", "side by side", 2, 11),
    ("predicate a\ntask t: f a\n", "after `f`", "did you mean `F`", 2, 9),
    (
        "predicate Reached(o)\ntemplate Grasped(o) := F Reached(o)\ntask t: Grapsed(x)\n",
        "unknown name `Grapsed`",
        "did you mean the template `Grasped`",
        3,
        9,
    ),
    ("predicate Reached(o)\ntask t: F Reachd(x)\n", "unknown name `Reachd`", "predicate `Reached`", 2, 11),
    (
        "predicate Reached(o)\ntemplate G2(o) := F Reached(o)\ntask t: G2(a, b)\n",
        "takes 1 argument (o), given 2",
        None,
        3,
        9,
    ),
    ("predicate Reached(o)\ntask t: F Reached\n", "takes 1 argument (o), given 0", None, 2, 11),
    (
        "predicate p\ntemplate A := F B\ntemplate B := G A\ntask t: A\n",
        "recursive (A → B → A)",
        "cannot call",
        3,
        17,
    ),
    ("task t: F ghost\n", "unknown name `ghost`", "declare the predicates", 1, 11),
    ("predicate a\nfact f: F a\ntask t: a\n", "uses a temporal operator", "G is implied", 2, 1),
    ("predicate a\ntask t: a\ntask u: a\n", "defines one task", None, 3, 1),
    ("predicate a\ntemplate T2 := a\ntemplate T2 := a\ntask t: a\n", "defined twice", None, 3, 1),
    ("predicate a\ntemplate V(r) := F r\ntask t: V(a)\n", "`r` is a template parameter", "Reached(r)", 2, 20),
    ("predicate a\ntemplate V(r) : F a\ntask t: V(a)\n", "unexpected `:`", "`:=`", 2, 15),
    ('include "missing.kb"\n', "cannot include", None, 1, 1),
    ("predicate a\ntask t: a ~ a\n", "unknown operator `~`", "`!` or `not`", 2, 11),
]


@pytest.mark.parametrize(("text", "message", "hint", "line", "column"), MALFORMED)
def test_malformed_specs_give_clear_errors(text, message, hint, line, column):
    with pytest.raises(SpecError) as info:
        loads_spec(text, file="bad.tltl")
    err = info.value
    rendered = err.render()
    assert message in rendered
    if hint is not None:
        assert err.hint is not None and hint in err.hint
    assert (err.line, err.column) == (line, column), rendered
    # the rendering names the file and position, and shows the line with a caret under the column
    assert rendered.startswith(f"bad.tltl:{line}:{column}: error: ")
    shown, caret = rendered.splitlines()[1:3]
    assert shown.strip() == text.splitlines()[line - 1].strip()
    assert caret.index("^") - 4 == column - 1


def test_error_in_included_file_names_that_file(tmp_path):
    write(tmp_path, "kb.kb", "predicate a\nfact: a &&& a\n")
    path = write(tmp_path, "t.tltl", 'include "kb.kb"\ntask t: a\n')
    with pytest.raises(SpecError) as info:
        load_spec(path)
    assert info.value.span.file.endswith("kb.kb")
    assert "included from" in info.value.render()


def test_include_cycle_is_an_error(tmp_path):
    write(tmp_path, "a.kb", 'include "b.kb"\npredicate p\n')
    write(tmp_path, "b.kb", 'include "a.kb"\n')
    with pytest.raises(SpecError, match="include cycle"):
        load_spec(tmp_path / "a.kb")


def test_included_file_cannot_define_a_task(tmp_path):
    write(tmp_path, "kb.kb", "predicate a\ntask inner: a\n")
    with pytest.raises(SpecError, match="cannot define a task"):
        load_spec(write(tmp_path, "t.tltl", 'include "kb.kb"\ntask t: a\n'))


def test_missing_file():
    with pytest.raises(SpecError, match="no such spec file"):
        load_spec("does/not/exist.tltl")


def test_expanded_atoms_carry_their_arguments():
    spec = loads_spec("predicate R(o, g)\ntemplate P(x) := F R(x, grill)\ntask t: P(bun)\n")
    assert spec.task.arg == Atom("R", ("bun", "grill"))
