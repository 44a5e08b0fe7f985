<?xml version="1.0"?>
<!--
  aerograsp 7-DoF arm (paper Sec. II-A, Table II: 1.5 kg incl. gripper, reach 0.534 m, 0.12 m opening).

  Chain (S-R-S anthropomorphic): shoulder roll (x), shoulder pitch (y), upper-arm roll (z),
  elbow pitch (y), forearm roll (z), wrist pitch (y), wrist roll (z). Shoulder axes intersect at the
  arm_base origin, wrist axes at the wrist centre. Lengths: shoulder->elbow 0.220 m, elbow->wrist
  0.190 m, wrist centre->ee 0.124 m; total reach 0.534 m (Table II).

  Frames: every link frame is parallel to arm_base at q = 0. arm_base is bolted under the hex-rotor
  at HexParams.arm_mount_B with its axes PARALLEL to the body frame FRD (x forward, y right,
  z down), so at q = 0 the arm hangs straight down along +z_B. Positive shoulder pitch swings the
  arm forward, positive shoulder roll swings it to the left (-y_B), positive elbow pitch flexes the
  forearm forward.
  ee: gripper centre between the fingers. z_ee = approach axis (palm -> fingertips), y_ee = the
  fingers' closing direction, x_ee = y_ee x z_ee.

  Masses: Dynamixel housings (XM540-W270 165 g, XM430-W350 82 g; ROBOTIS e-Manual) plus brackets,
  tubes and gripper (estimates), sum 1.500 kg. Inertias: solid cylinders along the link axis.
  Limits: velocity = 60 % of the no-load speed at a 12 V supply (XM540 30 rpm -> 1.9 rad/s,
  XM430 46 rpm -> 2.9 rad/s); effort = stall torque at 12 V (10.6 / 4.1 N m); positions are
  mechanical stops (estimates).
-->
<robot name="aerograsp_arm7">
  <!-- mount plate + shoulder-roll XM540-W270 housing (165 g) above the shoulder centre -->
  <link name="arm_base">
    <inertial>
      <origin xyz="0 0 -0.030" rpy="0 0 0"/>
      <mass value="0.220"/>
      <inertia ixx="1.1550e-04" ixy="0" ixz="0" iyy="1.1550e-04" iyz="0" izz="9.9000e-05"/>
    </inertial>
  </link>
  <!-- shoulder-pitch XM540-W270 housing (165 g) + bracket -->
  <link name="shoulder_roll_link">
    <inertial>
      <origin xyz="0 0 0.010" rpy="0 0 0"/>
      <mass value="0.210"/>
      <inertia ixx="1.1025e-04" ixy="0" ixz="0" iyy="1.1025e-04" iyz="0" izz="9.4500e-05"/>
    </inertial>
  </link>
  <!-- upper-arm-roll XM430-W350 housing (82 g) + bracket -->
  <link name="shoulder_pitch_link">
    <inertial>
      <origin xyz="0 0 0.040" rpy="0 0 0"/>
      <mass value="0.130"/>
      <inertia ixx="5.9313e-05" ixy="0" ixz="0" iyy="5.9313e-05" iyz="0" izz="4.0625e-05"/>
    </inertial>
  </link>
  <!-- upper-arm tube + elbow XM430-W350 housing (82 g) at the elbow -->
  <link name="upper_arm_link">
    <inertial>
      <origin xyz="0 0 0.140" rpy="0 0 0"/>
      <mass value="0.170"/>
      <inertia ixx="4.7957e-04" ixy="0" ixz="0" iyy="4.7957e-04" iyz="0" izz="4.1140e-05"/>
    </inertial>
  </link>
  <!-- forearm-roll XM430-W350 housing (82 g) + bracket -->
  <link name="elbow_link">
    <inertial>
      <origin xyz="0 0 0.040" rpy="0 0 0"/>
      <mass value="0.130"/>
      <inertia ixx="5.4730e-05" ixy="0" ixz="0" iyy="5.4730e-05" iyz="0" izz="3.1460e-05"/>
    </inertial>
  </link>
  <!-- forearm tube + wrist-pitch XM430-W350 housing (82 g) at the wrist -->
  <link name="forearm_link">
    <inertial>
      <origin xyz="0 0 0.080" rpy="0 0 0"/>
      <mass value="0.160"/>
      <inertia ixx="2.4469e-04" ixy="0" ixz="0" iyy="2.4469e-04" iyz="0" izz="3.8720e-05"/>
    </inertial>
  </link>
  <!-- wrist-roll XM430-W350 housing (82 g) + bracket -->
  <link name="wrist_pitch_link">
    <inertial>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <mass value="0.120"/>
      <inertia ixx="3.0520e-05" ixy="0" ixz="0" iyy="3.0520e-05" iyz="0" izz="2.9040e-05"/>
    </inertial>
  </link>
  <!-- wrist-roll output flange -->
  <link name="wrist_roll_link">
    <inertial>
      <origin xyz="0 0 0.010" rpy="0 0 0"/>
      <mass value="0.020"/>
      <inertia ixx="3.7917e-06" ixy="0" ixz="0" iyy="3.7917e-06" iyz="0" izz="6.2500e-06"/>
    </inertial>
  </link>
  <!-- palm, gripper XM430-W350 tendon actuator (82 g), two compliant fingers -->
  <link name="gripper">
    <inertial>
      <origin xyz="0 0 0.030" rpy="0 0 0"/>
      <mass value="0.340"/>
      <inertia ixx="2.8546e-04" ixy="0" ixz="0" iyy="2.8546e-04" iyz="0" izz="2.0825e-04"/>
    </inertial>
  </link>
  <!-- end-effector frame: gripper centre, between the fingers (massless) -->
  <link name="ee"/>
  <!-- XM540-W270 -->
  <joint name="shoulder_roll" type="revolute">
    <parent link="arm_base"/>
    <child link="shoulder_roll_link"/>
    <origin xyz="0 0 0.000" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-1.5708" upper="1.5708" velocity="1.90" effort="10.6"/>
  </joint>
  <!-- XM540-W270 -->
  <joint name="shoulder_pitch" type="revolute">
    <parent link="shoulder_roll_link"/>
    <child link="shoulder_pitch_link"/>
    <origin xyz="0 0 0.000" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.7453" upper="1.7453" velocity="1.90" effort="10.6"/>
  </joint>
  <!-- XM430-W350 -->
  <joint name="upper_arm_roll" type="revolute">
    <parent link="shoulder_pitch_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0.000" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" velocity="2.90" effort="4.1"/>
  </joint>
  <!-- XM430-W350 -->
  <joint name="elbow_pitch" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="elbow_link"/>
    <origin xyz="0 0 0.220" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.1745" upper="2.6180" velocity="2.90" effort="4.1"/>
  </joint>
  <!-- XM430-W350 -->
  <joint name="forearm_roll" type="revolute">
    <parent link="elbow_link"/>
    <child link="forearm_link"/>
    <origin xyz="0 0 0.060" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" velocity="2.90" effort="4.1"/>
  </joint>
  <!-- XM430-W350 -->
  <joint name="wrist_pitch" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_pitch_link"/>
    <origin xyz="0 0 0.130" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.7453" upper="1.7453" velocity="2.90" effort="4.1"/>
  </joint>
  <!-- XM430-W350 -->
  <joint name="wrist_roll" type="revolute">
    <parent link="wrist_pitch_link"/>
    <child link="wrist_roll_link"/>
    <origin xyz="0 0 0.040" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8798" upper="2.8798" velocity="2.90" effort="4.1"/>
  </joint>
  <joint name="gripper_mount" type="fixed">
    <parent link="wrist_roll_link"/>
    <child link="gripper"/>
    <origin xyz="0 0 0.030" rpy="0 0 0"/>
  </joint>
  <joint name="ee_fixed" type="fixed">
    <parent link="gripper"/>
    <child link="ee"/>
    <origin xyz="0 0 0.054" rpy="0 0 0"/>
  </joint>
</robot>
