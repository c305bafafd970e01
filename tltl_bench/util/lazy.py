"""Values computed when first read, and the protocols of lazy predicate values and Jacobians.

A step's diagnostics include values that most callers never read (every barrier value, a QP's
violation); `DeferredFields` lets the producer hand over a function instead, called on first access.
A world may give its predicate values and their Jacobian lazily, computed by column or by row when read
(the shield reads only its barriers' columns, and only the rows it poses a QP for): `LazyColumns` and
`LazyRows` name what they offer, and `columns`, `whole`, `less_margin` and `rows` read either kind or a
plain tensor the same way.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch


class DeferredFields:
    """A dataclass mixin: the fields named in `_deferred` may be given as functions of no argument,
    called when the field is first read (so that a caller who never reads one does not pay for it)."""

    _deferred: tuple[str, ...] = ()

    def __getattribute__(self, name: str):
        value = object.__getattribute__(self, name)
        if name in type(self)._deferred and callable(value):
            value = value()
            object.__setattr__(self, name, value)
        return value


@runtime_checkable
class LazyColumns(Protocol):
    """(N, P) predicate values that a world computes by column when read (the kitchen's
    `tltl_bench.envs.kitchen.linearize.LazyValues`): what the shield and the core may ask of them. A
    plain tensor is the eager case of the same values."""

    def columns(self, cols: torch.Tensor) -> torch.Tensor:
        """(N, len(cols)) the columns `cols` alone."""

    def materialize(self) -> torch.Tensor:
        """(N, P) every column, as a plain tensor."""

    def less_margin(self, margin: torch.Tensor) -> LazyColumns:
        """The values minus (P,) `margin`, still by column."""


@runtime_checkable
class LazyRows(Protocol):
    """An (N, P, A) Jacobian computed by rows when read (the kitchen's `LazyJacobian`, the shield's
    look-ahead rows). A plain tensor is the eager case."""

    def rows(self, ix: torch.Tensor, cols: torch.Tensor | None = None) -> torch.Tensor:
        """(len(ix), P or len(cols), A) rows `ix`, in the columns `cols` (default all)."""

    def materialize(self) -> torch.Tensor:
        """(N, P, A) every row, as a plain tensor."""


def columns(values, cols: torch.Tensor) -> torch.Tensor:
    """(N, len(cols)) columns `cols` of (N, P) values, lazy (`LazyColumns`) or a tensor."""
    return values.columns(cols) if isinstance(values, LazyColumns) else values.index_select(1, cols)


def whole(values) -> torch.Tensor:
    """Values or a Jacobian as a plain tensor, lazy (`LazyColumns`, `LazyRows`) or already one."""
    return values.materialize() if isinstance(values, (LazyColumns, LazyRows)) else values


def less_margin(values, margin: torch.Tensor):
    """(N, P) values minus (P,) `margin`; lazy values stay lazy."""
    return values.less_margin(margin) if isinstance(values, LazyColumns) else values - margin


def rows(jac, ix: torch.Tensor, cols: torch.Tensor | None = None) -> torch.Tensor:
    """(B, P or len(cols), A) rows `ix` of a Jacobian, lazy (`LazyRows`) or a tensor."""
    if isinstance(jac, LazyRows):
        return jac.rows(ix) if cols is None else jac.rows(ix, cols)
    out = jac.index_select(0, ix)
    return out if cols is None else out.index_select(1, cols)


class RowsDifference:
    """The lazy Jacobian ``second − keep·first`` of two Jacobians (lazy, `LazyRows`, or tensors),
    computed by rows when read (the shield's look-ahead conditions: ∇h(ŝ₂) − keep·∇h(ŝ₁))."""

    def __init__(self, second, first, keep: float) -> None:
        self.second, self.first, self.keep = second, first, keep

    def rows(self, ix: torch.Tensor, cols: torch.Tensor | None = None) -> torch.Tensor:
        return rows(self.second, ix, cols) - self.keep * rows(self.first, ix, cols)

    def materialize(self) -> torch.Tensor:
        return whole(self.second) - self.keep * whole(self.first)
