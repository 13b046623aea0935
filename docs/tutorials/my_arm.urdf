<?xml version="1.0"?>
<!--
  Three-link planar compliant arm: the two-link arm of the paper "Learning Trajectory
  Tracking for Underactuated Compliant Arms" (Sec. IV-A) with a third, identical link.
  Every link has the paper's values: m_i = 0.55 kg, J_ii = 0.01 kg m^2 about the centre
  of mass, l_i = 0.089 m (joint to next joint), a_i = 0.085 m (joint to centre of mass),
  i = 1, 2, 3 (a hand-sized arm of 0.27 m reach, as plausible as the paper's own arm).

  Joints: shoulder (base -> link1), elbow (link1 -> link2), wrist (link2 -> link3).
  configs/three_link.yaml drives only the shoulder (elbow and wrist passive and elastic);
  configs/three_link_two_motors.yaml drives the shoulder and the elbow.

  Conventions (the same as robots/two_link.urdf; relied on by ilcrun and tests/test_arms.py):
  * All joints rotate about the +y axis, so the arm moves in the x-z plane.
  * Zero angle = links hanging straight down along -z. With gravity (0, 0, -g)
    the motion is in the gravity plane and q = 0 is the stable rest position.
  * Each <inertia> is expressed about the link's centre of mass (URDF semantics);
    only iyy matters for planar motion. ixx = izz = J as well keeps the tensor valid.
  * Joint stiffness K and damping H are NOT taken from this file: Pinocchio
    ignores <dynamics>, and ilcrun adds -K (q - q_rest) - H q' from the config.
  * "revolute" (not "continuous") so that nq = nv; the limits are wide on purpose.
-->
<robot name="three_link_compliant_arm">
  <link name="base"/>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 -0.085" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0 0 -0.085" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="link3">
    <inertial>
      <origin xyz="0 0 -0.085" rpy="0 0 0"/>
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
    <origin xyz="0 0 -0.089" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1000" upper="1000" effort="1000" velocity="1000"/>
  </joint>
  <joint name="wrist" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 -0.089" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1000" upper="1000" effort="1000" velocity="1000"/>
  </joint>
  <joint name="tip_fixed" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0 0 -0.089" rpy="0 0 0"/>
  </joint>
</robot>
