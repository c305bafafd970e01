"""Several seeds of one PPO run in one process, their networks batched (``tltl-bench run
--vectorize-seeds``): the same numbers as `train_ppo` seed by seed, bit for bit.

`train_ppo_seeds` trains the seeds of one (environment, options, config) in lockstep. Each seed keeps
everything a separate run has: its own environment (with the core's generator, which draws its resets),
networks, `ClipPPOLoss`, Adam state, observation normalisation, `Collector`, checkpoint and metrics.
What the seeds share is each network pass of the update:

* the value passes over the whole batch (GAE's values) and, per minibatch, the policy's and the
  critic's MLP forward and backward run once for all seeds, each layer a batched matrix product over
  the seeds' stacked weights (`torch.baddbmm`) where that gives, forward and backward, the bits of the
  separate run's `nn.Linear` on each seed's slice. A probe decides once per layer shape on the machine
  it runs on (`_batches_exactly`); on this project's CPUs every hidden layer batches, while a layer of
  one output (the value) and the weight gradient of a layer of few (a 7-D action) take other kernels
  than `nn.Linear`'s, so those layers run seed by seed;
* the rest of the loss (the TanhNormal's log-probabilities, the clipped objective, the entropy sample,
  the value loss) is TorchRL's own `ClipPPOLoss` per seed, fed the batched pass's outputs, then one
  backward pass for all seeds; each seed's gradient clipping and Adam step are its own.

**Reproducing separate runs.** A separate run draws from torch's global generator: network
initialisation, the collector's action samples, each epoch's shuffle and the loss's entropy sample. Here
every seed has its own stream (`_Stream`): its setup runs as `train_ppo`'s does, from
``torch.manual_seed(seed)``, and every later draw of the seed (its collection, its shuffles, its loss)
runs with the global generator set to the seed's state, which is saved again afterwards. So each seed
draws exactly the numbers, in exactly the order, of its own run. A seed's checkpoint is `train_ppo`'s
(the same key, format and content): a vectorized run resumes separately and the other way round, and a
killed vectorized run resumes each seed from its last checkpoint. `tests/test_ppo_seeds.py` trains
seeds both ways and compares parameters, optimiser states, metrics and checkpoints exactly.

Seeds need not be at the same iteration: each takes its own next iteration, and a seed that has reached
its budget leaves the lockstep. Minibatches of one size are batched together; a multi-agent batch whose
agents acted in fewer steps in one seed than in another (`train_ppo` trains each agent on the steps it
acted in) gives that seed fewer or smaller minibatches, which are then batched with the seeds of the same
size, or alone.

The worlds are stepped seed by seed: one batched world of every seed's environments would draw its
resets from one generator, and no longer reproduce the separate runs. Training with a learned reward
(GAIL's `RewardModel`) is not vectorized (the runner trains those one seed after another).
"""

from __future__ import annotations

import contextlib
import functools
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import ObservationNorm, TransformedEnv
from torchrl.modules import ProbabilisticActor, ValueOperator

from tltl_bench.algos.checkpoint import open_checkpoint, run_key, save_atomic
from tltl_bench.algos.ppo import (
    CHECKPOINT_VERSION,
    LOSS_TERMS,
    UPDATE_KEYS,
    EpisodeStats,
    PPOConfig,
    TrainResult,
    fit_obs_norm,
    make_actor,
    make_critic,
    make_gae,
    make_loss,
    progress_shaping,
    steps_to_acceptance,
)
from tltl_bench.envs.torchrl import SpecTorchEnv, make_torch_env


class _Stream:
    """One seed's state of torch's global generator, swapped in for the seed's draws (`active`)."""

    def __init__(self) -> None:
        self.state = torch.get_rng_state()

    @contextlib.contextmanager
    def active(self):
        outside = torch.get_rng_state()
        torch.set_rng_state(self.state)
        try:
            yield
        finally:
            self.state = torch.get_rng_state()
            torch.set_rng_state(outside)


class _Pass(nn.Module):
    """Returns its inputs: the loss's view of values the batched pass has already computed."""

    def forward(self, *values: torch.Tensor):
        return values if len(values) > 1 else values[0]


def _linears(mlp: nn.Module) -> list[nn.Linear]:
    """The linear layers of `make_actor`'s / `make_critic`'s MLP, which alternates them with ReLUs."""
    layers = list(mlp)
    linears = layers[0::2]
    if not all(isinstance(m, nn.Linear) for m in linears) or not all(
        isinstance(m, nn.ReLU) for m in layers[1::2]
    ):
        raise TypeError(f"expected an MLP of Linear layers and ReLUs, got {mlp}")
    return linears


def _batched_mlp(mlps: Sequence[nn.Module], x: torch.Tensor) -> torch.Tensor:
    """Each MLP of `mlps` on its slice of `x` (S, R, D): a layer is one `baddbmm` over the seeds' stacked
    weights where that gives `nn.Linear`'s bits (`_batches_exactly`), else the seeds' `nn.Linear`s."""
    layers = [_linears(m) for m in mlps]
    for k in range(len(layers[0])):
        first = layers[0][k]
        if _batches_exactly(len(layers), x.shape[1], first.in_features, first.out_features):
            weight = torch.stack([ls[k].weight for ls in layers])
            bias = torch.stack([ls[k].bias for ls in layers])
            x = torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))
        else:
            x = torch.stack([ls[k](x[s]) for s, ls in enumerate(layers)])
        if k < len(layers[0]) - 1:
            x = torch.relu(x)
    return x


@functools.cache
def _batches_exactly(seeds: int, rows: int, inputs: int, outputs: int) -> bool:
    """Whether a batched product (`torch.baddbmm` over `seeds` stacked weights) gives, on this machine,
    the bits of `nn.Linear` seed by seed, forward and backward, for a layer of this shape on this many
    rows. The kernels' choice of algorithm depends on the shapes only (on CPU a layer of one output is a
    matrix-vector product in `nn.Linear` and a GEMM batched; the weight gradient of a layer of few
    outputs takes another blocking): one probe on random values of the shape decides, once a shape."""
    with torch.enable_grad():  # the value passes for GAE run without gradients
        return _probe(seeds, rows, inputs, outputs)


def _probe(seeds: int, rows: int, inputs: int, outputs: int) -> bool:
    gen = torch.Generator().manual_seed(rows * 7919 + inputs * 31 + outputs)
    x = torch.randn(seeds, rows, inputs, generator=gen, requires_grad=True)
    w = torch.randn(seeds, outputs, inputs, generator=gen, requires_grad=True)
    b = torch.randn(seeds, outputs, generator=gen, requires_grad=True)
    g = torch.randn(seeds, rows, outputs, generator=gen)
    batched = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
    grads = torch.autograd.grad(batched, (x, w, b), g)
    for s in range(seeds):
        xs, ws, bs = (t[s].detach().requires_grad_() for t in (x, w, b))
        one = torch.nn.functional.linear(xs, ws, bs)
        own = torch.autograd.grad(one, (xs, ws, bs), g[s])
        if not torch.equal(one, batched[s]) or not all(torch.equal(a[s], c) for a, c in zip(grads, own)):
            return False
    return True


@dataclass
class _Seed:
    """One seed's run: what `train_ppo` holds in its frame, and its bookkeeping."""

    seed: int
    stream: _Stream
    path: object
    key: dict
    base: SpecTorchEnv
    agents: tuple[str, ...]
    bounds: dict
    actors: dict
    critics: dict
    losses: dict
    lookups: dict
    gaes: dict
    optims: dict
    norm: dict
    frames: int
    iteration: int
    wall: float
    history: list
    on_iteration: Callable | None = None
    on_policy: Callable | None = None
    collector: Collector | None = None
    batches: object = None
    stats: EpisodeStats | None = None
    dist: dict = field(default_factory=dict)
    data: TensorDictBase | None = None
    start: float = 0.0

    def result(self, env_id: str, options: dict, config: PPOConfig) -> TrainResult:
        return TrainResult(dict(self.actors), self.norm, self.history, self.frames, self.wall, config, env_id,
                           options, self.seed, self.agents, self.bounds)  # fmt: skip

    def checkpoint(self) -> None:
        if self.path is None:
            return
        save_atomic(self.path, {
            "version": CHECKPOINT_VERSION,
            "key": self.key,
            "frames": self.frames,
            "iteration": self.iteration,
            "wall_time": self.wall,
            "history": self.history,
            "actors": {a: self.actors[a].state_dict() for a in self.agents},
            "critics": {a: self.critics[a].state_dict() for a in self.agents},
            "optimizers": {a: self.optims[a].state_dict() for a in self.agents},
            "obs_norm": {a: self.norm[a] for a in self.agents},
            "rng": {"torch": self.stream.state, "env": self.base.core.generator.get_state()},
            "curriculum": self.base.curriculum_state() if isinstance(self.base, SpecTorchEnv) else None,
            "reward_model": None,
        })  # fmt: skip


def _lookup_loss(actor: ProbabilisticActor, agent: str, config: PPOConfig):
    """`ClipPPOLoss` (`make_loss`) over an actor and a critic that read the batched pass's outputs: the
    location and scale of the policy (``loc_in``, ``scale_in``) and the value (``value_in``)."""
    head = actor.module[-1]  # the TanhNormal of `make_actor`, with its bounds
    reads = TensorDictModule(_Pass(), in_keys=[(agent, "loc_in"), (agent, "scale_in")],
                             out_keys=[(agent, "loc"), (agent, "scale")])  # fmt: skip
    policy = ProbabilisticActor(
        reads,
        in_keys={"loc": (agent, "loc"), "scale": (agent, "scale")},
        out_keys=[(agent, "action")],
        distribution_class=head.distribution_class,
        distribution_kwargs=dict(head.distribution_kwargs),
        return_log_prob=True,
    )
    value = ValueOperator(_Pass(), in_keys=[(agent, "value_in")], out_keys=[(agent, "state_value")])
    return make_loss(policy, value, agent, config)


def _set_up(env_id: str, options: dict, config: PPOConfig, seed: int, checkpoint_path) -> _Seed:
    """One seed's run as `train_ppo` sets it up, in the same order from ``torch.manual_seed(seed)`` (so
    that its draws are the separate run's); its stream holds the generator's state at the end."""
    torch.manual_seed(seed)
    key = run_key(env_id, options, config, seed)
    path, saved = open_checkpoint(checkpoint_path, key, CHECKPOINT_VERSION)
    base = make_torch_env(env_id, num_envs=config.num_envs, curriculum=config.curriculum,
                          curriculum_mix=config.curriculum_mix, seed=seed, **options)  # fmt: skip
    agents = base.agents
    bounds = {a: (base.observation_spec[a, "observation"].space.low[0, 0],
                  base.observation_spec[a, "observation"].space.high[0, 0]) for a in agents}  # fmt: skip
    actors = {a: make_actor(base, a, config) for a in agents}
    critics = {a: make_critic(base, a, config) for a in agents}
    losses = {a: make_loss(actors[a], critics[a], a, config) for a in agents}
    gaes = {a: make_gae(a, config) for a in agents}
    optims = {a: torch.optim.Adam(losses[a].parameters(), lr=config.lr, fused=True) for a in agents}
    if saved is None:
        norm = {a: fit_obs_norm(base, a, config.norm_steps) for a in agents}
        base.clear_curriculum()
        frames, iteration, wall, history = 0, 0, 0.0, []
    else:
        norm = {a: (saved["obs_norm"][a][0], saved["obs_norm"][a][1]) for a in agents}
        for a in agents:
            actors[a].load_state_dict(saved["actors"][a])
            critics[a].load_state_dict(saved["critics"][a])
            optims[a].load_state_dict(saved["optimizers"][a])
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
    for a in agents:  # the optimiser steps the very parameters the batched pass stacks
        own = {id(p) for p in actors[a].parameters()} | {id(p) for p in critics[a].parameters()}
        if {id(p) for p in losses[a].parameters()} != own:
            raise RuntimeError("ClipPPOLoss no longer shares the networks' parameters; cannot batch seeds")
    lookups = {a: _lookup_loss(actors[a], a, config) for a in agents}
    run = _Seed(seed, _Stream(), path, key, base, agents, bounds, actors, critics, losses, lookups, gaes, optims,
                norm, frames, iteration, wall, history)  # fmt: skip
    if frames >= config.frames:
        run.stream = _Stream()
        return run
    env = TransformedEnv(base)
    for a in agents:
        loc, scale = norm[a]
        env.append_transform(
            ObservationNorm(loc=loc, scale=scale, in_keys=[(a, "observation")], standard_normal=True)
        )
    run.collector = Collector(env, TensorDictSequential(*actors.values()), frames_per_batch=config.frames_per_batch,
                              total_frames=-1, auto_register_policy_transforms=False)  # fmt: skip
    run.batches = iter(run.collector)
    run.stats = EpisodeStats(agents, config.num_envs)
    run.dist = {a: steps_to_acceptance(base.core.runtimes[a].compiled) for a in agents}
    run.stream = _Stream()  # the generator as the separate run has it before its first batch
    return run


def train_ppo_seeds(
    env_id: str,
    env_options: Mapping[str, object],
    config: PPOConfig,
    seeds: Sequence[int],
    *,
    checkpoint_paths: Mapping[int, str | os.PathLike | None] | None = None,
    on_iteration: Mapping[int, Callable[[dict], None]] | None = None,
    on_policy: Mapping[int, Callable[[dict, Callable], None]] | None = None,
) -> dict[int, TrainResult]:
    """`train_ppo` for each of `seeds`, in one process with the networks' passes batched over the seeds.

    Args:
        env_id, env_options, config: as `train_ppo`'s (one configuration for every seed).
        seeds: distinct seeds.
        checkpoint_paths: per seed, its checkpoint (`train_ppo`'s ``checkpoint_path``; a seed without one
            is not checkpointed).
        on_iteration, on_policy: per seed, `train_ppo`'s hooks of that name. Each seed's ``wall_time`` and
            ``fps`` are of the lockstep (the time of all seeds' iteration), ``collect_time`` its own
            collection and ``update_time`` the batched update's.

    Returns:
        seed → its `TrainResult`, equal to `train_ppo`'s for that seed.

    The caller's global generator state is left as it was.
    """
    seeds = [int(s) for s in seeds]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {seeds}")
    options = dict(env_options)
    paths, hooks, probes = dict(checkpoint_paths or {}), dict(on_iteration or {}), dict(on_policy or {})
    outside = torch.get_rng_state()
    runs: list[_Seed] = []
    try:
        for seed in seeds:
            run = _set_up(env_id, options, config, seed, paths.get(seed))
            run.on_iteration, run.on_policy = hooks.get(seed), probes.get(seed)
            runs.append(run)
        torch.set_rng_state(outside)
        active = [r for r in runs if r.frames < config.frames]
        for r in active:
            r.start = time.perf_counter() - r.wall
        while active:
            mark = time.perf_counter()
            collect = {}
            for r in active:
                t0 = time.perf_counter()
                with r.stream.active():
                    r.data = next(r.batches)
                collect[r.seed] = time.perf_counter() - t0
            collected = time.perf_counter()
            metrics = {r.seed: r.stats(r.data) for r in active}
            for a in active[0].agents:
                if config.progress_bonus:
                    for r in active:
                        reward = r.data.get(("next", a, "reward"))
                        shaped = reward + progress_shaping(r.data, a, r.dist[a], config.progress_bonus)
                        r.data.set(("next", a, "reward"), shaped)
                for r, terms in zip(active, _update(active, a, config)):
                    metrics[r.seed][a].update(terms)
            now = time.perf_counter()
            for r in active:
                r.collector.update_policy_weights_()
                r.frames += r.data.numel()
                r.iteration += 1
                r.wall = now - r.start
                record = {"iteration": r.iteration, "frames": r.frames, "wall_time": r.wall,
                          "fps": r.data.numel() / (now - mark), "collect_time": collect[r.seed],
                          "update_time": now - collected, "agents": metrics[r.seed]}  # fmt: skip
                r.history.append(record)
                done = r.frames >= config.frames
                if done or r.iteration % config.checkpoint_every == 0:
                    r.checkpoint()
                if r.on_iteration is not None:
                    r.on_iteration(record)
                if r.on_policy is not None:
                    r.on_policy(record, r.result(env_id, options, config).act)
                r.data = None
            active = [r for r in active if r.frames < config.frames]
    finally:
        for r in runs:
            if r.collector is not None:
                r.collector.shutdown()
        torch.set_rng_state(outside)
    return {r.seed: r.result(env_id, options, config) for r in runs}


def _update(runs: list[_Seed], agent: str, config: PPOConfig) -> list[dict]:
    """`ppo._update` for one agent of every run, the networks' passes batched: GAE's values, then
    ``epochs`` passes of minibatch PPO. Returns each run's mean loss terms."""
    with torch.no_grad():
        for nested in ((), ("next",)):
            obs = [r.data.get((*nested, agent, "observation")) for r in runs]
            values = _values(runs, agent, obs)
            for r, v in zip(runs, values):
                r.data.set((*nested, agent, "state_value"), v)
        for r in runs:
            r.gaes[agent](r.data)
    flats = []
    for r in runs:
        acted = r.data.get((agent, "mask")).reshape(-1)
        flats.append(r.data.select(*[(agent, key) for key in UPDATE_KEYS]).reshape(-1)[acted])
    terms: list[dict[str, list[float]]] = [{} for _ in runs]
    params = [list(r.losses[agent].parameters()) for r in runs]
    for _ in range(config.epochs):
        shuffled = []
        for r, flat in zip(runs, flats):
            with r.stream.active():
                perm = torch.randperm(len(flat))
            shuffled.append(flat[perm])
        longest = max(len(s) for s in shuffled)
        for start in range(0, longest, config.minibatch):
            sizes: dict[int, list[int]] = {}
            for i, s in enumerate(shuffled):
                if start < len(s):
                    sizes.setdefault(len(s[start : start + config.minibatch]), []).append(i)
            for members in sizes.values():
                parts = [shuffled[i][start : start + config.minibatch] for i in members]
                outs = _minibatch(
                    [runs[i] for i in members], agent, parts, [params[i] for i in members], config
                )
                for i, out in zip(members, outs):
                    for name in LOSS_TERMS:
                        value = out.get(name, None)
                        if value is not None:
                            terms[i].setdefault(name, []).append(float(value.detach().mean()))
    return [{name: sum(v) / len(v) for name, v in t.items()} for t in terms]


def _values(runs: list[_Seed], agent: str, obs: list[torch.Tensor]) -> list[torch.Tensor]:
    """Each run's critic on its observations (..., D), one batched pass; each shaped as `ValueOperator`'s."""
    shape = obs[0].shape
    if any(o.shape != shape for o in obs):
        return [_batched_mlp([r.critics[agent].module], o.reshape(1, -1, o.shape[-1]))[0].reshape(*o.shape[:-1], 1)
                for r, o in zip(runs, obs)]  # fmt: skip
    stacked = torch.stack([o.reshape(-1, shape[-1]) for o in obs])
    out = _batched_mlp([r.critics[agent].module for r in runs], stacked)
    return [v.reshape(*shape[:-1], 1) for v in out]


def _minibatch(runs: list[_Seed], agent: str, parts: list[TensorDictBase], params: list[list[nn.Parameter]],
               config: PPOConfig) -> list[TensorDictBase]:  # fmt: skip
    """One gradient step of every run on its minibatch (all of one size): the policies' and critics' MLPs
    once for all, each run's `ClipPPOLoss` on their outputs (with its own draws), one backward pass, then
    each run's clipping and Adam step."""
    obs = torch.stack([p.get((agent, "observation")) for p in parts])  # (S, B, 1, D)
    flat = obs.reshape(obs.shape[0], -1, obs.shape[-1])
    nets = [r.actors[agent].module[0].module for r in runs]  # Sequential(MLP, AddStateIndependentNormalScale)
    loc = _batched_mlp([n[0] for n in nets], flat)
    value = _batched_mlp([r.critics[agent].module for r in runs], flat)
    outs, total = [], None
    for j, (r, part) in enumerate(zip(runs, parts)):
        loc_j, scale_j = nets[j][1](loc[j].reshape(*obs.shape[1:-1], -1))
        td = part.clone(False)
        td.set((agent, "loc_in"), loc_j)
        td.set((agent, "scale_in"), scale_j)
        td.set((agent, "value_in"), value[j].reshape(*obs.shape[1:-1], 1))
        with r.stream.active():
            out = r.lookups[agent](td)
        outs.append(out)
        step = out["loss_objective"] + out["loss_critic"] + out.get("loss_entropy", 0.0)
        total = step if total is None else total + step
    for r in runs:
        r.optims[agent].zero_grad()
    total.backward()
    for r, ps in zip(runs, params):
        torch.nn.utils.clip_grad_norm_(ps, config.max_grad_norm)
        r.optims[agent].step()
    return outs
