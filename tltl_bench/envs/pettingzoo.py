"""The PettingZoo `ParallelEnv` front of a `SpecCore` with one environment (N = 1).

Every ``info`` value is a number or a NumPy array, so that clients which put infos in tensors (TorchRL's
`PettingZooWrapper`, and BenchMARL on it) take the front as it is; the reward's explanation in words is
given on demand by `SpecParallelEnv.explain`.

Nothing the benchmark runs steps through this front: training, evaluation, the safety checks, the probes
and the demonstrations run the batched core (`tests/test_clients.py` checks that a run never steps a
front), so its code is not part of the fingerprint of a record's numbers (`tltl_bench.bench.records`).

Where the core allows it (`tltl_bench.envs.fast.unsupported`: nav2d and the path kitchen), a step is taken by `FastStep`, the
core's step on NumPy arrays of the one environment, with the same numbers (`tests/test_fast_front.py`)
and a fraction of the batched core's per-step overhead (`benchmarks/bench_fronts.py`).
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from tltl_bench.envs.core import AgentStepInfo, SpecCore
from tltl_bench.envs.fast import FastInfo, FastStep, single_threaded, unsupported


def info_dict(info: AgentStepInfo, i: int = 0) -> dict:
    """One environment's per-agent info as numbers and one float32 array, ``cbf_values``: the barrier
    values the shield posed this step, in the order of its rows, then +inf (no barrier) up to one length
    for every step, the most rows the shield can pose for the agent (``v[np.isfinite(v)]`` gives the
    posed ones; ``min(v)`` is ``cbf_min``)."""
    h = info.cbf_values[i].detach().numpy().astype(np.float32)
    posed = ~np.isnan(h)
    out = {
        "fspa_state": int(info.fspa_state[i]),
        "cbf_values": np.concatenate([h[posed], np.full(int((~posed).sum()), np.inf, np.float32)]),
        "cbf_min": math.inf if math.isnan(cbf_min := float(info.cbf_min[i])) else cbf_min,
        "shield_correction": float(info.shield_correction[i]),
        "shield_intervened": bool(info.shield_intervened[i]),
        "shield_fallback": bool(info.shield_fallback[i]),
        "accepted": bool(info.accepted[i]),
        "violation": bool(info.violated[i]),
    }
    return out


class SpecParallelEnv(ParallelEnv):
    """A PettingZoo parallel environment over a `SpecCore` whose world holds one environment.

    Observations are float32 vectors: the agent's world features followed by its one-hot FSPA state.
    `info[agent]` holds, from `reset` on: ``fspa_state``, ``cbf_values``, ``cbf_min``,
    ``shield_correction`` (‖ā‖), ``shield_intervened``, ``shield_fallback``, ``accepted`` and
    ``violation`` (`info_dict`). ``explain(agent)`` gives the last step's reward in words.

    Args:
        core: a `SpecCore` of one environment.
        render_mode: None or ``"rgb_array"``.
        name: the environment's name in `metadata`.
        fast: step with `FastStep` (the same numbers at a fraction of the cost): None (the default)
            where the core allows it (`tltl_bench.envs.fast.unsupported`), True always (ValueError
            where it cannot), False never (every step through the batched core).
    """

    metadata: ClassVar[dict] = {"name": "spec_env", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        core: SpecCore,
        render_mode: str | None = None,
        name: str | None = None,
        fast: bool | None = None,
    ) -> None:
        if core.num_envs != 1:
            raise ValueError("the PettingZoo front runs one environment; use the batched core for more")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if fast not in (None, True, False):
            raise ValueError(f"fast must be None, True or False, got {fast!r}")
        why = unsupported(core)
        if fast and why is not None:
            raise ValueError(f"fast=True: this environment's core needs the batched step ({why})")
        self.core = core
        self._fast = FastStep(core) if why is None and fast is not False else None
        self.render_mode = render_mode
        if name:
            self.metadata = {**self.metadata, "name": name}
        if getattr(core.world, "render_fps", None):
            self.metadata = {**self.metadata, "render_fps": core.world.render_fps}
        self.possible_agents = list(core.agents)
        self.agents: list[str] = []
        self._last: dict[str, AgentStepInfo] = {}
        w = core.world
        self._obs_spaces = {}
        self._act_spaces = {}
        for a in self.possible_agents:
            q = core.runtimes[a].num_states
            feat_low, feat_high = (b.numpy() for b in core.feature_bounds(a))
            low = np.concatenate([feat_low, np.zeros(q)]).astype(np.float32)
            high = np.concatenate([feat_high, np.ones(q)]).astype(np.float32)
            self._obs_spaces[a] = spaces.Box(low, high, dtype=np.float32)
            self._act_spaces[a] = spaces.Box(
                np.full(w.action_dim[a], w.action_low[a], dtype=np.float32),
                np.full(w.action_dim[a], w.action_high[a], dtype=np.float32),
                dtype=np.float32,
            )

    @property
    def fast(self) -> bool:
        """Whether steps are taken by `FastStep` (see the ``fast`` argument)."""
        return self._fast is not None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_spaces[agent]

    def _obs(self, obs: dict) -> dict:
        out = {}
        for a, o in obs.items():
            space = self._obs_spaces[a]
            out[a] = np.clip(o[0].numpy().astype(np.float32), space.low, space.high)
        return out

    def reset(self, seed: int | None = None, options: dict | None = None):
        with single_threaded():
            return self._reset(seed, options)

    def _reset(self, seed: int | None, options: dict | None):
        if seed is not None:
            for i, a in enumerate(self.possible_agents):
                self._act_spaces[a].seed(seed + i)
        initial = None
        if options and "fspa_state" in options:
            initial = {}
            for a, q in options["fspa_state"].items():
                if a not in self.possible_agents:
                    raise ValueError(f"fspa_state: unknown agent {a!r}; agents: {self.possible_agents}")
                if q == "random":
                    self.core.seed(seed)
                    choices = self.core.start_states(a)
                    q = choices[int(torch.randint(len(choices), (1,), generator=self.core.generator))]
                    seed = None  # seeded above; the draw of q is part of the seeded reset
                initial[a] = torch.as_tensor(int(q))
        obs, infos = self.core.reset(seed=seed, initial_states=initial, strict=True)
        self.agents = list(self.possible_agents)
        self._last = dict(infos)
        if self._fast is not None:
            self._fast.load()
        return self._obs(obs), {a: info_dict(infos[a]) for a in self.agents}

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("step() after the episode ended: call reset()")
        if self._fast is not None:  # torch only in its QPs, which it runs on one thread
            return self._step_fast(actions)
        with single_threaded():
            return self._step(actions)

    def _step(self, actions: dict):
        full = {}
        for a in self.possible_agents:
            if a in actions and a in self.agents:
                full[a] = torch.as_tensor(np.asarray(actions[a], dtype=np.float32))[None]
            else:  # an agent that is done (or gave no action) stands still
                full[a] = torch.zeros(1, self.core.world.action_dim[a])
        obs, rew, term, trunc, infos = self.core.step(full)
        live = list(self.agents)
        o = self._obs({a: obs[a] for a in live})
        r = {a: float(rew[a][0]) for a in live}
        te = {a: bool(term[a][0]) for a in live}
        tr = {a: bool(trunc[a][0]) for a in live}
        inf = {a: info_dict(infos[a]) for a in live}
        self._last = dict(infos)
        self.agents = [a for a in live if not (te[a] or tr[a])]
        return o, r, te, tr, inf

    def _step_fast(self, actions: dict):
        fast, live = self._fast, list(self.agents)
        full = {}
        for a in self.possible_agents:
            dim = self.core.world.action_dim[a]
            if a in actions and a in self.agents:
                full[a] = np.asarray(actions[a], dtype=np.float32).reshape(dim)
            else:  # an agent that is done (or gave no action) stands still
                full[a] = np.zeros(dim, dtype=np.float32)
        out = fast.step(full)
        if out is None:  # a step the batched core takes (`FastStep.step`)
            with single_threaded():
                return self._step(actions)
        obs, rew, term, trunc, infos = out
        fast.store()  # the core (and a world a caller holds) as the step left it
        o = {}
        for a in live:
            space = self._obs_spaces[a]
            o[a] = np.minimum(np.maximum(obs[a], space.low, out=obs[a]), space.high, out=obs[a])
        inf = {a: infos[a].info for a in live}
        self._last = infos
        te = {a: term[a] for a in live}
        tr = {a: trunc[a] for a in live}
        self.agents = [a for a in live if not (te[a] or tr[a])]
        return o, {a: rew[a] for a in live}, te, tr, inf

    def explain(self, agent: str) -> str:
        """The agent's reward of the last `step` in words: the automaton's transition, the clause it
        follows and the literal whose robustness is the reward (``"q0 → q1 via clause `In(B) & ...`:
        reward -0.3572 is ρ(In(B)) = -0.3572, its least satisfied actionable literal"``); after `reset`,
        the state and what it waits for.

        Raises:
            ValueError: for an unknown agent, or before the first `reset`.
        """
        if agent not in self.possible_agents:
            raise ValueError(f"unknown agent {agent!r}; agents: {self.possible_agents}")
        if agent not in self._last:
            raise ValueError("nothing to explain before the first reset()")
        last = self._last[agent]
        if isinstance(last, FastInfo):
            return last.explain(self.core, agent)
        return self.core.explain(agent, last)

    def render(self):
        if self.render_mode is None:
            return None
        return self.core.world.render(0)

    def close(self) -> None:
        close = getattr(self.core.world, "close", None)
        if close is not None:
            close()
