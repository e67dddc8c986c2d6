"""End to end on a tiny configuration: the loop runs, learns, and writes a valid run folder."""

import dataclasses
import json
import math

import numpy as np
import pytest
from _tiny import SMALL_GROUP, SMALL_SIZES

from nbpe import cli, episode, gain, pipeline, report, se3
from nbpe.scene import default_scene
from nbpe.turn_search import TurnSearch

XDIST_GROUP = SMALL_GROUP  # compiled once with the README example (tests/_tiny.py)

# Without the view's free space at its pixels (EpisodeConfig.view_free_space): at these 32
# hypotheses it leaves one standing (entropy 0.03 nats against 0.98, the estimate 14 deg off
# either way), so the stop rule would end the loop before the touch whose updates this file
# tests. tests/test_pipeline.py and tests/test_view_space.py test that evidence.
TINY = dict(**SMALL_SIZES, max_actions=2, entropy_threshold=0.05, view_free_space=None,
            turn_search=TurnSearch(range_deg=4.0, step_deg=2.0))  # a small search


@pytest.fixture(scope="module")
def result():
    return episode.run_episode(default_scene(), episode.auto_config(backend="cpu", **TINY),
                               seed=0, progress=False)


def test_loop_runs_and_updates_consistently(result):
    assert len(result.steps) >= 1
    ent = [s.entropy for s in result.snapshots]
    assert all(math.isfinite(e) and e >= 0 for e in ent)
    # A single Bayes update may raise the entropy (weight moves off a wrong favourite); what
    # always holds is that the realised KL of each update is non-negative.
    assert all(st.realised_gain >= -1e-6 for st in result.steps)
    for s in result.snapshots:
        w = np.exp(s.log_w)
        assert w.sum() == pytest.approx(1.0, abs=1e-4)
    # Every action that ran a waypoint before its stop swept free space into the grid (the
    # entropy may stay or even rise: weight leaving a wrong favourite), and the true pose
    # keeps non-negligible weight (hypotheses within 2 cm / 30 deg of it).
    if any(st.stop_time > 0 for st in result.steps):
        assert np.any(result.occupancy_final != result.occupancy_initial)
    last = result.snapshots[-1]
    pos_err, rot_err = (np.asarray(v) for v in se3.pose_error(last.poses, result.true_pose))
    near = (pos_err < 0.02) & (np.degrees(rot_err) < 30.0)
    assert np.exp(last.log_w)[near].sum() > 0.01
    for st in result.steps:
        assert st.stop_reason in ("wrench", "joint_offset", "completed")
        assert 0 <= st.stop_time <= st.n_waypoints
        assert st.expected_gain >= 0


def test_run_folder_and_schema(result, tmp_path):
    out = report.write_run(tmp_path / "run", result, figures=True)
    metrics = json.loads((out / "metrics.json").read_text())
    report.validate_metrics(metrics)
    assert metrics["seed"] == 0 and len(metrics["entropy"]) == len(result.steps) + 1
    # The model explains the view at the estimate (the scene's object is the model's).
    fit = metrics["view_fit"]
    assert fit == result.view_fit.as_dict() and fit["n_points"] > 100 and fit["explained"]
    assert fit["far_fraction"] <= episode.EpisodeConfig().view_fit.max_far_fraction
    md = (out / "report.md").read_text()
    assert "the model explains the view" in md
    for name in ("belief_prior.png", "progress.png", "occupancy_prior.png"):
        assert (out / name).stat().st_size > 1000 and name in md
    assert not list(out.glob(".*.tmp"))


def test_a_stop_rule_stops_only_while_the_model_explains_the_view(monkeypatch, tmp_path):
    """With an entropy threshold every belief is under, the loop stops before its first action;
    where the model does not explain the view (``nbpe.view_fit``, faked here) it goes on, and
    the result says so."""
    from nbpe import view_fit

    cfg = episode.auto_config(backend="cpu", **{**TINY, "max_actions": 1,
                                                "entropy_threshold": 1e3})
    stopped = episode.run_episode(default_scene(), cfg, seed=0, progress=False)
    assert not stopped.steps and stopped.termination.startswith("entropy below")
    assert stopped.view_fit.explained and "does not explain" not in stopped.summary()

    def unexplained(points, pose, obj, center, *, check):
        return view_fit.ViewFit(n_points=500, far_fraction=0.5, median=0.01, p95=0.03,
                                explained=False)

    monkeypatch.setattr(view_fit, "measure_view_fit", unexplained)
    went_on = episode.run_episode(default_scene(), cfg, seed=0, progress=False)
    assert len(went_on.steps) == 1 and went_on.termination.startswith("max_actions")
    assert "the model does not explain the view" in went_on.summary()
    out = report.write_run(tmp_path / "run", went_on, figures=False)
    assert "**the model does not explain the view**" in (out / "report.md").read_text()
    report.validate_metrics(json.loads((out / "metrics.json").read_text()))
    # Without the guard the stop rule stops the loop whatever the view says.
    off = episode.run_episode(default_scene(), dataclasses.replace(cfg, view_fit=None), seed=0,
                              progress=False)
    assert not off.steps and off.view_fit is None


def test_schema_validator_rejects_broken_metrics(result):
    m = report.metrics_of(result)
    report.validate_metrics(m)
    broken = dict(m)
    del broken["entropy"]
    with pytest.raises(ValueError, match="entropy"):
        report.validate_metrics(broken)
    broken = dict(m, seed="zero")
    with pytest.raises(ValueError, match="seed"):
        report.validate_metrics(broken)


def test_same_seed_same_result(result):
    # A second run of the fixture's seed and config, in the same process (its compiled
    # programs reused): every snapshot and every stop equal.
    b = episode.run_episode(default_scene(), episode.auto_config(backend="cpu", **TINY),
                            seed=0, progress=False)
    assert len(b.snapshots) == len(result.snapshots)
    for x, y in zip(result.snapshots, b.snapshots, strict=True):
        np.testing.assert_array_equal(x.log_w, y.log_w)
    assert [s.stop_time for s in result.steps] == [s.stop_time for s in b.steps]


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    assert cli.main(["run", "--scene", str(tmp_path / "missing.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nbpe: error:")
    bad = tmp_path / "bad.toml"
    bad.write_text('object = "no-such-object"\n')
    assert cli.main(["run", "--scene", str(bad)]) == 2
    assert "object" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["run", "--hypotheses", "0"])


def test_cli_scene_roundtrip(tmp_path):
    from nbpe.scene import load_scene

    path = tmp_path / "s.toml"
    assert cli.main(["scene", "--write", str(path)]) == 0
    assert load_scene(path) == default_scene()


def test_config_rejects_bad_planner_and_primitives():
    with pytest.raises(ValueError, match="planner"):
        episode.EpisodeConfig(planner="oracle")
    with pytest.raises(ValueError, match="primitives"):
        episode.EpisodeConfig(primitives=("spring", "kick"))
    with pytest.raises(ValueError, match="hand"):
        episode.EpisodeConfig(hand="metal")
    assert episode.EpisodeConfig().hand == "soft"
    with pytest.raises(ValueError, match="finger_stop"):
        episode.EpisodeConfig(finger_stop="never")
    with pytest.raises(ValueError, match="sphere_margin"):
        episode.EpisodeConfig(sphere_margin=-0.001)
    for bad in (-0.001, 0.02):
        with pytest.raises(ValueError, match="free_space_margin"):
            episode.EpisodeConfig(free_space_margin=bad)
    grown = episode.EpisodeConfig(sphere_margin=0.004)
    # The margin grows the planner's contact spheres only: its free space and the measured
    # sweep keep the exact ones.
    assert grown.planner_sweep_fn().margin == 0.0
    assert grown.gain_config().contact_margin == 0.004
    assert episode.EpisodeConfig().gain_config().contact_margin == 0.005
    assert episode.EpisodeConfig(sphere_margin=0.0).gain_config().contact_margin == 0.0
    calibrated = episode.EpisodeConfig(measurement="calibrated").gain_config()
    assert calibrated.outcome_model == gain.default_outcome_model(
        episode.EpisodeConfig.sphere_margin)
    assert grown.gain_config().max_radius == pytest.approx(gain.GainConfig.max_radius + 0.004)
    touch = episode.EpisodeConfig(planner="touch_only").planner_config()
    assert touch.measurement == "free_space_and_contact" and touch.sensor.beta == 0.5


def test_planners_choose_among_valid_candidates():
    import types

    import jax

    kl = np.array([[0.0, 5.0], [0.0, 0.2], [0.0, 0.9], [0.0, 0.1]])
    valid = np.array([False, True, True, True])  # the scorer's validity (GainResult.valid)
    res = types.SimpleNamespace(kl=kl, best=3, valid=valid)
    cands = types.SimpleNamespace(valid=valid)
    assert pipeline.choose(res, cands, "information_gain", key=jax.random.key(0)) == 3
    # the never-stopping outcome's gain, among valid candidates only (index 0 is invalid)
    assert pipeline.choose(res, cands, "ignore_stop", key=jax.random.key(0)) == 2
    picks = {pipeline.choose(res, cands, "random", key=jax.random.key(s)) for s in range(40)}
    assert picks == {1, 2, 3}


def test_config_derives_the_planner_and_physics_models():
    """One place decides what the hand and finger-stop switches mean, for single- and
    multi-object episodes alike (nbpe.multi uses the same methods)."""
    from nbpe import robot

    soft = episode.EpisodeConfig()
    paper = episode.EpisodeConfig(finger_stop="joint_offset")
    rigid = episode.EpisodeConfig(hand="rigid", finger_stop="joint_offset")
    rigid_of = {c: c.planner_sweep_fn().rigid_hand
                for c in (soft, paper, rigid)}
    assert rigid_of == {soft: True, paper: False, rigid: True}
    scene = default_scene()
    m_soft, m_rigid = soft.execution_model(scene), rigid.execution_model(scene)
    joint = robot.PREFIX + robot.HAND_JOINTS[0]
    k_soft = float(m_soft.jnt_stiffness[m_soft.joint(joint).id])
    k_rigid = float(m_rigid.jnt_stiffness[m_rigid.joint(joint).id])
    assert k_soft > 0 and k_rigid == pytest.approx(robot.RIGID_HAND_FACTOR * k_soft)


@pytest.mark.parametrize("margin", [0.0, 0.005])
def test_gain_config_gives_the_robot_small_stencils_that_cover_every_sphere(margin):
    """With the geometry, the phalanx spheres get the 1 cm (+ margin) stencil and no sphere of
    a real sweep exceeds its class (the classes are exact: tests/test_gain.py)."""
    import jax

    from nbpe import actions, robot

    cfg = episode.EpisodeConfig(sphere_margin=margin)
    scene = default_scene()
    model = cfg.execution_model(scene)
    geom = robot.RobotGeometry.from_mjmodel(model)
    params = robot.SynergyParams.from_mjmodel(model)
    gcfg = cfg.gain_config(geom)
    ((r_small, n_small),) = gcfg.radius_classes
    assert r_small == pytest.approx(0.01 + margin, abs=1e-5) and 0 < n_small < geom.num_spheres
    assert gcfg.max_radius == pytest.approx(float(np.max(geom.sphere_radius)) + margin, abs=1e-5)
    assert cfg.planner_config(geom).radius_classes == gcfg.radius_classes
    assert cfg.gain_config().radius_classes == ()
    acts = actions.build_actions(geom, params, np.array([0, 1, 2]),
                                 np.array([[0.0, 0.0, 0.06]] * 3, np.float32),
                                 np.array([[0.0, 0.0, -1.0]] * 3, np.float32),
                                 np.zeros(3, np.float32))
    sweep_fn = cfg.planner_sweep_fn()
    for a in range(3):
        one = jax.tree.map(lambda x, a=a: x[a], acts)
        grown = gain.measurement._grown(sweep_fn(geom, params, one), gcfg.contact_margin)
        assert not bool(gain.raster._truncated(grown, gcfg))


def test_known_is_the_one_stop_rule_of_run_plan_and_the_evaluation():
    """``episode.known`` (the loop), ``commands.known_reason`` (``nbpe plan``) and
    ``SpreadCriterion.met`` agree on each side of both thresholds."""
    from nbpe import belief, commands

    config = episode.EpisodeConfig(entropy_threshold=0.3,
                                   spread_stop=belief.SpreadCriterion(0.002, 2.0))
    for entropy in (0.29, 0.31):
        for pos in (0.0019, 0.0021):
            for rot in (1.9, 2.1):
                why = episode.known(config, entropy, pos, rot)
                spread = belief.PoseSpread(position=np.float32(pos), rotation_deg=np.float32(rot))
                assert commands.known_reason(config, entropy, spread) == why
                if entropy < 0.3:
                    assert why == "entropy below 0.3 nats"
                elif config.spread_stop.met(spread):
                    assert why == "pose spread below 2 mm and 2 deg"
                else:
                    assert why is None
    off = dataclasses.replace(config, spread_stop=None)
    assert episode.known(off, 0.31, 0.0, 0.0) is None
