<!--
  tapjax tabletop: a CALVIN-like scene for MJX, written from scratch.
  Robot at the origin facing +x; +y is the robot's left. Table surface at z = 0.

  Speed and stability (see the project's MJX notes): every geom has contype = conaffinity = 0 and
  the only collisions are the explicit <pair>s at the bottom (fingers with what they touch, blocks
  with the table, each other and the drawer floor); pyramidal cones, Newton with few iterations,
  Euler with eulerdamp off, timestep 0.002. Links are gravity-compensated.
-->
<mujoco model="tapjax_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" iterations="4" ls_iterations="8" solver="Newton" integrator="Euler"
          cone="pyramidal" jacobian="dense">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="640" offheight="480"/></visual>

  <default>
    <geom contype="0" conaffinity="0" solref="0.01 1" friction="1 0.005 0.0001"/>
    <joint armature="0.1" damping="2"/>
    <default class="link"><geom type="capsule" rgba="0.92 0.92 0.95 1" mass="0"/></default>
    <default class="finger">
      <joint type="slide" range="0 0.04" armature="0.05" damping="2"/>
      <geom type="capsule" size="0.008" mass="0.05" rgba="0.25 0.25 0.28 1"/>
    </default>
    <default class="block"><geom type="box" size="0.025 0.025 0.025" density="800"/></default>
    <default class="fixture"><geom type="box" rgba="0.55 0.42 0.3 1"/></default>
  </default>

  <worldbody>
    <light pos="0.5 0 1.6" dir="0 0 -1" directional="true"/>
    <camera name="front" pos="1.55 0 0.75" xyaxes="0 1 0 -0.42 0 0.91"/>
    <camera name="side" pos="0.5 -1.2 0.6" xyaxes="1 0 0 0 0.45 0.89"/>
    <geom name="table" type="plane" size="0.6 0.6 0.02" pos="0.45 0 0" rgba="0.78 0.72 0.62 1"/>
    <geom name="base" type="cylinder" size="0.08 0.03" pos="0 0 0.03" rgba="0.2 0.2 0.22 1"/>

    <!-- 7-joint Franka-like arm: z, y, z, y, z, y, z. Joints that share a pivot share a body (a body
         may hold several joints, applied in order): the tree is 5 bodies deep, since MJX's kinematics
         on CPU slows steeply with the depth of the body tree. -->
    <body name="link1" pos="0 0 0.06" gravcomp="1">
      <joint name="j1" axis="0 0 1" range="-2.9 2.9"/>
      <inertial pos="0 0 0.12" mass="2" diaginertia="0.02 0.02 0.01"/>
      <geom class="link" fromto="0 0 0 0 0 0.27" size="0.05"/>
      <body name="upper_arm" pos="0 0 0.273" gravcomp="1">
        <joint name="j2" axis="0 1 0" range="-1.76 1.76"/>
        <joint name="j3" axis="0 0 1" range="-2.9 2.9"/>
        <inertial pos="0 0 0.16" mass="2.5" diaginertia="0.04 0.04 0.008"/>
        <geom class="link" fromto="0 -0.05 0 0 0.05 0" size="0.045"/>
        <geom class="link" fromto="0 0 0.02 0 0 0.38" size="0.04"/>
        <body name="forearm" pos="0 0 0.38" gravcomp="1">
          <joint name="j4" axis="0 1 0" range="0.0 3.0"/>
          <joint name="j5" axis="0 0 1" range="-2.9 2.9"/>
          <inertial pos="0 0 0.19" mass="1.8" diaginertia="0.025 0.025 0.004"/>
          <geom class="link" fromto="0 -0.045 0 0 0.045 0" size="0.04"/>
          <geom class="link" fromto="0 0 0.02 0 0 0.38" size="0.035"/>
          <body name="hand" pos="0 0 0.38" gravcomp="1">
            <joint name="j6" axis="0 1 0" range="-1.0 3.0"/>
            <joint name="j7" axis="0 0 1" range="-2.9 2.9"/>
            <inertial pos="0 0 0.08" mass="1.0" diaginertia="0.004 0.004 0.002"/>
            <geom class="link" fromto="0 -0.04 0 0 0.04 0" size="0.035"/>
            <geom class="link" fromto="0 0 0.03 0 0 0.1" size="0.03"/>
            <geom name="palm" type="box" size="0.02 0.06 0.012" pos="0 0 0.112" rgba="0.25 0.25 0.28 1" mass="0"/>
            <site name="grip" pos="0 0 0.205" size="0.008" rgba="1 0.8 0 0.6"/>
            <body name="finger_l" pos="0 0.01 0.124" gravcomp="1">
              <joint name="fl" class="finger" axis="0 1 0"/>
              <geom name="finger_l" class="finger" fromto="0 0.008 0 0 0.008 0.09"/>
            </body>
            <body name="finger_r" pos="0 -0.01 0.124" gravcomp="1">
              <joint name="fr" class="finger" axis="0 -1 0"/>
              <geom name="finger_r" class="finger" fromto="0 -0.008 0 0 -0.008 0.09"/>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- blocks: positions set at reset -->
    <body name="red" pos="0.45 -0.2 0.025">
      <freejoint name="red"/>
      <geom name="red" class="block" rgba="0.85 0.15 0.15 1"/>
    </body>
    <body name="blue" pos="0.45 -0.1 0.025">
      <freejoint name="blue"/>
      <geom name="blue" class="block" rgba="0.15 0.3 0.85 1"/>
    </body>
    <body name="pink" pos="0.45 0.0 0.025">
      <freejoint name="pink"/>
      <geom name="pink" class="block" rgba="0.95 0.45 0.7 1"/>
    </body>

    <!-- cabinet (left, far) with a drawer that slides toward the robot (-x) and a slider on top (+y) -->
    <geom name="cab_left" class="fixture" size="0.1 0.01 0.07" pos="0.66 0.33 0.07"/>
    <geom name="cab_right" class="fixture" size="0.1 0.01 0.07" pos="0.66 0.11 0.07"/>
    <geom name="cab_back" class="fixture" size="0.01 0.12 0.07" pos="0.77 0.22 0.07"/>
    <geom name="cab_top" class="fixture" size="0.11 0.12 0.01" pos="0.665 0.22 0.15"/>
    <body name="drawer" pos="0.56 0.22 0.0">
      <joint name="drawer" type="slide" axis="-1 0 0" range="0 0.16" damping="3" armature="0.1"/>
      <geom name="drawer_floor" type="box" size="0.09 0.095 0.01" pos="0.09 0 0.02" rgba="0.65 0.5 0.35 1" mass="0.4"/>
      <geom name="drawer_front" type="box" size="0.008 0.1 0.05" pos="-0.008 0 0.06" rgba="0.6 0.46 0.32 1" mass="0.1"/>
      <geom name="drawer_side_l" type="box" size="0.09 0.005 0.025" pos="0.09 0.09 0.055" rgba="0.65 0.5 0.35 1" mass="0.05"/>
      <geom name="drawer_side_r" type="box" size="0.09 0.005 0.025" pos="0.09 -0.09 0.055" rgba="0.65 0.5 0.35 1" mass="0.05"/>
      <geom name="drawer_knob" type="box" size="0.012 0.02 0.02" pos="-0.008 0 0.13" rgba="0.3 0.3 0.3 1" mass="0.02"/>
    </body>
    <body name="slider" pos="0.67 0.16 0.16">
      <joint name="slider" type="slide" axis="0 1 0" range="0 0.12" damping="3" armature="0.1"/>
      <geom name="slider_panel" type="box" size="0.06 0.05 0.005" pos="0 0 0.005" rgba="0.4 0.55 0.45 1" mass="0.2"/>
      <geom name="slider_knob" type="box" size="0.012 0.02 0.02" pos="-0.03 0 0.03" rgba="0.3 0.3 0.3 1" mass="0.02"/>
    </body>

    <!-- button (toggles the LED) and lever switch (toggles the light), right side of the table -->
    <geom name="button_base" class="fixture" size="0.035 0.035 0.01" pos="0.40 -0.34 0.01"/>
    <body name="button" pos="0.40 -0.34 0.02">
      <joint name="button" type="slide" axis="0 0 1" range="-0.014 0" stiffness="120" damping="3" armature="0.05"/>
      <geom name="button_cap" type="box" size="0.022 0.022 0.012" pos="0 0 0.012" rgba="0.85 0.85 0.2 1" mass="0.05"/>
    </body>
    <geom name="led" type="sphere" size="0.015" pos="0.47 -0.34 0.015" rgba="0.3 0.1 0.1 1"/>
    <geom name="switch_base" class="fixture" size="0.03 0.03 0.01" pos="0.58 -0.27 0.01"/>
    <body name="switch" pos="0.58 -0.27 0.02" gravcomp="1">
      <joint name="switch" type="hinge" axis="1 0 0" range="-0.5 0.5" damping="0.6" armature="0.02"/>
      <geom name="lever" type="capsule" fromto="0 0 0 0 0 0.1" size="0.008" rgba="0.2 0.2 0.2 1" mass="0.03"/>
      <geom name="lever_tip" type="capsule" fromto="0 0 0.09 0 0 0.13" size="0.018" rgba="0.9 0.3 0.1 1" mass="0.02"/>
    </body>
    <geom name="light" type="box" size="0.03 0.03 0.006" pos="0.66 -0.27 0.006" rgba="0.3 0.3 0.1 1"/>
  </worldbody>

  <contact>
    <pair geom1="red" geom2="table"/>
    <pair geom1="blue" geom2="table"/>
    <pair geom1="pink" geom2="table"/>
    <pair geom1="red" geom2="blue"/>
    <pair geom1="red" geom2="pink"/>
    <pair geom1="blue" geom2="pink"/>
    <pair geom1="finger_l" geom2="red" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_r" geom2="red" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_l" geom2="blue" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_r" geom2="blue" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_l" geom2="pink" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_r" geom2="pink" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="drawer_floor" geom2="red"/>
    <pair geom1="drawer_floor" geom2="blue"/>
    <pair geom1="drawer_floor" geom2="pink"/>
    <pair geom1="finger_l" geom2="drawer_knob" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_r" geom2="drawer_knob" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_l" geom2="slider_knob" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_r" geom2="slider_knob" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_l" geom2="button_cap" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_r" geom2="button_cap" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_l" geom2="lever_tip" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="finger_r" geom2="lever_tip" solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </contact>

  <actuator>
    <position name="j1" joint="j1" kp="800" kv="80" ctrlrange="-2.9 2.9"/>
    <position name="j2" joint="j2" kp="800" kv="80" ctrlrange="-1.76 1.76"/>
    <position name="j3" joint="j3" kp="600" kv="60" ctrlrange="-2.9 2.9"/>
    <position name="j4" joint="j4" kp="600" kv="60" ctrlrange="0.0 3.0"/>
    <position name="j5" joint="j5" kp="300" kv="30" ctrlrange="-2.9 2.9"/>
    <position name="j6" joint="j6" kp="300" kv="30" ctrlrange="-1.0 3.0"/>
    <position name="j7" joint="j7" kp="200" kv="20" ctrlrange="-2.9 2.9"/>
    <position name="fl" joint="fl" kp="400" kv="8" ctrlrange="-0.02 0.04"/>
    <position name="fr" joint="fr" kp="400" kv="8" ctrlrange="-0.02 0.04"/>
  </actuator>
</mujoco>
