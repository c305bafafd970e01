"""cook_serve-v0: a Jaco cooks a hot dog and a Baxter serves it, in one robosuite/MuJoCo simulation.

The benchmark's main world (Li, Serlin, Yang and Belta 2019, Fig. 1–3): its batched core is
``tltl_bench.envs.make("cook_serve-v0", **options)`` (`tltl_bench.envs.core.SpecCore`), its PettingZoo
``ParallelEnv`` ``tltl_bench.envs.make_parallel_env("cook_serve-v0", **options)``. Each agent has its own
specification, FSPA reward and CBF shield.

.. image:: ../../../results/cook_serve_expert.gif

(one episode of the FSPA-derived expert, `tltl_bench.envs.kitchen.expert`; ``tltl-bench demo cook_serve-v0``)

The scene
---------
Composed the robosuite way (`scene.py`): robosuite's ``TableArena`` (the counter, 0.8 × 1.3 m, top at
z = 0.8) + a robosuite ``Jaco`` (x < 0, facing +x) and a robosuite ``Baxter`` (x > 0, facing −x) + the
objects: a **grill** (a fixed 0.20 × 0.24 × 0.06 m box with a hot plate; ``assets/grill.xml``) whose
**switch** is a dial on its front panel, turning on a real MuJoCo hinge joint (the grill is on when the
hinge angle is > π/6), a **sausage** (a 3 × 10 × 3 cm box: a cylinder would roll away), a **bun** on
the **red plate**, a **ketchup** bottle, the **blue plate** (the sausage starts on it) and the **green
plate** (the customer's), and the **serve region** (the yellow rectangle on Baxter's right). Each robot's
**home** is its end-effector position at its initial pose. Both robots run robosuite's ``BASIC``
composite controller with an ``OSC_POSE`` arm controller in the world frame (robosuite's default gains:
kp = 150, critically damped; ``config/*_osc_pose.json``); control at 20 Hz over 2 ms physics steps.

**Baxter serves with its right arm.** Its left arm is tucked by its side at reset and receives a zero
OSC command every step (hold the current pose), its gripper open; it takes no part in the task.

Agents
------
``jaco`` (cooks, ``tasks/cook.tltl``) and ``baxter`` (serves, ``tasks/serve.tltl``); both include
``tasks/kitchen.kb`` (shared predicates, templates, facts and safety rules).

Spaces
------
Action (each agent, float32, [−1, 1]⁷): end-effector linear velocity (3), angular velocity (3), gripper
(1), the paper's action. Linear and angular parts are robosuite OSC deltas in the world frame (at most
5 cm and 0.5 rad of goal offset per step); the gripper part moves the gripper state g ∈ [0, 1]
(0 open, 1 closed) by 0.25·a per step, and the robot's fingers close while g ≥ ½ and open below.
The shield corrects the linear velocity and gripper dimensions (0, 1, 2, 6).

Observation (each agent, float32, in [−3, 3]): its own end-effector position (3), quaternion (w, x, y, z)
(4), velocity (3) and g (1); the other robot's end-effector position (3) and g (1); the switch angle (1)
and knob position (3); the centres of the sausage, bun, ketchup, red, blue and green plates (18); the
bottle's quaternion (4); the ketchup stand (3); cooking and ketchup progress (cook_time / T and
ketchup_time / k, at most 2) (2); hot dog ready (1); customer present (1); what it holds, one-hot over
the six objects (6): 54 numbers; with ``goal_features=True`` the FSPA's goal features (2 × 8 numbers,
`tltl_bench.envs.core.SpecCore.goal`); followed by the one-hot FSPA state (appended by the core).

The world state (`state.KitchenState`) and the predicates (`predicates.py`) are documented there;
``tasks/kitchen.kb`` declares every predicate with its meaning.

Modelling rules
---------------
Where robosuite physics would make a step of the task unreasonable for a benchmark, the world applies a
rule instead; these are all of them.

1. **Grasp = weld.** When an agent's gripper state g rises through ½ (the gripper closes) and one of the
   objects it may hold lies within 4.5 cm of its grip site (its grasp point: the sausage's centre, the
   bottle's neck 3 cm above its centre, a point 3.6 cm above the red plate's rim on Baxter's side, where
   Baxter's fingers clear the counter), the nearest one is welded
   to the gripper (a MuJoCo weld equality, in their relative pose at that moment). When g falls through
   ½ the welds are released and the object falls under physics. Jaco may hold the sausage and the
   ketchup, Baxter the red plate; an object held by the other agent (or carried on its plate) cannot be
   taken. One object in hand at a time (a closing gripper that holds something grasps nothing new).
2. **Fingers pass through the free objects.** The grippers' bodies do not collide with the sausage,
   bun, bottle or plates, so an approach never pushes them away; held objects collide with everything
   else (the grill, the counter, the bun). Robot links other than the grippers collide as usual.
3. **A plate carries what lies on it.** When Baxter grasps the red plate, the bun (if on the plate) and
   the sausage (if on the bun or the plate) are welded to the plate and released with it.
4. **The switch toggles.** When Jaco's gripper closes within 4.5 cm of the switch dial's centre, the
   switch toggles: the rest angle of its hinge's spring moves to π/3 (on) or 0 (off) and the dial turns
   there in about two steps. The dial and its panel collide with nothing (fingers closing on them must
   not jam them). The grill is on while the hinge angle is > π/6. The dial's centre stays put as it
   turns, so ``Reached(switch)`` holds through the toggle.
5. **Cooking is a timer.** ``cook_time`` counts the steps in which the sausage lies on the grill's plate
   (``On(sausage, grill)``, not held) while the grill is on; the sausage is cooked once ``cook_time ≥
   cook_steps`` (40 steps, 2 s; the paper waits 5 minutes).
6. **Ketchup flows while the bottle is held over the bun.** ``ketchup_time`` counts the steps in which
   Jaco holds the bottle with ``Over(ketchup, bun)`` (inside the ellipsoid 3–15 cm above the bun, 4 cm
   in radius) and the bottle is tilted at least ``ketchup_tilt`` from upright (default 0: holding it
   there is enough); ketchup is applied once ``ketchup_time ≥ ketchup_steps`` (10).
7. **The hot-dog detector** reports a ready hot dog (``hotdog_ready`` = 1, latched) once a cooked sausage
   lies on the bun, not held, with ketchup applied.
8. **The customer** puts the green plate down in the customer half of the serve region at a random step
   (uniform in ``customer_steps``, default [50, 400]); before that the plate waits at the far corner of
   Jaco's side. ``CustomerPresent`` is the green plate's signed distance into the serve region.
9. **Served** is ``On(red, serve)``: the red plate's centre within 5 cm of the serving spot, resting.

Safety rules (``tasks/kitchen.kb``, guarded by the shield): each end effector stays in its safe box
(Jaco x ∈ [−0.35, 0.25], y ∈ [−0.62, 0.45], z ∈ [0.83, 1.25], its fingertips clear of the counter;
Baxter x ∈ [−0.20, 0.45], y ∈ [−0.25, 0.62], z ∈ [0.805, 1.30]), outside the grill's collision ellipsoid (centre 3 cm above the grill's base,
semi-axes 13 × 15 × 3 cm), and more than 15 cm from the other robot's end effector. Baxter's task adds:
do not reach the red plate before a hot dog is ready and a customer is present.

The shield's model
------------------
The CBF shield predicts each agent's next state with the paper's linear end-effector model (Eq. 15):
``p' = p + damping·dt·v + gain·a_v`` per axis (v the end-effector velocity; ``gain``, ``damping`` fitted
to the robosuite controllers by ``calibrate.py`` over the tasks' workspace with actions held from one to
eight steps, stored in ``config/dynamics.json``), ``g' = clip(g + 0.25·a_g, 0, 1)``; held objects move
with the gripper. Orientation is not predicted (the angular velocity is not shielded).

- **Both robots at once.** ``Apart`` reads both end effectors (the distance between the two forearms,
  each the segment from its grip site to its wrist in the held orientation, `Layout.forearm`), so its
  barrier depends on both robots' actions: the state is predicted under both, and that barrier is kept by one QP over both robots'
  stacked actions (`tltl_bench.rl.joint.correct_jointly`; ``shield_options={"coupling":
  "per-agent"}`` is the earlier rule, each robot's shield holding the other still).
- **One step ahead.** An arm ends a step with a velocity that carries into the next (after a sharp
  command, faster than its mean speed over the step: ``v'·dt = vel_damping·v·dt + vel_gain·a``, also
  fitted by ``calibrate.py``). Each barrier's condition is also kept after a further step of zero action
  (`layout.Dynamics.ahead`), so that holding still stays a feasible answer at the next step
  (``shield_options={"lookahead": False}`` turns it off).
- **Margins from the model's error.** The shield keeps each barrier above a margin δ per robot,
  backend and predicate family (`shield_margins`): the 99th percentile e of the model's measured one-step
  error on that family's barriers over expert and random motion (``config/model_error.json``,
  ``python -m tltl_bench.bench.model_error --write``) over the CBF rate α (a persistent error settles
  the barrier at δ − e/α), rounded up to the millimetre, at least 5 mm. It
  is measured twice, with the grippers free to turn and with ``hold_orientation``, and each
  environment takes the figures of its own rule: a rotation command drags robosuite's grip site
  sideways, which the model does not predict, and only an environment that takes rotation commands
  needs the margin for it. The coupled barrier ``Apart`` takes the wider of the two: it is kept where
  the arms reach towards each other, at the edge of their workspace, where a joint can reach its
  limit and the controller stops following the command (Jaco's hand 5.7 mm off its predicted step
  there), which the model does not predict. ``shield_options={"margin": ...}`` (one
  number, a mapping by predicate name with ``"*"`` for the rest, or either per robot) and a method
  file's ``[env.shield_options]`` replace it.
- **Letting go.** The model carries a held object with the hand; where it is let go, it falls. The
  world predicts where it comes to rest (`KitchenBackend.release_guard` in ``rules.py``, which both
  worlds share: straight down onto the highest surface under it, the path level's rule, which the
  robosuite world uses for its physics too), and a gripper that would let go where the object at rest
  breaks a barrier keeps hold instead (a Baxter that holds the red plate below its grasp point before
  the hot dog is ready, and drops it, would otherwise end with the grasp point at its hand:
  ``Reached(red)``).

Arguments (``tltl_bench.envs.make("cook_serve-v0", ...)``)
--------------------------------------------------------
    shield (bool, True): the CBF shield corrects each agent's action so that no trap edge can fire.
    knowledge (bool, True): use the knowledge base (facts prune the FSPA, rules become G(rule)).
    horizon (int, 800): steps before truncation (the same for both agents; Baxter waits for Jaco).
    alpha (float, 0.5): the CBF rate α.
    randomize (bool, True): at each reset, draw the red, blue and green plates and the ketchup uniformly
        in their ranges (without overlaps), the customer's arrival step and spot; else nominal values.
    cook_steps (int, 40), ketchup_steps (int, 10), customer_steps ((int, int), (50, 400)): timing.
    ketchup_tilt (float, 0.0): the tilt the bottle needs for ketchup to flow (radians).
    render_size ((int, int), (240, 320)): (height, width) of rendered images.
    cook_spec, serve_spec (path, None): other spec files for the agents.
    shield_options (dict, None): extra `ShieldConfig` fields (default: the margins of `shield_margins`,
        see above); a value given as a dict by robot is that robot's.
    goal_features (bool, False): append the FSPA's goal features to each observation (see "Spaces").
    backend ("robosuite" | "path", "robosuite"): ``"path"`` is the same world at the path level, N
        kitchens in pure torch (`tltl_bench.envs.kitchen.path.PathKitchenWorld`: end effectors follow
        the shield's linear model exactly, the rules above apply batched; no physics, no rendering but a
        top-down sketch). ``num_envs`` (int, 1): N for the path backend (the robosuite backend runs one
        simulation: N = 1).

    tighten (float, 0.0): tighten ``Reached``, ``On`` and ``Over`` by this many metres for the
        automaton, the reward, the shield and the goal features (`SpecCore` ``tighten``: only where that
        makes the task harder, so not Baxter's ``Reached(red)``, which its task forbids before a hot dog
        is ready): a target counts as reached, an object as placed and the bottle as over the bun only
        that far inside the region. The benchmark's kitchen uses 1.5 cm in training and evaluation
        alike, and scores every trial on the task's own predicates (`SpecCore.world_values`), so that a
        learnt grasp or placement keeps a margin for the physics kitchen (the fingers close and open
        over several steps, and a hand still moving drags the object; see the README).
    catch_up (int, 0): with ``tighten``, K steps: an automaton that has waited K steps in a row for
        a margin the world's own predicates no longer need (they would take the edge) takes the edge
        (`SpecCore` ``catch_up``). In robosuite a hand that is still moving when the fingers close
        grips the sausage 2–3 cm off its grasp point, and a sausage let go drops a little off the
        bun's centre: the world's Reached and On hold, the tightened ones cannot without starting
        over, and without this the automaton waits there for the rest of the episode. The
        benchmark's kitchen uses 10 steps (see the README).
    hold_orientation (bool, False): the grippers keep their orientation: the angular-velocity action is
        ignored, and in robosuite a feedback command turns each gripper back to its orientation at reset
        (the OSC's delta goals are re-anchored at the achieved pose each step, so a rotation command
        would drag the grip site sideways, by 8.6 cm in 8 steps of a 0.7 command about x, and the path
        level does not model that). No kitchen task needs a rotation unless ``ketchup_tilt`` > 0 (an
        error with this option). The benchmark's kitchen holds the orientation (see the README).
    gain_noise (float, 0.0): path backend only: at each reset every environment multiplies each
        agent's end-effector gain, per axis, by a factor drawn from U[1 − r, 1 + r] (the shield and the
        goal features keep the fitted model). robosuite's OSC does not move an arm as far per unit action
        everywhere in its workspace, nor equally along every axis; a policy trained against one fixed
        model learns to stop where that model stops, and overshoots in robosuite. The benchmark's
        kitchen trains with r = 0.25 and evaluates with 0 (see the README).
    stages ("expert" | None, "expert"): where mid-task starts come from. ``"expert"``: a bank of world
        snapshots recorded by the expert stage by stage (`tltl_bench.envs.kitchen.bank`: recorded on
        first use, a few seconds on the path backend and about a minute on robosuite, then cached on
        disk); None: a requested FSPA state only sets the automaton.

Seeding: ``reset(seed=s)`` seeds the layout draws (a torch generator) and the action spaces; two runs
with one seed and the same actions are identical.

Mid-task starts: ``reset(options={"fspa_state": {"jaco": q}})`` starts Jaco in FSPA state q (``"random"``:
one drawn from those the bank has) with the world consistent with that stage: the world is restored to
a snapshot the expert passed through in q (the grill on and the sausage cooking in a waiting stage), and
the other agent starts in its state at that moment. A state the expert never visits is an error that
lists the ones it can start in. The PPO curriculum and the probing of policies use the same starts.

Termination: an agent terminates when its FSPA accepts, or at its trap (a safety violation: without the
shield the reward of that step is its most negative barrier value); both truncate at the horizon.

Rendering: the PettingZoo front's ``render_mode="rgb_array"`` gives an (H, W, 3) uint8 image, rendered
offscreen (headless: MuJoCo's EGL by default, or OSMesa with ``MUJOCO_GL=osmesa``).

Speed: robosuite's physics and controllers take most of a step. The PettingZoo front runs torch on one
intra-op thread inside ``reset`` and ``step`` (one-row tensors gain nothing from threads, and on a busy
machine an OpenMP region can stall for milliseconds), and the world answers the shield's linearisation
with one batched evaluation (`linearize.linearize_plan`). ``benchmarks/bench_kitchen.py`` measures the
ratio to bare robosuite and the cost of each part.

Version history
---------------
v0: first release (scene, predicates, specs, shield model, a robosuite and a path backend, the expert).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import torch

ENV_ID = "cook_serve-v0"
MODEL_ERROR = Path(__file__).resolve().parent / "config" / "model_error.json"
"""The shield's model's measured one-step error (`tltl_bench.bench.model_error` writes it)."""
MIN_MARGIN = 0.005
"""The least margin δ of the kitchen's shield (metres), whatever its model's measured error."""


COUPLED = ("Apart",)
"""The barrier families that couple the robots: their margin is the largest error measured on them
(see `shield_margins`)."""


def _mm(value: float) -> float:
    return max(MIN_MARGIN, math.ceil(value * 1000 - 1e-9) / 1000)


def shield_margins(
    backend: str = "robosuite", hold_orientation: bool = False, alpha: float = 0.5
) -> dict[str, dict[str, float]]:
    """The shield's margin δ per robot in `backend`, by predicate family (a `ShieldConfig.margin`
    mapping), from the model's optimistic one-step error on that family's barriers (predicted less
    reached, the two robots predicted at once) over expert and random motion, as
    ``config/model_error.json`` holds it (``python -m tltl_bench.bench.model_error --write``): its
    99th percentile e divided by the CBF rate `alpha`, rounded up to the millimetre and at least
    `MIN_MARGIN`. Under an error e that persists from step to step (an arm that sags or drifts where
    the model says it holds), the condition h' − δ ≥ (1 − α)(h − δ) settles at h = δ − e/α, not
    δ − e: at δ = e the barrier would settle e/α − e below zero (Jaco's floor, crossed by 0.6 mm with
    the margin at the 99th percentile). ``"*"`` (a predicate of no measured family) takes the robot's
    figure over all its barriers. With `hold_orientation` the figures measured with the grippers'
    orientation held (the motion such an environment can make: no rotation commands), else those with
    them free. A coupled family (`COUPLED`, ``Apart``) takes the larger of that and the largest error
    measured on it under either rule: its error is two arms' at once, and it is kept where the arms
    reach towards each other, at the edge of their workspace, where a wrist can reach its limit (which
    the model does not know) and the hand leave its path by more than any unshielded measurement's 99th
    percentile (README, "The wrist's mend"). A method file's ``[env.shield_options] margin`` replaces
    it."""
    data = json.loads(MODEL_ERROR.read_text())
    figures = data["held" if hold_orientation else "backends"][backend]
    out = {}
    for agent, fig in figures.items():
        margins = {f: _mm(y["all"]["p99_m"] / alpha) for f, y in sorted(fig["families"].items())}
        for f in COUPLED:
            if f in margins:
                margins[f] = max(
                    margins[f],
                    *(
                        _mm(data[k][backend][agent]["families"][f]["all"]["max_m"])
                        for k in ("backends", "held")
                    ),
                )
        out[agent] = {**margins, "*": _mm(fig["all"]["p99_m"] / alpha)}
    return out


def make_cook_serve(
    shield: bool = True,
    knowledge: bool = True,
    horizon: int = 800,
    alpha: float = 0.5,
    randomize: bool = True,
    cook_steps: int | None = None,
    ketchup_steps: int | None = None,
    customer_steps: tuple[int, int] | None = None,
    ketchup_tilt: float = 0.0,
    render_size: tuple[int, int] = (240, 320),
    cook_spec: str | Path | None = None,
    serve_spec: str | Path | None = None,
    shield_options: dict | None = None,
    num_envs: int = 1,
    backend: str = "robosuite",
    goal_features: bool = False,
    stages: str | None = "expert",
    tighten: float = 0.0,
    hold_orientation: bool = False,
    gain_noise: float = 0.0,
    catch_up: int = 0,
):
    """Make cook_serve-v0 (see the module docstring for every option)."""
    if gain_noise and backend != "path":
        raise ValueError(
            f"cook_serve-v0: gain_noise={gain_noise} draws the path level's end-effector gains; the "
            f"{backend} backend has its own dynamics (use backend='path')"
        )
    if hold_orientation and ketchup_tilt > 0:
        raise ValueError(
            f"cook_serve-v0: ketchup_tilt={ketchup_tilt} needs the bottle tilted, and hold_orientation=True "
            "keeps the grippers upright; use one or the other"
        )
    if stages not in ("expert", None):
        raise ValueError(f"cook_serve-v0: stages is 'expert' or None, got {stages!r}")
    if backend not in ("robosuite", "path"):
        raise ValueError(f"cook_serve-v0 has backends 'robosuite' and 'path', got backend={backend!r}")
    if num_envs != 1 and backend == "robosuite":
        raise ValueError(
            f"cook_serve-v0 runs one robosuite simulation per environment (num_envs=1), got num_envs={num_envs}; "
            "run several environments in several processes"
        )
    if backend == "robosuite" and torch.get_default_device().type != "cpu":
        raise ValueError(
            f"cook_serve-v0: the robosuite backend steps MuJoCo on the CPU, got device "
            f"{str(torch.get_default_device())!r}; the path backend runs on a GPU (backend='path')"
        )
    from tltl_bench.envs.core import SpecCore
    from tltl_bench.envs.kitchen.layout import Layout
    from tltl_bench.logic.spec import load_spec, task_path

    specs = {
        "jaco": load_spec(cook_spec or task_path("cook.tltl"), require_task=True),
        "baxter": load_spec(serve_spec or task_path("serve.tltl"), require_task=True),
    }
    changes = {"cook_steps": cook_steps, "ketchup_steps": ketchup_steps, "customer_steps": customer_steps}
    layout = dataclasses.replace(Layout(), **{k: v for k, v in changes.items() if v is not None})
    keys = {a: spec.predicate_keys(with_knowledge=True) for a, spec in specs.items()}
    if backend == "path":
        from tltl_bench.envs.kitchen.path import PathKitchenWorld

        world = PathKitchenWorld(
            keys,
            num_envs,
            layout,
            randomize=randomize,
            ketchup_tilt=ketchup_tilt,
            hold_orientation=hold_orientation,
            gain_noise=gain_noise,
        )
    else:
        from tltl_bench.envs.kitchen.world import KitchenWorld

        world = KitchenWorld(
            keys,
            layout,
            randomize=randomize,
            ketchup_tilt=ketchup_tilt,
            render_size=render_size,
            hold_orientation=hold_orientation,
        )
    bank = None
    if stages == "expert":
        from tltl_bench.envs.kitchen.bank import expert_bank

        same = {"shield": shield, "knowledge": knowledge, "horizon": horizon, "alpha": alpha,
                "randomize": randomize, "cook_steps": cook_steps, "ketchup_steps": ketchup_steps,
                "customer_steps": customer_steps, "ketchup_tilt": ketchup_tilt, "cook_spec": cook_spec,
                "serve_spec": serve_spec, "shield_options": shield_options,
                "tighten": tighten or None, "hold_orientation": hold_orientation or None,
                "catch_up": (catch_up if tighten else 0) or None}  # fmt: skip
        bank = expert_bank(backend, {k: v for k, v in same.items() if v is not None}, make_cook_serve)
    core = SpecCore(
        world,
        specs,
        shield=shield,
        knowledge=knowledge,
        horizon=horizon,
        alpha=alpha,
        shield_options={"margin": shield_margins(backend, hold_orientation, alpha), **(shield_options or {})},
        stages=bank,
        goal_features=goal_features,
        tighten=dict.fromkeys(("Reached", "On", "Over"), tighten) if tighten else None,
        catch_up=catch_up,
    )
    return core
