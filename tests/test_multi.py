"""Several objects (``nbpe.multi``): the joint gain against a brute-force enumeration of the
joint hypotheses, its refusals, and the multi-object episode (tiny sizes)."""

from __future__ import annotations

import dataclasses
import types
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

from nbpe import gain as gm
from nbpe import joint as jg
from nbpe import multi
from nbpe.belief import Belief
from nbpe.occupancy import GridSpec, SensorModel
from nbpe.types import Sweep

SPEC = GridSpec(lower=(0.0, 0.0, 0.0), cell=0.01, shape=(6, 5, 4))
# No table: the synthetic sweeps here start at the grid's floor.
CONFIG = gm.GainConfig(measurement="free_space", q_thres=0.12, sensor=SensorModel(beta=0.05),
                       max_radius=0.02, table_z=None)
A, P, T, S, L, NJ = 4, 10, 7, 4, 2, 3
Q_WEIGHTS = np.asarray([0.5, 1.25, 2.0], np.float32)


def _sweep_fn(a: dict) -> Sweep:
    return Sweep(**a)


def _belief(rng: np.random.Generator, h: int, prune: float = 0.2) -> Belief:
    g = SPEC.num_cells
    cells = np.stack([rng.choice(g, size=P, replace=False) for _ in range(h)]).astype(np.int32)
    normals = rng.normal(size=(h, P, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    log_w = rng.normal(size=h)
    log_w[1:][rng.random(h - 1) < prune] = -np.inf
    log_w -= np.logaddexp.reduce(log_w[np.isfinite(log_w)])
    return Belief(poses=jnp.zeros((h, 7)), log_w=jnp.asarray(log_w, jnp.float32),
                  cells=jnp.asarray(cells), normals=jnp.asarray(normals, jnp.float32))


def _actions(rng: np.random.Generator) -> dict:
    """Spheres crossing the grid from -x in T steps, so stops fall at many timesteps."""
    upper = np.asarray(SPEC.upper)
    start = rng.uniform([-0.03, 0.0, 0.0], [-0.01, upper[1], upper[2]], size=(A, 1, S, 3))
    steps = np.asarray([(upper[0] + 0.03) / T, 0, 0]) + rng.normal(scale=0.003,
                                                                    size=(A, T, S, 3))
    steps[:, 0] = 0.0
    rigid = rng.random((A, S)) < 0.5
    b = rng.normal(size=(A, NJ, NJ))
    return dict(
        centers=jnp.asarray(start + np.cumsum(steps, axis=1), jnp.float32),
        radii=jnp.asarray(rng.uniform(0.005, 0.012, size=(A, S)), jnp.float32),
        rigid=jnp.asarray(rigid),
        link=jnp.asarray(np.where(rigid, -1, rng.integers(0, L, size=(A, S))), jnp.int32),
        contact_jac=jnp.asarray(rng.normal(scale=0.05, size=(A, T, L, 3, NJ)), jnp.float32),
        compliance=jnp.asarray(2.0 * (b @ np.swapaxes(b, 1, 2) / NJ + 0.1 * np.eye(NJ)),
                               jnp.float32))


def _brute_force(log_w: list[np.ndarray], loglik: list[np.ndarray], stop: list[np.ndarray]
                 ) -> tuple[float, np.ndarray, np.ndarray]:
    """Expected joint gain, p_joint [T + 1] and KL_joint [T + 1] of one action for two objects
    by enumerating every pair (i_1, i_2): prior w_1 w_2, global stop min(s_1, s_2), joint
    likelihood exp(L_1 + L_2) of the free space swept before tau (float64 loops)."""
    (w1, w2), (l1, l2), (s1, s2) = log_w, loglik, stop
    t1 = l1.shape[1]
    p = np.zeros(t1)
    kl = np.zeros(t1)
    pairs = [(i, j) for i in range(len(w1)) for j in range(len(w2))
             if np.isfinite(w1[i]) and np.isfinite(w2[j])]
    for i, j in pairs:
        p[min(s1[i], s2[j])] += np.exp(w1[i] + w2[j])
    for tau in range(t1):
        prior = np.asarray([w1[i] + w2[j] for i, j in pairs])
        post = prior + np.asarray([l1[i, tau] + l2[j, tau] for i, j in pairs])
        post -= np.logaddexp.reduce(post)
        kl[tau] = float(np.sum(np.exp(post) * (post - prior)))
    return float(np.sum(p * kl)), p, kl


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_joint_gain_matches_brute_force_over_joint_hypotheses(seed):
    """Two beliefs (5 and 4 hypotheses, some pruned) scored on the same 4 actions by the real
    scorer; the joint gain from their GainResults equals the enumeration over all 20 pairs."""
    rng = np.random.default_rng(seed)
    beliefs = [_belief(rng, 5), _belief(rng, 4)]
    log_odds = jnp.asarray(rng.uniform(-2.0, 2.0, size=SPEC.num_cells), jnp.float32)
    acts = _actions(rng)
    scorer = gm.make_scorer(SPEC, CONFIG, sweep_fn=_sweep_fn, sweep_args=(), q_weights=Q_WEIGHTS)
    results = [scorer(b, log_odds, acts) for b in beliefs]
    joint = jg.joint_gain(results)
    stops_seen = set()
    for a in range(A):
        sweep = Sweep(**{k: v[a] for k, v in acts.items()})
        lw, ll, st = [], [], []
        for b in beliefs:
            log_post, stop = gm.outcome_posteriors(b, log_odds, sweep, SPEC, CONFIG,
                                                   q_weights=Q_WEIGHTS)
            w = np.asarray(b.log_w, np.float64)
            # log_post = log w + L(tau) - log Z(tau): L up to a per-outcome constant, which
            # the normalisation over pairs cancels.
            lw.append(w)
            ll.append(np.where(np.isfinite(w)[:, None], np.asarray(log_post, np.float64)
                               - np.where(np.isfinite(w), w, 0.0)[:, None], 0.0))
            st.append(np.asarray(stop))
            stops_seen |= set(np.asarray(stop)[np.isfinite(w)].tolist())
        g, p, kl = _brute_force(lw, ll, st)
        np.testing.assert_allclose(np.asarray(joint.p_outcome[a]), p, atol=1e-5)
        np.testing.assert_allclose(np.asarray(joint.kl[a]), kl, atol=1e-4)
        np.testing.assert_allclose(float(joint.gain[a]), g, atol=1e-4)
    assert len(stops_seen) >= 3  # the problem has several distinct stop times
    np.testing.assert_allclose(np.asarray(joint.p_outcome).sum(axis=1), 1.0, atol=1e-5)


def test_joint_gain_terms_match_brute_force_on_synthetic_outcomes():
    """The same enumeration with random likelihoods and stop times (no scorer): three objects
    (loops over triples) with KL_k and S_k computed from their definitions."""
    rng = np.random.default_rng(7)
    hs, t1 = (3, 4, 2), 6
    w = [np.log(rng.dirichlet(np.ones(h))) for h in hs]
    ll = [rng.normal(scale=2.0, size=(h, t1)) for h in hs]
    st = [rng.integers(0, t1, size=h) for h in hs]
    kl_k, surv_k = [], []
    for wk, lk, sk in zip(w, ll, st, strict=True):
        post = wk[:, None] + lk
        post -= np.logaddexp.reduce(post, axis=0)
        kl_k.append(np.sum(np.exp(post) * (post - wk[:, None]), axis=0))
        surv_k.append(np.asarray([np.exp(wk)[sk > tau].sum() for tau in range(t1)]))
    joint = jg.joint_gain_terms(np.asarray(kl_k)[:, None], np.asarray(surv_k)[:, None])
    p = np.zeros(t1)
    kl = np.zeros(t1)
    triples = [(i, j, k) for i in range(hs[0]) for j in range(hs[1]) for k in range(hs[2])]
    prior = np.asarray([w[0][i] + w[1][j] + w[2][k] for i, j, k in triples])
    for (i, j, k), lp in zip(triples, prior, strict=True):
        p[min(st[0][i], st[1][j], st[2][k])] += np.exp(lp)
    for tau in range(t1):
        post = prior + np.asarray([ll[0][i, tau] + ll[1][j, tau] + ll[2][k, tau]
                                   for i, j, k in triples])
        post -= np.logaddexp.reduce(post)
        kl[tau] = np.sum(np.exp(post) * (post - prior))
    np.testing.assert_allclose(np.asarray(joint.p_outcome[0]), p, atol=1e-6)
    np.testing.assert_allclose(np.asarray(joint.kl[0]), kl, atol=1e-4)
    np.testing.assert_allclose(float(joint.gain[0]), float(np.sum(p * kl)), atol=1e-4)


def test_one_object_joint_gain_is_the_scorer_gain():
    rng = np.random.default_rng(4)
    b = _belief(rng, 6)
    log_odds = jnp.asarray(rng.uniform(-2.0, 2.0, size=SPEC.num_cells), jnp.float32)
    res = gm.make_scorer(SPEC, CONFIG, sweep_fn=_sweep_fn, sweep_args=(), q_weights=Q_WEIGHTS)(
        b, log_odds, _actions(rng))
    joint = jg.joint_gain([res])
    np.testing.assert_allclose(np.asarray(joint.p_outcome), np.asarray(res.p_stop), atol=1e-6)
    np.testing.assert_allclose(np.asarray(joint.gain), np.asarray(res.gain), rtol=1e-5,
                               atol=1e-7)


CONTACT = dataclasses.replace(CONFIG, measurement="free_space_and_contact", contact_noise=0.05)


def _contact_problem(seed: int, hs: tuple[int, ...]):
    """Beliefs, grid, actions and each object's free-space tables (log_post, stop)."""
    rng = np.random.default_rng(seed)
    beliefs = [_belief(rng, h) for h in hs]
    log_odds = jnp.asarray(rng.uniform(-2.0, 2.0, size=SPEC.num_cells), jnp.float32)
    acts = _actions(rng)
    tables = jg.outcome_tables(CONTACT, SPEC, _sweep_fn, Q_WEIGHTS)
    return beliefs, log_odds, acts, [tables(b, log_odds, acts) for b in beliefs]


def test_one_object_contact_joint_gain_is_the_scorer_gain():
    """K = 1: the decomposition reduces to nbpe.gain's own free_space_and_contact gain."""
    beliefs, log_odds, acts, tabs = _contact_problem(5, (6,))
    res = gm.make_scorer(SPEC, CONTACT, sweep_fn=_sweep_fn, sweep_args=(), q_weights=Q_WEIGHTS)(
        beliefs[0], log_odds, acts)
    joint = jg.joint_gain_contact(tabs[0][0][None], beliefs[0].log_w[None],
                                     tabs[0][1][None], eps=CONTACT.contact_noise)
    np.testing.assert_array_equal(np.asarray(tabs[0][1]), np.asarray(res.stop_time))
    np.testing.assert_allclose(np.asarray(joint.p_outcome), np.asarray(res.p_outcome),
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(joint.kl), np.asarray(res.kl), atol=1e-4)
    np.testing.assert_allclose(np.asarray(joint.gain), np.asarray(res.gain), atol=1e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_contact_joint_gain_and_update_match_brute_force(seed):
    """K = 2 under free_space_and_contact (5 hypotheses each: stacked beliefs share H):
    enumeration over every pair with the joint stop likelihood c(tau; min(s_1, s_2)), and the
    exact marginals after each possible stop."""
    beliefs, log_odds, acts, tabs = _contact_problem(seed, (5, 5))
    eps, t1 = CONTACT.contact_noise, T + 1
    joint = jg.joint_gain_contact(jnp.stack([t[0] for t in tabs]),
                                     jnp.stack([b.log_w for b in beliefs]),
                                     jnp.stack([t[1] for t in tabs]), eps=eps)
    w = [np.asarray(b.log_w, np.float64) for b in beliefs]
    for a in range(A):
        lp = [np.asarray(t[0][a], np.float64) for t in tabs]
        st = [np.asarray(t[1][a]) for t in tabs]
        pairs = [(i, j) for i in range(len(w[0])) for j in range(len(w[1]))
                 if np.isfinite(w[0][i]) and np.isfinite(w[1][j])]
        prior = np.asarray([w[0][i] + w[1][j] for i, j in pairs])
        p, kl = np.zeros(t1), np.zeros(t1)
        for tau in range(t1):
            logc = np.asarray([np.log(1 - eps) if min(st[0][i], st[1][j]) == tau
                               else np.log(eps / T) for i, j in pairs])
            p[tau] = np.sum(np.exp(prior + logc))
            # lp - w = L(tau) - log Z_k(tau): the per-object constants cancel below.
            post = prior + logc + np.asarray([lp[0][i, tau] - w[0][i] + lp[1][j, tau] - w[1][j]
                                              for i, j in pairs])
            post -= np.logaddexp.reduce(post)
            kl[tau] = np.sum(np.exp(post) * (post - prior))
            if a == 0:  # the marginals after observing tau
                got = jg.joint_contact_update(
                    jnp.stack([jnp.asarray(x[:, tau], jnp.float32) for x in lp]),
                    jnp.stack([jnp.asarray(x) for x in st]), jnp.int32(tau), eps=eps, t_n=T)
                for k in range(2):
                    marg = np.full(len(w[k]), -np.inf)
                    for (i, j), v in zip(pairs, post, strict=True):
                        idx = (i, j)[k]
                        marg[idx] = np.logaddexp(marg[idx], v)
                    np.testing.assert_allclose(np.exp(np.asarray(got[k])), np.exp(marg),
                                               atol=1e-5)
        np.testing.assert_allclose(np.asarray(joint.p_outcome[a]), p, atol=1e-6)
        np.testing.assert_allclose(np.asarray(joint.kl[a]), kl, atol=1e-4)
        np.testing.assert_allclose(float(joint.gain[a]), float(np.sum(p * kl)), atol=1e-4)


def test_contact_measurement_needs_the_tables():
    fake = types.SimpleNamespace(kl=np.zeros((2, 3)), survival=np.zeros((2, 3)))
    with pytest.raises(NotImplementedError, match="joint_gain_contact"):
        jg.joint_gain([fake, fake], measurement="free_space_and_contact")
    with pytest.raises(ValueError, match="planner"):
        multi.MultiConfig(planner="greedy")
    with pytest.raises(ValueError, match="one shape"):
        jg.joint_gain([fake, types.SimpleNamespace(kl=np.zeros((2, 4)),
                                                      survival=np.zeros((2, 4)))])


def test_own_gain_targets_objects_in_turn_skipping_solved_ones():
    assert [multi._next_target(s, [1.0, 1.0, 1.0], 0.3) for s in range(4)] == [0, 1, 2, 0]
    assert [multi._next_target(s, [1.0, 0.1, 1.0], 0.3) for s in range(3)] == [0, 2, 2]
    joint = types.SimpleNamespace(gain=np.asarray([0.1, 0.5, 0.9]))
    own = [types.SimpleNamespace(gain=np.asarray([0.3, 0.0, 0.2])),
           types.SimpleNamespace(gain=np.asarray([0.0, 0.4, 0.1]))]
    valid = np.asarray([True, True, False])
    import jax

    key = jax.random.key(0)
    assert multi.choose("joint_gain", joint, own, valid, target=None, key=key) == 1
    assert multi.choose("own_gain", joint, own, valid, target=0, key=key) == 0
    assert multi.choose("own_gain", joint, own, valid, target=1, key=key) == 1
    assert multi.choose("random", joint, own, valid, target=None, key=key) in (0, 1)


# --------------------------------------------------------------------------------------------
# The episode (tiny sizes: it checks the plumbing, not the estimates)
# --------------------------------------------------------------------------------------------


def _multi_object_script():
    import pathlib
    import sys

    exp = pathlib.Path(__file__).resolve().parents[1] / "experiments"
    sys.path.insert(0, str(exp))
    try:
        import multi_object
    finally:
        sys.path.remove(str(exp))
    return multi_object


@pytest.fixture(scope="module")
def tiny_episode():
    """The sweep script's mug + box scene and tiny sizes (``_sweep.SIZES["tiny"]``), so the
    sweep test below reuses the programs this episode compiled."""
    from nbpe.episode import auto_config

    mo = _multi_object_script()
    scene = mo.make_scene("mug+box")
    cfg = multi.MultiConfig(episode=auto_config(
        backend="cpu", **mo._sweep.SIZES["tiny"], entropy_threshold=0.0))
    return scene, cfg, multi.run_multi_episode(scene, cfg, seed=1, progress=False)


def test_multi_episode_reports_every_object(tiny_episode):
    scene, cfg, r = tiny_episode
    assert r.names == ["mug", "box"]
    np.testing.assert_allclose(r.true_poses, [o.pose for o in scene.objects])
    assert all(n > 100 for n in r.segment_sizes)
    assert r.entropy_curves().shape == (2, len(r.steps) + 1)
    assert r.final_object_poses.shape == (2, 7)
    # Modulo symmetries (the identity is one) an error can only shrink; the box has four.
    assert np.all(r.rotation_error_sym_curves() <= r.rotation_error_curves() + 1e-3)
    assert np.all(np.isfinite(r.position_error_sym_curves()))
    assert r.solved() == [bool(p < 0.01 and a < 15.0) for p, a in zip(
        r.position_error_sym_curves()[:, -1], r.rotation_error_sym_curves()[:, -1], strict=True)]
    for s in r.steps:
        assert len(s.displacements) == len(s.realised_gains) == len(s.expected_own_gains) == 2
        assert 0 <= s.stop_time <= cfg.episode.n_waypoints
        np.testing.assert_allclose(sum(s.predicted_stop_distribution), 1.0, atol=1e-5)
        assert s.expected_joint_gain >= 0 and all(g >= 0 for g in s.realised_gains)


def test_multi_run_folder(tiny_episode, tmp_path):
    import json

    from nbpe import report

    _, _, r = tiny_episode
    out = report.write_multi_run(tmp_path / "run", r)
    m = json.loads((out / "metrics.json").read_text())
    assert [o["name"] for o in m["objects"]] == r.names
    assert len(m["steps"]) == len(r.steps)
    for k, o in enumerate(m["objects"]):
        np.testing.assert_allclose(o["entropy"], r.entropy_curves()[k])
        assert o["solved"] == r.solved()[k]
    assert (out / "progress.png").stat().st_size > 1000
    assert not list(out.glob(".*.tmp"))


def test_multi_episode_is_deterministic_for_a_seed(tiny_episode):
    scene, cfg, r = tiny_episode
    again = multi.run_multi_episode(scene, cfg, seed=1, progress=False)
    np.testing.assert_array_equal(again.entropy_curves(), r.entropy_curves())
    assert [s.candidate for s in again.steps] == [s.candidate for s in r.steps]


# --------------------------------------------------------------------------------------------
# The sweep script: resumable, no trial lost or repeated
# --------------------------------------------------------------------------------------------


def test_multi_object_sweep_resumes_after_kill(tmp_path):
    """``experiments/multi_object.py --tiny`` (mug + box, joint gain under both measurement
    models: 2 trials) rerun from the log of a run killed after its first trial: the first line
    is kept byte for byte and the second appended; summary and figures are written."""
    import json
    import pathlib
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    out = tmp_path / "sweep"
    log = out / "trials.jsonl"
    cmd = [sys.executable, str(root / "experiments" / "multi_object.py"), "--tiny", "--out",
           str(out), "--no-progress"]

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    from _sweep_runs import first_trial_only, log_lines

    def lines():
        return log_lines(log)

    multi_object = _multi_object_script()
    # From the log a run killed during its second trial leaves (``_sweep_runs``): the --tiny
    # grid's first condition run alone (the resume runs the other).
    first = first_trial_only(multi_object.main, cmd[2:] + ["--no-figures"], log,
                             ["--conditions", "joint_gain/free_space"])
    assert json.loads(first[0])["params"]["measurement"] == "free_space"
    assert multi_object.main(cmd[2:]) == 0
    final = lines()
    assert len(final) == 2 and final[0] == first[0]
    records = [json.loads(x) for x in final]
    assert {r["params"]["measurement"] for r in records} == {"free_space",
                                                             "free_space_and_contact"}
    for r in records:
        assert r["objects"] == ["mug", "box"]
        assert len(r["entropy"]) == r["n_actions"] + 1
        assert np.allclose(r["entropy"], np.sum(r["entropy_per_object"], axis=0))
    summary = json.loads((out / "summary.json").read_text())
    assert sum(row["n"] for row in summary["rows"]) == 2
    for name in ("curves.png", "displacement.png", "per_object.png"):
        assert (out / name).stat().st_size > 0


class _Cands(NamedTuple):
    valid: np.ndarray
    primitive: np.ndarray


def test_a_blocked_start_executes_the_next_choice_among_the_candidates_left():
    """The multi-object loop's answer to ``StartBlocked``: the planner's choice among the
    candidates not yet refused (never an invalid one), until one starts or the tries run out;
    the state is left to the executor (a refused start touches nothing)."""
    from nbpe import execute

    gains = np.asarray([5.0, 4.0, 9.0, 3.0, 1.0])
    cands = _Cands(valid=np.asarray([True, True, False, True, True]),
                   primitive=np.zeros(5, np.int32))
    tried = []

    class _Pipe:
        def __init__(self, blocked):
            self.blocked = blocked

        def execute(self, plan, data):
            tried.append(plan.index)
            if plan.index in self.blocked:
                raise execute.StartBlocked("penetrates")
            return f"ran {plan.index}"

    def rechoose(valid):
        return int(np.argmax(np.where(valid, gains, -np.inf)))

    ex, plan, blocked = multi._execute_startable(_Pipe({0, 1}), None, cands, [None], 0,
                                                 max_tries=16, rechoose=rechoose)
    assert (ex, plan.index, blocked, tried) == ("ran 3", 3, 2, [0, 1, 3])
    tried.clear()
    ex, _, blocked = multi._execute_startable(_Pipe({0, 1}), None, cands, [None], 0,
                                              max_tries=2, rechoose=rechoose)
    assert (ex, blocked, tried) == (None, 2, [0, 1])
    tried.clear()
    ex, _, blocked = multi._execute_startable(_Pipe({0, 1, 3, 4}), None, cands, [None], 0,
                                              max_tries=16, rechoose=rechoose)
    assert (ex, blocked, tried) == (None, 4, [0, 1, 3, 4])
