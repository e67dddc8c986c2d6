"""Resample-move: beliefs that refine past their particles.

After an update the weight sits on a few of the prior's particles, and no number of further
measurements can make the estimate finer than the nearest of them. Resample-move (Gilks &
Berzuini 2001) fixes that without changing ``H``: resample the particles by weight (systematic
resampling), then move each copy with a few random-walk Metropolis-Hastings steps whose
invariant density is the posterior given everything measured so far,

    pi(x)  propto  p(view | x) * prod_{j in J(x)} r_j

(uniform prior over poses): the view's eq. 1 score (``nbpe.prior.overlap_score`` at the prior's
final bandwidth, table penalty included) times the occupancy evidence of eqs. 2-3 over the
footprint ``J(x)``, evaluated on the *current* grid, which already holds every executed
action's swept free space (the update writes it into the log-odds), with the per-cell ratio of
``nbpe.belief.occupancy_log_ratio``. That is the accumulated likelihood of the
``free_space`` measurement model. :func:`accumulated_with_stops` adds each executed action's
stop, ``prod_k p(tau_k | s_k(x))`` (the fast stop model's prediction ``s_k(x)`` at the moved
pose under the calibrated outcome model, ``nbpe.gain.executed_stop_log_likelihood``), from an
:class:`ExecutedActions` history; without it a moved particle keeps what the free space says
but forgets where the hand stopped. Other targets plug in as a ``log_likelihood`` function.

Weights after the move: resampling leaves equal weights. Each MH step leaves pi invariant,
so a population distributed as pi stays so, and the weights stay equal (the moves bring a
population that is not yet pi-distributed closer to it). Without resampling (ESS above
``RefineConfig.resample_below``) the move keeps the weights. The moved particles are returned
sorted by decreasing ``pi``, so ties in the weights resolve to the most likely one
(``nbpe.belief.best_pose`` returns the particle of largest ``pi`` after a resampling).

Proposal: each particle's position moves by ``N(0, diag(s_pos^2))`` in world axes and its
rotation by ``exp(N(0, diag(s_rot^2)))`` about its body axes (symmetric, so the MH ratio is
the ratio of ``pi``). The step sizes ``s`` are ``step_scale`` times the belief's weighted
per-axis spread before resampling (positions about their mean; rotations as rotation vectors
about the mean rotation, in its body frame), clipped to ``[min, max]``: narrow beliefs take
small steps. Steps alternate between that size and a ``fine_factor`` of it.

Everything is jitted with static shapes: one compile per (shapes, config, likelihood).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import belief as belief_mod
from nbpe import gain, prior, se3
from nbpe.belief import Belief, OccupancyEvidence
from nbpe.occupancy import GridSpec, SensorModel
from nbpe.types import DepthView, SurfaceModel, Sweep, pytree_dataclass, static_field

Array = jax.Array

_DEFAULT_SENSOR = SensorModel()
_DEFAULT_EVIDENCE = OccupancyEvidence()
_DEFAULT_PRIOR = prior.PriorConfig()


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Static configuration of :func:`resample_move` (hashable).

    Attributes:
      n_moves: Metropolis-Hastings steps per particle.
      resample_below: resample when the effective sample size is below this fraction of
        ``H`` (``1.0``: at every call unless the weights are exactly equal).
      step_scale: proposal std as a fraction of the belief's per-axis spread.
      fine_factor: every second step uses ``fine_factor`` times the step (several scales mix
        better than one; each step leaves ``pi`` invariant, so their sequence does).
      min_step_position, max_step_position: clip of the position step (m).
      min_step_rotation, max_step_rotation: clip of the rotation step (rad, per axis).
      stop_evidence: whether the pipeline's target includes the executed actions' stops
        (:func:`accumulated_with_stops`; ``nbpe.Pipeline.move``); :func:`resample_move` itself
        moves under whatever ``log_likelihood`` it is given.
      after_updates: the pipeline moves the particles after every update, not only after
        the prior (and a relocalisation). ``False``: only where the target is the whole
        evidence (the view and the grid); after a physics check it is not, since the check's
        replays weigh the particles where they are, and a moved particle forgets them.
      check_evidence: the pipeline's target includes the physics check's replays instead of
        the fast model's stops (``nbpe.checked_evidence``: each executed action's
        log-likelihood at the replayed pose nearest to the moved one), so a moved particle
        keeps what the check found; without ``EpisodeConfig.physics_check`` the target has
        no stop term then.
    """

    n_moves: int = 4
    resample_below: float = 1.0
    step_scale: float = 0.5
    fine_factor: float = 0.25
    min_step_position: float = 2e-4
    max_step_position: float = 5e-3
    min_step_rotation: float = 0.004
    max_step_rotation: float = 0.08
    stop_evidence: bool = True
    after_updates: bool = True
    check_evidence: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.n_moves, bool) or not isinstance(self.n_moves, int | np.integer) \
                or self.n_moves < 0:
            raise ValueError(f"RefineConfig.n_moves must be an integer >= 0, got "
                             f"{self.n_moves!r}")
        if not 0.0 <= self.resample_below <= 1.0:
            raise ValueError(f"RefineConfig.resample_below must lie in [0, 1], got "
                             f"{self.resample_below!r}")
        for name in ("step_scale", "fine_factor", "min_step_position", "max_step_position",
                     "min_step_rotation", "max_step_rotation"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v > 0):
                raise ValueError(f"RefineConfig.{name} must be a positive finite number, "
                                 f"got {v!r}")
        if self.min_step_position > self.max_step_position \
                or self.min_step_rotation > self.max_step_rotation:
            raise ValueError("RefineConfig: min_step_* must not exceed max_step_*")


@pytree_dataclass
class RefineStats:
    """What one :func:`resample_move` did (scalars unless noted).

    Attributes:
      ess_before: Kish effective sample size of the incoming weights (0 if collapsed).
      ess_after: that of the outgoing weights (``H`` after a resampling).
      resampled: whether the particles were resampled.
      n_unique: distinct particles after resampling (before the move).
      acceptance: mean MH acceptance rate over particles and steps.
      step_position: ``[3]`` m, position proposal std per world axis.
      step_rotation: ``[3]`` rad, rotation proposal std per body axis.
      log_target: ``[H]`` ``log pi`` of the outgoing particles (descending).
    """

    ess_before: Array
    ess_after: Array
    resampled: Array
    n_unique: Array
    acceptance: Array
    step_position: Array
    step_rotation: Array
    log_target: Array


@pytree_dataclass
class ViewEvidence:
    """The depth view's eq. 1 score as a function of pose (``nbpe.prior.overlap_score``).

    Attributes:
      scene_points, scene_normals: ``[N, 3]`` the prior's scene (usable points, PCA normals).
      scene_valid: ``[N]`` bool.
      model_points, model_normals: ``[M, 3]`` object-frame points the score (and its table
        penalty) averages over.
      sigma: m, position bandwidth (the prior's final one).
      kappa: normal concentration (the prior's final one).
      weight: exponent ``lambda`` of eq. 1's overlap in ``pi`` (``1``: the prior's weights).
        Eq. 1's overlap is a kernel density, not a likelihood sharpened by the number of
        points, so at ``1`` the posterior is about as wide as the kernel (``sigma``) along
        the directions the view constrains; ``lambda > 1`` narrows it by ``sqrt(lambda)``.
      config: the prior's configuration (table penalty), static.
    """

    scene_points: Array
    scene_normals: Array
    scene_valid: Array
    model_points: Array
    model_normals: Array
    sigma: Array
    kappa: Array
    weight: Array
    config: prior.PriorConfig = static_field()


@pytree_dataclass
class Evidence:
    """Everything measured so far, as :func:`accumulated_log_likelihood` reads it.

    Attributes:
      view: the view's eq. 1 score.
      cell_log_ratio: ``[G]`` per-cell log-ratio of the current grid
        (``nbpe.belief.occupancy_log_ratio``).
      collision_points: ``[P, 3]`` the collision model's points (object frame), whose cells are
        the footprint ``J(x)``.
      spec: the grid, static.
    """

    view: ViewEvidence
    cell_log_ratio: Array
    collision_points: Array
    spec: GridSpec = static_field()


def view_evidence(surface: SurfaceModel, view: DepthView, *, key: Array,
                  config: prior.PriorConfig = _DEFAULT_PRIOR,
                  n_points: int = 64, n_scene_points: int = 512,
                  weight: float = 1.0) -> ViewEvidence:
    """The eq. 1 score of ``view`` for ``surface`` the way :func:`nbpe.prior.sample_prior`
    scores its final poses: a scene subsample of :func:`nbpe.prior.prepare_scene` with
    PCA normals (``config.normal_radius``), bandwidth ``sigma_pos_end * extent`` and
    ``kappa_end``. Smaller subsets than the prior's: the exact score costs ``M x N`` kernel
    evaluations per pose and MH step, and the ratio of two poses' scores needs fewer points
    than ranking a thousand chains (the table penalty averages over the same ``M`` points).

    Args:
      surface: the model surface (object frame), ``[P, 3]`` points and normals.
      view: the depth view.
      key: PRNG key of the scene subsample and of the model-point subset.
      config: the prior's configuration.
      n_points: model points ``M`` the score averages over (a random subset, the same for
        every pose).
      n_scene_points: scene points ``N`` (at most the prior's ``config.n_scene_points``).
      weight: :attr:`ViewEvidence.weight`.
    """
    pts = jnp.asarray(surface.points, jnp.float32)
    nrm = jnp.asarray(surface.normals, jnp.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape:
        raise ValueError(f"view_evidence: surface points and normals must be [P, 3], got "
                         f"{pts.shape} and {nrm.shape}")
    k_scene, k_points = jax.random.split(key)
    extent = prior.object_extent_of(pts)
    s_pts, s_nrm, s_valid = prior.prepare_scene(view, key=k_scene, config=config)
    if config.normal_radius > 0:
        s_nrm = prior.smooth_normals(s_pts, s_nrm, s_valid, config.normal_radius * extent)
    # The normals come from the prior's full subsample; its first n points are a uniform
    # subsample of the usable ones (usable points come first).
    n_scene = max(1, min(int(n_scene_points), s_pts.shape[0]))
    s_pts, s_nrm, s_valid = s_pts[:n_scene], s_nrm[:n_scene], s_valid[:n_scene]
    m = max(1, min(int(n_points), pts.shape[0]))
    sel = jax.random.permutation(k_points, pts.shape[0])[:m]
    return ViewEvidence(scene_points=s_pts, scene_normals=s_nrm, scene_valid=s_valid,
                        model_points=pts[sel], model_normals=nrm[sel],
                        sigma=jnp.asarray(config.sigma_pos_end * extent, jnp.float32),
                        kappa=jnp.asarray(config.kappa_end, jnp.float32),
                        weight=jnp.asarray(weight, jnp.float32), config=config)


def evidence(view: ViewEvidence, log_odds: Array, collision: SurfaceModel, spec: GridSpec,
             sensor: SensorModel = _DEFAULT_SENSOR,
             occupancy_evidence: OccupancyEvidence = _DEFAULT_EVIDENCE) -> Evidence:
    """The accumulated evidence for the current grid ``log_odds [G]`` (rebuild after every
    update: the grid changes). ``collision``: the (scaled) collision model of the belief."""
    ratio = belief_mod.occupancy_log_ratio(log_odds, sensor, occupancy_evidence, spec)
    return Evidence(view=view, cell_log_ratio=ratio,
                    collision_points=jnp.asarray(collision.points, jnp.float32), spec=spec)


def footprint_log_ratio(poses: Array, points: Array, cell_log_ratio: Array,
                        spec: GridSpec) -> Array:
    """``sum_{j in J(x)} rho_j`` for each pose of ``poses [H, 7]``: the occupancy term of
    eq. 3 in log space, each cell of the footprint counted once (as
    ``nbpe.belief.reweight_by_occupancy`` does). ``points [P, 3]`` object frame. ``[H]``."""
    world = se3.pose_apply(poses, points)                          # [H, P, 3]
    cells = jnp.sort(spec.flat_index(world), axis=1)
    first = jnp.concatenate([jnp.ones_like(cells[:, :1], bool), cells[:, 1:] != cells[:, :-1]],
                            axis=1)
    g = cell_log_ratio.shape[0]
    ok = first & (cells >= 0) & (cells < g)
    return jnp.sum(jnp.where(ok, cell_log_ratio[jnp.clip(cells, 0, g - 1)], 0.0), axis=1)


def view_log_score(poses: Array, view: ViewEvidence) -> Array:
    """Eq. 1's log-score (``nbpe.prior.overlap_score``) of each pose ``[H, 7]``, times
    ``view.weight``. ``[H]``."""
    def one(pose):
        return prior.overlap_score(pose, view.model_points, view.model_normals,
                                   view.scene_points, view.scene_normals, view.scene_valid,
                                   view.config, sigma_pos=view.sigma, kappa=view.kappa)

    return view.weight * jax.lax.map(one, poses,
                                     batch_size=min(view.config.chunk, poses.shape[0]))


def accumulated_log_likelihood(poses: Array, ev: Evidence) -> Array:
    """``log pi(x)`` up to a constant for poses ``[H, 7]``: eq. 1's log-score plus the
    footprint's occupancy log-ratio on the current grid (module docstring). ``[H]``."""
    poses = se3.make_pose(se3.position(poses), se3.quat_normalize(se3.quaternion(poses)))
    return (view_log_score(poses, ev.view)
            + footprint_log_ratio(poses, ev.collision_points, ev.cell_log_ratio, ev.spec))


@pytree_dataclass
class ExecutedActions:
    """A fixed-size history of executed actions (``K`` slots, the oldest first), so that a
    target that reads it keeps one compiled program as actions accumulate.

    Attributes:
      sweeps: the planner's sweeps of the executed actions, ``Sweep`` with a leading ``K``.
      stop_time: ``[K]`` int32 observed stop waypoints (``T``: completed).
      primitive: ``[K]`` int32 primitive indices.
      valid: ``[K]`` bool, filled slots.
    """

    sweeps: Sweep
    stop_time: Array
    primitive: Array
    valid: Array

    @classmethod
    def empty(cls, sweep_one: Sweep, capacity: int) -> ExecutedActions:
        """No action yet; ``sweep_one`` (one action's sweep) fixes the shapes."""
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"ExecutedActions.empty: capacity must be an integer >= 1, got "
                             f"{capacity!r}")
        sweeps = jax.tree.map(lambda x: jnp.repeat(jnp.asarray(x)[None], capacity, axis=0),
                              sweep_one)
        return cls(sweeps=sweeps, stop_time=jnp.zeros((capacity,), jnp.int32),
                   primitive=jnp.zeros((capacity,), jnp.int32),
                   valid=jnp.zeros((capacity,), bool))

    @property
    def count(self) -> int:
        """Filled slots."""
        return int(np.sum(np.asarray(self.valid)))

    def append(self, sweep_one: Sweep, stop_time: int, primitive: int) -> ExecutedActions:
        """This history with one more action; when full, the oldest is dropped."""
        k = int(self.valid.shape[0])
        n = self.count
        if n == k:  # full: shift the oldest out
            rolled = jax.tree.map(lambda x: jnp.roll(x, -1, axis=0), self)
            return rolled._set(k - 1, sweep_one, stop_time, primitive)
        return self._set(n, sweep_one, stop_time, primitive)

    def _set(self, i: int, sweep_one: Sweep, stop_time: int, primitive: int
             ) -> ExecutedActions:
        sweeps = jax.tree.map(lambda xs, x: xs.at[i].set(jnp.asarray(x, xs.dtype)),
                              self.sweeps, sweep_one)
        return ExecutedActions(sweeps=sweeps, stop_time=self.stop_time.at[i].set(stop_time),
                               primitive=self.primitive.at[i].set(primitive),
                               valid=self.valid.at[i].set(True))


@pytree_dataclass
class StopEvidence:
    """:class:`Evidence` plus the executed actions' stops, as :func:`accumulated_with_stops`
    reads them.

    Attributes:
      base: the view and the grid (:class:`Evidence`).
      collision_normals: ``[P, 3]`` the collision model's normals (object frame), for the stop
        model's contact normals.
      executed: the history (:class:`ExecutedActions`).
      fields: ``[K, R, NF]`` its contact fields (``nbpe.gain.executed_stop_fields``).
      q_weights: ``[NJ]`` diagonal of eq. 10's ``M``.
      config: the stop and measurement model (``nbpe.gain.GainConfig``, static).
    """

    base: Evidence
    collision_normals: Array
    executed: ExecutedActions
    fields: Array
    q_weights: Array
    config: gain.GainConfig = static_field()


def stop_evidence(base: Evidence, collision: SurfaceModel, executed: ExecutedActions,
                  config: gain.GainConfig, q_weights: Any) -> StopEvidence:
    """The :class:`StopEvidence` of ``executed`` (its fields computed once, here).
    ``config``: the planner's stop model with a stop likelihood (``measurement`` =
    ``"calibrated"`` or ``"free_space_and_contact"``; ``"free_space"`` would add nothing)."""
    if config.measurement == "free_space":
        raise ValueError("stop_evidence: config.measurement is 'free_space', whose stop "
                         "likelihood is 0; use 'calibrated' or 'free_space_and_contact'")
    fields = gain.executed_stop_fields(executed.sweeps, base.spec, config)
    return StopEvidence(base=base,
                        collision_normals=jnp.asarray(collision.normals, jnp.float32),
                        executed=executed, fields=fields,
                        q_weights=jnp.asarray(q_weights, jnp.float32), config=config)


def accumulated_with_stops(poses: Array, ev: StopEvidence) -> Array:
    """``log pi(x)``: :func:`accumulated_log_likelihood` plus each executed action's stop
    likelihood at ``x`` (``nbpe.gain.executed_stop_log_likelihood``). ``[H]``."""
    poses = se3.make_pose(se3.position(poses), se3.quat_normalize(se3.quaternion(poses)))
    ex = ev.executed
    b = belief_mod.make_belief(poses, jnp.zeros(poses.shape[:1], jnp.float32),
                               SurfaceModel(points=ev.base.collision_points,
                                            normals=ev.collision_normals), ev.base.spec)
    stops = gain.executed_stop_log_likelihood(
        b.cells, b.normals, ex.sweeps, ex.stop_time, ev.base.spec, ev.config,
        q_weights=ev.q_weights, primitive=ex.primitive, valid=ex.valid, fields=ev.fields)
    return accumulated_log_likelihood(poses, ev.base) + stops


def systematic_resample(log_w: Array, *, key: Array) -> Array:
    """Systematic resampling: ancestor indices ``[H]`` int32 (ascending).

    One uniform ``u = jax.random.uniform(key)``; slot ``k`` takes the particle whose cumulative
    weight interval holds ``(k + u) / H``, so particle ``i`` gets ``floor(H w_i)`` or
    ``ceil(H w_i)`` copies, ``H w_i`` in expectation. Zero-weight particles get none. A
    collapsed belief (no positive weight) maps each slot to itself.
    """
    w = jnp.exp(belief_mod.log_normalize(log_w))
    h = w.shape[0]
    cum = jnp.cumsum(w)
    total = cum[-1]
    u = jax.random.uniform(key, (), jnp.float32)
    targets = (jnp.arange(h, dtype=jnp.float32) + u) / h * total
    idx = jnp.searchsorted(cum, targets, side="right").astype(jnp.int32)
    # Rounding can leave the last target at or past cum[-1]; the last live particle takes it.
    last_live = (h - 1 - jnp.argmax((w > 0)[::-1])).astype(jnp.int32)
    idx = jnp.minimum(idx, last_live)
    return jnp.where(total > 0, idx, jnp.arange(h, dtype=jnp.int32))


def _spread_steps(belief: Belief, config: RefineConfig) -> tuple[Array, Array]:
    """Per-axis position (world) and rotation (body, about the mean) weighted std, scaled and
    clipped to the configured step range."""
    w = jnp.exp(belief_mod.log_normalize(belief.log_w))
    w = jnp.where(jnp.sum(w) > 0, w, jnp.full_like(w, 1.0 / w.shape[0]))
    pos = se3.position(belief.poses)
    mu = jnp.sum(w[:, None] * pos, axis=0)
    std_pos = jnp.sqrt(jnp.sum(w[:, None] * jnp.square(pos - mu), axis=0))
    q = se3.quaternion(belief.poses)
    q_mean = se3.quat_average(q, w)
    rel = se3.quat_mul(se3.quat_conj(q_mean)[None], q)
    rel = jnp.where(rel[:, :1] < 0, -rel, rel)
    rv = se3.quat_to_rotvec(rel)
    std_rot = jnp.sqrt(jnp.sum(w[:, None] * jnp.square(rv), axis=0))
    s_pos = jnp.clip(config.step_scale * std_pos, config.min_step_position,
                     config.max_step_position)
    s_rot = jnp.clip(config.step_scale * std_rot, config.min_step_rotation,
                     config.max_step_rotation)
    return s_pos, s_rot


def _propose(poses: Array, z: Array, s_pos: Array, s_rot: Array) -> Array:
    q = se3.quat_mul(se3.quaternion(poses), se3.quat_from_rotvec(s_rot * z[:, 3:]))
    return se3.make_pose(se3.position(poses) + s_pos * z[:, :3], se3.quat_normalize(q))


def _finite_or_neg_inf(x: Array) -> Array:
    return jnp.where(jnp.isnan(x), -jnp.inf, x)


@functools.partial(jax.jit, static_argnames=("log_likelihood", "spec", "config"))
def _resample_move(belief: Belief, key: Array, ev: Any, collision: SurfaceModel,
                   log_likelihood: Callable[[Array, Any], Array], spec: GridSpec,
                   config: RefineConfig) -> tuple[Belief, RefineStats]:
    h = belief.poses.shape[0]
    k_res, k_move = jax.random.split(key)
    ess_before = belief_mod.effective_sample_size(belief)
    alive = jnp.any(belief.log_w > -jnp.inf)
    s_pos, s_rot = _spread_steps(belief, config)

    resample = alive & (ess_before < config.resample_below * h)
    idx = jnp.where(resample, systematic_resample(belief.log_w, key=k_res),
                    jnp.arange(h, dtype=jnp.int32))
    poses = belief.poses[idx]
    log_w = jnp.where(resample, jnp.full((h,), -jnp.log(jnp.float32(h))),
                      belief.log_w[idx])
    n_unique = jnp.sum(jnp.zeros((h,), jnp.int32).at[idx].set(1))

    live = log_w > -jnp.inf
    lp = _finite_or_neg_inf(log_likelihood(poses, ev))

    def step(carry, k):
        x, lp_x, n_acc = carry
        k_z, k_u = jax.random.split(jax.random.fold_in(k_move, k))
        fine = jnp.where(k % 2 == 1, config.fine_factor, 1.0)
        y = _propose(x, jax.random.normal(k_z, (h, 6)), fine * s_pos, fine * s_rot)
        lp_y = _finite_or_neg_inf(log_likelihood(y, ev))
        u = jax.random.uniform(k_u, (h,), minval=1e-38)
        accept = live & (jnp.log(u) < lp_y - lp_x)
        x = jnp.where(accept[:, None], y, x)
        lp_x = jnp.where(accept, lp_y, lp_x)
        return (x, lp_x, n_acc + jnp.sum(accept)), None

    if config.n_moves > 0:
        (poses, lp, n_acc), _ = jax.lax.scan(step, (poses, lp, jnp.int32(0)),
                                             jnp.arange(config.n_moves))
    else:
        n_acc = jnp.int32(0)
    n_live = jnp.maximum(jnp.sum(live), 1)
    acceptance = n_acc / (n_live * max(config.n_moves, 1))

    # Most likely first (dead slots last), so equal weights resolve to the best particle.
    order = jnp.argsort(-jnp.where(live, lp, -jnp.inf), stable=True)
    poses, log_w, lp = poses[order], log_w[order], lp[order]
    out = belief_mod.make_belief(poses, log_w, collision, spec)
    stats = RefineStats(ess_before=ess_before, ess_after=belief_mod.effective_sample_size(out),
                        resampled=resample, n_unique=n_unique,
                        acceptance=acceptance.astype(jnp.float32), step_position=s_pos,
                        step_rotation=s_rot, log_target=jnp.where(live[order], lp, -jnp.inf))
    return out, stats


def resample_move(belief: Belief, *, key: Array, evidence: Any, collision: SurfaceModel,
                  spec: GridSpec, config: RefineConfig = RefineConfig(),
                  log_likelihood: Callable[[Array, Any], Array] = accumulated_log_likelihood
                  ) -> tuple[Belief, RefineStats]:
    """Resample the belief by weight and move every particle with MH steps under ``pi``.

    Pure and deterministic for a key; shapes unchanged (``H`` slots), so repeated calls with
    same-shaped arguments reuse one compiled program. The returned belief's ``cells`` and
    ``normals`` are recomputed for the moved poses (``nbpe.belief.make_belief``).

    Args:
      belief: the belief after an update (``H`` hypotheses; pruned slots ``-inf``).
      key: PRNG key.
      evidence: the pytree ``log_likelihood`` reads (default: an :class:`Evidence` from
        :func:`evidence`, built for the current grid).
      collision: the collision model the belief's footprint is built from (object frame).
      spec: the grid.
      config: :class:`RefineConfig`.
      log_likelihood: hashable ``(poses [H, 7], evidence) -> [H]`` log target up to a constant
        (module-level functions are); NaN counts as ``-inf``.
    Returns:
      ``(belief, RefineStats)``: resampled (equal weights) or not (weights kept, see
      ``RefineConfig.resample_below``), moved, sorted by decreasing ``pi``. A collapsed belief
      (all ``-inf``) comes back with its poses unmoved and its weights ``-inf``.
    """
    if not isinstance(belief, Belief):
        raise ValueError(f"resample_move: belief must be a Belief, got {type(belief).__name__}")
    if not isinstance(config, RefineConfig):
        raise ValueError(f"resample_move: config must be a RefineConfig, got "
                         f"{type(config).__name__}")
    if not isinstance(spec, GridSpec):
        raise ValueError(f"resample_move: spec must be a GridSpec, got {type(spec).__name__}")
    if np.shape(collision.points) != np.shape(collision.normals) \
            or np.ndim(collision.points) != 2:
        raise ValueError("resample_move: collision points and normals must be [P, 3]")
    collision = SurfaceModel(points=jnp.asarray(collision.points, jnp.float32),
                             normals=jnp.asarray(collision.normals, jnp.float32))
    return _resample_move(belief, key, evidence, collision, log_likelihood, spec, config)
