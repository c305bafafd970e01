"""Parse TLTL text into AST nodes with one LALR parser built from the packaged `tltl.lark` grammar.

Lark's exceptions never leave this module: every syntax error becomes a `SpecError` that names the
line and column, shows the line with a caret and, where it can, suggests the fix.
"""

from __future__ import annotations

import re
from functools import lru_cache
from importlib import resources

from lark import Lark, Token, Transformer, Tree, v_args
from lark.exceptions import UnexpectedCharacters, UnexpectedInput, UnexpectedToken, VisitError

from tltl_bench.logic import ast
from tltl_bench.logic.errors import SpecError, closest

KEYWORDS = (
    "not", "next", "eventually", "always", "until", "then", "and", "or", "implies", "true", "false",
)  # fmt: skip
OPERATOR_SYMBOLS = ("X", "F", "G", "U", "T")
STATEMENT_KEYWORDS = ("include", "predicate", "predicates", "template", "fact", "rule", "task")

# How an expected terminal reads in a message.
_READABLE = {
    "NAME": "a predicate name",
    "SIGNED_NUMBER": "a number",
    "STRING": 'a quoted file name ("...")',
    "$END": "the end of the formula",
    "TRUE": "true",
    "FALSE": "false",
}


@lru_cache(maxsize=1)
def _parser() -> Lark:
    grammar = resources.files("tltl_bench.logic").joinpath("tltl.lark").read_text(encoding="utf-8")
    return Lark(
        grammar,
        parser="lalr",
        start=["start_formula", "specfile"],
        propagate_positions=True,
        maybe_placeholders=True,
    )


def _span(meta, file: str | None) -> ast.Span | None:
    if getattr(meta, "empty", True):
        return None
    return ast.Span(meta.line, meta.column, meta.end_line, meta.end_column, file)


@v_args(meta=True)
class _ToAst(Transformer):
    """Builds AST nodes (formulas, and the raw statements of a spec file) from lark's parse tree."""

    def __init__(self, file: str | None) -> None:
        super().__init__()
        self.file = file

    def _s(self, meta):
        return _span(meta, self.file)

    # formulas
    def start_formula(self, meta, children):
        return children[0]

    def true(self, meta, children):
        return ast.Constant(True, span=self._s(meta))

    def false(self, meta, children):
        return ast.Constant(False, span=self._s(meta))

    def atom(self, meta, children):
        name, *args = children
        args = tuple(str(a) for a in args if a is not None)
        return ast.Atom(str(name), args, span=self._s(meta))

    def not_(self, meta, children):
        return ast.Not(children[0], span=self._s(meta))

    def next_(self, meta, children):
        return ast.Next(children[0], span=self._s(meta))

    def eventually(self, meta, children):
        return ast.Eventually(children[0], span=self._s(meta))

    def always(self, meta, children):
        return ast.Always(children[0], span=self._s(meta))

    def and_(self, meta, children):
        return ast.And(children[0], children[1], span=self._s(meta))

    def or_(self, meta, children):
        return ast.Or(children[0], children[1], span=self._s(meta))

    def implies(self, meta, children):
        return ast.Implies(children[0], children[1], span=self._s(meta))

    def until(self, meta, children):
        return ast.Until(children[0], children[1], span=self._s(meta))

    def then(self, meta, children):
        return ast.Then(children[0], children[1], span=self._s(meta))

    # spec-file statements: plain tuples, interpreted by `tltl_bench.logic.spec`
    def specfile(self, meta, children):
        return list(children)

    def include(self, meta, children):
        return ("include", self._s(meta), str(children[0])[1:-1])

    def predicates(self, meta, children):
        return ("predicates", self._s(meta), list(children))

    def predicate_sig(self, meta, children):
        name, *rest = children
        doc = None
        if rest and isinstance(rest[-1], Token) and rest[-1].type == "STRING":
            doc = str(rest.pop())[1:-1]
        elif rest and rest[-1] is None:
            rest.pop()
        params = tuple(str(p) for p in rest if p is not None)
        return (str(name), params, doc, self._s(meta))

    def template(self, meta, children):
        name, *rest = children
        body = rest.pop()
        params = tuple(str(p) for p in rest if p is not None)
        return ("template", self._s(meta), str(name), params, body)

    def fact(self, meta, children):
        name, body = children
        return ("fact", self._s(meta), None if name is None else str(name), body)

    def rule(self, meta, children):
        name, body = children
        return ("rule", self._s(meta), None if name is None else str(name), body)

    def task(self, meta, children):
        name, body = children
        return ("task", self._s(meta), str(name), body)


def parse(text: str, *, file: str | None = None) -> ast.Formula:
    """Parse one TLTL formula.

    Args:
        text: the formula, e.g. ``"(F A | F B) & F C & (!C U (A | B)) & G !D"``.
        file: a name to show in error messages.

    Returns:
        The formula's AST (templates are not expanded here; see `tltl_bench.logic.spec`).

    Raises:
        SpecError: on a syntax error, with line, column and a hint.
    """
    if not text.strip():
        raise SpecError("empty formula", hint="write a formula such as `F goal & G !obstacle`")
    return _run(text, "start_formula", file)


def parse_statements(text: str, *, file: str | None = None) -> list[tuple]:
    """Parse a spec file into raw statements; `tltl_bench.logic.spec.load_spec` gives them meaning."""
    return _run(text, "specfile", file)


def _run(text: str, start: str, file: str | None):
    try:
        tree = _parser().parse(text, start=start)
    except UnexpectedInput as err:
        raise _translate(err, text, file, start) from None
    try:
        return _ToAst(file).transform(tree)
    except VisitError as err:  # pragma: no cover - a bug in the transformer, not in the user's text
        raise err.orig_exc from None


# ---- turning lark's errors into SpecErrors -------------------------------------------------------------


def _readable_expected(names) -> list[str]:
    parser = _parser()
    out = set()
    for name in names:
        if name in _READABLE:
            out.add(_READABLE[name])
            continue
        try:
            pattern = parser.get_terminal(name).pattern
        except KeyError:
            continue
        if pattern.type == "str":
            out.add(f"`{pattern.value}`")
    return sorted(out)


def _unclosed_paren(text: str, upto: int) -> tuple[int, int] | None:
    """The (line, column) of the innermost `(` before offset `upto` that is still open, if any."""
    stack: list[int] = []
    for m in re.finditer(r"#[^\n]*|[()]", text[:upto]):
        tok = m.group()
        if tok == "(":
            stack.append(m.start())
        elif tok == ")" and stack:
            stack.pop()
    if not stack:
        return None
    pos = stack[-1]
    line = text.count("\n", 0, pos) + 1
    column = pos - (text.rfind("\n", 0, pos) + 1) + 1
    return line, column


def _offset(text: str, line: int, column: int) -> int:
    lines = text.splitlines(keepends=True)
    return sum(len(x) for x in lines[: line - 1]) + column - 1


def _run_at(text: str, offset: int, chars: str) -> str:
    """The run of characters from `chars` around `offset`."""
    start = offset
    while start > 0 and text[start - 1] in chars:
        start -= 1
    end = offset
    while end < len(text) and text[end] in chars:
        end += 1
    return text[start:end]


def _keyword_hint(word: str) -> str | None:
    if word in STATEMENT_KEYWORDS:
        return f"`{word}` starts a statement of a spec file and cannot be used inside a formula"
    guess = closest(word, KEYWORDS, cutoff=0.75)
    if guess and guess != word:
        return f"`{word}` is not a keyword; did you mean `{guess}`?"
    if word in ("x", "f", "g", "u", "t"):
        return f"operators are upper case: did you mean `{word.upper()}`?"
    return None


def _translate(err: UnexpectedInput, text: str, file: str | None, start: str) -> SpecError:
    line, column = err.line, err.column
    if line is None or line < 1:  # lark reports an error at the very end with -1
        line = text.count("\n") + 1
        column = len(text.splitlines()[-1]) + 1 if text.splitlines() else 1
    span = ast.Span(line, column, file=file)
    what = "formula" if start == "start_formula" else "spec"

    if isinstance(err, UnexpectedCharacters):
        offset = _offset(text, line, column)
        ch = text[offset] if offset < len(text) else ""
        run = _run_at(text, offset, "=<>!&|")
        if ch == "=" or "=" in run:
            if run in ("==", "="):
                hint = (
                    "TLTL has no `=` or `==`: a comparison belongs in a predicate (a named function "
                    "f(s) > 0 in the predicate library, used here by name); write `->` for implication"
                )
            elif run == "!=":
                hint = "TLTL has no `!=`: write `!(...)` for negation, or define a predicate"
            else:
                hint = "`=` is not an operator: write `->` for implication and `:=` to define a template"
            return SpecError(f"unknown operator `{run or ch}`", span, source=text, hint=hint)
        if ch in "<>":
            return SpecError(
                f"unknown operator `{run or ch}`",
                span,
                source=text,
                hint="TLTL has no comparisons: each predicate is a function f(s) > 0 in the predicate "
                "library; use it by name, e.g. `Near(goal)`",
            )
        if ch == ":" and text[offset : offset + 2] != ":=":
            return SpecError(
                "unexpected `:`",
                span,
                source=text,
                hint="a template is defined with `:=` (`template Name(x) := ...`); "
                "`fact`, `rule` and `task` take `:`",
            )
        if ch == "~":
            return SpecError(
                "unknown operator `~`", span, source=text, hint="write `!` or `not` for negation"
            )
        if ch == "'":
            return SpecError("unexpected `'`", span, source=text, hint='file names are quoted with `"`')
        return SpecError(f"unexpected character `{ch}`", span, source=text)

    assert isinstance(err, UnexpectedToken)
    tok = err.token
    expected = _readable_expected(err.expected)
    history = list(getattr(err, "token_history", None) or [])
    prev = history[-1] if history else None
    offset = _offset(text, line, column)

    if tok.type == "$END":
        opened = _unclosed_paren(text, len(text))
        if opened and "RPAR" in err.expected:
            return SpecError(
                "unbalanced parenthesis: a `(` is never closed",
                ast.Span(opened[0], opened[1], file=file),
                source=text,
                hint="add the missing `)`",
            )
        if start == "specfile":
            return SpecError(
                "the spec ends in the middle of a statement",
                span,
                source=text,
                hint="every `fact`, `rule`, `template` and `task` needs a formula after its `:`/`:=`",
            )
        return SpecError(
            "the formula ends too early",
            span,
            source=text,
            hint="an operator needs its operand(s): expected " + ", ".join(expected[:6]),
        )

    value = str(tok)
    if value == ")" and _unclosed_paren(text, offset) is None:
        return SpecError(
            "unbalanced parenthesis: this `)` has no matching `(`",
            span,
            source=text,
            hint="remove it, or add the `(` it closes",
        )
    if value and value[0] in "&|":
        run = _run_at(text, offset, "&|")
        if len(run) > 2 or set(run) == {"&", "|"}:
            sym = "&" if "&" in run and "|" not in run else "|" if "|" in run and "&" not in run else None
            fix = {"&": "write `&` (or `&&`, `and`)", "|": "write `|` (or `||`, `or`)"}.get(
                sym, "use `&` for and, `|` for or"
            )
            return SpecError(
                f"unknown operator `{run}`",
                ast.Span(line, column - len(run) + len(value), file=file),
                source=text,
                hint=fix,
            )
    if prev is not None and prev.type == "NAME":
        hint = _keyword_hint(str(prev))
        if hint:
            return SpecError(
                f"unexpected {_describe(tok)} after `{prev}`",
                ast.Span(prev.line, prev.column, prev.end_line, prev.end_column, file),
                source=text,
                hint=hint,
            )
    if tok.type == "NAME":
        hint = _keyword_hint(value)
        if hint is None and prev is not None and prev.type in ("NAME", "RPAR", "TRUE", "FALSE"):
            hint = (
                "two formulas stand side by side: join them with an operator "
                "(`&`, `|`, `->`, `U`, `T`), or start a new statement"
            )
        return SpecError(f"unexpected {_describe(tok)} in the {what}", span, source=text, hint=hint)
    hint = "expected " + ", ".join(expected[:8]) if expected else None
    return SpecError(f"unexpected {_describe(tok)} in the {what}", span, source=text, hint=hint)


def _describe(tok: Token) -> str:
    if tok.type == "NAME":
        return f"name `{tok}`"
    return f"`{tok}`"


def parse_tree_debug(text: str) -> Tree:  # pragma: no cover - a developer's aid
    """The raw lark parse tree of a formula."""
    return _parser().parse(text, start="start_formula")
