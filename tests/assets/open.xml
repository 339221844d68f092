<!-- An easy open layout for the learning test: a 4 x 4 m room, nothing in it. -->
<mujoco model="open">
  <include file="ugv.xml"/>
  <worldbody>
    <geom name="floor" type="plane" size="4 4 0.1" material="matte" rgba="0.55 0.55 0.52 1" contype="0" conaffinity="0"/>
    <body name="goal" mocap="true" pos="0 0 0.6"><geom name="goal_marker" type="capsule" size="0.06 0.54" rgba="0.1 0.95 0.2 1" contype="0" conaffinity="0"/></body>
    <geom name="wall_s" type="box" pos="0 -2 1" size="2.05 0.05 1" rgba="0.86 0.82 0.74 1" contype="0" conaffinity="1"/>
    <geom name="wall_n" type="box" pos="0 2 1" size="2.05 0.05 1" rgba="0.62 0.72 0.8 1" contype="0" conaffinity="1"/>
    <geom name="wall_w" type="box" pos="-2 0 1" size="0.05 2.05 1" rgba="0.8 0.5 0.4 1" contype="0" conaffinity="1"/>
    <geom name="wall_e" type="box" pos="2 0 1" size="0.05 2.05 1" rgba="0.5 0.7 0.5 1" contype="0" conaffinity="1"/>
  </worldbody>
</mujoco>
