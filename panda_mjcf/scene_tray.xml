<!-- Task d: four boxes of different weight, parked on the floor, placed on the tray one at a time. -->
<mujoco model="scene_tray">
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.2 0.25 0.3" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <default>
    <default class="object"><geom type="box" size="0.03 0.03 0.03" contype="1" conaffinity="3" condim="3" friction="0.8 0.005 0.0001"/></default>
  </default>
  <worldbody>
    <light pos="0.3 -0.8 2.0" dir="0 0.3 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.05" material="grid" contype="1" conaffinity="1"/>
    <camera name="side" pos="1.6 -1.3 1.0" xyaxes="0.63 0.78 0 -0.3 0.24 0.92"/>
    <body name="box0" pos="1.5 -0.6 0.03"><freejoint/><geom class="object" mass="0.2" rgba="0.9 0.3 0.3 1"/></body>
    <body name="box1" pos="1.5 -0.2 0.03"><freejoint/><geom class="object" mass="0.4" rgba="0.3 0.9 0.3 1"/></body>
    <body name="box2" pos="1.5 0.2 0.03"><freejoint/><geom class="object" mass="0.6" rgba="0.3 0.3 0.9 1"/></body>
    <body name="box3" pos="1.5 0.6 0.03"><freejoint/><geom class="object" mass="0.8" rgba="0.9 0.9 0.3 1"/></body>
  </worldbody>
</mujoco>
