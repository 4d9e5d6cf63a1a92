<?xml version="1.0" encoding="UTF-8"?>
<!-- A test hand of fingerik_torch in the style of the Schunk SVH (illustrative numbers, no product's):
     one actuator, ring_spread, drives spread joints in three fingers (ring, index and pinky), and the
     pinky's flexion follows the ring's, so the hand is not a set of independent fingers.
     Meshes are named but absent, as in a file copied without its mesh folder. -->
<robot name="svh_like">
  <material name="grey"><color rgba="0.5 0.5 0.5 1"/></material>
  <link name="base_link">
    <inertial><origin xyz="0 0 0.05" rpy="0 0 0"/><mass value="0.8"/>
      <inertia ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><mesh filename="package://svh_like/meshes/palm.stl"/></geometry>
      <material name="grey"/></visual>
    <collision><geometry><box size="0.08 0.02 0.1"/></geometry></collision>
  </link>
  <link name="thumb_base"/>
  <link name="thumb_proximal"><visual><geometry><mesh filename="meshes/absent.dae" scale="0.001 0.001 0.001"/></geometry></visual></link>
  <link name="thumb_distal"/>
  <link name="thumb_tip"/>
  <link name="index_base"/>
  <link name="index_proximal"/>
  <link name="index_distal"/>
  <link name="index_tip"/>
  <link name="middle_proximal"/>
  <link name="middle_distal"/>
  <link name="middle_tip"/>
  <link name="ring_base"/>
  <link name="ring_proximal"/>
  <link name="ring_distal"/>
  <link name="ring_tip"/>
  <link name="pinky_base"/>
  <link name="pinky_proximal"/>
  <link name="pinky_distal"/>
  <link name="pinky_tip"/>

  <joint name="thumb_opposition" type="revolute">
    <parent link="base_link"/><child link="thumb_base"/>
    <origin xyz="-0.017 0.012 0.03" rpy="0 -0.26 1.5708"/>
    <axis xyz="0 0 -1"/>
    <limit lower="0" upper="0.99" effort="1" velocity="1"/>
  </joint>
  <joint name="thumb_flexion" type="revolute">
    <parent link="thumb_base"/><child link="thumb_proximal"/>
    <origin xyz="0 0.014 0.011" rpy="0.2 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.97" effort="1" velocity="1"/>
  </joint>
  <joint name="thumb_distal_joint" type="revolute">
    <parent link="thumb_proximal"/><child link="thumb_distal"/>
    <origin xyz="0 0.044 0.0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="1.33" effort="1" velocity="1"/>
    <mimic joint="thumb_flexion" multiplier="1.01511" offset="0"/>
  </joint>
  <joint name="thumb_tip_joint" type="fixed">
    <parent link="thumb_distal"/><child link="thumb_tip"/>
    <origin xyz="0 0.03 0.002" rpy="0 0 0"/>
  </joint>

  <joint name="index_spread" type="revolute">
    <parent link="base_link"/><child link="index_base"/>
    <origin xyz="-0.025 0 0.11" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.28" effort="1" velocity="1"/>
    <mimic joint="ring_spread" multiplier="0.5" offset="0"/>
  </joint>
  <joint name="index_proximal_joint" type="revolute">
    <parent link="index_base"/><child link="index_proximal"/>
    <origin xyz="0 0.0 0.01" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.8" effort="1" velocity="1"/>
  </joint>
  <joint name="index_distal_joint" type="revolute">
    <parent link="index_proximal"/><child link="index_distal"/>
    <origin xyz="0 0 0.048" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="1.33" effort="1" velocity="1"/>
    <mimic joint="index_proximal_joint" multiplier="1.3588" offset="0"/>
  </joint>
  <joint name="index_tip_joint" type="fixed">
    <parent link="index_distal"/><child link="index_tip"/>
    <origin xyz="0 0.002 0.045" rpy="0 0 0"/>
  </joint>

  <joint name="middle_proximal_joint" type="revolute">
    <parent link="base_link"/><child link="middle_proximal"/>
    <origin xyz="0 0.0 0.12" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.8" effort="1" velocity="1"/>
  </joint>
  <joint name="middle_distal_joint" type="revolute">
    <parent link="middle_proximal"/><child link="middle_distal"/>
    <origin xyz="0 0 0.048" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="1.33" effort="1" velocity="1"/>
    <mimic joint="middle_proximal_joint" multiplier="1.3588" offset="0"/>
  </joint>
  <joint name="middle_tip_joint" type="fixed">
    <parent link="middle_distal"/><child link="middle_tip"/>
    <origin xyz="0 0.002 0.045" rpy="0 0 0"/>
  </joint>

  <joint name="ring_spread" type="revolute">
    <parent link="base_link"/><child link="ring_base"/>
    <origin xyz="0.025 0 0.108" rpy="0 0.05 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.28" effort="1" velocity="1"/>
  </joint>
  <joint name="ring_proximal_joint" type="revolute">
    <parent link="ring_base"/><child link="ring_proximal"/>
    <origin xyz="0 0.0 0.01" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.98" effort="1" velocity="1"/>
  </joint>
  <joint name="ring_distal_joint" type="revolute">
    <parent link="ring_proximal"/><child link="ring_distal"/>
    <origin xyz="0 0 0.048" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="1.33" effort="1" velocity="1"/>
    <mimic joint="ring_proximal_joint" multiplier="1.3588" offset="0"/>
  </joint>
  <joint name="ring_tip_joint" type="fixed">
    <parent link="ring_distal"/><child link="ring_tip"/>
    <origin xyz="0 0.002 0.042" rpy="0 0 0"/>
  </joint>

  <joint name="pinky_spread" type="revolute">
    <parent link="base_link"/><child link="pinky_base"/>
    <origin xyz="0.048 0 0.1" rpy="0 0.1 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.56" effort="1" velocity="1"/>
    <mimic joint="ring_spread" multiplier="2" offset="0"/>
  </joint>
  <joint name="pinky_proximal_joint" type="revolute">
    <parent link="pinky_base"/><child link="pinky_proximal"/>
    <origin xyz="0 0.0 0.01" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.98" effort="1" velocity="1"/>
    <mimic joint="ring_proximal_joint" multiplier="1" offset="0"/>
  </joint>
  <joint name="pinky_distal_joint" type="revolute">
    <parent link="pinky_proximal"/><child link="pinky_distal"/>
    <origin xyz="0 0 0.04" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="1.33" effort="1" velocity="1"/>
    <mimic joint="pinky_proximal_joint" multiplier="1.3588" offset="0"/>
  </joint>
  <joint name="pinky_tip_joint" type="fixed">
    <parent link="pinky_distal"/><child link="pinky_tip"/>
    <origin xyz="0 0.002 0.035" rpy="0 0 0"/>
  </joint>

  <transmission name="ring_spread_transmission">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="ring_spread"><hardwareInterface>PositionJointInterface</hardwareInterface></joint>
  </transmission>
  <gazebo reference="base_link"><material>Gazebo/Grey</material></gazebo>
</robot>
