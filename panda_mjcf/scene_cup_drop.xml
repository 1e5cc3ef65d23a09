<!-- Task b: objects dropped into the cup. Four free balls of different mass start parked on the
     floor far from the arm; a task places one above the cup (0.5-1.0 m) at each drop time.
     Collision bits: scene objects contype=1 conaffinity=2+1 collide with end effector (2) and each other. -->
<mujoco model="scene_cup_drop">
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.2 0.25 0.3" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <default>
    <default class="object"><geom type="sphere" contype="1" conaffinity="3" condim="3" friction="0.8 0.005 0.0001" solref="0.005 1"/></default>
  </default>
  <worldbody>
    <light pos="0.3 -0.8 2.0" dir="0 0.3 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.05" material="grid" contype="1" conaffinity="1"/>
    <camera name="side" pos="1.6 -1.3 1.0" xyaxes="0.63 0.78 0 -0.3 0.24 0.92"/>
    <body name="ball0" pos="1.5 -0.6 0.03"><freejoint/><geom class="object" size="0.025" mass="0.1" rgba="0.9 0.3 0.3 1"/></body>
    <body name="ball1" pos="1.5 -0.2 0.03"><freejoint/><geom class="object" size="0.025" mass="0.25" rgba="0.3 0.9 0.3 1"/></body>
    <body name="ball2" pos="1.5 0.2 0.03"><freejoint/><geom class="object" size="0.025" mass="0.5" rgba="0.3 0.3 0.9 1"/></body>
    <body name="ball3" pos="1.5 0.6 0.03"><freejoint/><geom class="object" size="0.025" mass="1.0" rgba="0.9 0.9 0.3 1"/></body>
  </worldbody>
</mujoco>
