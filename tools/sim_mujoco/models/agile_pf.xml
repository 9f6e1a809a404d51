<!--
  Agile-PF point-foot biped, written for this project from the Agile-PF paper (see
  tools/sim_mujoco/README.md): 0.53 m standing height (0.65 m with the legs extended), 13 kg,
  0.2 m thigh and shank, all three actuators of a leg at the hip, the knee driven through a
  rectangular four-bar (a parallelogram: 1:1, so modelled as a revolute knee driven directly),
  ranges ab/ad +-30 deg, hip flexion +-122 deg, knee 0..146 deg, rubber point feet.

  Frames: x forward, y left, z up. Joint order and names as shm_types::JOINT_NAMES:
    l_hip_abad, l_hip_pitch, l_knee, r_hip_abad, r_hip_pitch, r_knee.
  Sign conventions (these make control.toml's stand pose [0, 0.8, 1.6] a stance with the foot
  under the hip, 0.279 m below it):
    - ab/ad about +x in both legs (positive: left foot outwards, right foot inwards);
    - hip pitch about -y: positive swings the thigh forward (flexion);
    - knee about +y relative to the thigh: positive folds the shank back (flexion), 0 = straight.
  At q = 0 the legs hang straight down.

  Masses: base (battery, electronics, frame) 9.0 kg; per leg a hip housing that ab/ad turns,
  carrying the hip-pitch and knee modules, 1.5 kg; thigh and shank linkages 0.25 kg each
  (about 1 kg of linkage in all, as the paper says), the rubber foot in the shank.
  Joint armature, damping and friction loss are the middle of the paper's Table 3 ranges, the
  values of tools/sim/sim.toml [actuator] (a test checks they agree).

  The base has a free joint; the "hoist" weld ties it to the mocap body "hoist_anchor" (active
  at start, released by the simulator). The IMU site carries gyro, accelerometer and
  orientation sensors.
-->
<mujoco model="agile_pf">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.0005" integrator="implicitfast" gravity="0 0 -9.81"/>

  <default>
    <joint armature="0.07" damping="0.1" frictionloss="0.02" limited="true"/>
    <geom contype="0" conaffinity="0" rgba="0.6 0.6 0.65 1"/>
    <motor ctrllimited="true" ctrlrange="-90 90"/>
    <default class="foot">
      <!-- Rubber: soft and well damped (time constant 15 ms, critically damped), friction 1. -->
      <geom type="sphere" size="0.015" contype="1" conaffinity="1" condim="3"
            friction="1.0 0.005 0.0001" solref="0.015 1" solimp="0.9 0.95 0.001"
            rgba="0.1 0.1 0.1 1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="50 50 0.1" contype="1" conaffinity="1"
          friction="1.0 0.005 0.0001" rgba="0.8 0.85 0.8 1"/>

    <body name="hoist_anchor" mocap="true" pos="0 0 0.30"/>

    <body name="base" pos="0 0 0.30">
      <freejoint name="root"/>
      <!-- Box 0.16 x 0.24 x 0.26 m from 0.025 m below the hip axes to 0.235 m above them. -->
      <inertial pos="0 0 0.105" mass="9.0" diaginertia="0.0939 0.0699 0.0624"/>
      <geom name="base_box" type="box" size="0.08 0.12 0.13" pos="0 0 0.105"
            contype="1" conaffinity="1"/>
      <site name="imu" pos="0 0 0.05" size="0.01"/>

      <body name="l_hip" pos="0 0.06 0">
        <joint name="l_hip_abad" axis="1 0 0" range="-0.5235987755982988 0.5235987755982988"/>
        <inertial pos="0 0.04 0" mass="1.5" diaginertia="0.002 0.002 0.002"/>
        <geom type="cylinder" size="0.04 0.03" pos="0 0.04 0" quat="0.7071068 0.7071068 0 0"/>
        <body name="l_thigh" pos="0 0.05 0">
          <joint name="l_hip_pitch" axis="0 -1 0" range="-2.129301687433082 2.129301687433082"/>
          <inertial pos="0 0 -0.1" mass="0.25" diaginertia="0.000833333 0.000833333 0.00001"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.012"/>
          <body name="l_shank" pos="0 0 -0.2">
            <joint name="l_knee" axis="0 1 0" range="0 2.548180707911721"/>
            <inertial pos="0 0 -0.1" mass="0.25" diaginertia="0.000833333 0.000833333 0.00001"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.01"/>
            <geom name="l_foot" class="foot" pos="0 0 -0.2"/>
            <site name="l_foot" pos="0 0 -0.2" size="0.005"/>
          </body>
        </body>
      </body>

      <body name="r_hip" pos="0 -0.06 0">
        <joint name="r_hip_abad" axis="1 0 0" range="-0.5235987755982988 0.5235987755982988"/>
        <inertial pos="0 -0.04 0" mass="1.5" diaginertia="0.002 0.002 0.002"/>
        <geom type="cylinder" size="0.04 0.03" pos="0 -0.04 0" quat="0.7071068 0.7071068 0 0"/>
        <body name="r_thigh" pos="0 -0.05 0">
          <joint name="r_hip_pitch" axis="0 -1 0" range="-2.129301687433082 2.129301687433082"/>
          <inertial pos="0 0 -0.1" mass="0.25" diaginertia="0.000833333 0.000833333 0.00001"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.012"/>
          <body name="r_shank" pos="0 0 -0.2">
            <joint name="r_knee" axis="0 1 0" range="0 2.548180707911721"/>
            <inertial pos="0 0 -0.1" mass="0.25" diaginertia="0.000833333 0.000833333 0.00001"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.01"/>
            <geom name="r_foot" class="foot" pos="0 0 -0.2"/>
            <site name="r_foot" pos="0 0 -0.2" size="0.005"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <equality>
    <!-- The hoist: holds the base at the anchor's pose until the simulator releases it. -->
    <weld name="hoist" body1="hoist_anchor" body2="base" relpose="0 0 0 1 0 0 0"
          solref="0.005 1"/>
  </equality>

  <actuator>
    <!-- Torque inputs; the simulator computes them with the actuator model (delay, PD,
         torque-speed limit) of tools/sim. -->
    <motor name="l_hip_abad" joint="l_hip_abad"/>
    <motor name="l_hip_pitch" joint="l_hip_pitch"/>
    <motor name="l_knee" joint="l_knee"/>
    <motor name="r_hip_abad" joint="r_hip_abad"/>
    <motor name="r_hip_pitch" joint="r_hip_pitch"/>
    <motor name="r_knee" joint="r_knee"/>
  </actuator>

  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_accel" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
  </sensor>

  <keyframe>
    <!-- Standing: stand pose [0, 0.8, 1.6], feet just touching the floor. -->
    <key name="stand" qpos="0 0 0.296 1 0 0 0  0 0.8 1.6  0 0.8 1.6"
         mpos="0 0 0.296" mquat="1 0 0 0"/>
  </keyframe>
</mujoco>
