"""Errors of the trainers that a user can act on (the command line reports them without a traceback)."""

from __future__ import annotations


class CheckpointMismatch(ValueError):
    """A checkpoint of another run (another configuration, seed, environment or checkpoint version)."""

    user_error = True  # the command line prints the message alone

    def __init__(self, path, saved: dict, key: dict, saved_version, version) -> None:
        def flat(d: dict, prefix: str = "") -> dict:
            out = {}
            for k, v in d.items():
                out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
            return out

        a, b = flat(saved), flat(key)
        diff = [f"{k}: {a.get(k, '(unset)')!r} there, {b.get(k, '(unset)')!r} here"
                for k in sorted(set(a) | set(b)) if a.get(k, "(unset)") != b.get(k, "(unset)")]  # fmt: skip
        if saved_version != version:
            diff.insert(0, f"checkpoint version: {saved_version!r} there, {version!r} here")
        super().__init__(
            f"checkpoint {path} belongs to another run ({'; '.join(diff)}); delete it, or choose another "
            "--runs folder, to train this run afresh"
        )
