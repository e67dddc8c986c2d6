"""The turn search of the reported pose: the turned poses against scipy's rotations, the kept
run against a loop, the score against the physics check's likelihood of independent replays
and resample-move's view + grid term, and its wiring into the episode."""

import dataclasses
import json
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from _tiny import GROUP, TINY_SIZES
from scipy.spatial.transform import Rotation

from nbpe import episode, physics_check, pipeline, refine, report, se3, validation
from nbpe.scene import default_scene
from nbpe.turn_search import (
    TurnSearch,
    TurnSearchResult,
    _kept_run,
    _turn_mean,
    choose_mode,
    other_modes,
    search_turn,
    turned_poses,
)

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)

TINY = dict(**TINY_SIZES, max_actions=1, entropy_threshold=0.0, spread_stop=None, look_again=None)
# Every term, over the whole range.
SMALL_SEARCH = TurnSearch(range_deg=6.0, step_deg=2.0, grid=True, spread_factor=None)


def _random_pose(rng):
    q = Rotation.random(random_state=rng).as_quat()[[3, 0, 1, 2]]
    return np.concatenate([rng.normal(size=3) * 0.1, q])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_turned_poses_turn_about_the_axis_through_the_centre(seed):
    rng = np.random.default_rng(seed)
    pose, center = _random_pose(rng), rng.normal(size=3) * 0.05
    up = rng.normal(size=3)
    offsets = np.array([-7.0, 0.0, 3.5, 20.0])
    got = turned_poses(pose, center, up, offsets)
    rot = Rotation.from_quat(pose[[4, 5, 6, 3]])
    c_world = pose[:3] + rot.apply(center)
    axis = up / np.linalg.norm(up)
    for d, g in zip(offsets, got, strict=True):
        r_new = Rotation.from_quat(g[[4, 5, 6, 3]])
        # The centre stays where it was, and the rotation is the old one turned about ``up``.
        np.testing.assert_allclose(g[:3] + r_new.apply(center), c_world, atol=1e-12)
        np.testing.assert_allclose((r_new * rot.inv()).as_rotvec(), np.radians(d) * axis,
                                   atol=1e-12)
        # Any point of the body turns about the axis through the centre.
        p = rng.normal(size=3) * 0.05
        want = c_world + Rotation.from_rotvec(np.radians(d) * axis).apply(
            pose[:3] + rot.apply(p) - c_world)
        np.testing.assert_allclose(g[:3] + r_new.apply(p), want, atol=1e-12)
    np.testing.assert_allclose(got[1], pose, atol=1e-12)
    twice = turned_poses(turned_poses(pose, center, up, [5.0])[0], center, up, [-2.0])[0]
    np.testing.assert_allclose(twice, turned_poses(pose, center, up, [3.0])[0], atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_kept_run_is_the_contiguous_run_around_the_best(seed):
    rng = np.random.default_rng(seed)
    score = rng.normal(size=15) * 2.0
    keep = 1.5
    lo, hi = _kept_run(score, keep)
    best = int(np.argmax(score))
    inside = score >= score[best] - keep
    assert lo <= best <= hi and inside[lo:hi + 1].all()
    assert lo == 0 or not inside[lo - 1]
    assert hi == score.size - 1 or not inside[hi + 1]


@pytest.mark.parametrize("half", [0, 1, 2])
def test_turn_mean_is_the_mean_over_the_neighbouring_turns_that_read(half):
    rng = np.random.default_rng(half)
    log_p = np.log(rng.uniform(0.05, 1.0, 9))
    read = rng.uniform(size=9) < 0.7
    got = _turn_mean(log_p, read, half)
    for i in range(9):
        near = [j for j in range(max(0, i - half), min(9, i + half + 1)) if read[j]]
        want = np.log(np.mean(np.exp(log_p[near]))) if read[i] else 0.0
        assert got[i] == pytest.approx(want)


def test_search_adds_the_signature_terms_of_the_stopped_turns(tiny_step):
    """With ``signature_sigma_deg`` each turn's physics term is the stop's likelihood plus the
    signature's, averaged over the turns within ``signature_turn_deg`` that stopped."""
    pipe, state, view, plan, _ = tiny_step
    w = pipe.world
    t_n = int(np.shape(plan.action.q_arm)[0])
    true = np.asarray(default_scene().object_pose, np.float64)
    quiet = physics_check.replay_config(pipe.config.execute)
    rollout = validation.make_c_rollout(w.model, w.geom, w.params, quiet)
    valid = np.flatnonzero(np.asarray(plan.scores.valid))[:16]
    at_true = rollout(plan.candidates, valid, np.tile(true, (valid.size, 1)))
    k = int(np.flatnonzero(np.asarray(at_true.stop_time) < t_n)[0])
    action = jax.tree.map(lambda x: x[valid[k]], plan.candidates)
    observed = (int(at_true.stop_time[k]), float(at_true.stop_progress[k]))
    sig = np.asarray(at_true.signature[k], np.float64)
    search = dataclasses.replace(SMALL_SEARCH, signature_sigma_deg=5.0, signature_eps=0.3,
                                 signature_turn_deg=SMALL_SEARCH.step_deg, spread_factor=None)
    res = search_turn(true, model=w.model, geom=w.geom, params=w.params, actions=[action],
                      stops=[observed], symmetry=w.symmetries[0], config=search,
                      exec_config=pipe.config.execute, signatures=[sig])
    poses = turned_poses(true, w.symmetries[0].center, [0, 0, 1], res.offsets_deg)
    one = jax.tree.map(lambda x: np.asarray(x)[None], action)
    rep = rollout(one, np.zeros(len(poses), np.int64), poses)
    stop = physics_check.stop_log_likelihood(observed[1], rep.stop_progress, t_n,
                                             eps=search.eps, sigma=search.sigma)
    ll = physics_check.signature_log_likelihood(sig, rep.signature, sigma_deg=5.0, eps=0.3)
    np.testing.assert_allclose(res.check, stop + _turn_mean(ll, rep.stop_time < t_n, 1),
                               atol=1e-9)
    with pytest.raises(ValueError, match="signatures"):
        search_turn(true, model=w.model, geom=w.geom, params=w.params, actions=[action],
                    stops=[observed], symmetry=w.symmetries[0], config=search,
                    signatures=[sig, sig])


def test_offsets_are_symmetric_and_include_zero():
    np.testing.assert_allclose(TurnSearch(range_deg=5.0, step_deg=2.0).offsets_deg,
                               [-4.0, -2.0, 0.0, 2.0, 4.0])
    assert TurnSearch().offsets_deg.size == 25


@pytest.mark.parametrize("bad", [dict(range_deg=0.0), dict(range_deg=120.0), dict(step_deg=0.0),
                                 dict(range_deg=2.0, step_deg=3.0), dict(sigma=0.0),
                                 dict(eps=0.0), dict(eps=0.5), dict(keep_nats=-1.0),
                                 dict(spread_factor=0.0), dict(spread_factor=float("nan")),
                                 dict(signature_sigma_deg=-1.0), dict(signature_eps=1.0),
                                 dict(signature_turn_deg=-0.5), dict(modes=0), dict(modes=1.5),
                                 dict(mode_mass=0.0), dict(mode_separation_deg=0.0),
                                 dict(mode_separation=-0.01), dict(switch_nats=-1.0)])
def test_config_refuses_bad_values(bad):
    with pytest.raises(ValueError):
        TurnSearch(**bad)


def _posed(rotvec_deg, shift=(0.0, 0.0, 0.0)):
    q = Rotation.from_rotvec(np.radians(rotvec_deg)).as_quat()[[3, 0, 1, 2]]
    return np.concatenate([shift, q])


NO_SYMMETRY = se3.Symmetry(quats=np.array([[1.0, 0.0, 0.0, 0.0]]), axis=None,
                           center=(0.0, 0.0, 0.05))


@pytest.mark.parametrize("seed", [0, 1])
def test_other_modes_are_the_heaviest_hypotheses_of_the_separate_modes(seed):
    """Three modes: the estimate's (upright), upside down (the heavier other one) and turned
    90 deg; each mode's particles a few degrees apart, shuffled."""
    rng = np.random.default_rng(seed)
    up = [_posed(rng.normal(size=3) * 2.0) for _ in range(6)]
    flip = [_posed([180.0, 0, 0] + rng.normal(size=3) * 2.0) for _ in range(5)]
    turn = [_posed([0, 0, 90.0] + rng.normal(size=3) * 2.0) for _ in range(4)]
    poses = np.stack(up + flip + turn)
    w = np.concatenate([np.full(6, 0.1), [0.03, 0.09, 0.04, 0.05, 0.04],
                        [0.05, 0.03, 0.035, 0.035]])
    order = rng.permutation(len(w))
    poses, w = poses[order], w[order]
    log_w = np.log(w)
    est = up[0]
    got = other_modes(poses, log_w, est, NO_SYMMETRY, config=TurnSearch(modes=3))
    heaviest_flip = flip[1]
    assert got.shape == (2, 7)
    np.testing.assert_allclose(got[0], heaviest_flip)  # 0.25 of the weight
    np.testing.assert_allclose(got[1], turn[0])  # 0.15
    # Fewer modes asked, or the turned mode under the mass bound: only the flip.
    np.testing.assert_allclose(other_modes(poses, log_w, est, NO_SYMMETRY,
                                           config=TurnSearch(modes=2)), [heaviest_flip])
    np.testing.assert_allclose(other_modes(poses, log_w, est, NO_SYMMETRY,
                                           config=TurnSearch(modes=3, mode_mass=0.2)),
                               [heaviest_flip])
    assert other_modes(poses, log_w, est, NO_SYMMETRY, config=TurnSearch()).shape == (0, 7)
    # A symmetry that maps the flip onto the upright pose leaves the turned mode alone.
    half = se3.Symmetry(quats=np.array([[1.0, 0, 0, 0], [0.0, 1.0, 0, 0]]), axis=None,
                        center=(0.0, 0.0, 0.0))
    alone = other_modes(poses, log_w, est, half, config=TurnSearch(modes=3))
    assert alone.shape == (1, 7)
    assert np.degrees(float(se3.rotation_error_sym(alone[0, 3:], turn[0][3:], half))) < 10.0


def _result(score, skipped=None, replays=5, wall=1.0):
    n = 3
    return TurnSearchResult(
        pose=np.full(7, score), offset_deg=0.0, offsets_deg=np.zeros(n), log_lik=np.zeros(n),
        reach_deg=1.0, check=np.zeros(n), view=np.zeros(n), grid=np.zeros(n),
        stops=np.zeros((1, n)), kept=(1, 1), replays=replays, wall_s=wall, skipped=skipped,
        best_score=score)


def test_choose_mode_switches_only_past_the_margin():
    cfg = TurnSearch(modes=3, switch_nats=2.0)
    got = choose_mode([_result(-10.0), _result(-9.0), _result(-8.5)], config=cfg)
    assert got.mode == 0 and got.pose[0] == -10.0 and got.replays == 15 and got.wall_s == 3.0
    assert got.mode_scores == (-10.0, -9.0, -8.5) and got.mode_margin == pytest.approx(-1.5)
    assert choose_mode([_result(-10.0)], config=cfg).mode_margin == float("inf")
    got = choose_mode([_result(-10.0), _result(-7.5), _result(-5.0)], config=cfg)
    assert got.mode == 2 and got.pose[0] == -5.0 and got.mode_margin == pytest.approx(2.5)
    assert got.summary()["mode_margin"] == pytest.approx(2.5)
    # The episode calls it ambiguous where the margin is under switch_nats.
    for scores, want in (((-10.0, -9.0), True), ((-10.0, -12.5), False), ((-10.0,), False)):
        fake = SimpleNamespace(config=SimpleNamespace(turn_search=cfg),
                               turn_search=choose_mode([_result(x) for x in scores], config=cfg))
        assert episode.EpisodeResult.ambiguous(fake) is want
    assert not episode.EpisodeResult.ambiguous(SimpleNamespace(config=SimpleNamespace(
        turn_search=None), turn_search=None))
    # A skipped search is never chosen, nor does a skipped estimate's search switch.
    assert choose_mode([_result(-10.0), _result(0.0, skipped="x")], config=cfg).mode == 0
    assert choose_mode([_result(float("nan"), skipped="x"), _result(0.0)], config=cfg).mode == 0
    with pytest.raises(ValueError):
        choose_mode([], config=cfg)


@pytest.fixture(scope="module")
def tiny_step():
    """One planned and executed action of a tiny episode at the default scene's true pose."""
    config = episode.auto_config(backend="cpu", turn_search=SMALL_SEARCH, **TINY)
    pipe = pipeline.Pipeline.from_scene(default_scene(), config, seed=0)
    k_view, k_prior, k_plan, k_choose = episode.episode_keys(0)
    data = pipe.world.new_data()
    view = pipe.capture(data, key=k_view)
    state = pipe.observe(view, key=k_prior)
    plan = pipe.plan(state, key=jax.random.fold_in(k_plan, 0),
                     choice_key=jax.random.fold_in(k_choose, 0))
    ex = pipe.execute(plan, data)
    outcome = pipeline.Outcome.from_execution(ex)
    state = pipe.bayes_update(state, plan, outcome)
    return pipe, state, view, plan, outcome


def test_score_is_the_check_likelihood_of_replays_plus_view_and_grid(tiny_step):
    pipe, state, view, plan, outcome = tiny_step
    w = pipe.world
    true = np.asarray(default_scene().object_pose, np.float64)
    start = turned_poses(true, w.symmetries[0].center, [0, 0, 1], [4.0])[0]
    key = jax.random.PRNGKey(3)
    res = pipe.search_turn(state, view, start, [plan.action],
                           [(outcome.stop_time, outcome.stop_progress)], key=key)
    assert res.skipped is None and res.replays == SMALL_SEARCH.offsets_deg.size
    poses = turned_poses(start, w.symmetries[0].center, [0, 0, 1], res.offsets_deg)
    quiet = physics_check.replay_config(pipe.config.execute)
    rollout = validation.make_c_rollout(w.model, w.geom, w.params, quiet)
    one = jax.tree.map(lambda x: np.asarray(x)[None], plan.action)
    rep = rollout(one, np.zeros(len(poses), np.int64), poses)
    np.testing.assert_allclose(res.stops[0], rep.stop_progress)
    check = physics_check.stop_log_likelihood(outcome.stop_progress, rep.stop_progress, 8,
                                              eps=SMALL_SEARCH.eps, sigma=SMALL_SEARCH.sigma)
    ev = refine.evidence(refine.view_evidence(w.surfaces[0], view, key=key,
                                              config=pipe.config.prior_config()),
                         state.log_odds, w.collisions[0], w.spec, pipe.config.sensor)
    x = np.asarray(poses, np.float32)
    view = np.asarray(refine.view_log_score(x, ev.view), np.float64)
    grid = np.asarray(refine.footprint_log_ratio(x, ev.collision_points, ev.cell_log_ratio,
                                                 ev.spec), np.float64)
    # Their sum is resample-move's target.
    np.testing.assert_allclose(view + grid, refine.accumulated_log_likelihood(x, ev), rtol=1e-5)
    np.testing.assert_allclose(res.view, view - view.max(), atol=1e-4)
    np.testing.assert_allclose(res.grid, grid - grid.max(), atol=1e-4)
    np.testing.assert_allclose(res.check, check, atol=1e-9)
    np.testing.assert_allclose(res.log_lik, check + res.view + res.grid, atol=1e-9)
    # The truth lies at offset -4: its replay reproduces the robot's stop exactly.
    back = int(np.flatnonzero(np.isclose(res.offsets_deg, -4.0))[0])
    assert check[back] == pytest.approx(0.0, abs=1e-9)
    # The refined pose is the start turned by the weighted mean of the kept run.
    lo, hi = res.kept
    assert lo <= int(np.argmax(res.log_lik)) <= hi
    wts = np.exp(res.log_lik[lo:hi + 1] - res.log_lik[lo:hi + 1].max())
    mean = float(np.sum(wts * res.offsets_deg[lo:hi + 1]) / wts.sum())
    assert res.offset_deg == pytest.approx(mean)
    np.testing.assert_allclose(
        res.pose, turned_poses(start, w.symmetries[0].center, [0, 0, 1], [mean])[0],
        atol=1e-12)


def test_reach_follows_the_belief_spread():
    cfg = TurnSearch(range_deg=12.0, step_deg=1.0, spread_factor=1.5)
    assert cfg.reach_deg(4.0) == 6.0
    assert cfg.reach_deg(0.1) == 2.0  # at least two steps
    assert cfg.reach_deg(60.0) == 12.0 and cfg.reach_deg(None) == 12.0
    assert TurnSearch(spread_factor=None).reach_deg(1.0) == TurnSearch().range_deg


def test_turns_beyond_the_reach_are_neither_replayed_nor_kept(tiny_step):
    pipe, state, view, plan, outcome = tiny_step
    w = pipe.world
    true = np.asarray(default_scene().object_pose, np.float64)
    kw = dict(model=w.model, geom=w.geom, params=w.params, actions=[plan.action],
              stops=[(outcome.stop_time, outcome.stop_progress)], symmetry=w.symmetries[0],
              exec_config=pipe.config.execute)
    whole = search_turn(true, config=SMALL_SEARCH, **kw)
    near = search_turn(true, config=dataclasses.replace(SMALL_SEARCH, spread_factor=1.5,
                                                        follow_edge=False),
                       spread_deg=1.0, **kw)
    assert near.reach_deg == 4.0 and whole.reach_deg == 6.0
    inside = np.abs(near.offsets_deg) <= near.reach_deg + 1e-9
    assert near.replays == int(inside.sum()) < whole.replays
    np.testing.assert_allclose(near.stops[:, inside], whole.stops[:, inside])
    assert np.all(np.isnan(near.stops[:, ~inside]))
    np.testing.assert_allclose(near.log_lik[inside], whole.log_lik[inside])
    assert np.all(near.log_lik[~inside] == -np.inf)
    lo, hi = near.kept
    assert inside[lo] and inside[hi] and abs(near.offset_deg) <= near.reach_deg


def test_physics_alone_ignores_the_view(tiny_step):
    pipe, state, view, plan, outcome = tiny_step
    w = pipe.world
    true = np.asarray(default_scene().object_pose, np.float64)
    cfg = dataclasses.replace(SMALL_SEARCH, view=False, grid=False)
    res = search_turn(true, model=w.model, geom=w.geom, params=w.params,
                      actions=[plan.action], stops=[(outcome.stop_time, outcome.stop_progress)],
                      symmetry=w.symmetries[0], config=cfg, exec_config=pipe.config.execute)
    assert np.all(res.view == 0.0) and np.all(res.grid == 0.0)  # no evidence given
    np.testing.assert_allclose(res.log_lik, res.check)
    # The default leaves the grid out of the score but reports it.
    default = TurnSearch(range_deg=6.0, step_deg=2.0)
    assert default.view and not default.grid
    ev = refine.evidence(None, state.log_odds, w.collisions[0], w.spec, pipe.config.sensor)
    res = search_turn(true, model=w.model, geom=w.geom, params=w.params,
                      actions=[plan.action], stops=[(outcome.stop_time, outcome.stop_progress)],
                      symmetry=w.symmetries[0], evidence=ev, config=default,
                      exec_config=pipe.config.execute)
    assert np.all(res.view == 0.0) and np.max(res.grid) == 0.0
    np.testing.assert_allclose(res.log_lik, res.check)
    with pytest.raises(ValueError, match="stops"):
        search_turn(true, model=w.model, geom=w.geom, params=w.params, actions=[plan.action],
                    stops=[], symmetry=w.symmetries[0], config=cfg)
    with pytest.raises(ValueError, match="outside"):
        search_turn(true, model=w.model, geom=w.geom, params=w.params, actions=[plan.action],
                    stops=[(99, None)], symmetry=w.symmetries[0], config=cfg)
    with pytest.raises(ValueError, match="finite"):
        search_turn(np.full(7, np.nan), model=w.model, geom=w.geom, params=w.params,
                    actions=[], stops=[], symmetry=w.symmetries[0], config=cfg)


def test_nothing_to_search_returns_the_estimate(tiny_step):
    pipe, _, _, plan, outcome = tiny_step
    w = pipe.world
    true = np.asarray(default_scene().object_pose, np.float64)
    res = search_turn(true, model=w.model, geom=w.geom, params=w.params, actions=[], stops=[],
                      symmetry=w.symmetries[0], config=SMALL_SEARCH)
    assert res.skipped == "no action was executed" and res.replays == 0
    assert json.loads(json.dumps(res.summary())) == {
        "offset_deg": 0.0, "kept_deg": [0.0, 0.0], "replays": 0, "wall_s": res.wall_s,
        "reach_deg": 0.0, "skipped": "no action was executed", "mode": 0, "mode_scores": [],
        "mode_margin": None}
    np.testing.assert_array_equal(res.pose, true)
    # A body of revolution about the vertical: any turn is the same pose.
    upright = se3.Symmetry(quats=np.array([[1.0, 0, 0, 0]]), axis=np.array([0.0, 0.0, 1.0]),
                           center=np.zeros(3))
    res = search_turn(true, model=w.model, geom=w.geom, params=w.params, actions=[plan.action],
                      stops=[(outcome.stop_time, outcome.stop_progress)], symmetry=upright,
                      config=SMALL_SEARCH)
    assert res.skipped is not None and "revolution" in res.skipped and res.replays == 0


def test_episode_reports_the_refined_estimate(tmp_path):
    config = episode.auto_config(backend="cpu", turn_search=SMALL_SEARCH, **TINY)
    res = episode.run_episode(default_scene(), config, seed=1, progress=False)
    assert res.turn_search is not None and res.turn_search.skipped is None
    final = res.final
    np.testing.assert_allclose(final.estimate, res.turn_search.pose, atol=1e-6)
    assert final.errors["turn_search"] == (final.position_error, final.rotation_error_deg)
    assert "mode_mean" in final.errors
    assert "turn_search" not in res.snapshots[0].errors
    assert any(k.startswith("turn search") for k in res.timings)
    # The run folder: the metrics name the search, the report says what it did, the figure.
    out = report.write_run(tmp_path / "run", res, figures=True)
    m = json.loads((out / "metrics.json").read_text())
    report.validate_metrics(m)
    assert m["turn_search"] == json.loads(json.dumps(res.turn_search.summary()))
    lo, hi = res.turn_search.kept
    assert m["turn_search"]["kept_deg"] == [res.turn_search.offsets_deg[lo],
                                            res.turn_search.offsets_deg[hi]]
    assert m["turn_search"]["offset_deg"] == pytest.approx(res.turn_search.offset_deg)
    np.testing.assert_allclose(m["estimated_pose"], res.turn_search.pose, atol=1e-6)
    assert (out / "turn_search.png").stat().st_size > 1000
    assert "turned by" in (out / "report.md").read_text()


def test_search_scores_compare_across_starts_and_modes_are_searched(tiny_step):
    """``best_score`` is the best turn's whole score (view and grid maxima added back): the
    same start gives the same number, and the search from the truth beats one from the
    truth upside down; with ``modes`` the pipeline searches the belief's other modes and
    reports which it chose."""
    pipe, state, view, plan, outcome = tiny_step
    w = pipe.world
    true = np.asarray(default_scene().object_pose, np.float64)
    key = jax.random.PRNGKey(3)
    args = (state, view)
    rest = ([plan.action], [(outcome.stop_time, outcome.stop_progress)])
    res = pipe.search_turn(*args, true, *rest, key=key)
    np.testing.assert_allclose(res.start, true)
    ev = refine.evidence(refine.view_evidence(w.surfaces[0], view, key=key,
                                              config=pipe.config.prior_config()),
                         state.log_odds, w.collisions[0], w.spec, pipe.config.sensor)
    poses = turned_poses(true, w.symmetries[0].center, [0, 0, 1], res.offsets_deg)
    x = np.asarray(poses, np.float32)
    whole = (res.check + np.asarray(refine.view_log_score(x, ev.view), np.float64)
             + np.asarray(refine.footprint_log_ratio(x, ev.collision_points, ev.cell_log_ratio,
                                                     ev.spec), np.float64))
    assert res.best_score == pytest.approx(float(np.max(whole)), abs=1e-3)
    flipped = true.copy()
    flipped[3:] = (Rotation.from_quat(true[[4, 5, 6, 3]]) * Rotation.from_rotvec(
        [np.pi, 0, 0])).as_quat()[[3, 0, 1, 2]]
    flipped[2] += 0.1
    assert pipe.search_turn(*args, flipped, *rest, key=key).best_score < res.best_score
    many = dataclasses.replace(pipe.config.turn_search, modes=3, mode_mass=1e-3)
    pipe3 = pipeline.Pipeline(dataclasses.replace(
        pipe.world, config=dataclasses.replace(pipe.config, turn_search=many)))
    got = pipe3.search_turn(*args, true, *rest, key=key)
    others = other_modes(state.belief.poses, state.belief.log_w, true, w.symmetries[0],
                         config=many)
    assert len(got.mode_scores) == 1 + others.shape[0]
    assert got.mode_scores[0] == pytest.approx(res.best_score, abs=1e-6)
    assert got.replays == res.replays * len(got.mode_scores)
    if got.mode == 0:
        np.testing.assert_allclose(got.pose, res.pose)
    else:
        assert got.mode_scores[got.mode] > got.mode_scores[0] + many.switch_nats


def _edge_emulated(log_lik, offsets, reach, step, top):
    """The turns the edge-following search ends with, read off the whole range's scores (a
    loop over the same rule, one step at a time; ``top``: the outermost turn, deg)."""
    below = above = reach
    while True:
        inside = (offsets >= -below - 1e-9) & (offsets <= above + 1e-9)
        best = offsets[int(np.argmax(np.where(inside, log_lik, -np.inf)))]
        first, last = offsets[inside][[0, -1]]
        if best == first and first > -top:
            below = -first + step
        elif best == last and last < top:
            above = last + step
        else:
            return inside


@pytest.mark.parametrize("turn", [5.0, -3.0, 0.0])
def test_follow_edge_searches_on_while_the_best_turn_is_on_the_edge(tiny_step, turn):
    pipe, state, view, plan, outcome = tiny_step
    w = pipe.world
    true = np.asarray(default_scene().object_pose, np.float64)
    start = turned_poses(true, w.symmetries[0].center, [0, 0, 1], [turn])[0]
    kw = dict(model=w.model, geom=w.geom, params=w.params, actions=[plan.action],
              stops=[(outcome.stop_time, outcome.stop_progress)], symmetry=w.symmetries[0],
              exec_config=pipe.config.execute, spread_deg=2.3)
    base = TurnSearch(range_deg=8.0, step_deg=1.0, spread_factor=1.5, grid=True,
                      follow_edge=False)
    whole = search_turn(start, config=dataclasses.replace(base, spread_factor=None), **kw)
    near = search_turn(start, config=base, **kw)
    edge = search_turn(start, config=dataclasses.replace(base, follow_edge=True), **kw)
    assert near.reach_deg == pytest.approx(3.45)  # turns up to 3 deg, not an offset's edge
    inside = _edge_emulated(whole.log_lik, whole.offsets_deg, 3.45, 1.0, 8.0)
    searched = np.isfinite(edge.log_lik)
    np.testing.assert_array_equal(searched, inside)
    assert edge.replays == int(inside.sum()) >= near.replays
    np.testing.assert_allclose(edge.log_lik[inside], whole.log_lik[inside])
    np.testing.assert_allclose(edge.stops[:, inside], whole.stops[:, inside])
    assert edge.reach_deg == pytest.approx(max(3.45, np.abs(edge.offsets_deg[inside]).max()))
    # It ends with the best turn inside the turns searched, or with the whole range.
    best = edge.offsets_deg[int(np.argmax(edge.log_lik))]
    lo, hi = edge.offsets_deg[inside][[0, -1]]
    assert lo < best < hi or lo == -8.0 or hi == 8.0
    # A superset of the near search's turns: its best score is at least the near search's.
    assert np.nanmax(np.where(searched, edge.log_lik, np.nan)) >= np.nanmax(
        np.where(np.isfinite(near.log_lik), near.log_lik, np.nan))


def test_follow_edge_ends_where_the_range_is_no_multiple_of_the_step(tiny_step):
    """The outermost turns lie inside ``range_deg`` (+-3 of 3.5): the edge rule ends at them
    (it once stepped its bound from 3 to 3.5 and back without a new turn, for ever), with the
    turns the rule picks off the whole range's scores."""
    pipe, state, view, plan, outcome = tiny_step
    w = pipe.world
    true = np.asarray(default_scene().object_pose, np.float64)
    kw = dict(model=w.model, geom=w.geom, params=w.params, actions=[plan.action],
              stops=[(outcome.stop_time, outcome.stop_progress)], symmetry=w.symmetries[0],
              exec_config=pipe.config.execute, spread_deg=0.1)  # the reach: 2 steps
    cfg = TurnSearch(range_deg=3.5, step_deg=1.0, spread_factor=1.5, follow_edge=True)
    res = search_turn(true, config=cfg, **kw)
    whole = search_turn(true, config=dataclasses.replace(cfg, spread_factor=None), **kw)
    np.testing.assert_array_equal(res.offsets_deg, np.arange(-3.0, 4.0))
    inside = _edge_emulated(whole.log_lik, whole.offsets_deg, 2.0, 1.0, 3.0)
    np.testing.assert_array_equal(np.isfinite(res.log_lik), inside)
    assert res.replays == int(inside.sum()) and res.reach_deg <= 3.0
