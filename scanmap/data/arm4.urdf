<?xml version="1.0"?>
<!-- A small four-joint arm built from primitives (about 1.3 m reach up), shipped for the robot cell
     of the simulator and the tests of the robot's removal from its own map. -->
<robot name="arm4">
  <link name="base_link">
    <visual><origin xyz="0 0 0.05"/><geometry><cylinder radius="0.09" length="0.1"/></geometry></visual>
    <collision><origin xyz="0 0 0.05"/><geometry><cylinder radius="0.09" length="0.1"/></geometry></collision>
  </link>
  <link name="shoulder">
    <visual><origin xyz="0 0 0.1"/><geometry><cylinder radius="0.065" length="0.2"/></geometry></visual>
    <collision><origin xyz="0 0 0.1"/><geometry><cylinder radius="0.065" length="0.2"/></geometry></collision>
  </link>
  <link name="upper_arm">
    <visual><origin xyz="0 0 0.2"/><geometry><box size="0.09 0.09 0.4"/></geometry></visual>
    <collision><origin xyz="0 0 0.2"/><geometry><box size="0.09 0.09 0.4"/></geometry></collision>
  </link>
  <link name="forearm">
    <visual><origin xyz="0 0 0.17"/><geometry><box size="0.07 0.07 0.34"/></geometry></visual>
    <collision><origin xyz="0 0 0.17"/><geometry><box size="0.07 0.07 0.34"/></geometry></collision>
  </link>
  <link name="tool">
    <visual><origin xyz="0 0 0.05"/><geometry><cylinder radius="0.045" length="0.1"/></geometry></visual>
    <collision><origin xyz="0 0 0.05"/><geometry><cylinder radius="0.045" length="0.1"/></geometry></collision>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base_link"/><child link="shoulder"/><origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="3.14" effort="50" velocity="2"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="shoulder"/><child link="upper_arm"/><origin xyz="0 0 0.2"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="50" velocity="2"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="upper_arm"/><child link="forearm"/><origin xyz="0 0 0.4"/><axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" effort="30" velocity="2"/>
  </joint>
  <joint name="j4" type="revolute">
    <parent link="forearm"/><child link="tool"/><origin xyz="0 0 0.34"/><axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="3.14" effort="10" velocity="3"/>
  </joint>
</robot>
