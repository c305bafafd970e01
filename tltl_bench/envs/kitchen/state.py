"""The kitchen's world state: named torch tensors with a leading batch dimension N.

The same structure serves every backend of this world (the robosuite simulation of `cook_serve-v0`, and
later a fast batched "path" backend): the predicates (`predicates.py`) and the shield's linear model
(`KitchenState.predict`) read only this.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import torch

from tltl_bench.envs.kitchen.layout import OBJECTS


@dataclass(frozen=True)
class KitchenState:
    """One state of N kitchens (every tensor has a leading N).

    Per agent (``"jaco"``, ``"baxter"``; Baxter's serving arm is its right arm):

    Attributes:
        eef_pos: (N, 3) end-effector (grip site) position, metres, world frame.
        eef_quat: (N, 4) end-effector orientation, unit quaternion (w, x, y, z).
        eef_vel: (N, 3) end-effector linear velocity, m/s.
        gripper: (N,) g ∈ [0, 1], the commanded closure (0 open, 1 closed).
        attached: (N, K) 1.0 where object k moves with this agent's gripper (held, or carried by a held
            plate), else 0.0; K = len(OBJECTS).
        held: (N,) index into OBJECTS of the object this agent holds, −1 for none.

    World:

    Attributes:
        obj_pos: (N, K, 3) object centres in OBJECTS order (sausage, bun, ketchup, red, blue, green).
        obj_quat: (N, K, 4) object orientations (w, x, y, z).
        switch_angle: (N,) the grill switch's hinge angle, radians (on when > π/6).
        knob_pos: (N, 3) the switch knob's position (it moves with the lever).
        stand_pos: (N, 3) where the ketchup bottle stood at reset (its stand).
        cook_time: (N,) steps the sausage has lain on the grill while the grill was on.
        ketchup_time: (N,) steps the bottle has been held over the bun.
        hotdog_ready: (N,) 1.0 once a cooked sausage with ketchup lies on the bun (latched), else 0.0.
        customer_time: (N,) the customer's arrival step.
        t: (N,) steps since reset.
        origin: for a state made by `predict`, how it was made (see `Prediction`); None otherwise.
    """

    eef_pos: Mapping[str, torch.Tensor]
    eef_quat: Mapping[str, torch.Tensor]
    eef_vel: Mapping[str, torch.Tensor]
    gripper: Mapping[str, torch.Tensor]
    attached: Mapping[str, torch.Tensor]
    held: Mapping[str, torch.Tensor]
    obj_pos: torch.Tensor
    obj_quat: torch.Tensor
    switch_angle: torch.Tensor
    knob_pos: torch.Tensor
    stand_pos: torch.Tensor
    cook_time: torch.Tensor
    ketchup_time: torch.Tensor
    hotdog_ready: torch.Tensor
    customer_time: torch.Tensor
    t: torch.Tensor
    origin: Prediction | None = field(default=None, compare=False, repr=False)

    @property
    def num_envs(self) -> int:
        return int(self.obj_pos.shape[0])

    def obj(self, name: str) -> torch.Tensor:
        """(N, 3) the centre of object `name`."""
        return self.obj_pos[:, OBJECTS.index(name)]

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> KitchenState:
        """The state with `fn` applied to every tensor (e.g. to repeat or index the batch)."""
        values = {}
        for name in self.__dataclass_fields__:
            if name == "origin":
                continue
            v = getattr(self, name)
            values[name] = {k: fn(x) for k, x in v.items()} if isinstance(v, Mapping) else fn(v)
        return KitchenState(**values)

    def predict(
        self, agent: str, action: torch.Tensor, gain: float, damping: float, dt: float, gripper_rate: float
    ) -> KitchenState:
        """The state after `action` under the linear end-effector model (paper Eq. 15).

        ``p' = p + damping·dt·v + gain·a[:3]`` (the carried-over velocity is the W1 part, the commanded
        displacement the W2 part), ``g' = clip(g + gripper_rate·a[6], 0, 1)``; objects attached to the
        agent's gripper move with it. Everything else is held constant (the other agent is not predicted).
        Differentiable in `action`.
        """
        delta = damping * dt * self.eef_vel[agent] + gain * action[:, :3]
        raw = self.gripper[agent] + gripper_rate * action[:, 6]
        grip = torch.clamp(raw, 0.0, 1.0)
        obj_pos = self.obj_pos + self.attached[agent][..., None] * delta[:, None, :]
        free = ((raw > 0.0) & (raw < 1.0)).to(action.dtype)
        return replace(
            self,
            eef_pos={**self.eef_pos, agent: self.eef_pos[agent] + delta},
            gripper={**self.gripper, agent: grip},
            obj_pos=obj_pos,
            origin=Prediction(agent, self, action, gain, gripper_rate * free),
        )


@dataclass(frozen=True)
class Prediction:
    """How `KitchenState.predict` made a state: from `base` under `action` (for exact fast gradients).

    The predicted state depends on the action only through z = (Δp, g'), the agent's end-effector
    displacement (which attached objects share) and its new gripper state, with ∂Δp/∂a_v = gain·I and
    ∂g'/∂a_g = `grip_slope` (zero where the gripper is clamped at 0 or 1). See
    `predicates.linearised`.
    """

    agent: str
    base: KitchenState
    action: torch.Tensor
    gain: float
    grip_slope: torch.Tensor
