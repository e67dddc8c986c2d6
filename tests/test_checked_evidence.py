"""The physics check's replays as resample-move evidence: the history's slots, the nearest
replay's log-likelihood against a brute-force loop (scipy's rotation angle), and the pipeline's
move under it."""

import dataclasses

import jax
import numpy as np
import pytest
from _compiles import compile_messages
from _tiny import GROUP, TINY_SIZES
from scipy.spatial.transform import Rotation

from nbpe import checked_evidence, episode, pipeline, refine
from nbpe.checked_evidence import POSE_SCALE, CheckedHistory, check_log_likelihood
from nbpe.physics_check import PhysicsCheck
from nbpe.scene import default_scene

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)


def _poses(rng, n, spread=0.01):
    q = Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_quat()[:, [3, 0, 1, 2]]
    return np.concatenate([rng.normal(scale=spread, size=(n, 3)), q], axis=1).astype(np.float32)


def test_history_fills_in_order_pads_and_drops_the_oldest_when_full():
    rng = np.random.default_rng(0)
    h = CheckedHistory.empty(2, 3)
    assert h.count == 0 and h.poses.shape == (2, 3, 7)
    a, b, c = _poses(rng, 2), _poses(rng, 3), _poses(rng, 1)
    h = h.append(a, [-0.1, -3.0]).append(b, [0.0, -1.0, -2.0])
    assert h.count == 2
    np.testing.assert_array_equal(np.asarray(h.valid), [[True, True, False], [True] * 3])
    np.testing.assert_allclose(np.asarray(h.poses[0, :2]), a)
    h = h.append(c, [-0.5])  # full: the oldest goes
    np.testing.assert_allclose(np.asarray(h.poses[0]), b)
    np.testing.assert_array_equal(np.asarray(h.valid[1]), [True, False, False])
    np.testing.assert_allclose(np.asarray(h.log_lik[1, 0]), -0.5)
    with pytest.raises(ValueError, match="n <="):
        h.append(_poses(rng, 4), np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        h.append(a, [0.0, -np.inf])
    with pytest.raises(ValueError, match="capacity"):
        CheckedHistory.empty(0, 3)


@pytest.mark.parametrize("seed", [0, 1])
def test_nearest_replay_log_likelihood_matches_a_loop(seed):
    rng = np.random.default_rng(seed)
    h = CheckedHistory.empty(3, 4)
    h = h.append(_poses(rng, 4), rng.uniform(-3, 0, 4)).append(_poses(rng, 2),
                                                               rng.uniform(-3, 0, 2))
    x = _poses(rng, 5)
    got = np.asarray(check_log_likelihood(x, h))
    s_p, s_r = POSE_SCALE
    want = np.zeros(5)
    for i in range(5):
        for k in range(3):
            best, ll = np.inf, 0.0
            for c in range(4):
                if not bool(h.valid[k, c]):
                    continue
                p = np.asarray(h.poses[k, c], np.float64)
                ang = (Rotation.from_quat(p[[4, 5, 6, 3]]).inv()
                       * Rotation.from_quat(np.asarray(x[i], np.float64)[[4, 5, 6, 3]])
                       ).magnitude()
                d2 = np.sum((x[i, :3] - p[:3]) ** 2) / s_p ** 2 + ang ** 2 / s_r ** 2
                if d2 < best:
                    best, ll = d2, float(h.log_lik[k, c])
            want[i] += ll  # the empty third slot adds nothing
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert np.all(got <= 0)
    # A replayed pose gets its own log-likelihood from its slot.
    own = np.asarray(h.poses[1, :2])
    without = dataclasses.replace(h, valid=h.valid.at[1].set(False))
    np.testing.assert_allclose(np.asarray(check_log_likelihood(own, h))
                               - np.asarray(check_log_likelihood(own, without)),
                               np.asarray(h.log_lik[1, :2]), atol=1e-6)

def test_pipeline_moves_under_the_checks_and_does_not_recompile():
    tiny = dict(**TINY_SIZES, max_actions=2, entropy_threshold=0.0, spread_stop=None,
                look_again=None)
    cfg = episode.auto_config(backend="cpu", **tiny, physics_check=PhysicsCheck(top_k=4),
                              refine=refine.RefineConfig(n_moves=2, check_evidence=True))
    pipe = pipeline.Pipeline.from_scene(default_scene(), cfg, seed=0)
    k_view, k_prior, k_plan, _ = episode.episode_keys(0)
    data = pipe.world.new_data()
    view = pipe.capture(data, key=k_view)
    log_odds, _ = pipe.integrate(view)
    state = pipe.initial_state(view, log_odds, key=k_prior)
    assert state.checks is None
    plan = pipe.plan(state, key=k_plan)
    outcome = pipeline.Outcome.from_execution(pipe.execute(plan, data))
    bare = pipe.bayes_update(state, plan, outcome)
    c = bare.checked
    assert bare.checks.count == 1 and bare.executed is None  # no fast-model stop history
    n = c.checked.size
    np.testing.assert_allclose(np.asarray(bare.checks.poses[0, :n]),
                               np.asarray(state.belief.poses)[c.checked])
    np.testing.assert_allclose(np.asarray(bare.checks.log_lik[0, :n]), c.log_lik[c.checked],
                               rtol=1e-6)
    new = pipe.update(state, plan, outcome, key=jax.random.key(3))
    # The move's target: the view and grid's log pi plus the nearest replays', computed apart.
    w = pipe.world
    base = refine.evidence(new.view, new.log_odds, w.collisions[0], w.spec, cfg.sensor)
    b = new.belief
    want = np.asarray(refine.accumulated_log_likelihood(b.poses, base)
                      + checked_evidence.check_log_likelihood(b.poses, new.checks))
    live = np.isfinite(np.asarray(new.moved.log_target))
    np.testing.assert_allclose(np.asarray(new.moved.log_target)[live], want[live], rtol=1e-4,
                               atol=1e-3)
    plan2 = pipe.plan(new, key=jax.random.fold_in(k_plan, 1))
    outcome2 = pipeline.Outcome.from_execution(pipe.execute(plan2, data))
    with compile_messages() as compiled:
        again = pipe.update(new, plan2, outcome2, key=jax.random.key(4))
    assert again.checks.count == 2
    assert not compiled, compiled
