<?xml version="1.0"?>
<!--
  7-DoF Barrett WAM arm: kinematic model written from Barrett's published
  standard Denavit-Hartenberg table (T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)),
  for torchpromp. No meshes, inertias or collision geometry. The visual geometry
  is the envelope the job keeps clear of obstacles (robots.WAM7_LINK_RADII around
  the skeleton of robots.wam7_link_points): a cylinder per segment, upper arm
  (wam_link3, shoulder -> elbow, radius 0.06), forearm (wam_link4, elbow -> wrist
  centre, 0.045) and hand (wam_link7, wrist centre -> flange, 0.045), and a sphere
  of the segment's radius at each of its ends, so that Foxglove draws the arm the
  clearance is measured on. Each cylinder's <origin> is its segment's midpoint,
  its z axis along the segment (rpy from the segment's direction).

  Mapping from DH to URDF: the URDF joint i rotates about the z axis of its
  child link frame; its <origin> is the fixed part of the previous DH row,
  Tz(d_{i-1}) Tx(a_{i-1}) Rx(alpha_{i-1}) = translate(a, 0, d) then roll alpha.
  The fixed joint wam_flange_joint carries row 7's fixed part, so the frame
  wam_flange is DH frame 7, the tool flange. Link frame wam_link<i> is DH frame
  i-1 rotated by joint i: its origin is that of DH frame i-1.

  | joint | a      | alpha | d    | limits (rad)  |
  | 1     | 0      | -pi/2 | 0    | -2.6 .. 2.6   |
  | 2     | 0      | +pi/2 | 0    | -2.0 .. 2.0   |
  | 3     | 0.045  | -pi/2 | 0.55 | -2.8 .. 2.8   |
  | 4     | -0.045 | +pi/2 | 0    | -0.9 .. 3.1   |
  | 5     | 0      | -pi/2 | 0.3  | -4.76 .. 1.24 |
  | 6     | 0      | +pi/2 | 0    | -1.6 .. 1.6   |
  | 7     | 0      | 0     | 0.06 | -3.0 .. 3.0   |

  d7: Barrett's manual gives 0.06 m (flange at z = 0.91 m at q = 0 in the
  shoulder frame); libbarrett's configuration uses 0.0609 m. This file uses
  0.06; torchpromp.robots.wam7(d7=...) rebuilds the flange offset for another value.

  The root link wam_base is the mounting base; wam_base_joint places the
  shoulder (DH frame 0) on it. It is the identity here; the usual pedestal puts
  the shoulder 0.346 m above the mount, which torchpromp.robots.wam7(base_offset=...)
  sets without editing this file.

  effort and velocity limits are required by the URDF schema but are not part
  of the DH table; the values below are nominal placeholders, not Barrett's
  specifications, and torchpromp never reads them.
-->
<robot name="wam7">
  <link name="wam_base"/>
  <link name="wam_shoulder"/>
  <link name="wam_link1"/>
  <link name="wam_link2"/>
  <material name="wam_envelope"><color rgba="0.72 0.74 0.78 1"/></material>
  <material name="wam_joint"><color rgba="0.35 0.37 0.42 1"/></material>
  <link name="wam_link3">
    <!-- upper arm: (0, 0, 0) -> elbow (a3, 0, d3) = (0.045, 0, 0.55); length
         hypot(0.045, 0.55), tilted atan2(0.045, 0.55) about y -->
    <visual>
      <origin xyz="0.0225 0 0.275" rpy="0 0.08163634212907003 0"/>
      <geometry><cylinder radius="0.06" length="0.551837838499681"/></geometry>
      <material name="wam_envelope"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.06"/></geometry>
      <material name="wam_joint"/>
    </visual>
    <visual>
      <origin xyz="0.045 0 0.55" rpy="0 0 0"/>
      <geometry><sphere radius="0.06"/></geometry>
      <material name="wam_joint"/>
    </visual>
  </link>
  <link name="wam_link4">
    <!-- forearm: elbow (0, 0, 0) -> wrist centre (a4, -d5, 0) = (-0.045, -0.3, 0);
         length hypot(0.045, 0.3), z turned into the x-y plane (pitch pi/2), then
         to atan2(-0.3, -0.045) about z -->
    <visual>
      <origin xyz="-0.0225 -0.15 0" rpy="0 1.5707963267948966 -1.719686274404394"/>
      <geometry><cylinder radius="0.045" length="0.30335622624235026"/></geometry>
      <material name="wam_envelope"/>
    </visual>
    <visual>
      <origin xyz="-0.045 -0.3 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.045"/></geometry>
      <material name="wam_joint"/>
    </visual>
  </link>
  <link name="wam_link5"/>
  <link name="wam_link6"/>
  <link name="wam_link7">
    <!-- hand: wrist centre (0, 0, 0) -> flange (0, 0, d7) = (0, 0, 0.06) -->
    <visual>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.06"/></geometry>
      <material name="wam_envelope"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <geometry><sphere radius="0.045"/></geometry>
      <material name="wam_joint"/>
    </visual>
  </link>
  <link name="wam_flange"/>

  <joint name="wam_base_joint" type="fixed">
    <parent link="wam_base"/>
    <child link="wam_shoulder"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <!-- joint 1: DH frame 0 is the shoulder frame itself -->
  <joint name="wam_j1" type="revolute">
    <parent link="wam_shoulder"/>
    <child link="wam_link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.6" upper="2.6" effort="1" velocity="1"/>
  </joint>

  <!-- joint 2: fixed part of row 1 (a=0, alpha=-pi/2, d=0) -->
  <joint name="wam_j2" type="revolute">
    <parent link="wam_link1"/>
    <child link="wam_link2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0" upper="2.0" effort="1" velocity="1"/>
  </joint>

  <!-- joint 3: fixed part of row 2 (a=0, alpha=+pi/2, d=0) -->
  <joint name="wam_j3" type="revolute">
    <parent link="wam_link2"/>
    <child link="wam_link3"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8" upper="2.8" effort="1" velocity="1"/>
  </joint>

  <!-- joint 4 (elbow): fixed part of row 3 (a=0.045, alpha=-pi/2, d=0.55) -->
  <joint name="wam_j4" type="revolute">
    <parent link="wam_link3"/>
    <child link="wam_link4"/>
    <origin xyz="0.045 0 0.55" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.9" upper="3.1" effort="1" velocity="1"/>
  </joint>

  <!-- joint 5: fixed part of row 4 (a=-0.045, alpha=+pi/2, d=0) -->
  <joint name="wam_j5" type="revolute">
    <parent link="wam_link4"/>
    <child link="wam_link5"/>
    <origin xyz="-0.045 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.76" upper="1.24" effort="1" velocity="1"/>
  </joint>

  <!-- joint 6 (wrist centre): fixed part of row 5 (a=0, alpha=-pi/2, d=0.3) -->
  <joint name="wam_j6" type="revolute">
    <parent link="wam_link5"/>
    <child link="wam_link6"/>
    <origin xyz="0 0 0.3" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.6" upper="1.6" effort="1" velocity="1"/>
  </joint>

  <!-- joint 7: fixed part of row 6 (a=0, alpha=+pi/2, d=0) -->
  <joint name="wam_j7" type="revolute">
    <parent link="wam_link6"/>
    <child link="wam_link7"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0" upper="3.0" effort="1" velocity="1"/>
  </joint>

  <!-- tool flange: fixed part of row 7 (a=0, alpha=0, d=d7=0.06) -->
  <joint name="wam_flange_joint" type="fixed">
    <parent link="wam_link7"/>
    <child link="wam_flange"/>
    <origin xyz="0 0 0.06" rpy="0 0 0"/>
  </joint>
</robot>
