"""The error a command raises when it was called wrongly (exit status 2, its message and no traceback)."""

from __future__ import annotations


class UsageError(Exception):
    """A command was called wrongly; the message says how to call it."""
