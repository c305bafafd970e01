"""The runner on Ray (`tltl-bench run --executor ray`): a local Ray instance of 2 CPUs runs a tiny suite
with the same results as in process; a failed run is reported while the others finish; a run whose
worker is killed mid-way resumes from its checkpoint and finishes with a complete record."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest

ray = pytest.importorskip("ray")

from tltl_bench.bench.ray_executor import SuiteFailed  # noqa: E402
from tltl_bench.bench.runner import Suite, run_suite  # noqa: E402

TINY = Suite("tiny", "", ("nav2d",), ("ppo-fspa-cbf-kb", "ppo-fspa"), (0, 1))


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def _evaluations(records: list[dict]) -> dict:
    return {(r["method"], r["seed"]): [(e["label"], e["agents"]) for e in r["evaluation"]] for r in records}


def test_a_suite_on_ray_gives_what_it_gives_in_process(local_ray, tmp_path):
    on_ray = run_suite(TINY, tmp_path / "ray", frames=256, show_progress=False, executor="ray")
    local = run_suite(TINY, tmp_path / "local", frames=256, show_progress=False)
    assert len(on_ray) == 4 and all(r["status"] == "done" for r in on_ray)
    assert _evaluations(on_ray) == _evaluations(local)
    again = run_suite(TINY, tmp_path / "ray", frames=256, show_progress=False, executor="ray")
    assert [r["finished"] for r in again] == [r["finished"] for r in on_ray]  # finished runs are skipped


def test_a_failed_run_is_reported_and_the_others_finish(local_ray, tmp_path):
    runs = tmp_path / "runs"
    broken = runs / "nav2d" / "ppo-fspa-cbf-kb" / "seed1"
    run_suite(Suite("one", "", ("nav2d",), ("ppo-fspa-cbf-kb",), (1,)), runs, frames=256, show_progress=False)
    rec = json.loads((broken / "record.json").read_text())
    rec["status"] = "running"  # a run that was killed, and whose checkpoint is unreadable
    (broken / "record.json").write_text(json.dumps(rec))
    (broken / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SuiteFailed) as failed:
        run_suite(TINY, runs, frames=256, show_progress=False, executor="ray")
    assert [job for job, _ in failed.value.failures] == [("nav2d", "ppo-fspa-cbf-kb", 1)]
    assert "ppo-fspa-cbf-kb / seed 1" in str(failed.value)
    assert len(failed.value.records) == 3 and all(r["status"] == "done" for r in failed.value.records)


def test_a_run_whose_worker_is_killed_resumes_from_its_checkpoint(local_ray, tmp_path):
    runs = tmp_path / "runs"
    one = Suite("one", "", ("nav2d",), ("ppo-fspa-cbf-kb",), (0,))
    rec_path = runs / "nav2d" / "ppo-fspa-cbf-kb" / "seed0" / "record.json"
    out: dict = {}
    driver = threading.Thread(target=lambda: out.update(records=run_suite(
        one, runs, frames=16_384 * 8, show_progress=False, executor="ray")))  # fmt: skip
    driver.start()
    deadline = time.time() + 120
    while time.time() < deadline:  # the run has checkpointed at least once
        if rec_path.exists() and len(json.loads(rec_path.read_text()).get("curves", [])) >= 2:
            break
        time.sleep(0.2)
    else:
        pytest.fail("the run never checkpointed")
    busy = _task_workers()  # Ray names a worker's process after the task it runs
    assert busy, "found no worker running the run"
    killed_at = len(json.loads(rec_path.read_text())["curves"])
    os.kill(busy[0], signal.SIGKILL)
    driver.join(timeout=300)
    assert not driver.is_alive()
    (record,) = out["records"]
    assert record["status"] == "done" and record["curves"][-1]["frames"] == 16_384 * 8
    frames = [c["frames"] for c in record["curves"]]
    assert frames == sorted(set(frames)) == [16_384 * (i + 1) for i in range(8)]  # whole, in order
    assert killed_at < 8 and record["evaluation"]


def _threads_of_the_run(task, method, seed, runs, **options) -> dict:
    import torch

    return {"job": (task, method, seed), "threads": torch.get_num_threads(), "evaluation": []}


def test_each_run_gets_the_resources_its_method_asks_for(local_ray, tmp_path):
    import sys

    from ray import cloudpickle

    from tltl_bench.bench.ray_executor import run_on_ray

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this file
    jobs = [(("nav2d", "a", 0), {}, {"num_cpus": 2, "num_gpus": 0}), (("nav2d", "b", 0), {}, {"num_cpus": 1})]
    records = run_on_ray(jobs, tmp_path, run=_threads_of_the_run, show_progress=False)
    assert [(r["job"][1], r["threads"]) for r in records] == [("a", 2), ("b", 1)]


def test_a_methods_resources_are_read_and_checked(monkeypatch):
    from tltl_bench.algos.config import MethodConfig

    base = {
        "name": "x",
        "algorithm": "random",
        "env": {"shield": False, "knowledge": False},
        "random": {"frames": 0},
    }
    method = MethodConfig.from_dict({**base, "resources": {"num_cpus": 4, "num_gpus": 0.5}})
    assert method.run_resources == {"num_cpus": 4, "num_gpus": 0.5}
    assert "resources" not in method.to_dict()  # where a run ran is not what it computed
    assert MethodConfig.from_dict(base).run_resources == {"num_cpus": 1, "num_gpus": 0}
    for bad in ({"num_cpu": 2}, {"num_cpus": 0}, {"num_cpus": 1.5}, {"num_gpus": -1}, {"num_cpus": True}):
        with pytest.raises(ValueError, match=r"\[resources\] takes num_cpus"):
            MethodConfig.from_dict({**base, "resources": bad})
    # the runner gives a Ray run its method's resources, and --cpus-per-run overrides the CPUs
    seen = []
    monkeypatch.setattr("tltl_bench.bench.ray_executor.run_on_ray",
                        lambda work, runs, **kw: seen.extend(w[2] for w in work) or [])  # fmt: skip
    asking = MethodConfig.from_dict({"name": "ppo-fspa", "algorithm": "random", "random": {"frames": 0},
                                     "env": {"shield": False, "knowledge": False}, "resources": {"num_cpus": 2}})  # fmt: skip
    monkeypatch.setattr("tltl_bench.algos.config.load_method", lambda name, directory=None: asking)
    run_suite(
        Suite("one", "", ("nav2d",), ("ppo-fspa",), (0,)), "unused", show_progress=False, executor="ray"
    )
    run_suite(Suite("one", "", ("nav2d",), ("ppo-fspa",), (0,)), "unused", show_progress=False, executor="ray",
              cpus_per_run=3)  # fmt: skip
    assert seen == [{"num_cpus": 2, "num_gpus": 0}, {"num_cpus": 3, "num_gpus": 0}]


def _task_workers() -> list[int]:
    """The pids of the Ray workers running a run (`ray_executor._run_task`) now."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    cmd = f.read().decode(errors="replace")
            except OSError:
                continue
            if cmd.startswith("ray::_run_task"):
                pids.append(int(entry))
    return pids
