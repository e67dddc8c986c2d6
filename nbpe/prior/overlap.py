"""Eq. 1's exact overlap score of a pose (Gaussian x von-Mises-Fisher kernels between the moved
model points and the scene points), the table penalty, and the scene the prior scores
against (:func:`prepare_scene`)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from nbpe import se3
from nbpe.prior.config import PriorConfig
from nbpe.types import DepthView

Array = jax.Array


# Added inside the log of the overlap so a pose far from every scene point has a finite score
# (log(1e-12) ~ -27.6) and MH ratios between two such poses are 0, not NaN.
_SCORE_FLOOR = 1e-12


def object_extent_of(points: Array) -> Array:
    """Largest edge (m) of the axis-aligned bounding box of ``points [P, 3]``. Scalar."""
    return jnp.max(jnp.max(points, axis=0) - jnp.min(points, axis=0))


def _log_overlap(world_pts: Array, world_nrm: Array, scene_pts: Array, scene_nrm: Array,
                 scene_valid: Array, sigma: Array, kappa: Array, form: str) -> Array:
    """Exact log of mean_m phi_B(world_pts[m], world_nrm[m]); ``[M, 3]`` vs ``[N, 3]``.

    ``form`` is ``PriorConfig.overlap_form``. ``"fused"``: one elementwise expression reduced
    over N, so XLA fuses it without materialising the ``[M, N]`` kernel matrix in the forward
    pass (the coordinate sums nest inside the sum over N). ``"matmul"``: the squared
    distances and the normals' dot products as matrix products (``|a|^2 + |b|^2 - 2 a.b`` of
    points centred on the moved model's mean, so the cancellation error stays ~1e-9 m^2 near
    the object), then one reduction.
    """
    if form == "matmul":
        centre = jnp.mean(world_pts, axis=0)
        a, b = world_pts - centre, scene_pts - centre
        # HIGHEST: a GPU's default float32 matmul may round its inputs to TF32 (10-bit
        # mantissa), ~1e-6 m^2 of error here against sigma^2 ~ 4e-6 m^2.
        full = jax.lax.Precision.HIGHEST
        d2 = jnp.maximum(jnp.sum(a * a, axis=-1)[:, None] + jnp.sum(b * b, axis=-1)[None, :]
                         - 2.0 * jnp.matmul(a, b.T, precision=full), 0.0)
        dots = jnp.matmul(world_nrm, scene_nrm.T, precision=full)
    else:
        d2 = jnp.sum(jnp.square(world_pts[:, None, :] - scene_pts[None, :, :]), axis=-1)
        dots = jnp.sum(world_nrm[:, None, :] * scene_nrm[None, :, :], axis=-1)
    k = jnp.exp(-0.5 * d2 / jnp.square(sigma) + kappa * (dots - 1.0))
    k = jnp.where(scene_valid[None, :], k, 0.0)
    n_valid = jnp.maximum(jnp.sum(scene_valid), 1)
    density = jnp.sum(k, axis=-1) / n_valid
    return jnp.log(jnp.mean(density) + _SCORE_FLOOR)


def _table_penalty(pose: Array, support: Array, config: PriorConfig) -> Array:
    """Smooth penalty for a pose that sinks into (or, with ``table_rest``, floats above) the
    table. ``support [P, 3]``: model points, object frame. Scalar.

    Squared hinges, so the refinement gets a gradient: the mean over points sunk deeper than
    the tolerance, and the lowest point's height above the tolerance.
    """
    if not config.table_constraint:
        return jnp.zeros((), jnp.float32)
    # Only the heights are needed: z = (R p)_z + t_z.
    r_z = se3.quat_to_mat(se3.quaternion(pose))[2]
    z = support @ r_z + pose[2]
    tol = config.table_tolerance
    sink = jnp.mean(jnp.square(jax.nn.relu((config.table_z - tol - z) / tol)))
    penalty = config.table_weight * sink
    if config.table_rest:
        lift = jax.nn.relu((jnp.min(z) - config.table_z - tol) / tol)
        penalty = penalty + config.table_weight * jnp.square(lift)
    return penalty


def _score(pose: Array, model_pts: Array, model_nrm: Array, scene_pts: Array, scene_nrm: Array,
           scene_valid: Array, sigma: Array, kappa: Array, config: PriorConfig,
           support: Array) -> Array:
    world_pts = se3.pose_apply(pose, model_pts)
    world_nrm = se3.pose_rotate(pose, model_nrm)
    return (_log_overlap(world_pts, world_nrm, scene_pts, scene_nrm, scene_valid, sigma, kappa,
                         config.overlap_form)
            - _table_penalty(pose, support, config))


def overlap_score(pose: Array, model_pts: Array, model_nrm: Array, scene_pts: Array,
                  scene_nrm: Array, scene_valid: Array, config: PriorConfig = PriorConfig(), *,
                  extent: float | Array | None = None, sigma_pos: float | Array | None = None,
                  kappa: float | Array | None = None) -> Array:
    """Exact log of eq. 1's Monte-Carlo estimate for one pose, minus the table penalty.

    Scores exactly the scene it is given (all ``N`` points, masked by ``scene_valid``);
    :func:`sample_prior` first drops table points and subsamples to a static size with
    :func:`prepare_scene`. Pure, jit-able and differentiable in ``pose``; ``vmap`` it over
    poses.

    Args:
      pose: ``[7]`` position + wxyz quaternion, object -> world.
      model_pts: ``[P, 3]`` model surface points (m), object frame.
      model_nrm: ``[P, 3]`` outward unit normals, object frame.
      scene_pts: ``[N, 3]`` scene points (m), world frame.
      scene_nrm: ``[N, 3]`` unit normals, world frame, oriented towards the sensor (= outward
        for the visible surface).
      scene_valid: ``[N]`` bool, points that count.
      config: bandwidths (the end values unless overridden) and table constraint.
      extent: object size (m) the bandwidth is relative to; default: from ``model_pts``.
      sigma_pos: absolute position bandwidth (m); overrides ``config.sigma_pos_end * extent``.
      kappa: normal kernel concentration; overrides ``config.kappa_end``.
    Returns:
      scalar float32 log-score: ``<= 0`` down to the floor ``log(1e-12)``, minus the penalty.
    """
    model_pts = jnp.asarray(model_pts, jnp.float32)
    if extent is None:
        extent = object_extent_of(model_pts)
    sigma = config.sigma_pos_end * extent if sigma_pos is None else sigma_pos
    kap = config.kappa_end if kappa is None else kappa
    return _score(jnp.asarray(pose, jnp.float32), model_pts,
                  jnp.asarray(model_nrm, jnp.float32), jnp.asarray(scene_pts, jnp.float32),
                  jnp.asarray(scene_nrm, jnp.float32), jnp.asarray(scene_valid, bool),
                  jnp.asarray(sigma, jnp.float32), jnp.asarray(kap, jnp.float32), config,
                  model_pts)


def _scene_mask(view: DepthView, config: PriorConfig) -> Array:
    """``[N]`` bool: valid, finite and (with the table constraint) above the table."""
    finite = (jnp.all(jnp.isfinite(view.points), axis=-1)
              & jnp.all(jnp.isfinite(view.normals), axis=-1))
    mask = jnp.asarray(view.valid, bool) & finite
    if config.table_constraint:
        mask = mask & (view.points[:, 2] > config.table_z + config.table_crop)
    return mask


@functools.partial(jax.jit, static_argnames=("config",))
def prepare_scene(view: DepthView, *, key: Array,
                  config: PriorConfig = PriorConfig()) -> tuple[Array, Array, Array]:
    """The scene the exact score uses: a seeded subsample, without replacement, of
    ``n_scene_points`` usable points (valid, finite, above the table when
    ``table_constraint``).

    Returns ``(points [S, 3], normals [S, 3], valid [S])`` with ``S = min(n_scene_points, N)``;
    the usable points come first; ``valid`` is False in the slots that had to be filled with
    unusable points (fewer usable points than ``S``), which hold zeros.
    """
    mask = _scene_mask(view, config)
    n = view.points.shape[0]
    s = min(config.n_scene_points, n)
    # Gumbel top-k over the usable points = uniform sampling without replacement, static size.
    g = jax.random.gumbel(key, (n,))
    _, idx = jax.lax.top_k(jnp.where(mask, g, -jnp.inf), s)
    valid = mask[idx]
    pts = jnp.where(valid[:, None], view.points[idx], 0.0).astype(jnp.float32)
    nrm = jnp.where(valid[:, None], view.normals[idx], 0.0).astype(jnp.float32)
    return pts, nrm, valid
