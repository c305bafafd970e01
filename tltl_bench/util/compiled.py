"""What the compiled (numba) loops of the FSPA step, the shield and the QP solver share: how many threads
a batch gets, and the conversions of their arguments and results.

A compiled loop over a large batch is split into one chunk per thread. The number of threads follows
torch's (`torch.set_num_threads`, the one knob of intra-op parallelism a user already sets), capped by
numba's (``NUMBA_NUM_THREADS``, `numba.set_num_threads`): on a machine whose cores are busy with other
work (several training runs side by side), a loop split across threads that are not free is several
times slower than the same loop on one thread.
"""

from __future__ import annotations

import numba
import numpy as np
import torch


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
