"""nbpe.belief against brute-force numpy loops (eqs. 3-7) on tiny sizes, plus properties."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.special import expit, logsumexp

from nbpe import belief as bm
from nbpe.occupancy import GridSpec, SensorModel, logit, prior_log_odds
from nbpe.types import SurfaceModel

# Float32 kernels vs float64 references: sums of <= 20 log-ratios of O(1) each.
TOL = dict(rtol=1e-5, atol=1e-5)

SPEC = GridSpec(lower=(-0.3, -0.3, -0.3), cell=0.1, shape=(6, 6, 6))
SENSOR = SensorModel()
H, P = 5, 20


def _inputs(seed: int, h: int = H, p: int = P):
    rng = np.random.default_rng(seed)
    rot = Rotation.random(h, random_state=rng)
    quat = np.roll(rot.as_quat(), 1, axis=1)             # scipy xyzw -> wxyz
    pos = rng.uniform(-0.08, 0.08, (h, 3))
    poses = np.concatenate([pos, quat], axis=1).astype(np.float32)
    pts = rng.uniform(-0.25, 0.25, (p, 3)).astype(np.float32)
    pts[:3] *= 2.0                                       # a few points land outside the grid
    nrm = rng.normal(size=(p, 3))
    nrm = (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)
    log_w = rng.normal(size=h).astype(np.float32)
    return poses, log_w, SurfaceModel(points=jnp.asarray(pts), normals=jnp.asarray(nrm))


def _ref_footprint(poses, surface):
    """Per hypothesis: {cell: world normal of its first point}, via scipy rotations."""
    pts, nrm = np.asarray(surface.points, np.float64), np.asarray(surface.normals, np.float64)
    lower, cell, shape = np.array(SPEC.lower), SPEC.cell, SPEC.shape
    out = []
    for pose in np.asarray(poses, np.float64):
        r = Rotation.from_quat(np.roll(pose[3:], -1))
        cells = {}
        for a, n in zip(pts, nrm, strict=True):
            ijk = np.floor((r.apply(a) + pose[:3] - lower) / cell).astype(int)
            if np.all(ijk >= 0) and np.all(ijk < shape):
                flat = (ijk[0] * shape[1] + ijk[1]) * shape[2] + ijk[2]
                cells.setdefault(int(flat), r.apply(n))
        out.append(cells)
    return out


def _random_grid(seed: int):
    rng = np.random.default_rng(seed)
    lo = rng.uniform(logit(0.12), logit(0.97), SPEC.num_cells).astype(np.float32)
    unknown = rng.random(SPEC.num_cells) < 0.3
    lo[unknown] = float(logit(SENSOR.psi))
    return lo


def _ref_ratio(log_odds, cells="free"):
    """Per-cell log p_j / psi in float64; 'free' keeps only the negative (free-space) part."""
    r = np.log(expit(log_odds.astype(np.float64)) / SENSOR.psi)
    r[log_odds == float(logit(SENSOR.psi))] = 0.0
    return np.minimum(r, 0.0) if cells == "free" else r


def _ref_reweight(log_w, footprint, log_odds, cells="free", ratio=None):
    ratio = _ref_ratio(log_odds, cells) if ratio is None else ratio
    ll = np.array([sum(ratio[j] for j in cells_i) for cells_i in footprint])
    lw = log_w.astype(np.float64) + ll
    return lw - logsumexp(lw)


@pytest.mark.parametrize("seed", [0, 1])
def test_make_belief_matches_brute_force(seed):
    poses, log_w, surface = _inputs(seed)
    b = bm.make_belief(poses, log_w, surface, SPEC)
    assert b.cells.shape == (H, P) and b.cells.dtype == jnp.int32
    assert b.normals.shape == (H, P, 3)
    np.testing.assert_allclose(np.asarray(b.log_w), log_w - logsumexp(log_w), **TOL)
    for i, cells in enumerate(_ref_footprint(poses, surface)):
        row = np.asarray(b.cells[i])
        listed = row[row >= 0]
        assert sorted(listed.tolist()) == sorted(cells)          # each cell exactly once
        for j, n in cells.items():
            np.testing.assert_allclose(np.asarray(b.normals[i])[row == j][0], n, atol=1e-5)
        assert np.all(np.asarray(b.normals[i])[row < 0] == 0.0)


@pytest.mark.parametrize("seed,cells", [(0, "free"), (3, "free"), (0, "all"), (3, "all")])
def test_reweight_matches_brute_force_eager_and_jit(seed, cells):
    poses, log_w, surface = _inputs(seed)
    log_odds = _random_grid(seed)
    ev = bm.OccupancyEvidence(cells=cells)
    b = bm.make_belief(poses, log_w, surface, SPEC)
    expect = _ref_reweight(log_w, _ref_footprint(poses, surface), log_odds, cells)
    got = bm.reweight_by_occupancy(b, log_odds, SENSOR, evidence=ev)
    np.testing.assert_allclose(np.asarray(got.log_w), expect, **TOL)
    with jax.disable_jit():
        eager = bm.reweight_by_occupancy(b, log_odds, SENSOR, evidence=ev)
    np.testing.assert_allclose(np.asarray(eager.log_w), expect, **TOL)
    # Inside a caller's jit as well.
    ev_mod = bm.evidence
    traced = jax.jit(lambda bb, lo: ev_mod._reweight(bb, ev_mod._log_ratio(lo, SENSOR, ev, None)))(
        b, jnp.asarray(log_odds))
    np.testing.assert_allclose(np.asarray(traced.log_w), expect, **TOL)


def test_default_evidence_is_free_space_only():
    """Occupied cells no longer raise a weight: only cells seen free lower it."""
    poses, log_w, surface = _inputs(2)
    b = bm.make_belief(poses, log_w, surface, SPEC)
    occupied = np.full(SPEC.num_cells, float(logit(0.97)), np.float32)
    out = bm.reweight_by_occupancy(b, occupied, SENSOR)
    np.testing.assert_allclose(np.asarray(out.log_w), np.asarray(b.log_w), **TOL)
    paper = bm.reweight_by_occupancy(b, occupied, SENSOR, evidence=bm.OccupancyEvidence("all"))
    assert not np.allclose(np.asarray(paper.log_w), np.asarray(b.log_w), atol=1e-3)


@pytest.mark.parametrize("cells,sigma", [("free", 0.07), ("all", 0.05), ("free", 0.16)])
def test_reweight_position_sigma_matches_scipy_blur(cells, sigma):
    """The footprint's position uncertainty: the linear ratio p_j / psi Gaussian-averaged
    (scipy.ndimage, edges repeated, same truncation) before the log."""
    from scipy.ndimage import gaussian_filter

    poses, log_w, surface = _inputs(5)
    log_odds = _random_grid(5)
    ev = bm.OccupancyEvidence(cells=cells, position_sigma=sigma)
    s_cells = sigma / SPEC.cell
    lin = np.exp(_ref_ratio(log_odds, cells)).reshape(SPEC.shape)
    radius = max(1, int(np.ceil(3.0 * s_cells)))
    blurred = gaussian_filter(lin, s_cells, mode="nearest", radius=radius)
    ratio = np.log(blurred.reshape(-1))
    np.testing.assert_allclose(np.asarray(bm.occupancy_log_ratio(log_odds, SENSOR, ev, SPEC)),
                               ratio, rtol=1e-5, atol=1e-5)
    b = bm.make_belief(poses, log_w, surface, SPEC)
    expect = _ref_reweight(log_w, _ref_footprint(poses, surface), log_odds, ratio=ratio)
    got = bm.reweight_by_occupancy(b, log_odds, SENSOR, evidence=ev, spec=SPEC)
    np.testing.assert_allclose(np.asarray(got.log_w), expect, **TOL)
    # An unknown grid stays exactly neutral under the blur.
    flat = bm.reweight_by_occupancy(b, prior_log_odds(SPEC, SENSOR), SENSOR, evidence=ev,
                                    spec=SPEC)
    np.testing.assert_allclose(np.asarray(flat.log_w), np.asarray(b.log_w), **TOL)


def test_occupancy_evidence_rejects_bad_input():
    for kwargs in (dict(cells="occupied"), dict(position_sigma=-0.001),
                   dict(position_sigma=float("nan")), dict(position_sigma=True)):
        with pytest.raises(ValueError, match="OccupancyEvidence"):
            bm.OccupancyEvidence(**kwargs)
    poses, log_w, surface = _inputs(0)
    b = bm.make_belief(poses, log_w, surface, SPEC)
    lo = _random_grid(0)
    with pytest.raises(ValueError, match="needs the grid's spec"):
        bm.reweight_by_occupancy(b, lo, SENSOR, evidence=bm.OccupancyEvidence(position_sigma=0.01))
    other = GridSpec(lower=(0.0, 0.0, 0.0), cell=0.1, shape=(2, 2, 2))
    with pytest.raises(ValueError, match="cells"):
        bm.reweight_by_occupancy(b, lo, SENSOR, evidence=bm.OccupancyEvidence(position_sigma=0.01),
                                 spec=other)
    with pytest.raises(ValueError, match="OccupancyEvidence"):
        bm.reweight_by_occupancy(b, lo, SENSOR, evidence="free")


@pytest.fixture(scope="module")
def mug_view():
    """The default scene's depth view (handle hidden) integrated into its grid, and the 95%
    collision model of the mug."""
    from nbpe import objects, occupancy, sensing
    from nbpe import scene as scene_mod

    sc = scene_mod.default_scene()
    spec = sc.grid()
    out = []
    for k in (0, 3):
        view = sensing.capture(sc, key=jax.random.key(k))
        lo, _ = occupancy.integrate_view(prior_log_odds(spec, SENSOR), spec, view, SENSOR)
        out.append(np.asarray(lo))
    surface = objects.scale_surface(objects.sample_surface(sc.load_object(), 300, seed=0), 0.95)
    return spec, out, surface


_HIDDEN_YAWS = (-20.0, -10.0, 0.0, 10.0, 20.0)   # handle behind the mug, seen from -x
_VISIBLE_YAWS = (90.0, 150.0, 180.0, 210.0, 270.0)


@pytest.mark.parametrize("position_sigma,spread", [(0.0, 2.5), (0.0025, 1.5)])
def test_hidden_handle_rotations_get_about_equal_weight(mug_view, position_sigma, spread):
    """The view cannot tell handle angles that keep the handle hidden: those hypotheses keep
    about equal weight, the true one (yaw 0) a fair share; handle angles the camera would see
    lose weight to the free space the view observed."""
    spec, grids, surface = mug_view
    yaws = np.radians(np.array(_HIDDEN_YAWS + _VISIBLE_YAWS))
    poses = np.array([[0, 0, 0, np.cos(y / 2), 0, 0, np.sin(y / 2)] for y in yaws], np.float32)
    b = bm.make_belief(poses, np.zeros(len(poses), np.float32), surface, spec)
    ev = bm.OccupancyEvidence(position_sigma=position_sigma)
    n = len(_HIDDEN_YAWS)
    for lo in grids:
        lw = np.asarray(bm.reweight_by_occupancy(b, lo, SENSOR, evidence=ev, spec=spec).log_w)
        assert np.all(np.isfinite(lw))
        np.testing.assert_allclose(logsumexp(lw), 0.0, atol=1e-5)
        assert np.ptp(lw[:n]) < spread, lw
        assert lw[n:].max() < lw[:n].min() - 2.0, lw
        assert np.exp(lw[_HIDDEN_YAWS.index(0.0)]) > 0.5 / n, lw
        # The paper's form (every cell) spreads the hidden angles further apart.
        paper = bm.reweight_by_occupancy(b, lo, SENSOR, evidence=bm.OccupancyEvidence(
            "all", position_sigma), spec=spec)
        assert np.ptp(np.asarray(paper.log_w)[:n]) > np.ptp(lw[:n])


@pytest.mark.parametrize("seed", [0, 4])
def test_occupancy_posterior_matches_brute_force(seed):
    poses, log_w, surface = _inputs(seed)
    log_odds = _random_grid(seed + 10)
    b = bm.make_belief(poses, log_w, surface, SPEC)
    w = np.exp(log_w - logsumexp(log_w))
    footprint = _ref_footprint(poses, surface)
    p = expit(log_odds.astype(np.float64))
    expect = np.array([p[j] + (1 - p[j]) * sum(w[i] for i in range(H) if j in footprint[i])
                       for j in range(SPEC.num_cells)])
    np.testing.assert_allclose(np.asarray(bm.occupancy_posterior(b, log_odds)), expect, **TOL)
    with jax.disable_jit():
        eager = bm.occupancy_posterior(b, log_odds)
    np.testing.assert_allclose(np.asarray(eager), expect, **TOL)


@pytest.mark.parametrize("seed", [0, 5])
def test_cell_table_matches_brute_force(seed):
    poses, log_w, surface = _inputs(seed)
    log_w[1] = -np.inf                                    # a dead hypothesis is not listed
    b = bm.make_belief(poses, log_w, surface, SPEC)
    table = bm.cell_table(b, SPEC)
    footprint = _ref_footprint(poses, surface)
    g = SPEC.num_cells
    assert table.cell.shape == (H * P,) and table.offsets.shape == (g + 1,)
    used = int(table.offsets[g])
    assert used == sum(len(c) for i, c in enumerate(footprint) if i != 1)
    cell = np.asarray(table.cell)
    assert np.all(np.diff(cell[:used]) >= 0) and np.all(cell[used:] == -1)
    for j in range(g):
        expect = [i for i in range(H) if i != 1 and j in footprint[i]]
        assert bm.hypotheses_of(table, j).tolist() == expect
        normals = bm.normals_of(table, j)
        for k, i in enumerate(expect):
            np.testing.assert_allclose(normals[k], footprint[i][j], atol=1e-5)
    with jax.disable_jit():
        eager = bm.cell_table(b, SPEC)
    for a, e in zip(jax.tree.leaves(table), jax.tree.leaves(eager), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(e))
    with pytest.raises(ValueError, match="cell index"):
        bm.hypotheses_of(table, g)


def _assert_normalised(b):
    lw = np.asarray(b.log_w)
    assert not np.any(np.isnan(lw))
    np.testing.assert_allclose(logsumexp(lw), 0.0, atol=1e-5)


@pytest.mark.parametrize("seed", range(4))
def test_weights_stay_normalised_after_every_op(seed):
    poses, log_w, surface = _inputs(seed)
    b = bm.make_belief(poses, log_w * 30.0, surface, SPEC)      # large spread of weights
    _assert_normalised(b)
    b = bm.reweight_by_occupancy(b, _random_grid(seed), SENSOR)
    _assert_normalised(b)
    b = bm.prune(b, threshold=0.05)
    _assert_normalised(b)
    assert np.isfinite(float(bm.entropy(b)))
    assert 1.0 - 1e-4 <= float(bm.effective_sample_size(b)) <= H + 1e-4


def test_all_unknown_grid_changes_nothing():
    poses, log_w, surface = _inputs(7)
    b = bm.make_belief(poses, log_w, surface, SPEC)
    for sensor in (SENSOR, SensorModel(psi=0.3)):
        out = bm.reweight_by_occupancy(b, prior_log_odds(SPEC, sensor), sensor)
        # Only the renormalisation's float32 rounding (an ulp) may differ.
        np.testing.assert_allclose(np.asarray(out.log_w), np.asarray(b.log_w), atol=1e-6)


def test_hypothesis_penetrating_free_space_loses_weight():
    poses, _, surface = _inputs(8)
    b = bm.make_belief(poses, np.zeros(H, np.float32), surface, SPEC)
    log_odds = np.asarray(prior_log_odds(SPEC, SENSOR)).copy()
    own = set(np.asarray(b.cells[0]).tolist()) - {-1}
    others = set(np.asarray(b.cells[1:]).ravel().tolist())
    free = sorted(own - others)
    assert free, "test setup: hypothesis 0 needs a cell of its own"
    log_odds[free] = float(logit(0.2))                    # observed free
    out = bm.reweight_by_occupancy(b, log_odds, SENSOR)
    w = np.exp(np.asarray(out.log_w))
    assert w[0] < 1.0 / H
    np.testing.assert_allclose(w[1:], w[1], rtol=1e-5)   # untouched hypotheses stay equal
    assert w[1] > 1.0 / H


def test_prune_keeps_shapes_and_never_nans():
    poses, log_w, surface = _inputs(9)
    b = bm.make_belief(poses, log_w * 5.0, surface, SPEC)
    w = np.exp(np.asarray(b.log_w))
    for thr in (0.0, 0.1, 0.5, 1.0):
        out = bm.prune(b, threshold=thr)
        assert out.log_w.shape == (H,) and out.cells.shape == b.cells.shape
        _assert_normalised(out)
        kept = np.isfinite(np.asarray(out.log_w))
        np.testing.assert_array_equal(kept, w >= thr * w.max() * (1 - 1e-6))
    np.testing.assert_allclose(np.asarray(bm.prune(b, threshold=0.0).log_w),
                               np.asarray(b.log_w), atol=1e-6)
    with pytest.raises(ValueError, match="threshold"):
        bm.prune(b, threshold=1.5)


def test_collapse_raises_and_ops_stay_nan_free():
    poses, _, surface = _inputs(10)
    dead = bm.make_belief(poses, np.full(H, -np.inf, np.float32), surface, SPEC)
    assert np.all(np.asarray(dead.log_w) == -np.inf)
    with pytest.raises(bm.BeliefCollapsed, match="re-sample"):
        bm.check_belief(dead)
    nan = bm.make_belief(poses, np.full(H, np.nan, np.float32), surface, SPEC)
    with pytest.raises(bm.BeliefCollapsed):
        bm.check_belief(nan)
    log_odds = _random_grid(1)
    for out in (bm.reweight_by_occupancy(dead, log_odds, SENSOR), bm.prune(dead, threshold=0.5)):
        assert np.all(np.asarray(out.log_w) == -np.inf)
    post = np.asarray(bm.occupancy_posterior(dead, log_odds))
    np.testing.assert_allclose(post, expit(log_odds), rtol=1e-6)
    for v in (bm.entropy(dead), bm.effective_sample_size(dead), bm.mean_pose(dead),
              bm.best_pose(dead)):
        assert np.all(np.isfinite(np.asarray(v)))
    alive = bm.make_belief(poses, np.zeros(H, np.float32), surface, SPEC)
    assert bm.check_belief(alive) is alive


def test_log_normalize_edge_cases():
    out = np.asarray(bm.log_normalize(jnp.full((4,), -jnp.inf)))
    assert np.all(out == -np.inf)
    out = np.asarray(bm.log_normalize(jnp.array([0.0, jnp.nan, -jnp.inf, 1.0])))
    np.testing.assert_allclose(out[[0, 3]], [0.0, 1.0] - logsumexp([0.0, 1.0]), atol=1e-6)
    assert out[1] == -np.inf and out[2] == -np.inf
    out = np.asarray(bm.log_normalize(jnp.array([jnp.inf, 3.0, jnp.inf])))
    np.testing.assert_allclose(out, [np.log(0.5), -np.inf, np.log(0.5)], atol=1e-6)
    big = np.asarray(bm.log_normalize(jnp.array([1e30, 1e30 - 1e25, -1e30], jnp.float32)))
    assert not np.any(np.isnan(big)) and np.isclose(logsumexp(big), 0.0, atol=1e-5)


@pytest.mark.parametrize("h", [1, 7, 64])
def test_entropy_and_ess_of_uniform(h):
    poses, _, surface = _inputs(11, h=h, p=4)
    b = bm.make_belief(poses, np.zeros(h, np.float32), surface, SPEC)
    np.testing.assert_allclose(float(bm.entropy(b)), np.log(h), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(bm.effective_sample_size(b)), h, rtol=1e-5)
    onehot = np.full(h, -np.inf, np.float32)
    onehot[h // 2] = 0.0
    b1 = bm.make_belief(poses, onehot, surface, SPEC)
    assert abs(float(bm.entropy(b1))) < 1e-6
    np.testing.assert_allclose(float(bm.effective_sample_size(b1)), 1.0, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(bm.best_pose(b1)), np.asarray(b1.poses[h // 2]))


def test_mean_pose_matches_scipy_rotation_mean():
    rng = np.random.default_rng(12)
    base = Rotation.random(random_state=rng)
    # Hypotheses clustered around one rotation (so the mean is well defined) with weights.
    rots = base * Rotation.from_rotvec(rng.normal(scale=0.3, size=(6, 3)))
    pos = rng.normal(scale=0.05, size=(6, 3))
    poses = np.concatenate([pos, np.roll(rots.as_quat(), 1, axis=1)], 1).astype(np.float32)
    log_w = rng.normal(size=6).astype(np.float32)
    _, _, surface = _inputs(0, p=4)
    b = bm.make_belief(poses, log_w, surface, SPEC)
    w = np.exp(log_w - logsumexp(log_w))
    got = np.asarray(bm.mean_pose(b))
    np.testing.assert_allclose(got[:3], (w[:, None] * pos).sum(0), atol=1e-6)
    ref = rots.mean(weights=w)
    # Same rotation up to the quaternion sign; float32 eigen-solve vs float64.
    ang = (Rotation.from_quat(np.roll(got[3:], -1)) * ref.inv()).magnitude()
    assert ang < 1e-4
    # the stored hypothesis itself (make_belief renormalises the quaternions, which may
    # move them by an ulp from the input)
    np.testing.assert_array_equal(np.asarray(bm.best_pose(b)),
                                  np.asarray(b.poses)[np.argmax(log_w)])
    np.testing.assert_allclose(np.asarray(bm.best_pose(b)), poses[np.argmax(log_w)], atol=1e-6)


def test_bad_inputs_raise_value_error():
    poses, log_w, surface = _inputs(0)
    with pytest.raises(ValueError, match="poses"):
        bm.make_belief(poses[:, :6], log_w, surface, SPEC)
    with pytest.raises(ValueError, match="log_w"):
        bm.make_belief(poses, log_w[:3], surface, SPEC)
    with pytest.raises(ValueError, match="surface"):
        bm.make_belief(poses, log_w, SurfaceModel(points=surface.points[:, :2],
                                                  normals=surface.normals), SPEC)
    b = bm.make_belief(poses, log_w, surface, SPEC)
    with pytest.raises(ValueError, match="log_odds"):
        bm.reweight_by_occupancy(b, np.zeros((6, 6, 6), np.float32), SENSOR)
    with pytest.raises(ValueError, match="log_odds"):
        bm.occupancy_posterior(b, np.zeros((2, 3), np.float32))


@pytest.mark.parametrize("axis", [None, (0.0, 0.0, 1.0)])
def test_densest_pose_against_a_brute_force_loop(axis):
    """The heaviest ball of the tolerance, by a double loop over se3.pose_error_sym."""
    from nbpe import se3

    rng = np.random.default_rng(3)
    h = 24
    rot = Rotation.from_rotvec(rng.normal(size=(h, 3)) * 0.08)
    q = rot.as_quat()[:, [3, 0, 1, 2]]
    poses = np.concatenate([rng.normal(size=(h, 3)) * 0.004, q], axis=1).astype(np.float32)
    log_w = rng.normal(size=h).astype(np.float32)
    log_w[5] = -np.inf
    sym = se3.Symmetry(quats=np.array([[1.0, 0, 0, 0]]), axis=None if axis is None
                       else np.asarray(axis), center=np.array([0.0, 0.0, 0.02]))
    grid = GridSpec(lower=(-0.1, -0.1, -0.1), cell=0.01, shape=(20, 20, 20))
    surf = SurfaceModel(points=np.zeros((4, 3), np.float32),
                        normals=np.tile(np.float32([0, 0, 1]), (4, 1)))
    b = bm.make_belief(poses, log_w, surf, grid)
    w = np.exp(np.asarray(b.log_w, np.float64))
    mass = np.zeros(h)
    for i in range(h):
        for j in range(h):
            pe, re = se3.pose_error_sym(poses[i], poses[j], sym)
            if float(pe) <= 0.005 and np.degrees(float(re)) <= 5.0:
                mass[i] += w[j]
    mass[w == 0] = -1.0
    pose, m = bm.densest_pose(b, sym, position=0.005, rotation_deg=5.0)
    i = int(np.argmax(mass + 1e-6 * w))  # equal balls: the heavier centre
    assert float(m) == pytest.approx(mass[i], abs=1e-5)
    np.testing.assert_allclose(np.asarray(pose), np.asarray(b.poses)[i], atol=1e-7)


def test_mode_mean_pose_is_the_weighted_mean_of_the_heaviest_mode():
    """Two modes: the heavier one's members average to its weighted mean (small spreads, so
    the normalised quaternion sum is the mean); the lighter mode is ignored; equal under a
    symmetric copy of one member."""
    from nbpe import se3

    rng = np.random.default_rng(5)
    near = Rotation.from_rotvec(np.array([[0, 0, a] for a in np.radians([-4.0, 0.0, 6.0])]))
    far = Rotation.from_rotvec(np.array([[0, 0, np.radians(90.0)]]))
    q = np.concatenate([near.as_quat(), far.as_quat()])[:, [3, 0, 1, 2]]
    pos = np.concatenate([rng.normal(size=(3, 3)) * 0.002, [[0.05, 0.0, 0.0]]])
    poses = np.concatenate([pos, q], axis=1).astype(np.float32)
    w = np.array([0.3, 0.2, 0.2, 0.3])
    sym = se3.Symmetry(quats=np.array([[1.0, 0, 0, 0], [0.0, 1.0, 0, 0]]), axis=None,
                       center=np.zeros(3))
    surf = SurfaceModel(points=np.zeros((4, 3), np.float32),
                        normals=np.tile(np.float32([0, 0, 1]), (4, 1)))
    b = bm.make_belief(poses, np.log(w).astype(np.float32), surf, SPEC)
    got = np.asarray(bm.mode_mean_pose(b, sym, position=0.01, rotation_deg=15.0))
    wm = w[:3] / w[:3].sum()
    np.testing.assert_allclose(got[:3], (wm[:, None] * pos[:3]).sum(0), atol=1e-6)
    want_yaw = float((wm * np.radians([-4.0, 0.0, 6.0])).sum())
    got_yaw = Rotation.from_quat(got[[4, 5, 6, 3]]).as_rotvec()[2]
    assert got_yaw == pytest.approx(want_yaw, abs=2e-4)
    # A member replaced by its symmetric copy (turned half about x) gives the same mean.
    flipped = poses.copy()
    flipped[1, 3:] = np.asarray(se3.quat_mul(poses[1, 3:], np.float32([0, 1, 0, 0])))
    b2 = bm.make_belief(flipped, np.log(w).astype(np.float32), surf, SPEC)
    got2 = np.asarray(bm.mode_mean_pose(b2, sym, position=0.01, rotation_deg=15.0))
    pe, re = se3.pose_error_sym(got, got2, sym)
    assert float(pe) < 1e-5 and float(re) < 1e-3
