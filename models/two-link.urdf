<?xml version="1.0"?>
<!--
  The two-link planar arm of Merabet & Gu (2009), "Robust nonlinear predictive control based
  on state estimation for robot manipulator", appendix, with the paper's nominal parameters:
  m1 = 10 kg, l1 = 1 m, lc1 = 0.5 m, I1 = 10/12 kg m^2; m2 = 5 kg, l2 = 1 m, lc2 = 0.5 m,
  I2 = 5/12 kg m^2. The URDF twin of nmpc_core::model::TwoLinkArm::paper_nominal(), whose
  closed form stays the reference (a unit test of nmpc-urdf holds this file's tree dynamics
  to it within 1e-12).

  Angles are measured from the horizontal: at q = 0 both links lie along the base's x axis.
  Both joints turn about -y, so that a positive angle lifts a link towards +z, against
  gravity (0, 0, -9.81) m/s^2 (the tree's, and Pinocchio's, default): the plane of motion is
  x-z and gravity lies in it. Each link is a rod along its x axis: its moment about the joint
  axis (y) is the paper's I_i, about z the same, about its own axis (x) a small 0.01 kg m^2
  (a rod of about 4.5 cm radius for link 1, 6 cm for link 2), which no planar motion feels
  and which keeps the tensor positive definite.
-->
<robot name="two-link">
  <link name="base"/>

  <joint name="shoulder" type="continuous">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="10"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.8333333333333334" iyz="0" izz="0.8333333333333334"/>
    </inertial>
  </link>

  <joint name="elbow" type="continuous">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="1 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="5"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.4166666666666667" iyz="0" izz="0.4166666666666667"/>
    </inertial>
  </link>
</robot>
