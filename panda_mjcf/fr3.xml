<!--
  Franka Research 3 (FR3) arm for mpvic_jax, in panda.xml's layout (the same names, sites and
  actuators, primitive geometry that never collides). Kinematics: Franka's modified-DH table, the
  same as the Panda's. Inertials, joint ranges, armature, damping and friction: MuJoCo Menagerie's
  fr3.xml as franky-sim 1.0.4 ships it (assets/fr3.xml; Apache-2.0, see NOTICE.fr3), the arm the
  stand-in robot simulates. The hand is ee_hand.xml (Menagerie's Panda hand inertial, as there).
-->
<mujoco model="fr3">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="fr3">
      <!-- Menagerie's FR3 joints: armature (reflected rotor inertia, kg m^2), viscous damping
           (N m s / rad) and dry friction (N m); joints 5-7 override armature and friction. -->
      <joint axis="0 0 1" armature="0.195" damping="0.21" frictionloss="1.137"/>
      <geom type="capsule" contype="0" conaffinity="0" group="2" rgba="0.95 0.95 0.95 1" density="0"/>
      <!-- No actuator clip: the controller clips its command (franky-sim clips franky's torque
           before it adds gravity, so the total may exceed 87 / 12 N m). -->
      <motor ctrllimited="false"/>
    </default>
  </default>
  <worldbody>
    <body name="link0" childclass="fr3">
      <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974"
                fullinertia="0.00315 0.00388 0.004285 8.29e-7 0.00015 8.23e-6"/>
      <geom type="cylinder" size="0.06 0.07" pos="0 0 0.07"/>
      <body name="link1" pos="0 0 0.333">
        <inertial mass="2.92747" pos="4.128e-07 -0.0181251 -0.0386036" quat="0.998098 -0.0605364 0.00380499 0.0110109"
                  diaginertia="0.0239286 0.0227246 0.00610634"/>
        <joint name="joint1" range="-2.7437 2.7437"/>
        <geom size="0.06" fromto="0 0 -0.19 0 0 -0.05"/>
        <body name="link2" quat="1 -1 0 0">
          <inertial mass="2.93554" pos="0.00318289 -0.0743222 0.00881461" quat="0.502599 0.584437 -0.465998 0.434366"
                    diaginertia="0.0629567 0.0411924 0.0246371"/>
          <joint name="joint2" range="-1.7837 1.7837"/>
          <geom size="0.06" fromto="0 0 0 0 -0.2 0"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial mass="2.2449" pos="0.0407016 -0.00482006 -0.0289731" quat="0.921025 -0.244161 0.155272 0.260745"
                      diaginertia="0.0267409 0.0189869 0.0171587"/>
            <joint name="joint3" range="-2.9007 2.9007"/>
            <geom size="0.055" fromto="0 0 -0.12 0 0 0"/>
            <geom size="0.05" fromto="0 0 0 0.0825 0 0"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial mass="2.6156" pos="-0.0459101 0.0630493 -0.00851879" quat="0.438018 0.803311 0.00937812 0.403414"
                        diaginertia="0.05139 0.0372717 0.0160047"/>
              <joint name="joint4" range="-3.0421 -0.1518"/>
              <geom size="0.055" fromto="0 0 0 -0.0825 0.08 0"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial mass="2.32712" pos="-0.00160396 0.0292536 -0.0972966" quat="0.919031 0.125604 0.0751531 -0.366003"
                          diaginertia="0.0579335 0.0449144 0.0130634"/>
                <joint name="joint5" range="-2.8065 2.8065" armature="0.074" frictionloss="0.763"/>
                <geom size="0.05" fromto="0 0 -0.28 0 0 0"/>
                <body name="link6" quat="1 1 0 0">
                  <inertial mass="1.81704" pos="0.0597131 -0.0410295 -0.0101693" quat="0.621301 0.552665 0.510011 0.220081"
                            diaginertia="0.0175039 0.0161123 0.00193529"/>
                  <joint name="joint6" range="0.5445 4.5169" armature="0.074" frictionloss="0.44"/>
                  <geom size="0.045" fromto="0 0 -0.03 0.088 0 0"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial mass="0.627143" pos="0.00452258 0.00862619 -0.0161633" quat="0.727579 0.0978688 -0.24906 0.63168"
                              diaginertia="0.000223836 0.000223642 5.64132e-07"/>
                    <joint name="joint7" range="-3.0159 3.0159" armature="0.074" frictionloss="0.248"/>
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
    <motor class="fr3" name="actuator1" joint="joint1"/>
    <motor class="fr3" name="actuator2" joint="joint2"/>
    <motor class="fr3" name="actuator3" joint="joint3"/>
    <motor class="fr3" name="actuator4" joint="joint4"/>
    <motor class="fr3" name="actuator5" joint="joint5"/>
    <motor class="fr3" name="actuator6" joint="joint6"/>
    <motor class="fr3" name="actuator7" joint="joint7"/>
  </actuator>
  <sensor>
    <force name="wrist_force" site="ft_site"/>
    <torque name="wrist_torque" site="ft_site"/>
  </sensor>
</mujoco>
