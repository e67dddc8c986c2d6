"""Prior pose belief from one depth view (paper §III-A, eq. 1; Detry & Piater 2010).

The scene surface is a kernel density over position and surface normal, built from the view's
points; a pose ``x`` is scored by the Monte-Carlo estimate of eq. 1, the mean over model points
``a`` (moved by ``x``) of the scene density at ``t_x(a)``:

    phi_B(y, n) = (1 / N) sum_k exp(-|y - b_k|^2 / (2 sigma^2)) * exp(kappa (n . n_k - 1))

a Gaussian position kernel times a von-Mises-Fisher-like kernel on the angle between normals.
Kernels are unnormalised (each lies in ``[0, 1]``): eq. 1's normaliser ``N`` cancels in the
Metropolis-Hastings ratios and in the weight normalisation, and dropping it keeps log-scores
comparable while the bandwidth anneals. Hidden model points simply find no density (eq. 1 is
not visibility-aware: that is the occupancy reweighting's job, eqs. 2-3, which therefore counts
only the observed free space: ``nbpe.belief.OccupancyEvidence``).

The scene: the view's usable points (valid, finite and, for table scenes, above the table top:
the known support plane is not the object) subsampled to a static size, with normals
re-estimated by PCA over a neighbourhood (depth-image normals are noisy).

Poses are sampled by ``H`` independent simulated-annealing Metropolis-Hastings chains run at
once (``vmap`` over chains, ``lax.scan`` over steps). A proposal is either a data-driven jump
(the best of a few alignments of a random model point + normal with a random scene point +
normal; the angle about the normal either matches the two points' principal curvature
directions or is uniform) or a local Gaussian SE(3) perturbation; temperature, kernel
bandwidth, normal concentration and perturbation scale anneal geometrically from start to end
values. The chains' final poses are optionally refined by Adam on the smooth score (tangent
coordinates: position offset + rotation vector), scored once more exactly with a model-point
set common to all chains, and chains far below the best are marked rejected (slots kept, so
``H`` is static). For table scenes a smooth penalty keeps the object on, not in or above, the
table.

Speed: the exact estimate costs ``M x N`` kernel evaluations per pose (model x scene points).
The chains therefore score poses on a *gridded* copy of the same density: for each of
``n_levels`` bandwidths the scene points are splatted (trilinear) onto a ``grid_size^3`` lattice
around the visible object and blurred with the Gaussian position kernel (separable, as
matrix products), giving the density ``D(y)`` and the normal-weighted density ``V(y)``; a pose
is then scored from ``8`` trilinear gathers per model point, with the normal kernel evaluated
at the local mean normal direction and widened by the local spread of the scene normals (see
:func:`_grid_log_overlap`). Without the normal kernel this is the same KDE up to
interpolation; with it, it ranks poses like the exact score (correlation > 0.95 in the tests).
The refinement uses the finest level; the final scores that weight the hypotheses and decide
rejection are the exact pairwise estimate (:func:`overlap_score`).

The scene->model term (``explain_weight > 0``). Eq. 1 asks whether the model's points land on
the scene, never whether the scene's points are accounted for: a hypothesis that turns an
observed feature (a mug's handle in view) behind the body loses almost nothing under eq. 1,
and the occupancy evidence, which counts only the free space it enters, cannot see what it
leaves unexplained. The term adds ``-w (1 - e(x))`` to the log-score, ``e(x)`` the fraction of
the scene points within ``explain_margin`` (softly, at the step's bandwidth) of the model
surface at ``x`` (:func:`explained_fraction`); a hypothesis hiding a feature that is a share
``f`` of the view loses ``w f`` nats. The model surface is the union of discs around the model
points (the points alone are a few mm apart); its distance is tabulated once per call on an
object-frame lattice (:class:`ModelField`), so a scene point costs one inverse pose and one
trilinear lookup. The chains use ``explain_points`` random scene points per step (shared by
the current and the proposed pose), the refinement a fixed subset, the final scores every
scene point. Scene points that no pose can explain (clutter, an unsegmented neighbour) lower
``e`` by the same share for every hypothesis, so the term is robust to them by construction;
points on the table are cropped before.

Bandwidths are tied to the object's size: ``extent`` is the largest edge of the axis-aligned
bounding box of the surface samples in the object frame (0.113 m for the built-in mug with its
handle), so ``sigma_pos_end = 0.02 * extent`` is about 2.3 mm and ``sigma_pos_start = 0.1 *
extent`` about 1.1 cm.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from nbpe import se3
from nbpe.types import DepthView, SurfaceModel, pytree_dataclass, static_field

Array = jax.Array

# Added inside the log of the overlap so a pose far from every scene point has a finite score
# (log(1e-12) ~ -27.6) and MH ratios between two such poses are 0, not NaN.
_SCORE_FLOOR = 1e-12


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """Static configuration of the prior sampler (hashable; passed as a static jit argument).

    Lengths marked "x extent" are fractions of the object's extent (see module docstring).

    Attributes:
      n_chains: number of chains ``H`` (= hypotheses in the belief).
      n_steps: annealing steps per chain.
      n_model_points: model points drawn (with replacement) per chain and step for the
        Monte-Carlo estimate of eq. 1 inside the chains; the current and the proposed pose are
        scored with the same draw, so the MH ratio compares like with like.
      n_score_points: model points (a fixed random subset shared by all chains) for the
        refinement and the final exact score; all ``P`` points if ``P`` is smaller.
      n_scene_points: static size of the scene subsample (usable points only, seeded) that
        the density, the exact score and the jumps are built from.
      normal_radius: neighbourhood width (x extent) for re-estimating the scene normals by
        PCA (:func:`smooth_normals`); 0 keeps the view's normals.
      n_levels: bandwidth levels of the gridded density; step ``t`` uses level
        ``floor(t * n_levels / n_steps)``.
      grid_size: lattice nodes per axis of each level (memory ``n_levels * grid_size^3 * 16``
        bytes).
      sigma_pos_start, sigma_pos_end: position kernel bandwidth (x extent), geometric over
        the levels.
      kappa_start, kappa_end: normal kernel concentration (at ``kappa = 8`` a 30 degree normal
        difference multiplies the kernel by 0.34, 90 degrees by 3e-4).
      temperature_start, temperature_end: annealing temperature, in log-score units.
      step_pos_start, step_pos_end: std of the local position perturbation (x extent).
      step_rot_start, step_rot_end: std of the local rotation perturbation (rad, per axis).
      p_jump: fraction of steps whose proposal is a data-driven jump (evenly spaced steps,
        the same for all chains, so a step computes only the proposal kind it uses). A jump
        proposes the best of ``jump_tries`` random alignments; it is accepted with the plain
        Metropolis ratio (the reverse proposal density is not computed): the chains are an
        annealed search, and the hypotheses are weighted by their final exact score.
      jump_tries: random alignments scored per jump proposal.
      p_frame: probability that an alignment also matches the two points' principal
        curvature directions (:func:`principal_directions`) instead of drawing the angle
        about the normal uniformly; used only where both directions are distinct.
      frame_aniso: anisotropy above which a principal direction counts as distinct.
      frame_radius: neighbourhood width (x extent) for the principal directions.
      jump_jitter: std (rad) of the angle noise added to a frame-matched alignment.
      init_jumps: the first steps are all jumps; they place the chains (which start parked
        far from the scene, so the first jump is always accepted).
      reject_ratio: a chain is rejected when its final score is below ``reject_ratio`` times
        the best chain's score (``0`` keeps every chain).
      refine_steps: Adam steps of the final gradient-ascent refinement (0 = off).
      refine_lr: Adam learning rate in units of the final scales (position step
        ``~ refine_lr * sigma_pos_end * extent``, rotation ``~ refine_lr * step_rot_end``).
      table_constraint: penalise poses whose model points sink into the table top, and drop
        scene points on the table from the density (the support plane is known, it is not
        the object). On by default: the scenes here are table scenes.
      table_z: height (m) of the table top, world frame.
      table_tolerance: depth (m) below ``table_z`` a model point may reach unpenalised
        (absorbs depth noise and the point sampling of a flat bottom).
      table_rest: with the table constraint, also penalise floating: the object rests on
        the table, so its lowest model point should be within ``table_tolerance`` of it. (On
        a table, sliding along a visible wall is otherwise almost free under eq. 1.)
      table_weight: the penalty ``table_weight * (mean_p relu((table_z - tol - z_p) / tol)^2
        + relu((min_p z_p - table_z - tol) / tol)^2)`` (the second term with ``table_rest``),
        over all ``P`` model points, is subtracted from the log-score (smooth almost
        everywhere, so the refinement can use it).
      table_crop: scene points below ``table_z + table_crop`` (m) are table, not object.
      explain_weight: weight ``w`` (nats) of the scene->model term added to the log-score:
        ``-w * (1 - e(x))``, ``e(x)`` the fraction of the scene points the hypothesis'
        surface explains (:func:`explained_fraction`). Eq. 1 asks whether the model's points
        land on the scene; this asks whether the scene's points are accounted for, so a
        hypothesis that hides an observed feature (a handle in view) loses ``w`` times the
        feature's share of the view. ``0`` is eq. 1 alone.
      explain_margin: distance (m) from the model surface within which a scene point is
        fully explained (depth noise, the surface's sampling); beyond it the kernel falls off
        as a Gaussian of the step's position bandwidth.
      explain_points: scene points drawn per chain and step for the term inside the chains
        (current and proposed pose share the draw); the refinement and the final scores use
        every scene point.
      explain_disc: the model surface is the union of discs (surfels) of radius
        ``explain_disc`` times the median nearest-neighbour spacing of the model points,
        centred on them and normal to their normals.
      explain_grid: lattice nodes per axis of the object-frame distance field of that surface.
      chunk: chains per batch in the refinement and the final scoring (bounds memory).
    """

    n_chains: int = 1024
    n_steps: int = 300
    n_model_points: int = 32
    n_score_points: int = 128
    n_scene_points: int = 2048
    normal_radius: float = 0.08
    n_levels: int = 4
    grid_size: int = 64
    sigma_pos_start: float = 0.10
    sigma_pos_end: float = 0.02
    kappa_start: float = 2.0
    kappa_end: float = 8.0
    temperature_start: float = 1.0
    temperature_end: float = 0.02
    step_pos_start: float = 0.10
    step_pos_end: float = 0.01
    step_rot_start: float = 0.5
    step_rot_end: float = 0.05
    p_jump: float = 0.2
    jump_tries: int = 8
    p_frame: float = 0.75
    frame_aniso: float = 0.3
    frame_radius: float = 0.15
    jump_jitter: float = 0.1
    init_jumps: int = 8
    reject_ratio: float = 0.1
    refine_steps: int = 20
    refine_lr: float = 0.2
    table_constraint: bool = True
    table_z: float = 0.0
    table_rest: bool = True
    table_tolerance: float = 0.003
    table_weight: float = 100.0
    table_crop: float = 0.005
    explain_weight: float = 100.0
    explain_margin: float = 0.004
    explain_points: int = 32
    explain_disc: float = 2.0
    explain_grid: int = 64
    chunk: int = 256

    def __post_init__(self) -> None:
        for name in ("n_chains", "n_steps", "n_model_points", "n_score_points",
                     "n_scene_points", "n_levels", "chunk", "jump_tries", "init_jumps",
                     "explain_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"PriorConfig.{name} must be a positive integer, got {v!r}")
        for name in ("grid_size", "explain_grid"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 4:
                raise ValueError(f"PriorConfig.{name} must be an integer >= 4, got {v!r}")
        if isinstance(self.refine_steps, bool) or not isinstance(self.refine_steps,
                                                                 int | np.integer) \
                or self.refine_steps < 0:
            raise ValueError(f"PriorConfig.refine_steps must be an integer >= 0, got "
                             f"{self.refine_steps!r}")
        for name in ("sigma_pos_start", "sigma_pos_end", "temperature_start", "temperature_end",
                     "step_pos_start", "step_pos_end", "step_rot_start", "step_rot_end",
                     "refine_lr", "table_tolerance", "frame_radius", "explain_disc"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"PriorConfig.{name} must be a positive finite number, "
                                 f"got {v!r}")
        for name in ("kappa_start", "kappa_end", "table_weight", "table_crop", "jump_jitter",
                     "normal_radius", "explain_weight", "explain_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"PriorConfig.{name} must be finite and >= 0, got {v!r}")
        for name in ("p_jump", "reject_ratio", "p_frame", "frame_aniso"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"PriorConfig.{name} must lie in [0, 1], got {v!r}")
        if not math.isfinite(self.table_z):
            raise ValueError(f"PriorConfig.table_z must be finite, got {self.table_z!r}")


@pytree_dataclass
class PriorSample:
    """Output of :func:`sample_prior`.

    Attributes:
      poses: ``[H, 7]`` final chain poses, position + wxyz quaternion, world frame.
      log_score: ``[H]`` exact log of eq. 1's estimate at the final bandwidth (table penalty
        included) on a model-point set common to all chains, so scores are comparable, plus
        the scene->model term over every scene point when ``explain_weight > 0``.
      accepted: ``[H]`` bool, score within ``reject_ratio`` of the best chain's.
    """

    poses: Array
    log_score: Array
    accepted: Array


@pytree_dataclass
class SceneDensity:
    """The scene density of eq. 1 on lattices, one per bandwidth level (see module docstring).

    Attributes:
      lower: ``[L, 3]`` world position (m) of node ``(0, 0, 0)`` of each level.
      cell: ``[L]`` node spacing (m).
      sigma: ``[L]`` position bandwidth (m).
      values: ``[L * G^3, 4]`` density ``D`` (channel 0) and normal-weighted density ``V``
        (channels 1-3) at the nodes, flat over (level, x, y, z) in C order, for the
        unnormalised kernels, divided by the number of scene points (so ``D`` matches
        ``phi_B`` of the exact estimate). Flat, so a lookup is one row gather with no slicing.
      grid_size: ``G``, nodes per axis.
    """

    lower: Array
    cell: Array
    sigma: Array
    values: Array
    grid_size: int = static_field()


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


def object_extent_of(points: Array) -> Array:
    """Largest edge (m) of the axis-aligned bounding box of ``points [P, 3]``. Scalar."""
    return jnp.max(jnp.max(points, axis=0) - jnp.min(points, axis=0))


def _log_overlap(world_pts: Array, world_nrm: Array, scene_pts: Array, scene_nrm: Array,
                 scene_valid: Array, sigma: Array, kappa: Array) -> Array:
    """Exact log of mean_m phi_B(world_pts[m], world_nrm[m]); ``[M, 3]`` vs ``[N, 3]``.

    One elementwise expression reduced over N, so XLA fuses it without materialising the
    ``[M, N]`` kernel matrix in the forward pass.
    """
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
    return (_log_overlap(world_pts, world_nrm, scene_pts, scene_nrm, scene_valid, sigma, kappa)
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


def _geometric(start: float, end: float, n: int) -> np.ndarray:
    """``n`` values from ``start`` to ``end`` in geometric progression (``start`` if n = 1)."""
    if n == 1:
        return np.full((1,), start, np.float32)
    if start == 0.0 or end == 0.0:
        return np.linspace(start, end, n, dtype=np.float32)
    return np.geomspace(start, end, n).astype(np.float32)


def _blur_matrix(g: int, cell: Array, sigma: Array) -> Array:
    """``[g, g]`` 1-D Gaussian blur with the splat and interpolation blur taken out.

    Trilinear splatting and interpolation each add a hat kernel (variance ``h^2 / 6`` per
    axis), so the taps use ``sigma_b^2 = sigma^2 - h^2 / 3`` (floored at ``(h / 2)^2``) and are
    scaled by ``sigma / sigma_b`` so that a point's blurred peak stays ~1, as for the
    unnormalised kernel of the exact estimate.
    """
    var_b = jnp.maximum(jnp.square(sigma) - jnp.square(cell) / 3.0, jnp.square(0.5 * cell))
    d = jnp.arange(g, dtype=jnp.float32)
    diff = (d[:, None] - d[None, :]) * cell
    return jnp.exp(-0.5 * jnp.square(diff) / var_b) * (sigma / jnp.sqrt(var_b))


def _corners(u: Array, g: int) -> tuple[Array, Array, Array]:
    """Trilinear stencil of lattice coordinates ``u [K, 3]``: flat node ids ``[K, 8]``,
    weights ``[K, 8]`` and whether each point lies inside the lattice ``[K]``."""
    inside = jnp.all((u >= 0.0) & (u <= g - 1.0), axis=-1)
    i0 = jnp.clip(jnp.floor(u), 0, g - 2).astype(jnp.int32)
    f = jnp.clip(u - i0, 0.0, 1.0)
    offs = jnp.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], jnp.int32)
    ijk = i0[:, None, :] + offs[None]                       # [K, 8, 3]
    w = jnp.prod(jnp.where(offs[None] == 1, f[:, None, :], 1.0 - f[:, None, :]), axis=-1)
    flat = (ijk[..., 0] * g + ijk[..., 1]) * g + ijk[..., 2]
    return flat, w, inside


def build_scene_density(scene_pts: Array, scene_nrm: Array, scene_valid: Array,
                        sigmas: Array, grid_size: int) -> SceneDensity:
    """Grid the scene density at bandwidths ``sigmas [L]`` (m) on ``grid_size^3`` lattices.

    Each level is a cube centred on the bounding box of the valid points, padded by
    ``3 sigma``; the node spacing is the cube's edge over ``grid_size - 1``.
    Args:
      scene_pts, scene_nrm: ``[N, 3]`` world frame; scene_valid: ``[N]`` bool.
    """
    g = int(grid_size)
    valid = jnp.asarray(scene_valid, bool)
    pts = jnp.where(valid[:, None], scene_pts, 0.0).astype(jnp.float32)
    nrm = jnp.where(valid[:, None], scene_nrm, 0.0).astype(jnp.float32)
    big = jnp.float32(1e9)
    lo = jnp.min(jnp.where(valid[:, None], pts, big), axis=0)
    hi = jnp.max(jnp.where(valid[:, None], pts, -big), axis=0)
    any_valid = jnp.any(valid)
    lo, hi = jnp.where(any_valid, lo, 0.0), jnp.where(any_valid, hi, 0.0)
    centre, half = 0.5 * (lo + hi), 0.5 * jnp.max(hi - lo)
    mass = valid.astype(jnp.float32) / jnp.maximum(jnp.sum(valid), 1)
    chans = mass[:, None] * jnp.concatenate([jnp.ones_like(pts[:, :1]), nrm], axis=-1)

    def level(sigma):
        edge = 2.0 * (half + 3.0 * sigma)
        cell = edge / (g - 1)
        lower = centre - 0.5 * edge
        flat, w, _ = _corners((pts - lower) / cell, g)
        grid = jnp.zeros((g * g * g, 4), jnp.float32).at[flat.reshape(-1)].add(
            (w[..., None] * chans[:, None, :]).reshape(-1, 4))
        b = _blur_matrix(g, cell, sigma)
        grid = grid.reshape(g, g, g, 4)
        grid = jnp.einsum("ai,ijkc->ajkc", b, grid)
        grid = jnp.einsum("bj,ajkc->abkc", b, grid)
        grid = jnp.einsum("ck,abkd->abcd", b, grid)
        return lower, cell, grid

    sigmas = jnp.asarray(sigmas, jnp.float32)
    lower, cell, values = jax.vmap(level)(sigmas)
    return SceneDensity(lower=lower, cell=cell, sigma=sigmas, values=values.reshape(-1, 4),
                        grid_size=g)


def _grid_log_overlap(world_pts: Array, world_nrm: Array, density: SceneDensity, level: Array,
                      kappa: Array) -> Array:
    """Gridded log of mean_m phi_B at ``world_pts [M, 3]`` with normals ``[M, 3]``."""
    g = density.grid_size
    u = (world_pts - density.lower[level]) / density.cell[level]
    flat, w, inside = _corners(u, g)
    vals = density.values[flat + level * g ** 3]            # [M, 8, 4]
    interp = jnp.sum(w[..., None] * vals, axis=1)           # [M, 4]
    # Far from the scene D and V vanish; every division is guarded with a where on both
    # sides so that the gradient stays finite there too (the refinement differentiates this).
    d_ok = interp[:, 0] > 1e-20
    d = jnp.where(inside & d_ok, interp[:, 0], 0.0)
    v2 = jnp.sum(jnp.square(interp[:, 1:]), axis=-1)
    v_ok = d_ok & (v2 > 1e-36)
    v_norm = jnp.sqrt(jnp.where(v_ok, v2, 1.0))
    mean_dir = jnp.where(v_ok[:, None], interp[:, 1:] / v_norm[:, None], 0.0)
    # Scene normals spread around their mean (resultant length r < 1) widen the effective
    # normal kernel: convolving vMF(kappa) with a spread of concentration ~1/(1 - r) gives
    # ~vMF(kappa_eff), 1/kappa_eff = 1/kappa + (1 - r), with peak kappa_eff/kappa.
    r = jnp.clip(jnp.where(v_ok, v_norm / jnp.where(d_ok, interp[:, 0], 1.0), 0.0), 0.0, 1.0)
    kappa_eff = kappa / (1.0 + kappa * (1.0 - r))
    cos = jnp.clip(jnp.sum(world_nrm * mean_dir, axis=-1), -1.0, 1.0)
    amp = jnp.where(kappa > 0, kappa_eff / jnp.maximum(kappa, 1e-30), 1.0)
    phi = d * amp * jnp.exp(kappa_eff * (cos - 1.0))
    return jnp.log(jnp.mean(phi) + _SCORE_FLOOR)


def _grid_score(pose: Array, model_pts: Array, model_nrm: Array, density: SceneDensity,
                level: Array, kappa: Array, config: PriorConfig, support: Array) -> Array:
    world_pts = se3.pose_apply(pose, model_pts)
    world_nrm = se3.pose_rotate(pose, model_nrm)
    return (_grid_log_overlap(world_pts, world_nrm, density, level, kappa)
            - _table_penalty(pose, support, config))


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


def _schedule(config: PriorConfig, extent: Array) -> dict[str, Array]:
    """Per-step annealing values ``[n_steps]`` (the bandwidth level is piecewise constant)."""
    n = config.n_steps
    t = np.arange(n)
    level = np.minimum(t * config.n_levels // n, config.n_levels - 1)
    # The first init_jumps steps jump (they place the parked chains), then evenly spaced
    # jump steps: step t jumps when floor((t + 1) p) > floor(t p).
    jump = (t < config.init_jumps) | (np.floor((t + 1) * config.p_jump)
                                      > np.floor(t * config.p_jump))
    return {
        "t": jnp.asarray(t, jnp.int32),
        "level": jnp.asarray(level, jnp.int32),
        "jump": jnp.asarray(jump),
        "kappa": jnp.asarray(_geometric(config.kappa_start, config.kappa_end, n)),
        "temp": jnp.asarray(_geometric(config.temperature_start, config.temperature_end, n)),
        "step_pos": jnp.asarray(_geometric(config.step_pos_start, config.step_pos_end, n))
        * extent,
        "step_rot": jnp.asarray(_geometric(config.step_rot_start, config.step_rot_end, n)),
    }


# Where chains start: far from any scene, so its score is the floor and the first (jump) step
# is always accepted.
_PARKED = (1e3, 1e3, 1e3, 1.0, 0.0, 0.0, 0.0)

# Scene points of the refinement's scene->model term (a fixed subset of the scene's slots).
_REFINE_SCENE_POINTS = 512


def _run_chains(keys: Array, model: tuple, scene: tuple, density: SceneDensity,
                extent: Array, config: PriorConfig, field: ModelField | None = None) -> Array:
    """Annealed MH chains, one per key in ``keys [C]``. Returns final poses ``[C, 7]``."""
    model_pts, model_nrm = model[0], model[1]
    s_pts, s_valid = scene[0], scene[4]
    n_model = model_pts.shape[0]
    n_scene = jnp.maximum(jnp.sum(s_valid), 1)
    m = config.n_model_points
    k = config.jump_tries
    # Scene points drawn for the scene->model term (none when it is off, so the draws, and
    # the chains, are those of eq. 1 alone).
    e = config.explain_points if (config.explain_weight > 0 and field is not None) else 0

    def one_step(pose, key, sched, jump):
        # One PRNG call per chain and step; every draw is derived from this block.
        u = jax.random.uniform(jax.random.fold_in(key, sched["t"]), (m + 1 + 6 * k + e,))
        idx = jnp.minimum((u[:m] * n_model).astype(jnp.int32), n_model - 1)
        pts, nrm = model_pts[idx], model_nrm[idx]
        j = jnp.minimum((u[m + 1 + 6 * k:] * n_scene).astype(jnp.int32), n_scene - 1)
        sub_pts, sub_valid = s_pts[j], s_valid[j]
        sigma = density.sigma[sched["level"]]

        def total(p):
            return (_grid_score(p, pts, nrm, density, sched["level"], sched["kappa"], config,
                                model_pts)
                    + _explain_term(p, sub_pts, sub_valid, field, sigma, config))

        # The current and the proposed pose are scored at this step's bandwidth with the
        # same model (and scene) points.
        s_cur = total(pose)
        if jump:
            cands = jax.vmap(_jump, in_axes=(0, None, None, None))(
                u[m + 1:m + 1 + 6 * k].reshape(k, 6), model, scene, config)
            scores = jax.vmap(total)(cands)
            best = jnp.argmax(scores)
            prop, s_prop = cands[best], scores[best]
        else:
            prop = _perturb(pose, _normal_from_uniform(u[m + 1:m + 7]), sched["step_pos"],
                            sched["step_rot"])
            s_prop = total(prop)
        log_alpha = (s_prop - s_cur) / sched["temp"]
        accept = jnp.log(u[m]) < log_alpha
        return jnp.where(accept, prop, pose)

    def body(poses, sched):
        def step_all(jump):
            return lambda p: jax.vmap(one_step, in_axes=(0, 0, None, None))(p, keys, sched,
                                                                             jump)

        # The jump flag is the same for every chain, so cond runs one branch only.
        return jax.lax.cond(sched["jump"], step_all(True), step_all(False), poses), None

    parked = jnp.broadcast_to(jnp.asarray(_PARKED, jnp.float32), (keys.shape[0], 7))
    poses, _ = jax.lax.scan(body, parked, _schedule(config, extent))
    return poses


def _tangent_pose(pose: Array, u: Array, pos_unit: Array, rot_unit: float) -> Array:
    """``pose`` moved by tangent coordinates ``u [6]``: position offset (world axes, in
    ``pos_unit`` m) then a body-frame rotation vector (in ``rot_unit`` rad)."""
    t = se3.position(pose) + u[:3] * pos_unit
    q = se3.quat_mul(se3.quaternion(pose), se3.quat_from_rotvec(u[3:] * rot_unit))
    return se3.make_pose(t, q)


def _refine(poses: Array, pts: Array, nrm: Array, density: SceneDensity, extent: Array,
            config: PriorConfig, support: Array, field: ModelField | None = None,
            scene_pts: Array | None = None, scene_valid: Array | None = None) -> Array:
    """Adam ascent of the finest-level score, per chain, in tangent coordinates. ``[C, 7]``."""
    pos_unit = config.sigma_pos_end * extent
    rot_unit = config.step_rot_end
    level = jnp.int32(config.n_levels - 1)
    # Cosine-decayed step so the iterates settle instead of circling the optimum.
    opt = optax.adam(optax.cosine_decay_schedule(config.refine_lr, config.refine_steps))

    def objective(u, pose):
        p = _tangent_pose(pose, u, pos_unit, rot_unit)
        return -(_grid_score(p, pts, nrm, density, level, config.kappa_end, config, support)
                 + _explain_term(p, scene_pts, scene_valid, field, density.sigma[level],
                                 config))

    def one_chain(pose):
        def step(carry, _):
            u, state, best_u, best_f = carry
            f, g = jax.value_and_grad(objective)(u, pose)
            # Keep the best iterate seen, so refinement never lowers the score.
            better = f < best_f
            best_u = jnp.where(better, u, best_u)
            best_f = jnp.where(better, f, best_f)
            # A chain far from every scene point has a zero gradient; never propagate NaN.
            g = jnp.where(jnp.isfinite(g), g, 0.0)
            upd, state = opt.update(g, state, u)
            return (optax.apply_updates(u, upd), state, best_u, best_f), None

        u0 = jnp.zeros((6,), jnp.float32)
        carry = (u0, opt.init(u0), u0, objective(u0, pose))
        (u, _, best_u, best_f), _ = jax.lax.scan(step, carry, None, length=config.refine_steps)
        best_u = jnp.where(objective(u, pose) < best_f, u, best_u)
        refined = _tangent_pose(pose, best_u, pos_unit, rot_unit)
        return se3.make_pose(se3.position(refined), se3.quat_normalize(se3.quaternion(refined)))

    return jax.lax.map(one_chain, poses, batch_size=min(config.chunk, poses.shape[0]))


@functools.partial(jax.jit, static_argnames=("config",))
def _sample_prior(surface: SurfaceModel, view: DepthView, key: Array,
                  config: PriorConfig) -> PriorSample:
    model_pts = jnp.asarray(surface.points, jnp.float32)
    model_nrm = jnp.asarray(surface.normals, jnp.float32)
    extent = object_extent_of(model_pts)
    k_scene, k_chain, k_score = jax.random.split(key, 3)

    scene_pts, scene_nrm, scene_valid = prepare_scene(view, key=k_scene, config=config)
    if config.normal_radius > 0:
        scene_nrm = smooth_normals(scene_pts, scene_nrm, scene_valid,
                                   config.normal_radius * extent)
    radius = config.frame_radius * extent
    m_dir, m_aniso = principal_directions(model_pts, model_nrm,
                                          jnp.ones(model_pts.shape[:1], bool), radius)
    s_dir, s_aniso = principal_directions(scene_pts, scene_nrm, scene_valid, radius)
    model = (model_pts, model_nrm, m_dir, m_aniso)
    scene = (scene_pts, scene_nrm, s_dir, s_aniso, scene_valid)
    exact_scene = (scene_pts, scene_nrm, scene_valid)
    sigmas = jnp.asarray(_geometric(config.sigma_pos_start, config.sigma_pos_end,
                                    config.n_levels)) * extent
    density = build_scene_density(scene_pts, scene_nrm, scene_valid, sigmas, config.grid_size)

    field = None
    if config.explain_weight > 0:
        pad = config.explain_margin + 3.0 * config.sigma_pos_start * extent
        field = build_model_field(model_pts, model_nrm, surfel_radius(model_pts, config), pad,
                                  config.explain_grid)

    h = config.n_chains
    poses = _run_chains(jax.random.split(k_chain, h), model, scene, density, extent, config,
                        field)

    # One model-point set shared by all chains makes the final scores comparable.
    p = model_pts.shape[0]
    sel = jax.random.permutation(k_score, p)[:min(config.n_score_points, p)]
    pts, nrm = model_pts[sel], model_nrm[sel]
    # The refinement's scene->model term: a fixed subset (the scene's slots are in random
    # order, usable points first), the same for every chain.
    n_ref = min(_REFINE_SCENE_POINTS, scene_pts.shape[0])
    if config.refine_steps > 0:
        poses = _refine(poses, pts, nrm, density, extent, config, model_pts, field,
                        scene_pts[:n_ref], scene_valid[:n_ref])

    sigma = config.sigma_pos_end * extent

    def final_score(pose):
        return (_score(pose, pts, nrm, *exact_scene, sigma, jnp.float32(config.kappa_end),
                       config, model_pts)
                + _explain_term(pose, scene_pts, scene_valid, field, sigma, config))

    log_score = jax.lax.map(final_score, poses, batch_size=min(config.chunk, h))
    log_score = jnp.where(jnp.isfinite(log_score), log_score, -jnp.inf)
    threshold = jnp.max(log_score) + jnp.log(jnp.float32(config.reject_ratio))
    accepted = jnp.isfinite(log_score) & (log_score >= threshold)
    return PriorSample(poses=poses, log_score=log_score, accepted=accepted)


def sample_prior(surface: SurfaceModel, view: DepthView, *, key: Array,
                 config: PriorConfig = PriorConfig()) -> PriorSample:
    """Sample the prior pose belief of eq. 1 from one depth view.

    ``H = config.n_chains`` independent annealed chains, each started at a data-driven
    alignment, then (``refine_steps > 0``) refined by Adam, then scored exactly and marked
    rejected when far below the best chain. Jitted; recompiles only for a new config or new
    input shapes.

    Args:
      surface: model surface points and outward normals, object frame (``[P, 3]`` each).
      view: the depth view (``N`` points, world frame, normals towards the sensor).
      key: PRNG key (same key -> same result).
      config: static sampler configuration.
    Returns:
      :class:`PriorSample` (poses ``[H, 7]``, log_score ``[H]``, accepted ``[H]``).
    Raises:
      ValueError: malformed surface or view, or fewer than 3 usable scene points (after
        dropping invalid, non-finite and, with ``table_constraint``, table points).
    """
    pts = np.asarray(surface.points)
    nrm = np.asarray(surface.normals)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1 or nrm.shape != pts.shape:
        raise ValueError(f"surface: points and normals must both be [P, 3] with P >= 1, got "
                         f"{pts.shape} and {nrm.shape}")
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(nrm))):
        raise ValueError("surface: points or normals contain NaN/inf")
    vp = np.asarray(view.points)
    if vp.ndim != 2 or vp.shape[1] != 3 or np.shape(view.normals) != vp.shape \
            or np.shape(view.valid) != vp.shape[:1]:
        raise ValueError(f"view: points/normals must be [N, 3] and valid [N], got {vp.shape}, "
                         f"{np.shape(view.normals)}, {np.shape(view.valid)}")
    usable = int(np.sum(np.asarray(_scene_mask(view, config))))
    if usable < 3:
        where = " above the table (table_constraint)" if config.table_constraint else ""
        raise ValueError(f"view: only {usable} usable scene points{where}; the prior needs "
                         "the object to be visible")
    return _sample_prior(surface, view, key, config)


def prior_log_weights(sample: PriorSample) -> Array:
    """Unnormalised log-weights ``[H]`` for a belief: ``p(x)`` of eq. 1 (the score) for
    accepted chains, ``-inf`` for rejected ones (pass to ``nbpe.belief.make_belief``).

    Calibration: ``log p(x)`` is the log of eq. 1's overlap itself (Detry & Piater's pose
    density), not a sum of per-point log-likelihoods, so it is not sharpened by the number of
    model or scene points. On the default mug scene its spread over the accepted chains is
    ~0.5 nats (effective sample size ~210 of 256), and turning the mug about its axis with the
    handle hidden changes it by < 0.5 nats (tests/test_prior.py): these weights do not pick a
    handle angle the view cannot see. The over-confident beliefs seen after the occupancy
    step came from counting the observed surface a second time there (fixed in
    ``nbpe.belief.OccupancyEvidence``), not from this score. With the scene->model term
    (``PriorConfig.explain_weight``) a hypothesis also loses ``explain_weight`` nats per unit
    share of the view it leaves unexplained; hypotheses that differ only in what the view
    cannot see explain it equally, so the term does not tell them apart either."""
    return jnp.where(sample.accepted, sample.log_score, -jnp.inf)
