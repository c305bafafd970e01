<?xml version="1.0" encoding="utf-8"?>
<!-- The grill: a fixed box with a hot plate on top and, on a control panel in front (-x, towards Jaco), a
     switch dial on a real hinge joint (axis -x). The grill is on when the hinge angle exceeds pi/6.
     A joint spring (stiffness, springref) holds the dial at its rest angle; the environment moves the
     rest angle between off (0) and on (pi/3) when the switch is toggled, and the dial turns there.
     The panel and the dial collide with nothing: the switch is toggled by the environment's rule (see
     cook_serve.py), and fingers closing on it must not jam it. -->
<mujoco model="grill">
  <worldbody>
    <body>
      <body name="object">
        <geom name="body" type="box" size="0.10 0.12 0.03" pos="0 0 0.03" rgba="0.25 0.25 0.27 1" group="0"
              friction="1 0.005 0.0001"/>
        <geom name="plate" type="box" size="0.095 0.115 0.003" pos="0 0 0.063" rgba="0.45 0.12 0.08 1" group="0"
              friction="1 0.005 0.0001"/>
        <geom name="panel" type="box" size="0.03 0.035 0.02" pos="-0.13 0.07 0.03" rgba="0.6 0.6 0.62 1"
              group="1" contype="0" conaffinity="0" mass="0"/>
        <body name="dial" pos="-0.16 0.07 0.03">
          <inertial pos="0 0 0" mass="0.02" diaginertia="4e-6 3e-6 3e-6"/>
          <joint name="switch" type="hinge" axis="-1 0 0" pos="0 0 0" range="-0.1 1.3" limited="true"
                 damping="0.06" stiffness="2.0" springref="0" armature="0.0005"/>
          <geom name="knob" type="cylinder" size="0.018 0.008" quat="0.7071068 0 0.7071068 0"
                rgba="0.15 0.15 0.15 1" group="1" contype="0" conaffinity="0" mass="0"/>
          <geom name="pointer" type="box" size="0.003 0.003 0.013" pos="-0.009 0 0.008"
                rgba="0.95 0.1 0.1 1" group="1" contype="0" conaffinity="0" mass="0"/>
          <site name="knob" pos="-0.01 0 0" size="0.005" rgba="1 1 0 0"/>
        </body>
        <site name="plate_top" pos="0 0 0.066" size="0.005" rgba="0 0 0 0"/>
      </body>
      <site name="bottom_site" pos="0 0 0" rgba="0 0 0 0" size="0.005"/>
      <site name="top_site" pos="0 0 0.066" rgba="0 0 0 0" size="0.005"/>
      <site name="horizontal_radius_site" pos="0.16 0 0" rgba="0 0 0 0" size="0.005"/>
    </body>
  </worldbody>
</mujoco>
