"""Robustness (the quantitative semantics of TLTL) over finite traces, by dynamic programming.

A trace maps each predicate instance key (`Atom.key`: ``"Reached(sausage, grill)"``, a bare atom ``a``
is ``"a"``) to its values f(s_0), ..., f(s_{n-1}), one per step; traces are never empty. The robustness
of a formula is computed at every position at once, backwards in time, one array per formula node:

- ρ(true) = +RHO_MAX, ρ(false) = −RHO_MAX, ρ(p) = f(s_t), ρ(¬φ) = −ρ(φ), ∧ = min, ∨ = max,
  ρ(φ ⇒ ψ) = max(−ρ(φ), ρ(ψ));
- X is the *strong* next: ρ(Xφ) at t is ρ(φ) at t+1, and −RHO_MAX at the last step (as in LTLf);
- F and G range over [t, n), t included: a reverse running max / min;
- U by its recurrence out[t] = max(ψ[t], min(φ[t], out[t+1])), out[n-1] = ψ[n-1], which is the
  definition max_{t'∈[t,n)} min(ψ[t'], min_{t''∈[t,t')} φ[t'']) unrolled;
- φ T ψ = φ ∧ X F ψ.

So the cost is linear in trace length × formula size (`tltl_bench.logic.reference` holds the direct,
quadratic evaluator that the tests compare against; only min, max and negation are used, so the two agree
exactly, not just to rounding). Where only t = 0 is asked for, the top of the formula is evaluated at
t = 0 alone: F and G there are plain max / min reductions. F and G are vectorised running extrema; only
U loops over time in Python, each step vectorised across the batch.

Where 0 falls: a predicate holds at a step iff f(s) > 0 (strict), and a trace satisfies φ iff ρ(φ) > 0.
At f(s) = 0 neither p nor ¬p has positive robustness (both are 0), so neither counts as satisfied: a
robustness of exactly 0 is a violation, on either side. Automata over the same predicates must use the
same strict test. Boolean values are refused for that reason: False read as 0 would make both p and ¬p
false; encode them as ±1.

Inputs may be Python sequences, numpy arrays or torch tensors, with any leading batch shape (..., T).
numpy in gives numpy out; torch in gives torch out with the input's dtype and device, and the result is
differentiable (only min, max, negation and shifts are used). torch is never imported here: tensors are
recognised through ``sys.modules``, so this layer costs nothing to users without torch.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Mapping
from functools import singledispatch
from typing import Any

import numpy as np

from tltl_bench.logic import ast
from tltl_bench.logic.errors import SpecError, closest
from tltl_bench.logic.signals import (
    RHO_MAX,
    NumpyOps,
    Ops,
    TorchOps,
)

Trace = Mapping[str, Any]

# Keys listed in an error message before "... and N more".
_MAX_KEYS_SHOWN = 20


# --------------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------------


def robustness(formula: ast.Formula, trace: Trace) -> float:
    """The robustness of `formula` on one trace, at position 0.

    Args:
        formula: a TLTL formula.
        trace: predicate key → values of shape (T,), one per step (sequence, numpy array or torch tensor).

    Returns:
        ρ(s_{0:T}, formula); the trace satisfies the formula iff it is > 0.

    Raises:
        SpecError: a predicate the formula reads is missing, the values have unequal lengths, the trace
            is empty, a value is not finite, or the values are batched (use `batch_robustness`).
    """
    values, ops, shape = _prepare(formula, trace)
    if len(shape) != 1:
        raise SpecError(
            f"robustness() takes one trace of shape (T,), but the values have shape {shape}",
            hint="use batch_robustness() for a batch of traces, or robustness_signal() for (..., T)",
        )
    return float(_Evaluator(values, ops, shape).at0(formula))


def robustness_signal(formula: ast.Formula, trace: Trace) -> Any:
    """The robustness of `formula` at every position t of the trace(s).

    Args:
        formula: a TLTL formula.
        trace: predicate key → values of shape (..., T).

    Returns:
        An array of shape (..., T) whose entry t is ρ(s_{t:T}, formula): numpy for numpy or Python
        inputs, a torch tensor (same dtype and device) for torch inputs.

    Raises:
        SpecError: as for `robustness`.
    """
    values, ops, shape = _prepare(formula, trace)
    out = _Evaluator(values, ops, shape)(formula)
    # An atom's signal is the caller's own array: hand back a copy, never an alias.
    return ops.own(out, alias=isinstance(formula, ast.Atom))


def batch_robustness(formula: ast.Formula, traces: Trace) -> Any:
    """The robustness at position 0 of a batch of traces, vectorised over the batch.

    Args:
        formula: a TLTL formula.
        traces: predicate key → values of shape (..., T) (e.g. (B, T)), numpy arrays or torch tensors.

    Returns:
        Robustness of shape (...,), numpy for numpy inputs, torch (same dtype and device) for torch.

    Raises:
        SpecError: as for `robustness`, and when the values' batch shapes differ.
    """
    values, ops, shape = _prepare(formula, traces)
    first = _Evaluator(values, ops, shape).at0(formula)
    return ops.own(first, alias=isinstance(formula, ast.Atom))


def satisfies(formula: ast.Formula, trace: Trace) -> bool:
    """Whether one trace satisfies the formula: its robustness is strictly positive (0 does not)."""
    return robustness(formula, trace) > 0.0


# --------------------------------------------------------------------------------------------------
# Per-node rules
# --------------------------------------------------------------------------------------------------


class _Evaluator:
    """Evaluates formula nodes to robustness signals of shape (..., T), or to their value at t = 0.

    Each node is evaluated once (`__call__` for the whole signal, `at0` for position 0 only). Asking
    only for t = 0 is cheaper where the rule allows it: F and G at the top become a max / min reduction
    instead of a running one, and U keeps one accumulator instead of a signal.
    """

    def __init__(self, values: dict[str, Any], ops: Ops, shape: tuple[int, ...]) -> None:
        self.values = values
        self.ops = ops
        self.shape = shape
        self.steps = shape[-1]
        # Keyed by id(): hashing frozen dataclasses walks the whole subtree on every lookup, and the
        # formula outlives the evaluation, so ids are stable. It shares nodes the caller reused.
        self._signals: dict[int, Any] = {}
        self._firsts: dict[int, Any] = {}

    def __call__(self, node: ast.Formula) -> Any:
        key = id(node)
        out = self._signals.get(key)
        if out is None:
            out = self._signals[key] = _signal(node, self)
        return out

    def at0(self, node: ast.Formula) -> Any:
        key = id(node)
        out = self._firsts.get(key)
        if out is None:
            signal = self._signals.get(key)
            out = signal[..., 0] if signal is not None else _first(node, self)
            self._firsts[key] = out
        return out

    def constant(self, value: float, first: bool = False) -> Any:
        return self.ops.full(self.shape[:-1] if first else self.shape, value)


@singledispatch
def _signal(node: ast.Formula, ev: _Evaluator) -> Any:
    """The robustness of `node` at every position: an array of shape (..., T)."""
    raise TypeError(f"not a formula node: {node!r}")


@_signal.register
def _(node: ast.Constant, ev: _Evaluator) -> Any:
    return ev.constant(RHO_MAX if node.value else -RHO_MAX)


@_signal.register
def _(node: ast.Atom, ev: _Evaluator) -> Any:
    return ev.values[node.key]


@_signal.register
def _(node: ast.Not, ev: _Evaluator) -> Any:
    return ev.ops.neg(ev(node.arg))


@_signal.register
def _(node: ast.Next, ev: _Evaluator) -> Any:
    return ev.ops.next(ev(node.arg))


@_signal.register
def _(node: ast.Eventually, ev: _Evaluator) -> Any:
    return ev.ops.suffix_max(ev(node.arg))


@_signal.register
def _(node: ast.Always, ev: _Evaluator) -> Any:
    return ev.ops.suffix_min(ev(node.arg))


@_signal.register
def _(node: ast.And, ev: _Evaluator) -> Any:
    return ev.ops.minimum(ev(node.left), ev(node.right))


@_signal.register
def _(node: ast.Or, ev: _Evaluator) -> Any:
    return ev.ops.maximum(ev(node.left), ev(node.right))


@_signal.register
def _(node: ast.Implies, ev: _Evaluator) -> Any:
    return ev.ops.maximum(ev.ops.neg(ev(node.left)), ev(node.right))


@_signal.register
def _(node: ast.Until, ev: _Evaluator) -> Any:
    return ev.ops.until(ev(node.left), ev(node.right))


@_signal.register
def _(node: ast.Then, ev: _Evaluator) -> Any:
    ops = ev.ops
    return ops.minimum(ev(node.left), ops.next(ops.suffix_max(ev(node.right))))


@singledispatch
def _first(node: ast.Formula, ev: _Evaluator) -> Any:
    """The robustness of `node` at t = 0 only, shape (...,); by default, position 0 of its signal."""
    return ev(node)[..., 0]


@_first.register
def _(node: ast.Constant, ev: _Evaluator) -> Any:
    return ev.constant(RHO_MAX if node.value else -RHO_MAX, first=True)


@_first.register
def _(node: ast.Not, ev: _Evaluator) -> Any:
    return ev.ops.neg(ev.at0(node.arg))


@_first.register
def _(node: ast.Next, ev: _Evaluator) -> Any:
    if ev.steps == 1:
        return ev.constant(-RHO_MAX, first=True)
    return ev(node.arg)[..., 1]


@_first.register
def _(node: ast.Eventually, ev: _Evaluator) -> Any:
    return ev.ops.max_last(ev(node.arg))


@_first.register
def _(node: ast.Always, ev: _Evaluator) -> Any:
    return ev.ops.min_last(ev(node.arg))


@_first.register
def _(node: ast.And, ev: _Evaluator) -> Any:
    return ev.ops.minimum(ev.at0(node.left), ev.at0(node.right))


@_first.register
def _(node: ast.Or, ev: _Evaluator) -> Any:
    return ev.ops.maximum(ev.at0(node.left), ev.at0(node.right))


@_first.register
def _(node: ast.Implies, ev: _Evaluator) -> Any:
    return ev.ops.maximum(ev.ops.neg(ev.at0(node.left)), ev.at0(node.right))


@_first.register
def _(node: ast.Until, ev: _Evaluator) -> Any:
    return ev.ops.until_first(ev(node.left), ev(node.right))


@_first.register
def _(node: ast.Then, ev: _Evaluator) -> Any:
    # X F ψ at 0 is F ψ at 1: the max of ψ over [1, T), or false when there is no step 1.
    later = ev.constant(-RHO_MAX, first=True) if ev.steps == 1 else ev.ops.max_last(ev(node.right)[..., 1:])
    return ev.ops.minimum(ev.at0(node.left), later)


# --------------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------------


def _prepare(formula: ast.Formula, trace: Trace) -> tuple[dict[str, Any], Ops, tuple[int, ...]]:
    """Check the trace against the formula; return its values as arrays of one dtype, the backend, the shape."""
    if not hasattr(trace, "keys") or not hasattr(trace, "__getitem__"):
        raise SpecError(
            f"a trace must map predicate keys to values, got {type(trace).__name__}",
            hint='pass a dict such as {"a": [0.5, -1.0], "Reached(sausage, grill)": [...]}',
        )
    have = list(trace.keys())
    needed = ast.predicate_keys(formula)
    missing = [k for k in needed if k not in trace]
    if missing:
        raise _missing_error(formula, missing, have)
    if not have:
        raise SpecError(
            "the trace has no predicates, so its length is unknown",
            hint="give the values of at least one predicate (traces are never empty)",
        )
    # A formula without predicates (`X true`) still needs the trace's length: read it from any key.
    used = list(needed) if needed else [have[0]]

    raw = {k: trace[k] for k in used}
    torch = sys.modules.get("torch")
    if torch is not None and any(isinstance(v, torch.Tensor) for v in raw.values()):
        values, ops = _as_torch(torch, raw)
    else:
        values, ops = _as_numpy(raw)

    shapes = {k: tuple(v.shape) for k, v in values.items()}
    shape = shapes[used[0]]
    for k, s in shapes.items():
        if len(s) == 0:
            raise SpecError(
                f"the value of `{k}` is a single number, not one value per step",
                hint="give a sequence of values (shape (T,), or (..., T) for a batch)",
            )
    lengths = {k: s[-1] for k, s in shapes.items()}
    for k in have:
        if k not in lengths:
            lengths[k] = _length_of(trace[k])
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"`{k}`: {n}" for k, n in sorted(lengths.items(), key=lambda kv: kv[1]))
        raise SpecError(
            "the trace's values have unequal lengths (steps per predicate): " + listed,
            hint="every predicate needs exactly one value per step",
        )
    if shape[-1] == 0:
        raise SpecError(
            "the trace is empty (0 steps)",
            hint="traces are never empty: the first state s_0 is always read",
        )
    if len(set(shapes.values())) > 1:
        listed = ", ".join(f"`{k}`: {s}" for k, s in shapes.items())
        raise SpecError(
            "the trace's values have different batch shapes: " + listed,
            hint="give every predicate the same shape (..., T)",
        )
    _check_finite(values, ops)
    return values, ops, shape


def _length_of(value: Any) -> int:
    """Steps in a value the formula does not read: only its length is checked, not its contents."""
    shape = getattr(value, "shape", None)
    if shape is None:
        shape = np.shape(value)
    return int(shape[-1]) if len(shape) else 1


def _as_numpy(raw: dict[str, Any]) -> tuple[dict[str, np.ndarray], NumpyOps]:
    arrays = {}
    for k, v in raw.items():
        try:
            arrays[k] = np.asarray(v)
        except ValueError as err:  # ragged nested sequences
            raise SpecError(f"the values of `{k}` do not form an array: {err}") from None
    for k, a in arrays.items():
        _check_kind(k, a.dtype.kind, str(a.dtype))
    dtype = np.result_type(*arrays.values())
    if dtype.kind != "f":
        dtype = np.dtype(np.float64)
    return {k: a.astype(dtype, copy=False) for k, a in arrays.items()}, NumpyOps(dtype)


def _as_torch(torch: Any, raw: dict[str, Any]) -> tuple[dict[str, Any], TorchOps]:
    tensors = [v for v in raw.values() if isinstance(v, torch.Tensor)]
    device = tensors[0].device
    floats = [t.dtype for t in tensors if t.dtype.is_floating_point]
    dtype = functools.reduce(torch.promote_types, floats) if floats else torch.get_default_dtype()
    values = {}
    for k, v in raw.items():
        if isinstance(v, torch.Tensor):
            if v.dtype == torch.bool:
                _check_kind(k, "b", "torch.bool")
            if v.dtype.is_complex:
                _check_kind(k, "c", str(v.dtype))
            values[k] = v.to(dtype=dtype, device=device)
        else:
            a = np.asarray(v)
            _check_kind(k, a.dtype.kind, str(a.dtype))
            values[k] = torch.as_tensor(a, dtype=dtype, device=device)
    return values, TorchOps(torch, dtype, device)


def _check_kind(key: str, kind: str, name: str) -> None:
    if kind == "b":
        raise SpecError(
            f"the values of `{key}` are Booleans",
            hint="use +1 for true and -1 for false: False read as 0 would make both p and !p false",
        )
    if kind not in "fiu":
        raise SpecError(f"the values of `{key}` are not real numbers (dtype {name})")


def _check_finite(values: dict[str, Any], ops: Ops) -> None:
    if isinstance(ops, TorchOps):
        # A sum is finite iff every term is (NaN and ±inf propagate), unless finite terms overflow,
        # which only sends us to the exact search below. One reduction and one device sync for all
        # keys, against an element-wise isfinite per key that costs more than the evaluation itself.
        total = sum(v.detach().sum() for v in values.values())
        if bool(ops.torch.isfinite(total)):
            return
    for key, value in values.items():
        if isinstance(ops, TorchOps):
            bad = ~ops.torch.isfinite(value.detach())
            if not bool(bad.any()):
                continue
            where = tuple(int(i) for i in ops.torch.nonzero(bad)[0])
            found = float(value.detach()[where])
        else:
            bad = ~np.isfinite(value)
            if not bad.any():
                continue
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            found = float(value[where])
        at = f"step {where[-1]}" + (f" of trace {where[:-1]}" if len(where) > 1 else "")
        raise SpecError(
            f"the value of `{key}` at {at} is {found}, not a finite number",
            hint=f"predicates are bounded functions of the state: clip them, e.g. to ±{RHO_MAX:g}",
        )


def _missing_error(formula: ast.Formula, missing: list[str], have: list[str]) -> SpecError:
    shown = ", ".join(f"`{k}`" for k in sorted(have)[:_MAX_KEYS_SHOWN]) or "none"
    if len(have) > _MAX_KEYS_SHOWN:
        shown += f", ... and {len(have) - _MAX_KEYS_SHOWN} more"
    suggestions = []
    for k in missing:
        near = closest(k, have)
        if near is not None:
            suggestions.append(f"`{near}` for `{k}`")
    hint = (
        "did you mean " + ", ".join(suggestions) + "?"
        if suggestions
        else "add one value per step for each missing predicate (keys are spelled like `Name(arg1, arg2)`)"
    )
    listed = ", ".join(f"`{k}`" for k in missing)
    return SpecError(
        f"the trace has no values for {listed}, which the formula reads",
        _span_of(formula, missing[0]),
        hint=hint,
        notes=[f"the trace has keys: {shown}"],
    )


def _span_of(formula: ast.Formula, key: str) -> ast.Span | None:
    """Where the formula first uses predicate `key`, if it was parsed from text."""
    stack = [formula]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Atom) and node.key == key and node.span is not None:
            return node.span
        stack.extend(reversed(node.children))
    return None
