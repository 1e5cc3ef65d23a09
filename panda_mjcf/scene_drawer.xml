<!-- Task e: a cabinet in front of the robot (+x) with a drawer on a slide joint; opening it moves
     the handle toward the robot (-x), reported as a positive joint value. Friction and damping on the
     slide. At the home pose the hand's closed fingers hang 0.5 mm behind the handle (on its +x side,
     overlapping it in z): pulling in -x hooks it. Only the handle collides (with the fingers). -->
<mujoco model="scene_drawer">
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.2 0.25 0.3" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0.3 -0.8 2.0" dir="0 0.3 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.05" material="grid" contype="0" conaffinity="0"/>
    <camera name="side" pos="1.6 -1.3 1.0" xyaxes="0.63 0.78 0 -0.3 0.24 0.92"/>
    <body name="cabinet" pos="0.51439 0 0.505">
      <geom type="box" size="0.2 0.25 0.02" pos="0 0 0.16" rgba="0.45 0.35 0.25 1" contype="0" conaffinity="0"/>
      <geom type="box" size="0.2 0.25 0.02" pos="0 0 -0.16" rgba="0.45 0.35 0.25 1" contype="0" conaffinity="0"/>
      <geom type="box" size="0.2 0.02 0.18" pos="0 0.23 0" rgba="0.45 0.35 0.25 1" contype="0" conaffinity="0"/>
      <geom type="box" size="0.2 0.02 0.18" pos="0 -0.23 0" rgba="0.45 0.35 0.25 1" contype="0" conaffinity="0"/>
      <body name="drawer" pos="0 0 0">
        <!-- opening q >= 0 moves the drawer toward the robot (-x) -->
        <joint name="drawer_slide" type="slide" axis="-1 0 0" range="0 0.3" damping="20" frictionloss="5" armature="0.5"/>
        <inertial mass="2.0" pos="0 0 0" diaginertia="0.03 0.03 0.04"/>
        <geom type="box" size="0.18 0.2 0.01" pos="0 0 -0.1" rgba="0.6 0.5 0.35 1" contype="0" conaffinity="0"/>
        <geom type="box" size="0.01 0.2 0.12" pos="-0.19 0 0" rgba="0.6 0.5 0.35 1" contype="0" conaffinity="0"/>
        <geom name="handle" type="capsule" size="0.012" fromto="-0.23 -0.06 0.0 -0.23 0.06 0.0" rgba="0.2 0.2 0.2 1" contype="1" conaffinity="2"/>
        <site name="handle_site" pos="-0.23 0 0.0" size="0.01"/>
      </body>
    </body>
  </worldbody>
</mujoco>
