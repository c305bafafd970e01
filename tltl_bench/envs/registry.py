"""The environment registry: ids carry versions (`nav2d-v0`), registered explicitly by decorator."""

from __future__ import annotations

from collections.abc import Callable

from tltl_bench.logic.errors import closest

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
    # Importing the modules runs their @register decorators.
    from tltl_bench.envs import nav2d  # noqa: F401
    from tltl_bench.envs.kitchen import cook_serve  # noqa: F401
