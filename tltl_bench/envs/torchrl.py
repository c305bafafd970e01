"""The native TorchRL front of a `SpecCore`: a batched `EnvBase` with ``batch_size=[N]``.

`make_torch_env("nav2d-v0", num_envs=N, **options)` builds one. The keys follow TorchRL's
`PettingZooWrapper` over a parallel env whose agents are not named ``name_<int>``: one group per agent,
with an agent dimension of size 1, so a policy written for the PettingZoo env wrapped by TorchRL runs
here unchanged. For every agent ``a`` (shapes with the leading N)::

    (a, "observation")    (N, 1, D) float32   world features, then the one-hot FSPA state
    (a, "action")         (N, 1, A) float32   in the world's action bounds
    (a, "reward")         (N, 1, 1) float32   the Eq. 11 reward (0 once the agent is done)
    (a, "done" | "terminated" | "truncated")  (N, 1, 1) bool, sticky until the environment resets
    (a, "mask")           (N, 1) bool         the agent still acts (PettingZoo's ``use_mask``)
    (a, "info", key)      (N, 1)              fspa_state (int64), cbf_min, shield_correction
                                              (float32), shield_intervened, shield_fallback,
                                              violated, accepted (bool)

and at the root ``"done"``, ``"terminated"``, ``"truncated"`` of shape (N, 1). ``cbf_min`` is the least
barrier value of the trap guard of q_t at the state reached (+inf where q_t has no trap edge): the step was
safe iff it is > 0.

**Episodes.** An agent's episode ends at acceptance or at the trap (terminated) or at the horizon
(truncated). With ``done_mode="all"`` (the default) the environment is done when every agent is; a done
agent then stands still (its action is replaced by zeros), gets reward 0 and ``mask`` False until the
reset. With ``done_mode="any"`` (PettingZooWrapper's default for parallel envs) the environment is done
as soon as one agent is, and the others are truncated. The root ``terminated`` is set when every agent
terminated, ``truncated`` when the environment is done otherwise.

**Partial resets** follow TorchRL's ``"_reset"`` convention: ``env.reset(td)`` with a root ``"_reset"``
mask of shape (N, 1) resets those environments only (`SpecCore.reset(mask=...)`); collectors do this for
done environments. **Seeding**: `set_seed` seeds the core's generator, which drives the world's resets and
the curriculum, so two environments with one seed produce the same episodes under the same actions.

**Curriculum** (paper, "Training": the FSPA state is randomised at reset): with probability
``curriculum`` each agent of each reset environment starts in an FSPA state drawn uniformly from those
it can start in (`SpecCore.start_states`: its non-trap, non-accepting states, or those of the core's
stage bank), otherwise in the state read from s_0. With a stage bank (the kitchen) the world is restored
to a snapshot consistent with the drawn state (`tltl_bench.envs.stages`); without one it is reset
through `BatchedWorld.consistent_reset`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tltl_bench.envs.core import AgentStepInfo, SpecCore

INFO_FLOAT = ("cbf_min", "shield_correction")
INFO_BOOL = ("shield_intervened", "shield_fallback", "violated", "accepted")
INFO_KEYS = ("fspa_state", *INFO_FLOAT, *INFO_BOOL)


class SpecTorchEnv(EnvBase):
    """A `SpecCore` (N environments, every agent with its spec, reward and shield) as a TorchRL env.

    Args:
        core: the batched core (for instance ``make("nav2d-v0", num_envs=N, batched=True)``).
        curriculum: probability, per agent and reset environment, of starting in a uniformly drawn
            non-trap, non-accepting FSPA state.
        done_mode: ``"all"`` (the environment ends when every agent is done) or ``"any"``.
        seed: seed of the core's generator (None keeps the core's).
    """

    def __init__(
        self,
        core: SpecCore,
        *,
        curriculum: float = 0.0,
        done_mode: str = "all",
        seed: int | None = None,
    ) -> None:
        if not 0.0 <= curriculum <= 1.0:
            raise ValueError(f"curriculum is a probability in [0, 1], got {curriculum}")
        if done_mode not in ("all", "any"):
            raise ValueError(f"done_mode must be 'all' or 'any', got {done_mode!r}")
        super().__init__(device="cpu", batch_size=torch.Size([core.num_envs]))
        self.core = core
        self.agents = tuple(core.agents)
        self.curriculum = float(curriculum)
        self.done_mode = done_mode
        n = core.num_envs
        self._starts: dict[str, torch.Tensor] | None = None  # filled on first use (a stage bank may be built)
        self._last_infos: dict[str, AgentStepInfo] | None = None
        self._done = {a: torch.zeros(n, dtype=torch.bool) for a in self.agents}
        self._terminated = {a: torch.zeros(n, dtype=torch.bool) for a in self.agents}
        self._truncated = {a: torch.zeros(n, dtype=torch.bool) for a in self.agents}
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # -- specs ---------------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        n = self.core.num_envs
        world = self.core.world
        flag = {"n": 2, "dtype": torch.bool}
        observation = Composite(shape=(n,))
        action = Composite(shape=(n,))
        reward = Composite(shape=(n,))
        done = Composite(
            {key: Categorical(**flag, shape=(n, 1)) for key in ("done", "terminated", "truncated")},
            shape=(n,),
        )
        for a in self.agents:
            q = self.core.runtimes[a].num_states
            d, k = self.core.obs_dim(a), world.action_dim[a]
            # the world's (and goal) features, then the one-hot part in [0, 1]
            feat_low, feat_high = self.core.feature_bounds(a)
            low, high = torch.cat([feat_low, torch.zeros(q)]), torch.cat([feat_high, torch.ones(q)])
            info = Composite(
                {
                    "fspa_state": Categorical(n=q, shape=(n, 1), dtype=torch.int64),
                    **{key: Unbounded(shape=(n, 1), dtype=torch.float32) for key in INFO_FLOAT},
                    **{key: Categorical(**flag, shape=(n, 1)) for key in INFO_BOOL},
                },
                shape=(n, 1),
            )
            observation[a] = Composite(
                {
                    "observation": Bounded(low.expand(n, 1, d), high.expand(n, 1, d), shape=(n, 1, d)),
                    "mask": Categorical(**flag, shape=(n, 1)),
                    "info": info,
                },
                shape=(n, 1),
            )
            action_low = torch.as_tensor(world.action_low[a], dtype=torch.float32).expand(n, 1, k)
            action_high = torch.as_tensor(world.action_high[a], dtype=torch.float32).expand(n, 1, k)
            action[a] = Composite({"action": Bounded(action_low, action_high, shape=(n, 1, k))}, shape=(n, 1))
            reward[a] = Composite({"reward": Unbounded(shape=(n, 1, 1))}, shape=(n, 1))
            done[a] = Composite(
                {key: Categorical(**flag, shape=(n, 1, 1)) for key in ("done", "terminated", "truncated")},
                shape=(n, 1),
            )
        self.observation_spec = observation
        self.action_spec = action
        self.reward_spec = reward
        self.done_spec = done
        self._obs_low = {a: observation[a, "observation"].space.low[0, 0] for a in self.agents}
        self._obs_high = {a: observation[a, "observation"].space.high[0, 0] for a in self.agents}

    # -- EnvBase -------------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self.core.seed(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.core.num_envs
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        mask = torch.ones(n, dtype=torch.bool) if reset is None else reset.reshape(n).to(torch.bool)
        if bool(mask.any()) or self._last_infos is None:
            obs, infos = self.core.reset(mask=mask, initial_states=self._curriculum_starts(mask))
            for a in self.agents:
                for flags in (self._done, self._terminated, self._truncated):
                    flags[a] = flags[a] & ~mask
        else:  # nothing to reset: report the current state
            obs, infos = {a: self.core.observe(a) for a in self.agents}, self._last_infos
        return self._output(obs, infos, rewards=None, root_done=self._root_done())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.core.num_envs
        actions = {}
        for a in self.agents:
            act = tensordict.get((a, "action")).reshape(n, -1)
            actions[a] = torch.where(self._done[a][:, None], torch.zeros_like(act), act)
        obs, rew, term, trunc, infos = self.core.step(actions)
        rewards = {}
        for a in self.agents:
            live = ~self._done[a]
            rewards[a] = torch.where(live, rew[a], torch.zeros_like(rew[a]))
            self._terminated[a] = self._terminated[a] | (live & term[a])
            self._truncated[a] = self._truncated[a] | (live & trunc[a] & ~term[a])
            self._done[a] = self._terminated[a] | self._truncated[a]
        root_done = self._root_done()
        if self.done_mode == "any":  # the others are cut short
            for a in self.agents:
                self._truncated[a] = self._truncated[a] | (root_done & ~self._done[a])
                self._done[a] = self._terminated[a] | self._truncated[a]
        return self._output(obs, infos, rewards=rewards, root_done=root_done)

    # -- helpers -------------------------------------------------------------------------------------
    def _root_done(self) -> torch.Tensor:
        stacked = torch.stack([self._done[a] for a in self.agents])
        return stacked.all(dim=0) if self.done_mode == "all" else stacked.any(dim=0)

    def _curriculum_starts(self, mask: torch.Tensor) -> dict[str, torch.Tensor] | None:
        if self.curriculum <= 0.0:
            return None
        n, gen = self.core.num_envs, self.core.generator
        if self._starts is None:
            self._starts = {a: torch.tensor(self.core.start_states(a), dtype=torch.long) for a in self.agents}
        starts = {}
        for a in self.agents:
            choices = self._starts[a]
            q_reset = torch.full((n,), -1, dtype=torch.long)  # −1: the state read from s_0
            if len(choices) == 0:
                starts[a] = q_reset
                continue
            pick = choices[torch.randint(len(choices), (n,), generator=gen)]
            draw = torch.rand(n, generator=gen) < self.curriculum
            starts[a] = torch.where(draw & mask, pick, q_reset)
        return starts

    def _output(
        self,
        observations: dict[str, torch.Tensor],
        infos: dict[str, AgentStepInfo],
        rewards: dict[str, torch.Tensor] | None,
        root_done: torch.Tensor,
    ) -> TensorDict:
        n = self.core.num_envs
        self._last_infos = infos
        out = {}
        all_terminated = torch.stack([self._terminated[a] for a in self.agents]).all(dim=0)
        for a in self.agents:
            obs = observations[a].clamp(self._obs_low[a], self._obs_high[a])
            info = infos[a]
            group = {
                "observation": obs[:, None],
                "mask": ~self._done[a][:, None],
                "info": TensorDict(
                    {
                        "fspa_state": info.fspa_state[:, None].to(torch.int64),
                        "cbf_min": info.cbf_min[:, None].to(torch.float32),
                        "shield_correction": info.shield_correction[:, None].to(torch.float32),
                        **{key: getattr(info, key)[:, None].to(torch.bool) for key in INFO_BOOL},
                    },
                    batch_size=[n, 1],
                ),
                "done": self._done[a][:, None, None].clone(),
                "terminated": self._terminated[a][:, None, None].clone(),
                "truncated": self._truncated[a][:, None, None].clone(),
            }
            if rewards is not None:
                group["reward"] = rewards[a][:, None, None].to(torch.float32)
            out[a] = TensorDict(group, batch_size=[n, 1])
        terminated = root_done & all_terminated
        out["done"] = root_done[:, None].clone()
        out["terminated"] = terminated[:, None]
        out["truncated"] = (root_done & ~terminated)[:, None]
        return TensorDict(out, batch_size=[n])


def make_torch_env(
    env_id: str,
    num_envs: int = 1,
    *,
    curriculum: float = 0.0,
    done_mode: str = "all",
    seed: int | None = None,
    **options,
) -> EnvBase:
    """Make a registered environment as a batched TorchRL env.

    Args:
        env_id: a registered id (``"nav2d-v0"``).
        num_envs: N, the batch size.
        curriculum: see `SpecTorchEnv`.
        done_mode: see `SpecTorchEnv`.
        seed: seed of the environment's generator.
        **options: the environment's own options (``shield``, ``knowledge``, ``horizon``, ...).

    Returns:
        a `SpecTorchEnv` over the environment's batched core; an environment whose factory already
        returns a TorchRL env (a native backend) is returned as it is.
    """
    from tltl_bench.envs.registry import make

    made = make(env_id, num_envs=num_envs, **options)
    if isinstance(made, EnvBase):
        if curriculum:
            raise ValueError(f"{env_id} is a TorchRL env of its own; set its curriculum in its options")
        if seed is not None:
            made.set_seed(seed)
        return made
    core = getattr(made, "core", made)  # the PettingZoo front (N = 1) holds a core too
    if not isinstance(core, SpecCore):
        raise TypeError(f"{env_id} made a {type(made).__name__}, which holds no SpecCore")
    return SpecTorchEnv(core, curriculum=curriculum, done_mode=done_mode, seed=seed)
