<!--
  nbpe test robot: the 6-DoF arm of arm6_gripper2.xml (same links, joints, actuators and wrist
  F/T sensor; see that file's header) with a RIGID two-finger gripper whose fingers are
  position-controlled: no synergy tendon, one `position` actuator per finger joint, the open
  and closed postures given by the numerics `nbpe_hand_open` / `nbpe_hand_closed`
  (nbpe.robot.description, hand kind "position"). Not a model of a product.

  GRIPPER (2 joints): finger A at +x and finger B at -x of the palm (0.08 m wide), each one
  70 mm link (capsule, radius 10 mm, 0.03 kg) on a hinge about y closing towards the other.
  Open -0.25 rad (splayed: about 90 mm between the fingertips), closed 0.35 rad (fingertips
  together). Finger servos: kp = 20 N*m/rad, kv = 0.4 N*m*s/rad, armature 0.005 kg m^2 (a
  3 N fingertip load deflects a finger by about 0.01 rad: rigid next to the arm's servos),
  forcerange +-5 N*m. The hand is rigid, so it offers grasp (fingertips first, closing over
  the last part of the path) and poke (the closed gripper, tip first), no spring.

  GEOMETRY: group 2 = rigid links (arm, sensor, palm); the fingers' capsules are in group 3 as
  nbpe's sphere model expects finger links there (a position gripper's links count as rigid).
-->
<mujoco model="arm6_rigid_gripper">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <custom>
    <numeric name="nbpe_ready_arm" data="0 0.6 1.2 0 0.9 0"/>
    <numeric name="nbpe_lead" data="-1 0 0  0 0 1  0 0 1"/>
    <numeric name="nbpe_hand_open" data="-0.25 -0.25"/>
    <numeric name="nbpe_hand_closed" data="0.35 0.35"/>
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
      <joint damping="0.05" armature="0.005"/>
      <default class="phalanx">
        <geom type="capsule" group="3" mass="0.03" rgba="0.2 0.2 0.2 1"/>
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
                      <geom name="palm" class="hand_rigid" type="box" size="0.04 0.025 0.025"
                            pos="0 0 0.025" mass="0.3"/>
                      <body name="finger_a" pos="0.03 0 0.05" gravcomp="1">
                        <joint name="finger_a" axis="0 -1 0" range="-0.4 0.6"/>
                        <geom name="finger_a" class="phalanx" fromto="0 0 0 0 0 0.07" size="0.01"/>
                        <site name="finger_a_tip" pos="0 0 0.07" size="0.004"/>
                      </body>
                      <body name="finger_b" pos="-0.03 0 0.05" gravcomp="1">
                        <joint name="finger_b" axis="0 1 0" range="-0.4 0.6"/>
                        <geom name="finger_b" class="phalanx" fromto="0 0 0 0 0 0.07" size="0.01"/>
                        <site name="finger_b_tip" pos="0 0 0.07" size="0.004"/>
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

  <actuator>
    <position name="arm6_a1" joint="arm6_a1" kp="2000" kv="100" ctrlrange="-2.9670597 2.9670597"/>
    <position name="arm6_a2" joint="arm6_a2" kp="2000" kv="100" ctrlrange="-2.0943951 2.0943951"/>
    <position name="arm6_a3" joint="arm6_a3" kp="1000" kv="50" ctrlrange="-2.6179939 2.6179939"/>
    <position name="arm6_a4" joint="arm6_a4" kp="500" kv="20" ctrlrange="-2.9670597 2.9670597"/>
    <position name="arm6_a5" joint="arm6_a5" kp="300" kv="10" ctrlrange="-2.0943951 2.0943951"/>
    <position name="arm6_a6" joint="arm6_a6" kp="300" kv="10" ctrlrange="-2.9670597 2.9670597"/>
    <position name="finger_a" joint="finger_a" kp="20" kv="0.4" ctrlrange="-0.4 0.6"
              forcerange="-5 5"/>
    <position name="finger_b" joint="finger_b" kp="20" kv="0.4" ctrlrange="-0.4 0.6"
              forcerange="-5 5"/>
  </actuator>

  <sensor>
    <force name="wrist_force" site="ft_site"/>
    <torque name="wrist_torque" site="ft_site"/>
  </sensor>

</mujoco>
