<!--
  nbpe test robot: a 6-DoF arm with an anthropomorphic layout and a spherical wrist, a 6-axis
  wrist force/torque sensor and a two-finger underactuated (tendon-driven, compliant) gripper.
  Not a model of a product: plausible numbers of the right order, to show that nbpe plans and
  executes for a robot other than the built-in one (nbpe.robot.description lists what it reads).

  Units: metres, kilograms, radians, N, N*m. The arm base frame has z up; at q = 0 the arm points
  straight up; the object is expected towards the base's +y.

  ARM (6 joints, chain order): a1 base yaw (z), a2 shoulder (-x), a3 elbow (-x), a4 forearm roll
  (z), a5 wrist pitch (-x), a6 flange roll (z); a4, a5, a6 intersect at the wrist centre.
    base -> shoulder (a2)   0.12 m
    shoulder -> elbow       0.45 m
    elbow -> wrist centre   0.40 m   (a4 sits 0.20 m along the forearm)
    wrist centre -> flange  0.09 m
    limits: yaw/roll joints +-170 deg, shoulder and wrist pitch +-120 deg, elbow +-150 deg.
  Position actuators (kp N*m/rad, kv N*m*s/rad), gravity compensation on every body, armature
  for the reflected gear inertia, as in the built-in arm.

  WRIST F/T SENSOR: body `ft_sensor` (0.028 m, 0.1 kg) on the flange; site `ft_site` on the hand
  base carries the `force` sensor `wrist_force` and the `torque` sensor `wrist_torque`.

  GRIPPER (4 joints): two opposed fingers, A at +x and B at -x of the palm (0.09 m wide), each a
  proximal (45 mm) and a distal (35 mm) phalanx on hinges about y that close towards the other
  finger. Hand frame (body `hand_base`): z along the fingers, x from finger B to finger A.
  - Joint stiffness E (N*m/rad): proximal 0.5, distal 0.3; springref is the open posture
    (proximal -0.2 rad: the fingers splay out, an 84 mm opening between the fingertips).
  - ONE fixed tendon `synergy` (l = R q) with R_i = k E_i qc_i, k = 0.015 m/(N*m), closing
    displacement qc = 0.6 (proximal), 0.5 (distal) rad (the fingertips meet when the gripper
    closes on nothing); sigma_scale = k qc^T E qc = 0.00765 m. The open tendon length is
    R q_open = -0.0018 m, so ctrlrange = [-0.05 (slack), 0.00585 (closed)].
  - ONE position actuator `synergy_motor` on the tendon: kp = 2.5e5 N/m (about 30x the
    tendon-space stiffness (R E^-1 R^T)^-1 = 8.7e3 N/m), kv = 1500 N*s/m, forcerange 0..200 N
    (a tendon only pulls).
  - Poke posture (the closed beak, fingertips together, tip first): joint equalities
    `poke_<joint>`, proximal 0.3, distal 0.3 rad, inactive by default.
  - Primitives (nbpe_lead): spring leads with the back of finger B (-x; a contact pushes it
    closed against its spring), grasp and poke lead with the fingertips (+z).

  GEOMETRY: boxes and capsules; group 2 = rigid links (arm, sensor, palm), group 3 = compliant
  phalanges. contype = 2, conaffinity = 1: the robot touches the table and objects, not itself.
-->
<mujoco model="arm6_gripper2">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <custom>
    <numeric name="nbpe_ready_arm" data="0 0.6 1.2 0 0.9 0"/>
    <numeric name="nbpe_lead" data="-1 0 0  0 0 1  0 0 1"/>
  </custom>

  <default>
    <geom contype="2" conaffinity="1" condim="3" friction="0.8 0.02 0.001" rgba="0.3 0.5 0.8 1"/>
    <site group="4"/>
    <default class="arm">
      <joint damping="1.0"/>
      <geom group="2"/>
      <default class="roll">
        <joint axis="0 0 1" range="-2.9670597 2.9670597" armature="0.5"/>
      </default>
      <default class="bend">
        <joint axis="-1 0 0" range="-2.0943951 2.0943951" armature="1.0"/>
      </default>
    </default>
    <default class="hand_rigid">
      <geom group="2" rgba="0.15 0.15 0.15 1"/>
    </default>
    <default class="finger">
      <joint damping="0.02" armature="0.002"/>
      <default class="phalanx">
        <geom type="capsule" group="3" mass="0.015" rgba="0.2 0.2 0.2 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="arm6_base" childclass="arm" gravcomp="1">
      <geom name="arm6_base" type="box" size="0.07 0.07 0.05" pos="0 0 0.05" mass="4.0"/>
      <body name="arm6_link1" pos="0 0 0.1" gravcomp="1">
        <joint name="arm6_a1" class="roll" armature="1.0"/>
        <geom name="arm6_link1" type="capsule" fromto="0 0 0 0 0 0.02" size="0.06" mass="2.5"/>
        <body name="arm6_link2" pos="0 0 0.02" gravcomp="1">
          <joint name="arm6_a2" class="bend"/>
          <geom name="arm6_link2" type="capsule" fromto="0 0 0.06 0 0 0.39" size="0.055" mass="3.5"/>
          <body name="arm6_link3" pos="0 0 0.45" gravcomp="1">
            <joint name="arm6_a3" class="bend" range="-2.6179939 2.6179939" armature="0.5"/>
            <geom name="arm6_link3" type="capsule" fromto="0 0 0.05 0 0 0.19" size="0.045" mass="1.8"/>
            <body name="arm6_link4" pos="0 0 0.2" gravcomp="1">
              <joint name="arm6_a4" class="roll" armature="0.2"/>
              <geom name="arm6_link4" type="capsule" fromto="0 0 0.01 0 0 0.15" size="0.04" mass="1.2"/>
              <body name="arm6_link5" pos="0 0 0.2" gravcomp="1">
                <joint name="arm6_a5" class="bend" armature="0.1"/>
                <geom name="arm6_link5" type="capsule" fromto="0 0 0 0 0 0.05" size="0.04" mass="0.8"/>
                <body name="arm6_link6" pos="0 0 0.07" gravcomp="1">
                  <joint name="arm6_a6" class="roll" armature="0.1"/>
                  <geom name="arm6_link6" type="box" size="0.035 0.035 0.01" pos="0 0 0.01" mass="0.3"/>
                  <body name="ft_sensor" pos="0 0 0.02" gravcomp="1">
                    <geom name="ft_sensor" class="hand_rigid" type="box" size="0.03 0.03 0.014"
                          pos="0 0 0.014" mass="0.1"/>
                    <body name="hand_base" pos="0 0 0.028" childclass="finger" gravcomp="1">
                      <site name="ft_site" pos="0 0 0"/>
                      <geom name="palm" class="hand_rigid" type="box" size="0.045 0.025 0.025"
                            pos="0 0 0.025" mass="0.3"/>
                      <body name="finger_a_proximal" pos="0.035 0 0.05" gravcomp="1">
                        <joint name="finger_a_proximal" axis="0 -1 0" stiffness="0.5"
                               springref="-0.2" range="-0.5 1.4"/>
                        <geom name="finger_a_proximal" class="phalanx" fromto="0 0 0 0 0 0.045" size="0.009"/>
                        <body name="finger_a_distal" pos="0 0 0.045" gravcomp="1">
                          <joint name="finger_a_distal" axis="0 -1 0" stiffness="0.3"
                                 springref="0" range="-0.1 1.3"/>
                          <geom name="finger_a_distal" class="phalanx" fromto="0 0 0 0 0 0.035" size="0.008"/>
                          <site name="finger_a_tip" pos="0 0 0.035" size="0.004"/>
                        </body>
                      </body>
                      <body name="finger_b_proximal" pos="-0.035 0 0.05" gravcomp="1">
                        <joint name="finger_b_proximal" axis="0 1 0" stiffness="0.5"
                               springref="-0.2" range="-0.5 1.4"/>
                        <geom name="finger_b_proximal" class="phalanx" fromto="0 0 0 0 0 0.045" size="0.009"/>
                        <body name="finger_b_distal" pos="0 0 0.045" gravcomp="1">
                          <joint name="finger_b_distal" axis="0 1 0" stiffness="0.3"
                                 springref="0" range="-0.1 1.3"/>
                          <geom name="finger_b_distal" class="phalanx" fromto="0 0 0 0 0 0.035" size="0.008"/>
                          <site name="finger_b_tip" pos="0 0 0.035" size="0.004"/>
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
      <joint joint="finger_a_proximal" coef="0.0045"/>
      <joint joint="finger_a_distal" coef="0.00225"/>
      <joint joint="finger_b_proximal" coef="0.0045"/>
      <joint joint="finger_b_distal" coef="0.00225"/>
    </fixed>
  </tendon>

  <actuator>
    <position name="arm6_a1" joint="arm6_a1" kp="2000" kv="100" ctrlrange="-2.9670597 2.9670597"/>
    <position name="arm6_a2" joint="arm6_a2" kp="2000" kv="100" ctrlrange="-2.0943951 2.0943951"/>
    <position name="arm6_a3" joint="arm6_a3" kp="1000" kv="50" ctrlrange="-2.6179939 2.6179939"/>
    <position name="arm6_a4" joint="arm6_a4" kp="500" kv="20" ctrlrange="-2.9670597 2.9670597"/>
    <position name="arm6_a5" joint="arm6_a5" kp="300" kv="10" ctrlrange="-2.0943951 2.0943951"/>
    <position name="arm6_a6" joint="arm6_a6" kp="300" kv="10" ctrlrange="-2.9670597 2.9670597"/>
    <position name="synergy_motor" tendon="synergy" kp="250000" kv="1500" ctrlrange="-0.05 0.00585"
              forcerange="0 200"/>
  </actuator>

  <sensor>
    <force name="wrist_force" site="ft_site"/>
    <torque name="wrist_torque" site="ft_site"/>
  </sensor>

  <equality>
    <joint name="poke_finger_a_proximal" joint1="finger_a_proximal" polycoef="0.3 0 0 0 0" active="false"/>
    <joint name="poke_finger_a_distal" joint1="finger_a_distal" polycoef="0.3 0 0 0 0" active="false"/>
    <joint name="poke_finger_b_proximal" joint1="finger_b_proximal" polycoef="0.3 0 0 0 0" active="false"/>
    <joint name="poke_finger_b_distal" joint1="finger_b_distal" polycoef="0.3 0 0 0 0" active="false"/>
  </equality>
</mujoco>
