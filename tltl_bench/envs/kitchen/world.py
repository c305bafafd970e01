"""The kitchen as a `BatchedWorld` (N = 1) over the robosuite scene, with the modelling rules of the task.

`KitchenWorld` turns agent actions into robosuite commands, applies the rules that make the hot-dog recipe
a reasonable benchmark (grasps weld, the switch toggles, a timer cooks, ketchup flows while the bottle is
held over the bun, the customer arrives at a random step), and exposes the result as a `KitchenState`
for the predicates, the shield's linear model and the observations. Every rule is documented in the
environment's page, `tltl_bench.envs.kitchen.cook_serve`.

For the shield, `linearize` returns the predicate values at the predicted state and their action
Jacobian from one batched evaluation (`predicates.jacobian`), instead of a backward pass per predicate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace

import mujoco
import numpy as np
import torch

from tltl_bench.envs.core import BatchedWorld
from tltl_bench.envs.kitchen.layout import (
    ACTION_DIM,
    AGENTS,
    OBJECTS,
    OBS_BOUND,
    SHIELD_DIMS,
    Layout,
    load_dynamics,
)
from tltl_bench.envs.kitchen.predicates import (
    PredicateLibrary,
    coupled_columns,
    is_actionable,
    jacobian,
    joint_linearization,
    observation,
)
from tltl_bench.envs.kitchen.scene import CARRIED_BY, GRASPABLE, KitchenScene
from tltl_bench.envs.kitchen.state import KitchenState

_SAUSAGE_QUAT = np.array([1.0, 0.0, 0.0, 0.0])  # lying along y
HOLD_GAIN = 4.0
"""With ``hold_orientation``, the angular-velocity command per radian of orientation error (a critically
stable feedback for the OSC's response, about 0.03 rad per step per unit command with 0.67 carried over)."""


def _uniform(generator: torch.Generator, rng: tuple[tuple[float, float], tuple[float, float]]) -> np.ndarray:
    u = torch.rand(2, generator=generator, dtype=torch.float64).numpy()
    (x0, x1), (y0, y1) = rng
    return np.array([x0 + (x1 - x0) * u[0], y0 + (y1 - y0) * u[1]])


class KitchenWorld(BatchedWorld):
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

    render_fps = 20  # the control rate: one env step is 0.05 s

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
        self.layout = layout or Layout()
        self.randomize = bool(randomize)
        self.ketchup_tilt = float(ketchup_tilt)
        self.hold_orientation = bool(hold_orientation)
        self.agents = AGENTS
        self.num_envs = 1
        self.scene = KitchenScene(self.layout, render_size=render_size)
        self.scene.set_object_poses(self._poses(None))
        self.scene.reset()
        self.homes = self.scene.home
        reading = self.scene.read()
        self._hold_quat = {a: reading[f"{a}_quat"].copy() for a in AGENTS}
        self.library = PredicateLibrary(self.layout, self.homes)
        self.dynamics = load_dynamics()
        self.predicate_keys = {a: tuple(predicate_keys[a]) for a in AGENTS}
        self.plans = {a: self.library.plan(self.predicate_keys[a]) for a in AGENTS}
        self.actionable = {a: {k: is_actionable(k) for k in self.predicate_keys[a]} for a in AGENTS}
        self._rules = self.library.plan(["On(sausage, grill)", "On(sausage, bun)", "Over(ketchup, bun)"])
        self._reach = {
            "jaco": self.library.plan(["Reached(sausage)", "Reached(ketchup)", "Reached(switch)"]),
            "baxter": self.library.plan(["Reached(red)"]),
        }
        self._reach_targets = {"jaco": ("sausage", "ketchup", "switch"), "baxter": ("red",)}
        self.action_dim = dict.fromkeys(AGENTS, ACTION_DIM)
        self.action_low = dict.fromkeys(AGENTS, -1.0)
        self.action_high = dict.fromkeys(AGENTS, 1.0)
        self.shield_dims = dict.fromkeys(AGENTS, SHIELD_DIMS)
        self.obs_low = dict.fromkeys(AGENTS, -OBS_BOUND)
        self.obs_high = dict.fromkeys(AGENTS, OBS_BOUND)
        self._release_rules = None  # `release_guard`'s rule, made on first use
        self._clear()
        self._state = self._build_state()
        self.obs_dim = {a: int(self.observe(a).shape[1]) for a in AGENTS}

    # -- reset ---------------------------------------------------------------------------------------
    def _poses(self, generator: torch.Generator | None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Object poses for a reset: the ranges' centres, or uniform samples without overlaps."""
        lay = self.layout
        centre = lambda r: np.array([(r[0][0] + r[0][1]) / 2, (r[1][0] + r[1][1]) / 2])  # noqa: E731
        draw = centre if generator is None else (lambda r: _uniform(generator, r))
        radius = {"red": lay.plate_radius, "blue": lay.plate_radius, "green": lay.plate_radius}
        radius["ketchup"] = lay.ketchup_radius
        ranges = {
            "red": lay.red_range,
            "blue": lay.blue_range,
            "ketchup": lay.ketchup_range,
            "green": lay.green_park_range,
        }
        for _ in range(100):  # rejection sampling: the discs keep 2 cm apart
            xy = {k: draw(r) for k, r in ranges.items()}
            names = list(xy)
            if all(
                np.linalg.norm(xy[a] - xy[b]) > radius[a] + radius[b] + 0.02
                for i, a in enumerate(names)
                for b in names[i + 1 :]
            ):
                break
        up = np.array([1.0, 0.0, 0.0, 0.0])
        top = lay.table_top + 2 * lay.plate_half_height
        return {
            "red": (np.r_[xy["red"], lay.plate_z], up),
            "bun": (np.r_[xy["red"], lay.bun_z], up),
            "blue": (np.r_[xy["blue"], lay.plate_z], up),
            "sausage": (np.r_[xy["blue"], top + lay.sausage_radius], _SAUSAGE_QUAT),
            "ketchup": (np.r_[xy["ketchup"], lay.ketchup_z], up),
            "green": (np.r_[xy["green"], lay.plate_z], up),
        }

    def _clear(self) -> None:
        self.grip = dict.fromkeys(AGENTS, 0.0)
        self.held = dict.fromkeys(AGENTS, -1)
        self.attached = {a: np.zeros(len(OBJECTS)) for a in AGENTS}
        self.cook_time = 0.0
        self.ketchup_time = 0.0
        self.ready = 0.0
        self.switch_on_target = False
        self.t = 0
        lo, hi = self.layout.customer_steps
        self.customer_time = (lo + hi) // 2
        self.customer_spot = np.array([sum(r) / 2 for r in self.layout.customer_range])
        self.stand = self.scene.read()["obj_pos"][OBJECTS.index("ketchup")].copy()

    def reset(self, mask: torch.Tensor, generator: torch.Generator) -> None:
        if not bool(mask.any()):
            return
        self.scene.set_object_poses(self._poses(generator if self.randomize else None))
        self.scene.reset()
        self._clear()
        if self.randomize:
            lo, hi = self.layout.customer_steps
            self.customer_time = int(torch.randint(lo, hi + 1, (1,), generator=generator))
            self.customer_spot = _uniform(generator, self.layout.customer_range)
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
        if self.t == self.customer_time:  # the customer puts the green plate in the serve region
            self.scene.move_object("green", np.r_[self.customer_spot, lay.plate_z], [1.0, 0.0, 0.0, 0.0])
        state = self._build_state()
        on_grill, on_bun, over = (float(v) for v in self._rules(state, "jaco")[0])
        sausage = OBJECTS.index("sausage")
        free_sausage = all(self.attached[a][sausage] == 0 for a in AGENTS)
        if free_sausage and on_grill > 0 and float(state.switch_angle[0]) > lay.switch_threshold:
            self.cook_time += 1
        if (
            self.held["jaco"] == OBJECTS.index("ketchup")
            and over > 0
            and self._tilt(state) >= self.ketchup_tilt
        ):
            self.ketchup_time += 1
        cooked = self.cook_time >= lay.cook_steps and self.ketchup_time >= lay.ketchup_steps
        if cooked and on_bun > 0 and self.held["jaco"] != sausage:
            self.ready = 1.0
        f = lambda x: torch.tensor([x], dtype=torch.float32)  # noqa: E731
        self._state = replace(
            state, cook_time=f(self.cook_time), ketchup_time=f(self.ketchup_time), hotdog_ready=f(self.ready)
        )

    def _hold(self, agent: str) -> np.ndarray:
        """The angular-velocity command that turns `agent`'s gripper back to its orientation at reset."""
        now = self._state.eef_quat[agent][0].numpy().astype(np.float64)
        inverse, error, axis = np.empty(4), np.empty(4), np.empty(3)
        mujoco.mju_negQuat(inverse, now)
        mujoco.mju_mulQuat(error, self._hold_quat[agent], inverse)  # world frame: now -> reset
        mujoco.mju_quat2Vel(axis, error, 1.0)
        return HOLD_GAIN * axis

    def _tilt(self, state: KitchenState) -> float:
        _, x, y, _ = state.obj_quat[0, OBJECTS.index("ketchup")].tolist()
        return math.acos(max(-1.0, min(1.0, 1 - 2 * (x * x + y * y))))

    def _close(self, agent: str) -> None:
        """The gripper closed: grasp the nearest graspable object within reach, or toggle the switch."""
        if self.held[agent] >= 0:
            return
        dist = self.layout.reach_radius - self._reach[agent](self._state, agent)[0].numpy()
        for i in np.argsort(dist):
            target = self._reach_targets[agent][i]
            if dist[i] > self.layout.grasp_radius:
                break
            if target == "switch":
                self.switch_on_target = not self.switch_on_target
                self.scene.set_switch_target(self.layout.switch_on_angle if self.switch_on_target else 0.0)
                return
            k = OBJECTS.index(target)
            if any(self.attached[other][k] for other in AGENTS):  # in someone's hand or on a held plate
                continue
            self.scene.attach(agent, target)
            self.held[agent] = k
            self.attached[agent][k] = 1.0
            for obj in self._carried(target):
                self.scene.attach(target, obj)
                self.attached[agent][OBJECTS.index(obj)] = 1.0
            return

    def _carried(self, plate: str) -> list[str]:
        """What lies on `plate` and goes with it: the bun if on it, the sausage if on the bun or plate."""
        lay = self.layout
        pos = self._state.obj_pos[0].numpy()
        p = pos[OBJECTS.index(plate)]
        out = []
        for obj in CARRIED_BY.get(plate, ()):
            k = OBJECTS.index(obj)
            if any(self.attached[a][k] for a in AGENTS):
                continue
            q = pos[k]
            if np.linalg.norm(q[:2] - p[:2]) < lay.plate_radius and 0.0 < q[2] - p[2] < 0.08:
                out.append(obj)
        return out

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

    def get_state(self) -> KitchenState:
        return self._state

    def state_rows(self, state: KitchenState, index: torch.Tensor) -> KitchenState:
        return state.rows(index)

    def predicates(self, agent: str, state: KitchenState) -> torch.Tensor:
        return self.plans[agent](state, agent)

    def predict(self, agent: str, state: KitchenState, action: torch.Tensor) -> KitchenState:
        d = self.dynamics[agent]
        return state.predict(agent, action, d.gain, d.damping, d.dt, self.layout.gripper_rate)

    def linearize(
        self, agent: str, state: KitchenState, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """What `tltl_bench.rl.shield.linearize` computes for this world, without its per-predicate loop:
        (N, P) values at the state predicted under `action` and (N, P, A) their action Jacobian."""
        return jacobian(self.plans[agent], self.predict(agent, state, action.detach()), agent)

    def coupled_columns(self, agent: str) -> dict[str, torch.Tensor]:
        """The predicate columns of `agent` that depend on another robot's action (``Apart``)."""
        cols = coupled_columns(self.plans[agent])
        return {b: cols for b in self.agents if b != agent}

    def linearize_joint(
        self, agent: str, state: KitchenState, actions, ahead: bool = False, joint: bool = True
    ):
        """`linearize` at the state predicted under every robot's action, with the Jacobians by the
        other robots' actions (`predicates.joint_linearization`: the shield's coupled barriers; with
        `ahead`, two steps on, for its look-ahead)."""
        return joint_linearization(self, agent, state, actions, ahead=ahead, joint=joint)

    def release_guard(self, agent: str, state: KitchenState, action: torch.Tensor):
        """What letting go would do, for the shield (`BatchedWorld.release_guard`): the path level's rule
        for where a released object comes to rest (`PathKitchenWorld.release_guard`: straight down onto
        the highest surface under it) with this world's model. robosuite's physics lets it fall the
        same way; the rule is the shield's prediction of it, as the linear model is of the arm's motion."""
        if self._release_rules is None:
            from tltl_bench.envs.kitchen.path import PathKitchenWorld

            self._release_rules = PathKitchenWorld(self.predicate_keys, 1, self.layout, randomize=False)
        return self._release_rules.release_guard(agent, state, action, predict=self.predict)

    def observe(self, agent: str) -> torch.Tensor:
        """(N, obs_dim) the agent's world features: `predicates.observation`, shared by every backend."""
        return observation(self.library, self._state, agent)

    def render(self, i: int = 0) -> np.ndarray:
        """An RGB image of the kitchen (MuJoCo offscreen rendering)."""
        return self.scene.render_rgb()

    def close(self) -> None:
        self.scene.close()


__all__ = ["GRASPABLE", "KitchenWorld", "load_dynamics"]
