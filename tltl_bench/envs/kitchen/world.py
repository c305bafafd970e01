"""The kitchen as a batched world (N = 1) over the robosuite scene.

`KitchenWorld` turns agent actions into robosuite commands and carries out the task's modelling rules
(`rules.KitchenRules`, written once for both backends: grasps weld, the switch toggles, a timer cooks,
ketchup flows while the bottle is held over the bun, the customer arrives at a random step) in MuJoCo,
and exposes the result as a `KitchenState` for the predicates, the shield's linear model and the
observations (`rules.KitchenBackend`). Every rule is documented in the environment's page,
`tltl_bench.envs.kitchen.cook_serve`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace

import mujoco
import numpy as np
import torch

from tltl_bench.envs.kitchen.layout import ACTION_DIM, AGENTS, CARRIED_BY, OBJECTS, Layout, load_dynamics
from tltl_bench.envs.kitchen.rules import KitchenBackend, draw, object_positions
from tltl_bench.envs.kitchen.scene import GRASPABLE, KitchenScene
from tltl_bench.envs.kitchen.state import KitchenState

_SAUSAGE_QUAT = np.array([1.0, 0.0, 0.0, 0.0])  # lying along y
_UP = np.array([1.0, 0.0, 0.0, 0.0])
HOLD_GAIN = 4.0
"""With ``hold_orientation``, the angular-velocity command per radian of orientation error (a critically
stable feedback for the OSC's response, about 0.03 rad per step per unit command with 0.67 carried over)."""


class KitchenWorld(KitchenBackend):
    """Jaco and Baxter in the robosuite kitchen; one environment (N = 1).

    Args:
        predicate_keys: per agent, the predicate instances it needs (its spec's), in column order.
        layout: geometry and timing (default `Layout()`).
        randomize: randomise the plates, the ketchup and the customer at each reset (else nominal).
        ketchup_tilt: the bottle must be tilted at least this much (radians from upright) for ketchup to
            flow; 0 counts holding it over the bun.
        render_size: (height, width) of rendered images.
        hold_orientation: ignore the angular-velocity action (dimensions 3–5) and command instead the
            rotation back to the gripper's orientation at reset (``HOLD_GAIN`` per radian of error):
            robosuite's delta OSC re-anchors its goal at the achieved pose every step, so a rotation
            command drags the grip site sideways (a 0.7 command about x moves Jaco's by 8.6 cm in 8
            steps) and small orientation errors are never undone.
    """

    def __init__(
        self,
        predicate_keys: Mapping[str, Sequence[str]],
        layout: Layout | None = None,
        *,
        randomize: bool = True,
        ketchup_tilt: float = 0.0,
        render_size: tuple[int, int] = (240, 320),
        hold_orientation: bool = False,
    ) -> None:
        self.layout = layout = layout or Layout()
        self.randomize = bool(randomize)
        self.hold_orientation = bool(hold_orientation)
        self.num_envs = 1
        self.scene = KitchenScene(layout, render_size=render_size)
        self.scene.set_object_poses(self._poses(None))
        self.scene.reset()
        self._set_up(predicate_keys, layout, self.scene.home, load_dynamics(), ketchup_tilt)
        reading = self.scene.read()
        self._hold_quat = {a: reading[f"{a}_quat"].copy() for a in AGENTS}
        self._clear()
        self._state = self._build_state()
        self.obs_dim = {a: int(self.observe(a).shape[1]) for a in AGENTS}

    # -- reset ---------------------------------------------------------------------------------------
    def _poses(self, generator: torch.Generator | None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Object poses for a reset (`rules.draw`: the ranges' centres, or uniform samples without
        overlaps), float64; the customer's step and spot drawn with them are kept for `reset`."""
        xy, arrival, spot = draw(self.layout, 1, generator)
        pos = object_positions(self.layout, xy)[0].numpy()
        self._customer = (int(arrival[0]), spot[0].numpy())
        quat = {"sausage": _SAUSAGE_QUAT}
        return {name: (pos[k], quat.get(name, _UP)) for k, name in enumerate(OBJECTS)}

    def _clear(self) -> None:
        self.grip = dict.fromkeys(AGENTS, 0.0)
        self.held = dict.fromkeys(AGENTS, -1)
        self.attached = {a: np.zeros(len(OBJECTS)) for a in AGENTS}
        self.cook_time = 0.0
        self.ketchup_time = 0.0
        self.ready = 0.0
        self.switch_on_target = False
        self.t = 0
        self.customer_time, self.customer_spot = self._customer  # drawn with the poses
        self.stand = self.scene.read()["obj_pos"][OBJECTS.index("ketchup")].copy()

    def reset(self, mask: torch.Tensor, generator: torch.Generator) -> None:
        if not bool(mask.any()):
            return
        self.scene.set_object_poses(self._poses(generator if self.randomize else None))
        self.scene.reset()
        self._clear()
        self._state = self._build_state()

    # -- step ----------------------------------------------------------------------------------------
    def step(self, actions: Mapping[str, torch.Tensor]) -> None:
        lay = self.layout
        act = {a: np.asarray(actions[a], dtype=np.float64).reshape(-1)[:ACTION_DIM] for a in AGENTS}
        for a in AGENTS:
            g0 = self.grip[a]
            g1 = float(np.clip(g0 + lay.gripper_rate * act[a][6], 0.0, 1.0))
            self.grip[a] = g1
            if g0 < 0.5 <= g1:
                self._close(a)
            elif g1 < 0.5 <= g0:
                self._open(a)
        if self.hold_orientation:
            for a in AGENTS:
                act[a] = np.r_[act[a][:3], self._hold(a), act[a][6:]]
        command = {a: np.r_[np.clip(act[a][:6], -1, 1), 1.0 if self.grip[a] >= 0.5 else -1.0] for a in AGENTS}
        self.scene.step(self.scene.action_vector(command))
        self.t += 1
        spot = torch.from_numpy(np.asarray(self.customer_spot, dtype=np.float64))[None]
        rows, green = self.rules.arrivals(torch.tensor([self.t]), torch.tensor([self.customer_time]), spot)
        if len(rows):  # the customer puts the green plate in the serve region
            self.scene.move_object("green", green[0].numpy(), _UP)
        state = self._build_state()
        cook, ketchup, ready = self.rules.timers(state)
        self.cook_time, self.ketchup_time, self.ready = float(cook[0]), float(ketchup[0]), float(ready[0])
        self._state = replace(state, cook_time=cook, ketchup_time=ketchup, hotdog_ready=ready)

    def _hold(self, agent: str) -> np.ndarray:
        """The angular-velocity command that turns `agent`'s gripper back to its orientation at reset."""
        now = self._state.eef_quat[agent][0].numpy().astype(np.float64)
        inverse, error, axis = np.empty(4), np.empty(4), np.empty(3)
        mujoco.mju_negQuat(inverse, now)
        mujoco.mju_mulQuat(error, self._hold_quat[agent], inverse)  # world frame: now -> reset
        mujoco.mju_quat2Vel(axis, error, 1.0)
        return HOLD_GAIN * axis

    def _close(self, agent: str) -> None:
        """The gripper closed: the rule (`KitchenRules.grasp`) on this state, carried out in the scene: the
        object grasped (and what its plate carries) welded to the hand, or the switch toggled."""
        if self.held[agent] >= 0:
            return
        f32 = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32))[None]  # noqa: E731
        held = {a: torch.tensor([self.held[a]]) for a in AGENTS}
        attached = {a: f32(self.attached[a]) for a in AGENTS}
        on = self.layout.switch_on_angle
        target = torch.tensor([on if self.switch_on_target else 0.0])
        row, closing = torch.zeros(1, dtype=torch.long), torch.ones(1, dtype=torch.bool)
        out = self.rules.grasp(agent, self._state, row, closing, held, attached, target)
        if out is None:  # nothing within reach
            return
        k = int(out[0][0])
        if k < 0:  # the switch
            self.switch_on_target = not self.switch_on_target
            self.scene.set_switch_target(on if self.switch_on_target else 0.0)
            return
        self.scene.attach(agent, OBJECTS[k])
        self.held[agent] = k
        self.attached[agent] = out[1][0].numpy().astype(np.float64)
        for obj in CARRIED_BY.get(OBJECTS[k], ()):
            if self.attached[agent][OBJECTS.index(obj)]:
                self.scene.attach(OBJECTS[k], obj)

    def _open(self, agent: str) -> None:
        self.scene.release(agent)
        self.held[agent] = -1
        self.attached[agent][:] = 0.0

    # -- snapshots (mid-task starts, `tltl_bench.envs.stages`) -----------------------------------------
    _RULE_FIELDS = ("cook_time", "ketchup_time", "ready", "switch_on_target", "t", "customer_time")

    def snapshot(self) -> dict[str, torch.Tensor]:
        """The simulator's state (`KitchenScene.snapshot`) and the rules' (grippers, grasps, timers,
        switch, customer), each entry (1, ...) float64."""
        out = {f"sim/{k}": v for k, v in self.scene.snapshot().items()}
        for a in AGENTS:
            out[f"grip/{a}"] = np.array([self.grip[a]])
            out[f"held/{a}"] = np.array([self.held[a]], float)
            out[f"attached/{a}"] = self.attached[a].copy()
        for k in self._RULE_FIELDS:
            out[k] = np.array([float(getattr(self, k))])
        out["customer_spot"] = np.asarray(self.customer_spot, float).copy()
        out["stand"] = np.asarray(self.stand, float).copy()
        return {k: torch.as_tensor(np.asarray(v, dtype=np.float64))[None] for k, v in out.items()}

    @staticmethod
    def at_rest(rows: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Snapshot `rows` with every joint still (MuJoCo's qvel and its solver's warm start zero)."""
        still = ("sim/qvel", "sim/qacc_warmstart")
        return {k: torch.zeros_like(v) if k in still else v for k, v in rows.items()}

    def restore(self, mask: torch.Tensor, rows: Mapping[str, torch.Tensor]) -> None:
        """Set the environment to snapshot `rows` (each (1, ...)) if `mask` selects it."""
        if not bool(torch.as_tensor(mask).reshape(-1)[0]):
            return
        row = {k: v[0].numpy() for k, v in rows.items()}
        self.scene.restore({k[4:]: v for k, v in row.items() if k.startswith("sim/")})
        for a in AGENTS:
            self.grip[a] = float(row[f"grip/{a}"][0])
            self.held[a] = int(row[f"held/{a}"][0])
            self.attached[a] = row[f"attached/{a}"].copy()
        self.cook_time = float(row["cook_time"][0])
        self.ketchup_time = float(row["ketchup_time"][0])
        self.ready = float(row["ready"][0])
        self.switch_on_target = bool(row["switch_on_target"][0])
        self.t = int(row["t"][0])
        self.customer_time = int(row["customer_time"][0])
        self.customer_spot = row["customer_spot"].copy()
        self.stand = row["stand"].copy()
        self._state = self._build_state()

    # -- state ---------------------------------------------------------------------------------------
    def _build_state(self) -> KitchenState:
        raw = self.scene.read()
        f = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32))[None]  # noqa: E731
        return KitchenState(
            eef_pos={a: f(raw[f"{a}_pos"]) for a in AGENTS},
            eef_quat={a: f(raw[f"{a}_quat"]) for a in AGENTS},
            eef_vel={a: f(raw[f"{a}_vel"]) for a in AGENTS},
            gripper={a: f(self.grip[a]) for a in AGENTS},
            attached={a: f(self.attached[a]) for a in AGENTS},
            held={a: torch.tensor([self.held[a]]) for a in AGENTS},
            obj_pos=f(raw["obj_pos"]),
            obj_quat=f(raw["obj_quat"]),
            switch_angle=f(raw["switch_angle"]),
            knob_pos=f(raw["knob_pos"]),
            stand_pos=f(self.stand),
            cook_time=f(self.cook_time),
            ketchup_time=f(self.ketchup_time),
            hotdog_ready=f(self.ready),
            customer_time=f(float(self.customer_time)),
            t=f(float(self.t)),
        )

    def render(self, i: int = 0) -> np.ndarray:
        """An RGB image of the kitchen (MuJoCo offscreen rendering)."""
        return self.scene.render_rgb()

    def close(self) -> None:
        self.scene.close()


__all__ = ["GRASPABLE", "KitchenWorld", "load_dynamics"]
