"""Behaviour cloning from scripted-expert demonstrations (paper: the BC baseline).

The demonstrations come from `tltl_bench.algos.demos` (the format is documented there).

**BC.** Per agent, the policy of PPO (`tltl_bench.algos.ppo.make_actor`: an MLP for the location, a
learned state-independent scale, a `TanhNormal` in the action bounds) is fitted by maximum likelihood
of the expert's actions, with TorchRL's `BCLoss` (its negative log-likelihood path: −log π(a_E | s)).
Expert actions are pulled ``1e-4`` inside the bounds (a TanhNormal gives the bounds themselves zero
density). Observations are clipped to the environment's bounds and normalised like PPO's, with a fixed
`ObservationNorm`-style ``(loc, scale)`` fitted on the demonstrations' world features (the one-hot FSPA
part is left as it is); the deterministic policy is tanh of the location (`TrainResult.act`).

The budget ``frames`` counts expert transitions drawn for gradient steps: ``frames / minibatch``
gradient steps in all, in iterations of ``steps_per_iteration``. After each iteration ``on_iteration``
gets the mean ``loss_bc`` and, with ``eval_envs`` > 0, the ``return`` and ``success`` (acceptance) of the
deterministic policy over ``eval_envs`` episodes of the training environment (as PPO reports them).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import BCLoss

from tltl_bench.algos.checkpoint import open_checkpoint, run_key, save_atomic
from tltl_bench.algos.demos import DemoSet, demos_for_run
from tltl_bench.algos.ppo import TrainResult, make_actor
from tltl_bench.envs.torchrl import make_torch_env

CHECKPOINT_VERSION = 1
ACTION_EPS = 1e-4
"""Expert actions are pulled this far inside the action bounds (a TanhNormal gives the bounds zero density)."""


# -- BC --------------------------------------------------------------------------------------------------
@dataclass
class BCConfig:
    """Behaviour-cloning hyperparameters.

    Attributes:
        frames: training budget, in expert transitions drawn for gradient steps (``frames / minibatch``
            gradient steps per agent).
        demos: successful expert episodes per agent (paper: 200).
        demo_noise: standard deviation of the noise on the expert's actions while recording.
        demo_backend: the backend the demonstrations are recorded on ("" : the training env's, else the
            expert's default, the path backend for the kitchen).
        hidden: hidden ReLU layers of the policy (PPO's).
        minibatch: transitions per gradient step.
        lr: Adam's learning rate.
        init_log_std: the policy's initial log standard deviation (before tanh).
        max_grad_norm: gradient-norm clip per agent.
        steps_per_iteration: gradient steps between two reports / checkpoints.
        eval_envs: episodes of the deterministic policy after every iteration, for the curves (0: none).
        checkpoint_every: iterations between checkpoints.
    """

    frames: int
    demos: int = 200
    demo_noise: float = 0.0
    demo_backend: str = ""
    hidden: tuple[int, ...] = (400, 300, 200, 100)
    minibatch: int = 256
    lr: float = 1e-3
    init_log_std: float = 0.0
    max_grad_norm: float = 1.0
    steps_per_iteration: int = 100
    eval_envs: int = 16
    checkpoint_every: int = 1

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if self.frames <= 0 or self.demos <= 0:
            raise ValueError("frames and demos must be positive")
        if self.minibatch < 1 or self.steps_per_iteration < 1 or self.checkpoint_every < 1:
            raise ValueError("minibatch, steps_per_iteration and checkpoint_every must be at least 1")
        if self.eval_envs < 0 or self.demo_noise < 0:
            raise ValueError("eval_envs and demo_noise must be >= 0")

    @property
    def steps(self) -> int:
        """Gradient steps per agent."""
        return max(1, self.frames // self.minibatch)

    @property
    def iterations(self) -> int:
        return -(-self.steps // self.steps_per_iteration)


def flat_actor(actor: ProbabilisticActor, agent: str) -> ProbabilisticActor:
    """The same policy (shared parameters) on the flat keys ``observation`` → ``loc, scale`` → ``action``,
    as `BCLoss` reads a distribution's parameters only at top-level ``loc``/``scale`` keys."""
    net = actor.module[0].module
    dist = actor.module[1]
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        out_keys=["action"],
        distribution_class=TanhNormal,
        distribution_kwargs=dict(dist.distribution_kwargs),
    )


def norm_from_demos(demos: TensorDict, world_dim: int, low: torch.Tensor, high: torch.Tensor):
    """``(loc, scale)`` of the world features of the (clipped) demonstration observations; the one-hot
    FSPA part keeps 0 and 1 (as `tltl_bench.algos.ppo.fit_obs_norm` does on random rollouts)."""
    obs = demos.get("observation").clamp(low, high)
    loc = torch.zeros(obs.shape[-1])
    scale = torch.ones(obs.shape[-1])
    if len(obs) > 1:
        loc[:world_dim] = obs[:, :world_dim].mean(dim=0)
        std = obs[:, :world_dim].std(dim=0)
        scale[:world_dim] = torch.where(std > 1e-6, std, torch.ones_like(std))
    return loc, scale


def rollout_metrics(act: Callable, env_id: str, env_options: Mapping, episodes: int, seed: int) -> dict:
    """Per agent, the mean return and the acceptance rate of `act` over `episodes` episodes."""
    from tltl_bench.envs import make

    core = make(env_id, num_envs=episodes, **dict(env_options))
    obs, _ = core.reset(seed=seed)
    agents = core.agents
    ret = {a: torch.zeros(episodes) for a in agents}
    done = {a: torch.zeros(episodes, dtype=torch.bool) for a in agents}
    accepted = {a: torch.zeros(episodes, dtype=torch.bool) for a in agents}
    try:
        for _ in range(core.horizon):
            with torch.no_grad():
                acts = {a: torch.where(done[a][:, None], 0.0, act(a, obs[a])) for a in agents}
            obs, rew, term, trunc, info = core.step(acts)
            for a in agents:
                live = ~done[a]
                ret[a] += torch.where(live, rew[a], 0.0)
                accepted[a] |= live & info[a].accepted & term[a]
                done[a] |= term[a] | trunc[a]
            if all(bool(d.all()) for d in done.values()):
                break
    finally:
        close = getattr(core.world, "close", None)
        if close is not None:
            close()
    return {a: {"return": float(ret[a].mean()), "success": float(accepted[a].float().mean()),
                "episodes": episodes} for a in agents}  # fmt: skip


def train_bc(
    env_id: str,
    env_options: Mapping[str, object],
    config: BCConfig,
    seed: int,
    *,
    checkpoint_path: str | os.PathLike | None = None,
    on_iteration: Callable[[dict], None] | None = None,
    demos: DemoSet | None = None,
) -> TrainResult:
    """Behaviour cloning of one policy per agent (the interface of `tltl_bench.algos.ppo.train_ppo`).

    Args:
        env_id, env_options: the environment the policy acts in (``shield``, ``knowledge``, ...).
        config: the hyperparameters and budget.
        seed: seeds the networks, the minibatches and the demonstrations (``record_demos(seed=seed)``).
        checkpoint_path: where to checkpoint; an existing checkpoint of the same run is resumed. The
            demonstrations are cached in ``demos/`` beside it.
        on_iteration: called after every iteration with ``iteration``, ``frames`` (expert transitions
            drawn so far), ``wall_time``, ``fps`` and per agent ``loss_bc``, ``demo_transitions`` and,
            with ``eval_envs`` > 0, ``return``, ``success`` and ``episodes`` of the deterministic policy.
        demos: use these demonstrations instead of recording (or reading the cache).

    Returns:
        the trained policies (`TrainResult`: ``act(agent, obs)`` is the deterministic policy).
    """
    torch.manual_seed(seed)
    options = dict(env_options)
    key = run_key(env_id, options, config, seed)
    path, saved = open_checkpoint(checkpoint_path, key, CHECKPOINT_VERSION)
    if demos is None:
        demos = demos_for_run(env_id, options, config.demos, config.demo_noise, config.demo_backend, seed,
                              path)  # fmt: skip
    env = make_torch_env(env_id, num_envs=1, **options)
    agents = env.agents
    bounds = {a: (env.observation_spec[a, "observation"].space.low[0, 0],
                  env.observation_spec[a, "observation"].space.high[0, 0]) for a in agents}  # fmt: skip
    actors = {a: make_actor(env, a, config) for a in agents}
    losses = {}
    for a in agents:
        losses[a] = BCLoss(flat_actor(actors[a], a))
    optims = {a: torch.optim.Adam(actors[a].parameters(), lr=config.lr) for a in agents}
    spec = {a: env.full_action_spec[a, "action"].space for a in agents}
    act_low = {a: spec[a].low[0, 0] + ACTION_EPS for a in agents}
    act_high = {a: spec[a].high[0, 0] - ACTION_EPS for a in agents}
    for a in agents:
        if demos.data[a].shape[0] == 0:
            raise ValueError(f"no demonstrations of {a} (the expert succeeded in none of its episodes)")
    if saved is None:
        norm = {a: norm_from_demos(demos.data[a], env.core.feature_dim(a), *bounds[a]) for a in agents}
        frames, iteration, wall, history = 0, 0, 0.0, []
    else:
        norm = {a: tuple(saved["obs_norm"][a]) for a in agents}
        for a in agents:
            actors[a].load_state_dict(saved["actors"][a])
            optims[a].load_state_dict(saved["optimizers"][a])
        torch.set_rng_state(saved["rng"])
        frames, iteration, wall, history = (
            saved["frames"],
            saved["iteration"],
            saved["wall_time"],
            saved["history"],
        )
    # the training set, once: clipped and normalised observations, actions inside the bounds
    train = {}
    for a in agents:
        loc, scale = norm[a]
        d = demos.data[a]
        train[a] = TensorDict({
            "observation": (d.get("observation").clamp(*bounds[a]) - loc) / scale,
            "action": d.get("action").clamp(act_low[a], act_high[a]),
        }, batch_size=d.shape)  # fmt: skip

    def result() -> TrainResult:
        return TrainResult(
            dict(actors), norm, history, frames, wall, config, env_id, options, seed, agents, bounds
        )

    total = config.steps * config.minibatch
    start = time.perf_counter() - wall
    while frames < total:
        mark = time.perf_counter()
        steps = min(config.steps_per_iteration, (total - frames) // config.minibatch)
        metrics = {}
        for a in agents:
            values = []
            params = list(actors[a].parameters())
            for _ in range(steps):
                idx = torch.randint(len(train[a]), (config.minibatch,))
                loss = losses[a](train[a][idx])["loss_bc"]
                optims[a].zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
                optims[a].step()
                values.append(float(loss.detach()))
            metrics[a] = {"loss_bc": sum(values) / len(values), "demo_transitions": len(train[a])}
        frames += steps * config.minibatch
        iteration += 1
        if config.eval_envs:
            rollout = rollout_metrics(
                result().act, env_id, options, config.eval_envs, seed=20_000 + iteration
            )
            for a in agents:
                metrics[a].update(rollout[a])
        now = time.perf_counter()
        wall = now - start
        record = {"iteration": iteration, "frames": frames, "wall_time": wall,
                  "fps": steps * config.minibatch / (now - mark), "agents": metrics}  # fmt: skip
        history.append(record)
        finished = frames >= total
        if path is not None and (finished or iteration % config.checkpoint_every == 0):
            save_atomic(path, {
                "version": CHECKPOINT_VERSION, "key": key, "frames": frames, "iteration": iteration,
                "wall_time": wall, "history": history,
                "actors": {a: actors[a].state_dict() for a in agents},
                "optimizers": {a: optims[a].state_dict() for a in agents},
                "obs_norm": {a: norm[a] for a in agents}, "rng": torch.get_rng_state(),
            })  # fmt: skip
        if on_iteration is not None:
            on_iteration(record)
    return result()


__all__ = ["BCConfig", "train_bc"]
