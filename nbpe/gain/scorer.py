"""The action scorer: chunked (and optionally sharded) evaluation of many actions and the
argmax of eq. 19.

The scorer maps over chunks of ``chunk_size`` actions (``lax.map`` over chunks, ``vmap`` within
one), so memory grows with the chunk, not with ``A``. Within a chunk the fields are laid out
action-minor, ``[R, C, NF]``: each model point gathers one contiguous row holding all ``C``
actions' first times (one random access per point per chunk, coalesced on GPUs). The fields
cover only the bounding box of the belief's cells (``GainConfig.region``), which is all any
hypothesis reads: less memory to clear per action and a working set that stays in cache.
:func:`bytes_per_action` estimates one action's working set (the fields ``R NF`` bytes, the
raster, the ``H P NF`` gathered bytes, the ``T H (3 L + NJ)`` floats of the deflection). Per
action the work is a raster of ``T * sum_s C_s W_s`` cells (the scatter), ``H * P`` row gathers
of ``NF`` bytes, and ``T * H * 3 L * NJ`` multiply-adds for the deflection. With a mesh the
action axis is split over devices by ``shard_map`` (belief and grid replicated) and every
device maps over its own chunks: results are identical to one device because every chunk runs
the same program.

The compiled program (:func:`_score`) is module-level: the belief, grid, actions, the sweep
model's arguments (e.g. the robot's geometry and synergy parameters) and ``q_weights`` are its
arguments, and only what fixes the program is static (grid, config, sweep model, chunk, mesh,
region size). Scorers with equal statics share it: a new episode or belief of the same sizes
does not retrace.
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
from nbpe.gain.stop import _table_times
from nbpe.occupancy import GridSpec
from nbpe.types import Actions, Sweep

Array = jax.Array

def _score_chunk(ctx: _Context, sweeps: Sweep, spec: GridSpec, config: GainConfig,
                 q_dim: int, region: tuple[int, int, int] | None,
                 primitive: Array | None = None, stop: Array | None = None
                 ) -> dict[str, Array]:
    """Scores of the ``C`` actions of ``sweeps`` (batched over ``C``; ``primitive [C]`` their
    primitive indices, for the ``calibrated`` measurement). ``stop [C, H]``: each hypothesis'
    predicted stop from another stop model (every stop a rigid contact), instead of the
    fields'; the table's stop (``GainConfig.table_z``) still applies."""
    t_n, _, _, nj = _sweep_sizes(jax.tree.map(lambda x: x[0], sweeps))
    _check_time_dtype(t_n, config)
    if nj != q_dim:
        raise ValueError(f"q_weights has {q_dim} entries but the sweep's hand has NJ = {nj} "
                         f"joints")
    rigid = None
    if stop is not None:
        stop = jnp.minimum(jnp.asarray(stop, jnp.int32), _table_times(sweeps, config)[:, None])
        rigid = stop < t_n
    ev = _evaluate_chunk(ctx, sweeps, spec, config, stop=stop, region=region,
                         primitive=primitive)
    if rigid is not None:
        ev = ev._replace(rigid_stop=rigid)
    out = jax.vmap(_outcome_terms, in_axes=(None, 0, None, None))(ctx.log_w, ev, config,
                                                                   ctx.modes)
    del out["kl_raw"]
    grown = sweeps if config.contact_margin == 0 else _grown(sweeps, config.contact_margin)
    out["truncated"] = jax.vmap(_truncated, in_axes=(0, None))(grown, config)
    if config.keep_stop_time:
        out["stop_time"] = ev.stop
    return out


def _map_actions(ctx: _Context, sweep_args: tuple[Any, ...], actions: Any,
                 stop: Array | None = None, *, sweep_fn: Callable[..., Sweep], spec: GridSpec,
                 config: GainConfig, chunk: int, region: tuple[int, int, int] | None
                 ) -> dict[str, Array]:
    """Score a (local) batch of actions whose leading size is a multiple of ``chunk``: a
    sequential map over chunks, each chunk's actions evaluated together (``stop [A, H]``:
    predicted stops to use instead of the fields')."""
    q_dim = int(ctx.q_weights.shape[0])

    def one_chunk(args: tuple[Any, Array | None]) -> dict[str, Array]:
        a, s = args
        sweeps = jax.vmap(lambda one: sweep_fn(*sweep_args, one))(a)
        if not isinstance(sweeps, Sweep):
            raise ValueError(f"sweep_fn must return an nbpe.types.Sweep, got "
                             f"{type(sweeps).__name__}")
        primitive = _primitive_leaf(a)
        return _score_chunk(ctx, sweeps, spec, config, q_dim, region, primitive, s)

    # Explicit sizes: a -1 cannot be inferred when a leaf has a zero-size axis (L = 0).
    chunks = jax.tree.map(lambda x: x.reshape(x.shape[0] // chunk, chunk, *x.shape[1:]),
                          (actions, stop))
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


@functools.partial(jax.jit, static_argnames=("spec", "config", "sweep_fn", "chunk", "mesh",
                                             "region"))
def _score(belief: Belief, log_odds: Array, actions: Any, valid: Array,
           sweep_args: tuple[Any, ...], q_weights: Array, origin: Array,
           stop: Array | None = None, modes: Array | None = None, *, spec: GridSpec,
           config: GainConfig, sweep_fn: Callable[..., Sweep], chunk: int, mesh: Mesh | None,
           region: tuple[int, int, int] | None) -> GainResult:
    """The compiled scorer. Everything that is data (belief, grid, actions, the sweep model's
    arguments, ``q_weights``, the region's origin) is an argument and everything that fixes the
    program (sizes aside) is static, so every scorer with equal statics shares one compiled
    program per set of shapes: a new episode, belief or robot of the same sizes does not
    retrace."""
    n_dev = 1 if mesh is None else int(mesh.devices.size)
    a = _leading_size(actions)
    a_pad = -(-a // (chunk * n_dev)) * chunk * n_dev
    padded = jax.tree.map(lambda x: _pad(jnp.asarray(x), a_pad), actions)
    stop = None if stop is None else _pad(jnp.asarray(stop, jnp.int32), a_pad)
    ctx = _context(belief, log_odds, q_weights, spec, config, region, origin, modes)
    fn = functools.partial(_map_actions, sweep_fn=sweep_fn, spec=spec, config=config,
                           chunk=chunk, region=region)
    if mesh is not None:  # actions split over the devices, the rest replicated
        fn = jax.shard_map(fn, mesh=mesh, in_specs=(P(), P(), P("a"), P("a")),
                           out_specs=P("a"), check_vma=False)
    out = jax.tree.map(lambda x: x[:a], fn(ctx, sweep_args, padded, stop))
    if config.max_start_contact is not None:  # not placed into the object at the start
        valid = valid & (out["p_stop"][:, 0] <= config.max_start_contact)
    score = jnp.where(valid, out["gain"] + config.mode_weight * out["mode_gain"]
                      - config.impact_weight * out["impact"], -jnp.inf)
    return GainResult(
        gain=out["gain"], mode_gain=out["mode_gain"], score=score, kl=out["kl"],
        p_stop=out["p_stop"],
        p_outcome=out["p_outcome"], survival=out["survival"],
        stop_time=out.get("stop_time"), impact=out["impact"],
        expected_stop=out["expected_stop"], truncated=out["truncated"], valid=valid,
        best=jnp.argmax(score).astype(jnp.int32),
    )


class _Scorer:
    """``scorer(belief, log_odds, actions, valid=None, *, stop=None, modes=None) ->
    GainResult`` (see
    :func:`make_scorer`). It validates its inputs, picks the fields' region and calls the shared
    compiled :func:`_score`. Its only state is the largest region so far: the region only grows,
    so a belief that shrinks between calls keeps the compiled shape."""

    def __init__(self, spec: GridSpec, config: GainConfig, sweep_fn: Callable[..., Sweep],
                 sweep_args: tuple[Any, ...], q_weights: Array, chunk: int,
                 mesh: Mesh | None) -> None:
        self.spec, self.config, self.sweep_fn = spec, config, sweep_fn
        self.sweep_args, self.q_weights, self.chunk, self.mesh = (sweep_args, q_weights, chunk,
                                                                  mesh)
        self.region: tuple[int, int, int] | None = None

    def __call__(self, belief: Belief, log_odds: Array, actions: Any,
                 valid: Array | None = None, *, stop: Array | None = None,
                 modes: Any = None) -> GainResult:
        spec, config = self.spec, self.config
        _check_belief(belief, spec)
        _check_log_odds(log_odds, spec)
        a = _leading_size(actions)
        if valid is None:
            valid = actions.valid if isinstance(actions, Actions) else jnp.ones((a,), bool)
        if jnp.shape(valid) != (a,):
            raise ValueError(f"valid must be [A] = [{a}], got {jnp.shape(valid)}")
        h = int(jnp.shape(belief.log_w)[0])
        if stop is not None and jnp.shape(stop) != (a, h):
            raise ValueError(f"stop must be [A, H] = [{a}, {h}], got {jnp.shape(stop)}")
        if modes is not None:
            modes = np.asarray(modes, np.float32)
            if modes.ndim != 2 or modes.shape[0] != h or not np.all(
                    (modes == 0) | (modes == 1)) or not np.all(modes.sum(axis=1) == 1):
                raise ValueError(f"modes must be [H, M] = [{h}, M], one 1 per row (the "
                                 f"hypotheses' modes one-hot, nbpe.belief.Modes.one_hot), got "
                                 f"shape {modes.shape}")
        region, origin = None, np.zeros(3, np.int32)
        if config.region == "belief" and not _is_traced(belief.cells):
            region, origin = _belief_region(belief.cells, spec, at_least=self.region)
            self.region = region
        return _score(belief, log_odds, actions, jnp.asarray(valid, bool), self.sweep_args,
                      self.q_weights, jnp.asarray(origin),
                      None if stop is None else jnp.asarray(stop, jnp.int32),
                      None if modes is None else jnp.asarray(modes), spec=spec,
                      config=config,
                      sweep_fn=self.sweep_fn, chunk=self.chunk, mesh=self.mesh, region=region)


def make_scorer(spec: GridSpec, config: GainConfig = _DEFAULT_CONFIG, *,
                sweep_fn: Callable[..., Sweep], sweep_args: Sequence[Any], q_weights: Any,
                devices: Sequence[jax.Device] | None = None, mesh: Mesh | None = None,
                ) -> Callable[..., GainResult]:
    """Build the action scorer (optax-style factory).

    Args:
      spec: the grid of the belief's cells and of ``log_odds``.
      config: static model and scorer configuration.
      sweep_fn: the robot's sweep model, called as ``sweep_fn(*sweep_args, action_one)`` with
        ONE action (the leaves of ``actions`` without the leading ``A`` axis) and returning its
        :class:`nbpe.types.Sweep`; traced under ``vmap``/``lax.map``. It must be hashable and is
        part of the compiled program's key (e.g. ``nbpe.robot.SweepModel(margin=0.004)``, a
        frozen dataclass, or a module-level function), so equal models share one program.
      sweep_args: the model's data, e.g. ``(geom, params)`` (PyTrees of arrays): arguments of
        the compiled program, never baked into it.
      q_weights: ``[NJ]`` diagonal of eq. 10's ``M`` (``1 / sigma_q^2``, rad^-2), >= 0; also an
        argument of the program.
      devices: devices to shard the action axis over (e.g. ``jax.local_devices()``); or
      mesh: a 1-D ``jax.sharding.Mesh`` with axis ``"a"`` to shard it over.

    Returns:
      ``scorer(belief, log_odds, actions, valid=None, *, stop=None, modes=None) ->
      GainResult`` where
      ``belief`` is an
      :class:`nbpe.belief.Belief` (``H`` hypotheses of ``P`` points), ``log_odds [G]`` the
      measured grid, ``actions`` any PyTree with leading axis ``A`` (if it is an
      :class:`nbpe.types.Actions`, its ``valid`` is the default mask; ``calibrated`` reads
      its ``primitive``, or a dict's ``"primitive"`` entry) and ``valid [A]`` bool;
      ``stop [A, H]`` int32, each hypothesis' predicted stop from another stop model (e.g.
      ``nbpe.sdf.first_touch``; every stop a rigid contact, the table's still applied) to
      score with instead of the fields' (eqs. 10-13); the free space still comes from them.
      ``modes [H, M]`` float, each hypothesis' mode one-hot (``nbpe.belief.Modes.one_hot``):
      ``GainResult.mode_gain`` is then each action's expected information about the mode,
      added to the score with ``GainConfig.mode_weight`` (zero without ``modes``).
      The compiled program is shared by every scorer with equal ``(spec, config, sweep_fn,
      devices)`` and the same shapes (and fields' region size), across scorers and episodes.
    """
    if not isinstance(spec, GridSpec):
        raise ValueError(f"spec must be a GridSpec, got {type(spec).__name__}")
    if not isinstance(config, GainConfig):
        raise ValueError(f"config must be a GainConfig, got {type(config).__name__}")
    if not callable(sweep_fn):
        raise ValueError("sweep_fn must be callable: (*sweep_args, action_one) -> Sweep")
    try:
        hash(sweep_fn)
    except TypeError as err:
        raise ValueError(f"sweep_fn must be hashable (it keys the compiled program), got "
                         f"{type(sweep_fn).__name__}") from err
    if isinstance(sweep_args, str) or not isinstance(sweep_args, Sequence):
        raise ValueError(f"sweep_args must be a tuple of the sweep model's arguments, got "
                         f"{type(sweep_args).__name__}")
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
    platform = (jax.default_backend() if mesh is None else mesh.devices.flat[0].platform)
    chunk = config.chunk_size or (1 if platform == "cpu" else 32)
    return _Scorer(spec, config, sweep_fn, tuple(sweep_args), jnp.asarray(qw), chunk, mesh)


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
