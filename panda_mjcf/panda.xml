<!--
  Franka Emika Panda arm, written for mpvic_jax from public numbers (see panda_mjcf/README.md):
  kinematics = Franka's modified-DH table, inertials = the community values used by MuJoCo
  Menagerie / franka_ros. Torque-controlled: one motor per joint, ctrlrange = the Panda's tau_max.
  Collision geometry is primitive only and disabled (contype=conaffinity=0): the arm itself never
  collides; end effectors that touch a scene turn collisions on for their own geoms.
  The body "flange" sits at the DH flange frame; end effectors attach at its site "attachment_site"
  (the hand's -45 deg about z is part of the hand file). The site "ft_site" carries the wrist
  force/torque sensor: it measures what the end-effector subtree exerts on link7.
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="panda">
      <!-- armature: reflected rotor inertia (kg m^2), 0.1 as in MuJoCo Menagerie's Panda.
           damping: small viscous joint friction (N m s / rad); the VIC does not compensate it. -->
      <joint axis="0 0 1" armature="0.1" damping="0.1"/>
      <geom type="capsule" contype="0" conaffinity="0" group="2" rgba="0.95 0.95 0.95 1" density="0"/>
      <motor ctrllimited="true"/>
    </default>
  </default>
  <worldbody>
    <body name="link0" childclass="panda">
      <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974"
                fullinertia="0.00315 0.00388 0.004285 8.29e-7 0.00015 8.23e-6"/>
      <geom type="cylinder" size="0.06 0.07" pos="0 0 0.07"/>
      <body name="link1" pos="0 0 0.333">
        <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762"
                  fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom size="0.06" fromto="0 0 -0.19 0 0 -0.05"/>
        <body name="link2" quat="1 -1 0 0">
          <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495"
                    fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom size="0.06" fromto="0 0 0 0 -0.2 0"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial mass="3.228604" pos="0.027518 0.039252 -0.066502"
                      fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom size="0.055" fromto="0 0 -0.12 0 0 0"/>
            <geom size="0.05" fromto="0 0 0 0.0825 0 0"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial mass="3.587895" pos="-0.05317 0.104419 0.027454"
                        fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom size="0.055" fromto="0 0 0 -0.0825 0.08 0"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial mass="1.225946" pos="-0.011953 0.041065 -0.038437"
                          fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom size="0.05" fromto="0 0 -0.28 0 0 0"/>
                <body name="link6" quat="1 1 0 0">
                  <inertial mass="1.666555" pos="0.060149 -0.014117 -0.010517"
                            fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom size="0.045" fromto="0 0 -0.03 0.088 0 0"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial mass="0.735522" pos="0.010517 -0.004252 0.061597"
                              fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom size="0.04" fromto="0 0 0 0 0 0.09"/>
                    <body name="flange" pos="0 0 0.107">
                      <site name="ft_site" size="0.01" group="4"/>
                      <site name="attachment_site" size="0.01" group="4"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor class="panda" name="actuator1" joint="joint1" ctrlrange="-87 87"/>
    <motor class="panda" name="actuator2" joint="joint2" ctrlrange="-87 87"/>
    <motor class="panda" name="actuator3" joint="joint3" ctrlrange="-87 87"/>
    <motor class="panda" name="actuator4" joint="joint4" ctrlrange="-87 87"/>
    <motor class="panda" name="actuator5" joint="joint5" ctrlrange="-12 12"/>
    <motor class="panda" name="actuator6" joint="joint6" ctrlrange="-12 12"/>
    <motor class="panda" name="actuator7" joint="joint7" ctrlrange="-12 12"/>
  </actuator>
  <sensor>
    <force name="wrist_force" site="ft_site"/>
    <torque name="wrist_torque" site="ft_site"/>
  </sensor>
</mujoco>
