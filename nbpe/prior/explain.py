"""The scene->model term: the model surface as discs around its points, tabulated on an
object-frame lattice (:class:`ModelField`), and the share of the scene points it explains at a
pose (:func:`explained_fraction`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nbpe import se3
from nbpe.prior.config import PriorConfig
from nbpe.prior.density import _corners
from nbpe.prior.overlap import object_extent_of
from nbpe.types import pytree_dataclass, static_field

Array = jax.Array


@pytree_dataclass
class ModelField:
    """Distance (m) to the model's surface on an object-frame lattice (the scene->model term).

    The surface is the union of discs (surfels) of radius ``radius`` centred on the model
    points, normal to their normals (:func:`surfel_distance`): the points alone are too sparse
    (a few mm apart) to say whether a scene point lies on the surface between them.

    Attributes:
      lower: ``[3]`` object-frame position (m) of node ``(0, 0, 0)``.
      cell: ``[3]`` node spacing (m) per axis.
      values: ``[G^3]`` distance at the nodes, flat over (x, y, z) in C order.
      grid_size: ``G``, nodes per axis.
    """

    lower: Array
    cell: Array
    values: Array
    grid_size: int = static_field()


def surfel_radius(points: Array, config: PriorConfig = PriorConfig()) -> Array:
    """Disc radius (m) of the model's surfels: ``explain_disc`` times the median distance from a
    model point ``[P, 3]`` to its nearest neighbour. Scalar."""
    pts = jnp.asarray(points, jnp.float32)
    d2 = jnp.sum(jnp.square(pts[:, None, :] - pts[None, :, :]), axis=-1)
    d2 = jnp.where(jnp.eye(pts.shape[0], dtype=bool), jnp.inf, d2)
    nn = jnp.sqrt(jnp.min(d2, axis=1))
    nn = jnp.where(jnp.isfinite(nn), nn, 0.0)  # P = 1: no neighbour
    return config.explain_disc * jnp.median(nn)


def surfel_distance(query: Array, points: Array, normals: Array, radius: Array) -> Array:
    """Distance (m) from each query point ``[K, 3]`` to the union of discs of radius ``radius``
    centred on ``points [P, 3]`` with unit normals ``normals [P, 3]`` (same frame). ``[K]``.

    For one disc, with ``h = n . (y - a)`` and ``t = |(y - a) - h n|``, the distance is
    ``sqrt(h^2 + max(0, t - radius)^2)``; the result is the minimum over discs.
    """
    # As products ([K, 3] x [3, P]) rather than a [K, P, 3] difference: the lattice of
    # :func:`build_model_field` evaluates this at G^3 nodes.
    d2 = (jnp.sum(jnp.square(query), axis=-1)[:, None] + jnp.sum(jnp.square(points), axis=-1)
          - 2.0 * query @ points.T)
    h = query @ normals.T - jnp.sum(points * normals, axis=-1)
    t = jnp.sqrt(jnp.maximum(d2 - jnp.square(h), 0.0))
    return jnp.sqrt(jnp.min(jnp.square(h) + jnp.square(jax.nn.relu(t - radius)), axis=-1))


def build_model_field(points: Array, normals: Array, radius: Array, pad: Array,
                      grid_size: int) -> ModelField:
    """:func:`surfel_distance` on a ``grid_size^3`` lattice spanning the model points'
    bounding box grown by ``pad`` (m) on every side. Inputs in the object frame."""
    g = int(grid_size)
    pts = jnp.asarray(points, jnp.float32)
    nrm = jnp.asarray(normals, jnp.float32)
    lower = jnp.min(pts, axis=0) - pad
    cell = (jnp.max(pts, axis=0) + pad - lower) / (g - 1)
    jk = jnp.stack(jnp.meshgrid(jnp.arange(g), jnp.arange(g), indexing="ij"),
                   axis=-1).reshape(-1, 2).astype(jnp.float32)

    def plane(i):
        ijk = jnp.concatenate([jnp.full((jk.shape[0], 1), i, jnp.float32), jk], axis=-1)
        return surfel_distance(lower + ijk * cell, pts, nrm, radius)

    values = jax.lax.map(plane, jnp.arange(g, dtype=jnp.float32))
    return ModelField(lower=lower, cell=cell, values=values.reshape(-1), grid_size=g)


def _field_distance(query: Array, field: ModelField) -> Array:
    """Trilinear lookup of ``field`` at object-frame points ``[K, 3]``; outside the lattice,
    the value at the nearest lattice point plus the distance to it. ``[K]``."""
    g = field.grid_size
    u = (query - field.lower) / field.cell
    uc = jnp.clip(u, 0.0, g - 1.0)
    # A smooth norm (finite gradient inside the lattice, where the offset is 0).
    outside = jnp.sqrt(jnp.sum(jnp.square((u - uc) * field.cell), axis=-1) + 1e-20)
    flat, w, _ = _corners(uc, g)
    return jnp.sum(w * field.values[flat], axis=-1) + outside


def _explained(pose: Array, scene_pts: Array, scene_valid: Array, field: ModelField,
               sigma: Array, margin: float) -> Array:
    """Fraction of the valid scene points ``[K, 3]`` (world) that the surface at ``pose``
    explains, each weighted by ``exp(-max(0, d - margin)^2 / (2 sigma^2))``, ``d`` its distance
    to the surface. Scalar in ``[0, 1]``."""
    local = se3.pose_apply(se3.pose_inverse(pose), scene_pts)
    d = _field_distance(local, field)
    s = jnp.exp(-0.5 * jnp.square(jax.nn.relu(d - margin)) / jnp.square(sigma))
    return jnp.sum(jnp.where(scene_valid, s, 0.0)) / jnp.maximum(jnp.sum(scene_valid), 1)


def _explain_term(pose: Array, scene_pts: Array, scene_valid: Array, field: ModelField | None,
                  sigma: Array, config: PriorConfig) -> Array:
    """``-explain_weight * (1 - explained fraction)``; exactly 0 when the term is off."""
    if config.explain_weight == 0.0 or field is None:
        return jnp.zeros((), jnp.float32)
    frac = _explained(pose, scene_pts, scene_valid, field, sigma, config.explain_margin)
    return -config.explain_weight * (1.0 - frac)


def explained_fraction(pose: Array, model_pts: Array, model_nrm: Array, scene_pts: Array,
                       scene_valid: Array, config: PriorConfig = PriorConfig(), *,
                       extent: float | Array | None = None,
                       sigma_pos: float | Array | None = None) -> Array:
    """The scene->model term's ``e(x)``, exactly (no lattice): the fraction of the valid scene
    points that the model surface at ``pose`` explains.

    ``e(x) = mean_k exp(-max(0, d_k - m)^2 / (2 sigma^2))`` over valid scene points ``b_k``,
    with ``d_k`` the distance from ``b_k`` to the model surface (the union of surfels of
    :func:`surfel_distance`, radius :func:`surfel_radius`), ``m = explain_margin`` and
    ``sigma`` the final position bandwidth. A point of the table or of another object that no
    pose can explain lowers ``e`` equally for every hypothesis; the term is linear in ``e``,
    so such outliers shift every log-score by the same bounded amount instead of dominating
    it (as a sum of per-point log-likelihoods would).

    Args:
      pose: ``[7]`` object -> world.
      model_pts, model_nrm: ``[P, 3]`` model surface points and unit normals, object frame.
      scene_pts: ``[N, 3]`` world frame; scene_valid: ``[N]`` bool.
      config: margin, surfel size and (unless overridden) bandwidth.
      extent: object size (m) the bandwidth is relative to; default: from ``model_pts``.
      sigma_pos: absolute bandwidth (m); overrides ``config.sigma_pos_end * extent``.
    Returns:
      scalar in ``[0, 1]``.
    """
    model_pts = jnp.asarray(model_pts, jnp.float32)
    if extent is None:
        extent = object_extent_of(model_pts)
    sigma = config.sigma_pos_end * extent if sigma_pos is None else sigma_pos
    pose = jnp.asarray(pose, jnp.float32)
    local = se3.pose_apply(se3.pose_inverse(pose), jnp.asarray(scene_pts, jnp.float32))
    d = surfel_distance(local, model_pts, jnp.asarray(model_nrm, jnp.float32),
                        surfel_radius(model_pts, config))
    s = jnp.exp(-0.5 * jnp.square(jax.nn.relu(d - config.explain_margin)) / jnp.square(sigma))
    valid = jnp.asarray(scene_valid, bool)
    return jnp.sum(jnp.where(valid, s, 0.0)) / jnp.maximum(jnp.sum(valid), 1)
