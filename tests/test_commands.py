"""``nbpe estimate`` / ``plan`` / ``update`` on a simulated cloud written to disk, against
``nbpe run`` (the same seed, tiny sizes), and their refusals of bad input."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from _tiny import GROUP, TINY_SCRIPT, TINY_SIZES

from nbpe import cli, commands, episode, execute, measured, state
from nbpe import scene as scene_mod
from nbpe.pipeline import Outcome, Pipeline
from nbpe.turn_search import TurnSearch

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)
SEED = 3
SIZES = dict(**TINY_SIZES, max_actions=2)
FLAGS = [*TINY_SCRIPT, "--max-actions", "2", "--seed", str(SEED)]


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """The simulation's view written to PLY and NPY, the run of ``nbpe run`` for the seed,
    and a state folder made by ``nbpe estimate`` from the PLY."""
    root = tmp_path_factory.mktemp("realio")
    sc = scene_mod.default_scene()
    # The file-driven loop's second look is the driver's new cloud, so the run compared with
    # it does not look again itself.
    cfg = episode.auto_config(entropy_threshold=0.0, look_again=None, **SIZES)
    pipe = Pipeline.from_scene(sc, cfg, seed=SEED)
    k_view = episode.episode_keys(SEED)[0]
    data = pipe.world.new_data()
    from nbpe import sensing

    depth = sensing.render_depth(pipe.world.model, data, sc.camera)
    view = pipe.capture(data, key=k_view)
    measured.write_cloud_ply(root / "cloud.ply", view)
    np.save(root / "depth.npy", depth)
    result = episode.run_episode(sc, cfg, seed=SEED, progress=False)
    rc = cli.main(["estimate", "--cloud", str(root / "cloud.ply"), "--table-plane", "0,0,1,0",
                   "--entropy-threshold", "0", "--out", str(root / "state"), *FLAGS])
    assert rc == 0
    return dict(root=root, scene=sc, config=cfg, pipe=pipe, view=view, result=result)


def test_ply_round_trip_is_exact(sim):
    back = measured.read_cloud_view(sim["root"] / "cloud.ply", camera_pose=np.eye(4),
                                    frame="world")
    for name in ("points", "normals", "valid"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name))[np.asarray(back.valid)],
                                      np.asarray(getattr(sim["view"], name))[
                                          np.asarray(sim["view"].valid)])
    np.testing.assert_array_equal(np.asarray(back.valid), np.asarray(sim["view"].valid))


def test_estimate_from_ply_gives_the_run_prior(sim):
    s = state.load(sim["root"] / "state")
    prior = sim["result"].snapshots[0]
    np.testing.assert_array_equal(s.poses, prior.poses)
    np.testing.assert_array_equal(s.log_w, prior.log_w)
    np.testing.assert_array_equal(s.log_odds, sim["result"].occupancy_initial)
    est = s.meta["estimate"]
    np.testing.assert_allclose(est["best_pose_table"], est["best_pose_world"], atol=1e-6)
    np.testing.assert_allclose(est["estimate_pose_table"], est["estimate_pose_world"], atol=1e-6)
    assert est["estimator"] == "mode_mean"
    assert (s.folder / "belief.png").stat().st_size > 1000
    assert s.meta["estimate"]["table"]["source"] == "given"


def test_file_driven_loop_gives_the_run_belief(sim, tmp_path):
    """plan -> MuJoCo executor standing in for the robot -> update, repeated: the same
    beliefs as ``nbpe run`` for the seed."""
    folder = tmp_path / "state"
    shutil.copytree(sim["root"] / "state", folder)
    pipe = sim["pipe"]
    data = pipe.world.new_data()  # the stand-in robot's world, advanced across actions
    res = sim["result"]
    assert res.steps, res.termination
    for k, step in enumerate(res.steps):
        assert cli.main(["plan", str(folder), "--out", str(tmp_path / f"plan{k}.json")]) == 0
        doc = json.loads((tmp_path / f"plan{k}.json").read_text())
        assert doc["primitive"] == step.primitive
        np.testing.assert_allclose(doc["predicted_stop"]["probability"],
                                   step.predicted_stop_distribution, rtol=1e-6)
        _, arrays = state.load_plan(state.load(folder))
        ex = execute.execute_action(pipe.world.model, data, pipe.world.geom, pipe.world.params,
                                    commands._actions(arrays), config=pipe.config.execute)
        assert int(ex.stop_time) == step.stop_time
        out = tmp_path / f"outcome{k}.json"
        out.write_text(json.dumps(commands.outcome_document(doc, Outcome.from_execution(ex))))
        assert cli.main(["update", str(folder), str(out)]) == 0
        s = state.load(folder)
        assert s.step == k + 1
        assert s.meta["history"][-1]["entropy_nats"] == pytest.approx(step.entropy_after,
                                                                      rel=1e-5)
    # The same weights to float32 round-off (the pruned ones -inf in both): on this seed's
    # trajectory one weight of 16 differs by 1 ulp (1.2e-7) after the second update; the cause
    # between the two paths is not found yet (the prior above is bit-exact).
    np.testing.assert_allclose(s.log_w, res.snapshots[-1].log_w, rtol=1e-6, atol=0)
    np.testing.assert_array_equal(np.isinf(s.log_w), np.isinf(res.snapshots[-1].log_w))
    np.testing.assert_array_equal(s.log_odds, res.occupancy_final)
    # The last update's estimate is the run's: both turn the belief's estimate by the turn
    # search (on by default) over every executed action, with the same view and key.
    rec = s.meta["history"][-1]
    assert res.turn_search is not None and res.turn_search.skipped is None
    # (1e-3 deg and 1e-5: the turn search's posterior mean over the weights above)
    assert rec["turn_search"]["offset_deg"] == pytest.approx(res.turn_search.offset_deg,
                                                             abs=1e-3)
    np.testing.assert_allclose(rec["estimate_pose_table"], res.final.estimate, atol=1e-5)
    # The outcome just applied is stale now.
    assert cli.main(["update", str(folder), str(out)]) == 2
    # A further plan says whether nbpe run stopped because the pose was known, or, where none
    # of the tiny run's 8 candidates is valid at a step nbpe run did not plan (its actions
    # spent), says that instead.
    try:
        doc = commands.plan_step(folder)
    except state.StateError as err:
        assert "no candidate action is valid" in str(err), err
        assert res.termination.startswith("max_actions"), res.termination
    else:
        assert doc["converged"] == res.termination.startswith(("entropy", "pose spread"))


def test_plan_document_and_a_stale_outcome(sim, tmp_path, capsys):
    folder = tmp_path / "state"
    shutil.copytree(sim["root"] / "state", folder)
    doc = commands.plan_step(folder)
    t = doc["n_waypoints"]
    assert len(doc["waypoints"]) == t == SIZES["n_waypoints"]
    assert sum(doc["predicted_stop"]["probability"]) == pytest.approx(1.0, abs=1e-5)
    for w in doc["waypoints"]:
        assert len(w["wrist_pose"]) == 7 and len(w["arm_joints"]) == 7
        assert 0.0 <= w["synergy"] <= 1.0
    bad = {"plan_id": "0" * 16, "stop_time": t, "reason": "completed",
           "q_arm": [w["arm_joints"] for w in doc["waypoints"]]}
    (tmp_path / "o.json").write_text(json.dumps(bad))
    before = (folder / state.STATE_FILE).read_bytes()
    capsys.readouterr()
    assert cli.main(["update", str(folder), str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err
    assert "stale" in err and len(err.strip().splitlines()) == 1
    assert (folder / state.STATE_FILE).read_bytes() == before
    # A contradictory outcome (completed at waypoint 2) is refused too, state unchanged.
    bad.update(plan_id=doc["plan_id"], stop_time=2)
    (tmp_path / "o.json").write_text(json.dumps(bad))
    assert cli.main(["update", str(folder), str(tmp_path / "o.json")]) == 2
    assert (folder / state.STATE_FILE).read_bytes() == before
    # ... and a stop_progress outside (stop_time - 1, stop_time], or not a number.
    for progress in (t - 1.0, t + 0.5, "late"):
        bad.update(stop_time=t, stop_progress=progress)
        (tmp_path / "o.json").write_text(json.dumps(bad))
        capsys.readouterr()
        assert cli.main(["update", str(folder), str(tmp_path / "o.json")]) == 2
        assert "stop_progress" in capsys.readouterr().err
        assert (folder / state.STATE_FILE).read_bytes() == before
    # ... and a signature that is not 6 + NJ finite numbers.
    bad.pop("stop_progress")
    for signature in ([0.0] * 5, [float("nan")] * (6 + 19), "left"):
        bad.update(signature=signature)
        (tmp_path / "o.json").write_text(json.dumps(bad))
        capsys.readouterr()
        assert cli.main(["update", str(folder), str(tmp_path / "o.json")]) == 2
        assert "signature" in capsys.readouterr().err
        assert (folder / state.STATE_FILE).read_bytes() == before


def test_interrupted_update_leaves_the_state(sim, tmp_path):
    folder = tmp_path / "state"
    shutil.copytree(sim["root"] / "state", folder)
    doc = commands.plan_step(folder)
    before = (folder / state.STATE_FILE).read_bytes()
    outcome = {"plan_id": doc["plan_id"], "stop_time": doc["n_waypoints"],
               "reason": "completed", "q_arm": [w["arm_joints"] for w in doc["waypoints"]]}

    def crash():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        commands.update_step(folder, outcome, _before_commit=crash)
    assert (folder / state.STATE_FILE).read_bytes() == before
    s = state.load(folder)
    assert s.step == 0 and s.pending_plan["id"] == doc["plan_id"]
    assert commands.update_step(folder, outcome).step == 1  # q_hand defaults to nominal


def test_estimate_from_a_depth_image(sim, tmp_path):
    """The depth image route: the same view up to rounding of the camera frame."""
    from nbpe import sensing

    sc = sim["scene"]
    k = sensing.intrinsics(sc.camera)
    p = np.asarray(sensing.camera_pose(sc.camera), np.float64)
    depth = np.load(sim["root"] / "depth.npy")
    assert depth.shape == (k.height, k.width)
    view = measured.read_depth_view(sim["root"] / "depth.npy",
                                    camera_pose=measured.pose_matrix(p),
                                    intrinsics=(k.fx, k.fy, k.cx, k.cy))
    ref = sensing.depth_to_view(depth, sc.camera)
    np.testing.assert_array_equal(np.asarray(view.valid), np.asarray(ref.valid))
    ok = np.asarray(ref.valid)
    np.testing.assert_allclose(np.asarray(view.points)[ok], np.asarray(ref.points)[ok],
                               atol=2e-6)
    pose = ",".join(str(v) for v in p)
    rc = cli.main(["estimate", "--depth", str(sim["root"] / "depth.npy"), "--intrinsics",
                   f"{k.fx},{k.fy},{k.cx},{k.cy}", f"--camera-pose={pose}", "--no-figures",
                   "--out", str(tmp_path / "d"), *FLAGS])
    assert rc == 0
    s = state.load(tmp_path / "d")
    assert s.meta["estimate"]["table"]["source"] == "fitted (RANSAC)"
    assert abs(s.meta["estimate"]["table"]["plane"][3]) < 0.003  # the table top is z = 0


def _one_error(capsys, argv, match):
    capsys.readouterr()
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err


def test_bad_inputs_exit_2_with_one_line(sim, tmp_path, capsys):
    view = sim["view"]
    base = ["estimate", "--out", str(tmp_path / "x"), *FLAGS]
    ply = sim["root"] / "cloud.ply"
    # Millimetres.
    mm = dataclasses.replace(view, points=view.points * 1000.0,
                                      origin=view.origin * 1000.0)
    measured.write_cloud_ply(tmp_path / "mm.ply", mm)
    _one_error(capsys, [*base, "--cloud", str(tmp_path / "mm.ply"), "--camera-pose",
                        "0,0,0,1,0,0,0", "--cloud-frame", "world"], "millimetres")
    # Only NaN.
    (tmp_path / "nan.xyz").write_text("nan nan nan\nnan nan nan\n")
    _one_error(capsys, [*base, "--cloud", str(tmp_path / "nan.xyz")], "finite")
    # A camera pose that is not rigid: a quaternion of norm 2, and a scaled matrix.
    _one_error(capsys, [*base, "--cloud", str(ply), "--camera-pose", "0,0,0,2,0,0,0"],
               "not a rotation")
    np.savetxt(tmp_path / "m.txt", np.diag([2.0, 1, 1, 1]))
    _one_error(capsys, [*base, "--cloud", str(ply), "--camera-pose", str(tmp_path / "m.txt")],
               "not a rigid transform")
    # NaN in the pose.
    _one_error(capsys, [*base, "--cloud", str(ply), "--camera-pose", "0,0,nan,1,0,0,0"], "NaN")
    # The cloud 1 m beside the work box: no points near the table.
    _one_error(capsys, [*base, "--cloud", str(ply), "--camera-pose", "1,1,0,1,0,0,0",
                        "--cloud-frame", "camera", "--table-plane", "0,0,1,0"],
               "lie above the table inside the work box")
    # No table: a cloud of random points.
    rng = np.random.default_rng(0)
    np.savetxt(tmp_path / "noise.xyz", rng.uniform(-0.2, 0.2, (500, 3)))
    _one_error(capsys, [*base, "--cloud", str(tmp_path / "noise.xyz")], "no table")
    # A missing state folder, a missing file.
    _one_error(capsys, ["plan", str(tmp_path / "nothing")], "no state.json")
    _one_error(capsys, [*base, "--cloud", str(tmp_path / "absent.ply")], "not found")
    assert not (tmp_path / "x").exists()


def test_robot_file_check(tmp_path, capsys):
    from nbpe import robot_file
    from nbpe.robot import mjcf

    assert robot_file.robot_file_problems(mjcf.ROBOT_XML) == []
    assert robot_file.check_robot_file(mjcf.ROBOT_XML) == mjcf.ROBOT_XML.resolve()
    text = mjcf.ROBOT_XML.read_text()
    copy = tmp_path / "copy.xml"
    copy.write_text(text)
    assert robot_file.check_robot_file(copy) == copy.resolve()  # any file with every part
    start, end = text.index("<sensor>"), text.index("</sensor>") + len("</sensor>")
    no_ft = tmp_path / "no_ft.xml"
    no_ft.write_text(text[:start] + text[end:])
    problems = robot_file.robot_file_problems(no_ft)
    assert problems == ["no wrist sensor 'wrist_force'", "no wrist sensor 'wrist_torque'"]
    (tmp_path / "broken.xml").write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(robot_file.RobotFileError, match="does not compile"):
        robot_file.robot_file_problems(tmp_path / "broken.xml")
    _one_error(capsys, ["estimate", "--cloud", "x.ply", "--robot", str(no_ft), "--out",
                        str(tmp_path / "s")], "no wrist sensor 'wrist_force'")


def test_depth_png_in_millimetres(sim, tmp_path):
    from PIL import Image

    from nbpe import sensing

    sc = sim["scene"]
    k = sensing.intrinsics(sc.camera)
    depth = np.load(sim["root"] / "depth.npy")
    mm = np.where(np.isfinite(depth), np.round(depth * 1000), 0).astype(np.uint16)
    Image.fromarray(mm).save(tmp_path / "d.png")
    pose = measured.pose_matrix(np.asarray(sensing.camera_pose(sc.camera), np.float64))
    view = measured.read_depth_view(tmp_path / "d.png", camera_pose=pose,
                                    intrinsics=(k.fx, k.fy, k.cx, k.cy))
    ref = sensing.depth_to_view(mm * 0.001, sc.camera)
    np.testing.assert_array_equal(np.asarray(view.valid), np.asarray(ref.valid))
    ok = np.asarray(ref.valid)
    np.testing.assert_allclose(np.asarray(view.points)[ok], np.asarray(ref.points)[ok],
                               atol=2e-6)
    with pytest.raises(state.StateError, match="millimetres"):
        measured.read_depth_view(tmp_path / "d.png", camera_pose=pose, depth_scale=1.0,
                                 intrinsics=(k.fx, k.fy, k.cx, k.cy))


def test_update_with_a_new_cloud(sim, tmp_path):
    """A second view folded in with the outcome: more free space in the grid, the step
    recorded as having a new cloud."""
    folder = tmp_path / "state"
    shutil.copytree(sim["root"] / "state", folder)
    doc = commands.plan_step(folder)
    outcome = tmp_path / "o.json"
    outcome.write_text(json.dumps({
        "plan_id": doc["plan_id"], "stop_time": doc["n_waypoints"], "reason": "completed",
        "q_arm": [w["arm_joints"] for w in doc["waypoints"]]}))
    before = state.load(folder)
    assert cli.main(["update", str(folder), str(outcome), "--cloud",
                     str(sim["root"] / "cloud.ply")]) == 0
    after = state.load(folder)
    assert after.meta["history"][-1]["new_cloud"] is True
    # The same view again makes its free cells freer (log-odds only go down there).
    assert np.sum(after.log_odds < before.log_odds - 1e-6) > 100


def test_update_turns_the_estimate_and_copes_with_an_older_state(sim, tmp_path):
    """Each update turns the estimate (``EpisodeConfig.turn_search``, on by default) over the
    actions executed so far; a state folder without ``view.npz`` searches without the view
    term, and one whose history does not name its plans' arrays (begun by an older nbpe)
    updates as before, saying why the search did not run."""
    folder = tmp_path / "state"
    shutil.copytree(sim["root"] / "state", folder)
    meta = json.loads((folder / state.STATE_FILE).read_text())
    assert meta["view"]["file"] == state.VIEW_FILE and (folder / state.VIEW_FILE).is_file()
    del meta["view"]
    (folder / state.STATE_FILE).write_text(json.dumps(meta))

    def update_completed():
        doc = commands.plan_step(folder)
        outcome = {"plan_id": doc["plan_id"], "stop_time": doc["n_waypoints"],
                   "reason": "completed", "q_arm": [w["arm_joints"] for w in doc["waypoints"]]}
        return commands.update_step(folder, outcome).meta["history"][-1]

    rec = update_completed()
    assert rec["plan_npz"] == "plan-0000.npz" and rec["stop_progress"] is None
    turn = rec["turn_search"]
    assert turn["skipped"] is None and 0 < turn["reach_deg"] <= 12.0
    offsets = TurnSearch().offsets_deg
    assert turn["replays"] == int(np.sum(np.abs(offsets) <= turn["reach_deg"] + 1e-9))
    # The estimate is the estimator's pose turned by the search's offset.
    from scipy.spatial.transform import Rotation

    a, b = (Rotation.from_quat(np.asarray(p[3:])[[1, 2, 3, 0]])
            for p in (rec["estimate_pose_table"], turn["estimator_pose_table"]))
    assert np.degrees((a * b.inv()).magnitude()) == pytest.approx(abs(turn["offset_deg"]),
                                                                  abs=1e-3)
    meta = json.loads((folder / state.STATE_FILE).read_text())
    for key in ("plan_npz", "plan_npz_sha256"):
        del meta["history"][0][key]
    (folder / state.STATE_FILE).write_text(json.dumps(meta))
    rec = update_completed()
    assert "older nbpe" in rec["turn_search"]["skipped"]
    assert rec["estimate_pose_table"] is not None
