"""nbpe.sdf: the object's signed distance field against trimesh's exact signed distance, the
first touch against a brute-force loop and an analytic approach, and the arm's links in the
sphere model against MuJoCo's kinematics."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh
from _tiny import GROUP, TINY_SIZES
from scipy.spatial.transform import Rotation

from nbpe import robot, sdf
from nbpe.objects import ObjectModel

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)

TOL_FLAT = 4e-4  # m: near flat faces (sample spacing + interpolation)
TOL_GRID = 6e-4  # m: anywhere within the grid, edges and corners included


def _model(parts: tuple[trimesh.Trimesh, ...], name: str = "t") -> ObjectModel:
    mesh = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    return ObjectModel(name=name, mesh=mesh, parts=parts, mass=0.1)


@pytest.fixture(scope="module")
def box_sdf():
    box = trimesh.creation.box(extents=(0.06, 0.04, 0.08))
    return box, sdf.object_sdf(_model((box,)), cell=0.0015, pad=0.02)


def test_box_field_matches_trimesh(box_sdf):
    box, field = box_sdf
    rng = np.random.default_rng(0)
    lo = np.asarray(field.origin, np.float64)
    hi = lo + float(field.cell) * (np.asarray(field.shape) - 1)
    pts = rng.uniform(lo, hi, (3000, 3))
    ref = -trimesh.proximity.signed_distance(box, pts)  # trimesh: positive inside
    got = np.asarray(sdf.signed_distance(field, jnp.asarray(pts)))
    assert np.all(np.isfinite(got))
    assert np.max(np.abs(got - ref)) < TOL_GRID
    assert np.median(np.abs(got - ref)) < TOL_FLAT / 10
    assert np.all(np.sign(got[np.abs(ref) > TOL_GRID]) == np.sign(ref[np.abs(ref) > TOL_GRID]))


def test_outside_the_grid_adds_the_distance_to_it(box_sdf):
    """Beyond the grid the value is the nearest grid point's plus the distance to it: never
    below the true distance (triangle inequality), exact straight out from a face."""
    box, field = box_sdf
    rng = np.random.default_rng(1)
    lo = np.asarray(field.origin, np.float64)
    hi = lo + float(field.cell) * (np.asarray(field.shape) - 1)
    pts = rng.uniform(lo - 0.05, hi + 0.05, (3000, 3))
    out = np.any((pts < lo) | (pts > hi), axis=1)
    ref = -trimesh.proximity.signed_distance(box, pts[out])
    got = np.asarray(sdf.signed_distance(field, jnp.asarray(pts[out])))
    beyond = np.linalg.norm(pts[out] - np.clip(pts[out], lo, hi), axis=1)
    assert np.all(got >= ref - TOL_GRID) and np.all(got <= ref + beyond + TOL_GRID)
    # Straight out along +x from the face centre: exact, 0.1 m beyond the 2 cm pad.
    pts = np.array([[0.03 + d, 0.0, 0.0] for d in (0.01, 0.05, 0.15)])
    got = np.asarray(sdf.signed_distance(field, jnp.asarray(pts)))
    np.testing.assert_allclose(got, [0.01, 0.05, 0.15], atol=TOL_FLAT)


def test_union_of_parts_has_no_inner_faces():
    """Two boxes glued face to face: the shared face lies inside the union, so a point on it is
    as deep as its distance to the nearest outer face, and far from zero."""
    a = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    b = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    b.apply_translation((0.04, 0.0, 0.0))
    field = sdf.object_sdf(_model((a, b)), cell=0.001, pad=0.01)
    got = np.asarray(sdf.signed_distance(field, jnp.asarray([[0.02, 0.0, 0.0],
                                                             [0.02, 0.015, 0.0]])))
    np.testing.assert_allclose(got, [-0.02, -0.005], atol=TOL_FLAT)


def test_object_sdf_rejects_bad_sizes(box_sdf):
    box, _ = box_sdf
    with pytest.raises(ValueError, match="cell"):
        sdf.object_sdf(_model((box,)), cell=0.1)
    with pytest.raises(ValueError, match="pad"):
        sdf.object_sdf(_model((box,)), pad=-0.01)
    with pytest.raises(ValueError, match="sample_spacing"):
        sdf.object_sdf(_model((box,)), cell=0.002, sample_spacing=0.003)


def test_first_touch_of_an_approaching_sphere(box_sdf):
    """A 1 cm sphere moving along -x towards the box's +x face (at x = 0.03) in 2 mm steps
    first reaches it when its centre is within 1 cm of the face: analytic."""
    _, field = box_sdf
    t_n = 30
    x = 0.08 - 0.002 * np.arange(t_n)  # 8 cm down to 2.2 cm
    centers = np.zeros((t_n, 2, 3), np.float32)
    centers[:, 0, 0] = x
    centers[:, 1] = 5.0  # an inactive sphere far away (radius 0)
    radii = np.array([0.01, 0.0], np.float32)
    poses = np.array([[0, 0, 0, 1, 0, 0, 0], [0.2, 0, 0, 1, 0, 0, 0]], np.float32)
    got = np.asarray(sdf.first_touch(field, centers, radii, poses))
    expected = int(np.argmax(x - 0.03 - 0.01 < -1e-9))
    assert 0 < expected < t_n - 1
    assert got[0] == expected and got[1] == t_n
    grown = np.asarray(sdf.first_touch(field, centers, radii, poses, 0.004))
    assert grown[0] == int(np.argmax(x - 0.03 - 0.014 < -1e-9))


@pytest.mark.parametrize("seed", [0, 1])
def test_first_touch_matches_a_loop_and_is_equivariant(box_sdf, seed):
    _, field = box_sdf
    rng = np.random.default_rng(seed)
    t_n, s_n, h_n = 6, 4, 5
    centers = rng.uniform(-0.07, 0.07, (t_n, s_n, 3)).astype(np.float32)
    radii = rng.uniform(0.0, 0.02, s_n).astype(np.float32)
    radii[0] = 0.0
    rot = Rotation.random(h_n, random_state=seed)
    quat = np.roll(rot.as_quat(), 1, axis=1)  # wxyz
    poses = np.concatenate([rng.uniform(-0.02, 0.02, (h_n, 3)), quat], 1).astype(np.float32)
    got = np.asarray(sdf.first_touch(field, centers, radii, poses))
    for h in range(h_n):
        local = rot[h].inv().apply(centers.reshape(-1, 3) - poses[h, :3]).reshape(t_n, s_n, 3)
        d = np.asarray(sdf.signed_distance(field, jnp.asarray(local, jnp.float32))) - radii
        hit = np.any((d < 0) & (radii > 0), axis=1)
        assert got[h] == (int(np.argmax(hit)) if hit.any() else t_n)
    # Moving the world (sweep and poses) by one rigid motion changes nothing.
    g = Rotation.from_euler("xyz", [0.3, -0.2, 1.1])
    moved_c = g.apply(centers.reshape(-1, 3)).reshape(centers.shape) + np.float32(0.01)
    moved_q = np.roll((g * rot).as_quat(), 1, axis=1)
    moved_p = np.concatenate([g.apply(poses[:, :3]) + 0.01, moved_q], 1)
    moved = np.asarray(sdf.first_touch(field, moved_c.astype(np.float32), radii,
                                       moved_p.astype(np.float32)))
    assert np.mean(moved == got) >= 0.8  # float rounding may move a graze by a waypoint
    assert np.all(np.abs(moved - got)[(moved < t_n) & (got < t_n)] <= 1)


def test_first_touch_jits_and_vmaps_over_actions(box_sdf):
    _, field = box_sdf
    rng = np.random.default_rng(3)
    centers = rng.uniform(-0.06, 0.06, (3, 5, 4, 3)).astype(np.float32)
    radii = np.full((3, 4), 0.01, np.float32)
    poses = np.tile(np.array([[0, 0, 0, 1, 0, 0, 0]], np.float32), (2, 1))
    fn = jax.jit(jax.vmap(sdf.first_touch, in_axes=(None, 0, 0, None, None)))
    got = np.asarray(fn(field, centers, radii, poses, 0.0))
    assert got.shape == (3, 2) and got.dtype == np.int32
    for a in range(3):
        np.testing.assert_array_equal(got[a], sdf.first_touch(field, centers[a], radii[a],
                                                              poses))


# --- the arm's links in the sphere model ----------------------------------------------------

def _capsule_or_box_contains(model, data, g, pts, radius):
    """Whether each ball (``pts [N, 3]`` world, ``radius [N]``) lies inside geom ``g``."""
    local = (pts - data.geom_xpos[g]) @ data.geom_xmat[g].reshape(3, 3)
    size = model.geom_size[g]
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
        axial = np.clip(local[:, 2], -size[1], size[1])
        d = np.linalg.norm(local - np.stack([0 * axial, 0 * axial, axial], 1), axis=1)
        return d + radius <= size[0] + 1e-6
    return np.all(np.abs(local) + radius[:, None] <= size[:3] + 1e-6, axis=1)


def test_arm_links_join_the_sphere_model_inside_their_geoms():
    model = robot.load_robot_model()
    hand = robot.RobotGeometry.from_mjmodel(model)
    arm = robot.RobotGeometry.from_mjmodel(model, arm_links=2)
    n = hand.num_spheres
    assert arm.num_spheres > n
    np.testing.assert_array_equal(arm.sphere_radius[:0], hand.sphere_radius[:0])
    new = ~np.isin(np.asarray(arm.sphere_body), np.asarray(hand.sphere_body))
    assert new.sum() == arm.num_spheres - n
    assert np.all(np.asarray(arm.rigid)[new]) and not np.any(np.asarray(arm.in_hand)[new])
    names = {arm.body_names[b] for b in np.asarray(arm.sphere_body)[new]}
    assert names == {"lwr_link6", "lwr_link7"}
    # Posed by MuJoCo at a random configuration, every new sphere lies inside its link's geom.
    rng = np.random.default_rng(0)
    q_arm = rng.uniform(np.asarray(arm.arm_lower), np.asarray(arm.arm_upper)).astype(np.float32)
    q_hand = np.zeros(arm.n_hand, np.float32)
    centers = np.asarray(robot.sphere_centers(arm, jnp.asarray(q_arm), jnp.asarray(q_hand)))
    data = mujoco.MjData(model)
    ids = [model.joint(robot.PREFIX + j).qposadr[0] for j in arm.description.arm_joints]
    data.qpos[ids] = q_arm
    mujoco.mj_kinematics(model, data)
    for name in names:
        body = model.body(robot.PREFIX + name).id
        g = model.body_geomadr[body]
        mine = new & (np.asarray(arm.sphere_body) == arm.body_index(name))
        inside = _capsule_or_box_contains(model, data, g, centers[mine],
                                          np.asarray(arm.sphere_radius)[mine])
        assert inside.all(), name


def test_arm_links_rejects_bad_counts():
    model = robot.load_robot_model()
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="arm_links"):
            robot.RobotGeometry.from_mjmodel(model, arm_links=bad)
    with pytest.raises(ValueError, match="only"):
        robot.RobotGeometry.from_mjmodel(model, arm_links=50)


# --- the re-scoring in the planner (EpisodeConfig.sdf_planning) ------------------------------

def test_sdf_planning_refuses_bad_values():
    for bad in (dict(candidates=0), dict(candidates=2.0), dict(margin=0.05), dict(cell=0.1)):
        with pytest.raises(ValueError, match="SdfPlanning"):
            sdf.SdfPlanning(**bad)


@pytest.fixture(scope="module")
def rescoring():
    import dataclasses

    from nbpe import episode, pipeline
    from nbpe.scene import default_scene
    from nbpe.turn_search import TurnSearch

    tiny = dict(**TINY_SIZES, max_actions=2, entropy_threshold=0.0, spread_stop=None,
                look_again=None,
                turn_search=TurnSearch(range_deg=4.0, step_deg=2.0), push_check=None,
                gentle=None)
    config = episode.auto_config(backend="cpu", **tiny)
    sp = sdf.SdfPlanning(candidates=3, cell=0.004)
    pipe = pipeline.Pipeline.from_scene(default_scene(),
                                        dataclasses.replace(config, sdf_planning=sp), seed=0)
    k_view, k_prior, k_plan, k_choose = episode.episode_keys(0)
    data = pipe.world.new_data()
    state = pipe.observe(pipe.capture(data, key=k_view), key=k_prior)
    keys = dict(key=jax.random.fold_in(k_plan, 0), choice_key=jax.random.fold_in(k_choose, 0))
    return pipe, state, keys, data


def test_rescoring_replaces_the_fields_best_with_the_cell_free_stop(rescoring):
    pipe, state, keys, _ = rescoring
    plan = pipe.plan(state, **keys)
    before = pipe.score(state.belief, state.log_odds, plan.candidates)  # the fields alone
    assert "sdf_planning_s" in plan.timings
    score = np.where(np.asarray(before.valid), np.asarray(before.score), -np.inf)
    top = np.argsort(-score, kind="stable")[:3]
    top = top[np.isfinite(score[top])]
    assert top.size and plan.index in top
    rest = np.setdiff1d(np.arange(score.size), top)
    # The others keep the fields' scores; the re-scored ones carry the cell-free stops.
    np.testing.assert_array_equal(np.asarray(plan.scores.gain)[rest],
                                  np.asarray(before.gain)[rest])
    cands = jax.tree.map(lambda x: np.asarray(x)[top], plan.candidates)
    stops = pipe.sdf_stops(state.belief, cands)
    got = np.asarray(plan.scores.stop_time)[top]
    # Each hypothesis stops at its cell-free stop, or earlier at the table's stop, which is
    # the same for every hypothesis of an action.
    assert np.all(got <= stops)
    table = np.where(got < stops, got, pipe.config.n_waypoints).min(axis=1, keepdims=True)
    assert np.all((got == stops) | (got == table))
    assert plan.index == int(top[int(np.argmax(np.asarray(plan.scores.score)[top]))])
    assert np.all(np.asarray(plan.scores.gain) >= 0.0)
    assert np.all(np.isfinite(np.asarray(plan.scores.gain)))


def test_rescoring_a_second_step_compiles_nothing(rescoring):
    from _compiles import compile_messages

    from nbpe import pipeline

    pipe, state, keys, data = rescoring
    plan = pipe.plan(state, **keys)
    state = pipe.update(state, plan, pipeline.Outcome.from_execution(pipe.execute(plan, data)))
    k2 = {k: jax.random.fold_in(v, 1) for k, v in keys.items()}
    pipe.plan(state, **k2)  # the update's shapes settle once
    with compile_messages() as compiled:
        pipe.plan(state, **{k: jax.random.fold_in(v, 2) for k, v in keys.items()})
    assert not compiled, compiled


def test_sweep_first_touch_is_first_touch_of_each_rigid_hand_sweep(box_sdf):
    """The batched stop of whole actions equals first_touch of each action's rigid-hand sweep,
    one action at a time (the real robot's sweep of built candidate actions)."""
    from nbpe import actions

    _, field = box_sdf
    model = robot.load_robot_model()
    geom = robot.RobotGeometry.from_mjmodel(model, sphere_cover="covering", arm_links=2)
    params = robot.SynergyParams.from_mjmodel(model)
    acts = actions.build_actions(
        geom, params, jnp.asarray([robot.POKE, robot.SPRING, robot.GRASP]),
        jnp.asarray([[0.45, 0.0, 0.08], [0.45, 0.05, 0.06], [0.5, 0.0, 0.05]], jnp.float32),
        jnp.asarray([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], jnp.float32),
        jnp.asarray([0.0, 0.5, -0.5], jnp.float32),
        config=actions.ActionConfig(n_waypoints=6))
    poses = np.array([[0.45, 0.0, 0.04, 1, 0, 0, 0], [0.5, 0.05, 0.04, 1, 0, 0, 0],
                      [2.0, 2.0, 0.04, 1, 0, 0, 0]], np.float32)
    got = np.asarray(sdf.sweep_first_touch(field, geom, params, acts, poses, -0.001))
    assert got.shape == (3, 3) and got.dtype == np.int32
    sweep = robot.SweepModel(rigid_hand=True)
    for a in range(3):
        one = jax.tree.map(lambda x, a=a: x[a], acts)
        sw = sweep(geom, params, one)
        np.testing.assert_array_equal(got[a], sdf.first_touch(field, sw.centers, sw.radii,
                                                               poses, -0.001))
    assert np.all(got[:, 2] == 6)  # 2 m away: never
    assert np.any(got[:, :2] < 6)  # and some actions do touch the box
