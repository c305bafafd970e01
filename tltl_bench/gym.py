"""Gymnasium registrations of the single-agent environments: ``import tltl_bench.gym``, then
``gymnasium.make("tltl_bench/nav2d-v0", shield=True)``.

A single-agent environment's PettingZoo front (`tltl_bench.envs.make`, N = 1) as a `gymnasium.Env`: the
same observations, actions, FSPA reward, shield and ``info`` (`SpecParallelEnv`), for the agent alone;
the episode ends where the agent's does (``terminated``: accepted or in the trap; ``truncated``: the
horizon). Options are the environment's own (`tltl_bench.envs.make`). The kitchen has two agents and
stays a PettingZoo environment.

Nothing the benchmark runs goes through this module (`tests/test_gym.py` checks that a run never imports
it), so its code is not part of the fingerprint of a record's numbers (`tltl_bench.bench.records`).
"""

from __future__ import annotations

from typing import Any

import gymnasium

from tltl_bench.envs import make_parallel_env

SINGLE_AGENT = ("nav2d-v0",)
"""The registered ids with one agent, each registered as ``tltl_bench/<id>``."""


class SingleAgentEnv(gymnasium.Env):
    """One agent's view of a PettingZoo front with one agent, as a Gymnasium environment."""

    def __init__(self, env_id: str, render_mode: str | None = None, **options: Any) -> None:
        self.parallel = make_parallel_env(env_id, render_mode=render_mode, **options)
        if len(self.parallel.possible_agents) != 1:
            raise ValueError(
                f"{env_id} has agents {self.parallel.possible_agents}; a Gymnasium environment has one "
                "(use the PettingZoo front for several)"
            )
        self.agent = self.parallel.possible_agents[0]
        self.observation_space = self.parallel.observation_space(self.agent)
        self.action_space = self.parallel.action_space(self.agent)
        self.render_mode = render_mode
        self.metadata = dict(self.parallel.metadata)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and "fspa_state" in options and not isinstance(options["fspa_state"], dict):
            options = {**options, "fspa_state": {self.agent: options["fspa_state"]}}
        obs, infos = self.parallel.reset(seed=seed, options=options)
        return obs[self.agent], infos[self.agent]

    def step(self, action):
        obs, rewards, terminated, truncated, infos = self.parallel.step({self.agent: action})
        a = self.agent
        return obs[a], float(rewards[a]), bool(terminated[a]), bool(truncated[a]), infos[a]

    def explain(self) -> str:
        """The last step's reward in words (`SpecParallelEnv.explain`)."""
        return self.parallel.explain(self.agent)

    def render(self):
        return self.parallel.render()

    def close(self) -> None:
        self.parallel.close()


def register() -> None:
    """Register ``tltl_bench/<id>`` for each single-agent id (again on a second call: a no-op)."""
    for env_id in SINGLE_AGENT:
        name = f"tltl_bench/{env_id}"
        if name not in gymnasium.registry:
            gymnasium.register(name, entry_point=SingleAgentEnv, kwargs={"env_id": env_id})


register()
