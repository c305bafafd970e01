"""Counting host round trips: the calls that need a tensor's values on the host.

On a GPU, a step that reads a value back (``bool(mask.any())``, ``t.item()``, ``t.nonzero()``, a boolean
mask as an index, ``t.cpu()``) waits for every kernel queued before it, and the device idles while the
host decides; so does a tensor made from host data (``torch.tensor([...])``, ``torch.as_tensor(0.5)``),
whose copy to the device waits for the stream. The tensor route (`tltl_bench.util.compiled.route`) makes none inside a step.
`HostSyncs` counts them on any device, the CPU included, by watching the tensor calls that make them
(a torch function mode), so a test on a machine without a GPU checks the GPU route's step for them::

    with HostSyncs() as syncs:
        core.step(actions)
    assert not syncs.calls, syncs.report()

On a CUDA machine ``torch.cuda.set_sync_debug_mode("error")`` is the device's own check of the same.
"""

from __future__ import annotations

import collections
import traceback

import torch
from torch.overrides import TorchFunctionMode

# Tensor calls whose result (or its shape) depends on the values, so that they wait for the device.
_READ_BACK = frozenset(
    {
        "item", "tolist", "numpy", "__array__", "__bool__", "__int__", "__float__", "__index__",
        "nonzero", "argwhere", "masked_select", "unique", "unique_consecutive", "bincount",
        "repeat_interleave", "equal", "allclose", "is_nonzero",
    }
)  # fmt: skip
_MOVES = frozenset({"cpu", "to", "numpy"})
# Tensors made from host data (a list, a number, an array): on a GPU a copy that waits for the device.
_FROM_HOST = frozenset({"tensor", "as_tensor", "asarray", "from_numpy"})


def _host_bound(name: str, args, kwargs) -> bool:
    """Whether a `to` call moves a tensor on another device to the CPU."""
    if name == "cpu":
        return isinstance(args[0], torch.Tensor) and args[0].device.type != "cpu"
    target = kwargs.get("device") if kwargs else None
    for a in args[1:]:
        if isinstance(a, (str, torch.device)):
            target = a
    return (
        target is not None
        and torch.device(target).type == "cpu"
        and isinstance(args[0], torch.Tensor)
        and args[0].device.type != "cpu"
    )


def _masked_index(args) -> bool:
    if len(args) < 2:
        return False
    idx = args[1] if isinstance(args[1], tuple) else (args[1],)
    return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in idx)


class HostSyncs(TorchFunctionMode):
    """Within the block, every call that reads tensor values back to the host, with where it was made
    (`calls`: a Counter of (call, ``file:line function``) of the innermost frame of the package)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: collections.Counter = collections.Counter()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        if name in _READ_BACK:
            hit = name
        elif name in ("__getitem__", "__setitem__") and _masked_index(args):
            hit = f"{name} with a boolean mask"
        elif name in _MOVES and _host_bound(name, args, kwargs):
            hit = f"{name} to the host"
        elif name in _FROM_HOST and args and not isinstance(args[0], torch.Tensor):
            hit = f"{name} of host data"
        else:
            hit = None
        if hit is not None:
            self.calls[(hit, _where())] += 1
        return func(*args, **kwargs)

    @property
    def count(self) -> int:
        """How many calls read values back."""
        return sum(self.calls.values())

    def report(self) -> str:
        """The calls, most frequent first, one per line."""
        lines = [f"{n} x {call} at {where}" for (call, where), n in self.calls.most_common()]
        return "\n".join(lines) or "no host round trip"


def _where() -> str:
    for frame in reversed(traceback.extract_stack()[:-2]):
        path = frame.filename.replace("\\", "/")
        if "/tltl_bench/" in path and not path.endswith("util/syncs.py"):
            return f"{path.split('/tltl_bench/')[-1]}:{frame.lineno} {frame.name}"
    return "outside the package"


__all__ = ["HostSyncs"]
