"""The environments in the clients PettingZoo users already have: SuperSuit's vector envs and
Stable-Baselines3's PPO (`examples/sb3_supersuit.py`; the ``clients`` extra, which `make venv` installs),
and TorchRL's `PettingZooWrapper` (what BenchMARL builds on), which takes the front as it is."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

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
    from tltl_bench.envs import make_parallel_env

    plain = make_parallel_env("cook_serve-v0", backend="path")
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


@pytest.mark.parametrize("env_id, options", [("nav2d-v0", {}), ("cook_serve-v0", {"backend": "path"})])
@pytest.mark.parametrize("own_groups", [False, True])
def test_torchrls_pettingzoo_wrapper_takes_the_front_as_it_is(env_id, options, own_groups):
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    from tltl_bench.envs import make_parallel_env

    env = make_parallel_env(env_id, **options)
    group_map = {a: [a] for a in env.possible_agents} if own_groups else None
    wrapped = PettingZooWrapper(env, use_mask=True, group_map=group_map)
    check_env_specs(wrapped)
    assert sorted(wrapped.group_map) == sorted(env.possible_agents)
    rollout = wrapped.rollout(40)  # the info's shapes hold over many steps, states changing or not
    assert rollout.batch_size[0] > 1


@pytest.mark.parametrize("env_id, options", [("nav2d-v0", {}), ("cook_serve-v0", {"backend": "path"})])
def test_every_info_value_is_a_number_or_an_array_and_the_reward_is_explained_on_demand(env_id, options):
    from tltl_bench.envs import make_parallel_env

    env = make_parallel_env(env_id, **options)
    with pytest.raises(ValueError, match="before the first reset"):
        env.explain(env.possible_agents[0])
    _, infos = env.reset(seed=0)
    for agent in env.possible_agents:
        assert env.explain(agent).startswith(f"q{infos[agent]['fspa_state']} at reset")
    width = {a: infos[a]["cbf_values"].shape for a in env.possible_agents}
    rng = np.random.default_rng(0)
    for _ in range(20):
        actions = {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32) for a in env.agents}
        _, _, _, _, infos = env.step(actions)
        for agent, info in infos.items():
            assert all(isinstance(v, (bool, int, float, np.ndarray)) for v in info.values()), info
            assert info["cbf_values"].dtype == np.float32 and info["cbf_values"].shape == width[agent]
            text = env.explain(agent)
            assert isinstance(text, str) and text.startswith("q")
    with pytest.raises(ValueError, match="unknown agent"):
        env.explain("chef")


def test_no_run_steps_the_pettingzoo_front(tmp_path):
    # What keeps tltl_bench/envs/pettingzoo.py, fast.py and kitchen/path_model.py out of a record's fingerprint (records.NOT_NUMBERS): a
    # nav2d run of PPO and of the random floor, and the kitchen's batched TorchRL env at N = 1, with the front's
    # reset and step made to fail.
    import subprocess
    import sys

    code = (
        "from tltl_bench.envs import pettingzoo\n"
        "def refuse(*args, **kwargs):\n"
        "    raise AssertionError('a run stepped the PettingZoo front')\n"
        "pettingzoo.SpecParallelEnv.reset = pettingzoo.SpecParallelEnv.step = refuse\n"
        "from tltl_bench.envs import fast\n"
        "fast.FastStep.__init__ = fast.FastStep.step = refuse\n"
        "from tltl_bench.envs.kitchen import path_model\n"
        "path_model.PathKitchenModel.__init__ = refuse\n"
        "from tltl_bench.bench.runner import Suite, run_suite\n"
        "from tltl_bench.envs.torchrl import make_torch_env\n"
        f"run_suite(Suite('t', '', ('nav2d',), ('ppo-fspa-cbf-kb',), (0,)), {str(tmp_path)!r}, frames=256, "
        "show_progress=False)\n"
        f"run_suite(Suite('t', '', ('nav2d',), ('random',), (0,)), {str(tmp_path)!r}, show_progress=False)\n"
        "env = make_torch_env('cook_serve-v0', num_envs=1, backend='path')\n"
        "env.rollout(3)\n"
        "print('NOT STEPPED')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "NOT STEPPED"
