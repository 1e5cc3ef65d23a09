<!-- Standard Franka hand with fingers closed (primitive boxes). TCP 0.1034 m beyond the flange.
     The fingers collide (contype 2) with world geoms of conaffinity 2 (the drawer handle); the
     other hand geoms do not collide. -->
<mujoco model="ee_hand">
  <default>
    <default class="ee"><geom type="box" contype="0" conaffinity="0" group="2" rgba="0.9 0.9 0.9 1" density="0"/></default>
  </default>
  <worldbody>
    <body name="hand" quat="0.92388 0 0 -0.38268" childclass="ee">
      <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
      <geom size="0.025 0.1 0.03" pos="0 0 0.03"/>
      <geom name="finger_left" size="0.01 0.01 0.025" pos="0 0.012 0.0784" rgba="0.2 0.2 0.2 1"
            contype="2" friction="0.5 0.005 0.0001"/>
      <geom name="finger_right" size="0.01 0.01 0.025" pos="0 -0.012 0.0784" rgba="0.2 0.2 0.2 1"
            contype="2" friction="0.5 0.005 0.0001"/>
      <site name="tcp" pos="0 0 0.1034" size="0.008" rgba="1 0 0 1" group="4"/>
    </body>
  </worldbody>
</mujoco>
