"""The pipeline object: its step API reproduces run_episode, a second planning step does not
retrace, outcomes are validated, and the episode's sub-configs have one source each."""

import dataclasses

import jax
import numpy as np
import pytest
from _compiles import compile_messages
from _tiny import GROUP, TINY_SIZES

from nbpe import belief, episode, execute, gain, pipeline, prior, refine
from nbpe.scene import default_scene
from nbpe.turn_search import TurnSearch

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)

TINY = dict(**TINY_SIZES, max_actions=2, entropy_threshold=0.0, spread_stop=None, look_again=None,
            turn_search=TurnSearch(range_deg=4.0, step_deg=2.0))  # a small search


@pytest.fixture(scope="module")
def config():
    return episode.auto_config(backend="cpu", **TINY)


@pytest.fixture(scope="module")
def pipe(config):
    return pipeline.Pipeline.from_scene(default_scene(), config, seed=0)


def _drive(pipe, seed):
    """The loop through the public step API only, with the episode's key streams."""
    k_view, k_prior, k_plan, k_choose = episode.episode_keys(seed)
    data = pipe.world.new_data()
    state = pipe.observe(pipe.capture(data, key=k_view), key=k_prior)
    states, plans, outcomes = [state], [], []
    for k in range(pipe.config.max_actions):
        plan = pipe.plan(state, key=jax.random.fold_in(k_plan, k),
                         choice_key=jax.random.fold_in(k_choose, k))
        if plan.n_valid == 0:  # as run_episode: no valid candidate ends the episode
            break
        outcome = pipeline.Outcome.from_execution(pipe.execute(plan, data))
        state = pipe.update(state, plan, outcome)
        states.append(state)
        plans.append(plan)
        outcomes.append(outcome)
    return states, plans, outcomes


def test_step_api_reproduces_run_episode(pipe, config):
    states, plans, outcomes = _drive(pipe, seed=0)
    result = episode.run_episode(default_scene(), config, seed=0, progress=False)
    assert len(result.steps) == len(plans)
    for snap, state in zip(result.snapshots, states, strict=False):
        np.testing.assert_array_equal(snap.log_w, np.asarray(state.belief.log_w))
        np.testing.assert_array_equal(snap.poses, np.asarray(state.belief.poses))
    for step, plan, outcome in zip(result.steps, plans, outcomes, strict=True):
        assert step.stop_time == outcome.stop_time
        assert step.primitive == plan.primitive
        assert step.expected_gain == pytest.approx(plan.expected_gain, abs=0)
    np.testing.assert_array_equal(result.occupancy_final, np.asarray(states[-1].log_odds))


def test_second_planning_step_does_not_retrace(config):
    """Static shapes: after the first step, planning and updating compile nothing new
    (the real robot's sweep, the real candidate sampler, the real scorer). Without the gentle
    speed limit: at this test's 8 waypoints a grasp closes fast enough for it to pace the
    executor's control plan with more substeps (a new plan shape, ``paced_substeps``), which
    the first grasp of an episode compiles whenever it comes."""
    pipe = pipeline.Pipeline.from_scene(default_scene(), dataclasses.replace(config, gentle=None),
                                        seed=0)
    k_view, k_prior, k_plan, k_choose = episode.episode_keys(1)
    data = pipe.world.new_data()
    state = pipe.observe(pipe.capture(data, key=k_view), key=k_prior)

    def step(state, k):
        plan = pipe.plan(state, key=jax.random.fold_in(k_plan, k),
                         choice_key=jax.random.fold_in(k_choose, k))
        return pipe.update(state, plan, pipeline.Outcome.from_execution(pipe.execute(plan, data)))

    state = step(state, 0)
    with compile_messages() as compiled:
        step(state, 1)
    assert not compiled, compiled


def test_mode_planning_scores_the_modes_without_retracing(config):
    """EpisodeConfig.mode_planning: each plan carries the belief's modes, every candidate's
    score is its gain plus the weighted mode gain (at most the gain), the chosen action's mode
    gains are recorded, and a second step compiles nothing new."""
    planning = gain.ModePlanning(weight=1.5, split=belief.ModeSplit(max_modes=4))
    cfg = dataclasses.replace(config, gentle=None, mode_planning=planning)
    assert cfg.gain_config().mode_weight == 1.5
    pipe = pipeline.Pipeline.from_scene(default_scene(), cfg, seed=0)
    k_view, k_prior, k_plan, k_choose = episode.episode_keys(2)
    data = pipe.world.new_data()
    state = pipe.observe(pipe.capture(data, key=k_view), key=k_prior)

    def step(state, k):
        plan = pipe.plan(state, key=jax.random.fold_in(k_plan, k),
                         choice_key=jax.random.fold_in(k_choose, k))
        assert plan.modes is not None and plan.modes.labels.shape == (cfg.n_hypotheses,)
        res = plan.scores
        g, m, valid = (np.asarray(res.gain), np.asarray(res.mode_gain), np.asarray(res.valid))
        assert np.all(m >= 0) and np.all(m <= g + 1e-5)
        np.testing.assert_allclose(np.asarray(res.score)[valid], (g + 1.5 * m)[valid],
                                   rtol=1e-5, atol=1e-7)
        assert plan.mode_gain == pytest.approx(float(m[plan.index]))
        return pipe.update(state, plan, pipeline.Outcome.from_execution(pipe.execute(plan, data)))

    state = step(state, 0)
    with compile_messages() as compiled:
        step(state, 1)
    assert not compiled, compiled
    with pytest.raises(ValueError, match="mode_weight"):
        dataclasses.replace(config, gain=gain.GainConfig(mode_weight=1.0))


def test_view_free_space_weighs_the_prior_by_the_points_in_front(config):
    """EpisodeConfig.view_free_space: the prior's weights are the grid's (eqs. 2-3) minus
    ``nats`` per model point in front of the view, and the true pose has none in front."""
    cfg = dataclasses.replace(config, view_free_space=belief.ViewFreeSpace())
    pipe = pipeline.Pipeline.from_scene(default_scene(), cfg, seed=0)
    data = pipe.world.new_data()
    k_view, k_prior, _, _ = episode.episode_keys(0)
    view = pipe.capture(data, key=k_view)
    log_odds, _ = pipe.integrate(view)
    on = pipe.prior_stages(view, log_odds, key=k_prior)
    off = pipeline.Pipeline(dataclasses.replace(
        pipe.world, config=dataclasses.replace(config, view_free_space=None))).prior_stages(
        view, log_odds, key=k_prior)
    np.testing.assert_array_equal(np.asarray(on.scored.log_w), np.asarray(off.scored.log_w))
    image = belief.range_image(view, belief.mean_pose(off.reweighted)[:3], cfg.view_free_space)
    surface = pipe.world.surfaces[0].points
    count = np.asarray(belief.points_in_front(image, off.reweighted.poses, surface))
    ok = np.isfinite(np.asarray(off.reweighted.log_w))
    want = np.asarray(off.reweighted.log_w, np.float64)[ok] - count[ok]
    got = np.asarray(on.reweighted.log_w, np.float64)[ok]
    np.testing.assert_allclose(got - got.max(), want - want.max(), atol=1e-3)
    true = episode._object_pose(pipe.world.model, data)[None].astype(np.float32)
    assert int(belief.points_in_front(image, true, surface)[0]) == 0


def test_log_compiles_sees_a_new_compilation():
    """The no-retrace test's instrument works: a fresh jit is reported."""
    with compile_messages() as compiled:
        jax.jit(lambda x: x * 3.0 + 1.0)(np.arange(7.0)).block_until_ready()
    assert compiled


def test_outcome_is_checked_against_the_plan(pipe):
    k_view, k_prior, k_plan, _ = episode.episode_keys(2)
    data = pipe.world.new_data()
    state = pipe.observe(pipe.capture(data, key=k_view), key=k_prior)
    plan = pipe.plan(state, key=k_plan)
    t_n = pipe.config.n_waypoints
    nj = int(np.shape(pipe.world.params.E)[0])
    good = pipeline.Outcome(stop_time=t_n, reason="completed", q_arm=np.asarray(plan.action.q_arm),
                            q_hand=np.zeros((t_n, nj)))
    pipe.update(state, plan, good)  # accepted
    pipe.update(state, plan, dataclasses.replace(good, signature=np.zeros(6 + nj)))
    bad = [
        dataclasses.replace(good, stop_time=t_n + 1),
        dataclasses.replace(good, reason="wrench"),  # stop_time T means completed
        dataclasses.replace(good, stop_time=2, reason="completed"),
        dataclasses.replace(good, reason="bumped"),
        dataclasses.replace(good, q_arm=np.zeros((t_n - 1, 7))),
        dataclasses.replace(good, q_hand=np.full((t_n, nj), np.nan)),
        dataclasses.replace(good, signature=np.zeros(5)),  # not 6 + NJ
        dataclasses.replace(good, signature=np.full(6 + nj, np.nan)),
    ]
    for outcome in bad:
        with pytest.raises(ValueError, match="outcome"):
            pipe.update(state, plan, outcome)


def test_sub_configs_have_one_source():
    cfg = episode.EpisodeConfig(execute=execute.ExecConfig(q_thres=5.0, wrench_threshold=2.0))
    assert cfg.gain_config().q_thres == 5.0
    assert cfg.execute.wrench_threshold == 2.0
    cfg = episode.EpisodeConfig(n_hypotheses=64, prior_steps=7,
                                prior=prior.PriorConfig(n_levels=3))
    pc = cfg.prior_config()
    assert (pc.n_chains, pc.n_steps, pc.n_levels) == (64, 7, 3)
    cfg = episode.EpisodeConfig(n_waypoints=9, gain=gain.GainConfig(chunk_size=4))
    assert cfg.action_config().n_waypoints == 9
    assert cfg.gain_config().chunk_size == 4
    for bad in (dict(prior=prior.PriorConfig(n_chains=7)),
                dict(gain=gain.GainConfig(q_thres=1.0)),
                dict(gain=gain.GainConfig(measurement="free_space_and_contact"))):
        with pytest.raises(ValueError, match="set by the episode"):
            episode.EpisodeConfig(**bad)
    # replace keeps working on a composed config
    again = dataclasses.replace(cfg, n_waypoints=11)
    assert again.action_config().n_waypoints == 11


def test_refine_moves_particles_and_reports_ess(config):
    """With resample-move on, the prior's and each update's particles move (new poses, the
    footprint recomputed), ESS is reported, and the same key gives the same state."""
    cfg = dataclasses.replace(config, refine=refine.RefineConfig(n_moves=2))
    pipe = pipeline.Pipeline.from_scene(default_scene(), cfg, seed=0)
    k_view, k_prior, k_plan, _ = episode.episode_keys(0)
    data = pipe.world.new_data()
    view = pipe.capture(data, key=k_view)
    log_odds, _ = pipe.integrate(view)
    unmoved = pipe.prior_belief(view, log_odds, key=k_prior)
    state = pipe.initial_state(view, log_odds, key=k_prior)
    assert state.view is not None and state.moved is not None
    assert 1.0 <= float(state.moved.ess_after) <= cfg.n_hypotheses
    assert not np.array_equal(np.asarray(state.belief.poses), np.asarray(unmoved.poses))
    again = pipe.initial_state(view, log_odds, key=k_prior)
    np.testing.assert_array_equal(np.asarray(again.belief.poses), np.asarray(state.belief.poses))
    plan = pipe.plan(state, key=k_plan)
    outcome = pipeline.Outcome.from_execution(pipe.execute(plan, data))
    with pytest.raises(ValueError, match="key="):
        pipe.update(state, plan, outcome)
    new = pipe.update(state, plan, outcome, key=jax.random.key(3))
    assert new.moved is not None
    assert np.isfinite(np.asarray(new.belief.log_w)).any()
    assert not np.any(np.isnan(np.asarray(new.belief.poses)))
    # The move's target kept the executed stop: its log pi is the view and grid's plus the
    # stop likelihood of the calibrated fast model at the moved poses, computed apart here.
    assert new.executed is not None and new.executed.count == 1
    assert int(new.executed.stop_time[0]) == outcome.stop_time
    w = pipe.world
    base = refine.evidence(new.view, new.log_odds, w.collisions[0], w.spec, cfg.sensor)
    b = new.belief
    stops = gain.executed_stop_log_likelihood(
        b.cells, b.normals, new.executed.sweeps, new.executed.stop_time, w.spec,
        pipe.stop_config, q_weights=w.q_weights, primitive=new.executed.primitive,
        valid=new.executed.valid)
    want = np.asarray(refine.accumulated_log_likelihood(b.poses, base) + stops)
    live = np.isfinite(np.asarray(new.moved.log_target))
    np.testing.assert_allclose(np.asarray(new.moved.log_target)[live], want[live], rtol=1e-4,
                               atol=1e-3)
    assert np.all(np.asarray(stops) < 0)  # a probability of the observed stop, below 1
    # A second action: the history grows in place (fixed K slots), nothing recompiles.
    plan2 = pipe.plan(new, key=jax.random.fold_in(k_plan, 1))
    outcome2 = pipeline.Outcome.from_execution(pipe.execute(plan2, data))
    with compile_messages() as compiled:
        again = pipe.update(new, plan2, outcome2, key=jax.random.key(4))
    assert again.executed.count == 2
    assert not compiled, compiled
    # after_updates=False: the same prior move, then the updates leave the particles where
    # they are (the bare Bayes update).
    at_prior = pipeline.Pipeline.from_scene(
        default_scene(), dataclasses.replace(cfg, refine=dataclasses.replace(
            cfg.refine, after_updates=False)), seed=0)
    first = at_prior.initial_state(view, log_odds, key=k_prior)
    np.testing.assert_array_equal(np.asarray(first.belief.poses), np.asarray(state.belief.poses))
    kept = at_prior.update(first, plan, outcome, key=jax.random.key(3))
    bare = at_prior.bayes_update(first, plan, outcome)
    assert kept.moved is None
    np.testing.assert_array_equal(np.asarray(kept.belief.poses), np.asarray(first.belief.poses))
    np.testing.assert_array_equal(np.asarray(kept.belief.log_w), np.asarray(bare.belief.log_w))


def test_spread_stop_ends_the_loop_when_the_pose_is_known(config):
    loose = dataclasses.replace(config, spread_stop=belief.SpreadCriterion(position=10.0,
                                                                           rotation_deg=360.0))
    result = episode.run_episode(default_scene(), loose, seed=0, progress=False)
    assert result.steps == [] and result.termination.startswith("pose spread below")
    snap = result.snapshots[0]
    assert snap.position_spread >= 0 and snap.rotation_spread_deg >= 0


def test_relocalise_transport_moves_the_belief_and_keeps_its_weights(config):
    """A registered motion of the object: ``transport`` moves every hypothesis by it and keeps
    the weights of those the new view does not contradict; ``reset`` is the prior again."""
    from nbpe import motion, se3

    cfg = dataclasses.replace(config, look_again=motion.MotionConfig(relocalise="transport"))
    pipe = pipeline.Pipeline.from_scene(default_scene(), cfg, seed=0)
    k_view, k_prior, _, _ = episode.episode_keys(0)
    data = pipe.world.new_data()
    view = pipe.capture(data, key=k_view)
    state = pipe.observe(view, key=k_prior)
    jnt = pipe.world.model.body("object").jntadr[0]
    adr = int(pipe.world.model.jnt_qposadr[jnt])
    shift = np.array([0.01, -0.005, 0.0])
    data.qpos[adr:adr + 3] += shift
    import mujoco
    mujoco.mj_forward(pipe.world.model, data)
    new_view = pipe.capture(data, key=jax.random.fold_in(k_view, 1))
    est = pipe.look_again(view, new_view, state, key=jax.random.fold_in(k_view, 2))
    assert bool(est.moved) and bool(est.registered)
    moved = pipe.relocalise(state, new_view, est, key=jax.random.fold_in(k_prior, 1))
    best_before = np.asarray(belief.best_pose(state.belief))
    best_after = np.asarray(belief.best_pose(moved.belief))
    np.testing.assert_allclose(best_after[:3] - best_before[:3], shift, atol=0.003)
    expect = np.asarray(se3.pose_compose(est.transform, state.belief.poses[0]))
    np.testing.assert_allclose(np.asarray(moved.belief.poses[0]), expect, atol=1e-5)
    reset = pipeline.Pipeline.from_scene(default_scene(), config, seed=0).relocalise(
        state, new_view, est, key=jax.random.fold_in(k_prior, 1))
    again = pipe.observe(new_view, key=jax.random.fold_in(k_prior, 1))
    np.testing.assert_array_equal(np.asarray(reset.belief.log_w), np.asarray(again.belief.log_w))
    # The default mixture: the heaviest half moved by the motion, the rest a fresh prior.
    mix_cfg = dataclasses.replace(config, look_again=motion.MotionConfig())
    assert mix_cfg.look_again.relocalise == "mixture"
    mixed = pipeline.Pipeline.from_scene(default_scene(), mix_cfg, seed=0).relocalise(
        state, new_view, est, key=jax.random.fold_in(k_prior, 1))
    heaviest = int(np.argmax(np.asarray(state.belief.log_w)))
    got = np.asarray(mixed.belief.poses[0])
    want = np.asarray(se3.pose_compose(est.transform, state.belief.poses[heaviest]))
    np.testing.assert_allclose(got[:3], want[:3], atol=1e-5)
    assert abs(float(np.dot(got[3:], want[3:]))) == pytest.approx(1.0, abs=1e-5)  # q ~ -q
    assert np.isfinite(np.asarray(mixed.belief.log_w)).any()
    assert not np.any(np.isnan(np.asarray(mixed.belief.poses)))
