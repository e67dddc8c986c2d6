"""Robot occupancy on the grid: the rasterisation stencil, the belief's region, masked
scatters and the first-occupancy fields of one action.

Shapes: ``T`` timesteps, ``S`` robot spheres, ``L`` compliant links, ``G`` grid cells,
``NF = 1 + L`` fields, ``H`` hypotheses, ``P`` model points; lengths in m.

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
cells ``J(x_i)`` followed by a min over its points (eqs. 6-7 in the point-to-cell
direction): one row gather per model point per action replaces a check against
every sphere at every timestep (``occupancy="direct"`` does that check, as a baseline).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from nbpe.gain.checks import _sweep_sizes
from nbpe.gain.config import _DTYPES, GainConfig
from nbpe.occupancy import GridSpec
from nbpe.types import Sweep

Array = jax.Array

class _Stencil(NamedTuple):
    """Static geometry of the rasterisation (see :func:`_stencil`)."""

    shape: tuple[int, int, int]  # cells of the region the fields cover (the grid or a sub-box)
    n: int  # largest |cell offset| per axis from a sphere centre's cell to a cell it covers
    width: int  # z-window length 2 n + 1
    pad: int  # z padding on each side of the field, 2 n
    nzp: int  # padded z extent nz + 4 n
    cols: np.ndarray  # [C, 2] int32 (dx, dy) column offsets that can hold covered cells
    rows: int  # field rows (nx + 1) * ny * nzp: the grid, padded, plus a dump / never plane


@functools.lru_cache(maxsize=64)
def _stencil(spec: GridSpec, max_radius: float,
            region: tuple[int, int, int] | None = None) -> _Stencil:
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
    return _Stencil(shape=shape, n=n, width=2 * n + 1, pad=2 * n, nzp=nzp, cols=cols,
                   rows=(nx + 1) * ny * nzp)


def _never_row(lay: _Stencil) -> int:
    nx, ny, _ = lay.shape
    return (nx * ny + ny - 1) * lay.nzp + lay.nzp - 1


def _cell_rows(spec: GridSpec, lay: _Stencil, cells: Array, origin: Array) -> Array:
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
    :func:`_stencil` (``R`` rows, field 0 rigid, ``1 + l`` compliant link ``l``; ``T`` = never),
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
    big = _stencil(spec, config.max_radius, region)
    nx, ny, _ = big.shape
    origin = jnp.zeros(3, jnp.int32) if origin is None else jnp.asarray(origin, jnp.int32)
    dtype = _DTYPES[config.field_dtype]
    sph = _spheres(sweep, n_links, config)
    field = jnp.full((nx + 1, ny, big.nzp, nf), t_n, dtype)
    for start, stop, r in _class_bounds(config, sph.radius.shape[0]):
        part = _Spheres(centers=sph.centers[:, start:stop], radius=sph.radius[start:stop],
                        slot=sph.slot[start:stop], active=sph.active[start:stop],
                        truncated=sph.truncated)
        field = _scatter_class(field, part, _stencil(spec, r), big, spec, origin, t_n,
                               elementwise)
    return field.reshape(big.rows, nf)


def _scatter_class(field: Array, sph: _Spheres, lay: _Stencil, big: _Stencil, spec: GridSpec,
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


def _direct_point_times(cells: Array, sweep: Sweep, spec: GridSpec,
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
    valid = (cells >= 0) & (cells < g)
    ijk = spec.unravel(jnp.where(valid, cells, 0))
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

    init = jnp.full((*cells.shape, nf), t_n, dtype)
    xs = (jnp.swapaxes(centers, 0, 1), finite.T, sph.radius, sph.slot, sph.active)
    return lax.scan(per_sphere, init, xs)[0]


def _surface_free_times(cells: Array, world: Array, sweep: Sweep, spec: GridSpec,
                        config: GainConfig) -> Array:
    """``[H, K]`` first timestep at which the sweep's free-space spheres reach the *surface* a
    hypothesis has in each of its cells ``cells [H, K]`` (``T`` = never; ``-1`` cells get ``T``).

    The fields test cell centres: a sphere frees cell ``j`` when ``j``'s centre lies within it,
    although the surface in ``j`` may lie up to half a cell diagonal from that centre, outside
    every sphere. Here a cell of hypothesis ``i`` counts as swept at the first timestep at
    which one of ``i``'s own model points in that cell, ``world [H, P, 3]`` (the points of
    :func:`nbpe.belief.make_belief` before deduplication), lies within a sphere (``|x - c| <=
    r``, the same radii, fields and ``GainConfig.free_space_from`` as the fields). A path
    that passes a few mm from a hypothesis' surface then never frees that hypothesis' cells,
    whatever the cell centres. Cost ``O(H P (K + T S))``: for the one executed action of an
    update, not for the scorer's candidates."""
    t_n, _, n_links, _ = _sweep_sizes(sweep)
    sph = _spheres(sweep, n_links, config)
    finite = jnp.all(jnp.isfinite(sph.centers), axis=-1)  # [T, S]
    counts = sph.active if config.free_space_from == "all" else sph.active & (sph.slot == 0)
    x = jnp.asarray(world, jnp.float32)

    def per_sphere(first: Array, xs: tuple[Array, ...]) -> tuple[Array, None]:
        c, ok, r, use = xs  # [T, 3], [T], [], []
        d2 = jnp.sum((x[:, :, None, :] - c) ** 2, axis=-1)  # [H, P, T]
        inside = (d2 <= r * r) & ok & use
        t = jnp.where(jnp.any(inside, axis=-1), jnp.argmax(inside, axis=-1), t_n)
        return jnp.minimum(first, t.astype(jnp.int32)), None

    init = jnp.full(x.shape[:2], t_n, jnp.int32)
    xs = (jnp.swapaxes(sph.centers, 0, 1), finite.T, sph.radius, counts)
    first = lax.scan(per_sphere, init, xs)[0]  # [H, P] per point
    own = spec.flat_index(x)  # [H, P] each point's cell
    same = (cells[:, :, None] == own[:, None, :]) & (cells >= 0)[:, :, None]  # [H, K, P]
    return jnp.min(jnp.where(same, first[:, None, :], t_n), axis=2)


def _first_any(fields: Array, spec: GridSpec, config: GainConfig) -> Array:
    """``[G]`` first timestep any sphere occupies each cell (``T`` = never), from the fields."""
    nx, ny, nz = spec.shape
    lay = _stencil(spec, config.max_radius)
    f = fields.reshape(nx + 1, ny, lay.nzp, -1)[:nx, :, lay.pad:lay.pad + nz]
    return jnp.min(f, axis=-1).reshape(-1).astype(jnp.int32)


def _first_free(fields: Array, spec: GridSpec, config: GainConfig) -> Array:
    """``[G]`` first timestep each cell is measured free (``GainConfig.free_space_from``)."""
    if config.free_space_from == "all":
        return _first_any(fields, spec, config)
    nx, ny, nz = spec.shape
    lay = _stencil(spec, config.max_radius)
    f = fields.reshape(nx + 1, ny, lay.nzp, -1)[:nx, :, lay.pad:lay.pad + nz, 0]
    return f.reshape(-1).astype(jnp.int32)


def _truncated(sweep: Sweep, config: GainConfig) -> Array:
    return _spheres(sweep, _sweep_sizes(sweep)[2], config).truncated
