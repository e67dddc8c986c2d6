"""Metropolis-Hastings proposals: data-driven jumps (a model point + normal aligned with a scene
point + normal, principal curvature directions from smoothed normals) and local SE(3)
perturbations."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nbpe import se3
from nbpe.prior.config import PriorConfig

Array = jax.Array


def _quat_between(u: Array, v: Array) -> Array:
    """Shortest-arc rotation taking unit vector ``u [3]`` to ``v [3]``. ``[4]`` wxyz."""
    c = jnp.dot(u, v)
    axis = jnp.cross(u, v)
    # Antiparallel: rotate by pi about any axis perpendicular to u.
    helper = jnp.where(jnp.abs(u[0]) < 0.9, jnp.array([1.0, 0.0, 0.0]),
                       jnp.array([0.0, 1.0, 0.0]))
    perp = jnp.cross(u, helper)
    q_anti = jnp.concatenate([jnp.zeros((1,)), perp / jnp.linalg.norm(perp)])
    q = jnp.concatenate([jnp.reshape(1.0 + c, (1,)), axis])
    q = q / jnp.maximum(jnp.linalg.norm(q), 1e-12)
    return jnp.where(c < -1.0 + 1e-6, q_anti, q)


def smooth_normals(points: Array, normals: Array, valid: Array, radius: Array) -> Array:
    """Re-estimate scene normals by weighted PCA of neighbouring points.

    Depth-image normals from adjacent pixels are noisy; the normal of the plane fitted to the
    neighbours within ``~radius`` (Gaussian weights; only neighbours whose normals face the
    same side, so the two sides of a thin wall stay apart) is far steadier. The sign follows
    the input normal (towards the sensor).

    Args:
      points, normals: ``[K, 3]`` world frame; valid: ``[K]`` bool; radius: width (m).
    Returns:
      ``[K, 3]`` unit normals (input normals where a point has fewer than 3 neighbours' worth
      of weight, and zeros where invalid).
    """
    d2 = jnp.sum(jnp.square(points[:, None, :] - points[None, :, :]), axis=-1)
    agree = (normals @ normals.T) > 0.0
    w = jnp.exp(-0.5 * d2 / jnp.square(radius)) * (agree & valid[None, :] & valid[:, None])
    s_w = jnp.sum(w, axis=1)
    mean = (w @ points) / jnp.maximum(s_w, 1e-12)[:, None]
    pp = (points[:, :, None] * points[:, None, :]).reshape(-1, 9)
    cov = (w @ pp).reshape(-1, 3, 3) / jnp.maximum(s_w, 1e-12)[:, None, None] \
        - mean[:, :, None] * mean[:, None, :]
    _, evecs = jnp.linalg.eigh(cov)
    n = evecs[:, :, 0]
    n = jnp.where(jnp.sum(n * normals, axis=-1, keepdims=True) < 0, -n, n)
    n = jnp.where((s_w >= 3.0)[:, None], n, normals)
    return jnp.where(valid[:, None], n, 0.0)


def principal_directions(points: Array, normals: Array, valid: Array,
                         radius: Array) -> tuple[Array, Array]:
    """Direction of strongest normal change at each surface point, and how distinct it is.

    The tangent-projected scatter of neighbour normals ``sum_j w_ij (n_j - n_i)(n_j - n_i)^T``
    (Gaussian weights of width ``radius``, neighbours with ``n_i . n_j > 0`` only, so the
    opposite side of a thin wall does not count) has its top eigenvector along the direction
    of maximum curvature (around a cylinder, perpendicular to its axis).

    Args:
      points, normals: ``[K, 3]``; valid: ``[K]`` bool; radius: neighbourhood width (m).
    Returns:
      ``dirs [K, 3]`` unit tangent directions (sign arbitrary) and ``aniso [K]`` in
      ``[0, 1]``: ``(l1 - l2) / (l1 + l2)`` of the two tangent eigenvalues (0 on planes and
      spheres, ~1 on cylinders and edges).
    """
    d2 = jnp.sum(jnp.square(points[:, None, :] - points[None, :, :]), axis=-1)
    agree = (normals @ normals.T) > 0.0
    w = jnp.exp(-0.5 * d2 / jnp.square(radius)) * (agree & valid[None, :] & valid[:, None])
    nn = (normals[:, :, None] * normals[:, None, :]).reshape(-1, 9)
    s_w = jnp.sum(w, axis=1)
    s_n = w @ normals
    s_nn = (w @ nn).reshape(-1, 3, 3)
    n = normals
    scatter = (s_nn - n[:, :, None] * s_n[:, None, :] - s_n[:, :, None] * n[:, None, :]
               + s_w[:, None, None] * n[:, :, None] * n[:, None, :])
    proj = jnp.eye(3) - n[:, :, None] * n[:, None, :]
    scatter = proj @ scatter @ proj
    evals, evecs = jnp.linalg.eigh(scatter)
    l1, l2 = evals[:, 2], evals[:, 1]
    aniso = jnp.clip((l1 - l2) / jnp.maximum(l1 + l2, 1e-12), 0.0, 1.0)
    aniso = jnp.where(valid & (l1 > 1e-12), aniso, 0.0)
    return evecs[:, :, 2], aniso


def _normal_from_uniform(u: Array) -> Array:
    """Standard normal draws from uniforms in ``(0, 1)`` (inverse CDF)."""
    return jax.scipy.special.ndtri(jnp.clip(u, 1e-7, 1.0 - 1e-7))


def _jump(u: Array, model: tuple, scene: tuple, config: PriorConfig) -> Array:
    """Data-driven proposal: a pose putting a random model point on a random valid scene point
    with matching normals. ``[7]``.

    The angle about the normal aligns the two points' principal directions (either sign,
    jittered by ``jump_jitter``) when both are distinct (``aniso > frame_aniso``) and a coin
    with probability ``p_frame`` says so; otherwise it is uniform.

    Args:
      u: ``[6]`` uniforms in ``[0, 1)`` (the draws; one PRNG call serves many jumps).
      model: ``(points, normals, dirs, aniso)`` of the model, object frame.
      scene: ``(points, normals, dirs, aniso, valid)`` from :func:`prepare_scene` (usable
        points first) and :func:`principal_directions`.
    """
    m_pts, m_nrm, m_dir, m_aniso = model
    s_pts, s_nrm, s_dir, s_aniso, s_valid = scene
    n_valid = jnp.maximum(jnp.sum(s_valid), 1)
    i = jnp.minimum((u[0] * m_pts.shape[0]).astype(jnp.int32), m_pts.shape[0] - 1)
    j = jnp.minimum((u[1] * n_valid).astype(jnp.int32), n_valid - 1)
    nb = s_nrm[j] / jnp.maximum(jnp.linalg.norm(s_nrm[j]), 1e-12)
    na = m_nrm[i] / jnp.maximum(jnp.linalg.norm(m_nrm[i]), 1e-12)
    q_align = _quat_between(na, nb)
    # Angle about nb that takes the model's (aligned) principal direction onto the scene's.
    da = se3.quat_rotate(q_align, m_dir[i])
    frame_theta = jnp.arctan2(jnp.dot(nb, jnp.cross(da, s_dir[j])), jnp.dot(da, s_dir[j]))
    frame_theta = (frame_theta + jnp.pi * (u[2] < 0.5)
                   + config.jump_jitter * _normal_from_uniform(u[3]))
    use_frame = ((u[4] < config.p_frame)
                 & (m_aniso[i] > config.frame_aniso) & (s_aniso[j] > config.frame_aniso))
    theta = jnp.where(use_frame, frame_theta, jnp.pi * (2.0 * u[5] - 1.0))
    q = se3.quat_normalize(se3.quat_mul(se3.quat_from_axis_angle(nb, theta), q_align))
    t = s_pts[j] - se3.quat_rotate(q, m_pts[i])
    return se3.make_pose(t, q)


def _perturb(pose: Array, z: Array, sigma_pos: Array, sigma_rot: Array) -> Array:
    """``se3.perturb`` from given standard normal draws ``z [6]``: world-axis position noise,
    body-axis rotation noise. ``[7]``."""
    q = se3.quat_mul(se3.quaternion(pose), se3.quat_from_rotvec(sigma_rot * z[3:]))
    return se3.make_pose(se3.position(pose) + sigma_pos * z[:3], se3.quat_normalize(q))
