"""Next best touch or non-touch: the fast stop model (paper eqs. 10-15), the measurement update
(eqs. 8-9) and the expected information gain (eqs. 16-19), for thousands of actions at once.

Shapes: ``A`` actions, ``H`` hypotheses, ``P`` model points, ``T`` timesteps, ``S`` robot
spheres, ``L`` compliant links, ``NJ`` hand joints, ``G`` grid cells, ``NF = 1 + L`` fields.

Model
-----
**Robot occupancy.** A sphere (centre ``c``, radius ``r``) occupies the cells whose *centres*
lie within ``r`` of ``c`` (no half-cell margin: a margin would let a 6 mm phalanx claim a 15 mm
wide band of 5 mm cells and stop on hypotheses it only grazes). Radii above
``GainConfig.max_radius`` (or above their radius class) are clipped to it (the static
rasterisation stencil is sized for it) and flagged in ``GainResult.truncated``.

**Fields.** For one action, field ``F_0[j]`` is the first timestep at which any rigid sphere
occupies cell ``j`` and ``F_{1+l}[j]`` the first timestep at which a sphere of compliant link
``l`` does; ``T`` means never. They are built by scatter-mins of the timestep: each sphere at
each timestep is a static stencil of C z-columns around its centre's cell, and in each column
the covered cells form the interval ``|z_j - c_z| <= sqrt(r^2 - d_xy^2)`` (the exact centre-in-
sphere test, computed once per column, not per cell). A cell that the same sphere already
occupied at ``t - 1`` is skipped at ``t``: this is exact (its first time is already
``<= t - 1``) and removes most memory writes when spheres move less than their radius per step.
The first time *any* sphere occupies ``j`` is
``F_all = min_k F_k``. A hypothesis' first contact times are then gathers of the fields at its
cells ``J(x_i)`` followed by a min over its points (DESIGN.md's lookup; eqs. 6-7 in the
point-to-cell direction): one row gather per model point per action replaces a check against
every sphere at every timestep (``occupancy="direct"`` does that check, as a baseline).

**Stop model (eqs. 10-15).** With ``t_rigid(i) = min_p F_0[J_p(x_i)]`` (Gamma of eq. 13: any
rigid sphere overlapping the hypothesis' 95 %-scaled model points), ``t_l(i) = min_p
F_{1+l}[J_p(x_i)]`` and ``n_l(i)`` the table normal ``n(i, j)`` at the *first* point attaining
that minimum, link ``l`` is taken to press with a unit force along ``n_l`` from ``t_l`` on for
the rest of the path (approximation: the contact persists, its magnitude stays 1 N and the
object does not move; the outward normal is the direction in which the object pushes the
finger). The hand deflects by eq. 12 under that force,
``dq(t) = C sum_{l: t_l <= t} J_l(t)^T n_l`` with ``C = Sweep.compliance`` and
``J_l(t) = Sweep.contact_jac[t, l]``, and the joint offset of eq. 10 is
``dq_M(t) = ||dq(t)||_M`` with ``M = diag(q_weights)`` (``q_weights = 1 / sigma_q^2``). The
action stops at ``s(a, i) = min(t_rigid, first t with dq_M(t) > q_thres)``, or runs to the end
(``s = T``, "never"). Eq. 13 is deterministic per hypothesis, so eq. 14 is
``p(stop at tau) = sum_i w_i [s_i = tau]`` and eq. 15 is read as the survival function
``S(tau) = sum_i w_i [s_i > tau]`` (the paper's product over timesteps of per-step "not
stopped" probabilities reduces to this when each hypothesis stops deterministically; its
uniform prior ``1 / tau_max`` over timesteps cancels in the normalisation).

**Measurement (eqs. 8-9).** If the action stopped at ``tau`` (``tau = T``: never), the robot
occupied every cell with ``F_all[j] < tau`` (the configuration at the stop itself is in contact
and is not measured free). Those cells become ``swept_log_odds(l_j)`` (eq. 9, from
``nbpe.occupancy``), and eq. 3 in ratio form gives each hypothesis the log-likelihood
``L_i(tau) = sum_p [F_all[J_p(x_i)] < tau] log(p'_j / p_j)`` with ``p = sigmoid(l)``: J(x) is
deduplicated, so each cell counts once. All ``T + 1`` outcomes come at once from a scatter-add of
each point's ratio into bin ``F_all + 1`` and a cumulative sum over bins. The nominal,
contact-free hand is taken as the swept volume. By default (``free_space_from="rigid"``) only
the rigid spheres' field ``F_0`` is free-space evidence: a compliant finger may touch the true
object below the joint-offset threshold, deflect and go on, so its nominal cells after that
contact are not free, and counting them would let the outcome a hypothesis itself generates
contradict it. Compliant links then inform through the stop model alone. After execution the
*measured* configuration can be swept with ``free_space_from="all"`` (a deflected finger does
not overlap what it touches).

``free_space`` is the paper's model: only free space is measured. ``free_space_and_contact``
(beyond the paper) adds the stop time itself as evidence, with noise ``eps = contact_noise``:
``p(tau | i) = 1 - eps`` if ``s_i = tau`` and ``eps / T`` for each of the ``T`` other outcomes
(a proper distribution over the ``T + 1`` outcomes). Hypotheses that predict no contact by
``tau``, or an earlier one, lose about ``log(T / eps)`` nats. With ``contact_window = k > 0``
the ``1 - eps`` is spread over the ``n_i`` stops within ``k`` timesteps of ``s_i`` and
``eps`` over the other ``T + 1 - n_i`` outcomes.

**Gain (eqs. 16-19).** ``w'_i(tau) ∝ w_i exp(L_i(tau) [+ log p(tau | i)])`` and
``KL(tau) = sum_i w'_i (log w'_i - log w_i)``. The expected gain is
``sum_{tau=0..T} p(tau) KL(tau)`` where ``p(tau)`` is eq. 14's stop distribution under
``free_space`` (as in the paper: the stop only weights the outcomes) and the predictive
``sum_i w_i p(tau | i)`` under ``free_space_and_contact`` (the expected gain is then the mutual
information between pose and outcome). Eq. 17's gain density is ``KL`` per outcome, returned as
``GainResult.kl``. ``a* = argmax`` of ``gain - impact_weight * impact`` over valid actions, with
``impact`` the probability of a rigid-contact stop (the F/T-threshold stops that push the
object); ``impact_weight = 0`` (default) is the paper's criterion.

Scale
-----
The scorer maps over chunks of ``chunk_size`` actions (``lax.map`` over chunks, ``vmap`` within
one), so memory grows with the chunk, not with ``A``. Within a chunk the fields are laid out
action-minor, ``[R, C, NF]``: each model point gathers one contiguous row holding all ``C``
actions' first times (one random access per point per chunk, coalesced on GPUs). The fields
cover only the bounding box of the belief's cells (``GainConfig.region``), which is all any
hypothesis reads: less memory to clear per action and a working set that stays in cache.
:func:`bytes_per_action` estimates one
action's working set; for the SoftHand-like robot (89 spheres, 65 of them in a 1 cm radius
class, L = 15, NJ = 19), P = 500 and 5 mm cells: about 19 MB at H = 512, T = 32 on a 64^3 grid
(fields 5.3, raster 5.4, gathered rows 3.9, deflection 4.0) and about 52 MB at H = 1024,
T = 64 on a 96^3 grid (fields 16.5, raster 10.8, gathered 7.8, deflection 16.0): a chunk of 32
needs under 2 GB, whatever ``A``. Per action the work is a raster of ``T * sum_s C_s W_s`` cells
(the scatter), ``H * P`` row gathers of ``NF`` bytes, and ``T * H * 3 L * NJ`` multiply-adds
for the deflection. With a mesh
the action axis is split over devices by ``shard_map`` (belief and grid replicated) and every
device maps over its own chunks: results are identical to one device because every chunk runs
the same program.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from nbpe.belief import Belief
from nbpe.occupancy import GridSpec, SensorModel, integrate_swept, swept_log_odds
from nbpe.types import Actions, Sweep, pytree_dataclass, replace

Array = jax.Array

_MEASUREMENTS = ("free_space", "free_space_and_contact")
_OCCUPANCY = ("fields", "direct")
_DTYPES = {"int8": jnp.int8, "int16": jnp.int16, "int32": jnp.int32}
_HI = lax.Precision.HIGHEST  # no TF32/bf16 passes: the deflection is compared to a threshold


@dataclasses.dataclass(frozen=True)
class GainConfig:
    """Static configuration of the stop model, measurement model and scorer (hashable).

    Attributes:
      measurement: ``"free_space"`` (the paper: only the swept free space is evidence) or
        ``"free_space_and_contact"`` (the stop time is evidence too, see the module docstring).
      contact_noise: ``eps`` in (0, 1) of ``free_space_and_contact``: probability that the
        observed stop time is not the one the stop model predicts for the true pose (a false or
        missed contact detection, or a stop model error), spread uniformly over the ``T`` other
        outcomes. Small values make the stop nearly decisive.
      contact_window: tolerance (timesteps) of ``free_space_and_contact``'s stop evidence: the
        probability ``1 - eps`` is spread evenly over the stops within this many timesteps of
        the predicted one (0: that timestep only). A stop model that predicts contact a step or
        two late (the 95 % collision model, the sphere model of the hand) then still credits
        the hypotheses whose contact the real stop most likely was.
      q_thres: joint-offset threshold of eq. 13 on ``||dq||_M`` (dimensionless: ``M`` is
        ``diag(1 / sigma_q^2)``), e.g. 3 = three standard deviations of joint noise.
      chunk_size: actions per chunk (``vmap`` width). ``None``: 1 on CPU (per-action gathers
        are fastest there), 32 on accelerators.
      impact_weight: weight (nats per unit probability) of the expected rigid-contact stop in the
        impact-aware score ``gain - impact_weight * impact``; 0 = the paper's criterion.
      sensor: occupancy sensor model; ``beta`` is eq. 9's false-positive rate.
      max_radius: largest robot sphere radius (m) the static stencil covers; larger spheres are
        clipped to it and flagged.
      field_dtype: integer type of the first-occupancy fields (holds 0..T): ``"int8"`` (T <= 127,
        least memory), ``"int16"`` or ``"int32"`` (native atomics on GPUs).
      occupancy: ``"fields"`` (scatter fields, gather per point: the fast path) or ``"direct"``
        (check every model point against every sphere at every timestep: the baseline the fields
        avoid, O(H P T S) per action; same results).
      keep_stop_time: return ``GainResult.stop_time [A, H]`` (set False for very large ``A``).
      free_space_from: which spheres' swept cells are free-space evidence. ``"rigid"`` (the
        planner's default): only rigid links. A compliant finger that meets the true object
        below the joint-offset threshold deflects and keeps going, so the cells its *nominal*
        configuration occupies after that contact are not free; counting them would make a
        hypothesis contradict its own outcome. With only the stop time as the outcome, the
        consistent model is that compliant links inform through the stop model (eqs. 12-13)
        alone. ``"all"``: every sphere, for an update from the *measured* configuration of an
        executed action (a deflected finger does not overlap the object it touches).
      radius_classes: smaller stencils for small spheres, ``((r_1, n_1), (r_2, n_2), ...)``
        with ascending ``r_k <= max_radius``: after sorting each action's spheres by radius, the
        first ``n_1`` are rasterised with a stencil for ``r_1``, the next ``n_2`` for ``r_2``,
        the rest for ``max_radius``. A sphere larger than its class radius is clipped to it and
        flagged, so the counts must come from the robot (:func:`radius_classes_for`). The
        SoftHand's many ~9 mm phalanx spheres need ~1/4 of the 2 cm stencil's cells.
      region: which cells the scorer's fields cover. ``"belief"`` (default): the bounding box
        of the belief's cells (rounded up to 8 cells; it only grows between calls of one
        scorer, so a shrinking belief does not recompile): no hypothesis reads a cell outside
        it, so results are identical to ``"grid"`` (the whole grid) with less memory to clear
        and fewer windows to write. A belief passed as a tracer (the scorer called inside
        ``jit``) uses the whole grid.
      deflection_precision: matmul algorithm of the deflection (eq. 12) on accelerators:
        ``"float32"`` (exact float32 products) or ``"tf32x3"`` (three TF32 tensor-core passes,
        about float32 accuracy, relative error ~1e-6, much faster on NVIDIA GPUs). The CPU
        always computes in float32. A joint offset within that relative error of ``q_thres``
        may then stop one timestep apart.
    """

    measurement: Literal["free_space", "free_space_and_contact"] = "free_space"
    contact_noise: float = 0.01
    contact_window: int = 0
    q_thres: float = 3.0
    chunk_size: int | None = None
    impact_weight: float = 0.0
    sensor: SensorModel = SensorModel()
    max_radius: float = 0.02
    field_dtype: Literal["int8", "int16", "int32"] = "int8"
    occupancy: Literal["fields", "direct"] = "fields"
    keep_stop_time: bool = True
    free_space_from: Literal["rigid", "all"] = "rigid"
    radius_classes: tuple[tuple[float, int], ...] = ()
    region: Literal["belief", "grid"] = "belief"
    deflection_precision: Literal["float32", "tf32x3"] = "float32"

    def __post_init__(self) -> None:
        if self.measurement not in _MEASUREMENTS:
            raise ValueError(f"GainConfig.measurement must be one of {_MEASUREMENTS}, got "
                             f"{self.measurement!r}")
        if self.occupancy not in _OCCUPANCY:
            raise ValueError(f"GainConfig.occupancy must be one of {_OCCUPANCY}, got "
                             f"{self.occupancy!r}")
        if self.field_dtype not in _DTYPES:
            raise ValueError(f"GainConfig.field_dtype must be one of {tuple(_DTYPES)}, got "
                             f"{self.field_dtype!r}")
        if not (isinstance(self.contact_window, int | np.integer) and self.contact_window >= 0):
            raise ValueError(f"GainConfig.contact_window must be an int >= 0, got "
                             f"{self.contact_window!r}")
        if not 0.0 < self.contact_noise < 1.0:
            raise ValueError(f"GainConfig.contact_noise must lie in (0, 1), got "
                             f"{self.contact_noise}")
        if not (np.isfinite(self.q_thres) and self.q_thres > 0):
            raise ValueError(f"GainConfig.q_thres must be positive and finite, got {self.q_thres}")
        if self.chunk_size is not None and (not isinstance(self.chunk_size, int | np.integer)
                                            or self.chunk_size < 1):
            raise ValueError(f"GainConfig.chunk_size must be a positive int or None, got "
                             f"{self.chunk_size!r}")
        if not (np.isfinite(self.impact_weight) and self.impact_weight >= 0):
            raise ValueError(f"GainConfig.impact_weight must be finite and >= 0, got "
                             f"{self.impact_weight}")
        if not (np.isfinite(self.max_radius) and self.max_radius > 0):
            raise ValueError(f"GainConfig.max_radius must be positive (m), got {self.max_radius}")
        rc = tuple((float(r), int(n)) for r, n in self.radius_classes)
        object.__setattr__(self, "radius_classes", rc)
        radii = [r for r, _ in rc]
        if any(not 0 < r <= self.max_radius for r in radii) or radii != sorted(radii) or any(
                n < 0 for _, n in rc):
            raise ValueError(f"GainConfig.radius_classes must be ((radius, count), ...) with "
                             f"ascending radii in (0, max_radius] and counts >= 0, got {rc}")
        if self.region not in ("belief", "grid"):
            raise ValueError(f"GainConfig.region must be 'belief' or 'grid', got "
                             f"{self.region!r}")
        if self.deflection_precision not in ("float32", "tf32x3"):
            raise ValueError(f"GainConfig.deflection_precision must be 'float32' or 'tf32x3', "
                             f"got {self.deflection_precision!r}")
        if self.free_space_from not in ("rigid", "all"):
            raise ValueError(f"GainConfig.free_space_from must be 'rigid' or 'all', got "
                             f"{self.free_space_from!r}")
        if not isinstance(self.sensor, SensorModel):
            raise ValueError(f"GainConfig.sensor must be a SensorModel, got {type(self.sensor)}")


@pytree_dataclass
class GainResult:
    """Scores of ``A`` candidate actions (produced by the scorer of :func:`make_scorer`).

    Attributes:
      gain: ``[A]`` expected information gain (nats, eq. 18), >= 0.
      score: ``[A]`` ``gain - impact_weight * impact``; ``-inf`` for invalid actions.
      kl: ``[A, T + 1]`` KL divergence of the posterior from the prior for each outcome ``tau``
        (``tau = T``: the action never stopped), >= 0.
      p_stop: ``[A, T + 1]`` eq. 14: probability of stopping at ``tau`` (``tau = T``: never).
      p_outcome: ``[A, T + 1]`` outcome distribution the expectation uses (``p_stop`` under
        ``free_space``, the noisy predictive under ``free_space_and_contact``); sums to 1.
      survival: ``[A, T + 1]`` eq. 15: probability of not having stopped by ``tau``
        (``sum_i w_i [s_i > tau]``), non-increasing, 0 at ``tau = T``.
      stop_time: ``[A, H]`` int32 stop timestep per hypothesis (``T`` = never), or ``None`` when
        ``keep_stop_time`` is off.
      impact: ``[A]`` probability that the action stops on a rigid contact.
      expected_stop: ``[A]`` expected stop timestep ``sum_tau tau p_stop(tau)``.
      truncated: ``[A]`` bool, a sphere radius exceeded ``max_radius`` and was clipped.
      valid: ``[A]`` bool, the validity the argmax respected.
      best: ``[]`` int32 index of the best valid action (eq. 19; 0 if none is valid).
    """

    gain: Array
    score: Array
    kl: Array
    p_stop: Array
    p_outcome: Array
    survival: Array
    stop_time: Array | None
    impact: Array
    expected_stop: Array
    truncated: Array
    valid: Array
    best: Array


class _Context(NamedTuple):
    """Per-call arrays shared by all actions."""

    cells: Array  # [H, P] int32 J(x) as given (-1: none)
    rows: Array  # [H, P] int32 field rows of those cells (outside: the never-written row)
    origin: Array  # [3] int32 grid cell at which the fields' region starts
    normals: Array  # [H, P, 3]
    log_w: Array  # [H] normalised prior log-weights
    llr: Array  # [H, P] log(p'_j / p_j) of each point's cell (0 outside the grid)
    q_weights: Array  # [NJ] diag(M) of eq. 10


class _Evaluation(NamedTuple):
    """Per-action, per-hypothesis quantities (one action)."""

    stop: Array  # [H] int32, T = never
    rigid_stop: Array  # [H] bool, the stop is a rigid contact
    loglik: Array  # [H, T + 1] log-likelihood of each outcome (free space [+ contact])


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def _sweep_sizes(sweep: Sweep) -> tuple[int, int, int, int]:
    """``(T, S, L, NJ)`` of one (unbatched) sweep; ``ValueError`` on inconsistent shapes."""
    if not isinstance(sweep, Sweep):
        raise ValueError(f"sweep_fn must return an nbpe.types.Sweep, got {type(sweep).__name__}")
    c = jnp.shape(sweep.centers)
    if len(c) != 3 or c[-1] != 3:
        raise ValueError(f"Sweep.centers must be [T, S, 3] for one action, got {c}")
    t, s = c[0], c[1]
    if t < 1:
        raise ValueError("Sweep.centers has no timesteps (T = 0)")
    for name in ("radii", "rigid", "link"):
        if jnp.shape(getattr(sweep, name)) != (s,):
            raise ValueError(f"Sweep.{name} must be [S] = [{s}], got "
                             f"{jnp.shape(getattr(sweep, name))}")
    j = jnp.shape(sweep.contact_jac)
    if len(j) != 4 or j[0] != t or j[2] != 3:
        raise ValueError(f"Sweep.contact_jac must be [T, L, 3, NJ] with T = {t}, got {j}")
    nl, nj = j[1], j[3]
    if jnp.shape(sweep.compliance) != (nj, nj):
        raise ValueError(f"Sweep.compliance must be [NJ, NJ] = [{nj}, {nj}], got "
                         f"{jnp.shape(sweep.compliance)}")
    return t, s, nl, nj


def _check_time_dtype(t: int, config: GainConfig) -> None:
    limit = int(jnp.iinfo(_DTYPES[config.field_dtype]).max)
    if t > limit:
        raise ValueError(f"Sweep has T = {t} timesteps but field_dtype={config.field_dtype!r} "
                         f"holds at most {limit}; use a wider GainConfig.field_dtype")


def _check_belief(belief: Belief, spec: GridSpec) -> tuple[int, int]:
    if not isinstance(belief, Belief):
        raise ValueError(f"belief must be an nbpe.belief.Belief, got {type(belief).__name__}")
    cs = jnp.shape(belief.cells)
    if len(cs) != 2:
        raise ValueError(f"belief.cells must be [H, P], got {cs}")
    h, p = cs
    if jnp.shape(belief.log_w) != (h,):
        raise ValueError(f"belief.log_w must be [H] = [{h}], got {jnp.shape(belief.log_w)}")
    if jnp.shape(belief.normals) != (h, p, 3):
        raise ValueError(f"belief.normals must be [H, P, 3] = [{h}, {p}, 3], got "
                         f"{jnp.shape(belief.normals)}")
    if not jnp.issubdtype(jnp.result_type(belief.cells), jnp.integer):
        raise ValueError(f"belief.cells must be integer flat cell indices, got "
                         f"{jnp.result_type(belief.cells)}")
    if h < 1:
        raise ValueError("belief has no hypotheses (H = 0)")
    return h, p


def _check_log_odds(log_odds: Any, spec: GridSpec) -> None:
    if jnp.shape(log_odds) != (spec.num_cells,):
        raise ValueError(f"log_odds must be [G] = [{spec.num_cells}] for grid {spec.shape}, got "
                         f"{jnp.shape(log_odds)}")


def _is_concrete(x: Any) -> bool:
    """Whether ``x`` has a value now (not a tracer under ``jit``), so it can be validated."""
    try:
        int(x)
    except jax.errors.ConcretizationTypeError:
        return False
    return True


# --------------------------------------------------------------------------------------------
# Robot occupancy: stencil, masked scatters, fields
# --------------------------------------------------------------------------------------------


class _Layout(NamedTuple):
    """Static geometry of the rasterisation (see :func:`_layout`)."""

    shape: tuple[int, int, int]  # cells of the region the fields cover (the grid or a sub-box)
    n: int  # largest |cell offset| per axis from a sphere centre's cell to a cell it covers
    width: int  # z-window length 2 n + 1
    pad: int  # z padding on each side of the field, 2 n
    nzp: int  # padded z extent nz + 4 n
    cols: np.ndarray  # [C, 2] int32 (dx, dy) column offsets that can hold covered cells
    rows: int  # field rows (nx + 1) * ny * nzp: the grid, padded, plus a dump / never plane


@functools.lru_cache(maxsize=64)
def _layout(spec: GridSpec, max_radius: float,
            region: tuple[int, int, int] | None = None) -> _Layout:
    """Rasterisation stencil and padded field layout for spheres up to ``max_radius``, over
    ``region`` cells (a sub-box of the grid, see :func:`_belief_region`; default the grid).

    A sphere is rasterised as C columns of ``width`` cells along z around its centre's cell.
    With the centre at fractional position ``f in [0, 1)^3`` of its cell, offset ``o``'s cell
    centre is ``o + 0.5 - f`` cells away, at least ``max(|o_k| - 0.5, 0)`` per axis, which bounds
    the columns (in x, y) and the window (in z); the 1e-3-cell margin keeps cells that float
    rounding of ``floor`` could shift by one.

    The fields are ``[nx + 1, ny, nz + 4 n, NF]`` (``(nx, ny, nz)`` the region; flattened to
    rows ``[R, NF]``): z is padded by
    ``2 n`` on both sides so that every window that can touch the grid lies in bounds (XLA:CPU
    scatters in-bounds windows fastest; dropping out-of-bounds ones costs more), and the extra
    x-plane ``nx`` holds the dump window (``(nx, 0, 0)``) and the never-written row
    (``(nx, ny - 1, nzp - 1)``) that cells outside the grid read."""
    r = max_radius / spec.cell
    n = int(np.ceil(r + 0.5 + 1e-3))
    ax = np.arange(-n, n + 1)
    d = np.stack(np.meshgrid(ax, ax, indexing="ij"), axis=-1).reshape(-1, 2)
    gap = np.maximum(np.abs(d) - 0.5, 0.0)
    cols = d[np.sum(gap**2, axis=1) <= (r + 1e-3) ** 2].astype(np.int32)
    shape = tuple(int(v) for v in (spec.shape if region is None else region))
    nx, ny, nz = shape
    nzp = nz + 4 * n
    return _Layout(shape=shape, n=n, width=2 * n + 1, pad=2 * n, nzp=nzp, cols=cols,
                   rows=(nx + 1) * ny * nzp)


def _never_row(lay: _Layout) -> int:
    nx, ny, _ = lay.shape
    return (nx * ny + ny - 1) * lay.nzp + lay.nzp - 1


def _cell_rows(spec: GridSpec, lay: _Layout, cells: Array, origin: Array) -> Array:
    """Field rows of flat cell indices (any shape) for the region at grid cell ``origin [3]``;
    -1, out of the grid or out of the region -> the never row."""
    g = spec.num_cells
    ok = (cells >= 0) & (cells < g)
    ijk = spec.unravel(jnp.where(ok, cells, 0)) - jnp.asarray(origin, jnp.int32)
    ok &= jnp.all((ijk >= 0) & (ijk < jnp.asarray(lay.shape, jnp.int32)), axis=-1)
    _, ny, _ = lay.shape
    rows = (ijk[..., 0] * ny + ijk[..., 1]) * lay.nzp + ijk[..., 2] + lay.pad
    return jnp.where(ok, rows, _never_row(lay)).astype(jnp.int32)


_REGION_STEP = 8  # region sizes are rounded up to this many cells (fewer distinct shapes)


@jax.jit
def _cell_bounds(cells: Array, shape: Array) -> Array:
    """``[2, 3]`` int32 lowest and highest cell coordinate of the valid cells (``lo > hi`` if
    none)."""
    g = jnp.prod(shape)
    ok = (cells >= 0) & (cells < g)
    c = jnp.where(ok, cells, 0)
    ijk = jnp.stack([c // (shape[1] * shape[2]), (c // shape[2]) % shape[1], c % shape[2]], -1)
    big = jnp.iinfo(jnp.int32).max
    lo = jnp.min(jnp.where(ok[..., None], ijk, big), axis=tuple(range(cells.ndim)))
    hi = jnp.max(jnp.where(ok[..., None], ijk, -1), axis=tuple(range(cells.ndim)))
    return jnp.stack([lo, hi])


def _belief_region(cells: Any, spec: GridSpec, at_least: tuple[int, int, int] | None = None
                   ) -> tuple[tuple[int, int, int], np.ndarray]:
    """The sub-box of the grid the fields need: the bounding box of the belief's valid cells
    (no hypothesis reads a cell outside it), its size rounded up to ``_REGION_STEP`` cells and at
    least ``at_least`` (so a shrinking belief keeps its compiled shape). Returns ``(region
    shape, origin [3] int32)`` with the region inside the grid."""
    shape = np.asarray(spec.shape, np.int64)
    lo, hi = np.asarray(_cell_bounds(jnp.asarray(cells, jnp.int32),
                                     jnp.asarray(shape, jnp.int32)), np.int64)
    if np.any(lo > hi):  # no valid cell: any region reads only the never row
        lo, hi = np.zeros(3, np.int64), np.zeros(3, np.int64)
    ext = -(-(hi - lo + 1) // _REGION_STEP) * _REGION_STEP
    if at_least is not None:
        ext = np.maximum(ext, np.asarray(at_least, np.int64))
    ext = np.minimum(ext, shape)
    origin = np.minimum(lo, shape - ext)
    return tuple(int(v) for v in ext), origin.astype(np.int32)


def _centre(spec: GridSpec, axis: int, i: Array) -> Array:
    """World coordinate (m) of the centre of integer cell coordinate ``i`` along ``axis``."""
    return spec.lower[axis] + (i.astype(jnp.float32) + 0.5) * spec.cell


def _z_interval(spec: GridSpec, dxy2: Array, cz: Array, r2: Array) -> tuple[Array, Array]:
    """Cells ``iz`` of a column whose centres lie within the sphere: ``z_lo <= iz <= z_hi``
    (empty when ``z_lo > z_hi``), for squared horizontal distance ``dxy2`` (m^2) from the column
    axis to the sphere centre at height ``cz``. The same arithmetic serves the fields and the
    direct baseline, so both make identical decisions."""
    h2 = r2 - dxy2
    h = jnp.sqrt(jnp.maximum(h2, 0.0))
    lo_z, cell = spec.lower[2], spec.cell
    z_lo = jnp.ceil((cz - h - lo_z) / cell - 0.5)
    z_hi = jnp.floor((cz + h - lo_z) / cell - 0.5)
    big = 1 << 20  # clamp before the int cast; no grid is this large
    z_lo = jnp.clip(z_lo, -big, big).astype(jnp.int32)
    z_hi = jnp.where(h2 >= 0, jnp.clip(z_hi, -big, big), -big - 1).astype(jnp.int32)
    return z_lo, z_hi


def _masked_scatter(target: Array, idx: Array, val: Array, keep: Array, combine: str,
                    drop: bool | None = None) -> Array:
    """``target.at[idx].min/add(val)`` for the entries where ``keep``; ``target``'s last element
    is a dump slot that masked entries may write (it must never be read).

    On CPU the scatter is a sequential loop for which in-bounds writes to the dump slot are
    cheapest; elsewhere (GPU) thousands of threads writing one dump address would serialise on
    its atomic, so masked entries are dropped as out of bounds instead (``drop`` forces
    either)."""
    size = target.shape[0]
    idx, val, keep = idx.reshape(-1), val.reshape(-1), keep.reshape(-1)

    def _apply(ix: Array, mode: str) -> Array:
        ref = target.at[ix]
        out = ref.min(val, mode=mode) if combine == "min" else ref.add(val, mode=mode)
        return out

    def _cpu(ix: Array) -> Array:
        return _apply(jnp.where(keep, ix, size - 1), "promise_in_bounds")

    def _other(ix: Array) -> Array:
        return _apply(jnp.where(keep, ix, size), "drop")

    if drop is not None:  # forced (tests run the accelerator variant on CPU)
        return _other(idx) if drop else _cpu(idx)
    return lax.platform_dependent(idx, cpu=_cpu, default=_other)


class _Spheres(NamedTuple):
    """One action's spheres, sorted by radius (ascending) so that the static radius classes of
    ``GainConfig.radius_classes`` are contiguous slices."""

    centers: Array  # [T, S, 3]
    radius: Array  # [S] effective radius: clipped to the sphere's class radius
    slot: Array  # [S] int32 field: 0 rigid, 1 + link compliant
    active: Array  # [S] bool
    truncated: Array  # [] bool: some active sphere was larger than its class radius


def _class_bounds(config: GainConfig, s_n: int) -> list[tuple[int, int, float]]:
    """Static ``(start, stop, radius)`` slices of the radius-sorted spheres: the configured
    classes (counts clipped to ``S``), then the rest at ``max_radius``."""
    out, start = [], 0
    for r, count in config.radius_classes:
        stop = min(start + int(count), s_n)
        if stop > start:
            out.append((start, stop, float(r)))
        start = stop
    if start < s_n:
        out.append((start, s_n, config.max_radius))
    return out


def _spheres(sweep: Sweep, n_links: int, config: GainConfig) -> _Spheres:
    """Sphere labels and effective radii: field 0 for rigid spheres, ``1 + link`` for compliant
    ones; spheres with a non-positive radius or (non-rigid) a link outside ``[0, L)`` are
    inactive. Radii are clipped to their class radius (the stencil's reach) and flagged."""
    rigid = jnp.asarray(sweep.rigid, bool)
    link = jnp.asarray(sweep.link, jnp.int32)
    radius = jnp.asarray(sweep.radii, jnp.float32)
    comp_ok = (link >= 0) & (link < n_links)
    active = (radius > 0) & (rigid | comp_ok)
    slot = jnp.where(rigid, 0, 1 + jnp.clip(link, 0, max(n_links - 1, 0))).astype(jnp.int32)
    centers = jnp.asarray(sweep.centers, jnp.float32)
    if config.radius_classes:
        order = jnp.argsort(jnp.where(active, radius, 0.0), stable=True)
        centers, radius, slot, active = (centers[:, order], radius[order], slot[order],
                                         active[order])
    s_n = radius.shape[0]
    limit = np.full((s_n,), config.max_radius, np.float32)
    for start, stop, r in _class_bounds(config, s_n):
        limit[start:stop] = r
    truncated = jnp.any(active & (radius > limit))
    return _Spheres(centers=centers, radius=jnp.minimum(radius, limit), slot=slot,
                    active=active, truncated=truncated)


def _fields(sweep: Sweep, spec: GridSpec, config: GainConfig, *,
            elementwise: bool | None = None, region: tuple[int, int, int] | None = None,
            origin: Array | None = None) -> Array:
    """First-occupancy fields of one action: ``[R, NF]`` rows of the padded layout of
    :func:`_layout` (``R`` rows, field 0 rigid, ``1 + l`` compliant link ``l``; ``T`` = never),
    over the ``region`` cells of the grid starting at grid cell ``origin [3]`` (default: the
    whole grid). Cells outside the region are not written (nobody reads them).

    Each sphere at each timestep writes its C column windows with one scatter-min per radius
    class: on CPU whole windows (uncovered cells carry the neutral ``T``), elsewhere single cells
    with the uncovered ones dropped (``elementwise``; forced either way by the argument, for
    tests). In the elementwise scatter, cells the same sphere already covered at ``t - 1`` are
    left out: exact, since their first time is already ``<= t - 1`` (same arithmetic at
    ``t - 1`` and ``t``, so no first entry is lost), and on GPU it removes most atomics when
    spheres move less than a radius per step (whole windows cost the same either way, so the
    CPU path skips that test)."""
    t_n, _, n_links, _ = _sweep_sizes(sweep)
    nf = 1 + n_links
    big = _layout(spec, config.max_radius, region)
    nx, ny, _ = big.shape
    origin = jnp.zeros(3, jnp.int32) if origin is None else jnp.asarray(origin, jnp.int32)
    dtype = _DTYPES[config.field_dtype]
    sph = _spheres(sweep, n_links, config)
    field = jnp.full((nx + 1, ny, big.nzp, nf), t_n, dtype)
    for start, stop, r in _class_bounds(config, sph.radius.shape[0]):
        part = _Spheres(centers=sph.centers[:, start:stop], radius=sph.radius[start:stop],
                        slot=sph.slot[start:stop], active=sph.active[start:stop],
                        truncated=sph.truncated)
        field = _scatter_class(field, part, _layout(spec, r), big, spec, origin, t_n,
                               elementwise)
    return field.reshape(big.rows, nf)


def _scatter_class(field: Array, sph: _Spheres, lay: _Layout, big: _Layout, spec: GridSpec,
                   origin: Array, t_n: int, elementwise: bool | None) -> Array:
    """Scatter-min the column windows (stencil ``lay``) of some spheres into ``field``
    (``[nx + 1, ny, nzp, NF]`` over the region ``big.shape`` at grid cell ``origin``, padded for
    the largest stencil ``big``). Intervals are computed in grid coordinates (the same float
    arithmetic whatever the region), indices in region coordinates."""
    nx, ny, nz = big.shape
    nf = field.shape[-1]
    dtype = field.dtype
    finite = jnp.all(jnp.isfinite(sph.centers), axis=-1) & sph.active  # [T, S]
    c = [jnp.where(finite, sph.centers[..., k], 0.0) for k in range(3)]  # 3 x [T, S]
    base = [jnp.floor((c[k] - spec.lower[k]) / spec.cell).astype(jnp.int32) for k in range(3)]
    r2 = (sph.radius * sph.radius)[None, :, None]  # [1, S, 1]
    gx = base[0][..., None] + lay.cols[:, 0]  # [T, S, C] grid coordinates of the columns
    gy = base[1][..., None] + lay.cols[:, 1]
    cx, cy = _centre(spec, 0, gx), _centre(spec, 1, gy)
    ix, iy = gx - origin[0], gy - origin[1]  # region coordinates

    def interval(k: int) -> tuple[Array, Array]:  # this (k = 0) or the previous (k = 1) step
        px, py, pz = (jnp.concatenate([v[:1], v[:-1]], axis=0) if k else v for v in c)
        dxy2 = (cx - px[..., None]) ** 2 + (cy - py[..., None]) ** 2
        return _z_interval(spec, dxy2, pz[..., None], r2)

    z_lo, z_hi = interval(0)
    col_ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & finite[..., None]
    z0 = base[2] - lay.n  # [T, S] first z of the window (grid coordinates)
    zz = z0[..., None]
    zr = zz - origin[2]  # the window's first z in region coordinates
    # Per column: window-relative range of covered cells in the region; small ints, so the
    # per-cell work is a few int8 compares.
    w_lo = jnp.clip(jnp.maximum(z_lo, origin[2]) - zz, -1, lay.width)
    w_hi = jnp.where(col_ok, jnp.clip(jnp.minimum(z_hi, origin[2] + nz - 1) - zz, -1,
                                      lay.width), -1)
    # [N, W] with N = T S C columns: XLA:CPU emits 2-D broadcasts far better than 4-D ones.
    # The barrier keeps XLA from fusing the per-column interval arithmetic into the per-cell
    # loop (it would redo the square roots W times).
    w = jnp.arange(lay.width, dtype=jnp.int8)
    t_col = jnp.broadcast_to(jnp.arange(t_n, dtype=dtype)[:, None, None], ix.shape)
    sl = jnp.broadcast_to(sph.slot[None, :, None], ix.shape)

    def windows(f: Array) -> Array:
        lo, hi = lax.optimization_barrier(
            tuple(v.astype(jnp.int8).reshape(-1, 1) for v in (w_lo, w_hi)))
        keep = (w >= lo) & (w <= hi)  # [N, W]
        val = jnp.where(keep, t_col.reshape(-1, 1), jnp.asarray(t_n, dtype))
        # Windows that cannot touch the region go to the dump window (nx, 0, 0).
        hit = col_ok & (zr > -lay.width) & (zr < nz)
        idx = jnp.stack([jnp.where(hit, ix, nx), jnp.where(hit, iy, 0),
                         jnp.where(hit, zr + big.pad, 0), sl], axis=-1)
        dn = lax.ScatterDimensionNumbers(update_window_dims=(1,), inserted_window_dims=(0, 1, 3),
                                         scatter_dims_to_operand_dims=(0, 1, 2, 3))
        return lax.scatter_min(f, idx.reshape(-1, 4), val, dn,
                               indices_are_sorted=False, unique_indices=False,
                               mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS)

    def cells(f: Array) -> Array:
        # Minus the range [p_lo, p_hi] the same sphere covered at t - 1.
        p_lo, p_hi = interval(1)
        prev_ok = jnp.concatenate([jnp.zeros_like(finite[:1]), finite[:-1]], axis=0)
        p_lo = jnp.clip(p_lo - zz, -1, lay.width + 1)
        p_hi = jnp.where(prev_ok[..., None], jnp.clip(p_hi - zz, -2, lay.width), -2)
        lo, hi, plo, phi = lax.optimization_barrier(
            tuple(v.astype(jnp.int8).reshape(-1, 1) for v in (w_lo, w_hi, p_lo, p_hi)))
        keep = (w >= lo) & (w <= hi) & ((w < plo) | (w > phi))  # [N, W]
        val = jnp.where(keep, t_col.reshape(-1, 1), jnp.asarray(t_n, dtype))
        row = ((ix * ny + iy) * big.nzp + zr + big.pad).reshape(-1, 1) + w
        idx = row * nf + sl.reshape(-1, 1)
        flat = jnp.concatenate([f.reshape(-1), jnp.full((1,), t_n, dtype)])  # + dump slot
        out = _masked_scatter(flat, idx, val, keep, "min")
        return out[:-1].reshape(f.shape)

    if elementwise is None:
        return lax.platform_dependent(field, cpu=windows, default=cells)
    return cells(field) if elementwise else windows(field)


def _direct_point_times(ctx: _Context, sweep: Sweep, spec: GridSpec,
                        config: GainConfig) -> Array:
    """Baseline for the gathered fields: ``[H, P, NF]`` first timestep at which each field's
    spheres occupy each model point's cell, by testing every point against every sphere at every
    timestep (``lax.scan`` over spheres, all timesteps at once). Same occupancy test, with the
    same float arithmetic, as :func:`_fields`."""
    t_n, _, n_links, _ = _sweep_sizes(sweep)
    nf = 1 + n_links
    g = spec.num_cells
    dtype = _DTYPES[config.field_dtype]
    sph = _spheres(sweep, n_links, config)
    valid = (ctx.cells >= 0) & (ctx.cells < g)
    ijk = spec.unravel(jnp.where(valid, ctx.cells, 0))
    cx, cy, iz = _centre(spec, 0, ijk[..., 0]), _centre(spec, 1, ijk[..., 1]), ijk[..., 2]
    centers = sph.centers  # [T, S, 3]
    finite = jnp.all(jnp.isfinite(centers), axis=-1)  # [T, S]
    field_ids = jnp.arange(nf)

    def per_sphere(times: Array, xs: tuple[Array, ...]) -> tuple[Array, None]:
        c, ok, r, sl, act = xs  # [T, 3], [T], [], [], []
        dxy2 = (cx[..., None] - c[:, 0]) ** 2 + (cy[..., None] - c[:, 1]) ** 2  # [H, P, T]
        z_lo, z_hi = _z_interval(spec, dxy2, c[:, 2], r * r)
        cov = (iz[..., None] >= z_lo) & (iz[..., None] <= z_hi)
        cov &= ok & act & valid[..., None]
        first = jnp.where(jnp.any(cov, axis=-1), jnp.argmax(cov, axis=-1), t_n).astype(dtype)
        return jnp.where(field_ids == sl, jnp.minimum(times, first[..., None]), times), None

    init = jnp.full((*ctx.cells.shape, nf), t_n, dtype)
    xs = (jnp.swapaxes(centers, 0, 1), finite.T, sph.radius, sph.slot, sph.active)
    return lax.scan(per_sphere, init, xs)[0]


def _first_any(fields: Array, spec: GridSpec, config: GainConfig) -> Array:
    """``[G]`` first timestep any sphere occupies each cell (``T`` = never), from the fields."""
    nx, ny, nz = spec.shape
    lay = _layout(spec, config.max_radius)
    f = fields.reshape(nx + 1, ny, lay.nzp, -1)[:nx, :, lay.pad:lay.pad + nz]
    return jnp.min(f, axis=-1).reshape(-1).astype(jnp.int32)


def _first_free(fields: Array, spec: GridSpec, config: GainConfig) -> Array:
    """``[G]`` first timestep each cell is measured free (``GainConfig.free_space_from``)."""
    if config.free_space_from == "all":
        return _first_any(fields, spec, config)
    nx, ny, nz = spec.shape
    lay = _layout(spec, config.max_radius)
    f = fields.reshape(nx + 1, ny, lay.nzp, -1)[:nx, :, lay.pad:lay.pad + nz, 0]
    return f.reshape(-1).astype(jnp.int32)


# --------------------------------------------------------------------------------------------
# Stop model, measurement likelihood, gain
# --------------------------------------------------------------------------------------------


def _tree_min(x: Array, axis: int) -> Array:
    """``min`` over ``axis``: on CPU, pairwise elementwise minimums of halves until 8 remain,
    then a reduction. Exact; several times faster there than XLA's reduction of small ints over
    a middle axis, which does not vectorise (about 3 GB/s). The final reduction matters too: a
    consumer can inline elementwise levels (and redo them per element), not a reduction.
    Elsewhere the native reduction is used."""

    def tree(v: Array) -> Array:
        while v.shape[axis] > 8:
            n, half = v.shape[axis], v.shape[axis] // 2
            m = jnp.minimum(lax.slice_in_dim(v, 0, half, axis=axis),
                            lax.slice_in_dim(v, half, 2 * half, axis=axis))
            if n % 2:
                m = jnp.concatenate([m, lax.slice_in_dim(v, 2 * half, n, axis=axis)], axis)
            v = lax.optimization_barrier(m)
        return jnp.min(v, axis=axis)

    return lax.platform_dependent(lax.optimization_barrier(x), cpu=tree,
                                  default=lambda v: jnp.min(v, axis=axis))


def _first_contacts(times: Array, normals: Array, t_n: int) -> tuple[Array, Array, Array]:
    """First contact of every field: ``times [H, P, C, NF]`` (``t_n`` = never) ->
    ``(t_rigid [H, C], t_link [H, C, L] int32, n_l [H, C, L, 3])``: the rigid field's first
    time, and per compliant link (fields ``1 + l``) the first time and the table normal at the
    first point attaining it."""
    h_n, p_n, c_n, nf = times.shape
    l_n = nf - 1
    # min over p of (t P + p): the first contact time and the first point attaining it in one
    # plain min (a variadic argmin is several times slower on CPU). Keys of all NF fields, so
    # the minor axis stays NF wide; int16 whenever (T + 1) P fits, halving the bytes reduced.
    kd = jnp.int16 if (t_n + 1) * p_n - 1 <= int(jnp.iinfo(jnp.int16).max) else jnp.int32
    key = times.astype(kd) * kd(p_n) + jnp.arange(p_n, dtype=kd)[:, None, None]
    kmin = _tree_min(key, 1).astype(jnp.int32)  # [H, C, NF]
    t_first, first_p = kmin // p_n, kmin % p_n
    n_l = jnp.take_along_axis(normals, first_p[..., 1:].reshape(h_n, c_n * l_n, 1), axis=1)
    return t_first[..., 0], t_first[..., 1:], n_l.reshape(h_n, c_n, l_n, 3)


def _deflection_stop(t_link: Array, n_l: Array, sweep: Sweep, q_weights: Array,
                     config: GainConfig) -> Array:
    """Eqs. 10 and 12 for one action: ``t_link [H, L]``, ``n_l [H, L, 3]`` -> ``[H]`` int32
    first timestep at which the joint offset exceeds ``q_thres`` (``T`` = never)."""
    t_n, _, n_links, nj = _sweep_sizes(sweep)
    # K[t, l] = sqrt(M) C J_l(t)^T: joint offset (Mahalanobis-scaled) per unit force.
    comp = jnp.asarray(sweep.compliance, jnp.float32)
    jac = jnp.asarray(sweep.contact_jac, jnp.float32)  # [T, L, 3, NJ]
    k = jnp.einsum("jk,tlmk->tlmj", comp, jac, precision=_HI)  # [T, L, 3, NJ]
    k = (k * jnp.sqrt(jnp.maximum(q_weights, 0.0))).reshape(t_n, n_links * 3, nj)
    on = t_link[None] <= jnp.arange(t_n)[:, None, None]  # [T, H, L]: contact persists
    # Unit forces of the links in contact, flattened to [T, H, 3 L] (no size-3 minor axis);
    # broadcast from [T, H, L, 1], which XLA:CPU builds faster than a repeated mask.
    u = jnp.where(on[..., None], n_l[None], 0.0).reshape(t_n, -1, n_links * 3)

    def deflect(prec: Any) -> Callable[[Array], Array]:
        return lambda u: jnp.einsum("thk,tkj->thj", u, k, precision=prec)  # [T, H, NJ]

    if config.deflection_precision == "float32":
        dq = deflect(_HI)(u)
    else:
        dq = lax.platform_dependent(u, cpu=deflect(_HI),
                                    default=deflect(lax.DotAlgorithmPreset.TF32_TF32_F32_X3))
    exceed = jnp.sum(dq * dq, axis=-1) > config.q_thres**2  # [T, H]
    return jnp.where(jnp.any(exceed, axis=0), jnp.argmax(exceed, axis=0), t_n).astype(jnp.int32)


def _stop_times_chunk(times: Array, normals: Array, sweeps: Sweep, q_weights: Array,
                      config: GainConfig) -> tuple[Array, Array]:
    """Eqs. 10-13 for ``C`` actions. ``times [H, P, C, NF]``, ``sweeps`` batched over ``C`` ->
    ``(stop [C, H] int32, rigid_stop [C, H] bool)``."""
    t_n = int(sweeps.centers.shape[1])
    n_links, nj = int(sweeps.contact_jac.shape[2]), int(sweeps.contact_jac.shape[4])
    if n_links == 0 or nj == 0:
        t_rigid = jnp.min(times[..., 0], axis=1).astype(jnp.int32).T  # [C, H]
        t_q = jnp.full_like(t_rigid, t_n)
    else:
        t_rigid, t_link, n_l = _first_contacts(times, normals, t_n)
        t_rigid = t_rigid.T  # [C, H]
        t_q = jax.vmap(_deflection_stop, in_axes=(1, 1, 0, None, None))(
            t_link, n_l, sweeps, q_weights, config)  # [C, H]
    stop = jnp.minimum(t_rigid, t_q)
    return stop, (t_rigid <= t_q) & (t_rigid < t_n)


def _stop_times(point_times: Array, normals: Array, sweep: Sweep, q_weights: Array,
                config: GainConfig) -> tuple[Array, Array]:
    """Eqs. 10-13 for one action. ``point_times [H, P, NF]`` -> ``(stop [H] int32,
    rigid_stop [H] bool)``."""
    one = jax.tree.map(lambda x: jnp.asarray(x)[None], sweep)
    stop, rigid = _stop_times_chunk(point_times[:, :, None], normals, one, q_weights, config)
    return stop[0], rigid[0]


def _free_times(times: Array, config: GainConfig) -> Array:
    """First time each point's cell is measured free, from ``times [..., NF]`` (field 0 is the
    rigid one): see ``GainConfig.free_space_from``."""
    return times[..., 0] if config.free_space_from == "rigid" else jnp.min(times, axis=-1)


def _swept_loglik(f_all: Array, llr: Array, t_n: int) -> Array:
    """``[H, T + 1]``: ``L_i(tau) = sum_p [f_all[i, p] < tau] llr[i, p]`` for every ``tau``, by a
    scatter-add into bins ``f_all + 1`` and a cumulative sum (points never swept fall in the
    dropped bin ``T + 1``)."""
    h = f_all.shape[0]
    f_all = f_all.astype(jnp.int32)
    b = jnp.arange(h, dtype=jnp.int32)[:, None] * (t_n + 2) + f_all + 1
    bins = jnp.zeros((h * (t_n + 2) + 1,), jnp.float32)  # + 1: dump slot
    bins = _masked_scatter(bins, b, llr.astype(jnp.float32), f_all < t_n, "add")
    return jnp.cumsum(bins[:-1].reshape(h, t_n + 2)[:, : t_n + 1], axis=1)


def _contact_loglik(stop: Array, t_n: int, eps: float, window: int = 0) -> Array:
    """``[H, T + 1]`` ``log p(tau | i)`` of the noisy stop observation: probability ``1 - eps``
    spread evenly over the outcomes within ``window`` timesteps of the predicted stop (only
    ``T`` itself for a hypothesis that predicts no stop), ``eps`` over the others."""
    taus = jnp.arange(t_n + 1)
    s = stop[:, None]
    hit = jnp.where(s < t_n, (jnp.abs(taus - s) <= window) & (taus < t_n), taus == t_n)
    n_hit = jnp.sum(hit, axis=1, keepdims=True).astype(jnp.float32)
    return jnp.where(hit, np.log1p(-eps) - jnp.log(n_hit),
                     np.log(eps) - jnp.log(t_n + 1 - n_hit)).astype(jnp.float32)


def _normalize(log_w: Array) -> Array:
    """Log-weights normalised to log-sum-exp 0; NaN treated as -inf; all -inf stays all -inf."""
    log_w = jnp.where(jnp.isnan(log_w), -jnp.inf, jnp.asarray(log_w, jnp.float32))
    lse = jax.nn.logsumexp(log_w)
    return log_w - jnp.where(jnp.isfinite(lse), lse, 0.0)


def _vmap_chunk(fn: Callable[[Any], Array], in_axis: int = 0) -> Callable[[Any], Array]:
    """``jax.vmap(fn, in_axes=in_axis)``, except that a chunk of one action calls ``fn``
    directly (the CPU default): a vmapped scatter carries the batch index in every one of its
    index rows, which costs XLA:CPU measurable time for nothing."""

    def run(x: Any) -> Array:
        if jax.tree.leaves(x)[0].shape[in_axis] == 1:
            one = jax.tree.map(lambda v: jnp.squeeze(v, in_axis), x)
            return jax.tree.map(lambda v: v[None], fn(one))
        return jax.vmap(fn, in_axes=in_axis)(x)

    return run


def _point_times_chunk(ctx: _Context, sweeps: Sweep, spec: GridSpec, config: GainConfig,
                       region: tuple[int, int, int] | None = None) -> Array:
    """``[H, P, C, NF]`` first time each field occupies each model point's cell, for the ``C``
    actions of ``sweeps``. The fields of the chunk are laid out action-minor, ``[R, C, NF]``,
    so that each model point gathers one contiguous row of ``C NF`` values for all the chunk's
    actions (one random access per point, not one per point and action)."""
    if config.occupancy == "direct":
        one = functools.partial(_direct_point_times, ctx, spec=spec, config=config)
        return jax.vmap(one, out_axes=2)(sweeps)
    fields = _vmap_chunk(lambda sw: _fields(sw, spec, config, region=region,
                                            origin=ctx.origin))(sweeps)  # [C, R, NF]
    return jnp.swapaxes(fields, 0, 1)[ctx.rows]  # [H, P, C, NF] row gather


def _point_times(ctx: _Context, sweep: Sweep, spec: GridSpec, config: GainConfig,
                 region: tuple[int, int, int] | None = None) -> Array:
    """``[H, P, NF]``: :func:`_point_times_chunk` of one action."""
    one = jax.tree.map(lambda x: jnp.asarray(x)[None], sweep)
    return _point_times_chunk(ctx, one, spec, config, region)[:, :, 0]


def _evaluate_chunk(ctx: _Context, sweeps: Sweep, spec: GridSpec, config: GainConfig,
                    stop: Array | None = None, region: tuple[int, int, int] | None = None
                    ) -> _Evaluation:
    """Stop times and outcome log-likelihoods of ``C`` actions (``sweeps`` batched over ``C``;
    every field of the result gets a leading ``C``). ``stop [C, H]`` overrides the stop model
    (e.g. predicted stops the caller already has)."""
    t_n = int(sweeps.centers.shape[1])
    times = _point_times_chunk(ctx, sweeps, spec, config, region)
    if stop is None:
        stop, rigid_stop = _stop_times_chunk(times, ctx.normals, sweeps, ctx.q_weights, config)
    else:
        stop = jnp.asarray(stop, jnp.int32)
        rigid_stop = jnp.zeros(stop.shape, bool)
    free = _free_times(times, config)  # [H, P, C]
    loglik = _vmap_chunk(lambda f: _swept_loglik(f, ctx.llr, t_n), in_axis=2)(free)
    if config.measurement == "free_space_and_contact":
        loglik = loglik + jax.vmap(_contact_loglik, in_axes=(0, None, None, None))(
            stop, t_n, config.contact_noise, config.contact_window)
    return _Evaluation(stop=stop, rigid_stop=rigid_stop, loglik=loglik)


def _evaluate(ctx: _Context, sweep: Sweep, spec: GridSpec, config: GainConfig,
              stop: Array | None = None, region: tuple[int, int, int] | None = None
              ) -> _Evaluation:
    """:func:`_evaluate_chunk` of one action (shared by the scorer's tests and the real
    update)."""
    one = jax.tree.map(lambda x: jnp.asarray(x)[None], sweep)
    ev = _evaluate_chunk(ctx, one, spec, config, None if stop is None else
                         jnp.asarray(stop)[None], region)
    return jax.tree.map(lambda x: x[0], ev)


def _posterior(log_w: Array, loglik: Array) -> tuple[Array, Array]:
    """``(d, log_post)`` both ``[H, T + 1]``: ``d = log w' - log w`` (finite wherever the
    log-likelihood is) and the normalised posterior log-weights per outcome."""
    lse = jax.nn.logsumexp(log_w[:, None] + loglik, axis=0)  # [T + 1]
    d = loglik - jnp.where(jnp.isfinite(lse), lse, 0.0)
    return d, log_w[:, None] + d


def _outcome_terms(log_w: Array, ev: _Evaluation, config: GainConfig) -> dict[str, Array]:
    """Eqs. 14-18 for one action from its evaluation."""
    t_n = ev.loglik.shape[1] - 1
    d, log_post = _posterior(log_w, ev.loglik)
    # Pruned hypotheses have w' = exp(-inf) = 0 exactly and finite d: they add 0, never NaN.
    kl_raw = jnp.sum(jnp.exp(log_post) * d, axis=0)  # [T + 1]
    kl = jnp.maximum(kl_raw, 0.0)  # KL >= 0: clamp float round-off
    w = jnp.exp(log_w)
    taus = jnp.arange(t_n + 1)
    p_stop = jnp.sum(jnp.where(ev.stop[:, None] == taus, w[:, None], 0.0), axis=0)
    survival = jnp.sum(jnp.where(ev.stop[:, None] > taus, w[:, None], 0.0), axis=0)
    if config.measurement == "free_space_and_contact":
        lik = jnp.exp(_contact_loglik(ev.stop, t_n, config.contact_noise,
                                      config.contact_window))
        p_outcome = jnp.sum(w[:, None] * lik, axis=0)
    else:
        p_outcome = p_stop
    return dict(
        gain=jnp.sum(p_outcome * kl), kl=kl, kl_raw=kl_raw, p_stop=p_stop, p_outcome=p_outcome,
        survival=survival, impact=jnp.sum(jnp.where(ev.rigid_stop, w, 0.0)),
        expected_stop=jnp.sum(taus * p_stop),
    )


def _context(belief: Belief, log_odds: Array, q_weights: Array, spec: GridSpec,
             config: GainConfig, region: tuple[int, int, int] | None = None,
             origin: Array | None = None) -> _Context:
    """Shared per-call arrays; the fields cover ``region`` cells from grid cell ``origin``
    (default: the whole grid)."""
    g = spec.num_cells
    origin = jnp.zeros(3, jnp.int32) if origin is None else jnp.asarray(origin, jnp.int32)
    cells = jnp.asarray(belief.cells, jnp.int32)
    ok = (cells >= 0) & (cells < g)
    lo = jnp.asarray(log_odds, jnp.float32)
    llr_grid = jax.nn.log_sigmoid(swept_log_odds(lo, config.sensor)) - jax.nn.log_sigmoid(lo)
    return _Context(
        cells=jnp.where(ok, cells, -1),
        rows=_cell_rows(spec, _layout(spec, config.max_radius, region), cells, origin),
        origin=origin,
        normals=jnp.asarray(belief.normals, jnp.float32),
        log_w=_normalize(belief.log_w),
        llr=jnp.where(ok, llr_grid[jnp.clip(cells, 0, g - 1)], 0.0),
        q_weights=jnp.asarray(q_weights, jnp.float32),
    )


def _truncated(sweep: Sweep, config: GainConfig) -> Array:
    return _spheres(sweep, _sweep_sizes(sweep)[2], config).truncated


# --------------------------------------------------------------------------------------------
# The scorer
# --------------------------------------------------------------------------------------------


def _score_chunk(ctx: _Context, sweeps: Sweep, spec: GridSpec, config: GainConfig,
                 q_dim: int, region: tuple[int, int, int] | None) -> dict[str, Array]:
    """Scores of the ``C`` actions of ``sweeps`` (batched over ``C``)."""
    t_n, _, _, nj = _sweep_sizes(jax.tree.map(lambda x: x[0], sweeps))
    _check_time_dtype(t_n, config)
    if nj != q_dim:
        raise ValueError(f"q_weights has {q_dim} entries but the sweep's hand has NJ = {nj} "
                         f"joints")
    ev = _evaluate_chunk(ctx, sweeps, spec, config, region=region)
    out = jax.vmap(_outcome_terms, in_axes=(None, 0, None))(ctx.log_w, ev, config)
    del out["kl_raw"]
    out["truncated"] = jax.vmap(_truncated, in_axes=(0, None))(sweeps, config)
    if config.keep_stop_time:
        out["stop_time"] = ev.stop
    return out


def _map_actions(ctx: _Context, actions: Any, *, sweep_fn: Callable[[Any], Sweep],
                 spec: GridSpec, config: GainConfig, chunk: int, q_dim: int,
                 region: tuple[int, int, int] | None) -> dict[str, Array]:
    """Score a (local) batch of actions whose leading size is a multiple of ``chunk``: a
    sequential map over chunks, each chunk's actions evaluated together."""

    def one_chunk(a: Any) -> dict[str, Array]:
        sweeps = jax.vmap(sweep_fn)(a)
        if not isinstance(sweeps, Sweep):
            raise ValueError(f"sweep_fn must return an nbpe.types.Sweep, got "
                             f"{type(sweeps).__name__}")
        return _score_chunk(ctx, sweeps, spec, config, q_dim, region)

    # Explicit sizes: a -1 cannot be inferred when a leaf has a zero-size axis (L = 0).
    chunks = jax.tree.map(lambda x: x.reshape(x.shape[0] // chunk, chunk, *x.shape[1:]),
                          actions)
    out = lax.map(one_chunk, chunks)
    return jax.tree.map(lambda x: x.reshape(x.shape[0] * x.shape[1], *x.shape[2:]), out)


def _leading_size(actions: Any) -> int:
    leaves = jax.tree.leaves(actions)
    if not leaves:
        raise ValueError("actions has no array leaves")
    sizes = {jnp.shape(x)[0] if jnp.ndim(x) else None for x in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"every leaf of actions needs the same leading (action) axis, got "
                         f"leading sizes {sorted(str(s) for s in sizes)}")
    (a,) = sizes
    if a < 1:
        raise ValueError("actions is empty (A = 0)")
    return a


def _pad(x: Array, n: int) -> Array:
    """Pad the leading axis to ``n`` by repeating the first entry (a real action, so the robot
    model never sees garbage; padded results are sliced off)."""
    extra = n - x.shape[0]
    if extra == 0:
        return x
    return jnp.concatenate([x, jnp.repeat(x[:1], extra, axis=0)], axis=0)


def make_scorer(spec: GridSpec, config: GainConfig = GainConfig(), *,
                sweep_fn: Callable[[Any], Sweep], q_weights: Any,
                mesh: Mesh | None = None, devices: Sequence[jax.Device] | None = None,
                ) -> Callable[..., GainResult]:
    """Build the jitted action scorer (optax-style factory).

    Args:
      spec: the grid of the belief's cells and of ``log_odds``.
      config: static model and scorer configuration.
      sweep_fn: maps ONE action (the leaves of ``actions`` without the leading ``A`` axis) to its
        :class:`nbpe.types.Sweep`; traced under ``vmap``/``lax.map`` (e.g.
        ``functools.partial(nbpe.robot.sweep, geom, params)``).
      q_weights: ``[NJ]`` diagonal of eq. 10's ``M`` (``1 / sigma_q^2``, rad^-2), >= 0.
      mesh: a 1-D ``jax.sharding.Mesh`` with axis ``"a"`` to shard the action axis over; or
      devices: devices to build that mesh from (e.g. ``jax.local_devices()``).

    Returns:
      ``scorer(belief, log_odds, actions, valid=None) -> GainResult`` where ``belief`` is an
      :class:`nbpe.belief.Belief` (``H`` hypotheses of ``P`` points), ``log_odds [G]`` the
      measured grid, ``actions`` any PyTree with leading axis ``A`` (if it is an
      :class:`nbpe.types.Actions`, its ``valid`` is the default mask) and ``valid [A]`` bool.
      One compilation per distinct set of shapes; calls with the same shapes reuse it.
    """
    if not isinstance(spec, GridSpec):
        raise ValueError(f"spec must be a GridSpec, got {type(spec).__name__}")
    if not isinstance(config, GainConfig):
        raise ValueError(f"config must be a GainConfig, got {type(config).__name__}")
    if not callable(sweep_fn):
        raise ValueError("sweep_fn must be callable: action_one -> Sweep")
    qw = np.asarray(q_weights, np.float32)
    if qw.ndim != 1 or not np.all(np.isfinite(qw)) or np.any(qw < 0):
        raise ValueError(f"q_weights must be a 1-D array of finite values >= 0 ([NJ]), got "
                         f"shape {qw.shape}")
    if mesh is not None and devices is not None:
        raise ValueError("pass either mesh or devices, not both")
    if devices is not None:
        devices = list(devices)
        if not devices:
            raise ValueError("devices is empty")
        mesh = Mesh(np.asarray(devices), ("a",))
    if mesh is not None and tuple(mesh.axis_names) != ("a",):
        raise ValueError(f"mesh must be 1-D with axis name 'a', got axes {mesh.axis_names}")
    n_dev = 1 if mesh is None else int(mesh.devices.size)
    platform = (jax.default_backend() if mesh is None else mesh.devices.flat[0].platform)
    chunk = config.chunk_size or (1 if platform == "cpu" else 32)
    q_dim = int(qw.shape[0])
    qw = jnp.asarray(qw)

    def body(ctx: _Context, padded: Any, region: tuple[int, int, int] | None) -> Any:
        fn = functools.partial(_map_actions, sweep_fn=sweep_fn, spec=spec, config=config,
                               chunk=chunk, q_dim=q_dim, region=region)
        if mesh is not None:
            fn = jax.shard_map(fn, mesh=mesh, in_specs=(P(), P("a")), out_specs=P("a"),
                               check_vma=False)
        return fn(ctx, padded)

    @functools.partial(jax.jit, static_argnames="region")
    def _run(belief: Belief, log_odds: Array, actions: Any, valid: Array,
             q_weights: Array, origin: Array, region: tuple[int, int, int] | None
             ) -> GainResult:
        a = _leading_size(actions)
        a_pad = -(-a // (chunk * n_dev)) * chunk * n_dev
        padded = jax.tree.map(lambda x: _pad(jnp.asarray(x), a_pad), actions)
        ctx = _context(belief, log_odds, q_weights, spec, config, region, origin)
        out = jax.tree.map(lambda x: x[:a], body(ctx, padded, region))
        score = jnp.where(valid, out["gain"] - config.impact_weight * out["impact"], -jnp.inf)
        return GainResult(
            gain=out["gain"], score=score, kl=out["kl"], p_stop=out["p_stop"],
            p_outcome=out["p_outcome"], survival=out["survival"],
            stop_time=out.get("stop_time"), impact=out["impact"],
            expected_stop=out["expected_stop"], truncated=out["truncated"], valid=valid,
            best=jnp.argmax(score).astype(jnp.int32),
        )

    def scorer(belief: Belief, log_odds: Array, actions: Any,
               valid: Array | None = None) -> GainResult:
        _check_belief(belief, spec)
        _check_log_odds(log_odds, spec)
        a = _leading_size(actions)
        if valid is None:
            valid = actions.valid if isinstance(actions, Actions) else jnp.ones((a,), bool)
        if jnp.shape(valid) != (a,):
            raise ValueError(f"valid must be [A] = [{a}], got {jnp.shape(valid)}")
        region, origin = None, np.zeros(3, np.int32)
        if config.region == "belief" and not isinstance(belief.cells, jax.core.Tracer):
            region, origin = _belief_region(belief.cells, spec, at_least=sticky.get("region"))
            sticky["region"] = region
        return _run(belief, log_odds, actions, jnp.asarray(valid, bool), qw,
                    jnp.asarray(origin), region=region)

    sticky: dict[str, tuple[int, int, int]] = {}  # the largest region so far: no recompiles
    return scorer


# --------------------------------------------------------------------------------------------
# One action: inspection and the real update after execution
# --------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("spec", "config"))
def _first_occupancy_jit(sweep: Sweep, spec: GridSpec, config: GainConfig) -> Array:
    return _first_any(_fields(sweep, spec, config), spec, config)


def first_occupancy(sweep_one: Sweep, spec: GridSpec, config: GainConfig = GainConfig()) -> Array:
    """``[G]`` int32: first timestep at which any robot sphere of ``sweep_one`` occupies each cell
    (``T`` = never). For figures and diagnostics."""
    t_n = _sweep_sizes(sweep_one)[0]
    _check_time_dtype(t_n, config)
    return _first_occupancy_jit(sweep_one, spec, config)


@functools.partial(jax.jit, static_argnames=("spec", "config"))
def _swept_cells_jit(sweep: Sweep, until: Array, spec: GridSpec, config: GainConfig) -> Array:
    f_all = _first_any(_fields(sweep, spec, config), spec, config)
    g = spec.num_cells
    return jnp.nonzero(f_all < until, size=g, fill_value=-1)[0].astype(jnp.int32)


def swept_cells(sweep_one: Sweep, spec: GridSpec, until: int | Array,
                config: GainConfig = GainConfig()) -> Array:
    """Cells occupied by any sphere of ``sweep_one`` at timesteps ``t < until``.

    Args:
      sweep_one: one action's sweep (``[T, S, 3]`` centres).
      until: stop timestep in ``[0, T]`` (``T``: the whole path).
    Returns:
      ``[G]`` int32 flat indices, ascending, each swept cell once, then ``-1`` padding (the
      format of :func:`nbpe.occupancy.integrate_swept`).
    """
    t_n = _sweep_sizes(sweep_one)[0]
    _check_time_dtype(t_n, config)
    if _is_concrete(until) and not 0 <= int(until) <= t_n:
        raise ValueError(f"until must lie in [0, T] = [0, {t_n}], got {until}")
    return _swept_cells_jit(sweep_one, jnp.asarray(until, jnp.int32), spec, config)


@functools.partial(jax.jit, static_argnames=("spec", "config"))
def _outcome_posteriors_jit(belief: Belief, log_odds: Array, sweep: Sweep, q_weights: Array,
                            spec: GridSpec, config: GainConfig) -> tuple[Array, Array]:
    ctx = _context(belief, log_odds, q_weights, spec, config)
    ev = _evaluate(ctx, sweep, spec, config)
    return _posterior(ctx.log_w, ev.loglik)[1], ev.stop


def outcome_posteriors(belief: Belief, log_odds: Array, sweep_one: Sweep, spec: GridSpec,
                       config: GainConfig = GainConfig(), *, q_weights: Any
                       ) -> tuple[Array, Array]:
    """The scorer's hypothetical posteriors for one action.

    Returns:
      ``(log_post [H, T + 1], stop [H])``: normalised posterior log-weights for every outcome
      ``tau`` (column ``T``: never stopped) and the predicted stop timestep per hypothesis.
    """
    _check_belief(belief, spec)
    _check_log_odds(log_odds, spec)
    t_n, _, _, nj = _sweep_sizes(sweep_one)
    _check_time_dtype(t_n, config)
    qw = jnp.asarray(q_weights, jnp.float32)
    if qw.shape != (nj,):
        raise ValueError(f"q_weights must be [NJ] = [{nj}], got {qw.shape}")
    return _outcome_posteriors_jit(belief, log_odds, sweep_one, qw, spec, config)


@functools.partial(jax.jit, static_argnames=("spec", "config"))
def _update_jit(belief: Belief, log_odds: Array, sweep: Sweep, stop_time: Array,
                predicted_stop: Array | None, q_weights: Array, spec: GridSpec,
                config: GainConfig) -> tuple[Belief, Array]:
    ctx = _context(belief, log_odds, q_weights, spec, config)
    stop = predicted_stop
    if config.measurement == "free_space":
        stop = jnp.zeros(ctx.log_w.shape, jnp.int32)  # unused by the free-space likelihood
    ev = _evaluate(ctx, sweep, spec, config, stop=stop)
    d, _ = _posterior(ctx.log_w, ev.loglik)
    log_w = _normalize(ctx.log_w + jnp.take(d, stop_time, axis=1))
    f_all = _first_free(_fields(sweep, spec, config), spec, config)
    cells = jnp.where(f_all < stop_time, jnp.arange(spec.num_cells, dtype=jnp.int32), -1)
    grid = integrate_swept(jnp.asarray(log_odds, jnp.float32), cells, config.sensor)
    return replace(belief, log_w=log_w), grid


def update_belief(belief: Belief, log_odds: Array, sweep_one: Sweep, stop_time: int | Array,
                  spec: GridSpec, config: GainConfig = GainConfig(), *,
                  predicted_stop: Array | None = None, q_weights: Any = None
                  ) -> tuple[Belief, Array]:
    """Bayes update (eqs. 8-9) after executing one action that stopped at ``stop_time``.

    The same likelihood as the scorer's for that outcome: the cells occupied by any sphere at
    ``t < stop_time`` are measured free (the grid gets :func:`nbpe.occupancy.integrate_swept` of
    them) and each hypothesis is reweighted by the ratio of eq. 3 over its swept cells, plus the
    stop evidence under ``free_space_and_contact``.

    Args:
      belief: prior belief (``H`` hypotheses).
      log_odds: ``[G]`` grid before the action.
      sweep_one: the robot's sweep along the executed path (``[T, S, 3]`` centres; the executor
        may pass the measured configurations).
      stop_time: observed stop timestep in ``[0, T]`` (``T``: the action completed).
      predicted_stop: ``[H]`` stop times the scorer predicted (``GainResult.stop_time[a]``);
        only used by ``free_space_and_contact``, which otherwise recomputes them and then needs
        ``q_weights [NJ]``.
    Returns:
      ``(belief with updated log_w, log_odds [G])``; poses, cells and normals are unchanged.
    """
    h, _ = _check_belief(belief, spec)
    _check_log_odds(log_odds, spec)
    t_n, _, _, nj = _sweep_sizes(sweep_one)
    _check_time_dtype(t_n, config)
    if _is_concrete(stop_time) and not 0 <= int(stop_time) <= t_n:
        raise ValueError(f"stop_time must lie in [0, T] = [0, {t_n}], got {stop_time}")
    if predicted_stop is not None:
        if jnp.shape(predicted_stop) != (h,):
            raise ValueError(f"predicted_stop must be [H] = [{h}], got "
                             f"{jnp.shape(predicted_stop)}")
        predicted_stop = jnp.asarray(predicted_stop, jnp.int32)
    if q_weights is None:
        if config.measurement == "free_space_and_contact" and predicted_stop is None:
            raise ValueError("free_space_and_contact needs predicted_stop or q_weights to know "
                             "which hypotheses predict this stop")
        q_weights = np.zeros((nj,), np.float32)
    qw = jnp.asarray(q_weights, jnp.float32)
    if qw.shape != (nj,):
        raise ValueError(f"q_weights must be [NJ] = [{nj}], got {qw.shape}")
    return _update_jit(belief, log_odds, sweep_one, jnp.asarray(stop_time, jnp.int32),
                       predicted_stop, qw, spec, config)


def radius_classes_for(radii: Any, bounds: Sequence[float]) -> tuple[tuple[float, int], ...]:
    """``GainConfig.radius_classes`` for a robot whose spheres have radii ``radii [S]`` (m):
    for each ascending bound ``b_k``, the number of spheres with radius in ``(b_{k-1}, b_k]``.
    E.g. ``radius_classes_for(geom.sphere_radius, (0.01,))`` for the SoftHand's phalanges."""
    r = np.sort(np.asarray(radii, np.float64).reshape(-1))
    bounds = [float(b) for b in bounds]
    if bounds != sorted(bounds) or any(b <= 0 for b in bounds):
        raise ValueError(f"bounds must be ascending positive radii (m), got {bounds}")
    out, lo = [], 0
    for b in bounds:
        hi = int(np.searchsorted(r, b, side="right"))
        out.append((b, hi - lo))
        lo = hi
    return tuple(out)


def bytes_per_action(spec: GridSpec, config: GainConfig, *, hypotheses: int, points: int,
                     timesteps: int, spheres: int, links: int, joints: int,
                     region: tuple[int, int, int] | None = None) -> dict[str, int]:
    """Approximate peak working memory (bytes) of scoring one action, by buffer; the scorer holds
    ``chunk_size`` of these at once (plus the shared ``[H, P]`` context). XLA fuses some of the
    raster temporaries, so ``raster`` is an upper bound. ``region``: the cells the fields cover
    (``GainConfig.region``; default the whole grid, the upper bound)."""
    nf = 1 + links
    item = int(np.dtype(_DTYPES[config.field_dtype]).itemsize)
    lay = _layout(spec, config.max_radius, None if region is None else tuple(region))
    raster = 0
    for start, stop, r in _class_bounds(config, spheres):
        cl = _layout(spec, r)
        # per window: 4 indices, 4 interval bounds, 2 centres; per cell: value and mask
        raster += timesteps * (stop - start) * len(cl.cols) * (10 * 4 + cl.width * (item + 1))
    out = {
        "fields": lay.rows * nf * item,
        "raster": raster,
        "gathered": hypotheses * points * nf * item,
        "deflection": timesteps * hypotheses * (links * 3 + joints) * 4 if links and joints
        else 0,
        "outcomes": hypotheses * (timesteps + 2) * 4 * 4,
    }
    if config.occupancy == "direct":
        out["fields"] = 0
        out["raster"] = hypotheses * points * spheres * 4
    out["total"] = sum(out.values())
    return out
