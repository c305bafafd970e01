"""Worlds with specifications: each agent has its own spec, FSPA reward and CBF shield.

`make("nav2d-v0", **options)` builds an environment by id; `registered()` lists the ids.
"""

from tltl_bench.envs.registry import make, register, registered

__all__ = ["make", "register", "registered"]
