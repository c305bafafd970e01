"""The direct recursive robustness evaluator: the definitions of METHOD.md, transcribed.

This is the reference that tests and benchmarks compare `tltl_bench.logic.robustness` against, so it is
written for obviousness, not speed: every operator is evaluated by its defining max/min over a range of
positions, with no memoisation and no recurrence. Its cost grows as n^k for k nested temporal operators
over a trace of n steps (U alone is already quadratic), so use it on short traces only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from tltl_bench.logic import ast
from tltl_bench.logic.errors import SpecError
from tltl_bench.logic.robustness import RHO_MAX


def robustness_direct(formula: ast.Formula, trace: Mapping[str, Sequence[float]], t: int = 0) -> float:
    """ρ(s_{t:n}, formula) by the recursive definition.

    Args:
        formula: a TLTL formula.
        trace: predicate key (`Atom.key`) → one value per step, all of the same length n ≥ 1.
        t: the position to evaluate at, 0 ≤ t < n.

    Returns:
        The robustness at position t (satisfied iff > 0).

    Raises:
        SpecError: if the trace is empty, its values have unequal lengths, t is out of range, or a
            predicate the formula reads is missing.
    """
    lengths = {len(v) for v in trace.values()}
    if len(lengths) != 1:
        raise SpecError(f"the trace's values must have one common length, got lengths {sorted(lengths)}")
    (n,) = lengths
    if n == 0:
        raise SpecError("the trace is empty (0 steps)")
    if not 0 <= t < n:
        raise SpecError(f"position {t} is outside the trace's {n} steps")
    return _rho(formula, trace, t, n)


def _rho(f: ast.Formula, trace: Mapping[str, Sequence[float]], t: int, n: int) -> float:
    def rho(g: ast.Formula, at: int) -> float:
        return _rho(g, trace, at, n)

    match f:
        case ast.Constant(value=value):
            return RHO_MAX if value else -RHO_MAX
        case ast.Atom():
            if f.key not in trace:
                raise SpecError(f"the trace has no values for `{f.key}`")
            return float(trace[f.key][t])
        case ast.Not(arg=a):
            return -rho(a, t)
        case ast.Next(arg=a):
            # Strong next: there is no step after the last one, so Xφ is false there.
            return rho(a, t + 1) if t + 1 < n else -RHO_MAX
        case ast.Eventually(arg=a):
            return max(rho(a, tp) for tp in range(t, n))
        case ast.Always(arg=a):
            return min(rho(a, tp) for tp in range(t, n))
        case ast.And(left=a, right=b):
            return min(rho(a, t), rho(b, t))
        case ast.Or(left=a, right=b):
            return max(rho(a, t), rho(b, t))
        case ast.Implies(left=a, right=b):
            return max(-rho(a, t), rho(b, t))
        case ast.Until(left=a, right=b):
            # max over t' ∈ [t, n) of min(ψ at t', min over t'' ∈ [t, t') of φ at t''); the inner min
            # over the empty range (t' = t) is +∞, so it leaves ψ at t alone.
            return max(
                min(rho(b, tp), min((rho(a, tpp) for tpp in range(t, tp)), default=math.inf))
                for tp in range(t, n)
            )
        case ast.Then(left=a, right=b):
            return rho(ast.And(a, ast.Next(ast.Eventually(b))), t)
    raise TypeError(f"not a formula node: {f!r}")
