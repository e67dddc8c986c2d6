"""Robot MJCF: names, loading the robot file, attaching it to a scene, the rigid-hand variant
(:func:`stiffen_hand`) and the element indices of a compiled model (:class:`RobotIndex`).

The built-in robot is ``assets/robot/lwr4_softhand.xml`` (a 7-DoF arm with KUKA LWR 4+
proportions, a wrist force/torque sensor and a 19-joint right Pisa/IIT SoftHand; the file's
header documents every number); the constants below are its names. Any other MJCF that follows
the conventions of :mod:`nbpe.robot.description` can stand in for it (``robot_xml=``); its
parts are then found in the compiled model (:func:`~nbpe.robot.description.describe`). In a
compiled model every robot name carries :data:`PREFIX`.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Callable
from functools import partial

import mujoco
import numpy as np

from nbpe.robot.description import RobotDescription, describe

ROBOT_XML = (pathlib.Path(__file__).resolve().parents[2] / "assets" / "robot"
             / "lwr4_softhand.xml")
PREFIX = "robot/"
"""Name prefix of every robot element in a compiled model (scene or robot alone)."""

ARM_JOINTS = tuple(f"lwr_a{i}" for i in range(1, 8))
HAND_JOINTS = ("thumb_abd", "thumb_mcp", "thumb_ip") + tuple(
    f"{finger}_{joint}"
    for finger in ("index", "middle", "ring", "little")
    for joint in ("abd", "mcp", "pip", "dip")
)
FINGER_TIPS = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip")
"""Sites at the distal phalanx tips (for applying test loads)."""

BASE_BODY = "lwr_base"
WRIST_BODY = "hand_base"
SWEEP_ROOT_BODY = "ft_sensor"
"""The sphere model covers the F/T sensor and everything distal of it (the hand)."""
TENDON = "synergy"
MOTOR = "synergy_motor"
FT_SITE = "ft_site"
WRIST_FORCE = "wrist_force"
WRIST_TORQUE = "wrist_torque"
POKE_EQ_PREFIX = "poke_"

# Geom groups of the sphere model: rigid links (F/T sensor, palm) and compliant phalanges.
RIGID_GROUP, COMPLIANT_GROUP = 2, 3
N_ARM, N_HAND = len(ARM_JOINTS), len(HAND_JOINTS)

HANDS = ("soft", "rigid")
"""Hand variants: the compliant SoftHand, or the same hand made rigid (:func:`stiffen_hand`)."""
RIGID_HAND_FACTOR = 100.0
"""Default factor by which :func:`stiffen_hand` scales the hand's joint dynamics."""


def _robot_path(robot_xml: str | pathlib.Path | None) -> pathlib.Path:
    return ROBOT_XML if robot_xml is None else pathlib.Path(robot_xml)


def _load_robot_file(robot_xml: str | pathlib.Path | None = None) -> mujoco.MjSpec:
    path = _robot_path(robot_xml)
    if not path.is_file():
        raise FileNotFoundError(f"robot MJCF not found: {path}")
    return mujoco.MjSpec.from_file(str(path))


def _as_base_pose(base_pose) -> np.ndarray:
    pose = np.asarray(base_pose, dtype=np.float64)
    if pose.shape != (7,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"base_pose must be a finite [7] pose (x, y, z, qw, qx, qy, qz), got "
                         f"shape {pose.shape}")
    norm = np.linalg.norm(pose[3:])
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f"base_pose quaternion must have unit norm, got norm {norm:.4f}")
    return np.concatenate([pose[:3], pose[3:] / norm])


def attach(spec: mujoco.MjSpec, *, base_pose,
           robot_xml: str | pathlib.Path | None = None) -> None:
    """Add the arm + hand to a scene spec, its base at ``base_pose`` ([7], world frame).

    ``robot_xml``: the robot's MJCF (default :data:`ROBOT_XML`, the built-in robot).

    Usable as a ``nbpe.scene.build_spec`` extra (``functools.partial(attach, base_pose=...)``).
    Every robot name gets :data:`PREFIX`. The scene keeps its own ``<option>``; the robot is
    tuned for ``timestep = 0.002`` and the ``implicitfast`` integrator (stiff position actuators).
    Robot geoms have ``contype = 2, conaffinity = 1``: they touch anything with the default
    ``contype = 1`` (table, object) but not each other.
    """
    pose = _as_base_pose(base_pose)
    child = _load_robot_file(robot_xml)
    # The parent's options win on attach; copy them into the child so no conflict is reported.
    child.option.timestep = spec.option.timestep
    child.option.integrator = spec.option.integrator
    frame = spec.worldbody.add_frame(pos=pose[:3], quat=pose[3:])
    spec.attach(child, frame=frame, prefix=PREFIX)


def robot_spec(*, base_pose=(0, 0, 0, 1, 0, 0, 0), fixed_arm: bool = False,
               hand: str = "soft", robot_xml: str | pathlib.Path | None = None
               ) -> mujoco.MjSpec:
    """A spec holding only the robot (no table), names prefixed like in a scene.

    Args:
      base_pose: ``[7]`` pose of the arm base.
      fixed_arm: remove the arm joints and their actuators (the hand alone on a fixed mount),
        for tests of the hand.
      hand: ``"soft"`` (the SoftHand) or ``"rigid"`` (:func:`stiffen_hand` applied).
      robot_xml: the robot's MJCF (default: the built-in robot).
    """
    extras = hand_extras(hand, robot_xml=robot_xml)
    spec = _bare_robot_spec(base_pose, robot_xml)
    if fixed_arm:
        desc = describe(spec.compile()) if robot_xml is not None else None
        for act, joint in (zip(desc.arm_actuators, desc.arm_joints, strict=True) if desc
                           else zip(ARM_JOINTS, ARM_JOINTS, strict=True)):
            spec.delete(spec.actuator(PREFIX + act))
            spec.delete(spec.joint(PREFIX + joint))
    for extra in extras:
        extra(spec)
    return spec


def _bare_robot_spec(base_pose, robot_xml: str | pathlib.Path | None) -> mujoco.MjSpec:
    robot_file = _load_robot_file(robot_xml)
    spec = mujoco.MjSpec()
    spec.modelname = "nbpe_robot"
    spec.option.timestep = robot_file.option.timestep
    spec.option.integrator = robot_file.option.integrator
    attach(spec, base_pose=base_pose, robot_xml=robot_xml)
    return spec


def load_robot_model(*, base_pose=(0, 0, 0, 1, 0, 0, 0), fixed_arm: bool = False,
                     hand: str = "soft", robot_xml: str | pathlib.Path | None = None
                     ) -> mujoco.MjModel:
    """Compiled :func:`robot_spec`."""
    return robot_spec(base_pose=base_pose, fixed_arm=fixed_arm, hand=hand,
                      robot_xml=robot_xml).compile()


def describe_file(robot_xml: str | pathlib.Path | None = None) -> RobotDescription:
    """The :class:`~nbpe.robot.description.RobotDescription` of a robot MJCF (compiled alone,
    names without prefix); ``RobotDescriptionError`` lists what it misses."""
    return describe(_bare_robot_spec((0, 0, 0, 1, 0, 0, 0), robot_xml).compile())


def stiffen_hand(spec: mujoco.MjSpec, *, factor: float = RIGID_HAND_FACTOR,
                 prefix: str = PREFIX, joints: tuple[str, ...] = HAND_JOINTS,
                 motor: str | None = MOTOR) -> None:
    """Make the SoftHand rigid in ``spec`` (in place): the same hand, geometry and synergy
    closure, but contact no longer deflects its fingers.

    Usable as an ``extras`` entry of ``nbpe.scene.build_spec`` or
    ``nbpe.execute.build_execution_model`` (the robot must already be attached). Every
    joint-space term of the 19 hand joints is scaled by ``factor``: joint stiffness ``E``,
    damping and armature, and the synergy motor's gains ``kp``, ``kv`` and force range.

    Why scale all of them and not the stiffness alone (or lock the joints):

    - *Same closure.* The unloaded synergy posture ``q_open + B s`` of eq. 12 has
      ``B = E^-1 R^T (R E^-1 R^T)^-1``, invariant under ``E -> k E``; the tendon motor must
      grow by ``k`` too or the stiffer hand would stop short of the commanded tendon length
      (its gain is 90x the hand's tendon-space stiffness, see the MJCF header). The contact
      deflection ``A tau`` (``A`` of eq. 12, or ``E^-1 tau`` with a slack tendon) shrinks by
      ``k``.
    - *Same free motion, same stability.* With inertia (armature), damping, stiffness and
      motor all times ``k`` the hand's contact-free equation of motion is the soft hand's
      (up to the unscaled phalanx link inertias, ~5 % of the armature): the finger time
      constants, the closing lag and the explicit-stiffness stability margin of the
      ``implicitfast`` integrator (``dt^2 K / M``) are unchanged, so no timestep change is
      needed; a stiffness-only scale would make the fingers ring at ``sqrt(k)`` times the
      frequency with ``1 / sqrt(k)`` of the damping ratio, and a ``k``-times motor gain
      would violate ``dt^2 kp < 4 M + 2 dt kv``.
    - *Poke still locks.* The poke equalities hold the fist against the joint springs;
      MuJoCo's soft constraints leave a residual proportional to the spring's acceleration
      ``E q / M``, which only a stiffness-and-inertia scale keeps at the soft hand's value.
    - Joint-locking equalities cannot follow the time-varying synergy closure of a grasp
      without changing the executor, and would fight the poke equalities.

    External contact forces are not scaled, so they deflect the hand ``k`` times less and
    accelerate it ``k`` times less: with ``k = 100`` a 3 N fingertip load deflects a joint by
    a few milliradians, and the fingertip is ~10x stiffer than the arm's position servos at the
    wrist, i.e. the fingers behave like the palm (a rigid link).

    Args:
      spec: a spec with the robot attached under ``prefix``.
      factor: ``k >= 1``.
      joints, motor: the hand joints and the synergy actuator (default the SoftHand's; another
        robot's come from its :class:`~nbpe.robot.description.RobotDescription`; ``None``: no
        synergy actuator, a position-controlled gripper, already rigid).
    """
    if not (isinstance(factor, int | float) and math.isfinite(factor) and factor >= 1.0):
        raise ValueError(f"factor must be finite and >= 1, got {factor!r}")
    for name in joints:
        joint = spec.joint(prefix + name)
        if joint is None:
            raise ValueError(f"spec has no joint {prefix + name!r}: attach the robot first")
        joint.stiffness = np.asarray(joint.stiffness) * factor
        joint.damping = np.asarray(joint.damping) * factor
        joint.armature = float(joint.armature) * factor
    if motor is None:
        return
    act = spec.actuator(prefix + motor)
    if act is None:
        raise ValueError(f"spec has no actuator {prefix + motor!r}: attach the robot first")
    gain, bias = np.array(act.gainprm), np.array(act.biasprm)
    gain[0] *= factor
    bias[1:3] *= factor  # position actuator: bias = (0, -kp, -kv)
    act.gainprm, act.biasprm = gain, bias
    act.forcerange = np.asarray(act.forcerange) * factor


def hand_extras(hand: str, *, factor: float = RIGID_HAND_FACTOR,
                robot_xml: str | pathlib.Path | None = None
                ) -> tuple[Callable[[mujoco.MjSpec], None], ...]:
    """Spec extras that build ``hand`` (:data:`HANDS`) of the robot ``robot_xml`` (default
    the built-in): none for ``"soft"``, :func:`stiffen_hand` for ``"rigid"``."""
    if hand not in HANDS:
        raise ValueError(f"hand must be one of {HANDS}, got {hand!r}")
    if hand == "soft":
        return ()
    if robot_xml is None:
        return (partial(stiffen_hand, factor=factor),)
    desc = describe_file(robot_xml)
    if desc.hand_kind == "position":
        return ()  # the gripper is rigid already
    return (partial(stiffen_hand, factor=factor, joints=desc.hand_joints, motor=desc.motor),)


def _id(model: mujoco.MjModel, objtype: mujoco.mjtObj, name: str, prefix: str) -> int:
    i = mujoco.mj_name2id(model, objtype, prefix + name)
    if i < 0:
        raise ValueError(f"model has no {objtype.name[6:].lower()} named {prefix + name!r}: "
                         f"was the robot attached with prefix {prefix!r}?")
    return i


@dataclasses.dataclass(frozen=True)
class RobotIndex:
    """Indices of the robot's elements in one compiled model (for MjData / mjx.Data access).

    ``arm_qpos [n_arm]``, ``hand_qpos [NJ]``, ``arm_dof [n_arm]``, ``hand_dof [NJ]``,
    ``arm_actuators [n_arm]`` (position targets in rad), ``motor`` (the synergy actuator; ctrl =
    tendon length target, see :func:`tendon_ctrl`; -1 for a position-controlled gripper),
    ``hand_actuators`` (the gripper's finger position actuators, ``[NJ]``; empty for a synergy
    hand), ``poke_eq [NJ]`` (equality ids that lock the
    poke posture, empty for a robot without one; turn on via ``eq_active``), ``force_adr`` /
    ``torque_adr`` (``sensordata`` slices of 3), ``wrist_body`` and ``tip_sites`` (the
    SoftHand's :data:`FINGER_TIPS`; sites named ``*_tip`` below the wrist). The built-in robot
    has ``n_arm = 7``, ``NJ = 19``.
    """

    arm_qpos: tuple[int, ...]
    hand_qpos: tuple[int, ...]
    arm_dof: tuple[int, ...]
    hand_dof: tuple[int, ...]
    arm_actuators: tuple[int, ...]
    motor: int
    poke_eq: tuple[int, ...]
    force_adr: int
    torque_adr: int
    wrist_body: int
    tip_sites: tuple[int, ...]
    hand_actuators: tuple[int, ...] = ()


def robot_index(model: mujoco.MjModel, *, prefix: str = PREFIX) -> RobotIndex:
    """Look up the robot's elements in ``model`` (:func:`~nbpe.robot.description.describe`).
    A fixed-arm model has empty arm entries."""
    desc = describe(model, prefix=prefix, require_arm=False)
    obj = mujoco.mjtObj
    arm = [_id(model, obj.mjOBJ_JOINT, n, prefix) for n in desc.arm_joints]
    hand = [_id(model, obj.mjOBJ_JOINT, n, prefix) for n in desc.hand_joints]
    sens = obj.mjOBJ_SENSOR
    return RobotIndex(
        arm_qpos=tuple(int(model.jnt_qposadr[j]) for j in arm),
        hand_qpos=tuple(int(model.jnt_qposadr[j]) for j in hand),
        arm_dof=tuple(int(model.jnt_dofadr[j]) for j in arm),
        hand_dof=tuple(int(model.jnt_dofadr[j]) for j in hand),
        arm_actuators=tuple(_id(model, obj.mjOBJ_ACTUATOR, n, prefix)
                            for n in desc.arm_actuators),
        motor=_id(model, obj.mjOBJ_ACTUATOR, desc.motor, prefix) if desc.motor else -1,
        poke_eq=tuple(_id(model, obj.mjOBJ_EQUALITY, n, prefix) for n in desc.poke_equalities),
        force_adr=int(model.sensor_adr[_id(model, sens, desc.force_sensor, prefix)]),
        torque_adr=int(model.sensor_adr[_id(model, sens, desc.torque_sensor, prefix)]),
        wrist_body=_id(model, obj.mjOBJ_BODY, desc.wrist_body, prefix),
        tip_sites=tuple(_id(model, obj.mjOBJ_SITE, n, prefix) for n in desc.tip_sites),
        hand_actuators=tuple(_id(model, obj.mjOBJ_ACTUATOR, n, prefix)
                             for n in desc.hand_actuators),
    )
