"""nbpe.prior: the eq. 1 score against brute force, its gridded copy, the scene features, and
the sampler on a synthetic view and on the default scene."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from nbpe import prior, se3
from nbpe.types import DepthView, SurfaceModel

# --------------------------------------------------------------------------- helpers


def _pose(rot: Rotation, pos) -> np.ndarray:
    return np.concatenate([pos, np.roll(rot.as_quat(), 1)]).astype(np.float32)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _l_block() -> trimesh.Trimesh:
    """An asymmetric test object (no pose ambiguity): an L of two boxes, ~10 cm."""
    a = trimesh.creation.box(extents=[0.10, 0.04, 0.03])
    b = trimesh.creation.box(extents=[0.03, 0.06, 0.03])
    b.apply_translation([0.035, 0.05, 0.0])
    return trimesh.util.concatenate([a, b])


def _synthetic_view(mesh, pose, *, cam=(0.35, -0.25, 0.3), n=48, fov=0.12, seed=0,
                    noise=0.0005):
    """Visible surface of ``mesh`` at ``pose`` seen from ``cam``: trimesh ray casting, normals
    flipped towards the camera, small range noise. Pixels without a hit are invalid."""
    m = mesh.copy()
    r = Rotation.from_quat(np.roll(pose[3:], -1))
    tf = np.eye(4)
    tf[:3, :3], tf[:3, 3] = r.as_matrix(), pose[:3]
    m.apply_transform(tf)
    cam = np.asarray(cam, float)
    fwd = _unit(pose[:3] - cam)
    right = _unit(np.cross(fwd, [0, 0, 1]))
    up = np.cross(right, fwd)
    u, v = np.meshgrid(np.linspace(-fov, fov, n), np.linspace(-fov, fov, n))
    d = _unit(fwd + u.reshape(-1, 1) * right + v.reshape(-1, 1) * up)
    loc, ray, tri = m.ray.intersects_location(np.repeat(cam[None], len(d), 0), d,
                                              multiple_hits=False)
    rng = np.random.default_rng(seed)
    dist = np.linalg.norm(loc - cam, axis=1) + noise * rng.standard_normal(len(ray))
    pts = np.zeros((len(d), 3), np.float32)
    nrm = np.zeros((len(d), 3), np.float32)
    valid = np.zeros(len(d), bool)
    pts[ray] = cam + d[ray] * dist[:, None]
    fn = m.face_normals[tri]
    nrm[ray] = np.where((fn * d[ray]).sum(1, keepdims=True) > 0, -fn, fn)
    valid[ray] = True
    return DepthView(origin=jnp.asarray(cam, jnp.float32), points=jnp.asarray(pts),
                     normals=jnp.asarray(nrm), valid=jnp.asarray(valid))


def _surface(mesh, n, seed=0) -> SurfaceModel:
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return SurfaceModel(points=jnp.asarray(pts, jnp.float32),
                        normals=jnp.asarray(mesh.face_normals[face], jnp.float32))


# ----------------------------------------------------------------------- the score


@pytest.mark.parametrize("form", ["fused", "matmul"])
def test_overlap_score_matches_brute_force(form):
    rng = np.random.default_rng(0)
    model = rng.normal(scale=0.03, size=(6, 3)).astype(np.float32)
    model_n = _unit(rng.normal(size=(6, 3))).astype(np.float32)
    scene = rng.normal(scale=0.03, size=(10, 3)).astype(np.float32) + [0, 0, 0.01]
    scene_n = _unit(rng.normal(size=(10, 3))).astype(np.float32)
    valid = rng.random(10) < 0.7
    rot = Rotation.from_rotvec([0.2, -0.1, 0.3])
    pose = _pose(rot, [0.005, -0.002, 0.02])
    cfg = prior.PriorConfig(table_tolerance=0.004, overlap_form=form)
    sigma, kappa = 0.01, 3.0
    score = jax.jit(prior.overlap_score, static_argnums=6)
    got = float(score(pose, model, model_n, scene, scene_n, valid, cfg, sigma_pos=sigma,
                      kappa=kappa))
    # The documented formula, one pair at a time.
    total = 0.0
    for a, na in zip(model, model_n, strict=True):
        y, ny = rot.apply(a) + pose[:3], rot.apply(na)
        dens = sum(np.exp(-np.sum((y - b) ** 2) / (2 * sigma**2) + kappa * (ny @ nb - 1))
                   for b, nb, ok in zip(scene, scene_n, valid, strict=True) if ok)
        total += dens / valid.sum()
    z = rot.apply(model)[:, 2] + pose[2]
    tol = cfg.table_tolerance
    sink = np.mean(np.maximum((0.0 - tol - z) / tol, 0.0) ** 2)
    lift = max((z.min() - tol) / tol, 0.0) ** 2
    expect = np.log(total / len(model) + 1e-12) - cfg.table_weight * (sink + lift)
    np.testing.assert_allclose(got, expect, rtol=1e-4, atol=1e-4)   # float32 vs float64
    off = dataclasses.replace(cfg, table_constraint=False)
    got_off = float(score(pose, model, model_n, scene, scene_n, valid, off, sigma_pos=sigma,
                          kappa=kappa))
    np.testing.assert_allclose(got_off, np.log(total / len(model) + 1e-12), rtol=1e-4)


def test_overlap_form_is_checked():
    with pytest.raises(ValueError, match="overlap_form"):
        prior.PriorConfig(overlap_form="dense")


def test_overlap_score_is_maximal_near_the_true_pose():
    mesh = _l_block()
    true = _pose(Rotation.from_euler("zyx", [0.7, 0.2, -0.1]), [0.0, 0.0, 0.05])
    view = _synthetic_view(mesh, true)
    surf = _surface(mesh, 300)
    cfg = prior.PriorConfig(table_constraint=False, n_scene_points=1024)
    pts, nrm, valid = prior.prepare_scene(view, key=jax.random.key(0), config=cfg)
    score = jax.jit(jax.vmap(lambda p: prior.overlap_score(p, surf.points, surf.normals, pts,
                                                           nrm, valid, cfg)))
    rng = np.random.default_rng(1)
    # Perturbations of 1-3 cm or 10-40 degrees, in random directions.
    trans = _unit(rng.normal(size=(40, 3))) * rng.uniform(0.01, 0.03, (40, 1))
    rots = Rotation.from_rotvec(_unit(rng.normal(size=(40, 3)))
                                * np.radians(rng.uniform(10, 40, (40, 1))))
    r0 = Rotation.from_quat(np.roll(true[3:], -1))
    moved = np.stack([_pose(r0, true[:3] + t) for t in trans]
                     + [_pose(r0 * r, true[:3]) for r in rots])
    s_true = float(score(true[None])[0])
    s_moved = np.asarray(score(moved))
    assert np.all(s_moved < s_true)
    grad = jax.jit(jax.grad(lambda p: prior.overlap_score(p, surf.points, surf.normals, pts,
                                                          nrm, valid, prior.PriorConfig())))(
        moved[0])
    assert np.all(np.isfinite(np.asarray(grad)))


def test_table_penalty_sinking_and_floating():
    mesh = _l_block()
    surf = _surface(mesh, 200)
    zmin = -float(mesh.bounds[0, 2])                      # lift that makes it rest on z = 0
    cfg = prior.PriorConfig()
    scene = (jnp.zeros((1, 3)), jnp.zeros((1, 3)), jnp.zeros((1,), bool))   # no overlap term

    score = jax.jit(prior.overlap_score, static_argnums=6)

    def pen(z, config=cfg):
        pose = jnp.array([0.0, 0.0, z, 1.0, 0.0, 0.0, 0.0])
        return -float(score(pose, surf.points, surf.normals, *scene, config) - np.log(1e-12))

    assert abs(pen(zmin)) < 1e-3                          # resting: no penalty
    assert pen(zmin - 0.01) > 10.0                        # sunk 1 cm
    assert pen(zmin + 0.01) > 10.0                        # floating 1 cm
    assert abs(pen(zmin + 0.01, dataclasses.replace(cfg, table_rest=False))) < 1e-3
    assert abs(pen(zmin - 0.01, dataclasses.replace(cfg, table_constraint=False))) < 1e-3


# ------------------------------------------------------------------ scene features


def test_gridded_density_matches_exact_kde():
    mesh = _l_block()
    pose = _pose(Rotation.from_euler("z", 0.3), [0.0, 0.0, 0.05])
    view = _synthetic_view(mesh, pose, n=40)
    cfg = prior.PriorConfig(table_constraint=False, n_scene_points=1024)
    pts, nrm, valid = prior.prepare_scene(view, key=jax.random.key(0), config=cfg)
    sigmas = jnp.array([0.008, 0.004])
    dens = jax.jit(prior.build_scene_density, static_argnums=4)(pts, nrm, valid, sigmas, 64)
    rng = np.random.default_rng(2)
    p, v = np.asarray(pts), np.asarray(valid)
    query = p[v][rng.choice(v.sum(), 40)] + rng.normal(scale=0.003, size=(40, 3))

    @jax.jit
    def lookup(q, dens, level):
        flat, w, inside = prior.density._corners((q - dens.lower[level]) / dens.cell[level],
                                         dens.grid_size)
        return (w[..., None] * dens.values[flat + level * 64**3]).sum(1)[:, 0], inside

    for level, sigma in enumerate(np.asarray(sigmas)):
        d2 = ((query[:, None] - p[None]) ** 2).sum(-1)
        exact = (np.exp(-d2 / (2 * sigma**2)) * v).sum(1) / v.sum()
        grid, inside = lookup(jnp.asarray(query, jnp.float32), dens, level)
        assert np.all(np.asarray(inside))
        assert float(dens.cell[level]) < 0.75 * sigma
        # Trilinear splat + interpolation at < 0.75 sigma spacing: a few percent.
        np.testing.assert_allclose(grid, exact, rtol=0.05, atol=0.02 * exact.max())


def test_gridded_score_tracks_exact_score():
    mesh = _l_block()
    true = _pose(Rotation.from_euler("zyx", [0.4, 0.1, 0.0]), [0.0, 0.0, 0.05])
    view = _synthetic_view(mesh, true, n=40)
    surf = _surface(mesh, 200)
    cfg = prior.PriorConfig(table_constraint=False, n_scene_points=1024)
    pts, nrm, valid = prior.prepare_scene(view, key=jax.random.key(0), config=cfg)
    nrm = jax.jit(prior.smooth_normals)(pts, nrm, valid, 0.008)
    sigma = 0.004
    dens = jax.jit(prior.build_scene_density, static_argnums=4)(pts, nrm, valid,
                                                               jnp.array([sigma]), 64)
    poses = jax.vmap(lambda k: se3.perturb(jnp.asarray(true), key=k, sigma_pos=0.006,
                                           sigma_rot=0.15))(jax.random.split(jax.random.key(3),
                                                                             64))
    sup = surf.points
    exact_fn = jax.jit(jax.vmap(lambda p, k: prior.overlap._score(p, surf.points, surf.normals, pts,
                                                          nrm, valid, sigma, k, cfg, sup),
                                (0, None)))
    grid_fn = jax.jit(jax.vmap(lambda p, k: prior.density._grid_score(p, surf.points, surf.normals,
                                                              dens, 0, k, cfg, sup), (0, None)))
    for kappa in (0.0, 8.0):
        exact, grid = exact_fn(poses, kappa), grid_fn(poses, kappa)
        exact, grid = np.asarray(exact), np.asarray(grid)
        # Without the normal kernel the grid is the same KDE up to interpolation; with it,
        # the local-mean-normal approximation keeps the ranking of poses.
        if kappa == 0.0:
            np.testing.assert_allclose(grid, exact, atol=0.03)
        assert np.corrcoef(grid, exact)[0, 1] > 0.95


def test_smooth_normals_matches_brute_force_pca():
    rng = np.random.default_rng(4)
    pts = rng.uniform(-0.02, 0.02, (30, 3)).astype(np.float32)
    pts[:, 2] = 0.1 * pts[:, 0] + rng.normal(scale=0.0005, size=30)   # a tilted plane
    noisy = _unit(np.array([-0.1, 0.0, 1.0]) + rng.normal(scale=0.3, size=(30, 3)))
    valid = np.ones(30, bool)
    valid[3] = False
    radius = 0.01
    got = np.asarray(jax.jit(prior.smooth_normals)(
        jnp.asarray(pts), jnp.asarray(noisy, jnp.float32), jnp.asarray(valid), radius))
    for i in range(30):
        if not valid[i]:
            assert np.all(got[i] == 0)
            continue
        w = np.array([np.exp(-np.sum((pts[i] - pts[j]) ** 2) / (2 * radius**2))
                      if valid[j] and noisy[i] @ noisy[j] > 0 else 0.0 for j in range(30)])
        mu = (w[:, None] * pts).sum(0) / w.sum()
        cov = ((w[:, None, None] * np.einsum("ni,nj->nij", pts - mu, pts - mu)).sum(0)
               / w.sum())
        n = np.linalg.eigh(cov)[1][:, 0]
        n = n if n @ noisy[i] > 0 else -n
        np.testing.assert_allclose(got[i], n, atol=2e-3)   # float32 covariance of mm offsets
    plane = _unit(np.array([-0.1, 0.0, 1.0]))
    assert np.median(np.abs(got[valid] @ plane)) > 0.999


def test_principal_directions_on_a_cylinder():
    rng = np.random.default_rng(5)
    theta, z = rng.uniform(0, 2 * np.pi, 400), rng.uniform(0, 0.1, 400)
    pts = np.stack([0.04 * np.cos(theta), 0.04 * np.sin(theta), z], 1).astype(np.float32)
    nrm = np.stack([np.cos(theta), np.sin(theta), 0 * z], 1).astype(np.float32)
    dirs, aniso = jax.jit(prior.principal_directions)(jnp.asarray(pts), jnp.asarray(nrm),
                                                      jnp.ones(400, bool), 0.015)
    dirs, aniso = np.asarray(dirs), np.asarray(aniso)
    # Normals change around the axis, not along it: the direction is the circumference.
    circ = np.stack([-np.sin(theta), np.cos(theta), 0 * z], 1)
    assert np.median(np.abs((dirs * circ).sum(1))) > 0.99
    assert np.median(aniso) > 0.9


def test_prepare_scene_keeps_usable_points_only():
    rng = np.random.default_rng(6)
    n = 500
    pts = rng.uniform(-0.1, 0.1, (n, 3)).astype(np.float32)
    pts[:100, 2] = 0.001                                     # on the table
    valid = rng.random(n) < 0.8
    nrm = np.tile([0, 0, 1.0], (n, 1)).astype(np.float32)
    pts[7] = np.nan                                          # a stray NaN return
    view = DepthView(origin=jnp.zeros(3), points=jnp.asarray(pts), normals=jnp.asarray(nrm),
                     valid=jnp.asarray(valid))
    cfg = prior.PriorConfig(n_scene_points=256)
    usable = valid & (pts[:, 2] > cfg.table_crop) & np.isfinite(pts).all(1)
    sp, _, sv = prior.prepare_scene(view, key=jax.random.key(1), config=cfg)
    sp, sv = np.asarray(sp), np.asarray(sv)
    k = int(sv.sum())
    assert k == min(256, usable.sum()) and np.all(sv[:k])
    chosen = {tuple(p) for p in sp[:k]}
    assert len(chosen) == k                                  # without replacement
    assert chosen <= {tuple(p) for p in pts[usable]}
    big = dataclasses.replace(cfg, n_scene_points=n)
    _, _, sv_all = prior.prepare_scene(view, key=jax.random.key(1), config=big)
    assert int(np.asarray(sv_all).sum()) == usable.sum()


# ------------------------------------------------------------------------ sampler


def test_refinement_climbs_the_score():
    mesh = _l_block()
    true = _pose(Rotation.from_euler("zyx", [1.1, 0.0, 0.0]), [0.01, 0.0, 0.05])
    surf, view = _surface(mesh, 200), _synthetic_view(mesh, true, n=40)
    cfg = prior.PriorConfig(table_constraint=False, n_scene_points=1024, n_levels=1,
                            refine_steps=30, grid_size=48)
    pts, nrm, valid = prior.prepare_scene(view, key=jax.random.key(0), config=cfg)
    ext = prior.object_extent_of(surf.points)

    @jax.jit
    def run(start):
        dens = prior.build_scene_density(pts, nrm, valid, jnp.array([cfg.sigma_pos_end]) * ext,
                                         cfg.grid_size)
        refined = prior.sampler._refine(start, surf.points, surf.normals, dens, ext, cfg,
                                        surf.points)

        def s(p):
            return jax.vmap(lambda q: prior.density._grid_score(q, surf.points, surf.normals,
                                                                dens, 0, cfg.kappa_end, cfg,
                                                                surf.points))(p)

        return refined, s(start), s(refined)

    start = jax.vmap(lambda k: se3.perturb(jnp.asarray(true), key=k, sigma_pos=0.004,
                                           sigma_rot=0.08))(jax.random.split(jax.random.key(2),
                                                                             16))
    refined, before, after = run(start)
    before, after = np.asarray(before), np.asarray(after)
    # Never lower (up to the rounding of renormalising the quaternion), mostly higher.
    assert np.all(after >= before - 1e-5) and np.mean(after - before) > 0.05
    err0 = np.asarray(se3.pose_error(start, jnp.asarray(true))[0])
    err1 = np.asarray(se3.pose_error(refined, jnp.asarray(true))[0])
    assert np.mean(err1) < np.mean(err0)


def test_score_poses_gives_other_poses_the_samplers_final_score():
    """``score_poses`` with the sampler's key: its own chains get their final scores back, the
    exact eq. 1 score (``overlap_score``, no scene->model term here) of the same model-point
    subset, and poses off the object score lower."""
    mesh = _l_block()
    true = _pose(Rotation.from_euler("zyx", [0.4, 0.0, 0.0]), [0.0, 0.01, 0.05])
    surf, view = _surface(mesh, 200), _synthetic_view(mesh, true, n=40)
    cfg = prior.PriorConfig(table_constraint=False, n_chains=16, n_steps=40, grid_size=32,
                            explain_weight=0.0, n_score_points=64)
    key = jax.random.key(5)
    sample = prior.sample_prior(surf, view, key=key, config=cfg)
    again = prior.score_poses(surf, view, sample.poses, key=key, config=cfg)
    np.testing.assert_allclose(np.asarray(again), np.asarray(sample.log_score), atol=1e-4)
    best = int(np.argmax(np.asarray(sample.log_score)))
    off = np.asarray(sample.poses)[best:best + 1].copy()
    off[:, :3] += [0.03, 0.0, 0.0]
    assert float(prior.score_poses(surf, view, off, key=key, config=cfg)[0]) \
        < float(sample.log_score[best]) - 0.1
    with pytest.raises(ValueError, match="poses"):
        prior.score_poses(surf, view, np.zeros((3, 6)), key=key, config=cfg)


def test_bad_config_and_inputs_raise():
    for field, value in (("n_chains", 0), ("p_jump", 1.5), ("sigma_pos_end", -0.1),
                         ("grid_size", 2), ("refine_steps", -1), ("kappa_end", float("nan")),
                         ("n_steps", 2.5), ("explain_weight", -1.0), ("explain_points", 0),
                         ("explain_disc", 0.0), ("explain_grid", 3),
                         ("explain_margin", float("inf"))):
        with pytest.raises(ValueError, match=field):
            prior.PriorConfig(**{field: value})
    mesh = _l_block()
    surf = _surface(mesh, 50)
    view = _synthetic_view(mesh, _pose(Rotation.identity(), [0, 0, 0.05]), n=8)
    empty = DepthView(origin=view.origin, points=view.points, normals=view.normals,
                      valid=jnp.zeros_like(view.valid))
    with pytest.raises(ValueError, match="usable scene points"):
        prior.sample_prior(surf, empty, key=jax.random.key(0))
    with pytest.raises(ValueError, match="surface"):
        prior.sample_prior(SurfaceModel(points=surf.points[:, :2], normals=surf.normals),
                           view, key=jax.random.key(0))
    with pytest.raises(ValueError, match="view"):
        prior.sample_prior(surf, DepthView(origin=view.origin, points=view.points[:, :2],
                                           normals=view.normals, valid=view.valid),
                           key=jax.random.key(0))


# ------------------------------------------------------------------ default scene

# Small enough for CI; the mug's yaw is free under eq. 1 (its handle is hidden), so covering
# the true yaw within 15 degrees needs ~100 chains on the upright, table-resting mode. The
# refinement has its own test; leaving it out here saves its compilation.
_DEFAULT = prior.PriorConfig(n_chains=192, n_steps=80, refine_steps=0)


@pytest.mark.usefixtures("optimised")  # runs long at the CPU defaults
def test_default_scene_prior_contains_the_true_pose():
    from nbpe import objects, scene, sensing

    sc = scene.default_scene()
    model = scene.build_model(sc)
    surf = objects.sample_surface(sc.load_object(), 200, seed=0)
    true = jnp.asarray(sc.object_pose, jnp.float32)
    for seed in range(3):
        view = sensing.capture(sc, model, key=jax.random.key(seed))
        smp = prior.sample_prior(surf, view, key=jax.random.key(seed), config=_DEFAULT)
        h = _DEFAULT.n_chains
        assert smp.poses.shape == (h, 7) and smp.log_score.shape == (h,)
        assert np.all(np.isfinite(np.asarray(smp.poses)))
        np.testing.assert_allclose(np.linalg.norm(np.asarray(smp.poses[:, 3:]), axis=1), 1.0,
                                   atol=1e-5)
        score, acc = np.asarray(smp.log_score), np.asarray(smp.accepted)
        assert not np.any(np.isnan(score)) and acc[np.argmax(score)]
        np.testing.assert_array_equal(
            acc, score >= score.max() + np.float32(np.log(_DEFAULT.reject_ratio)))
        lw = np.asarray(prior.prior_log_weights(smp))
        assert np.all(lw[~acc] == -np.inf) and np.all(lw[acc] == score[acc])
        dp, dr = se3.pose_error(smp.poses, true[None])
        hit = (np.asarray(dp) < 0.01) & (np.degrees(np.asarray(dr)) < 15.0)
        assert np.any(hit & acc), f"seed {seed}"
        if seed == 0:
            again = prior.sample_prior(surf, view, key=jax.random.key(seed), config=_DEFAULT)
            np.testing.assert_array_equal(np.asarray(again.poses), np.asarray(smp.poses))


@pytest.mark.usefixtures("optimised")  # runs long at the CPU defaults
def test_default_scene_eq1_does_not_tell_hidden_handle_angles_apart():
    """Eq. 1 scores only the visible surface: turning the mug about its axis while its handle
    stays hidden changes the score little, and no handle angle scores far above the true one.
    (Weights that tell hidden angles apart would be over-confident: the view has no evidence.)"""
    from nbpe import objects, scene, sensing

    sc = scene.default_scene()
    model = scene.build_model(sc)
    surf = objects.sample_surface(sc.load_object(), 300, seed=0)
    cfg = prior.PriorConfig()
    extent = float(prior.object_extent_of(surf.points))
    yaws = np.radians(np.arange(-180.0, 180.0, 10.0))
    poses = jnp.asarray([[0, 0, 0, np.cos(y / 2), 0, 0, np.sin(y / 2)] for y in yaws],
                        jnp.float32)
    hidden = np.abs(np.degrees(yaws)) <= 20.0
    true = int(np.argmin(np.abs(yaws)))
    for seed in (0, 1):
        view = sensing.capture(sc, model, key=jax.random.key(seed))
        pts, nrm, valid = prior.prepare_scene(view, key=jax.random.key(seed), config=cfg)
        nrm = prior.smooth_normals(pts, nrm, valid, cfg.normal_radius * extent)
        score = np.asarray(jax.vmap(prior.overlap_score, in_axes=(0,) + (None,) * 6)(
            poses, surf.points, surf.normals, pts, nrm, valid, cfg))
        assert np.all(np.isfinite(score))
        assert np.ptp(score[hidden]) < 0.5, score[hidden]
        assert score[true] > score.max() - 0.5, (score[true], score.max())


# ------------------------------------------------------------- the scene->model term


def test_surfel_distance_matches_brute_force():
    rng = np.random.default_rng(3)
    pts = rng.normal(scale=0.02, size=(7, 3)).astype(np.float32)
    nrm = _unit(rng.normal(size=(7, 3))).astype(np.float32)
    q = rng.normal(scale=0.03, size=(40, 3)).astype(np.float32)
    radius = 0.006
    got = np.asarray(prior.surfel_distance(jnp.asarray(q), jnp.asarray(pts), jnp.asarray(nrm),
                                           radius))
    want = np.empty(len(q))
    for k, y in enumerate(q.astype(np.float64)):
        best = np.inf
        for a, n in zip(pts.astype(np.float64), nrm.astype(np.float64), strict=True):
            h = np.dot(n, y - a)
            t = np.linalg.norm((y - a) - h * n)
            best = min(best, np.hypot(h, max(0.0, t - radius)))
        want[k] = best
    np.testing.assert_allclose(got, want, atol=2e-5)
    # A point in a disc's plane within its radius is on the surface.
    on = pts[:1] + 0.5 * radius * _unit(np.cross(nrm[:1], [[0.0, 0.0, 1.0]]))
    assert float(prior.surfel_distance(jnp.asarray(on, jnp.float32), jnp.asarray(pts),
                                       jnp.asarray(nrm), radius)[0]) < 1e-4


def test_model_field_tracks_the_exact_surfel_distance():
    from nbpe import objects

    surf = objects.sample_surface(objects.load_object("mug"), 300, seed=0)
    radius = prior.surfel_radius(surf.points)
    field = prior.build_model_field(surf.points, surf.normals, radius, 0.04, 64)
    rng = np.random.default_rng(0)
    near = np.asarray(surf.points) + rng.normal(scale=0.01, size=(300, 3))
    far = np.asarray(surf.points) + [0.3, 0.0, 0.0]  # outside the lattice
    q = jnp.asarray(np.concatenate([near, far]), jnp.float32)
    exact = np.asarray(prior.surfel_distance(q, surf.points, surf.normals, radius))
    grid = np.asarray(prior.explain._field_distance(q, field))
    # Trilinear interpolation on ~3 mm cells: about a millimetre where it matters (near the
    # surface); outside the lattice the distance to it is added (an upper bound, by the
    # triangle inequality), so far points stay far.
    close = exact[:300] < 0.01
    assert np.percentile(np.abs(grid[:300][close] - exact[:300][close]), 90) < 1e-3
    assert np.all(exact[300:] > 0.1) and np.all(grid[300:] >= exact[300:] - 1e-3)


def _mug_view(occlusion, seed):
    import pathlib
    import sys

    from nbpe import objects, scene, sensing

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))
    import _sweep

    sc = _sweep.make_scene(object="mug", occlusion=occlusion)
    view = sensing.capture(sc, scene.build_model(sc), key=jax.random.key(seed))
    return sc, objects.sample_surface(sc.load_object(), 300, seed=seed), view


def test_explained_fraction_sees_the_visible_handle_only():
    """With the handle in view, turning the mug about its axis leaves the observed handle
    unexplained; with it hidden, the turned poses explain the view as well as the true one."""
    cfg = prior.PriorConfig()
    yaws = np.radians([0.0, 45.0, 90.0, 135.0, 180.0, -90.0])
    poses = jnp.asarray([[0, 0, 0, np.cos(y / 2), 0, 0, np.sin(y / 2)] for y in yaws],
                        jnp.float32)
    for occlusion in ("none", "full"):
        _, surf, view = _mug_view(occlusion, 0)
        pts, _, valid = prior.prepare_scene(view, key=jax.random.key(0), config=cfg)
        frac = np.asarray(jax.vmap(prior.explained_fraction, in_axes=(0,) + (None,) * 5)(
            poses, surf.points, surf.normals, pts, valid, cfg))
        assert frac[0] > 0.97, frac
        if occlusion == "none":
            assert np.all(frac[1:] < frac[0] - 0.05), frac
        else:
            assert np.all(frac[1:] > frac[0] - 0.02), frac
        # The lattice copy the chains use agrees with the exact fraction.
        ext = prior.object_extent_of(surf.points)
        field = prior.build_model_field(surf.points, surf.normals,
                                        prior.surfel_radius(surf.points, cfg),
                                        cfg.explain_margin + 0.03, cfg.explain_grid)
        sigma = cfg.sigma_pos_end * ext
        grid = np.asarray(jax.vmap(prior.explain._explained, in_axes=(0,) + (None,) * 5)(
            poses, pts, valid, field, sigma, cfg.explain_margin))
        np.testing.assert_allclose(grid, frac, atol=0.02)
    # Points nothing can explain (clutter) lower every pose's fraction by the same share.
    clutter = jnp.concatenate([pts, pts[:200] + jnp.asarray([0.0, 0.3, 0.0])])
    cvalid = jnp.concatenate([valid, valid[:200]])
    with_clutter = np.asarray(jax.vmap(prior.explained_fraction, in_axes=(0,) + (None,) * 5)(
        poses, surf.points, surf.normals, clutter, cvalid, cfg))
    share = float(jnp.sum(valid) / (jnp.sum(valid) + jnp.sum(valid[:200])))
    np.testing.assert_allclose(with_clutter, frac * share, atol=1e-4)


def test_the_scene_term_lets_the_prior_find_a_visible_handle():
    """The mug with its handle facing the camera, the scene->model term on (the default):
    chains find the handle where it is, and every upright chain on the mug's spot that turns
    the handle away (> 45 deg; behind the body, leaving the observed handle unexplained)
    scores below the best of them."""
    assert _DEFAULT.explain_weight > 0
    true = jnp.asarray([0, 0, 0, 1.0, 0, 0, 0], jnp.float32)
    for seed in (0, 1):
        _, surf, view = _mug_view("none", seed)
        smp = prior.sample_prior(surf, view, key=jax.random.key(seed), config=_DEFAULT)
        dp, dr = (np.asarray(v) for v in se3.pose_error(smp.poses, true[None]))
        score, acc = np.asarray(smp.log_score), np.asarray(smp.accepted)
        hit = (dp < 0.01) & (np.degrees(dr) < 15.0) & acc
        assert np.any(hit), f"seed {seed}"
        up = np.abs(np.asarray(se3.quat_to_mat(smp.poses[:, 3:]))[:, 2, 2]) > 0.95
        turned = up & (dp < 0.02) & (np.degrees(dr) > 45.0)
        if np.any(turned):
            assert score[hit].max() > score[turned].max(), f"seed {seed}"
