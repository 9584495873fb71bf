<?xml version="1.0"?>
<!-- A three-link arm moving in the x-y plane, with a passive slide, for tests: it exercises
     continuous, revolute, prismatic and fixed joints and a branch, nothing Panda-specific. -->
<robot name="planar_arm">
  <link name="base"/>
  <link name="link1">
    <inertial><origin xyz="0.25 0 0"/><mass value="1.0"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial>
  </link>
  <link name="link2">
    <inertial><origin xyz="0.2 0 0"/><mass value="0.8"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.011" iyz="0" izz="0.011"/></inertial>
  </link>
  <link name="link3">
    <inertial><origin xyz="0.15 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.004" iyz="0" izz="0.004"/></inertial>
  </link>
  <link name="slider">
    <inertial><origin xyz="0 0 0"/><mass value="0.1"/><inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/></inertial>
  </link>
  <link name="tool"/>
  <link name="marker"/>
  <joint name="shoulder" type="continuous">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit effort="10" velocity="3.0"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0.5 0 0" rpy="0 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="10" velocity="3.0"/>
  </joint>
  <joint name="wrist" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/><axis xyz="0 0 -1"/>
    <limit lower="-2.0" upper="2.0" effort="5" velocity="4.0"/>
  </joint>
  <joint name="slide" type="prismatic">
    <parent link="link3"/><child link="slider"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="0.0" upper="0.1" effort="5" velocity="0.5"/>
  </joint>
  <joint name="tool_joint" type="fixed">
    <parent link="slider"/><child link="tool"/>
    <origin xyz="0.1 0 0" rpy="0 0 0"/>
  </joint>
  <!-- a branch off link2 that no end-effector path uses -->
  <joint name="marker_joint" type="fixed">
    <parent link="link2"/><child link="marker"/>
    <origin xyz="0.2 0.05 0" rpy="0.1 0.2 0.3"/>
  </joint>
  <mujoco><compiler fusestatic="false" angle="radian"/></mujoco>
</robot>
