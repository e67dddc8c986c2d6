"""One action: the real Bayes update after execution (eqs. 8-9), its outcome posteriors, and
the swept cells and first-occupancy field for inspection.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import se3
from nbpe.belief import Belief
from nbpe.gain.checks import (
    _check_belief,
    _check_log_odds,
    _check_time_dtype,
    _is_traced,
    _sweep_sizes,
)
from nbpe.gain.config import _DEFAULT_CONFIG, GainConfig
from nbpe.gain.measurement import (
    _context,
    _evaluate,
    _grown,
    _normalize,
    _outcome_posterior,
    _stop_loglik,
    _swept_loglik,
)
from nbpe.gain.raster import (
    _cell_rows,
    _fields,
    _first_any,
    _first_free,
    _stencil,
    _surface_free_times,
)
from nbpe.gain.stop import _stop_times_chunk
from nbpe.occupancy import GridSpec, integrate_swept
from nbpe.types import Sweep, replace

Array = jax.Array

@functools.partial(jax.jit, static_argnames=("spec", "config"))
def _first_occupancy_jit(sweep: Sweep, spec: GridSpec, config: GainConfig) -> Array:
    return _first_any(_fields(sweep, spec, config), spec, config)


def first_occupancy(sweep_one: Sweep, spec: GridSpec,
                    config: GainConfig = _DEFAULT_CONFIG) -> Array:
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
                config: GainConfig = _DEFAULT_CONFIG) -> Array:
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
    if not _is_traced(until) and not 0 <= int(until) <= t_n:
        raise ValueError(f"until must lie in [0, T] = [0, {t_n}], got {until}")
    return _swept_cells_jit(sweep_one, jnp.asarray(until, jnp.int32), spec, config)


@functools.partial(jax.jit, static_argnames=("spec", "config"))
def _outcome_posteriors_jit(belief: Belief, log_odds: Array, sweep: Sweep, q_weights: Array,
                            primitive: Array | None, spec: GridSpec, config: GainConfig
                            ) -> tuple[Array, Array]:
    ctx = _context(belief, log_odds, q_weights, spec, config)
    ev = _evaluate(ctx, sweep, spec, config, primitive=primitive)
    return _outcome_posterior(ctx.log_w, ev.loglik)[1], ev.stop


def outcome_posteriors(belief: Belief, log_odds: Array, sweep_one: Sweep, spec: GridSpec,
                       config: GainConfig = _DEFAULT_CONFIG, *, q_weights: Any,
                       primitive: int | Array | None = None) -> tuple[Array, Array]:
    """The scorer's hypothetical posteriors for one action (``primitive``: its primitive index,
    needed by the ``calibrated`` measurement).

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
    return _outcome_posteriors_jit(belief, log_odds, sweep_one, qw, _primitive(primitive, config),
                                   spec, config)


def _primitive(primitive: int | Array | None, config: GainConfig) -> Array | None:
    """The action's primitive index as an int32 scalar; required by ``calibrated``."""
    if primitive is None:
        if config.measurement == "calibrated":
            raise ValueError("measurement='calibrated' needs the action's primitive")
        return None
    prim = jnp.asarray(primitive, jnp.int32)
    if prim.shape != ():
        raise ValueError(f"primitive must be a scalar index, got shape {prim.shape}")
    return prim


@functools.partial(jax.jit, static_argnames=("spec", "config"))
def _update_jit(belief: Belief, log_odds: Array, sweep: Sweep, stop_time: Array,
                predicted_stop: Array | None, q_weights: Array, primitive: Array | None,
                points: Array | None, spec: GridSpec, config: GainConfig
                ) -> tuple[Belief, Array]:
    ctx = _context(belief, log_odds, q_weights, spec, config)
    stop = predicted_stop
    if config.measurement == "free_space":
        stop = jnp.zeros(ctx.log_w.shape, jnp.int32)  # unused by the free-space likelihood
    ev = _evaluate(ctx, sweep, spec, config, stop=stop, primitive=primitive)
    loglik = ev.loglik
    if points is not None:  # the free space at each hypothesis' surface, not its cell centres
        world = se3.pose_apply(belief.poses, points)
        free = _surface_free_times(ctx.cells, world, sweep, spec, config)
        loglik = _swept_loglik(free, ctx.llr, int(sweep.centers.shape[0])) + ev.contact
    d, _ = _outcome_posterior(ctx.log_w, loglik)
    log_w = _normalize(ctx.log_w + jnp.take(d, stop_time, axis=1))
    f_all = _first_free(_fields(sweep, spec, config), spec, config)
    cells = jnp.where(f_all < stop_time, jnp.arange(spec.num_cells, dtype=jnp.int32), -1)
    grid = integrate_swept(jnp.asarray(log_odds, jnp.float32), cells, config.sensor)
    return replace(belief, log_w=log_w), grid


def update_belief(belief: Belief, log_odds: Array, sweep_one: Sweep, stop_time: int | Array,
                  spec: GridSpec, config: GainConfig = _DEFAULT_CONFIG, *,
                  predicted_stop: Array | None = None, q_weights: Any = None,
                  primitive: int | Array | None = None, points: Any = None
                  ) -> tuple[Belief, Array]:
    """Bayes update (eqs. 8-9) after executing one action that stopped at ``stop_time``.

    The same likelihood as the scorer's for that outcome: the cells occupied by any sphere at
    ``t < stop_time`` are measured free (the grid gets :func:`nbpe.occupancy.integrate_swept` of
    them) and each hypothesis is reweighted by the ratio of eq. 3 over its swept cells, plus the
    stop evidence under ``free_space_and_contact`` or ``calibrated``. The free space is the
    sweep's own spheres' (never grown by ``contact_margin``): pass the robot's real geometry.

    Args:
      belief: prior belief (``H`` hypotheses).
      log_odds: ``[G]`` grid before the action.
      sweep_one: the robot's sweep along the executed path (``[T, S, 3]`` centres; the executor
        may pass the measured configurations).
      stop_time: observed stop timestep in ``[0, T]`` (``T``: the action completed).
      predicted_stop: ``[H]`` stop times the scorer predicted (``GainResult.stop_time[a]``);
        only used by ``free_space_and_contact`` and ``calibrated``, which otherwise recompute
        them (from the spheres grown by ``contact_margin``) and then need ``q_weights [NJ]``.
      primitive: the action's primitive index (``Actions.primitive``); ``calibrated`` only.
      points: ``[P, 3]`` the collision model's points in the object frame (those the belief's
        cells were made from, ``nbpe.belief.make_belief``): a hypothesis' cell then counts as
        measured free only where one of its own points in that cell lies within a sphere
        before ``stop_time`` (``nbpe.gain.raster._surface_free_times``), not wherever the
        cell's centre does. The grid still gets the cells whose centres were swept.
    Returns:
      ``(belief with updated log_w, log_odds [G])``; poses, cells and normals are unchanged.
    """
    h, _ = _check_belief(belief, spec)
    _check_log_odds(log_odds, spec)
    t_n, _, _, nj = _sweep_sizes(sweep_one)
    _check_time_dtype(t_n, config)
    if not _is_traced(stop_time) and not 0 <= int(stop_time) <= t_n:
        raise ValueError(f"stop_time must lie in [0, T] = [0, {t_n}], got {stop_time}")
    if predicted_stop is not None:
        if jnp.shape(predicted_stop) != (h,):
            raise ValueError(f"predicted_stop must be [H] = [{h}], got "
                             f"{jnp.shape(predicted_stop)}")
        predicted_stop = jnp.asarray(predicted_stop, jnp.int32)
    if q_weights is None:
        if config.measurement != "free_space" and predicted_stop is None:
            raise ValueError(f"{config.measurement} needs predicted_stop or q_weights to know "
                             "which hypotheses predict this stop")
        q_weights = np.zeros((nj,), np.float32)
    qw = jnp.asarray(q_weights, jnp.float32)
    if qw.shape != (nj,):
        raise ValueError(f"q_weights must be [NJ] = [{nj}], got {qw.shape}")
    if points is not None:
        points = jnp.asarray(points, jnp.float32)
        if points.shape != (int(np.shape(belief.cells)[1]), 3):
            raise ValueError(f"points must be the belief's [P, 3] = "
                             f"[{np.shape(belief.cells)[1]}, 3] model points, got "
                             f"{points.shape}")
    return _update_jit(belief, log_odds, sweep_one, jnp.asarray(stop_time, jnp.int32),
                       predicted_stop, qw, _primitive(primitive, config), points, spec, config)


def _contact_fields(sweeps: Sweep, spec: GridSpec, config: GainConfig) -> Array:
    contact = sweeps if config.contact_margin == 0 else _grown(sweeps, config.contact_margin)
    origin = jnp.zeros(3, jnp.int32)
    return jax.vmap(lambda sw: _fields(sw, spec, config, origin=origin))(contact)


_contact_fields_jit = jax.jit(_contact_fields, static_argnames=("spec", "config"))


@functools.partial(jax.jit, static_argnames=("spec", "config"))
def _executed_stop_loglik_jit(cells: Array, normals: Array, sweeps: Sweep, fields: Array,
                              stop_time: Array, primitive: Array, valid: Array,
                              q_weights: Array, spec: GridSpec, config: GainConfig) -> Array:
    g = spec.num_cells
    ok = (cells >= 0) & (cells < g)
    rows = _cell_rows(spec, _stencil(spec, config.max_radius), jnp.where(ok, cells, -1),
                      jnp.zeros(3, jnp.int32))
    times = jnp.swapaxes(fields, 0, 1)[rows]  # [H, P, K, NF]
    stop, _ = _stop_times_chunk(times, jnp.asarray(normals, jnp.float32), sweeps, q_weights,
                                config)  # [K, H]
    t_n = int(sweeps.centers.shape[1])
    ll = _stop_loglik(stop, primitive, t_n, config)  # [K, H, T + 1]
    at = jnp.take_along_axis(ll, jnp.clip(stop_time, 0, t_n)[:, None, None], axis=2)[..., 0]
    return jnp.sum(jnp.where(valid[:, None], at, 0.0), axis=0)


def executed_stop_fields(sweeps: Sweep, spec: GridSpec,
                         config: GainConfig = _DEFAULT_CONFIG) -> Array:
    """The first-occupancy fields of ``K`` actions' contact spheres (grown by
    ``contact_margin``) over the whole grid, ``[K, R, NF]``: what
    :func:`executed_stop_log_likelihood` gathers from. They do not depend on the poses, so a
    caller that scores many pose sets against the same actions (a resample-move's steps)
    computes them once."""
    if jnp.ndim(sweeps.centers) != 4:
        raise ValueError(f"sweeps must have a leading K axis ([K, T, S, 3] centres), got "
                         f"{jnp.shape(sweeps.centers)}")
    _check_time_dtype(int(sweeps.centers.shape[1]), config)
    return _contact_fields_jit(sweeps, spec, config)


def executed_stop_log_likelihood(cells: Array, normals: Array, sweeps: Sweep,
                                 stop_time: Array, spec: GridSpec,
                                 config: GainConfig = _DEFAULT_CONFIG, *, q_weights: Any,
                                 primitive: Array, valid: Array | None = None,
                                 fields: Array | None = None) -> Array:
    """``sum_k log p(tau_k | s_k(x))``: the stop evidence of ``K`` executed actions at poses
    that need not be the belief's (the contact term of a resample-move target).

    For each hypothesis (``cells [H, P]`` = J(x) and world ``normals [H, P, 3]``, as
    ``nbpe.belief.make_belief`` builds them) the fast stop model (eqs. 10-13, on the spheres
    grown by ``contact_margin``) predicts each action's stop ``s_k(x)``; the measurement model's
    stop likelihood (``config.measurement``: ``calibrated`` or ``free_space_and_contact``;
    ``free_space`` gives 0) scores the observed stop ``tau_k``. The swept free space is not
    included: the grid holds it already.

    Args:
      cells, normals: the hypotheses' footprints (``H`` of ``P`` points).
      sweeps: the ``K`` executed actions' planned sweeps (``Sweep`` with a leading ``K``).
      stop_time: ``[K]`` observed stop waypoints in ``[0, T]`` (``T``: completed).
      spec: the grid.
      config: the stop and measurement model (the planner's).
      q_weights: ``[NJ]`` diagonal of eq. 10's ``M``.
      primitive: ``[K]`` the actions' primitive indices (``calibrated``).
      valid: ``[K]`` bool, actions that count (default all): fixed-size histories pad with
        invalid rows, so the compiled program does not change as actions accumulate.
      fields: :func:`executed_stop_fields` of ``sweeps`` (computed here if not given).
    Returns:
      ``[H]`` float32 log-likelihoods (``-inf`` where a stop is impossible under the model).
    """
    cells = jnp.asarray(cells, jnp.int32)
    h, p = cells.shape
    if jnp.shape(normals) != (h, p, 3):
        raise ValueError(f"normals must be [H, P, 3] = [{h}, {p}, 3], got {jnp.shape(normals)}")
    k = int(jnp.shape(stop_time)[0]) if jnp.ndim(stop_time) == 1 else -1
    if k < 1 or jnp.ndim(sweeps.centers) != 4 or jnp.shape(sweeps.centers)[0] != k:
        raise ValueError(f"stop_time must be [K] with K >= 1 matching the sweeps' leading "
                         f"axis, got {jnp.shape(stop_time)} and {jnp.shape(sweeps.centers)}")
    if jnp.shape(primitive) != (k,):
        raise ValueError(f"primitive must be [K] = [{k}], got {jnp.shape(primitive)}")
    valid = jnp.ones((k,), bool) if valid is None else jnp.asarray(valid, bool)
    if valid.shape != (k,):
        raise ValueError(f"valid must be [K] = [{k}], got {valid.shape}")
    if fields is None:
        fields = executed_stop_fields(sweeps, spec, config)
    elif jnp.shape(fields)[0] != k:
        raise ValueError(f"fields must be executed_stop_fields of the K = {k} sweeps, got "
                         f"shape {jnp.shape(fields)}")
    return _executed_stop_loglik_jit(cells, normals, sweeps, fields,
                                     jnp.asarray(stop_time, jnp.int32),
                                     jnp.asarray(primitive, jnp.int32), valid,
                                     jnp.asarray(q_weights, jnp.float32), spec, config)
