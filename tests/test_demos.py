"""Expert demonstrations: the nav2d expert succeeds, a dataset round-trips, the `demos` command."""

from __future__ import annotations

import json

import pytest
import torch

from tltl_bench.algos.demos import DEMO_FORMAT, data_sha256, load_demos, record_demos
from tltl_bench.cli import main

KEYS = {
    "observation", "action", "fspa_state", "episode", "step", ("next", "observation"), ("next", "fspa_state"),
    ("next", "reward"), ("next", "done"), ("next", "terminated"), ("next", "truncated"),
    ("next", "shield_correction"),
}  # fmt: skip


@pytest.fixture(scope="module")
def nav2d_demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "nav2d"
    return record_demos("nav2d-v0", 6, seed=3, path=path), path


def test_the_nav2d_expert_succeeds_and_only_successes_are_kept(nav2d_demos):
    demos, _ = nav2d_demos
    meta = demos.meta["agents"]["robot"]
    assert meta["kept"] == 6 and meta["tried"] >= 6 and demos.meta["complete"]
    assert meta["tried"] <= 8  # the expert rarely fails
    assert len(meta["robustness"]) == 6 and all(r > 0 for r in meta["robustness"])
    data = demos.data["robot"]
    assert set(data.keys(include_nested=True, leaves_only=True)) == KEYS
    assert data["episode"].unique().tolist() == list(range(6))
    # every kept episode ends once, accepted (C reached after A or B): the last q is accepting
    ends = data["next", "done"]
    assert int(ends.sum()) == 6 and bool(data["next", "terminated"][ends].all())
    assert data["observation"].shape[-1] == 14 and data["action"].abs().max() <= 1.0
    # transitions chain: s_{t+1} of one step is s_t of the next within an episode
    same = data["episode"][1:] == data["episode"][:-1]
    assert torch.equal(data["next", "observation"][:-1][same], data["observation"][1:][same])


def test_a_dataset_round_trips_with_its_meta_data(nav2d_demos):
    demos, path = nav2d_demos
    loaded = load_demos(path)
    assert loaded.meta["format"] == DEMO_FORMAT and loaded.meta["env_id"] == "nav2d-v0"
    assert loaded.meta["seed"] == 3 and loaded.meta["data_sha256"] == data_sha256(demos.data)
    for key in KEYS:
        assert torch.equal(loaded.data["robot"].get(key), demos.data["robot"].get(key)), key
    meta = json.loads((path / "meta.json").read_text())
    assert {"torch", "torchrl", "tensordict"} <= set(meta["versions"])


def test_a_tampered_dataset_is_refused(nav2d_demos, tmp_path):
    import shutil

    from tensordict import TensorDict

    _, path = nav2d_demos
    copy = tmp_path / "copy"
    shutil.copytree(path, copy)
    td = TensorDict.load_memmap(copy / "data", mode="r+")
    td["robot", "action"][0] += 0.5
    with pytest.raises(ValueError, match="sha256"):
        load_demos(copy)
    with pytest.raises(FileNotFoundError):
        load_demos(tmp_path / "nothing")


def test_the_same_seed_records_the_same_demonstrations(nav2d_demos):
    demos, _ = nav2d_demos
    again = record_demos("nav2d-v0", 6, seed=3)
    assert data_sha256(again.data) == data_sha256(demos.data)


def test_noise_changes_the_actions():
    clean = record_demos("nav2d-v0", 2, seed=0)
    noisy = record_demos("nav2d-v0", 2, seed=0, noise=0.3)
    assert not torch.equal(clean.data["robot"]["action"][:5], noisy.data["robot"]["action"][:5])


def test_the_kitchen_expert_records_both_robots_on_the_path_backend():
    demos = record_demos("cook_serve-v0", 1, seed=0, num_envs=2, max_tries=2)
    assert set(demos.agents) == {"jaco", "baxter"}
    for a in demos.agents:
        # tried counts the episodes examined until the agent had enough: the path-level expert succeeds
        # (64/64 on both tasks, tests/test_kitchen_expert.py), so one episode is kept of at most two
        meta = demos.meta["agents"][a]
        assert (
            meta["kept"] == 1 and 1 <= meta["tried"] <= 2 and demos.meta["env_options"]["backend"] == "path"
        )
        assert demos.kept(a) and all(r > 0 for r in meta["robustness"])
        data = demos.data[a]
        assert data["action"].shape[-1] == 7 and int(data["next", "done"].sum()) == 1


def test_the_demos_command_records_and_reports(capsys, tmp_path):
    out = tmp_path / "d"
    assert main(["demos", "nav2d-v0", "--episodes", "2", "--seed", "1", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "robot: kept 2/2" in text and f"wrote {out}" in text
    demos = load_demos(out)
    assert demos.meta["command"].startswith("tltl-bench demos nav2d-v0") and demos.kept("robot") == 2


def test_the_demos_command_rejects_an_unknown_env_plainly(capsys):
    assert main(["demos", "nav2d-v9", "--episodes", "2"]) == 2
    err = capsys.readouterr().err
    assert "no scripted expert for 'nav2d-v9'" in err and "nav2d-v0" in err and "Traceback" not in err
    assert main(["demos", "nav2d-v0", "--episodes", "0"]) == 2
