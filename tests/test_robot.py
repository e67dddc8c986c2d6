"""Robot model, kinematics, IK and the synergy model, checked against MuJoCo's C engine."""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from nbpe import robot, se3
from nbpe.types import Actions

BASE = (0.1, -0.55, 0.02, math.cos(0.3), 0.0, 0.0, math.sin(0.3))
FK_TOL_M = 1e-5  # the brief's bar; float32 FK over ~13 links reaches ~1e-6 m
ANGLE_TOL = 3e-5  # rad, float32 quaternion products


@pytest.fixture(scope="module")
def hand_model():
    """The hand on a fixed arm, gravity off (the synergy model has no gravity term)."""
    m = robot.load_robot_model(fixed_arm=True)
    m.opt.gravity[:] = 0.0
    return m


_wrists = jax.jit(jax.vmap(robot.wrist_pose, in_axes=(None, 0)))


def _angle(a, b):
    """Rotation angle between quaternions, via atan2 (float32 arccos near 1 is only ~1e-3
    rad accurate)."""
    rel = np.asarray(se3.quat_mul(jnp.asarray(a, jnp.float32), se3.quat_conj(
        jnp.asarray(b, jnp.float32))))
    return 2.0 * np.arctan2(np.linalg.norm(rel[..., 1:], axis=-1), np.abs(rel[..., 0]))


def _random_q(geom, rng, n, shrink=1.0):
    lo = np.concatenate([geom.arm_lower, geom.hand_lower]) * shrink
    hi = np.concatenate([geom.arm_upper, geom.hand_upper]) * shrink
    return rng.uniform(lo, hi, size=(n, robot.N_ARM + robot.N_HAND)).astype(np.float32)


def _set_q(model, data, idx, q):
    data.qpos[list(idx.arm_qpos)] = q[: len(idx.arm_qpos)]
    data.qpos[list(idx.hand_qpos)] = q[robot.N_ARM:]


def test_model_layout(model):
    assert model.nu == robot.N_ARM + 1 and model.ntendon == 1
    idx = robot.robot_index(model)
    assert len(idx.hand_qpos) == 19 and len(idx.arm_qpos) == 7 and len(idx.poke_eq) == 19
    assert not model.eq_active0[list(idx.poke_eq)].any()
    # Convex primitives only, rigid links in group 2 and phalanges in group 3.
    robot_geoms = [g for g in range(model.ngeom) if model.geom_group[g] in (2, 3)]
    assert len(robot_geoms) == model.ngeom
    convex = {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE)}
    assert {int(t) for t in model.geom_type[robot_geoms]} <= convex
    assert (model.geom_group == 3).sum() == 15
    # The tendon motor can only pull.
    assert model.actuator_forcelimited[idx.motor]
    assert model.actuator_forcerange[idx.motor, 0] == 0.0


def test_attach_to_scene_and_bad_base_pose():
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.5, 0.5, 0.02],
                            pos=[0, 0, -0.02])
    robot.attach(spec, base_pose=BASE)
    m = spec.compile()
    g = robot.RobotGeometry.from_mjmodel(m)
    np.testing.assert_allclose(g.body_pos[0], BASE[:3], atol=1e-6)
    np.testing.assert_allclose(np.abs(np.dot(g.body_quat[0], BASE[3:])), 1.0, atol=1e-6)
    assert m.sensor(robot.PREFIX + robot.WRIST_FORCE).dim[0] == 3
    with pytest.raises(ValueError, match="base_pose"):
        robot.attach(mujoco.MjSpec(), base_pose=(0, 0, 0, 2, 0, 0, 0))
    with pytest.raises(ValueError, match="base_pose"):
        robot.attach(mujoco.MjSpec(), base_pose=(0, 0, 0))
    with pytest.raises(ValueError, match="prefix"):
        robot.RobotGeometry.from_mjmodel(m, prefix="other/")


def test_forward_kinematics_matches_mujoco(model, geom):
    rng = np.random.default_rng(0)
    q = _random_q(geom, rng, 12)
    fk = jax.jit(jax.vmap(lambda qq: robot.forward_kinematics(geom, qq[:7], qq[7:])))(q)
    wrist = _wrists(geom, q[:, :7])
    idx = robot.robot_index(model)
    ids = [model.body(robot.PREFIX + n).id for n in geom.body_names]
    data = mujoco.MjData(model)
    for k in range(len(q)):
        _set_q(model, data, idx, q[k])
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(fk[k, :, :3], data.xpos[ids], atol=FK_TOL_M)
        assert _angle(fk[k, :, 3:], data.xquat[ids]).max() < ANGLE_TOL
        np.testing.assert_allclose(wrist[k, :3], data.xpos[idx.wrist_body], atol=FK_TOL_M)


def test_sphere_model_lies_in_mujoco_geoms(model, geom):
    """Every sphere sits inside its MJCF geom (capsule axis / box) at random joint vectors, with
    the geom's radius: the sphere model is the MJCF geometry, placed by our FK."""
    s, nl = geom.num_spheres, geom.num_links
    assert 60 <= s <= 120 and nl == 15
    r = np.asarray(geom.sphere_radius)
    assert r.min() >= 0.006 and r.max() <= 0.02
    link, rigid = np.asarray(geom.link), np.asarray(geom.rigid)
    np.testing.assert_array_equal(link < 0, rigid)
    assert set(link[link >= 0]) == set(range(nl))
    rng = np.random.default_rng(1)
    idx = robot.robot_index(model)
    data = mujoco.MjData(model)
    body_ids = np.asarray([model.body(robot.PREFIX + n).id for n in geom.body_names])
    centers_fn = jax.jit(lambda q: robot.sphere_centers(geom, q[:7], q[7:]))
    for qk in _random_q(geom, rng, 3):
        centers = np.asarray(centers_fn(qk))
        _set_q(model, data, idx, qk)
        mujoco.mj_kinematics(model, data)
        for i in range(s):
            b = body_ids[int(geom.sphere_body[i])]
            geoms = range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b])
            inside = False
            for g in geoms:
                local = data.geom_xmat[g].reshape(3, 3).T @ (centers[i] - data.geom_xpos[g])
                size = model.geom_size[g]
                if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
                    inside |= (np.hypot(local[0], local[1]) < 1e-5
                               and abs(local[2]) <= size[1] + 1e-5 and abs(r[i] - size[0]) < 1e-7)
                else:
                    inside |= bool(np.all(np.abs(local) <= size[:3] - r[i] + 1e-5))
            assert inside, f"sphere {i} is not inside a geom of body {geom.body_names[b]}"


def test_contact_jacobian_matches_mj_jac(model, geom):
    rng = np.random.default_rng(2)
    idx = robot.robot_index(model)
    data = mujoco.MjData(model)
    jac_fn = jax.jit(lambda q: (
        robot.contact_jacobian(geom, q[:7], q[7:]), robot.contact_points(geom, q[:7], q[7:]),
        jax.jacfwd(lambda qh: robot.contact_points(geom, q[:7], qh))(q[7:])))
    for qk in _random_q(geom, rng, 2):
        jac, pts, autodiff = (np.asarray(x) for x in jac_fn(qk))
        np.testing.assert_allclose(jac, autodiff, atol=1e-6)  # geometric == autodiff Jacobian
        _set_q(model, data, idx, qk)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        for link in range(geom.num_links):
            b = model.body(robot.PREFIX + geom.body_names[int(geom.link_body[link])]).id
            jp = np.zeros((3, model.nv))
            mujoco.mj_jac(model, data, jp, None, pts[link].astype(np.float64), b)
            # float32 forward-mode derivatives of a ~13-link chain: 1e-5 m/rad.
            np.testing.assert_allclose(jac[link], jp[:, list(idx.hand_dof)], atol=1e-5)


def test_ik_reaches_reachable_targets(model, geom):
    rng = np.random.default_rng(3)
    q_true = _random_q(geom, rng, 64, shrink=0.8)[:, :7]
    targets = _wrists(geom, q_true)
    q_init = q_true + rng.normal(0.0, 0.3, q_true.shape).astype(np.float32)
    q, ok, pos_err, rot_err = robot.solve_ik(geom, targets, q_init, iters=60)
    assert float(jnp.mean(ok)) >= 0.95
    assert bool(jnp.all(jnp.isfinite(q)))
    assert bool(jnp.all((q >= geom.arm_lower) & (q <= geom.arm_upper)))
    # Verify the reported successes with MuJoCo's own kinematics.
    idx = robot.robot_index(model)
    data = mujoco.MjData(model)
    for k in np.flatnonzero(np.asarray(ok)):
        data.qpos[list(idx.arm_qpos)] = q[k]
        mujoco.mj_kinematics(model, data)
        assert np.linalg.norm(data.xpos[idx.wrist_body] - targets[k, :3]) < 1e-3
        angle = se3.quat_angle(jnp.asarray(data.xquat[idx.wrist_body], jnp.float32),
                               targets[k, 3:])
        assert float(angle) < math.radians(1.0)


def test_ik_from_default_posture_and_unreachable(geom):
    """Targets near the workspace the primitives use, solved from the fixed seed, mixed with
    unreachable ones that must come back ok = False and finite (same batch size as above, so
    the jitted solver compiles once)."""
    rng = np.random.default_rng(4)
    seed = np.asarray(robot.default_arm_posture())
    q_true = np.clip(seed + rng.uniform(-0.5, 0.5, (56, 7)), geom.arm_lower, geom.arm_upper)
    targets = _wrists(geom, q_true.astype(np.float32))
    far = np.tile(np.array([[2.0, 1.0, 1.5, 1, 0, 0, 0], [0.0, -0.55, -1.0, 0, 1, 0, 0]],
                           np.float32), (4, 1))
    targets = jnp.concatenate([targets, jnp.asarray(far)])
    q, ok, pos_err, rot_err = robot.solve_ik(geom, targets, seed, iters=60)
    assert float(jnp.mean(ok[:56])) >= 0.9
    np.testing.assert_array_equal(ok, (pos_err < 1e-3) & (rot_err < math.radians(1)))
    assert not bool(jnp.any(ok[56:])) and bool(jnp.all(pos_err[56:] > 0.3))
    assert bool(jnp.all(jnp.isfinite(q)))
    with pytest.raises(ValueError, match="target_wrist"):
        robot.solve_ik(geom, targets[0], seed)
    with pytest.raises(ValueError, match="q_arm"):
        robot.wrist_pose(geom, jnp.zeros(6))


# ------------------------------------------------------------------------------------------
# Synergy model
# ------------------------------------------------------------------------------------------


def test_synergy_params_from_mjcf(model, params):
    jid = [model.joint(robot.PREFIX + n).id for n in robot.HAND_JOINTS]
    np.testing.assert_allclose(params.E, model.jnt_stiffness[jid])
    np.testing.assert_allclose(params.q_open, model.qpos_spring[model.jnt_qposadr[jid]])
    assert float(jnp.sum(params.R > 0)) == 15  # 15 flexion joints on the tendon, abductions off
    a, b = robot.synergy_matrices(params)
    # The closed hand (sigma = 1, no contact) stays inside the joint limits.
    geom = robot.RobotGeometry.from_mjmodel(model)
    closed = robot.hand_posture(params, robot.GRASP, 1.0)
    assert bool(jnp.all((closed >= geom.hand_lower) & (closed <= geom.hand_upper)))
    assert bool(jnp.all((params.q_poke >= geom.hand_lower) & (params.q_poke <= geom.hand_upper)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_eq12_matches_kkt_solution(params, seed):
    """Eq. 12 equals the constrained minimum of 1/2 dq^T E dq - tau^T dq s.t. R dq = s, solved
    as a KKT system with numpy (independent of the closed form)."""
    rng = np.random.default_rng(seed)
    tau = rng.normal(0, 0.1, 19)
    sigma = rng.uniform(0, 1)
    e, r = np.asarray(params.E, np.float64), np.asarray(params.R, np.float64)
    kkt = np.zeros((20, 20))
    kkt[:19, :19] = np.diag(e)
    kkt[:19, 19] = r
    kkt[19, :19] = r
    rhs = np.concatenate([tau, [float(params.sigma_scale) * sigma]])
    dq = np.linalg.solve(kkt, rhs)[:19]
    q = robot.hand_configuration(params, sigma, jnp.asarray(tau, jnp.float32))
    np.testing.assert_allclose(q, np.asarray(params.q_open) + dq, rtol=1e-4, atol=1e-6)
    a, b = (np.asarray(x, np.float64) for x in robot.synergy_matrices(params))
    np.testing.assert_allclose(a, a.T, atol=1e-6)
    np.testing.assert_allclose(r @ a, 0.0, atol=1e-6)  # held tendon: torques cannot move it
    np.testing.assert_allclose(r @ b, 1.0, rtol=1e-5)
    slack = robot.slack_hand_configuration(params, jnp.asarray(tau, jnp.float32))
    np.testing.assert_allclose(slack, np.asarray(params.q_open) + tau / e, rtol=1e-5, atol=1e-7)


def _settle(model, data, tip_forces, steps):
    """Step with constant world-frame forces applied at fingertip sites."""
    idx = robot.robot_index(model)
    for _ in range(steps):
        data.qfrc_applied[:] = 0.0
        for k, f in tip_forces.items():
            s = idx.tip_sites[k]
            mujoco.mj_applyFT(model, data, np.asarray(f, float), np.zeros(3), data.site_xpos[s],
                              model.site_bodyid[s], data.qfrc_applied)
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)


def _tip_torques(model, data, tip_forces):
    idx = robot.robot_index(model)
    tau = np.zeros(19)
    for k, f in tip_forces.items():
        s = idx.tip_sites[k]
        jp = np.zeros((3, model.nv))
        mujoco.mj_jac(model, data, jp, None, data.site_xpos[s], model.site_bodyid[s])
        tau += jp[:, list(idx.hand_dof)].T @ np.asarray(f)
    return tau


def test_held_tendon_matches_eq12_in_mujoco(hand_model):
    """Hold the tendon at sigma, push fingertips, settle in MuJoCo and compare with eq. 12.

    MuJoCo's motor is a position actuator of finite gain kp, so its equilibrium is the
    stiffness-weighted solution of (E + kp R^T R) dq = tau + kp R^T s, which must match to
    1e-4 rad (settling residual). Eq. 12 is its kp -> infinity limit: the tendon stretches by
    (tendon force) / kp, so eq. 12 may differ by about k_t / kp of the synergy motion, with
    k_t = (R E^-1 R^T)^-1 the hand's tendon-space stiffness; we allow twice that.
    """
    m = hand_model
    params = robot.SynergyParams.from_mjmodel(m)
    idx = robot.robot_index(m)
    data = mujoco.MjData(m)
    sigma = 0.5
    data.ctrl[idx.motor] = float(robot.tendon_ctrl(params, robot.GRASP, sigma))
    # Hand frame = world frame here: +x is the palm side, so -x pushes fingers open.
    forces = {1: [-1.0, 0.0, 0.0], 2: [-0.6, 0.2, 0.0], 0: [0.0, -0.6, 0.0]}
    _settle(m, data, forces, 3000)
    assert np.abs(data.qvel).max() < 1e-6
    q_mj = data.qpos[list(idx.hand_qpos)]
    tau = _tip_torques(m, data, forces)

    e, r = np.asarray(params.E, np.float64), np.asarray(params.R, np.float64)
    kp = m.actuator_gainprm[idx.motor, 0]
    s = float(params.sigma_scale) * sigma
    q_finite = np.asarray(params.q_open) + np.linalg.solve(np.diag(e) + kp * np.outer(r, r),
                                                           tau + kp * r * s)
    np.testing.assert_allclose(q_mj, q_finite, atol=1e-4)

    q12 = np.asarray(robot.hand_configuration(params, sigma, jnp.asarray(tau, jnp.float32)))
    k_t = 1.0 / np.sum(r * r / e)
    _, b = robot.synergy_matrices(params)
    tol = 2.0 * k_t / kp * np.abs(np.asarray(b) * s).max() + 1e-4
    np.testing.assert_allclose(q_mj, q12, atol=tol)
    # The fingers really moved: contact deflection well above the tolerance.
    q0 = np.asarray(robot.hand_posture(params, robot.GRASP, sigma))
    assert np.abs(q_mj - q0).max() > 4 * tol


def test_held_tendon_with_contact_free_jacobian(hand_model):
    """The stop model evaluates J at the contact-free q0 (our JAX FK). With 0.2 N tip loads the
    hand deflects ~0.02 rad, and the Jacobian's change over that deflection changes tau by a
    few percent: allow 10 % of the deflection."""
    m = hand_model
    params = robot.SynergyParams.from_mjmodel(m)
    # The fixed-arm hand sits at the origin like the full robot's hand at q_arm = 0.
    geom = robot.RobotGeometry.from_mjmodel(robot.load_robot_model())
    idx = robot.robot_index(m)
    data = mujoco.MjData(m)
    sigma = 0.3
    data.ctrl[idx.motor] = float(robot.tendon_ctrl(params, robot.GRASP, sigma))
    forces = {1: [-0.2, 0.0, 0.0], 3: [-0.2, 0.0, 0.05]}
    _settle(m, data, forces, 3000)
    q_mj = data.qpos[list(idx.hand_qpos)]
    q0 = robot.hand_posture(params, robot.GRASP, sigma)
    tips = {k: (geom.body_index(robot.FINGER_TIPS[k].replace("tip", "distal")),
                m.site_pos[idx.tip_sites[k]]) for k in forces}

    def tip_points(qh):
        poses = robot.forward_kinematics(geom, jnp.zeros(7), qh)
        return jnp.stack([se3.pose_apply(poses[b], jnp.asarray(p, jnp.float32)[None])[0]
                          for b, p in tips.values()])

    jac = jax.jit(jax.jacfwd(tip_points))(q0)  # [n, 3, 19]
    tau = sum(jac[i].T @ jnp.asarray(f, jnp.float32) for i, f in enumerate(forces.values()))
    q12 = np.asarray(robot.hand_configuration(params, sigma, tau))
    deflection = np.abs(q_mj - np.asarray(q0)).max()
    assert deflection > 0.01
    # Finite motor gain (see the test above) plus 10 % of the deflection for the Jacobian.
    e, r = np.asarray(params.E), np.asarray(params.R)
    _, b = robot.synergy_matrices(params)
    gain_gap = 2.0 / np.sum(r * r / e) / m.actuator_gainprm[idx.motor, 0] * np.abs(
        np.asarray(b) * float(params.sigma_scale) * sigma).max()
    np.testing.assert_allclose(q_mj, q12, atol=gain_gap + 0.1 * deflection)


def test_slack_tendon_each_finger_a_spring(hand_model):
    """Slack tendon (ctrl below any reachable length): the motor force is exactly 0 and each
    joint deflects by E^-1 J^T f independently."""
    m = hand_model
    params = robot.SynergyParams.from_mjmodel(m)
    idx = robot.robot_index(m)
    data = mujoco.MjData(m)
    data.ctrl[idx.motor] = float(robot.tendon_ctrl(params, robot.SPRING, 0.0))
    forces = {1: [0.4, 0.0, 0.0], 4: [0.3, 0.0, 0.0]}  # push index and little towards the palm
    _settle(m, data, forces, 3000)
    assert data.actuator_force[idx.motor] == 0.0
    q_mj = data.qpos[list(idx.hand_qpos)]
    tau = _tip_torques(m, data, forces)
    expected = np.asarray(params.q_open) + tau / np.asarray(params.E)
    np.testing.assert_allclose(q_mj, expected, atol=1e-4)
    moved = np.abs(q_mj - np.asarray(params.q_open)) > 1e-3
    names = [robot.HAND_JOINTS[i] for i in np.flatnonzero(moved)]
    assert names and all(n.startswith(("index", "little")) for n in names)


def test_poke_equalities_lock_the_fist(hand_model):
    m = hand_model
    params = robot.SynergyParams.from_mjmodel(m)
    idx = robot.robot_index(m)
    data = mujoco.MjData(m)
    data.eq_active[list(idx.poke_eq)] = 1
    data.ctrl[idx.motor] = float(robot.tendon_ctrl(params, robot.POKE, 0.0))
    _settle(m, data, {1: [0.0, 0.0, -0.5]}, 2000)  # push the index tip along the finger
    # Soft equality constraints: the 0.5 N load moves the locked joints by < 0.02 rad.
    np.testing.assert_allclose(data.qpos[list(idx.hand_qpos)], params.q_poke, atol=0.02)


def test_wrist_sensor_reads_applied_load(hand_model):
    """A static force on the palm is balanced through the F/T site: the sensor reads the force
    the sensor exerts on the hand, -f, in the site frame (= world here)."""
    m = hand_model
    idx = robot.robot_index(m)
    data = mujoco.MjData(m)
    data.ctrl[idx.motor] = float(robot.SynergyParams.from_mjmodel(m).ctrl_slack)
    f = np.array([1.0, -2.0, 0.5])
    data.xfrc_applied[idx.wrist_body, :3] = f
    for _ in range(500):
        mujoco.mj_step(m, data)
    mujoco.mj_forward(m, data)
    np.testing.assert_allclose(data.sensordata[idx.force_adr:idx.force_adr + 3], -f, atol=1e-3)


def test_offset_norms_brute_force():
    rng = np.random.default_rng(5)
    dq = rng.normal(size=(4, 19))
    sq = rng.uniform(0.01, 0.2, 19)
    m_q = np.diag(1.0 / sq**2)
    ref = np.array([math.sqrt(d @ m_q @ d) for d in dq])
    np.testing.assert_allclose(robot.joint_offset_norm(dq, sq), ref, rtol=1e-5)
    f, t, f0, t0 = rng.normal(size=(4, 5, 3))
    ref = [np.linalg.norm(f[i] - f0[i]) + np.linalg.norm(t[i] - t0[i]) / 0.2 for i in range(5)]
    np.testing.assert_allclose(robot.wrench_offset_norm(f, t, f0, t0), ref, rtol=1e-5)
    with pytest.raises(ValueError, match="lam"):
        robot.wrench_offset_norm(f, t, f0, t0, lam=0.0)


# ------------------------------------------------------------------------------------------
# Sweep
# ------------------------------------------------------------------------------------------


def _actions_for(geom, t=6):
    """Three unbatched actions (one per primitive) along a short arm motion."""
    seed = robot.default_arm_posture()
    q_arm = seed + jnp.linspace(0.0, 0.2, t)[:, None] * jnp.ones(7)
    wrist = _wrists(geom, q_arm)
    sigma = jnp.linspace(0.0, 1.0, t)
    return Actions(primitive=jnp.arange(3, dtype=jnp.int32),
                   wrist=jnp.broadcast_to(wrist, (3, t, 7)),
                   sigma=jnp.stack([jnp.zeros(t), sigma, jnp.zeros(t)]),
                   q_arm=jnp.broadcast_to(q_arm, (3, t, 7)), valid=jnp.ones(3, bool))


def test_sweep_shapes_labels_and_compliance(geom, params):
    t = 6
    acts = _actions_for(geom, t)
    out = jax.jit(jax.vmap(lambda a: robot.sweep(geom, params, a)))(acts)
    s, nl = geom.num_spheres, geom.num_links
    assert out.centers.shape == (3, t, s, 3) and out.radii.shape == (3, s)
    assert out.contact_jac.shape == (3, t, nl, 3, 19) and out.compliance.shape == (3, 19, 19)
    assert not bool(jnp.any(jnp.isnan(out.contact_jac)))
    # spring: labels from the model, slack compliance E^-1
    np.testing.assert_array_equal(out.rigid[0], geom.rigid)
    np.testing.assert_allclose(out.compliance[0], np.diag(1 / np.asarray(params.E)), rtol=1e-6)
    # grasp: held-tendon compliance A; hand follows q0 = q_open + B s sigma(t)
    a, _ = robot.synergy_matrices(params)
    np.testing.assert_allclose(out.compliance[1], a, atol=1e-7)
    q_last = robot.hand_posture(params, robot.GRASP, 1.0)
    centers = jax.jit(robot.sphere_centers)
    np.testing.assert_allclose(out.centers[1, -1], centers(geom, acts.q_arm[1, -1], q_last),
                               atol=1e-6)
    # poke: every sphere rigid, no compliant link, stiff
    assert bool(jnp.all(out.rigid[2])) and bool(jnp.all(out.link[2] == -1))
    assert not bool(jnp.any(out.compliance[2]))
    np.testing.assert_allclose(out.centers[2, 0], centers(geom, acts.q_arm[2, 0], params.q_poke),
                               atol=1e-6)
    # The hand spheres follow the wrist pose: the first centre is in the hand near the wrist.
    assert float(jnp.min(jnp.linalg.norm(out.centers[0, 0] - acts.wrist[0, 0, :3], axis=-1))) < 0.1
    with pytest.raises(ValueError, match="unbatched"):
        robot.sweep(geom, params, acts)


def test_rigid_sweep_marks_all_spheres_rigid(geom, params):
    """The rigid hand's fast model: every sphere rigid (no compliant link, zero compliance) for
    every primitive, on the same geometry as the soft hand's sweep."""
    acts = _actions_for(geom)
    both = jax.jit(jax.vmap(lambda a: (robot.sweep(geom, params, a),
                                       robot.sweep(geom, params, a, rigid_hand=True))))
    soft, hard = both(acts)
    assert not bool(jnp.all(soft.rigid[0]))  # the soft spring hand has compliant fingers
    assert bool(jnp.all(hard.rigid)) and bool(jnp.all(hard.link == -1))
    assert not bool(jnp.any(hard.compliance))
    np.testing.assert_array_equal(hard.centers, soft.centers)
    np.testing.assert_array_equal(hard.contact_jac, soft.contact_jac)
    np.testing.assert_array_equal(hard.radii, soft.radii)


def test_sphere_margin_grows_active_spheres_only(geom, params):
    """``margin`` adds to every active radius and to nothing else; inactive (radius <= 0)
    spheres stay inactive; a zero margin is the identity."""
    acts = _actions_for(geom)
    one = jax.tree.map(lambda x: x[0], acts)
    base = robot.sweep(geom, params, one)
    grown = robot.sweep(geom, params, one, margin=0.004)
    np.testing.assert_allclose(grown.radii, base.radii + 0.004, rtol=0, atol=1e-7)
    for f in ("centers", "rigid", "link", "contact_jac", "compliance"):
        np.testing.assert_array_equal(getattr(grown, f), getattr(base, f))
    holes = dataclasses.replace(base, radii=base.radii.at[:3].set(0.0))
    out = robot.inflate_sweep(holes, 0.004)
    assert np.all(np.asarray(out.radii[:3]) == 0.0)
    np.testing.assert_allclose(out.radii[3:], base.radii[3:] + 0.004, atol=1e-7)
    assert robot.inflate_sweep(base, 0.0) is base


@pytest.mark.parametrize("rigid_hand, margin", [(False, 0.0), (True, 0.004)])
def test_sweep_model_equals_sweep(geom, params, rigid_hand, margin):
    """``SweepModel(rigid_hand, margin)`` is ``robot.sweep`` with those options: bit for bit
    when both are jitted with the geometry and parameters as arguments (all primitives), and
    when both run eagerly."""
    acts = _actions_for(geom)
    model = robot.SweepModel(rigid_hand=rigid_hand, margin=margin)
    got = jax.jit(jax.vmap(model, in_axes=(None, None, 0)))(geom, params, acts)
    ref = jax.jit(jax.vmap(lambda g, p, a: robot.sweep(g, p, a, rigid_hand=rigid_hand,
                                                        margin=margin),
                           in_axes=(None, None, 0)))(geom, params, acts)
    one = jax.tree.map(lambda x: x[1], acts)
    got_one = model(geom, params, one)
    ref_one = robot.sweep(geom, params, one, rigid_hand=rigid_hand, margin=margin)
    for f in ("centers", "radii", "rigid", "link", "contact_jac", "compliance"):
        np.testing.assert_array_equal(getattr(got, f), getattr(ref, f))
        np.testing.assert_array_equal(getattr(got_one, f), getattr(ref_one, f))


def test_sweep_model_hashes_by_value_and_shares_one_program(geom, params):
    """Equal fields -> equal and equal hashes (whatever numeric type the margin came in), so a
    jitted function taking the model as a static argument traces once for both; other fields
    -> a different model and a new trace."""
    a = robot.SweepModel(rigid_hand=True, margin=0.004)
    b = robot.SweepModel(rigid_hand=np.bool_(True), margin=np.float64(0.004))
    assert a == b and hash(a) == hash(b) and a is not b
    assert type(b.margin) is float and type(b.rigid_hand) is bool
    assert robot.SweepModel() == robot.SweepModel(False, 0) and robot.SweepModel() != a
    assert len({a, b, robot.SweepModel(), robot.SweepModel(margin=0.004)}) == 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.margin = 0.0
    with pytest.raises(ValueError, match="finite"):
        robot.SweepModel(margin=float("nan"))
    with pytest.raises(TypeError, match="bool"):
        robot.SweepModel(rigid_hand=1)

    traces = []

    @partial(jax.jit, static_argnums=0)
    def radii(sweep_fn, g, p, one):
        traces.append(sweep_fn)
        return sweep_fn(g, p, one).radii

    one = jax.tree.map(lambda x: x[0], _actions_for(geom))
    r_a = radii(a, geom, params, one)
    r_b = radii(b, geom, params, one)
    assert len(traces) == 1
    np.testing.assert_array_equal(r_a, r_b)
    radii(robot.SweepModel(), geom, params, one)
    assert len(traces) == 2


# ------------------------------------------------------------------------------------------
# Rigid hand (compliance ablation)
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rigid_hand_model():
    m = robot.load_robot_model(fixed_arm=True, hand="rigid")
    m.opt.gravity[:] = 0.0
    return m


def test_stiffen_hand_scales_every_hand_term(hand_model, rigid_hand_model):
    soft, hard = hand_model, rigid_hand_model
    k = robot.RIGID_HAND_FACTOR
    i_s, i_h = robot.robot_index(soft), robot.robot_index(hard)
    jid = [mujoco.mj_name2id(soft, mujoco.mjtObj.mjOBJ_JOINT, robot.PREFIX + n)
           for n in robot.HAND_JOINTS]
    np.testing.assert_allclose(hard.jnt_stiffness[jid], k * soft.jnt_stiffness[jid])
    for name in ("dof_damping", "dof_armature"):
        np.testing.assert_allclose(getattr(hard, name)[list(i_h.hand_dof)],
                                   k * getattr(soft, name)[list(i_s.hand_dof)])
    np.testing.assert_allclose(hard.actuator_gainprm[i_h.motor, 0],
                               k * soft.actuator_gainprm[i_s.motor, 0])
    np.testing.assert_allclose(hard.actuator_biasprm[i_h.motor, :3],
                               k * soft.actuator_biasprm[i_s.motor, :3])
    np.testing.assert_allclose(hard.actuator_forcerange[i_h.motor],
                               k * soft.actuator_forcerange[i_s.motor])
    # Same synergy closure (B is invariant under E -> kE), k times less contact compliance.
    p_s, p_h = robot.SynergyParams.from_mjmodel(soft), robot.SynergyParams.from_mjmodel(hard)
    (a_s, b_s), (a_h, b_h) = robot.synergy_matrices(p_s), robot.synergy_matrices(p_h)
    np.testing.assert_allclose(b_h, b_s, rtol=1e-5)
    np.testing.assert_allclose(a_h, a_s / k, rtol=1e-4, atol=1e-9)
    for f in ("R", "sigma_scale", "q_open", "q_poke", "ctrl_slack"):
        np.testing.assert_array_equal(getattr(p_h, f), getattr(p_s, f))
    # The arm is untouched.
    arm = list(i_s.arm_dof)
    np.testing.assert_array_equal(hard.dof_armature[arm], soft.dof_armature[arm])


@pytest.mark.parametrize("primitive,sigma", [(robot.GRASP, 0.7), (robot.SPRING, 0.0),
                                             (robot.POKE, 0.0)])
def test_rigid_hand_same_posture_no_deflection(hand_model, rigid_hand_model, primitive, sigma):
    """Unloaded, the rigid hand settles where the soft one does (same synergy closure, poke
    still locks); under the same fingertip loads the soft hand deflects by centiradians and the
    rigid one by less than 1/20 of that."""
    forces = {1: [-1.0, 0.0, 0.0], 2: [-0.6, 0.2, 0.0], 0: [0.0, -0.6, 0.0]}
    if primitive == robot.SPRING:
        forces = {1: [0.4, 0.0, 0.0], 4: [0.3, 0.0, 0.0]}
    q = {}
    for name, m in (("soft", hand_model), ("rigid", rigid_hand_model)):
        params = robot.SynergyParams.from_mjmodel(m)
        idx = robot.robot_index(m)
        for loaded in (False, True):
            data = mujoco.MjData(m)
            data.ctrl[idx.motor] = float(robot.tendon_ctrl(params, primitive, sigma))
            data.eq_active[list(idx.poke_eq)] = primitive == robot.POKE
            _settle(m, data, forces if loaded else {}, 2500)
            assert np.abs(data.qvel).max() < 1e-5
            q[name, loaded] = data.qpos[list(idx.hand_qpos)].copy()
    np.testing.assert_allclose(q["rigid", False], q["soft", False], atol=2e-3)
    soft_defl = np.abs(q["soft", True] - q["soft", False]).max()
    rigid_defl = np.abs(q["rigid", True] - q["rigid", False]).max()
    if primitive != robot.POKE:  # the locked fist is stiff in both hands
        assert soft_defl > 0.02
    assert rigid_defl < soft_defl / 20 + 1e-4


def test_hand_switch_rejects_bad_values():
    with pytest.raises(ValueError, match="hand"):
        robot.hand_extras("metal")
    with pytest.raises(ValueError, match="hand"):
        robot.robot_spec(hand="wood")
    with pytest.raises(ValueError, match="factor"):
        robot.stiffen_hand(robot.robot_spec(), factor=0.5)
    with pytest.raises(ValueError, match="attach"):
        robot.stiffen_hand(mujoco.MjSpec())


RIGID_T = 6


@pytest.fixture(scope="module")
def box_worlds():
    """Soft- and rigid-hand execution models of the built-in box and two contact actions onto
    its top: fingers closing (grasp) and the open hand pressed down (spring)."""
    from nbpe import actions, execute
    from nbpe.scene import Scene

    cfg = execute.ExecConfig(substeps=50, settle_steps=40, hold_steps=20)
    acfg = actions.ActionConfig(n_waypoints=RIGID_T, standoff=0.03, through=0.02)
    scen = [(robot.GRASP, (0.0, 0.0, 0.08)), (robot.SPRING, (0.0, 0.0, 0.07))]
    worlds = {}
    for hand in robot.HANDS:
        model = execute.build_execution_model(Scene(object="box"), config=cfg,
                                              extras=robot.hand_extras(hand))
        geom = robot.RobotGeometry.from_mjmodel(model)
        params = robot.SynergyParams.from_mjmodel(model)
        rest = mujoco.MjData(model)
        mujoco.mj_forward(model, rest)
        for _ in range(200):  # the box settles on the table
            mujoco.mj_step(model, rest)
        n = len(scen)
        acts = actions.build_actions(
            geom, params, jnp.asarray([p for p, _ in scen]),
            jnp.asarray([t for _, t in scen], jnp.float32),
            jnp.tile(jnp.asarray([0.0, 0.0, -1.0]), (n, 1)), jnp.full((n,), -np.pi),
            config=acfg)
        assert bool(jnp.all(acts.valid))
        worlds[hand] = dict(model=model, geom=geom, params=params, rest=rest, acts=acts)

    def run(hand, i, **overrides):
        w = worlds[hand]
        data = mujoco.MjData(w["model"])
        mujoco.mj_copyData(data, w["model"], w["rest"])
        one = jax.tree.map(lambda x: x[i], w["acts"])
        return execute.execute_action(w["model"], data, w["geom"], w["params"], one,
                                      config=dataclasses.replace(cfg, **overrides))

    return cfg, run


@pytest.mark.parametrize("i", [0, 1])
def test_rigid_hand_contact_stops_on_wrench_never_joint_offset(box_worlds, i):
    """With the default thresholds the rigid hand's contact stops on the wrench rule. With the
    wrench rule out of the way (1 kN) the soft grasp's closing fingers pass the joint-offset
    threshold while the rigid hand's joint offset stays below it along the whole path."""
    cfg, run = box_worlds
    r = run("rigid", i)
    assert r.reason == "wrench" and r.contact[r.stop_time]
    assert np.nanmax(r.joint_offset) < cfg.q_thres
    off = run("rigid", i, wrench_threshold=1e3)
    assert off.reason != "joint_offset" and off.contact.any()
    assert np.nanmax(off.joint_offset) < cfg.q_thres
    if i == 0:
        soft = run("soft", i, wrench_threshold=1e3)
        assert soft.reason == "joint_offset"
        assert np.nanmax(off.joint_offset) < np.nanmax(soft.joint_offset)
