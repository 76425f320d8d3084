<!--
  An 8-DoF bipedal-wheeled robot of the LimX TRON1 wheel-foot class (the paper's JiaRan robot is not public).
  Masses and wheel radius are TRON1's public figures; link lengths and inertias are ours.

  Joint order: abad_L, hip_L, knee_L, wheel_L, abad_R, hip_R, knee_R, wheel_R.
  Sign conventions (both legs alike, so that q_left - q_right measures asymmetry, Table III r_lb):
    abad  (hip roll, axis +x left / -x right): positive swings the leg outward.
    hip   (pitch, axis +y): positive swings the thigh backward.
    knee  (pitch, axis +y): positive folds the shank backward.
    wheel (axis +y): positive spin rolls the robot forward (+x): v = omega * r.
  At q = 0 the legs hang straight down; the default pose (keyframe "home") is hip -0.5, knee 1.0:
  thigh 0.5 rad forward, shank 0.5 rad back, wheel directly under the hip, wheels 0.28 m apart.
  Leg length 2 x 0.22 m: at the default pose the wheel axle is 0.386 m below the hip; the leg can
  fold to 0.16 m, enough travel to lift a wheel over a 20 cm riser.

  The terrain height field is added by env.py (mujoco.MjSpec) with the size the terrain needs.
  Robot geoms collide with the world only (contype 1 / conaffinity 0; the terrain has 0 / 1).
-->
<mujoco model="wheel_biped">
  <compiler angle="radian" autolimits="true"/>
  <!-- 200 Hz physics (paper §IV); the policy runs at 50 Hz with decimation 4 in env.py. -->
  <option timestep="0.005" integrator="implicitfast" iterations="20" ls_iterations="10"/>

  <default>
    <geom contype="1" conaffinity="0" condim="3" friction="1.0 0.005 0.0001" solref="0.02 1" rgba="0.35 0.38 0.42 1"/>
    <!-- Armature: reflected rotor inertia of a geared leg motor; damping: viscous losses of the drive. -->
    <joint armature="0.02" damping="0.1" frictionloss="0.0"/>
    <motor ctrllimited="true"/>
    <default class="wheel">
      <joint armature="0.005" damping="0.01"/>
      <geom rgba="0.1 0.1 0.1 1" friction="1.0 0.005 0.0001"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 5" dir="0 0 -1" directional="true"/>
    <body name="base" pos="0 0 0.563">
      <freejoint name="root"/>
      <!-- Box 0.30 x 0.20 x 0.14 m, 9.585 kg: I = m (b^2 + c^2) / 12 per axis. -->
      <inertial pos="0 0 0" mass="9.585" diaginertia="0.0476 0.0875 0.1038"/>
      <geom name="base" type="box" size="0.15 0.10 0.07" rgba="0.8 0.45 0.1 1"/>
      <site name="imu" pos="0 0 0" size="0.01"/>

      <body name="abad_L" pos="0 0.08 -0.05">
        <joint name="abad_L" axis="1 0 0" range="-0.384 1.396"/>
        <inertial pos="0 0.03 0" mass="1.469" diaginertia="0.0015 0.0012 0.0015"/>
        <geom name="abad_L" type="capsule" fromto="0 0 0 0 0.06 0" size="0.04"/>
        <body name="thigh_L" pos="0 0.06 0">
          <joint name="hip_L" axis="0 1 0" range="-1.4 1.2"/>
          <!-- Rod r 0.03, l 0.22, 2.3 kg, about its CoM: I_perp = m (3 r^2 + l^2) / 12, I_axial = m r^2 / 2. -->
          <inertial pos="0 0 -0.11" mass="2.3" diaginertia="0.0098 0.0098 0.0010"/>
          <geom name="thigh_L" type="capsule" fromto="0 0 0 0 0 -0.22" size="0.03"/>
          <body name="shank_L" pos="0 0 -0.22">
            <joint name="knee_L" axis="0 1 0" range="-0.3 2.4"/>
            <inertial pos="0 0 -0.11" mass="1.49" diaginertia="0.0063 0.0063 0.0005"/>
            <geom name="shank_L" type="capsule" fromto="0 0 0 0 0 -0.19" size="0.025"/>
            <body name="wheel_L" pos="0 0 -0.22">
              <joint name="wheel_L" class="wheel" axis="0 1 0"/>
              <!-- Disc r 0.127, w 0.04, 1.08 kg: I_axle = m r^2 / 2, I_perp = m (3 r^2 + w^2) / 12. -->
              <inertial pos="0 0 0" mass="1.08" diaginertia="0.0045 0.0087 0.0045"/>
              <geom name="wheel_L" class="wheel" type="cylinder" size="0.127 0.02" euler="1.5708 0 0"/>
            </body>
          </body>
        </body>
      </body>

      <body name="abad_R" pos="0 -0.08 -0.05">
        <joint name="abad_R" axis="-1 0 0" range="-0.384 1.396"/>
        <inertial pos="0 -0.03 0" mass="1.469" diaginertia="0.0015 0.0012 0.0015"/>
        <geom name="abad_R" type="capsule" fromto="0 0 0 0 -0.06 0" size="0.04"/>
        <body name="thigh_R" pos="0 -0.06 0">
          <joint name="hip_R" axis="0 1 0" range="-1.4 1.2"/>
          <inertial pos="0 0 -0.11" mass="2.3" diaginertia="0.0098 0.0098 0.0010"/>
          <geom name="thigh_R" type="capsule" fromto="0 0 0 0 0 -0.22" size="0.03"/>
          <body name="shank_R" pos="0 0 -0.22">
            <joint name="knee_R" axis="0 1 0" range="-0.3 2.4"/>
            <inertial pos="0 0 -0.11" mass="1.49" diaginertia="0.0063 0.0063 0.0005"/>
            <geom name="shank_R" type="capsule" fromto="0 0 0 0 0 -0.19" size="0.025"/>
            <body name="wheel_R" pos="0 0 -0.22">
              <joint name="wheel_R" class="wheel" axis="0 1 0"/>
              <inertial pos="0 0 0" mass="1.08" diaginertia="0.0045 0.0087 0.0045"/>
              <geom name="wheel_R" class="wheel" type="cylinder" size="0.127 0.02" euler="1.5708 0 0"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- Torque motors: env.py computes PD torques every physics step (so gains and motor strength can be
       randomized per robot), clips them to the limits below (TRON1: legs 80 N m, wheels 40 N m). -->
  <actuator>
    <motor name="abad_L" joint="abad_L" ctrlrange="-80 80"/>
    <motor name="hip_L" joint="hip_L" ctrlrange="-80 80"/>
    <motor name="knee_L" joint="knee_L" ctrlrange="-80 80"/>
    <motor name="wheel_L" joint="wheel_L" ctrlrange="-40 40"/>
    <motor name="abad_R" joint="abad_R" ctrlrange="-80 80"/>
    <motor name="hip_R" joint="hip_R" ctrlrange="-80 80"/>
    <motor name="knee_R" joint="knee_R" ctrlrange="-80 80"/>
    <motor name="wheel_R" joint="wheel_R" ctrlrange="-40 40"/>
  </actuator>

  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <velocimeter name="imu_vel" site="imu"/>
    <jointpos name="abad_L_pos" joint="abad_L"/>
    <jointpos name="hip_L_pos" joint="hip_L"/>
    <jointpos name="knee_L_pos" joint="knee_L"/>
    <jointpos name="wheel_L_pos" joint="wheel_L"/>
    <jointpos name="abad_R_pos" joint="abad_R"/>
    <jointpos name="hip_R_pos" joint="hip_R"/>
    <jointpos name="knee_R_pos" joint="knee_R"/>
    <jointpos name="wheel_R_pos" joint="wheel_R"/>
    <jointvel name="abad_L_vel" joint="abad_L"/>
    <jointvel name="hip_L_vel" joint="hip_L"/>
    <jointvel name="knee_L_vel" joint="knee_L"/>
    <jointvel name="wheel_L_vel" joint="wheel_L"/>
    <jointvel name="abad_R_vel" joint="abad_R"/>
    <jointvel name="hip_R_vel" joint="hip_R"/>
    <jointvel name="knee_R_vel" joint="knee_R"/>
    <jointvel name="wheel_R_vel" joint="wheel_R"/>
    <actuatorfrc name="abad_L_tau" actuator="abad_L"/>
    <actuatorfrc name="hip_L_tau" actuator="hip_L"/>
    <actuatorfrc name="knee_L_tau" actuator="knee_L"/>
    <actuatorfrc name="wheel_L_tau" actuator="wheel_L"/>
    <actuatorfrc name="abad_R_tau" actuator="abad_R"/>
    <actuatorfrc name="hip_R_tau" actuator="hip_R"/>
    <actuatorfrc name="knee_R_tau" actuator="knee_R"/>
    <actuatorfrc name="wheel_R_tau" actuator="wheel_R"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 0.563 1 0 0 0  0 -0.5 1.0 0  0 -0.5 1.0 0"/>
  </keyframe>
</mujoco>
