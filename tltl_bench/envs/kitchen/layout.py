"""Geometry and timing of the kitchen: where everything stands, how far things reach, how long things take.

Plain data (no simulator, no torch), shared by the robosuite scene, the world's modelling rules and the
predicate library, so that any backend of this world reads the same numbers. World frame: metres, x from
Jaco's side of the counter (x < 0) towards Baxter's (x > 0), z up; the counter top is at z = 0.8.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

OBJECTS: tuple[str, ...] = ("sausage", "bun", "ketchup", "red", "blue", "green")
"""The free objects, in the order of `KitchenState.obj_pos` (red, blue, green are the plates)."""

AGENTS: tuple[str, ...] = ("jaco", "baxter")
GRASP: dict[str, tuple[str, ...]] = {"jaco": ("sausage", "ketchup", "switch"), "baxter": ("red",)}
"""What closing each gripper can act on (grasp an object, toggle the switch), in the order of its reach
plan."""
CARRIED_BY: dict[str, tuple[str, ...]] = {"red": ("bun", "sausage")}
"""What a lifted plate takes with it when it lies on the plate (rule 3)."""
FACES: tuple[str, ...] = ("xmin", "xmax", "ymin", "ymax", "zmin", "zmax")

Vec3 = tuple[float, float, float]
Range = tuple[tuple[float, float], tuple[float, float]]  # ((x_lo, x_hi), (y_lo, y_hi))


@dataclass(frozen=True)
class Box:
    """An axis-aligned box (the safe region of an end effector)."""

    lo: Vec3
    hi: Vec3


@dataclass(frozen=True)
class Layout:
    """Every number of the kitchen (see the module docstring for the frame).

    Attributes:
        table_size, table_top: the counter (full size) and the height of its top.
        jaco_base, baxter_base: robot base positions; Baxter faces -x (yaw π). Jaco's base stands 25 cm
            behind its safe box's back face (x = −0.35 m; 21 cm until this release): nearer, the arm
            folds so far to work at that face that, lifting there, its hand drifts backwards 1–4 mm a
            step whatever it is told (the elbow near its limit), and the shield's model cannot see it.
        grill_pos: the grill's base (its body is a 0.20 × 0.24 × 0.06 box on the counter).
        grill_top: height of the grill's hot plate.
        grill_ellipsoid: centre offset from `grill_pos` and semi-axes of the grill's collision region.
        switch_on_angle, switch_threshold: the switch's on position and the on/off threshold (π/6).
        sausage_radius, sausage_half_length, bun_half, ketchup_radius, ketchup_half_height,
        plate_radius, plate_half_height: object sizes.
        red_range, blue_range, ketchup_range, green_park_range: reset ranges of the object centres
            ((x_lo, x_hi), (y_lo, y_hi)); the bun starts on the red plate, the sausage on the blue one.
        serve_centre, serve_half: the serve region (a rectangle on the counter).
        serve_spot: where the red plate is served; customer_range: where the customer puts the green plate.
        safe_box: per agent, the end effector's safe region. Jaco's stops 7 cm short of the pedestal
            its arm stands on (a cylinder of 18 cm radius about its base, up to 14 cm above the
            counter): in robosuite a hand sent further back jams its palm against it. Its floor is 3 cm
            above the counter (0.5 cm until this release): Jaco's fingertips reach 2.2 cm below its
            grip site, so that lower the counter, not the shield, stopped the hand, and a hand pressed
            down there dragged its fingers along the counter, moving where the shield's model (free
            motion) did not say.
        reach_radius, home_radius, grasp_radius: Reached(o) radius, Reached(home) radius, and the radius
            within which closing the gripper grasps an object (≥ reach_radius, so that Gripped implies
            a grasp when the gripper closed there).
        apart_margin: the robots' forearms stay farther apart than this (``Apart``).
        forearm: per agent, its forearm as ``Apart`` reads it: the segment from the grip site to the
            wrist (Jaco's link 6, Baxter's lower forearm), the vector here, in the held orientation
            (the reset pose's: every kitchen of the benchmark holds it). The wrist lies on the grip
            site's approach axis in every pose, 28.1 cm (Jaco) and 33.9 cm (Baxter) back; measured in
            the robosuite scene by ``python -m tltl_bench.envs.kitchen.calibrate --forearm``. Kept apart
            by their end effectors alone, the robots met hand to wrist: Baxter's fingers pushed Jaco's
            link 6 with the hands 17 cm apart, and Jaco's hand, pressed down, crossed its floor.
        reach: per agent, (shoulder, R): the end effector stays within R of the shoulder (``InReach``; the
            centre is Jaco's second joint, on its base's axis, fixed in the world); None for an arm that
            follows its commands over its whole safe box (Baxter: ``InReach`` is then always true). Beyond it, low over the
            counter at the far side of its box, Jaco's outstretched arm no longer follows its commands:
            its shoulder's torque saturates and the hand sinks and drifts outwards several millimetres a
            step whatever the shield commands (the trained policies' floor crossings, "The reach's
            mend" in the README). Measured by ``python -m tltl_bench.envs.kitchen.calibrate --reach``.
        gripper_rate: g changes by this much per step at full gripper action.
        cook_steps, ketchup_steps: the cooking time and the ketchup time, in steps.
        customer_steps: the customer's arrival step is uniform in this range.
        baxter_left_qpos: the pose of Baxter's idle left arm (tucked by its side).
    """

    table_size: Vec3 = (0.8, 1.3, 0.05)
    table_top: float = 0.8
    jaco_base: Vec3 = (-0.60, -0.25, 0.0)
    baxter_base: Vec3 = (0.70, 0.0, 0.0)
    grill_pos: Vec3 = (0.0, -0.40, 0.8)
    grill_top: float = 0.866
    grill_ellipsoid: tuple[Vec3, Vec3] = ((0.0, 0.0, 0.03), (0.13, 0.15, 0.03))
    switch_on_angle: float = math.pi / 3
    switch_threshold: float = math.pi / 6
    sausage_radius: float = 0.015
    sausage_half_length: float = 0.05
    bun_half: Vec3 = (0.03, 0.06, 0.015)
    ketchup_radius: float = 0.025
    ketchup_half_height: float = 0.07
    plate_radius: float = 0.08
    plate_half_height: float = 0.006
    red_range: Range = ((-0.06, 0.06), (-0.02, 0.10))
    blue_range: Range = ((-0.30, -0.20), (-0.12, -0.02))
    ketchup_range: Range = ((-0.32, -0.18), (0.14, 0.28))
    green_park_range: Range = ((-0.32, -0.22), (0.44, 0.54))
    serve_centre: tuple[float, float] = (0.18, 0.42)
    serve_half: tuple[float, float] = (0.11, 0.19)
    serve_spot: tuple[float, float] = (0.18, 0.32)
    customer_range: Range = ((0.14, 0.22), (0.50, 0.54))
    safe_box: dict[str, Box] = field(
        default_factory=lambda: {
            "jaco": Box((-0.35, -0.62, 0.83), (0.25, 0.45, 1.25)),
            "baxter": Box((-0.20, -0.25, 0.805), (0.45, 0.62, 1.30)),
        }
    )
    reach_radius: float = 0.03
    home_radius: float = 0.05
    grasp_radius: float = 0.045
    apart_margin: float = 0.15
    forearm: dict[str, Vec3] = field(
        default_factory=lambda: {"jaco": (-0.0035, 0.0083, 0.2811), "baxter": (-0.0057, 0.2480, 0.2304)}
    )
    reach: dict[str, tuple[Vec3, float] | None] = field(
        default_factory=lambda: {"jaco": ((-0.6001, -0.2516, 1.1875), 0.83), "baxter": None}
    )
    gripper_rate: float = 0.25
    cook_steps: int = 40
    ketchup_steps: int = 10
    customer_steps: tuple[int, int] = (50, 400)
    baxter_left_qpos: tuple[float, ...] = (1.2, -0.8, 0.0, 2.0, 0.0, 0.6, 0.0)

    # -- derived points ------------------------------------------------------------------------------
    @property
    def grill_centre(self) -> Vec3:
        """The middle of the grill's hot plate, where a sausage lies (its centre height)."""
        x, y, _ = self.grill_pos
        return (x, y, self.grill_top + self.sausage_radius)

    @property
    def plate_z(self) -> float:
        """Height of a plate's centre resting on the counter."""
        return self.table_top + self.plate_half_height

    @property
    def bun_z(self) -> float:
        """Height of the bun's centre resting on a plate."""
        return self.table_top + 2 * self.plate_half_height + self.bun_half[2]

    @property
    def ketchup_z(self) -> float:
        """Height of the ketchup bottle's centre standing on the counter."""
        return self.table_top + self.ketchup_half_height


# -- what both backends of the world share (no simulator needed) ------------------------------------------
CONFIG = Path(__file__).resolve().parent / "config"
ASSETS = Path(__file__).resolve().parent / "assets"
ACTION_DIM = 7
SHIELD_DIMS = (0, 1, 2, 6)  # the end-effector linear velocity and the gripper; angular velocity is free
OBS_BOUND = 3.0


@dataclass(frozen=True)
class Dynamics:
    """The shield's linear end-effector model of one agent (fitted by `calibrate.py`), per axis x, y, z:
    ``Δp = damping·dt·v + gain·a[:3]`` elementwise. robosuite's OSC is not isotropic (at steady speed,
    as fitted: Jaco moves 20 % further per unit action along y than along x and 34 % further along z;
    Baxter 7 % and 9 %), so one scalar gain per arm would send the path level's hands where robosuite's do not go.
    """

    gain: tuple[float, float, float]
    damping: tuple[float, float, float]
    dt: float
    vel_gain: tuple[float, float, float] | None = None
    vel_damping: tuple[float, float, float] | None = None

    def ahead(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(gain₂, damping₂) per axis of the two-step model the shield's look-ahead uses: the position
        after this step's action a and then a step of zero action, ``p'' = p + damping₂·dt·v + gain₂·a``.

        With the velocity after the step modelled as ``v'·dt = vel_damping·v·dt + vel_gain·a`` (fitted
        to robosuite by `calibrate.py`: after a sharp command the arm ends the step moving faster than
        its mean speed over it), ``p'' = p' + damping·dt·v'`` gives gain₂ = gain + damping·vel_gain and
        damping₂ = damping·(1 + vel_damping). Without them the velocity is the step's mean, v' = (p' − p)/dt
        (the path level's rule): vel_gain = gain, vel_damping = damping."""
        k = self.vel_gain or self.gain
        m = self.vel_damping or self.damping
        gain = tuple(g + d * kk for g, d, kk in zip(self.gain, self.damping, k))
        damping = tuple(d * (1.0 + mm) for d, mm in zip(self.damping, m))
        return gain, damping  # type: ignore[return-value]

    @property
    def carry_over(self) -> tuple[float, float, float]:
        """damping·dt per axis (in double precision: the factor the models multiply the velocity by)."""
        return tuple(d * self.dt for d in self.damping)

    @property
    def rotation_carry_over(self) -> float:
        """The orientation model's damping·dt: the mean over the axes."""
        return sum(self.carry_over) / 3.0

    @property
    def rotation_gain(self) -> float:
        """The position gain the orientation model scales (`path.ROT_SCALE`): the mean over the axes."""
        return sum(self.gain) / 3.0


@dataclass(frozen=True)
class GrillGeometry:
    """The grill's parts as the asset file (``assets/grill.xml``) builds them, relative to its base
    (`Layout.grill_pos`): what the path level's contacts and rules need, read from the one file the
    robosuite scene loads."""

    body_half: tuple[float, float]
    """Half extents (x, y) of the grill's body, which held objects cannot pass through."""
    plate_half: tuple[float, float]
    """Half extents (x, y) of the hot plate, on which a released object comes to rest."""
    knob_offset: Vec3
    """The switch knob's site (the dial's position plus the site's, on the hinge axis, so it stays put
    as the dial turns)."""


def load_grill(path: Path = ASSETS / "grill.xml") -> GrillGeometry:
    """`GrillGeometry` from the grill's MuJoCo asset (parsed as XML: no simulator needed)."""
    root = ET.parse(path).getroot()

    def numbers(element: ET.Element, key: str) -> list[float]:
        return [float(x) for x in element.get(key, "0 0 0").split()]

    geoms = {g.get("name"): g for g in root.iter("geom")}
    dial = next(b for b in root.iter("body") if b.get("name") == "dial")
    site = next(s for s in dial.iter("site") if s.get("name") == "knob")
    body, plate = numbers(geoms["body"], "size"), numbers(geoms["plate"], "size")
    knob = [d + s for d, s in zip(numbers(dial, "pos"), numbers(site, "pos"))]
    return GrillGeometry((body[0], body[1]), (plate[0], plate[1]), (knob[0], knob[1], knob[2]))


def _per_axis(value: float | list[float]) -> tuple[float, float, float]:
    v = [float(value)] * 3 if isinstance(value, (int, float)) else [float(x) for x in value]
    if len(v) != 3:
        raise ValueError(f"a dynamics constant is one number or three (x, y, z), got {value!r}")
    return (v[0], v[1], v[2])


def load_dynamics(path: Path = CONFIG / "dynamics.json") -> dict[str, Dynamics]:
    """Each agent's fitted model, from ``config/dynamics.json`` (a scalar constant applies to all axes;
    the velocity model, ``vel_gain`` and ``vel_damping``, is optional: see `Dynamics.ahead`)."""
    data = json.loads(path.read_text())

    def optional(v, key):
        return _per_axis(v[key]) if key in v else None

    return {
        a: Dynamics(
            _per_axis(v["gain"]),
            _per_axis(v["damping"]),
            float(data["dt"]),
            optional(v, "vel_gain"),
            optional(v, "vel_damping"),
        )
        for a, v in data["agents"].items()
    }
