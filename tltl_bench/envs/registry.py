"""The environment registry: ids carry versions (`nav2d-v0`).

The built-in environments are named here with their factories (`BUILTIN`, imported on first use); an
environment of another package registers its factory with the `register` decorator. Neither imports
this module's users, so the registry and the environments import one way only.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from tltl_bench.logic.errors import closest

BUILTIN = {
    "nav2d-v0": "tltl_bench.envs.nav2d:make_nav2d",
    "cook_serve-v0": "tltl_bench.envs.kitchen.cook_serve:make_cook_serve",
}
"""The environments that ship with the package: id → ``module:factory``."""

_REGISTRY: dict[str, Callable[..., object]] = {}


def register(env_id: str) -> Callable[[Callable[..., object]], Callable[..., object]]:
    """Register an environment factory under `env_id` (`name-vN`)."""

    def wrap(factory: Callable[..., object]) -> Callable[..., object]:
        if env_id in _REGISTRY:
            raise ValueError(f"environment {env_id!r} is registered twice")
        _REGISTRY[env_id] = factory
        return factory

    return wrap


def registered() -> list[str]:
    """The ids of every registered environment, sorted."""
    _load_builtin()
    return sorted(_REGISTRY)


def make(env_id: str, **options) -> object:
    """Make a registered environment.

    Args:
        env_id: for example ``"nav2d-v0"``.
        **options: the environment's own options (see its docstring).

    Raises:
        KeyError: for an unknown id; the message lists the known ones.
    """
    _load_builtin()
    factory = _REGISTRY.get(env_id)
    if factory is None:
        guess = closest(env_id, _REGISTRY)
        hint = f" Did you mean {guess!r}?" if guess else ""
        raise KeyError(f"unknown environment {env_id!r}; known: {', '.join(sorted(_REGISTRY))}.{hint}")
    return factory(**options)


def _load_builtin() -> None:
    for env_id, target in BUILTIN.items():
        if env_id not in _REGISTRY:
            module, name = target.split(":")
            _REGISTRY[env_id] = getattr(importlib.import_module(module), name)
