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
                                              violated, accepted (bool), task_start (bool),
                                              progress (float32)

and at the root ``"done"``, ``"terminated"``, ``"truncated"`` of shape (N, 1). ``cbf_min`` is the least
barrier value of the trap guard of q_t at the state reached (+inf where q_t has no trap edge): the step was
safe iff it is > 0. ``task_start`` says the agent's episode began at the task's start (the state read from
s_0, not a curriculum draw); ``progress`` is then how far it has got: the fewest edges from the initial FSPA
state to acceptance less those from the deepest state reached so far, over the former (1 at acceptance;
the agent's own automaton, with its knowledge base and any tightening), and 0 for a curriculum start.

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
``curriculum`` each agent of each reset environment starts in an FSPA state drawn from those it can
start in (`SpecCore.start_states`: its non-trap, non-accepting states, or those of the core's stage
bank), otherwise in the state read from s_0. The draw is uniform (``curriculum_mix="uniform"``, the
paper's) or, with ``"adaptive"``, half uniform and half in proportion to how often recent episodes
failed to leave each state (`AdaptiveStarts`): the stages the policy has not learnt yet get the
experience. With a stage bank (the kitchen) the world is restored
to a snapshot consistent with the drawn state (`tltl_bench.envs.stages`); without one it is reset
through `BatchedWorld.consistent_reset`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tltl_bench.envs.core import AgentStepInfo, SpecCore, on_device

INFO_FLOAT = ("cbf_min", "shield_correction")
INFO_BOOL = ("shield_intervened", "shield_fallback", "violated", "accepted")
INFO_EPISODE = ("task_start", "progress")  # of the episode so far, kept by this front
INFO_KEYS = ("fspa_state", *INFO_FLOAT, *INFO_BOOL, *INFO_EPISODE)


CURRICULUM_MIXES = ("uniform", "adaptive")


class AdaptiveStarts:
    """Per agent, how often recent episodes left the FSPA state they started in, and start draws that
    favour the states left least often.

    An episode *leaves* its start state q when the automaton moves to another non-trap state; it fails
    to when it ends first (trap, acceptance is impossible without leaving, or the horizon). Outcomes
    are counted per start state with exponential forgetting (``decay`` per step), so the mix follows
    the policy as it learns. The draw over the K states an agent can start in is

        p(q) = ½ · 1/K + ½ · f(q) / Σ f,     f(q) = 1 − (leaves(q) + 1) / (episodes(q) + 2),

    uniform where Σ f = 0. States with no clause the agent acts on (``Cooked`` alone: leaving is not
    the agent's to do) get f = 0, so only their uniform half; a state whose way out also needs the
    environment (Baxter's wait for the hot dog and the customer) cannot be told from one the agent
    fails at, and is drawn more while it is not left. The counts belong to the environment, not its
    seed: `set_seed` does not reset them (`clear` does).
    """

    def __init__(self, core: SpecCore, starts: dict[str, torch.Tensor], decay: float = 0.998) -> None:
        self.core, self.starts, self.decay = core, starts, float(decay)
        self.leaves = {a: torch.zeros(len(s), dtype=torch.float64) for a, s in starts.items()}
        self.episodes = {a: torch.zeros(len(s), dtype=torch.float64) for a, s in starts.items()}
        n = core.num_envs
        self._start = {a: torch.full((n,), -1, dtype=torch.long) for a in starts}  # −1: not counted
        self._slot = {}  # per agent, (Q,) the position of each FSPA state in its start list, −1 if none
        self._active = {}  # per agent, (K,) the start states that do not wait on the environment
        for a, s in starts.items():
            slot = torch.full((core.runtimes[a].num_states,), -1, dtype=torch.long)
            slot[s] = torch.arange(len(s))
            waits = core.runtimes[a].compiled.waits[s]
            self._slot[a] = slot
            self._active[a] = ~waits

    def probabilities(self, agent: str) -> torch.Tensor:
        """(K,) the draw over the agent's start states."""
        k = len(self.starts[agent])
        rate = (self.leaves[agent] + 1) / (self.episodes[agent] + 2)
        f = torch.where(self._active[agent], 1 - rate, torch.zeros_like(rate))
        uniform = torch.full((k,), 1.0 / k, dtype=torch.float64)
        total = float(f.sum())
        return uniform if total <= 0 else 0.5 * uniform + 0.5 * f / total

    def began(self, mask: torch.Tensor) -> None:
        """Episodes began in `mask` (after the reset): remember their start states."""
        for a in self.starts:
            self._start[a] = torch.where(mask, self._slot[a][self.core.q[a]], self._start[a])

    def stepped(self, done: dict[str, torch.Tensor]) -> None:
        """One step happened; `done` is each agent's episode-over flag after it."""
        for a, start in self._start.items():
            self.leaves[a] *= self.decay
            self.episodes[a] *= self.decay
            counted = start >= 0
            if not bool(counted.any()):
                continue
            q = self.core.q[a]
            left = counted & (self._slot[a][q] != start) & ~self.core.runtimes[a].compiled.is_trap[q]
            ended = counted & (left | done[a])
            if bool(ended.any()):
                k = len(self.starts[a])
                idx = start[ended]
                self.episodes[a] += torch.bincount(idx, minlength=k).to(torch.float64)
                self.leaves[a] += torch.bincount(start[left], minlength=k).to(torch.float64)
                self._start[a] = torch.where(ended, torch.full_like(start, -1), start)

    def clear(self) -> None:
        """Forget every outcome (episodes in progress are not counted either)."""
        for a in self.starts:
            self.leaves[a].zero_()
            self.episodes[a].zero_()
            self._start[a].fill_(-1)

    def state_dict(self) -> dict:
        return {
            "starts": {a: s.clone() for a, s in self.starts.items()},
            "leaves": {a: v.clone() for a, v in self.leaves.items()},
            "episodes": {a: v.clone() for a, v in self.episodes.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore the counts of `state_dict`; the episodes in progress (of this process) are not
        counted. Raises ValueError where the start states differ (another task, a rebuilt bank)."""
        starts = state["starts"]
        if set(starts) != set(self.starts) or any(
            not torch.equal(starts[a], s) for a, s in self.starts.items()
        ):
            raise ValueError(f"the curriculum's start states differ: saved {starts}, here {self.starts}")
        self.leaves = {a: v.clone() for a, v in state["leaves"].items()}
        self.episodes = {a: v.clone() for a, v in state["episodes"].items()}
        for a in self.starts:
            self._start[a].fill_(-1)


class SpecTorchEnv(EnvBase):
    """A `SpecCore` (N environments, every agent with its spec, reward and shield) as a TorchRL env.

    Args:
        core: the batched core (for instance ``make("nav2d-v0", num_envs=N)``).
        curriculum: probability, per agent and reset environment, of starting in a drawn non-trap,
            non-accepting FSPA state.
        curriculum_mix: how that state is drawn: ``"uniform"`` or ``"adaptive"`` (`AdaptiveStarts`).
        done_mode: ``"all"`` (the environment ends when every agent is done) or ``"any"``.
        seed: seed of the core's generator (None keeps the core's).
    """

    def __init__(
        self,
        core: SpecCore,
        *,
        curriculum: float = 0.0,
        curriculum_mix: str = "uniform",
        done_mode: str = "all",
        seed: int | None = None,
    ) -> None:
        if not 0.0 <= curriculum <= 1.0:
            raise ValueError(f"curriculum is a probability in [0, 1], got {curriculum}")
        if curriculum_mix not in CURRICULUM_MIXES:
            raise ValueError(f"curriculum_mix must be one of {CURRICULUM_MIXES}, got {curriculum_mix!r}")
        if done_mode not in ("all", "any"):
            raise ValueError(f"done_mode must be 'all' or 'any', got {done_mode!r}")
        super().__init__(device=core.device, batch_size=torch.Size([core.num_envs]))
        with on_device(core.device):  # its own tensors live where the core's do
            self._set_up(core, curriculum, curriculum_mix, done_mode, seed)

    def _set_up(self, core: SpecCore, curriculum, curriculum_mix, done_mode, seed) -> None:
        self.core = core
        self.agents = tuple(core.agents)
        self.curriculum = float(curriculum)
        self.curriculum_mix = curriculum_mix
        self.adaptive: AdaptiveStarts | None = None  # made with the start lists, on first use
        self.done_mode = done_mode
        n = core.num_envs
        self._starts: dict[str, torch.Tensor] | None = None  # filled on first use (a stage bank may be built)
        self._last_infos: dict[str, AgentStepInfo] | None = None
        self._done = {a: torch.zeros(n, dtype=torch.bool) for a in self.agents}
        self._terminated = {a: torch.zeros(n, dtype=torch.bool) for a in self.agents}
        self._truncated = {a: torch.zeros(n, dtype=torch.bool) for a in self.agents}
        # task-start progress: per agent the fewest edges to acceptance of each FSPA state, of the
        # initial state, and per environment the least reached this episode and whether it began at the start
        self._dist = {a: core.runtimes[a].compiled.steps_to_acceptance() for a in self.agents}
        self._d0 = {a: float(self._dist[a][core.runtimes[a].compiled.initial(1)][0]) for a in self.agents}
        self._deepest = {a: torch.zeros(n) for a in self.agents}
        self._task_start = {a: torch.ones(n, dtype=torch.bool) for a in self.agents}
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
                    "task_start": Categorical(**flag, shape=(n, 1)),
                    "progress": Unbounded(shape=(n, 1), dtype=torch.float32),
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
        with on_device(self.core.device):
            return self._reset_here(tensordict)

    def _reset_here(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        n = self.core.num_envs
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        mask = torch.ones(n, dtype=torch.bool) if reset is None else reset.reshape(n).to(torch.bool)
        if bool(mask.any()) or self._last_infos is None:
            starts = self._curriculum_starts(mask)
            obs, infos = self.core.reset(mask=mask, initial_states=starts)
            for a in self.agents:
                for flags in (self._done, self._terminated, self._truncated):
                    flags[a] = flags[a] & ~mask
                from_start = mask if starts is None else mask & (starts[a] < 0)
                self._task_start[a] = torch.where(mask, from_start, self._task_start[a])
                self._deepest[a] = torch.where(mask, self._dist[a][self.core.q[a]], self._deepest[a])
            if self.adaptive is not None:
                self.adaptive.began(mask)
        else:  # nothing to reset: report the current state
            obs, infos = {a: self.core.observe(a) for a in self.agents}, self._last_infos
        return self._output(obs, infos, rewards=None, root_done=self._root_done())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        with on_device(self.core.device):
            return self._step_here(tensordict)

    def _step_here(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.core.num_envs
        actions = {}
        for a in self.agents:
            act = tensordict.get((a, "action")).reshape(n, -1)
            actions[a] = torch.where(self._done[a][:, None], torch.zeros_like(act), act)
        obs, rew, term, trunc, infos = self.core.step(actions)
        rewards = {}
        for a in self.agents:
            self._deepest[a] = torch.minimum(self._deepest[a], self._dist[a][self.core.q[a]])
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
        if self.adaptive is not None:
            self.adaptive.stepped(self._done)
        return self._output(obs, infos, rewards=rewards, root_done=root_done)

    # -- the curriculum's state (for checkpoints) ------------------------------------------------------
    _pending_curriculum: dict | None = None

    def curriculum_state(self) -> dict | None:
        """The adaptive curriculum's counts (None with a uniform mix or before the first reset)."""
        return self.adaptive.state_dict() if self.adaptive is not None else self._pending_curriculum

    def clear_curriculum(self) -> None:
        """Forget the adaptive curriculum's outcomes so far (a no-op with a uniform mix)."""
        if self.adaptive is not None:
            self.adaptive.clear()
        self._pending_curriculum = None

    def load_curriculum_state(self, state: dict | None) -> None:
        """Restore `curriculum_state` (applied at the first reset if the start lists are not made yet)."""
        if state is None:
            return
        if self.adaptive is not None:
            self.adaptive.load_state_dict(state)
        else:
            self._pending_curriculum = state

    # -- helpers -------------------------------------------------------------------------------------
    def _progress(self, agent: str) -> torch.Tensor:
        """(N,) float32 the task-start progress of each environment's episode so far (0 for a curriculum
        start; see the module docstring)."""
        d0 = self._d0[agent]
        if not 0 < d0 < float("inf"):
            return torch.zeros(self.core.num_envs)
        gained = ((d0 - self._deepest[agent]) / d0).clamp(0.0, 1.0)
        return torch.where(self._task_start[agent], gained, torch.zeros_like(gained)).to(torch.float32)

    def _root_done(self) -> torch.Tensor:
        stacked = torch.stack([self._done[a] for a in self.agents])
        return stacked.all(dim=0) if self.done_mode == "all" else stacked.any(dim=0)

    def _curriculum_starts(self, mask: torch.Tensor) -> dict[str, torch.Tensor] | None:
        if self.curriculum <= 0.0:
            return None
        n, gen = self.core.num_envs, self.core.generator
        if self._starts is None:
            self._starts = {a: torch.tensor(self.core.start_states(a), dtype=torch.long) for a in self.agents}
            if self.curriculum_mix == "adaptive":
                self.adaptive = AdaptiveStarts(self.core, {a: s for a, s in self._starts.items() if len(s)})
                if self._pending_curriculum is not None:
                    self.adaptive.load_state_dict(self._pending_curriculum)
                    self._pending_curriculum = None
        starts = {}
        for a in self.agents:
            choices = self._starts[a]
            q_reset = torch.full((n,), -1, dtype=torch.long)  # −1: the state read from s_0
            if len(choices) == 0:
                starts[a] = q_reset
                continue
            if self.adaptive is not None:
                p = self.adaptive.probabilities(a)
                pick = choices[torch.multinomial(p, n, replacement=True, generator=gen)]
            else:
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
                        "task_start": self._task_start[a][:, None].clone(),
                        "progress": self._progress(a)[:, None],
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
    curriculum_mix: str = "uniform",
    done_mode: str = "all",
    seed: int | None = None,
    **options,
) -> EnvBase:
    """Make a registered environment as a batched TorchRL env.

    Args:
        env_id: a registered id (``"nav2d-v0"``).
        num_envs: N, the batch size.
        curriculum, curriculum_mix: see `SpecTorchEnv`.
        done_mode: see `SpecTorchEnv`.
        seed: seed of the environment's generator.
        **options: the environment's own options (``shield``, ``knowledge``, ``horizon``, ...), and
            ``device`` (`tltl_bench.envs.registry.make`: the env's device is its core's).

    Returns:
        a `SpecTorchEnv` over the environment's batched core.
    """
    from tltl_bench.envs.registry import make

    core = make(env_id, num_envs=num_envs, **options)
    return SpecTorchEnv(
        core, curriculum=curriculum, curriculum_mix=curriculum_mix, done_mode=done_mode, seed=seed
    )
