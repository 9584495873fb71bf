<?xml version="1.0"?>
<!-- Written by experiments/add_robot.py from fr3_primitives.urdf; do not edit by hand. -->
<robot name="franka_fr3">
  <mujoco>
    <compiler fusestatic="false" discardvisual="false" angle="radian" />
  </mujoco>
  <link name="fr3_link0">
    <inertial>
      <origin xyz="-0.01618229855 0 0.07029062087" rpy="0 0 0" />
      <mass value="2.8" />
      <inertia ixx="0.009841991604" ixy="0" ixz="-0.000919376877" iyy="0.01101935465" iyz="0" izz="0.009457706508" />
    </inertial>
    <collision>
      <origin xyz="-0.00727 0 0.08" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.10273" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.05 0 0.036" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07886" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.00727 0 0.08" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.10273" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.02182 -0.00727 0.10182" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.08658" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.00727 0.03636 0.11636" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07184" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.00727 -0.03636 0.04364" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07237" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.00727 0.03636 0.04364" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07184" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.00727 -0.03636 0.11636" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07207" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.05714 0.028 0.05" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07126" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.05714 -0.028 0.05" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06763" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.03636 -0.00727 0.04364" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07171" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.03636 -0.00727 0.11636" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07171" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.03636 0.02182 0.11636" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06687" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.05714 0 0.078" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.072" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.05714 0 0.022" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06664" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.05091 -0.05091 0.14545" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.03594" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.02182 0.02182 0.04364" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07254" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.02182 0.02182 0.11636" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07254" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.05091 0.05091 0.14545" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.03594" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.05714 -0.028 0.036" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06792" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.05714 0.028 0.036" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06792" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.1 -0.042 0.106" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.02855" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.1 0.028 0.106" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.02621" />
      </geometry>
    </collision>
  </link>
  <link name="fr3_link1">
    <inertial>
      <origin xyz="0 0 -0.09" rpy="0 0 0" />
      <mass value="5" />
      <inertia ixx="0.018" ixy="0" ixz="0" iyy="0.018" iyz="0" izz="0.009" />
    </inertial>
    <collision>
      <origin xyz="0 0 -0.12" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.0886" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 -0.06" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.0886" />
      </geometry>
    </collision>
  </link>
  <link name="fr3_link2">
    <inertial>
      <origin xyz="0 -0.04571428571 0" rpy="0 0 0" />
      <mass value="0.65" />
      <inertia ixx="0.002730442177" ixy="0" ixz="0" iyy="0.001253571429" iyz="0" izz="0.002646870748" />
    </inertial>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.0886" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 -0.10182 -0" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.08733" />
      </geometry>
    </collision>
  </link>
  <link name="fr3_link3">
    <inertial>
      <origin xyz="0.01183374083 0 -0.05633251834" rpy="0 0 0" />
      <mass value="3.2" />
      <inertia ixx="0.01253329117" ixy="0" ixz="-0.002133198152" iyy="0.0133888552" iyz="0" izz="0.006343387992" />
    </inertial>
    <collision>
      <origin xyz="0 0 -0.05818" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.08733" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 -0.10182" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.08733" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.04 0 0.01375" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06597" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.04 0 -0.01375" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06597" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.04 -0.0275 0" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.0572" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.04 0.01375 0" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06335" />
      </geometry>
    </collision>
  </link>
  <link name="fr3_link4">
    <inertial>
      <origin xyz="-0.03546979007 0.0154889913 0" rpy="0 0 0" />
      <mass value="3.6" />
      <inertia ixx="0.008390978673" ixy="0.002622421844" ixz="0" iyy="0.01067045355" iyz="0" izz="0.012202976" />
    </inertial>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.0886" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.0825 0.05 0" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07808" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.04 -0.01375 0" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06919" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.06 0 -0.06" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.0295" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.06 0 0.045" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.0298" />
      </geometry>
    </collision>
  </link>
  <link name="fr3_link5">
    <inertial>
      <origin xyz="0 0 -0.13" rpy="0 0 0" />
      <mass value="1.2" />
      <inertia ixx="0.00784" ixy="0" ixz="0" iyy="0.00784" iyz="0" izz="0.00216" />
    </inertial>
    <collision>
      <origin xyz="0 0 -0.20222" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.08705" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 -0.05778" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.08705" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 -0.17333" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.08403" />
      </geometry>
    </collision>
  </link>
  <link name="fr3_link6">
    <inertial>
      <origin xyz="0.02059574468 0 0" rpy="0 0 0" />
      <mass value="1.7" />
      <inertia ixx="0.002640953014" ixy="0" ixz="0" iyy="0.003372139381" iyz="0" izz="0.003302436366" />
    </inertial>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07808" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.044 0 0" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.074" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.044 0 0.01375" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06581" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.044 0 -0.01375" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07125" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.07333 -0.04125 0.01375" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.03956" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.05867 0.0275 0.01375" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.05296" />
      </geometry>
    </collision>
  </link>
  <link name="fr3_link7">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0" />
      <mass value="0.74" />
      <inertia ixx="0.001079166667" ixy="0" ixz="0" iyy="0.001079166667" iyz="0" izz="0.000925" />
    </inertial>
    <collision>
      <origin xyz="-0.00714 0 0.03" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07104" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.00714 0 0.03" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.07249" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.00714 -0.03571 -0.00571" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.03485" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.00714 -0.03571 0.05143" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.04349" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.00714 0.00714 0.02286" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06727" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.00714 0.00714 0.03714" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.06727" />
      </geometry>
    </collision>
  </link>
  <link name="fr3_link8" />
  <link name="fr3_hand">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0" />
      <mass value="0.73" />
      <inertia ixx="0.0021945625" ixy="0" ixz="0" iyy="0.000447125" iyz="0" izz="0.0021945625" />
    </inertial>
    <collision>
      <origin xyz="0 0.045 0.03" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.05774" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 -0.045 0.03" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.04985" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0.06 0.03" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.04985" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 -0.06 0.03" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.04985" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0.03 0.03" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.0569" />
      </geometry>
    </collision>
  </link>
  <link name="fr3_hand_tcp" />
  <link name="fr3_leftfinger">
    <inertial>
      <origin xyz="0 0.01 0.025" rpy="0 0 0" />
      <mass value="0.015" />
      <inertia ixx="1.665e-06" ixy="0" ixz="0" iyy="1.665e-06" iyz="0" izz="1.08e-06" />
    </inertial>
    <collision>
      <origin xyz="0 0.01 0.022" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.02072" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0.01 0.028" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.02072" />
      </geometry>
    </collision>
  </link>
  <link name="fr3_rightfinger">
    <inertial>
      <origin xyz="0 -0.01 0.025" rpy="0 0 0" />
      <mass value="0.015" />
      <inertia ixx="1.665e-06" ixy="0" ixz="0" iyy="1.665e-06" iyz="0" izz="1.08e-06" />
    </inertial>
    <collision>
      <origin xyz="0 -0.01 0.022" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.02072" />
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 -0.01 0.028" rpy="0 0 0" />
      <geometry>
        <sphere radius="0.02072" />
      </geometry>
    </collision>
  </link>
  <joint name="fr3_joint1" type="revolute">
    <parent link="fr3_link0" />
    <child link="fr3_link1" />
    <origin xyz="0 0 0.333" rpy="0 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-2.7437" upper="2.7437" effort="87" velocity="2.62" />
  </joint>
  <joint name="fr3_joint2" type="revolute">
    <parent link="fr3_link1" />
    <child link="fr3_link2" />
    <origin xyz="0 0 0" rpy="-1.570796327 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-1.7837" upper="1.7837" effort="87" velocity="2.62" />
  </joint>
  <joint name="fr3_joint3" type="revolute">
    <parent link="fr3_link2" />
    <child link="fr3_link3" />
    <origin xyz="0 -0.316 0" rpy="1.570796327 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-2.9007" upper="2.9007" effort="87" velocity="2.62" />
  </joint>
  <joint name="fr3_joint4" type="revolute">
    <parent link="fr3_link3" />
    <child link="fr3_link4" />
    <origin xyz="0.0825 0 0" rpy="1.570796327 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-3.0421" upper="-0.1518" effort="87" velocity="2.62" />
  </joint>
  <joint name="fr3_joint5" type="revolute">
    <parent link="fr3_link4" />
    <child link="fr3_link5" />
    <origin xyz="-0.0825 0.384 0" rpy="-1.570796327 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-2.8065" upper="2.8065" effort="12" velocity="5.26" />
  </joint>
  <joint name="fr3_joint6" type="revolute">
    <parent link="fr3_link5" />
    <child link="fr3_link6" />
    <origin xyz="0 0 0" rpy="1.570796327 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="0.5445" upper="4.5169" effort="12" velocity="4.18" />
  </joint>
  <joint name="fr3_joint7" type="revolute">
    <parent link="fr3_link6" />
    <child link="fr3_link7" />
    <origin xyz="0.088 0 0" rpy="1.570796327 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-3.0159" upper="3.0159" effort="12" velocity="5.26" />
  </joint>
  <joint name="fr3_joint8" type="fixed">
    <parent link="fr3_link7" />
    <child link="fr3_link8" />
    <origin xyz="0 0 0.107" rpy="0 0 0" />
  </joint>
  <joint name="fr3_hand_joint" type="fixed">
    <parent link="fr3_link8" />
    <child link="fr3_hand" />
    <origin xyz="0 0 0" rpy="0 0 -0.7853981634" />
  </joint>
  <joint name="fr3_hand_tcp_joint" type="fixed">
    <parent link="fr3_hand" />
    <child link="fr3_hand_tcp" />
    <origin xyz="0 0 0.1034" rpy="0 0 0" />
  </joint>
  <joint name="fr3_finger_joint1" type="prismatic">
    <parent link="fr3_hand" />
    <child link="fr3_leftfinger" />
    <origin xyz="0 0 0.0584" rpy="0 0 0" />
    <axis xyz="0 1 0" />
    <limit lower="0" upper="0.04" effort="20" velocity="0.2" />
  </joint>
  <joint name="fr3_finger_joint2" type="prismatic">
    <parent link="fr3_hand" />
    <child link="fr3_rightfinger" />
    <origin xyz="0 0 0.0584" rpy="0 0 0" />
    <axis xyz="0 -1 0" />
    <limit lower="0" upper="0.04" effort="20" velocity="0.2" />
  </joint>
</robot>
