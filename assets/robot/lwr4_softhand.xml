<!--
  nbpe robot: a 7-DoF arm with KUKA LWR 4+ proportions, a 6-axis wrist force/torque sensor and a
  right Pisa/IIT SoftHand with adaptive synergies (Catalano et al., IJRR 33(5) 2014).

  Units: metres, kilograms, radians, N, N*m. Frames: the arm base frame has z up; at q = 0 the arm
  points straight up; the object is expected towards the base's +y.

  ARM (kinematic numbers of the KUKA LWR 4+, as in its DH table: d1 = 0.3105 m rounded,
  d3 = 0.40 m, d5 = 0.39 m, d7 = 0.078 m; joint limits from the LWR 4+ specification):
    base -> shoulder (A2 axis)        0.31 m
    shoulder -> elbow (A2 -> A4)      0.40 m
    elbow -> wrist   (A4 -> A6)       0.39 m
    wrist -> flange  (A6 -> flange)   0.078 m
    limits A1..A7 = +-170, +-120, +-170, +-120, +-170, +-120, +-170 deg
  A1, A3, A5, A7 rotate about the link axis (z); A2, A4, A6 about -x (positive angles lean the
  arm towards +y). Link masses (2.7, 2.7, 2.7, 2.7, 1.7, 1.6, 0.3 kg) and link radii (0.055 to
  0.065 m) are approximate values for the LWR 4+, used only for dynamics. Joints are position
  controlled (stiff `position` actuators; kp in N*m/rad, kv in N*m*s/rad); every robot body has
  gravcomp = 1 (gravity compensation, as the LWR controller does), and the armature models the
  reflected inertia of the harmonic drives.

  WRIST F/T SENSOR: a 0.03 m sensor body (ATI Mini45-like: r ~ 0.03 m, 0.1 kg) on the flange;
  site `ft_site` at its tool-side face (the hand frame origin) carries the MuJoCo `force` and
  `torque` sensors `wrist_force`, `wrist_torque`: the force/torque the sensor exerts on the hand,
  in the site frame.

  HAND (right Pisa/IIT SoftHand, 19 joints, the published layout: thumb 3 joints, index, middle,
  ring and little finger 4 each = abduction + MCP, PIP, DIP flexion). Dimensions are those of an
  adult human hand (the SoftHand is anthropomorphic): palm 0.09 x 0.04 x 0.12 m, phalanx lengths
  index 45/27/22 mm, middle 50/31/24, ring 47/29/23, little 36/22/20, thumb 45/32/28 mm.
  Hand frame (body `hand_base`): z along the fingers, x = palm normal (out of the palm, the side
  the fingers close towards), y towards the thumb.
  - Joint stiffness E (joint `stiffness`, N*m/rad; springref = 0 is the open hand q_open):
      finger abduction 0.8, MCP 0.6, PIP 0.4, DIP 0.25; thumb abduction 1.0, MCP 0.7, IP 0.4.
  - Adaptive synergy: ONE fixed tendon `synergy` with length l = R q. Transmission ratios R
    (tendon coefficients, m/rad, pulley radii) are R_i = k E_i qc_i with k = 0.015 m/(N*m) and the
    closed posture qc (finger MCP 1.2, PIP 1.3, DIP 0.9, abduction 0; thumb abduction 0.9, MCP 0.5,
    IP 0.5 rad), so that pulling the tendon by sigma_scale = k qc^T E qc = 0.121 m closes the hand
    to about qc (the tendon's unloaded equilibrium is q = E^-1 R^T (R E^-1 R^T)^-1 l, eq. 12).
    Abduction joints are not on the tendon (R = 0): they are independent springs.
  - ONE actuator `synergy_motor`: a `position` actuator on the tendon, kp = 50000 N/m (about 90x
    the hand's tendon-space stiffness (R E^-1 R^T)^-1 = 550 N/m, so a held tendon keeps its length
    to about 1 %), kv = 300 N*s/m, forcerange 0..200 N because a tendon can only pull.
    ctrlrange = [slack, closed]: ctrl = -0.05 m is below any reachable tendon length, so the force
    clamps to 0 and the tendon is truly slack (open & slack hand: each finger an independent
    spring, the spring primitive); ctrl = sigma * 0.121 m holds the tendon at synergy value
    sigma in [0, 1] (closing: the adaptive grasp).
  - Poke mode (fist with the index extended, stiff): the single-motor SoftHand cannot make this
    posture, so the model locks all 19 joints to it with joint equality constraints `poke_<joint>`
    (inactive by default; switch them on with MjData.eq_active, tendon slack). Their polycoef[0]
    is the poke posture: index 0; middle/ring/little MCP 1.5, PIP 1.6, DIP 1.0; thumb 1.0/0.7/0.6.
  Masses: palm 0.35 kg, phalanges 0.01 kg each (SoftHand ~0.5 kg).

  GEOMETRY: convex primitives only (boxes, capsules) so MJX can collide them. Geom group 2 =
  rigid links (arm, sensor, palm), group 3 = compliant finger phalanges; the depth camera ignores
  both. contype = 2, conaffinity = 1: robot geoms collide with the table and the object (default
  contype/conaffinity 1) but not with each other.
-->
<mujoco model="lwr4_softhand">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <default>
    <geom contype="2" conaffinity="1" condim="3" friction="0.8 0.02 0.001" rgba="0.8 0.45 0.1 1"/>
    <site group="4"/>
    <default class="arm">
      <joint damping="1.0"/>
      <geom group="2"/>
      <default class="arm_big">
        <joint range="-2.9670597 2.9670597" armature="1.0"/>
      </default>
      <default class="arm_bend">
        <joint axis="-1 0 0" range="-2.0943951 2.0943951" armature="1.0"/>
      </default>
    </default>
    <default class="hand_rigid">
      <geom group="2" rgba="0.15 0.15 0.15 1"/>
    </default>
    <default class="finger">
      <joint damping="0.02" armature="0.002" springref="0"/>
      <default class="finger_abd"/>
      <default class="finger_flex">
        <joint axis="0 1 0"/>
      </default>
      <default class="thumb_flex">
        <joint axis="1 0 0"/>
      </default>
      <default class="phalanx">
        <geom type="capsule" group="3" mass="0.01" rgba="0.2 0.2 0.2 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="lwr_base" childclass="arm" gravcomp="1">
      <geom name="lwr_base" type="box" size="0.08 0.08 0.05" pos="0 0 0.055" mass="4.0"/>
      <body name="lwr_link1" pos="0 0 0.11" gravcomp="1">
        <joint name="lwr_a1" class="arm_big" axis="0 0 1"/>
        <geom name="lwr_link1" type="capsule" fromto="0 0 0.03 0 0 0.2" size="0.065" mass="2.7"/>
        <body name="lwr_link2" pos="0 0 0.2" gravcomp="1">
          <joint name="lwr_a2" class="arm_bend"/>
          <geom name="lwr_link2" type="capsule" fromto="0 0 0 0 0 0.2" size="0.065" mass="2.7"/>
          <body name="lwr_link3" pos="0 0 0.2" gravcomp="1">
            <joint name="lwr_a3" class="arm_big" axis="0 0 1" armature="0.5"/>
            <geom name="lwr_link3" type="capsule" fromto="0 0 0 0 0 0.2" size="0.06" mass="2.7"/>
            <body name="lwr_link4" pos="0 0 0.2" gravcomp="1">
              <joint name="lwr_a4" class="arm_bend" armature="0.5"/>
              <geom name="lwr_link4" type="capsule" fromto="0 0 0 0 0 0.2" size="0.06" mass="2.7"/>
              <body name="lwr_link5" pos="0 0 0.2" gravcomp="1">
                <joint name="lwr_a5" class="arm_big" axis="0 0 1" armature="0.2"/>
                <geom name="lwr_link5" type="capsule" fromto="0 0 0 0 0 0.17" size="0.055" mass="1.7"/>
                <body name="lwr_link6" pos="0 0 0.19" gravcomp="1">
                  <joint name="lwr_a6" class="arm_bend" armature="0.1"/>
                  <geom name="lwr_link6" type="capsule" fromto="0 0 -0.02 0 0 0.03" size="0.055" mass="1.6"/>
                  <body name="lwr_link7" pos="0 0 0.05" gravcomp="1">
                    <joint name="lwr_a7" class="arm_big" axis="0 0 1" armature="0.1"/>
                    <geom name="lwr_link7" type="box" size="0.04 0.04 0.014" pos="0 0 0.014" mass="0.3"/>
                    <body name="ft_sensor" pos="0 0 0.028" gravcomp="1">
                      <geom name="ft_sensor" type="box" size="0.03 0.03 0.015" pos="0 0 0.015" mass="0.1"
                            rgba="0.6 0.6 0.6 1"/>
                      <body name="hand_base" pos="0 0 0.03" childclass="finger" gravcomp="1">
                        <site name="ft_site" pos="0 0 0"/>
                        <geom name="palm" class="hand_rigid" type="box" size="0.02 0.045 0.06" pos="0 0 0.065"
                              mass="0.35"/>
                        <body name="thumb_metacarpal" pos="0.012 0.04 0.03" axisangle="1 0 0 -0.9" gravcomp="1">
                          <joint name="thumb_abd" axis="0 1 0" stiffness="1.0" range="-0.2 1.4"/>
                          <geom name="thumb_metacarpal" class="phalanx" fromto="0 0 0 0 0 0.045" size="0.010"/>
                          <body name="thumb_proximal" pos="0 0 0.045" gravcomp="1">
                            <joint name="thumb_mcp" class="thumb_flex" stiffness="0.7" range="-0.2 1.2"/>
                            <geom name="thumb_proximal" class="phalanx" fromto="0 0 0 0 0 0.032" size="0.0095"/>
                            <body name="thumb_distal" pos="0 0 0.032" gravcomp="1">
                              <joint name="thumb_ip" class="thumb_flex" stiffness="0.4" range="-0.2 1.3"/>
                              <geom name="thumb_distal" class="phalanx" fromto="0 0 0 0 0 0.028" size="0.009"/>
                              <site name="thumb_tip" pos="0 0 0.028" size="0.004"/>
                            </body>
                          </body>
                        </body>
                        <body name="index_proximal" pos="0 0.031 0.125" gravcomp="1">
                          <joint name="index_abd" class="finger_abd" axis="1 0 0" stiffness="0.8" range="-0.35 0.35"/>
                          <joint name="index_mcp" class="finger_flex" stiffness="0.6" range="-0.1 1.7"/>
                          <geom name="index_proximal" class="phalanx" fromto="0 0 0 0 0 0.045" size="0.009"/>
                          <body name="index_middle" pos="0 0 0.045" gravcomp="1">
                            <joint name="index_pip" class="finger_flex" stiffness="0.4" range="-0.05 1.9"/>
                            <geom name="index_middle" class="phalanx" fromto="0 0 0 0 0 0.027" size="0.009"/>
                            <body name="index_distal" pos="0 0 0.027" gravcomp="1">
                              <joint name="index_dip" class="finger_flex" stiffness="0.25" range="-0.05 1.4"/>
                              <geom name="index_distal" class="phalanx" fromto="0 0 0 0 0 0.022" size="0.009"/>
                              <site name="index_tip" pos="0 0 0.022" size="0.004"/>
                            </body>
                          </body>
                        </body>
                        <body name="middle_proximal" pos="0 0.01 0.128" gravcomp="1">
                          <joint name="middle_abd" class="finger_abd" axis="1 0 0" stiffness="0.8" range="-0.35 0.35"/>
                          <joint name="middle_mcp" class="finger_flex" stiffness="0.6" range="-0.1 1.7"/>
                          <geom name="middle_proximal" class="phalanx" fromto="0 0 0 0 0 0.05" size="0.009"/>
                          <body name="middle_middle" pos="0 0 0.05" gravcomp="1">
                            <joint name="middle_pip" class="finger_flex" stiffness="0.4" range="-0.05 1.9"/>
                            <geom name="middle_middle" class="phalanx" fromto="0 0 0 0 0 0.031" size="0.009"/>
                            <body name="middle_distal" pos="0 0 0.031" gravcomp="1">
                              <joint name="middle_dip" class="finger_flex" stiffness="0.25" range="-0.05 1.4"/>
                              <geom name="middle_distal" class="phalanx" fromto="0 0 0 0 0 0.024" size="0.009"/>
                              <site name="middle_tip" pos="0 0 0.024" size="0.004"/>
                            </body>
                          </body>
                        </body>
                        <body name="ring_proximal" pos="0 -0.011 0.125" gravcomp="1">
                          <joint name="ring_abd" class="finger_abd" axis="1 0 0" stiffness="0.8" range="-0.35 0.35"/>
                          <joint name="ring_mcp" class="finger_flex" stiffness="0.6" range="-0.1 1.7"/>
                          <geom name="ring_proximal" class="phalanx" fromto="0 0 0 0 0 0.047" size="0.0085"/>
                          <body name="ring_middle" pos="0 0 0.047" gravcomp="1">
                            <joint name="ring_pip" class="finger_flex" stiffness="0.4" range="-0.05 1.9"/>
                            <geom name="ring_middle" class="phalanx" fromto="0 0 0 0 0 0.029" size="0.0085"/>
                            <body name="ring_distal" pos="0 0 0.029" gravcomp="1">
                              <joint name="ring_dip" class="finger_flex" stiffness="0.25" range="-0.05 1.4"/>
                              <geom name="ring_distal" class="phalanx" fromto="0 0 0 0 0 0.023" size="0.0085"/>
                              <site name="ring_tip" pos="0 0 0.023" size="0.004"/>
                            </body>
                          </body>
                        </body>
                        <body name="little_proximal" pos="0 -0.031 0.118" gravcomp="1">
                          <joint name="little_abd" class="finger_abd" axis="1 0 0" stiffness="0.8" range="-0.35 0.35"/>
                          <joint name="little_mcp" class="finger_flex" stiffness="0.6" range="-0.1 1.7"/>
                          <geom name="little_proximal" class="phalanx" fromto="0 0 0 0 0 0.036" size="0.008"/>
                          <body name="little_middle" pos="0 0 0.036" gravcomp="1">
                            <joint name="little_pip" class="finger_flex" stiffness="0.4" range="-0.05 1.9"/>
                            <geom name="little_middle" class="phalanx" fromto="0 0 0 0 0 0.022" size="0.008"/>
                            <body name="little_distal" pos="0 0 0.022" gravcomp="1">
                              <joint name="little_dip" class="finger_flex" stiffness="0.25" range="-0.05 1.4"/>
                              <geom name="little_distal" class="phalanx" fromto="0 0 0 0 0 0.02" size="0.008"/>
                              <site name="little_tip" pos="0 0 0.02" size="0.004"/>
                            </body>
                          </body>
                        </body>
                      </body>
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

  <tendon>
    <fixed name="synergy">
      <joint joint="thumb_abd" coef="0.0135"/>
      <joint joint="thumb_mcp" coef="0.00525"/>
      <joint joint="thumb_ip" coef="0.003"/>
      <joint joint="index_mcp" coef="0.0108"/>
      <joint joint="index_pip" coef="0.0078"/>
      <joint joint="index_dip" coef="0.0034"/>
      <joint joint="middle_mcp" coef="0.0108"/>
      <joint joint="middle_pip" coef="0.0078"/>
      <joint joint="middle_dip" coef="0.0034"/>
      <joint joint="ring_mcp" coef="0.0108"/>
      <joint joint="ring_pip" coef="0.0078"/>
      <joint joint="ring_dip" coef="0.0034"/>
      <joint joint="little_mcp" coef="0.0108"/>
      <joint joint="little_pip" coef="0.0078"/>
      <joint joint="little_dip" coef="0.0034"/>
    </fixed>
  </tendon>
  <actuator>
    <position name="lwr_a1" joint="lwr_a1" kp="2000" kv="100" ctrlrange="-2.9670597 2.9670597"/>
    <position name="lwr_a2" joint="lwr_a2" kp="2000" kv="100" ctrlrange="-2.0943951 2.0943951"/>
    <position name="lwr_a3" joint="lwr_a3" kp="1000" kv="50" ctrlrange="-2.9670597 2.9670597"/>
    <position name="lwr_a4" joint="lwr_a4" kp="1000" kv="50" ctrlrange="-2.0943951 2.0943951"/>
    <position name="lwr_a5" joint="lwr_a5" kp="500" kv="20" ctrlrange="-2.9670597 2.9670597"/>
    <position name="lwr_a6" joint="lwr_a6" kp="300" kv="10" ctrlrange="-2.0943951 2.0943951"/>
    <position name="lwr_a7" joint="lwr_a7" kp="300" kv="10" ctrlrange="-2.9670597 2.9670597"/>
    <position name="synergy_motor" tendon="synergy" kp="50000" kv="300" ctrlrange="-0.05 0.121"
              forcerange="0 200"/>
  </actuator>

  <sensor>
    <force name="wrist_force" site="ft_site"/>
    <torque name="wrist_torque" site="ft_site"/>
  </sensor>

  <equality>
    <joint name="poke_thumb_abd" joint1="thumb_abd" polycoef="1.0 0 0 0 0" active="false"/>
    <joint name="poke_thumb_mcp" joint1="thumb_mcp" polycoef="0.7 0 0 0 0" active="false"/>
    <joint name="poke_thumb_ip" joint1="thumb_ip" polycoef="0.6 0 0 0 0" active="false"/>
    <joint name="poke_index_abd" joint1="index_abd" polycoef="0.0 0 0 0 0" active="false"/>
    <joint name="poke_index_mcp" joint1="index_mcp" polycoef="0.0 0 0 0 0" active="false"/>
    <joint name="poke_index_pip" joint1="index_pip" polycoef="0.0 0 0 0 0" active="false"/>
    <joint name="poke_index_dip" joint1="index_dip" polycoef="0.0 0 0 0 0" active="false"/>
    <joint name="poke_middle_abd" joint1="middle_abd" polycoef="0.0 0 0 0 0" active="false"/>
    <joint name="poke_middle_mcp" joint1="middle_mcp" polycoef="1.5 0 0 0 0" active="false"/>
    <joint name="poke_middle_pip" joint1="middle_pip" polycoef="1.6 0 0 0 0" active="false"/>
    <joint name="poke_middle_dip" joint1="middle_dip" polycoef="1.0 0 0 0 0" active="false"/>
    <joint name="poke_ring_abd" joint1="ring_abd" polycoef="0.0 0 0 0 0" active="false"/>
    <joint name="poke_ring_mcp" joint1="ring_mcp" polycoef="1.5 0 0 0 0" active="false"/>
    <joint name="poke_ring_pip" joint1="ring_pip" polycoef="1.6 0 0 0 0" active="false"/>
    <joint name="poke_ring_dip" joint1="ring_dip" polycoef="1.0 0 0 0 0" active="false"/>
    <joint name="poke_little_abd" joint1="little_abd" polycoef="0.0 0 0 0 0" active="false"/>
    <joint name="poke_little_mcp" joint1="little_mcp" polycoef="1.5 0 0 0 0" active="false"/>
    <joint name="poke_little_pip" joint1="little_pip" polycoef="1.6 0 0 0 0" active="false"/>
    <joint name="poke_little_dip" joint1="little_dip" polycoef="1.0 0 0 0 0" active="false"/>
  </equality>
</mujoco>
