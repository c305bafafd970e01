"""A suite's runs as Ray tasks: ``tltl-bench run --executor ray [--address ADDR] [--max-parallel K]``.

Each (task, method, seed) is one Ray task that calls `tltl_bench.bench.runner.run_one`, so a run on a
Ray worker writes its checkpoint and record into the runs directory exactly as it would in process,
and a finished, current record is skipped by the same rule. The directory must be one every worker
sees (a shared file system on a cluster; on one machine, any folder). A worker that dies, or a node
that is lost, has its task retried by Ray (``max_retries``), and the retried run resumes from its last
checkpoint. One run's failure does not stop the others: the driver collects them and raises
`SuiteFailed`, naming each failed run with its error, after the rest have finished.

Without ``address`` a local Ray instance is started (every core of this machine) and shut down at the
end; with it, the command joins that cluster (``ray start --head`` on one node). If Ray is already
initialised in this process, that instance is used and left running.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

MAX_RETRIES = 3
"""Ray retries of a run whose worker died (a run that raises is not retried: it would raise again)."""


class SuiteFailed(RuntimeError):
    """Some runs of a suite failed; the others finished. ``failures``: ((task, method, seed), error)."""

    def __init__(self, failures: list[tuple[tuple[str, str, int], str]], records: list[dict]) -> None:
        self.failures = failures
        self.records = records
        lines = [f"  {t} / {m} / seed {s}: {why}" for (t, m, s), why in failures]
        super().__init__(f"{len(failures)} run(s) failed:\n" + "\n".join(lines))


def _ray():
    try:
        import ray
    except ImportError:
        raise RuntimeError(
            "--executor ray needs Ray, an optional extra: pip install -e '.[ray]' (or pip install ray)"
        ) from None
    return ray


def _run_task(
    run: Callable[..., dict], job: tuple[str, str, int], runs: str, options: dict, threads: int
) -> dict:
    """One run on a Ray worker (`run`: the runner's `run_one`), with `threads` torch threads (its CPUs)."""
    import torch

    torch.set_num_threads(threads)
    task, method, seed = job
    return run(task, method, seed, runs, **options)


def _why(err: BaseException) -> str:
    cause = getattr(err, "cause", None) or err  # a RayTaskError carries the run's own exception
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[-1] if text else ''}".strip()


def run_on_ray(jobs: Sequence[tuple[tuple[str, str, int], dict, dict]], runs: str | os.PathLike, *,
               run: Callable[..., dict], address: str | None = None, max_parallel: int | None = None,
               show_progress: bool = True, max_retries: int = MAX_RETRIES) -> list[dict]:  # fmt: skip
    """Run `jobs` ((task, method, seed), `run`'s keyword arguments for it, and the Ray resources of its
    task, ``{"num_cpus": K, "num_gpus": G}``: `run` is the runner's `tltl_bench.bench.runner.run_one`,
    given rather than imported so that the runner and this module import one way) as Ray tasks, each
    with ``num_cpus`` torch threads, at most `max_parallel` at once. Returns the records in the order of
    `jobs`, or raises `SuiteFailed` (with the records that finished) once every run has ended."""
    from tqdm import tqdm

    ray = _ray()
    runs = str(Path(runs).resolve())
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        remote = ray.remote(max_retries=max_retries)(_run_task)
        pending, running = list(jobs), {}
        records: dict[tuple[str, str, int], dict] = {}
        failures: list[tuple[tuple[str, str, int], str]] = []
        limit = max(1, max_parallel or len(pending))
        bar = tqdm(total=len(pending), desc="suite (ray)", unit="run", disable=not show_progress,
                   dynamic_ncols=True)  # fmt: skip
        while pending or running:
            while pending and len(running) < limit:
                job, options, resources = pending.pop(0)
                cpus = int(resources.get("num_cpus", 1))
                task = remote.options(num_cpus=cpus, num_gpus=resources.get("num_gpus", 0))
                running[task.remote(run, job, runs, options, cpus)] = job
            bar.set_postfix_str(f"{len(running)} running, {len(pending)} queued, {len(failures)} failed")
            done, _ = ray.wait(list(running), num_returns=1)
            for ref in done:
                job = running.pop(ref)
                name = f"{job[0]} / {job[1]} / seed {job[2]}"
                try:
                    rec = ray.get(ref)
                except Exception as err:  # the run's own error, or its worker's death after the retries
                    failures.append((job, _why(err)))
                    bar.write(f"{name}: failed ({failures[-1][1]})")
                else:
                    records[job] = rec
                    summary = ", ".join(f"{a} {r['success_rate']:.0%}" for ev in rec["evaluation"]
                                        for a, r in ev["agents"].items())  # fmt: skip
                    bar.write(f"{name}: success {summary}")
                bar.update(1)
        bar.close()
    finally:
        if started:
            ray.shutdown()
    finished = [records[j] for j, _, _ in jobs if j in records]
    if failures:
        raise SuiteFailed(failures, finished)
    return finished
