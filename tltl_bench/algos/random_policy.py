"""The random policy: the floor every method of the leaderboard is compared with (nothing is trained).

Each action is drawn uniformly in the agent's action bounds. The draw is a fixed function of the
observation it answers (its bytes, with the seed, seed the generator), so an evaluation's trials come
out the same however they are spread over processes (`tltl_bench.bench.evaluate` ``workers``), and the
same observation always gets the same action. With the method's ``[env] shield = true`` the CBF shield
corrects those actions as it corrects a learnt policy's: the row then says how far the task's
structure, the knowledge base and the shield get without learning.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch


@dataclass(frozen=True)
class RandomConfig:
    """Hyperparameters of the random policy: none but the budget, which is always 0."""

    frames: int = 0

    def __post_init__(self) -> None:
        if self.frames != 0:
            raise ValueError(f"the random policy trains nothing: frames must be 0, got {self.frames}")


@dataclass
class UniformPolicy:
    """``act(agent, obs)``: uniform actions in each agent's bounds, seeded by the observation."""

    low: dict[str, np.ndarray]
    high: dict[str, np.ndarray]
    seed: int = 0
    frames: int = 0
    wall_time: float = 0.0
    history: list[dict] = field(default_factory=list)

    def act(self, agent: str, obs: torch.Tensor) -> torch.Tensor:
        obs = torch.as_tensor(obs, dtype=torch.float32)
        single = obs.ndim == 1
        rows = obs.reshape(-1, obs.shape[-1]).numpy()
        low, high = self.low[agent], self.high[agent]
        out = np.empty((len(rows), len(low)), dtype=np.float32)
        for i, row in enumerate(rows):
            digest = hashlib.blake2b(row.tobytes(), digest_size=8, key=f"{self.seed}/{agent}".encode())
            rng = np.random.default_rng(int.from_bytes(digest.digest(), "little"))
            out[i] = rng.uniform(low, high)
        action = torch.from_numpy(out)
        return action[0] if single else action


def train_random(
    env_id: str,
    env_options: Mapping[str, object],
    config: RandomConfig,
    seed: int,
    *,
    checkpoint_path=None,
    on_iteration: Callable[[dict], None] | None = None,
) -> UniformPolicy:
    """The random policy of the environment's agents (the interface of `tltl_bench.algos.ppo.train_ppo`).
    Nothing is trained; `checkpoint_path`, if given, receives the policy's seed (a run's evaluations
    made later are made from it, as for the trained methods)."""
    from tltl_bench.envs import make

    core = make(env_id, **{**dict(env_options), "num_envs": 1})
    try:
        world = core.world
        bounds = {a: (np.broadcast_to(np.asarray(world.action_low[a], dtype=np.float32), (world.action_dim[a],)),
                      np.broadcast_to(np.asarray(world.action_high[a], dtype=np.float32), (world.action_dim[a],)))
                  for a in core.agents}  # fmt: skip
    finally:
        close = getattr(core.world, "close", None)
        if close is not None:
            close()
    if checkpoint_path is not None:
        path = Path(checkpoint_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"algorithm": "random", "env_id": env_id, "seed": int(seed)}, path)
    return UniformPolicy({a: lo.copy() for a, (lo, _) in bounds.items()},
                         {a: hi.copy() for a, (_, hi) in bounds.items()}, seed=int(seed))  # fmt: skip


__all__ = ["RandomConfig", "UniformPolicy", "train_random"]
