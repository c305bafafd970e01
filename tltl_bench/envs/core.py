"""The batched core shared by every world: per-agent FSPA state, reward, shield, termination and info.

A *world* is a batch of N copies of a simulation with torch state (see `tltl_bench.envs.base.BatchedWorld`). `SpecCore`
puts each agent's `AgentRuntime` on top of it. The PettingZoo and TorchRL fronts wrap a `SpecCore`.

Step of one agent (all N environments at once):

0. at reset the automaton reads s_0 (it takes its first edge on the initial state);
1. the predicate values at s_t are known from the previous step;
2. with the shield on, the RL action is corrected so that no trap edge can fire (`CBFShield`; the
   agents' QPs of a step are solved in one batch; a barrier whose predicate depends on several
   agents' actions, such as the kitchen's ``Apart``, is kept by one QP over their stacked actions,
   with the state predicted under all of them, `correct_jointly`);
3. the world steps with the executed actions;
4. the predicate values at s_{t+1} give the Eq. 11 reward for (s_t, q_t) and the FSPA edge q_t → q_{t+1};
5. the episode terminates at acceptance or at the trap (a violation: without the shield its reward is
   the most negative barrier value); it is truncated at the horizon.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import torch

from tltl_bench.envs.base import BatchedWorld
from tltl_bench.envs.stages import StageBank
from tltl_bench.logic.ast import parse_key
from tltl_bench.logic.spec import Spec
from tltl_bench.rl.joint import correct_jointly
from tltl_bench.rl.runtime import AgentRuntime
from tltl_bench.rl.shield import ShieldConfig
from tltl_bench.util import compiled, lazy
from tltl_bench.util.autograd import linearize_by_autograd
from tltl_bench.util.lazy import DeferredFields

GOAL_LITERALS = 2
"""The literals of the reward's clause described by `SpecCore.goal`."""
GOAL_BOUND = 10.0
"""Goal features are clipped to ±this."""


def on_device(device: torch.device | str):
    """The block in which tensors made without a device are made on `device` (torch's device context;
    nothing on the CPU, so the CPU's steps pay nothing for it)."""
    dev = torch.device(device)
    return contextlib.nullcontext() if dev.type == "cpu" else dev


def _on_own_device(method):
    """Run a `SpecCore` method in its device's context (`on_device`)."""

    @functools.wraps(method)
    def run(self, *args, **kwargs):
        with on_device(self.device):
            return method(self, *args, **kwargs)

    return run


def act_until_done(act, agents, done: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Each agent's action `act(agent)` (N, A), zero in the environments where its episode is over
    (`done`: agent → (N,) bool), as the rollout loops of evaluation, demonstrations and the expert need."""
    out = {}
    for a in agents:
        action = act(a)
        out[a] = torch.where(done[a][:, None], torch.zeros_like(action), action)
    return out


@dataclass
class AgentStepInfo(DeferredFields):
    """Per-agent diagnostics of one batched step (tensors with leading dimension N).

    ``cbf_values`` are the barriers of the trap guard of q_t evaluated at the state reached, s_{t+1}
    (at reset: those of q_0 at s_0), made when first read: the step was safe iff all of them are > 0.
    ``shield_correction`` is ‖ā‖.
    """

    fspa_state: torch.Tensor
    cbf_values: torch.Tensor | Callable[[], torch.Tensor]
    cbf_min: torch.Tensor
    shield_correction: torch.Tensor
    shield_intervened: torch.Tensor
    shield_fallback: torch.Tensor
    accepted: torch.Tensor
    violated: torch.Tensor
    reward_clause: torch.Tensor
    reward_literal: torch.Tensor
    waiting: torch.Tensor
    extra: dict = field(default_factory=dict)

    _deferred = ("cbf_values",)  # the TorchRL wrapper reports cbf_min only


def _family(key: str) -> str:
    """The predicate family of an instance key: ``"On(sausage, grill)"`` → ``"On"``."""
    return parse_key(key)[0]


def _only_raised_by_progress(c) -> torch.Tensor:
    """(P,) per predicate column of compiled FSPA `c`: no clause into the trap names it and no clause
    that gives progress negates it (so that lowering its value only delays progress)."""
    p = len(c.predicates)
    ok = torch.ones(p, dtype=torch.bool)
    if not c.clauses:
        return ok
    cols, sign = c.lit_index, c.lit_sign
    trap = c.trap_mask.any(dim=0)[:, None] & (sign != 0)
    negated = c.progress_mask.any(dim=0)[:, None] & (sign < 0)
    bad = cols[trap | negated]
    return ok.index_fill(0, bad.unique(), False) if len(bad) else ok


class SpecCore:
    """Agents with specifications in a batched world.

    Args:
        world: the batched world.
        specs: each agent's spec.
        shield: turn the CBF shield on.
        knowledge: use the knowledge base.
        horizon: steps before truncation.
        alpha: the CBF rate α.
        shield_options: extra `ShieldConfig` fields (``clauses``, ``literals``, ``margin``,
            ``coupling``); a value given as a mapping by agent is that agent's.
        stages: a `StageBank` of world snapshots (or a function of the core that returns one, called
            when first needed) from which `reset` starts agents in a requested FSPA state with the
            world consistent with it; without one, `BatchedWorld.consistent_reset` is used.
        goal_features: append the FSPA's goal features to each observation (`goal_features`).
        tighten: predicate family → margin (in the predicate's units): the automaton, the reward, the
            shield and the goal features read those predicates' values less the margin, so that an edge
            they guard fires only once the world satisfies them by that much (a training-time
            tightening of the spec; `predicates`). Only where it makes the task harder: a predicate
            of the family is tightened for an agent only if no guard into its trap names it and no
            progress guard negates it (tightening would loosen those). The tightened automaton is
            part of what the policy observes; an evaluation scores trajectories on `world_values`.
        catch_up: with `tighten`, K ≥ 1 steps, or 0 for none: an agent's automaton that has stayed in
            its state for K consecutive steps in which the world's own values (`world_values`) would
            have taken it closer to acceptance takes that edge. A margin the world can no longer give
            (an object gripped or let go a little off its mark: the hand cannot re-centre it without
            starting over) then stops the task only for K steps, not for the rest of the episode.
    """

    def __init__(
        self,
        world: BatchedWorld,
        specs: Mapping[str, Spec],
        *,
        shield: bool = True,
        knowledge: bool = True,
        horizon: int = 200,
        alpha: float = 0.5,
        shield_options: Mapping[str, object] | None = None,
        stages=None,
        goal_features: bool = False,
        tighten: Mapping[str, float] | None = None,
        catch_up: int = 0,
    ) -> None:
        if int(catch_up) < 0:
            raise ValueError(f"catch_up must be >= 0 steps, got {catch_up}")
        self.world = world
        #: where the tensors live: the device `make` built the core on (`on_device`)
        self.device = torch.get_default_device()
        self.goal_features = bool(goal_features)
        self._stages = stages
        self.agents = tuple(world.agents)
        self.num_envs = world.num_envs
        self.horizon = int(horizon)
        self.shield_on = bool(shield)
        self.knowledge = bool(knowledge)
        self.runtimes: dict[str, AgentRuntime] = {}
        for agent in self.agents:
            # An option given as a mapping by agent is that agent's (the kitchen's margins); any other
            # mapping (a margin by predicate) is every agent's.
            options = {
                k: (v[agent] if isinstance(v, Mapping) and set(v) <= set(self.agents) else v)
                for k, v in (shield_options or {}).items()
            }
            config = ShieldConfig(
                alpha=alpha,
                action_low=world.action_low[agent],
                action_high=world.action_high[agent],
                dims=world.shield_dims[agent],
                **options,
            )
            self.runtimes[agent] = AgentRuntime(
                specs[agent],
                world.predicate_keys[agent],
                world.actionable[agent],
                knowledge=knowledge,
                shield=config if shield else None,
                shield_defaults=config,
            )
        # Coupled barriers (`correct_jointly`): where the world predicts every agent at once and no
        # agent's shield asks for the per-agent rule, the columns of each agent's predicates that
        # depend on each other agent's action.
        self._coupled = None
        self._alone_columns: dict[tuple, torch.Tensor] = {}  # (agent, others) → their coupled columns
        joint = all(rt.shield.config.coupling == "joint" for rt in self.runtimes.values())
        if shield and joint and len(self.agents) > 1 and hasattr(world, "linearize_joint"):
            found = {a: {b: c for b, c in world.coupled_columns(a).items() if len(c)} for a in self.agents}
            self._coupled = found if any(found.values()) else None
        # The look-ahead conditions (`correct_jointly`), where the world has a two-step model.
        self._ahead = (
            bool(shield)
            and hasattr(world, "linearize_joint")
            and all(rt.shield.config.lookahead for rt in self.runtimes.values())
        )
        self.tighten = {k: float(v) for k, v in (tighten or {}).items() if float(v) != 0.0}
        known = {_family(k) for a in self.agents for k in self.runtimes[a].compiled.predicates}
        unknown = sorted(set(self.tighten) - known)
        if unknown:
            raise ValueError(f"tighten names predicates no agent has: {', '.join(unknown)}; known: "
                             f"{', '.join(sorted(known))}")  # fmt: skip
        self._margin = {a: self._margins(a) for a in self.agents}
        n = self.num_envs
        self.catch_up = int(catch_up)
        self._lag = {a: torch.zeros(n, dtype=torch.long) for a in self.agents}  # see `catch_up`
        self._dist = {a: self.runtimes[a].compiled.steps_to_acceptance() for a in self.agents}
        self.q = {a: self.runtimes[a].compiled.initial(n) for a in self.agents}
        self.t = torch.zeros(n, dtype=torch.long)
        self.done = {a: torch.zeros(n, dtype=torch.bool) for a in self.agents}
        self.values: dict[str, torch.Tensor] = {}
        self.generator = torch.Generator(device=self.device).manual_seed(0)
        # The action bounds as tensors, made once (a tensor made from numbers in a step is a copy)
        self._action_bounds = {
            a: (torch.as_tensor(world.action_low[a], dtype=torch.float32),
                torch.as_tensor(world.action_high[a], dtype=torch.float32))
            for a in self.agents
        }  # fmt: skip
        self._goal: dict[str, torch.Tensor] = {}  # the last observation's goal features
        self._goal_columns = {a: self._task_columns(a) for a in self.agents}
        self._goal_lookup = {}  # per predicate column: its place among those `goal` reads
        for a in self.agents:
            p, task = len(self.runtimes[a].compiled.predicates), self._goal_columns[a]
            self._goal_lookup[a] = torch.zeros(p, dtype=torch.long).index_copy_(
                0, task, torch.arange(len(task))
            )

    def _margins(self, agent: str) -> torch.Tensor | None:
        """(P,) the margin of each predicate column of `agent` (`tighten`), or None without one."""
        if not self.tighten:
            return None
        c = self.runtimes[agent].compiled
        m = torch.tensor([self.tighten.get(_family(k), 0.0) for k in c.predicates])
        return m.where(_only_raised_by_progress(c), torch.zeros(())) if bool((m != 0).any()) else None

    def predicates(self, agent: str, state: object) -> torch.Tensor:
        """(N, P) the predicate values of `agent` at `state` as its automaton reads them: the world's,
        less the `tighten` margins."""
        return self._less_margin(agent, self.world.predicates(agent, state))

    def _less_margin(self, agent: str, values: torch.Tensor) -> torch.Tensor:
        m = self._margin[agent]
        if m is None:
            return values
        # values a world computes by column when read (the shield reads its barriers' columns) stay so
        return lazy.less_margin(values, m)

    def world_values(self, agent: str) -> torch.Tensor:
        """(N, P) the world's own predicate values at the current state (`values` without the
        `tighten` margins): what an evaluation scores a trajectory on."""
        m = self._margin[agent]
        return self.values[agent] if m is None else self.values[agent] + m

    # -- observations --------------------------------------------------------------------------------
    def feature_dim(self, agent: str) -> int:
        """The observation's length before the one-hot FSPA state: world features, then goal features."""
        goal = GOAL_LITERALS * (1 + self.world.action_dim[agent]) if self.goal_features else 0
        return self.world.obs_dim[agent] + goal

    def obs_dim(self, agent: str) -> int:
        return self.feature_dim(agent) + self.runtimes[agent].num_states

    def feature_bounds(self, agent: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(feature_dim,) lower and upper bounds of the features before the one-hot state."""
        w = self.world.obs_dim[agent]
        low = torch.as_tensor(self.world.obs_low[agent], dtype=torch.float32).expand(w)
        high = torch.as_tensor(self.world.obs_high[agent], dtype=torch.float32).expand(w)
        g = self.feature_dim(agent) - w
        return torch.cat([low, torch.full((g,), -GOAL_BOUND)]), torch.cat(
            [high, torch.full((g,), GOAL_BOUND)]
        )

    def observe(self, agent: str, goal: torch.Tensor | None = None) -> torch.Tensor:
        """(N, obs_dim) world features of the agent, its goal features (when on; `goal` if given, else
        computed), its one-hot FSPA state."""
        parts = [self.world.observe(agent)]
        if self.goal_features:
            self._goal[agent] = self.goal(agent) if goal is None else goal
            parts.append(self._goal[agent])
        parts.append(self.runtimes[agent].one_hot(self.q[agent]))
        return torch.cat(parts, dim=1)

    def _linearize(self, agent: str, state: object, action: torch.Tensor, values: bool = True):
        """(N, P) predicate values at the state predicted under `action` and their (N, P, A) action
        Jacobian: the world's own `linearize` where it has one, else autograd through `predict`. With
        `values` False the world's own pass may leave the values uncomputed (the Jacobian is what
        `goal` reads): the first item is then None."""
        if hasattr(self.world, "linearize"):  # a world may give the Jacobian in one batched pass
            vals, jac = self.world.linearize(agent, state, action)
            return (self._less_margin(agent, vals) if values else None), jac
        return linearize_by_autograd(
            lambda s: self.predicates(agent, s),
            lambda s, u: self.world.predict(agent, s, u),
            state,
            action,
        )

    def shield_calls(self, state: object, actions: Mapping[str, torch.Tensor]):
        """The arguments of `correct_jointly` for one step of every agent's shield under `actions`:
        ``(calls, cross)``, as `step` poses them (the predictions of `shield_prediction`, with the
        look-ahead and the coupled barriers' Jacobians where this core uses them)."""
        calls, cross = [], {}
        for i, a in enumerate(self.agents):
            vals_pred, jac, others = self.shield_prediction(a, state, actions)
            ahead, others_ahead, alone = None, {}, None
            if self._ahead:
                vals_ahead, jac_ahead, others_ahead = self.shield_prediction(a, state, actions, ahead=True)
                ahead = (vals_ahead, jac_ahead)
            for b, jac_b in others.items():
                cross[(i, self.agents.index(b))] = (self._coupled[a][b], jac_b, others_ahead.get(b))
            shield = self.runtimes[a].shield
            if others and shield.config.alone:
                # Each agent's share of a coupled barrier, with the others held still.
                vals_alone, jac_alone, _ = self.shield_prediction(a, state, actions, joint=False)
                key = (a, tuple(others))
                if key not in self._alone_columns:  # fixed by the agents: made once
                    self._alone_columns[key] = torch.unique(torch.cat([self._coupled[a][b] for b in others]))
                alone = (vals_alone, jac_alone, self._alone_columns[key])
            calls.append((shield, self.q[a], actions[a], self.values[a], vals_pred, jac, ahead, alone))
        return calls, cross

    def shield_prediction(
        self, agent: str, state: object, actions: Mapping[str, torch.Tensor], joint: bool | None = None,
        ahead: bool = False,
    ):  # fmt: skip
        """What the shield predicts for `agent` under `actions` (every agent's): (N, P) its predicate
        values at the predicted state (less the `tighten` margins), their (N, P, A) Jacobian by its
        action, and {other agent: Jacobian by that agent's action} for the coupled barriers. With
        coupled barriers (`joint`, default: whether the shield solves them jointly) the state is
        predicted under every agent's action, else under `agent`'s alone (the others held still) and
        the last item is empty. With `ahead`, two steps on (the actions, then a step of zero action:
        the shield's look-ahead; a world with ``linearize_joint`` only)."""
        joint = self._coupled is not None if joint is None else joint
        if hasattr(self.world, "linearize_joint"):
            vals, jac, others = self.world.linearize_joint(agent, state, actions, ahead=ahead, joint=joint)
            return self._less_margin(agent, vals), jac, others
        if ahead:
            raise ValueError("this world has no two-step model for the shield's look-ahead")
        vals, jac = self._linearize(agent, state, actions[agent])
        return vals, jac, {}

    def _task_columns(self, agent: str) -> torch.Tensor:
        """The predicate columns `goal` reads: the task literals (`CompiledFSPA.task_column`) of some
        reward-giving clause."""
        c = self.runtimes[agent].compiled
        used = c.progress_mask.any(dim=0)  # clauses of some D(q)
        lits = c.task_column[c.lit_index] & (c.lit_sign != 0) & used[:, None]
        return torch.unique(c.lit_index[lits])

    def goal(self, agent: str, rows: torch.Tensor | None = None) -> torch.Tensor:
        """(N, GOAL_LITERALS · (1 + A)) the FSPA's goal features of each environment at (s_t, q_t); with
        `rows` ((M,) long), of those environments only, (M, ·).

        At q_t the Eq. 11 reward reads the clause of D(q_t) it picks (the open clause whose actionable
        literals' least robustness is largest). The features are, for the `GOAL_LITERALS` actionable task
        literals of that clause (`_task_columns`) with the least robustness at s_t (the first decides
        the reward): that robustness ρ(s_t, ℓ) and its gradient by the action, ∂ρ(ŝ_{t+1}, ℓ)/∂a under the
        world's linear model (the Jacobian the shield linearises its barriers with), taken at a = 0.
        Together they say what is left to do and which way to act: for ``Reached(x)`` the distance to x
        and the direction towards it, for ``GripperClosed`` how far the gripper has to close. Where no
        clause is open (the reward is −‖a‖), the clause of D(q_t) with the largest least task literal is
        described instead, as the scripted expert picks it: ``Over(ketchup, bun) ∧ KetchupApplied``
        waits on the ketchup time, which runs only while the bottle is over the bun. The features are
        zero where no clause of D(q_t) has a task literal (``Cooked``: wait) and past a clause's last
        literal.
        The features come from the automaton and the predicates alone, so every world has them.
        """
        rt = self.runtimes[agent]
        c = rt.compiled
        k_dim = self.world.action_dim[agent]
        values, q, state = self.values[agent], self.q[agent], self.world.get_state()
        if rows is not None:
            values, q, state = values[rows], q[rows], self.world.state_rows(state, rows)
        n = len(q)
        # The reward's clause: the best open one, else the best by its task literals (`_reward`), also
        # where the reward waits (−‖a‖): the way out the state waits on.
        clause = c.goal_clause(q, values)
        cols, sign = c.lit_index[clause.clamp(min=0)], c.lit_sign[clause.clamp(min=0)]
        live = c.task_column[cols] & (sign != 0) & (clause >= 0)[:, None]
        rho = values.gather(1, cols) * sign
        k = min(GOAL_LITERALS, cols.shape[1])
        least, pos = torch.where(live, rho, torch.full_like(rho, torch.inf)).topk(k, dim=1, largest=False)
        valid = torch.isfinite(least)
        picked, picked_sign = cols.gather(1, pos), sign.gather(1, pos)
        task, lookup = self._goal_columns[agent], self._goal_lookup[agent]
        _, jac = self._linearize(agent, state, torch.zeros(n, k_dim), values=False)
        # every row, the task's columns: a lazy Jacobian computes just those, a tensor is indexed (no copy of its rows)
        jac_task = (
            jac.rows(torch.arange(n), task) if isinstance(jac, lazy.LazyRows) else jac.index_select(1, task)
        )
        grad = jac_task.gather(1, lookup[picked][:, :, None].expand(n, k, k_dim)) * picked_sign[:, :, None]
        feats = torch.cat([least.clamp(-GOAL_BOUND, GOAL_BOUND)[:, :, None], grad], dim=2)
        feats = torch.where(valid[:, :, None], feats, torch.zeros_like(feats)).clamp(-GOAL_BOUND, GOAL_BOUND)
        out = torch.zeros(n, GOAL_LITERALS, 1 + k_dim)
        out[:, :k] = feats
        return out.reshape(n, -1).to(torch.float32)

    def seed(self, seed: int | None) -> None:
        if seed is not None:
            self.generator.manual_seed(int(seed))

    @_on_own_device
    def reset(self, seed: int | None = None, mask: torch.Tensor | None = None,
              initial_states: Mapping[str, torch.Tensor] | None = None, strict: bool = False,
              at_rest: bool = False):  # fmt: skip
        """Reset the environments in `mask` (default all); returns observations and info.

        `initial_states` maps agents to the FSPA states (scalar or (N,); −1: the state read from s_0)
        their episodes start in. With a stage bank the world is restored to a snapshot where those
        states hold (every agent then starts in the snapshot's state); an environment the bank has no
        snapshot for starts from a plain reset in the state it reads from s_0, or raises ValueError
        when `strict`. A snapshot is taken as the expert left it, moving; with `at_rest` every body in
        it starts still (the world's ``at_rest``), so that what follows is the policy's doing alone.
        """
        self.seed(seed)
        n = self.num_envs
        mask = torch.ones(n, dtype=torch.bool) if mask is None else mask
        if initial_states:
            initial_states = {
                a: torch.as_tensor(q, dtype=torch.long).expand(n) for a, q in initial_states.items()
            }
            if self._stages is not None:
                initial_states = self._reset_from_bank(mask, initial_states, strict, at_rest)
            else:
                self.world.consistent_reset(mask, self.generator, initial_states)
        else:
            self.world.reset(mask, self.generator)
        state = self.world.get_state()
        infos = {}
        for a in self.agents:
            rt = self.runtimes[a]
            self.values[a] = self.predicates(a, state).detach()
            # The automaton reads s_0 first: the state after reset has already taken its edge on s_0.
            q0, _ = rt.compiled.step(rt.compiled.initial(n), self.values[a])
            if initial_states and a in initial_states:
                start = initial_states[a].to(torch.long).expand(n)
                q0 = torch.where(start >= 0, start, q0)
            self.q[a] = torch.where(mask, q0, self.q[a])
            self._lag[a] = self._lag[a].masked_fill(mask, 0)
            self.done[a] = torch.where(mask, torch.zeros_like(self.done[a]), self.done[a])
            h, sel = rt.shield.barrier_values(self.q[a], self.values[a])
            infos[a] = AgentStepInfo(
                fspa_state=self.q[a].clone(),
                cbf_values=h,
                cbf_min=torch.where(sel, h, torch.full_like(h, torch.inf)).amin(dim=1),
                shield_correction=torch.zeros(n),
                shield_intervened=torch.zeros(n, dtype=torch.bool),
                shield_fallback=torch.zeros(n, dtype=torch.bool),
                accepted=rt.compiled.accepting[self.q[a]],
                violated=torch.zeros(n, dtype=torch.bool),
                reward_clause=torch.full((n,), -1, dtype=torch.long),
                reward_literal=torch.full((n,), -1, dtype=torch.long),
                waiting=rt.compiled.waits[self.q[a]],
            )
        self.t = torch.where(mask, torch.zeros_like(self.t), self.t)
        return {a: self._observe_after_reset(a, mask) for a in self.agents}, infos

    def _observe_after_reset(self, agent: str, mask: torch.Tensor) -> torch.Tensor:
        """`observe`, with the goal features of a partial reset computed for the reset rows alone (the
        others are those of the last observation: their state has not changed since)."""
        last = self._goal.get(agent)
        if not self.goal_features or last is None or bool(mask.all()):
            return self.observe(agent)
        goal = last.clone()
        rows = torch.nonzero(mask).flatten()
        if len(rows):
            goal[rows] = self.goal(agent, rows)
        return self.observe(agent, goal)

    @property
    def stage_bank(self):
        """The `StageBank` of mid-task starts (built on first use), or None."""
        if self._stages is not None and not isinstance(self._stages, StageBank):
            self._stages = self._stages(self)  # a function of the core that makes the bank
        return self._stages

    def start_states(self, agent: str) -> list[int]:
        """The FSPA states `agent` can start an episode in: those of the stage bank, else every non-trap,
        non-accepting state."""
        if self._stages is not None:
            return self.stage_bank.states(agent)
        c = self.runtimes[agent].compiled
        return torch.nonzero(~c.is_trap & ~c.accepting).flatten().tolist()

    def _reset_from_bank(
        self, mask: torch.Tensor, want: Mapping[str, torch.Tensor], strict: bool, at_rest: bool = False
    ) -> dict[str, torch.Tensor]:
        """Plain reset, then restore a bank snapshot wherever a requested state differs from the one the
        automaton reads from s_0; returns every agent's start state."""
        n = self.num_envs
        bank = self.stage_bank  # first: building it may run episodes in this world
        self.world.reset(mask, self.generator)
        state = self.world.get_state()
        natural = {}
        for a in self.agents:
            rt = self.runtimes[a]
            natural[a], _ = rt.compiled.step(rt.compiled.initial(n), self.predicates(a, state).detach())
        need = {a: mask & (q >= 0) & (q != natural[a]) for a, q in want.items()}
        restoring = torch.zeros(n, dtype=torch.bool)
        for v in need.values():
            restoring |= v
        if not bool(restoring.any()):
            return natural
        if strict:  # a snapshot replaces the whole world: every requested state must hold in it
            need = {a: need[a] | (restoring & (q >= 0)) for a, q in want.items()}
        idx = bank.draw(want, need, self.generator)
        hit = idx >= 0
        if strict:
            got = {a: bank.q[idx.clamp(min=0), bank.agents.index(a)] for a in want}
            bad = restoring & ~hit
            for a, q in want.items():
                bad |= restoring & (q >= 0) & (got[a] != q)
            if bool(bad.any()):
                i = int(torch.nonzero(bad)[0])
                asked = ", ".join(f"{a} in {int(q[i])}" for a, q in want.items() if int(q[i]) >= 0)
                raise ValueError(
                    f"no world state recorded with {asked}; the agents can start in "
                    + "; ".join(f"{a}: {bank.states(a)}" for a in want)
                    + " (not every combination: the bank holds the joint states the expert passed through)"
                )
        if bool(hit.any()):
            rows = bank.take(idx[hit])
            if at_rest:
                if not hasattr(self.world, "at_rest"):
                    raise ValueError(f"{type(self.world).__name__} cannot start its snapshots at rest")
                rows = self.world.at_rest(rows)
            self.world.restore(hit, rows)
        k = idx.clamp(min=0)
        return {a: torch.where(hit, bank.q[k, bank.agents.index(a)], natural[a]) for a in self.agents}

    @_on_own_device
    def step(self, actions: Mapping[str, torch.Tensor]):
        """Step every environment; returns obs, rewards, terminated, truncated, info (dicts by agent)."""
        state = self.world.get_state()
        executed: dict[str, torch.Tensor] = {}
        shield_out = {}
        proposed = {a: torch.as_tensor(actions[a], dtype=torch.float32).reshape(self.num_envs, -1)
                    for a in self.agents}  # fmt: skip
        if self.shield_on:
            # One solve for every agent's QPs; barriers that couple agents get one QP over their actions.
            calls, cross = self.shield_calls(state, proposed)
            shield_out = dict(zip(self.agents, correct_jointly(calls, cross)))
        for a in self.agents:
            act = shield_out[a].action if a in shield_out else proposed[a]
            low, high = self._action_bounds[a]
            executed[a] = torch.clamp(act, low.to(act.dtype), high.to(act.dtype))
        kept = self._keep_hold(state, executed) if self.shield_on else {}
        self.world.step(executed)
        new_state = self.world.get_state()
        self.t = self.t + 1
        obs, rewards, terminated, truncated, infos = {}, {}, {}, {}, {}
        for a in self.agents:
            rt = self.runtimes[a]
            values_next = self.predicates(a, new_state).detach()
            q_t = self.q[a]
            res = rt.step(q_t, values_next, executed[a])
            if self.catch_up and self._margin[a] is not None:
                res = self._catch_up(a, q_t, values_next, res)
            sh = shield_out.get(a)
            n = self.num_envs
            infos[a] = AgentStepInfo(
                fspa_state=res.q_next.clone(),
                cbf_values=lambda res=res: res.cbf_values,
                cbf_min=res.cbf_min,
                shield_correction=sh.correction_norm if sh is not None else torch.zeros(n),
                shield_intervened=(sh.intervened if sh is not None else torch.zeros(n, dtype=torch.bool))
                | kept.get(a, False),
                shield_fallback=sh.fallback if sh is not None else torch.zeros(n, dtype=torch.bool),
                accepted=res.accepted,
                violated=res.violated,
                reward_clause=res.info.clause,
                reward_literal=res.info.literal,
                waiting=res.info.waiting,
                extra={"q_prev": q_t, "values_next": values_next, "reward_info": res.info},
            )
            self.q[a] = res.q_next
            self.values[a] = values_next
            rewards[a] = res.reward
            terminated[a] = res.accepted | rt.compiled.is_trap[res.q_next]
            truncated[a] = (self.t >= self.horizon) & ~terminated[a]
            obs[a] = self.observe(a)
        return obs, rewards, terminated, truncated, infos

    def _keep_hold(self, state: object, executed: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The shield's discrete part: a gripper that would let go of what it holds keeps hold where the
        object at rest would break one of the agent's barriers (below the margin δ, and lower than
        with the object kept), as the world predicts it (`BatchedWorld.release_guard`; the linear
        model carries held objects with the hand and cannot see a release). `executed` is changed in
        those rows; returns, per agent, (N,) where it was."""
        guard = getattr(self.world, "release_guard", None)
        out = {}
        for a in self.agents if guard is not None else ():
            found = guard(a, state, executed[a])
            if found is None:
                continue
            rows, released, kept, keep, lets_go = found
            shield = self.runtimes[a].shield
            q = self.q[a].index_select(0, rows)
            now = self.predicates(a, self.world.state_rows(state, rows))
            h_go, _ = shield.barrier_values(q, self.predicates(a, released), now)
            h_keep, _ = shield.barrier_values(q, self.predicates(a, kept), now)
            delta = shield.barrier_margins(q, now)
            bad = (h_go < torch.minimum(h_keep, delta)).any(dim=1) & lets_go  # NaN: no barrier there
            if compiled.tensor_route(bad):  # every row was posed (`release_guard`): kept by a select
                executed[a] = torch.where(bad[:, None], keep.to(executed[a].dtype), executed[a])
                out[a] = bad
            elif bool(bad.any()):
                rows, keep = rows[bad], keep[bad].to(executed[a].dtype)
                executed[a] = executed[a].index_copy(0, rows, keep)
                out[a] = torch.zeros(self.num_envs, dtype=torch.bool).index_fill(0, rows, True)
        return out

    def _catch_up(self, agent: str, q_t: torch.Tensor, values_next, res):
        """`catch_up`: count the steps the agent's automaton stays while the world's values would take
        it closer to acceptance; where the count reaches K, take the world's edge."""
        c, dist = self.runtimes[agent].compiled, self._dist[agent]
        q_world, _ = c.step(q_t, values_next + self._margin[agent])
        behind = (res.q_next == q_t) & (dist.index_select(0, q_world) < dist.index_select(0, q_t))
        lag = torch.where(behind, self._lag[agent] + 1, torch.zeros_like(self._lag[agent]))
        snap = lag >= self.catch_up
        self._lag[agent] = lag.masked_fill(snap, 0)
        if not bool(snap.any()):
            return res
        q_next = torch.where(snap, q_world, res.q_next)
        return replace(res, q_next=q_next, accepted=c.accepting.index_select(0, q_next))

    def explain(self, agent: str, info: AgentStepInfo, i: int = 0) -> str:
        """The reward of environment i in words."""
        extra = info.extra
        if "reward_info" not in extra:
            rt = self.runtimes[agent]
            q = int(info.fspa_state[i])
            return f"q{q} at reset: next, {rt.compiled.describe_state(q)}"
        q_prev = int(extra["q_prev"][i])
        return self.runtimes[agent].compiled.explain(q_prev, extra["reward_info"], i, extra["values_next"])
