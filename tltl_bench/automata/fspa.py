"""The FSPA value type, its construction from a formula, and its text, JSON and Graphviz forms."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tltl_bench.automata import _bdd
from tltl_bench.automata.translate import Compiler
from tltl_bench.logic import ast
from tltl_bench.logic.kb import KBItem, KnowledgeBase
from tltl_bench.logic.parser import parse


@dataclass(frozen=True, order=True)
class Literal:
    """A predicate or its negation; true iff the predicate's value is > 0 (resp. ≤ 0)."""

    predicate: str
    positive: bool = True


Clause = tuple[Literal, ...]
"""A conjunction of literals; ``()`` is true."""

Guard = tuple[Clause, ...]
"""A DNF: a disjunction of clauses; ``()`` is false and ``((),)`` is true."""


@dataclass(frozen=True)
class Edge:
    """One FSPA transition; `guard` is a DNF over predicate literals (see `Guard`)."""

    src: int
    dst: int
    guard: Guard

    def holds(self, truth: Mapping[str, bool]) -> bool:
        """Is the guard true for this letter (predicate key → truth value)?"""
        return _holds(self.guard, truth)


_TRUE: Guard = ((),)
_STYLES = {
    "ascii": ("!", " & ", " | "),
    "unicode": ("¬", " ∧ ", " ∨ "),
    "english": ("not ", " and ", " or "),
}


def _holds(guard: Guard, truth: Mapping[str, bool]) -> bool:
    # bool(): numpy booleans are not `True`/`False`, and `is` would silently read them as false.
    return any(all(bool(truth[lit.predicate]) == lit.positive for lit in clause) for clause in guard)


def guard_text(guard: Guard | Edge, style: str = "ascii") -> str:
    """A guard as text that the TLTL parser reads back (ascii and english styles).

    Args:
        guard: a guard, or an edge whose guard to print.
        style: ``"ascii"`` (`! & |`), ``"unicode"`` (`¬ ∧ ∨`) or ``"english"`` (`not and or`).
    """
    if isinstance(guard, Edge):
        guard = guard.guard
    if style not in _STYLES:
        raise ValueError(f"unknown style {style!r}; choose one of {sorted(_STYLES)}")
    neg, conj, disj = _STYLES[style]
    if not guard:
        return "false"
    if any(not clause for clause in guard):
        return "true"
    parts = []
    for clause in guard:
        text = conj.join(("" if lit.positive else neg) + lit.predicate for lit in clause)
        parts.append(f"({text})" if len(clause) > 1 and len(guard) > 1 else text)
    return disj.join(parts)


@dataclass(frozen=True)
class FSPA:
    """A deterministic, complete, minimal finite-state predicate automaton (paper, Definition 2).

    The automaton reads one letter per environment step, from s_0 on, and accepts a trace iff the state
    after its last letter is accepting; that coincides with the task's robustness being > 0. Build one
    with `build_fspa`; it is immutable.

    Attributes:
        predicates: the predicate instance keys the spec reads, sorted.
        states: ``0 .. n-1``, numbered in BFS order from the initial state, the trap (if any) last.
        initial: the initial state (always 0 for a built FSPA).
        accepting: the accepting states.
        trap: the one trap state (no accepting state is reachable from it), or empty.
        edges: one edge per (src, dst) pair with a satisfiable guard, self-loops included, sorted.
        care: the letters the automaton assumes can occur (the conjunction of the facts) as a DNF;
            ``((),)`` when there are no facts. Determinism and completeness hold over these letters.
    """

    predicates: tuple[str, ...]
    states: tuple[int, ...]
    initial: int
    accepting: frozenset[int]
    trap: frozenset[int]
    edges: tuple[Edge, ...]
    care: Guard = _TRUE

    def __post_init__(self) -> None:
        known = set(self.states)
        if self.initial not in known or not self.accepting <= known or not self.trap <= known:
            raise ValueError("initial, accepting and trap states must be states of the FSPA")
        if len(self.trap) > 1:
            raise ValueError("an FSPA has at most one trap state")
        out: dict[int, list[Edge]] = {q: [] for q in self.states}
        for e in self.edges:
            if e.src not in known or e.dst not in known:
                raise ValueError(f"edge {e.src} -> {e.dst} names an unknown state")
            out[e.src].append(e)
        # A derived index, not a field: it stays out of eq, hash, repr and `dataclasses.asdict`.
        self._out: dict[int, tuple[Edge, ...]]
        object.__setattr__(self, "_out", {q: tuple(es) for q, es in out.items()})

    # -- structure -------------------------------------------------------------------------------------
    def out_edges(self, q: int) -> tuple[Edge, ...]:
        """The edges leaving `q` (its self-loop included), sorted by destination."""
        return self._out[q]

    def trap_edge(self, q: int) -> Edge | None:
        """The edge from `q` into the trap, or None (no trap, no such edge, or `q` is the trap itself)."""
        if not self.trap or q in self.trap:
            return None
        (t,) = self.trap
        return next((e for e in self._out[q] if e.dst == t), None)

    # -- running -------------------------------------------------------------------------------------
    def step(self, q: int, truth: Mapping[str, bool]) -> int:
        """The state after reading one letter from `q`.

        Args:
            q: the current state.
            truth: each predicate's truth value (``value > 0``) at this step, as real booleans.

        Raises:
            KeyError: a predicate of the FSPA is missing from `truth`.
            ValueError: no edge or several edges match; only possible for a letter that contradicts
                the facts the FSPA was built with (its `care` set).
        """
        missing = [p for p in self.predicates if p not in truth]
        if missing:
            raise KeyError(f"no truth value for predicate(s) {', '.join(missing)}")
        truth = {p: bool(truth[p]) for p in self.predicates}
        hits = [e for e in self._out[q] if _holds(e.guard, truth)]
        if len(hits) == 1:
            return hits[0].dst
        letter = ", ".join(f"{p}={int(v)}" for p, v in truth.items())
        what = "no edge" if not hits else f"{len(hits)} edges"
        raise ValueError(
            f"{what} of state {q} match the letter {{{letter}}}: it contradicts the facts the FSPA "
            f"assumes ({guard_text(self.care)})"
        )

    def run(self, trace: Mapping[str, Sequence[float]]) -> list[int]:
        """The states after each step of a trace (a predicate is true iff its value is > 0).

        Args:
            trace: predicate key → values s_0 .. s_{n-1}; extra keys are ignored.

        Returns:
            n states: the state after reading s_0, after s_1, and so on.
        """
        missing = [p for p in self.predicates if p not in trace]
        if missing:
            raise KeyError(f"the trace has no values for predicate(s) {', '.join(missing)}")
        lengths = {len(trace[p]) for p in self.predicates}
        if len(lengths) > 1:
            raise ValueError(f"the trace's predicates have different lengths {sorted(lengths)}")
        n = lengths.pop() if lengths else _length(trace)
        columns = {p: [float(v) > 0 for v in trace[p]] for p in self.predicates}
        q, out = self.initial, []
        for t in range(n):
            q = self.step(q, {p: columns[p][t] for p in self.predicates})
            out.append(q)
        return out

    def accepts(self, trace: Mapping[str, Sequence[float]]) -> bool:
        """Does the trace satisfy the task (end in an accepting state)? The empty trace never does."""
        states = self.run(trace)
        return bool(states) and states[-1] in self.accepting

    # -- checks --------------------------------------------------------------------------------------
    def _guard_bdds(self):
        bdd = _bdd.new_manager()
        names = {p: f"p{i}" for i, p in enumerate(self.predicates)}
        if names:
            bdd.declare(*names.values())

        def to_bdd(guard: Guard):
            u = bdd.false
            for clause in guard:
                c = bdd.true
                for lit in clause:
                    v = bdd.var(names[lit.predicate])
                    c &= v if lit.positive else ~v
                u |= c
            return u

        return bdd, to_bdd

    def is_deterministic(self) -> bool:
        """No letter allowed by the facts satisfies two guards leaving the same state (checked with BDDs)."""
        bdd, to_bdd = self._guard_bdds()
        care = to_bdd(self.care)
        for q in self.states:
            seen = bdd.false
            for e in self._out[q]:
                g = to_bdd(e.guard) & care
                if g & seen != bdd.false:
                    return False
                seen |= g
        return True

    def is_complete(self) -> bool:
        """Every letter allowed by the facts satisfies some guard leaving each state (checked with BDDs)."""
        bdd, to_bdd = self._guard_bdds()
        care = to_bdd(self.care)
        for q in self.states:
            covered = bdd.false
            for e in self._out[q]:
                covered |= to_bdd(e.guard)
            if care & ~covered != bdd.false:
                return False
        return True

    # -- text ----------------------------------------------------------------------------------------
    @staticmethod
    def guard_text(edge_or_guard: Edge | Guard, style: str = "ascii") -> str:
        """See the module function `guard_text`."""
        return guard_text(edge_or_guard, style)

    def summary(self) -> str:
        """One line: ``FSPA: 4 states, 10 edges, 4 predicates``."""

        def n(k: int, word: str) -> str:
            return f"{k} {word}{'' if k == 1 else 's'}"

        return (
            f"FSPA: {n(len(self.states), 'state')}, {n(len(self.edges), 'edge')}, "
            f"{n(len(self.predicates), 'predicate')}"
        )

    def describe(self, style: str = "ascii") -> str:
        """The summary, then each state's outgoing edges, one per line."""
        lines = [self.summary()]
        for q in self.states:
            tags = [t for t, yes in (("initial", q == self.initial), ("accepting", q in self.accepting),
                                      ("trap", q in self.trap)) if yes]  # fmt: skip
            lines.append(f"q{q}" + (f" ({', '.join(tags)})" if tags else "") + ":")
            lines.extend(f"  -> q{e.dst}: {guard_text(e.guard, style)}" for e in self._out[q])
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict: states, accepting, trap, and edges with guards as ``[[[key, positive]...]...]``."""
        return {
            "initial": self.initial,
            "states": list(self.states),
            "accepting": sorted(self.accepting),
            "trap": sorted(self.trap),
            "edges": [
                {
                    "src": e.src,
                    "dst": e.dst,
                    "guard": [[[lit.predicate, lit.positive] for lit in clause] for clause in e.guard],
                }
                for e in self.edges
            ],
        }

    @classmethod
    def from_dict(
        cls,
        d: Mapping[str, Any],
        *,
        predicates: Iterable[str] | None = None,
        care: Guard = _TRUE,
    ) -> FSPA:
        """The FSPA that `to_dict` wrote.

        Args:
            d: the dict (e.g. loaded from JSON).
            predicates: the predicate keys, when some appear in no guard (default: those in the guards).
            care: the facts' DNF, which `to_dict` does not record (default: no facts).
        """
        try:
            edges = tuple(
                Edge(
                    int(e["src"]),
                    int(e["dst"]),
                    tuple(tuple(Literal(str(p), bool(pos)) for p, pos in clause) for clause in e["guard"]),
                )
                for e in d["edges"]
            )
            keys = (
                set(predicates)
                if predicates is not None
                else {lit.predicate for e in edges for clause in e.guard for lit in clause}
            )
            return cls(
                predicates=tuple(sorted(keys)),
                states=tuple(int(q) for q in d["states"]),
                initial=int(d["initial"]),
                accepting=frozenset(int(q) for q in d["accepting"]),
                trap=frozenset(int(q) for q in d["trap"]),
                edges=edges,
                care=care,
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"not an FSPA dict: {err}") from None

    def to_dot(self, style: str = "ascii") -> str:
        """Graphviz text laid out like the paper's Fig. 2: left to right, guards on the edges."""

        def quote(s: str) -> str:
            return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'

        lines = [
            "digraph FSPA {",
            "  rankdir=LR;",
            '  node [shape=circle, fontname="Helvetica"];',
            '  edge [fontname="Helvetica", fontsize=10];',
            '  __start [shape=point, width=0.08, label=""];',
            f"  __start -> q{self.initial};",
        ]
        for q in self.states:
            attrs = [f"label={quote(f'q{q}')}"]
            if q in self.accepting:
                attrs.append("shape=doublecircle")
            if q in self.trap:
                attrs += [
                    "style=filled",
                    'fillcolor="#dddddd"',
                    "color=red",
                    "fontcolor=red",
                    'tooltip="trap"',
                ]
            lines.append(f"  q{q} [{', '.join(attrs)}];")
        for e in self.edges:
            # One clause per line keeps long guards readable, as in the paper's figures.
            clauses = (
                [guard_text((c,), style) for c in e.guard]
                if len(e.guard) > 1
                else [guard_text(e.guard, style)]
            )
            label = " |\\n".join(quote(c)[1:-1] for c in clauses)  # dot's \n: a line break in a label
            attrs = [f'label="{label}"']
            if e.dst in self.trap:
                attrs += ["color=red", "fontcolor=red"]
            lines.append(f"  q{e.src} -> q{e.dst} [{', '.join(attrs)}];")
        lines.append("}")
        return "\n".join(lines) + "\n"


def _length(trace: Mapping[str, Sequence[float]]) -> int:
    """The length of a trace for an FSPA with no predicates (any column will do; empty if none)."""
    for values in trace.values():
        return len(values)
    return 0


class GraphvizNotFoundError(RuntimeError):
    """Graphviz's `dot` program is not installed (or not on PATH)."""


_INSTALL_GRAPHVIZ = (
    "Graphviz's `dot` program was not found on PATH. Install Graphviz: `sudo apt-get install graphviz` "
    "(Debian/Ubuntu), `brew install graphviz` (macOS) or `conda install -c conda-forge graphviz`; or "
    "write `fspa.to_dot()` to a .dot file and render it elsewhere."
)


def render(fspa: FSPA, path: str | Path, fmt: str = "svg", style: str = "ascii") -> Path:
    """Draw an FSPA with Graphviz's `dot`.

    Args:
        fspa: the automaton.
        path: the output file.
        fmt: ``"svg"``, ``"png"`` or ``"pdf"``.
        style: guard text style (see `guard_text`).

    Returns:
        The path written.

    Raises:
        GraphvizNotFoundError: `dot` is missing; the message says how to install it.
    """
    if fmt not in ("svg", "png", "pdf"):
        raise ValueError(f"unknown format {fmt!r}; choose 'svg', 'png' or 'pdf'")
    dot = shutil.which("dot")
    if dot is None:
        raise GraphvizNotFoundError(_INSTALL_GRAPHVIZ)
    path = Path(path)
    result = subprocess.run(
        [dot, f"-T{fmt}", "-o", str(path)], input=fspa.to_dot(style), text=True, capture_output=True
    )
    if result.returncode != 0:
        raise RuntimeError(f"dot failed ({result.returncode}): {result.stderr.strip()}")
    return path


# ---- construction ----------------------------------------------------------------------------------

Knowledge = KnowledgeBase | Iterable[ast.Formula | str] | None


def as_formula(formula: ast.Formula | str) -> ast.Formula:
    """A formula, parsing text."""
    return parse(formula) if isinstance(formula, str) else formula


def as_knowledge(knowledge: Knowledge) -> KnowledgeBase:
    """A `KnowledgeBase`; a bare iterable of formulas (or text) is taken as facts."""
    if knowledge is None:
        return KnowledgeBase()
    if isinstance(knowledge, KnowledgeBase):
        return knowledge
    if isinstance(knowledge, (str, ast.Formula)):
        knowledge = [knowledge]
    return KnowledgeBase(tuple(KBItem("fact", as_formula(f)) for f in knowledge))


def spec_keys(task: ast.Formula, items: Iterable[KBItem]) -> tuple[str, ...]:
    """Predicate keys in order of first appearance: task, then the knowledge base (the BDD order)."""
    keys = dict.fromkeys(ast.predicate_keys(task))
    for item in items:
        keys.update(dict.fromkeys(ast.predicate_keys(item.formula)))
    return tuple(keys)


def compile_spec(compiler: Compiler, task: ast.Formula, facts: Iterable[KBItem], rules: Iterable[KBItem]):
    """(φ = task ∧ G(rules) as an NNF id, care set C = ∧ facts as a BDD) in `compiler`."""
    f = compiler.f
    phi = f.conj(compiler.nnf(task), *(f.always(compiler.nnf(r.formula)) for r in rules))
    care = compiler.bdd.true
    for item in facts:
        care &= compiler.boolean(item.formula)
    return phi, care


def build_fspa(
    formula: ast.Formula | str, knowledge: Knowledge = None, *, backend: str | None = None
) -> FSPA:
    """Compile a TLTL task (and knowledge base) into its minimal deterministic FSPA.

    Args:
        formula: the task (an AST or text). Pass the bare task: rules are added here.
        knowledge: a `KnowledgeBase`, or an iterable of formulas taken as facts. Rules are conjoined as
            ``G(rule)``; facts are assumptions that prune edges and simplify guards (package docstring).
        backend: BDD backend, ``"cudd"`` or ``"autoref"`` (default: CUDD when available).

    Returns:
        The FSPA: deterministic and complete over the letters the facts allow, minimal, states in BFS
        order from 0 with the trap last.

    Raises:
        ValueError: a fact is not a Boolean formula.
    """
    task = as_formula(formula)
    kb = as_knowledge(knowledge)
    compiler = Compiler(spec_keys(task, kb.items), backend)
    phi, care = compile_spec(compiler, task, kb.facts, kb.rules)
    return to_fspa(compiler, phi, care)


def to_fspa(compiler: Compiler, phi: int, care) -> FSPA:
    """Explore, minimise and print the DFA of `phi` over `care` as an FSPA."""
    bdd = compiler.bdd
    dfa = compiler.minimise(compiler.explore(phi, care), care)

    covers = _bdd.Covers(bdd)
    literals = {
        (level, positive): Literal(key, positive)
        for level, key in enumerate(compiler.keys)
        for positive in (True, False)
    }

    def dnf(g, dont_care) -> Guard:
        # Facts are don't-cares: any cover in [g ∧ C, g ∨ ¬C] behaves the same on letters that occur.
        # Predicate levels are the keys' indices (declared first, never reordered); sorting clauses by
        # their (level, sign) lists gives a stable, readable order.
        cubes = sorted(
            covers.cover(g & ~dont_care, g | dont_care), key=lambda c: [(lv, not s) for lv, s in c]
        )
        return tuple(tuple(literals[lit] for lit in cube) for cube in cubes)

    edges = tuple(
        # The trap's self-loop is `true` by definition, even when the facts leave no letter at all.
        Edge(src, dst, _TRUE if src == dst == dfa.trap else dnf(g, ~care))
        for (src, dst), g in sorted(dfa.edges.items(), key=lambda kv: kv[0])
    )
    return FSPA(
        predicates=tuple(sorted(compiler.keys)),
        states=tuple(range(dfa.n)),
        initial=0,
        accepting=dfa.accepting,
        trap=frozenset() if dfa.trap is None else frozenset({dfa.trap}),
        edges=edges,
        care=dnf(care, bdd.false),
    )
