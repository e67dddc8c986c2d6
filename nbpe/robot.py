"""Arm + SoftHand: MJCF assembly, JAX kinematics, sphere model, IK and the adaptive-synergy model.

The robot is ``assets/robot/lwr4_softhand.xml`` (a 7-DoF arm with KUKA LWR 4+ proportions, a
wrist force/torque sensor and a 19-joint right Pisa/IIT SoftHand; the file's header documents
every number). In a compiled model every robot name carries :data:`PREFIX`.

Everything numeric here is read from a compiled ``mujoco.MjModel`` once
(:meth:`RobotGeometry.from_mjmodel`, :meth:`SynergyParams.from_mjmodel`), so the analytic models
and the physics use the same numbers. The JAX functions work on one configuration; batch them
with ``jax.vmap``.

Joint vectors: ``q_arm [7]`` in :data:`ARM_JOINTS` order, ``q_hand [NJ = 19]`` in
:data:`HAND_JOINTS` order, radians. Poses are ``[7]`` position + wxyz quaternion (``nbpe.se3``).

Hand frame (body ``hand_base``, the "wrist" of ``nbpe.types.Actions``): z along the fingers,
x = palm normal (the side the fingers close towards), y towards the thumb.

Synergy model (paper eq. 12; Catalano et al. 2014): with joint stiffness ``E`` (diagonal),
tendon transmission ``R`` (tendon length ``l = R q``) and joint torques ``tau = J^T f_c``, the
equilibrium with the tendon held at ``l = R q_open + s`` is
``q = q_open + A tau + B s``, ``A = E^-1 - E^-1 R^T (R E^-1 R^T)^-1 R E^-1``,
``B = E^-1 R^T (R E^-1 R^T)^-1``; with a slack tendon ``q = q_open + E^-1 tau``. The synergy
value ``sigma in [0, 1]`` maps to ``s = sigma * sigma_scale``.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from nbpe import se3
from nbpe.types import Actions, Sweep, pytree_dataclass, static_field

Array = jax.Array

ROBOT_XML = pathlib.Path(__file__).resolve().parents[1] / "assets" / "robot" / "lwr4_softhand.xml"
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

# Hand modes, one per primitive of ``nbpe.actions.PRIMITIVES`` (same order).
SPRING, GRASP, POKE = 0, 1, 2

RIGID_GROUP, COMPLIANT_GROUP = 2, 3
N_ARM, N_HAND = len(ARM_JOINTS), len(HAND_JOINTS)

HANDS = ("soft", "rigid")
"""Hand variants: the compliant SoftHand, or the same hand made rigid (:func:`stiffen_hand`)."""
RIGID_HAND_FACTOR = 100.0
"""Default factor by which :func:`stiffen_hand` scales the hand's joint dynamics."""


# --------------------------------------------------------------------------------------------
# MJCF assembly
# --------------------------------------------------------------------------------------------


def _load_robot_file() -> mujoco.MjSpec:
    if not ROBOT_XML.is_file():
        raise FileNotFoundError(f"robot MJCF not found: {ROBOT_XML}")
    return mujoco.MjSpec.from_file(str(ROBOT_XML))


def _as_base_pose(base_pose) -> np.ndarray:
    pose = np.asarray(base_pose, dtype=np.float64)
    if pose.shape != (7,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"base_pose must be a finite [7] pose (x, y, z, qw, qx, qy, qz), got "
                         f"shape {pose.shape}")
    norm = np.linalg.norm(pose[3:])
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f"base_pose quaternion must have unit norm, got norm {norm:.4f}")
    return np.concatenate([pose[:3], pose[3:] / norm])


def attach(spec: mujoco.MjSpec, *, base_pose) -> None:
    """Add the arm + hand to a scene spec, its base at ``base_pose`` ([7], world frame).

    Usable as a ``nbpe.scene.build_spec`` extra (``functools.partial(attach, base_pose=...)``).
    Every robot name gets :data:`PREFIX`. The scene keeps its own ``<option>``; the robot is
    tuned for ``timestep = 0.002`` and the ``implicitfast`` integrator (stiff position actuators).
    Robot geoms have ``contype = 2, conaffinity = 1``: they touch anything with the default
    ``contype = 1`` (table, object) but not each other.
    """
    pose = _as_base_pose(base_pose)
    child = _load_robot_file()
    # The parent's options win on attach; copy them into the child so no conflict is reported.
    child.option.timestep = spec.option.timestep
    child.option.integrator = spec.option.integrator
    frame = spec.worldbody.add_frame(pos=pose[:3], quat=pose[3:])
    spec.attach(child, frame=frame, prefix=PREFIX)


def robot_spec(*, base_pose=(0, 0, 0, 1, 0, 0, 0), fixed_arm: bool = False,
               hand: str = "soft") -> mujoco.MjSpec:
    """A spec holding only the robot (no table), names prefixed like in a scene.

    Args:
      base_pose: ``[7]`` pose of the arm base.
      fixed_arm: remove the arm joints and their actuators (the hand alone on a fixed mount),
        for tests of the hand.
      hand: ``"soft"`` (the SoftHand) or ``"rigid"`` (:func:`stiffen_hand` applied).
    """
    extras = hand_extras(hand)
    robot_file = _load_robot_file()
    spec = mujoco.MjSpec()
    spec.modelname = "nbpe_robot"
    spec.option.timestep = robot_file.option.timestep
    spec.option.integrator = robot_file.option.integrator
    attach(spec, base_pose=base_pose)
    if fixed_arm:
        for name in ARM_JOINTS:
            spec.delete(spec.actuator(PREFIX + name))
            spec.delete(spec.joint(PREFIX + name))
    for extra in extras:
        extra(spec)
    return spec


def load_robot_model(*, base_pose=(0, 0, 0, 1, 0, 0, 0), fixed_arm: bool = False,
                     hand: str = "soft") -> mujoco.MjModel:
    """Compiled :func:`robot_spec`."""
    return robot_spec(base_pose=base_pose, fixed_arm=fixed_arm, hand=hand).compile()


def stiffen_hand(spec: mujoco.MjSpec, *, factor: float = RIGID_HAND_FACTOR,
                 prefix: str = PREFIX) -> None:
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
    """
    if not (isinstance(factor, int | float) and math.isfinite(factor) and factor >= 1.0):
        raise ValueError(f"factor must be finite and >= 1, got {factor!r}")
    for name in HAND_JOINTS:
        joint = spec.joint(prefix + name)
        if joint is None:
            raise ValueError(f"spec has no joint {prefix + name!r}: attach the robot first")
        joint.stiffness = np.asarray(joint.stiffness) * factor
        joint.damping = np.asarray(joint.damping) * factor
        joint.armature = float(joint.armature) * factor
    motor = spec.actuator(prefix + MOTOR)
    if motor is None:
        raise ValueError(f"spec has no actuator {prefix + MOTOR!r}: attach the robot first")
    gain, bias = np.array(motor.gainprm), np.array(motor.biasprm)
    gain[0] *= factor
    bias[1:3] *= factor  # position actuator: bias = (0, -kp, -kv)
    motor.gainprm, motor.biasprm = gain, bias
    motor.forcerange = np.asarray(motor.forcerange) * factor


def hand_extras(hand: str, *, factor: float = RIGID_HAND_FACTOR
                ) -> tuple[Callable[[mujoco.MjSpec], None], ...]:
    """Spec extras that build ``hand`` (:data:`HANDS`): none for ``"soft"``,
    :func:`stiffen_hand` for ``"rigid"``."""
    if hand not in HANDS:
        raise ValueError(f"hand must be one of {HANDS}, got {hand!r}")
    return () if hand == "soft" else (partial(stiffen_hand, factor=factor),)


def _id(model: mujoco.MjModel, objtype: mujoco.mjtObj, name: str, prefix: str) -> int:
    i = mujoco.mj_name2id(model, objtype, prefix + name)
    if i < 0:
        raise ValueError(f"model has no {objtype.name[6:].lower()} named {prefix + name!r}: "
                         f"was the robot attached with prefix {prefix!r}?")
    return i


@dataclasses.dataclass(frozen=True)
class RobotIndex:
    """Indices of the robot's elements in one compiled model (for MjData / mjx.Data access).

    ``arm_qpos [7]``, ``hand_qpos [19]``, ``arm_dof [7]``, ``hand_dof [19]``, ``arm_actuators
    [7]`` (position targets in rad), ``motor`` (the synergy actuator; ctrl = tendon length target,
    see :func:`tendon_ctrl`), ``poke_eq [19]`` (equality ids that lock the poke posture; turn on
    via ``eq_active``), ``force_adr`` / ``torque_adr`` (``sensordata`` slices of 3), ``wrist_body``
    and ``tip_sites [5]`` (see :data:`FINGER_TIPS`).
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


def robot_index(model: mujoco.MjModel, *, prefix: str = PREFIX) -> RobotIndex:
    """Look up the robot's elements in ``model``. A fixed-arm model has empty arm entries."""
    jt, act = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_ACTUATOR
    arm = [mujoco.mj_name2id(model, jt, prefix + n) for n in ARM_JOINTS]
    arm = [j for j in arm if j >= 0]
    hand = [_id(model, jt, n, prefix) for n in HAND_JOINTS]
    arm_act = [mujoco.mj_name2id(model, act, prefix + n) for n in ARM_JOINTS]
    sens = mujoco.mjtObj.mjOBJ_SENSOR
    return RobotIndex(
        arm_qpos=tuple(int(model.jnt_qposadr[j]) for j in arm),
        hand_qpos=tuple(int(model.jnt_qposadr[j]) for j in hand),
        arm_dof=tuple(int(model.jnt_dofadr[j]) for j in arm),
        hand_dof=tuple(int(model.jnt_dofadr[j]) for j in hand),
        arm_actuators=tuple(a for a in arm_act if a >= 0),
        motor=_id(model, act, MOTOR, prefix),
        poke_eq=tuple(_id(model, mujoco.mjtObj.mjOBJ_EQUALITY, POKE_EQ_PREFIX + n, prefix)
                      for n in HAND_JOINTS),
        force_adr=int(model.sensor_adr[_id(model, sens, WRIST_FORCE, prefix)]),
        torque_adr=int(model.sensor_adr[_id(model, sens, WRIST_TORQUE, prefix)]),
        wrist_body=_id(model, mujoco.mjtObj.mjOBJ_BODY, WRIST_BODY, prefix),
        tip_sites=tuple(_id(model, mujoco.mjtObj.mjOBJ_SITE, n, prefix) for n in FINGER_TIPS),
    )


# --------------------------------------------------------------------------------------------
# Geometry PyTree
# --------------------------------------------------------------------------------------------


@pytree_dataclass
class RobotGeometry:
    """Kinematic tree and sphere model of the robot, from the compiled MJCF.

    Bodies are the robot's own (``nb`` of them, root first, parents before children), indexed
    locally; ``body_names`` gives the order. Joint slots index the full joint vector
    ``concat(q_arm, q_hand)`` ``[26]``; index 26 means "no joint".

    Attributes:
      body_parent: ``[nb]`` int32 local parent index, -1 for the root.
      body_pos, body_quat: ``[nb, 3]``, ``[nb, 4]`` pose of each body in its parent (the root's
        in the world, i.e. the base pose).
      jnt_q: ``[nb, 2]`` int32 joint-vector index of the body's (up to two) hinge joints.
      jnt_axis, jnt_anchor: ``[nb, 2, 3]`` hinge axis (unit) and anchor in the body frame.
      jnt_ref: ``[nb, 2]`` joint reference angle (MuJoCo ``qpos0``; rotation is ``q - ref``).
      arm_lower, arm_upper: ``[7]`` arm joint limits (rad).
      hand_lower, hand_upper: ``[19]`` hand joint limits (rad).
      arm_axis, arm_anchor: ``[7, 3]`` arm joint axes / anchors in their bodies.
      sphere_body: ``[S]`` int32 local body of each sphere.
      sphere_local: ``[S, 3]`` sphere centre in its body frame (m).
      sphere_radius: ``[S]`` m.
      rigid: ``[S]`` bool, rigid link (sensor, palm) vs compliant finger phalanx.
      link: ``[S]`` int32 compliant link index in ``[0, L)``, -1 for rigid spheres.
      in_hand: ``[S]`` bool, sphere on ``hand_base`` or a finger (not the F/T sensor).
      link_body: ``[L]`` int32 local body of each compliant link (one per phalanx, L = 15).
      link_point: ``[L, 3]`` representative contact point (centre of the phalanx capsule axis)
        in the body frame.
      link_joints: ``[L, 19]`` bool, hand joint j moves link l (j is on the path from the hand
        base to l): the sparsity pattern of the contact Jacobian.
      hand_jnt_body, hand_jnt_slot: ``[19]`` int32 local body and joint slot of each hand joint.
      arm_point_body, arm_point_local, arm_point_radius: ``[K]``, ``[K, 3]``, ``[K]`` points
        with clearance radii bounding the arm links outside the sphere model (capsule end
        points, box corners), for the table check.
      body_names: static, local body names without prefix.
      wrist_chain: static, local body indices from the root to ``hand_base``.
      arm_chain_pos: static, position in ``wrist_chain`` of each arm joint's body.
      depth_rounds: static, pointer-jumping rounds that cover the tree depth.
    """

    body_parent: Array
    body_pos: Array
    body_quat: Array
    jnt_q: Array
    jnt_axis: Array
    jnt_anchor: Array
    jnt_ref: Array
    arm_lower: Array
    arm_upper: Array
    hand_lower: Array
    hand_upper: Array
    arm_axis: Array
    arm_anchor: Array
    sphere_body: Array
    sphere_local: Array
    sphere_radius: Array
    rigid: Array
    link: Array
    in_hand: Array
    link_body: Array
    link_point: Array
    link_joints: Array
    hand_jnt_body: Array
    hand_jnt_slot: Array
    arm_point_body: Array
    arm_point_local: Array
    arm_point_radius: Array
    body_names: tuple[str, ...] = static_field()
    wrist_chain: tuple[int, ...] = static_field()
    arm_chain_pos: tuple[int, ...] = static_field()
    depth_rounds: int = static_field()

    @property
    def num_spheres(self) -> int:
        """S."""
        return int(self.sphere_radius.shape[0])

    @property
    def num_links(self) -> int:
        """L, the number of compliant links."""
        return int(self.link_body.shape[0])

    def body_index(self, name: str) -> int:
        """Local index of body ``name`` (without prefix)."""
        if name not in self.body_names:
            raise ValueError(f"robot has no body {name!r}; bodies: {self.body_names}")
        return self.body_names.index(name)

    @classmethod
    def from_mjmodel(cls, model: mujoco.MjModel, *, prefix: str = PREFIX,
                     sphere_spacing: float = 1.25) -> RobotGeometry:
        """Build from a compiled model that contains the robot (alone or in a scene).

        Args:
          model: compiled model; the robot's ancestors must be static (no joints above it).
          prefix: the robot's name prefix in ``model``.
          sphere_spacing: distance between neighbouring sphere centres along a capsule or box,
            in units of the sphere radius (1.25: the union of spheres covers at least 78 % of
            the capsule radius between two centres).
        """
        if not 0.2 <= sphere_spacing <= 2.0:
            raise ValueError(f"sphere_spacing must lie in [0.2, 2], got {sphere_spacing}")
        return _build_geometry(model, prefix, sphere_spacing)


def _subtree(model: mujoco.MjModel, root: int) -> list[int]:
    inside = {root}
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in inside:
            inside.add(b)
    return sorted(inside)


def _geom_spheres(model: mujoco.MjModel, g: int, spacing: float) -> list[tuple[np.ndarray, float]]:
    """Spheres (body-frame centre, radius) covering geom ``g``."""
    gtype, size = model.geom_type[g], model.geom_size[g]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[g])
    rot = rot.reshape(3, 3)
    if gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        local, radius = np.zeros((1, 3)), float(size[0])
    elif gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        radius, half = float(size[0]), float(size[1])
        n = max(1, math.ceil(2 * half / (spacing * radius)) + 1)
        local = np.stack([np.zeros(n), np.zeros(n), np.linspace(-half, half, n)], -1)
    elif gtype == mujoco.mjtGeom.mjGEOM_BOX:
        radius = float(np.min(size[:3]))
        axes = []
        for h in size[:3]:
            span = float(h) - radius
            n = 1 if span < 1e-9 else math.ceil(2 * span / (spacing * radius)) + 1
            axes.append(np.linspace(-span, span, n) if n > 1 else np.zeros(1))
        local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    else:
        raise ValueError(f"geom {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)!r}: type "
                         f"{mujoco.mjtGeom(gtype).name} has no sphere approximation")
    centers = local @ rot.T + model.geom_pos[g]
    return [(c, radius) for c in centers]


def _geom_bound_points(model: mujoco.MjModel, g: int) -> list[tuple[np.ndarray, float]]:
    """Points + clearance radii whose balls contain the arm geom ``g`` near its extremes."""
    gtype, size = model.geom_type[g], model.geom_size[g]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[g])
    rot = rot.reshape(3, 3)
    if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        local, radius = np.array([[0, 0, -size[1]], [0, 0, size[1]]]), float(size[0])
    elif gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        local, radius = np.zeros((1, 3)), float(size[0])
    elif gtype == mujoco.mjtGeom.mjGEOM_BOX:
        signs = np.stack(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij"), -1)
        local, radius = signs.reshape(-1, 3) * size[:3], 0.0
    else:
        raise ValueError(f"arm geom {g}: type {mujoco.mjtGeom(gtype).name} not supported")
    return [(c, radius) for c in local @ rot.T + model.geom_pos[g]]


def _build_geometry(model: mujoco.MjModel, prefix: str, spacing: float) -> RobotGeometry:
    body_id = mujoco.mjtObj.mjOBJ_BODY
    root = _id(model, body_id, BASE_BODY, prefix)
    bodies = _subtree(model, root)
    local = {b: i for i, b in enumerate(bodies)}
    names = tuple(mujoco.mj_id2name(model, body_id, b)[len(prefix):] for b in bodies)

    # The root's pose in the world: its ancestors carry no joints, so qpos0 kinematics is exact.
    b = model.body_parentid[root]
    while b != 0:
        if model.body_jntnum[b]:
            raise ValueError("robot base must be static: an ancestor body has joints")
        b = model.body_parentid[b]
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)

    qnames = [prefix + n for n in ARM_JOINTS + HAND_JOINTS]
    qindex = {}
    for k, n in enumerate(qnames):
        j = _id(model, mujoco.mjtObj.mjOBJ_JOINT, n[len(prefix):], prefix)
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"joint {n!r} must be a hinge")
        qindex[j] = k
    nq = len(qnames)

    nb = len(bodies)
    parent = np.full(nb, -1, np.int32)
    pos = np.zeros((nb, 3))
    quat = np.zeros((nb, 4))
    jnt_q = np.full((nb, 2), nq, np.int32)
    jnt_axis = np.tile(np.array([0.0, 0.0, 1.0]), (nb, 2, 1))
    jnt_anchor = np.zeros((nb, 2, 3))
    jnt_ref = np.zeros((nb, 2))
    depth = np.zeros(nb, int)
    for i, b in enumerate(bodies):
        if i == 0:
            pos[i], quat[i] = data.xpos[b], data.xquat[b]
        else:
            parent[i] = local[model.body_parentid[b]]
            depth[i] = depth[parent[i]] + 1
            pos[i], quat[i] = model.body_pos[b], model.body_quat[b]
        joints = range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b])
        if len(joints) > 2:
            raise ValueError(f"body {names[i]!r} has more than two joints")
        for s, j in enumerate(joints):
            if j not in qindex:
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
                raise ValueError(f"robot joint {name!r} is not in ARM_JOINTS + HAND_JOINTS")
            jnt_q[i, s] = qindex[j]
            jnt_axis[i, s] = model.jnt_axis[j]
            jnt_anchor[i, s] = model.jnt_pos[j]
            jnt_ref[i, s] = model.qpos0[model.jnt_qposadr[j]]

    jid = [_id(model, mujoco.mjtObj.mjOBJ_JOINT, n, prefix) for n in ARM_JOINTS + HAND_JOINTS]
    lower = model.jnt_range[jid, 0]
    upper = model.jnt_range[jid, 1]
    if not np.all(model.jnt_limited[jid]):
        raise ValueError("all robot joints must have limits")

    wrist = local[_id(model, body_id, WRIST_BODY, prefix)]
    chain = [wrist]
    while parent[chain[-1]] >= 0:
        chain.append(int(parent[chain[-1]]))
    chain = tuple(reversed(chain))
    chain_q = jnt_q[list(chain)]
    if np.any(chain_q[:, 1] < nq) or np.any((chain_q[:, 0] >= N_ARM) & (chain_q[:, 0] < nq)):
        raise ValueError("bodies from the base to the wrist may carry only one arm joint each")
    arm_chain_pos, arm_axis, arm_anchor = [], [], []
    for k in range(N_ARM):
        hits = [(c, s) for c, i in enumerate(chain) for s in range(2) if jnt_q[i, s] == k]
        if len(hits) != 1 or (jnt_q[chain[hits[0][0]]] < nq).sum() != 1:
            raise ValueError(f"arm joint {ARM_JOINTS[k]!r} must be the only joint of a body on "
                             "the base-to-wrist chain")
        c, s = hits[0]
        arm_chain_pos.append(c)
        arm_axis.append(jnt_axis[chain[c], s])
        arm_anchor.append(jnt_anchor[chain[c], s])

    sweep_root = _id(model, body_id, SWEEP_ROOT_BODY, prefix)
    sweep_bodies = set(_subtree(model, sweep_root))
    hand_bodies = set(_subtree(model, _id(model, body_id, WRIST_BODY, prefix)))
    s_body, s_local, s_radius, s_rigid, s_link, s_hand = [], [], [], [], [], []
    link_body, link_point, a_body, a_local, a_radius = [], [], [], [], []
    link_of_body: dict[int, int] = {}
    for b in bodies:
        for g in range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b]):
            group = model.geom_group[g]
            if group not in (RIGID_GROUP, COMPLIANT_GROUP):
                continue
            if b not in sweep_bodies:
                if b != root:  # the base sits on the table by construction
                    for c, r in _geom_bound_points(model, g):
                        a_body.append(local[b])
                        a_local.append(c)
                        a_radius.append(r)
                continue
            compliant = group == COMPLIANT_GROUP
            if compliant and b not in link_of_body:
                if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
                    raise ValueError(f"compliant geom {g} must be a capsule")
                link_of_body[b] = len(link_body)
                link_body.append(local[b])
                link_point.append(model.geom_pos[g].copy())
            for c, r in _geom_spheres(model, g, spacing):
                s_body.append(local[b])
                s_local.append(c)
                s_radius.append(r)
                s_rigid.append(not compliant)
                s_link.append(link_of_body[b] if compliant else -1)
                s_hand.append(b in hand_bodies)
    if not link_body:
        raise ValueError("robot has no compliant (group 3) geoms")

    hand_body = np.zeros(N_HAND, np.int32)
    hand_slot = np.zeros(N_HAND, np.int32)
    for i in range(nb):
        for s in range(2):
            if N_ARM <= jnt_q[i, s] < nq:
                hand_body[jnt_q[i, s] - N_ARM], hand_slot[jnt_q[i, s] - N_ARM] = i, s
    link_joints = np.zeros((len(link_body), N_HAND), bool)
    for li, b in enumerate(link_body):
        while b >= 0:
            link_joints[li, hand_body == b] = True
            b = parent[b]

    f32 = lambda x: jnp.asarray(np.asarray(x), jnp.float32)  # noqa: E731
    i32 = lambda x: jnp.asarray(np.asarray(x), jnp.int32)  # noqa: E731
    return RobotGeometry(
        body_parent=i32(parent), body_pos=f32(pos), body_quat=f32(quat), jnt_q=i32(jnt_q),
        jnt_axis=f32(jnt_axis), jnt_anchor=f32(jnt_anchor), jnt_ref=f32(jnt_ref),
        arm_lower=f32(lower[:N_ARM]), arm_upper=f32(upper[:N_ARM]),
        hand_lower=f32(lower[N_ARM:]), hand_upper=f32(upper[N_ARM:]),
        arm_axis=f32(arm_axis), arm_anchor=f32(arm_anchor),
        sphere_body=i32(s_body), sphere_local=f32(s_local), sphere_radius=f32(s_radius),
        rigid=jnp.asarray(np.asarray(s_rigid, bool)), link=i32(s_link),
        in_hand=jnp.asarray(np.asarray(s_hand, bool)),
        link_body=i32(link_body), link_point=f32(link_point),
        link_joints=jnp.asarray(link_joints), hand_jnt_body=i32(hand_body),
        hand_jnt_slot=i32(hand_slot),
        arm_point_body=i32(a_body), arm_point_local=f32(a_local),
        arm_point_radius=f32(a_radius),
        body_names=names, wrist_chain=chain, arm_chain_pos=tuple(arm_chain_pos),
        depth_rounds=max(1, math.ceil(math.log2(int(depth.max()) + 1))),
    )


# --------------------------------------------------------------------------------------------
# Kinematics
# --------------------------------------------------------------------------------------------


def _check_q(q_arm: Array, q_hand: Array | None = None) -> None:
    if q_arm.shape[-1:] != (N_ARM,):
        raise ValueError(f"q_arm must end in [{N_ARM}], got shape {q_arm.shape}")
    if q_hand is not None and q_hand.shape[-1:] != (N_HAND,):
        raise ValueError(f"q_hand must end in [{N_HAND}], got shape {q_hand.shape}")


def _hinge(axis: Array, anchor: Array, angle: Array) -> Array:
    """Pose of a rotation by ``angle`` about the line through ``anchor`` along ``axis``."""
    quat = se3.quat_from_axis_angle(axis, angle)
    return se3.make_pose(anchor - se3.quat_rotate(quat, anchor), quat)


def _local_poses(geom: RobotGeometry, q_full: Array, bodies: Array | None = None) -> Array:
    """Pose of each body in its parent after its joints moved. ``[nb or len(bodies), 7]``."""
    q_ext = jnp.concatenate([q_full.astype(jnp.float32), jnp.zeros((1,), jnp.float32)])
    sel = (lambda x: x) if bodies is None else (lambda x: x[bodies])
    jq, axis, anchor, ref = sel(geom.jnt_q), sel(geom.jnt_axis), sel(geom.jnt_anchor), sel(
        geom.jnt_ref)
    angle = q_ext[jq] - ref  # [n, 2]; "no joint" slots read 0 -> identity
    h0 = _hinge(axis[:, 0], anchor[:, 0], angle[:, 0])
    h1 = _hinge(axis[:, 1], anchor[:, 1], angle[:, 1])
    base = se3.make_pose(sel(geom.body_pos), sel(geom.body_quat))
    # MuJoCo applies a body's joints in order, each about the current body frame.
    return se3.pose_compose(se3.pose_compose(base, h0), h1)


def forward_kinematics(geom: RobotGeometry, q_arm: Array, q_hand: Array) -> Array:
    """World poses of all robot bodies (``geom.body_names`` order). ``[nb, 7]``.

    Args:
      q_arm: ``[7]`` rad. q_hand: ``[19]`` rad. (One configuration; ``vmap`` for batches.)
    """
    q_arm, q_hand = jnp.asarray(q_arm), jnp.asarray(q_hand)
    _check_q(q_arm, q_hand)
    poses = _local_poses(geom, jnp.concatenate([q_arm, q_hand]))
    anc = geom.body_parent
    # Pointer jumping: after round k each pose is relative to its 2^k-th ancestor, so
    # ceil(log2(depth + 1)) vectorised rounds reach the world frame.
    for _ in range(geom.depth_rounds):
        has = anc >= 0
        idx = jnp.where(has, anc, 0)
        poses = jnp.where(has[:, None], se3.pose_compose(poses[idx], poses), poses)
        anc = jnp.where(has, anc[idx], -1)
    return poses


def _chain_poses(geom: RobotGeometry, q_arm: Array) -> Array:
    """World poses of the base-to-wrist chain bodies. ``[len(wrist_chain), 7]``."""
    q_full = jnp.concatenate([q_arm, jnp.zeros((N_HAND,), q_arm.dtype)])
    local = _local_poses(geom, q_full, jnp.asarray(geom.wrist_chain, jnp.int32))
    # A plain sequential product over the ~10 static chain links is cheaper under vmap than a
    # parallel prefix scan.
    out = [local[0]]
    for i in range(1, local.shape[0]):
        out.append(se3.pose_compose(out[-1], local[i]))
    return jnp.stack(out)


def wrist_pose(geom: RobotGeometry, q_arm: Array) -> Array:
    """World pose of the hand base (``hand_base``, after the F/T sensor). ``[7]``."""
    q_arm = jnp.asarray(q_arm, jnp.float32)
    _check_q(q_arm)
    return _chain_poses(geom, q_arm)[-1]


def sphere_centers(geom: RobotGeometry, q_arm: Array, q_hand: Array) -> Array:
    """World centres of the sphere model. ``[S, 3]`` m."""
    poses = forward_kinematics(geom, q_arm, q_hand)[geom.sphere_body]
    return se3.quat_rotate(poses[:, 3:], geom.sphere_local) + poses[:, :3]


def contact_points(geom: RobotGeometry, q_arm: Array, q_hand: Array) -> Array:
    """World position of each compliant link's representative contact point. ``[L, 3]``."""
    poses = forward_kinematics(geom, q_arm, q_hand)[geom.link_body]
    return se3.quat_rotate(poses[:, 3:], geom.link_point) + poses[:, :3]


def _contact_jacobian(geom: RobotGeometry, poses: Array, q_hand: Array) -> Array:
    """Geometric Jacobian ``[L, 3, 19]`` of the link contact points from body poses ``[nb, 7]``:
    column j is ``axis_j x (p_l - anchor_j)`` for the joints that move link l, else 0."""
    body, slot = geom.hand_jnt_body, geom.hand_jnt_slot
    # A joint in slot 0 of a two-joint body (abduction before MCP flexion) turns about its axis
    # in the frame before the slot-1 joint: undo that joint to get it.
    q_ext = jnp.concatenate([jnp.zeros((N_ARM,), jnp.float32), q_hand.astype(jnp.float32),
                             jnp.zeros((1,), jnp.float32)])
    angle1 = q_ext[geom.jnt_q[body, 1]] - geom.jnt_ref[body, 1]
    h1 = _hinge(geom.jnt_axis[body, 1], geom.jnt_anchor[body, 1], angle1)
    frame = jnp.where((slot == 0)[:, None], se3.pose_compose(poses[body], se3.pose_inverse(h1)),
                      poses[body])
    axis = se3.quat_rotate(frame[:, 3:], geom.jnt_axis[body, slot])  # [19, 3]
    anchor = se3.quat_rotate(frame[:, 3:], geom.jnt_anchor[body, slot]) + frame[:, :3]
    link = poses[geom.link_body]
    point = se3.quat_rotate(link[:, 3:], geom.link_point) + link[:, :3]  # [L, 3]
    cols = jnp.cross(axis[None], point[:, None] - anchor[None])  # [L, 19, 3]
    return jnp.swapaxes(jnp.where(geom.link_joints[..., None], cols, 0.0), -1, -2)


def contact_jacobian(geom: RobotGeometry, q_arm: Array, q_hand: Array) -> Array:
    """``d contact_points / d q_hand``. ``[L, 3, 19]``: a force ``f [3]`` on link ``l`` gives
    hand joint torques ``J[l].T @ f``. (The geometric Jacobian, equal to ``jax.jacfwd`` of
    :func:`contact_points` but one FK instead of 19.)"""
    q_hand = jnp.asarray(q_hand, jnp.float32)
    return _contact_jacobian(geom, forward_kinematics(geom, q_arm, q_hand), q_hand)


def _rodrigues(axis: Array, angle: Array) -> Array:
    """Rotation matrices ``[..., 3, 3]`` about unit ``axis [..., 3]`` by ``angle [...]``."""
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1),
                   jnp.stack([-y, x, zero], -1)], -2)
    s, c = jnp.sin(angle)[..., None, None], jnp.cos(angle)[..., None, None]
    return jnp.eye(3, dtype=axis.dtype) + s * k + (1.0 - c) * (k @ k)


def _chain_frames(geom: RobotGeometry, q_arm: Array) -> tuple[Array, Array]:
    """World rotation ``[n, 3, 3]`` and origin ``[n, 3]`` of the base-to-wrist chain bodies.

    The IK's inner loop: rotation matrices need far fewer XLA ops than quaternion products,
    which keeps its compile time and run time down. Same kinematics as :func:`_local_poses`.
    """
    chain = jnp.asarray(geom.wrist_chain, jnp.int32)
    q_ext = jnp.concatenate([q_arm.astype(jnp.float32), jnp.zeros((N_HAND + 1,), jnp.float32)])
    slot = 0  # chain bodies carry at most one (arm) joint, in slot 0
    angle = q_ext[geom.jnt_q[chain, slot]] - geom.jnt_ref[chain, slot]
    axis, anchor = geom.jnt_axis[chain, slot], geom.jnt_anchor[chain, slot]
    r_h = _rodrigues(axis, angle)
    p_h = anchor - jnp.einsum("nij,nj->ni", r_h, anchor)
    r_b = se3.quat_to_mat(geom.body_quat[chain])
    r_l = r_b @ r_h
    p_l = geom.body_pos[chain] + jnp.einsum("nij,nj->ni", r_b, p_h)
    rs, ps = [r_l[0]], [p_l[0]]
    for i in range(1, len(geom.wrist_chain)):
        ps.append(ps[-1] + rs[-1] @ p_l[i])
        rs.append(rs[-1] @ r_l[i])
    return jnp.stack(rs), jnp.stack(ps)


def _arm_jacobian(geom: RobotGeometry, rot: Array, pos: Array) -> Array:
    """Geometric Jacobian ``[6, 7]`` (linear; angular, world frame) of the wrist origin, from
    the chain frames of :func:`_chain_frames`."""
    idx = jnp.asarray(geom.arm_chain_pos)
    axis = jnp.einsum("nij,nj->ni", rot[idx], geom.arm_axis)
    anchor = jnp.einsum("nij,nj->ni", rot[idx], geom.arm_anchor) + pos[idx]
    lin = jnp.cross(axis, pos[-1] - anchor)
    return jnp.concatenate([lin.T, axis.T], axis=0)


def _clip_norm(v: Array, max_norm: float) -> Array:
    n = jnp.linalg.norm(v)
    return v * jnp.minimum(1.0, max_norm / jnp.maximum(n, 1e-12))


def _ik_one(geom: RobotGeometry, target: Array, q0: Array, q_rest: Array, iters: int,
            damping: float, null_gain: float, max_step: tuple[float, float]) -> Array:
    lo, hi = geom.arm_lower, geom.arm_upper
    eye6 = jnp.eye(6, dtype=jnp.float32)

    rot_target = se3.quat_to_mat(target[3:])

    def body(q, _):
        rot, pos = _chain_frames(geom, q)
        e_pos = target[:3] - pos[-1]
        # World-frame rotation error; via a quaternion (Shepperd) so it stays exact up to pi.
        e_rot = se3.quat_to_rotvec(se3.mat_to_quat(rot_target @ rot[-1].T))
        err = jnp.concatenate([_clip_norm(e_pos, max_step[0]), _clip_norm(e_rot, max_step[1])])
        jac = _arm_jacobian(geom, rot, pos)
        # Damped least squares: dq = J^T (J J^T + lambda^2 I)^-1 e; the damping keeps steps
        # bounded near singularities and for unreachable targets (no NaN, just no convergence).
        jjt = jac @ jac.T + (damping**2) * eye6
        if null_gain:
            # Redundancy (7 joints, 6 constraints): pull towards q_rest inside the null space.
            pinv = jac.T @ jnp.linalg.solve(jjt, eye6)
            dq = pinv @ err + null_gain * (q_rest - q - pinv @ (jac @ (q_rest - q)))
        else:
            dq = jac.T @ jnp.linalg.solve(jjt, err)
        return jnp.clip(q + dq, lo, hi), None

    q, _ = jax.lax.scan(body, q0, None, length=iters)
    return q


@partial(jax.jit, static_argnames=("iters", "damping", "null_gain", "max_step", "pos_tol",
                                   "rot_tol"))
def _solve_ik(geom, target_wrist, q_init, q_rest, *, iters, damping, null_gain, max_step, pos_tol,
              rot_tol):
    def one(target, q0, rest):
        q = _ik_one(geom, target, q0, rest, iters, damping, null_gain, max_step)
        finite = jnp.all(jnp.isfinite(q))
        q = jnp.where(finite, q, q0)
        pos_err, rot_err = se3.pose_error(wrist_pose(geom, q), target)
        ok = finite & (pos_err < pos_tol) & (rot_err < rot_tol)
        return q, ok, pos_err, rot_err

    return jax.vmap(one)(target_wrist, q_init, q_rest)


def solve_ik(geom: RobotGeometry, target_wrist: Array, q_init: Array, *, iters: int = 60,
             damping: float = 0.03, null_gain: float = 0.0, q_rest: Array | None = None,
             max_step: tuple[float, float] = (0.1, 0.5), pos_tol: float = 1e-3,
             rot_tol: float = math.radians(1.0)) -> tuple[Array, Array, Array, Array]:
    """Batched damped-least-squares IK for the wrist (``hand_base``) pose, within joint limits.

    Args:
      target_wrist: ``[A, 7]`` target wrist poses, world frame.
      q_init: ``[A, 7]`` or ``[7]`` starting arm joints (rad).
      iters: DLS iterations (static).
      damping: DLS damping lambda (m); larger is slower but steadier.
      null_gain: per-iteration pull towards ``q_rest`` in the Jacobian's null space.
      q_rest: ``[7]`` or ``[A, 7]`` rest posture for the null-space pull; default ``q_init``.
      max_step: per-iteration clip of the position (m) and rotation (rad) error.
      pos_tol, rot_tol: success thresholds (m, rad): 1 mm and 1 degree by default.

    Returns:
      ``q [A, 7]`` (always finite and within limits), ``ok [A]`` bool (residual within both
      tolerances), ``pos_err [A]`` (m), ``rot_err [A]`` (rad). Unreachable targets come back
      with ``ok = False``.
    """
    target_wrist = jnp.asarray(target_wrist, jnp.float32)
    if target_wrist.ndim != 2 or target_wrist.shape[-1] != 7:
        raise ValueError(f"target_wrist must be [A, 7], got shape {target_wrist.shape}")
    if iters < 0:
        raise ValueError(f"iters must be >= 0, got {iters}")
    if damping <= 0:
        raise ValueError(f"damping must be positive, got {damping}")
    n = target_wrist.shape[0]
    q_init = jnp.broadcast_to(jnp.asarray(q_init, jnp.float32), (n, N_ARM))
    q_rest = q_init if q_rest is None else jnp.broadcast_to(
        jnp.asarray(q_rest, jnp.float32), (n, N_ARM))
    q_init = jnp.clip(q_init, geom.arm_lower, geom.arm_upper)
    return _solve_ik(geom, target_wrist, q_init, q_rest, iters=int(iters), damping=float(damping),
                     null_gain=float(null_gain), max_step=tuple(float(v) for v in max_step),
                     pos_tol=float(pos_tol), rot_tol=float(rot_tol))


# --------------------------------------------------------------------------------------------
# Synergy model (eq. 12) and offset norms (eqs. 10-11)
# --------------------------------------------------------------------------------------------


@pytree_dataclass
class SynergyParams:
    """Adaptive-synergy parameters of the hand, read from the MJCF.

    Attributes:
      E: ``[19]`` joint stiffness (diagonal of E), N*m/rad.
      R: ``[19]`` tendon transmission ratios (tendon length per joint angle), m/rad.
      sigma_scale: ``[]`` tendon displacement (m) at synergy value sigma = 1 (closed hand).
      q_open: ``[19]`` spring rest posture (the open hand), rad.
      q_poke: ``[19]`` poke posture (fist with the index extended), rad.
      ctrl_slack: ``[]`` motor ctrl (tendon length target, m) that leaves the tendon slack.
    """

    E: Array
    R: Array
    sigma_scale: Array
    q_open: Array
    q_poke: Array
    ctrl_slack: Array

    @classmethod
    def from_mjmodel(cls, model: mujoco.MjModel, *, prefix: str = PREFIX) -> SynergyParams:
        """Read E (joint stiffness), R (tendon coefficients), the open posture (springref), the
        poke posture (poke equality constants) and sigma_scale (motor ctrlrange top minus the
        open-hand tendon length) from ``model``."""
        jid = [_id(model, mujoco.mjtObj.mjOBJ_JOINT, n, prefix) for n in HAND_JOINTS]
        qadr = model.jnt_qposadr[jid]
        stiffness = model.jnt_stiffness[jid]
        if np.any(stiffness <= 0):
            raise ValueError("every hand joint needs a positive stiffness")
        q_open = model.qpos_spring[qadr]
        tendon = _id(model, mujoco.mjtObj.mjOBJ_TENDON, TENDON, prefix)
        coef = np.zeros(N_HAND)
        pos_of = {j: k for k, j in enumerate(jid)}
        for w in range(model.tendon_adr[tendon], model.tendon_adr[tendon] +
                       model.tendon_num[tendon]):
            if model.wrap_type[w] != mujoco.mjtWrap.mjWRAP_JOINT:
                raise ValueError("synergy tendon must be a fixed (joint) tendon")
            if model.wrap_objid[w] not in pos_of:
                raise ValueError("synergy tendon couples a joint outside the hand")
            coef[pos_of[model.wrap_objid[w]]] = model.wrap_prm[w]
        motor = _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, MOTOR, prefix)
        if model.actuator_trnid[motor, 0] != tendon:
            raise ValueError(f"{MOTOR!r} must drive the {TENDON!r} tendon")
        ctrl_lo, ctrl_hi = model.actuator_ctrlrange[motor]
        open_len = float(coef @ q_open)
        q_poke = np.array([model.eq_data[_id(model, mujoco.mjtObj.mjOBJ_EQUALITY,
                                             POKE_EQ_PREFIX + n, prefix), 0]
                           for n in HAND_JOINTS])
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(E=f32(stiffness), R=f32(coef), sigma_scale=f32(ctrl_hi - open_len),
                   q_open=f32(q_open), q_poke=f32(q_poke), ctrl_slack=f32(ctrl_lo))


def synergy_matrices(params: SynergyParams) -> tuple[Array, Array]:
    """``A [19, 19]`` (rad per N*m) and ``B [19]`` (rad per m of tendon) of eq. 12."""
    e_inv = 1.0 / params.E
    er = e_inv * params.R  # E^-1 R^T, [NJ]
    ree = jnp.dot(params.R, er)  # R E^-1 R^T, scalar (one synergy)
    a = jnp.diag(e_inv) - jnp.outer(er, er) / ree
    return a, er / ree


def hand_configuration(params: SynergyParams, sigma: Array, tau: Array) -> Array:
    """Eq. 12 with the tendon held: ``q = q_open + A tau + B sigma_scale sigma``.

    Args:
      sigma: ``[...]`` synergy value (0 open, 1 closed).
      tau: ``[..., 19]`` joint torques ``J^T f_c`` (N*m).
    Returns: ``[..., 19]`` rad.
    """
    a, b = synergy_matrices(params)
    sigma = jnp.asarray(sigma, jnp.float32)
    return params.q_open + jnp.asarray(tau) @ a.T + (params.sigma_scale * sigma)[..., None] * b


def slack_hand_configuration(params: SynergyParams, tau: Array) -> Array:
    """Slack tendon (spring primitive): ``q = q_open + E^-1 tau``. ``[..., 19]``."""
    return params.q_open + jnp.asarray(tau) / params.E


def hand_posture(params: SynergyParams, primitive: Array, sigma: Array) -> Array:
    """Contact-free hand configuration q0 of a primitive at synergy value ``sigma [...]``:
    open (spring), ``q_open + B sigma_scale sigma`` (grasp) or the poke posture. ``[..., 19]``."""
    _, b = synergy_matrices(params)
    sigma = jnp.asarray(sigma, jnp.float32)[..., None]
    grasp = params.q_open + params.sigma_scale * sigma * b
    primitive = jnp.asarray(primitive)[..., None]
    return jnp.where(primitive == POKE, params.q_poke,
                     jnp.where(primitive == GRASP, grasp,
                               jnp.broadcast_to(params.q_open, grasp.shape)))


def hand_compliance(params: SynergyParams, primitive: Array) -> Array:
    """Joint deflection per unit joint torque in a primitive's hand mode. ``[19, 19]``:
    ``E^-1`` (slack tendon, spring), ``A`` (held tendon, grasp), 0 (locked poke fist)."""
    a, _ = synergy_matrices(params)
    slack = jnp.diag(1.0 / params.E)
    return jnp.where(primitive == POKE, jnp.zeros_like(a), jnp.where(primitive == GRASP, a, slack))


def tendon_ctrl(params: SynergyParams, primitive: Array, sigma: Array) -> Array:
    """Motor ctrl (tendon length target, m) for a primitive at synergy value ``sigma``: the
    slack value for spring and poke (poke locks the hand with the poke equalities instead)."""
    held = jnp.dot(params.R, params.q_open) + params.sigma_scale * jnp.asarray(sigma, jnp.float32)
    return jnp.where(jnp.asarray(primitive) == GRASP, held, params.ctrl_slack)


def joint_offset_norm(dq: Array, sigma_q: Array) -> Array:
    """Eq. 10: ``||dq||_M`` with ``M = diag(1 / sigma_q^2)``. ``dq [..., NJ]`` -> ``[...]``."""
    sigma_q = jnp.asarray(sigma_q, jnp.float32)
    return jnp.sqrt(jnp.sum(jnp.square(jnp.asarray(dq) / sigma_q), axis=-1))


def wrench_offset_norm(f: Array, tau: Array, f0: Array, tau0: Array, lam: float = 0.2) -> Array:
    """Eq. 11: ``||f - f0|| + ||tau - tau0|| / lam`` (N). ``[..., 3]`` each -> ``[...]``.

    ``lam`` (m) trades torque for force: about the distance from the F/T sensor to the
    expected contact points on the hand.
    """
    if not lam > 0:
        raise ValueError(f"lam must be positive, got {lam}")
    df = jnp.linalg.norm(jnp.asarray(f) - jnp.asarray(f0), axis=-1)
    dt = jnp.linalg.norm(jnp.asarray(tau) - jnp.asarray(tau0), axis=-1)
    return df + dt / lam


# --------------------------------------------------------------------------------------------
# Sweep: robot geometry along one action for the fast stop model
# --------------------------------------------------------------------------------------------


def sweep(geom: RobotGeometry, params: SynergyParams, actions_one: Actions, *,
          rigid_hand: bool = False, margin: float = 0.0) -> Sweep:
    """Sphere model, labels and contact Jacobians along one (unbatched) action.

    Args:
      actions_one: ``primitive []``, ``wrist [T, 7]``, ``sigma [T]``, ``q_arm [T, 7]``
        (``valid`` is ignored). The arm follows ``q_arm``; the hand takes its contact-free
        configuration q0(t) (:func:`hand_posture`).
      rigid_hand: the hand made rigid (:func:`stiffen_hand`): every sphere is rigid for every
        primitive (:func:`rigid_hand_sweep`), so a touch anywhere stops the action on the
        wrench threshold, like a rigid gripper with an F/T sensor.
      margin: added to every sphere radius (m; :func:`inflate_sweep`).
    Returns: :class:`nbpe.types.Sweep`; for poke (or ``rigid_hand``) every sphere is rigid
      (the locked fist) and ``compliance`` is 0; otherwise ``compliance`` is ``E^-1``
      (spring) or ``A`` (grasp).
    """
    q_arm = jnp.asarray(actions_one.q_arm, jnp.float32)
    if q_arm.ndim != 2 or q_arm.shape[-1] != N_ARM:
        raise ValueError(f"actions_one.q_arm must be [T, {N_ARM}] (unbatched), got "
                         f"{q_arm.shape}")
    primitive = jnp.asarray(actions_one.primitive, jnp.int32)
    q_hand = hand_posture(params, primitive, actions_one.sigma)  # [T, NJ]

    def one(qa, qh):
        poses = forward_kinematics(geom, qa, qh)
        sel = poses[geom.sphere_body]
        centers = se3.quat_rotate(sel[:, 3:], geom.sphere_local) + sel[:, :3]
        return centers, _contact_jacobian(geom, poses, qh)

    centers, jac = jax.vmap(one)(q_arm, q_hand)
    poke = primitive == POKE
    out = Sweep(
        centers=centers,
        radii=geom.sphere_radius,
        rigid=jnp.where(poke, True, geom.rigid),
        link=jnp.where(poke, -1, geom.link).astype(jnp.int32),
        contact_jac=jac,
        compliance=hand_compliance(params, primitive),
    )
    out = inflate_sweep(out, margin)
    return rigid_hand_sweep(out) if rigid_hand else out


def inflate_sweep(sweep_one: Sweep, margin: float) -> Sweep:
    """The same sweep with every active sphere's radius grown by ``margin`` (m; inactive
    spheres, radius <= 0, stay inactive).

    The sphere model is an inner approximation of the hand's collision geoms (spheres inscribed
    in capsules and boxes, at 1.25 radii spacing), so in physics the hand touches an object
    before any sphere does; the margin makes up for that (``EpisodeConfig.sphere_margin``)."""
    if margin == 0:
        return sweep_one
    r = jnp.asarray(sweep_one.radii, jnp.float32)
    return dataclasses.replace(sweep_one, radii=jnp.where(r > 0, r + margin, r))


def rigid_hand_sweep(sweep_one: Sweep) -> Sweep:
    """The same sweep with every sphere a rigid link (``rigid`` all True, ``link`` -1,
    ``compliance`` 0): the fast model of the rigid hand. Centres and Jacobians are kept."""
    rigid = jnp.ones(jnp.shape(sweep_one.rigid), bool)
    return dataclasses.replace(
        sweep_one, rigid=rigid, link=jnp.full(jnp.shape(sweep_one.link), -1, jnp.int32),
        compliance=jnp.zeros_like(jnp.asarray(sweep_one.compliance)))


def default_arm_posture() -> Array:
    """A "ready" arm posture (rad) with the hand in front of the base, palm down: the IK seed
    used by ``nbpe.actions``. ``[7]``."""
    return jnp.asarray([0.0, 0.6, 0.0, 1.2, 0.0, 0.9, 0.0], jnp.float32)
