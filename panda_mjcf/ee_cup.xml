<!-- Cup end effector (task b): a flat bottom and eight wall boxes around the flange axis. -->
<mujoco model="ee_cup">
  <default>
    <default class="ee"><geom type="box" contype="2" conaffinity="1" group="2" rgba="0.3 0.5 0.8 1" density="0"/></default>
  </default>
  <worldbody>
    <body name="cup" childclass="ee">
      <inertial mass="0.4" pos="0 0 0.05" diaginertia="0.0012 0.0012 0.0015"/>
      <geom name="cup_bottom" type="cylinder" size="0.06 0.02" pos="0 0 -0.005"/>  <!-- thick: a ball falling 1 m moves 9 mm a step -->
      <geom size="0.006 0.024 0.045" pos="0.06 0 0.06"/>
      <geom size="0.006 0.024 0.045" pos="-0.06 0 0.06"/>
      <geom size="0.024 0.006 0.045" pos="0 0.06 0.06"/>
      <geom size="0.024 0.006 0.045" pos="0 -0.06 0.06"/>
      <geom size="0.006 0.024 0.045" pos="0.0424 0.0424 0.06" euler="0 0 0.7854"/>
      <geom size="0.006 0.024 0.045" pos="-0.0424 -0.0424 0.06" euler="0 0 0.7854"/>
      <geom size="0.024 0.006 0.045" pos="0.0424 -0.0424 0.06" euler="0 0 0.7854"/>
      <geom size="0.024 0.006 0.045" pos="-0.0424 0.0424 0.06" euler="0 0 0.7854"/>
      <site name="tcp" pos="0 0 0.015" size="0.008" rgba="1 0 0 1" group="4"/>
    </body>
  </worldbody>
</mujoco>
