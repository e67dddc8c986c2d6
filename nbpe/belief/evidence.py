"""The depth view's occupancy grid as evidence on the belief (eqs. 2-3): the per-hypothesis
log-likelihood ratio of its cells and the reweighting by it."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from nbpe.belief.particles import Belief, _check_grid, log_normalize
from nbpe.occupancy import GridSpec, SensorModel, logit

Array = jax.Array

_DEFAULT_SENSOR = SensorModel()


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
