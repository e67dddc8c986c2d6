"""How concentrated a belief is, modulo the object's symmetries: the weighted pose spread, the
stop rule "the pose is known" on it, and the weight within a tolerance of one pose."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import se3
from nbpe.belief.particles import Belief, _weights
from nbpe.types import pytree_dataclass

Array = jax.Array



@pytree_dataclass
class PoseSpread:
    """How far apart a belief's weighted hypotheses are, modulo the object's symmetries.

    Attributes:
      position: m, weighted RMS distance of the hypotheses' centroids (the symmetry centre in
        the world, which every symmetry fixes) from their weighted mean.
      rotation_deg: degrees, weighted RMS symmetric rotation distance between hypotheses,
        ``sqrt(1/2 sum_ij w_i w_j d_ij^2)`` (for a Euclidean distance this is the RMS distance
        to the mean; pairwise, it needs no mean rotation, which modulo symmetries is not
        defined).
    """

    position: Array
    rotation_deg: Array


@dataclasses.dataclass(frozen=True)
class SpreadCriterion:
    """Stop rule "the pose is known": the belief's :class:`PoseSpread` is below both bounds.

    The weight entropy does not say this: hypotheses that are near duplicates of one pose
    share the weight and keep the entropy high although every one of them is right.

    Attributes:
      position: m, bound on :attr:`PoseSpread.position`.
      rotation_deg: degrees, bound on :attr:`PoseSpread.rotation_deg`.
    """

    position: float = 0.0025
    rotation_deg: float = 2.5

    def __post_init__(self) -> None:
        for name in ("position", "rotation_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v > 0):
                raise ValueError(f"SpreadCriterion.{name} must be a positive finite number, "
                                 f"got {v!r}")

    def met(self, spread: PoseSpread) -> bool:
        """True when both spreads are below their bounds (Python level)."""
        return bool(float(spread.position) < self.position
                    and float(spread.rotation_deg) < self.rotation_deg)


def _pairwise_rotation(q: Array, quats: Array, axis: Array, has_axis: Array) -> Array:
    """``[H, H]`` rad: symmetric rotation distances between unit quaternions ``q [H, 4]`` (as
    ``se3.rotation_error_sym``, the discrete and the axial form at once)."""
    q_sym = se3.quat_mul(q[:, None, :], quats[None])                 # [H, K, 4]
    rel = se3.quat_mul(se3.quat_conj(q_sym)[:, None], q[None, :, None])  # [H, H, K, 4]
    ang_discrete = 2.0 * jnp.arctan2(jnp.linalg.norm(rel[..., 1:], axis=-1),
                                     jnp.abs(rel[..., 0]))
    a = se3.quat_rotate(q_sym, axis)                                 # [H, K, 3]
    b = se3.quat_rotate(q, axis)                                     # [H, 3]
    ang_axis = jnp.arctan2(jnp.linalg.norm(jnp.cross(a[:, None], b[None, :, None]), axis=-1),
                           jnp.sum(a[:, None] * b[None, :, None], axis=-1))
    return jnp.min(jnp.where(has_axis, ang_axis, ang_discrete), axis=-1)  # [H, H]


@jax.jit
def _pose_spread(poses: Array, log_w: Array, quats: Array, axis: Array, has_axis: Array,
                 center: Array) -> PoseSpread:
    w = _weights(log_w)
    w = jnp.where(jnp.sum(w) > 0, w, jnp.full_like(w, 1.0 / w.shape[0]))
    q = se3.quat_normalize(se3.quaternion(poses))
    c = se3.position(poses) + se3.quat_rotate(q, center)
    mean = jnp.sum(w[:, None] * c, axis=0)
    pos = jnp.sqrt(jnp.sum(w * jnp.sum(jnp.square(c - mean), axis=-1)))
    d = _pairwise_rotation(q, quats, axis, has_axis)
    rot = jnp.sqrt(jnp.maximum(0.5 * jnp.einsum("i,j,ij->", w, w, jnp.square(d)), 0.0))
    return PoseSpread(position=pos, rotation_deg=jnp.degrees(rot))


def pose_spread(belief: Belief, symmetry: se3.Symmetry) -> PoseSpread:
    """Weighted position and rotation spread of the hypotheses modulo ``symmetry``.

    Position: the RMS distance of the hypotheses' world centroids ``t_i + R_i c`` (``c =
    symmetry.center``) from their weighted mean, so a symmetric flip, which moves the
    object-frame origin but not the centroid, adds nothing. Rotation: ``sqrt(1/2 sum_ij w_i
    w_j d_ij^2)`` with ``d_ij`` = :func:`nbpe.se3.rotation_error_sym` between hypotheses ``i``
    and ``j`` (e.g. zero for a bottle turned about its axis, for a box flipped end over end).
    ``O(H^2 K)`` work; a collapsed belief is measured with equal weights.

    Args:
      belief: the belief (``H`` hypotheses).
      symmetry: the object's symmetries (``nbpe.objects.symmetries``).
    Returns:
      :class:`PoseSpread` of scalars (m, degrees).
    """
    if not isinstance(belief, Belief):
        raise ValueError(f"pose_spread: belief must be a Belief, got {type(belief).__name__}")
    if not isinstance(symmetry, se3.Symmetry):
        raise ValueError(f"pose_spread: symmetry must be an nbpe.se3.Symmetry, got "
                         f"{type(symmetry).__name__}")
    has_axis = symmetry.axis is not None
    axis = symmetry.axis if has_axis else (0.0, 0.0, 1.0)
    return _pose_spread(belief.poses, belief.log_w, jnp.asarray(symmetry.quats, jnp.float32),
                        jnp.asarray(axis, jnp.float32), jnp.asarray(has_axis),
                        jnp.asarray(symmetry.center, jnp.float32))


@jax.jit
def _mass_within(poses: Array, log_w: Array, pose: Array, quats: Array, axis: Array,
                 has_axis: Array, center: Array, position: Array, rotation: Array) -> Array:
    w = _weights(log_w)
    pos_err, rot_d = se3.pose_error_sym(pose[None], poses, se3.Symmetry(
        quats=quats, axis=None, center=center))
    q_sym = se3.quat_mul(se3.quaternion(pose)[None], quats)          # [K, 4]
    a = se3.quat_rotate(q_sym, axis)                                 # [K, 3]
    b = se3.quat_rotate(se3.quaternion(poses), axis)                 # [H, 3]
    rot_a = jnp.min(jnp.arctan2(jnp.linalg.norm(jnp.cross(a[None], b[:, None]), axis=-1),
                                jnp.sum(a[None] * b[:, None], axis=-1)), axis=-1)
    rot = jnp.where(has_axis, rot_a, rot_d)
    return jnp.sum(jnp.where((pos_err <= position) & (rot <= rotation), w, 0.0))


def mass_within(belief: Belief, pose: Array, symmetry: se3.Symmetry, *, position: float,
                rotation_deg: float) -> Array:
    """Weight of the hypotheses within ``position`` (m, at the centroid) and ``rotation_deg``
    of ``pose [7]`` modulo ``symmetry`` (the errors of :func:`nbpe.se3.pose_error_sym`).

    Unlike :func:`pose_spread`, which a little weight on a distant pose (another handle
    angle) raises quadratically, this says how much of the belief agrees with one estimate,
    e.g. ``mass_within(b, best_pose(b), sym, position=0.005, rotation_deg=5)``. Scalar in
    ``[0, 1]`` (0 if collapsed).
    """
    if not isinstance(belief, Belief):
        raise ValueError(f"mass_within: belief must be a Belief, got {type(belief).__name__}")
    if not isinstance(symmetry, se3.Symmetry):
        raise ValueError(f"mass_within: symmetry must be an nbpe.se3.Symmetry, got "
                         f"{type(symmetry).__name__}")
    if np.shape(pose) != (7,):
        raise ValueError(f"mass_within: pose must be [7], got {np.shape(pose)}")
    has_axis = symmetry.axis is not None
    axis = symmetry.axis if has_axis else (0.0, 0.0, 1.0)
    return _mass_within(belief.poses, belief.log_w, jnp.asarray(pose, jnp.float32),
                        jnp.asarray(symmetry.quats, jnp.float32),
                        jnp.asarray(axis, jnp.float32), jnp.asarray(has_axis),
                        jnp.asarray(symmetry.center, jnp.float32),
                        jnp.asarray(position, jnp.float32),
                        jnp.asarray(np.radians(rotation_deg), jnp.float32))


def _heaviest_ball(poses: Array, log_w: Array, quats: Array, axis: Array, has_axis: Array,
                   center: Array, position: Array, rotation: Array) -> tuple:
    """The hypothesis ``i`` whose ball (``position`` m at the centroid, ``rotation`` rad,
    modulo the symmetries) holds the most weight: ``(i, mass [H], close [H, H], w [H],
    q [H, 4] unit, c [H, 3] world centroids)``. Equal masses go to the heavier centre; a
    collapsed belief to the first slot."""
    w = _weights(log_w)
    q = se3.quat_normalize(se3.quaternion(poses))
    c = se3.position(poses) + se3.quat_rotate(q, center)
    pos_d = jnp.linalg.norm(c[:, None] - c[None], axis=-1)
    close = (pos_d <= position) & (_pairwise_rotation(q, quats, axis, has_axis) <= rotation)
    mass = close.astype(w.dtype) @ w
    i = jnp.argmax(jnp.where(w > 0, mass + 1e-6 * w, -1.0))
    return i, mass, close, w, q, c


def _ball_args(name: str, belief: Belief, symmetry: se3.Symmetry, position: float,
               rotation_deg: float) -> tuple:
    """Checked arguments of the ball estimators, as the jitted functions take them."""
    if not isinstance(belief, Belief):
        raise ValueError(f"{name}: belief must be a Belief, got {type(belief).__name__}")
    if not isinstance(symmetry, se3.Symmetry):
        raise ValueError(f"{name}: symmetry must be an nbpe.se3.Symmetry, got "
                         f"{type(symmetry).__name__}")
    if not (position > 0 and rotation_deg > 0):
        raise ValueError(f"{name}: position and rotation_deg must be positive, got "
                         f"{position}, {rotation_deg}")
    has_axis = symmetry.axis is not None
    axis = symmetry.axis if has_axis else (0.0, 0.0, 1.0)
    return (belief.poses, belief.log_w, jnp.asarray(symmetry.quats, jnp.float32),
            jnp.asarray(axis, jnp.float32), jnp.asarray(has_axis),
            jnp.asarray(symmetry.center, jnp.float32), jnp.asarray(position, jnp.float32),
            jnp.asarray(np.radians(rotation_deg), jnp.float32))


@jax.jit
def _densest(*args: Array) -> tuple[Array, Array]:
    i, mass, *_ = _heaviest_ball(*args)
    return args[0][i], mass[i]


def densest_pose(belief: Belief, symmetry: se3.Symmetry, *, position: float = 0.005,
                 rotation_deg: float = 5.0) -> tuple[Array, Array]:
    """The hypothesis with the most weight within ``position`` (m, at the centroid) and
    ``rotation_deg`` of it, modulo ``symmetry``, and that weight.

    The highest single weight (:func:`nbpe.belief.best_pose`) picks one particle out of a
    flat belief by a whisker, often from a thin outlying mode; the centre of the heaviest
    ball of the tolerance maximises the belief's probability that the estimate is within the
    tolerance of the truth (over the hypotheses as centres). ``O(H^2 K)`` work.

    Returns:
      ``(pose [7], mass [])``.
    """
    return _densest(*_ball_args("densest_pose", belief, symmetry, position, rotation_deg))


@jax.jit
def _mode_mean(*args: Array) -> Array:
    quats, has_axis, center = args[2], args[4], args[5]
    i, _, close, w, q, c = _heaviest_ball(*args)
    wm = jnp.where(close[i], w, 0.0)
    wm = jnp.where(jnp.sum(wm) > 0, wm, jnp.zeros_like(wm).at[i].set(1.0))
    wm = wm / jnp.sum(wm)
    # Each member's rotation as the symmetric copy nearest the mode's centre, sign-aligned.
    cand = se3.quat_mul(q[:, None, :], quats[None])                  # [H, K, 4]
    dots = jnp.abs(jnp.sum(cand * q[i][None, None], axis=-1))        # [H, K]
    best = jnp.take_along_axis(cand, jnp.argmax(dots, axis=1)[:, None, None], axis=1)[:, 0]
    best = best * jnp.sign(jnp.sum(best * q[i][None], axis=-1, keepdims=True) + 1e-12)
    q_mean = se3.quat_normalize(jnp.sum(wm[:, None] * best, axis=0))
    # About a symmetry axis the turn is arbitrary: keep the centre's rotation there.
    q_mean = jnp.where(has_axis, q[i], q_mean)
    c_mean = jnp.sum(wm[:, None] * c, axis=0)
    return se3.make_pose(c_mean - se3.quat_rotate(q_mean, center), q_mean)


def mode_mean_pose(belief: Belief, symmetry: se3.Symmetry, *, position: float = 0.01,
                   rotation_deg: float = 15.0) -> Array:
    """The weighted mean of the belief's heaviest mode: the hypotheses within ``position``
    (m, at the centroid) and ``rotation_deg`` of the hypothesis whose such ball holds the most
    weight, each rotation taken as its symmetric copy nearest that centre (for a body of
    revolution the centre's rotation is kept, the centroids averaged).

    Particles are a few degrees apart after the prior; once the evidence has gathered the
    weight into one mode around the truth, its mean lies closer to the truth than the nearest
    particle. ``[7]``.
    """
    return _mode_mean(*_ball_args("mode_mean_pose", belief, symmetry, position, rotation_deg))
