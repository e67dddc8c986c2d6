"""nbpe.refine (resample-move) and nbpe.belief.pose_spread against brute-force references."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _compiles import compile_messages
from scipy.spatial.transform import Rotation

from nbpe import belief as bm
from nbpe import objects, prior, refine, se3
from nbpe.occupancy import GridSpec, SensorModel, logit, prior_log_odds
from nbpe.types import SurfaceModel

SPEC = GridSpec(lower=(-0.3, -0.3, -0.3), cell=0.05, shape=(12, 12, 12))


def _wxyz(rot: Rotation) -> np.ndarray:
    return np.roll(rot.as_quat(), 1, axis=-1)


def _surface(p: int = 6, seed: int = 0) -> SurfaceModel:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.04, 0.04, (p, 3)).astype(np.float32)
    nrm = rng.normal(size=(p, 3))
    nrm = (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)
    return SurfaceModel(points=jnp.asarray(pts), normals=jnp.asarray(nrm))


# ------------------------------------------------------------------ systematic resampling


def _ref_systematic(w: np.ndarray, u: float) -> np.ndarray:
    """Systematic resampling by an explicit loop (float64)."""
    h = w.size
    w = w / w.sum()
    out, i, cum = [], 0, w[0]
    for k in range(h):
        t = (k + u) / h
        while t >= cum and i < h - 1:
            i += 1
            cum += w[i]
        out.append(i)
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_systematic_resample_matches_loop(seed):
    rng = np.random.default_rng(seed)
    h = 50
    w = rng.gamma(0.3, size=h)
    w[rng.choice(h, 10, replace=False)] = 0.0
    log_w = np.log(np.where(w > 0, w, 1.0)) + np.where(w > 0, 0.0, -np.inf)
    key = jax.random.key(seed)
    idx = np.asarray(refine.systematic_resample(jnp.asarray(log_w, jnp.float32), key=key))
    u = float(jax.random.uniform(key, (), jnp.float32))
    ref = _ref_systematic(w, u)
    # float32 vs float64 cumulative sums may differ only for a target on a boundary.
    cum = np.cumsum(w / w.sum())
    near = np.min(np.abs(((np.arange(h) + u) / h)[:, None] - cum[None]), axis=1) < 1e-5
    assert np.all((idx == ref) | near)
    counts = np.bincount(idx, minlength=h)
    hw = h * w / w.sum()
    assert np.all(counts >= np.floor(hw) - 1e-6) and np.all(counts <= np.ceil(hw) + 1e-6)
    assert np.all(counts[w == 0] == 0)
    assert np.all(np.diff(idx) >= 0)


def test_systematic_resample_unbiased():
    rng = np.random.default_rng(5)
    h = 20
    w = rng.dirichlet(np.ones(h) * 0.5)
    keys = jax.random.split(jax.random.key(0), 2000)
    idx = np.asarray(jax.vmap(lambda k: refine.systematic_resample(
        jnp.log(jnp.asarray(w, jnp.float32)), key=k))(keys))
    counts = np.stack([np.bincount(r, minlength=h) for r in idx]).mean(axis=0)
    # Each count is floor or ceil of H w_i: its std is at most 0.5, over 2000 draws ~0.011.
    np.testing.assert_allclose(counts, h * w, atol=0.06)


def test_systematic_resample_collapsed_is_identity():
    idx = refine.systematic_resample(jnp.full((7,), -jnp.inf), key=jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(idx), np.arange(7))


# ------------------------------------------------------------------ MH invariance


def gaussian_log_target(poses, ev):
    """A known target: isotropic Gaussian in position, Gaussian in the rotation vector of
    ``q0^-1 q`` (module level, so it is hashable for the jit)."""
    d = se3.position(poses) - ev["mu"]
    rel = se3.quat_mul(se3.quat_conj(ev["q0"])[None], se3.quaternion(poses))
    rel = jnp.where(rel[:, :1] < 0, -rel, rel)
    rv = se3.quat_to_rotvec(rel)
    return (-0.5 * jnp.sum(jnp.square(d), axis=-1) / ev["s_pos"] ** 2
            - 0.5 * jnp.sum(jnp.square(rv), axis=-1) / ev["s_rot"] ** 2)


def _gaussian_problem(h: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    mu = np.array([0.02, -0.01, 0.03])
    q0 = _wxyz(Rotation.from_rotvec([0.3, -0.2, 1.0]))
    s_pos, s_rot = 0.01, 0.05
    pos = mu + s_pos * rng.normal(size=(h, 3))
    rv = s_rot * rng.normal(size=(h, 3))
    quat = _wxyz(Rotation.from_quat(np.roll(q0, -1)) * Rotation.from_rotvec(rv))
    poses = np.concatenate([pos, quat], axis=1).astype(np.float32)
    ev = {"mu": jnp.asarray(mu, jnp.float32), "q0": jnp.asarray(q0, jnp.float32),
          "s_pos": jnp.float32(s_pos), "s_rot": jnp.float32(s_rot)}
    return poses, ev, (mu, q0, s_pos, s_rot)


def test_mh_leaves_a_known_gaussian_invariant():
    h = 4000
    poses, ev, (mu, q0, s_pos, s_rot) = _gaussian_problem(h)
    surface = _surface()
    b = bm.make_belief(poses, np.zeros(h, np.float32), surface, SPEC)
    config = refine.RefineConfig(n_moves=20)
    out, st = refine.resample_move(b, key=jax.random.key(3), evidence=ev, collision=surface,
                                   spec=SPEC, config=config, log_likelihood=gaussian_log_target)
    p = np.asarray(out.poses, np.float64)
    # Chains moved (a broken acceptance would either freeze or diffuse them).
    assert 0.2 < float(st.acceptance) < 0.95
    assert not np.allclose(np.sort(p[:, 0]), np.sort(poses[:, 0].astype(np.float64)))
    # Independent chains, each exactly pi-distributed: mean error ~ s / sqrt(H) = 1.6e-4.
    np.testing.assert_allclose(p[:, :3].mean(axis=0), mu, atol=5 * s_pos / np.sqrt(h))
    np.testing.assert_allclose(p[:, :3].std(axis=0), s_pos, rtol=0.06)
    rel = Rotation.from_quat(np.roll(q0, -1)).inv() * Rotation.from_quat(np.roll(p[:, 3:], -1,
                                                                                  axis=1))
    rv = rel.as_rotvec()
    np.testing.assert_allclose(rv.mean(axis=0), 0.0, atol=5 * s_rot / np.sqrt(h))
    np.testing.assert_allclose(rv.std(axis=0), s_rot, rtol=0.06)


def test_mh_without_acceptance_would_fail_the_invariance_check():
    """The invariance check above can fail: a pure random walk (target ignored) spreads."""
    h = 4000
    poses, ev, (mu, q0, s_pos, s_rot) = _gaussian_problem(h)
    flat = {k: (jnp.float32(1e6) if k in ("s_pos", "s_rot") else v) for k, v in ev.items()}
    surface = _surface()
    b = bm.make_belief(poses, np.zeros(h, np.float32), surface, SPEC)
    out, _ = refine.resample_move(b, key=jax.random.key(3), evidence=flat, collision=surface,
                                  spec=SPEC, config=refine.RefineConfig(n_moves=20),
                                  log_likelihood=gaussian_log_target)
    assert np.asarray(out.poses)[:, :3].std(axis=0).min() > 1.06 * s_pos


# ------------------------------------------------------------------ resample-move properties


def _belief_problem(seed: int = 0, h: int = 32):
    poses, ev, _ = _gaussian_problem(h, seed)
    rng = np.random.default_rng(seed)
    log_w = rng.normal(scale=2.0, size=h).astype(np.float32)
    log_w[:5] = -np.inf
    surface = _surface()
    return bm.make_belief(poses, log_w, surface, SPEC), ev, surface


def _run(b, ev, surface, key, **kw):
    return refine.resample_move(b, key=key, evidence=ev, collision=surface, spec=SPEC,
                                log_likelihood=gaussian_log_target,
                                config=refine.RefineConfig(**kw))


def test_resample_move_properties():
    b, ev, surface = _belief_problem()
    h = b.poses.shape[0]
    out, st = _run(b, ev, surface, jax.random.key(1))
    assert bool(st.resampled)
    assert 1.0 <= float(st.ess_before) <= h
    np.testing.assert_allclose(float(st.ess_before), float(bm.effective_sample_size(b)))
    np.testing.assert_allclose(float(st.ess_after), h, rtol=1e-5)
    np.testing.assert_allclose(np.exp(np.asarray(out.log_w)), 1.0 / h, rtol=1e-5)
    assert 1 <= int(st.n_unique) <= h - 5
    for leaf in jax.tree.leaves(out) + [st.log_target, st.acceptance]:
        assert not np.any(np.isnan(np.asarray(leaf)))
    # cells / normals are those of the moved poses, slots sorted by decreasing target.
    ref = bm.make_belief(out.poses, out.log_w, surface, SPEC)
    np.testing.assert_array_equal(np.asarray(out.cells), np.asarray(ref.cells))
    np.testing.assert_allclose(np.asarray(out.normals), np.asarray(ref.normals), atol=1e-6)
    lt = np.asarray(st.log_target)
    np.testing.assert_allclose(lt, np.asarray(gaussian_log_target(out.poses, ev)), rtol=1e-4,
                               atol=1e-3)
    assert np.all(np.diff(lt) <= 0)
    np.testing.assert_array_equal(np.asarray(bm.best_pose(out)), np.asarray(out.poses[0]))


def test_resample_move_deterministic_and_key_dependent():
    b, ev, surface = _belief_problem()
    a1, s1 = _run(b, ev, surface, jax.random.key(7))
    a2, s2 = _run(b, ev, surface, jax.random.key(7))
    a3, _ = _run(b, ev, surface, jax.random.key(8))
    for x, y in zip(jax.tree.leaves((a1, s1)), jax.tree.leaves((a2, s2)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a1.poses), np.asarray(a3.poses))


def test_resample_move_no_recompile_between_steps():
    b, ev, surface = _belief_problem(0)
    b2, ev2, _ = _belief_problem(1)
    out, _ = _run(b, ev, surface, jax.random.key(0))
    with compile_messages() as compiled:
        jax.block_until_ready(_run(out, ev, surface, jax.random.key(1)))
        jax.block_until_ready(_run(b2, ev2, surface, jax.random.key(2)))
    assert not compiled, compiled


def test_resample_move_keeps_weights_above_the_ess_threshold_and_collapsed_beliefs():
    b, ev, surface = _belief_problem()
    out, st = _run(b, ev, surface, jax.random.key(1), resample_below=0.0)
    assert not bool(st.resampled)
    # Weights are carried along with their particles (reordered).
    np.testing.assert_allclose(np.sort(np.asarray(out.log_w)), np.sort(np.asarray(b.log_w)),
                               rtol=1e-5)
    assert np.sum(np.isinf(np.asarray(out.log_w))) == 5
    dead = bm.make_belief(b.poses, jnp.full((b.poses.shape[0],), -jnp.inf), surface, SPEC)
    out, st = _run(dead, ev, surface, jax.random.key(1))
    assert np.all(np.isneginf(np.asarray(out.log_w)))
    assert float(st.ess_before) == 0.0 and not bool(st.resampled)
    np.testing.assert_allclose(np.asarray(out.poses), np.asarray(dead.poses), atol=1e-6)


def test_step_sizes_follow_the_belief_spread():
    b, ev, surface = _belief_problem()
    _, st = _run(b, ev, surface, jax.random.key(1), n_moves=0, step_scale=0.5,
                 max_step_position=1.0, max_step_rotation=1.0, min_step_position=1e-9,
                 min_step_rotation=1e-9)
    w = np.exp(np.asarray(b.log_w, np.float64))
    w /= w.sum()
    pos = np.asarray(b.poses, np.float64)[:, :3]
    std = np.sqrt(np.sum(w[:, None] * (pos - w @ pos) ** 2, axis=0))
    np.testing.assert_allclose(np.asarray(st.step_position), 0.5 * std, rtol=1e-3)
    _, st = _run(b, ev, surface, jax.random.key(1), n_moves=0, max_step_position=1e-3,
                 min_step_position=1e-3)
    np.testing.assert_allclose(np.asarray(st.step_position), 1e-3, rtol=1e-6)


def test_refine_config_rejects_bad_values():
    for kw in ({"n_moves": -1}, {"resample_below": 1.5}, {"step_scale": 0.0},
               {"min_step_position": 0.1, "max_step_position": 0.01}):
        with pytest.raises(ValueError):
            refine.RefineConfig(**kw)


# ------------------------------------------------------------------ the accumulated likelihood


def test_footprint_log_ratio_matches_reweight_by_occupancy():
    rng = np.random.default_rng(0)
    sensor = SensorModel()
    h = 9
    surface = _surface(p=30)
    rot = Rotation.random(h, random_state=rng)
    poses = np.concatenate([rng.uniform(-0.05, 0.05, (h, 3)), _wxyz(rot)], 1).astype(np.float32)
    lo = np.asarray(prior_log_odds(SPEC, sensor)).copy()
    lo[rng.choice(lo.size, 600, replace=False)] = rng.normal(scale=3.0, size=600)
    ratio = bm.occupancy_log_ratio(jnp.asarray(lo), sensor)
    got = np.asarray(refine.footprint_log_ratio(jnp.asarray(poses), surface.points, ratio, SPEC))
    # Brute force: the set of cells each pose's points fall in.
    r = np.asarray(ratio, np.float64)
    pts = np.asarray(surface.points, np.float64)
    ref = []
    for i in range(h):
        world = Rotation.from_quat(np.roll(poses[i, 3:], -1)).apply(pts) + poses[i, :3]
        ijk = np.floor((world - np.array(SPEC.lower)) / SPEC.cell).astype(int)
        inside = np.all((ijk >= 0) & (ijk < np.array(SPEC.shape)), axis=1)
        cells = {int(np.ravel_multi_index(c, SPEC.shape)) for c in ijk[inside]}
        ref.append(sum(r[c] for c in cells))
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    # ... the same as the belief's own eq. 3 reweighting adds.
    b = bm.make_belief(poses, np.zeros(h, np.float32), surface, SPEC)
    rw = bm.reweight_by_occupancy(b, jnp.asarray(lo), sensor)
    np.testing.assert_allclose(np.asarray(rw.log_w) - np.asarray(rw.log_w)[0],
                               got - got[0], rtol=1e-4, atol=1e-4)
    assert np.ptp(got) > 0.1


def test_accumulated_log_likelihood_is_view_score_plus_footprint():
    rng = np.random.default_rng(1)
    surface = _surface(p=40, seed=1)
    h = 6
    poses = np.concatenate([rng.uniform(-0.01, 0.01, (h, 3)) + [0, 0, 0.05],
                            _wxyz(Rotation.random(h, random_state=rng))], 1).astype(np.float32)
    # A view of the surface at a pose near the first hypothesis.
    true = poses[0].copy()
    true[:3] += 0.003
    world = Rotation.from_quat(np.roll(true[3:], -1)).apply(np.asarray(surface.points)) + true[:3]
    wn = Rotation.from_quat(np.roll(true[3:], -1)).apply(np.asarray(surface.normals))
    from nbpe.types import DepthView
    view = DepthView(origin=jnp.zeros(3), points=jnp.asarray(world, jnp.float32),
                     normals=jnp.asarray(wn, jnp.float32), valid=jnp.ones(40, bool))
    cfg = prior.PriorConfig(table_constraint=False, normal_radius=0.0)
    ve = refine.view_evidence(surface, view, key=jax.random.key(0), config=cfg, n_points=16,
                              n_scene_points=32)
    assert ve.model_points.shape == (16, 3) and ve.scene_points.shape == (32, 3)
    lo = np.asarray(prior_log_odds(SPEC, SensorModel())).copy()
    lo[rng.choice(lo.size, 300, replace=False)] = logit(0.05)
    ev = refine.evidence(ve, jnp.asarray(lo), surface, SPEC)
    got = np.asarray(refine.accumulated_log_likelihood(jnp.asarray(poses), ev))
    # The prior's bandwidth: relative to the whole surface's extent, not the subset's.
    extent = float(np.max(np.ptp(np.asarray(surface.points), axis=0)))
    np.testing.assert_allclose(float(ve.sigma), cfg.sigma_pos_end * extent, rtol=1e-6)
    view_ref = [float(prior.overlap_score(p, ve.model_points, ve.model_normals, ve.scene_points,
                                          ve.scene_normals, ve.scene_valid, cfg, extent=extent))
                for p in poses]
    foot = np.asarray(refine.footprint_log_ratio(jnp.asarray(poses), surface.points,
                                                 ev.cell_log_ratio, SPEC))
    np.testing.assert_allclose(got, np.array(view_ref) + foot, rtol=1e-5, atol=1e-4)
    assert got[0] == got.max()
    sharp = refine.evidence(dataclasses.replace(ve, weight=jnp.float32(3.0)), jnp.asarray(lo),
                            surface, SPEC)
    np.testing.assert_allclose(np.asarray(refine.accumulated_log_likelihood(
        jnp.asarray(poses), sharp)), 3.0 * np.array(view_ref) + foot, rtol=1e-5, atol=1e-4)


# ------------------------------------------------------------------ pose spread


def _ref_spread(poses, w, sym):
    w = w / w.sum()
    rots = Rotation.from_quat(np.roll(poses[:, 3:], -1, axis=1))
    c = poses[:, :3] + rots.apply(sym.center)
    pos = np.sqrt(np.sum(w * np.sum((c - w @ c) ** 2, axis=1)))
    s = Rotation.from_quat(np.roll(sym.quats, -1, axis=1))
    acc = 0.0
    for i in range(len(w)):
        for j in range(len(w)):
            if sym.axis is None:
                d = min(((rots[i] * s[k]).inv() * rots[j]).magnitude() for k in range(len(s)))
            else:
                b = rots[j].apply(sym.axis)
                d = min(np.arccos(np.clip(np.dot((rots[i] * s[k]).apply(sym.axis), b), -1, 1))
                        for k in range(len(s)))
            acc += w[i] * w[j] * d * d
    return pos, np.degrees(np.sqrt(0.5 * acc))


def _sym(quats=None, axis=None, center=(0.0, 0.0, 0.04)):
    q = np.array([[1.0, 0, 0, 0]]) if quats is None else np.asarray(quats, np.float64)
    return se3.Symmetry(quats=q, axis=None if axis is None else np.asarray(axis, np.float64),
                        center=np.asarray(center, np.float64))


FLIPS = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]


@pytest.mark.parametrize("sym", [_sym(), _sym(quats=FLIPS), _sym(axis=(0, 0, 1)),
                                 _sym(quats=[[1, 0, 0, 0], [0, 1, 0, 0]], axis=(0, 0, 1))],
                         ids=["none", "box", "bottle", "bottle_flip"])
def test_pose_spread_matches_loop(sym):
    rng = np.random.default_rng(0)
    h = 12
    rots = Rotation.from_rotvec(rng.normal(scale=0.4, size=(h, 3)))
    poses = np.concatenate([rng.normal(scale=0.01, size=(h, 3)), _wxyz(rots)], 1)
    w = rng.dirichlet(np.ones(h))
    b = bm.make_belief(poses.astype(np.float32), np.log(w).astype(np.float32), _surface(), SPEC)
    got = bm.pose_spread(b, sym)
    pos, rot = _ref_spread(poses, w, sym)
    np.testing.assert_allclose(float(got.position), pos, rtol=1e-4)
    np.testing.assert_allclose(float(got.rotation_deg), rot, rtol=2e-3, atol=0.02)


def test_pose_spread_is_zero_modulo_symmetries():
    rng = np.random.default_rng(2)
    h = 16
    base = Rotation.from_rotvec([0.2, -0.5, 0.3])
    w = np.log(rng.dirichlet(np.ones(h))).astype(np.float32)
    bottle = objects.symmetries(objects.load_object("bottle"))
    assert bottle.axis is not None
    axis = bottle.axis
    # A bottle turned about its axis (about its centroid, so the centroid stays put).
    spins = base * Rotation.from_rotvec(np.outer(rng.uniform(-np.pi, np.pi, h), axis))
    c = bottle.center
    t = np.array([0.1, 0.0, 0.0]) + base.apply(c) - spins.apply(c)
    b = bm.make_belief(np.concatenate([t, _wxyz(spins)], 1).astype(np.float32), w, _surface(),
                       SPEC)
    s = bm.pose_spread(b, bottle)
    assert float(s.rotation_deg) < 0.05 and float(s.position) < 1e-6
    assert float(bm.pose_spread(b, _sym(center=c)).rotation_deg) > 30.0
    # A box flipped end over end (about its centroid).
    box = _sym(quats=FLIPS, center=(0.0, 0.0, 0.05))
    k = rng.integers(0, 4, h)
    rots = base * Rotation.from_quat(np.roll(np.asarray(FLIPS, float)[k], -1, axis=1))
    t = base.apply(box.center) - rots.apply(box.center)
    b = bm.make_belief(np.concatenate([t, _wxyz(rots)], 1).astype(np.float32), w, _surface(),
                       SPEC)
    s = bm.pose_spread(b, box)
    assert float(s.rotation_deg) < 0.05 and float(s.position) < 1e-6
    # Two equal halves 10 degrees apart: an RMS distance to the middle of 5 degrees.
    two = Rotation.from_rotvec([[0, 0, 0], [0, 0, np.radians(10.0)]])
    b = bm.make_belief(np.concatenate([np.zeros((2, 3)), _wxyz(two)], 1).astype(np.float32),
                       np.zeros(2, np.float32), _surface(), SPEC)
    np.testing.assert_allclose(float(bm.pose_spread(b, _sym()).rotation_deg), 5.0, rtol=1e-3)


def test_spread_criterion():
    crit = bm.SpreadCriterion()
    assert crit.met(bm.PoseSpread(position=jnp.float32(0.001), rotation_deg=jnp.float32(1.0)))
    assert not crit.met(bm.PoseSpread(position=jnp.float32(0.003),
                                      rotation_deg=jnp.float32(1.0)))
    assert not crit.met(bm.PoseSpread(position=jnp.float32(0.001),
                                      rotation_deg=jnp.float32(3.0)))
    for kw in ({"position": 0.0}, {"rotation_deg": -1.0}, {"position": float("nan")}):
        with pytest.raises(ValueError):
            bm.SpreadCriterion(**kw)


@pytest.mark.parametrize("sym", [_sym(), _sym(quats=FLIPS), _sym(axis=(0, 0, 1))],
                         ids=["none", "box", "bottle"])
def test_mass_within_matches_loop(sym):
    rng = np.random.default_rng(4)
    h = 40
    rots = Rotation.from_rotvec(rng.normal(scale=0.1, size=(h, 3)))
    poses = np.concatenate([rng.normal(scale=0.004, size=(h, 3)), _wxyz(rots)], 1)
    w = rng.dirichlet(np.ones(h))
    b = bm.make_belief(poses.astype(np.float32), np.log(w).astype(np.float32), _surface(), SPEC)
    ref_pose = poses[3]
    r0 = Rotation.from_quat(np.roll(ref_pose[3:], -1))
    s = Rotation.from_quat(np.roll(sym.quats, -1, axis=1))
    mass = 0.0
    for i in range(h):
        ri = Rotation.from_quat(np.roll(poses[i, 3:], -1))
        dp = np.linalg.norm(poses[i, :3] + ri.apply(sym.center) - ref_pose[:3]
                            - r0.apply(sym.center))
        if sym.axis is None:
            dr = min(((r0 * s[k]).inv() * ri).magnitude() for k in range(len(s)))
        else:
            dr = min(np.arccos(np.clip(np.dot((r0 * s[k]).apply(sym.axis), ri.apply(sym.axis)),
                                       -1, 1)) for k in range(len(s)))
        if dp <= 0.005 and np.degrees(dr) <= 6.0:
            mass += w[i]
    got = float(bm.mass_within(b, jnp.asarray(ref_pose, jnp.float32), sym, position=0.005,
                               rotation_deg=6.0))
    np.testing.assert_allclose(got, mass, atol=1e-5)
    assert 0.0 < got < 1.0


# ------------------------------------------------------------------ the executed-action history


def _toy_sweep(v: float):
    from nbpe.types import Sweep
    return Sweep(centers=jnp.full((4, 2, 3), v, jnp.float32), radii=jnp.full((2,), v),
                 rigid=jnp.ones((2,), bool), link=jnp.full((2,), -1, jnp.int32),
                 contact_jac=jnp.zeros((4, 0, 3, 1)), compliance=jnp.zeros((1, 1)))


def test_executed_actions_fill_in_order_and_drop_the_oldest_when_full():
    h = refine.ExecutedActions.empty(_toy_sweep(0.0), 2)
    assert h.count == 0 and h.stop_time.shape == (2,) and h.sweeps.centers.shape == (2, 4, 2, 3)
    h = h.append(_toy_sweep(1.0), 3, 1).append(_toy_sweep(2.0), 4, 2)
    assert h.count == 2
    np.testing.assert_array_equal(np.asarray(h.stop_time), [3, 4])
    np.testing.assert_array_equal(np.asarray(h.sweeps.radii[:, 0]), [1.0, 2.0])
    h = h.append(_toy_sweep(5.0), 1, 0)  # full: the oldest goes
    np.testing.assert_array_equal(np.asarray(h.stop_time), [4, 1])
    np.testing.assert_array_equal(np.asarray(h.primitive), [2, 0])
    np.testing.assert_array_equal(np.asarray(h.sweeps.radii[:, 0]), [2.0, 5.0])
    assert h.count == 2
    with pytest.raises(ValueError, match="capacity"):
        refine.ExecutedActions.empty(_toy_sweep(0.0), 0)
