"""Primitives and candidate generation: shapes, validity re-checked with MuJoCo and numpy."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nbpe import actions, robot, se3
from nbpe.occupancy import GridSpec

BASE = (0.0, -0.55, 0.0, 1.0, 0.0, 0.0, 0.0)
# One xdist group with tests/test_determinism.py (its file alone sorts last; conftest.py).
XDIST_GROUP = "actions"
# One small static configuration for every sampling test, so the sampler compiles once.
CFG = actions.ActionConfig(n_waypoints=8, ik_iters_first=40, ik_iters=5)
N = 48
SPEC = GridSpec.from_bounds((-0.12, -0.12, 0.0), (0.12, 0.12, 0.16), 0.02)


def _rot(x, pose=True):
    """scipy Rotation of a [7] pose's quaternion, or of a wxyz quaternion (pose=False)."""
    q = np.asarray(x, np.float64)[3:] if pose else np.asarray(x, np.float64)
    return Rotation.from_quat(q[[1, 2, 3, 0]])


_tools = jax.jit(jax.vmap(actions.tool_point, in_axes=(None, None, 0, None)),
                 static_argnums=3)
_centers = jax.jit(jax.vmap(robot.sphere_centers, in_axes=(None, 0, 0)))
_hand0 = jax.jit(robot.hand_posture)
_apply = jax.jit(jax.vmap(lambda w, tl: se3.pose_apply(w, tl[None])[:, 0]))


def _grids():
    """A mug-sized blob: likely occupied core, uncertain shell; the camera saw the front."""
    c = np.asarray(SPEC.cell_centers())
    r = np.hypot(c[:, 0], c[:, 1])
    post = np.where((r < 0.04) & (c[:, 2] < 0.1), 0.9,
                    np.where((r < 0.07) & (c[:, 2] < 0.12), 0.4, 0.02)).astype(np.float32)
    seen = (r < 0.04) & (c[:, 2] < 0.1) & (c[:, 1] < -0.02)
    measured = np.where(seen, 2.0, 0.0).astype(np.float32)
    return post, measured


def test_primitive_names_and_config_validation():
    assert actions.PRIMITIVES == ("spring", "grasp", "poke")
    assert [actions.primitive_id(p) for p in actions.PRIMITIVES] == [robot.SPRING, robot.GRASP,
                                                                     robot.POKE]
    with pytest.raises(ValueError, match="primitive"):
        actions.primitive_id("slap")
    bad = [dict(n_waypoints=1), dict(standoff=-0.1), dict(close_fraction=0.0),
           dict(aim_fraction=1.5), dict(min_elevation=2.0), dict(primitives=()),
           dict(primitives=("spring", "spring")), dict(primitives=("wave",)), dict(ik_iters=0),
           dict(occupied_threshold=1.0), dict(sweep_directions=0), dict(oversample=0),
           dict(sweep_directions=2.0)]
    for kwargs in bad:
        with pytest.raises(ValueError, match="ActionConfig|primitive"):
            actions.ActionConfig(**kwargs)
    hash(CFG)  # static jit argument


def test_tool_points_follow_the_mjcf(model, geom, params):
    def tool(p):
        return _tools(geom, params, jnp.asarray([p]), CFG)[0]

    # poke: the index tip site (end of the distal capsule axis) plus the capsule radius, in the
    # hand frame, with the hand in the poke posture (read back from MuJoCo).
    idx = robot.robot_index(model)
    data = mujoco.MjData(model)
    data.qpos[list(idx.hand_qpos)] = np.asarray(params.q_poke)
    mujoco.mj_kinematics(model, data)
    site = idx.tip_sites[robot.FINGER_TIPS.index("index_tip")]
    rot = data.xmat[idx.wrist_body].reshape(3, 3)
    tip = rot.T @ (data.site_xpos[site] - data.xpos[idx.wrist_body])
    radius = model.geom_size[model.geom(robot.PREFIX + "index_distal").id, 0]
    np.testing.assert_allclose(tool(robot.POKE), tip + np.array([0, 0, radius]), atol=1e-5)
    # spring: on the back of the palm box (the hand's most -x surface); grasp: in front of the
    # palm by grasp_depth, same centroid otherwise.
    palm_half = model.geom_size[model.geom(robot.PREFIX + "palm").id, 0]
    spring, grasp = np.asarray(tool(robot.SPRING)), np.asarray(tool(robot.GRASP))
    assert abs(spring[0] + palm_half) < 1e-6
    assert grasp[0] >= palm_half + CFG.grasp_depth - 1e-6
    np.testing.assert_allclose(spring[1:], grasp[1:], atol=1e-6)


def test_build_actions_paths(geom, params):
    # N actions (the three below, repeated) with a free grid: the same compiled function as
    # sample_candidates in this file.
    reps = N // 3
    target = jnp.tile(jnp.array([[0.0, 0.0, 0.08], [0.02, -0.01, 0.1], [0.0, 0.01, 0.12]]),
                      (reps, 1))
    approach = jnp.tile(jnp.array([[0.0, 0.5, -1.0], [0.0, 0.0, -1.0], [0.3, 0.6, -0.5]]),
                        (reps, 1))
    prim = jnp.tile(jnp.arange(3), reps)
    free = np.full(SPEC.num_cells, -2.0, np.float32)
    # The paths as planned: the first one's hand nears the table (the hold has its own test).
    kw = dict(config=dataclasses.replace(CFG, hold_at_table=False), measured_log_odds=free,
              spec=SPEC)
    a0 = actions.build_actions(geom, params, prim, target, approach, jnp.zeros(N), **kw)
    a1 = actions.build_actions(geom, params, prim, target, approach, jnp.full(N, 0.7), **kw)
    d = np.asarray(approach / jnp.linalg.norm(approach, axis=-1, keepdims=True))
    tools = _tools(geom, params, prim, CFG)
    s = np.linspace(-CFG.standoff, CFG.through, CFG.n_waypoints)
    all_pts = np.asarray(_apply(a0.wrist, tools))  # [N, T, 3]
    for k in range(3):
        pts = all_pts[k]
        np.testing.assert_allclose(pts, target[k] + s[:, None] * d[k], atol=1e-5)
        # The primitive's leading direction points along the approach, for every roll
        # (rotations checked with scipy).
        lead = np.asarray(actions.lead_direction(k))
        for acts in (a0, a1):
            np.testing.assert_allclose(_rot(acts.wrist[k, 0]).apply(lead), d[k], atol=1e-5)
            np.testing.assert_allclose(acts.wrist[k, :, 3:], acts.wrist[k, :1, 3:].repeat(8, 0),
                                       atol=1e-6)
        # Roll rotates the hand about the approach axis.
        rolled = Rotation.from_rotvec(0.7 * d[k]) * _rot(a0.wrist[k, 0])
        assert (rolled.inv() * _rot(a1.wrist[k, 0])).magnitude() < 1e-5
    np.testing.assert_array_equal(a0.sigma[0], 0.0)
    np.testing.assert_array_equal(a0.sigma[2], 0.0)
    assert float(a0.sigma[1, 0]) == 0.0 and float(a0.sigma[1, -1]) == 1.0
    assert bool(jnp.all(jnp.diff(a0.sigma[1]) >= 0))
    with pytest.raises(ValueError, match="together"):
        actions.build_actions(geom, params, prim, target, approach, jnp.zeros(N), config=CFG,
                              spec=SPEC)


def _arm_low(model, data, idx, arm_geoms, q_arm) -> float:
    """The lowest point (m) of the arm's MuJoCo link geoms (capsules, boxes) at ``q_arm``."""
    data.qpos[list(idx.arm_qpos)] = np.asarray(q_arm)
    mujoco.mj_kinematics(model, data)
    low = np.inf
    for g in arm_geoms:
        zaxis = data.geom_xmat[g].reshape(3, 3)[2]  # z components of the geom's axes
        size = model.geom_size[g]
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            low = min(low, data.geom_xpos[g][2] - abs(zaxis[2]) * size[1] - size[0])
        else:
            low = min(low, data.geom_xpos[g][2] - np.abs(zaxis) @ size[:3])
    return float(low)


def _brute_force_validity(model, geom, params, acts, measured):
    """Recompute every validity condition with MuJoCo kinematics and numpy (slack 1e-5 so
    float32-vs-float64 boundary cases do not flip). Returns (surely_valid, surely_invalid)."""
    idx = robot.robot_index(model)
    data = mujoco.MjData(model)
    p_occ = 1.0 / (1.0 + np.exp(-measured))
    lo, hi = np.asarray(geom.arm_lower), np.asarray(geom.arm_upper)
    sure_ok, sure_bad = [], []
    wrist = np.asarray(acts.wrist, np.float64)
    q_hand0 = _hand0(params, acts.primitive, acts.sigma[:, 0])
    centers = np.asarray(_centers(geom, acts.q_arm[:, 0], q_hand0))
    radii = np.asarray(geom.sphere_radius)
    offs = np.concatenate([np.zeros((1, 3)), np.eye(3), -np.eye(3)])
    arm_geoms = [model.geom(robot.PREFIX + f"lwr_link{i}").id for i in range(1, 8)]
    for a in range(acts.primitive.shape[0]):
        errs = []
        for t in range(acts.q_arm.shape[1]):
            data.qpos[list(idx.arm_qpos)] = np.asarray(acts.q_arm[a, t])
            mujoco.mj_kinematics(model, data)
            pe = np.linalg.norm(data.xpos[idx.wrist_body] - wrist[a, t, :3])
            re = (_rot(data.xquat[idx.wrist_body], pose=False).inv() * _rot(wrist[a, t])
                  ).magnitude()
            errs.append((pe / 1e-3, re / math.radians(1.0)))
        worst = np.max(errs)
        # Arm links outside the sphere model: lowest point of each capsule / box at t = 0.
        arm_low = _arm_low(model, data, idx, arm_geoms, acts.q_arm[a, 0])
        q = np.asarray(acts.q_arm[a])
        limits = np.all((q >= lo - 1e-6) & (q <= hi + 1e-6))
        table = min(np.min(centers[a, :, 2] - radii), arm_low) - (CFG.table_z +
                                                                    CFG.table_clearance)
        probes = centers[a][:, None, :] + radii[:, None, None] * offs
        ijk = np.floor((probes - np.asarray(SPEC.lower)) / SPEC.cell).astype(int)
        inside = np.all((ijk >= 0) & (ijk < np.asarray(SPEC.shape)), axis=-1)
        flat = (ijk[..., 0] * SPEC.shape[1] + ijk[..., 1]) * SPEC.shape[2] + ijk[..., 2]
        seen = inside & (p_occ[np.where(inside, flat, 0)] > CFG.occupied_threshold)
        sure_ok.append(worst < 1 - 1e-2 and limits and table > 1e-5 and not seen.any())
        sure_bad.append(worst > 1 + 1e-2 or not limits or table < -1e-5 or seen.any())
    return np.asarray(sure_ok), np.asarray(sure_bad)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_candidates_shapes_and_validity(model, geom, params, seed):
    post, measured = _grids()
    acts = actions.sample_candidates(geom, params, key=jax.random.key(seed), n=N,
                                     posterior=post, measured_log_odds=measured, spec=SPEC,
                                     config=CFG)
    t = CFG.n_waypoints
    assert acts.primitive.shape == (N,) and acts.valid.shape == (N,)
    assert acts.wrist.shape == (N, t, 7) and acts.q_arm.shape == (N, t, 7)
    assert acts.sigma.shape == (N, t)
    assert acts.valid.dtype == jnp.bool_
    np.testing.assert_array_equal(np.bincount(np.asarray(acts.primitive), minlength=3), [16] * 3)
    for leaf in (acts.wrist, acts.q_arm, acts.sigma):
        assert bool(jnp.all(jnp.isfinite(leaf)))
    np.testing.assert_allclose(jnp.linalg.norm(acts.wrist[..., 3:], axis=-1), 1.0, atol=1e-5)
    assert 0.1 <= float(jnp.mean(acts.valid)) < 1.0
    # The tool point moves on a straight line, downwards or sideways (upper hemisphere), as
    # planned before any hold at the table (the same draws: the hold comes after sampling).
    planned = actions.sample_candidates(geom, params, key=jax.random.key(seed), n=N,
                                        posterior=post, measured_log_odds=measured, spec=SPEC,
                                        config=dataclasses.replace(CFG, hold_at_table=False))
    # A hold can only make valid a path that failed IK or its limits past the hold.
    assert not np.any(np.asarray(planned.valid) & ~np.asarray(acts.valid))
    tools = _tools(geom, params, acts.primitive, CFG)
    pts = np.asarray(_apply(planned.wrist, tools))
    step = np.diff(pts, axis=1)
    np.testing.assert_allclose(step, step[:, :1].repeat(t - 1, 1), atol=1e-5)
    length = (CFG.standoff + CFG.through) / (t - 1)
    np.testing.assert_allclose(np.linalg.norm(step, axis=-1), length, rtol=1e-4)
    assert np.all(step[:, 0, 2] <= -math.sin(CFG.min_elevation) * length + 1e-6)
    # Every validity condition, recomputed independently.
    sure_ok, sure_bad = _brute_force_validity(model, geom, params, acts, measured)
    valid = np.asarray(acts.valid)
    assert not np.any(valid & sure_bad)
    assert not np.any(~valid & sure_ok)


def _lowest_points(model, geom, params, acts, a):
    """``[T]`` per waypoint of action ``a``: the lowest sphere bottom (the sphere model) and
    the lowest point of the arm's MuJoCo link geoms (capsules, boxes; MuJoCo's kinematics)."""
    idx = robot.robot_index(model)
    data = mujoco.MjData(model)
    arm_geoms = [model.geom(robot.PREFIX + f"lwr_link{i}").id for i in range(1, 8)]
    q_hand = _hand0(params, jnp.broadcast_to(acts.primitive[a], acts.sigma[a].shape), acts.sigma[a])
    centers = np.asarray(_centers(geom, acts.q_arm[a], q_hand))
    spheres = np.min(centers[..., 2] - np.asarray(geom.sphere_radius), axis=-1)
    arm = [_arm_low(model, data, idx, arm_geoms, acts.q_arm[a, t])
           for t in range(acts.q_arm.shape[1])]
    return spheres, np.asarray(arm)


def test_paths_are_held_above_the_table(model, geom, params):
    """Straight down through targets at and below the table top: the planned paths reach into
    it; held ones stop at their last waypoint clear of it by ``table_clearance`` and stay
    there, equal to the plan before; a path high above the table is not held."""
    reps = N // 3
    target = jnp.tile(jnp.array([[0.0, 0.0, 0.005], [0.05, 0.0, -0.02], [0.0, 0.0, 0.4]]),
                      (reps, 1))
    approach = jnp.tile(jnp.array([[0.0, 0.2, -1.0], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0]]),
                        (reps, 1))
    prim = jnp.arange(N) % 3
    roll = jnp.zeros(N)
    held = actions.build_actions(geom, params, prim, target, approach, roll, config=CFG)
    planned = actions.build_actions(geom, params, prim, target, approach, roll,
                                    config=dataclasses.replace(CFG, hold_at_table=False))
    assert not np.any(np.asarray(planned.valid) & ~np.asarray(held.valid))
    floor = CFG.table_z + CFG.table_clearance
    t_n = CFG.n_waypoints
    n_held = 0
    for a in range(6):
        if not bool(held.valid[a]):
            continue
        spheres, arm = _lowest_points(model, geom, params, planned, a)
        low = np.minimum(spheres, arm)
        # The first waypoint the plan brings within the clearance (arm points bound the
        # MuJoCo capsules: a small slack for their rounding).
        h = int(np.argmax(low < floor - 1e-4)) if np.any(low < floor - 1e-4) else t_n
        if a % 3 == 2:
            assert h == t_n  # high above the table
        if h == t_n:
            for x, y in ((held.q_arm, planned.q_arm), (held.sigma, planned.sigma),
                         (held.wrist, planned.wrist)):
                np.testing.assert_allclose(x[a], y[a], atol=1e-6)
            continue
        n_held += 1
        assert h >= 1
        k = int(np.argmax([np.allclose(held.q_arm[a, t], held.q_arm[a, -1], atol=1e-7)
                           for t in range(t_n)]))
        assert h - 3 <= k <= h  # held from about where the plan first nears the table
        for x, y in ((held.q_arm, planned.q_arm), (held.sigma, planned.sigma),
                     (held.wrist, planned.wrist)):
            np.testing.assert_allclose(x[a, :k + 1], y[a, :k + 1], atol=1e-6)
            np.testing.assert_allclose(x[a, k:], np.broadcast_to(x[a, k], x[a, k:].shape),
                                       atol=1e-7)
        spheres_h, arm_h = _lowest_points(model, geom, params, held, a)
        assert np.all(spheres_h >= floor - 1e-5) and np.all(arm_h >= floor - 1e-3)
        assert low.min() < CFG.table_z  # the plan went into the table
    assert n_held >= 2


def test_candidates_determinism_and_seen_occupied(geom, params):
    post, measured = _grids()
    kw = dict(n=N, posterior=post, spec=SPEC, config=CFG)
    a = actions.sample_candidates(geom, params, key=jax.random.key(7), measured_log_odds=measured,
                                  **kw)
    b = actions.sample_candidates(geom, params, key=jax.random.key(7), measured_log_odds=measured,
                                  **kw)
    c = actions.sample_candidates(geom, params, key=jax.random.key(8), measured_log_odds=measured,
                                  **kw)
    np.testing.assert_array_equal(a.wrist, b.wrist)
    assert not np.allclose(a.wrist, c.wrist)
    # A camera that saw every cell occupied leaves only pre-action poses entirely outside the
    # grid (unknown space), and never more than a grid that saw less.
    full = np.full(SPEC.num_cells, 3.0, np.float32)
    d = actions.sample_candidates(geom, params, key=jax.random.key(7), measured_log_odds=full, **kw)
    np.testing.assert_array_equal(d.wrist, a.wrist)
    assert not np.any(np.asarray(d.valid) & ~np.asarray(a.valid))
    centers = _centers(geom, d.q_arm[:, 0], _hand0(params, d.primitive, d.sigma[:, 0]))
    # The rule probes each sphere's centre and its 6 axis extremes.
    offs = np.concatenate([np.zeros((1, 3)), np.eye(3), -np.eye(3)])
    probes = np.asarray(centers)[:, :, None] + np.asarray(geom.sphere_radius)[:, None, None] * offs
    inside = np.all((probes >= np.asarray(SPEC.lower)) & (probes < np.asarray(SPEC.upper)), -1)
    assert not np.any(np.asarray(d.valid) & inside.any(axis=(1, 2)))
    assert np.sum(np.asarray(d.valid)) < np.sum(np.asarray(a.valid))


def test_target_sampling_follows_the_posterior():
    """Aimed targets fall in cells with probability p (1 - p) / sum; uniform ones in the
    occupied-ish region. Compared with the exact distribution on a tiny grid."""
    spec = GridSpec.from_bounds((0, 0, 0), (0.04, 0.04, 0.02), 0.01)  # 4 x 4 x 2 = 32 cells
    rng = np.random.default_rng(0)
    post = np.where(rng.uniform(size=spec.num_cells) < 0.5, 0.0, 1.0).astype(np.float32)
    post[[3, 10, 17]] = [0.5, 0.2, 0.9]
    n = 20000
    sample = jax.jit(actions._sample_targets, static_argnames=("spec", "n", "config"))
    aimed = actions.ActionConfig(aim_fraction=1.0)
    pts = sample(jax.random.key(0), jnp.asarray(post), spec=spec, n=n, config=aimed)
    cells = np.asarray(spec.flat_index(pts))
    w = post * (1 - post)
    freq = np.bincount(cells, minlength=spec.num_cells) / n
    np.testing.assert_allclose(freq, w / w.sum(), atol=0.015)  # ~3 sigma of a 20000 sample
    uniform = actions.ActionConfig(aim_fraction=0.0, region_threshold=0.5)
    pts = sample(jax.random.key(1), jnp.asarray(post), spec=spec, n=n, config=uniform)
    cells = np.asarray(spec.flat_index(pts))
    region = post >= 0.5
    assert np.all(region[cells])
    freq = np.bincount(cells, minlength=spec.num_cells) / n
    np.testing.assert_allclose(freq[region], 1 / region.sum(), atol=0.015)


def test_approach_directions_cover_the_upper_cap():
    d = np.asarray(actions._sample_approach(jax.random.key(0), 4000, 0.2))
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-5)
    assert np.all(-d[:, 2] >= math.sin(0.2) - 1e-6)
    # Uniform on the cap: -z is uniform on [sin(0.2), 1], azimuth uniform.
    np.testing.assert_allclose(np.mean(-d[:, 2]), (1 + math.sin(0.2)) / 2, atol=0.02)
    assert abs(np.mean(d[:, 0])) < 0.03 and abs(np.mean(d[:, 1])) < 0.03


def test_bad_inputs(geom, params):
    post, measured = _grids()
    with pytest.raises(ValueError, match="posterior"):
        actions.sample_candidates(geom, params, key=jax.random.key(0), n=N, posterior=post[:-1],
                                  measured_log_odds=measured, spec=SPEC, config=CFG)
    with pytest.raises(ValueError, match="measured_log_odds"):
        actions.sample_candidates(geom, params, key=jax.random.key(0), n=N, posterior=post,
                                  measured_log_odds=measured[None], spec=SPEC, config=CFG)
    with pytest.raises(ValueError, match="n must"):
        actions.sample_candidates(geom, params, key=jax.random.key(0), n=0, posterior=post,
                                  measured_log_odds=measured, spec=SPEC, config=CFG)
    with pytest.raises(ValueError, match="target"):
        actions.build_actions(geom, params, jnp.zeros(2, jnp.int32), jnp.zeros((3, 3)),
                              jnp.zeros((2, 3)), jnp.zeros(2), config=CFG)


def test_swept_disagreement_against_a_loop():
    """The proposal score of moving points, against a plain loop over steps and points."""
    spec = GridSpec.from_bounds((0, 0, 0), (0.04, 0.04, 0.02), 0.01)
    rng = np.random.default_rng(3)
    post = rng.uniform(size=spec.num_cells).astype(np.float32)
    post[rng.uniform(size=spec.num_cells) < 0.3] = 0.0
    pts = rng.uniform(-0.005, 0.045, size=(5, 6, 4, 3)).astype(np.float32)  # [B, T, S, 3]
    mask = np.array([True, False, True, True])
    got = np.asarray(actions.swept_disagreement(jnp.asarray(post), spec, jnp.asarray(pts),
                                                jnp.asarray(mask)))
    want = np.zeros(5)
    for b in range(5):
        free = 1.0
        for t in range(6):
            ps = []
            for k in np.flatnonzero(mask):
                ijk = np.floor((pts[b, t, k] - np.asarray(spec.lower)) / spec.cell).astype(int)
                inside = np.all((ijk >= 0) & (ijk < np.asarray(spec.shape)))
                ps.append(post[(ijk[0] * 4 + ijk[1]) * 2 + ijk[2]] if inside else 0.0)
            want[b] += free * sum(p * (1 - p) for p in ps)
            free *= np.prod([1 - p for p in ps])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    # A path that meets a certainly occupied cell first scores nothing after it.
    assert float(actions.swept_disagreement(jnp.ones(spec.num_cells), spec,
                                            jnp.asarray(pts[:1]))[0]) == 0.0


def test_oversampled_candidates_keep_the_first_valid(geom, params):
    """``oversample`` builds N x A candidates (the same draws as A' = N x A without it) and
    keeps the first A valid in draw order."""
    post, measured = _grids()
    kw = dict(posterior=post, measured_log_odds=measured, spec=SPEC)
    every = actions.sample_candidates(geom, params, key=jax.random.key(4), n=N, config=CFG,
                                      **kw)
    for a in (N // 8, N // 2):
        kept = actions.sample_candidates(geom, params, key=jax.random.key(4), n=a,
                                         config=dataclasses.replace(CFG, oversample=N // a),
                                         **kw)
        valid = np.asarray(every.valid)
        order = np.concatenate([np.flatnonzero(valid), np.flatnonzero(~valid)])[:a]
        np.testing.assert_array_equal(kept.wrist, np.asarray(every.wrist)[order])
        np.testing.assert_array_equal(kept.valid, valid[order])
        assert int(np.sum(np.asarray(kept.valid))) == min(a, int(valid.sum()))
    assert N // 2 > int(valid.sum()) > N // 8  # both cases: enough valid ones, too few


_carry = jax.jit(jax.vmap(se3.pose_apply))  # [A, T, 7] poses, [A, C, 3] points -> [A, T, C, 3]


def test_sweep_directions_aim_hand_points_along_the_disagreement(geom, params):
    """With K draws per target the hands sweep more disagreement than one draw's (by the same
    score, recomputed from the built paths), every point of the rigid hand still moves on a
    straight line of the path's length, and the draws are deterministic in the key."""
    post, measured = _grids()
    kw = dict(posterior=post, measured_log_odds=measured, spec=SPEC)
    swept_cfg = dataclasses.replace(CFG, sweep_directions=8, hold_at_table=False)
    one = actions.sample_candidates(geom, params, key=jax.random.key(5), n=N,
                                    config=dataclasses.replace(CFG, hold_at_table=False), **kw)
    many = actions.sample_candidates(geom, params, key=jax.random.key(5), n=N, config=swept_cfg,
                                     **kw)
    # The sampler's own hand points (compiled already), checked against MuJoCo's geoms by
    # test_robot's sphere tests and against the tool points here.
    tools, local = actions._hand_points(geom, params, grasp_depth=CFG.grasp_depth)  # [3, S, 3]
    np.testing.assert_allclose(
        tools, np.concatenate([_tools(geom, params, jnp.asarray([p]), CFG) for p in range(3)]),
        atol=1e-6)

    def score(acts):
        pts = _carry(acts.wrist, local[acts.primitive])  # [N, T, S, 3]
        return np.asarray(actions.swept_disagreement(jnp.asarray(post), SPEC, pts,
                                                     geom.in_hand))

    assert np.mean(score(many)) > 1.5 * np.mean(score(one))
    pts = np.asarray(_carry(many.wrist, local[many.primitive]))[:, :, np.asarray(geom.in_hand)]
    step = pts[:, -1] - pts[:, 0]  # [N, S_hand, 3]
    np.testing.assert_allclose(np.diff(pts, axis=1),
                               np.broadcast_to(step[:, None] / (CFG.n_waypoints - 1),
                                               np.diff(pts, axis=1).shape), atol=1e-5)
    length = CFG.standoff + CFG.through
    np.testing.assert_allclose(np.linalg.norm(step, axis=-1), length, rtol=1e-4)
    assert np.all(step[..., 2] <= -math.sin(CFG.min_elevation) * length + 1e-6)
    again = actions.sample_candidates(geom, params, key=jax.random.key(5), n=N,
                                      config=swept_cfg, **kw)
    other = actions.sample_candidates(geom, params, key=jax.random.key(6), n=N,
                                      config=swept_cfg, **kw)
    np.testing.assert_array_equal(again.wrist, many.wrist)
    assert not np.allclose(other.wrist, many.wrist)
