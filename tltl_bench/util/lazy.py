"""The package's one lazy-value idiom: a dataclass field computed when it is first read.

A step's diagnostics include values that most callers never read (every barrier value, a QP's
violation); `DeferredFields` lets the producer hand over a function instead, called on first access.
"""

from __future__ import annotations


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
