<?xml version='1.0' encoding='ISO-8859-1'?>
<!-- A test tree of fingerik_torch: a prismatic lift, a continuous wrist, a one-joint finger and a two-joint
     finger whose second joint mimics the first with an offset. Axes are not unit length (normalized on
     reading); one origin has a large rpy. The robot's name is Latin-1 text. -->
<robot name="pince à doigts">
  <link name="world"/>
  <link name="carriage"/>
  <link name="wrist"/>
  <link name="palm"/>
  <link name="hook"/>
  <link name="hook_tip"/>
  <link name="finger_proximal"/>
  <link name="finger_distal"/>
  <link name="finger_tip"/>
  <joint name="lift" type="prismatic">
    <parent link="world"/><child link="carriage"/>
    <origin xyz="0.1 -0.05 0.3" rpy="0 0 0.4"/>
    <axis xyz="0 0.6 0.8"/>
    <limit lower="-0.02" upper="0.15" effort="10" velocity="1"/>
  </joint>
  <joint name="wrist_roll" type="continuous">
    <parent link="carriage"/><child link="wrist"/>
    <origin xyz="0 0 0.05" rpy="3.0 -0.7 2.5"/>
    <axis xyz="0 0 2"/>
  </joint>
  <joint name="palm_mount" type="fixed">
    <parent link="wrist"/><child link="palm"/>
    <origin xyz="0.01 0.02 0.04" rpy="0.1 0.2 0.3"/>
  </joint>
  <joint name="hook_joint" type="revolute">
    <parent link="palm"/><child link="hook"/>
    <origin xyz="0.03 0 0.02" rpy="0 1.2 0"/>
    <axis xyz="1 1 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <joint name="hook_tip_joint" type="fixed">
    <parent link="hook"/><child link="hook_tip"/>
    <origin xyz="0.04 0.01 0" rpy="0 0 0"/>
  </joint>
  <joint name="finger_base_joint" type="revolute">
    <parent link="palm"/><child link="finger_proximal"/>
    <origin xyz="-0.03 0 0.02" rpy="0 -1.2 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.5" upper="1.5" effort="1" velocity="1"/>
  </joint>
  <joint name="finger_distal_joint" type="revolute">
    <parent link="finger_proximal"/><child link="finger_distal"/>
    <origin xyz="0 0 0.035" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="1.2" effort="1" velocity="1"/>
    <mimic joint="finger_base_joint" multiplier="0.8" offset="0.25"/>
  </joint>
  <joint name="finger_tip_joint" type="fixed">
    <parent link="finger_distal"/><child link="finger_tip"/>
    <origin xyz="0 0 0.025" rpy="0 0 0"/>
  </joint>
</robot>
