"""PPO on the FSPA-augmented MDP, built from TorchRL pieces (paper, "Training").

Every agent has its own policy and value network over (s, one-hot q): the observation already ends with
the one-hot FSPA state. The agents learn independently (one `ClipPPOLoss` and one Adam per agent) from
one shared `Collector` over the batched environment (`tltl_bench.envs.torchrl`). One iteration:

1. the collector gathers ``frames_per_batch`` steps of every agent with the stochastic policies;
2. per agent, `GAE` gives advantages and value targets, bootstrapping through truncations only;
3. per agent, ``epochs`` passes of `ClipPPOLoss` over shuffled minibatches of the steps the agent acted
   in (after an agent's episode ends it stands still until its environment resets: those steps are left
   out);
4. the metrics of the batch go to ``on_iteration``, and a checkpoint is written (atomically).

Policies are `ProbabilisticActor` modules with a `TanhNormal` (bounded to the action range) whose scale
is a learned, state-independent parameter; the deterministic action is tanh of the Normal's location.
Observations are normalised by a fixed `ObservationNorm` per agent, fitted on the world features of
random rollouts before training (the one-hot part is left as it is); its statistics are part of the
checkpoint and of the trained policy.

The reward is the environment's (the paper's Eq. 11, and at an unshielded violation the most negative
barrier value). ``progress_bonus`` > 0 adds a training-only term per FSPA edge gained towards acceptance
(`progress_shaping` says why nav2d needs it); the metrics always report the environment's reward.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, ObservationNorm, TransformedEnv, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from tltl_bench.algos.checkpoint import open_checkpoint, run_key, save_atomic
from tltl_bench.envs.core import on_device
from tltl_bench.envs.registry import checked_device
from tltl_bench.envs.torchrl import CURRICULUM_MIXES, SpecTorchEnv, make_torch_env

CHECKPOINT_VERSION = 1
UPDATE_KEYS = ("observation", "action", "action_log_prob", "advantage", "value_target", "state_value")
LOSS_TERMS = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction")


@dataclass
class PPOConfig:
    """PPO hyperparameters (paper defaults where the paper gives them).

    Attributes:
        frames: training budget, in environment steps (one step of N environments is N frames).
        num_envs: N, environments stepped at once.
        frames_per_batch: steps per iteration (0: 128 steps of every environment).
        hidden: hidden ReLU layers of the policy and the value networks.
        epochs: passes over each batch.
        minibatch: minibatch size.
        lr: Adam's learning rate.
        gamma, lmbda: discount and GAE λ.
        clip: PPO's ratio clip ε.
        entropy_coef: weight of the entropy bonus.
        critic_coef: weight of the value loss.
        max_grad_norm: gradient-norm clip per agent.
        init_log_std: the policy's initial log standard deviation (before tanh).
        curriculum: probability of starting an agent in a random non-trap, non-accepting FSPA state.
        curriculum_mix: how that state is drawn: ``"uniform"`` (the paper's) or ``"adaptive"`` (half of
            the draws favour the states recent episodes failed to leave; `tltl_bench.envs.torchrl`).
        progress_bonus: B ≥ 0, a training-only reward term B·(d(q_t) − d(q_{t+1})) where d is the number
            of FSPA edges to acceptance (0: the paper's Eq. 11 reward alone; see `progress_shaping`).
        norm_steps: steps of random rollouts that fit the observation normalisation.
        checkpoint_every: iterations between checkpoints.
        device: where the environments, the networks and the updates run (``"cpu"``, ``"cuda"``):
            the environments take the tensor route there (`tltl_bench.util.compiled.route`).
    """

    frames: int
    num_envs: int = 64
    frames_per_batch: int = 0
    hidden: tuple[int, ...] = (400, 300, 200, 100)
    epochs: int = 5
    minibatch: int = 128
    lr: float = 3e-4
    gamma: float = 0.99
    lmbda: float = 0.95
    clip: float = 0.2
    entropy_coef: float = 0.01
    critic_coef: float = 0.5
    max_grad_norm: float = 1.0
    init_log_std: float = 0.0
    curriculum: float = 0.5
    curriculum_mix: str = "uniform"
    progress_bonus: float = 0.0
    norm_steps: int = 50
    checkpoint_every: int = 1
    device: str = "cpu"

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        try:  # whether this machine has it is asked when training starts (`train_ppo`)
            self.device = str(torch.device(self.device))
        except (RuntimeError, TypeError):
            raise ValueError(
                f"device must be a torch device such as 'cpu' or 'cuda', got {self.device!r}"
            ) from None
        if not self.frames_per_batch:
            self.frames_per_batch = 128 * self.num_envs
        if self.frames <= 0 or self.num_envs <= 0:
            raise ValueError("frames and num_envs must be positive")
        if self.frames_per_batch % self.num_envs:
            raise ValueError(
                f"frames_per_batch ({self.frames_per_batch}) must be a multiple of num_envs ({self.num_envs})"
            )
        if not 0.0 <= self.curriculum <= 1.0:
            raise ValueError(f"curriculum is a probability in [0, 1], got {self.curriculum}")
        if self.curriculum_mix not in CURRICULUM_MIXES:
            raise ValueError(f"curriculum_mix must be one of {CURRICULUM_MIXES}, got {self.curriculum_mix!r}")
        if self.progress_bonus < 0:
            raise ValueError(f"progress_bonus must be >= 0, got {self.progress_bonus}")
        if self.epochs < 1 or self.minibatch < 1 or self.checkpoint_every < 1:
            raise ValueError("epochs, minibatch and checkpoint_every must be at least 1")

    @property
    def iterations(self) -> int:
        """Iterations needed to reach `frames` (the last batch is whole, so slightly more may be run)."""
        return -(-self.frames // self.frames_per_batch)


@dataclass
class TrainResult:
    """The outcome of `train_ppo`.

    Attributes:
        policies: per agent, the stochastic `ProbabilisticActor` (reads the *normalised* observation).
        obs_norm: per agent, the fitted ``(loc, scale)`` of the observation normalisation.
        obs_bounds: per agent, the ``(low, high)`` the environment clips observations to.
        history: the metrics of every iteration (the dicts given to ``on_iteration``).
        frames: frames trained on.
        wall_time: training time in seconds (summed over resumed runs).
        config, env_id, env_options, seed: what was trained.
    """

    policies: dict[str, ProbabilisticActor]
    obs_norm: dict[str, tuple[torch.Tensor, torch.Tensor]]
    history: list[dict]
    frames: int
    wall_time: float
    config: PPOConfig
    env_id: str
    env_options: dict
    seed: int
    agents: tuple[str, ...] = ()
    obs_bounds: dict[str, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)

    @torch.no_grad()
    def act(self, agent: str, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action (tanh of the Normal's mean, in the action bounds) for raw observations.

        Args:
            agent: the agent's name.
            obs: (B, D) or (D,) observations as the environment gives them (not normalised).

        Returns:
            (B, A) or (A,) actions.
        """
        obs = torch.as_tensor(obs, dtype=torch.float32)
        single = obs.ndim == 1
        batch = obs.reshape(-1, obs.shape[-1])
        if agent in self.obs_bounds:  # as the TorchRL front clips them
            batch = batch.clamp(*self.obs_bounds[agent])
        loc, scale = self.obs_norm[agent]
        td = TensorDict({agent: TensorDict({"observation": ((batch - loc) / scale)[:, None]}, [len(batch), 1])},
                        [len(batch)])  # fmt: skip
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.policies[agent](td).get((agent, "action"))[:, 0]
        return action[0] if single else action


# -- the networks ----------------------------------------------------------------------------------------
def make_actor(env: SpecTorchEnv, agent: str, config: PPOConfig) -> ProbabilisticActor:
    """The agent's policy: an MLP for the Normal's location, a learned scale, a TanhNormal in the bounds."""
    spec = env.full_action_spec[agent, "action"]
    obs_dim = env.full_observation_spec[agent, "observation"].shape[-1]
    act_dim = spec.shape[-1]
    net = nn.Sequential(
        MLP(
            in_features=obs_dim, out_features=act_dim, num_cells=list(config.hidden), activation_class=nn.ReLU
        ),
        AddStateIndependentNormalScale(act_dim, init_value=config.init_log_std),
    )
    module = TensorDictModule(
        net, in_keys=[(agent, "observation")], out_keys=[(agent, "loc"), (agent, "scale")]
    )
    return ProbabilisticActor(
        module,
        in_keys={"loc": (agent, "loc"), "scale": (agent, "scale")},
        out_keys=[(agent, "action")],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low[0, 0], "high": spec.space.high[0, 0]},
        return_log_prob=True,
    )


def make_critic(env: SpecTorchEnv, agent: str, config: PPOConfig) -> ValueOperator:
    """The agent's value network V(s, q)."""
    obs_dim = env.full_observation_spec[agent, "observation"].shape[-1]
    net = MLP(in_features=obs_dim, out_features=1, num_cells=list(config.hidden), activation_class=nn.ReLU)
    return ValueOperator(net, in_keys=[(agent, "observation")], out_keys=[(agent, "state_value")])


def make_loss(actor: ProbabilisticActor, critic: ValueOperator, agent: str, config: PPOConfig) -> ClipPPOLoss:
    """The agent's clipped PPO loss on the agent's keys (the advantages come from `make_gae`)."""
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=config.clip,
        entropy_coeff=config.entropy_coef,
        critic_coeff=config.critic_coef,
        loss_critic_type="smooth_l1",
        normalize_advantage=True,
    )
    loss.set_keys(action=(agent, "action"), sample_log_prob=(agent, "action_log_prob"), **_value_keys(agent))
    return loss


def _value_keys(agent: str) -> dict[str, tuple[str, str]]:
    """The agent's keys of the values, advantages and returns, as `ClipPPOLoss` and `GAE` name them."""
    names = {"value": "state_value", "advantage": "advantage", "value_target": "value_target"}
    names |= {"reward": "reward", "done": "done", "terminated": "terminated"}
    return {key: (agent, name) for key, name in names.items()}


def make_gae(agent: str, config: PPOConfig) -> GAE:
    """The agent's GAE over values already in the batch (`_update` writes them with one plain pass of the
    critic over the observations and one over the next observations: TorchRL's own call of the value
    network goes through `vmap`, which on a CPU took about a third of the update at the kitchen's sizes)."""
    gae = GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=None)
    gae.set_keys(**_value_keys(agent))
    return gae


def fit_obs_norm(env: SpecTorchEnv, agent: str, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and standard deviation of the agent's features (world and goal) over random rollouts (one-hot:
    0 and 1)."""
    world_dim = env.core.feature_dim(agent)
    data = env.rollout(steps, break_when_any_done=False)
    obs = data.get((agent, "observation")).reshape(-1, data.get((agent, "observation")).shape[-1])
    loc = torch.zeros(obs.shape[-1])
    scale = torch.ones(obs.shape[-1])
    loc[:world_dim] = obs[:, :world_dim].mean(dim=0)
    std = obs[:, :world_dim].std(dim=0)
    scale[:world_dim] = torch.where(std > 1e-6, std, torch.ones_like(std))
    return loc, scale


def steps_to_acceptance(compiled) -> torch.Tensor:
    """(Q,) the fewest FSPA edges from each state to an accepting state (inf for the trap)."""
    return compiled.steps_to_acceptance()


def progress_shaping(data: TensorDictBase, agent: str, dist: torch.Tensor, bonus: float) -> torch.Tensor:
    """The reward term B·(d(q_t) − d(q_{t+1})) of each step of a batch, shaped like the agent's reward.

    The paper's Eq. 11 reward is greedy: on nav2d it is the robustness of In(A) | In(B) in q0 (≈ 0 just
    outside A) and of In(C) in q1 (≈ −1 just inside A), so entering A lowers the reward and PPO learns to
    hover at A's border, which the stochastic policy's noise crosses but the deterministic one does not.
    A bonus per FSPA edge gained towards acceptance (and the same malus per edge lost) makes progress pay.
    Steps into the trap get no term (the violation's own reward stands).
    """
    q_t = data.get((agent, "info", "fspa_state"))
    q_next = data.get(("next", agent, "info", "fspa_state"))
    d_t, d_next = dist[q_t], dist[q_next]
    term = torch.where(torch.isfinite(d_t) & torch.isfinite(d_next), bonus * (d_t - d_next), 0.0)
    return term.reshape(data.get(("next", agent, "reward")).shape)


# -- metrics ---------------------------------------------------------------------------------------------
class EpisodeStats:
    """Per agent, returns of episodes that span batches, and the per-batch safety and success metrics."""

    def __init__(self, agents: tuple[str, ...], num_envs: int) -> None:
        self.agents = agents
        self.running = {a: torch.zeros(num_envs) for a in agents}

    def __call__(self, data: TensorDictBase) -> dict[str, dict]:
        out = {}
        for a in self.agents:
            acted = data.get((a, "mask")).reshape(data.shape)  # (N, T): the agent acted at this step
            nxt = data.get("next")
            ended = acted & nxt.get((a, "done")).reshape(data.shape)
            reward = nxt.get((a, "reward")).reshape(data.shape)
            info = nxt.get((a, "info"))
            returns = []
            running = self.running[a]
            for t in range(data.shape[1]):
                running = running + torch.where(acted[:, t], reward[:, t], torch.zeros_like(running))
                if bool(ended[:, t].any()):
                    returns.append(running[ended[:, t]])
                    running = torch.where(ended[:, t], torch.zeros_like(running), running)
            self.running[a] = running
            finished = int(ended.sum())
            accepted = int((ended & info.get("accepted").reshape(data.shape)).sum())
            cbf = info.get("cbf_min").reshape(data.shape)[acted]
            intervened = info.get("shield_intervened").reshape(data.shape)[acted]
            correction = info.get("shield_correction").reshape(data.shape)[acted]
            rets = torch.cat(returns) if returns else torch.zeros(0)
            # the episodes that began at the task's start (not a curriculum draw): how far they got
            start = ended & info.get("task_start").reshape(data.shape)
            from_start = int(start.sum())
            reached = info.get("progress").reshape(data.shape)[start]
            start_accepted = int((start & info.get("accepted").reshape(data.shape)).sum())
            out[a] = {
                "episodes": finished,
                "accepted": accepted,
                "success": accepted / finished if finished else None,
                "return": float(rets.mean()) if len(rets) else None,
                "cbf_min": _finite_or_none(cbf.min()) if len(cbf) else None,
                "shield_interventions": float(intervened.float().mean()) if len(intervened) else 0.0,
                "shield_correction": float(correction.mean()) if len(correction) else 0.0,
                "qp_fallbacks": int(info.get("shield_fallback").reshape(data.shape)[acted].sum()),
                "violations": int(info.get("violated").reshape(data.shape)[acted].sum()),
                "steps": int(acted.sum()),
                "episodes_from_start": from_start,
                "success_from_start": start_accepted / from_start if from_start else None,
                "progress_from_start": float(reached.mean()) if from_start else None,
            }
        return out


def _finite_or_none(x: torch.Tensor) -> float | None:
    v = float(x)
    return v if torch.isfinite(x) else None


# -- training --------------------------------------------------------------------------------------------
class RewardModel:
    """A learned reward that replaces the environment's in PPO's batches (GAIL's discriminator).

    `train_ppo` calls `setup` once the environment exists (before a checkpoint is restored),
    `use_norm` with the observation normalisation, `rewrite` on every batch and agent before the
    update (it sets ``("next", agent, "reward")`` and returns metrics), `state_dict` /
    `load_state_dict` for checkpoints and `result` on the finished `TrainResult`.
    """

    def setup(self, env, agents: tuple[str, ...]) -> None:
        raise NotImplementedError

    def use_norm(self, norm: dict, bounds: dict) -> None:
        """The observation normalisation ``(loc, scale)`` and bounds per agent (fixed for the run)."""

    def rewrite(self, data: TensorDictBase, agent: str) -> dict:
        raise NotImplementedError

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        """Restore what `state_dict` returned."""

    def result(self, result: TrainResult) -> TrainResult:
        return result


def train_ppo(
    env_id: str,
    env_options: Mapping[str, object],
    config: PPOConfig,
    seed: int,
    *,
    checkpoint_path: str | os.PathLike | None = None,
    on_iteration: Callable[[dict], None] | None = None,
    on_policy: Callable[[dict, Callable], None] | None = None,
    reward_model: RewardModel | None = None,
) -> TrainResult:
    """Train one policy per agent with PPO, on `config.device` (the environments, the networks and the
    updates all run in that device's context).

    Args:
        env_id: a registered environment (``"nav2d-v0"``).
        env_options: its options (``shield``, ``knowledge``, ``horizon``, ...), without ``num_envs``.
        config: the hyperparameters and budget.
        seed: seeds the networks, the sampling and the environments.
        checkpoint_path: where to checkpoint; if the file exists (from a run with the same arguments,
            the budget aside), training resumes from it until ``config.frames``; a run that has
            reached them returns at once.
        on_iteration: called with each iteration's metrics: ``iteration``, ``frames``, ``wall_time``
            (seconds since the start, resumed runs included), ``fps`` (frames per second of this
            iteration), ``collect_time`` and ``update_time`` (its two parts, seconds), and per agent
            (``agents[name]``): ``return`` (mean over the episodes that ended in the batch, of the
            environment's reward), ``success`` (accepted / ended episodes), ``episodes``, ``cbf_min``
            (the least barrier value in the batch), ``shield_interventions`` (share of steps),
            ``shield_correction`` (mean ‖ā‖), ``qp_fallbacks``, ``violations``, the mean loss terms,
            and of the episodes that began at the task's start rather than a curriculum draw
            ``episodes_from_start``, ``success_from_start`` and ``progress_from_start`` (their mean
            task-start progress, `tltl_bench.envs.torchrl`). An exception raised there stops training; the last checkpoint stays.
        on_policy: called after ``on_iteration`` with the same metrics and the current deterministic
            policy (`TrainResult.act`), for measurements of the policy during training (probing).
        reward_model: replaces each batch's rewards before PPO's update (GAIL's discriminator,
            `RewardModel`); its state goes into the checkpoint.

    Returns:
        the trained policies and the metrics history.
    """
    device = checked_device(config.device)
    with on_device(device):
        return _train_ppo(env_id, env_options, config, seed, checkpoint_path=checkpoint_path,
                          on_iteration=on_iteration, on_policy=on_policy, reward_model=reward_model)  # fmt: skip


def _train_ppo(
    env_id: str,
    env_options: Mapping[str, object],
    config: PPOConfig,
    seed: int,
    *,
    checkpoint_path: str | os.PathLike | None = None,
    on_iteration: Callable[[dict], None] | None = None,
    on_policy: Callable[[dict, Callable], None] | None = None,
    reward_model: RewardModel | None = None,
) -> TrainResult:
    """`train_ppo` in its device's context."""
    torch.manual_seed(seed)
    options = dict(env_options)
    key = run_key(env_id, options, config, seed)
    path, saved = open_checkpoint(checkpoint_path, key, CHECKPOINT_VERSION)

    base = make_torch_env(
        env_id,
        device=config.device,
        num_envs=config.num_envs,
        curriculum=config.curriculum,
        curriculum_mix=config.curriculum_mix,
        seed=seed,
        **options,
    )
    agents = base.agents
    bounds = {a: (base.observation_spec[a, "observation"].space.low[0, 0],
                  base.observation_spec[a, "observation"].space.high[0, 0]) for a in agents}  # fmt: skip
    actors = {a: make_actor(base, a, config) for a in agents}
    critics = {a: make_critic(base, a, config) for a in agents}
    losses = {a: make_loss(actors[a], critics[a], a, config) for a in agents}
    gaes = {a: make_gae(a, config) for a in agents}
    # fused: one kernel for all parameters, about twice as fast on CPU as the per-tensor loop
    optims = {a: torch.optim.Adam(losses[a].parameters(), lr=config.lr, fused=True) for a in agents}
    if reward_model is not None:
        reward_model.setup(base, agents)

    if saved is None:
        norm = {a: fit_obs_norm(base, a, config.norm_steps) for a in agents}
        base.clear_curriculum()  # the random rollouts above say nothing about the policy
        frames, iteration, wall, history = 0, 0, 0.0, []
    else:
        norm = {a: (saved["obs_norm"][a][0], saved["obs_norm"][a][1]) for a in agents}
        for a in agents:
            actors[a].load_state_dict(saved["actors"][a])
            critics[a].load_state_dict(saved["critics"][a])
            optims[a].load_state_dict(saved["optimizers"][a])
        if reward_model is not None:
            reward_model.load_state_dict(saved["reward_model"])
        torch.set_rng_state(saved["rng"]["torch"])
        base.core.generator.set_state(saved["rng"]["env"])
        if isinstance(base, SpecTorchEnv):
            base.load_curriculum_state(saved.get("curriculum"))
        frames, iteration, wall, history = (
            saved["frames"],
            saved["iteration"],
            saved["wall_time"],
            saved["history"],
        )

    if reward_model is not None:
        reward_model.use_norm(norm, bounds)

    def result() -> TrainResult:
        out = TrainResult(
            dict(actors), norm, history, frames, wall, config, env_id, options, seed, agents, bounds
        )
        return out if reward_model is None else reward_model.result(out)

    if frames >= config.frames:
        return result()

    env = TransformedEnv(base)
    for a in agents:
        loc, scale = norm[a]
        env.append_transform(
            ObservationNorm(loc=loc, scale=scale, in_keys=[(a, "observation")], standard_normal=True)
        )
    policy = TensorDictSequential(*actors.values())
    collector = Collector(
        env,
        policy,
        frames_per_batch=config.frames_per_batch,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    stats = EpisodeStats(agents, config.num_envs)
    dist = {a: steps_to_acceptance(base.core.runtimes[a].compiled) for a in agents}

    def checkpoint() -> None:
        if path is None:
            return
        save_atomic(path, {
            "version": CHECKPOINT_VERSION,
            "key": key,
            "frames": frames,
            "iteration": iteration,
            "wall_time": wall,
            "history": history,
            "actors": {a: actors[a].state_dict() for a in agents},
            "critics": {a: critics[a].state_dict() for a in agents},
            "optimizers": {a: optims[a].state_dict() for a in agents},
            "obs_norm": {a: norm[a] for a in agents},
            "rng": {"torch": torch.get_rng_state(), "env": base.core.generator.get_state()},
            "curriculum": base.curriculum_state() if isinstance(base, SpecTorchEnv) else None,
            "reward_model": reward_model.state_dict() if reward_model is not None else None,
        })  # fmt: skip

    start = time.perf_counter() - wall
    mark = time.perf_counter()
    try:
        for data in collector:
            collected = time.perf_counter()
            metrics = stats(data)  # of the environment's own reward
            for a in agents:
                if config.progress_bonus:
                    reward = data.get(("next", a, "reward"))
                    data.set(
                        ("next", a, "reward"),
                        reward + progress_shaping(data, a, dist[a], config.progress_bonus),
                    )
                if reward_model is not None:
                    metrics[a].update(reward_model.rewrite(data, a))
                metrics[a].update(_update(losses[a], gaes[a], optims[a], data, a, config))
            collector.update_policy_weights_()
            frames += data.numel()
            iteration += 1
            now = time.perf_counter()
            wall = now - start
            record = {
                "iteration": iteration,
                "frames": frames,
                "wall_time": wall,
                "fps": data.numel() / (now - mark),
                "collect_time": collected - mark,
                "update_time": now - collected,
                "agents": metrics,
            }
            history.append(record)
            done = frames >= config.frames
            if done or iteration % config.checkpoint_every == 0:
                checkpoint()
            if on_iteration is not None:
                on_iteration(record)
            if on_policy is not None:
                on_policy(record, result().act)
            if done:
                break
            mark = time.perf_counter()
    finally:
        collector.shutdown()
    return result()


def _update(loss: ClipPPOLoss, gae: GAE, optim: torch.optim.Optimizer, data: TensorDictBase, agent: str,
            config: PPOConfig) -> dict:  # fmt: skip
    """GAE, then `epochs` passes of minibatch PPO for one agent; returns the mean loss terms."""
    with torch.no_grad():
        critic = loss.critic_network
        critic(data)
        critic(data.get("next"))
        gae(data)
    acted = data.get((agent, "mask")).reshape(-1)
    # Only what the loss reads, gathered once per epoch in shuffled order: minibatches are then slices
    # (indexing the whole batch's tensordict per minibatch cost about a quarter of the update).
    flat = data.select(*[(agent, key) for key in UPDATE_KEYS]).reshape(-1)[acted]
    terms: dict[str, list[float]] = {}
    params = list(loss.parameters())
    for _ in range(config.epochs):
        shuffled = flat[torch.randperm(len(flat))]
        for start in range(0, len(shuffled), config.minibatch):
            out = loss(shuffled[start : start + config.minibatch])
            total = out["loss_objective"] + out["loss_critic"] + out.get("loss_entropy", 0.0)
            optim.zero_grad()
            total.backward()
            torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
            optim.step()
            for name in LOSS_TERMS:
                value = out.get(name, None)
                if value is not None:
                    terms.setdefault(name, []).append(float(value.detach().mean()))
    return {name: sum(v) / len(v) for name, v in terms.items()}
