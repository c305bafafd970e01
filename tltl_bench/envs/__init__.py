"""Worlds with specifications: each agent has its own spec, FSPA reward and CBF shield.

`make("nav2d-v0", **options)` builds an environment's batched core by id (a `SpecCore`);
`make_parallel_env` gives the PettingZoo front over it, `tltl_bench.envs.torchrl.make_torch_env` the
TorchRL one; `registered()` lists the ids.
"""

from tltl_bench.envs.registry import make, make_parallel_env, register, registered

__all__ = ["make", "make_parallel_env", "register", "registered"]
