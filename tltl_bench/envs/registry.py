"""The environment registry: ids carry versions (`nav2d-v0`).

The built-in environments are named here with their factories (`BUILTIN`, imported on first use); an
environment of another package registers its factory with the `register` decorator. Neither imports
this module's users, so the registry and the environments import one way only.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from tltl_bench.logic.errors import closest


def _nav2d(**options):
    from tltl_bench.envs.nav2d import make_nav2d

    return make_nav2d(**options)


def _cook_serve(**options):
    from tltl_bench.envs.kitchen.cook_serve import make_cook_serve

    return make_cook_serve(**options)


BUILTIN: dict[str, Callable[..., object]] = {"nav2d-v0": _nav2d, "cook_serve-v0": _cook_serve}
"""The environments that ship with the package: id → factory (each imports its module on first use,
in an import statement, so that the records' fingerprint sees every module that runs)."""

_REGISTRY: dict[str, Callable[..., object]] = {}


def register(env_id: str) -> Callable[[Callable[..., object]], Callable[..., object]]:
    """Register an environment factory under `env_id` (`name-vN`)."""

    def wrap(factory: Callable[..., object]) -> Callable[..., object]:
        if env_id in _REGISTRY or env_id in BUILTIN:
            raise ValueError(f"environment {env_id!r} is registered twice")
        _REGISTRY[env_id] = factory
        return factory

    return wrap


def registered() -> list[str]:
    """The ids of every registered environment, sorted."""
    _load_builtin()
    return sorted(_REGISTRY)


_FRONT_OPTIONS = {
    "batched": "make() always returns the batched core (`SpecCore`); drop `batched`",
    "render_mode": "render_mode belongs to the PettingZoo front: make_parallel_env(env_id, render_mode=...)",
}


def make(env_id: str, device: str | torch.device = "cpu", **options):
    """Make a registered environment's batched core, a `tltl_bench.envs.core.SpecCore` of ``num_envs``
    environments (default 1). The fronts over it: `make_parallel_env` (PettingZoo, N = 1),
    `tltl_bench.envs.torchrl.make_torch_env` (TorchRL, batched) and ``gymnasium.make("tltl_bench/...")``
    (one agent, `tltl_bench.gym`).

    Args:
        env_id: for example ``"nav2d-v0"``.
        device: where the environments' tensors live (``"cuda"``, ``"cuda:1"``): the world, the
            automata, the shield and the QPs are made there and every step runs there (the tensor
            route, `tltl_bench.util.compiled.route`). A world that is not torch (robosuite's MuJoCo)
            runs on the CPU only.
        **options: the environment's own options (see its docstring).

    Raises:
        KeyError: for an unknown id; the message lists the known ones.
        TypeError: for an option of a front (``render_mode``), or a factory that made no `SpecCore`.
        ValueError: for a device this machine does not have.
    """
    from tltl_bench.envs.core import SpecCore, on_device

    for key, why in _FRONT_OPTIONS.items():
        if key in options:
            raise TypeError(f"{env_id}: {why}")
    dev = checked_device(device)
    factory = _factory(env_id)
    with on_device(dev):
        core = factory(**options)
    if not isinstance(core, SpecCore):
        raise TypeError(f"the factory of {env_id} made a {type(core).__name__}, not a SpecCore")
    return core


def checked_device(device: str | torch.device) -> torch.device:
    """`device` as a torch device, or a ValueError that says why this machine cannot use it."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(
            f"device {device!r} is not a device torch knows ({err}); use 'cpu' or 'cuda'"
        ) from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r}: this machine has no CUDA device (torch {torch.__version__}, "
                             f"built {'with' if torch.version.cuda else 'without'} CUDA); use device='cpu'")  # fmt: skip
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)"
            )
    elif dev.type != "cpu":
        raise ValueError(f"device {device!r}: the environments run on 'cpu' or 'cuda'")
    return dev


def make_parallel_env(env_id: str, render_mode: str | None = None, **options):
    """A registered environment as a PettingZoo `ParallelEnv` (`tltl_bench.envs.pettingzoo`) over its core
    at N = 1: ``make_parallel_env("cook_serve-v0", backend="path")``.

    Args:
        env_id: for example ``"nav2d-v0"``.
        render_mode: None or ``"rgb_array"``.
        **options: the environment's own options, as for `make` (``num_envs`` must be 1).
    """
    from tltl_bench.envs.pettingzoo import SpecParallelEnv

    if options.get("num_envs", 1) != 1:
        raise ValueError("the PettingZoo front runs one environment; make() gives the batched core")
    if torch.device(options.get("device", "cpu")).type != "cpu":
        raise ValueError("the PettingZoo front runs one environment on the CPU (NumPy in and out); "
                         "make(..., device=...) gives the batched core on a GPU")  # fmt: skip
    return SpecParallelEnv(make(env_id, **options), render_mode=render_mode, name=env_id.replace("-", "_"))


def _factory(env_id: str):
    _load_builtin()
    factory = _REGISTRY.get(env_id)
    if factory is None:
        guess = closest(env_id, _REGISTRY)
        hint = f" Did you mean {guess!r}?" if guess else ""
        raise KeyError(f"unknown environment {env_id!r}; known: {', '.join(sorted(_REGISTRY))}.{hint}")
    return factory


def _load_builtin() -> None:
    for env_id, factory in BUILTIN.items():
        _REGISTRY.setdefault(env_id, factory)
