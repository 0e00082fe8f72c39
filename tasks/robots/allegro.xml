<!--
  The project's own right Allegro hand (16 DoF) in primitive geometry, palm up on a fixed wrist
  mount 25 cm above a table, from the kinematic figures of MuJoCo Menagerie's
  wonik_allegro (numbers only, no meshes; docs/hand.md): the palm frame rotated by quat (0 1 0 1)
  (palm normal = world +z, fingers along world +x), four joints per finger (index ff, middle mf,
  ring rf, thumb th) with the reference's limits, position actuators kp 10, joint damping 1, geom
  density 800. Fingertip capsules carry the sites ff_tip / mf_tip / rf_tip / th_tip at their
  distal sphere centres.

  Cameras: "wrist" is fixed to the mount (the hand's own frame), above the fingers looking back
  at the palm; "table" is a side view. Collision filter: hand geoms contype=2 conaffinity=1 (no
  finger-finger contacts, as the real hand's controller does not model them), objects and the
  table contype=1 conaffinity=3. Tasks add their objects through mujoco.MjSpec
  (tasks/sim/hand.py).
-->
<mujoco model="mvp_tr_allegro">
  <compiler angle="radian" autolimits="true"/>
  <option integrator="implicitfast" cone="elliptic" impratio="10"/>
  <statistic center="-0.03 0 0.27" extent="0.4"/>
  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <quality shadowsize="2048" offsamples="4"/>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <material name="floor" rgba="0.42 0.4 0.38 1"/>
    <material name="table" rgba="0.72 0.6 0.45 1" reflectance="0.05"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.6 0.7 0.8" rgb2="0.2 0.25 0.3" width="64" height="64"/>
  </asset>

  <default>
    <default class="allegro">
      <joint type="hinge" damping="1" armature="0.0005"/>
      <position kp="10" inheritrange="1"/>
      <geom type="box" density="800" contype="2" conaffinity="1" rgba="0.18 0.18 0.2 1" friction="1.2 0.01 0.001"
            solref="0.01 1" solimp="0.95 0.99 0.001"/>
      <default class="tip">
        <geom type="capsule" rgba="0.92 0.92 0.9 1" friction="1.5 0.01 0.001"/>
      </default>
      <default class="palm">
        <geom rgba="0.25 0.25 0.28 1" friction="1.5 0.01 0.001"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="top" pos="0 0 1.2" dir="0 0 -1" directional="true" diffuse="0.5 0.5 0.5" castshadow="true"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="floor" contype="1" conaffinity="3"/>
    <geom name="table" type="box" pos="0 0 -0.025" size="0.4 0.4 0.025" material="table" contype="1" conaffinity="3"/>
    <geom name="post" type="cylinder" pos="-0.16 0 0.12" size="0.02 0.12" rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0"/>
    <camera name="table" pos="0.28 -0.34 0.52" xyaxes="0.77 0.64 0 -0.36 0.43 0.83" fovy="45"/>

    <body name="mount" pos="0 0 0.25">
      <geom name="wrist_block" type="box" pos="-0.125 0 0" size="0.03 0.035 0.02" rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0"/>
      <camera name="wrist" pos="0.12 -0.03 0.2" xyaxes="0 1 0 -0.78 0 0.63" fovy="50"/>
      <body name="palm" quat="0 1 0 1" childclass="allegro">
        <geom name="palm" class="palm" size="0.0204 0.0565 0.0475" pos="-0.0093 0 -0.0475"/>

        <!-- index finger (ff) -->
        <body name="ff_base" pos="0 0.0435 -0.001542" quat="0.999048 -0.0436194 0 0">
          <joint name="ffj0" axis="0 0 1" range="-0.47 0.47"/>
          <geom size="0.0098 0.01375 0.0082" pos="0 0 0.0082"/>
          <body name="ff_proximal" pos="0 0 0.0164">
            <joint name="ffj1" axis="0 1 0" range="-0.196 1.61"/>
            <geom size="0.0098 0.01375 0.027" pos="0 0 0.027"/>
            <body name="ff_medial" pos="0 0 0.054">
              <joint name="ffj2" axis="0 1 0" range="-0.174 1.709"/>
              <geom size="0.0098 0.01375 0.0192" pos="0 0 0.0192"/>
              <body name="ff_distal" pos="0 0 0.0384">
                <joint name="ffj3" axis="0 1 0" range="-0.227 1.618"/>
                <geom size="0.0098 0.01375 0.008" pos="0 0 0.008"/>
                <geom name="ff_tip" class="tip" size="0.012 0.01" pos="0 0 0.019"/>
                <site name="ff_tip" pos="0 0 0.029" size="0.004"/>
              </body>
            </body>
          </body>
        </body>

        <!-- middle finger (mf) -->
        <body name="mf_base" pos="0 0 0.0007">
          <joint name="mfj0" axis="0 0 1" range="-0.47 0.47"/>
          <geom size="0.0098 0.01375 0.0082" pos="0 0 0.0082"/>
          <body name="mf_proximal" pos="0 0 0.0164">
            <joint name="mfj1" axis="0 1 0" range="-0.196 1.61"/>
            <geom size="0.0098 0.01375 0.027" pos="0 0 0.027"/>
            <body name="mf_medial" pos="0 0 0.054">
              <joint name="mfj2" axis="0 1 0" range="-0.174 1.709"/>
              <geom size="0.0098 0.01375 0.0192" pos="0 0 0.0192"/>
              <body name="mf_distal" pos="0 0 0.0384">
                <joint name="mfj3" axis="0 1 0" range="-0.227 1.618"/>
                <geom size="0.0098 0.01375 0.008" pos="0 0 0.008"/>
                <geom name="mf_tip" class="tip" size="0.012 0.01" pos="0 0 0.019"/>
                <site name="mf_tip" pos="0 0 0.029" size="0.004"/>
              </body>
            </body>
          </body>
        </body>

        <!-- ring finger (rf) -->
        <body name="rf_base" pos="0 -0.0435 -0.001542" quat="0.999048 0.0436194 0 0">
          <joint name="rfj0" axis="0 0 1" range="-0.47 0.47"/>
          <geom size="0.0098 0.01375 0.0082" pos="0 0 0.0082"/>
          <body name="rf_proximal" pos="0 0 0.0164">
            <joint name="rfj1" axis="0 1 0" range="-0.196 1.61"/>
            <geom size="0.0098 0.01375 0.027" pos="0 0 0.027"/>
            <body name="rf_medial" pos="0 0 0.054">
              <joint name="rfj2" axis="0 1 0" range="-0.174 1.709"/>
              <geom size="0.0098 0.01375 0.0192" pos="0 0 0.0192"/>
              <body name="rf_distal" pos="0 0 0.0384">
                <joint name="rfj3" axis="0 1 0" range="-0.227 1.618"/>
                <geom size="0.0098 0.01375 0.008" pos="0 0 0.008"/>
                <geom name="rf_tip" class="tip" size="0.012 0.01" pos="0 0 0.019"/>
                <site name="rf_tip" pos="0 0 0.029" size="0.004"/>
              </body>
            </body>
          </body>
        </body>

        <!-- thumb (th) -->
        <body name="th_base" pos="-0.0182 0.019333 -0.045987" quat="0.477714 -0.521334 -0.521334 -0.477714">
          <joint name="thj0" axis="-1 0 0" range="0.263 1.396"/>
          <geom size="0.0179 0.017 0.02275" pos="-0.0135 0.0025 0.02"/>
          <body name="th_proximal" pos="-0.027 0.005 0.0399">
            <joint name="thj1" axis="0 0 1" range="-0.105 1.163"/>
            <geom size="0.0098 0.01375 0.00885" pos="0 0 0.00885"/>
            <body name="th_medial" pos="0 0 0.0177">
              <joint name="thj2" axis="0 1 0" range="-0.189 1.644"/>
              <geom size="0.0098 0.01375 0.0257" pos="0 0 0.0257"/>
              <body name="th_distal" pos="0 0 0.0514">
                <joint name="thj3" axis="0 1 0" range="-0.162 1.719"/>
                <geom size="0.0098 0.01375 0.0157" pos="0 0 0.0157"/>
                <geom name="th_tip" class="tip" size="0.012 0.008" pos="0 0 0.035"/>
                <site name="th_tip" pos="0 0 0.043" size="0.004"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="ffa0" joint="ffj0" class="allegro"/>
    <position name="ffa1" joint="ffj1" class="allegro"/>
    <position name="ffa2" joint="ffj2" class="allegro"/>
    <position name="ffa3" joint="ffj3" class="allegro"/>
    <position name="mfa0" joint="mfj0" class="allegro"/>
    <position name="mfa1" joint="mfj1" class="allegro"/>
    <position name="mfa2" joint="mfj2" class="allegro"/>
    <position name="mfa3" joint="mfj3" class="allegro"/>
    <position name="rfa0" joint="rfj0" class="allegro"/>
    <position name="rfa1" joint="rfj1" class="allegro"/>
    <position name="rfa2" joint="rfj2" class="allegro"/>
    <position name="rfa3" joint="rfj3" class="allegro"/>
    <position name="tha0" joint="thj0" class="allegro"/>
    <position name="tha1" joint="thj1" class="allegro"/>
    <position name="tha2" joint="thj2" class="allegro"/>
    <position name="tha3" joint="thj3" class="allegro"/>
  </actuator>
</mujoco>
