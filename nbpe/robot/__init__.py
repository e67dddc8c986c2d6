"""The robot (the built-in arm + SoftHand or a user's MJCF): MJCF assembly, JAX kinematics, sphere
model, IK and the adaptive-synergy model.

One module per concept, every public name re-exported here (``nbpe.robot.<name>``):

- :mod:`nbpe.robot.description`: what nbpe reads of a robot MJCF, found by conventions
  (:class:`RobotDescription`, :func:`describe`): the built-in arm + SoftHand or a user's robot.
- :mod:`nbpe.robot.mjcf`: names, loading and attaching the MJCF, :func:`stiffen_hand`,
  :func:`hand_extras`, :class:`RobotIndex`, :func:`describe_file`.
- :mod:`nbpe.robot.geometry`: :class:`RobotGeometry`, the kinematic tree and sphere model.
- :mod:`nbpe.robot.kinematics`: forward kinematics, contact Jacobians, IK.
- :mod:`nbpe.robot.synergy`: :class:`SynergyParams`, eq. 12, hand postures and compliances,
  the offset norms of eqs. 10-11.
- :mod:`nbpe.robot.sweep_model`: :func:`sweep` (the sphere model along one action) and
  :class:`SweepModel`.

Everything numeric is read from a compiled ``mujoco.MjModel`` once
(:meth:`RobotGeometry.from_mjmodel`, :meth:`SynergyParams.from_mjmodel`), so the analytic models
and the physics use the same numbers. The JAX functions work on one configuration; batch them
with ``jax.vmap``.
"""

from nbpe.robot.description import RobotDescription, RobotDescriptionError, describe
from nbpe.robot.geometry import RobotGeometry
from nbpe.robot.kinematics import (
    chain_poses,
    contact_jacobian,
    contact_points,
    default_arm_posture,
    forward_kinematics,
    ready_posture,
    solve_ik,
    sphere_centers,
    wrist_pose,
)
from nbpe.robot.mjcf import (
    ARM_JOINTS,
    BASE_BODY,
    COMPLIANT_GROUP,
    FINGER_TIPS,
    FT_SITE,
    HAND_JOINTS,
    HANDS,
    MOTOR,
    N_ARM,
    N_HAND,
    POKE_EQ_PREFIX,
    PREFIX,
    RIGID_GROUP,
    RIGID_HAND_FACTOR,
    ROBOT_XML,
    SWEEP_ROOT_BODY,
    TENDON,
    WRIST_BODY,
    WRIST_FORCE,
    WRIST_TORQUE,
    RobotIndex,
    attach,
    describe_file,
    hand_extras,
    load_robot_model,
    robot_index,
    robot_spec,
    stiffen_hand,
)
from nbpe.robot.sweep_model import SweepModel, inflate_sweep, rigid_hand_sweep, sweep
from nbpe.robot.synergy import (
    GRASP,
    POKE,
    SPRING,
    SynergyParams,
    hand_compliance,
    hand_configuration,
    hand_posture,
    slack_hand_configuration,
    synergy_matrices,
    tendon_ctrl,
)
from nbpe.stop_rule import joint_offset_norm, wrench_offset_norm  # eqs. 10-11, defined once

__all__ = [
    "ARM_JOINTS", "BASE_BODY", "COMPLIANT_GROUP", "FINGER_TIPS", "FT_SITE", "GRASP", "HANDS",
    "HAND_JOINTS", "MOTOR", "N_ARM", "N_HAND", "POKE", "POKE_EQ_PREFIX", "PREFIX",
    "RIGID_GROUP", "RIGID_HAND_FACTOR", "ROBOT_XML", "SPRING", "SWEEP_ROOT_BODY", "TENDON",
    "WRIST_BODY", "WRIST_FORCE", "WRIST_TORQUE", "RobotDescription", "RobotDescriptionError",
    "RobotGeometry", "RobotIndex", "SweepModel", "SynergyParams", "attach", "chain_poses",
    "contact_jacobian", "contact_points", "default_arm_posture", "describe", "describe_file",
    "forward_kinematics", "hand_compliance", "hand_configuration",
    "hand_extras", "hand_posture", "inflate_sweep", "joint_offset_norm", "load_robot_model",
    "ready_posture", "rigid_hand_sweep", "robot_index", "robot_spec",
    "slack_hand_configuration", "solve_ik",
    "sphere_centers", "stiffen_hand", "sweep", "synergy_matrices", "tendon_ctrl",
    "wrench_offset_norm", "wrist_pose",
]
