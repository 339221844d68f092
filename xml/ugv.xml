<!--
  Agilex Scout Mini footprint (0.612 x 0.580 x 0.245 m) as a planar base for MJX.

  Included by every scene. The base slides in x and y and turns about z; three velocity
  actuators on the body-frame site `base` track the commanded forward speed v, a zero lateral
  speed (the skid-steer drive cannot move sideways) and the yaw rate w. Because the actuators act
  through a site with a body-frame gear, the commands are body-frame (v, w) whatever the heading.
  `implicitfast` keeps the stiff velocity servos stable at this timestep (SPEC section 3).
  Only `chassis` collides (contype 1, conaffinity 0): it can touch world geoms (conaffinity 1),
  and world geoms never touch each other.
-->
<mujoco model="ugv">
  <compiler angle="radian"/>
  <option timestep="0.02" integrator="implicitfast"/>
  <asset>
    <material name="matte" rgba="1 1 1 1" specular="0" shininess="0"/>
  </asset>
  <worldbody>
    <body name="robot" pos="0 0 0.1225">
      <joint name="robot_x" type="slide" axis="1 0 0"/>
      <joint name="robot_y" type="slide" axis="0 1 0"/>
      <joint name="robot_yaw" type="hinge" axis="0 0 1"/>
      <geom name="chassis" type="box" size="0.306 0.29 0.1225" mass="20" rgba="0.15 0.15 0.17 1"
            contype="1" conaffinity="0"/>
      <geom name="top_plate" type="box" pos="-0.05 0 0.1225" size="0.2 0.2 0.005" mass="0.1"
            rgba="0.8 0.45 0.05 1" contype="0" conaffinity="0"/>
      <site name="base" pos="0 0 0" size="0.02"/>
      <site name="camera" pos="0.306 0 0.1" size="0.02"/>
      <site name="rangefinder" pos="0 0 -0.0225" size="0.02"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="forward" site="base" gear="1 0 0 0 0 0" kv="2000"/>
    <velocity name="lateral" site="base" gear="0 1 0 0 0 0" kv="2000"/>
    <velocity name="yaw_rate" site="base" gear="0 0 0 0 0 1" kv="200"/>
  </actuator>
</mujoco>
