"""A robot of the user's own (``assets/robots/arm6_gripper2.xml``: 6-DoF arm, two-finger
tendon-driven gripper): its description, sphere model and IK against MuJoCo's own kinematics,
the closed loop and the file-driven loop with it, and the refusal of incomplete files."""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from nbpe import cli, commands, execute, robot, robot_file, state
from nbpe.pipeline import Outcome

ROBOT = pathlib.Path(__file__).resolve().parents[1] / "assets" / "robots" / "arm6_gripper2.xml"
FK_TOL = 1e-4
"""(m) float32 JAX kinematics against MuJoCo's float64 ``mj_kinematics``."""
INSIDE_TOL = 1e-6
"""(m) how far an inscribed sphere may poke out of its geom (rounding)."""
RUN_FLAGS = ["--hypotheses", "8", "--points", "50", "--candidates", "8", "--waypoints", "8",
             "--max-actions", "1", "--seed", "3"]
SIZES = dict(n_hypotheses=8, n_points=50, n_candidates=8, n_waypoints=8)
"""``RUN_FLAGS``' sizes, the prior's steps left at the CPU default as ``nbpe run`` leaves them, so
every pipeline here shares the programs the first run compiled."""


@pytest.fixture(scope="module")
def model():
    return robot.load_robot_model(robot_xml=ROBOT)


@pytest.fixture(scope="module")
def geom(model):
    return robot.RobotGeometry.from_mjmodel(model)


def _set(model, data, desc, q_arm, q_hand):
    for names, q in ((desc.arm_joints, q_arm), (desc.hand_joints, q_hand)):
        for n, v in zip(names, q, strict=True):
            data.qpos[model.joint(robot.PREFIX + n).qposadr[0]] = v
    mujoco.mj_kinematics(model, data)


def test_description_of_the_new_robot_and_of_the_built_in_one():
    desc = robot.describe_file(ROBOT)
    assert desc.n_arm == 6 and desc.n_hand == 4
    assert desc.arm_joints == tuple(f"arm6_a{i}" for i in range(1, 7))
    assert desc.primitives == ("spring", "grasp", "poke")
    assert desc.tip_sites == ("finger_a_tip", "finger_b_tip")
    assert robot_file.robot_file_problems(ROBOT) == []
    built_in = robot.describe_file()
    assert built_in.arm_joints == robot.ARM_JOINTS
    assert built_in.hand_joints == robot.HAND_JOINTS
    assert built_in.tip_sites == robot.FINGER_TIPS
    assert (built_in.base_body, built_in.wrist_body, built_in.sensor_body) == (
        robot.BASE_BODY, robot.WRIST_BODY, robot.SWEEP_ROOT_BODY)
    np.testing.assert_array_equal(np.float32(built_in.ready_arm), robot.default_arm_posture())


def _inside(model, g, c_geom, r):
    """How far a sphere (centre ``c_geom`` in geom ``g``'s frame, radius ``r``) pokes out."""
    size = model.geom_size[g]
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
        axis = np.array([0.0, 0.0, np.clip(c_geom[2], -size[1], size[1])])
        return np.linalg.norm(c_geom - axis) + r - size[0]
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        return float(np.max(np.abs(c_geom) + r - size[:3]))
    return np.linalg.norm(c_geom) + r - size[0]


def test_sphere_model_matches_mujoco_geoms(model, geom):
    """Every sphere, placed by the JAX kinematics at random configurations, sits where MuJoCo's
    ``mj_kinematics`` puts it in its geom's frame, and inside that geom."""
    desc = geom.description
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    body_ids = [model.body(robot.PREFIX + n).id for n in geom.body_names]
    centers0 = np.asarray(robot.sphere_centers(geom, jnp.zeros(geom.n_arm),
                                               jnp.zeros(geom.n_hand)))
    # Each sphere's geom: the group 2/3 geom of its body that contains it (at q = 0).
    owner, local = [], []
    for s in range(geom.num_spheres):
        b = body_ids[int(geom.sphere_body[s])]
        best = None
        for g in range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b]):
            if model.geom_group[g] not in (2, 3):
                continue
            c = data.geom_xmat[g].reshape(3, 3).T @ (centers0[s] - data.geom_xpos[g])
            out = _inside(model, g, c, float(geom.sphere_radius[s]))
            if best is None or out < best[0]:
                best = (out, g, c)
        assert best is not None and best[0] < INSIDE_TOL, s
        owner.append(best[1])
        local.append(best[2])
    rng = np.random.default_rng(0)
    lo = np.concatenate([geom.arm_lower, geom.hand_lower])
    hi = np.concatenate([geom.arm_upper, geom.hand_upper])
    qs = rng.uniform(lo, hi, (10, geom.n_arm + geom.n_hand)).astype(np.float32)
    fk = jax.jit(jax.vmap(lambda q: robot.sphere_centers(geom, q[:geom.n_arm],
                                                         q[geom.n_arm:])))(jnp.asarray(qs))
    for q, centers in zip(qs, np.asarray(fk), strict=True):
        _set(model, data, desc, q[:geom.n_arm], q[geom.n_arm:])
        ref = np.stack([data.geom_xpos[g] + data.geom_xmat[g].reshape(3, 3) @ c
                        for g, c in zip(owner, local, strict=True)])
        np.testing.assert_allclose(centers, ref, atol=FK_TOL)


def test_ik_reaches_wrist_targets_in_mujoco(model, geom):
    """Wrist targets from MuJoCo's kinematics at random arm postures; the IK from a nearby
    seed reaches them, checked again in MuJoCo."""
    desc = geom.description
    data = mujoco.MjData(model)
    wrist = model.body(robot.PREFIX + desc.wrist_body).id
    rng = np.random.default_rng(1)
    lo, hi = np.asarray(geom.arm_lower) * 0.8, np.asarray(geom.arm_upper) * 0.8
    q_true = rng.uniform(lo, hi, (24, geom.n_arm))
    targets = []
    for q in q_true:
        _set(model, data, desc, q, np.zeros(geom.n_hand))
        targets.append(np.concatenate([data.xpos[wrist], data.xquat[wrist]]))
    seed = np.clip(q_true + rng.uniform(-0.3, 0.3, q_true.shape), lo, hi)
    q, ok, _, _ = robot.solve_ik(geom, jnp.asarray(np.stack(targets), jnp.float32),
                                 jnp.asarray(seed, jnp.float32), iters=100)
    assert np.mean(np.asarray(ok)) >= 0.9
    for qi, target, good in zip(np.asarray(q), targets, np.asarray(ok), strict=True):
        if not good:
            continue
        _set(model, data, desc, qi, np.zeros(geom.n_hand))
        assert np.linalg.norm(data.xpos[wrist] - target[:3]) < 1e-3
        assert 2 * np.arccos(min(1.0, abs(np.dot(data.xquat[wrist], target[3:])))) < 0.02


def _problems(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return robot_file.robot_file_problems(path), path


def test_incomplete_files_are_refused(tmp_path, capsys):
    text = ROBOT.read_text()
    start, end = text.index("<sensor>"), text.index("</sensor>") + len("</sensor>")
    problems, no_ft = _problems(tmp_path, "no_ft.xml", text[:start] + text[end:])
    assert problems == ["no wrist sensor 'wrist_force'", "no wrist sensor 'wrist_torque'"]
    with pytest.raises(robot_file.RobotFileError, match="no wrist sensor 'wrist_force'"):
        robot_file.check_robot_file(no_ft)
    rc = cli.main(["run", "--robot", str(no_ft), "--out", str(tmp_path / "r"), *RUN_FLAGS])
    assert rc == 2 and "no wrist sensor 'wrist_force'" in capsys.readouterr().err
    bare = ('<mujoco><worldbody><body name="b"><geom size="0.1"/><body name="hand_base">'
            '<geom size="0.05"/></body></body></worldbody></mujoco>')
    problems, _ = _problems(tmp_path, "bare.xml", bare)
    for phrase in ("no arm joints", "no hand joints", "no F/T site 'ft_site'",
                   "no synergy tendon 'synergy'"):
        assert any(p.startswith(phrase) for p in problems), (phrase, problems)
    # A renamed part is found through its nbpe_<role> text.
    renamed = text.replace('name="ft_site"', 'name="wrist_ft"').replace(
        'site="ft_site"', 'site="wrist_ft"')
    problems, _ = _problems(tmp_path, "renamed.xml", renamed)
    assert "no F/T site 'ft_site'" in problems
    renamed = renamed.replace("<custom>", '<custom>\n    <text name="nbpe_ft_site" '
                                          'data="wrist_ft"/>')
    assert _problems(tmp_path, "renamed2.xml", renamed)[0] == []
    # Without the poke equalities the robot offers no poke.
    start, end = text.index("<equality>"), text.index("</equality>") + len("</equality>")
    _, no_poke = _problems(tmp_path, "no_poke.xml", text[:start] + text[end:])
    assert robot.describe_file(no_poke).primitives == ("spring", "grasp")
    assert robot_file.robot_overrides(no_poke)["primitives"] == ("spring", "grasp")


def test_run_with_the_new_robot(tmp_path):
    """``nbpe run --robot``: prior, candidates, sweep, IK, MuJoCo execution, update."""
    out = tmp_path / "run"
    assert cli.main(["run", "--robot", str(ROBOT), "--out", str(out), "--no-figures",
                     "--quiet", *RUN_FLAGS]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["robot"] == str(ROBOT)
    assert metrics["steps"] and np.all(np.isfinite(metrics["entropy"]))


def test_estimate_plan_update_with_the_new_robot(tmp_path):
    """The file-driven loop with the new robot: the plan names its joints, MuJoCo executes it,
    ``update`` folds the outcome in with normalised weights."""
    from nbpe import episode, measured
    from nbpe import scene as scene_mod

    sc = scene_mod.default_scene()
    cfg = episode.auto_config(robot=str(ROBOT), **SIZES)
    from nbpe.pipeline import Pipeline

    pipe = Pipeline.from_scene(sc, cfg, seed=3)
    data = pipe.world.new_data()
    view = pipe.capture(data, key=episode.episode_keys(3)[0])
    measured.write_cloud_ply(tmp_path / "cloud.ply", view)
    folder = tmp_path / "state"
    assert cli.main(["estimate", "--cloud", str(tmp_path / "cloud.ply"), "--table-plane",
                     "0,0,1,0", "--robot", str(ROBOT), "--out", str(folder), "--no-figures",
                     *RUN_FLAGS]) == 0
    assert cli.main(["plan", str(folder), "--out", str(tmp_path / "plan.json")]) == 0
    doc = json.loads((tmp_path / "plan.json").read_text())
    desc = robot.describe_file(ROBOT)
    assert doc["robot"]["arm_joints"] == list(desc.arm_joints)
    assert doc["robot"]["hand_joints"] == list(desc.hand_joints)
    assert all(len(w["arm_joints"]) == desc.n_arm for w in doc["waypoints"])
    saved = state.load(folder)
    pipe2, _ = commands.restore(saved)
    _, arrays = state.load_plan(saved)
    ex = execute.execute_action(pipe2.world.model, pipe2.world.new_data(), pipe2.world.geom,
                                pipe2.world.params, commands._actions(arrays),
                                config=pipe2.config.execute)
    assert ex.q_arm.shape == (8, 6) and ex.q_hand.shape == (8, 4)
    (tmp_path / "outcome.json").write_text(json.dumps(commands.outcome_document(
        doc, Outcome.from_execution(ex))))
    assert cli.main(["update", str(folder), str(tmp_path / "outcome.json")]) == 0
    s = state.load(folder)
    assert s.step == 1
    w = np.exp(np.asarray(s.log_w, np.float64))
    assert np.all(np.isfinite(s.log_w[np.isfinite(s.log_w)])) and w.sum() == pytest.approx(1.0)


def test_rigid_variant_of_the_new_robot():
    """``hand="rigid"`` stiffens the new robot's own hand joints and motor (its names come from
    its description), and the unloaded closure stays where the soft one is (eq. 12's ``B`` is
    invariant under ``E -> k E``)."""
    soft = robot.load_robot_model(robot_xml=ROBOT)
    rigid = robot.load_robot_model(robot_xml=ROBOT, hand="rigid")
    desc = robot.describe_file(ROBOT)
    for n in desc.hand_joints:
        j = robot.PREFIX + n
        assert rigid.joint(j).stiffness[0] == pytest.approx(
            robot.RIGID_HAND_FACTOR * soft.joint(j).stiffness[0])
    motor = robot.PREFIX + desc.motor
    assert rigid.actuator(motor).gainprm[0] == pytest.approx(
        robot.RIGID_HAND_FACTOR * soft.actuator(motor).gainprm[0])
    p_soft = robot.SynergyParams.from_mjmodel(soft)
    p_rigid = robot.SynergyParams.from_mjmodel(rigid)
    np.testing.assert_allclose(robot.hand_posture(p_rigid, robot.GRASP, 1.0),
                               robot.hand_posture(p_soft, robot.GRASP, 1.0), rtol=1e-5)


def test_candidates_of_a_robot_without_poke(tmp_path):
    """A robot without poke equalities plans with the primitives it offers (the configuration
    ``nbpe run --robot`` builds for it: ``robot_file.robot_overrides``, tested above); asking
    it for a poke is refused. The candidates, not a whole plan: the scorer and the run's other
    stages are the new robot's, run by ``test_run_with_the_new_robot``."""
    from nbpe import actions, episode
    from nbpe import scene as scene_mod
    from nbpe.occupancy import GridSpec

    text = ROBOT.read_text()
    start, end = text.index("<equality>"), text.index("</equality>") + len("</equality>")
    no_poke = tmp_path / "no_poke.xml"
    no_poke.write_text(text[:start] + text[end:])
    offered = robot_file.robot_overrides(no_poke)
    assert offered["primitives"] == ("spring", "grasp")
    model = robot.load_robot_model(robot_xml=no_poke,
                                   base_pose=scene_mod.default_scene().robot_base)
    geom = robot.RobotGeometry.from_mjmodel(model)
    params = robot.SynergyParams.from_mjmodel(model)
    assert geom.description.primitives == ("spring", "grasp")
    # A mug-sized blob on the table where the default scene's object stands: a certain core,
    # an uncertain shell around it.
    spec = GridSpec.from_bounds((-0.1, -0.1, 0.0), (0.1, 0.1, 0.14), 0.02)
    c = np.asarray(spec.cell_centers())
    r = np.hypot(c[:, 0], c[:, 1])
    post = np.where((r < 0.04) & (c[:, 2] < 0.1), 0.9,
                    np.where((r < 0.07) & (c[:, 2] < 0.12), 0.4, 0.02)).astype(np.float32)
    measured = np.zeros(spec.num_cells, np.float32)
    kw = dict(key=jax.random.key(2), n=SIZES["n_candidates"], posterior=post,
              measured_log_odds=measured, spec=spec)
    cfg = episode.auto_config(**SIZES, **offered).action_config()
    acts = actions.sample_candidates(geom, params, config=cfg, **kw)
    assert set(np.asarray(acts.primitive).tolist()) == {robot.SPRING, robot.GRASP}
    assert np.any(np.asarray(acts.valid))
    with pytest.raises(ValueError, match="does not offer"):
        actions.sample_candidates(geom, params, **kw, config=episode.auto_config(
            robot=str(no_poke), **SIZES).action_config())


RIGID = ROBOT.with_name("arm6_rigid_gripper.xml")


def test_position_controlled_gripper():
    """A rigid gripper with a position actuator per finger: described as hand kind
    ``"position"`` (grasp and poke, no spring, the primitives ``nbpe run --robot`` plans with),
    its fingers reach the planned postures in MuJoCo, the fast model counts it rigid, and the
    executor drives it: a poke and a grasp onto a box stop on the wrench (a rigid hand's joints
    do not deflect), a grasp in free space completes with the fingers closing as planned. The
    whole loop with a robot of the user's own runs in ``test_run_with_the_new_robot``."""
    from nbpe import actions
    from nbpe.scene import Scene

    desc = robot.describe_file(RIGID)
    assert desc.hand_kind == "position" and desc.primitives == ("grasp", "poke")
    assert desc.hand_actuators == desc.hand_joints == ("finger_a", "finger_b")
    assert robot_file.robot_overrides(RIGID)["primitives"] == ("grasp", "poke")
    model = robot.load_robot_model(robot_xml=RIGID, fixed_arm=True)
    params = robot.SynergyParams.from_mjmodel(model)
    idx = robot.robot_index(model)
    assert idx.motor == -1
    for primitive, sigma, want in ((robot.GRASP, 0.0, desc.hand_open),
                                   (robot.GRASP, 0.5, np.add(desc.hand_open, desc.hand_closed) / 2),
                                   (robot.GRASP, 1.0, desc.hand_closed),
                                   (robot.POKE, 0.0, desc.hand_closed)):
        target = np.asarray(robot.hand_posture(params, primitive, sigma), np.float64)
        np.testing.assert_allclose(target, want, atol=1e-6)
        data = mujoco.MjData(model)
        data.ctrl[list(idx.hand_actuators)] = target
        for _ in range(500):
            mujoco.mj_step(model, data)
        np.testing.assert_allclose(data.qpos[list(idx.hand_qpos)], target, atol=0.01)
    geom = robot.RobotGeometry.from_mjmodel(robot.load_robot_model(robot_xml=RIGID))
    t = 3
    action = robot.sweep(geom, params, _one_action(geom, t, robot.GRASP))
    assert bool(np.all(np.asarray(action.rigid))) and not np.any(np.asarray(action.compliance))
    # The executor: the 6 cm box at the origin, the robot at the scene's base.
    cfg = execute.ExecConfig()
    world = execute.build_execution_model(Scene(object="box"), robot_xml=RIGID, config=cfg)
    geom, params = robot.RobotGeometry.from_mjmodel(world), robot.SynergyParams.from_mjmodel(world)
    rest = mujoco.MjData(world)
    for _ in range(200):  # let the box settle on the table
        mujoco.mj_step(world, rest)
    scenarios = ((robot.POKE, (0.0, 0.0, 0.06)), (robot.GRASP, (0.0, 0.0, 0.0)),
                 (robot.GRASP, (0.15, 0.0, 0.1)))  # onto the box top, around it, beside it
    acts = actions.build_actions(
        geom, params, jnp.asarray([s[0] for s in scenarios]),
        jnp.asarray([s[1] for s in scenarios], jnp.float32),
        jnp.tile(jnp.float32([0, 0, -1]), (3, 1)),
        jnp.float32([-np.pi, np.pi / 2, np.pi / 2]),
        config=actions.ActionConfig(n_waypoints=8, standoff=0.04, through=0.03,
                                    primitives=desc.primitives))
    assert bool(jnp.all(acts.valid))
    results = []
    for i in range(len(scenarios)):
        data = mujoco.MjData(world)
        data.qpos[:] = rest.qpos
        mujoco.mj_forward(world, data)
        results.append(execute.execute_action(world, data, geom, params,
                                              jax.tree.map(lambda x, i=i: x[i], acts), config=cfg))
    for r in results[:2]:
        assert r.reason == "wrench" and r.contact[:r.stop_time + 1].any()
        assert np.nanmax(r.joint_offset) < cfg.q_thres
        assert r.displacement_pos < 0.005
    free = results[2]
    assert free.reason == "completed" and not free.contact.any()
    planned = np.asarray([robot.hand_posture(params, robot.GRASP, float(s))
                          for s in np.asarray(acts.sigma[2])])
    assert np.all(np.diff(free.q_hand, axis=0) >= -1e-3)  # the fingers close as planned ...
    assert np.all(free.q_hand[-1] > planned[-2]) and np.all(free.q_hand[-1] <= planned[-1] + 0.01)
    with pytest.raises(ValueError, match="MJX rollouts support synergy hands only"):
        from nbpe import scene as scene_mod

        execute.make_mjx_rollout(execute.build_execution_model(scene_mod.default_scene(),
                                                               robot_xml=RIGID), params)


def _one_action(geom, t, primitive):
    from nbpe.types import Actions

    q = np.tile(np.asarray(robot.ready_posture(geom)), (t, 1))
    return Actions(primitive=jnp.int32(primitive), wrist=jnp.zeros((t, 7)),
                   sigma=jnp.linspace(0.0, 1.0, t), q_arm=jnp.asarray(q),
                   valid=jnp.bool_(True))
