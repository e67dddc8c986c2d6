"""What a robot MJCF must hold for nbpe, and a check of a user's file against it.

nbpe plans with a sphere model of the hand (eq. 13), the synergy model of the hand's joints
(eq. 12) and the stop rule on a wrist force/torque sensor (eqs. 10-11), and executes with
position-controlled arm joints. It finds all of them in the robot's MJCF by the conventions of
:mod:`nbpe.robot.description` (summarised below); :func:`robot_file_problems` lists, for a
user's MJCF, every part that is missing or of the wrong kind, and :func:`check_robot_file`
accepts a file that has them all. The built-in ``assets/robot/lwr4_softhand.xml`` (7-DoF arm +
19-joint SoftHand), ``assets/robots/arm6_gripper2.xml`` (6-DoF arm + two-finger tendon-driven
compliant gripper) and ``assets/robots/arm6_rigid_gripper.xml`` (the same arm + a rigid
two-finger gripper with position-controlled fingers) meet them. Names are as in the file (nbpe
prefixes them with ``robot/`` when it attaches the robot to a scene).

Requirements:

- arm: one top-level body (the base); the hinge joints on the chain from it to the wrist body
  ``hand_base`` are the arm joints, base first (6 or 7, any number >= 1), one per body, each
  with limits and a ``position`` actuator;
- hand: every joint below the wrist is a hand joint, a hinge with limits, driven one of two
  ways. A synergy hand (the SoftHand, a tendon-driven gripper): positive ``stiffness`` (``E``
  of eq. 12) and a ``springref`` (the open posture) per joint, a fixed tendon ``synergy`` over
  hand joints only (``R``) and a position actuator ``synergy_motor`` on it with
  ``ctrlrange = [slack, closed]`` tendon lengths (``EpisodeConfig.hand = "rigid"`` stiffens
  it, ``nbpe.robot.stiffen_hand``); optional joint equalities ``poke_<joint>`` per hand joint
  (``polycoef[0]`` the locked poke posture; without them: spring and grasp only). A rigid
  gripper: no ``synergy`` tendon, a position actuator on every hand joint and the numerics
  ``nbpe_hand_closed`` (and ``nbpe_hand_open``, default ``qpos0``), one value per hand joint;
  it offers grasp and poke (the closed gripper), no spring, and counts as rigid everywhere;
  the MJX rollouts (``nbpe.execute.make_mjx_rollout``) do not support it;
- wrist F/T: a site ``ft_site`` with a force sensor ``wrist_force`` and a torque sensor
  ``wrist_torque`` on it, and the F/T sensor body ``ft_sensor`` (the wrist or an ancestor);
- sphere model: collision geoms (sphere, capsule, box) in group 2 (rigid links: F/T sensor,
  palm) and capsules in group 3 (phalanges, finger links) under ``ft_sensor``;
- optional ``<custom>`` entries: texts ``nbpe_<role>`` rename a part (``wrist_body``,
  ``sensor_body``, ``ft_site``, ``force_sensor``, ``torque_sensor``, ``tendon``, ``motor``,
  ``poke_prefix``); numerics ``nbpe_ready_arm`` (the IK's seed posture, one value per arm joint,
  rad) and ``nbpe_lead`` (the hand-frame directions that lead spring, grasp and poke; default the
  SoftHand's ``-x``, ``+x``, ``+z``); text ``nbpe_primitives`` (the primitives offered).
"""

from __future__ import annotations

import pathlib
from typing import Any

from nbpe.limits import InputError
from nbpe.robot import description, mjcf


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
        model = mjcf._bare_robot_spec((0, 0, 0, 1, 0, 0, 0), path).compile()
    except Exception as exc:  # noqa: BLE001 - MuJoCo's compile errors are plain exceptions
        raise RobotFileError(f"robot MJCF {str(path)!r}: does not compile "
                             f"({' '.join(str(exc).split())})") from exc
    return description.discover(model)[1]


def robot_overrides(path: str | pathlib.Path) -> dict[str, Any]:
    """The ``nbpe.EpisodeConfig`` fields for the robot MJCF at ``path`` after
    :func:`check_robot_file`: ``robot`` (the resolved path) and ``primitives`` (those it
    offers); empty for the built-in robot's own file (the default configuration)."""
    resolved = check_robot_file(path)
    if resolved == mjcf.ROBOT_XML.resolve():
        return {}
    return {"robot": str(resolved), "primitives": mjcf.describe_file(resolved).primitives}


def check_robot_file(path: str | pathlib.Path) -> pathlib.Path:
    """Accept a robot MJCF that has every part nbpe reads; otherwise raise ``RobotFileError``
    listing what it misses. Returns the resolved path."""
    path = pathlib.Path(path).expanduser().resolve()
    problems = robot_file_problems(path)
    if problems:
        shown = "; ".join(problems[:8]) + (f"; and {len(problems) - 8} more"
                                           if len(problems) > 8 else "")
        raise RobotFileError(f"robot MJCF {str(path)!r}: {shown} (what a robot file needs: "
                             "nbpe.robot_file)")
    return path
