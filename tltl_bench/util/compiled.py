"""What the compiled (numba) loops of the FSPA step, the shield and the QP solver share: which route a
batch takes, how many threads it gets, and the conversions of their arguments and results.

**The route** (`route`, the one place it is chosen, by the device of the tensors): on the CPU the
compiled loops run on the host's arrays (``"compiled"``); on any other device (CUDA) the same steps run
as batched tensor formulas on that device (``"tensor"``), with no copy to the host and no value read
back, so that a step never waits for the device. Each kernel has the two formulations and nothing
else differs by device. ``TLTL_BENCH_ROUTE=tensor`` (or `forced`) takes the tensor route on the CPU
too: that is how the tests check the two against each other on a machine without a GPU.

A compiled loop over a large batch is split into one chunk per thread. The number of threads follows
torch's (`torch.set_num_threads`, the one knob of intra-op parallelism a user already sets), capped by
numba's (``NUMBA_NUM_THREADS``, `numba.set_num_threads`): on a machine whose cores are busy with other
work (several training runs side by side), a loop split across threads that are not free is several
times slower than the same loop on one thread.
"""

from __future__ import annotations

import collections
import contextlib
import os
from collections.abc import Iterator

import numba
import numpy as np
import torch

ROUTES = ("compiled", "tensor")
_forced: list[str] = []


def _checked(name: str) -> str:
    if name not in ROUTES:
        raise ValueError(f"unknown route {name!r}; the routes are {', '.join(map(repr, ROUTES))}")
    return name


_CPU_ROUTE = _checked(os.environ.get("TLTL_BENCH_ROUTE") or "compiled")  # read once, at import


def route(device: torch.device | str) -> str:
    """The route of the steps on tensors of `device`: ``"compiled"`` (numba loops on host arrays) on the
    CPU, ``"tensor"`` (batched torch on the device) elsewhere; `forced`, then ``TLTL_BENCH_ROUTE`` (read
    when the package is imported), override the CPU's choice (a CUDA tensor always takes the tensor
    route)."""
    if (device.type if isinstance(device, torch.device) else torch.device(device).type) != "cpu":
        return "tensor"
    return _forced[-1] if _forced else _CPU_ROUTE


def tensor_route(t: torch.Tensor) -> bool:
    """Whether the steps on `t` take the tensor route (`route` of its device)."""
    return route(t.device) == "tensor"


@contextlib.contextmanager
def forced(name: str) -> Iterator[None]:
    """Take route `name` on the CPU within the block (the tests' way to run the tensor route there)."""
    _forced.append(_checked(name))
    try:
        yield
    finally:
        _forced.pop()


def first_index(hit: torch.Tensor) -> torch.Tensor:
    """The tensor route's form of a loop's "first one that qualifies": the index of the first True along
    the last axis of `hit` (−1 where there is none)."""
    width = hit.shape[-1]
    at = torch.arange(width, device=hit.device).expand(hit.shape)
    first = torch.where(hit, at, width).amin(dim=-1)
    return torch.where(first < width, first, -1)


def first_min(x: torch.Tensor) -> torch.Tensor:
    """The least entry along the last axis as a loop ``if v < low: low = v`` (from +inf) finds it, but
    with NaN winning as in a tensor min: the first of equal entries, so that the sign of a zero is the
    loop's (a tensor min may return either zero)."""
    low = x.amin(dim=-1, keepdim=True)
    at = first_index(x == low)  # none where low is NaN
    return torch.where(at >= 0, x.gather(-1, at.clamp(min=0)[..., None])[..., 0], low[..., 0])


_KEYS: collections.OrderedDict[int, tuple[torch.Tensor, tuple[int, ...]]] = collections.OrderedDict()
_KEYS_KEPT = 256


def key_of(index: torch.Tensor) -> tuple[int, ...]:
    """An index tensor's entries as a tuple (a cache key: the columns a lazy value is asked for). On the
    tensor route the tuple of a tensor seen before is remembered (the last `_KEYS_KEPT` tensors, held
    so that their ids stay theirs), so that the fixed column sets a step asks for again and again are
    read back from the device once; an index tensor is never written in place."""
    if not tensor_route(index):
        return tuple(index.tolist())
    got = _KEYS.get(id(index))
    if got is not None and got[0] is index:
        _KEYS.move_to_end(id(index))
        return got[1]
    key = tuple(index.tolist())
    _KEYS[id(index)] = (index, key)
    if len(_KEYS) > _KEYS_KEPT:
        _KEYS.popitem(last=False)
    return key


_CHECKED: collections.OrderedDict[int, torch.Tensor] = collections.OrderedDict()


def check_once(t: torch.Tensor, check) -> None:
    """Run `check(t)` (which raises on bad data and may read `t`'s values) once per tensor on the tensor
    route: a constant passed step after step (the same tensor object) is read back the first time only
    (the last `_KEYS_KEPT` tensors are remembered, held so that their ids stay theirs; a checked tensor
    is never written in place). On the compiled route it runs every time, as reading costs nothing."""
    if not tensor_route(t):
        check(t)
        return
    seen = _CHECKED.get(id(t))
    if seen is not None and seen is t:
        _CHECKED.move_to_end(id(t))
        return
    check(t)
    _CHECKED[id(t)] = t
    if len(_CHECKED) > _KEYS_KEPT:
        _CHECKED.popitem(last=False)


def _start_numba_threads() -> None:
    """Start numba's threading layer now, once, and give torch back its thread count: started on first
    use, the layer sets the thread count of the OpenMP runtime it shares with torch to its own (every
    core), so that a process that had asked torch for one thread (the benchmarks on a shared machine)
    would run its small tensor operations on all of them, several times slower."""
    before = torch.get_num_threads()
    numba.get_num_threads()
    if torch.get_num_threads() != before:
        torch.set_num_threads(before)


_start_numba_threads()


def chunks(n: int, minimum: int) -> int:
    """How many chunks (threads) a loop over ``n`` items gets: 1 below ``minimum`` items (splitting
    costs tens of microseconds), else torch's thread count capped by numba's."""
    if n < minimum:
        return 1
    return max(1, min(torch.get_num_threads(), numba.get_num_threads()))


def host(t: torch.Tensor, dtype=None) -> np.ndarray:
    """A tensor as the C-contiguous numpy array a compiled loop takes (no copy when it already is one;
    `dtype` a numpy dtype to convert to)."""
    return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=dtype)


def back(*arrays: np.ndarray, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """A compiled loop's outputs as tensors on the device of `like` (no copy on CPU)."""
    return tuple(torch.from_numpy(a).to(like.device) for a in arrays)
