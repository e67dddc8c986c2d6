"""The physics check: the likelihood of the observed stop, the choice of hypotheses, and the
replay against the executor itself (the C engine at the true pose reproduces the stop)."""

import dataclasses

import jax
import numpy as np
import pytest
from _tiny import GROUP, TINY_SIZES

from nbpe import belief, episode, pipeline, validation
from nbpe.physics_check import (
    PhysicsCheck,
    PhysicsPlanning,
    PushCheck,
    _choose,
    _neighbour_poses,
    check_outcome,
    check_outcome_table,
    expected_check_gain,
    physics_gains,
    predicted_push,
    push_refused,
    replay_config,
    signature_log_likelihood,
    stop_log_likelihood,
)
from nbpe.scene import default_scene
from nbpe.turn_search import TurnSearch

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)

TINY = dict(**TINY_SIZES, max_actions=1, entropy_threshold=0.0, spread_stop=None, look_again=None,
            turn_search=TurnSearch(range_deg=4.0, step_deg=2.0))  # a small search


@pytest.mark.parametrize("sigma", [0.0, 1.5])
def test_stop_log_likelihood_brute_force(sigma):
    t_n, window, eps = 8, 1, 0.1
    for s in range(t_n + 1):
        phys = np.arange(t_n + 1)
        got = stop_log_likelihood(s, phys, t_n, eps=eps, sigma=sigma, window=window)
        for p, ll in zip(phys, got, strict=True):
            if s == p == t_n:
                want = 1.0
            elif s < t_n and p < t_n:
                close = np.exp(-0.5 * ((s - p) / sigma) ** 2) if sigma else abs(s - p) <= window
                want = eps + (1 - eps) * close
            else:
                want = eps
            assert ll == pytest.approx(np.log(want))
        assert np.all(got <= 0.0)


def test_signature_log_likelihood_is_the_floored_gaussian_of_the_angle():
    """Against angles computed by hand: the direction counts, not the size; nothing read (a
    zero or non-finite signature) and sigma 0 give no evidence."""
    rng = np.random.default_rng(0)
    z = rng.normal(size=9)
    eps, sigma = 0.2, 5.0
    ortho = rng.normal(size=9)
    ortho -= (ortho @ z) / (z @ z) * z
    turned = np.cos(np.radians(3.0)) * z / np.linalg.norm(z) + \
        np.sin(np.radians(3.0)) * ortho / np.linalg.norm(ortho)
    rep = np.stack([4.0 * z, -z, ortho, turned, np.zeros(9), np.full(9, np.nan)])
    got = signature_log_likelihood(z, rep, sigma_deg=sigma, eps=eps)
    theta = np.array([0.0, 180.0, 90.0, 3.0])
    want = np.log(eps + (1 - eps) * np.exp(-0.5 * (theta / sigma) ** 2))
    np.testing.assert_allclose(got[:4], want, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(got[4:], [0.0, 0.0])
    assert np.all(got <= 0.0)
    np.testing.assert_array_equal(signature_log_likelihood(z, rep, sigma_deg=0.0, eps=eps), 0.0)
    np.testing.assert_array_equal(
        signature_log_likelihood(np.zeros(9), rep, sigma_deg=sigma, eps=eps), 0.0)
    with pytest.raises(ValueError, match="signatures"):
        signature_log_likelihood(z, rep[:, :8], sigma_deg=sigma, eps=eps)


def test_choose_takes_the_heaviest_until_the_mass():
    w = np.array([0.05, 0.5, 0.3, 0.15, 0.0])
    np.testing.assert_array_equal(_choose(w, 10, 0.79), [1, 2])
    np.testing.assert_array_equal(_choose(w, 10, 0.81), [1, 2, 3])
    np.testing.assert_array_equal(_choose(w, 2, 1.0), [1, 2])
    assert 4 not in _choose(w, 10, 1.0)  # zero weight is never replayed


@pytest.mark.parametrize("bad", [dict(top_k=0), dict(mass=0.0), dict(window=-1), dict(sigma=-1.0),
                                 dict(eps=0.0), dict(eps=0.5), dict(neighbour_position=-0.001),
                                 dict(neighbour_position=0.1),
                                 dict(neighbour_rotation_deg=-1.0),
                                 dict(neighbour_rotation_deg=120.0),
                                 dict(signature_sigma_deg=-1.0),
                                 dict(signature_sigma_deg=float("nan")),
                                 dict(signature_eps=0.0), dict(signature_eps=1.0),
                                 dict(signature_turn_deg=-1.0), dict(signature_turn_deg=45.0)])
def test_config_refuses_bad_values(bad):
    with pytest.raises(ValueError):
        PhysicsCheck(**bad)


@pytest.fixture(scope="module")
def tiny_step():
    """One planned and executed action of a tiny episode, with the true pose as hypothesis 0."""
    config = episode.auto_config(backend="cpu", **TINY)
    pipe = pipeline.Pipeline.from_scene(default_scene(), config, seed=0)
    k_view, k_prior, k_plan, k_choose = episode.episode_keys(0)
    data = pipe.world.new_data()
    state = pipe.observe(pipe.capture(data, key=k_view), key=k_prior)
    true = np.asarray(default_scene().object_pose, np.float32)
    poses = np.asarray(state.belief.poses).copy()
    poses[0] = true
    b = belief.make_belief(poses, np.asarray(state.belief.log_w), pipe.world.collisions[0],
                           pipe.world.spec)
    state = dataclasses.replace(state, belief=b)
    plan = pipe.plan(state, key=jax.random.fold_in(k_plan, 0),
                     choice_key=jax.random.fold_in(k_choose, 0))
    ex = pipe.execute(plan, data)
    return pipe, state, plan, ex


def test_replay_at_the_true_pose_reproduces_the_stop(tiny_step):
    pipe, state, plan, ex = tiny_step
    w = pipe.world
    log_w = np.full(np.shape(state.belief.log_w), -np.inf, np.float32)
    log_w[0] = 0.0  # only the true pose has weight: it alone is replayed
    b = dataclasses.replace(state.belief, log_w=log_w)
    _, res = check_outcome(b, w.model, w.geom, w.params, plan.action, int(ex.stop_time),
                           exec_config=pipe.config.execute)
    np.testing.assert_array_equal(res.checked, [0])
    assert int(res.physics_stop[0]) == int(ex.stop_time)
    assert bool(res.agree[0])


def test_a_stops_only_replay_reads_the_full_replays_stop_and_signature(tiny_step):
    """``replay_config(stops_only=True)`` simulates nothing after the stop: the same stop,
    stop progress and signature as the full replay, in fewer physics steps."""
    pipe, state, plan, _ = tiny_step
    w = pipe.world
    poses = np.asarray(state.belief.poses, np.float64)[:6]
    valid = np.flatnonzero(np.asarray(plan.scores.valid))[:3]
    pairs = np.repeat(valid, len(poses))
    out = {}
    for only in (False, True):
        roll = validation.make_c_rollout(w.model, w.geom, w.params,
                                         replay_config(pipe.config.execute, stops_only=only))
        out[only] = (roll(plan.candidates, pairs, np.tile(poses, (valid.size, 1))),
                     roll.stats["physics_steps"])
    (full, n_full), (short, n_short) = out[False], out[True]
    t_n = int(np.shape(plan.action.q_arm)[0])
    assert np.any(full.stop_time < t_n), "some pair must stop"
    np.testing.assert_array_equal(short.stop_time, full.stop_time)
    np.testing.assert_array_equal(short.stop_progress, full.stop_progress)
    np.testing.assert_array_equal(short.signature, full.signature)
    assert n_short < n_full


def test_sub_waypoint_check_compares_the_physics_steps(tiny_step):
    """With ``sub_waypoint`` the replay at the true pose reproduces the observed stop to the
    physics step, and each checked hypothesis gets the likelihood of its replayed
    ``stop_progress`` against the observed one (not of the waypoints)."""
    pipe, state, plan, ex = tiny_step
    w = pipe.world
    cfg = PhysicsCheck(top_k=4, mass=1.0, sub_waypoint=True, sigma=0.5)
    log_w = np.asarray(state.belief.log_w).copy()
    log_w[0] = np.max(log_w) + 1.0  # the true pose is among the replayed
    b = dataclasses.replace(state.belief, log_w=log_w)
    _, res = check_outcome(b, w.model, w.geom, w.params, plan.action, int(ex.stop_time),
                           config=cfg, exec_config=pipe.config.execute,
                           observed_progress=ex.stop_progress)
    assert res.checked[0] == 0
    replay = validation.make_c_rollout(w.model, w.geom, w.params, pipe.config.execute)
    one = jax.tree.map(lambda x: np.asarray(x)[None], plan.action)
    got = replay(one, np.zeros(res.checked.size, np.int64),
                 np.asarray(b.poses, np.float64)[res.checked])
    assert float(got.stop_progress[0]) == pytest.approx(ex.stop_progress, abs=1e-6)
    t_n = int(np.shape(plan.action.q_arm)[0])
    want = stop_log_likelihood(ex.stop_progress, np.asarray(got.stop_progress, np.float64),
                               t_n, eps=cfg.eps, sigma=cfg.sigma)
    np.testing.assert_allclose(res.log_lik[res.checked], want, rtol=1e-6)
    with pytest.raises(ValueError, match="observed_progress"):
        check_outcome(b, w.model, w.geom, w.params, plan.action, int(ex.stop_time),
                      config=cfg, observed_progress=ex.stop_time + 0.5)


def _stopping_candidate(pipe, state, plan):
    """``(rollout, action, stop, signature)``: the first of the tiny step's valid candidates
    that stops at the true pose (hypothesis 0), its stop there and the signature read."""
    w = pipe.world
    t_n = int(np.shape(plan.action.q_arm)[0])
    replay = validation.make_c_rollout(w.model, w.geom, w.params, pipe.config.execute)
    true = np.asarray(state.belief.poses, np.float64)[0]
    valid = np.flatnonzero(np.asarray(plan.scores.valid))[:16]
    at_true = replay(plan.candidates, valid, np.tile(true, (valid.size, 1)))
    stops = np.flatnonzero(np.asarray(at_true.stop_time) < t_n)
    assert stops.size, "one of the tiny step's candidates must stop at the true pose"
    k = int(stops[0])
    return (replay, jax.tree.map(lambda x: x[valid[k]], plan.candidates),
            int(at_true.stop_time[k]), np.asarray(at_true.signature[k], np.float64))


def test_signature_check_adds_the_replays_angle_to_the_stop(tiny_step):
    """With ``signature_sigma_deg`` each checked hypothesis that stopped gets the stop's
    likelihood plus its replay's signature term against the observed signature; a replay
    that completed gets the stop's alone; without an observed signature, the stop's alone;
    the unchecked ones the signature term's weighted mean over the checked."""
    pipe, state, plan, _ = tiny_step
    w = pipe.world
    t_n = int(np.shape(plan.action.q_arm)[0])
    replay, action, stop, observed = _stopping_candidate(pipe, state, plan)
    assert observed.shape == (6 + w.geom.n_hand,) and np.linalg.norm(observed) > 0
    cfg = PhysicsCheck(top_k=6, mass=1.0, signature_sigma_deg=5.0, signature_eps=0.3,
                       signature_turn_deg=0.0)  # each replay's own term
    plain = dataclasses.replace(cfg, signature_sigma_deg=0.0)
    args = (state.belief, w.model, w.geom, w.params, action, stop)
    _, res = check_outcome(*args, config=cfg, exec_config=pipe.config.execute,
                           observed_signature=observed)
    _, base = check_outcome(*args, config=plain, exec_config=pipe.config.execute,
                            observed_signature=observed)
    _, none = check_outcome(*args, config=cfg, exec_config=pipe.config.execute)
    np.testing.assert_array_equal(res.checked, base.checked)
    np.testing.assert_allclose(none.log_lik, base.log_lik)
    one = jax.tree.map(lambda x: np.asarray(x)[None], action)
    got = replay(one, np.zeros(res.checked.size, np.int64),
                 np.asarray(state.belief.poses, np.float64)[res.checked])
    sig = signature_log_likelihood(observed, got.signature, sigma_deg=5.0, eps=0.3)
    sig = np.where(np.asarray(got.stop_time) < t_n, sig, 0.0)
    np.testing.assert_allclose(res.log_lik[res.checked], base.log_lik[res.checked] + sig,
                               rtol=1e-5, atol=1e-6)
    assert np.any(sig < 0) or np.all(got.stop_time == t_n), "nothing was compared"
    # The hypotheses not replayed get the signature term's mean under the replayed weights.
    w = np.exp(np.asarray(belief.log_normalize(state.belief.log_w), np.float64))[res.checked]
    rest = np.setdiff1d(np.arange(res.log_lik.size), res.checked)
    assert rest.size
    np.testing.assert_allclose(res.log_lik[rest], np.log(np.sum(w / w.sum() * np.exp(sig))),
                               rtol=1e-6)


def test_signature_turned_copies_average_the_agreement(tiny_step):
    """With ``signature_turn_deg`` a checked hypothesis' signature term is the mean of the
    agreements of its own replay and of its two copies turned about the vertical, over
    those that stopped (brute force over the replays)."""
    pipe, state, plan, _ = tiny_step
    w = pipe.world
    t_n = int(np.shape(plan.action.q_arm)[0])
    replay, action, stop, observed = _stopping_candidate(pipe, state, plan)
    cfg = PhysicsCheck(top_k=4, mass=1.0, signature_sigma_deg=5.0, signature_eps=0.3,
                       signature_turn_deg=3.0)
    _, res = check_outcome(state.belief, w.model, w.geom, w.params, action, stop, config=cfg,
                           exec_config=pipe.config.execute, observed_signature=observed)
    _, base = check_outcome(state.belief, w.model, w.geom, w.params, action, stop,
                            config=dataclasses.replace(cfg, signature_sigma_deg=0.0),
                            exec_config=pipe.config.execute)
    assert res.neighbour_replays == 2 * int(np.sum(res.physics_stop < t_n))
    poses = np.asarray(state.belief.poses, np.float64)[res.checked]
    near = _neighbour_poses(poses, -np.asarray(w.model.opt.gravity), position=0.0,
                            rotation_deg=3.0)
    one = jax.tree.map(lambda x: np.asarray(x)[None], action)
    for i, idx in enumerate(res.checked):
        copies = np.concatenate([poses[i:i + 1], near[i]])
        got = replay(one, np.zeros(3, np.int64), copies)
        ll = signature_log_likelihood(observed, got.signature, sigma_deg=5.0, eps=0.3)
        read = np.asarray(got.stop_time) < t_n
        want = np.log(np.mean(np.exp(ll[read]))) if read[0] else 0.0
        assert res.log_lik[idx] == pytest.approx(base.log_lik[idx] + want, abs=1e-5)


def test_fractional_stops_likelihood_is_the_gaussian_of_their_distance():
    t_n, eps, sigma = 8, 0.05, 0.5
    got = stop_log_likelihood(3.25, np.asarray([3.25, 3.75, 2.5, 8.0]), t_n, eps=eps,
                              sigma=sigma)
    close = np.exp(-0.5 * (np.asarray([0.0, 0.5, 0.75]) / sigma) ** 2)
    np.testing.assert_allclose(got, np.log(np.r_[eps + (1 - eps) * close, eps]))


def test_check_outcome_normalises_and_spares_unchecked(tiny_step):
    pipe, state, plan, ex = tiny_step
    w = pipe.world
    cfg = PhysicsCheck(top_k=4, mass=1.0, unchecked="agree")
    new, res = check_outcome(state.belief, w.model, w.geom, w.params, plan.action,
                             int(ex.stop_time), config=cfg, exec_config=pipe.config.execute)
    lw = np.asarray(new.log_w, np.float64)
    assert np.isfinite(lw).any() and not np.isnan(lw).any()
    assert np.exp(lw).sum() == pytest.approx(1.0, abs=1e-5)
    assert res.checked.size <= 4
    unchecked = np.setdiff1d(np.arange(lw.size), res.checked)
    np.testing.assert_allclose(res.log_lik[unchecked], 0.0)
    np.testing.assert_array_equal(np.asarray(new.poses), np.asarray(state.belief.poses))
    assert 0.0 <= res.agreeing_mass <= res.checked_mass <= 1.0 + 1e-9


@pytest.mark.parametrize("position, rotation_deg, j", [(0.002, 3.0, 6), (0.0, 4.0, 2),
                                                     (0.003, 0.0, 4)])
def test_neighbours_turn_about_the_vertical_and_shift_across_it(position, rotation_deg, j):
    """Against scipy: each neighbour is its pose turned by +-rotation about the vertical
    through its origin, or shifted by +-position at right angles to the vertical."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    quats = Rotation.random(3, random_state=1).as_quat()  # x, y, z, w
    poses = np.concatenate([rng.normal(size=(3, 3)), quats[:, [3, 0, 1, 2]]], axis=1)
    up = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    got = _neighbour_poses(poses, up, position=position, rotation_deg=rotation_deg)
    assert got.shape == (3, j, 7)
    turns, shifts = [], []
    for k in range(3):
        r0 = Rotation.from_quat(quats[k])
        for n in got[k]:
            rel = Rotation.from_quat(n[[4, 5, 6, 3]]) * r0.inv()  # world-frame turn
            d = n[:3] - poses[k, :3]
            if rel.magnitude() > 1e-9:
                turns.append(rel.as_rotvec() @ up)
                np.testing.assert_allclose(np.cross(rel.as_rotvec(), up), 0.0, atol=1e-9)
                np.testing.assert_allclose(d, 0.0, atol=1e-12)
            else:
                shifts.append(d)
                assert abs(d @ up) < 1e-12
                assert np.linalg.norm(d) == pytest.approx(position)
    want = [-np.radians(rotation_deg)] * 3 + [np.radians(rotation_deg)] * 3
    np.testing.assert_allclose(sorted(turns), want if rotation_deg > 0 else [], atol=1e-9)
    assert len(shifts) == 3 * (4 if position > 0 else 0)
    if shifts:  # +-a, +-b with a at right angles to b
        a, b = shifts[0], shifts[2]
        assert abs(a @ b) < 1e-12 and np.allclose(shifts[1], -a) and np.allclose(shifts[3], -b)
    assert PhysicsCheck(neighbour_position=position, neighbour_rotation_deg=rotation_deg
                        ).neighbours == j
    # Without gravity the vertical is the world's z.
    np.testing.assert_allclose(
        _neighbour_poses(poses, np.zeros(3), position=position, rotation_deg=rotation_deg),
        _neighbour_poses(poses, [0.0, 0.0, 2.0], position=position, rotation_deg=rotation_deg))


def test_knife_edge_hypotheses_get_their_neighbourhoods_mean_likelihood(tiny_step):
    """Where a replay disagrees with the observed stop in kind, the hypothesis' likelihood is
    the mean of its own and its neighbours' replayed likelihoods (replayed here one by one);
    every other hypothesis gets what it gets without neighbours."""
    pipe, state, plan, ex = tiny_step
    w = pipe.world
    t_n = int(np.shape(plan.action.q_arm)[0])
    observed = t_n if int(ex.stop_time) < t_n else t_n // 2  # the other kind than the robot's
    plain = PhysicsCheck(top_k=4, mass=1.0)
    cfg = dataclasses.replace(plain, neighbour_position=0.004, neighbour_rotation_deg=6.0)
    log_w = np.asarray(state.belief.log_w).copy()
    log_w[0] = np.max(log_w) + 1.0  # the true pose is among the replayed
    b = dataclasses.replace(state.belief, log_w=log_w)
    args = (b, w.model, w.geom, w.params, plan.action, observed)
    _, base = check_outcome(*args, config=plain, exec_config=pipe.config.execute)
    new, res = check_outcome(*args, config=cfg, exec_config=pipe.config.execute)
    np.testing.assert_array_equal(res.checked, base.checked)
    edge = (base.physics_stop == t_n) != (observed == t_n)
    assert edge.any()  # the replay at the true pose (hypothesis 0) disagrees at least
    assert res.neighbour_replays == 6 * int(edge.sum()) and base.neighbour_replays == 0
    keep = res.checked[~edge]
    np.testing.assert_allclose(res.log_lik[keep], base.log_lik[keep])
    replay = validation.make_c_rollout(w.model, w.geom, w.params,
                                       dataclasses.replace(pipe.config.execute,
                                                           ft_noise_force=0.0,
                                                           ft_noise_torque=0.0, joint_noise=0.0))
    one = jax.tree.map(lambda x: np.asarray(x)[None], plan.action)
    for i in res.checked[edge]:
        near = _neighbour_poses(np.asarray(b.poses, np.float64)[i][None],
                                -w.model.opt.gravity, position=0.004, rotation_deg=6.0)[0]
        stops = np.asarray(replay(one, np.zeros(len(near), np.int64), near).stop_time)
        lik = np.exp(stop_log_likelihood(observed, stops, t_n, eps=cfg.eps, sigma=cfg.sigma))
        want = np.log((np.exp(base.log_lik[i]) + lik.sum()) / (len(near) + 1))
        assert res.log_lik[i] == pytest.approx(want, rel=1e-9)
        assert res.log_lik[i] >= base.log_lik[i] - 1e-12  # the floor is the least it can be
    assert np.exp(np.asarray(new.log_w, np.float64)).sum() == pytest.approx(1.0, abs=1e-5)


def test_episode_with_physics_check_runs_and_is_deterministic():
    config = episode.auto_config(backend="cpu", **TINY,
                                 physics_check=PhysicsCheck(top_k=4, unchecked="kinematic"))
    a = episode.run_episode(default_scene(), config, seed=3, progress=False)
    b = episode.run_episode(default_scene(), config, seed=3, progress=False)
    np.testing.assert_array_equal(a.snapshots[-1].log_w, b.snapshots[-1].log_w)
    assert np.isfinite(a.snapshots[-1].entropy)
    # The check's own stop distribution (replayed and kinematic stops) is in every step.
    for step in a.steps:
        dist = np.asarray(step.checked_stop_distribution)
        assert dist.shape == (config.n_waypoints + 1,)
        assert dist.sum() == pytest.approx(1.0) and np.all(dist >= 0)


# --- the physics re-ranking of the planner's candidates ---------------------------------------


def _with(pipe, **changes):
    """A pipeline on ``pipe``'s world with its episode configuration changed."""
    config = dataclasses.replace(pipe.config, **changes)
    return pipeline.Pipeline(dataclasses.replace(pipe.world, config=config))


def _first_plan(pipe, state):
    """The plan of the tiny episode's first step."""
    k_plan, k_choose = episode.episode_keys(0)[2:]
    return pipe.plan(state, key=jax.random.fold_in(k_plan, 0),
                     choice_key=jax.random.fold_in(k_choose, 0))


@pytest.mark.parametrize("sigma", [0.0, 1.5])
def test_check_outcome_table_is_the_normalised_likelihood(sigma):
    t_n, cfg = 8, PhysicsCheck(sigma=sigma, eps=0.1)
    table = check_outcome_table(t_n, cfg)
    np.testing.assert_allclose(table.sum(axis=0), 1.0, atol=1e-12)
    for p in range(t_n + 1):
        lik = np.array([np.exp(stop_log_likelihood(s, [p], t_n, eps=cfg.eps, sigma=sigma,
                                                   window=cfg.window)[0])
                        for s in range(t_n + 1)])
        np.testing.assert_allclose(table[:, p], lik / lik.sum(), rtol=1e-12)


def test_expected_check_gain_is_the_brute_force_mutual_information():
    rng = np.random.default_rng(0)
    t_n = 6
    table = check_outcome_table(t_n, PhysicsCheck(sigma=1.0, eps=0.05))
    stops = rng.integers(0, t_n + 1, size=(5, 4))
    stops[0] = 3  # every hypothesis stops alike: nothing to learn
    w = rng.random(4)
    got = expected_check_gain(stops, w, table)
    wn = w / w.sum()
    for n in range(stops.shape[0]):
        want = 0.0  # sum over outcomes s and hypotheses k of w_k q(s|k) log(q(s|k) / q(s))
        for s in range(t_n + 1):
            q_s = sum(wn[k] * table[s, stops[n, k]] for k in range(4))
            for k in range(4):
                q = table[s, stops[n, k]]
                want += wn[k] * q * np.log(q / q_s)
        assert got[n] == pytest.approx(want, abs=1e-10)
    assert got[0] == pytest.approx(0.0, abs=1e-12) and np.all(got >= 0.0)
    # Two equally weighted hypotheses whose stops are far apart, with a rare disagreement
    # (eps): close to log 2; the check's eps (a likelihood floor at every outcome) lowers it.
    sharp = check_outcome_table(t_n, PhysicsCheck(sigma=1.0, eps=1e-3))
    far = expected_check_gain(np.array([[0, t_n]]), np.ones(2), sharp)[0]
    assert 0.9 * np.log(2) < far <= np.log(2) + 1e-12
    assert expected_check_gain(np.array([[0, t_n]]), np.ones(2), table)[0] < far


def _signature_gain_brute_force(stops, w, table, sig, read, sigma_deg, eps):
    """The expected information of the stop and the signature by loops over outcomes,
    hypotheses and copies (expected_check_gain's docstring)."""
    t_n = table.shape[0] - 1
    wn = w / w.sum()
    n, k, c, _ = sig.shape
    out = np.zeros(n)

    def factor(a, z, j):  # hypothesis j's signature factor for a reading z
        if stops[a, j] == t_n:
            return 1.0
        vals = []
        for cc in range(c):
            if read[a, j, cc]:
                r = sig[a, j, cc]
                cos = z @ r / (np.linalg.norm(z) * np.linalg.norm(r))
                th = np.degrees(np.arccos(np.clip(cos, -1, 1)))
                vals.append(eps + (1 - eps) * np.exp(-0.5 * (th / sigma_deg) ** 2))
        return float(np.mean(vals))

    for a in range(n):
        for kk in range(k):
            copies = [cc for cc in range(c) if stops[a, kk] < t_n and read[a, kk, cc]]
            for cc in copies or [None]:
                share = 1.0 / max(len(copies), 1)
                for s in range(t_n + 1):
                    use = cc is not None and s < t_n
                    lik = [table[s, stops[a, j]] * (factor(a, sig[a, kk, cc], j) if use else 1.0)
                           for j in range(k)]
                    den = sum(wn[j] * lik[j] for j in range(k))
                    if lik[kk] > 0:
                        out[a] += wn[kk] * share * table[s, stops[a, kk]] * np.log(lik[kk] / den)
    return out


@pytest.mark.parametrize("copies", [1, 3])
def test_expected_check_gain_with_signatures_is_the_brute_force_sum(copies):
    rng = np.random.default_rng(1)
    t_n, n, k, d = 5, 4, 4, 3
    table = check_outcome_table(t_n, PhysicsCheck(sigma=1.0, eps=0.05))
    stops = rng.integers(0, t_n + 1, size=(n, k))
    stops[0] = 2  # the same stop everywhere: only the signature tells them apart
    stops[1, :2] = t_n  # some ran through
    sig = rng.normal(size=(n, k, copies, d))
    read = rng.random((n, k, copies)) < 0.7
    read[:, :, 0] = True
    w = rng.random(k) + 0.1
    got = expected_check_gain(stops, w, table, signature=sig, read=read, sigma_deg=20.0,
                              eps=0.3)
    want = _signature_gain_brute_force(stops, w, table, sig, read, 20.0, 0.3)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    assert got[0] > 0.05 and np.all(got >= 0.0)


def test_signatures_add_information_to_the_stop():
    rng = np.random.default_rng(2)
    t_n = 6
    table = check_outcome_table(t_n, PhysicsCheck())
    stops = rng.integers(0, t_n + 1, size=(6, 5))
    stops[0] = 3
    w = rng.random(5) + 0.1
    alone = expected_check_gain(stops, w, table)
    # One copy each: the signature never lowers the information (g <= 1 = g_k(z_k)).
    sig = rng.normal(size=(6, 5, 1, 4))
    both = expected_check_gain(stops, w, table, signature=sig, sigma_deg=5.0, eps=0.3)
    assert np.all(both >= alone - 1e-12) and both[0] > alone[0] + 0.1
    # Signatures alike everywhere, or the signature off: the stop's information exactly.
    same = np.broadcast_to(sig[:, :1], sig.shape)
    np.testing.assert_allclose(expected_check_gain(stops, w, table, signature=same,
                                                   sigma_deg=5.0, eps=0.3), alone, atol=1e-12)
    np.testing.assert_allclose(expected_check_gain(stops, w, table, signature=sig,
                                                   sigma_deg=0.0), alone, atol=1e-12)
    # Two equally weighted modes (the same stop) told apart by the direction alone, with a
    # floor near 0: log 2 wherever the robot stops and so reads a signature.
    two = np.array([[[[1.0, 0.0]]], [[[0.0, 1.0]]]]).transpose(1, 0, 2, 3)  # [1, 2, 1, 2]
    sharp = expected_check_gain(np.array([[2, 2]]), np.ones(2), table, signature=two,
                                sigma_deg=5.0, eps=1e-6)[0]
    assert sharp == pytest.approx((1.0 - table[t_n, 2]) * np.log(2), rel=1e-5)
    with pytest.raises(ValueError, match="signature must be"):
        expected_check_gain(stops, w, table, signature=sig[:, :2], sigma_deg=5.0)


def test_physics_planning_refuses_bad_values():
    for bad in (dict(candidates=0), dict(top_k=0), dict(candidates=1.5), dict(signature=1)):
        with pytest.raises(ValueError, match="PhysicsPlanning"):
            PhysicsPlanning(**bad)


def test_physics_gains_replay_each_candidate_like_the_check(tiny_step):
    pipe, state, plan, ex = tiny_step
    w = pipe.world
    n = 2
    acts = jax.tree.map(lambda x: np.asarray(x)[:n], plan.candidates)
    planning = PhysicsPlanning(candidates=n, top_k=3)
    gains, stops, checked = physics_gains(state.belief, w.model, w.geom, w.params, acts,
                                          planning=planning, exec_config=pipe.config.execute)
    assert gains.shape == (n,) and stops.shape == (n, checked.size) and checked.size <= 3
    assert np.all(gains >= 0.0) and np.all((stops >= 0) & (stops <= TINY["n_waypoints"]))
    # The replay of candidate j at a hypothesis is the check's replay of that action there.
    one = jax.tree.map(lambda x: x[1], acts)
    _, res = check_outcome(state.belief, w.model, w.geom, w.params, one, 0,
                           config=PhysicsCheck(top_k=3), exec_config=pipe.config.execute)
    np.testing.assert_array_equal(res.checked, checked)
    np.testing.assert_array_equal(res.physics_stop, stops[1])


def test_physics_gains_count_the_signatures_the_check_will_compare(tiny_step):
    """With ``PhysicsPlanning.signature`` the gain is the stop's and the signature's
    information over the replays' own signatures (no turn) or with their turned copies; it is
    never below the stop's alone with one copy each, and ``signature=False`` or the check's
    signature off gives the stop's."""
    pipe, state, plan, _ = tiny_step
    w = pipe.world
    t_n = int(np.shape(plan.action.q_arm)[0])
    replay, action, _, _ = _stopping_candidate(pipe, state, plan)
    acts = jax.tree.map(lambda a, b: np.stack([np.asarray(a), np.asarray(b)[0]]), action,
                        plan.candidates)
    cfg = PhysicsCheck(top_k=4, mass=1.0, signature_turn_deg=0.0)
    kw = dict(config=cfg, exec_config=pipe.config.execute)
    args = (state.belief, w.model, w.geom, w.params, acts)
    both, stops, checked = physics_gains(*args, planning=PhysicsPlanning(2, 4), **kw)
    alone, stops2, _ = physics_gains(*args, planning=PhysicsPlanning(2, 4, signature=False),
                                     **kw)
    np.testing.assert_array_equal(stops, stops2)
    assert np.any(stops < t_n) and np.all(both >= alone - 1e-12)
    off = dataclasses.replace(cfg, signature_sigma_deg=0.0)
    np.testing.assert_allclose(physics_gains(*args, planning=PhysicsPlanning(2, 4), config=off,
                                             exec_config=pipe.config.execute)[0], alone)
    # The same number from the replays done here.
    wts = np.exp(np.asarray(belief.log_normalize(state.belief.log_w), np.float64))[checked]
    poses = np.asarray(state.belief.poses, np.float64)[checked]
    got = replay(acts, np.repeat([0, 1], checked.size), np.tile(poses, (2, 1)))
    sig = np.asarray(got.signature, np.float64).reshape(2, checked.size, 1, -1)
    want = expected_check_gain(stops, wts, check_outcome_table(t_n, cfg), signature=sig,
                               read=(stops < t_n)[..., None], sigma_deg=cfg.signature_sigma_deg,
                               eps=cfg.signature_eps) * wts.sum()
    np.testing.assert_allclose(both, want, rtol=1e-6)
    turned = dataclasses.replace(cfg, signature_turn_deg=2.0)
    with_copies, stops3, _ = physics_gains(*args, planning=PhysicsPlanning(2, 4), config=turned,
                                           exec_config=pipe.config.execute)
    np.testing.assert_array_equal(stops3, stops)
    assert np.all(np.isfinite(with_copies)) and np.all(with_copies >= 0.0)


def test_plan_with_physics_planning_executes_the_most_informative_replayed(tiny_step):
    pipe, state, _, _ = tiny_step
    plan = _first_plan(_with(pipe, push_check=None,
                             physics_planning=PhysicsPlanning(candidates=3, top_k=3)), state)
    phys = plan.physics
    assert phys is not None and phys["candidates"].size <= 3
    score = np.where(np.asarray(plan.scores.valid), np.asarray(plan.scores.score), -np.inf)
    np.testing.assert_array_equal(phys["candidates"],
                                  np.argsort(-score, kind="stable")[:phys["candidates"].size])
    if phys["gain"].max() > 1e-6:
        assert plan.index == phys["candidates"][int(np.argmax(phys["gain"]))]
    else:
        assert plan.index == int(plan.scores.best)
    hit = np.flatnonzero(phys["candidates"] == plan.index)
    if hit.size:
        assert plan.physics_gain == pytest.approx(float(phys["gain"][hit[0]]))
    assert "physics_planning_s" in plan.timings


def test_without_gives_the_next_choice(tiny_step):
    """``Pipeline.without``: the refused candidate is invalid and the next best is chosen,
    by eq. 19's score, or by the physics re-ranking's gain among those it replayed."""
    pipe, state, plan, _ = tiny_step
    nxt = pipe.without(plan, plan.index)
    valid = np.asarray(plan.scores.valid)
    assert nxt.n_valid == int(valid.sum()) - 1
    assert not bool(np.asarray(nxt.scores.valid)[plan.index])
    score = np.where(valid, np.asarray(plan.scores.score), -np.inf)
    score[plan.index] = -np.inf
    assert nxt.index == int(np.argmax(score)) == int(nxt.scores.best)
    np.testing.assert_array_equal(np.asarray(nxt.action.wrist),
                                  np.asarray(plan.candidates.wrist)[nxt.index])
    rerank = _with(pipe, push_check=None,
                   physics_planning=PhysicsPlanning(candidates=3, top_k=3))
    p = _first_plan(rerank, state)
    q = rerank.without(p, p.index)
    assert p.index not in q.physics["candidates"]
    if q.physics["gain"].size and q.physics["gain"].max() > 1e-6:
        assert q.index == q.physics["candidates"][int(np.argmax(q.physics["gain"]))]


# --- the push check of a chosen action ---------------------------------------------------------


def test_push_check_refuses_bad_values():
    for bad in (dict(limit=0.0), dict(limit=float("nan")), dict(mass=1.0), dict(top_k=0),
                dict(tries=0)):
        with pytest.raises(ValueError, match="PushCheck"):
            PushCheck(**bad)


def test_predicted_push_is_the_replayed_displacement_share(tiny_step):
    pipe, state, plan, ex = tiny_step
    w = pipe.world
    cfg = PushCheck(top_k=3)
    share, disp, checked = predicted_push(state.belief, w.model, w.geom, w.params, plan.action,
                                          config=cfg, exec_config=pipe.config.execute)
    assert disp.shape == checked.shape and checked.size <= 3 and np.all(disp >= 0.0)
    wt = np.exp(np.asarray(state.belief.log_w, np.float64))[checked]
    assert share == pytest.approx(wt[disp > cfg.limit].sum() / wt.sum())
    # The loop's decision, with early exit, is the same as from every replay.
    for mass in (0.0, share, 0.99):
        c = dataclasses.replace(cfg, mass=mass)
        assert push_refused(state.belief, w.model, w.geom, w.params, plan.action, config=c,
                            exec_config=pipe.config.execute) == (share > mass)
    # At the true pose (hypothesis 0 alone), the replay moves the object as the run did.
    log_w = np.full(np.shape(state.belief.log_w), -np.inf, np.float32)
    log_w[0] = 0.0
    only = dataclasses.replace(state.belief, log_w=log_w)
    _, d0, c0 = predicted_push(only, w.model, w.geom, w.params, plan.action, config=cfg,
                               exec_config=pipe.config.execute)
    np.testing.assert_array_equal(c0, [0])
    assert d0[0] == pytest.approx(max(ex.displacement_pos, ex.displacement_pos_at_stop),
                                  abs=1e-4)


def test_plan_with_a_push_check_takes_the_next_choice_while_refused(tiny_step):
    pipe, state, _, _ = tiny_step
    free = _first_plan(_with(pipe, push_check=PushCheck(limit=10.0, top_k=2, tries=3)),
                       state)  # nothing moves 10 m
    strict_pipe = _with(pipe, push_check=PushCheck(limit=1e-12, mass=0.0, top_k=2, tries=3))
    strict = _first_plan(strict_pipe, state)  # any motion refuses
    assert free.push_refused == 0 and "push_check_s" in free.timings
    assert strict.push_refused == min(2, free.n_valid - 1)
    assert strict.index != free.index or strict.push_refused == 0
    assert not bool(np.asarray(strict.scores.valid)[free.index]) or strict.push_refused == 0
    # The choice after a refused one (a blocked start) goes through the check too, and the
    # refusals add up.
    if strict.n_valid > 1:
        after = strict_pipe.next_choice(state, strict)
        assert not bool(np.asarray(after.scores.valid)[strict.index])
        # each refusal invalidates one more candidate; the strict check refuses while a next
        # one is left, at most tries - 1 = 2 times
        extra = after.push_refused - strict.push_refused
        assert extra == (strict.n_valid - 1) - after.n_valid
        assert extra == min(2, strict.n_valid - 2)
