<!--
  UFACTORY xArm7 with a prismatic parallel-jaw gripper, primitive geometry only.

  Kinematic chain, joint limits, PD gains, damping, armature, frictionloss, masses and the home
  keyframe follow the figures of MuJoCo Menagerie's ufactory_xarm7 (BSD-3, (c) UFACTORY;
  docs/tasks.md). Geometry is capsules/cylinders/boxes of roughly the real
  link sizes. The gripper is a 1-DoF stand-in for the xArm Gripper: two fingers slide along y,
  coupled by an equality constraint, opening 0 .. 85 mm; the TCP site is 0.172 m from the gripper base.
  The robot bodies use gravcomp="1" (the real controller compensates gravity; without it the
  position servos would sag by a load-dependent offset).

  Collision filter: robot geoms have contype=2 conaffinity=1, so they never collide with each
  other but do collide with the table and objects (contype=1 conaffinity=3).
-->
<mujoco model="xarm7">
  <compiler angle="radian" autolimits="true"/>
  <option integrator="implicitfast" timestep="0.004"/>

  <default>
    <default class="xarm7">
      <geom type="capsule" contype="2" conaffinity="1" rgba="0.92 0.92 0.92 1" density="0"/>
      <joint axis="0 0 1" armature="0.1" frictionloss="1"/>
      <default class="size1">
        <joint damping="10"/>
        <general gaintype="fixed" biastype="affine" gainprm="1500" biasprm="0 -1500 -150" forcerange="-50 50"/>
      </default>
      <default class="size2">
        <joint damping="5"/>
        <general gaintype="fixed" biastype="affine" gainprm="1000" biasprm="0 -1000 -100" forcerange="-30 30"/>
      </default>
      <default class="size3">
        <joint damping="2"/>
        <general gaintype="fixed" biastype="affine" gainprm="800" biasprm="0 -800 -80" forcerange="-20 20"/>
      </default>
      <default class="finger">
        <joint type="slide" range="0 0.0425" armature="0.02" damping="5" frictionloss="0.1"/>
        <geom type="box" rgba="0.2 0.2 0.22 1" friction="1.5 0.01 0.001" condim="4"/>
      </default>
      <default class="dark">
        <geom rgba="0.25 0.25 0.28 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link_base" pos="0 0 0.12" childclass="xarm7">
      <inertial pos="0 0 0.09" mass="0.886" diaginertia="0.005 0.005 0.003"/>
      <geom type="cylinder" fromto="0 0 0 0 0 0.15" size="0.065"/>
      <body name="link1" pos="0 0 0.267" gravcomp="1">
        <inertial pos="0 0.02 -0.03" mass="2.382" diaginertia="0.0056 0.0053 0.0020"/>
        <joint name="joint1" class="size1" range="-6.28319 6.28319"/>
        <geom fromto="0 0 -0.12 0 0 0" size="0.055"/>
        <body name="link2" quat="1 -1 0 0" gravcomp="1">
          <inertial pos="0 -0.13 0.02" mass="1.869" diaginertia="0.0095 0.0016 0.0093"/>
          <joint name="joint2" class="size1" range="-2.059 2.0944"/>
          <geom fromto="0 0 0 0 -0.293 0" size="0.048"/>
          <geom class="dark" type="cylinder" fromto="0 0 -0.06 0 0 0.06" size="0.058"/>
          <body name="link3" pos="0 -0.293 0" quat="1 1 0 0" gravcomp="1">
            <inertial pos="0.04 0.02 -0.05" mass="1.638" diaginertia="0.0043 0.0044 0.0014"/>
            <joint name="joint3" class="size2" range="-6.28319 6.28319"/>
            <geom fromto="0 0 -0.09 0 0 0" size="0.045"/>
            <geom fromto="0 0 0 0.0525 0 0" size="0.045"/>
            <body name="link4" pos="0.0525 0 0" quat="1 1 0 0" gravcomp="1">
              <inertial pos="0.07 -0.1 0.02" mass="1.727" diaginertia="0.0059 0.0051 0.0021"/>
              <joint name="joint4" class="size2" range="-0.19198 3.927"/>
              <geom class="dark" type="cylinder" fromto="0 0 -0.055 0 0 0.055" size="0.052"/>
              <geom fromto="0 0 0 0.0775 -0.3425 0" size="0.042"/>
              <body name="link5" pos="0.0775 -0.3425 0" quat="1 1 0 0" gravcomp="1">
                <inertial pos="0 0.015 -0.01" mass="1.320" diaginertia="0.0023 0.0022 0.0009"/>
                <joint name="joint5" class="size2" range="-6.28319 6.28319"/>
                <geom fromto="0 0 -0.07 0 0 0" size="0.04"/>
                <body name="link6" quat="1 1 0 0" gravcomp="1">
                  <inertial pos="0.06 0.03 0.01" mass="1.325" diaginertia="0.0014 0.0020 0.0022"/>
                  <joint name="joint6" class="size3" range="-1.69297 3.14159"/>
                  <geom class="dark" type="cylinder" fromto="0 0 -0.045 0 0 0.045" size="0.045"/>
                  <geom fromto="0 0 0 0.076 0.097 0" size="0.038"/>
                  <body name="link7" pos="0.076 0.097 0" quat="1 -1 0 0" gravcomp="1">
                    <inertial pos="0 0 -0.01" mass="0.17" diaginertia="0.0001 0.0001 0.0001"/>
                    <joint name="joint7" class="size3" range="-6.28319 6.28319"/>
                    <geom class="dark" type="cylinder" fromto="0 0 -0.03 0 0 0.005" size="0.04"/>
                    <body name="gripper_base" quat="0 0 0 1" gravcomp="1">
                      <inertial pos="0 0 0.06" mass="0.542" diaginertia="0.0006 0.0006 0.0003"/>
                      <geom type="cylinder" fromto="0 0 0 0 0 0.03" size="0.042"/>
                      <geom type="box" pos="0 0 0.075" size="0.03 0.06 0.045"/>
                      <geom class="dark" type="box" pos="0.055 0 0.08" size="0.014 0.045 0.013"/>
                      <camera name="wrist" pos="0.072 0 0.095" xyaxes="0 1 0 0.956 0 0.292" fovy="65"/>
                      <site name="tcp" pos="0 0 0.172" size="0.006" rgba="0 1 0 0.6" group="3"/>
                      <body name="left_finger" pos="0 0.0505 0.1425" gravcomp="1">
                        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
                        <joint name="left_finger" class="finger" axis="0 -1 0"/>
                        <geom class="finger" size="0.011 0.008 0.0325"/>
                      </body>
                      <body name="right_finger" pos="0 -0.0505 0.1425" gravcomp="1">
                        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
                        <joint name="right_finger" class="finger" axis="0 1 0"/>
                        <geom class="finger" size="0.011 0.008 0.0325"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <equality>
    <joint joint1="right_finger" joint2="left_finger" polycoef="0 1 0 0 0" solref="0.01 1"/>
  </equality>

  <actuator>
    <general name="act1" class="size1" joint="joint1" ctrlrange="-6.28319 6.28319"/>
    <general name="act2" class="size1" joint="joint2" ctrlrange="-2.059 2.0944"/>
    <general name="act3" class="size2" joint="joint3" ctrlrange="-6.28319 6.28319"/>
    <general name="act4" class="size2" joint="joint4" ctrlrange="-0.19198 3.927"/>
    <general name="act5" class="size2" joint="joint5" ctrlrange="-6.28319 6.28319"/>
    <general name="act6" class="size3" joint="joint6" ctrlrange="-1.69297 3.14159"/>
    <general name="act7" class="size3" joint="joint7" ctrlrange="-6.28319 6.28319"/>
    <!-- gripper: ctrl is the closing displacement of each finger, 0 (open, 85 mm) .. 0.0425 (closed) -->
    <general name="gripper" joint="left_finger" ctrlrange="0 0.0425" forcerange="-40 40"
             gaintype="fixed" biastype="affine" gainprm="2000" biasprm="0 -2000 -60"/>
  </actuator>

  <!-- No keyframe: the home pose (0 -0.247 0 0.909 0 1.15644 0, fingers open) is tasks/robots/__init__.py's HOME,
       set by every reset. A keyframe sized for the arm alone fails to compile on MuJoCo 3.3 once a
       task adds its objects' joints (4.x pads a short keyframe, 3.3 refuses it). -->
</mujoco>
