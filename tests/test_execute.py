"""Executor (MuJoCo C engine) and MJX rollouts: the stop rule against brute force, each stop
reason, the state left behind, the fast model's agreement in a clear-cut case (nbpe.validation),
and MJX against the C engine.

Scene: the built-in 14 x 9 x 6 cm box (one convex part, so MJX compiles one mesh collision
function) upright at the origin; short paths (T = 6 waypoints over 5 cm) so every test is a
few hundred physics steps.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from nbpe import actions, belief, execute, gain, objects, robot, stop_rule, validation
from nbpe.execute import c_engine, mjx_engine
from nbpe.execute import model as exec_model
from nbpe.scene import Scene

# One xdist group with tests/test_mjx_sharding.py (its file alone sorts last; conftest.py).
XDIST_GROUP = "engines"

T = 6
CFG = execute.ExecConfig(substeps=50, settle_steps=40, hold_steps=20)
ACFG = actions.ActionConfig(n_waypoints=T, standoff=0.03, through=0.02)
# Scenarios (primitive, tool target, approach, roll), all valid candidates:
POKE_TOP = (robot.POKE, (0.0, 0.0, 0.06), (0.0, 0.0, -1.0), -np.pi)  # fist onto the box top
GRASP_TOP = (robot.GRASP, (0.0, 0.0, 0.08), (0.0, 0.0, -1.0), -np.pi)  # fingers close on top
FAR = (robot.SPRING, (0.3, 0.25, 0.1), (0.0, 0.0, -1.0), np.pi / 2)  # 30 cm from the box
FAR_GRASP = (robot.GRASP, (0.3, 0.25, 0.1), (0.0, 0.0, -1.0), -np.pi / 2)  # closes in the air
SCENARIOS = (POKE_TOP, GRASP_TOP, FAR, FAR_GRASP)


@pytest.fixture(scope="module")
def world():
    scene = Scene(object="box")
    model = execute.build_execution_model(scene, config=CFG)
    geom = robot.RobotGeometry.from_mjmodel(model)
    params = robot.SynergyParams.from_mjmodel(model)
    rest = mujoco.MjData(model)
    mujoco.mj_forward(model, rest)
    for _ in range(200):  # let the box settle into its contact with the table
        mujoco.mj_step(model, rest)
    acts = actions.build_actions(
        geom, params, jnp.asarray([s[0] for s in SCENARIOS]),
        jnp.asarray([s[1] for s in SCENARIOS], jnp.float32),
        jnp.asarray([s[2] for s in SCENARIOS], jnp.float32),
        jnp.asarray([s[3] for s in SCENARIOS], jnp.float32), config=ACFG)
    assert bool(jnp.all(acts.valid))
    return dict(scene=scene, model=model, geom=geom, params=params, rest=rest, acts=acts)


def _one(acts, i):
    return jax.tree.map(lambda x: x[i], acts)


def _run_with_data(world, i, config=CFG, **kw):
    """Execute scenario ``i`` from the settled scene: ``(result, the MjData it ran in)``."""
    data = mujoco.MjData(world["model"])
    mujoco.mj_copyData(data, world["model"], world["rest"])
    res = execute.execute_action(world["model"], data, world["geom"], world["params"],
                                 _one(world["acts"], i), config=config, **kw)
    return res, data


def _run(world, i, config=CFG, **kw):
    return _run_with_data(world, i, config, **kw)[0]


@pytest.fixture(scope="module")
def runs(world):
    return [_run_with_data(world, i) for i in range(3)]


@pytest.fixture(scope="module")
def results(runs):
    return [r for r, _ in runs]


# ---------------------------------------------------------------------------------------------
# Configuration and formulas
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("field,value", [("substeps", 0), ("settle_steps", 0),
                                         ("wrench_threshold", 0.0), ("q_thres", -1.0),
                                         ("joint_sigma", float("nan")), ("reference", "x"),
                                         ("monitor", "sometimes"), ("joint_noise", -0.1),
                                         ("max_geom_pairs", 0), ("max_speed", 0.0),
                                         ("max_speed", float("inf"))])
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        execute.ExecConfig(**{field: value})


def test_q_weights_follow_sigma_q():
    cfg = execute.ExecConfig(joint_sigma=0.02)
    np.testing.assert_allclose(cfg.sigma_q(), np.full(robot.N_HAND, 0.02))
    np.testing.assert_allclose(cfg.q_weights(), np.full(robot.N_HAND, 2500.0), rtol=1e-6)


def test_stop_rule_offsets_against_the_formulas_in_numpy_and_jax():
    """Eqs. 10-11 written out per component in the test; numpy inputs stay float64 numpy (the
    C engine's loop), JAX inputs give float32 JAX arrays (the MJX engine) of the same value."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        f, tau, f0, tau0 = rng.normal(size=(4, 3)) * [[5.0], [0.5], [5.0], [0.5]]
        dq, sig = rng.normal(size=19) * 0.1, rng.uniform(0.01, 0.1, 19)
        w_ref = (sum((f[i] - f0[i]) ** 2 for i in range(3)) ** 0.5 +
                 sum((tau[i] - tau0[i]) ** 2 for i in range(3)) ** 0.5 / 0.2)
        q_ref = sum((dq[j] / sig[j]) ** 2 for j in range(19)) ** 0.5
        w = stop_rule.wrench_offset_norm(f, tau, f0, tau0, 0.2)
        q = stop_rule.joint_offset_norm(dq, sig)
        assert isinstance(w, np.floating) and isinstance(q, np.floating)
        np.testing.assert_allclose([w, q], [w_ref, q_ref], rtol=1e-12)
        wj = stop_rule.wrench_offset_norm(*(jnp.asarray(x, jnp.float32) for x in
                                            (f, tau, f0, tau0)), 0.2)
        qj = stop_rule.joint_offset_norm(jnp.asarray(dq, jnp.float32), sig)
        assert isinstance(wj, jax.Array) and wj.dtype == jnp.float32 == qj.dtype
        np.testing.assert_allclose([float(wj), float(qj)], [w_ref, q_ref], rtol=1e-5)
    with pytest.raises(ValueError, match="lam"):
        stop_rule.wrench_offset_norm(f, tau, f0, tau0, 0.0)


def test_first_stop_is_the_first_reading_over_a_threshold():
    """Readings in time order through ``first_stop`` against a plain loop: the first reading
    over either threshold sets (segment, reason), the wrench first when both pass; later
    readings and unchecked ones change nothing. Also under ``jax.jit`` over the readings."""
    rng = np.random.default_rng(1)
    t_n, w_th, q_th = 7, 3.0, 8.0
    for trial in range(200):
        n = int(rng.integers(1, 30))
        seg = np.sort(rng.integers(0, t_n, n))
        w = rng.uniform(0.0, 3.3, n)
        q = rng.uniform(0.0, 8.8, n)
        check = rng.random(n) < 0.8
        expect = (t_n, "completed")
        for i in range(n):
            if check[i] and (w[i] > w_th or q[i] > q_th):
                expect = (int(seg[i]), "wrench" if w[i] > w_th else "joint_offset")
                break
        stop, reason = t_n, stop_rule.COMPLETED
        for i in range(n):
            stop, reason, _ = stop_rule.first_stop(stop, reason, seg[i], w[i], q[i], w_th, q_th,
                                                   n_waypoints=t_n, check=check[i])
        assert (int(stop), stop_rule.REASONS[int(reason)]) == expect, trial
        if trial < 3:  # the same rule traced, as the MJX engine runs it inside lax.scan
            s, r = jax.jit(_scan_first_stop, static_argnums=(4, 5, 6))(
                jnp.asarray(seg, jnp.int32), jnp.asarray(w, jnp.float32),
                jnp.asarray(q, jnp.float32), jnp.asarray(check), w_th, q_th, t_n)
            assert (int(s), stop_rule.REASONS[int(r)]) == expect


def _scan_first_stop(seg, w, q, check, w_th, q_th, t_n):
    def body(carry, x):
        stop, reason, _ = stop_rule.first_stop(*carry, *x[:3], w_th, q_th, n_waypoints=t_n,
                                               check=x[3])
        return (stop, reason), None

    init = (jnp.int32(t_n), jnp.int32(stop_rule.COMPLETED))
    return jax.lax.scan(body, init, (seg, w, q, check))[0]


def test_execution_model_settings(world):
    m = world["model"]
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.iterations == CFG.solver_iterations
    names = {m.numeric(i).name: float(m.numeric(i).data[0]) for i in range(m.nnumeric)}
    assert names == {"max_geom_pairs": CFG.max_geom_pairs,
                     "max_contact_points": CFG.max_contact_points}


def test_model_without_robot_is_refused(world):
    m = mujoco.MjModel.from_xml_string("<mujoco/>")
    with pytest.raises(ValueError, match="robot"):
        execute.execute_action(m, mujoco.MjData(m), world["geom"], world["params"],
                               _one(world["acts"], 0))


def test_rejects_batched_action(world):
    d = mujoco.MjData(world["model"])
    with pytest.raises(ValueError, match="unbatched"):
        execute.execute_action(world["model"], d, world["geom"], world["params"], world["acts"])


# ---------------------------------------------------------------------------------------------
# Stop reasons (C engine)
# ---------------------------------------------------------------------------------------------


def test_rigid_contact_stops_on_wrench(results):
    """The locked poke fist driven onto the box top: the F/T offset stops it in the segment
    where contact starts, before the box moves more than a millimetre."""
    r = results[0]
    assert r.reason == "wrench" and r.stopped
    assert r.contact[r.stop_time] and not r.contact[:r.stop_time].any()
    assert r.wrench_offset[r.stop_time] > CFG.wrench_threshold
    assert np.all(r.wrench_offset[:r.stop_time] <= CFG.wrench_threshold)
    assert np.all(np.isnan(r.wrench_offset[r.stop_time + 1:]))
    assert np.all(np.isnan(r.q_arm[r.stop_time + 1:]))
    assert r.displacement_pos_at_stop < 2e-3


def test_stop_progress_is_the_physics_step_the_rule_tripped_at(world, results):
    """``stop_progress`` counts the physics steps of the path up to the stop: without the
    retract the executor simulates settle + ``stop_progress * substeps`` + hold steps; it lies
    in ``(stop_time - 1, stop_time]`` and is ``T`` for a completed action. MJX (float32 and
    its own collision) reports it within one waypoint of the C engine."""
    norec = dataclasses.replace(CFG, retract=False)
    for i in range(3):
        r = _run(world, i, norec)
        assert r.stop_time == results[i].stop_time
        assert r.stop_progress == results[i].stop_progress
        if r.stopped:
            assert r.stop_time - 1 < r.stop_progress <= r.stop_time
            n_path = r.steps - CFG.settle_steps - CFG.hold_steps
            assert r.stop_progress * r.substeps == pytest.approx(n_path, abs=1e-9)
        else:
            assert r.stop_progress == T
    assert results[0].stopped and not results[2].stopped  # both branches ran


def test_finger_contact_stops_on_joint_offset(world):
    """Fingers closing on the box top with the F/T rule out of the way (1 kN): the hand's
    joint offset against the contact-free twin stops the action."""
    r = _run(world, 1, config=dataclasses.replace(CFG, wrench_threshold=1e3))
    assert r.reason == "joint_offset"
    assert r.contact[r.stop_time]
    assert r.joint_offset[r.stop_time] > CFG.q_thres
    assert np.all(r.joint_offset[:r.stop_time] <= CFG.q_thres)
    assert r.displacement_pos_at_stop < 2e-3


def _wrench_and_joints(sig):
    """Eq. 11 and eq. 10 over their thresholds, from a stop signature."""
    return (np.linalg.norm(sig[:3]) + np.linalg.norm(sig[3:6]), np.linalg.norm(sig[6:]))


def test_signature_is_the_reading_the_rule_tripped_at(world, results):
    """The stop signature is eq. 11's wrench offset and eq. 10's joint offset as vectors over
    their thresholds: at a wrench stop its wrench part is over 1 (the rule tripped on it),
    at a joint-offset stop its joints part; a completed action's last reading is under both
    (and, contact-free, zero). The C rollout carries it pair by pair."""
    hand = world["geom"].n_hand
    r = results[0]
    assert r.signature.shape == (6 + hand,) and np.all(np.isfinite(r.signature))
    w, q = _wrench_and_joints(r.signature)
    assert r.reason == "wrench" and w > 1.0 and q <= 1.0
    fingers = _run(world, 1, config=dataclasses.replace(CFG, wrench_threshold=1e3))
    w, q = _wrench_and_joints(fingers.signature)
    assert fingers.reason == "joint_offset" and q > 1.0 and w < 1.0
    w, q = _wrench_and_joints(results[2].signature)
    assert results[2].reason == "completed" and w < 1e-3 and q < 1e-3
    c_roll = validation.make_c_rollout(world["model"], world["geom"], world["params"], CFG)
    pose = np.asarray(world["rest"].qpos[:7], np.float32)
    res = c_roll(world["acts"], np.arange(3), np.tile(pose, (3, 1)))
    assert res.signature.shape == (3, 6 + hand)
    np.testing.assert_array_equal(res.signature[2] == 0.0, results[2].signature == 0.0)


def test_far_action_completes_without_disturbing(results):
    r = results[2]
    assert r.reason == "completed" and r.stop_time == T and not r.stopped
    assert not r.contact.any()
    # The twin reference cancels the hand's own weight and dynamics: no offset at all.
    assert np.nanmax(r.wrench_offset) < 1e-4 and np.nanmax(r.joint_offset) < 1e-4
    assert r.displacement_pos < 1e-4 and r.displacement_angle < 1e-3
    assert np.all(np.isfinite(r.q_arm)) and np.all(np.isfinite(r.q_hand))


def test_max_speed_paces_the_action_with_the_fewest_substeps(world):
    """``max_speed`` runs an action with the least substep count ``substeps * 2^k`` at which
    no sphere of the nominal sweep moves faster (brute force over the sweep), and only where it
    is needed."""
    geom, params, dt = world["geom"], world["params"], world["model"].opt.timestep
    one = _one(world["acts"], 3)  # the grasp closing in the air: fingertips faster than the wrist
    centers = np.asarray(robot.sweep(geom, params, one).centers, np.float64)
    step = np.linalg.norm(np.diff(centers, axis=0), axis=-1).max()  # m in the fastest segment
    unpaced = step / (CFG.substeps * dt)
    assert execute.paced_substeps(geom, params, one, CFG, dt) == CFG.substeps
    loose = dataclasses.replace(CFG, max_speed=2 * unpaced)
    assert execute.paced_substeps(geom, params, one, loose, dt) == CFG.substeps
    limit = dataclasses.replace(CFG, max_speed=unpaced / 3)
    n = execute.paced_substeps(geom, params, one, limit, dt)
    k = round(math.log2(n / CFG.substeps))
    assert n == CFG.substeps * 2**k and k >= 1
    assert step / (n * dt) <= limit.max_speed * (1 + 1e-9) < step / ((n // 2) * dt)
    paced, plain = _run(world, 3, config=limit), _run(world, 3)
    assert (paced.substeps, plain.substeps) == (n, CFG.substeps)
    assert paced.reason == plain.reason == "completed"
    assert paced.steps - plain.steps == (T - 1) * (n - CFG.substeps) * 2  # the path and retract


def _poke_inside(world):
    """A poke whose pre-action pose is 1 cm inside the box (``Actions [1]``)."""
    return actions.build_actions(
        world["geom"], world["params"], jnp.asarray([robot.POKE]),
        jnp.asarray([[0.0, 0.0, 0.05]], jnp.float32), jnp.asarray([[0.0, 0.0, -1.0]], jnp.float32),
        jnp.asarray([-np.pi], jnp.float32),
        config=actions.ActionConfig(n_waypoints=T, standoff=0.0, through=0.02))


def test_lead_in_approaches_a_start_inside_the_object_under_the_stopping_rule(world):
    """A poke whose pre-action pose is 1 cm inside the box: placed there, the box is shoved
    aside before the rule runs; with ``lead_in`` the hand approaches along the path from a
    contact-free start and the rule stops it on the way, reported as a stop at waypoint 0."""
    geom, params = world["geom"], world["params"]
    one = _one(_poke_inside(world), 0)

    def run(config):
        data = mujoco.MjData(world["model"])
        mujoco.mj_copyData(data, world["model"], world["rest"])
        return execute.execute_action(world["model"], data, geom, params, one, config=config)

    placed = run(CFG)
    led = run(dataclasses.replace(CFG, lead_in=4))
    assert placed.contact[0] and led.contact[0]
    assert (led.stop_time, led.stop_progress, led.reason) == (0, 0.0, "wrench")
    assert led.wrench_offset.shape == (T,) and led.q_arm.shape == (T, robot.N_ARM)
    assert np.all(np.isfinite(led.q_arm[0])) and np.all(np.isnan(led.q_arm[1:]))
    assert led.displacement_pos < 1e-3 < placed.displacement_pos


def test_a_start_inside_the_object_is_refused_when_asked_and_data_kept(world):
    """A poke whose pre-action pose is deep inside the box, with a path too short to back out
    of it: with ``refuse_blocked`` the executor raises ``StartBlocked`` and leaves ``data`` as
    it was; without, it runs (the old behaviour: the box is thrown aside). A start the
    lead-in can back out of is not refused."""
    geom, params = world["geom"], world["params"]

    def poke(target, through):
        return _one(actions.build_actions(
            geom, params, jnp.asarray([robot.POKE]), jnp.asarray([target], jnp.float32),
            jnp.asarray([[0.0, 0.0, -1.0]], jnp.float32), jnp.asarray([-np.pi], jnp.float32),
            config=actions.ActionConfig(n_waypoints=T, standoff=0.0, through=through)), 0)

    deep = poke([0.0, 0.0, 0.0], 0.002)  # a 2 mm path, 4 lead-in segments: still inside
    config = dataclasses.replace(CFG, lead_in=4)
    data = mujoco.MjData(world["model"])
    mujoco.mj_copyData(data, world["model"], world["rest"])
    qpos, time_ = data.qpos.copy(), data.time
    with pytest.raises(execute.StartBlocked, match="penetrates"):
        execute.execute_action(world["model"], data, geom, params, deep, config=config,
                               refuse_blocked=True)
    np.testing.assert_array_equal(data.qpos, qpos)
    assert data.time == time_
    ran = execute.execute_action(world["model"], data, geom, params, deep, config=config)
    assert ran.contact[0] and ran.start_blocked is True
    shallow = poke([0.0, 0.0, 0.05], 0.02)  # the lead-in test's poke: backs out of it
    data = mujoco.MjData(world["model"])
    mujoco.mj_copyData(data, world["model"], world["rest"])
    led = execute.execute_action(world["model"], data, geom, params, shallow, config=config,
                                 refuse_blocked=True)
    assert (led.stop_time, led.reason) == (0, "wrench") and led.start_blocked is False
    assert _run(world, 0).start_blocked is None  # no lead-in, not refused: not searched


def test_synergy_reference_sees_the_closing_lag(world):
    """The static references of ``reference="synergy"``: far from everything, the closing
    grasp's viscous lag behind eq. 12's posture already reads as a joint offset (why "twin" is
    the default)."""
    off = dataclasses.replace(CFG, wrench_threshold=1e3, q_thres=1e3)
    twin = _run(world, 3, config=off)
    syn = _run(world, 3, config=dataclasses.replace(off, reference="synergy"))
    assert twin.reason == syn.reason == "completed"
    assert np.nanmax(twin.joint_offset) < 1e-4
    assert np.nanmax(syn.joint_offset) > 1.0


def test_state_left_for_the_next_action(world, runs):
    """The data passed in holds the final state: the object where it was pushed, the arm
    backed out to the pre-action pose, no robot-object contact; a next action runs from it.
    The result itself holds plain arrays only."""
    m, (r, data) = world["model"], runs[0]
    assert all(not isinstance(v, mujoco.MjData) for v in vars(r).values())
    np.testing.assert_allclose(data.qpos[:7], r.object_after)
    lay = exec_model.model_addresses(m, CFG)
    assert not c_engine.robot_object_contact(data, lay)
    q_arm = data.qpos[list(lay.idx.arm_qpos)]
    np.testing.assert_allclose(q_arm, np.asarray(world["acts"].q_arm[0, 0]), atol=2e-3)
    again = execute.execute_action(m, data, world["geom"], world["params"],
                                   _one(world["acts"], 2), config=CFG)
    assert again.reason == "completed"


def test_noise_needs_a_key_and_is_reproducible(world):
    noisy = dataclasses.replace(CFG, ft_noise_force=0.05, ft_noise_torque=0.0025,
                                joint_noise=0.03, q_thres=1e3, wrench_threshold=1e3)
    with pytest.raises(ValueError, match="key"):
        _run(world, 2, config=noisy)
    a = _run(world, 2, config=noisy, key=jax.random.PRNGKey(7))
    b = _run(world, 2, config=noisy, key=jax.random.PRNGKey(7))
    np.testing.assert_array_equal(a.joint_offset, b.joint_offset)
    # 19 joints of unit-variance noise: the offset is chi-distributed around sqrt(19).
    assert 2.0 < np.nanmean(a.joint_offset) < 7.0


def test_executed_sweep_uses_measured_configurations(world, results):
    geom, params = world["geom"], world["params"]
    one, r = _one(world["acts"], 0), results[0]
    sw = execute.executed_sweep(geom, params, one, r)
    nominal = robot.sweep(geom, params, one)
    assert sw.centers.shape == nominal.centers.shape
    t = r.stop_time
    expect = robot.sphere_centers(geom, jnp.asarray(r.q_arm[t], jnp.float32),
                                  jnp.asarray(r.q_hand[t], jnp.float32))
    np.testing.assert_allclose(sw.centers[t], expect, atol=1e-6)
    spec = world["scene"].grid()
    cells = np.asarray(gain.swept_cells(sw, spec, until=t))
    assert np.count_nonzero(cells >= 0) > 0


# ---------------------------------------------------------------------------------------------
# The fast model in a clear-cut case
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fast(world):
    """Fast-model stop times of the scenarios for one hypothesis: the box's true pose."""
    spec = world["scene"].grid()
    box = objects.load_object("box")
    collision = objects.scale_surface(objects.sample_surface(box, 300, seed=0), 0.95)
    pose = np.asarray(world["rest"].qpos[:7], np.float32)[None]
    b = belief.make_belief(pose, np.zeros(1, np.float32), collision, spec)
    scorer = gain.make_scorer(spec, gain.GainConfig(q_thres=CFG.q_thres),
                              sweep_fn=robot.sweep, sweep_args=(world["geom"], world["params"]),
                              q_weights=CFG.q_weights(world["params"]))
    log_odds = jnp.zeros((spec.num_cells,), jnp.float32)
    return pose, np.asarray(scorer(b, log_odds, world["acts"]).stop_time)  # [4, 1]


def test_fast_model_matches_executor_when_object_is_at_the_hypothesis(results, fast):
    """Rigid poke onto the box: physics and the fast model stop within 2 waypoints (the fast
    model's 95 % collision model and 5 mm cells against the true box); far away neither does."""
    _, stop = fast
    assert stop[0, 0] < T and abs(int(stop[0, 0]) - results[0].stop_time) <= 2
    assert stop[2, 0] == T and results[2].stop_time == T


# ---------------------------------------------------------------------------------------------
# MJX
# ---------------------------------------------------------------------------------------------


def test_mjx_contact_arrays_are_where_the_wrapper_reads_them(world):
    """The one private MJX attribute the engine reads (``Data._impl.contact``): present, with
    the fields the contact diagnostic uses, and a clear error if it ever moves."""
    from mujoco import mjx

    d = mjx.make_data(mjx.put_model(world["model"]))
    c = mjx_engine.mjx_contact(d)  # raises "mujoco.mjx.Data._impl.contact not found" if moved
    for name in ("geom1", "geom2", "dist"):
        assert hasattr(c, name), f"MJX contact arrays lack {name!r}: update mjx_contact"
    assert c.geom1.shape == c.geom2.shape == c.dist.shape

    class Moved:  # a Data whose implementation part moved away
        pass

    with pytest.raises(AttributeError, match=r"_impl\.contact not found"):
        mjx_engine.mjx_contact(Moved())


@pytest.fixture(scope="module")
def mjx_run(world):
    rollout = execute.make_mjx_rollout(world["model"], world["params"], CFG, batch_size=4)
    pose = np.asarray(world["rest"].qpos[:7], np.float32)
    res = rollout(world["acts"], np.arange(3), np.tile(pose, (3, 1)))  # the first 3 scenarios
    return rollout, res


def test_mjx_matches_c_engine(results, mjx_run):
    """Same pairs in MJX and in the C engine: finite, same stop / no-stop outcome and reason,
    stop waypoint within 1 (MJX's convex-convex collision and float32 against the C engine's
    float64 shift where along a 1 cm segment contact begins)."""
    _, res = mjx_run
    assert bool(jnp.all(res.finite))
    assert not np.any(np.isnan(np.asarray(res.disp_pos)))
    for i, r in enumerate(results):
        assert execute.REASONS[int(res.reason[i])] == r.reason
        assert abs(int(res.stop_time[i]) - r.stop_time) <= 1
        assert (int(res.stop_time[i]) < T) == r.stopped
        assert abs(float(res.stop_progress[i]) - r.stop_progress) <= 1.0
        assert int(res.stop_time[i]) - 1 < float(res.stop_progress[i]) <= int(res.stop_time[i])
    assert float(res.disp_pos_at_stop[2]) < 1e-3  # far action: the box rests
    # ... and its offsets against the twin (the same robot motion) are finite and ~0.
    far_w, far_q = np.asarray(res.wrench_offset[2]), np.asarray(res.joint_offset[2])
    assert np.all(np.isfinite(far_w)) and np.all(np.isfinite(far_q))
    assert far_w.max() < 1e-3 and far_q.max() < 1e-3


def test_validate_stop_model_reports_agreement(world, fast, mjx_run):
    rollout, _ = mjx_run
    pose, stop = fast
    pairs = np.array([[0, 0], [1, 0], [2, 0]])
    val = validation.validate_stop_model(rollout, world["acts"], pose, stop, pairs)
    assert val.physics_stop.shape == (3,) and val.table["all"]["pairs"] == 3
    assert val.agree[0] and val.agree[2]  # the clear-cut pairs
    row = val.table["all"]
    assert row["both_stop"] + row["physics_only"] + row["fast_only"] + row["neither"] == 3
    assert val.stats["steps_per_s"] > 0
    with pytest.raises(ValueError, match="fast_stop"):
        validation.validate_stop_model(rollout, world["acts"], pose, stop[:2], pairs)


def test_c_rollout_is_the_executor_pair_by_pair(world, results, mjx_run):
    """The C-engine rollout runs :func:`execute_action` per pair: the same outcome as the
    executor from the settled scene (the box placed at rest, not settled, so within 1
    waypoint) and as MJX; it plugs into the validation unchanged."""
    c_roll = validation.make_c_rollout(world["model"], world["geom"], world["params"], CFG)
    pose = np.asarray(world["rest"].qpos[:7], np.float32)
    res = c_roll(world["acts"], np.arange(3), np.tile(pose, (3, 1)))
    _, mjx = mjx_run
    for i, r in enumerate(results):
        assert execute.REASONS[int(res.reason[i])] == r.reason
        assert abs(int(res.stop_time[i]) - r.stop_time) <= 1
        assert abs(int(res.stop_time[i]) - int(mjx.stop_time[i])) <= 1
        assert abs(float(res.stop_progress[i]) - r.stop_progress) <= 1.0
    assert res.contact.shape == (3, T) and bool(np.all(res.finite))
    assert np.all(np.isnan(res.disp_pos))  # not recorded by the C executor, and says so
    assert c_roll.stats["platform"] == "mujoco-c" and c_roll.stats["steps_per_s"] > 0
    with pytest.raises(ValueError, match="pair_action"):
        c_roll(world["acts"], np.arange(2), np.tile(pose, (3, 1)))


def test_mjx_rejects_bad_input(world, mjx_run):
    rollout, _ = mjx_run
    pose = np.tile(np.asarray(world["rest"].qpos[:7], np.float32), (2, 1))
    with pytest.raises(ValueError, match="pair_action"):
        rollout(world["acts"], np.array([0, 5]), pose)
    with pytest.raises(ValueError, match="poses"):
        rollout(world["acts"], np.array([0, 1]), pose[:1])
    with pytest.raises(ValueError, match="wrench_threshold"):
        rollout(world["acts"], np.array([0, 1]), pose, wrench_threshold=-1.0)


def test_mjx_replays_the_paced_executor_and_its_lead_in(world, mjx_run):
    """Under a speed limit and a lead-in, MJX runs each pair as the C engine does: the action
    at its own substep count (the top poke and the far action doubled to 50, the slow poke from
    inside the box at 25) and the start the C engine's search finds (the poke from inside the
    box approaches from outside and stops on the way in, at waypoint 0). Same outcome as
    :func:`execute_action` pair for pair; the 50-substep group reuses ``mjx_run``'s program."""
    geom, params, model = world["geom"], world["params"], world["model"]
    config = dataclasses.replace(CFG, substeps=25, max_speed=0.15, lead_in=4)
    acts = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), world["acts"],
                        _poke_inside(world))
    pairs = np.array([0, 2, 4])  # top poke, far action, poke from inside
    pose = np.asarray(world["rest"].qpos[:7], np.float32)
    rollout = execute.make_mjx_rollout(model, params, config, batch_size=4)
    res = rollout(acts, pairs, np.tile(pose, (3, 1)))
    want = []
    for a in pairs:
        data = mujoco.MjData(model)
        data.qpos[:7] = pose
        mujoco.mj_forward(model, data)
        lead, blocked = c_engine.start_search(model, data, params, _one(acts, a),
                                              exec_model.model_addresses(model, config), config)
        r = execute.execute_action(model, data, geom, params, _one(acts, a), config=config)
        assert r.start_blocked is blocked is False
        want.append((r, lead))
    assert [r.substeps for r, _ in want] == [50, 50, 25]
    assert rollout.stats["substeps"] == {25: 1, 50: 2}
    leads = [lead for _, lead in want]
    assert leads[:2] == [0, 0] and leads[2] > 0
    assert rollout.stats["lead_in"] == {0: 2, leads[2]: 1}
    assert not np.any(np.asarray(res.start_blocked)) and rollout.stats["start_blocked"] == 0
    assert bool(jnp.all(res.finite)) and res.wrench_offset.shape == (3, T)
    for i, (r, _) in enumerate(want):
        assert execute.REASONS[int(res.reason[i])] == r.reason
        assert abs(int(res.stop_time[i]) - r.stop_time) <= 1
        assert abs(float(res.stop_progress[i]) - r.stop_progress) <= 1.0
    assert (int(res.stop_time[2]), float(res.stop_progress[2])) == (0, 0.0)
    # The largest reading of each path, the stop's: the poke from inside stops at the
    # approach's (about 21 N; placed inside the box it reads the shove's, about twice that), the
    # top poke at 50 substeps reads about 21 N (at 25, unpaced, about 56): the lead-in and the
    # pacing ran, not only their search.
    np.testing.assert_allclose(np.nanmax(np.asarray(res.wrench_offset), axis=1),
                               [np.nanmax(r.wrench_offset) for r, _ in want], rtol=0.1,
                               atol=1e-3)
    assert bool(res.contact[2, 0]) and float(res.disp_pos_at_stop[2]) < 1e-3
    assert np.all(np.isnan(np.asarray(res.wrench_offset[2, 1:])))  # nothing after the stop


def test_stop_agreement_against_brute_force():
    rng = np.random.default_rng(0)
    t_n, n = 8, 200
    phys = rng.integers(0, t_n + 1, n)
    fast = np.where(rng.random(n) < 0.5, phys + rng.integers(-3, 4, n), rng.integers(0, t_n + 1,
                                                                                       n))
    fast = np.clip(fast, 0, t_n)
    prim = rng.integers(0, 3, n)
    table = validation.stop_agreement(phys, fast, prim, t_n, window=2)
    for k, name in enumerate(["all", "spring", "grasp", "poke"]):
        sel = [i for i in range(n) if name == "all" or prim[i] == k - 1]
        agree = both = p_only = f_only = none = 0
        for i in sel:
            ps, fs = phys[i] < t_n, fast[i] < t_n
            if ps and fs:
                both += 1
                agree += abs(int(phys[i]) - int(fast[i])) <= 2
            elif ps:
                p_only += 1
            elif fs:
                f_only += 1
            else:
                none += 1
                agree += 1
        row = table[name]
        assert (row["pairs"], row["both_stop"], row["physics_only"], row["fast_only"],
                row["neither"]) == (len(sel), both, p_only, f_only, none)
        assert row["agreement"] == pytest.approx(agree / len(sel))


# ---------------------------------------------------------------------------------------------
# Several objects
# ---------------------------------------------------------------------------------------------


def test_multi_object_scene_stops_on_any_object_and_reports_every_displacement(world, results):
    """The box of the single-object tests becomes the *second* object, a mug stands 20 cm
    behind it: the poke onto the box stops exactly as with the box alone (the twin reference
    removes every object, otherwise the twin would touch the box too and cancel the stop),
    and each object's displacement is reported, row 0 = the single-object fields."""
    from nbpe.scene import ObjectSpec, object_body

    scene = Scene(objects=(ObjectSpec("mug", pose=(-0.05, 0.2, 0.0, 1.0, 0.0, 0.0, 0.0)),
                           ObjectSpec("box")), grid_upper=(0.15, 0.3, 0.18))
    model = execute.build_execution_model(scene, config=CFG)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for _ in range(200):
        mujoco.mj_step(model, data)
    box = model.body(object_body(1)).id
    rest = np.concatenate([data.xpos[box], data.xquat[box]])
    r = execute.execute_action(model, data, world["geom"], world["params"],
                               _one(world["acts"], 0), config=CFG)
    single = results[0]
    assert (r.reason, r.stop_time) == (single.reason, single.stop_time) == ("wrench",
                                                                             single.stop_time)
    assert r.objects_before.shape == r.objects_after.shape == (2, 7)
    assert r.displacements_pos.shape == r.displacements_angle.shape == (2,)
    np.testing.assert_allclose(r.objects_before[1], rest, atol=1e-9)
    np.testing.assert_allclose(r.objects_before[0], r.object_before)
    assert r.displacements_pos[0] == r.displacement_pos < 1e-4  # the mug was never touched
    assert r.displacements_pos_at_stop[1] < 2e-3  # the poked box barely moves
    assert r.contact[r.stop_time]  # contact with the box counts as an object contact
