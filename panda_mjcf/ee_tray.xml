<!-- Tray end effector (task d): a 30 x 30 cm plate with low rims. -->
<mujoco model="ee_tray">
  <default>
    <default class="ee"><geom type="box" contype="2" conaffinity="1" group="2" rgba="0.6 0.45 0.3 1" density="0"/></default>
  </default>
  <worldbody>
    <body name="tray" childclass="ee">
      <inertial mass="0.6" pos="0 0 0.02" diaginertia="0.0045 0.0045 0.009"/>
      <geom type="cylinder" size="0.02 0.01" pos="0 0 0.01" contype="0" conaffinity="0"/>
      <geom name="tray_plate" size="0.15 0.15 0.004" pos="0 0 0.024"/>
      <geom size="0.15 0.004 0.015" pos="0 0.146 0.04"/>
      <geom size="0.15 0.004 0.015" pos="0 -0.146 0.04"/>
      <geom size="0.004 0.15 0.015" pos="0.146 0 0.04"/>
      <geom size="0.004 0.15 0.015" pos="-0.146 0 0.04"/>
      <site name="tcp" pos="0 0 0.028" size="0.008" rgba="1 0 0 1" group="4"/>
    </body>
  </worldbody>
</mujoco>
