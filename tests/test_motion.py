"""nbpe.motion: motion detection against ground truth (the object moved by known offsets in a
MuJoCo scene, both views rendered with independent sensor noise), and re-localisation."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from nbpe import belief as belief_mod
from nbpe import motion, objects, occupancy, prior, se3, sensing
from nbpe import scene as scene_mod

_CENTRE = np.array([0.0, 0.0, 0.05])  # the mug's body centre at the default pose


@pytest.fixture(scope="module")
def mug_scene():
    sc = scene_mod.default_scene()
    model = scene_mod.build_model(sc)
    adr = int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT,
                                                  scene_mod.object_joint(0))])
    return sc, model, adr


def _view_with_object_at(sc, model, adr, qpos, key):
    data = mujoco.MjData(model)
    data.qpos[adr:adr + 7] = qpos
    mujoco.mj_kinematics(model, data)
    return sensing.capture(sc, model, key=jax.random.key(key), data=data)


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0, 0, 1.0]])


def _moves():
    """(name, object qpos change as a function of the rest qpos, true displacement of the
    body centre in m)."""
    out = []
    for d in (0.0, 0.002, 0.005, 0.01, 0.03):
        out.append((f"x{d * 1e3:g}mm", np.array([d, 0.0, 0.0]), 0.0))
    out.append(("y5mm", np.array([0.0, 0.005, 0.0]), 0.0))
    out.append(("turn20deg_about_a_pivot", None, 20.0))
    return out


@pytest.mark.parametrize("name,offset,deg", _moves(), ids=[m[0] for m in _moves()])
def test_detect_motion_against_ground_truth(mug_scene, name, offset, deg):
    sc, model, adr = mug_scene
    q0 = np.asarray(sc.object_pose, np.float64)
    q = q0.copy()
    if offset is not None:
        q[:3] += offset
    else:
        # A push that turns the mug about a vertical axis 5 cm off its own (a pivot).
        pivot = np.array([0.05, 0.0, 0.0])
        r = _rot_z(deg)
        q[:3] = r @ (q0[:3] - pivot) + pivot
        q[3:] = [np.cos(np.radians(deg) / 2), 0.0, 0.0, np.sin(np.radians(deg) / 2)]
    # The true motion M (world): p -> R_q R_q0^T (p - t0) + t.
    r_true = se3.quat_to_mat(jnp.asarray(q[3:], jnp.float32)) @ se3.quat_to_mat(
        jnp.asarray(q0[3:], jnp.float32)).T
    truth = float(np.linalg.norm(np.asarray(r_true) @ (_CENTRE - q0[:3]) + q[:3] - _CENTRE))
    before = _view_with_object_at(sc, model, adr, q0, 0)
    after = _view_with_object_at(sc, model, adr, q, 1)
    est = motion.detect_motion(before, after, key=jax.random.key(2),
                               reference=jnp.asarray(_CENTRE, jnp.float32),
                               lower=jnp.asarray(sc.grid_lower), upper=jnp.asarray(sc.grid_upper))
    assert bool(est.registered)
    # Within a millimetre of the truth, at every size (the 30 mm push included).
    assert abs(float(est.displacement) - truth) < 1e-3, (float(est.displacement), truth)
    if truth > 0.005:
        assert bool(est.moved)
    if truth == 0.0:
        assert not bool(est.moved)
    # The estimated motion moves the centre where the true one does.
    moved_c = np.asarray(se3.pose_apply(est.transform, jnp.asarray(_CENTRE[None], jnp.float32)))
    true_c = np.asarray(r_true) @ (_CENTRE - q0[:3]) + q[:3]
    assert np.linalg.norm(moved_c[0] - true_c) < 1.5e-3


def test_object_gone_counts_as_moved(mug_scene):
    sc, model, adr = mug_scene
    q0 = np.asarray(sc.object_pose, np.float64)
    before = _view_with_object_at(sc, model, adr, q0, 0)
    far = q0.copy()
    far[:2] += [0.4, 0.4]  # off the region of interest
    after = _view_with_object_at(sc, model, adr, far, 1)
    est = motion.detect_motion(before, after, key=jax.random.key(0),
                               lower=jnp.asarray(sc.grid_lower), upper=jnp.asarray(sc.grid_upper))
    assert not bool(est.registered) and bool(est.moved)


def test_bad_inputs_raise(mug_scene):
    sc, model, adr = mug_scene
    v = _view_with_object_at(sc, model, adr, np.asarray(sc.object_pose), 0)
    with pytest.raises(ValueError):
        motion.MotionConfig(inlier_start=0.001, inlier_end=0.01)
    with pytest.raises(ValueError):
        motion.MotionConfig(n_points=0)
    with pytest.raises(ValueError):
        motion.detect_motion(v, v, key=jax.random.key(0), reference=jnp.zeros(2))
    bad = dataclasses.replace(v, valid=v.valid[:-1])
    with pytest.raises(ValueError):
        motion.detect_motion(v, bad, key=jax.random.key(0))


def test_transport_moves_every_hypothesis_and_keeps_weights():
    sc = scene_mod.default_scene()
    spec = sc.grid()
    surf = objects.sample_surface(objects.load_object("mug"), 50, seed=0)
    rng = np.random.default_rng(0)
    poses = np.concatenate([rng.normal(scale=0.01, size=(6, 3)),
                            np.tile([1.0, 0, 0, 0], (6, 1))], 1).astype(np.float32)
    log_w = rng.normal(size=6).astype(np.float32)
    b = belief_mod.make_belief(poses, log_w, surf, spec)
    m = jnp.asarray([0.02, -0.01, 0.0, np.cos(0.2), 0.0, 0.0, np.sin(0.2)], jnp.float32)
    t = motion.transport_belief(b, m, surf, spec)
    np.testing.assert_allclose(np.asarray(t.log_w), np.asarray(b.log_w), atol=1e-6)
    # Brute force: the world points of each hypothesis are those of the old one moved by M.
    old = np.asarray(se3.pose_apply(b.poses[:, None], surf.points[None]))
    new = np.asarray(se3.pose_apply(t.poses[:, None], surf.points[None]))
    np.testing.assert_allclose(new, np.asarray(se3.pose_apply(m, jnp.asarray(old))), atol=1e-5)
    # Footprints recomputed on the grid.
    np.testing.assert_array_equal(np.asarray(t.cells),
                                  np.asarray(belief_mod.make_belief(t.poses, log_w, surf,
                                                                    spec).cells))


def test_relocalise_after_a_push_finds_the_new_pose(mug_scene):
    sc, model, adr = mug_scene
    q0 = np.asarray(sc.object_pose, np.float64)
    q = q0.copy()
    q[:3] += [0.02, 0.01, 0.0]
    before = _view_with_object_at(sc, model, adr, q0, 0)
    after = _view_with_object_at(sc, model, adr, q, 1)
    obj = objects.load_object("mug")
    surf = objects.sample_surface(obj, 150, seed=0)
    coll = objects.scale_surface(surf, 0.95)
    spec = sc.grid()
    cfg = prior.PriorConfig(n_chains=32, n_steps=60, n_score_points=64)
    est = motion.detect_motion(before, after, key=jax.random.key(3),
                               lower=jnp.asarray(sc.grid_lower), upper=jnp.asarray(sc.grid_upper))
    assert bool(est.moved)
    # A belief around the old pose, transported: every hypothesis follows the object.
    old = np.tile(q0.astype(np.float32), (32, 1))
    old[:, :3] += np.random.default_rng(0).normal(scale=0.002, size=(32, 3))
    b = belief_mod.make_belief(old, np.zeros(32, np.float32), coll, spec)
    moved = motion.relocalise(after, surf, coll, spec, key=jax.random.key(4), mode="transport",
                              belief=b, motion=est, prior_config=cfg)
    assert moved.mode == "transport"
    best = np.asarray(belief_mod.best_pose(moved.belief))
    assert np.linalg.norm(best[:3] - q[:3]) < 0.006
    # Reset: a fresh prior from the new view alone lands on the moved object, not the old spot.
    fresh = motion.relocalise(after, surf, coll, spec, key=jax.random.key(4), prior_config=cfg)
    assert fresh.mode == "reset"
    alive = np.isfinite(np.asarray(fresh.belief.log_w))
    centre = jnp.asarray(_CENTRE[None], jnp.float32)
    centres = np.asarray(jax.vmap(lambda p: se3.pose_apply(p, centre)[0])(fresh.belief.poses))
    w = np.exp(np.asarray(fresh.belief.log_w))[alive]
    d_new = np.linalg.norm(centres[alive] - (_CENTRE + q[:3] - q0[:3]), axis=1)
    assert np.sum(w * d_new) < 0.02
    with pytest.raises(ValueError):
        motion.relocalise(after, surf, coll, spec, key=jax.random.key(0), mode="transport")

    # Mixture: half moved, half fresh, weighed by the new view. A registration that missed
    # the motion (the identity, as ICP leaves a slide the view does not constrain) leaves the
    # mass with the fresh half, at the new pose; the right one keeps the moved half alive.
    def near_new(b):
        alive = np.isfinite(np.asarray(b.log_w))
        c = np.asarray(jax.vmap(lambda p: se3.pose_apply(p, centre)[0])(b.poses))
        d = np.linalg.norm(c - (_CENTRE + q[:3] - q0[:3]), axis=1)
        w = np.exp(np.asarray(belief_mod.log_normalize(b.log_w)))
        return float(np.sum(np.where(alive & (d < 0.006), w, 0.0)))

    missed = dataclasses.replace(est, transform=jnp.asarray([0, 0, 0, 1.0, 0, 0, 0],
                                                            jnp.float32))
    wrong_t = motion.relocalise(after, surf, coll, spec, key=jax.random.key(4),
                                mode="transport", belief=b, motion=missed, prior_config=cfg)
    wrong_m = motion.relocalise(after, surf, coll, spec, key=jax.random.key(4), mode="mixture",
                                belief=b, motion=missed, prior_config=cfg)
    right_m = motion.relocalise(after, surf, coll, spec, key=jax.random.key(4), mode="mixture",
                                belief=b, motion=est, prior_config=cfg)
    assert wrong_m.mode == right_m.mode == "mixture"
    assert near_new(wrong_t.belief) < 0.05  # transport alone stays where the object was
    assert near_new(wrong_m.belief) > 0.9
    assert near_new(right_m.belief) > 0.9
    # Slots: 16 moved (all at the registered motion), 16 fresh; weights as the docstring says.
    mix = right_m.belief
    moved_poses = np.asarray(motion.transport_belief(b, est.transform, coll, spec).poses)
    np.testing.assert_allclose(np.asarray(mix.poses)[:16], moved_poses[:16], atol=1e-6)
    sample = prior.sample_prior(surf, after, key=jax.random.key(4), config=cfg)
    s_moved = np.asarray(prior.score_poses(surf, after, mix.poses[:16], key=jax.random.key(4),
                                           config=cfg))
    fresh_w = np.sort(np.asarray(prior.prior_log_weights(sample)))[::-1][:16]
    n_acc = int(np.sum(np.isfinite(fresh_w)))
    raw = np.concatenate([np.log(1 / 32) + s_moved - np.log(2), fresh_w - np.log(2 * n_acc)])
    occ = belief_mod.reweight_by_occupancy(
        belief_mod.make_belief(mix.poses, jnp.asarray(raw, jnp.float32), coll, spec),
        right_m.log_odds, occupancy.SensorModel())
    alive = np.isfinite(np.asarray(mix.log_w))
    np.testing.assert_allclose(np.asarray(mix.log_w)[alive],
                               np.asarray(belief_mod.log_normalize(occ.log_w))[alive],
                               atol=1e-4)
