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


def route(device: torch.device | str) -> str:
    """The route of the steps on tensors of `device`: ``"compiled"`` (numba loops on host arrays) on the
    CPU, ``"tensor"`` (batched torch on the device) elsewhere; `forced`, then ``TLTL_BENCH_ROUTE``,
    override the CPU's choice (a CUDA tensor always takes the tensor route)."""
    if torch.device(device).type != "cpu":
        return "tensor"
    if _forced:
        return _forced[-1]
    env = os.environ.get("TLTL_BENCH_ROUTE")
    return _checked(env) if env else "compiled"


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
