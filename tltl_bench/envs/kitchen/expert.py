"""A scripted expert for cook_serve-v0, derived from each agent's FSPA (for demonstrations).

The expert does not know the recipe. At each step and for each agent it reads the agent's FSPA state
q (``core.q[agent]``) and the predicate values of the current world state, and

1. **chooses an edge**: among the clauses of D(q) (the guards of the edges from q to non-trap states
   other than q, `CompiledFSPA.progress_mask`) it prefers the *open* ones (every non-actionable literal
   holds: the environment lets them fire) and, among those, the clause with the highest robustness of
   its actionable task literals (the min over them, as the Eq. 11 reward does; the safety literals
   SafeBox/AwayFromGrill/Apart are left out of the score because every clause carries them). Where no
   clause is open it ranks all of them the same way (a state that waits on the environment then picks
   a clause with nothing to do, or keeps driving towards the literal it can act on: ``Over(ketchup,
   bun)`` while ``KetchupApplied`` counts up);
2. **drives towards the targets of the clause's positive actionable literals** with a P-controller on
   the end effector's linear velocity (`LITERAL_TARGETS` is the world's knowledge of where each
   predicate holds):

   ============================  ===================================================================
   literal                       action
   ============================  ===================================================================
   Reached(x)                    move the end effector to x's grasp point (`predicates._point`)
   On(o, place)                  carry o (held) so that its centre reaches its rest pose on the place
   Over(ketchup, bun)            carry the bottle 9 cm above the bun's top, centred over it
   GripperOpen / GripperClosed   gripper action −1 / +1
   SwitchOn, negative literals   hold still (the switch toggles when the gripper closes at the dial)
   SafeBox, AwayFromGrill, Apart left to the CBF shield
   non-actionable (Cooked, …)    wait: hold still (zero action, or the last goal: see *hold*)
   ============================  ===================================================================

   Moves to grasp points of objects on the counter (the sausage, the bottle, the red plate) and carries
   go over the top: while the target is more than 2 cm away horizontally, the end effector first rises to
   8 cm above the target, then travels, then descends (the fingers and held objects clear the grill,
   the bun and the plates). The switch and home are approached straight.

   Four rules of execution (not of sequencing) keep every stage satisfied with a margin and the two
   robots out of each other's way:

   * *move, then grip*: in a clause with a motion literal and a gripper literal (``Gripped(o) =
     Reached(o) ∧ GripperClosed``, ``Released(o, p) = On(o, p) ∧ GripperOpen``) the gripper acts only
     once the motion literal holds by `GRIP_MARGIN` (1.2 cm), or holds and the end effector has
     stopped; otherwise each stage of the trajectory would hold by a hair when the automaton moves on;
   * *hold*: a clause with no motion literal (waiting for ``Cooked``, ``SwitchOn``, or Baxter for the
     hot dog) keeps the last motion goal, or the post the agent started the episode at (a zero action
     once there), so the previous stage keeps its margin and a waiting robot that was moved aside
     goes back to its post;
   * *make way*: an agent with no motion literal that is within `YIELD` (5 cm) of the ``Apart``
     margin of the other robot backs away from it, and returns to its goal once the other has gone.
     The shield shares the correction that keeps ``Apart`` between the two robots' actions; without
     this, a robot that holds still would leave its share to the other, and Jaco could not reach a bun
     at the far end of its range while Baxter waits at home;
   * *let go, then grip again*: ``Reached(o)`` of an object o the agent holds cannot be brought
     closer by moving (the hand carries o along), so the expert holds still: it closes the gripper
     where the literal holds, and where closing the fingers pushed o off its grasp point (the physics
     kitchen) it opens the gripper until o is let go, then approaches it again. Without this it chases
     the object in its own hand until the shield stops it at the edge of its reach.

The expert reads only `KitchenState` (through ``core.world.get_state()``), the predicate library and
the compiled automaton, so it works on any backend of this world with N ≥ 1 environments.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from tltl_bench.envs.kitchen.layout import OBJECTS
from tltl_bench.envs.kitchen.predicates import PredicateLibrary, _point, _rest, forearm_gap, parse_key

SAFETY = frozenset({"SafeBox", "AwayFromGrill", "Apart", "InReach"})
"""Predicates the expert leaves to the shield."""

GAIN = 1.0 / 0.02
"""P gain: full speed (a 5 cm OSC offset) beyond 2 cm of error."""
BRAKE = 2.0
"""Velocity feedback (action per m/s): the expert slows down over the last few centimetres to a goal,
overshooting a full-speed descent by about 4 mm at the path level instead of 11 mm, so that unshielded
it stops above a goal at its safe box's floor (`BOX_INSET`)."""
CLEARANCE = 0.08
"""Height above a target at which the end effector travels to it."""
XY_TOL = 0.02
"""Horizontal error below which the end effector descends onto its target."""
LIFT_TOL = 0.03
"""How far below the travel height the end effector may start travelling."""
REST_LIFT = 0.005
"""A carried object is set down this far above its rest pose (it drops onto it when released)."""
OVER_HEIGHT = 0.09
"""Over(ketchup, bun): the bottle's bottom this far above the bun's top (the middle of the literal's 3–15 cm)."""
GRIP_MARGIN = 0.012
"""A clause's gripper literal is acted on once its motion literal holds by this much (metres)."""
STOPPED = 0.01
"""End-effector speed (m/s) below which it counts as stopped."""
YIELD = 0.05
"""An idle agent backs away from the other robot's end effector within this of the Apart margin."""
BOX_INSET = 0.01
"""The expert's goals stay this far inside its robot's safe box: a grasp point below Jaco's floor (the
sausage's centre lies 3 mm under it) is approached from the floor, and the expert, shielded or not
(`model_error` measures it with the shield off), does not drive into the box's faces."""

OVERHEAD = frozenset({"sausage", "ketchup", "red"})
"""Grasp points approached from above."""

LITERAL_TARGETS = {
    "Reached": "move the end effector to the target's grasp point",
    "On": "carry the held object to its rest pose on the place",
    "Over": "carry the held bottle above the bun",
    "GripperOpen": "gripper −1",
    "GripperClosed": "gripper +1",
}
"""The actionable literals the expert drives towards when they appear positively (documentation)."""


class KitchenExpert:
    """The FSPA-derived scripted expert of both robots (see the module docstring).

    Args:
        core: a `SpecCore` over a kitchen world (``make("cook_serve-v0")`` or any backend
            whose world has the kitchen's `KitchenState`, `predicates` and a `library`).
        noise: standard deviation of Gaussian noise added to the linear velocity action.
        seed: the noise generator's seed.
    """

    def __init__(self, core, noise: float = 0.0, seed: int = 0) -> None:
        self.core = core
        self.noise = float(noise)
        self.generator = torch.Generator(device=getattr(core, "device", "cpu")).manual_seed(int(seed))
        world = core.world
        lib = getattr(world, "library", None)
        if lib is None:
            lib = PredicateLibrary(world.layout, world.homes)
        self.library: PredicateLibrary = lib
        self._plans = {}
        for agent in core.agents:
            compiled = core.runtimes[agent].compiled
            keys = compiled.predicates
            c, width = compiled.lit_index.shape
            task = torch.zeros(c, width, dtype=torch.bool)
            motion = [-1] * c
            motion_col = [0] * c
            grip = torch.zeros(c)
            motions: list[str] = []
            for i, clause in enumerate(compiled.clauses):
                for j, lit in enumerate(clause):
                    name, _ = parse_key(lit.predicate)
                    act = compiled.actionable[keys.index(lit.predicate)]
                    task[i, j] = act and name not in SAFETY
                    if not (lit.positive and act):
                        continue
                    if name == "GripperOpen":
                        grip[i] = -1.0
                    elif name == "GripperClosed":
                        grip[i] = 1.0
                    elif name in ("Reached", "On", "Over") and motion[i] < 0:
                        if lit.predicate not in motions:
                            motions.append(lit.predicate)
                        motion[i] = motions.index(lit.predicate)
                        motion_col[i] = keys.index(lit.predicate)
            self._plans[agent] = {
                "task": task,
                "motion": torch.tensor(motion, dtype=torch.long),
                "motion_col": torch.tensor(motion_col, dtype=torch.long),
                "grip": grip,
                "motions": tuple(motions),
            }
        n = core.num_envs
        self._goal = {a: torch.zeros(n, 3) for a in core.agents}
        self._has_goal = {a: torch.zeros(n, dtype=torch.bool) for a in core.agents}

    # -- the automaton's side -----------------------------------------------------------------------------
    def choose(self, agent: str, values: torch.Tensor | None = None) -> torch.Tensor:
        """(N,) the index of the clause (row of `CompiledFSPA.clauses`) each environment heads for, −1
        where q has no outgoing progress clause (it accepts)."""
        core = self.core
        compiled = core.runtimes[agent].compiled
        if values is None:
            values = self._values(agent)
        q = core.q[agent]
        plan = self._plans[agent]
        raw = compiled.literal_values(values)  # (N, C, L)
        big = torch.full_like(raw, 1e9)
        score = torch.where(plan["task"][None], raw, big).amin(dim=-1)  # (N, C)
        env_lit = ~compiled.lit_actionable & (compiled.lit_sign != 0)
        open_ = torch.where(env_lit[None], raw > 0, torch.ones_like(raw, dtype=torch.bool)).all(dim=-1)
        allowed = compiled.progress_mask[q]  # (N, C)
        # open clauses first (+8 outweighs any score difference: scores are clamped to ±3), then the score
        rank = torch.where(allowed, score.clamp(-3.0, 3.0) + 8.0 * open_.to(score.dtype), -torch.inf)
        best = rank.argmax(dim=1)
        return torch.where(allowed.any(dim=1), best, torch.full_like(best, -1))

    def edge(self, agent: str) -> torch.Tensor:
        """(N,) the FSPA edge (index into `CompiledFSPA.edges`) each environment heads for (−1: none)."""
        compiled = self.core.runtimes[agent].compiled
        c = self.choose(agent)
        return torch.where(c >= 0, compiled.clause_edge[c.clamp(min=0)], c)

    def _values(self, agent: str) -> torch.Tensor:
        world = self.core.world
        with torch.no_grad():  # as the automaton reads them (`SpecCore.predicates`: with its margins)
            return self.core.predicates(agent, world.get_state()).detach()

    # -- the world's side -----------------------------------------------------------------------------
    def _target(self, state, agent: str, key: str) -> tuple[torch.Tensor, bool]:
        """(N, 3) where the end effector should go to make `key` hold, and whether to go over the top."""
        lib = self.library
        name, args = parse_key(key)
        p = state.eef_pos[agent]
        if name == "Reached":
            return _point(lib, state, agent, args[0]), args[0] in OVERHEAD
        obj = args[0]
        centre = state.obj(obj)
        if name == "On":
            rest = _rest(lib, state, obj, args[1]).clone()
            rest[:, 2] += REST_LIFT
        else:  # Over(ketchup, bun)
            lay = lib.layout
            bun = state.obj("bun")
            rest = bun.clone()
            rest[:, 2] = bun[:, 2] + lay.bun_half[2] + OVER_HEIGHT + lay.ketchup_half_height
        carried = p + (rest - centre)
        k = OBJECTS.index(obj)
        held = state.attached[agent][:, k] > 0.5
        if obj in ("sausage", "ketchup", "red"):  # not in hand (yet): go and fetch it
            fetch = _point(lib, state, agent, obj)
            carried = torch.where(held[:, None], carried, fetch)
        return carried, True

    def act(self, agent: str) -> torch.Tensor:
        """(N, 7) the expert's action for `agent` at the core's current state."""
        core = self.core
        state = core.world.get_state()
        n = state.num_envs
        plan = self._plans[agent]
        values = self._values(agent)
        clause = self.choose(agent, values)
        has = clause >= 0
        c = clause.clamp(min=0)
        motion = torch.where(has, plan["motion"][c], torch.full_like(c, -1))
        grip = torch.where(has, plan["grip"][c], torch.zeros(n))
        # Within a clause, move first: the gripper acts once the motion literal holds by GRIP_MARGIN
        # (a grasp at the grasp point, a release at the rest pose), so each stage holds with a margin;
        # or once it holds at all and the end effector has stopped (it can get no closer).
        value = values.gather(1, plan["motion_col"][c][:, None])[:, 0]
        stopped = torch.linalg.vector_norm(state.eef_vel[agent], dim=1) < STOPPED
        # Reached(o) of an object in this hand: moving cannot bring it closer (let go, then grip again).
        carrying = torch.zeros(n, dtype=torch.bool)
        for m, key in enumerate(plan["motions"]):
            name, args = parse_key(key)
            if name == "Reached" and args[0] in OBJECTS:
                held = state.attached[agent][:, OBJECTS.index(args[0])] > 0.5
                carrying |= (motion == m) & held
        moving = (motion >= 0) & (value < GRIP_MARGIN) & ~((value > 0) & (stopped | carrying))
        grip = torch.where(moving, torch.zeros_like(grip), grip)
        grip = torch.where(carrying & (value <= 0), torch.full_like(grip, -1.0), grip)
        p = state.eef_pos[agent]
        fresh = self.core.t == 0  # a new episode: the last goal is the post it starts at
        self._goal[agent] = torch.where(fresh[:, None], p, self._goal[agent])
        self._has_goal[agent] = self._has_goal[agent] | fresh
        # Without a motion literal (waiting, gripping, releasing) hold the last goal (zero once there).
        goal = torch.where(self._has_goal[agent][:, None], self._goal[agent], p)
        for m, key in enumerate(plan["motions"]):
            sel = motion == m
            if not bool(sel.any()):
                continue
            target, overhead = self._target(state, agent, key)
            if overhead:
                target = _via_top(p, target)
            goal = torch.where(sel[:, None], target, goal)
        goal = torch.where(carrying[:, None], p, goal)
        lo, hi = (self.library.box_lo[agent] + BOX_INSET), (self.library.box_hi[agent] - BOX_INSET)
        goal = torch.minimum(torch.maximum(goal, lo.to(goal.dtype)), hi.to(goal.dtype))
        self._goal[agent] = torch.where((motion >= 0)[:, None], goal, self._goal[agent])
        self._has_goal[agent] = self._has_goal[agent] | (motion >= 0)
        action = torch.zeros(n, 7)
        action[:, :3] = ((goal - p) * GAIN - state.eef_vel[agent] * BRAKE).clamp(-1.0, 1.0)
        # An agent with nowhere to go makes way: within YIELD of the Apart margin of the other robot's
        # forearm it backs away from it (the other's shield would otherwise stop it short).
        others = [o for o in core.agents if o != agent]
        if others:
            d = forearm_gap(self.library, state, agent)
            dist = torch.linalg.vector_norm(d, dim=1, keepdim=True).clamp(min=1e-6)
            push = ((self.library.layout.apart_margin + YIELD - dist) * GAIN).clamp(0.0, 1.0)
            idle = (motion < 0)[:, None] & (push > 0)
            away = d / dist * push
            action[:, :3] = torch.where(idle, away, action[:, :3])
        if self.noise > 0:
            eps = torch.randn(n, 3, generator=self.generator) * self.noise
            action[:, :3] = (action[:, :3] + eps).clamp(-1.0, 1.0)
        action[:, 6] = grip
        return action

    def actions(self) -> dict[str, torch.Tensor]:
        """Every agent's action, zero for agents whose episode is over."""
        out = {}
        for a in self.core.agents:
            act = self.act(a)
            done = self.core.done.get(a) if isinstance(self.core.done, Mapping) else None
            if done is not None:
                act = torch.where(done[:, None], torch.zeros_like(act), act)
            out[a] = act
        return out


def _via_top(p: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The next waypoint towards `target` going over the top: rise, travel at CLEARANCE, descend."""
    far = torch.linalg.vector_norm(target[:, :2] - p[:, :2], dim=1) > XY_TOL
    z_travel = torch.maximum(target[:, 2] + CLEARANCE, torch.minimum(p[:, 2], target[:, 2] + 2 * CLEARANCE))
    low = p[:, 2] < z_travel - LIFT_TOL
    rise = torch.stack([p[:, 0], p[:, 1], z_travel], dim=1)
    travel = torch.stack([target[:, 0], target[:, 1], z_travel], dim=1)
    way = torch.where(low[:, None], rise, travel)
    return torch.where(far[:, None], way, target)


# -- episodes ---------------------------------------------------------------------------------------------
