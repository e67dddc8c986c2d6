"""The physics check: the likelihood of the observed stop, the choice of hypotheses, and the
replay against the executor itself (the C engine at the true pose reproduces the stop)."""

import dataclasses

import jax
import numpy as np
import pytest

from nbpe import belief, episode, pipeline
from nbpe.physics_check import PhysicsCheck, _choose, check_outcome, stop_log_likelihood
from nbpe.scene import default_scene

TINY = dict(n_hypotheses=16, n_points=80, n_candidates=8, n_waypoints=8, prior_steps=30,
            max_actions=1, entropy_threshold=0.0, spread_stop=None, look_again=None)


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


def test_choose_takes_the_heaviest_until_the_mass():
    w = np.array([0.05, 0.5, 0.3, 0.15, 0.0])
    np.testing.assert_array_equal(_choose(w, 10, 0.79), [1, 2])
    np.testing.assert_array_equal(_choose(w, 10, 0.81), [1, 2, 3])
    np.testing.assert_array_equal(_choose(w, 2, 1.0), [1, 2])
    assert 4 not in _choose(w, 10, 1.0)  # zero weight is never replayed


@pytest.mark.parametrize("bad", [dict(top_k=0), dict(mass=0.0), dict(window=-1), dict(sigma=-1.0),
                                 dict(eps=0.0), dict(eps=0.5)])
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


def test_check_outcome_normalises_and_spares_unchecked(tiny_step):
    pipe, state, plan, ex = tiny_step
    w = pipe.world
    cfg = PhysicsCheck(top_k=4, mass=1.0)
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


def test_episode_with_physics_check_runs_and_is_deterministic():
    config = episode.auto_config(backend="cpu", **TINY, physics_check=PhysicsCheck(top_k=4))
    a = episode.run_episode(default_scene(), config, seed=3, progress=False)
    b = episode.run_episode(default_scene(), config, seed=3, progress=False)
    np.testing.assert_array_equal(a.snapshots[-1].log_w, b.snapshots[-1].log_w)
    assert np.isfinite(a.snapshots[-1].entropy)
