"""SE(3) helpers against scipy's Rotation on random inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nbpe import se3

TOL = 2e-5  # float32 round-off on unit-size quantities


def _wxyz(r: Rotation) -> np.ndarray:
    return np.roll(r.as_quat(), 1, axis=-1)


def _same_rotation(qa, qb):
    d = np.abs(np.sum(np.asarray(qa) * np.asarray(qb), axis=-1))
    np.testing.assert_allclose(d, 1.0, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_quat_ops_match_scipy(seed):
    rng = np.random.default_rng(seed)
    ra, rb = Rotation.random(64, random_state=rng), Rotation.random(64, random_state=rng)
    qa, qb = jnp.asarray(_wxyz(ra), jnp.float32), jnp.asarray(_wxyz(rb), jnp.float32)
    v = rng.normal(size=(64, 3)).astype(np.float32)
    np.testing.assert_allclose(se3.quat_rotate(qa, v), ra.apply(v), atol=TOL * 10)
    _same_rotation(se3.quat_mul(qa, qb), _wxyz(ra * rb))
    np.testing.assert_allclose(se3.quat_to_mat(qa), ra.as_matrix(), atol=TOL)
    _same_rotation(se3.mat_to_quat(jnp.asarray(ra.as_matrix(), jnp.float32)), _wxyz(ra))
    np.testing.assert_allclose(se3.quat_to_rotvec(qa), _canonical_rotvec(ra), atol=1e-4)
    _same_rotation(se3.quat_from_rotvec(jnp.asarray(ra.as_rotvec(), jnp.float32)), _wxyz(ra))
    np.testing.assert_allclose(
        se3.quat_angle(qa, qb), (ra.inv() * rb).magnitude(), atol=1e-5
    )


def _canonical_rotvec(r: Rotation) -> np.ndarray:
    q = _wxyz(r)
    q = np.where(q[:, :1] < 0, -q, q)
    return Rotation.from_quat(np.roll(q, -1, axis=-1)).as_rotvec()


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_pose_compose_inverse_apply(batch):
    key = jax.random.key(0)
    k1, k2, k3 = jax.random.split(key, 3)
    a = se3.make_pose(jax.random.normal(k1, (*batch, 3)), se3.random_quat(k2, batch))
    pts = jax.random.normal(k3, (*batch, 10, 3))
    ident = se3.pose_compose(a, se3.pose_inverse(a))
    np.testing.assert_allclose(se3.position(ident), 0.0, atol=1e-5)
    ident_q = se3.identity_pose(batch)[..., 3:]
    np.testing.assert_allclose(se3.quat_angle(se3.quaternion(ident), ident_q), 0.0, atol=2e-3)
    back = se3.pose_apply(se3.pose_inverse(a), se3.pose_apply(a, pts))
    np.testing.assert_allclose(back, pts, atol=1e-5)
    m = se3.pose_to_matrix(a)
    homog = jnp.concatenate([pts, jnp.ones((*pts.shape[:-1], 1))], -1)
    np.testing.assert_allclose(
        jnp.einsum("...ij,...nj->...ni", m, homog)[..., :3], se3.pose_apply(a, pts), atol=1e-5
    )


def test_compose_matches_scipy():
    rng = np.random.default_rng(3)
    ra, rb = Rotation.random(16, random_state=rng), Rotation.random(16, random_state=rng)
    ta, tb = rng.normal(size=(16, 3)), rng.normal(size=(16, 3))
    a = se3.make_pose(jnp.asarray(ta, jnp.float32), jnp.asarray(_wxyz(ra), jnp.float32))
    b = se3.make_pose(jnp.asarray(tb, jnp.float32), jnp.asarray(_wxyz(rb), jnp.float32))
    c = se3.pose_compose(a, b)
    np.testing.assert_allclose(se3.position(c), ra.apply(tb) + ta, atol=1e-5)
    _same_rotation(se3.quaternion(c), _wxyz(ra * rb))


def test_random_quat_is_uniform_enough():
    q = se3.random_quat(jax.random.key(1), (20000,))
    np.testing.assert_allclose(jnp.linalg.norm(q, axis=-1), 1.0, atol=1e-5)
    # For uniform rotations the rotated x-axis is uniform on the sphere: its mean is ~0.
    x = se3.quat_rotate(q, jnp.array([1.0, 0, 0]))
    assert np.all(np.abs(np.mean(np.asarray(x), axis=0)) < 0.03)


def test_quat_average_of_identical_is_identity_and_sign_invariant():
    r = Rotation.random(1, random_state=4)
    q = jnp.asarray(_wxyz(r), jnp.float32)
    qs = jnp.concatenate([q, -q, q], 0)
    _same_rotation(se3.quat_average(qs, jnp.ones(3)), q[0])


def test_rotvec_gradient_finite_at_zero():
    g = jax.grad(lambda v: se3.quat_from_rotvec(v)[1])(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))


def test_quat_angle_small_angles_are_accurate():
    q = se3.quat_from_rotvec(jnp.array([[1e-4, 0.0, 0.0], [0.0, 0.0, 0.0]], jnp.float32))
    ident = jnp.array([1.0, 0, 0, 0], jnp.float32)
    np.testing.assert_allclose(se3.quat_angle(q, ident), [1e-4, 0.0], atol=1e-6)


# --- symmetry-aware errors --------------------------------------------------------------------


def _rot(q_wxyz) -> Rotation:
    return Rotation.from_quat(np.asarray(q_wxyz, np.float64)[..., [1, 2, 3, 0]])


def _sym(rots: Rotation, axis=None, center=(0.0, 0.0, 0.0)) -> se3.Symmetry:
    quats = _wxyz(rots)
    quats = np.where(quats[:, :1] < 0, -quats, quats)
    order = np.argsort(-quats[:, 0], kind="stable")  # identity first
    return se3.Symmetry(quats=quats[order], axis=None if axis is None else np.asarray(axis),
                        center=np.asarray(center, np.float64))


@pytest.mark.parametrize("group", ["C1", "D2", "O"])
def test_rotation_error_sym_discrete_matches_brute_force(group):
    sym = _sym(Rotation.create_group(group))
    rng = np.random.default_rng(7)
    r_true = Rotation.random(60, random_state=rng)
    r_est = Rotation.random(60, random_state=rng)
    got = se3.rotation_error_sym(jnp.asarray(_wxyz(r_true), jnp.float32).reshape(6, 10, 4),
                                 jnp.asarray(_wxyz(r_est), jnp.float32).reshape(6, 10, 4), sym)
    assert got.shape == (6, 10)
    ref = np.min([((r_true * _rot(s)).inv() * r_est).magnitude() for s in sym.quats], axis=0)
    np.testing.assert_allclose(np.asarray(got).ravel(), ref, atol=TOL)
    if group == "C1":  # no symmetry: the plain geodesic angle
        np.testing.assert_allclose(
            got, se3.quat_angle(jnp.asarray(_wxyz(r_true), jnp.float32).reshape(6, 10, 4),
                                jnp.asarray(_wxyz(r_est), jnp.float32).reshape(6, 10, 4)),
            atol=TOL)


@pytest.mark.parametrize("with_flip", [False, True])
def test_rotation_error_sym_continuous_matches_brute_force_over_twist(with_flip):
    rng = np.random.default_rng(3)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    rots = [Rotation.identity()]
    if with_flip:  # a half-turn about an axis perpendicular to u maps u to -u
        perp = np.cross(u, [1.0, 0.0, 0.0])
        rots.append(Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp)))
    sym = _sym(Rotation.concatenate(rots), axis=u)
    r_true = Rotation.random(40, random_state=rng)
    r_est = Rotation.random(40, random_state=rng)
    got = np.asarray(se3.rotation_error_sym(_wxyz(r_true).astype(np.float32),
                                            _wxyz(r_est).astype(np.float32), sym))
    # Brute force: the geodesic angle to the nearest rotation R_true S_k Rot(u, theta).
    thetas = np.linspace(0.0, 2 * np.pi, 7200, endpoint=False)
    twists = Rotation.from_rotvec(thetas[:, None] * u)
    ref = np.array([
        min(((rt * _rot(s) * twists).inv() * re).magnitude().min() for s in sym.quats)
        for rt, re in zip(r_true, r_est, strict=True)])
    # The exact minimum is never above the grid's, and at most half a grid step (the angle is
    # 1-Lipschitz in theta) below it; TOL covers float32.
    assert np.all(got <= ref + TOL)
    assert np.all(ref - got <= np.pi / len(thetas) + TOL)


def test_box_flip_has_zero_symmetric_error_and_zero_centroid_distance():
    from nbpe import objects

    box = objects.load_object("box")
    sym = objects.symmetries(box)
    key = jax.random.PRNGKey(0)
    q_true = se3.random_quat(key, (5,))
    t_true = jax.random.normal(jax.random.PRNGKey(1), (5, 3)) * 0.1
    pose_true = se3.make_pose(t_true, q_true)
    c = jnp.asarray(sym.center, jnp.float32)
    for s in jnp.asarray(sym.quats[1:], jnp.float32):
        # g: the half-turn s about the centroid; T_true o g shows the same box.
        g = se3.make_pose(c - se3.quat_rotate(s, c), s)
        pose_est = se3.pose_compose(pose_true, g)
        _, rot_plain = se3.pose_error(pose_true, pose_est)
        np.testing.assert_allclose(rot_plain, np.pi, atol=1e-3)  # what the plain metric says
        pos, rot = se3.pose_error_sym(pose_true, pose_est, sym)
        np.testing.assert_allclose(rot, 0.0, atol=1e-3)
        np.testing.assert_allclose(pos, 0.0, atol=1e-6)
        assert se3.adds(box.mesh.vertices, pose_true[0], pose_est[0]) < 1e-6
    # jit-able with the symmetry closed over.
    f = jax.jit(lambda a, b: se3.rotation_error_sym(a, b, sym))
    np.testing.assert_allclose(f(q_true, q_true), 0.0, atol=1e-3)


def test_adds_matches_brute_force():
    rng = np.random.default_rng(11)
    pts = rng.normal(size=(300, 3)) * 0.05
    poses = [np.concatenate([rng.normal(size=3) * 0.1, _wxyz(Rotation.random(random_state=rng))])
             for _ in range(2)]
    got = se3.adds(pts, poses[0], poses[1])
    placed = [_rot(p[3:]).apply(pts) + p[:3] for p in poses]
    dist = np.linalg.norm(placed[1][:, None, :] - placed[0][None, :, :], axis=-1)
    assert got == pytest.approx(dist.min(axis=1).mean(), rel=1e-9)
    assert se3.adds(pts, poses[0], poses[0]) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="adds"):
        se3.adds(pts[:, :2], poses[0], poses[1])
