<?xml version="1.0"?>
<!-- Franka Emika Panda with hand, written for gam from the public kinematic parameters
     of franka_description (Apache-2.0): joint origins, axes and limits are the published
     ones; link geometry is primitive (cylinders and boxes), sized to the real links. -->
<robot name="panda">
  <link name="panda_link0">
    <visual><origin xyz="0 0 0.1" rpy="0 0 0"/><geometry><cylinder radius="0.075" length="0.2"/></geometry></visual>
    <collision><origin xyz="0 0 0.1" rpy="0 0 0"/><geometry><cylinder radius="0.075" length="0.2"/></geometry></collision>
  </link>
  <link name="panda_link1">
    <visual><origin xyz="0 0 -0.07" rpy="0 0 0"/><geometry><cylinder radius="0.065" length="0.14"/></geometry></visual>
    <collision><origin xyz="0 0 -0.07" rpy="0 0 0"/><geometry><cylinder radius="0.065" length="0.14"/></geometry></collision>
    <visual><origin xyz="0 0 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.065" length="0.13"/></geometry></visual>
    <collision><origin xyz="0 0 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.065" length="0.13"/></geometry></collision>
  </link>
  <link name="panda_link2">
    <visual><origin xyz="0 -0.158 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.06" length="0.316"/></geometry></visual>
    <collision><origin xyz="0 -0.158 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.06" length="0.316"/></geometry></collision>
  </link>
  <link name="panda_link3">
    <visual><origin xyz="0.04125 0 0" rpy="0 1.570796327 0"/><geometry><cylinder radius="0.055" length="0.0825"/></geometry></visual>
    <collision><origin xyz="0.04125 0 0" rpy="0 1.570796327 0"/><geometry><cylinder radius="0.055" length="0.0825"/></geometry></collision>
    <visual><origin xyz="0.0825 0 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.055" length="0.12"/></geometry></visual>
    <collision><origin xyz="0.0825 0 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.055" length="0.12"/></geometry></collision>
  </link>
  <link name="panda_link4">
    <visual><origin xyz="-0.04125 0 0" rpy="0 1.570796327 0"/><geometry><cylinder radius="0.055" length="0.0825"/></geometry></visual>
    <collision><origin xyz="-0.04125 0 0" rpy="0 1.570796327 0"/><geometry><cylinder radius="0.055" length="0.0825"/></geometry></collision>
    <visual><origin xyz="-0.0825 0.2 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.05" length="0.3"/></geometry></visual>
    <collision><origin xyz="-0.0825 0.2 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.05" length="0.3"/></geometry></collision>
  </link>
  <link name="panda_link5">
    <visual><origin xyz="0 0 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.05" length="0.11"/></geometry></visual>
    <collision><origin xyz="0 0 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.05" length="0.11"/></geometry></collision>
  </link>
  <link name="panda_link6">
    <visual><origin xyz="0.044 0 0" rpy="0 1.570796327 0"/><geometry><cylinder radius="0.045" length="0.088"/></geometry></visual>
    <collision><origin xyz="0.044 0 0" rpy="0 1.570796327 0"/><geometry><cylinder radius="0.045" length="0.088"/></geometry></collision>
    <visual><origin xyz="0.088 0 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.045" length="0.09"/></geometry></visual>
    <collision><origin xyz="0.088 0 0" rpy="1.570796327 0 0"/><geometry><cylinder radius="0.045" length="0.09"/></geometry></collision>
  </link>
  <link name="panda_link7">
    <visual><origin xyz="0 0 0.0535" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.107"/></geometry></visual>
    <collision><origin xyz="0 0 0.0535" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.107"/></geometry></collision>
  </link>
  <link name="panda_link8">
  </link>
  <link name="panda_hand">
    <visual><origin xyz="0 0 0.028" rpy="0 0 0"/><geometry><box size="0.05 0.2 0.06"/></geometry></visual>
    <collision><origin xyz="0 0 0.028" rpy="0 0 0"/><geometry><box size="0.05 0.2 0.06"/></geometry></collision>
  </link>
  <link name="panda_leftfinger">
    <visual><origin xyz="0 0.006 0.027" rpy="0 0 0"/><geometry><box size="0.02 0.012 0.052"/></geometry></visual>
    <collision><origin xyz="0 0.006 0.027" rpy="0 0 0"/><geometry><box size="0.02 0.012 0.052"/></geometry></collision>
  </link>
  <link name="panda_rightfinger">
    <visual><origin xyz="0 0.006 0.027" rpy="0 0 0"/><geometry><box size="0.02 0.012 0.052"/></geometry></visual>
    <collision><origin xyz="0 0.006 0.027" rpy="0 0 0"/><geometry><box size="0.02 0.012 0.052"/></geometry></collision>
  </link>
  <link name="panda_hand_tcp">
  </link>
  <joint name="panda_joint1" type="revolute"><parent link="panda_link0"/><child link="panda_link1"/><origin xyz="0 0 0.333" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/></joint>
  <joint name="panda_joint2" type="revolute"><parent link="panda_link1"/><child link="panda_link2"/><origin xyz="0 0 0" rpy="-1.570796327 0 0"/><axis xyz="0 0 1"/><limit lower="-1.7628" upper="1.7628" effort="87" velocity="2.175"/></joint>
  <joint name="panda_joint3" type="revolute"><parent link="panda_link2"/><child link="panda_link3"/><origin xyz="0 -0.316 0" rpy="1.570796327 0 0"/><axis xyz="0 0 1"/><limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/></joint>
  <joint name="panda_joint4" type="revolute"><parent link="panda_link3"/><child link="panda_link4"/><origin xyz="0.0825 0 0" rpy="1.570796327 0 0"/><axis xyz="0 0 1"/><limit lower="-3.0718" upper="-0.0698" effort="87" velocity="2.175"/></joint>
  <joint name="panda_joint5" type="revolute"><parent link="panda_link4"/><child link="panda_link5"/><origin xyz="-0.0825 0.384 0" rpy="-1.570796327 0 0"/><axis xyz="0 0 1"/><limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.61"/></joint>
  <joint name="panda_joint6" type="revolute"><parent link="panda_link5"/><child link="panda_link6"/><origin xyz="0 0 0" rpy="1.570796327 0 0"/><axis xyz="0 0 1"/><limit lower="-0.0175" upper="3.7525" effort="87" velocity="2.61"/></joint>
  <joint name="panda_joint7" type="revolute"><parent link="panda_link6"/><child link="panda_link7"/><origin xyz="0.088 0 0" rpy="1.570796327 0 0"/><axis xyz="0 0 1"/><limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.61"/></joint>
  <joint name="panda_joint8" type="fixed"><parent link="panda_link7"/><child link="panda_link8"/><origin xyz="0 0 0.107" rpy="0 0 0"/></joint>
  <joint name="panda_hand_joint" type="fixed"><parent link="panda_link8"/><child link="panda_hand"/><origin xyz="0 0 0" rpy="0 0 -0.7853981634"/></joint>
  <joint name="panda_finger_joint1" type="prismatic"><parent link="panda_hand"/><child link="panda_leftfinger"/><origin xyz="0 0 0.0584" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="0" upper="0.04" effort="100" velocity="0.2"/></joint>
  <joint name="panda_finger_joint2" type="prismatic"><parent link="panda_hand"/><child link="panda_rightfinger"/><origin xyz="0 0 0.0584" rpy="0 0 3.141592654"/><axis xyz="0 1 0"/><limit lower="0" upper="0.04" effort="100" velocity="0.2"/><mimic joint="panda_finger_joint1"/></joint>
  <joint name="panda_hand_tcp_joint" type="fixed"><parent link="panda_hand"/><child link="panda_hand_tcp"/><origin xyz="0 0 0.1034" rpy="0 0 0"/></joint>
</robot>
