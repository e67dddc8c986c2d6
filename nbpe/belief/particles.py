"""Particle belief over the object's pose (paper §III-B, §III-C; eqs. 2-7).

A :class:`Belief` holds ``H`` pose hypotheses with normalised log-weights and their grid
footprint ``J(x)`` (the cells the scaled collision model covers) with world normals. The
functions here are pure maps ``Belief -> Belief`` (or to derived arrays), jitted at their
boundary; shapes never change (a pruned or collapsed hypothesis keeps its slot with
``log_w = -inf``), so nothing recompiles between planning steps. They never produce NaN: a
belief whose weights all vanish comes back with ``log_w`` all ``-inf``, and
:func:`check_belief` turns that into :class:`BeliefCollapsed` at the Python level.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import se3
from nbpe.occupancy import GridSpec
from nbpe.types import SurfaceModel, pytree_dataclass

Array = jax.Array



@pytree_dataclass
class Belief:
    """Weighted pose hypotheses with their grid footprint.

    Shapes are static across planning steps: pruned hypotheses keep their slot with
    ``log_w = -inf``.

    Attributes:
      poses: ``[H, 7]`` position + wxyz quaternion, world frame.
      log_w: ``[H]`` normalised log-weights (log-sum-exp = 0).
      cells: ``[H, P]`` int32, J(x): flat voxel index of each (scaled) model point; -1 for
        points outside the grid and for repeats of a cell already listed for that hypothesis
        (so each cell counts once per hypothesis, as the product of eq. 3 requires).
      normals: ``[H, P, 3]`` world-frame outward surface normals at those points: n(i, j).
    """

    poses: Array
    log_w: Array
    cells: Array
    normals: Array


class BeliefCollapsed(RuntimeError):
    """Every hypothesis of a belief has zero weight (all ``log_w`` are -inf or NaN).

    The evidence (an occupancy grid, a robot measurement) ruled out every hypothesis the prior
    proposed: the true pose is not among them, or the evidence is wrong.

    Recovery, in order:
      1. Re-sample the prior (``nbpe.prior.sample_prior``) with more chains or wider
         bandwidths (larger ``sigma_pos_end`` / ``step_pos_end``, smaller ``kappa_end``), so
         the hypotheses cover the pose better, and apply the evidence again.
      2. Relax the occupancy evidence: reweight with a less confident sensor model
         (``SensorModel`` with ``p_miss`` and ``beta`` closer to ``psi``), or with the
         collision model shrunk further (``nbpe.objects.scale_surface`` below 0.95), so that
         free cells grazing the true surface do not veto it.
      3. Prune less aggressively (a smaller ``threshold`` for :func:`prune`).
    """


def log_normalize(log_w: Array) -> Array:
    """Normalise log-weights ``[H]`` so that log-sum-exp is 0.

    ``-inf`` entries stay ``-inf``; NaN entries count as ``-inf``; if some entries are
    ``+inf`` they share the whole weight equally. When every entry is ``-inf`` (or NaN) the
    result is all ``-inf`` — never NaN.
    """
    log_w = jnp.asarray(log_w, jnp.float32)
    log_w = jnp.where(jnp.isnan(log_w), -jnp.inf, log_w)
    pos_inf = log_w == jnp.inf
    log_w = jnp.where(jnp.any(pos_inf), jnp.where(pos_inf, 0.0, -jnp.inf), log_w)
    m = jnp.max(log_w)
    m_safe = jnp.where(jnp.isfinite(m), m, 0.0)
    lse = m_safe + jnp.log(jnp.sum(jnp.exp(log_w - m_safe)))
    return jnp.where(jnp.isfinite(m), log_w - lse, -jnp.inf)


def _weights(log_w: Array) -> Array:
    """Normalised weights ``[H]`` (zeros when collapsed)."""
    return jnp.exp(log_normalize(log_w))


def _dedupe_rows(cells: Array, normals: Array) -> tuple[Array, Array]:
    """Sort each row of ``cells [H, P]`` and replace repeats by -1, carrying ``normals
    [H, P, 3]`` along (a cell keeps the normal of its first point in the original order;
    -1 entries get zero normals)."""
    order = jnp.argsort(cells, axis=1, stable=True)
    sc = jnp.take_along_axis(cells, order, axis=1)
    sn = jnp.take_along_axis(normals, order[..., None], axis=1)
    repeat = jnp.concatenate([jnp.zeros_like(sc[:, :1], bool), sc[:, 1:] == sc[:, :-1]], axis=1)
    out = jnp.where(repeat, -1, sc)
    return out, jnp.where((out >= 0)[..., None], sn, 0.0)


@functools.partial(jax.jit, static_argnames=("spec",))
def _make_belief(poses: Array, log_w: Array, points: Array, normals: Array,
                 spec: GridSpec) -> Belief:
    poses = jnp.asarray(poses, jnp.float32)
    q = se3.quat_normalize(se3.quaternion(poses))
    poses = se3.make_pose(se3.position(poses), q)
    world = se3.pose_apply(poses, points)                   # [H, P, 3]
    world_n = se3.pose_rotate(poses, normals)
    cells, nrm = _dedupe_rows(spec.flat_index(world), world_n)
    return Belief(poses=poses, log_w=log_normalize(log_w), cells=cells, normals=nrm)


def make_belief(poses: Array, log_w: Array, surface: SurfaceModel, spec: GridSpec) -> Belief:
    """Build a belief from weighted hypotheses.

    Args:
      poses: ``[H, 7]`` hypotheses (quaternions are normalised).
      log_w: ``[H]`` log-weights, unnormalised is fine, ``-inf`` allowed.
      surface: the collision model in the object frame (the 95% scaled surface of paper §IV,
        ``nbpe.objects.scale_surface``): ``points [P, 3]``, ``normals [P, 3]``.
      spec: the occupancy grid.
    Returns:
      :class:`Belief` with ``cells [H, P]`` = J(x) (sorted per row, repeats and points outside
      the grid as -1) and world ``normals [H, P, 3]`` aligned with them.
    Raises:
      ValueError: on shapes that do not match.
    """
    ps, ws = np.shape(poses), np.shape(log_w)
    pts, nrm = np.shape(surface.points), np.shape(surface.normals)
    if len(ps) != 2 or ps[1] != 7 or ps[0] < 1:
        raise ValueError(f"make_belief: poses must be [H, 7] with H >= 1, got {ps}")
    if ws != ps[:1]:
        raise ValueError(f"make_belief: log_w must be [H] = [{ps[0]}], got {ws}")
    if len(pts) != 2 or pts[1] != 3 or pts[0] < 1 or nrm != pts:
        raise ValueError(f"make_belief: surface points and normals must be [P, 3], got {pts} "
                         f"and {nrm}")
    if not isinstance(spec, GridSpec):
        raise ValueError(f"make_belief: spec must be a GridSpec, got {type(spec).__name__}")
    return _make_belief(poses, log_w, jnp.asarray(surface.points, jnp.float32),
                        jnp.asarray(surface.normals, jnp.float32), spec)


def _check_grid(belief: Belief, log_odds: Array, where: str) -> None:
    if not isinstance(belief, Belief):
        raise ValueError(f"{where}: belief must be a Belief, got {type(belief).__name__}")
    if np.ndim(log_odds) != 1 or np.shape(log_odds)[0] < 1:
        raise ValueError(f"{where}: log_odds must be a flat grid [G], got shape "
                         f"{np.shape(log_odds)}")


@jax.jit
def entropy(belief: Belief) -> Array:
    """Entropy (nats) of the normalised weights, ``-sum_i w_i log w_i``; 0 if collapsed."""
    lw = log_normalize(belief.log_w)
    w = jnp.exp(lw)
    return -jnp.sum(jnp.where(w > 0, w * lw, 0.0))


@jax.jit
def effective_sample_size(belief: Belief) -> Array:
    """Kish's effective sample size ``1 / sum_i w_i^2`` (in ``[1, H]``); 0 if collapsed."""
    w = _weights(belief.log_w)
    s2 = jnp.sum(jnp.square(w))
    return jnp.where(s2 > 0, 1.0 / jnp.where(s2 > 0, s2, 1.0), 0.0)


@jax.jit
def mean_pose(belief: Belief) -> Array:
    """Weighted mean pose ``[7]``: weighted mean position and the weighted quaternion average
    (``se3.quat_average``). Finite even when collapsed (then the mean of the slots)."""
    w = _weights(belief.log_w)
    w = jnp.where(jnp.sum(w) > 0, w, jnp.full_like(w, 1.0 / w.shape[0]))
    pos = jnp.sum(w[:, None] * se3.position(belief.poses), axis=0)
    return se3.make_pose(pos, se3.quat_average(se3.quaternion(belief.poses), w))


@jax.jit
def best_pose(belief: Belief) -> Array:
    """The highest-weight hypothesis ``[7]`` (the first slot if collapsed)."""
    return belief.poses[jnp.argmax(belief.log_w)]


@jax.jit
def _prune(belief: Belief, threshold: Array) -> Belief:
    lw = log_normalize(belief.log_w)
    # log(threshold) is -inf for threshold 0 (prune nothing); comparisons with -inf are safe.
    cut = jnp.max(lw) + jnp.log(threshold)
    keep = lw >= cut
    return Belief(poses=belief.poses, log_w=log_normalize(jnp.where(keep, lw, -jnp.inf)),
                  cells=belief.cells, normals=belief.normals)


def prune(belief: Belief, *, threshold: float) -> Belief:
    """Drop hypotheses whose weight is below ``threshold`` times the largest weight: their
    ``log_w`` becomes ``-inf`` and the rest is renormalised (paper §IV). Shapes unchanged;
    the best hypothesis always survives (unless the belief is collapsed).

    Args:
      threshold: in ``[0, 1]``; 0 keeps everything.
    """
    if not isinstance(belief, Belief):
        raise ValueError(f"prune: belief must be a Belief, got {type(belief).__name__}")
    if isinstance(threshold, int | float) and not 0.0 <= threshold <= 1.0:
        raise ValueError(f"prune: threshold must lie in [0, 1], got {threshold}")
    return _prune(belief, jnp.asarray(threshold, jnp.float32))


def check_belief(belief: Belief) -> Belief:
    """Return ``belief`` unchanged, or raise :class:`BeliefCollapsed` if no hypothesis has a
    finite weight. Python level (reads the weights back from the device)."""
    lw = np.asarray(belief.log_w)
    if not np.any(np.isfinite(lw)):
        raise BeliefCollapsed(
            f"all {lw.size} hypotheses have zero weight; re-sample the prior with more chains "
            "or wider bandwidths, or relax the occupancy evidence (see BeliefCollapsed)")
    return belief
