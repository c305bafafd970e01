"""`tltl-bench safety`: the shield's figures are counted from each step's diagnostics, the stress scenario
really drives the robots into each other's margin, and a safety file keeps what this code has made."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import pytest
import torch

from tltl_bench.bench import safety
from tltl_bench.envs import make


def _info(cbf, intervened, correction, fallback):
    return SimpleNamespace(cbf_min=torch.tensor(cbf), shield_intervened=torch.tensor(intervened),
                           shield_correction=torch.tensor(correction), shield_fallback=torch.tensor(fallback))  # fmt: skip


def test_the_tally_counts_only_the_running_episodes():
    t = safety.Tally()
    active = torch.tensor([True, True, False])
    t.add(_info([0.02, -0.003, -1.0], [True, False, True], [0.5, 0.0, 9.0], [False, True, True]), active,
          trap=torch.tensor([False, True, True]))  # fmt: skip
    t.add(_info([math.inf, 0.01, 0.01], [True, True, True], [0.1, 0.3, 9.0], [False, False, False]),
          torch.tensor([True, True, False]), trap=torch.tensor([False, False, False]))  # fmt: skip
    s = t.summary()
    assert s["steps"] == 4 and s["traps"] == 1 and s["infeasible"] == 1
    assert s["cbf_min"] == torch.tensor(-0.003).item()  # the stopped episode's −1.0 is not counted
    assert s["intervention_rate"] == 3 / 4 and abs(s["mean_correction"] - 0.3) < 1e-6


def test_the_stress_scenario_drives_the_robots_at_each_other_and_the_path_shield_holds():
    torch.set_num_threads(1)
    out = safety.measure("stress", backend="path", episodes=2, steps=120)
    for agent, s in out["agents"].items():
        assert s["steps"] == 240 and s["episodes"] == 2, agent
        assert s["traps"] == 0 and s["cbf_min"] >= 0 and s["episodes_below_zero"] == 0, agent
        # the robots press on the Apart margin: the shield corrects most steps
        assert s["intervention_rate"] > 0.5 and s["mean_correction"] > 0.5, agent


def test_a_safety_file_keeps_the_entries_this_code_made(tmp_path):
    out, heard = tmp_path / "safety.json", []
    plan = [("random", "path", 16, 8, 20)]
    first = safety.run_plan(plan, out, command="test", echo=heard.append)
    entry = first["random/path"]
    assert entry["code"]["package"] and entry["command"] == "test" and entry["episodes"] == 16
    assert entry["options"] == safety.SCENARIO_OPTIONS == {"hold_orientation": True}  # the kitchen's rule
    assert all(s["episodes"] >= 16 and s["steps"] > 0 for s in entry["agents"].values())
    safety.run_plan(plan, out, command="test", echo=heard.append)
    assert any("kept" in h for h in heard)
    safety.run_plan([("random", "path", 24, 8, 20)], out, command="test", echo=heard.append)  # other size
    assert json.loads(out.read_text())["random/path"]["episodes"] == 24
    assert "| random | path | jaco |" in safety.format_table(json.loads(out.read_text()))


def test_the_model_error_is_measured_on_the_barriers_of_the_trap_guard():
    from tltl_bench.bench import model_error
    from tltl_bench.envs import make

    core = make("cook_serve-v0", backend="path", num_envs=1)
    for agent in core.agents:
        compiled = core.runtimes[agent].compiled
        names = {compiled.predicates[int(c)].split("(")[0] for c in model_error.barrier_columns(compiled)}
        assert {"SafeBox", "Apart"} <= names, (agent, names)
        assert not names & {"HotDogReady", "CustomerPresent", "Cooked"}, names  # the world's, not the robot's
    errors, by_family = model_error.measure("path", "expert", steps=60)
    for agent, errs in errors.items():
        assert len(errs) == 60 and all(math.isfinite(e) for e in errs), agent
        s = model_error.summarise(errs)
        assert 0.0 <= s["mean_m"] <= s["p99_m"] <= s["max_m"] < 0.05, (agent, s)
        assert {"SafeBox", "Apart"} <= set(by_family[agent])
        # each step's worst barrier is the worst of its families'
        worst = [max(f[t] for f in by_family[agent].values()) for t in range(60)]
        assert worst == pytest.approx(errs)
        # the path level follows the shield's model, both robots predicted at once: Apart is exact
        assert max(by_family[agent]["Apart"]) < 1e-4


def test_the_stress_trace_replays_an_episode_of_the_scenario():
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parent.parent / "examples" / "trace_safety.py"
    out = subprocess.run([sys.executable, str(script), "--backend", "path", "--episode", "1", "--steps", "40",
                          "--from", "30"], capture_output=True, text=True, timeout=300, check=True).stdout  # fmt: skip
    lines = [line for line in out.splitlines() if line[:4].strip().isdigit()]
    assert [int(line.split()[0]) for line in lines] == list(range(30, 40))
    # pressed together, the lowest barrier of a path robot is Apart, held at the margin
    from tltl_bench.envs.kitchen.cook_serve import shield_margins

    delta = shield_margins("path")["jaco"]["Apart"] * 1000
    apart = [float(line.split("Apart ")[1].split()[0].rstrip(",")) for line in lines if "Apart" in line]
    assert apart and all(delta - 0.05 <= v < 20.0 for v in apart), (delta, apart)
    assert min(apart) < delta + 1.0  # held at the margin, not short of it


def test_the_safety_command_runs_the_scenarios_asked_for(tmp_path, capsys):
    from tltl_bench.cli import main

    out = tmp_path / "safety.json"
    argv = [
        "safety",
        "--scenario",
        "stress",
        "--backend",
        "path",
        "--episodes",
        "1",
        "--steps",
        "20",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    data = json.loads(out.read_text())
    assert list(data) == ["stress/path"] and data["stress/path"]["episodes"] == 1
    assert data["stress/path"]["command"] == "tltl-bench " + " ".join(argv)
    assert main(["safety", "--scenario", "policy"]) == 2  # a policy needs --run
    assert "needs --run" in capsys.readouterr().err


def test_a_method_file_sets_the_shields_margin_and_rule():
    from tltl_bench.algos.config import MethodConfig

    base = {
        "name": "x",
        "algorithm": "random",
        "env": {"shield": True, "knowledge": True},
        "random": {"frames": 0},
    }
    method = MethodConfig.from_dict({**base, "env": {**base["env"], "shield_options": {
        "margin": {"jaco": 0.02, "baxter": 0.01}, "coupling": "per-agent"}}})  # fmt: skip
    assert method.env_options()["shield_options"] == {
        "margin": {"jaco": 0.02, "baxter": 0.01},
        "coupling": "per-agent",
    }
    assert "shield_options" not in MethodConfig.from_dict(base).env_options()
    core = make("cook_serve-v0", backend="path", num_envs=2, **method.env_options())
    assert (
        core.runtimes["jaco"].shield.config.margin == 0.02
        and core.runtimes["baxter"].shield.config.margin == 0.01
    )
    assert core._coupled is None  # the per-agent rule
    # a margin by predicate, for one agent or for both
    for margin, jaco in (
        ({"jaco": {"Apart": 0.02, "*": 0.01}, "baxter": 0.01}, 0.02),
        ({"Apart": 0.03, "*": 0.01}, 0.03),
    ):
        method = MethodConfig.from_dict(
            {**base, "env": {**base["env"], "shield_options": {"margin": margin}}}
        )
        core = make("cook_serve-v0", backend="path", num_envs=2, **method.env_options())
        shields = {a: core.runtimes[a].shield for a in core.agents}
        assert shields["jaco"].config.margin_of("Apart") == jaco
        assert (
            shields["jaco"].config.margin_of("SafeBox(zmin)")
            == shields["baxter"].config.margin_of("SafeBox(zmin)")
            == 0.01
        )
    with pytest.raises(ValueError, match="needs '\\*'"):  # by predicate, without the others' margin
        make("cook_serve-v0", backend="path", num_envs=2, shield_options={"margin": {"Apart": 0.02}})
    for bad, match in (
        ({"margin": -1}, "margin"),
        ({"margin": {"jaco": {"Apart": 0.02}}}, "margin"),
        ({"coupling": "both"}, "coupling"),
        ({"alpha": 1.5}, "alpha"),  # the rate may be set (`test_ppo`), within (0, 1]
        ({"rate": 0.2}, "unknown"),
    ):
        with pytest.raises(ValueError, match=match):
            MethodConfig.from_dict({**base, "env": {**base["env"], "shield_options": bad}})


def test_the_kitchens_margins_come_from_its_models_measured_error():
    from tltl_bench.envs.kitchen.cook_serve import COUPLED, MIN_MARGIN, MODEL_ERROR, shield_margins

    data = json.loads(MODEL_ERROR.read_text())
    assert data["options"] == {"backends": {}, "held": {"hold_orientation": True}}

    alpha = 0.5  # the kitchen's CBF rate: a persistent error e settles the barrier at δ − e/α

    def near(delta, p99):  # e/α rounded up to the millimetre, at least the least margin
        return max(p99 / alpha, MIN_MARGIN) <= delta < max(p99 / alpha, MIN_MARGIN) + 0.001

    for key, held in (("backends", False), ("held", True)):
        for backend in ("robosuite", "path"):
            margins = shield_margins(backend, hold_orientation=held)
            for agent, by_family in margins.items():
                fig = data[key][backend][agent]
                assert near(by_family["*"], fig["all"]["p99_m"])
                assert set(by_family) == {*fig["families"], "*"}
                for family, delta in by_family.items():
                    if family in COUPLED:  # and at least the largest error measured under either rule
                        widest = max(
                            data[k][backend][agent]["families"][family]["all"]["max_m"]
                            for k in ("backends", "held")
                        )
                        p99 = fig["families"][family]["all"]["p99_m"]
                        assert max(widest, MIN_MARGIN, p99 / alpha) <= delta, (backend, agent, family)
                        assert delta < max(widest, MIN_MARGIN, p99 / alpha) + 0.001, (backend, agent, family)
                    elif family != "*":
                        assert near(delta, fig["families"][family]["all"]["p99_m"]), (backend, agent, family)
            if backend == "path":  # each environment takes the margins of its own orientation rule
                core = make("cook_serve-v0", backend="path", num_envs=2, hold_orientation=held)
                for a in core.agents:
                    cfg = core.runtimes[a].shield.config
                    assert cfg.margin == margins[a]
                    assert cfg.margin_of("Apart") == margins[a]["Apart"]
                    assert cfg.margin_of("SafeBox(zmin)") == margins[a]["SafeBox"]
    # robosuite's rotation commands drag the grip site, which the model does not predict: the
    # margins of an environment that takes them are the wider
    free, kept = shield_margins("robosuite"), shield_margins("robosuite", hold_orientation=True)
    # (overall and on the safe box, which every motion meets; a family met only at the workspace's edge,
    # such as InReach, can measure wider with the orientation held, whose random motion reaches further)
    assert all(kept[a][f] <= free[a][f] for a in free for f in ("*", "SafeBox")), (free, kept)


def test_a_saved_policy_is_checked_with_the_observation_it_was_evaluated_with(tmp_path):
    """The policy scenario makes the kitchen with the options of the run's evaluation on that backend
    (a policy that reads goal features gets them), less those the scenario sets itself."""
    record = {
        "config": {
            "env_options": {"backend": "path", "horizon": 200, "goal_features": True, "tighten": 0.015}
        },
        "evaluation": [
            {
                "label": "robosuite",
                "options": {
                    "backend": "robosuite",
                    "goal_features": True,
                    "tighten": 0.015,
                    "catch_up": 10,
                    "shield": True,
                },
            },
        ],
    }
    options = safety.run_options(record, ["robosuite", "path"])
    assert options["robosuite"] == {"goal_features": True, "tighten": 0.015, "catch_up": 10}
    assert options["path"] == {"goal_features": True, "tighten": 0.015}  # the training's, on the path
    # a run evaluated at the path level only: robosuite gets the training's, less the path level's own
    trained = {"config": {"env_options": {"backend": "path", "goal_features": True, "gain_noise": 0.25}}}
    assert safety.run_options(trained, ["robosuite", "path"]) == {
        "robosuite": {"goal_features": True},
        "path": {"goal_features": True, "gain_noise": 0.25},
    }
    core = make("cook_serve-v0", backend="path", goal_features=True)
    want = {a: core.obs_dim(a) for a in core.agents}
    seen = {}

    def policy(agent, obs):
        seen[agent] = obs.shape[1]
        return torch.zeros(obs.shape[0], 7)

    plan = [("policy", "path", 1, 1, 3)]
    data = safety.run_plan(plan, tmp_path / "safety.json", command="test", policy=policy, run="runs/x",
                           env_options=options, echo=lambda _: None)  # fmt: skip
    assert seen == want and data["policy/path/runs/x"]["options"] == options["path"]
