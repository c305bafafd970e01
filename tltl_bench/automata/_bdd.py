"""BDD plumbing shared by the automaton modules: the backend, cofactors, and irredundant covers (ISOP).

CUDD (`dd.cudd`) is used when its extension imports; dd's pure-Python `dd.autoref` is the fallback. Both
expose the same `BDD`/`Function` API, with one trap handled here: `Function.low`/`.high` return the
children of the *regular* node, ignoring a complemented edge, so `cofactors` negates them itself.
"""

from __future__ import annotations

import math
from typing import Any

try:  # pragma: no cover - which branch runs depends on the installation
    from dd import cudd as _cudd  # noqa: F401

    BACKEND = "cudd"
except ImportError:  # pragma: no cover
    BACKEND = "autoref"

_CUDD_MEMORY = 2**26
_CUDD_CACHE = 2**12

Function = Any  # a dd `Function` of either backend (they share no importable base class)

# A cube as produced here: ((level, positive), ...) sorted by BDD level.
LevelCube = tuple[tuple[int, bool], ...]


def new_manager(backend: str | None = None):
    """A fresh BDD manager with dynamic reordering off.

    Reordering stays off because the automaton construction relies on every predicate variable lying
    above every obligation variable (they are declared in that order), and on levels staying fixed.

    Args:
        backend: ``"cudd"``, ``"autoref"`` or None for the best available.
    """
    if backend is None:
        backend = BACKEND
    if backend == "cudd":
        from dd import cudd

        # dd's default sizes CUDD for 1 GiB: ~17 ms to create each manager (and an error on machines with
        # less memory). Ours are small and short-lived, one per build and per feasibility check; 64 MiB
        # with a small initial cache starts in ~0.3 ms, and measured no slower on an 18-predicate spec.
        bdd = cudd.BDD(memory_estimate=_CUDD_MEMORY, initial_cache_size=_CUDD_CACHE)
    elif backend == "autoref":
        from dd import autoref

        bdd = autoref.BDD()
    else:
        raise ValueError(f"unknown BDD backend {backend!r}; choose 'cudd' or 'autoref'")
    bdd.configure(reordering=False)
    return bdd


def top_level(u: Function) -> float:
    """The level of a node's variable; +inf for the constants (their reported level differs by backend)."""
    return math.inf if u.var is None else u.level


def cofactors(u: Function, level: int) -> tuple[Function, Function]:
    """(u restricted to var@level = 0, = 1), for a node whose top level is `level` or deeper."""
    if u.var is None or u.level != level:
        return u, u
    low, high = u.low, u.high
    if u.negated:  # dd returns the regular node's children: undo the complemented edge
        return ~low, ~high
    return low, high


class Covers:
    """Irredundant sums of products f with lower ≤ f ≤ upper (Minato–Morreale ISOP) over one manager.

    The recursion is Minato's: cubes that must contain ¬v, cubes that must contain v, and cubes free of v
    covering what is left. Its covers are prime (no literal can be dropped without leaving `upper`) and
    irredundant (no cube can be dropped without uncovering part of `lower`); the tests check both by
    brute force. Subproblems recur between the guards of one automaton, so the memo is shared.
    """

    def __init__(self, bdd) -> None:
        self.bdd = bdd
        self._memo: dict[tuple[Function, Function], tuple[Function, list[LevelCube]]] = {}
        self._literals: dict[tuple[int, bool], Function] = {}

    def literal(self, level: int, positive: bool) -> Function:
        u = self._literals.get((level, positive))
        if u is None:
            v = self.bdd.var(self.bdd.var_at_level(level))
            u = self._literals[(level, positive)] = v if positive else ~v
        return u

    def cover(self, lower: Function, upper: Function) -> list[LevelCube]:
        """Cubes as ((level, positive), ...); ``[]`` is false and ``[()]`` is true.

        Args:
            lower: the on-set (must imply `upper`).
            upper: the on-set plus don't-cares.
        """
        return list(self._isop(lower, upper)[1])

    def _isop(self, lower, upper):
        bdd = self.bdd
        if lower == bdd.false:
            return bdd.false, []
        if upper == bdd.true:
            return bdd.true, [()]
        key = (lower, upper)
        hit = self._memo.get(key)
        if hit is not None:
            return hit
        level = int(min(top_level(lower), top_level(upper)))
        l0, l1 = cofactors(lower, level)
        u0, u1 = cofactors(upper, level)
        f0, c0 = self._isop(l0 & ~u1, u0)
        f1, c1 = self._isop(l1 & ~u0, u1)
        fd, cd = self._isop((l0 & ~f0) | (l1 & ~f1), u0 & u1)
        f = (self.literal(level, False) & f0) | (self.literal(level, True) & f1) | fd
        cubes = [((level, False), *c) for c in c0] + [((level, True), *c) for c in c1] + cd
        self._memo[key] = (f, cubes)
        return f, cubes
