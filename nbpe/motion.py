"""Did the object move? Detecting a displacement from a new depth view, and re-localising.

The belief is built from the view taken before the first action; the hand may push the object
while it acts. The camera looks again after each action, and :func:`detect_motion` compares
the two views: the object's points of each (above the table, inside a region of interest) are
registered by a trimmed point-to-plane ICP,

    min_M  sum_k w_k [ (n'_k . (M b_k - a'_k))^2 + lambda |M b_k - a'_k|^2 ]

over rigid motions ``M`` (world frame, ``after = M o before``), with ``b_k`` the points of the
view before, ``a'_k`` their nearest points in the view after and ``n'_k`` those points'
normals, ``w_k`` 1 for pairs closer than a distance that shrinks geometrically over the
iterations (coarse to fine, so a push of a few cm is still caught) and 0 otherwise. The small
point-to-point weight ``lambda`` keeps the motion determined where the visible surface alone
leaves it free (sliding along a plane). Two starts are tried — the identity and the shift of
the clouds' centroids — and the one that explains more of the points is kept. The motion's
displacement is measured at a reference point (the object's estimated centroid), so a
rotation counts by how far it moves the object, not the world origin.

What a view cannot show, no view-based test detects: a turn of a body of revolution about its
axis with its distinguishing feature hidden changes no visible point. The registration then
reports no motion; :func:`relocalise` is what keeps the belief honest once a motion *is*
seen.

After a detected motion, the evidence gathered in the world frame — the occupancy grid, the
swept free space, the stops — describes where the object was. :func:`relocalise` therefore
builds the belief again from the new view alone (``mode="reset"``: prior, fresh occupancy
grid, eqs. 2-3, prune), or moves the old hypotheses by the estimated motion, keeping their
weights (the evidence they carry is about the object's shape relative to its pose), and checks
them against the new view's free space (``mode="transport"``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import belief as belief_mod
from nbpe import occupancy, prior, se3
from nbpe.occupancy import GridSpec, SensorModel
from nbpe.types import DepthView, SurfaceModel, pytree_dataclass

Array = jax.Array

RELOCALISE_MODES = ("reset", "transport", "mixture")

_DEFAULT_PRIOR = prior.PriorConfig()
_DEFAULT_SENSOR = SensorModel()


@dataclasses.dataclass(frozen=True)
class MotionConfig:
    """Static configuration of :func:`detect_motion` (hashable).

    Attributes:
      n_points: static size of each view's subsample of object points.
      iterations: ICP iterations per start.
      inlier_start, inlier_end: pairs farther apart than this (m) are ignored; geometric from
        start to end over the iterations.
      point_weight: ``lambda``, the point-to-point weight beside the point-to-plane term.
      normal_radius: neighbourhood (m) of the PCA normals of the view after
        (``nbpe.prior.smooth_normals``); depth-image normals are noisy.
      threshold_position: the object moved if its reference point moved more than this (m).
      threshold_rotation_deg: ... or if it turned by more than this (degrees).
      min_overlap: fraction of the points before that must find a point after within
        ``inlier_end`` at the solution; below it the registration is not trusted and the
        object counts as moved (it fell over, left the region or turned to show a new side).
      min_points: fewer object points than this in either view: not registered, moved.
      table_z, table_crop: points at or below ``table_z + table_crop`` (m) are the table.
      relocalise: what the loop does with a detected motion (:func:`relocalise`'s mode):
        ``"reset"`` builds the belief again from the new view alone; ``"transport"`` moves
        the hypotheses by the registered motion and keeps their weights (what the actions
        told about the object still holds), falling back to ``"reset"`` when the motion was
        not registered or the new view contradicts every moved hypothesis; ``"mixture"``
        (default) keeps half the slots for the moved hypotheses and half for a fresh prior
        from the new view, weighed against each other by how well they explain it
        (:func:`relocalise`): a registration can be wrong along directions the view does not
        constrain (a plate sliding in its plane), and then the fresh half holds the pose.
    """

    n_points: int = 1024
    iterations: int = 40
    inlier_start: float = 0.05
    inlier_end: float = 0.006
    point_weight: float = 0.1
    normal_radius: float = 0.01
    threshold_position: float = 0.003
    threshold_rotation_deg: float = 3.0
    min_overlap: float = 0.5
    min_points: int = 30
    table_z: float = 0.0
    table_crop: float = 0.005
    relocalise: Literal["reset", "transport", "mixture"] = "mixture"

    def __post_init__(self) -> None:
        if self.relocalise not in RELOCALISE_MODES:
            raise ValueError(f"MotionConfig.relocalise must be one of {RELOCALISE_MODES}, "
                             f"got {self.relocalise!r}")
        for name in ("n_points", "iterations", "min_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"MotionConfig.{name} must be a positive integer, got {v!r}")
        for name in ("inlier_start", "inlier_end", "threshold_position",
                     "threshold_rotation_deg", "normal_radius"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"MotionConfig.{name} must be a positive finite number, "
                                 f"got {v!r}")
        if self.inlier_end > self.inlier_start:
            raise ValueError("MotionConfig.inlier_end must not exceed inlier_start")
        for name in ("point_weight", "table_crop"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"MotionConfig.{name} must be finite and >= 0, got {v!r}")
        if not 0.0 <= self.min_overlap <= 1.0:
            raise ValueError(f"MotionConfig.min_overlap must lie in [0, 1], got "
                             f"{self.min_overlap!r}")
        if not math.isfinite(self.table_z):
            raise ValueError(f"MotionConfig.table_z must be finite, got {self.table_z!r}")


@pytree_dataclass
class MotionEstimate:
    """What :func:`detect_motion` found (scalars are 0-d arrays).

    Attributes:
      transform: ``[7]`` the rigid motion ``M`` (position + wxyz quaternion, world frame):
        a point of the object before is at ``M(p)`` after.
      displacement: ``|M(c) - c|`` (m) at the reference point ``c``.
      rotation: rotation angle of ``M`` (rad).
      overlap: fraction of the points before within ``inlier_end`` of a point after, once
        moved by ``M``.
      rms: root mean square distance (m) of those inlier pairs.
      registered: enough points in both views and ``overlap >= min_overlap``.
      moved: ``displacement > threshold_position`` or ``rotation > threshold_rotation`` or
        not ``registered``.
    """

    transform: Array
    displacement: Array
    rotation: Array
    overlap: Array
    rms: Array
    registered: Array
    moved: Array


def object_points(view: DepthView, *, key: Array, config: MotionConfig = MotionConfig(),
                  lower: Array | None = None, upper: Array | None = None
                  ) -> tuple[Array, Array, Array]:
    """The view's object points: valid, finite, above the table and inside the box
    ``[lower, upper]`` (world, m; no box if ``None``), subsampled without replacement to
    ``S = min(n_points, N)`` slots (usable points first).

    Returns ``(points [S, 3], normals [S, 3], valid [S])``; invalid slots hold zeros.
    """
    lo = jnp.full((3,), -jnp.inf) if lower is None else jnp.asarray(lower, jnp.float32)
    hi = jnp.full((3,), jnp.inf) if upper is None else jnp.asarray(upper, jnp.float32)
    return _object_points(view, key, lo, hi, config)


@functools.partial(jax.jit, static_argnames=("config",))
def _object_points(view: DepthView, key: Array, lower: Array, upper: Array,
                   config: MotionConfig) -> tuple[Array, Array, Array]:
    pts = jnp.asarray(view.points, jnp.float32)
    nrm = jnp.asarray(view.normals, jnp.float32)
    mask = (jnp.asarray(view.valid, bool) & jnp.all(jnp.isfinite(pts), axis=-1)
            & jnp.all(jnp.isfinite(nrm), axis=-1)
            & (pts[:, 2] > config.table_z + config.table_crop)
            & jnp.all(pts >= lower, axis=-1) & jnp.all(pts <= upper, axis=-1))
    s = min(config.n_points, pts.shape[0])
    g = jax.random.gumbel(key, (pts.shape[0],))
    _, idx = jax.lax.top_k(jnp.where(mask, g, -jnp.inf), s)
    valid = mask[idx]
    return (jnp.where(valid[:, None], pts[idx], 0.0), jnp.where(valid[:, None], nrm[idx], 0.0),
            valid)


def _skew(v: Array) -> Array:
    """``[K, 3] -> [K, 3, 3]`` cross-product matrices."""
    z = jnp.zeros_like(v[:, 0])
    return jnp.stack([jnp.stack([z, -v[:, 2], v[:, 1]], -1),
                      jnp.stack([v[:, 2], z, -v[:, 0]], -1),
                      jnp.stack([-v[:, 1], v[:, 0], z], -1)], -2)


def _nearest(src: Array, dst: Array, dst_valid: Array) -> tuple[Array, Array]:
    """Nearest valid ``dst [D, 3]`` point of each ``src [S, 3]``: index ``[S]``, distance
    ``[S]`` (brute force, as products)."""
    d2 = (jnp.sum(jnp.square(src), -1)[:, None] + jnp.sum(jnp.square(dst), -1)[None, :]
          - 2.0 * src @ dst.T)
    d2 = jnp.where(dst_valid[None, :], d2, jnp.inf)
    j = jnp.argmin(d2, axis=1)
    return j, jnp.sqrt(jnp.maximum(jnp.take_along_axis(d2, j[:, None], 1)[:, 0], 0.0))


def _icp(rot: Array, trans: Array, src: Array, src_valid: Array, dst: Array, dst_nrm: Array,
         dst_valid: Array, config: MotionConfig) -> tuple[Array, Array]:
    """Trimmed point-to-plane ICP from ``(rot [3, 3], trans [3])``; returns the final pair."""
    radii = jnp.asarray(np.geomspace(config.inlier_start, config.inlier_end,
                                     config.iterations), jnp.float32)
    lam = config.point_weight

    def step(carry, radius):
        r, t = carry
        p = src @ r.T + t
        j, d = _nearest(p, dst, dst_valid)
        w = (src_valid & (d < radius)).astype(jnp.float32)
        q, n = dst[j], dst_nrm[j]
        c = jnp.sum(w[:, None] * p, 0) / jnp.maximum(jnp.sum(w), 1.0)
        pc = p - c
        # Linearised about the inlier centroid: p + omega x (p - c) + delta.
        j_plane = jnp.concatenate([jnp.cross(pc, n), n], axis=-1)          # [S, 6]
        r_plane = jnp.sum(n * (p - q), axis=-1)                             # [S]
        j_point = jnp.concatenate([-_skew(pc), jnp.broadcast_to(jnp.eye(3), pc.shape + (3,))],
                                  axis=-1)                                   # [S, 3, 6]
        r_point = p - q                                                      # [S, 3]
        a = (jnp.einsum("k,ki,kj->ij", w, j_plane, j_plane)
             + lam * jnp.einsum("k,kai,kaj->ij", w, j_point, j_point))
        b = (jnp.einsum("k,ki,k->i", w, j_plane, r_plane)
             + lam * jnp.einsum("k,kai,ka->i", w, j_point, r_point))
        a = a + 1e-6 * jnp.maximum(jnp.trace(a), 1e-6) * jnp.eye(6)
        x = -jnp.linalg.solve(a, b)
        x = jnp.where(jnp.all(jnp.isfinite(x)) & (jnp.sum(w) >= 6), x, 0.0)
        dr = se3.quat_to_mat(se3.quat_from_rotvec(x[:3]))
        # p -> dr (p - c) + c + delta, composed onto (r, t).
        return (dr @ r, dr @ (t - c) + c + x[3:]), None

    (r, t), _ = jax.lax.scan(step, (rot, trans), radii)
    return r, t


@functools.partial(jax.jit, static_argnames=("config",))
def _detect(before: tuple, after: tuple, reference: Array, config: MotionConfig
            ) -> MotionEstimate:
    b_pts, _, b_valid = before
    a_pts, a_nrm, a_valid = after
    a_nrm = prior.smooth_normals(a_pts, a_nrm, a_valid, jnp.float32(config.normal_radius))
    nb, na = jnp.sum(b_valid), jnp.sum(a_valid)
    cb = jnp.sum(jnp.where(b_valid[:, None], b_pts, 0.0), 0) / jnp.maximum(nb, 1)
    ca = jnp.sum(jnp.where(a_valid[:, None], a_pts, 0.0), 0) / jnp.maximum(na, 1)
    eye = jnp.eye(3, dtype=jnp.float32)

    def solve(t0):
        r, t = _icp(eye, t0, b_pts, b_valid, a_pts, a_nrm, a_valid, config)
        _, d = _nearest(b_pts @ r.T + t, a_pts, a_valid)
        inl = b_valid & (d < config.inlier_end)
        overlap = jnp.sum(inl) / jnp.maximum(nb, 1)
        rms = jnp.sqrt(jnp.sum(jnp.where(inl, jnp.square(d), 0.0)) / jnp.maximum(jnp.sum(inl),
                                                                                 1))
        return r, t, overlap, rms

    sols = [solve(jnp.zeros(3, jnp.float32)), solve(ca - cb)]
    # The start whose solution explains more points; ties (within a point) to the identity.
    second = sols[1][2] > sols[0][2] + 1.0 / jnp.maximum(nb, 1)
    r, t, overlap, rms = (jnp.where(second, y, x) for x, y in zip(sols[0], sols[1], strict=True))
    quat = se3.quat_normalize(se3.mat_to_quat(r))
    transform = se3.make_pose(t, quat)
    displacement = jnp.linalg.norm(r @ reference + t - reference)
    rotation = se3.quat_angle(quat, jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32))
    enough = (nb >= config.min_points) & (na >= config.min_points)
    registered = enough & (overlap >= config.min_overlap)
    moved = (~registered | (displacement > config.threshold_position)
             | (rotation > math.radians(config.threshold_rotation_deg)))
    return MotionEstimate(transform=transform, displacement=displacement, rotation=rotation,
                          overlap=overlap, rms=rms, registered=registered, moved=moved)


def detect_motion(before: DepthView, after: DepthView, *, key: Array,
                  config: MotionConfig = MotionConfig(), reference: Array | None = None,
                  lower: Array | None = None, upper: Array | None = None) -> MotionEstimate:
    """Did the object move between two depth views (see the module docstring)?

    Args:
      before: the view the current belief was built from (``N`` points, world frame).
      after: the new view (e.g. ``nbpe.sensing.capture`` on the executor's ``MjData`` after
        the action; the robot is not rendered), same camera or another.
      key: PRNG key of the two subsamples.
      config: static configuration.
      reference: ``[3]`` world point whose displacement is measured (e.g. the belief's best
        pose applied to the object's centroid); default: the centroid of the object points
        before.
      lower, upper: ``[3]`` world box where the object is looked for (e.g. the occupancy
        grid's); default: everywhere above the table.
    Returns:
      :class:`MotionEstimate` (``transform [7]``, scalars).
    Raises:
      ValueError: malformed views or reference.
    """
    for name, v in (("before", before), ("after", after)):
        p = np.shape(v.points)
        if len(p) != 2 or p[1] != 3 or np.shape(v.normals) != p or np.shape(v.valid) != p[:1]:
            raise ValueError(f"detect_motion: {name} must have points/normals [N, 3] and "
                             f"valid [N], got {p}, {np.shape(v.normals)}, {np.shape(v.valid)}")
    k_b, k_a = jax.random.split(key)
    b = object_points(before, key=k_b, config=config, lower=lower, upper=upper)
    a = object_points(after, key=k_a, config=config, lower=lower, upper=upper)
    if reference is None:
        n = jnp.maximum(jnp.sum(b[2]), 1)
        reference = jnp.sum(jnp.where(b[2][:, None], b[0], 0.0), 0) / n
    reference = jnp.asarray(reference, jnp.float32)
    if reference.shape != (3,) or not bool(jnp.all(jnp.isfinite(reference))):
        raise ValueError(f"detect_motion: reference must be a finite [3] point, got shape "
                         f"{reference.shape}")
    return _detect(b, a, reference, config)


@jax.jit
def _moved_poses(transform: Array, poses: Array) -> Array:
    return jax.vmap(se3.pose_compose, in_axes=(None, 0))(transform, poses)


def transport_belief(belief: belief_mod.Belief, transform: Array, collision: SurfaceModel,
                     spec: GridSpec) -> belief_mod.Belief:
    """Every hypothesis moved by the motion ``transform [7]`` (``x -> M o x``), weights kept,
    footprints ``J(x)`` recomputed from ``collision`` (``[P, 3]`` points and normals, object
    frame) on ``spec``. Shapes unchanged (``[H, 7]`` poses)."""
    if np.shape(transform) != (7,):
        raise ValueError(f"transport_belief: transform must be [7], got {np.shape(transform)}")
    poses = _moved_poses(jnp.asarray(transform, jnp.float32), belief.poses)
    return belief_mod.make_belief(poses, belief.log_w, collision, spec)


@dataclasses.dataclass(frozen=True)
class Relocalised:
    """Result of :func:`relocalise`: the belief ``[H]``, the occupancy grid ``[G]`` built from
    the new view alone (log-odds), and the mode that produced the belief."""

    belief: belief_mod.Belief
    log_odds: Array
    mode: str


def relocalise(view: DepthView, surface: SurfaceModel, collision: SurfaceModel,
               spec: GridSpec, *, key: Array,
               mode: Literal["reset", "transport", "mixture"] = "reset",
               belief: belief_mod.Belief | None = None, motion: MotionEstimate | None = None,
               prior_config: prior.PriorConfig = _DEFAULT_PRIOR,
               sensor: SensorModel = _DEFAULT_SENSOR, prune_threshold: float = 1e-4
               ) -> Relocalised:
    """The belief again, after a detected motion, from the new view.

    The occupancy grid is rebuilt from ``view`` alone: the old grid's cells (and every
    action's swept free space and stops) describe where the object was.

    ``mode="reset"``: the prior belief from ``view`` exactly as the episode builds the first
    one — ``nbpe.prior.sample_prior`` (``H = prior_config.n_chains``), ``make_belief`` on
    ``collision``, eqs. 2-3 on the new grid, ``prune``. Only the new view counts.

    ``mode="transport"``: ``belief``'s hypotheses moved by ``motion.transform``
    (:func:`transport_belief`), their weights kept (what the actions told about the object
    relative to its pose still holds if the motion is right), then eqs. 2-3 on the new grid
    (a hypothesis the new view sees through loses its weight) and ``prune``. If that leaves no
    hypothesis, or the motion was not registered, it falls back to ``"reset"`` (and says so
    in :attr:`Relocalised.mode`).

    ``mode="mixture"``: two explanations of the new view, each with prior probability 1/2:
    the registered motion is right (T: the moved hypotheses, normalised weights ``w_i``) or it
    is not (R: the prior from ``view`` alone, as ``"reset"`` samples it with ``key``). With
    ``s(x)`` the prior's final log-score on the new view (``nbpe.prior.score_poses``, the same
    scene subsample and model points for both sets), the posterior weights are
    ``w_i exp(s(x_i)) / 2`` for the moved ones and ``exp(s(x_j)) / (2 n)`` for the ``n`` fresh
    ones, so each set's mass is its evidence for the new view. The ``H`` slots go half to the
    heaviest moved hypotheses and half to the best fresh chains; then eqs. 2-3 on the new
    grid and ``prune``. A wrong registration thus leaves the fresh half to carry the pose
    (and the belief wide between the two), a right one keeps what the actions told. Not
    registered: ``"reset"``.

    Args:
      view: the new depth view (``N`` points, world frame).
      surface: model surface (``[P, 3]`` points and normals) the prior scores.
      collision: the collision model (scaled surface) of the footprints.
      spec: the occupancy grid.
      key: PRNG key of the prior (``"reset"``).
      mode: see above.
      belief, motion: the current belief and the detected motion (``"transport"`` only).
      prior_config, sensor, prune_threshold: as in the episode.
    Returns:
      :class:`Relocalised`.
    Raises:
      ValueError: an unknown mode, or ``"transport"`` without ``belief`` and ``motion``.
    """
    if mode not in RELOCALISE_MODES:
        raise ValueError(f"relocalise: mode must be one of {RELOCALISE_MODES}, got {mode!r}")
    log_odds, _ = occupancy.integrate_view(occupancy.prior_log_odds(spec, sensor), spec, view,
                                           sensor)
    sample = None
    if mode in ("transport", "mixture"):
        if belief is None or motion is None:
            raise ValueError(f"relocalise: mode={mode!r} needs the belief and the motion")
        if bool(motion.registered):
            b = transport_belief(belief, motion.transform, collision, spec)
            if mode == "mixture":
                sample = prior.sample_prior(surface, view, key=key, config=prior_config)
                moved = prior.score_poses(surface, view, b.poses, key=key,
                                          config=prior_config)
                b = _mixture(b, moved, sample, collision, spec)
            b = belief_mod.reweight_by_occupancy(b, log_odds, sensor)
            b = belief_mod.prune(b, threshold=prune_threshold)
            if np.any(np.isfinite(np.asarray(b.log_w))):
                return Relocalised(belief=b, log_odds=log_odds, mode=mode)
    if sample is None:
        sample = prior.sample_prior(surface, view, key=key, config=prior_config)
    b = belief_mod.make_belief(sample.poses, prior.prior_log_weights(sample), collision, spec)
    b = belief_mod.reweight_by_occupancy(b, log_odds, sensor)
    b = belief_mod.prune(b, threshold=prune_threshold)
    return Relocalised(belief=b, log_odds=log_odds, mode="reset")


def _mixture(moved: belief_mod.Belief, moved_score: Array, sample: prior.PriorSample,
             collision: SurfaceModel, spec: GridSpec) -> belief_mod.Belief:
    """The ``"mixture"`` belief of :func:`relocalise`: ``H - H // 2`` slots for the heaviest
    moved hypotheses, ``H // 2`` for the best accepted fresh chains, weighted
    ``log w_i + s(x_i) - log 2`` and ``s(x_j) - log(2 n)``."""
    h = int(moved.poses.shape[0])
    n_fresh = h // 2
    log_w = np.asarray(belief_mod.log_normalize(moved.log_w), np.float64)
    keep = np.argsort(-log_w, kind="stable")[: h - n_fresh]
    w_moved = log_w[keep] + np.asarray(moved_score, np.float64)[keep] - np.log(2.0)
    fresh_score = np.asarray(prior.prior_log_weights(sample), np.float64)
    best = np.argsort(-fresh_score, kind="stable")[:n_fresh]
    n_acc = max(int(np.sum(np.isfinite(fresh_score[best]))), 1)
    w_fresh = fresh_score[best] - np.log(2.0 * n_acc)
    poses = np.concatenate([np.asarray(moved.poses)[keep], np.asarray(sample.poses)[best]])
    log_w = np.concatenate([w_moved, w_fresh]).astype(np.float32)
    return belief_mod.make_belief(jnp.asarray(poses, jnp.float32), jnp.asarray(log_w),
                                  collision, spec)
