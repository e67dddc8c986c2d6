"""What a robot MJCF must hold for nbpe, and a check of a user's file against it.

nbpe plans with a sphere model of the hand (eq. 13), the synergy model of the hand's joints
(eq. 12) and the stop rule on a wrist force/torque sensor (eqs. 10-11), and executes with
position-controlled arm joints. It reads all of them from the robot's MJCF by name
(:mod:`nbpe.robot.mjcf`); :func:`robot_file_problems` lists, for a user's MJCF, every element
that is missing or of the wrong kind. Names are as in the file (nbpe prefixes them with
``robot/`` when it attaches the robot to a scene).

Requirements (the built-in ``assets/robot/lwr4_softhand.xml`` meets them):

- arm: the 7 hinge joints ``lwr_a1 .. lwr_a7`` with position actuators of the same names, the
  base body ``lwr_base`` and the wrist (hand base) body ``hand_base``;
- wrist F/T: a body ``ft_sensor`` between arm and hand with a site ``ft_site``, and a force
  sensor ``wrist_force`` and a torque sensor ``wrist_torque`` on that site;
- hand: the 19 joints of :data:`nbpe.robot.HAND_JOINTS` with positive stiffness (``E`` of
  eq. 12) and a spring reference (the open posture), a fixed tendon ``synergy`` over hand
  joints only (``R``), an actuator ``synergy_motor`` driving it, an equality constraint
  ``poke_<joint>`` per hand joint (the poke posture) and the fingertip sites of
  :data:`nbpe.robot.mjcf.FINGER_TIPS`. A rigid gripper is the same description with stiff
  joints (``nbpe.robot.stiffen_hand`` makes the SoftHand one);
- sphere model: collision geoms in group 2 (rigid links: F/T sensor, palm) and group 3
  (compliant phalanges) in the subtree of ``ft_sensor``; spheres are fitted to them
  (``nbpe.robot.RobotGeometry.from_mjmodel``).

The arm's inverse kinematics and the primitives' hand postures are the built-in arm's and
SoftHand's; planning for another robot file is not implemented (``nbpe estimate --robot``
checks a file and says so).
"""

from __future__ import annotations

import pathlib

import mujoco
import numpy as np

from nbpe.limits import InputError
from nbpe.robot import mjcf


class RobotFileError(InputError):
    """A robot MJCF nbpe cannot use; the message lists what is missing."""


def robot_file_problems(path: str | pathlib.Path) -> list[str]:
    """Every requirement (module docstring) that the MJCF at ``path`` misses, as short
    phrases; empty when the file has all of them. ``RobotFileError`` when it does not
    compile."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise RobotFileError(f"robot MJCF {str(path)!r}: file not found")
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except Exception as exc:  # noqa: BLE001 - MuJoCo's compile errors are plain exceptions
        raise RobotFileError(f"robot MJCF {str(path)!r}: does not compile "
                             f"({' '.join(str(exc).split())})") from exc
    obj = mujoco.mjtObj
    problems: list[str] = []

    def find(kind: mujoco.mjtObj, name: str, what: str) -> int:
        i = mujoco.mj_name2id(model, kind, name)
        if i < 0:
            problems.append(f"no {what} {name!r}")
        return i

    for name in mjcf.ARM_JOINTS:
        j = find(obj.mjOBJ_JOINT, name, "arm joint")
        if j >= 0 and model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            problems.append(f"arm joint {name!r} is not a hinge")
        find(obj.mjOBJ_ACTUATOR, name, "arm actuator")
    for name in (mjcf.BASE_BODY, mjcf.WRIST_BODY):
        find(obj.mjOBJ_BODY, name, "body")
    root = find(obj.mjOBJ_BODY, mjcf.SWEEP_ROOT_BODY, "F/T sensor body")
    site = find(obj.mjOBJ_SITE, mjcf.FT_SITE, "F/T site")
    for name, kind in ((mjcf.WRIST_FORCE, mujoco.mjtSensor.mjSENS_FORCE),
                       (mjcf.WRIST_TORQUE, mujoco.mjtSensor.mjSENS_TORQUE)):
        s = find(obj.mjOBJ_SENSOR, name, "wrist sensor")
        if s >= 0 and (model.sensor_type[s] != kind or model.sensor_objid[s] != site):
            problems.append(f"sensor {name!r} must be a {kind.name[7:].lower()} sensor on "
                            f"site {mjcf.FT_SITE!r}")
    hand = []
    for name in mjcf.HAND_JOINTS:
        j = find(obj.mjOBJ_JOINT, name, "hand joint")
        if j >= 0:
            hand.append(j)
            if not model.jnt_stiffness[j] > 0:
                problems.append(f"hand joint {name!r} needs a positive stiffness")
        find(obj.mjOBJ_EQUALITY, mjcf.POKE_EQ_PREFIX + name, "poke equality")
    tendon = find(obj.mjOBJ_TENDON, mjcf.TENDON, "synergy tendon")
    if tendon >= 0:
        adr, num = model.tendon_adr[tendon], model.tendon_num[tendon]
        types = model.wrap_type[adr:adr + num]
        joints = model.wrap_objid[adr:adr + num]
        if np.any(types != mujoco.mjtWrap.mjWRAP_JOINT):
            problems.append(f"tendon {mjcf.TENDON!r} must be a fixed (joint) tendon")
        elif not set(joints.tolist()) <= set(hand):
            problems.append(f"tendon {mjcf.TENDON!r} couples joints outside the hand")
    motor = find(obj.mjOBJ_ACTUATOR, mjcf.MOTOR, "synergy actuator")
    if motor >= 0 and tendon >= 0 and (model.actuator_trntype[motor]
                                       != mujoco.mjtTrn.mjTRN_TENDON
                                       or model.actuator_trnid[motor, 0] != tendon):
        problems.append(f"actuator {mjcf.MOTOR!r} must drive tendon {mjcf.TENDON!r}")
    for name in mjcf.FINGER_TIPS:
        find(obj.mjOBJ_SITE, name, "fingertip site")
    if root >= 0:
        sub = _subtree(model, root)
        in_sub = np.isin(model.geom_bodyid, sub)
        for group, what in ((mjcf.RIGID_GROUP, "rigid (F/T sensor, palm)"),
                            (mjcf.COMPLIANT_GROUP, "compliant (phalanx)")):
            if not np.any(in_sub & (model.geom_group == group)):
                problems.append(f"no {what} collision geom in group {group} under "
                                f"{mjcf.SWEEP_ROOT_BODY!r}")
    return problems


def _subtree(model: mujoco.MjModel, root: int) -> np.ndarray:
    """Body ids of ``root`` and its descendants."""
    ids = [root]
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in ids:
            ids.append(b)
    return np.asarray(ids)


def check_robot_file(path: str | pathlib.Path) -> pathlib.Path:
    """Accept the built-in robot MJCF; for any other file raise ``RobotFileError`` that lists
    what it misses, or, when it misses nothing, says that planning for another robot file is
    not implemented yet. Returns the resolved path."""
    path = pathlib.Path(path).expanduser().resolve()
    problems = robot_file_problems(path)
    where = f"robot MJCF {str(path)!r}"
    if problems:
        shown = "; ".join(problems[:8]) + (f"; and {len(problems) - 8} more"
                                           if len(problems) > 8 else "")
        raise RobotFileError(f"{where}: {shown} (what a robot file needs: nbpe.robot_file)")
    if path != mjcf.ROBOT_XML.resolve():
        raise RobotFileError(f"{where}: has every element nbpe reads, but planning for a robot "
                             "file other than the built-in one is not implemented yet (its IK "
                             "and hand postures are the built-in arm's); leave --robot out")
    return path
