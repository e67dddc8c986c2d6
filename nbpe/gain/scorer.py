"""The action scorer: chunked (and optionally sharded) evaluation of many actions and the
argmax of eq. 19.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from nbpe.belief import Belief
from nbpe.gain.checks import (
    _check_belief,
    _check_log_odds,
    _check_time_dtype,
    _is_traced,
    _sweep_sizes,
)
from nbpe.gain.config import _DEFAULT_CONFIG, _DTYPES, GainConfig, GainResult
from nbpe.gain.measurement import (
    _Context,
    _context,
    _evaluate_chunk,
    _grown,
    _outcome_terms,
)
from nbpe.gain.raster import _belief_region, _class_bounds, _stencil, _truncated
from nbpe.occupancy import GridSpec
from nbpe.types import Actions, Sweep

Array = jax.Array

def _score_chunk(ctx: _Context, sweeps: Sweep, spec: GridSpec, config: GainConfig,
                 q_dim: int, region: tuple[int, int, int] | None,
                 primitive: Array | None = None) -> dict[str, Array]:
    """Scores of the ``C`` actions of ``sweeps`` (batched over ``C``; ``primitive [C]`` their
    primitive indices, for the ``calibrated`` measurement)."""
    t_n, _, _, nj = _sweep_sizes(jax.tree.map(lambda x: x[0], sweeps))
    _check_time_dtype(t_n, config)
    if nj != q_dim:
        raise ValueError(f"q_weights has {q_dim} entries but the sweep's hand has NJ = {nj} "
                         f"joints")
    ev = _evaluate_chunk(ctx, sweeps, spec, config, region=region, primitive=primitive)
    out = jax.vmap(_outcome_terms, in_axes=(None, 0, None))(ctx.log_w, ev, config)
    del out["kl_raw"]
    grown = sweeps if config.contact_margin == 0 else _grown(sweeps, config.contact_margin)
    out["truncated"] = jax.vmap(_truncated, in_axes=(0, None))(grown, config)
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
        primitive = _primitive_leaf(a)
        return _score_chunk(ctx, sweeps, spec, config, q_dim, region, primitive)

    # Explicit sizes: a -1 cannot be inferred when a leaf has a zero-size axis (L = 0).
    chunks = jax.tree.map(lambda x: x.reshape(x.shape[0] // chunk, chunk, *x.shape[1:]),
                          actions)
    out = lax.map(one_chunk, chunks)
    return jax.tree.map(lambda x: x.reshape(x.shape[0] * x.shape[1], *x.shape[2:]), out)


def _primitive_leaf(actions: Any) -> Array | None:
    """The actions' primitive indices: ``Actions.primitive`` or a mapping's ``"primitive"``
    entry (None if there is none)."""
    if isinstance(actions, Actions):
        return actions.primitive
    if isinstance(actions, dict) and "primitive" in actions:
        return actions["primitive"]
    return None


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


def make_scorer(spec: GridSpec, config: GainConfig = _DEFAULT_CONFIG, *,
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
      :class:`nbpe.types.Actions`, its ``valid`` is the default mask; ``calibrated`` reads
      its ``primitive``, or a dict's ``"primitive"`` entry) and ``valid [A]`` bool.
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
        if config.region == "belief" and not _is_traced(belief.cells):
            region, origin = _belief_region(belief.cells, spec, at_least=sticky.get("region"))
            sticky["region"] = region
        return _run(belief, log_odds, actions, jnp.asarray(valid, bool), qw,
                    jnp.asarray(origin), region=region)

    sticky: dict[str, tuple[int, int, int]] = {}  # the largest region so far: no recompiles
    return scorer


def bytes_per_action(spec: GridSpec, config: GainConfig, *, hypotheses: int, points: int,
                     timesteps: int, spheres: int, links: int, joints: int,
                     region: tuple[int, int, int] | None = None) -> dict[str, int]:
    """Approximate peak working memory (bytes) of scoring one action, by buffer; the scorer holds
    ``chunk_size`` of these at once (plus the shared ``[H, P]`` context). XLA fuses some of the
    raster temporaries, so ``raster`` is an upper bound. ``region``: the cells the fields cover
    (``GainConfig.region``; default the whole grid, the upper bound)."""
    nf = 1 + links
    item = int(np.dtype(_DTYPES[config.field_dtype]).itemsize)
    lay = _stencil(spec, config.max_radius, None if region is None else tuple(region))
    raster = 0
    for start, stop, r in _class_bounds(config, spheres):
        cl = _stencil(spec, r)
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
