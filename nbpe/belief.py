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

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import se3
from nbpe.occupancy import GridSpec, SensorModel, logit
from nbpe.types import SurfaceModel, pytree_dataclass

Array = jax.Array

_DEFAULT_SENSOR = SensorModel()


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


@pytree_dataclass
class CellTable:
    """Cell-to-hypotheses lookup tables of eqs. 6-7 as flat sorted arrays (static shapes).

    The ``H * P`` (cell, hypothesis) pairs of a belief, sorted by cell and, within a cell, by
    hypothesis. Pairs of hypotheses with zero weight and entries of ``J(x)`` that are -1 (outside
    the grid, repeats) carry ``cell = -1`` and sit at the end, beyond ``offsets[G]``.

    Attributes:
      cell: ``[H * P]`` int32 sorted flat cell ids; -1 for the unused tail.
      hypothesis: ``[H * P]`` int32 hypothesis index i of each pair.
      normal: ``[H * P, 3]`` world normal n(i, j) of each pair (eq. 7).
      offsets: ``[G + 1]`` int32: the pairs of cell j are ``offsets[j]:offsets[j + 1]``
        (eq. 6: I(j)); ``offsets[G]`` is the number of used pairs.
    """

    cell: Array
    hypothesis: Array
    normal: Array
    offsets: Array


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


@dataclasses.dataclass(frozen=True)
class OccupancyEvidence:
    """What the occupancy grid of the depth view tells the prior belief (eqs. 2-3).

    The paper's eq. 3 multiplies each hypothesis' weight by ``p(m_j = 1 | z) / psi`` over
    *every* cell of its footprint J(x): observed-occupied cells raise it, observed-free cells
    lower it. nbpe's prior weight (eq. 1, :func:`nbpe.prior.prior_log_weights`) is already
    the likelihood of the *same* depth points, so the occupied cells count that evidence a
    second time; and because J(x) is a set of 5 mm cells, the occupied term mostly measures
    how many distinct surface cells a hypothesis' points happen to fall into, not how well it
    fits. On the default mug scene (seed 0) it varies by ~5 nats among the ~20 hypotheses
    that fit the view to a few mm with the handle hidden, so the prior sat on 2-3 of them
    (effective sample size 2.5) picked by that cell-counting noise, not by the fit; the first
    action then ruled those out and left the largest weight on a handle 115 deg off.

    ``cells="free"`` (the default) keeps what eq. 1 cannot know, visibility: a cell observed
    free (``p_j < psi``) contributes ``log(p_j / psi) < 0``, every other cell a factor 1
    (log-ratio 0), i.e.
    the likelihood of the free-space observations given that the object occupies J(x); the
    observed surface enters once, through eq. 1. ``cells="all"`` is eq. 3 as written.

    ``position_sigma`` (m) > 0 additionally treats each footprint point as known only to
    ``N(0, position_sigma^2)`` per axis (the hypothesis stands for the poses within the
    prior's final kernel, ~2.3 mm for the mug, and J(x) keeps only the cell, not the point
    within it): the per-cell ratio ``r_j = p_j / psi`` (after the ``cells`` rule) is replaced
    by its Gaussian average over neighbouring cells before the log, ``log sum_k g_jk r_k``
    (separable, truncated at ``3 sigma``, edge cells repeated). It needs the grid's shape
    (``spec`` of :func:`reweight_by_occupancy`). ``0`` looks each cell up exactly.

    Attributes:
      cells: ``"free"`` or ``"all"`` (see above).
      position_sigma: footprint point position uncertainty (m), ``>= 0``.
    """

    cells: str = "free"
    position_sigma: float = 0.0

    def __post_init__(self) -> None:
        if self.cells not in ("free", "all"):
            raise ValueError(f"OccupancyEvidence.cells must be 'free' or 'all', got "
                             f"{self.cells!r}")
        v = self.position_sigma
        if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v)
                                                                         and v >= 0):
            raise ValueError(f"OccupancyEvidence.position_sigma must be a finite number >= 0 "
                             f"(m), got {v!r}")


_DEFAULT_EVIDENCE = OccupancyEvidence()


def _gaussian_taps(sigma_cells: float) -> np.ndarray:
    """Normalised 1-D Gaussian taps of std ``sigma_cells`` (cells), radius ``ceil(3 sigma)``."""
    radius = max(1, int(math.ceil(3.0 * sigma_cells)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * np.square(x / sigma_cells))
    return (g / g.sum()).astype(np.float32)


def _blur_axis(x: Array, taps: np.ndarray, axis: int) -> Array:
    """Convolve ``x`` with ``taps`` along ``axis``, edges repeated (``mode="nearest"``)."""
    r = (taps.shape[0] - 1) // 2
    n = x.shape[axis]
    idx = np.clip(np.arange(-r, n + r), 0, n - 1)
    xp = jnp.take(x, jnp.asarray(idx), axis=axis)
    out = jnp.zeros_like(x)
    for k, t in enumerate(taps):
        out = out + float(t) * jax.lax.slice_in_dim(xp, k, k + n, axis=axis)
    return out


def occupancy_log_ratio(log_odds: Array, sensor: SensorModel = _DEFAULT_SENSOR,
                        evidence: OccupancyEvidence = _DEFAULT_EVIDENCE,
                        spec: GridSpec | None = None) -> Array:
    """Per-cell log-likelihood ratio ``[G]`` that :func:`reweight_by_occupancy` sums over each
    footprint (see :class:`OccupancyEvidence` for the model). Unknown cells give exactly 0.

    Args:
      log_odds: ``[G]`` occupancy grid (log-odds).
      sensor: its prior ``psi``.
      evidence: which cells count and the footprint's position uncertainty.
      spec: the grid; required when ``evidence.position_sigma > 0``.
    Raises:
      ValueError: ``position_sigma > 0`` without a ``spec``, or a ``spec`` of another size.
    """
    if evidence.position_sigma > 0:
        if not isinstance(spec, GridSpec):
            raise ValueError("occupancy_log_ratio: OccupancyEvidence.position_sigma > 0 needs "
                             "the grid's spec (its 3-D shape)")
        if spec.num_cells != np.shape(log_odds)[0]:
            raise ValueError(f"occupancy_log_ratio: spec has {spec.num_cells} cells, log_odds "
                             f"{np.shape(log_odds)[0]}")
    return _log_ratio(jnp.asarray(log_odds, jnp.float32), sensor, evidence,
                      spec if evidence.position_sigma > 0 else None)


@functools.partial(jax.jit, static_argnames=("sensor", "evidence", "spec"))
def _log_ratio(log_odds: Array, sensor: SensorModel, evidence: OccupancyEvidence,
               spec: GridSpec | None) -> Array:
    # log(p_j / psi) per cell; p_j = sigmoid(l_j), so an unknown cell (l_j = logit(psi))
    # contributes exactly log(psi / psi) = 0 up to rounding.
    ratio = jax.nn.log_sigmoid(log_odds) - jnp.log(jnp.float32(sensor.psi))
    ratio = jnp.where(log_odds == logit(sensor.psi), 0.0, ratio)
    if evidence.cells == "free":
        ratio = jnp.minimum(ratio, 0.0)
    if spec is None:
        return ratio
    # Average the ratio itself (not its log) over the point's position uncertainty.
    taps = _gaussian_taps(evidence.position_sigma / spec.cell)
    lin = jnp.exp(ratio).reshape(spec.shape)
    for axis in range(3):
        lin = _blur_axis(lin, taps, axis)
    return jnp.log(jnp.maximum(lin.reshape(-1), 1e-30))


@jax.jit
def _reweight(belief: Belief, ratio: Array) -> Belief:
    g = ratio.shape[0]
    valid = (belief.cells >= 0) & (belief.cells < g)
    per_point = jnp.where(valid, ratio[jnp.clip(belief.cells, 0, g - 1)], 0.0)
    log_lik = jnp.sum(per_point, axis=1)
    return Belief(poses=belief.poses, log_w=log_normalize(belief.log_w + log_lik),
                  cells=belief.cells, normals=belief.normals)


def reweight_by_occupancy(belief: Belief, log_odds: Array,
                          sensor: SensorModel = _DEFAULT_SENSOR, *,
                          evidence: OccupancyEvidence = _DEFAULT_EVIDENCE,
                          spec: GridSpec | None = None) -> Belief:
    """Eqs. 2-3 in log space: ``log_w_i += sum_{j in J(x_i)} rho_j`` with the per-cell
    log-ratio ``rho_j`` of :func:`occupancy_log_ratio`.

    Default (``OccupancyEvidence(cells="free")``): ``rho_j = min(0, log(p(m_j = 1 | z) /
    psi))``, the free-space (visibility) evidence only — a hypothesis loses weight for every
    footprint cell the view saw free, and the observed surface, which eq. 1 already scored,
    is not counted again (see :class:`OccupancyEvidence` for why and for the paper's form,
    ``cells="all"``). The ratio to the prior ``psi`` makes an all-unknown grid change
    nothing. Cells of -1 do not count.

    Args:
      belief: the belief.
      log_odds: ``[G]`` occupancy grid (log-odds) with the measurements integrated.
      sensor: its prior ``psi``.
      evidence: the evidence model (:class:`OccupancyEvidence`).
      spec: the grid (needed only with ``evidence.position_sigma > 0``).
    Returns:
      the belief with renormalised ``log_w`` (all ``-inf`` if every weight vanished).
    """
    _check_grid(belief, log_odds, "reweight_by_occupancy")
    if not isinstance(evidence, OccupancyEvidence):
        raise ValueError(f"reweight_by_occupancy: evidence must be an OccupancyEvidence, got "
                         f"{type(evidence).__name__}")
    return _reweight(belief, occupancy_log_ratio(log_odds, sensor, evidence, spec))


@jax.jit
def _posterior(belief: Belief, log_odds: Array) -> Array:
    g = log_odds.shape[0]
    w = _weights(belief.log_w)
    valid = (belief.cells >= 0) & (belief.cells < g)
    idx = jnp.where(valid, belief.cells, g).reshape(-1)
    wv = jnp.broadcast_to(w[:, None], belief.cells.shape).reshape(-1)
    # J(x_i) lists each cell once, so this is sum_{i: j in J(x_i)} w_i.
    mass = jnp.zeros((g,), jnp.float32).at[idx].add(wv, mode="drop")
    p = jax.nn.sigmoid(log_odds)
    return jnp.clip(p + (1.0 - p) * mass, 0.0, 1.0)


def occupancy_posterior(belief: Belief, log_odds: Array) -> Array:
    """Eqs. 4-5: ``p(m_j | z) = p_j + (1 - p_j) * sum_{i: j in J(x_i)} w_i``.

    A cell covered by hypothesis i is occupied if the object is at ``x_i`` and otherwise
    keeps its measured probability ``p_j = sigmoid(log_odds_j)``.

    Args:
      belief: the belief (normalised weights; a collapsed belief adds nothing).
      log_odds: ``[G]`` occupancy grid.
    Returns:
      ``[G]`` float32 occupancy probabilities in ``[0, 1]``.
    """
    _check_grid(belief, log_odds, "occupancy_posterior")
    return _posterior(belief, jnp.asarray(log_odds, jnp.float32))


@functools.partial(jax.jit, static_argnames=("num_cells",))
def _cell_table(belief: Belief, num_cells: int) -> CellTable:
    h, p = belief.cells.shape
    g = num_cells
    alive = belief.log_w > -jnp.inf
    cells = jnp.where(alive[:, None] & (belief.cells >= 0) & (belief.cells < g),
                      belief.cells, -1).reshape(-1)
    hyp = jnp.broadcast_to(jnp.arange(h, dtype=jnp.int32)[:, None], (h, p)).reshape(-1)
    key = jnp.where(cells >= 0, cells, g)
    # Pairs are laid out hypothesis-major, so a stable sort by cell keeps hypotheses ordered
    # within each cell; unused pairs (key g) go to the end.
    order = jnp.argsort(key, stable=True)
    skey = key[order]
    offsets = jnp.searchsorted(skey, jnp.arange(g + 1, dtype=skey.dtype), side="left")
    return CellTable(cell=jnp.where(skey < g, skey, -1).astype(jnp.int32),
                     hypothesis=hyp[order],
                     normal=belief.normals.reshape(-1, 3)[order],
                     offsets=offsets.astype(jnp.int32))


def cell_table(belief: Belief, spec: GridSpec) -> CellTable:
    """Eqs. 6-7: the cell-to-hypotheses table I(j) and the normal table n(i, j).

    Built in JAX with static shapes (``H * P`` pairs). Hypotheses with zero weight are left
    out (their pairs are in the unused tail), so I(j) lists only live hypotheses.

    Args:
      belief: the belief (``cells`` must index ``spec``'s grid).
      spec: the occupancy grid.
    """
    if not isinstance(belief, Belief):
        raise ValueError(f"cell_table: belief must be a Belief, got {type(belief).__name__}")
    if not isinstance(spec, GridSpec):
        raise ValueError(f"cell_table: spec must be a GridSpec, got {type(spec).__name__}")
    return _cell_table(belief, spec.num_cells)


def _check_cell(table: CellTable, j: int) -> int:
    g = int(np.shape(table.offsets)[0]) - 1
    j = int(j)
    if not 0 <= j < g:
        raise ValueError(f"cell index j must lie in [0, {g}), got {j}")
    return j


def hypotheses_of(table: CellTable, j: int) -> np.ndarray:
    """I(j): the (live) hypotheses whose footprint covers cell ``j``, ascending. For
    inspection and tests (Python level, dynamic size)."""
    j = _check_cell(table, j)
    off = np.asarray(table.offsets)
    return np.asarray(table.hypothesis)[off[j]:off[j + 1]]


def normals_of(table: CellTable, j: int) -> np.ndarray:
    """n(i, j) for the hypotheses of :func:`hypotheses_of` (same order), ``[l_j, 3]``."""
    j = _check_cell(table, j)
    off = np.asarray(table.offsets)
    return np.asarray(table.normal)[off[j]:off[j + 1]]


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


@jax.jit
def _pose_spread(poses: Array, log_w: Array, quats: Array, axis: Array, has_axis: Array,
                 center: Array) -> PoseSpread:
    w = _weights(log_w)
    w = jnp.where(jnp.sum(w) > 0, w, jnp.full_like(w, 1.0 / w.shape[0]))
    q = se3.quat_normalize(se3.quaternion(poses))
    c = se3.position(poses) + se3.quat_rotate(q, center)
    mean = jnp.sum(w[:, None] * c, axis=0)
    pos = jnp.sqrt(jnp.sum(w * jnp.sum(jnp.square(c - mean), axis=-1)))
    # Pairwise symmetric distances [H, H] (as se3.rotation_error_sym, both forms at once).
    q_sym = se3.quat_mul(q[:, None, :], quats[None])                 # [H, K, 4]
    rel = se3.quat_mul(se3.quat_conj(q_sym)[:, None], q[None, :, None])  # [H, H, K, 4]
    ang_discrete = 2.0 * jnp.arctan2(jnp.linalg.norm(rel[..., 1:], axis=-1),
                                     jnp.abs(rel[..., 0]))
    a = se3.quat_rotate(q_sym, axis)                                 # [H, K, 3]
    b = se3.quat_rotate(q, axis)                                     # [H, 3]
    ang_axis = jnp.arctan2(jnp.linalg.norm(jnp.cross(a[:, None], b[None, :, None]), axis=-1),
                           jnp.sum(a[:, None] * b[None, :, None], axis=-1))
    d = jnp.min(jnp.where(has_axis, ang_axis, ang_discrete), axis=-1)  # [H, H]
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
