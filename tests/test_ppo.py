"""PPO on nav2d with a tiny budget, resuming a killed run, and the method files of `baselines/`."""

from __future__ import annotations

import math
from dataclasses import asdict

import pytest
import torch

from tltl_bench.algos import MethodConfig, PPOConfig, list_methods, load_method, train_ppo
from tltl_bench.algos.ppo import progress_shaping, steps_to_acceptance
from tltl_bench.envs.torchrl import make_torch_env

ABLATIONS = {
    "ppo-fspa": (False, False),
    "ppo-fspa-cbf": (True, False),
    "ppo-fspa-kb": (False, True),
    "ppo-fspa-cbf-kb": (True, True),
}
AGENT_METRICS = {
    "return", "success", "episodes", "cbf_min", "shield_interventions", "shield_correction", "qp_fallbacks",
    "violations", "loss_objective", "loss_critic", "episodes_from_start", "success_from_start",
    "progress_from_start",
}  # fmt: skip


def tiny(frames: int = 3 * 128) -> PPOConfig:
    return PPOConfig(
        frames=frames, num_envs=8, frames_per_batch=128, hidden=(32, 32), epochs=2, minibatch=64, norm_steps=4
    )


class Killed(Exception):
    pass


def test_a_tiny_run_completes_and_reports_metrics():
    seen = []
    result = train_ppo(
        "nav2d-v0", {"shield": True, "knowledge": True, "horizon": 10}, tiny(), 0, on_iteration=seen.append
    )
    assert [m["iteration"] for m in seen] == [1, 2, 3] and result.history == seen
    assert result.frames == 3 * 128 and seen[-1]["frames"] == 3 * 128
    for m in seen:
        assert m["wall_time"] > 0 and set(m["agents"]["robot"]) >= AGENT_METRICS
    robot = seen[-1]["agents"]["robot"]
    assert robot["episodes"] > 0 and 0.0 <= robot["success"] <= 1.0 and math.isfinite(robot["return"])
    assert robot["cbf_min"] > 0 and robot["violations"] == 0  # the shield is on
    # half the starts are the curriculum's (``curriculum = 0.5``); the others count as from the task's start
    assert 0 < robot["episodes_from_start"] < robot["episodes"]
    assert 0.0 <= robot["progress_from_start"] <= 1.0
    action = result.act("robot", torch.zeros(5, 14))
    assert action.shape == (5, 2) and bool((action.abs() <= 1).all())
    assert torch.allclose(result.act("robot", torch.zeros(14)), action[0], atol=1e-6)  # deterministic


def test_a_tiny_run_on_the_path_kitchen_trains_both_agents():
    config = tiny(2 * 128)
    config.progress_bonus = 5.0
    result = train_ppo("cook_serve-v0", {"backend": "path", "horizon": 10}, config, 0)
    assert result.agents == ("jaco", "baxter") and result.frames == 2 * 128
    core = make_torch_env("cook_serve-v0", backend="path", num_envs=1).core
    for agent in result.agents:
        assert set(result.history[-1]["agents"][agent]) >= AGENT_METRICS
        action = result.act(agent, torch.zeros(2, core.obs_dim(agent)))
        assert action.shape == (2, core.world.action_dim[agent])


def test_without_the_shield_nothing_is_corrected_and_violations_end_episodes():
    seen = []
    train_ppo(
        "nav2d-v0",
        {"shield": False, "knowledge": True, "horizon": 50},
        tiny(2 * 128),
        1,
        on_iteration=seen.append,
    )
    for m in seen:
        robot = m["agents"]["robot"]
        assert robot["shield_interventions"] == 0.0 and robot["shield_correction"] == 0.0
        assert robot["qp_fallbacks"] == 0 and robot["episodes"] >= robot["violations"]
    # each violation ends its episode there: the step that enters the trap is done and terminated,
    # and the environment starts anew from the task's start
    env = make_torch_env("nav2d-v0", num_envs=64, shield=False, knowledge=True, horizon=50, seed=0)
    data = env.rollout(50, break_when_any_done=False)
    nxt = data["next", "robot"]
    violated = nxt["info", "violated"].reshape(-1)
    assert int(violated.sum()) > 0  # random actions do hit an obstacle
    assert bool(nxt["done"].reshape(-1)[violated].all()) and bool(
        nxt["terminated"].reshape(-1)[violated].all()
    )
    dist = steps_to_acceptance(env.core.runtimes["robot"].compiled)  # inf: the trap
    assert bool(torch.isinf(dist[nxt["info", "fspa_state"].reshape(-1)[violated]]).all())


def test_the_progress_bonus_pays_per_fspa_edge_gained_towards_acceptance():
    env = make_torch_env("nav2d-v0", num_envs=4, knowledge=True)
    dist = steps_to_acceptance(env.core.runtimes["robot"].compiled)
    assert dist.tolist() == [2.0, 1.0, 0.0, math.inf]  # q0 -A|B-> q1 -C-> q2 (accepting), 3 the trap
    data = env.rollout(2, break_when_any_done=False)[:, :1]
    q_t = torch.tensor([0, 0, 1, 1])
    q_next = torch.tensor([1, 0, 2, 3])  # progress, stay, acceptance, violation
    data.set(("robot", "info", "fspa_state"), q_t.reshape(4, 1, 1))
    data.set(("next", "robot", "info", "fspa_state"), q_next.reshape(4, 1, 1))
    term = progress_shaping(data, "robot", dist, 5.0)
    assert term.shape == data["next", "robot", "reward"].shape
    assert term.flatten().tolist() == [5.0, 0.0, 5.0, 0.0]


def test_a_killed_run_resumes_from_its_checkpoint(tmp_path):
    path = tmp_path / "run.pt"
    options = {"shield": False, "knowledge": True, "horizon": 10}

    def kill_after_two(metrics):
        if metrics["iteration"] == 2:
            raise Killed

    with pytest.raises(Killed):
        train_ppo("nav2d-v0", options, tiny(4 * 128), 3, checkpoint_path=path, on_iteration=kill_after_two)
    assert path.exists() and not list(tmp_path.glob("*.tmp"))
    seen = []
    result = train_ppo("nav2d-v0", options, tiny(4 * 128), 3, checkpoint_path=path, on_iteration=seen.append)
    assert [m["iteration"] for m in seen] == [3, 4]
    assert result.frames == 4 * 128 and [m["iteration"] for m in result.history] == [1, 2, 3, 4]
    assert result.history[-1]["wall_time"] >= result.history[1]["wall_time"]
    # a finished run returns at once with the same policy
    again = train_ppo("nav2d-v0", options, tiny(4 * 128), 3, checkpoint_path=path)
    obs = torch.rand(3, 14)
    assert again.frames == result.frames and torch.equal(again.act("robot", obs), result.act("robot", obs))
    # a bigger budget continues the run; another seed is another run
    more = train_ppo("nav2d-v0", options, tiny(5 * 128), 3, checkpoint_path=path)
    assert more.frames == 5 * 128 and len(more.history) == 5
    with pytest.raises(ValueError, match="another run"):
        train_ppo("nav2d-v0", options, tiny(5 * 128), 4, checkpoint_path=path)


def test_the_four_ablations_load_and_differ_only_in_their_toggles():
    assert set(ABLATIONS) <= set(list_methods())
    methods = {name: load_method(name) for name in ABLATIONS}
    for name, (shield, knowledge) in ABLATIONS.items():
        m = methods[name]
        assert isinstance(m, MethodConfig) and m.name == name and m.algorithm == "ppo"
        assert m.env_options() == {"shield": shield, "knowledge": knowledge}
        assert m.supports("nav2d-v0") and m.supports("nav2d") and not m.supports("nav2d-v9")
    for task in (None, "nav2d", "cook_serve"):
        configs = [asdict(m.config(task)) for m in methods.values()]
        assert all(c == configs[0] for c in configs)  # the same budget and hyperparameters, per task
    kitchen = methods["ppo-fspa"].trainer("cook_serve").config
    assert kitchen.num_envs == 2048 and kitchen.frames > methods["ppo-fspa"].config().frames
    assert methods["ppo-fspa"].config(frames=1000).frames == 1000  # a suite may set the budget
    trainer = methods["ppo-fspa"].trainer("nav2d", frames=2000)
    assert trainer.config.frames == 2000 and trainer.describe()["hyperparameters"]["hidden"] == [64, 64]


def test_the_papers_configuration_is_a_method_of_its_own():
    paper, default = load_method("ppo-fspa-cbf-kb-paper"), load_method("ppo-fspa-cbf-kb")
    assert paper.env_options() == default.env_options()
    for task in (None, "cook_serve"):
        c = paper.config(task)
        assert (c.hidden, c.epochs, c.minibatch, c.lr) == ((400, 300, 200, 100), 5, 128, 3e-4)
        assert (c.curriculum, c.progress_bonus) == (
            default.config(task).curriculum,
            default.config(task).progress_bonus,
        )
        assert (c.curriculum_mix, default.config(task).curriculum_mix) == ("uniform", "adaptive")


def test_other_toml_files_beside_the_methods_are_not_methods(tmp_path):
    (tmp_path / "suites.toml").write_text('[quick]\ntasks = ["nav2d"]\n')
    (tmp_path / "mine.toml").write_text(
        'algorithm = "ppo"\n[env]\nshield = true\nknowledge = false\n[ppo]\nframes = 64\n'
    )
    assert list_methods(tmp_path) == ["mine"]
    assert load_method("mine", tmp_path).config().frames == 64
    with pytest.raises(KeyError, match="known methods: mine"):
        load_method("suites", tmp_path)


def test_an_unknown_method_lists_the_known_ones():
    with pytest.raises(KeyError, match="ppo-fspa-cbf-kb") as err:
        load_method("ppo-fspa-cbf-bk")
    assert "Did you mean 'ppo-fspa-cbf-kb'" in str(err.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('algorithm = "sac"\n[env]\nshield = true\nknowledge = true\n', "algorithm"),
        ('algorithm = "ppo"\n[env]\nshield = true\n', "missing"),
        ('algorithm = "ppo"\n[env]\nshield = 1\nknowledge = true\n[ppo]\nframes = 10\n', "true or false"),
        ('algorithm = "ppo"\n[env]\nshield = true\nknowledge = true\n[ppo]\nframes = 10\nlr_ = 1\n', "lr_"),
        (
            'algorithm = "ppo"\n[env]\nshield = true\nknowledge = true\n[ppo]\nframes = 10\nframes_per_batch = 100\n',
            "multiple",
        ),
        ('algorithm = "ppo"\nseeds = 3\n[env]\nshield = true\nknowledge = true\n', "seeds"),
        (
            'algorithm = "ppo"\n[env]\nshield = true\nknowledge = true\n[ppo]\nframes = 10\n'
            "[ppo.per_task.nav2d]\nlrr = 1\n",
            r"per_task.nav2d\] keys \['lrr'\]",
        ),
        (
            'algorithm = "ppo"\n[env]\nshield = true\nknowledge = true\n[ppo]\nframes = 10\n'
            "[ppo.per_task.nav2d]\nframes_per_batch = 100\n",
            r"per_task.nav2d\] table",
        ),
    ],
)
def test_a_malformed_method_file_is_refused_with_the_reason(tmp_path, text, message):
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(ValueError, match=message):
        load_method("bad", directory=tmp_path)


def test_a_checkpoint_of_another_run_is_refused_with_what_differs(tmp_path):
    from tltl_bench.algos.checkpoint import open_checkpoint
    from tltl_bench.algos.ppo import CHECKPOINT_VERSION

    path = tmp_path / "checkpoint.pt"
    key = {"env_id": "nav2d-v0", "config": {"lr": 1e-3, "epochs": 2}, "seed": 0}
    torch.save({"version": CHECKPOINT_VERSION, "key": {**key, "config": {"lr": 3e-4, "epochs": 2}}}, path)
    with pytest.raises(ValueError, match=r"config\.lr: 0\.0003 there, 0\.001 here.*delete it") as err:
        open_checkpoint(path, key, CHECKPOINT_VERSION)
    assert getattr(err.value, "user_error", False) and "epochs" not in str(err.value)
    assert open_checkpoint(tmp_path / "none.pt", key, CHECKPOINT_VERSION)[1] is None


def test_a_method_file_sets_the_shields_rate_and_margins(tmp_path):
    path = tmp_path / "slow-shield.toml"
    path.write_text(
        'name = "slow-shield"\nalgorithm = "ppo"\n[env]\nshield = true\nknowledge = true\n'
        "[env.shield_options]\nalpha = 0.25\nmargin = 0.02\n[ppo]\nframes = 1024\n"
    )
    method = load_method("slow-shield", tmp_path)
    options = method.env_options({"horizon": 10, "shield": False})
    assert options == {"horizon": 10, "shield": True, "knowledge": True, "alpha": 0.25,
                       "shield_options": {"margin": 0.02}}  # fmt: skip
    from tltl_bench.envs import make

    core = make("nav2d-v0", **options)
    assert core.runtimes["robot"].shield.config.alpha == 0.25
    path.write_text(path.read_text().replace("alpha = 0.25", "alpha = 1.5"))
    with pytest.raises(ValueError, match="alpha"):
        load_method("slow-shield", tmp_path)
