<!-- Pusher end effector (task c): the hand with a rod ending in a flat paddle (the TCP at its centre)
     whose face looks along world (1, 1, 0)/sqrt(2) at the home pose, so a face-to-face push keeps
     the cube from turning away as a point contact would. -->
<mujoco model="ee_pusher">
  <default>
    <default class="ee"><geom contype="2" conaffinity="1" group="2" rgba="0.9 0.9 0.9 1" density="0" friction="0.5 0.005 0.0001"/></default>
  </default>
  <worldbody>
    <body name="pusher" quat="0.92388 0 0 -0.38268" childclass="ee">
      <inertial mass="0.8" pos="-0.01 0 0.04" diaginertia="0.0015 0.003 0.002"/>
      <geom type="box" size="0.025 0.1 0.03" pos="0 0 0.03" contype="0" conaffinity="0"/>
      <geom name="pusher_rod" type="capsule" size="0.012" fromto="0 0 0.06 0 0 0.12" contype="0" conaffinity="0"/>
      <geom name="pusher_tip" type="box" size="0.006 0.04 0.015" pos="0 0 0.12"
            quat="0.92388 0 0 -0.38268" rgba="0.2 0.2 0.2 1"/>
      <site name="tcp" pos="0 0 0.12" size="0.008" rgba="1 0 0 1" group="4"/>
    </body>
  </worldbody>
</mujoco>
