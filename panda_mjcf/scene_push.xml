<!-- Task c: a table whose top is 5 mm below the pusher paddle at the home pose, and a cube (mass
     set per trial, 0.5-3.0 kg) whose face rests 0.5 mm in front of the paddle's, diagonally in +x +y.
     Friction on cube and table top. -->
<mujoco model="scene_push">
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.2 0.25 0.3" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0.3 -0.8 2.0" dir="0 0.3 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.05" material="grid" contype="0" conaffinity="0"/>
    <camera name="side" pos="1.6 -1.3 1.0" xyaxes="0.63 0.78 0 -0.3 0.24 0.92"/>
    <geom name="table" type="box" size="0.3 0.4 0.02" pos="0.45 0 0.43" rgba="0.5 0.4 0.3 1"
          contype="1" conaffinity="1" friction="0.4 0.005 0.0001"/>
    <body name="cube" pos="0.33977 0.03288 0.49" quat="0.92388 0 0 0.38268">
      <freejoint/>
      <geom name="cube" type="box" size="0.04 0.04 0.04" mass="1.0" rgba="0.8 0.3 0.2 1"
            contype="1" conaffinity="3" condim="3" friction="0.4 0.005 0.0001"/>
    </body>
  </worldbody>
</mujoco>
