<!--
  The paper's four-legged robot (IES 2013, Fig. 1b): one box torso, four legs of two
  segments each, an actuated hinge at the top of every segment (8 joints), a touch
  sensor at every foot. Units are metres, kilograms, seconds.

  Legs swing in the sagittal (X-Z) plane: every hinge turns about the body's Y axis.
  Only robot-floor contacts exist (robot geoms: contype 1, conaffinity 0; floor:
  contype 0, conaffinity 1), so a step has at most 4 (torso) + 8 x 2 (legs) contacts.
  Every name below is listed in quadruped.json, the robot description the code reads.
-->
<mujoco model="quadruped">
  <compiler angle="degree" autolimits="true"/>
  <!-- 10 ms steps and a Newton solve that converges on every step (C MuJoCo needs at most
       7 iterations here), so C MuJoCo, MJX-JAX and MJX-Warp simulate one physics: at 4
       iterations each engine stopped short somewhere else (docs/model.md, "One physics";
       benchmarks/physics.py; tests/sim/test_robot.py and test_warp.py check it). -->
  <option timestep="0.01" iterations="8" ls_iterations="8" integrator="Euler" cone="elliptic">
    <flag eulerdamp="enable"/>
  </option>
  <size memory="1M"/>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <!-- Visual only (no physics field depends on it; tests/test_robot.py checks that):
       a pale sky and a light floor grid that read well on screen and in print. -->
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1=".92 .95 1" rgb2=".62 .74 .88"
             width="512" height="3072"/>
    <texture name="grid" type="2d" builtin="checker" rgb1=".9 .9 .88" rgb2=".74 .75 .74"
             mark="edge" markrgb=".6 .6 .6" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance="0"/>
  </asset>

  <default>
    <joint type="hinge" axis="0 1 0" damping="0.4" armature="0.01"/>
    <geom contype="1" conaffinity="0" condim="3" friction="1.0 0.02 0.001"/>
    <position kp="8" inheritrange="1" forcerange="-3 3"/>
    <default class="upper">
      <geom type="capsule" size="0.025" fromto="0 0 0  0 0 -0.14" mass="0.25" rgba=".2 .45 .8 1"/>
    </default>
    <default class="lower">
      <geom type="capsule" size="0.02" fromto="0 0 0  0 0 -0.14" mass="0.15" rgba=".9 .55 .15 1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="0" conaffinity="1"/>

    <body name="torso" pos="0 0 0.32">
      <freejoint name="root"/>
      <camera name="track" mode="trackcom" pos="0.4 -1.4 0.6" xyaxes="1 0.25 0 -0.1 0.3 1"/>
      <geom name="torso" type="box" size="0.2 0.14 0.04" mass="2.0" rgba=".5 .5 .55 1"/>

      <body name="upper_front_left" pos="0.2 0.16 0">
        <joint name="hip_front_left" range="-50 50"/>
        <geom name="upper_front_left" class="upper"/>
        <body name="lower_front_left" pos="0 0 -0.14">
          <joint name="knee_front_left" range="-70 70"/>
          <geom name="lower_front_left" class="lower"/>
          <site name="foot_front_left" pos="0 0 -0.14" size="0.035"/>
        </body>
      </body>

      <body name="upper_front_right" pos="0.2 -0.16 0">
        <joint name="hip_front_right" range="-50 50"/>
        <geom name="upper_front_right" class="upper"/>
        <body name="lower_front_right" pos="0 0 -0.14">
          <joint name="knee_front_right" range="-70 70"/>
          <geom name="lower_front_right" class="lower"/>
          <site name="foot_front_right" pos="0 0 -0.14" size="0.035"/>
        </body>
      </body>

      <body name="upper_rear_right" pos="-0.2 -0.16 0">
        <joint name="hip_rear_right" range="-50 50"/>
        <geom name="upper_rear_right" class="upper"/>
        <body name="lower_rear_right" pos="0 0 -0.14">
          <joint name="knee_rear_right" range="-70 70"/>
          <geom name="lower_rear_right" class="lower"/>
          <site name="foot_rear_right" pos="0 0 -0.14" size="0.035"/>
        </body>
      </body>

      <body name="upper_rear_left" pos="-0.2 0.16 0">
        <joint name="hip_rear_left" range="-50 50"/>
        <geom name="upper_rear_left" class="upper"/>
        <body name="lower_rear_left" pos="0 0 -0.14">
          <joint name="knee_rear_left" range="-70 70"/>
          <geom name="lower_rear_left" class="lower"/>
          <site name="foot_rear_left" pos="0 0 -0.14" size="0.035"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="hip_front_left" joint="hip_front_left"/>
    <position name="hip_front_right" joint="hip_front_right"/>
    <position name="hip_rear_right" joint="hip_rear_right"/>
    <position name="hip_rear_left" joint="hip_rear_left"/>
    <position name="knee_front_left" joint="knee_front_left"/>
    <position name="knee_front_right" joint="knee_front_right"/>
    <position name="knee_rear_right" joint="knee_rear_right"/>
    <position name="knee_rear_left" joint="knee_rear_left"/>
  </actuator>

  <sensor>
    <touch name="touch_front_left" site="foot_front_left"/>
    <touch name="touch_front_right" site="foot_front_right"/>
    <touch name="touch_rear_right" site="foot_rear_right"/>
    <touch name="touch_rear_left" site="foot_rear_left"/>
  </sensor>
</mujoco>
