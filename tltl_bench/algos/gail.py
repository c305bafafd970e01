"""GAIL from scripted-expert demonstrations (paper: the GAIL baseline): TorchRL's `GAILLoss` + PPO.

Per agent, a discriminator D(s, a) ∈ (0, 1) (an MLP over the normalised observation, FSPA one-hot
included, and the action, then a sigmoid) is trained with `GAILLoss` (binary cross-entropy: expert
transitions labelled 1, the policy's 0) and the policy is trained with PPO on the reward

    r(s, a) = log D(s, a) − log(1 − D(s, a))   (clipped to ±10)

instead of the FSPA reward. This form is neither always positive (−log(1 − D) pays for living, so a
policy would learn to avoid acceptance, which ends the episode) nor always negative (log D pays for
ending early, at the trap as well). ``env_reward`` > 0 adds that multiple of the environment's reward.

One iteration: the shared `Collector` gathers ``frames_per_batch`` steps; per agent, ``disc_steps``
discriminator minibatches (``disc_minibatch`` expert and as many policy transitions the agent acted
in); the batch's rewards are replaced by the discriminator's; then PPO's update (GAE and clipped PPO,
`tltl_bench.algos.ppo._update`). The networks, the loss, the observation normalisation (random
rollouts), the metrics and the checkpoints are PPO's (`tltl_bench.algos.ppo`); the budget ``frames`` is
in environment steps, as for PPO. The demonstrations are recorded as for BC
(`tltl_bench.algos.demos.demos_for_run`, cached beside the checkpoint).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import ObservationNorm, TransformedEnv
from torchrl.modules import MLP
from torchrl.objectives import GAILLoss

from tltl_bench.algos.demos import DemoSet, demos_for_run
from tltl_bench.algos.ppo import (
    EpisodeStats,
    PPOConfig,
    TrainResult,
    _run_key,
    _save_atomic,
    _update,
    fit_obs_norm,
    make_actor,
    make_critic,
    make_loss,
)
from tltl_bench.envs.torchrl import make_torch_env

CHECKPOINT_VERSION = 1
REWARD_CLIP = 10.0


@dataclass
class GAILConfig(PPOConfig):
    """GAIL: PPO's hyperparameters (the policy learner) and the discriminator's.

    Attributes:
        demos: successful expert episodes per agent (paper: 200).
        demo_noise: standard deviation of the noise on the expert's actions while recording.
        demo_backend: the backend of the demonstrations ("": the training env's, else the expert's default).
        disc_hidden: hidden ReLU layers of the discriminator.
        disc_lr: the discriminator's Adam learning rate.
        disc_steps: discriminator minibatches per iteration.
        disc_minibatch: expert (and as many policy) transitions per discriminator minibatch.
        grad_penalty: λ of `GAILLoss`'s gradient penalty (0: none).
        env_reward: weight of the environment's reward added to the discriminator's (0: pure imitation).
    """

    demos: int = 200
    demo_noise: float = 0.0
    demo_backend: str = ""
    disc_hidden: tuple[int, ...] = (256, 256)
    disc_lr: float = 3e-4
    disc_steps: int = 20
    disc_minibatch: int = 256
    grad_penalty: float = 0.0
    env_reward: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.disc_hidden = tuple(int(h) for h in self.disc_hidden)
        if self.progress_bonus:
            raise ValueError("GAIL learns from the discriminator's reward: progress_bonus must be 0")
        if self.demos < 1 or self.disc_steps < 0 or self.disc_minibatch < 1:
            raise ValueError("demos and disc_minibatch must be at least 1, disc_steps at least 0")
        if self.grad_penalty < 0 or self.env_reward < 0:
            raise ValueError("grad_penalty and env_reward must be >= 0")


class _Discriminator(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(hidden),
                       activation_class=nn.ReLU)  # fmt: skip

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(torch.cat([obs, action], dim=-1)))


def make_discriminator(env, agent: str, config: GAILConfig) -> TensorDictModule:
    """D(s, a) on `GAILLoss`'s keys: ``observation``, ``action`` → ``d_logits`` (a probability)."""
    obs_dim = env.full_observation_spec[agent, "observation"].shape[-1]
    act_dim = env.full_action_spec[agent, "action"].shape[-1]
    return TensorDictModule(
        _Discriminator(obs_dim, act_dim, config.disc_hidden), in_keys=["observation", "action"],
        out_keys=["d_logits"],
    )  # fmt: skip


@dataclass
class GAILResult(TrainResult):
    """`TrainResult` with the discriminators (`discriminate`)."""

    discriminators: dict = field(default_factory=dict)

    @torch.no_grad()
    def discriminate(self, agent: str, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B,) D(s, a): the discriminator's probability that (s, a) is the expert's; raw observations."""
        obs = torch.as_tensor(obs, dtype=torch.float32).clamp(*self.obs_bounds[agent])
        loc, scale = self.obs_norm[agent]
        td = TensorDict({"observation": (obs - loc) / scale, "action": torch.as_tensor(action, dtype=torch.float32)},
                        batch_size=obs.shape[:1])  # fmt: skip
        return self.discriminators[agent](td).get("d_logits")[:, 0]


def train_gail(
    env_id: str,
    env_options: Mapping[str, object],
    config: GAILConfig,
    seed: int,
    *,
    checkpoint_path: str | os.PathLike | None = None,
    on_iteration: Callable[[dict], None] | None = None,
    demos: DemoSet | None = None,
) -> GAILResult:
    """GAIL: one policy and one discriminator per agent (the interface of `train_ppo`).

    Args:
        env_id, env_options, seed, checkpoint_path: as for `tltl_bench.algos.ppo.train_ppo`; the
            demonstrations are cached in ``demos/`` beside the checkpoint.
        config: the hyperparameters and budget (environment frames).
        on_iteration: PPO's metrics (``return`` and ``success`` of the environment's reward and
            acceptance, ...) and per agent ``disc_loss``, ``expert_accuracy`` (D > ½ on expert
            transitions), ``policy_accuracy`` (D < ½ on the batch's) and ``gail_reward`` (its mean).
        demos: use these demonstrations instead of recording (or reading the cache).
    """
    torch.manual_seed(seed)
    options = dict(env_options)
    key = _run_key(env_id, options, config, seed)
    path = Path(checkpoint_path) if checkpoint_path is not None else None
    saved = None
    if path is not None and path.exists():
        saved = torch.load(path, weights_only=False)
        if saved.get("version") != CHECKPOINT_VERSION or saved["key"] != key:
            raise ValueError(f"checkpoint {path} belongs to another run: {saved.get('key')} != {key}")
    if demos is None:
        demos = demos_for_run(env_id, options, config.demos, config.demo_noise, config.demo_backend, seed,
                              path)  # fmt: skip
    base = make_torch_env(
        env_id, num_envs=config.num_envs, curriculum=config.curriculum, seed=seed, **options
    )
    agents = base.agents
    bounds = {a: (base.observation_spec[a, "observation"].space.low[0, 0],
                  base.observation_spec[a, "observation"].space.high[0, 0]) for a in agents}  # fmt: skip
    actors = {a: make_actor(base, a, config) for a in agents}
    critics = {a: make_critic(base, a, config) for a in agents}
    losses = {a: make_loss(actors[a], critics[a], a, config) for a in agents}
    optims = {a: torch.optim.Adam(losses[a].parameters(), lr=config.lr, fused=True) for a in agents}
    discs = {a: make_discriminator(base, a, config) for a in agents}
    gail = {a: GAILLoss(discs[a], use_grad_penalty=config.grad_penalty > 0, gp_lambda=config.grad_penalty)
            for a in agents}  # fmt: skip
    d_optims = {a: torch.optim.Adam(discs[a].parameters(), lr=config.disc_lr) for a in agents}
    for a in agents:
        if demos.data[a].shape[0] == 0:
            raise ValueError(f"no demonstrations of {a} (the expert succeeded in none of its episodes)")

    if saved is None:
        norm = {a: fit_obs_norm(base, a, config.norm_steps) for a in agents}
        frames, iteration, wall, history = 0, 0, 0.0, []
    else:
        norm = {a: tuple(saved["obs_norm"][a]) for a in agents}
        for a in agents:
            actors[a].load_state_dict(saved["actors"][a])
            critics[a].load_state_dict(saved["critics"][a])
            optims[a].load_state_dict(saved["optimizers"][a])
            discs[a].load_state_dict(saved["discriminators"][a])
            d_optims[a].load_state_dict(saved["disc_optimizers"][a])
        torch.set_rng_state(saved["rng"]["torch"])
        base.core.generator.set_state(saved["rng"]["env"])
        frames, iteration, wall, history = (
            saved["frames"],
            saved["iteration"],
            saved["wall_time"],
            saved["history"],
        )
    expert = {}
    for a in agents:
        loc, scale = norm[a]
        d = demos.data[a]
        expert[a] = TensorDict({"observation": (d.get("observation").clamp(*bounds[a]) - loc) / scale,
                                "action": d.get("action")}, batch_size=d.shape)  # fmt: skip

    def result() -> GAILResult:
        return GAILResult(dict(actors), norm, history, frames, wall, config, env_id, options, seed, agents,
                          bounds, discriminators=dict(discs))  # fmt: skip

    if frames >= config.frames:
        return result()

    env = TransformedEnv(base)
    for a in agents:
        loc, scale = norm[a]
        env.append_transform(
            ObservationNorm(loc=loc, scale=scale, in_keys=[(a, "observation")], standard_normal=True)
        )
    collector = Collector(env, TensorDictSequential(*actors.values()), frames_per_batch=config.frames_per_batch,
                          total_frames=-1, auto_register_policy_transforms=False)  # fmt: skip
    stats = EpisodeStats(agents, config.num_envs)

    def checkpoint() -> None:
        if path is None:
            return
        _save_atomic(path, {
            "version": CHECKPOINT_VERSION, "key": key, "frames": frames, "iteration": iteration,
            "wall_time": wall, "history": history,
            "actors": {a: actors[a].state_dict() for a in agents},
            "critics": {a: critics[a].state_dict() for a in agents},
            "optimizers": {a: optims[a].state_dict() for a in agents},
            "discriminators": {a: discs[a].state_dict() for a in agents},
            "disc_optimizers": {a: d_optims[a].state_dict() for a in agents},
            "obs_norm": {a: norm[a] for a in agents},
            "rng": {"torch": torch.get_rng_state(), "env": base.core.generator.get_state()},
        })  # fmt: skip

    start = time.perf_counter() - wall
    mark = time.perf_counter()
    try:
        for data in collector:
            collected = time.perf_counter()
            metrics = stats(data)  # of the environment's own reward
            for a in agents:
                metrics[a].update(
                    _discriminator_update(gail[a], d_optims[a], discs[a], expert[a], data, a, config)
                )
                reward = _gail_reward(discs[a], data, a)
                if config.env_reward:
                    reward = reward + config.env_reward * data.get(("next", a, "reward"))
                acted = data.get((a, "mask")).reshape(reward.shape)
                reward = torch.where(acted, reward, torch.zeros_like(reward))
                metrics[a]["gail_reward"] = float(reward[acted].mean()) if bool(acted.any()) else 0.0
                data.set(("next", a, "reward"), reward)
                metrics[a].update(_update(losses[a], optims[a], data, a, config))
            collector.update_policy_weights_()
            frames += data.numel()
            iteration += 1
            now = time.perf_counter()
            wall = now - start
            record = {"iteration": iteration, "frames": frames, "wall_time": wall,
                      "fps": data.numel() / (now - mark), "collect_time": collected - mark,
                      "update_time": now - collected, "agents": metrics}  # fmt: skip
            history.append(record)
            done = frames >= config.frames
            if done or iteration % config.checkpoint_every == 0:
                checkpoint()
            if on_iteration is not None:
                on_iteration(record)
            if done:
                break
            mark = time.perf_counter()
    finally:
        collector.shutdown()
    return result()


def _policy_transitions(data: TensorDictBase, agent: str) -> TensorDict:
    acted = data.get((agent, "mask")).reshape(-1)
    obs = data.get((agent, "observation")).reshape(-1, data.get((agent, "observation")).shape[-1])[acted]
    act = data.get((agent, "action")).reshape(-1, data.get((agent, "action")).shape[-1])[acted]
    return TensorDict({"observation": obs, "action": act}, batch_size=obs.shape[:1])


def _discriminator_update(loss: GAILLoss, optim, disc, expert: TensorDict, data: TensorDictBase, agent: str,
                          config: GAILConfig) -> dict:  # fmt: skip
    """`disc_steps` minibatches of `GAILLoss`; the mean loss and the accuracies on the last one."""
    policy = _policy_transitions(data, agent)
    values = []
    if len(policy) == 0:
        return {}
    for _ in range(config.disc_steps):
        n = min(config.disc_minibatch, len(policy))
        e = expert[torch.randint(len(expert), (n,))]
        p = policy[torch.randint(len(policy), (n,))]
        batch = TensorDict({"observation": e["observation"], "action": e["action"],
                            "collector_observation": p["observation"], "collector_action": p["action"]},
                           batch_size=[n])  # fmt: skip
        out = loss(batch)
        optim.zero_grad()
        out["loss"].backward()
        optim.step()
        values.append(float(out["loss"].detach()))
    with torch.no_grad():
        n = min(config.disc_minibatch, len(policy))
        e = expert[torch.randint(len(expert), (n,))]
        d_e = disc(e.clone()).get("d_logits")
        d_p = disc(policy[:n].clone()).get("d_logits")
    return {"disc_loss": sum(values) / len(values) if values else None,
            "expert_accuracy": float((d_e > 0.5).float().mean()),
            "policy_accuracy": float((d_p < 0.5).float().mean())}  # fmt: skip


@torch.no_grad()
def _gail_reward(disc, data: TensorDictBase, agent: str) -> torch.Tensor:
    """log D − log(1 − D) of every step of the batch, shaped like the agent's reward."""
    obs = data.get((agent, "observation"))
    act = data.get((agent, "action"))
    flat = TensorDict({"observation": obs.reshape(-1, obs.shape[-1]), "action": act.reshape(-1, act.shape[-1])},
                      batch_size=[obs.shape[:-1].numel()])  # fmt: skip
    d = disc(flat).get("d_logits").clamp(1e-6, 1 - 1e-6)
    reward = (torch.log(d) - torch.log1p(-d)).clamp(-REWARD_CLIP, REWARD_CLIP)
    return reward.reshape(data.get(("next", agent, "reward")).shape)
