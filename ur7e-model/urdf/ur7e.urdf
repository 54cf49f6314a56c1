<?xml version="1.0"?>
<!--
  UR7e with an ultrasound probe tool, for the US-VLA supervisor.

  Built by hand from the UR5e factory kinematics in shared/ur7e/default_kinematics.yaml and the
  limits in shared/ur7e/joint_limits.yaml (the UR7e has the UR5e's kinematics). The numbers come
  from Universal Robots' published description (BSD licence, see shared/ur7e/LICENSE-ur-description).

  Frames:
    base     the controller's base frame (the frame RTDE reports TCP poses in)
    tool0    the tool flange, z out of the flange
    probe_holder  the probe holder's mounting frame (holder offset from the flange)
    tcp      the probe face centre; z along the ultrasound beam, x toward the probe marker

  The two tool joints (tool0_probe_holder, probe_holder_tcp) are defaults: the hw-ur7e crate
  replaces them with the configured probe tool (ProbeTool) when asked to.
  Limits: position (rad), velocity (rad/s), effort (N m).
-->
<robot name="ur7e">
  <link name="base"/>
  <link name="shoulder_link"/>
  <link name="upper_arm_link"/>
  <link name="forearm_link"/>
  <link name="wrist_1_link"/>
  <link name="wrist_2_link"/>
  <link name="wrist_3_link"/>
  <link name="tool0"/>
  <link name="probe_holder"/>
  <link name="tcp"/>

  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0.1625" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="150.0" velocity="3.141592653589793"/>
  </joint>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0" rpy="1.570796327 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="150.0" velocity="3.141592653589793"/>
  </joint>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="-0.425 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="150.0" velocity="3.141592653589793"/>
  </joint>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="-0.3922 0 0.1333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28.0" velocity="3.141592653589793"/>
  </joint>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0 -0.0997 -2.044881182297852e-11" rpy="1.570796327 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28.0" velocity="3.141592653589793"/>
  </joint>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0 0.09959999999999999 -2.042830148012698e-11" rpy="1.570796326589793 3.141592653589793 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28.0" velocity="3.141592653589793"/>
  </joint>
  <joint name="wrist_3_tool0" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="tool0"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="tool0_probe_holder" type="fixed">
    <parent link="tool0"/>
    <child link="probe_holder"/>
    <origin xyz="0 0 0.035" rpy="0 0 0"/>
  </joint>
  <joint name="probe_holder_tcp" type="fixed">
    <parent link="probe_holder"/>
    <child link="tcp"/>
    <origin xyz="0 0 0.125" rpy="0 0 0"/>
  </joint>
</robot>
