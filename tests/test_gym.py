"""The Gymnasium registration of the single-agent environments (`tltl_bench.gym`)."""

from __future__ import annotations

import subprocess
import sys

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import tltl_bench.gym  # registers tltl_bench/nav2d-v0
from tltl_bench.envs import make_parallel_env


@pytest.mark.parametrize("options", [{}, {"shield": False, "knowledge": False}])
def test_gymnasium_make_gives_nav2d_and_it_passes_gymnasiums_checker(options):
    env = gymnasium.make("tltl_bench/nav2d-v0", **options)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and {"fspa_state", "accepted", "violation"} <= set(info)
    env.close()


def test_the_gymnasium_env_steps_as_the_pettingzoo_front_does():
    gym_env = gymnasium.make("tltl_bench/nav2d-v0").unwrapped
    front = make_parallel_env("nav2d-v0")
    obs, _ = gym_env.reset(seed=3)
    ref, _ = front.reset(seed=3)
    np.testing.assert_array_equal(obs, ref["robot"])
    rng = np.random.default_rng(0)
    for _ in range(60):
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        obs, reward, terminated, truncated, info = gym_env.step(action)
        ref, rewards, term, trunc, infos = front.step({"robot": action})
        np.testing.assert_array_equal(obs, ref["robot"])
        assert (reward, terminated, truncated) == (rewards["robot"], term["robot"], trunc["robot"])
        assert info["fspa_state"] == infos["robot"]["fspa_state"]
        if terminated or truncated:
            break


def test_a_start_state_is_given_as_for_the_front_without_the_agents_name():
    env = gymnasium.make("tltl_bench/nav2d-v0").unwrapped
    _, info = env.reset(seed=0, options={"fspa_state": 1})
    _, ref = make_parallel_env("nav2d-v0").reset(seed=0, options={"fspa_state": {"robot": 1}})
    assert info["fspa_state"] == ref["robot"]["fspa_state"] == 1


def test_a_two_agent_environment_is_refused_with_a_pointer_to_pettingzoo():
    with pytest.raises(ValueError, match="PettingZoo"):
        tltl_bench.gym.SingleAgentEnv("cook_serve-v0", backend="path")


def test_no_run_imports_the_gymnasium_module(tmp_path):
    # What keeps tltl_bench/gym.py out of a record's fingerprint (records.NOT_NUMBERS).
    code = (
        "import sys\n"
        "from tltl_bench.bench.runner import Suite, run_suite\n"
        f"run_suite(Suite('t', '', ('nav2d',), ('ppo-fspa-cbf-kb',), (0,)), {str(tmp_path)!r}, frames=256, "
        "show_progress=False)\n"
        "print('IMPORTED' if 'tltl_bench.gym' in sys.modules else 'NOT IMPORTED')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=600, check=True
    )
    assert out.stdout.strip().splitlines()[-1] == "NOT IMPORTED"
