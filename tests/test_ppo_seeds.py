"""Several seeds in one process (`tltl_bench.algos.ppo_seeds`, ``tltl-bench run --vectorize-seeds``):
each seed's training is bit for bit its separate run's (networks, optimiser states, generator state,
every metric), on nav2d and on the two-agent kitchen, with minibatches of different sizes across seeds,
after a crash and resumption, and through the runner's records."""

from __future__ import annotations

import copy

import pytest
import torch

from tltl_bench.algos import ppo
from tltl_bench.algos.ppo import PPOConfig, train_ppo
from tltl_bench.algos.ppo_seeds import _batched_mlp, _batches_exactly, _set_up, _update, train_ppo_seeds
from tltl_bench.bench.runner import Suite, run_one, run_suite
from tltl_bench.bench.tasks import get_task

TIMES = ("wall_time", "fps", "collect_time", "update_time")
"""The metrics of an iteration that are clock readings, not numbers of the training."""


def _config(**overrides) -> PPOConfig:
    base = dict(frames=3 * 256, num_envs=16, frames_per_batch=256, hidden=(32, 32), epochs=2, minibatch=96,
                norm_steps=5, progress_bonus=5.0, curriculum_mix="adaptive")  # fmt: skip
    return PPOConfig(**{**base, **overrides})


def _options(task: str) -> dict:
    return {**get_task(task).options, "shield": True, "knowledge": True}


def _assert_same_checkpoint(a_path, b_path) -> None:
    a, b = torch.load(a_path, weights_only=False), torch.load(b_path, weights_only=False)
    assert a["key"] == b["key"] and a["frames"] == b["frames"] and a["iteration"] == b["iteration"]
    for part in ("actors", "critics"):
        for agent in a[part]:
            assert a[part][agent].keys() == b[part][agent].keys()
            for name in a[part][agent]:
                assert torch.equal(a[part][agent][name], b[part][agent][name]), (part, agent, name)
    for agent, state in a["optimizers"].items():
        other = b["optimizers"][agent]
        assert state["param_groups"] == other["param_groups"]
        for i, slots in state["state"].items():
            for name, value in slots.items():
                assert torch.equal(value, other["state"][i][name]), (agent, i, name)
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])
    assert torch.equal(a["rng"]["env"], b["rng"]["env"])
    _assert_equal(a["curriculum"], b["curriculum"])
    for x, y in zip(a["obs_norm"].values(), b["obs_norm"].values()):
        assert all(torch.equal(u, v) for u, v in zip(x, y))
    assert len(a["history"]) == len(b["history"])
    for x, y in zip(a["history"], b["history"]):
        assert {k: v for k, v in x.items() if k not in TIMES} == {
            k: v for k, v in y.items() if k not in TIMES
        }


def _assert_equal(x, y) -> None:
    """Nested dicts, lists and tensors, equal element for element."""
    if isinstance(x, torch.Tensor):
        assert isinstance(y, torch.Tensor) and torch.equal(x, y)
    elif isinstance(x, dict):
        assert isinstance(y, dict) and x.keys() == y.keys()
        for k in x:
            _assert_equal(x[k], y[k])
    elif isinstance(x, (list, tuple)):
        assert type(x) is type(y) and len(x) == len(y)
        for u, v in zip(x, y):
            _assert_equal(u, v)
    else:
        assert x == y


def _both_ways(task: str, config: PPOConfig, seeds, tmp_path) -> None:
    env_id, options = get_task(task).env_id, _options(task)
    outside = torch.get_rng_state()
    vec = train_ppo_seeds(
        env_id, options, config, seeds, checkpoint_paths={s: tmp_path / f"vec{s}.pt" for s in seeds}
    )
    assert torch.equal(torch.get_rng_state(), outside)  # the caller's generator is left as it was
    for s in seeds:
        sep = train_ppo(env_id, options, config, s, checkpoint_path=tmp_path / f"sep{s}.pt")
        _assert_same_checkpoint(tmp_path / f"sep{s}.pt", tmp_path / f"vec{s}.pt")
        assert vec[s].frames == sep.frames and vec[s].seed == s
        for agent in sep.agents:
            obs = torch.randn(5, vec[s].obs_bounds[agent][0].shape[-1])
            assert torch.equal(vec[s].act(agent, obs), sep.act(agent, obs))


def test_seeds_trained_together_are_their_separate_runs_on_nav2d(tmp_path):
    _both_ways("nav2d", _config(), [0, 1, 2], tmp_path)


def test_seeds_trained_together_are_their_separate_runs_in_the_kitchen(tmp_path):
    config = _config(frames=2 * 256, frames_per_batch=256, num_envs=16, norm_steps=3)
    _both_ways("cook_serve", config, [3, 4], tmp_path)


def test_minibatches_of_different_sizes_across_seeds_are_each_seeds_own(tmp_path):
    # An agent that acted in fewer steps in one seed (its episode ended before its partner's) has fewer
    # or smaller minibatches there: the update groups seeds by minibatch size and stays exact.
    config = _config(minibatch=64)
    env_id, options = "nav2d-v0", _options("nav2d")
    runs = [_set_up(env_id, options, config, s, None) for s in (0, 1, 2)]
    for r, keep in zip(runs, (256, 200, 130)):  # 4, 4 and 3 minibatches; last ones of 64, 8 and 2
        with r.stream.active():
            r.data = next(r.batches)
        mask = r.data.get(("robot", "mask"))
        flat = mask.reshape(-1).clone()
        flat[keep:] = False
        r.data.set(("robot", "mask"), flat.reshape(mask.shape))
    copies = [r.data.clone() for r in runs]
    states = [r.stream.state.clone() for r in runs]
    params = [{k: v.clone() for k, v in r.losses["robot"].state_dict().items()} for r in runs]
    optims = [copy.deepcopy(r.optims["robot"].state_dict()) for r in runs]
    together = _update(runs, "robot", config)
    for r, data, state, p, o, terms in zip(runs, copies, states, params, optims, together):
        after = {k: v.clone() for k, v in r.losses["robot"].state_dict().items()}
        r.losses["robot"].load_state_dict(p)
        r.optims["robot"].load_state_dict(o)
        torch.set_rng_state(state)
        alone = ppo._update(r.losses["robot"], r.gaes["robot"], r.optims["robot"], data, "robot", config)
        assert alone == terms
        for k, v in r.losses["robot"].state_dict().items():
            assert torch.equal(v, after[k]), k
    for r in runs:
        r.collector.shutdown()


def test_a_killed_vectorized_run_resumes_each_seed_where_it_stopped(tmp_path):
    # A resumed run starts its environments afresh, so it is compared with a separate run killed and
    # resumed at the same iteration.
    config = _config(frames=4 * 256)
    env_id, options = "nav2d-v0", _options("nav2d")
    paths = {s: tmp_path / f"vec{s}.pt" for s in (0, 1)}

    class Killed(Exception):
        pass

    def kill(metrics):
        if metrics["iteration"] == 2:
            raise Killed

    for s in (0, 1):
        with pytest.raises(Killed):
            train_ppo(env_id, options, config, s, checkpoint_path=tmp_path / f"sep{s}.pt", on_iteration=kill)
        train_ppo(env_id, options, config, s, checkpoint_path=tmp_path / f"sep{s}.pt")
    with pytest.raises(Killed):  # each seed checkpoints before its hook: both stop at iteration 2
        train_ppo_seeds(env_id, options, config, [0, 1], checkpoint_paths=paths, on_iteration={1: kill})
    assert [torch.load(paths[s], weights_only=False)["iteration"] for s in (0, 1)] == [2, 2]
    train_ppo(env_id, options, config, 0, checkpoint_path=paths[0])  # a seed may go on separately
    train_ppo_seeds(env_id, options, config, [0, 1], checkpoint_paths=paths)  # seed 0 done, seed 1 goes on
    for s in (0, 1):
        _assert_same_checkpoint(tmp_path / f"sep{s}.pt", paths[s])


def test_the_batched_pass_is_taken_only_where_it_gives_the_same_bits():
    # Wherever the probe lets a layer shape batch, the batched pass on other values gives each seed's
    # `nn.Linear` bits, forward and backward; the layers it refuses still give them (seed by seed).
    for rows, inputs, outputs in ((256, 32, 32), (96, 32, 7), (64, 32, 1), (128, 94, 64), (4096, 64, 1)):
        mlps = [torch.nn.Sequential(torch.nn.Linear(inputs, outputs)) for _ in range(3)]
        x = torch.randn(3, rows, inputs)
        g = torch.randn(3, rows, outputs)
        batched = _batched_mlp(mlps, x)
        grads = torch.autograd.grad(batched, [p for m in mlps for p in m.parameters()], g)
        for s, m in enumerate(mlps):
            alone = m(x[s])
            own = torch.autograd.grad(alone, list(m.parameters()), g[s])
            assert torch.equal(batched[s], alone), (rows, inputs, outputs)
            assert all(torch.equal(a, b) for a, b in zip(grads[2 * s : 2 * s + 2], own)), (
                rows,
                inputs,
                outputs,
            )
    assert _batches_exactly(3, 256, 32, 32)  # a GEMM either way: batched here


def test_the_runner_trains_a_methods_seeds_together_with_the_records_of_separate_runs(tmp_path):
    suite = Suite("two", "", ("nav2d",), ("ppo-fspa-cbf-kb",), (0, 1))
    together = run_suite(suite, tmp_path / "vec", frames=256, show_progress=False, vectorize_seeds=True)
    apart = run_suite(suite, tmp_path / "sep", frames=256, show_progress=False)
    for a, b in zip(together, apart):
        assert a["status"] == b["status"] == "done" and a["seed"] == b["seed"]
        assert a["vectorized_with"] == [0, 1] and "vectorized_with" not in b
        assert [(e["label"], e["agents"]) for e in a["evaluation"]] == [
            (e["label"], e["agents"]) for e in b["evaluation"]
        ]
        strip = [{k: v for k, v in c.items() if k != "wall_time"} for c in a["curves"]]
        assert strip == [{k: v for k, v in c.items() if k != "wall_time"} for c in b["curves"]]
    # finished runs are skipped by the same rule, either way
    again = run_one("nav2d", "ppo-fspa-cbf-kb", 1, tmp_path / "vec", frames=256)
    assert again["finished"] == together[1]["finished"]
