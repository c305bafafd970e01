"""A scripted expert for nav2d-v0, derived from the robot's FSPA (for demonstrations).

Like the kitchen's `KitchenExpert`, the expert does not know the task: at each step it reads the FSPA
state q and the predicate values, and

1. **chooses a clause** of D(q) (`CompiledFSPA.progress_mask`: the guards of the edges from q to
   non-trap states other than q) with the highest robustness of its task literals (the ``In(r)``
   literals; the ``Inside(wall)`` literals are left out of the score because every clause carries
   them);
2. **drives towards the centre of the region of the clause's positive ``In(r)`` literal** at full speed
   (slowing down within `SLOW` of the centre), steering around every region whose ``In(r)`` alone
   fires a trap edge of q (the obstacle D; C before A or B is visited): within `INFLUENCE` of such a
   region's border the component of the velocity towards its centre is turned into a tangential one.

Run it with the CBF shield on: the steering keeps it clear of the regions almost always, and the shield
catches the rest. The expert reads only the world's positions, the predicate values and the compiled
automaton.
"""

from __future__ import annotations

import torch

from tltl_bench.logic.ast import parse_key

INFLUENCE = 0.15
"""Distance from an avoided region's border within which the expert steers around it."""
SLOW = 0.1
"""Distance to the target centre within which the expert slows down (proportionally)."""


class Nav2dExpert:
    """The FSPA-derived scripted expert of nav2d's robot (see the module docstring).

    Args:
        core: a `SpecCore` over a `Nav2dWorld` (``make("nav2d-v0", num_envs=N)``).
        noise: standard deviation of Gaussian noise added to the action (then clipped to [-1, 1]).
        seed: the noise generator's seed.
    """

    def __init__(self, core, noise: float = 0.0, seed: int = 0) -> None:
        self.core = core
        self.noise = float(noise)
        self.generator = torch.Generator().manual_seed(int(seed))
        world = core.world
        names = list(world.layout.names)
        self._plans = {}
        for agent in core.agents:
            compiled = core.runtimes[agent].compiled
            c = len(compiled.clauses)
            width = compiled.lit_index.shape[1]
            task = torch.zeros(c, width, dtype=torch.bool)
            target = torch.full((c,), -1, dtype=torch.long)
            fires = torch.zeros(c, len(names), dtype=torch.bool)  # clause = In(r) alone
            for i, clause in enumerate(compiled.clauses):
                for j, lit in enumerate(clause):
                    name, args = parse_key(lit.predicate)
                    if name != "In":
                        continue
                    task[i, j] = True
                    if lit.positive and target[i] < 0:
                        target[i] = names.index(args[0])
                if len(clause) == 1 and clause[0].positive and parse_key(clause[0].predicate)[0] == "In":
                    fires[i, names.index(parse_key(clause[0].predicate)[1][0])] = True
            # (Q, R): regions whose entry alone takes q to the trap
            avoid = (compiled.trap_mask[:, :, None] & fires[None]).any(dim=1)
            self._plans[agent] = {"task": task, "target": target, "avoid": avoid}

    def choose(self, agent: str, values: torch.Tensor | None = None) -> torch.Tensor:
        """(N,) the clause (row of `CompiledFSPA.clauses`) each environment heads for, −1 where q has no
        outgoing progress clause (it accepts)."""
        core = self.core
        compiled = core.runtimes[agent].compiled
        if values is None:
            values = core.values[agent]
        raw = compiled.literal_values(values)  # (N, C, L)
        plan = self._plans[agent]
        score = torch.where(plan["task"][None], raw, torch.full_like(raw, 1e9)).amin(dim=-1)
        allowed = compiled.progress_mask[core.q[agent]]
        rank = torch.where(allowed, score, torch.full_like(score, -torch.inf))
        best = rank.argmax(dim=1)
        return torch.where(allowed.any(dim=1), best, torch.full_like(best, -1))

    def act(self, agent: str) -> torch.Tensor:
        """(N, 2) the expert's velocity for `agent` at the core's current state."""
        world = self.core.world
        plan = self._plans[agent]
        p = world.pos
        n = p.shape[0]
        clause = self.choose(agent)
        region = torch.where(clause >= 0, plan["target"][clause.clamp(min=0)], torch.full_like(clause, -1))
        has = region >= 0
        goal = torch.where(has[:, None], world.centres[region.clamp(min=0)], p)
        delta = goal - p
        dist = torch.linalg.vector_norm(delta, dim=1, keepdim=True)
        v = delta / dist.clamp(min=1e-6)
        avoid = plan["avoid"][self.core.q[agent]]  # (N, R)
        avoid = avoid & (torch.arange(avoid.shape[1])[None] != region[:, None])
        for r in range(avoid.shape[1]):
            off = world.centres[r][None] - p  # towards the region's centre
            d = torch.linalg.vector_norm(off, dim=1, keepdim=True).clamp(min=1e-6)
            u = off / d
            towards = (v * u).sum(dim=1, keepdim=True)
            near = (d - world.radii[r]) < INFLUENCE
            tangent = v - towards * u
            # straight at the centre: turn left (any fixed side will do)
            left = torch.stack([-u[:, 1], u[:, 0]], dim=1)
            small = torch.linalg.vector_norm(tangent, dim=1, keepdim=True) < 1e-3
            tangent = torch.where(small, left, tangent)
            tangent = tangent / torch.linalg.vector_norm(tangent, dim=1, keepdim=True).clamp(min=1e-6)
            # the closer to the border, the more tangential (and a push outwards inside the margin)
            w = ((world.radii[r] + INFLUENCE - d) / INFLUENCE).clamp(0.0, 1.0)
            steer = (1 - w) * v + w * tangent - (w > 0.8) * 0.5 * u
            steer = steer / torch.linalg.vector_norm(steer, dim=1, keepdim=True).clamp(min=1e-6)
            v = torch.where((avoid[:, r : r + 1] & near & (towards > 0)), steer, v)
        speed = (dist / SLOW).clamp(max=1.0)
        action = torch.where(has[:, None], v * speed, torch.zeros(n, 2))
        if self.noise > 0:
            action = action + torch.randn(n, 2, generator=self.generator) * self.noise
        return action.clamp(-1.0, 1.0)
