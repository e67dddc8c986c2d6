"""JAX forward kinematics, contact Jacobians and damped-least-squares IK of the robot.

All functions take a :class:`~nbpe.robot.geometry.RobotGeometry` and one configuration; batch
them with ``jax.vmap``. Joint vectors: ``q_arm [n_arm]`` and ``q_hand [NJ]`` in the order of
``geom.description.arm_joints`` / ``hand_joints`` (the built-in robot: ``ARM_JOINTS [7]``,
``HAND_JOINTS [19]``), radians. Poses are ``[7]`` position + wxyz quaternion (``nbpe.se3``).

Hand frame (body ``hand_base``, the "wrist" of ``nbpe.types.Actions``): z along the fingers,
x = palm normal (the side the fingers close towards), y towards the thumb.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp

from nbpe import se3
from nbpe.robot.geometry import RobotGeometry

Array = jax.Array


def _check_q(geom: RobotGeometry, q_arm: Array, q_hand: Array | None = None) -> None:
    if q_arm.shape[-1:] != (geom.n_arm,):
        raise ValueError(f"q_arm must end in [{geom.n_arm}], got shape {q_arm.shape}")
    if q_hand is not None and q_hand.shape[-1:] != (geom.n_hand,):
        raise ValueError(f"q_hand must end in [{geom.n_hand}], got shape {q_hand.shape}")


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
      q_arm: ``[n_arm]`` rad. q_hand: ``[NJ]`` rad. (One configuration; ``vmap`` for batches.)
    """
    q_arm, q_hand = jnp.asarray(q_arm), jnp.asarray(q_hand)
    _check_q(geom, q_arm, q_hand)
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


def chain_poses(geom: RobotGeometry, q_arm: Array) -> Array:
    """World poses of the base-to-wrist chain bodies (``geom.wrist_chain`` order, the last one
    wrist body) for arm joints ``q_arm [n_arm]`` (rad). ``[len(wrist_chain), 7]``.

    Cheaper than :func:`forward_kinematics` when only the arm matters: the hand joints do not
    move these bodies."""
    q_arm = jnp.asarray(q_arm, jnp.float32)
    _check_q(geom, q_arm)
    q_full = jnp.concatenate([q_arm, jnp.zeros((geom.n_hand,), q_arm.dtype)])
    local = _local_poses(geom, q_full, jnp.asarray(geom.wrist_chain, jnp.int32))
    # A plain sequential product over the ~10 static chain links is cheaper under vmap than a
    # parallel prefix scan.
    out = [local[0]]
    for i in range(1, local.shape[0]):
        out.append(se3.pose_compose(out[-1], local[i]))
    return jnp.stack(out)


def wrist_pose(geom: RobotGeometry, q_arm: Array) -> Array:
    """World pose of the hand base (``hand_base``, after the F/T sensor). ``[7]``."""
    return chain_poses(geom, q_arm)[-1]


def sphere_centers(geom: RobotGeometry, q_arm: Array, q_hand: Array) -> Array:
    """World centres of the sphere model. ``[S, 3]`` m."""
    poses = forward_kinematics(geom, q_arm, q_hand)[geom.sphere_body]
    return se3.quat_rotate(poses[:, 3:], geom.sphere_local) + poses[:, :3]


def contact_points(geom: RobotGeometry, q_arm: Array, q_hand: Array) -> Array:
    """World position of each compliant link's representative contact point. ``[L, 3]``."""
    poses = forward_kinematics(geom, q_arm, q_hand)[geom.link_body]
    return se3.quat_rotate(poses[:, 3:], geom.link_point) + poses[:, :3]


def _contact_jacobian(geom: RobotGeometry, poses: Array, q_hand: Array) -> Array:
    """Geometric Jacobian ``[L, 3, NJ]`` of the link contact points from body poses ``[nb, 7]``:
    column j is ``axis_j x (p_l - anchor_j)`` for the joints that move link l, else 0."""
    body, slot = geom.hand_jnt_body, geom.hand_jnt_slot
    # A joint in slot 0 of a two-joint body (abduction before MCP flexion) turns about its axis
    # in the frame before the slot-1 joint: undo that joint to get it.
    q_ext = jnp.concatenate([jnp.zeros((geom.n_arm,), jnp.float32), q_hand.astype(jnp.float32),
                             jnp.zeros((1,), jnp.float32)])
    angle1 = q_ext[geom.jnt_q[body, 1]] - geom.jnt_ref[body, 1]
    h1 = _hinge(geom.jnt_axis[body, 1], geom.jnt_anchor[body, 1], angle1)
    frame = jnp.where((slot == 0)[:, None], se3.pose_compose(poses[body], se3.pose_inverse(h1)),
                      poses[body])
    axis = se3.quat_rotate(frame[:, 3:], geom.jnt_axis[body, slot])  # [NJ, 3]
    anchor = se3.quat_rotate(frame[:, 3:], geom.jnt_anchor[body, slot]) + frame[:, :3]
    link = poses[geom.link_body]
    point = se3.quat_rotate(link[:, 3:], geom.link_point) + link[:, :3]  # [L, 3]
    cols = jnp.cross(axis[None], point[:, None] - anchor[None])  # [L, NJ, 3]
    return jnp.swapaxes(jnp.where(geom.link_joints[..., None], cols, 0.0), -1, -2)


def contact_jacobian(geom: RobotGeometry, q_arm: Array, q_hand: Array) -> Array:
    """``d contact_points / d q_hand``. ``[L, 3, NJ]``: a force ``f [3]`` on link ``l`` gives
    hand joint torques ``J[l].T @ f``. (The geometric Jacobian, equal to ``jax.jacfwd`` of
    :func:`contact_points` but one FK instead of NJ.)"""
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
    q_ext = jnp.concatenate([q_arm.astype(jnp.float32),
                             jnp.zeros((geom.n_hand + 1,), jnp.float32)])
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
    """Geometric Jacobian ``[6, n_arm]`` (linear; angular, world frame) of the wrist origin, from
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
            # Redundancy (n_arm > 6 joints, 6 constraints): pull towards q_rest inside the
            # null space.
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
      q_init: ``[A, n_arm]`` or ``[n_arm]`` starting arm joints (rad).
      iters: DLS iterations (static).
      damping: DLS damping lambda (m); larger is slower but steadier.
      null_gain: per-iteration pull towards ``q_rest`` in the Jacobian's null space.
      q_rest: ``[n_arm]`` or ``[A, n_arm]`` rest posture for the null-space pull; default
        ``q_init``.
      max_step: per-iteration clip of the position (m) and rotation (rad) error.
      pos_tol, rot_tol: success thresholds (m, rad): 1 mm and 1 degree by default.

    Returns:
      ``q [A, n_arm]`` (always finite and within limits), ``ok [A]`` bool (residual within both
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
    q_init = jnp.broadcast_to(jnp.asarray(q_init, jnp.float32), (n, geom.n_arm))
    q_rest = q_init if q_rest is None else jnp.broadcast_to(
        jnp.asarray(q_rest, jnp.float32), (n, geom.n_arm))
    q_init = jnp.clip(q_init, geom.arm_lower, geom.arm_upper)
    return _solve_ik(geom, target_wrist, q_init, q_rest, iters=int(iters), damping=float(damping),
                     null_gain=float(null_gain), max_step=tuple(float(v) for v in max_step),
                     pos_tol=float(pos_tol), rot_tol=float(rot_tol))


def default_arm_posture() -> Array:
    """The built-in arm's "ready" posture (rad) with the hand in front of the base, palm down
    (``nbpe.robot.description.BUILTIN_READY_ARM``). ``[7]``."""
    return jnp.asarray([0.0, 0.6, 0.0, 1.2, 0.0, 0.9, 0.0], jnp.float32)


def ready_posture(geom: RobotGeometry) -> Array:
    """The robot's "ready" arm posture (rad), the IK seed of ``nbpe.actions``: its MJCF's
    ``nbpe_ready_arm`` (:mod:`nbpe.robot.description`). ``[n_arm]``."""
    return jnp.asarray(geom.description.ready_arm, jnp.float32)
