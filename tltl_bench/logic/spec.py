"""Spec files: templates, predicate declarations, a knowledge base and one named task.

A spec file reads top to bottom as a list of statements (``#`` starts a comment)::

    include "kitchen.kb"                      # another spec file, relative to this one

    predicates A "inside region A", B, C, D   # every predicate the formulas use, with its arity
    predicate Reached(obj) "the end effector is at obj"

    template Visit(obj) := eventually Reached(obj)     # parameterised formula, expanded at load time

    fact gripper: not (GripperOpen and GripperClosed)  # holds in every state of the world
    rule safe: InSafeBox                               # safety: must hold at every step

    task nav2d: (F A | F B) & F C & (!C U (A | B)) & G !D

Templates may use other templates; recursion, unknown names and a wrong number of arguments are errors
that point at the offending text. Template parameters name objects: they appear inside a predicate's (or
another template's) parentheses and are replaced by the call's arguments. Facts and rules are Boolean
formulas (no temporal operator: "at every step" is implied); see `tltl_bench.logic.kb` for how they differ.
An included file contributes its predicates, templates, facts and rules, but may not define a task.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from tltl_bench.logic import ast
from tltl_bench.logic.errors import SpecError, closest
from tltl_bench.logic.kb import KBItem, KnowledgeBase, is_propositional
from tltl_bench.logic.parser import parse_statements


@dataclass(frozen=True)
class PredicateDecl:
    """A declared predicate: its name, parameter names (its arity) and a description."""

    name: str
    params: tuple[str, ...] = ()
    doc: str | None = None
    span: ast.Span | None = field(default=None, compare=False)


@dataclass(frozen=True)
class Template:
    """A parameterised formula; `body` is stored unexpanded and expanded at each use."""

    name: str
    params: tuple[str, ...]
    body: ast.Formula
    span: ast.Span | None = field(default=None, compare=False)


@dataclass(frozen=True)
class Spec:
    """A loaded spec: the task and knowledge base with every template expanded.

    Attributes:
        name: the task's name (the file's stem when it defines no task).
        task: the expanded task formula, or None for a file with only a knowledge base.
        knowledge: facts and rules, expanded.
        predicates: declared predicates by name.
        templates: templates by name.
        path: the file it was loaded from, if any.
        files: every file read (this one and its includes), in order.
    """

    name: str
    task: ast.Formula | None
    knowledge: KnowledgeBase
    predicates: Mapping[str, PredicateDecl]
    templates: Mapping[str, Template]
    path: str | None = None
    files: tuple[str, ...] = ()
    task_span: ast.Span | None = field(default=None, compare=False)

    def formula(self, with_rules: bool = True) -> ast.Formula:
        """The task, conjoined with G(rules) when `with_rules` (facts stay assumptions: see `kb`)."""
        if self.task is None:
            raise SpecError(f"{self.path or self.name} defines no task")
        if with_rules and self.knowledge.rules:
            return ast.And(self.task, ast.Always(self.knowledge.rule_formula()))
        return self.task

    def predicate_keys(self, with_knowledge: bool = True) -> tuple[str, ...]:
        """Sorted predicate instances (trace keys) that the task (and knowledge base) read."""
        keys: set[str] = set()
        if self.task is not None:
            keys.update(ast.predicate_keys(self.task))
        if with_knowledge:
            for item in self.knowledge.items:
                keys.update(ast.predicate_keys(item.formula))
        return tuple(sorted(keys))


TASK_DIR = Path(__file__).resolve().parent.parent.parent / "tasks"
"""The specs that ship with the project, in a checkout (an installed package holds them under
``tltl_bench/tasks``)."""


def task_path(name: str) -> Path:
    """Path of a spec shipped with the project (`tasks/NAME`)."""
    from importlib import resources

    packaged = resources.files("tltl_bench").joinpath("tasks", name)
    if packaged.is_file():
        return Path(str(packaged))
    return TASK_DIR / name


def load_spec(path: str | Path, *, require_task: bool = False) -> Spec:
    """Load a spec file (and its includes), expanding templates.

    Args:
        path: the `.tltl` (or `.kb`) file.
        require_task: raise if the file defines no task.

    Raises:
        SpecError: for any problem in the file or its includes, with file, line, column and a hint.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(f"no such spec file: {path}") from None
    except UnicodeDecodeError as err:
        raise SpecError(f"{path} is not UTF-8 text ({err.reason})") from None
    return loads_spec(text, file=str(path), require_task=require_task)


def loads_spec(text: str, *, file: str | None = None, require_task: bool = False) -> Spec:
    """Load a spec from text; `file` names it in errors and anchors relative includes."""
    loader = _Loader()
    loader.read(text, file, stack=())
    spec = loader.finish(file)
    if require_task and spec.task is None:
        raise SpecError(
            f"{file or 'the spec'} defines no task",
            hint="add a statement `task NAME: <formula>`",
        )
    return spec


class _Loader:
    def __init__(self) -> None:
        self.sources: dict[str | None, str] = {}
        self.files: list[str] = []
        self.predicates: dict[str, PredicateDecl] = {}
        self.templates: dict[str, Template] = {}
        self.kb_raw: list[tuple[str, str | None, ast.Span | None, ast.Formula, str | None]] = []
        self.task: tuple[str, ast.Span | None, ast.Formula, str | None] | None = None

    # -- reading -----------------------------------------------------------------------------------
    def error(self, message: str, span: ast.Span | None, hint: str | None = None, notes=()) -> SpecError:
        source = self.sources.get(span.file) if span else None
        return SpecError(message, span, source=source, hint=hint, notes=notes)

    def read(self, text: str, file: str | None, stack: tuple[str, ...]) -> None:
        self.sources[file] = text
        if file is not None:
            self.files.append(file)
        try:
            statements = parse_statements(text, file=file)
        except SpecError as err:
            if stack:
                err.notes = (*err.notes, f"included from {stack[-1]}")
            raise
        for st in statements:
            kind, span = st[0], st[1]
            if kind == "include":
                self._include(st[2], span, file, stack)
            elif kind == "predicates":
                for name, params, doc, sig_span in st[2]:
                    self._declare(PredicateDecl(name, params, doc, sig_span))
            elif kind == "template":
                _, _, name, params, body = st
                self._template(Template(name, params, body, span))
            elif kind in ("fact", "rule"):
                _, _, name, body = st
                self.kb_raw.append((kind, name, span, body, _statement_text(text, span)))
            elif kind == "task":
                _, _, name, body = st
                if stack:
                    raise self.error(
                        f"an included file cannot define a task (`{name}`)",
                        span,
                        hint="move the task into the file that includes this one",
                        notes=[f"included from {stack[-1]}"],
                    )
                if self.task is not None:
                    raise self.error(
                        f"a spec file defines one task; `{self.task[0]}` is already defined",
                        span,
                        notes=[f"first task at {self.task[1]}"],
                        hint="put the second task in a file of its own (both can include shared definitions)",
                    )
                self.task = (name, span, body, _statement_text(text, span))

    def _include(self, target: str, span: ast.Span | None, file: str | None, stack: tuple[str, ...]) -> None:
        base = Path(file).parent if file else Path.cwd()
        path = (base / target).resolve()
        key = str(path)
        here = str(Path(file).resolve()) if file else "<text>"
        if key in (*stack, here):
            raise self.error(
                f'include cycle: "{target}" includes this file again',
                span,
                hint="remove one of the includes; shared definitions belong in one file included by both",
            )
        if key in {str(Path(f).resolve()) for f in self.files}:
            return  # already read (a diamond of includes): its definitions are in
        if not path.exists():
            near = (
                closest(path.name, [p.name for p in path.parent.glob("*")]) if path.parent.exists() else None
            )
            hint = f'did you mean "{near}"?' if near else "the path is relative to the including file"
            raise self.error(f'cannot include "{target}": no such file ({path})', span, hint=hint)
        rel = _display_path(path, file)
        self.read(path.read_text(encoding="utf-8"), rel, (*stack, here))

    def _declare(self, decl: PredicateDecl) -> None:
        if decl.name in self.templates:
            raise self.error(
                f"`{decl.name}` is already a template",
                decl.span,
                notes=[f"template defined at {self.templates[decl.name].span}"],
            )
        old = self.predicates.get(decl.name)
        if old is not None and old.params != decl.params:
            raise self.error(
                f"predicate `{decl.name}` declared again with {len(decl.params)} parameter(s)",
                decl.span,
                notes=[f"first declared at {old.span} with {len(old.params)}"],
            )
        self.predicates.setdefault(decl.name, decl)

    def _template(self, tpl: Template) -> None:
        if tpl.name in self.predicates:
            raise self.error(
                f"`{tpl.name}` is already a declared predicate",
                tpl.span,
                notes=[f"declared at {self.predicates[tpl.name].span}"],
            )
        if tpl.name in self.templates:
            raise self.error(
                f"template `{tpl.name}` is defined twice",
                tpl.span,
                notes=[f"first definition at {self.templates[tpl.name].span}"],
            )
        if len(set(tpl.params)) != len(tpl.params):
            raise self.error(f"template `{tpl.name}` repeats a parameter name", tpl.span)
        self.templates[tpl.name] = tpl

    # -- expanding ----------------------------------------------------------------------------------
    def finish(self, file: str | None) -> Spec:
        facts, rules = [], []
        for kind, name, span, body, text in self.kb_raw:
            formula = self.expand(body, {}, ())
            if not is_propositional(formula):
                raise self.error(
                    f"a {kind} is a Boolean formula over predicates; this one uses a temporal operator",
                    span,
                    hint="drop the operator: a fact or rule already holds at every step (G is implied)",
                )
            (facts if kind == "fact" else rules).append(KBItem(kind, formula, name, span, text))
        task = None
        name = Path(file).stem if file else "spec"
        task_span = None
        if self.task is not None:
            name, task_span, body, _ = self.task
            task = self.expand(body, {}, ())
        return Spec(
            name=name,
            task=task,
            knowledge=KnowledgeBase(tuple(facts), tuple(rules)),
            predicates=dict(self.predicates),
            templates=dict(self.templates),
            path=file,
            files=tuple(self.files),
            task_span=task_span,
        )

    def expand(self, f: ast.Formula, env: dict[str, str], stack: tuple[str, ...]) -> ast.Formula:
        if isinstance(f, ast.Constant):
            return f
        if isinstance(f, ast.Atom):
            return self._expand_atom(f, env, stack)
        kids = [self.expand(c, env, stack) for c in f.children]
        return type(f)(*kids, span=f.span)

    def _expand_atom(self, atom: ast.Atom, env: dict[str, str], stack: tuple[str, ...]) -> ast.Formula:
        args = tuple(env.get(a, a) for a in atom.args)
        if atom.name in env and not atom.args:
            raise self.error(
                f"`{atom.name}` is a template parameter, used here as a formula",
                atom.span,
                hint="parameters name objects: use them inside a predicate's parentheses, "
                f"e.g. `Reached({atom.name})`",
            )
        tpl = self.templates.get(atom.name)
        if tpl is not None:
            if atom.name in stack:
                chain = " → ".join((*stack[stack.index(atom.name) :], atom.name))
                raise self.error(
                    f"template `{atom.name}` is recursive ({chain})",
                    atom.span,
                    hint="templates expand at load time, so they cannot call themselves",
                )
            if len(args) != len(tpl.params):
                raise self.error(
                    f"template `{tpl.name}` takes {_count(tpl.params)}, given {len(args)}",
                    atom.span,
                    notes=[f"`{tpl.name}({', '.join(tpl.params)})` is defined at {tpl.span}"],
                )
            return self.expand(tpl.body, dict(zip(tpl.params, args)), (*stack, atom.name))
        decl = self.predicates.get(atom.name)
        if decl is not None:
            if len(args) != len(decl.params):
                signature = f"{decl.name}({', '.join(decl.params)})" if decl.params else decl.name
                raise self.error(
                    f"predicate `{decl.name}` takes {_count(decl.params)}, given {len(args)}",
                    atom.span,
                    notes=[f"declared as `{signature}` at {decl.span}"],
                )
            return ast.Atom(atom.name, args, span=atom.span)
        known = list(self.templates) + list(self.predicates)
        guess = closest(atom.name, known)
        if guess:
            kind = "template" if guess in self.templates else "predicate"
            hint = f"did you mean the {kind} `{guess}`?"
        elif not self.predicates:
            hint = f"declare the predicates a spec uses, e.g. `predicate {atom.name}`"
        else:
            hint = f"declare it with `predicate {atom.name}`, or define a template of that name"
        raise self.error(
            f"unknown name `{atom.name}`: not a template or a declared predicate", atom.span, hint=hint
        )


def _count(params: tuple[str, ...]) -> str:
    n = len(params)
    return "no arguments" if n == 0 else f"{n} argument{'s' if n != 1 else ''} ({', '.join(params)})"


def _statement_text(text: str, span: ast.Span | None) -> str | None:
    if span is None:
        return None
    lines = text.splitlines()[span.line - 1 : (span.end_line or span.line)]
    if not lines:
        return None
    if span.end_line == span.line and span.end_column:
        lines[0] = lines[0][: span.end_column - 1]
    lines[0] = lines[0][span.column - 1 :]
    return " ".join(x.split("#", 1)[0].strip() for x in lines).strip()


def _display_path(path: Path, including: str | None) -> str:
    """A path as short as makes sense in messages: relative to the working directory when inside it."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)
