"""The environments in the clients PettingZoo users already have: SuperSuit's vector envs and
Stable-Baselines3's PPO (`examples/sb3_supersuit.py`; the ``clients`` extra, which `make venv` installs),
and TorchRL's `PettingZooWrapper` (what BenchMARL builds on) with the README's recipe for the info."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.utils.wrappers import BaseParallelWrapper

_spec = importlib.util.spec_from_file_location(
    "sb3_supersuit", Path(__file__).resolve().parent.parent / "examples" / "sb3_supersuit.py"
)
example = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(example)


def _clients() -> None:
    """Skip where the ``clients`` extra is missing (`make venv` installs it, and so CI does)."""
    pytest.importorskip("supersuit")
    pytest.importorskip("stable_baselines3")


def test_sb3_ppo_trains_nav2d_through_supersuit():
    _clients()
    import torch
    from stable_baselines3 import PPO

    venv, env = example.make_vec_env("nav2d-v0", copies=2)
    assert venv.num_envs == 2 and venv.observation_space.shape == (14,) and venv.action_space.shape == (2,)
    venv.venv.reset(seed=0)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=2, verbose=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(1024)
    assert model.num_timesteps >= 1024
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters()))
    result = example.evaluate(model, env, episodes=1)
    assert result["robot"]["episodes"] == 1
    venv.close()


def test_the_kitchen_pads_its_robots_to_one_space_for_supersuit():
    _clients()
    from tltl_bench.envs import make

    plain = make("cook_serve-v0", backend="path")
    assert {a: plain.observation_space(a).shape for a in plain.possible_agents} == {
        "jaco": (78,),
        "baxter": (62,),
    }
    venv, _ = example.make_vec_env("cook_serve-v0", copies=1, backend="path")
    assert venv.num_envs == 2 and venv.observation_space.shape == (78,) and venv.action_space.shape == (7,)
    assert venv.reset().shape == (2, 78)
    for _ in range(5):
        obs, reward, _done, infos = venv.step(np.stack([venv.action_space.sample() for _ in range(2)]))
        assert obs.shape == (2, 78) and np.isfinite(reward).all() and len(infos) == 2
        assert np.all(obs[1, 62:] == 0)  # Baxter's 62 features, padded with zeros
    venv.close()


def _numeric(infos: dict) -> dict:
    return {a: {k: v for k, v in i.items() if not isinstance(v, str)} for a, i in infos.items()}


class NumericInfo(BaseParallelWrapper):
    """The README's recipe for TorchRL's `PettingZooWrapper` today: drop the string info values
    (``reward_explanation``), which it cannot put in a tensor."""

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs, _numeric(infos)

    def step(self, actions):
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        return obs, rewards, terminated, truncated, _numeric(infos)


@pytest.mark.parametrize("env_id, options", [("nav2d-v0", {}), ("cook_serve-v0", {"backend": "path"})])
@pytest.mark.parametrize("own_groups", [False, True])
def test_torchrls_pettingzoo_wrapper_takes_the_front_with_numeric_infos(env_id, options, own_groups):
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    from tltl_bench.envs import make

    env = make(env_id, **options)
    group_map = {a: [a] for a in env.possible_agents} if own_groups else None
    wrapped = PettingZooWrapper(NumericInfo(env), use_mask=True, group_map=group_map)
    check_env_specs(wrapped)
    assert sorted(wrapped.group_map) == sorted(env.possible_agents)
