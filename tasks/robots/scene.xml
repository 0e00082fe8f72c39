<!--
  Table-top scene shared by every task: the xArm7 (xarm7.xml) on a 12 cm pedestal standing on a
  table whose top is at z = 0, one light without shadows, and the third-person "table" camera.
  Tasks add their objects to this scene through mujoco.MjSpec (tasks/sim/core.py).
-->
<mujoco model="mvp_tr_scene">
  <include file="xarm7.xml"/>
  <statistic center="0.4 0 0.2" extent="1.0"/>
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
  <worldbody>
    <light name="top" pos="0.4 0 1.6" dir="0 0 -1" directional="true" diffuse="0.45 0.45 0.45" castshadow="true"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="floor" contype="1" conaffinity="3"/>
    <geom name="table" type="box" pos="0.35 0 -0.025" size="0.65 0.6 0.025" material="table" contype="1" conaffinity="3"/>
    <geom name="pedestal" type="cylinder" pos="0 0 0.06" size="0.09 0.06" rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0"/>
    <camera name="table" pos="1.05 -0.62 0.62" xyaxes="0.647 0.762 0 -0.324 0.275 0.905" fovy="55"/>
  </worldbody>
</mujoco>
