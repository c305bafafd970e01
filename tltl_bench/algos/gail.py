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
`tltl_bench.algos.ppo._update`). GAIL is `train_ppo` with a `GAILReward`: the networks, the loss, the
observation normalisation (random rollouts), the metrics and the checkpoints are PPO's
(`tltl_bench.algos.ppo`); the budget ``frames`` is in environment steps, as for PPO. The demonstrations are recorded as for BC
(`tltl_bench.algos.demos.demos_for_run`, cached beside the checkpoint).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP
from torchrl.objectives import GAILLoss

from tltl_bench.algos.demos import DemoSet, demos_for_run
from tltl_bench.algos.ppo import PPOConfig, RewardModel, TrainResult, train_ppo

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


class GAILReward(RewardModel):
    """GAIL's reward for `train_ppo`: per agent a discriminator trained on each batch with `GAILLoss`
    (the expert's transitions against the policy's), whose log D − log(1 − D) replaces the reward."""

    def __init__(self, demos: DemoSet, config: GAILConfig) -> None:
        self.demos, self.config = demos, config

    def setup(self, env, agents: tuple[str, ...]) -> None:
        for a in agents:
            if self.demos.data[a].shape[0] == 0:
                raise ValueError(f"no demonstrations of {a} (the expert succeeded in none of its episodes)")
        cfg = self.config
        self.discs = {a: make_discriminator(env, a, cfg) for a in agents}
        self.losses = {a: GAILLoss(self.discs[a], use_grad_penalty=cfg.grad_penalty > 0,
                                   gp_lambda=cfg.grad_penalty) for a in agents}  # fmt: skip
        self.optims = {a: torch.optim.Adam(self.discs[a].parameters(), lr=cfg.disc_lr) for a in agents}

    def use_norm(self, norm: dict, bounds: dict) -> None:
        self.expert = {}
        for a, d in self.demos.data.items():
            loc, scale = norm[a]
            self.expert[a] = TensorDict({"observation": (d.get("observation").clamp(*bounds[a]) - loc) / scale,
                                         "action": d.get("action")}, batch_size=d.shape)  # fmt: skip

    def rewrite(self, data: TensorDictBase, agent: str) -> dict:
        a, cfg = agent, self.config
        metrics = _discriminator_update(
            self.losses[a], self.optims[a], self.discs[a], self.expert[a], data, a, cfg
        )
        reward = _gail_reward(self.discs[a], data, a)
        if cfg.env_reward:
            reward = reward + cfg.env_reward * data.get(("next", a, "reward"))
        acted = data.get((a, "mask")).reshape(reward.shape)
        reward = torch.where(acted, reward, torch.zeros_like(reward))
        metrics["gail_reward"] = float(reward[acted].mean()) if bool(acted.any()) else 0.0
        data.set(("next", a, "reward"), reward)
        return metrics

    def state_dict(self) -> dict:
        return {"discriminators": {a: d.state_dict() for a, d in self.discs.items()},
                "optimizers": {a: o.state_dict() for a, o in self.optims.items()}}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        for a in self.discs:
            self.discs[a].load_state_dict(state["discriminators"][a])
            self.optims[a].load_state_dict(state["optimizers"][a])

    def result(self, result: TrainResult) -> GAILResult:
        fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(TrainResult)}
        return GAILResult(**fields, discriminators=dict(self.discs))


def train_gail(
    env_id: str,
    env_options: Mapping[str, object],
    config: GAILConfig,
    seed: int,
    *,
    checkpoint_path: str | os.PathLike | None = None,
    on_iteration: Callable[[dict], None] | None = None,
    on_policy: Callable[[dict, Callable], None] | None = None,
    demos: DemoSet | None = None,
) -> GAILResult:
    """GAIL: one policy and one discriminator per agent; `train_ppo` with `GAILReward`.

    Args:
        env_id, env_options, seed, checkpoint_path, on_policy: as for `tltl_bench.algos.ppo.train_ppo`;
            the demonstrations are cached in ``demos/`` beside the checkpoint.
        config: the hyperparameters and budget (environment frames).
        on_iteration: PPO's metrics (``return`` and ``success`` of the environment's reward and
            acceptance, ...) and per agent ``disc_loss``, ``expert_accuracy`` (D > ½ on expert
            transitions), ``policy_accuracy`` (D < ½ on the batch's) and ``gail_reward`` (its mean).
        demos: use these demonstrations instead of recording (or reading the cache).
    """
    if demos is None:
        demos = demos_for_run(env_id, dict(env_options), config.demos, config.demo_noise, config.demo_backend,
                              seed, checkpoint_path)  # fmt: skip
    return train_ppo(env_id, env_options, config, seed, checkpoint_path=checkpoint_path,
                     on_iteration=on_iteration, on_policy=on_policy, reward_model=GAILReward(demos, config))  # fmt: skip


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
