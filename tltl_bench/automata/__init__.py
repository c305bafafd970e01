"""Finite-state predicate automata (FSPA): TLTL task + knowledge base → a deterministic automaton.

What an FSPA means here:

- **Semantics.** The FSPA of φ reads one letter per environment step, s_0 first (traces are never
  empty), and accepts a trace iff the state after its last letter is accepting. This is exactly LTLf with
  a *strong* next (X is false at the last step), i.e. robustness(φ, trace) > 0, where a predicate is true
  iff its value is > 0 (a value of exactly 0 counts as false). The empty trace is rejected, so
  ``G false`` is unsatisfiable.
- **Shape.** Deterministic and complete (exactly one edge of each state matches each letter), minimal
  (no two states accept the same continuations), with at most one trap state (from which no accepting
  state is reachable; it has a `true` self-loop). States are numbered breadth first from the initial
  state 0, successors farther from acceptance first, the trap last. There is one edge per (src, dst)
  pair, self-loops included, and each guard is a DNF printed as a prime, irredundant cover (no clause or
  literal can be dropped); a guard that always holds prints as ``true``.
- **Knowledge.** A `KnowledgeBase` has two kinds of item (see `tltl_bench.logic.kb`):

  * *rules* (safety requirements) are conjoined with the task as G(rule): breaking one leads to the trap,
    so they appear on trap edges and the CBF shield can guard against them;
  * *facts* (truths about the world) are assumptions: their conjunction C is a care set. Edges whose guard
    contradicts C are pruned, trap-ness and minimisation only consider letters in C, and each guard g is
    printed as a small cover lying between g ∧ C and g ∨ ¬C (the facts are don't-cares). Determinism
    and completeness are then guaranteed over the letters consistent with the facts, which is what
    `FSPA.is_deterministic` / `FSPA.is_complete` check; `FSPA.step` raises on a letter that breaks the
    facts and thereby matches no edge, or several. An iterable of formulas passed as knowledge is read
    as facts. Example: for Grasped = F(Reached & Open) & F Closed & (!Closed U (Reached & Open)) the
    q0 → final edge (Reached & Open & Closed) disappears once the fact !(Open & Closed) is known.

- **Construction.** Guards live in BDDs throughout (CUDD via `dd.cudd`, or `dd.autoref`): the automaton
  is built by symbolic expansion of the formula, never by enumerating the 2^|P| letters, and only the
  printed DNF is minimised (see `tltl_bench.automata.translate`).

Exports: `build_fspa`, `FSPA`, `Edge`, `Literal`, `Clause`, `check_feasibility`, `Feasibility`, `render`.
"""

from tltl_bench.automata.feasibility import Feasibility, check_feasibility
from tltl_bench.automata.fspa import (
    FSPA,
    Clause,
    Edge,
    GraphvizNotFoundError,
    Guard,
    Literal,
    build_fspa,
    guard_text,
    render,
)

__all__ = [
    "FSPA",
    "Clause",
    "Edge",
    "Feasibility",
    "GraphvizNotFoundError",
    "Guard",
    "Literal",
    "build_fspa",
    "check_feasibility",
    "guard_text",
    "render",
]
