<mujoco model="arm3_red">
  <compiler angle="radian" inertiafromgeom="false"/>

  <option timestep="0.01" gravity="0 0 0">
    <flag autoreset="disable"/>
  </option>

  <statistic extent="2" center="0 0 0"/>

  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.6 0.6 0.6" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
  </visual>

  <worldbody>
    <camera name="arm3/red/top" resolution="80 64" pos="0 0 3.5"/>
    <body name="arm3/red/ground">
      <geom name="arm3/red/ground/geom" size="2 2 0.01" pos="0 0 -0.01" type="box" rgba="0.9 0.9 0.9 1" mass="0"/>
    </body>
    <body name="arm3/red/red_block">
      <geom name="arm3/red/red_block/geom" size="0.1 0.1 0.1" type="box" contype="0" conaffinity="0" rgba="1 0 0 1" mass="0"/>
    </body>
    <body name="arm3/red/green_block">
      <geom name="arm3/red/green_block/geom" size="0.1 0.1 0.1" type="box" contype="0" conaffinity="0" rgba="0 0.5 0 1" mass="0"/>
    </body>
    <body name="arm3/red/yellow_block">
      <geom name="arm3/red/yellow_block/geom" size="0.1 0.1 0.1" type="box" contype="0" conaffinity="0" rgba="1 1 0 1" mass="0"/>
    </body>
    <body name="arm3/red/black_block">
      <geom name="arm3/red/black_block/geom" size="0.1 0.1 0.1" type="box" contype="0" conaffinity="0" rgba="0 0 0 1" mass="0"/>
    </body>
    <body name="arm3/red/arm3/link0">
      <inertial pos="0.2 0 0" mass="2.01062" diaginertia="0.0016085 0.0276125 0.0276125"/>
      <joint name="arm3/red/arm3/joint0" range="-3.14159 3.14159" damping="1" limited="true"/>
      <geom name="arm3/red/arm3/link0/geom" size="0.04 0.2" pos="0.2 0 0" quat="0.707107 0 0.707107 0" type="capsule" contype="2" conaffinity="0" rgba="1 1 1 1" mass="0"/>
      <body name="arm3/red/arm3/link1" pos="0.4 0 0">
        <inertial pos="0.2 0 0" mass="2.01062" diaginertia="0.0016085 0.0276125 0.0276125"/>
        <joint name="arm3/red/arm3/joint1" range="-3.14159 3.14159" damping="1" limited="true"/>
        <geom name="arm3/red/arm3/link1/geom" size="0.04 0.2" pos="0.2 0 0" quat="0.707107 0 0.707107 0" type="capsule" contype="2" conaffinity="0" rgba="1 1 1 1" mass="0"/>
        <body name="arm3/red/arm3/link2" pos="0.4 0 0">
          <inertial pos="0.2 0 0" mass="2.01062" diaginertia="0.0016085 0.0276125 0.0276125"/>
          <joint name="arm3/red/arm3/joint2" range="-3.14159 3.14159" damping="1" limited="true"/>
          <geom name="arm3/red/arm3/link2/geom" size="0.04 0.2" pos="0.2 0 0" quat="0.707107 0 0.707107 0" type="capsule" contype="2" conaffinity="0" rgba="1 1 1 1" mass="0"/>
          <site name="arm3/red/arm3/fingertip" size="0.01" pos="0.4 0 0" rgba="0 0 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <general name="arm3/red/arm3/motor0" joint="arm3/red/arm3/joint0" ctrlrange="-2 2" ctrllimited="true" forcelimited="true" forcerange="-2 2"/>
    <general name="arm3/red/arm3/motor1" joint="arm3/red/arm3/joint1" ctrlrange="-2 2" ctrllimited="true" forcelimited="true" forcerange="-2 2"/>
    <general name="arm3/red/arm3/motor2" joint="arm3/red/arm3/joint2" ctrlrange="-2 2" ctrllimited="true" forcelimited="true" forcerange="-2 2"/>
  </actuator>

  <sensor>
    <framelinvel objtype="site" objname="arm3/red/arm3/fingertip" name="arm3/red/arm3/fingertip/linvel"/>
  </sensor>
</mujoco>
