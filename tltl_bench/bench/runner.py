"""The benchmark runner: tasks × methods × seeds, each run resumable, each writing one JSON record.

A run lives in ``RUNS/<task>/<method>/seed<k>/``: ``record.json`` (written atomically after every
training iteration and at the end) and the trainer's checkpoint. Calling the runner again skips finished
runs and resumes unfinished ones from their checkpoint, so a killed suite loses at most one iteration; a
finished run whose task has gained an evaluation since, or changed one's options, is evaluated there
from its checkpoint. Each evaluation entry names the commit of the code that made it (``commit``), which
may be later than the record's own (the training's), and that code's fingerprint
(`tltl_bench.bench.records.fingerprint`).

A record is reused only while every part of it was made by the code of the checkout (`stale_reason`):
a record made by other code (a changed package, task file or method file) is made again from the start,
or, with ``keep_stale``, kept as it is (the leaderboard marks it).
"""

from __future__ import annotations

import functools
import inspect
import json
import shlex
import sys
import time
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from tltl_bench.algos.config import BASELINES
from tltl_bench.bench.evaluate import evaluate
from tltl_bench.bench.records import (
    _jsonable,
    commit,
    fingerprint,
    new_record,
    read_json,
    stale_parts,
    write_json_atomic,
)
from tltl_bench.bench.tasks import get_task
from tltl_bench.logic.errors import closest

UNTRAINED_PROBE_TRIALS = 30
EXECUTORS = ("local", "ray")


@dataclass(frozen=True)
class Suite:
    """Tasks × methods × seeds. ``frames`` (task → budget) overrides the methods' budget for a task, and
    ``evals`` (labels of `EvalSpec`s) keeps only those evaluations (`make bench`'s kitchen run: path
    only); a later run of the same configuration without them makes the others from the checkpoint."""

    name: str
    description: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    frames: dict = field(default_factory=dict)
    evals: tuple[str, ...] | None = None


def load_suites(path: str | Path | None = None) -> dict[str, Suite]:
    data = tomllib.loads(Path(path or BASELINES / "suites.toml").read_text())
    return {
        name: Suite(
            name,
            body.get("description", ""),
            tuple(body["tasks"]),
            tuple(body["methods"]),
            tuple(int(s) for s in body["seeds"]),
            {str(k): int(v) for k, v in body.get("frames", {}).items()},
            tuple(body["evals"]) if "evals" in body else None,
        )
        for name, body in data.items()
    }


def get_suite(name: str) -> Suite:
    suites = load_suites()
    if name not in suites:
        guess = closest(name, suites)
        hint = f" Did you mean {guess!r}?" if guess else ""
        raise KeyError(f"unknown suite {name!r}; known suites: {', '.join(sorted(suites))}.{hint}")
    return suites[name]


def _curve_point(metrics: dict) -> dict:
    """A training-curve point in the record's shape: frames, wall time, and per-agent metrics."""
    agents = metrics.get("agents")
    if agents is None:  # flat {"robot/return": ...} or {"return": {...}} shapes are normalised here
        agents = {}
        for key, value in metrics.items():
            if "/" in key:
                agent, name = key.split("/", 1)
                agents.setdefault(agent, {})[name] = value
    return {"frames": int(metrics.get("frames", 0)), "wall_time": float(metrics.get("wall_time", 0.0)),
            "iteration": int(metrics.get("iteration", 0)), "agents": agents}  # fmt: skip


def check_method_tasks(method) -> None:
    """A method file's ``[<algorithm>.per_task.NAME]`` tables must name benchmark tasks (a typo would
    silently leave the task on the file's defaults)."""
    from tltl_bench.algos.config import PER_TASK
    from tltl_bench.bench.tasks import TASKS

    for name in method.hyperparameters.get(PER_TASK, {}):
        if name not in TASKS:
            guess = closest(name, TASKS)
            hint = f" Did you mean {guess!r}?" if guess else ""
            raise ValueError(
                f"method {method.name!r}: [{method.algorithm}.{PER_TASK}.{name}] names no task; "
                f"known tasks: {', '.join(sorted(TASKS))}.{hint}"
            )


def run_one(task_name: str, method_name: str, seed: int, runs: str | Path, *, frames: int | None = None,
            command: str = "", progress: Callable[[dict], None] | None = None,
            evals: Iterable[str] | None = None, eval_workers: int = 1, again: bool = False,
            keep_stale: bool = False, notice: Callable[[str], None] | None = None) -> dict:  # fmt: skip
    """Train, evaluate and record one (task, method, seed); resume or skip as the record says, and start
    over where the record was made by other code (`keep_stale`: keep it; `notice` hears which). `evals`
    keeps only the task's evaluations of those labels; `eval_workers` processes run the evaluations
    that simulate one world at a time (`evaluate`'s ``workers``). `again` makes a finished run's
    evaluations (those of `evals`, or all) again from its checkpoint with the code as it is now, as after
    a change to the evaluation's code rather than its options; each entry names the commit that made it."""
    run = _prepare(task_name, method_name, seed, runs, frames=frames, command=command, progress=progress,
                   evals=evals, eval_workers=eval_workers, again=again, keep_stale=keep_stale, notice=notice)  # fmt: skip
    if isinstance(run, dict):
        return run
    return run.finish(run.trainer.train(run.task.env_id, run.train_options, seed, **run.train_kwargs()))


def run_seeds(task_name: str, method_name: str, seeds: Iterable[int], runs: str | Path, *,
              frames: int | None = None, command: str = "", progress: Callable[[int, dict], None] | None = None,
              evals: Iterable[str] | None = None, eval_workers: int = 1, again: bool = False,
              keep_stale: bool = False, notice: Callable[[str], None] | None = None) -> list[dict]:  # fmt: skip
    """`run_one` for several seeds of one (task, method), the seeds that still train trained together
    in this process (`tltl_bench.algos.ppo_seeds.train_ppo_seeds`: the networks' passes batched over the
    seeds, each seed's numbers those of its separate run); then each seed's evaluations, one after
    another. Each seed keeps its own record and checkpoint, and each record names the seeds it was
    trained with (``vectorized_with``). `progress` hears (seed, curve point). A method that does not
    train with PPO alone (BC, GAIL, the random policy) runs its seeds one after another."""
    seeds = list(dict.fromkeys(int(s) for s in seeds))
    out: dict[int, dict] = {}
    pending: list[_Run] = []
    for seed in seeds:
        run = _prepare(task_name, method_name, seed, runs, frames=frames, command=command,
                       progress=None if progress is None else functools.partial(progress, seed), evals=evals,
                       eval_workers=eval_workers, again=again, keep_stale=keep_stale, notice=notice)  # fmt: skip
        if isinstance(run, dict):
            out[seed] = run
        else:
            pending.append(run)
    if len(pending) > 1 and pending[0].trainer.algorithm == "ppo":
        from tltl_bench.algos.ppo_seeds import train_ppo_seeds

        first = pending[0]
        together = [r.seed for r in pending]
        for r in pending:
            r.record["vectorized_with"] = together
        results = train_ppo_seeds(
            first.task.env_id, first.train_options, first.trainer.config, together,
            checkpoint_paths={r.seed: r.run_dir / "checkpoint.pt" for r in pending},
            on_iteration={r.seed: r.on_iteration for r in pending},
            on_policy={r.seed: r.hooks["on_policy"] for r in pending if "on_policy" in r.hooks},
        )  # fmt: skip
        for r in pending:
            out[r.seed] = r.finish(results[r.seed])
    else:
        for r in pending:
            out[r.seed] = r.finish(
                r.trainer.train(r.task.env_id, r.train_options, r.seed, **r.train_kwargs())
            )
    return [out[s] for s in seeds]


@dataclass
class _Run:
    """A run that trains (`_prepare`): its record, and what training and `finish` need."""

    task: object
    method: object
    seed: int
    run_dir: Path
    rec_path: Path
    record: dict
    trainer: object
    train_options: dict
    specs: tuple
    eval_workers: int
    t0: float
    progress: Callable[[dict], None] | None
    hooks: dict = field(default_factory=dict)
    takes_hooks: bool = True

    def on_iteration(self, metrics: dict) -> None:
        point = _curve_point(metrics)
        # After a resume, points past the checkpoint were recorded by the killed run: replace them.
        self.record["curves"] = [c for c in self.record["curves"] if c["frames"] < point["frames"]] + [point]
        self.record["train_seconds"] = time.perf_counter() - self.t0
        write_json_atomic(self.rec_path, self.record)
        if self.progress:
            self.progress(point)

    def train_kwargs(self) -> dict:
        return {"checkpoint_path": str(self.run_dir / "checkpoint.pt"), "on_iteration": self.on_iteration,
                **(self.hooks if self.takes_hooks else {})}  # fmt: skip

    def finish(self, result) -> dict:
        """The owed probe, the evaluations, and the finished record."""
        record = self.record
        if self.hooks and not any(p["frames"] >= result.frames for p in record.get("probes", [])):
            # a run resumed after its last checkpoint returns at once: the probe at the end is still owed
            self.hooks["on_policy"]({"iteration": len(result.history), "frames": result.frames,
                                     "wall_time": result.wall_time}, result.act)  # fmt: skip
        record["train_seconds"] = time.perf_counter() - self.t0
        _evaluations(result.act, self.specs, self.task, self.method, self.seed, record, self.rec_path,
                     self.eval_workers)  # fmt: skip
        record["status"] = "done"
        record["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        write_json_atomic(self.rec_path, record)
        return record


def _prepare(task_name: str, method_name: str, seed: int, runs: str | Path, *, frames: int | None, command: str,
             progress: Callable[[dict], None] | None, evals: Iterable[str] | None, eval_workers: int,
             again: bool, keep_stale: bool, notice: Callable[[str], None] | None) -> dict | _Run:  # fmt: skip
    """`run_one` up to its training: the finished record of a run with nothing to train (its owed
    evaluations made), or the `_Run` that trains, its record written."""
    from tltl_bench.algos.config import load_method

    task = get_task(task_name)
    method = load_method(method_name)
    check_method_tasks(method)
    if not method.supports(task_name):
        raise ValueError(f"method {method_name} does not support task {task_name}")
    run_dir = Path(runs) / task_name / method_name / f"seed{seed}"
    rec_path = run_dir / "record.json"
    trainer = method.trainer(task_name, frames=frames)
    train_options = method.env_options(task.options)
    config = {"task": task_name, "method": method.to_dict(), **trainer.describe(),
              "env_options": json.loads(json.dumps(train_options, default=_jsonable))}  # fmt: skip
    specs = task.evals
    if evals is not None:  # only these now; a later run without them makes the rest from the checkpoint
        unknown = sorted(set(evals) - {ev.label for ev in task.evals})
        if unknown:
            raise KeyError(f"task {task_name} has no evaluation {', '.join(unknown)}; it has "
                           f"{', '.join(ev.label for ev in task.evals)}")  # fmt: skip
        specs = tuple(ev for ev in task.evals if ev.label in set(evals))
    record = read_json(rec_path) if rec_path.exists() else None
    stale = stale_parts(record) if record is not None else []
    if stale:
        say = notice or (lambda text: print(text, file=sys.stderr))
        run, why = f"{task_name} / {method_name} / seed {seed}", stale[0][1]
        trained_by_other_code = any(label is None for label, _ in stale)
        again_labels = {label for label, _ in stale} & {ev.label for ev in specs}
        if keep_stale:
            say(f"{run}: kept, though made by other code ({why})")
        elif trained_by_other_code or (again_labels and not (run_dir / "checkpoint.pt").exists()):
            say(f"{run}: made again from the start ({why}; --keep-stale keeps it)")
            (run_dir / "checkpoint.pt").unlink(missing_ok=True)
            record = None
        elif again_labels:  # trained by this code: the evaluations made by other code, from the checkpoint
            say(f"{run}: evaluation(s) {', '.join(sorted(again_labels))} made again ({why})")
            record["evaluation"] = [
                e for e in record.get("evaluation") or [] if e.get("label") not in again_labels
            ]
        else:
            say(f"{run}: {why} (a run that makes that evaluation makes it again)")
    if record is not None and record.get("status") == "done" and record.get("config") == config:
        # A finished run; evaluations the task has gained since, whose options have changed since, or
        # made before trials recorded their progress, are made from its checkpoint.
        done = record.get("evaluation") or []
        missing = (
            list(specs) if again else [ev for ev in specs if not any(_current(e, ev, method) for e in done)]
        )
        checkpoint = run_dir / "checkpoint.pt"
        if not missing or not checkpoint.exists():
            return record
        result = trainer.train(task.env_id, train_options, seed, checkpoint_path=str(checkpoint))
        _evaluations(result.act, missing, task, method, seed, record, rec_path, eval_workers, again)
        return record
    if record is None or record.get("config") != config:
        checkpoint = run_dir / "checkpoint.pt"
        same_run = record is not None and _but_budget(record.get("config")) == _but_budget(config)
        if same_run and checkpoint.exists():
            record = _rebudgeted(record, config, command)  # the same run under another budget: it goes on
        else:
            if record is not None:
                checkpoint.unlink(missing_ok=True)  # another run's: it cannot be resumed
            record = new_record(task_name, method_name, seed, config, command)
    write_json_atomic(rec_path, record)
    t0 = time.perf_counter() - float(record.get("train_seconds", 0.0))
    from tltl_bench.algos.config import TRAINERS

    run = _Run(task, method, seed, run_dir, rec_path, record, trainer, train_options, specs, eval_workers, t0,
               progress)  # fmt: skip
    # A method that trains nothing (the random policy) takes no probe hook; it is probed once, at the end,
    # with `UNTRAINED_PROBE_TRIALS` trials a state, so that the probe heat maps have a floor to compare with.
    run.takes_hooks = "on_policy" in inspect.signature(TRAINERS[method.algorithm]).parameters
    if method.probe.get("every") or not run.takes_hooks:
        from tltl_bench.bench.probe import probe

        every = method.probe.get("every", 1)
        trials = method.probe.get("trials", UNTRAINED_PROBE_TRIALS)

        def on_policy(metrics: dict, act) -> None:
            done = metrics["frames"] >= trainer.config.frames
            if metrics["iteration"] % every and not done:
                return
            rows = probe(act, task.env_id, train_options, trials=trials, seed=30_000 + seed)
            point = {"iteration": metrics["iteration"], "frames": metrics["frames"],
                     "wall_time": metrics["wall_time"], "agents": rows}  # fmt: skip
            record["probes"] = [p for p in record.get("probes", []) if p["frames"] < point["frames"]] + [
                point
            ]
            write_json_atomic(rec_path, record)

        run.hooks["on_policy"] = on_policy
    return run


def _portable(arg: str) -> str:
    """A command-line argument as a record keeps it: an absolute path inside the working directory
    relative to it, so that the recorded command runs from any checkout."""
    path = Path(arg)
    if path.is_absolute():
        try:
            return str(path.relative_to(Path.cwd()))
        except ValueError:
            return arg
    return arg


def _rebudgeted(record: dict, config: dict, command: str) -> dict:
    """A run's record under another training budget: its training resumes from the checkpoint, so its
    curves, probes and training time carry on; its evaluations, of the policy at the old budget, are made
    again at the end. ``budgets`` lists each change (the frames trained by then, the new budget, the
    commit and command that went on), so the code of every part of the training is on record."""
    trained = max((c["frames"] for c in record.get("curves", [])), default=0)
    change = {"from_frames": trained, "frames": (config.get("hyperparameters") or {}).get("frames"),
              "commit": commit(), "code": fingerprint(record.get("method", "")), "command": command, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}  # fmt: skip
    return {**record, "config": config, "status": "running", "finished": None, "evaluation": [],
            "budgets": [*record.get("budgets", []), change]}  # fmt: skip


def _but_budget(config: dict | None) -> dict | None:
    """A record's configuration less the training budget (a checkpoint resumes under a larger one)."""
    if not config:
        return config
    hyper = {k: v for k, v in (config.get("hyperparameters") or {}).items() if k != "frames"}
    return {**config, "hyperparameters": hyper}


def _current(entry: dict, ev, method) -> bool:
    """Whether evaluation `entry` of a record is the one `ev` of the task makes now for `method`: the same
    label and options, with each trial's progress recorded."""
    options = json.loads(json.dumps(method.env_options(ev.options), default=_jsonable))
    return entry.get("label") == ev.label and entry.get("options") == options and _has_progress(entry)


def _has_progress(entry: dict) -> bool:
    """An evaluation entry whose trials recorded their progress (`evaluate`); older entries are re-made."""
    return all("progress" in res for res in entry.get("agents", {}).values())


def _evaluations(act, specs, task, method, seed: int, record: dict, rec_path: Path, workers: int = 1,
                 again: bool = False) -> None:  # fmt: skip
    """Evaluate policy `act` in each of `specs` into ``record["evaluation"]``, writing the record after
    each: a run killed in its evaluations (the robosuite ones take minutes each) keeps those it finished,
    and its resumption makes only the rest (an entry counts if its label and options are the spec's and
    its trials recorded their progress; with `again`, every one of `specs` is made)."""
    out = record["evaluation"] = list(record.get("evaluation") or [])  # a new record has {}
    for ev in specs:
        if not again and any(_current(e, ev, method) for e in out):
            continue
        options = method.env_options(ev.options)
        made_at, code = commit(), fingerprint(method.name)  # the code as the evaluation starts
        results = evaluate(
            act,
            ev.env_id,
            options,
            trials=ev.trials or task.trials,
            steps=task.steps,
            seed=10_000 + seed,
            batch=ev.batch,
            partner=ev.partner,
            workers=workers,
        )
        out[:] = [e for e in out if e.get("label") != ev.label]  # a stale entry of another configuration
        out.append({"label": ev.label, "env": ev.env_id, "options": options, "commit": made_at, "code": code,
                    "agents": {a: r.to_dict() for a, r in results.items()}})  # fmt: skip
        write_json_atomic(rec_path, record)


def run_suite(
    suite: Suite,
    runs: str | Path,
    *,
    tasks: Iterable[str] | None = None,
    methods: Iterable[str] | None = None,
    seeds: Iterable[int] | None = None,
    frames: int | None = None,
    show_progress: bool = True,
    eval_workers: int = 1,
    evals: Iterable[str] | None = None,
    again: bool = False,
    keep_stale: bool = False,
    executor: str = "local",
    address: str | None = None,
    max_parallel: int | None = None,
    cpus_per_run: int | None = None,
    vectorize_seeds: bool = False,
) -> list[dict]:
    """Run every (task, method, seed) of a suite (optionally narrowed; `evals`: only the evaluations of
    these labels, of those the suite makes; `again`: make finished runs' evaluations again; `keep_stale`:
    keep records made by other code, `run_one`), with a progress bar: one after another in this process
    (``executor="local"``), or as Ray tasks (``"ray"``: `tltl_bench.bench.ray_executor`, on the cluster at
    `address` or a local instance, `max_parallel` at once, each with its method's ``[resources]``, or
    `cpus_per_run` CPUs where given). `vectorize_seeds`
    (local only): the seeds of each (task, method) train together in this process (`run_seeds`)."""
    from tqdm import tqdm

    from tltl_bench.algos.config import load_method

    tasks = tuple(tasks or suite.tasks)
    methods = tuple(methods or suite.methods)
    seeds = tuple(seeds if seeds is not None else suite.seeds)
    for t in tasks:
        get_task(t)  # unknown names fail before anything runs
    for m in methods:
        check_method_tasks(load_method(m))
    command = (
        "tltl-bench " + " ".join(shlex.quote(_portable(a)) for a in sys.argv[1:]) if sys.argv[1:] else ""
    )
    jobs = [(t, m, s) for t in tasks for m in methods for s in seeds]
    if executor not in EXECUTORS:
        raise KeyError(f"unknown executor {executor!r}; known: {', '.join(EXECUTORS)}")

    def labels_of() -> tuple[str, ...] | None:
        labels = suite.evals
        if evals is not None:
            labels = tuple(e for e in (labels or evals) if e in set(evals))
        return labels

    if vectorize_seeds and executor != "local":
        raise KeyError("--vectorize-seeds trains a method's seeds together in this process: it runs with "
                       "--executor local (on Ray, each run is a task of its own)")  # fmt: skip
    if executor == "ray":
        from tltl_bench.bench.ray_executor import run_on_ray

        work = []
        for t, m, s in jobs:
            resources = load_method(m).run_resources
            if cpus_per_run is not None:
                resources["num_cpus"] = cpus_per_run
            options = {"frames": frames if frames is not None else suite.frames.get(t), "command": command,
                       "evals": labels_of(), "eval_workers": min(eval_workers, resources["num_cpus"]), "again": again,
                       "keep_stale": keep_stale}  # fmt: skip
            work.append(((t, m, s), options, resources))
        return run_on_ray(work, runs, run=run_one, address=address, max_parallel=max_parallel,
                          show_progress=show_progress)  # fmt: skip
    records = []
    if vectorize_seeds:
        bar = tqdm(total=len(jobs), desc=f"suite {suite.name}", unit="run", disable=not show_progress,
                   dynamic_ncols=True)  # fmt: skip
        for task_name in tasks:
            for method_name in methods:
                bar.set_postfix_str(f"{task_name} {method_name} seeds {', '.join(map(str, seeds))}")
                inner = tqdm(desc="  frames (all seeds)", unit="frame", leave=False, disable=not show_progress,
                             dynamic_ncols=True)  # fmt: skip
                trained: dict[int, int] = {}

                def progress(seed, point, inner=inner, trained=trained):
                    trained[seed] = point["frames"]
                    inner.n = sum(trained.values())
                    inner.refresh()

                budget = frames if frames is not None else suite.frames.get(task_name)
                recs = run_seeds(task_name, method_name, seeds, runs, frames=budget, command=command,
                                 progress=progress, evals=labels_of(), eval_workers=eval_workers, again=again,
                                 keep_stale=keep_stale, notice=bar.write)  # fmt: skip
                inner.close()
                for seed, rec in zip(seeds, recs):
                    records.append(rec)
                    bar.update(1)
                    bar.write(f"{task_name} / {method_name} / seed {seed}: success {_summary(rec)}")
        bar.close()
        return records
    bar = tqdm(jobs, desc=f"suite {suite.name}", unit="run", disable=not show_progress, dynamic_ncols=True)
    for task_name, method_name, seed in bar:
        bar.set_postfix_str(f"{task_name} {method_name} seed {seed}")
        inner = tqdm(
            desc="  frames", unit="frame", leave=False, disable=not show_progress, dynamic_ncols=True
        )

        def progress(point, inner=inner):
            inner.n = point["frames"]
            inner.refresh()

        budget = frames if frames is not None else suite.frames.get(task_name)
        rec = run_one(task_name, method_name, seed, runs, frames=budget, command=command, progress=progress,
                      evals=labels_of(), eval_workers=eval_workers, again=again, keep_stale=keep_stale,
                      notice=bar.write)  # fmt: skip
        inner.close()
        records.append(rec)
        bar.write(f"{task_name} / {method_name} / seed {seed}: success {_summary(rec)}")
    return records


def _summary(rec: dict) -> str:
    return ", ".join(
        f"{a} {r['success_rate']:.0%}" for ev in rec["evaluation"] for a, r in ev["agents"].items()
    )
