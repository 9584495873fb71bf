<?xml version="1.0"?>
<!-- The holonomic 2-D point robot of STORM's Fig. 3: two perpendicular slides, acceleration
     controlled. Its workspace is the square [-1, 1]^2 (metres). -->
<robot name="planar_point">
  <link name="world_base"/>
  <link name="x_carriage">
    <inertial><origin xyz="0 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <link name="point">
    <inertial><origin xyz="0 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="x" type="prismatic">
    <parent link="world_base"/><child link="x_carriage"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1.0" upper="1.0" effort="10" velocity="1.5"/>
  </joint>
  <joint name="y" type="prismatic">
    <parent link="x_carriage"/><child link="point"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.0" upper="1.0" effort="10" velocity="1.5"/>
  </joint>
  <mujoco><compiler fusestatic="false" angle="radian"/></mujoco>
</robot>
