<?xml version="1.0"?>
<!-- Gallop's DEEP Robotics Lite3 description, written from shared/reference/lite3/FACTS.md
     (deep_robotics_model generation: 17 links, 12 revolute joints in the official order,
     primitive collision shapes, 0.022 m foot spheres). Z up, x forward, y left.
     Joint order: FL, FR, HL, HR x (HipX, HipY, Knee). Units: SI, radians. -->
<robot name="lite3">
  <link name="TORSO">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="5.6056"/>
      <inertia ixx="0.02456" ixy="0" ixz="0" iyy="0.05518" iyz="0" izz="0.07016"/>
    </inertial>
    <collision>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><box size="0.5 0.1 0.12"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><box size="0.25 0.2 0.12"/></geometry>
    </collision>
  </link>
  <link name="FL_HIP">
    <inertial>
      <origin xyz="-0.00601 -0.0066532 0.00034295" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.0003949" ixy="0" ixz="0" iyy="0.0004028" iyz="0" izz="0.0004472"/>
    </inertial>
    <collision>
      <origin xyz="0 0.05 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.04" length="0.15"/></geometry>
    </collision>
  </link>
  <joint name="FL_HipX_joint" type="revolute">
    <parent link="TORSO"/>
    <child link="FL_HIP"/>
    <origin xyz="0.1745 0.062 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-0.523" upper="0.523" effort="24" velocity="26.2"/>
  </joint>
  <link name="FL_THIGH">
    <inertial>
      <origin xyz="-0.0039245 -0.014632 -0.025146" rpy="0 0 0"/>
      <mass value="0.86"/>
      <inertia ixx="0.005736" ixy="0" ixz="0" iyy="0.00496" iyz="0" izz="0.001436"/>
    </inertial>
    <collision>
      <origin xyz="-0.015 0 -0.08" rpy="0 0 0"/>
      <geometry><box size="0.04 0.045 0.2"/></geometry>
    </collision>
  </link>
  <joint name="FL_HipY_joint" type="revolute">
    <parent link="FL_HIP"/>
    <child link="FL_THIGH"/>
    <origin xyz="0 0.09735 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.67" upper="0.314" effort="24" velocity="26.2"/>
  </joint>
  <link name="FL_SHANK">
    <inertial>
      <origin xyz="0.0064794 -1.45e-06 -0.12157" rpy="0 0 0"/>
      <mass value="0.153"/>
      <inertia ixx="0.00089039" ixy="0" ixz="0" iyy="0.00090672" iyz="0" izz="3.1266e-05"/>
    </inertial>
    <collision>
      <origin xyz="0.005 0 -0.03" rpy="0 -0.2 0"/>
      <geometry><cylinder radius="0.015" length="0.12"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.01 0 -0.14" rpy="0 0.15 0"/>
      <geometry><cylinder radius="0.015" length="0.10"/></geometry>
    </collision>
  </link>
  <joint name="FL_Knee_joint" type="revolute">
    <parent link="FL_THIGH"/>
    <child link="FL_SHANK"/>
    <origin xyz="0 0 -0.2" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.524" upper="2.792" effort="36" velocity="17.3"/>
  </joint>
  <link name="FL_FOOT">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.02"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.022"/></geometry>
    </collision>
  </link>
  <joint name="FL_Ankle" type="fixed" dont_collapse="true">
    <parent link="FL_SHANK"/>
    <child link="FL_FOOT"/>
    <origin xyz="0 0 -0.21012" rpy="0 0 0"/>
  </joint>
  <link name="FR_HIP">
    <inertial>
      <origin xyz="-0.010579 0.011358 0.00048546" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.0004472" ixy="0" ixz="0" iyy="0.0004028" iyz="0" izz="0.0003949"/>
    </inertial>
    <collision>
      <origin xyz="0 -0.05 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.04" length="0.15"/></geometry>
    </collision>
  </link>
  <joint name="FR_HipX_joint" type="revolute">
    <parent link="TORSO"/>
    <child link="FR_HIP"/>
    <origin xyz="0.1745 -0.062 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-0.523" upper="0.523" effort="24" velocity="26.2"/>
  </joint>
  <link name="FR_THIGH">
    <inertial>
      <origin xyz="-0.0039245 0.014632 -0.025146" rpy="0 0 0"/>
      <mass value="0.86"/>
      <inertia ixx="0.005736" ixy="0" ixz="0" iyy="0.00496" iyz="0" izz="0.001436"/>
    </inertial>
    <collision>
      <origin xyz="-0.015 0 -0.08" rpy="0 0 0"/>
      <geometry><box size="0.04 0.045 0.2"/></geometry>
    </collision>
  </link>
  <joint name="FR_HipY_joint" type="revolute">
    <parent link="FR_HIP"/>
    <child link="FR_THIGH"/>
    <origin xyz="0 -0.09735 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.67" upper="0.314" effort="24" velocity="26.2"/>
  </joint>
  <link name="FR_SHANK">
    <inertial>
      <origin xyz="0.0064794 -1.45e-06 -0.12157" rpy="0 0 0"/>
      <mass value="0.153"/>
      <inertia ixx="0.00089039" ixy="0" ixz="0" iyy="0.00090672" iyz="0" izz="3.1266e-05"/>
    </inertial>
    <collision>
      <origin xyz="0.005 0 -0.03" rpy="0 -0.2 0"/>
      <geometry><cylinder radius="0.015" length="0.12"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.01 0 -0.14" rpy="0 0.15 0"/>
      <geometry><cylinder radius="0.015" length="0.10"/></geometry>
    </collision>
  </link>
  <joint name="FR_Knee_joint" type="revolute">
    <parent link="FR_THIGH"/>
    <child link="FR_SHANK"/>
    <origin xyz="0 0 -0.2" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.524" upper="2.792" effort="36" velocity="17.3"/>
  </joint>
  <link name="FR_FOOT">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.02"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.022"/></geometry>
    </collision>
  </link>
  <joint name="FR_Ankle" type="fixed" dont_collapse="true">
    <parent link="FR_SHANK"/>
    <child link="FR_FOOT"/>
    <origin xyz="0 0 -0.21012" rpy="0 0 0"/>
  </joint>
  <link name="HL_HIP">
    <inertial>
      <origin xyz="0.010905 -0.012636 0.001051" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.0003949" ixy="0" ixz="0" iyy="0.0004028" iyz="0" izz="0.0004472"/>
    </inertial>
    <collision>
      <origin xyz="0 0.05 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.04" length="0.15"/></geometry>
    </collision>
  </link>
  <joint name="HL_HipX_joint" type="revolute">
    <parent link="TORSO"/>
    <child link="HL_HIP"/>
    <origin xyz="-0.1745 0.062 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-0.523" upper="0.523" effort="24" velocity="26.2"/>
  </joint>
  <link name="HL_THIGH">
    <inertial>
      <origin xyz="-0.0039245 -0.014632 -0.025146" rpy="0 0 0"/>
      <mass value="0.86"/>
      <inertia ixx="0.005736" ixy="0" ixz="0" iyy="0.00496" iyz="0" izz="0.001436"/>
    </inertial>
    <collision>
      <origin xyz="-0.015 0 -0.08" rpy="0 0 0"/>
      <geometry><box size="0.04 0.045 0.2"/></geometry>
    </collision>
  </link>
  <joint name="HL_HipY_joint" type="revolute">
    <parent link="HL_HIP"/>
    <child link="HL_THIGH"/>
    <origin xyz="0 0.09735 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.67" upper="0.314" effort="24" velocity="26.2"/>
  </joint>
  <link name="HL_SHANK">
    <inertial>
      <origin xyz="0.0064794 -1.45e-06 -0.12157" rpy="0 0 0"/>
      <mass value="0.153"/>
      <inertia ixx="0.00089039" ixy="0" ixz="0" iyy="0.00090672" iyz="0" izz="3.1266e-05"/>
    </inertial>
    <collision>
      <origin xyz="0.005 0 -0.03" rpy="0 -0.2 0"/>
      <geometry><cylinder radius="0.015" length="0.12"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.01 0 -0.14" rpy="0 0.15 0"/>
      <geometry><cylinder radius="0.015" length="0.10"/></geometry>
    </collision>
  </link>
  <joint name="HL_Knee_joint" type="revolute">
    <parent link="HL_THIGH"/>
    <child link="HL_SHANK"/>
    <origin xyz="0 0 -0.2" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.524" upper="2.792" effort="36" velocity="17.3"/>
  </joint>
  <link name="HL_FOOT">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.02"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.022"/></geometry>
    </collision>
  </link>
  <joint name="HL_Ankle" type="fixed" dont_collapse="true">
    <parent link="HL_SHANK"/>
    <child link="HL_FOOT"/>
    <origin xyz="0 0 -0.21012" rpy="0 0 0"/>
  </joint>
  <link name="HR_HIP">
    <inertial>
      <origin xyz="0.010354 0.011423 0.00049498" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.0004472" ixy="0" ixz="0" iyy="0.0004028" iyz="0" izz="0.0003949"/>
    </inertial>
    <collision>
      <origin xyz="0 -0.05 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.04" length="0.15"/></geometry>
    </collision>
  </link>
  <joint name="HR_HipX_joint" type="revolute">
    <parent link="TORSO"/>
    <child link="HR_HIP"/>
    <origin xyz="-0.1745 -0.062 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-0.523" upper="0.523" effort="24" velocity="26.2"/>
  </joint>
  <link name="HR_THIGH">
    <inertial>
      <origin xyz="-0.0039245 0.014632 -0.025146" rpy="0 0 0"/>
      <mass value="0.86"/>
      <inertia ixx="0.005736" ixy="0" ixz="0" iyy="0.00496" iyz="0" izz="0.001436"/>
    </inertial>
    <collision>
      <origin xyz="-0.015 0 -0.08" rpy="0 0 0"/>
      <geometry><box size="0.04 0.045 0.2"/></geometry>
    </collision>
  </link>
  <joint name="HR_HipY_joint" type="revolute">
    <parent link="HR_HIP"/>
    <child link="HR_THIGH"/>
    <origin xyz="0 -0.09735 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.67" upper="0.314" effort="24" velocity="26.2"/>
  </joint>
  <link name="HR_SHANK">
    <inertial>
      <origin xyz="0.0064794 -1.45e-06 -0.12157" rpy="0 0 0"/>
      <mass value="0.153"/>
      <inertia ixx="0.00089039" ixy="0" ixz="0" iyy="0.00090672" iyz="0" izz="3.1266e-05"/>
    </inertial>
    <collision>
      <origin xyz="0.005 0 -0.03" rpy="0 -0.2 0"/>
      <geometry><cylinder radius="0.015" length="0.12"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.01 0 -0.14" rpy="0 0.15 0"/>
      <geometry><cylinder radius="0.015" length="0.10"/></geometry>
    </collision>
  </link>
  <joint name="HR_Knee_joint" type="revolute">
    <parent link="HR_THIGH"/>
    <child link="HR_SHANK"/>
    <origin xyz="0 0 -0.2" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.524" upper="2.792" effort="36" velocity="17.3"/>
  </joint>
  <link name="HR_FOOT">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.02"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.022"/></geometry>
    </collision>
  </link>
  <joint name="HR_Ankle" type="fixed" dont_collapse="true">
    <parent link="HR_SHANK"/>
    <child link="HR_FOOT"/>
    <origin xyz="0 0 -0.21012" rpy="0 0 0"/>
  </joint>
</robot>
