"""LTLf (strong next, non-empty traces) → minimal DFA with BDD guards: the engine behind `build_fspa`.

How it works (see the package docstring for the contract):

1. The formula goes to negation normal form over X (strong next), N (weak next, from ¬X), F, G, U and
   R (release), with And/Or flattened into sets and constants folded, hash-consed so that each distinct
   subformula is one integer id.
2. ``expand(φ)`` is a BDD over the current letter's predicate variables and *obligation* variables, one
   per X/N term: Fφ ↦ expand(φ) ∨ X Fφ, Gφ ↦ expand(φ) ∧ N Gφ, φUψ ↦ expand(ψ) ∨ (expand(φ) ∧ X(φUψ)),
   φRψ ↦ expand(ψ) ∧ (expand(φ) ∨ N(φRψ)).
3. A DFA state is a BDD over obligation variables: what the rest of the trace still owes. The initial
   state is the single strong obligation X φ, so the empty trace is rejected. One step substitutes every
   obligation by the expansion of its argument (a vector compose); since predicates sit above
   obligations in the variable order, the successors are the distinct nodes just below the predicate
   layer and each one's guard is the set of predicate paths that reach it. A state accepts iff it holds
   when every X obligation is false and every N obligation true (nothing is left to read).
4. States that cannot reach acceptance merge into one trap; Moore refinement over {accepting, live,
   trap} with one guard BDD per target block (canonical, so compared by identity) gives the minimal DFA.

Guards are always intersected with the care set C (the conjunction of the facts): edges outside C are
pruned, and trap-ness and equivalence are decided over the letters that C allows.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from tltl_bench.automata._bdd import Function, new_manager
from tltl_bench.logic import ast

# ---- hash-consed NNF formulas -----------------------------------------------------------------------

TRUE, FALSE = 0, 1


class Formulas:
    """NNF formulas as integer ids; equal structure ⇒ equal id, so sets and memo keys stay cheap."""

    def __init__(self) -> None:
        self._nodes: list[tuple] = [("true",), ("false",)]
        self._ids: dict[tuple, int] = {("true",): TRUE, ("false",): FALSE}

    def node(self, i: int) -> tuple:
        return self._nodes[i]

    def _mk(self, key: tuple) -> int:
        i = self._ids.get(key)
        if i is None:
            i = len(self._nodes)
            self._nodes.append(key)
            self._ids[key] = i
        return i

    def lit(self, pred: int, positive: bool) -> int:
        return self._mk(("lit", pred, positive))

    def _nary(self, op: str, items, unit: int, zero: int) -> int:
        flat: set[int] = set()
        for i in items:
            if i == zero:
                return zero
            if i == unit:
                continue
            node = self._nodes[i]
            if node[0] == op:
                flat.update(node[1])
            else:
                flat.add(i)
        lits = {self._nodes[i][1:] for i in flat if self._nodes[i][0] == "lit"}
        if any((p, not s) in lits for p, s in lits):  # p and ¬p together
            return zero
        if not flat:
            return unit
        if len(flat) == 1:
            return next(iter(flat))
        return self._mk((op, tuple(sorted(flat))))

    def conj(self, *items: int) -> int:
        return self._nary("and", items, TRUE, FALSE)

    def disj(self, *items: int) -> int:
        return self._nary("or", items, FALSE, TRUE)

    def next_(self, a: int, strong: bool) -> int:
        # X false is false and N true is true; X true / N false depend on whether a next step exists.
        if strong and a == FALSE:
            return FALSE
        if not strong and a == TRUE:
            return TRUE
        return self._mk(("X" if strong else "N", a))

    # Every formula is evaluated at an existing position, hence F true = G true = true, G false = false.
    def eventually(self, a: int) -> int:
        if a in (TRUE, FALSE) or self._nodes[a][0] == "F":
            return a
        return self._mk(("F", a))

    def always(self, a: int) -> int:
        if a in (TRUE, FALSE) or self._nodes[a][0] == "G":
            return a
        return self._mk(("G", a))

    def until(self, a: int, b: int) -> int:
        if b in (TRUE, FALSE) or a == FALSE:
            return b
        if a == TRUE:
            return self.eventually(b)
        return self._mk(("U", a, b))

    def release(self, a: int, b: int) -> int:
        if b in (TRUE, FALSE) or a == TRUE:
            return b
        if a == FALSE:
            return self.always(b)
        return self._mk(("R", a, b))


# ---- the compiler ----------------------------------------------------------------------------------


@dataclass
class RawDFA:
    """The reachable, un-minimised DFA: states are obligation BDDs, guards are predicate BDDs ∧ C."""

    states: list[Function]
    accepting: list[bool]
    edges: list[dict[int, Function]]  # src -> {dst: guard}
    found_accepting: bool


@dataclass
class MinDFA:
    """The minimal DFA, states numbered in BFS order from the initial state 0, trap (if any) last."""

    n: int
    accepting: frozenset[int]
    trap: int | None
    edges: dict[tuple[int, int], Function]  # (src, dst) -> guard (∧ C; the trap self-loop is `true`)


class Compiler:
    """One BDD manager over a fixed list of predicates, reusable for several formulas and care sets.

    Args:
        keys: the predicate instance strings, in the BDD order wanted (it is also the printing order of
            literals in a clause).
        backend: BDD backend, see `tltl_bench.automata._bdd.new_manager`.
    """

    def __init__(self, keys: Sequence[str], backend: str | None = None) -> None:
        self.keys = tuple(keys)
        self.bdd = new_manager(backend)
        self.f = Formulas()
        names = [f"p{i}" for i in range(len(self.keys))]
        if names:
            self.bdd.declare(*names)
        self.n_preds = len(names)
        self.pvars = [self.bdd.var(n) for n in names]
        self.index = {k: i for i, k in enumerate(self.keys)}
        self._expand: dict[int, Function] = {}
        self._obligation: dict[str, tuple[bool, int]] = {}  # variable -> (strong, argument id)

    # -- formulas ----------------------------------------------------------------------------------
    def nnf(self, formula: ast.Formula, positive: bool = True) -> int:
        """The id of `formula` (or of its negation when not `positive`) in negation normal form."""
        f, n = self.f, self.nnf
        if isinstance(formula, ast.Constant):
            return TRUE if formula.value == positive else FALSE
        if isinstance(formula, ast.Atom):
            return f.lit(self.index[formula.key], positive)
        if isinstance(formula, ast.Not):
            return n(formula.arg, not positive)
        if isinstance(formula, ast.And):
            args = n(formula.left, positive), n(formula.right, positive)
            return f.conj(*args) if positive else f.disj(*args)
        if isinstance(formula, ast.Or):
            args = n(formula.left, positive), n(formula.right, positive)
            return f.disj(*args) if positive else f.conj(*args)
        if isinstance(formula, ast.Implies):  # φ → ψ = ¬φ ∨ ψ
            args = n(formula.left, not positive), n(formula.right, positive)
            return f.disj(*args) if positive else f.conj(*args)
        if isinstance(formula, ast.Next):  # ¬Xφ = N¬φ: true at the last step
            return f.next_(n(formula.arg, positive), strong=positive)
        if isinstance(formula, ast.Eventually):
            a = n(formula.arg, positive)
            return f.eventually(a) if positive else f.always(a)
        if isinstance(formula, ast.Always):
            a = n(formula.arg, positive)
            return f.always(a) if positive else f.eventually(a)
        if isinstance(formula, ast.Until):  # ¬(φ U ψ) = ¬φ R ¬ψ
            a, b = n(formula.left, positive), n(formula.right, positive)
            return f.until(a, b) if positive else f.release(a, b)
        if isinstance(formula, ast.Then):  # φ T ψ = φ ∧ X F ψ;  ¬ = ¬φ ∨ N G ¬ψ
            a, b = n(formula.left, positive), n(formula.right, positive)
            if positive:
                return f.conj(a, f.next_(f.eventually(b), strong=True))
            return f.disj(a, f.next_(f.always(b), strong=False))
        raise TypeError(f"not a formula node: {formula!r}")

    def boolean(self, formula: ast.Formula) -> Function:
        """The BDD of a propositional formula over the predicates (facts); temporal operators are refused."""
        i = self.nnf(formula)
        u = self.expand(i)
        if self.bdd.support(u) - {f"p{j}" for j in range(self.n_preds)}:
            raise ValueError(f"a fact must be a Boolean formula over predicates, not {formula}")
        return u

    # -- expansion ---------------------------------------------------------------------------------
    def _obligation_var(self, i: int) -> Function:
        name = f"o{i}"
        if name not in self._obligation:
            op, arg = self.f.node(i)
            # Declared after every predicate, hence below them in the (fixed) variable order.
            self.bdd.declare(name)
            self._obligation[name] = (op == "X", arg)
        return self.bdd.var(name)

    def expand(self, i: int) -> Function:
        """expand(φ): the current letter's part of φ, with X/N terms for what remains (memoised)."""
        hit = self._expand.get(i)
        if hit is not None:
            return hit
        node = self.f.node(i)
        op, bdd, f = node[0], self.bdd, self.f
        if op == "true":
            u = bdd.true
        elif op == "false":
            u = bdd.false
        elif op == "lit":
            u = self.pvars[node[1]] if node[2] else ~self.pvars[node[1]]
        elif op == "and":
            u = bdd.true
            for c in node[1]:
                u &= self.expand(c)
        elif op == "or":
            u = bdd.false
            for c in node[1]:
                u |= self.expand(c)
        elif op in ("X", "N"):
            u = self._obligation_var(i)
        elif op == "F":
            u = self.expand(node[1]) | self._obligation_var(f.next_(i, strong=True))
        elif op == "G":
            u = self.expand(node[1]) & self._obligation_var(f.next_(i, strong=False))
        elif op == "U":
            u = self.expand(node[2]) | (self.expand(node[1]) & self._obligation_var(f.next_(i, strong=True)))
        elif op == "R":
            u = self.expand(node[2]) & (self.expand(node[1]) | self._obligation_var(f.next_(i, strong=False)))
        else:  # pragma: no cover
            raise AssertionError(op)
        self._expand[i] = u
        return u

    # -- one step ------------------------------------------------------------------------------------
    def is_accepting(self, state: Function) -> bool:
        """Does the state hold on the empty remainder (X obligations false, N obligations true)?"""
        support = self.bdd.support(state)
        if not support:
            return state == self.bdd.true
        values = {v: not self._obligation[v][0] for v in support}
        return self.bdd.let(values, state) == self.bdd.true

    def successors(self, state: Function) -> dict[Function, Function]:
        """{successor state: guard over the predicates} for one letter read from `state`."""
        bdd = self.bdd
        support = bdd.support(state)
        if support:
            after = bdd.let({v: self.expand(self._obligation[v][1]) for v in support}, state)
        else:
            after = state
        # Top-down over the predicate layer: a node's guard is the OR of the paths that reach it. Nodes are
        # visited by increasing level, so every parent is done before its children.
        guard: dict[Function, Function] = {after: bdd.true}
        layer: list[Function] = []
        stack, seen = [after], {after}
        while stack:
            u = stack.pop()
            if u.var is None or u.level >= self.n_preds:
                continue
            layer.append(u)
            for c in (u.low, u.high):
                c = ~c if u.negated else c
                if c not in seen:
                    seen.add(c)
                    stack.append(c)
        layer.sort(key=lambda u: u.level)
        out: dict[Function, Function] = {}
        for u in layer:
            g = guard.pop(u)
            v = self.pvars[u.level]
            low, high = (~u.low, ~u.high) if u.negated else (u.low, u.high)
            guard[low] = guard.get(low, bdd.false) | (g & ~v)
            guard[high] = guard.get(high, bdd.false) | (g & v)
        for u, g in guard.items():
            if u.var is None or u.level >= self.n_preds:
                out[u] = out.get(u, bdd.false) | g
        return out

    # -- the automaton -------------------------------------------------------------------------------
    def explore(self, phi: int, care: Function, stop_at_accepting: bool = False) -> RawDFA:
        """The reachable DFA of φ over the letters in `care` (breadth first from X φ).

        Args:
            phi: the formula's id (from `nnf`).
            care: letters that can occur (the facts); guards are intersected with it and empty ones dropped.
            stop_at_accepting: stop at the first accepting state (a satisfiability check).
        """
        bdd = self.bdd
        init = self.expand(self.f.next_(phi, strong=True))
        index = {init: 0}
        states, accepting, edges = [init], [self.is_accepting(init)], []
        queue = deque([0])
        while queue:
            q = queue.popleft()
            out: dict[int, Function] = {}
            for succ, g in self.successors(states[q]).items():
                g &= care
                if g == bdd.false:
                    continue
                d = index.get(succ)
                if d is None:
                    d = index[succ] = len(states)
                    states.append(succ)
                    accepting.append(self.is_accepting(succ))
                    if stop_at_accepting and accepting[-1]:
                        return RawDFA(states, accepting, [*edges, out], True)
                    queue.append(d)
                out[d] = g
            edges.append(out)
        return RawDFA(states, accepting, edges, any(accepting))

    def minimise(self, raw: RawDFA, care: Function) -> MinDFA:
        """Merge dead states into one trap, then Moore-refine; number states in BFS order."""
        bdd = self.bdd
        n = len(raw.states)
        # Co-reachability of acceptance (guards are already ∧ care, and empty ones were dropped).
        preds: list[list[int]] = [[] for _ in range(n)]
        for q, out in enumerate(raw.edges):
            for d in out:
                preds[d].append(q)
        alive = [False] * n
        todo = [q for q in range(n) if raw.accepting[q]]
        for q in todo:
            alive[q] = True
        while todo:
            q = todo.pop()
            for p in preds[q]:
                if not alive[p]:
                    alive[p] = True
                    todo.append(p)

        ACC, LIVE, TRAP = 0, 1, 2
        block = [ACC if raw.accepting[q] else LIVE if alive[q] else TRAP for q in range(n)]
        count = len(set(block))
        while True:
            signatures: dict[tuple, int] = {}
            new_block = []
            for q in range(n):
                if block[q] == TRAP:  # everything dead is one state, whatever its edges
                    sig: tuple = ("trap",)
                else:
                    into: dict[int, Function] = {}
                    for d, g in raw.edges[q].items():
                        b = block[d]
                        into[b] = into.get(b, bdd.false) | g
                    sig = (block[q], frozenset(into.items()))
                new_block.append(signatures.setdefault(sig, len(signatures)))
            if len(signatures) == count:
                break
            # Keep TRAP's meaning stable across rounds: renumber so that the dead block keeps id TRAP.
            block, count = new_block, len(signatures)
            trap_ids = {new_block[q] for q in range(n) if not alive[q]}
            remap, nxt = {}, 0
            for b in dict.fromkeys(block):
                if b in trap_ids:
                    continue
                while nxt == TRAP:
                    nxt += 1
                remap[b] = nxt
                nxt += 1
            for b in trap_ids:
                remap[b] = TRAP
            block = [remap[b] for b in block]

        # Quotient, from one representative per block (all members agree on block-level guards).
        rep: dict[int, int] = {}
        for q in range(n):
            rep.setdefault(block[q], q)
        qedges: dict[int, dict[int, Function]] = {}
        for b, q in rep.items():
            into: dict[int, Function] = {}
            if b == TRAP:
                into[TRAP] = bdd.true
            else:
                for d, g in raw.edges[q].items():
                    into[block[d]] = into.get(block[d], bdd.false) | g
            qedges[b] = into
        acc_blocks = {block[q] for q in range(n) if raw.accepting[q]}

        # Distance to acceptance orders the successors of a state in the BFS: earlier task stages (farther
        # from acceptance) get smaller numbers, so a linear task reads q0, q1, q2, ... toward the goal.
        rpreds: dict[int, list[int]] = {b: [] for b in qedges}
        for b, into in qedges.items():
            for d in into:
                rpreds[d].append(b)
        dist = {b: 0 for b in acc_blocks}
        frontier = deque(acc_blocks)
        while frontier:
            b = frontier.popleft()
            for p in rpreds[b]:
                if p not in dist:
                    dist[p] = dist[b] + 1
                    frontier.append(p)
        nvars = max(self.n_preds, 1)

        def order(item):
            d, g = item
            return (-dist.get(d, -1), -bdd.count(g, nvars=nvars) if self.n_preds else 0, rep[d])

        start = block[0]
        number = {start: 0}
        queue = deque([start])
        while queue:
            b = queue.popleft()
            for d, _ in sorted(qedges[b].items(), key=order):
                if d == TRAP or d in number:
                    continue
                number[d] = len(number)
                queue.append(d)
        trap = None
        if TRAP in qedges:  # last, unless it is the initial state itself (an unsatisfiable task)
            trap = number.setdefault(TRAP, len(number))
        edges = {(number[b], number[d]): g for b, into in qedges.items() for d, g in into.items()}
        return MinDFA(len(number), frozenset(number[b] for b in acc_blocks), trap, edges)
