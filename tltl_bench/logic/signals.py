"""The array backends of robustness (`tltl_bench.logic.robustness`): the same few operations over numpy
arrays and torch tensors, time on the last axis.

torch is never imported here: `TorchOps` is handed the module by the caller that found a tensor.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

RHO_MAX: float = 1e9
"""Robustness of `true` (and −RHO_MAX of `false`, and of a strong next at the last step)."""


# Up to this many traces, U runs as one plain-float loop per trace: a numpy or torch call per step
# costs about as much as a Python step on a dozen floats.
FLOAT_LOOP_MAX_BATCH = 8


def until_floats(phi: list[float], psi: list[float]) -> list[float]:
    """The U recurrence on plain floats: for one trace, far faster than an array call per step."""
    n = len(psi)
    out = [0.0] * n
    acc = out[-1] = psi[-1]
    for t in range(n - 2, -1, -1):
        p = phi[t]
        if p < acc:
            acc = p
        q = psi[t]
        if q > acc:
            acc = q
        out[t] = acc
    return out


def until_rows(phi: Any, psi: Any, first: bool) -> list:
    """`until_floats` on each trace of a small batch, given as nested lists of shape (B, T)."""
    rows = [until_floats(p, q) for p, q in zip(phi, psi)]
    return [row[0] for row in rows] if first else rows


class Ops:
    """Interface of a backend; see `NumpyOps` and `TorchOps`."""

    neg: Callable[[Any], Any]
    maximum: Callable[[Any, Any], Any]
    minimum: Callable[[Any, Any], Any]

    def full(self, shape: tuple[int, ...], value: float) -> Any:
        raise NotImplementedError

    def next(self, x: Any) -> Any:
        raise NotImplementedError

    def suffix_max(self, x: Any) -> Any:
        raise NotImplementedError

    def suffix_min(self, x: Any) -> Any:
        raise NotImplementedError

    def max_last(self, x: Any) -> Any:
        raise NotImplementedError

    def min_last(self, x: Any) -> Any:
        raise NotImplementedError

    def until(self, phi: Any, psi: Any) -> Any:
        raise NotImplementedError

    def until_first(self, phi: Any, psi: Any) -> Any:
        raise NotImplementedError

    def own(self, x: Any, alias: bool) -> Any:
        raise NotImplementedError


class NumpyOps(Ops):
    neg = staticmethod(np.negative)
    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)

    def __init__(self, dtype: np.dtype) -> None:
        self.dtype = dtype

    def full(self, shape: tuple[int, ...], value: float) -> np.ndarray:
        return np.full(shape, value, dtype=self.dtype)

    def next(self, x: np.ndarray) -> np.ndarray:
        out = np.empty_like(x)
        out[..., :-1] = x[..., 1:]
        out[..., -1] = -RHO_MAX
        return out

    def suffix_max(self, x: np.ndarray) -> np.ndarray:
        # Accumulate into a reversed view of a fresh array: the result is contiguous, and later
        # element-wise operations on negative-stride views run about twice as slow.
        out = np.empty_like(x)
        np.maximum.accumulate(x[..., ::-1], axis=-1, out=out[..., ::-1])
        return out

    def suffix_min(self, x: np.ndarray) -> np.ndarray:
        out = np.empty_like(x)
        np.minimum.accumulate(x[..., ::-1], axis=-1, out=out[..., ::-1])
        return out

    def max_last(self, x: np.ndarray) -> np.ndarray:
        return x.max(axis=-1)

    def min_last(self, x: np.ndarray) -> np.ndarray:
        return x.min(axis=-1)

    def until(self, phi: np.ndarray, psi: np.ndarray) -> np.ndarray:
        if psi.ndim == 1:
            return np.array(until_floats(phi.tolist(), psi.tolist()), dtype=self.dtype)
        if batch_size(psi) <= FLOAT_LOOP_MAX_BATCH:
            rows = until_rows(as_rows(phi).tolist(), as_rows(psi).tolist(), first=False)
            return np.array(rows, dtype=self.dtype).reshape(psi.shape)
        # Step along the last axis in place. Strided columns beat transposing to time-first and back
        # (measured: 4.7 ms against 12 ms for 1024 × 400).
        out = np.empty_like(psi)
        out[..., -1] = psi[..., -1]
        for t in range(psi.shape[-1] - 2, -1, -1):
            step = out[..., t]
            np.minimum(phi[..., t], out[..., t + 1], out=step)
            np.maximum(psi[..., t], step, out=step)
        return out

    def until_first(self, phi: np.ndarray, psi: np.ndarray) -> Any:
        if psi.ndim == 1:
            return self.dtype.type(until_floats(phi.tolist(), psi.tolist())[0])
        if batch_size(psi) <= FLOAT_LOOP_MAX_BATCH:
            firsts = until_rows(as_rows(phi).tolist(), as_rows(psi).tolist(), first=True)
            return np.array(firsts, dtype=self.dtype).reshape(psi.shape[:-1])
        acc = psi[..., -1].copy()
        for t in range(psi.shape[-1] - 2, -1, -1):
            np.minimum(phi[..., t], acc, out=acc)
            np.maximum(psi[..., t], acc, out=acc)
        return acc

    def own(self, x: Any, alias: bool) -> Any:
        if not isinstance(x, np.ndarray) or x.ndim == 0:
            return x[()]  # a numpy scalar: the value at t = 0 of one trace
        return x.copy() if alias else np.ascontiguousarray(x)


class TorchOps(Ops):
    def __init__(self, torch: Any, dtype: Any, device: Any) -> None:
        self.torch = torch
        self.dtype = dtype
        self.device = device
        self.neg = torch.neg
        self.maximum = torch.maximum
        self.minimum = torch.minimum

    def full(self, shape: tuple[int, ...], value: float) -> Any:
        return self.torch.full(shape, value, dtype=self.dtype, device=self.device)

    def next(self, x: Any) -> Any:
        pad = x.new_full((*x.shape[:-1], 1), -RHO_MAX)
        return self.torch.cat([x[..., 1:], pad], dim=-1)

    def suffix_max(self, x: Any) -> Any:
        return self.torch.cummax(x.flip(-1), dim=-1).values.flip(-1)

    def suffix_min(self, x: Any) -> Any:
        return self.torch.cummin(x.flip(-1), dim=-1).values.flip(-1)

    def max_last(self, x: Any) -> Any:
        return x.amax(dim=-1)

    def min_last(self, x: Any) -> Any:
        return x.amin(dim=-1)

    def _floats_ok(self, phi: Any, psi: Any) -> bool:
        # Plain floats lose the autograd graph: only without gradients, and only for a few traces.
        grad = phi.requires_grad or psi.requires_grad
        return not grad and batch_size(psi) <= FLOAT_LOOP_MAX_BATCH

    def until(self, phi: Any, psi: Any) -> Any:
        torch = self.torch
        if self._floats_ok(phi, psi):
            rows = until_rows(as_rows(phi).tolist(), as_rows(psi).tolist(), first=False)
            return torch.tensor(rows, dtype=self.dtype, device=self.device).reshape(psi.shape)
        # Collect the steps and stack them (no in-place writes), so that autograd sees a plain graph.
        acc = psi[..., -1]
        steps = [acc]
        for t in range(psi.shape[-1] - 2, -1, -1):
            acc = torch.maximum(psi[..., t], torch.minimum(phi[..., t], acc))
            steps.append(acc)
        steps.reverse()
        return torch.stack(steps, dim=-1)

    def until_first(self, phi: Any, psi: Any) -> Any:
        torch = self.torch
        if self._floats_ok(phi, psi):
            firsts = until_rows(as_rows(phi).tolist(), as_rows(psi).tolist(), first=True)
            return torch.tensor(firsts, dtype=self.dtype, device=self.device).reshape(psi.shape[:-1])
        acc = psi[..., -1]
        for t in range(psi.shape[-1] - 2, -1, -1):
            acc = torch.maximum(psi[..., t], torch.minimum(phi[..., t], acc))
        return acc

    def own(self, x: Any, alias: bool) -> Any:
        return x.clone() if alias else x.contiguous()


def batch_size(x: Any) -> int:
    return math.prod(x.shape[:-1])


def as_rows(x: Any) -> Any:
    """The traces of a batch as rows of a 2-D array (a single trace is one row)."""
    return x.reshape(-1, x.shape[-1])
