<?xml version="1.0"?>
<!--
  A new user's planar three-link arm (issue 22, configs/beyond/user_three_link.yaml): the shipped
  robots/three_link.urdf with links 3.4 times as long: l_i = 0.3 m (joint to next joint), a_i = 0.15 m
  (joint to centre of mass); masses m_i = 0.55 kg and J_ii = 0.01 kg m^2 about the centre of mass as in the
  paper, i = 1, 2, 3. Joints: shoulder (base -> link1), elbow (link1 -> link2), wrist (link2 -> link3).
  Conventions as robots/two_link.urdf: all joints about +y (the arm moves in the x-z plane), zero angle =
  hanging down along -z, inertias about the centre of mass, stiffness and damping from the config,
  "revolute" joints with wide limits on purpose.
-->
<robot name="user_three_link_arm">
  <link name="base"/>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 -0.15" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0 0 -0.15" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="link3">
    <inertial>
      <origin xyz="0 0 -0.15" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="tip"/>
  <joint name="shoulder" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1000" upper="1000" effort="1000" velocity="1000"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 -0.3" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1000" upper="1000" effort="1000" velocity="1000"/>
  </joint>
  <joint name="wrist" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 -0.3" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1000" upper="1000" effort="1000" velocity="1000"/>
  </joint>
  <joint name="tip_fixed" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0 0 -0.3" rpy="0 0 0"/>
  </joint>
</robot>
