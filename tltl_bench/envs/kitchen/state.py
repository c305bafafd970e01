"""The kitchen's world state: named torch tensors with a leading batch dimension N.

The same structure serves both backends of this world (the robosuite simulation of `cook_serve-v0`, and
the batched path level, `path.py`): the predicates (`predicates.py`) and the shield's linear model
(`KitchenState.predict`) read only this.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from tltl_bench.envs.kitchen.layout import AGENTS, OBJECTS
from tltl_bench.util import compiled
from tltl_bench.util.lazy import DeferredFields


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

    def rows(self, index: torch.Tensor) -> KitchenState:
        """The environments `index` ((M,) long), as ``map(lambda v: v.index_select(0, index))``, each
        field indexed when it is first read.

        Why: a predicate plan on a few rows (the world's rules evaluate two a step) reads a handful of
        the 22 tensors, and at N in the thousands each indexing costs a torch op's overhead whatever M
        is. The values are those of this state when read: it must not be written in place meanwhile
        (no state is; the world writes new tensors)."""
        return _Rows.of(self, index)

    def predict(
        self,
        agent: str,
        action: torch.Tensor,
        gain: float | Sequence[float],
        damping: float | Sequence[float],
        dt: float,
        gripper_rate: float,
    ) -> KitchenState:
        """The state after `action` under the linear end-effector model (paper Eq. 15).

        ``p' = p + damping·dt·v + gain·a[:3]`` (the carried-over velocity is the W1 part, the commanded
        displacement the W2 part; `gain` and `damping` one number or one per axis x, y, z),
        ``g' = clip(g + gripper_rate·a[6], 0, 1)``; objects attached to the agent's gripper move with it.
        Everything else is held constant (the other agent is not predicted). Differentiable in `action`.
        """
        carry = _constant(np.multiply(damping, dt), action)  # damping·dt in double first
        gain = _constant(gain, action)
        delta = carry * self.eef_vel[agent] + gain * action[:, :3]
        raw = self.gripper[agent] + gripper_rate * action[:, 6]
        grip = torch.clamp(raw, 0.0, 1.0)
        free = ((raw > 0.0) & (raw < 1.0)).to(action.dtype)
        return replace(
            self,
            eef_pos={**self.eef_pos, agent: self.eef_pos[agent] + delta},
            gripper={**self.gripper, agent: grip},
            obj_pos=self.carried(self.attached[agent], delta),
            origin=Prediction(agent, self, action, gain, gripper_rate * free),
        )

    def carried(self, attached: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """(N, K, 3) the object centres with the `attached` ones (N, K) moved by `delta` (N, 3).

        The dense ``obj_pos + attached[..., None] * delta[:, None, :]`` broadcasts over two short inner
        dimensions (K and 3), which torch's CPU kernels run element by element: at N = 4096 it costs
        more than the rest of `predict`. Usually only a few environments have anything attached, so
        the formula runs on those rows and the others are shared or copied: they would get
        ``x + 0·δ = x``, so the result is the dense one to the bit. Under autograd (an action that
        requires grad) the dense formula keeps the graph exactly as it was.
        """
        # the tensor route takes the dense formula too: a gather of the rows has a size the host must read
        dense = (delta.requires_grad and torch.is_grad_enabled()) or compiled.tensor_route(delta)
        rows = None if dense else torch.nonzero(attached.any(dim=1)).flatten()
        if rows is None or 2 * len(rows) > len(attached):  # most rows: the dense formula beats indexing
            return self.obj_pos + attached[..., None] * delta[:, None, :]
        if len(rows) == 0:
            return self.obj_pos  # unchanged, as the other fields `predict` holds constant
        moved = self.obj_pos.index_select(0, rows) + (
            attached.index_select(0, rows)[..., None] * delta.index_select(0, rows)[:, None, :]
        )
        return self.obj_pos.index_copy(0, rows, moved)


_CONSTANTS: dict[tuple, torch.Tensor] = {}


def _constant(value, like: torch.Tensor) -> torch.Tensor:
    """`value` (a number or numbers) as a tensor of `like`'s dtype and device, made once (a tensor made
    from numbers in a step is a copy the device waits for)."""
    arr = np.asarray(value)
    key = (arr.shape, arr.dtype.str, arr.tobytes(), like.dtype, like.device)
    got = _CONSTANTS.get(key)
    if got is None:
        got = _CONSTANTS.setdefault(key, torch.as_tensor(arr, dtype=like.dtype, device=like.device))
    return got


@dataclass(frozen=True)
class _Rows(DeferredFields, KitchenState):
    """`KitchenState.rows`: a state whose fields are given as functions, each called when the field is
    first read (`DeferredFields`)."""

    _deferred = tuple(f for f in KitchenState.__dataclass_fields__ if f != "origin")

    @staticmethod
    def of(source: KitchenState, index: torch.Tensor) -> _Rows:
        def field(name: str):
            def compute():
                v = getattr(source, name)
                if isinstance(v, Mapping):
                    return {k: x.index_select(0, index) for k, x in v.items()}
                return v.index_select(0, index)

            return compute

        return _Rows(**{name: field(name) for name in _Rows._deferred})


def observation(library, state: KitchenState, agent: str) -> torch.Tensor:
    """(N, 54) an agent's world features, the same for every backend (see ``cook_serve.py``, "Spaces"):
    own pose, velocity and gripper; the other robot's position and gripper; the switch; the objects; the
    ketchup stand; the timers and flags; what this agent holds (one-hot). `library`: the predicate
    library, whose geometry gives the serve region."""
    s = state
    n = s.num_envs
    other = AGENTS[1 - AGENTS.index(agent)]
    lay = library.layout
    green = s.obj("green")[:, :2] - library.serve_c
    present = ((library.serve_half - green.abs()).amin(dim=1, keepdim=True) > 0).float()
    parts = [
        s.eef_pos[agent],
        s.eef_quat[agent],
        s.eef_vel[agent],
        s.gripper[agent][:, None],
        s.eef_pos[other],
        s.gripper[other][:, None],
        s.switch_angle[:, None],
        s.knob_pos,
        s.obj_pos.reshape(n, -1),
        s.obj_quat[:, OBJECTS.index("ketchup")],
        s.stand_pos,
        (s.cook_time / lay.cook_steps).clamp(max=2.0)[:, None],
        (s.ketchup_time / lay.ketchup_steps).clamp(max=2.0)[:, None],
        s.hotdog_ready[:, None],
        present,
        s.attached[agent],
    ]
    return torch.cat(parts, dim=1)


@dataclass(frozen=True)
class Prediction:
    """How `KitchenState.predict` made a state: from `base` under `action` (for exact fast gradients).

    The predicted state depends on the action only through z = (Δp, g'), the agent's end-effector
    displacement (which attached objects share) and its new gripper state, with ∂Δp/∂a_v = diag(gain) and
    ∂g'/∂a_g = `grip_slope` (zero where the gripper is clamped at 0 or 1). See
    `linearize.linearize_plan`.
    """

    agent: str
    base: KitchenState
    action: torch.Tensor
    gain: torch.Tensor  # () or (3,): per axis
    grip_slope: torch.Tensor
