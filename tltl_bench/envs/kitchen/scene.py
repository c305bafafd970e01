"""The kitchen scene in robosuite: arena + robots + objects, composed into one MuJoCo model.

`KitchenScene` is a robosuite `ManipulationEnv` with a robosuite `Jaco` and a robosuite `Baxter` facing
each other across a counter (robosuite's `TableArena`), a grill with a hinged switch (`assets/grill.xml`),
a sausage, a bun, a ketchup bottle and three plates (robosuite primitives). Both robots run robosuite's
`BASIC` composite controller with an `OSC_POSE` arm controller in the world frame; the gains are in
`config/*.json`. Jaco's orientation gain (40) is below its position gain (150): the kitchen's methods
hold the grippers' orientation, and where the held pose needs Jaco's wrist (joint 6) past its limit, a
stiff orientation saturated the wrist's torque and pulled the hand off its commanded path, where the
shield's model could not follow it. Weld equality constraints, declared inactive in the model,
implement grasps.

The scene knows MuJoCo and robosuite; it knows nothing of predicates or specifications. The modelling
rules (when a grasp happens, when the switch flips, how long cooking takes) live in `world.py`, which
drives the scene through `set_object_poses`, `attach`, `detach_all`, `set_switch_target`, `step` and
`read`.
"""

from __future__ import annotations

import logging
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping

import numpy as np

_QUIET = (
    "No private macro file",
    "It is recommended to use a private macro file",
    "To setup, run:",
    "Could not import robosuite_models",
    "Could not load the mink-based",
)


def _quiet(record: logging.LogRecord) -> bool:
    """robosuite announces, at import, optional packages the kitchen does not use; and INFO chatter."""
    msg = str(record.msg)
    return record.levelno > logging.INFO and not any(q in msg for q in _QUIET)


logging.getLogger("robosuite_logs").addFilter(_quiet)  # a logger filter survives robosuite's own setup
os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the user chose otherwise

import mujoco  # noqa: E402
import robosuite.utils.transform_utils as T  # noqa: E402
from robosuite.controllers import load_composite_controller_config  # noqa: E402
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv  # noqa: E402
from robosuite.models.arenas import TableArena  # noqa: E402
from robosuite.models.objects import BoxObject, CylinderObject, MujocoXMLObject  # noqa: E402
from robosuite.models.tasks import ManipulationTask  # noqa: E402
from robosuite.utils.mjcf_utils import array_to_string, new_element  # noqa: E402

from tltl_bench.envs.kitchen.layout import AGENTS, ASSETS, CARRIED_BY, CONFIG, GRASP, OBJECTS, Layout  # noqa: E402

GRASPABLE = {a: tuple(t for t in targets if t in OBJECTS) for a, targets in GRASP.items()}
"""Which gripper may hold which object (a weld each; `CARRIED_BY`: what a held plate carries, a weld
each too)."""
FOREARM_BODIES = {"jaco": "j2s7s300_link_6", "baxter": "right_lower_forearm"}
"""The body at the far end of each robot's forearm as ``Apart`` reads it (`Layout.forearm`), less the
robot's naming prefix."""
_WELD_SOLREF = "0.004 1"


class GrillObject(MujocoXMLObject):
    """The grill: a fixed box with a hot plate and a lever switch on a hinge (see `assets/grill.xml`)."""

    def __init__(self, name: str = "grill") -> None:
        super().__init__(
            str(ASSETS / "grill.xml"), name=name, joints=None, obj_type="all", duplicate_collision_geoms=True
        )
        self.switch_joint = self.naming_prefix + "switch"
        self.knob_site = self.naming_prefix + "knob"


def _look_at(camera: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The (w, x, y, z) orientation of a MuJoCo camera at `camera` looking at `target` (z up)."""
    f = (target - camera) / np.linalg.norm(target - camera)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return T.convert_quat(T.mat2quat(np.stack([x, y, -f], axis=1)), to="wxyz")


class KitchenScene(ManipulationEnv):
    """The robosuite environment of the kitchen (a Jaco and a Baxter at one counter).

    Args:
        layout: the kitchen's geometry.
        control_freq: control steps per second (robosuite runs 0.002 s physics steps in between).
        render_size: (height, width) of `render` images.
    """

    def __init__(
        self, layout: Layout | None = None, control_freq: float = 20, render_size=(240, 320)
    ) -> None:
        self.layout = layout or Layout()
        self.render_size = tuple(render_size)
        self._poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        controllers = [
            load_composite_controller_config(controller=str(CONFIG / "jaco_osc_pose.json")),
            load_composite_controller_config(controller=str(CONFIG / "baxter_osc_pose.json")),
        ]
        super().__init__(
            robots=["Jaco", "Baxter"],
            controller_configs=controllers,
            initialization_noise=None,
            use_camera_obs=False,
            has_renderer=False,
            has_offscreen_renderer=False,
            render_camera=None,
            control_freq=control_freq,
            horizon=10**9,
            ignore_done=True,
            hard_reset=False,
        )

    # -- robosuite hooks ---------------------------------------------------------------------------
    def reward(self, action=None) -> float:
        return 0.0  # rewards come from the agents' specifications, not from the scene

    def _load_model(self) -> None:
        super()._load_model()
        lay = self.layout
        jaco, baxter = self.robots
        jaco.robot_model.set_base_xpos(list(lay.jaco_base))
        baxter.robot_model.set_base_xpos(list(lay.baxter_base))
        baxter.robot_model.set_base_ori([0.0, 0.0, np.pi])
        qpos = np.array(baxter.robot_model.init_qpos, dtype=float)
        qpos[7:] = lay.baxter_left_qpos  # the idle left arm starts (and stays) tucked by Baxter's side
        baxter.init_qpos = qpos

        arena = TableArena(table_full_size=lay.table_size, table_offset=(0.0, 0.0, lay.table_top))
        arena.set_origin([0, 0, 0])
        cam = np.array([0.15, -1.55, 1.65])
        arena.set_camera("kitchen", cam, _look_at(cam, np.array([0.05, 0.05, 0.85])), {"fovy": "50"})
        top = np.array([0.0, 0.0, 2.6])
        arena.set_camera("kitchen_top", top, [0.7071068, 0.0, 0.0, -0.7071068], {"fovy": "45"})
        self._add_serve_region(arena)

        self.grill = GrillObject("grill")
        self.grill.get_obj().set("pos", array_to_string(lay.grill_pos))
        h = lay.plate_half_height
        self.objects = {
            # A box, not a cylinder: a cylinder lying on its side rolls off the counter.
            "sausage": BoxObject(
                "sausage",
                size=(lay.sausage_radius, lay.sausage_half_length, lay.sausage_radius),
                rgba=(0.72, 0.32, 0.22, 1),
                density=600,
            ),
            "bun": BoxObject("bun", size=lay.bun_half, rgba=(0.93, 0.76, 0.46, 1), density=200),
            "ketchup": CylinderObject(
                "ketchup",
                size=(lay.ketchup_radius, lay.ketchup_half_height),
                rgba=(0.8, 0.05, 0.05, 1),
                density=500,
            ),
            "red": CylinderObject("red", size=(lay.plate_radius, h), rgba=(0.9, 0.25, 0.25, 1), density=600),
            "blue": CylinderObject(
                "blue", size=(lay.plate_radius, h), rgba=(0.25, 0.35, 0.9, 1), density=600
            ),
            "green": CylinderObject(
                "green", size=(lay.plate_radius, h), rgba=(0.25, 0.8, 0.35, 1), density=600
            ),
        }
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[r.robot_model for r in self.robots],
            mujoco_objects=[self.grill, *self.objects.values()],
        )
        # Fingers pass through the free objects (no contact): approaching never pushes them away, and a
        # grasp is a weld (below). Held objects still collide with everything else.
        for robot in self.robots:
            for arm in robot.arms:
                for body in robot.gripper[arm].bodies:
                    for obj in self.objects.values():
                        self.model.contact.append(ET.Element("exclude", body1=body, body2=obj.root_body))
        # Grasps are welds, declared here (inactive) and switched on and off at run time.
        self.weld_names: dict[tuple[str, str], str] = {}
        holders = {"jaco": jaco.gripper["right"].root_body, "baxter": baxter.gripper["right"].root_body}
        pairs = [(a, o) for a, objs in GRASPABLE.items() for o in objs]
        pairs += [(p, o) for p, objs in CARRIED_BY.items() for o in objs]
        for holder, obj in pairs:
            body1 = holders.get(holder) or self.objects[holder].root_body
            name = f"weld_{holder}_{obj}"
            self.model.equality.append(
                new_element(
                    "weld",
                    name=name,
                    body1=body1,
                    body2=self.objects[obj].root_body,
                    active="false",
                    solref=_WELD_SOLREF,
                )
            )
            self.weld_names[(holder, obj)] = name

    def _add_serve_region(self, arena: TableArena) -> None:
        lay = self.layout
        (cx, cy), (hx, hy) = lay.serve_centre, lay.serve_half
        body = arena.worldbody.find("./body[@name='table']")
        z = lay.table_top - body_z(body) + 0.0005
        body.append(
            new_element(
                "geom",
                name="serve_region",
                type="box",
                size=array_to_string([hx, hy, 0.0005]),
                pos=array_to_string([cx, cy, z]),
                rgba="0.95 0.85 0.2 0.35",
                contype="0",
                conaffinity="0",
                group="1",
            )
        )

    def _setup_references(self) -> None:
        super()._setup_references()
        m = self.sim.model
        self.obj_body = np.array([m.body_name2id(self.objects[o].root_body) for o in OBJECTS])
        self.obj_joint = [self.objects[o].joints[0] for o in OBJECTS]
        self.switch_qpos = m.get_joint_qpos_addr(self.grill.switch_joint)
        self.switch_jnt = m.joint_name2id(self.grill.switch_joint)
        self.knob_site = m.site_name2id(self.grill.knob_site)
        jaco, baxter = self.robots
        self.eef_site = {"jaco": jaco.eef_site_id["right"], "baxter": baxter.eef_site_id["right"]}
        raw = m._model
        self.weld_id = {
            k: mujoco.mj_name2id(raw, mujoco.mjtObj.mjOBJ_EQUALITY, v) for k, v in self.weld_names.items()
        }
        self.holder_body = {
            "jaco": m.body_name2id(jaco.gripper["right"].root_body),
            "baxter": m.body_name2id(baxter.gripper["right"].root_body),
        }
        self.holder_body.update({o: m.body_name2id(self.objects[o].root_body) for o in CARRIED_BY})

    def _reset_internal(self) -> None:
        super()._reset_internal()
        raw_m, raw_d = self.sim.model._model, self.sim.data._data
        for i in self.weld_id.values():
            raw_d.eq_active[i] = 0
        raw_m.qpos_spring[self.switch_qpos] = 0.0
        for name, (pos, quat) in self._poses.items():
            self.sim.data.set_joint_qpos(self.objects[name].joints[0], np.concatenate([pos, quat]))
            self.sim.data.set_joint_qvel(self.objects[name].joints[0], np.zeros(6))

    # -- the world's interface ---------------------------------------------------------------------
    def forearms(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per agent, the vector from its grip site to its wrist body (`FOREARM_BODIES`), now, in the
        world's frame and in the grip site's (m): the latter is (0, 0, −length) in every pose."""
        d, m = self.sim.data._data, self.sim.model
        out = {}
        for agent, site in self.eef_site.items():
            prefix = self.robots[AGENTS.index(agent)].robot_model.naming_prefix
            v = d.xpos[m.body_name2id(prefix + FOREARM_BODIES[agent])] - d.site_xpos[site]
            out[agent] = (v.copy(), d.site_xmat[site].reshape(3, 3).T @ v)
        return out

    @property
    def home(self) -> dict[str, np.ndarray]:
        """Each agent's end-effector position at its initial pose (valid after a reset)."""
        return {a: self.sim.data.site_xpos[s].copy() for a, s in self.eef_site.items()}

    def set_object_poses(self, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        """Object poses (centre, (w, x, y, z)) that the next `reset` applies."""
        self._poses = {k: (np.asarray(p, float), np.asarray(q, float)) for k, (p, q) in poses.items()}

    def move_object(self, name: str, pos, quat) -> None:
        """Put a free object at a pose now, at rest (the customer putting down the green plate)."""
        joint = self.objects[name].joints[0]
        self.sim.data.set_joint_qpos(joint, np.concatenate([np.asarray(pos, float), np.asarray(quat, float)]))
        self.sim.data.set_joint_qvel(joint, np.zeros(6))
        self.sim.forward()

    def attach(self, holder: str, obj: str) -> None:
        """Weld `obj` to `holder` (an agent's gripper or a plate) in their current relative pose."""
        raw_m, raw_d = self.sim.model._model, self.sim.data._data
        i = self.weld_id[(holder, obj)]
        b1, b2 = self.holder_body[holder], self.obj_body[OBJECTS.index(obj)]
        p1, q1 = raw_d.xpos[b1], raw_d.xquat[b1]
        p2, q2 = raw_d.xpos[b2], raw_d.xquat[b2]
        rel_pos = raw_d.xmat[b1].reshape(3, 3).T @ (p2 - p1)
        q1_inv = np.empty(4)
        mujoco.mju_negQuat(q1_inv, q1)
        rel_quat = np.empty(4)
        mujoco.mju_mulQuat(rel_quat, q1_inv, q2)
        raw_m.eq_data[i, 0:3] = 0.0
        raw_m.eq_data[i, 3:6] = rel_pos
        raw_m.eq_data[i, 6:10] = rel_quat
        raw_m.eq_data[i, 10] = 1.0
        raw_d.eq_active[i] = 1

    def release(self, holder: str) -> None:
        """Open `holder`'s hand: its welds and those of anything its held plate carried are released."""
        raw_d = self.sim.data._data
        held = [o for (h, o), i in self.weld_id.items() if h == holder and raw_d.eq_active[i]]
        for obj in held:
            raw_d.eq_active[self.weld_id[(holder, obj)]] = 0
            for carried in CARRIED_BY.get(obj, ()):
                raw_d.eq_active[self.weld_id[(obj, carried)]] = 0

    def snapshot(self) -> dict[str, np.ndarray]:
        """The simulator's full state: MuJoCo's physics state (qpos, qvel, act, warm start, time), the
        welds (active flags and relative poses), the switch spring's rest angle and the grippers'
        command smoothing (robosuite's ``current_action``); float64 arrays."""
        raw_m, raw_d = self.sim.model._model, self.sim.data._data
        welds = np.array(list(self.weld_id.values()))
        grippers = []  # per gripper: [length, value, ...] padded to _GRIP_SLOT (its shape changes in use)
        for r in self.robots:
            for arm in r.arms:
                v = np.atleast_1d(np.asarray(getattr(r.gripper[arm], "current_action", np.zeros(0)), float))
                grippers.append(np.r_[len(v), v, np.zeros(_GRIP_SLOT - 1 - len(v))])
        return {
            "qpos": raw_d.qpos.copy(),
            "qvel": raw_d.qvel.copy(),
            "act": raw_d.act.copy(),
            "qacc_warmstart": raw_d.qacc_warmstart.copy(),
            "time": np.array([raw_d.time]),
            "weld_active": raw_d.eq_active[welds].astype(float),
            "weld_data": raw_m.eq_data[welds].copy(),
            "switch_spring": np.array([raw_m.qpos_spring[self.switch_qpos]]),
            "gripper_action": np.concatenate(grippers),
        }

    def restore(self, snap: Mapping[str, np.ndarray]) -> None:
        """Set the simulator to a `snapshot` (of this scene) and recompute its derived quantities."""
        raw_m, raw_d = self.sim.model._model, self.sim.data._data
        raw_d.qpos[:] = snap["qpos"]
        raw_d.qvel[:] = snap["qvel"]
        raw_d.act[:] = snap["act"]
        raw_d.qacc_warmstart[:] = snap["qacc_warmstart"]
        raw_d.time = float(snap["time"][0])
        welds = np.array(list(self.weld_id.values()))
        raw_d.eq_active[welds] = np.asarray(snap["weld_active"]).astype(raw_d.eq_active.dtype)
        raw_m.eq_data[welds] = snap["weld_data"]
        raw_m.qpos_spring[self.switch_qpos] = float(snap["switch_spring"][0])
        slots = np.asarray(snap["gripper_action"]).reshape(-1, _GRIP_SLOT)
        grippers = [r.gripper[arm] for r in self.robots for arm in r.arms]
        for g, slot in zip(grippers, slots):
            if hasattr(g, "current_action"):
                g.current_action = np.array(slot[1 : 1 + int(slot[0])])
        mujoco.mj_forward(raw_m, raw_d)
        # The controllers cache the robot's state (pose, Jacobian, mass matrix) until told it is stale:
        # without this the first command after a restore would steer from the pose before it. (Their
        # goals need no restoring: each delta command is applied to the achieved pose.)
        for r in self.robots:
            for c in r.composite_controller.part_controllers.values():
                c.new_update = True

    def set_switch_target(self, angle: float) -> None:
        """The rest angle of the switch's joint spring (the lever swings there under the spring)."""
        self.sim.model._model.qpos_spring[self.switch_qpos] = float(angle)

    def action_vector(self, actions: dict[str, np.ndarray]) -> np.ndarray:
        """The robosuite action for per-agent [v (3), ω (3), gripper (1)] commands in [-1, 1].

        Baxter's left arm gets a zero command (hold its pose) and an open gripper.
        """
        jaco, baxter = self.robots
        out = []
        a = np.asarray(actions["jaco"], float)
        out.append(jaco.create_action_vector({"right": a[:6], "right_gripper": a[6:7]}))
        b = np.asarray(actions["baxter"], float)
        out.append(
            baxter.create_action_vector(
                {"right": b[:6], "left": np.zeros(6), "right_gripper": b[6:7], "left_gripper": -np.ones(1)}
            )
        )
        return np.concatenate(out)

    def read(self) -> dict[str, np.ndarray]:
        """The raw simulator state the world needs (copies)."""
        d = self.sim.data._data
        out = {}
        for agent, site in self.eef_site.items():
            out[f"{agent}_pos"] = d.site_xpos[site].copy()
            quat = np.empty(4)
            mujoco.mju_mat2Quat(quat, d.site_xmat[site])
            out[f"{agent}_quat"] = quat
            vel = np.empty(6)
            mujoco.mj_objectVelocity(self.sim.model._model, d, mujoco.mjtObj.mjOBJ_SITE, site, vel, 0)
            out[f"{agent}_vel"] = vel[3:].copy()
        out["obj_pos"] = d.xpos[self.obj_body].copy()
        out["obj_quat"] = d.xquat[self.obj_body].copy()
        out["switch_angle"] = np.array(d.qpos[self.switch_qpos])
        out["knob_pos"] = d.site_xpos[self.knob_site].copy()
        return out

    def render_rgb(self, camera: str = "kitchen", size: tuple[int, int] | None = None) -> np.ndarray:
        """An RGB image (H, W, 3) uint8 from an offscreen MuJoCo renderer (EGL or OSMesa: `MUJOCO_GL`)."""
        from robosuite.utils.binding_utils import MjRenderContextOffscreen

        h, w = size or self.render_size
        if self.sim._render_context_offscreen is None:
            ctx = MjRenderContextOffscreen(
                self.sim, device_id=-1, max_width=max(w, 640), max_height=max(h, 480)
            )
            ctx.vopt.geomgroup[0] = 0  # collision geoms hidden, visual meshes shown
            ctx.vopt.geomgroup[1] = 1
        img = self.sim.render(camera_name=camera, width=w, height=h)
        return np.ascontiguousarray(img[::-1])


_GRIP_SLOT = 8
"""Numbers kept per gripper in a snapshot: the length of its command state, then the state, padded."""


def body_z(body) -> float:
    """The z of an MJCF body element's `pos` (0 if none)."""
    pos = body.get("pos")
    return float(pos.split()[2]) if pos else 0.0
