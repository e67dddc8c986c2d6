"""Occupancy grid: depth-ray integration against OctoMap and brute force, eq. 9 sweeps."""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pyoctomap
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nbpe.occupancy import (
    GridSpec,
    IntegrationStats,
    SensorModel,
    integrate_cloud,
    integrate_cloud_unchecked,
    integrate_swept,
    integrate_view,
    logit,
    occupancy_probability,
    prior_log_odds,
    swept_log_odds,
)
from nbpe.types import DepthView

# One grid for the OctoMap comparisons: 1 cm cells, lower corner on a multiple of the
# resolution so that our cells coincide with OctoMap's voxels [k res, (k + 1) res).
RES = 0.01
SPEC = GridSpec(lower=(-0.20, -0.20, -0.03), cell=RES, shape=(40, 40, 24))
SENSOR = SensorModel()


def _scene_cloud(origin, *, width=48, height=36, f=40.0, seed=0, nan_frac=0.0):
    """Points where pinhole rays from ``origin`` (looking at the grid centre) first hit a
    sphere (r = 6 cm at (0, 0, 0.06)) or the table z = 0, with a little noise.

    Rays that hit neither get NaN (a missing return). Returns ``[width * height, 3]``.
    """
    rng = np.random.default_rng(seed)
    origin = np.asarray(origin, np.float64)
    target = np.array([0.0, 0.0, 0.04])
    fwd = target - origin
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    u, v = np.meshgrid(np.arange(width) - width / 2 + 0.5, np.arange(height) - height / 2 + 0.5)
    d = fwd + (u.reshape(-1, 1) * right - v.reshape(-1, 1) * up) / f
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c, r = np.array([0.0, 0.0, 0.06]), 0.06
    oc = origin - c
    b = d @ oc
    disc = b**2 - (oc @ oc - r**2)
    t_sphere = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
    t_plane = np.where(d[:, 2] < 0, -origin[2] / np.where(d[:, 2] < 0, d[:, 2], -1), np.inf)
    t = np.minimum(np.where(t_sphere > 0, t_sphere, np.inf), t_plane)
    t = t + rng.normal(0.0, 0.002, t.shape)
    pts = origin + t[:, None] * d
    pts[~np.isfinite(t)] = np.nan
    if nan_frac:
        pts[rng.random(len(pts)) < nan_frac] = np.nan
    return pts


def _octree(sensor: SensorModel) -> pyoctomap.OcTree:
    tree = pyoctomap.OcTree(RES)
    tree.setProbHit(sensor.p_hit)
    tree.setProbMiss(sensor.p_miss)
    tree.setClampingThresMin(sensor.clamp_min)
    tree.setClampingThresMax(sensor.clamp_max)
    return tree


def _octree_to_grid(tree: pyoctomap.OcTree, spec: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """OctoMap's leaves rasterised onto ``spec``: (known [G] bool, log-odds [G])."""
    leaves = [(*leaf.getCoordinate(), leaf.getSize(), leaf.current_node.getLogOdds())
              for leaf in tree.begin_leafs()]
    data = np.asarray(leaves, np.float64).reshape(-1, 5)
    centres, sizes, values = data[:, :3], data[:, 3], data[:, 4]
    # Pruned leaves cover k^3 finest voxels: expand them into their voxel centres.
    k = np.rint(sizes / RES).astype(int)
    parts, part_values = [centres[k == 1]], [values[k == 1]]
    for i in np.flatnonzero(k > 1):
        offs = (np.arange(k[i]) - (k[i] - 1) / 2) * RES
        grid = np.stack(np.meshgrid(offs, offs, offs, indexing="ij"), -1).reshape(-1, 3)
        parts.append(centres[i] + grid)
        part_values.append(np.full(len(grid), values[i]))
    centres, values = np.concatenate(parts), np.concatenate(part_values)
    ijk = np.floor((centres - np.asarray(spec.lower)) / RES).astype(int)
    ok = np.all((ijk >= 0) & (ijk < np.asarray(spec.shape)), axis=1)
    flat = np.ravel_multi_index(ijk[ok].T, spec.shape)
    known = np.zeros(spec.num_cells, bool)
    value = np.zeros(spec.num_cells, np.float64)
    known[flat] = True
    value[flat] = values[ok]
    return known, value


def _labels(known: np.ndarray, value: np.ndarray) -> np.ndarray:
    """+1 occupied, -1 free, 0 unknown (OctoMap's occupancy threshold is log-odds 0)."""
    return np.where(known, np.where(value >= 0, 1, -1), 0)


def _insert_both(clouds, sensor=SENSOR, max_range=None):
    """Integrate ``[(origin, points), ...]`` into our grid and an OctoMap tree."""
    tree = _octree(sensor)
    grid = jnp.zeros(SPEC.num_cells, jnp.float32)  # psi = 0.5 as in OctoMap
    for origin, pts in clouds:
        grid, _ = integrate_cloud(grid, SPEC, origin, pts, None, sensor, max_range=max_range)
        keep = np.all(np.isfinite(pts), axis=1)
        tree.insertPointCloud(pts[keep].astype(np.float64), np.asarray(origin, np.float64),
                              max_range=-1.0 if max_range is None else max_range)
    known, value = _octree_to_grid(tree, SPEC)
    return np.asarray(grid), known, value


# -- agreement with OctoMap ------------------------------------------------------------------

# Float32 here vs float/double in OctoMap can move a ray across a cell corner it grazes, so a
# handful of cells may differ; the bar is 99 % of the cells either touched.
AGREE = 0.99


@pytest.mark.parametrize("origin", [(0.05, -0.55, 0.40),    # camera outside the grid
                                    (0.01, -0.15, 0.15)])   # origin inside the grid
def test_labels_match_octomap(origin):
    pts = _scene_cloud(origin, seed=1)
    ours, known, value = _insert_both([(np.asarray(origin), pts)])
    mine = np.where(ours > 0, 1, np.where(ours < 0, -1, 0))  # untouched cells stay exactly 0
    theirs = _labels(known, value)
    touched = (mine != 0) | (theirs != 0)
    assert touched.sum() > 1000  # the scene really exercises the grid
    assert np.mean(mine[touched] == theirs[touched]) >= AGREE
    assert np.sum(mine == 1) > 50 and np.sum(mine == -1) > 500


def test_log_odds_match_octomap_with_clamping():
    # Three views, each integrated four times: many cells reach the clamping bounds, where
    # OctoMap's "already at the threshold" rule decides the value.
    origins = [(0.05, -0.55, 0.40), (-0.45, 0.10, 0.35), (0.30, 0.35, 0.45)]
    clouds = [(np.asarray(o), _scene_cloud(o, seed=i)) for i, o in enumerate(origins)] * 4
    ours, known, value = _insert_both(clouds)
    touched = known | (ours != 0)
    close = np.abs(ours - np.where(known, value, 0.0)) < 1e-4  # float32 sums of <= 12 terms
    assert np.mean(close[touched]) >= AGREE
    lo, hi = float(logit(SENSOR.clamp_min)), float(logit(SENSOR.clamp_max))
    assert np.isclose(ours, lo, atol=1e-5).sum() > 100  # clamping really happened
    assert np.isclose(ours, hi, atol=1e-5).sum() > 10
    assert ours.min() >= lo - 1e-6 and ours.max() <= hi + 1e-6


def test_max_range_matches_octomap():
    origin = np.array([0.05, -0.55, 0.40])
    pts = _scene_cloud(origin, seed=2)
    dist = np.linalg.norm(pts - origin, axis=1)
    max_range = float(np.nanmedian(dist))  # about half the rays are cut
    ours, known, value = _insert_both([(origin, pts)], max_range=max_range)
    mine = np.where(ours > 0, 1, np.where(ours < 0, -1, 0))
    theirs = _labels(known, value)
    touched = (mine != 0) | (theirs != 0)
    assert np.mean(mine[touched] == theirs[touched]) >= AGREE
    _, stats = integrate_cloud(jnp.zeros(SPEC.num_cells), SPEC, origin, pts, None,
                               max_range=max_range)
    assert int(stats.n_truncated) == int(np.sum(dist > max_range))


# -- the DDA walk against brute force --------------------------------------------------------

TINY = GridSpec(lower=(0.0, 0.0, 0.0), cell=0.1, shape=(7, 5, 4))


def _sampled_cells(origin, end, spec, n=20000):
    """Brute force: cells hit by ``n`` samples along [origin, end) with their sample counts,
    the end point's cell removed (it is occupied, not passed)."""
    lower, cell = np.asarray(spec.lower), spec.cell
    t = (np.arange(n) / n)[:, None]
    ijk = np.floor((origin + t * (end - origin) - lower) / cell).astype(int)
    ijk = ijk[np.all((ijk >= 0) & (ijk < np.asarray(spec.shape)), axis=1)]
    cells, counts = np.unique(ijk, axis=0, return_counts=True)
    out = {tuple(int(v) for v in c): int(m) for c, m in zip(cells, counts, strict=True)}
    out.pop(tuple(int(v) for v in np.floor((end - lower) / cell)), None)
    return out


def test_dda_matches_dense_sampling():
    rng = np.random.default_rng(3)
    extent = np.asarray(TINY.upper)
    n_rays, n_tied = 60, 0
    grid0 = jnp.zeros(TINY.num_cells, jnp.float32)
    for k in range(n_rays):  # one ray per call: its free cells are its walk
        # Origins outside (k even) and inside (k odd); ends inside or beyond the grid.
        if k % 2 == 0:
            origin = extent / 2 + rng.normal(size=3) * 1.5
        else:
            origin = rng.uniform(0, 1, 3) * extent
        end = rng.uniform(-0.3, 1.3, 3) * extent
        origin, end = origin.astype(np.float32), end.astype(np.float32)
        grid, _ = integrate_cloud(grid0, TINY, origin, end[None], None)
        walked = {tuple(int(v) for v in TINY.unravel(i)) for i in np.flatnonzero(grid < 0)}
        ref = _sampled_cells(origin.astype(np.float64), end.astype(np.float64), TINY)
        strong = {c for c, m in ref.items() if m > 3}
        # Cells a ray only grazes (a corner tie: a few samples or none) may go either way.
        for c in walked ^ set(strong):
            assert ref.get(c, 0) <= 3, (k, c, origin, end)
            n_tied += 1
    assert n_tied <= 3  # ties are rare for rays in general position


def test_axis_aligned_ray_walks_the_row():
    origin = np.array([-0.5, 0.25, 0.15], np.float32)  # outside, on cell centres in y and z
    end = np.array([0.55, 0.25, 0.15], np.float32)  # in cell x = 5
    grid, stats = integrate_cloud(jnp.zeros(TINY.num_cells), TINY, origin, end[None], None)
    expect = np.zeros(TINY.shape)
    expect[0:5, 2, 1] = float(logit(SENSOR.p_miss))
    expect[5, 2, 1] = float(logit(SENSOR.p_hit))
    np.testing.assert_allclose(np.asarray(grid).reshape(TINY.shape), expect, atol=1e-7)
    assert int(stats.n_free_cells) == 5 and int(stats.n_occupied_cells) == 1


def test_end_outside_still_frees_cells_inside():
    origin = np.array([-0.5, 0.25, 0.15], np.float32)
    end = np.array([1.5, 0.25, 0.15], np.float32)  # beyond the far face
    grid, stats = integrate_cloud(jnp.zeros(TINY.num_cells), TINY, origin, end[None], None)
    g = np.asarray(grid).reshape(TINY.shape)
    assert np.all(g[:, 2, 1] < 0) and np.sum(g != 0) == TINY.shape[0]
    assert int(stats.n_outside) == 1 and int(stats.n_occupied_cells) == 0


# -- per-cloud semantics and bookkeeping -----------------------------------------------------


def test_each_cell_updated_once_per_cloud():
    origin = np.array([0.05, -0.55, 0.40])
    pts = _scene_cloud(origin, seed=4)
    half = len(pts) // 2
    # Same N in both calls (one compilation): the first half alone vs. the first half twice.
    first = np.arange(len(pts)) < half
    once, _ = integrate_cloud(jnp.zeros(SPEC.num_cells), SPEC, origin, pts, first)
    twice, _ = integrate_cloud(jnp.zeros(SPEC.num_cells), SPEC, origin,
                               np.concatenate([pts[:half], pts[:half][::-1]]), None)
    np.testing.assert_array_equal(np.asarray(once), np.asarray(twice))
    # A cell passed by many rays still holds a single update, not a sum.
    vals = np.unique(np.asarray(once))
    np.testing.assert_allclose(vals, [float(logit(SENSOR.p_miss)), 0.0,
                                      float(logit(SENSOR.p_hit))], atol=1e-7)


def test_nonfinite_and_invalid_points_are_dropped_and_counted():
    origin = np.array([0.05, -0.55, 0.40])
    pts = _scene_cloud(origin, seed=5)  # misses are already NaN rows
    bad = pts.copy()
    bad[::7] = np.nan
    bad[3::11, 1] = np.inf
    bad[5::13, 2] = -np.inf
    nonfinite = ~np.all(np.isfinite(bad), axis=1)
    valid = np.ones(len(bad), bool)
    valid[1::17] = False
    valid[nonfinite] = valid[nonfinite] & (np.arange(len(bad))[nonfinite] % 2 == 0)
    dropped = nonfinite | ~valid
    # Reference: the kept points only, padded to the same N by repeating one kept point
    # (a repeated point changes nothing, see above), so no second compilation is needed.
    kept = pts[~dropped]
    clean = np.concatenate([kept, np.repeat(kept[:1], len(pts) - len(kept), axis=0)])
    ref, _ = integrate_cloud(jnp.zeros(SPEC.num_cells), SPEC, origin, clean, None)
    got, stats = integrate_cloud(jnp.zeros(SPEC.num_cells), SPEC, origin, bad, valid)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    s = stats.as_dict()
    assert s["n_points"] == len(bad)
    assert s["n_invalid"] == int(np.sum(~valid))
    assert s["n_nonfinite"] == int(np.sum(nonfinite & valid)) > 0
    assert s["n_rays"] == int(np.sum(~dropped)) == len(kept)
    assert not np.any(np.isnan(np.asarray(got)))


def test_points_outside_are_counted():
    origin = np.array([0.05, -0.55, 0.40])
    pts = _scene_cloud(origin, seed=6)
    _, stats = integrate_cloud(jnp.zeros(SPEC.num_cells), SPEC, origin, pts, None)
    finite = np.all(np.isfinite(pts), axis=1)
    ijk = np.floor((pts[finite] - np.asarray(SPEC.lower)) / SPEC.cell)
    outside = ~np.all((ijk >= 0) & (ijk < np.asarray(SPEC.shape)), axis=1)
    assert 0 < int(stats.n_outside) == int(outside.sum()) < int(finite.sum())


def test_unobserved_cells_keep_the_prior():
    sensor = SensorModel(psi=0.3)
    prior = prior_log_odds(SPEC, sensor)
    origin = np.array([0.05, -0.55, 0.40])
    grid, stats = integrate_cloud(prior, SPEC, origin, _scene_cloud(origin, seed=7), None,
                                  sensor)
    changed = np.asarray(grid) != np.asarray(prior)
    assert changed.sum() == int(stats.n_free_cells) + int(stats.n_occupied_cells)
    np.testing.assert_allclose(occupancy_probability(grid)[~changed], 0.3, rtol=1e-6)


def test_integrate_view_equals_integrate_cloud():
    origin = np.array([0.05, -0.55, 0.40])
    pts = _scene_cloud(origin, seed=8)
    valid = np.all(np.isfinite(pts), axis=1)
    view = DepthView(origin=jnp.asarray(origin, jnp.float32),
                     points=jnp.asarray(np.where(valid[:, None], pts, 0.0), jnp.float32),
                     normals=jnp.zeros(pts.shape, jnp.float32), valid=jnp.asarray(valid))
    a, sa = integrate_view(jnp.zeros(SPEC.num_cells), SPEC, view)
    b, sb = integrate_cloud(jnp.zeros(SPEC.num_cells), SPEC, origin, pts, None)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(sa.n_invalid) == int(np.sum(~valid)) and int(sb.n_nonfinite) == int(
        np.sum(~valid))


@pytest.mark.parametrize("kwargs, match", [
    (dict(points=np.zeros((0, 3))), "empty"),
    (dict(points=np.full((1, 3), np.nan)), "no valid finite"),  # N = 1 as the DDA tests
    (dict(points=np.ones((1, 3)), valid=np.zeros(1, bool)), "no valid finite"),
    (dict(points=np.ones((4, 2))), "points"),
    (dict(points=np.ones((4, 3)), valid=np.ones(3, bool)), "valid"),
    (dict(points=np.ones((4, 3)), valid=np.ones(4, int)), "valid"),
    (dict(points=np.ones((4, 3)), origin=np.array([np.nan, 0, 0])), "origin"),
    (dict(points=np.ones((4, 3)), origin=np.zeros(2)), "origin"),
    (dict(points=np.ones((4, 3)), log_odds=np.zeros(5)), "log_odds"),
    (dict(points=np.ones((4, 3)), max_range=-1.0), "max_range"),
    (dict(points=np.ones((4, 3)), spec=(1, 2, 3)), "spec"),
])
def test_bad_input_raises(kwargs, match):
    args = dict(log_odds=np.zeros(TINY.num_cells), spec=TINY, origin=np.array([-1.0, 0, 0]),
                valid=None)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        integrate_cloud(args.pop("log_odds"), args.pop("spec"), args.pop("origin"),
                        args.pop("points"), args.pop("valid"), **args)


def test_same_size_clouds_compile_once(caplog):
    n = 37  # a size no other test uses, so the first call here must compile
    rng = np.random.default_rng(9)
    grid = jnp.zeros(TINY.num_cells, jnp.float32)
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        for _ in range(10):
            pts = rng.uniform(0.0, 0.4, (n, 3))
            grid, _ = integrate_cloud(grid, TINY, np.array([-0.3, 0.2, 0.2]), pts, None)
    compiles = [r for r in caplog.records
                if "Compiling" in r.getMessage() and "integrate_cloud_unchecked" in r.getMessage()]
    assert len(compiles) == 1


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.1, 3.0))
def test_properties_random_clouds(seed, scale):
    # Arbitrary clouds (inside, outside, through the grid) keep the grid finite, within the
    # clamp range, and the counts consistent.
    rng = np.random.default_rng(seed)
    pts = rng.normal(0.2, scale * 0.3, (16, 3))
    pts[rng.random(16) < 0.2] = np.nan
    pts[0] = 0.2  # at least one finite point
    origin = rng.normal(0.2, scale * 0.5, 3)
    grid, stats = integrate_cloud_unchecked(jnp.zeros(TINY.num_cells), TINY,
                                            jnp.asarray(origin, jnp.float32),
                                            jnp.asarray(pts, jnp.float32), jnp.ones(16, bool))
    g = np.asarray(grid)
    assert g.shape == (TINY.num_cells,) and np.all(np.isfinite(g))
    assert g.min() >= float(logit(SENSOR.clamp_min)) - 1e-6
    assert g.max() <= float(logit(SENSOR.clamp_max)) + 1e-6
    s = stats.as_dict()
    assert s["n_rays"] + s["n_nonfinite"] + s["n_invalid"] == 16
    assert s["n_free_cells"] == int(np.sum(g < 0)) and s["n_occupied_cells"] == int(np.sum(g > 0))
    assert isinstance(stats, IntegrationStats)


# -- robot measurement, eq. 9 ----------------------------------------------------------------


def _swept_reference(x, cells, sensor):
    """Brute force eq. 9: each distinct listed cell in [0, G) measured once."""
    out = x.astype(np.float64).copy()
    lb, hi = float(logit(sensor.beta)), float(logit(sensor.clamp_max))
    for c in sorted({int(c) for c in cells if c >= 0}):
        out[c] = max(min(x[c] + lb, hi), min(lb, x[c]))
    return out


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_integrate_swept_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    g = 50
    x = rng.uniform(-4.0, 4.0, g).astype(np.float32)
    cells = rng.integers(-1, g, 30).astype(np.int32)  # repeats and -1 included
    got = np.asarray(integrate_swept(jnp.asarray(x), jnp.asarray(cells), SENSOR))
    np.testing.assert_allclose(got, _swept_reference(x, cells, SENSOR), atol=1e-6)
    assert np.all(got <= x + 1e-6)  # "the robot was here" never makes a cell more occupied


def test_swept_unknown_cell_ends_at_beta():
    x = prior_log_odds(GridSpec((0, 0, 0), 0.1, (2, 2, 2)))  # psi = 0.5
    cells = jnp.array([0, 0, 3, -1], jnp.int32)
    p = np.asarray(occupancy_probability(integrate_swept(x, cells, SENSOR)))
    np.testing.assert_allclose(p[[0, 3]], SENSOR.beta, rtol=1e-5)
    np.testing.assert_allclose(np.delete(p, [0, 3]), 0.5)
    # A second sweep keeps it at beta (clamped below), not lower.
    again = np.asarray(swept_log_odds(logit(SENSOR.beta), SENSOR))
    np.testing.assert_allclose(again, float(logit(SENSOR.beta)), rtol=1e-6)


@pytest.mark.parametrize("beta", [SENSOR.beta, 0.01, 0.3])
def test_swept_transform_is_eq9_bayes_update(beta):
    """Eq. 9 written out from the paper, in probabilities with numpy: a cell the robot
    occupied is measured with the inverse sensor model ``p(m_j = 1 | z = x^R) = beta``,
    ``p(m_j = 0 | z = x^R) = 1 - beta``. The binary Bayes filter of an independent cell with
    prior ``psi = 1/2`` multiplies its odds by ``beta / (1 - beta)``:
    ``p' = p beta / (p beta + (1 - p)(1 - beta))``. On top of the paper the grid clamps at
    ``clamp_max`` above and never lets a swept cell fall below ``min(p, beta)`` (a cell at
    ``beta`` stays there after more sweeps; one already below keeps its value)."""
    sensor = SensorModel(beta=beta)
    assert sensor.psi == 0.5
    p = np.concatenate([np.linspace(0.001, 0.999, 199), [0.5, beta, beta / 2, 0.97]])
    lo = np.log(p / (1 - p)).astype(np.float32)  # the grid stores log-odds
    got = 1.0 / (1.0 + np.exp(-np.asarray(swept_log_odds(jnp.asarray(lo), sensor),
                                          np.float64)))
    bayes = p * beta / (p * beta + (1 - p) * (1 - beta))
    want = np.maximum(np.minimum(bayes, sensor.clamp_max), np.minimum(p, beta))
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-6)
    # The paper's two cases for an unknown cell (p = psi = 1/2): occupied with beta, free with
    # 1 - beta.
    unknown = got[199]
    np.testing.assert_allclose([unknown, 1 - unknown], [beta, 1 - beta], rtol=1e-5)
    # The Bayes update is what happens in the interior, where no clamp applies.
    interior = (bayes > beta) & (bayes < sensor.clamp_max)
    assert interior.sum() > 50  # every p > 1/2 of the sweep above
    np.testing.assert_allclose(got[interior], bayes[interior], rtol=2e-5)
