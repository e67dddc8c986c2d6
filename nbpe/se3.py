"""Rigid poses in SE(3): position + unit quaternion in MuJoCo's **wxyz** order.

A pose is a ``[..., 7]`` array ``(x, y, z, qw, qx, qy, qz)`` in metres. A pose ``T`` maps
points from the body frame to the world frame: ``p_world = R(q) p_body + t``.
Every function broadcasts over leading batch dimensions and is safe under ``jit``/``vmap``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

Array = jax.Array

_EPS = 1e-12


def identity_pose(shape: tuple[int, ...] = ()) -> Array:
    """Identity pose(s). Returns ``[*shape, 7]``."""
    return jnp.broadcast_to(jnp.array([0, 0, 0, 1, 0, 0, 0], jnp.float32), (*shape, 7))


def make_pose(position: Array, quat: Array) -> Array:
    """Stack ``position [..., 3]`` and ``quat [..., 4]`` (wxyz) into ``[..., 7]``."""
    position, quat = jnp.asarray(position), jnp.asarray(quat)
    batch = jnp.broadcast_shapes(position.shape[:-1], quat.shape[:-1])
    return jnp.concatenate(
        [jnp.broadcast_to(position, (*batch, 3)), jnp.broadcast_to(quat, (*batch, 4))], axis=-1
    )


def position(pose: Array) -> Array:
    """Translation part ``[..., 3]``."""
    return pose[..., :3]


def quaternion(pose: Array) -> Array:
    """Rotation part ``[..., 4]`` (wxyz)."""
    return pose[..., 3:7]


def quat_normalize(q: Array) -> Array:
    """Unit quaternion with non-negative w (a canonical sign). ``[..., 4]``."""
    q = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_mul(a: Array, b: Array) -> Array:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``). ``[..., 4]``."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: Array) -> Array:
    """Conjugate (the inverse of a unit quaternion). ``[..., 4]``."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_rotate(q: Array, v: Array) -> Array:
    """Rotate vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]``."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_to_mat(q: Array) -> Array:
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions ``[..., 4]``."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def mat_to_quat(m: Array) -> Array:
    """Unit quaternions (wxyz, w >= 0) of rotation matrices ``[..., 3, 3]``.

    Uses the largest-pivot branch of Shepperd's method so it is accurate for every rotation.
    """
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    cands = jnp.stack(
        [
            jnp.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                       m[..., 1, 0] - m[..., 0, 1]], -1),
            jnp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22,
                       m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            jnp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                       1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1]], -1),
            jnp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                       m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    pivots = jnp.stack([trace, m00, m11, m22], -1)
    best = jnp.argmax(pivots, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return quat_normalize(q)


def quat_from_axis_angle(axis: Array, angle: Array) -> Array:
    """Quaternions for rotations by ``angle [...]`` (rad) about ``axis [..., 3]``."""
    axis = axis / jnp.maximum(jnp.linalg.norm(axis, axis=-1, keepdims=True), _EPS)
    half = 0.5 * jnp.asarray(angle)[..., None]
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * axis], axis=-1)


def quat_from_rotvec(rotvec: Array) -> Array:
    """Exponential map: rotation vectors ``[..., 3]`` (rad) to unit quaternions ``[..., 4]``.

    Smooth at zero (Taylor branch), so it is safe to differentiate.
    """
    theta2 = jnp.sum(rotvec * rotvec, axis=-1, keepdims=True)
    small = theta2 < 1e-8
    safe = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe)
    s = jnp.where(small, 0.5 - theta2 / 48.0, jnp.sin(0.5 * theta) / theta)
    c = jnp.where(small, 1.0 - theta2 / 8.0, jnp.cos(0.5 * theta))
    return jnp.concatenate([c, s * rotvec], axis=-1)


def quat_to_rotvec(q: Array) -> Array:
    """Logarithm map: unit quaternions ``[..., 4]`` to rotation vectors ``[..., 3]`` (rad)."""
    q = quat_normalize(q)
    v = q[..., 1:]
    s = jnp.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    small = s < 1e-7
    scale = jnp.where(small, 2.0, angle / jnp.where(small, 1.0, s))
    return scale * v


def quat_angle(a: Array, b: Array) -> Array:
    """Geodesic angle (rad, in [0, pi]) between rotations ``a`` and ``b`` ``[..., 4]``."""
    # atan2 of the relative rotation's vector and scalar parts: accurate near 0 in float32,
    # where arccos of the dot product loses about 1e-3 rad.
    rel = quat_mul(quat_conj(a), b)
    return 2.0 * jnp.arctan2(jnp.linalg.norm(rel[..., 1:], axis=-1), jnp.abs(rel[..., 0]))


def pose_compose(a: Array, b: Array) -> Array:
    """``a ∘ b``: first ``b`` then ``a`` (``p -> a(b(p))``). ``[..., 7]``."""
    qa, qb = quaternion(a), quaternion(b)
    return make_pose(position(a) + quat_rotate(qa, position(b)), quat_mul(qa, qb))


def pose_inverse(a: Array) -> Array:
    """Inverse pose. ``[..., 7]``."""
    qi = quat_conj(quaternion(a))
    return make_pose(-quat_rotate(qi, position(a)), qi)


def pose_apply(pose: Array, points: Array) -> Array:
    """Map body-frame ``points [..., N, 3]`` by ``pose [..., 7]`` to ``[..., N, 3]``."""
    q = quaternion(pose)[..., None, :]
    return quat_rotate(q, points) + position(pose)[..., None, :]


def pose_rotate(pose: Array, vectors: Array) -> Array:
    """Rotate body-frame direction ``vectors [..., N, 3]`` (no translation)."""
    return quat_rotate(quaternion(pose)[..., None, :], vectors)


def pose_to_matrix(pose: Array) -> Array:
    """Homogeneous matrices ``[..., 4, 4]``."""
    r = quat_to_mat(quaternion(pose))
    t = position(pose)[..., :, None]
    top = jnp.concatenate([r, t], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0, 0, 0, 1], pose.dtype), (*pose.shape[:-1], 1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def matrix_to_pose(m: Array) -> Array:
    """Poses ``[..., 7]`` of homogeneous matrices ``[..., 4, 4]``."""
    return make_pose(m[..., :3, 3], mat_to_quat(m[..., :3, :3]))


def random_quat(key: Array, shape: tuple[int, ...] = ()) -> Array:
    """Uniformly distributed unit quaternions (Shoemake), ``[*shape, 4]``."""
    u1, u2, u3 = jax.random.uniform(key, (3, *shape))
    a, b = jnp.sqrt(1.0 - u1), jnp.sqrt(u1)
    t2, t3 = 2 * jnp.pi * u2, 2 * jnp.pi * u3
    q = jnp.stack([b * jnp.cos(t3), a * jnp.sin(t2), a * jnp.cos(t2), b * jnp.sin(t3)], -1)
    return quat_normalize(q)


def perturb(pose: Array, *, key: Array, sigma_pos: float, sigma_rot: float) -> Array:
    """Right-perturb poses by Gaussian noise: position (m) in world axes, rotation (rad) about
    body axes. ``[..., 7]``."""
    kp, kr = jax.random.split(key)
    dp = sigma_pos * jax.random.normal(kp, pose.shape[:-1] + (3,))
    dr = sigma_rot * jax.random.normal(kr, pose.shape[:-1] + (3,))
    q = quat_normalize(quat_mul(quaternion(pose), quat_from_rotvec(dr)))
    return make_pose(position(pose) + dp, q)


def pose_error(a: Array, b: Array) -> tuple[Array, Array]:
    """Position error (m) and rotation error (rad) between poses ``[..., 7]``."""
    return jnp.linalg.norm(position(a) - position(b), axis=-1), quat_angle(
        quaternion(a), quaternion(b)
    )


def quat_average(q: Array, weights: Array) -> Array:
    """Weighted average rotation (Markley et al. 2007): principal eigenvector of
    ``sum_i w_i q_i q_i^T``. ``q: [N, 4]``, ``weights: [N]`` (non-negative) -> ``[4]``."""
    m = jnp.einsum("n,ni,nj->ij", weights, q, q)
    _, vecs = jnp.linalg.eigh(m)
    return quat_normalize(vecs[:, -1])


# --------------------------------------------------------------------------------------------
# Symmetry-aware errors (BOP-style): the error between two poses of a symmetric object is the
# smallest error over the poses that look identical.


@dataclasses.dataclass(frozen=True, eq=False)
class Symmetry:
    """Proper rotational symmetries of a rigid object (see ``nbpe.objects.symmetries``).

    A symmetry is a rotation ``S`` about the fixed point ``center`` (object frame) that maps the
    object's surface onto itself: ``p -> S (p - c) + c``. Poses ``T`` and ``T ∘ g`` then show the
    same surface; ``g`` has rotation ``S`` and translation ``c - S c``.

    Attributes:
      quats: ``[K, 4]`` wxyz (w >= 0), float64, the discrete symmetries, ``quats[0]`` the
        identity. With a continuous symmetry (``axis`` set) only those that map the axis to a
        different direction are kept (identity, and a flip ``S u = -u`` if the object has one):
        rotations about the axis are already covered.
      axis: ``[3]`` unit vector (object frame) the object is a body of revolution about, through
        ``center``; None if it is not one.
      center: ``[3]`` m, object frame, the point every symmetry fixes (the volume centroid).
      tol: m, the surface-distance threshold the symmetries were accepted with.
      residuals: ``[K]`` m, mean surface distance of each accepted discrete symmetry.
    """

    quats: np.ndarray
    axis: np.ndarray | None
    center: np.ndarray
    tol: float = 0.0
    residuals: np.ndarray | None = None

    @property
    def order(self) -> int:
        """Number of discrete symmetries K (1 = only the identity)."""
        return int(self.quats.shape[0])

    @property
    def is_trivial(self) -> bool:
        """True if the object has no symmetry besides the identity."""
        return self.order == 1 and self.axis is None


def rotation_error_sym(q_true: Array, q_est: Array, symmetry: Symmetry) -> Array:
    """Rotation error (rad, in [0, pi]) modulo the object's symmetries.

    Discrete symmetries ``S_k``: ``min_k angle(q_true * s_k, q_est)``. With a continuous
    symmetry about ``u`` (object frame): ``min_k angle(R_true S_k u, R_est u)``, the angle between
    the object's axis under the two rotations, i.e. the error ignoring rotation about ``u``
    (the geodesic distance to the nearest rotation of the set ``R_true S_k Rot(u, theta)``).

    Args:
      q_true, q_est: ``[..., 4]`` wxyz unit quaternions (broadcast against each other).
      symmetry: from ``nbpe.objects.symmetries``.
    Returns:
      ``[...]`` angles, rad.
    """
    q_true, q_est = jnp.asarray(q_true), jnp.asarray(q_est)
    dtype = jnp.result_type(q_true, q_est, jnp.float32)
    s = jnp.asarray(symmetry.quats, dtype)  # [K, 4]
    q_sym = quat_mul(q_true[..., None, :], s)  # [..., K, 4]
    if symmetry.axis is None:
        return jnp.min(quat_angle(q_sym, q_est[..., None, :]), axis=-1)
    u = jnp.asarray(symmetry.axis, dtype)
    a = quat_rotate(q_sym, u)  # [..., K, 3]
    b = quat_rotate(q_est, u)[..., None, :]
    # atan2(|a x b|, a . b): accurate near 0 and pi, unlike arccos.
    ang = jnp.arctan2(jnp.linalg.norm(jnp.cross(a, b), axis=-1), jnp.sum(a * b, axis=-1))
    return jnp.min(ang, axis=-1)


def pose_error_sym(a: Array, b: Array, symmetry: Symmetry) -> tuple[Array, Array]:
    """Symmetry-aware position error (m) and rotation error (rad) between poses ``[..., 7]``.

    The position error is the distance between the two poses' images of the symmetry centre
    (the volume centroid), which every symmetry fixes; the origin of the object frame (the base
    centre) is not fixed by e.g. a box's upside-down flip, so ``pose_error``'s position term is
    not symmetry-invariant. The rotation error is :func:`rotation_error_sym` with ``a`` the
    truth. Returns two ``[...]`` arrays.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    c = jnp.asarray(symmetry.center, jnp.result_type(a, b, jnp.float32))
    pa = position(a) + quat_rotate(quaternion(a), c)
    pb = position(b) + quat_rotate(quaternion(b), c)
    return (jnp.linalg.norm(pa - pb, axis=-1),
            rotation_error_sym(quaternion(a), quaternion(b), symmetry))


def adds(points: ArrayLike, pose_true: ArrayLike, pose_est: ArrayLike) -> float:
    """ADD-S (Hinterstoisser et al. 2012; BOP): symmetric average closest-point distance, m.

    ``mean_i min_j |T_est(x_i) - T_true(x_j)|`` over the model points ``x``: each point of the
    model placed by the estimate is matched to the closest point of the model placed by the
    truth, so an estimate that differs by a symmetry of the object scores ~0 (up to the point
    spacing). Computed in float64 with a k-d tree (not jit-able).

    Args:
      points: ``[P, 3]`` model points, object frame, m (e.g. ``sample_surface(obj).points``).
      pose_true, pose_est: ``[7]`` poses (position, wxyz).
    Returns:
      The distance in metres.
    """
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    x = np.asarray(points, np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise ValueError(f"adds: points must be [P, 3] with P >= 1, got {x.shape}")

    def place(pose: ArrayLike) -> np.ndarray:
        pose = np.asarray(pose, np.float64)
        # scipy takes xyzw; float64 throughout (jnp here would be float32).
        return Rotation.from_quat(pose[[4, 5, 6, 3]]).apply(x) + pose[:3]

    dist, _ = cKDTree(place(pose_true)).query(place(pose_est), k=1)
    return float(np.mean(dist))
