"""Errors a user can act on: where (file, line, column), what, the offending line with a caret, and a hint."""

from __future__ import annotations

import difflib
from collections.abc import Iterable

from tltl_bench.logic.ast import Span


class SpecError(Exception):
    """A problem in a formula or spec file, reported with its position and a suggested fix.

    Attributes:
        message: what is wrong, in one line.
        span: where it is (line/column, 1-based), or None when the problem has no single place.
        source: the text the span refers to, used to show the offending line.
        hint: a suggested fix, or None.
    """

    def __init__(
        self,
        message: str,
        span: Span | None = None,
        *,
        source: str | None = None,
        hint: str | None = None,
        notes: Iterable[str] = (),
    ) -> None:
        self.message = message
        self.span = span
        self.source = source
        self.hint = hint
        self.notes = tuple(notes)
        super().__init__(self.render())

    @property
    def line(self) -> int | None:
        return self.span.line if self.span else None

    @property
    def column(self) -> int | None:
        return self.span.column if self.span else None

    def render(self) -> str:
        """The message as the CLI prints it: `file:line:col: error: ...`, the line, a caret, the hint."""
        head = f"{self.span}: error: {self.message}" if self.span else f"error: {self.message}"
        out = [head]
        if self.span and self.source is not None:
            lines = self.source.splitlines()
            if 1 <= self.span.line <= len(lines):
                text = lines[self.span.line - 1].expandtabs(1)
                width = 1
                if self.span.end_line == self.span.line and self.span.end_column:
                    width = max(1, self.span.end_column - self.span.column)
                out.append(f"    {text}")
                out.append("    " + " " * (self.span.column - 1) + "^" * width)
        out.extend(f"note: {n}" for n in self.notes)
        if self.hint:
            out.append(f"hint: {self.hint}")
        return "\n".join(out)

    def __str__(self) -> str:
        return self.render()


def closest(word: str, candidates: Iterable[str], cutoff: float = 0.6) -> str | None:
    """The candidate most like `word` (case-insensitive), or None if nothing is close."""
    pool = list(candidates)
    lowered = {c.lower(): c for c in pool}
    hit = difflib.get_close_matches(word.lower(), list(lowered), n=1, cutoff=cutoff)
    return lowered[hit[0]] if hit else None
