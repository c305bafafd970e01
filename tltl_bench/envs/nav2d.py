"""nav2d-v0: the 2D running example of the paper (Fig. 7), as a PettingZoo ParallelEnv.

A point robot moves in the arena [-1, 1]² with velocity actions a ∈ [-1, 1]²; each step it moves by
``step_size · a`` (the linear dynamics p_{t+1} = p_t + W2 a_t of Eq. 15). Its task (``tasks/nav2d.tltl``)::

    (F In(A) | F In(B)) & F In(C) & (!In(C) U (In(A) | In(B))) & G !In(D)

visit A or B, then C, never entering C before A or B, and never entering the obstacle D. Predicates are
``In(r) = d_r − ‖p − c_r‖`` (positive inside disc r) and ``Inside(w)``, the distance to wall w (``1 + x`` for
the west wall, ``1 − x`` east, ``1 + y`` south, ``1 − y`` north). The knowledge base adds the rule that the
robot stays inside all four walls and the fact that the regions do not overlap. (Four affine wall
predicates rather than one ``min``: the shield linearises each barrier, and a ``min`` hides the second
wall at a corner.)

Agents: ``robot`` (one agent; the multi-agent machinery is shared with the kitchen).

Observation (float32): the robot's position and its offset to each region centre (10 numbers in
[-2, 2]), followed by the one-hot FSPA state. Action: (vx, vy) ∈ [-1, 1]².

Arguments (`tltl_bench.envs.make("nav2d-v0", ...)`, the batched core):
    shield (bool, True): the CBF shield corrects every action so that no trap edge fires.
    knowledge (bool, True): use the knowledge base.
    horizon (int, 200): steps before truncation.
    alpha (float, 0.5): the CBF rate.
    step_size (float, 0.05): distance per step at full speed.
    num_envs (int, 1): N, environments in the batched core (`SpecCore`, torch tensors with a leading N
        dimension). ``make_parallel_env("nav2d-v0")`` is the PettingZoo env (N = 1, ``render_mode``
        None or ``"rgb_array"``).

Reset: the start position is uniform over the arena outside every region (margin 0.05).
Termination at acceptance and at the trap; truncation at the horizon.

Version history: v0, first release.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from tltl_bench.envs.base import BatchedWorld
from tltl_bench.envs.core import SpecCore
from tltl_bench.logic.spec import load_spec, task_path

WALLS = ("west", "east", "south", "north")


@dataclass(frozen=True)
class Arena:
    """Region centres and radii of the arena [-1, 1]²."""

    centres: tuple[tuple[float, float], ...] = ((-0.6, 0.55), (0.6, 0.55), (0.0, -0.65), (0.0, 0.05))
    radii: tuple[float, ...] = (0.2, 0.2, 0.2, 0.3)
    names: tuple[str, ...] = ("A", "B", "C", "D")
    half_size: float = 1.0


class Nav2dWorld(BatchedWorld):
    """N point robots (one per environment) in the nav2d arena; torch state."""

    def __init__(self, num_envs: int = 1, step_size: float = 0.05, layout: Arena | None = None) -> None:
        self.layout = layout or Arena()
        self.agents = ("robot",)
        self.num_envs = int(num_envs)
        self.step_size = float(step_size)
        self.centres = torch.tensor(self.layout.centres, dtype=torch.float32)
        self.radii = torch.tensor(self.layout.radii, dtype=torch.float32)
        keys = tuple(f"In({n})" for n in self.layout.names) + tuple(f"Inside({w})" for w in WALLS)
        self.predicate_keys = {"robot": keys}
        self.actionable = {"robot": dict.fromkeys(keys, True)}
        self.action_dim = {"robot": 2}
        self.obs_dim = {"robot": 2 + 2 * len(self.layout.names)}
        self.obs_low = {"robot": -2.0}
        self.obs_high = {"robot": 2.0}
        self.action_low = {"robot": -1.0}
        self.action_high = {"robot": 1.0}
        self.shield_dims = {"robot": None}
        self.pos = torch.zeros(self.num_envs, 2)
        self._walls = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # ∇ of Inside(w)

    def reset(self, mask: torch.Tensor, generator: torch.Generator) -> None:
        n = int(mask.sum())
        if n == 0:
            return
        lim = self.layout.half_size - 0.05
        out = torch.empty(n, 2)
        todo = torch.ones(n, dtype=torch.bool)
        while bool(todo.any()):  # rejection sampling: start outside every region
            k = int(todo.sum())
            cand = (torch.rand(k, 2, generator=generator) * 2 - 1) * lim
            d = torch.linalg.vector_norm(cand[:, None, :] - self.centres[None], dim=-1)
            ok = (d > self.radii[None] + 0.05).all(dim=1)
            idx = torch.nonzero(todo).flatten()
            out[idx[ok]] = cand[ok]
            todo[idx[ok]] = False
        self.pos = self.pos.clone()
        self.pos[mask] = out

    def get_state(self) -> torch.Tensor:
        return self.pos

    def set_state(self, pos: torch.Tensor) -> None:
        self.pos = pos.clone()

    def predict(self, agent: str, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return state + self.step_size * action

    def step(self, actions) -> None:
        self.pos = self.predict("robot", self.pos, actions["robot"])

    def predicates(self, agent: str, state: torch.Tensor) -> torch.Tensor:
        d = torch.linalg.vector_norm(state[:, None, :] - self.centres[None], dim=-1)
        inside = self.radii[None] - d
        h = self.layout.half_size
        x, y = state[:, 0:1], state[:, 1:2]
        return torch.cat([inside, h + x, h - x, h + y, h - y], dim=1)

    def linearize(
        self, agent: str, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, P) values at the state predicted under `action` and (N, P, 2) their action Jacobian, in
        closed form (the same numbers autograd gives, without a backward pass per predicate)."""
        pred = self.predict(agent, state, action.detach())
        values = self.predicates(agent, pred)
        d = pred[:, None, :] - self.centres[None]
        norm = torch.linalg.vector_norm(d, dim=-1, keepdim=True)
        towards = torch.where(norm > 0, -d / norm.clamp_min(1e-12), torch.zeros_like(d))
        walls = self._walls.expand(len(pred), 4, 2)
        return values, self.step_size * torch.cat([towards, walls], dim=1)

    def observe(self, agent: str) -> torch.Tensor:
        rel = (self.centres[None] - self.pos[:, None, :]).reshape(self.num_envs, -1)
        return torch.cat([self.pos, rel], dim=1)

    def render(self, i: int = 0, size: int = 256) -> np.ndarray:
        """An RGB image of environment i (regions, robot), drawn with numpy."""
        h = self.layout.half_size
        ys, xs = np.mgrid[0:size, 0:size]
        px = (xs + 0.5) / size * 2 * h - h
        py = h - (ys + 0.5) / size * 2 * h
        img = np.full((size, size, 3), 245, dtype=np.uint8)
        colours = [(120, 170, 255), (120, 220, 150), (255, 200, 90), (90, 90, 90)]
        for (cx, cy), r, col in zip(self.layout.centres, self.layout.radii, colours):
            img[(px - cx) ** 2 + (py - cy) ** 2 < r * r] = col
        x, y = self.pos[i].tolist()
        img[(px - x) ** 2 + (py - y) ** 2 < (0.03 * h) ** 2] = (220, 30, 30)
        return img


def make_nav2d(
    shield: bool = True,
    knowledge: bool = True,
    horizon: int = 200,
    alpha: float = 0.5,
    step_size: float = 0.05,
    num_envs: int = 1,
    spec: str | Path | None = None,
    shield_options: dict | None = None,
    goal_features: bool = False,
) -> SpecCore:
    """Make nav2d-v0's core (see the module docstring for every option)."""
    loaded = load_spec(spec or task_path("nav2d.tltl"), require_task=True)
    world = Nav2dWorld(num_envs=num_envs, step_size=step_size)
    return SpecCore(
        world,
        {"robot": loaded},
        shield=shield,
        knowledge=knowledge,
        horizon=horizon,
        alpha=alpha,
        shield_options=shield_options,
        goal_features=goal_features,
    )
