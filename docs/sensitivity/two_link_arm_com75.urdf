<?xml version="1.0"?>
<!--
  VARIANT for the sensitivity study (docs/REPRODUCTION.md): the centre of mass of each
  link at 3/4 of its length (0.2325 m, 0.255 m) instead of mid-link; all else as
  robots/two_link_arm/two_link_arm.urdf.

  The two-link planar arm of the paper's Sec. IV (Table I, Fig. 4).

  From Table I:   link 1: m1 = 3.1 kg, I1 = 0.4 kg m^2,   l1 = 0.31 m
                  link 2: m2 = 1.8 kg, I2 = 0.032 kg m^2, l2 = 0.34 m
  Assumed here (the paper does not state them):
    * the centre of mass of each link is at mid-link (0.155 m and 0.17 m);
    * I1 and I2 are the inertias about the z axis through the centre of mass;
    * the link inertias about x and y (which a planar motion never excites) are
      chosen to be physically consistent; they do not affect the dynamics;
    * no friction and no damping;
    * no torque limits: effort="0" means "unspecified", i.e. no limit, in evtele.
  Both joint axes are along z, the arm moves in the horizontal x-y plane, and
  gravity along -z produces no joint torque.
-->
<robot name="two_link_arm">
  <material name="base_grey"><color rgba="0.35 0.35 0.38 1.0"/></material>
  <material name="link_orange"><color rgba="0.95 0.45 0.10 1.0"/></material>
  <material name="link_blue"><color rgba="0.15 0.45 0.85 1.0"/></material>
  <material name="joint_black"><color rgba="0.10 0.10 0.10 1.0"/></material>

  <link name="base_link">
    <visual>
      <origin xyz="0 0 -0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.06"/></geometry>
      <material name="base_grey"/>
    </visual>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-12.566" upper="12.566" effort="0" velocity="20"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.2325 0 0" rpy="0 0 0"/>
      <mass value="3.1"/>
      <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.4" iyz="0" izz="0.4"/>
    </inertial>
    <visual>
      <origin xyz="0.155 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.025" length="0.31"/></geometry>
      <material name="link_orange"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.04"/></geometry>
      <material name="joint_black"/>
    </visual>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.31 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-12.566" upper="12.566" effort="0" velocity="20"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.255 0 0" rpy="0 0 0"/>
      <mass value="1.8"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.032" iyz="0" izz="0.032"/>
    </inertial>
    <visual>
      <origin xyz="0.17 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.02" length="0.34"/></geometry>
      <material name="link_blue"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.033"/></geometry>
      <material name="joint_black"/>
    </visual>
  </link>

  <joint name="ee_joint" type="fixed">
    <parent link="link2"/>
    <child link="ee"/>
    <origin xyz="0.34 0 0" rpy="0 0 0"/>
  </joint>

  <link name="ee">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.025"/></geometry>
      <material name="joint_black"/>
    </visual>
  </link>
</robot>
