"""Method configurations: the schema in code, the values in `baselines/*.toml` (one file per method).

A method file names its algorithm, the environment toggles of the ablation and the hyperparameters::

    name = "ppo-fspa-cbf-kb"
    algorithm = "ppo"
    description = "..."
    tasks = ["*"]            # tasks it runs on: env ids or benchmark task names (fnmatch patterns)

    [env]                    # options passed to the environment
    shield = true
    knowledge = true

    [env.shield_options]     # optional: the shield's settings over the environment's defaults
    margin = 0.015           # δ in metres, or a table by agent: margin = { jaco = 0.01, baxter = 0.02 }

    [ppo]                    # PPOConfig fields (frames is the training budget)
    frames = 163_840
    ...

    [ppo.per_task.cook_serve]  # values for one benchmark task, over those above
    frames = 262_144

`load_method(name)` reads and validates one (an unknown name raises a KeyError that lists the known
ones); `list_methods()` names them all; `MethodConfig.trainer(task)` gives what the runner trains with.
The four ablations of the paper share one budget and one set of hyperparameters for every task: only
``[env]`` differs.
"""

from __future__ import annotations

import fnmatch
import re
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import ClassVar

from tltl_bench.algos.bc import BCConfig, train_bc
from tltl_bench.algos.gail import GAILConfig, train_gail
from tltl_bench.algos.ppo import PPOConfig, train_ppo
from tltl_bench.algos.random_policy import RandomConfig, train_random
from tltl_bench.logic.errors import closest

BASELINES = Path(__file__).resolve().parent.parent.parent / "baselines"
"""The folder of the method files shipped with the project."""

ALGORITHMS: dict[str, type] = {"ppo": PPOConfig, "bc": BCConfig, "gail": GAILConfig, "random": RandomConfig}
"""Algorithm name → its hyperparameter dataclass (the file's table of the same name)."""
TRAINERS = {"ppo": train_ppo, "bc": train_bc, "gail": train_gail, "random": train_random}
"""Algorithm name → its training function, ``f(env_id, env_options, config, seed, *, checkpoint_path,
on_iteration)`` returning a result with ``act(agent, obs)``."""

# GAIL's policy learner (PPO) is on-policy, but it also learns from the expert's data; BC is offline.
_ENV_ID = re.compile(r".+-v\d+")
ENV_TOGGLES = {"shield": bool, "knowledge": bool}
SHIELD_KEYS = frozenset({"alpha", "margin", "coupling", "lookahead", "fallback", "clauses", "literals"})
"""What ``[env.shield_options]`` may set: `tltl_bench.rl.shield.ShieldConfig`'s fields (``alpha``, the CBF rate,
goes to the environment's own ``alpha`` option, which also sizes the kitchen's margins)."""
"""The `ShieldConfig` fields a method file may set in ``[env.shield_options]`` (over the environment's
defaults, e.g. the kitchen's margins from its model's error); ``margin`` may be one number or a table by
agent."""
PER_TASK = "per_task"
"""The sub-table of an algorithm's table with per-task values (``[ppo.per_task.cook_serve]``)."""


@dataclass(frozen=True)
class MethodConfig:
    """One method of the benchmark: an algorithm, its environment toggles and its hyperparameters.

    Attributes:
        name: the method's name (the file's stem), e.g. ``"ppo-fspa-cbf-kb"``.
        algorithm: ``"ppo"``, ``"bc"``, ``"gail"`` or ``"random"`` (`ALGORITHMS`).
        description: one line for leaderboards.
        shield: the CBF shield corrects actions (paper: +CBF).
        knowledge: the knowledge base enters the automaton (paper: +KB).
        hyperparameters: the algorithm's table, validated by building its config.
        tasks: fnmatch patterns of the environment ids the method runs on.
        path: the file it was read from.
        probe: ``[probe]``: probe the policy FSPA state by FSPA state every ``every`` training
            iterations and at the end, with ``trials`` trials per state (`tltl_bench.bench.probe`;
            PPO only; a measurement, not a hyperparameter).
        resources: ``[resources]``: what one run of the method asks of a machine, ``num_cpus`` (an
            integer >= 1, default 1: its torch threads and evaluation workers) and ``num_gpus`` (a number
            >= 0, default 0), for the Ray executor (`tltl_bench.bench.ray_executor`). Where a run runs,
            not what it computes: not part of a run's record (`to_dict`).
    """

    name: str
    algorithm: str
    description: str
    shield: bool
    knowledge: bool
    hyperparameters: Mapping[str, object] = field(default_factory=dict)
    tasks: tuple[str, ...] = ("*",)
    path: Path | None = None

    probe: Mapping[str, int] = field(default_factory=dict)
    shield_options: Mapping[str, object] = field(default_factory=dict)
    resources: Mapping[str, float] = field(default_factory=dict)

    KEYS: ClassVar[frozenset[str]] = frozenset(
        {"name", "algorithm", "description", "tasks", "env", "probe", "resources"}
    )
    PROBE_KEYS: ClassVar[dict[str, int]] = {"every": 0, "trials": 30}
    RESOURCE_KEYS: ClassVar[dict[str, float]] = {"num_cpus": 1, "num_gpus": 0}

    def __post_init__(self) -> None:
        where = f"method {self.name!r}" + (f" ({self.path})" if self.path else "")
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"{where}: unknown algorithm {self.algorithm!r}; known: {', '.join(ALGORITHMS)}")
        for key in ENV_TOGGLES:
            if not isinstance(getattr(self, key), bool):
                raise ValueError(f"{where}: env.{key} must be true or false, got {getattr(self, key)!r}")
        bad = sorted(set(self.shield_options) - SHIELD_KEYS)
        if bad:
            raise ValueError(
                f"{where}: unknown [env.shield_options] keys {bad}; known: {', '.join(sorted(SHIELD_KEYS))}"
            )
        if self.shield_options:
            from tltl_bench.rl.shield import ShieldConfig

            margin = self.shield_options.get("margin")
            # one margin, a table by predicate (with "*"), or a table of either by agent
            by_agent = isinstance(margin, Mapping) and "*" not in margin
            for m in margin.values() if by_agent else [margin] if margin is not None else []:
                try:
                    ShieldConfig(margin=m)
                except (TypeError, ValueError):
                    raise ValueError(
                        f"{where}: env.shield_options.margin must be a number >= 0, a table of them by "
                        f'predicate with "*" for the others, or a table of either by agent, got {margin!r}'
                    ) from None
            try:
                ShieldConfig(**{k: v for k, v in self.shield_options.items() if k != "margin"})
            except (TypeError, ValueError) as err:
                raise ValueError(f"{where}: invalid [env.shield_options]: {err}") from None
        bad = sorted(set(self.probe) - set(self.PROBE_KEYS))
        if bad or not all(isinstance(v, int) and v >= 0 for v in self.probe.values()):
            raise ValueError(
                f"{where}: [probe] takes non-negative integers {sorted(self.PROBE_KEYS)}, got {dict(self.probe)}"
            )
        if self.probe and self.algorithm != "ppo":
            raise ValueError(f"{where}: [probe] works with algorithm 'ppo' only")
        bad = sorted(set(self.resources) - set(self.RESOURCE_KEYS))
        cpus, gpus = self.resources.get("num_cpus", 1), self.resources.get("num_gpus", 0)
        if (bad or isinstance(cpus, bool) or not isinstance(cpus, int) or cpus < 1
                or isinstance(gpus, bool) or not isinstance(gpus, (int, float)) or gpus < 0):  # fmt: skip
            raise ValueError(
                f"{where}: [resources] takes num_cpus (an integer >= 1) and num_gpus (a number >= 0), "
                f"got {dict(self.resources)}"
            )
        if not self.tasks or not all(isinstance(t, str) for t in self.tasks):
            raise ValueError(f"{where}: tasks must be a non-empty list of env-id patterns")
        known = {f.name for f in fields(ALGORITHMS[self.algorithm])}
        unknown = sorted(set(self.hyperparameters) - known - {PER_TASK})
        if unknown:
            raise ValueError(
                f"{where}: unknown [{self.algorithm}] keys {unknown}; known: {', '.join(sorted(known))}"
            )
        per_task = self.hyperparameters.get(PER_TASK, {})
        if not isinstance(per_task, Mapping):
            raise ValueError(
                f"{where}: [{self.algorithm}.{PER_TASK}] must be a table of tables, one per task"
            )
        for task, table in per_task.items():
            bad = sorted(set(table) - known) if isinstance(table, Mapping) else ["(not a table)"]
            if bad:
                raise ValueError(f"{where}: unknown [{self.algorithm}.{PER_TASK}.{task}] keys {bad}")
        for task in (None, *per_task):
            try:
                self.config(task=task)
            except (TypeError, ValueError) as err:
                table = self.algorithm if task is None else f"{self.algorithm}.{PER_TASK}.{task}"
                raise ValueError(f"{where}: invalid [{table}] table: {err}") from None

    @classmethod
    def from_dict(cls, data: Mapping[str, object], path: Path | None = None) -> MethodConfig:
        """Build from a parsed method file (top-level keys, ``[env]`` and the algorithm's table)."""
        name = data.get("name", path.stem if path else None)
        where = f"method file {path}" if path else "method"
        if not isinstance(name, str):
            raise ValueError(f"{where}: missing `name`")
        algorithm = data.get("algorithm")
        if algorithm not in ALGORITHMS:
            raise ValueError(
                f"{where}: `algorithm` must be one of {', '.join(ALGORITHMS)}, got {algorithm!r}"
            )
        unknown = sorted(set(data) - cls.KEYS - {algorithm})
        if unknown:
            raise ValueError(f"{where}: unknown keys {unknown}")
        env = dict(data.get("env", {}))
        shield_options = env.pop("shield_options", {})
        if not isinstance(shield_options, Mapping):
            raise ValueError(f"{where}: [env.shield_options] must be a table, got {shield_options!r}")
        extra = sorted(set(env) - set(ENV_TOGGLES))
        missing = sorted(set(ENV_TOGGLES) - set(env))
        if extra or missing:
            raise ValueError(
                f"{where}: [env] must set exactly {sorted(ENV_TOGGLES)} (extra {extra}, missing {missing})"
            )
        return cls(
            name=name,
            algorithm=algorithm,
            description=str(data.get("description", "")),
            shield=env["shield"],
            knowledge=env["knowledge"],
            hyperparameters=dict(data.get(algorithm, {})),
            tasks=tuple(data.get("tasks", ("*",))),
            path=path,
            probe={**cls.PROBE_KEYS, **dict(data["probe"])} if "probe" in data else {},
            shield_options=dict(shield_options),
            resources=dict(data.get("resources", {})),
        )

    def env_options(self, base: Mapping[str, object] | None = None) -> dict[str, object]:
        """The environment options of the ablation over `base` (a task's or an evaluation's options):
        ``shield``, ``knowledge``, ``alpha`` and ``shield_options`` where the file sets them."""
        out: dict[str, object] = {**(base or {}), "shield": self.shield, "knowledge": self.knowledge}
        shield = dict(self.shield_options)
        if "alpha" in shield:
            out["alpha"] = shield.pop("alpha")
        if shield:
            out["shield_options"] = shield
        return out

    def config(self, task: str | None = None, **overrides) -> PPOConfig | BCConfig | GAILConfig:
        """The algorithm's config from the file's table, then the task's ``[<algorithm>.per_task.<task>]``
        table (where the file has one), then `overrides` (a suite's budget: ``frames``)."""
        base = {k: v for k, v in self.hyperparameters.items() if k != PER_TASK}
        task_table = self.hyperparameters.get(PER_TASK, {}).get(task, {}) if task else {}
        values = {**base, **task_table, **overrides}
        if "frames" not in values:
            raise ValueError(f"method {self.name!r}: [{self.algorithm}] sets no `frames` budget")
        return ALGORITHMS[self.algorithm](**values)

    def supports(self, task: object) -> bool:
        """Whether the method runs on `task`: an environment id, a benchmark task's name, or a task object.

        A task object's ``name`` and ``env_id`` are both tried. A name that is an environment id (``name-vN``)
        must be registered; the method runs on it if it matches one of the method's ``tasks`` patterns.
        """
        from tltl_bench.envs import registered

        if isinstance(task, str):
            names = [task]
        else:
            names = [
                n for n in (getattr(task, "name", None), getattr(task, "env_id", None)) if isinstance(n, str)
            ]
        known = registered()
        names = [n for n in names if n in known or not _ENV_ID.fullmatch(n)]
        return any(fnmatch.fnmatchcase(n, pattern) for n in names for pattern in self.tasks)

    def trainer(self, task: object = None, *, frames: int | None = None) -> Trainer:
        """The method's trainer, with the file's budget or `frames` (a suite's override)."""
        overrides = {} if frames is None else {"frames": int(frames)}
        name = task if isinstance(task, str) or task is None else getattr(task, "name", None)
        return Trainer(self.algorithm, self.config(name, **overrides))

    @property
    def run_resources(self) -> dict[str, float]:
        """``[resources]`` with its defaults: ``{"num_cpus": ..., "num_gpus": ...}``."""
        return {**self.RESOURCE_KEYS, **self.resources}

    def to_dict(self) -> dict:
        """The method as plain data, for run records."""
        out = asdict(self)
        del out["resources"]  # where the run ran, not what it computed: the same run on any machine
        out["path"] = _portable(self.path) if self.path else None
        out["tasks"] = list(self.tasks)
        out["hyperparameters"] = _plain(asdict(self.config()))
        return out


def _portable(path: Path) -> str:
    """A method file's path as a record keeps it: relative to the project when inside it (a record is
    read on other machines), else just the file name."""
    root = Path(__file__).resolve().parent.parent.parent
    try:
        return str(Path(path).resolve().relative_to(root))
    except ValueError:
        return Path(path).name


@dataclass(frozen=True)
class Trainer:
    """An algorithm with its config: what the runner calls to train one (task, method, seed).

    Attributes:
        algorithm: ``"ppo"``, ``"bc"`` or ``"gail"``.
        config: its hyperparameters and budget.
    """

    algorithm: str
    config: PPOConfig | BCConfig | GAILConfig

    def describe(self) -> dict:
        """The algorithm and its full config, as plain data for run records."""
        return {"algorithm": self.algorithm, "hyperparameters": _plain(asdict(self.config))}

    def train(self, env_id: str, env_options: Mapping[str, object], seed: int, **kwargs):
        """Train (`train_ppo`, `train_bc`, `train_gail`); keyword arguments (``checkpoint_path``,
        ``on_iteration``) pass through."""
        return TRAINERS[self.algorithm](env_id, env_options, self.config, seed, **kwargs)


def _plain(values: dict) -> dict:
    """Hyperparameters as a record keeps them: tuples as lists, and the default device (the CPU) left
    out, so that a record made before there was a choice of device is the same run as one made now."""
    out = {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}
    if out.get("device") == "cpu":
        del out["device"]
    return out


def list_methods(directory: str | Path | None = None) -> list[str]:
    """The names of the method files in `directory` (default: the project's `baselines/`), sorted.

    A method file is a ``*.toml`` with a top-level ``algorithm``; other TOML files there (the runner's
    ``suites.toml``) are not methods.
    """
    folder = Path(directory) if directory is not None else BASELINES
    names = []
    for path in sorted(folder.glob("*.toml")):
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError):
            names.append(path.stem)  # a broken method file is still listed, and load_method says why
            continue
        if "algorithm" in data:
            names.append(path.stem)
    return names


def load_method(name: str, directory: str | Path | None = None) -> MethodConfig:
    """Read and validate the method file `name`.toml.

    Raises:
        KeyError: for an unknown name; the message lists the known methods.
        ValueError: for a file that does not fit the schema (the message names the file and the key).
    """
    folder = Path(directory) if directory is not None else BASELINES
    path = folder / f"{name}.toml"
    known = list_methods(folder)
    if name not in known:
        guess = closest(name, known)
        hint = f" Did you mean {guess!r}?" if guess else ""
        raise KeyError(f"unknown method {name!r}; known methods: {', '.join(known) or '(none)'}.{hint}")
    with path.open("rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"method file {path}: {err}") from None
    method = MethodConfig.from_dict(data, path)
    if method.name != name:
        raise ValueError(
            f"method file {path}: `name` is {method.name!r}, expected {name!r} (the file's stem)"
        )
    return method


def load_policy(checkpoint_path: str | Path, algorithm: str, hyperparameters: Mapping[str, object]):
    """The trained policy of a saved run (`TrainResult`, whose ``act`` is the deterministic policy) from
    its checkpoint and its record's ``config`` (``algorithm`` and ``hyperparameters``): PPO, GAIL and BC
    checkpoints keep the actors and the observation normalisation."""
    import torch

    from tltl_bench.algos.ppo import TrainResult, make_actor
    from tltl_bench.envs.torchrl import make_torch_env

    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; known: {', '.join(ALGORITHMS)}")
    config = ALGORITHMS[algorithm](**dict(hyperparameters))
    saved = torch.load(Path(checkpoint_path), weights_only=False)
    key = saved["key"]
    env = make_torch_env(key["env_id"], num_envs=1, **key["env_options"])
    agents = env.agents
    actors = {a: make_actor(env, a, config) for a in agents}
    for a in agents:
        actors[a].load_state_dict(saved["actors"][a])
    bounds = {a: (env.observation_spec[a, "observation"].space.low[0, 0],
                  env.observation_spec[a, "observation"].space.high[0, 0]) for a in agents}  # fmt: skip
    norm = {a: tuple(saved["obs_norm"][a]) for a in agents}
    return TrainResult(actors, norm, saved["history"], saved["frames"], saved["wall_time"], config,
                       key["env_id"], key["env_options"], key["seed"], agents, bounds)  # fmt: skip
