"""The interface of a world: N copies of a simulation with torch state, stepped at once.

`tltl_bench.envs.core.SpecCore` puts each agent's automaton, reward and shield on top of a world; the
layers above it read only what this interface gives (predicate values, the linear model or its
linearisation, observations).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch


class BatchedWorld:
    """Interface of a batched world (subclass and fill in; every tensor has a leading N dimension).

    Attributes:
        agents: agent names.
        num_envs: N.
        predicate_keys: per agent, the predicate instances its `predicates` returns, in column order.
        actionable: per agent, which of those the agent can act on.
        action_dim, obs_dim: per agent.
        action_low, action_high: per agent, the bounds of each action dimension.
        shield_dims: per agent, the action dimensions the shield may correct (the end-effector part).
    """

    agents: tuple[str, ...]
    num_envs: int
    predicate_keys: Mapping[str, tuple[str, ...]]
    actionable: Mapping[str, Mapping[str, bool]]
    action_dim: Mapping[str, int]
    obs_dim: Mapping[str, int]
    obs_low: Mapping[str, float]
    obs_high: Mapping[str, float]
    action_low: Mapping[str, float]
    action_high: Mapping[str, float]
    shield_dims: Mapping[str, tuple[int, ...] | None]

    def reset(self, mask: torch.Tensor, generator: torch.Generator) -> None:
        raise NotImplementedError

    def consistent_reset(
        self, mask: torch.Tensor, generator: torch.Generator, agent_states: Mapping[str, torch.Tensor]
    ) -> None:
        """Reset the environments in `mask` to world states consistent with the agents' FSPA states.

        `agent_states` maps each agent to an (N,) tensor of the FSPA states its episodes start in (the
        curriculum over task stages, paper "Training"; −1: no request, the state read from s_0): a
        world whose start distribution depends on the
        stage (an object already on the grill in a later cooking stage) overrides this. The default is
        the plain `reset`, right for worlds that are consistent with every non-trap, non-accepting stage
        (nav2d).
        """
        self.reset(mask, generator)

    def step(self, actions: Mapping[str, torch.Tensor]) -> None:
        raise NotImplementedError

    def get_state(self) -> object:
        raise NotImplementedError

    def state_rows(self, state: object, index: torch.Tensor) -> object:
        """The environments `index` ((M,) long) of `state`, a state of M environments that `predicates`,
        `predict` and `linearize` accept (the core evaluates a partial reset's rows alone). The default
        indexes a tensor state."""
        return state[index]

    def predicates(self, agent: str, state: object) -> torch.Tensor:
        """(N, P) robustness of the agent's predicates at `state` (differentiable in the robot's part)."""
        raise NotImplementedError

    def predict(self, agent: str, state: object, action: torch.Tensor) -> object:
        """The state after `action` under the linear end-effector model (Eq. 15), for the shield."""
        raise NotImplementedError

    def observe(self, agent: str) -> torch.Tensor:
        """(N, obs_dim) the agent's world features (the FSPA one-hot is appended by the core)."""
        raise NotImplementedError

    # Optional: `linearize(agent, state, action) -> (values (N, P), jacobian (N, P, A))` at the state
    # predicted under `action`; without it the core differentiates `predicates ∘ predict` by autograd.
    #
    # Optional, for the shield's discrete part: `release_guard(agent, state, action) -> (rows, released,
    # kept, keep, lets_go) | None`: where `action` lets go of a held object, those rows (M,), the state
    # predicted there with the object at rest and with it kept in hand, the action that keeps it (M, A),
    # and (M,) which rows let go (all, except on the tensor route, where the rows are every environment).
    # The core keeps hold where letting go would break a barrier the kept state does not (`Core.step`).
    #
    # Optional, for starts in the middle of a task from a `tltl_bench.envs.stages.StageBank`:
    # `snapshot() -> dict[str, Tensor]` (the whole state, leading dimension N) and
    # `restore(mask, rows)` (set the environments in `mask`, in order, to those rows); and, for starts at
    # rest (`SpecCore.reset(at_rest=True)`), `at_rest(rows) -> rows`: those rows with every velocity zero.
