"""The measurement model (eqs. 8-9) and the outcome posteriors and gain terms (eqs. 14-18) of
one action, from the fields gathered at the hypotheses' cells.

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
``eps`` over the other ``T + 1 - n_i`` outcomes. ``calibrated`` replaces that ad-hoc noise
by ``p(tau | s_i, primitive)`` estimated from physics rollouts (:mod:`nbpe.gain.outcome`:
smoothed tables of the offset observed - predicted, a stop elsewhere, a missed stop, a stop
where none was predicted). With ``contact_margin > 0`` the stop ``s_i`` is predicted from the
spheres grown by that margin while the free space stays the sweep's own spheres' (two sets of
fields), so a geometry grown to touch when the real hand does never declares free the surface
it stopped at.

**Gain (eqs. 16-19).** ``w'_i(tau) ∝ w_i exp(L_i(tau) [+ log p(tau | i)])`` and
``KL(tau) = sum_i w'_i (log w'_i - log w_i)``. The expected gain is
``sum_{tau=0..T} p(tau) KL(tau)`` where ``p(tau)`` is eq. 14's stop distribution under
``free_space`` (as in the paper: the stop only weights the outcomes) and the predictive
``sum_i w_i p(tau | i)`` under ``free_space_and_contact`` (the expected gain is then the mutual
information between pose and outcome). Eq. 17's gain density is ``KL`` per outcome, returned as
``GainResult.kl``. ``a* = argmax`` of ``gain - impact_weight * impact`` over valid actions, with
``impact`` the probability of a rigid-contact stop (the F/T-threshold stops that push the
object); ``impact_weight = 0`` (default) is the paper's criterion.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nbpe.belief import Belief
from nbpe.gain.config import GainConfig
from nbpe.gain.outcome import _outcome_loglik
from nbpe.gain.raster import _cell_rows, _direct_point_times, _fields, _masked_scatter, _stencil
from nbpe.gain.stop import _stop_times_chunk
from nbpe.occupancy import GridSpec, swept_log_odds
from nbpe.types import Sweep, replace

Array = jax.Array

class _Context(NamedTuple):
    """Per-call arrays shared by all actions."""

    cells: Array  # [H, P] int32 J(x) as given (-1: none)
    rows: Array  # [H, P] int32 field rows of those cells (outside: the never-written row)
    origin: Array  # [3] int32 grid cell at which the fields' region starts
    normals: Array  # [H, P, 3]
    log_w: Array  # [H] normalised prior log-weights
    llr: Array  # [H, P] log(p'_j / p_j) of each point's cell (0 outside the grid)
    q_weights: Array  # [NJ] diag(M) of eq. 10
    modes: Array | None = None  # [H, M] each hypothesis' mode, one-hot (None: one mode)


class _Evaluation(NamedTuple):
    """Per-action, per-hypothesis quantities (one action)."""

    stop: Array  # [H] int32, T = never
    rigid_stop: Array  # [H] bool, the stop is a rigid contact
    loglik: Array  # [H, T + 1] log-likelihood of each outcome (free space [+ contact])
    contact: Array  # [H, T + 1] log p(tau | i) of the stop evidence (0 under free_space)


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
        one = functools.partial(_direct_point_times, ctx.cells, spec=spec, config=config)
        return jax.vmap(one, out_axes=2)(sweeps)
    fields = _vmap_chunk(lambda sw: _fields(sw, spec, config, region=region,
                                            origin=ctx.origin))(sweeps)  # [C, R, NF]
    return jnp.swapaxes(fields, 0, 1)[ctx.rows]  # [H, P, C, NF] row gather


def _grown(sweeps: Sweep, margin: float) -> Sweep:
    """``sweeps`` with every active sphere's radius grown by ``margin`` (m)."""
    r = jnp.asarray(sweeps.radii, jnp.float32)
    return replace(sweeps, radii=jnp.where(r > 0, r + margin, r))


def _stop_loglik(stop: Array, primitive: Array | None, t_n: int, config: GainConfig) -> Array:
    """``[C, H, T + 1]`` log-likelihood of the stop evidence for ``stop [C, H]`` under the
    measurement model (0 under ``free_space``); ``primitive [C]`` for ``calibrated``."""
    if config.measurement == "free_space_and_contact":
        return jax.vmap(_contact_loglik, in_axes=(0, None, None, None))(
            stop, t_n, config.contact_noise, config.contact_window)
    if config.measurement == "calibrated":
        if primitive is None:
            raise ValueError("measurement='calibrated' needs each action's primitive (score "
                             "nbpe.types.Actions, or pass primitive to the update)")
        prim = jnp.broadcast_to(jnp.asarray(primitive, jnp.int32), stop.shape[:1])
        return jax.vmap(_outcome_loglik, in_axes=(0, 0, None, None))(
            stop, prim, t_n, config.outcome_model)
    return jnp.zeros((*stop.shape, t_n + 1), jnp.float32)


def _evaluate_chunk(ctx: _Context, sweeps: Sweep, spec: GridSpec, config: GainConfig,
                    stop: Array | None = None, region: tuple[int, int, int] | None = None,
                    primitive: Array | None = None) -> _Evaluation:
    """Stop times and outcome log-likelihoods of ``C`` actions (``sweeps`` batched over ``C``;
    every field of the result gets a leading ``C``). ``stop [C, H]`` overrides the stop model
    (e.g. predicted stops the caller already has). ``primitive [C]``: the actions' primitive
    indices (``calibrated`` only). With ``contact_margin > 0`` the stop comes from the grown
    spheres' fields and the free space from the sweep's own."""
    t_n = int(sweeps.centers.shape[1])
    times = _point_times_chunk(ctx, sweeps, spec, config, region)
    if stop is None:
        contact_times = times if config.contact_margin == 0 else _point_times_chunk(
            ctx, _grown(sweeps, config.contact_margin), spec, config, region)
        stop, rigid_stop = _stop_times_chunk(contact_times, ctx.normals, sweeps,
                                             ctx.q_weights, config)
    else:
        stop = jnp.asarray(stop, jnp.int32)
        rigid_stop = jnp.zeros(stop.shape, bool)
    free = _free_times(times, config)  # [H, P, C]
    loglik = _vmap_chunk(lambda f: _swept_loglik(f, ctx.llr, t_n), in_axis=2)(free)
    contact = _stop_loglik(stop, primitive, t_n, config)
    return _Evaluation(stop=stop, rigid_stop=rigid_stop, loglik=loglik + contact,
                       contact=contact)


def _evaluate(ctx: _Context, sweep: Sweep, spec: GridSpec, config: GainConfig,
              stop: Array | None = None, region: tuple[int, int, int] | None = None,
              primitive: Array | None = None) -> _Evaluation:
    """:func:`_evaluate_chunk` of one action (shared by the scorer's tests and the real
    update)."""
    one = jax.tree.map(lambda x: jnp.asarray(x)[None], sweep)
    ev = _evaluate_chunk(ctx, one, spec, config, None if stop is None else
                         jnp.asarray(stop)[None], region,
                         None if primitive is None else jnp.asarray(primitive)[None])
    return jax.tree.map(lambda x: x[0], ev)


def _outcome_posterior(log_w: Array, loglik: Array) -> tuple[Array, Array]:
    """``(d, log_post)`` both ``[H, T + 1]``: ``d = log w' - log w`` (finite wherever the
    log-likelihood is) and the normalised posterior log-weights per outcome."""
    lse = jax.nn.logsumexp(log_w[:, None] + loglik, axis=0)  # [T + 1]
    d = loglik - jnp.where(jnp.isfinite(lse), lse, 0.0)
    return d, log_w[:, None] + d


def _mode_kl(log_w: Array, log_post: Array, modes: Array) -> Array:
    """``[T + 1]`` KL of the modes' weights after each outcome from before, ``sum_m W'_m(tau)
    log(W'_m(tau) / W_m)`` with ``W_m = sum_{i in m} w_i``: what the outcome says about which
    mode holds the pose (``modes [H, M]`` one-hot)."""
    before = jnp.exp(log_w) @ modes                      # [M]
    after = jnp.exp(log_post).T @ modes                  # [T + 1, M]
    ratio = jnp.where(after > 0, after / jnp.where(before > 0, before, 1.0), 1.0)
    return jnp.maximum(jnp.sum(after * jnp.log(ratio), axis=1), 0.0)


def _outcome_terms(log_w: Array, ev: _Evaluation, config: GainConfig,
                   modes: Array | None = None) -> dict[str, Array]:
    """Eqs. 14-18 for one action from its evaluation; with ``modes [H, M]`` (one-hot) also
    the expected information about the mode (``mode_gain``, ``I(mode; outcome) <= gain``)."""
    t_n = ev.loglik.shape[1] - 1
    d, log_post = _outcome_posterior(log_w, ev.loglik)
    # Pruned hypotheses have w' = exp(-inf) = 0 exactly and finite d: they add 0, never NaN.
    kl_raw = jnp.sum(jnp.exp(log_post) * d, axis=0)  # [T + 1]
    kl = jnp.maximum(kl_raw, 0.0)  # KL >= 0: clamp float round-off
    w = jnp.exp(log_w)
    taus = jnp.arange(t_n + 1)
    p_stop = jnp.sum(jnp.where(ev.stop[:, None] == taus, w[:, None], 0.0), axis=0)
    survival = jnp.sum(jnp.where(ev.stop[:, None] > taus, w[:, None], 0.0), axis=0)
    if config.measurement != "free_space":
        p_outcome = jnp.sum(w[:, None] * jnp.exp(ev.contact), axis=0)
    else:
        p_outcome = p_stop
    mode_gain = (jnp.zeros((), jnp.float32) if modes is None
                 else jnp.sum(p_outcome * _mode_kl(log_w, log_post, modes)))
    return dict(
        gain=jnp.sum(p_outcome * kl), mode_gain=mode_gain, kl=kl, kl_raw=kl_raw,
        p_stop=p_stop, p_outcome=p_outcome,
        survival=survival, impact=jnp.sum(jnp.where(ev.rigid_stop, w, 0.0)),
        expected_stop=jnp.sum(taus * p_stop),
    )


def _context(belief: Belief, log_odds: Array, q_weights: Array, spec: GridSpec,
             config: GainConfig, region: tuple[int, int, int] | None = None,
             origin: Array | None = None, modes: Array | None = None) -> _Context:
    """Shared per-call arrays; the fields cover ``region`` cells from grid cell ``origin``
    (default: the whole grid); ``modes [H, M]``: the hypotheses' modes, one-hot."""
    g = spec.num_cells
    origin = jnp.zeros(3, jnp.int32) if origin is None else jnp.asarray(origin, jnp.int32)
    cells = jnp.asarray(belief.cells, jnp.int32)
    ok = (cells >= 0) & (cells < g)
    lo = jnp.asarray(log_odds, jnp.float32)
    llr_grid = jax.nn.log_sigmoid(swept_log_odds(lo, config.sensor)) - jax.nn.log_sigmoid(lo)
    return _Context(
        cells=jnp.where(ok, cells, -1),
        rows=_cell_rows(spec, _stencil(spec, config.max_radius, region), cells, origin),
        origin=origin,
        normals=jnp.asarray(belief.normals, jnp.float32),
        log_w=_normalize(belief.log_w),
        llr=jnp.where(ok, llr_grid[jnp.clip(cells, 0, g - 1)], 0.0),
        q_weights=jnp.asarray(q_weights, jnp.float32),
        modes=None if modes is None else jnp.asarray(modes, jnp.float32),
    )
