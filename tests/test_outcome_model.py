"""The calibrated outcome model, the scorer's second (grown) set of contact fields, and the
covering sphere model of the hand."""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from test_gain import (
    GAIN_TOL,
    KL_ROUNDOFF,
    SPEC,
    Reference,
    _assert_unambiguous,
    config_for,
    make_problem,
)

from nbpe import episode, robot
from nbpe import gain as gm
from nbpe.gain.outcome import _outcome_loglik
from nbpe.types import Sweep


def _sweep_fn(a: dict) -> Sweep:
    return Sweep(**{k: v for k, v in a.items() if k != "primitive"})


def _random_model(seed: int, t_n: int = 9, window: int = 2) -> gm.OutcomeModel:
    rng = np.random.default_rng(seed)
    n = 400
    pred = np.where(rng.random(n) < 0.3, t_n, rng.integers(0, t_n, n))
    obs = np.clip(pred + rng.integers(-3, 4, n), 0, t_n)
    return gm.OutcomeModel.from_counts(obs, pred, rng.integers(0, 3, n), t_n, window=window)


def test_from_counts_matches_a_count_loop():
    t_n, k_w, prior = 9, 2, 0.5
    rng = np.random.default_rng(3)
    n = 300
    pred = np.where(rng.random(n) < 0.3, t_n, rng.integers(0, t_n, n))
    obs = np.where(rng.random(n) < 0.1, t_n, np.clip(pred + rng.integers(-4, 5, n), 0, t_n - 1))
    prim = rng.integers(0, 3, n)
    model = gm.OutcomeModel.from_counts(obs, pred, prim, t_n, window=k_w, prior=prior)
    for k in range(3):
        cats = np.full(2 * k_w + 3, prior)  # offsets -K..K, elsewhere, missed
        none = np.full(2, prior)  # no stop predicted: [no stop observed, a stop observed]
        for o, p, q in zip(obs, pred, prim, strict=True):
            if q != k:
                continue
            if p == t_n:
                none[int(o < t_n)] += 1
            elif o == t_n:
                cats[-1] += 1
            elif abs(o - p) <= k_w:
                cats[o - p + k_w] += 1
            else:
                cats[-2] += 1
        cats /= cats.sum()
        np.testing.assert_allclose(model.offset[k], cats[:-2], rtol=1e-12)
        assert model.outside[k] == pytest.approx(cats[-2])
        assert model.missed[k] == pytest.approx(cats[-1])
        assert model.false_stop[k] == pytest.approx(none[1] / none.sum())
        assert model.pairs[k] == int(np.sum(prim == k))


@pytest.mark.parametrize("window", [0, 2, 5])
def test_outcome_likelihood_is_normalised_and_positive(window):
    t_n = 9
    model = _random_model(1, t_n, window)
    stops = jnp.arange(t_n + 1)
    for k in range(3):
        ll = np.asarray(_outcome_loglik(stops, jnp.asarray(k), t_n, model), np.float64)
        assert ll.shape == (t_n + 1, t_n + 1)
        assert np.all(np.isfinite(ll))
        np.testing.assert_allclose(np.exp(ll).sum(axis=1), 1.0, atol=1e-6)
        # Where the window fits in [0, T) the table is read as it is: p(s + d | s) = offset[d].
        s = t_n // 2
        for d in range(-window, window + 1):
            if s - window >= 0 and s + window < t_n:
                assert np.exp(ll[s, s + d]) == pytest.approx(model.offset[k][d + window],
                                                             rel=1e-5)
        assert np.exp(ll[t_n, t_n]) == pytest.approx(1 - model.false_stop[k], rel=1e-5)


def test_outcome_model_round_trips_and_validates(tmp_path):
    model = _random_model(2)
    path = tmp_path / "m.json"
    path.write_text(__import__("json").dumps({"model": model.to_json()}))
    assert gm.OutcomeModel.load(path) == model
    assert hash(gm.OutcomeModel.load(path)) == hash(model)
    with pytest.raises(ValueError, match="sum to 1"):
        dataclasses.replace(model, missed=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="needs an OutcomeModel"):
        gm.GainConfig(measurement="calibrated")


def test_default_outcome_model_loads():
    model = gm.default_outcome_model()
    assert model.primitives == ("spring", "grasp", "poke")
    assert min(model.pairs) > 100


def test_the_shipped_table_follows_the_contact_margin(caplog):
    """The 5 mm table is the one fitted to the grown spheres: there physics stops when the
    fast model does (offset 0 the likeliest for every primitive), where the inscribed spheres'
    table has physics stopping before the prediction (negative offsets likelier)."""
    exact, grown = gm.default_outcome_model(0.0), gm.default_outcome_model(0.005)
    assert exact == gm.default_outcome_model() and grown != exact
    k = grown.window
    for i in range(len(grown.primitives)):
        assert int(np.argmax(grown.offset[i])) == k
        assert sum(exact.offset[i][:k]) > sum(exact.offset[i][k + 1:])
    with caplog.at_level("WARNING", logger="nbpe"):
        assert gm.default_outcome_model(0.004) == grown
    assert "4.0 mm contact margin" in caplog.text
    assert episode.EpisodeConfig(measurement="calibrated", sphere_margin=0.005
                                 ).gain_config().outcome_model == grown


class CalibratedReference(Reference):
    """The brute-force reference with the calibrated stop likelihood (a loop over outcomes) and
    the stop predicted from spheres grown by ``contact_margin``."""

    def __init__(self, *args, primitive, **kw):
        super().__init__(*args, **kw)
        self.primitive = np.asarray(primitive)
        self.current = 0

    def contact_lik(self, s: int, t_n: int) -> np.ndarray:
        m, k = self.config.outcome_model, int(self.primitive[self.current])
        if self.config.measurement != "calibrated":
            return super().contact_lik(s, t_n)
        p = np.zeros(t_n + 1)
        if s == t_n:
            p[:t_n] = m.false_stop[k] / t_n
            p[t_n] = 1 - m.false_stop[k]
            return p
        n_in = sum(1 for tau in range(t_n) if abs(tau - s) <= m.window)
        for tau in range(t_n):
            d = tau - s
            p[tau] = m.offset[k][d + m.window] if abs(d) <= m.window else (
                m.outside[k] / (t_n - n_in))
        p[t_n] = m.missed[k]
        return p / p.sum()

    def stop_times(self, a, f):
        grown = Reference.__new__(Reference)
        grown.__dict__.update(self.__dict__)
        grown.actions = dict(self.actions)
        r = grown.actions["radii"]
        grown.actions["radii"] = np.where(r > 0, r + self.config.contact_margin, r)
        grown.table_margin = 0.0  # already grown
        out = Reference.stop_times(grown, a, Reference.fields(grown, a))
        self.min_dist_gap = min(self.min_dist_gap, grown.min_dist_gap)
        self.min_q_gap = min(self.min_q_gap, grown.min_q_gap)
        return out

    def loglik(self, a, f, stop):
        self.current = a
        out = super().loglik(a, f, stop)  # free space (+ the eps model's contact term)
        if self.config.measurement == "calibrated":
            t_n = out.shape[1] - 1
            out = out + np.log(np.stack([self.contact_lik(s, t_n) for s in stop]))
        return out

    def score(self):
        out = super().score()
        if self.config.measurement == "calibrated":  # the predictive of the calibrated model
            w = np.exp(self.log_w)
            t_n = out["kl"].shape[1] - 1
            p_out = []
            for a, stop in enumerate(out["stop"]):
                self.current = a
                p_out.append(sum(w[h] * self.contact_lik(stop[h], t_n) for h in range(len(w))))
            out["p_outcome"] = np.asarray(p_out)
            out["gain"] = np.sum(out["p_outcome"] * out["kl"], axis=1)
        return out


@functools.cache
def _scorer(config):
    return gm.make_scorer(SPEC, config, sweep_fn=_sweep_fn, sweep_args=(),
                          q_weights=np.asarray([0.5, 1.25, 2.0], np.float32))


@pytest.mark.parametrize(("measurement", "margin", "seed"), [
    ("calibrated", 0.0, 0), ("calibrated", 0.004, 1), ("free_space", 0.004, 2),
    ("free_space_and_contact", 0.003, 2)])
def test_scorer_matches_brute_force(measurement, margin, seed):
    belief, log_odds, acts, qw = make_problem(seed)
    a_n = acts["centers"].shape[0]
    prim = np.arange(a_n, dtype=np.int32) % 3
    acts = dict(acts, primitive=jnp.asarray(prim))
    config = config_for(measurement, outcome_model=_random_model(seed, acts["centers"].shape[1]),
                        contact_margin=margin, max_radius=0.02)
    res = _scorer(config)(belief, log_odds, acts)
    ref = CalibratedReference(SPEC, belief, log_odds,
                              {k: v for k, v in acts.items() if k != "primitive"}, qw, config,
                              primitive=prim)
    want = ref.score()
    _assert_unambiguous(ref)
    np.testing.assert_array_equal(np.asarray(res.stop_time), want["stop"])
    for key in ("p_stop", "p_outcome", "survival"):
        np.testing.assert_allclose(np.asarray(getattr(res, key)), want[key], atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.kl), want["kl"], atol=GAIN_TOL, rtol=GAIN_TOL)
    np.testing.assert_allclose(np.asarray(res.gain), want["gain"], atol=GAIN_TOL, rtol=GAIN_TOL)
    assert np.all(np.asarray(res.gain) >= -KL_ROUNDOFF)
    np.testing.assert_allclose(np.asarray(res.p_outcome).sum(axis=1), 1.0, atol=1e-5)
    if margin > 0:  # the grown spheres do stop earlier somewhere (the test can fail)
        plain = _scorer(dataclasses.replace(config, contact_margin=0.0))(belief, log_odds, acts)
        assert np.any(np.asarray(res.stop_time) < np.asarray(plain.stop_time))
        assert np.all(np.asarray(res.stop_time) <= np.asarray(plain.stop_time))


def test_update_equals_the_scorers_posterior_under_calibrated():
    belief, log_odds, acts, qw = make_problem(4)
    prim = np.arange(acts["centers"].shape[0], dtype=np.int32) % 3
    acts = dict(acts, primitive=jnp.asarray(prim))
    config = config_for("calibrated", outcome_model=_random_model(4), contact_margin=0.003)
    res = _scorer(config)(belief, log_odds, acts)
    for a in range(2):
        one = _sweep_fn({k: v[a] for k, v in acts.items()})
        log_post, stop = gm.outcome_posteriors(belief, log_odds, one, SPEC, config,
                                               q_weights=qw, primitive=int(prim[a]))
        np.testing.assert_array_equal(np.asarray(stop), np.asarray(res.stop_time[a]))
        tau = int(np.asarray(res.stop_time[a]).min())
        b, _ = gm.update_belief(belief, log_odds, one, tau, SPEC, config,
                                predicted_stop=res.stop_time[a], primitive=int(prim[a]))
        np.testing.assert_allclose(np.asarray(b.log_w), np.asarray(log_post[:, tau]),
                                   atol=1e-5)
    with pytest.raises(ValueError, match="primitive"):
        gm.update_belief(belief, log_odds, one, 0, SPEC, config, predicted_stop=res.stop_time[0])


@pytest.mark.parametrize(("measurement", "margin", "seed"), [
    ("calibrated", 0.0, 5), ("calibrated", 0.004, 6), ("free_space_and_contact", 0.003, 2)])
def test_executed_stop_log_likelihood_matches_brute_force(measurement, margin, seed):
    """The stop evidence of several executed actions at the belief's poses: the brute-force
    reference's predicted stops and stop likelihoods, summed over the valid actions."""
    belief, log_odds, acts, qw = make_problem(seed)
    a_n, t_n = acts["centers"].shape[:2]
    prim = np.arange(a_n, dtype=np.int32) % 3
    config = config_for(measurement, outcome_model=_random_model(seed, t_n),
                        contact_margin=margin, max_radius=0.02)
    ref = CalibratedReference(SPEC, belief, log_odds, acts, qw, config, primitive=prim)
    want_stop = ref.score()["stop"]  # [A, H]
    k = min(3, a_n)
    rng = np.random.default_rng(seed)
    taus = np.array([int(rng.choice(want_stop[a])) if a % 2 == 0 else int(rng.integers(0, t_n + 1))
                     for a in range(k)], np.int32)
    valid = np.array([True] * (k - 1) + [False])
    sweeps = _sweep_fn({key: jnp.asarray(v[:k]) for key, v in acts.items()})
    got = np.asarray(gm.executed_stop_log_likelihood(
        belief.cells, belief.normals, sweeps, taus, SPEC, config, q_weights=qw,
        primitive=prim[:k], valid=valid))
    want = np.zeros(belief.cells.shape[0])
    for a in range(k - 1):
        ref.current = a
        lik = np.stack([ref.contact_lik(int(s), t_n) for s in want_stop[a]])
        want += np.log(lik[:, taus[a]])
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)
    assert np.ptp(got) > 0.1  # the poses disagree about the stops (the test can fail)
    with pytest.raises(ValueError, match="primitive"):
        gm.executed_stop_log_likelihood(belief.cells, belief.normals, sweeps, taus, SPEC,
                                        config, q_weights=qw, primitive=prim[:1])


# --------------------------------------------------------------------------------------------
# Covering sphere model
# --------------------------------------------------------------------------------------------


def _geom_samples(model: mujoco.MjModel, g: int, n: int, rng) -> np.ndarray:
    """``[n, 3]`` points inside geom ``g`` (and on its surface), in its body's frame."""
    size, gtype = model.geom_size[g], model.geom_type[g]
    if gtype == mujoco.mjtGeom.mjGEOM_BOX:
        u = rng.uniform(-1, 1, (n, 3))
        face = rng.integers(0, 3, n // 2)  # half the samples on the surface
        u[np.arange(n // 2), face] = np.sign(u[np.arange(n // 2), face])
        local = u * size[:3]
    elif gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        r, half = size[0], size[1]
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        rad = np.where(np.arange(n) < n // 2, 1.0, rng.random(n) ** (1 / 3)) * r
        local = v * rad[:, None]
        local[:, 2] += rng.uniform(-half, half, n)
    else:
        v = rng.normal(size=(n, 3))
        local = v / np.linalg.norm(v, axis=1, keepdims=True) * size[0]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[g])
    return local @ rot.reshape(3, 3).T + model.geom_pos[g]


@pytest.mark.parametrize("spacing", [0.5, 1.0])
def test_covering_spheres_contain_every_hand_geom(spacing):
    model = robot.load_robot_model()
    geom = robot.RobotGeometry.from_mjmodel(model, sphere_cover="covering",
                                            sphere_spacing=spacing)
    inscribed = robot.RobotGeometry.from_mjmodel(model)
    rng = np.random.default_rng(0)
    body_of = {robot.PREFIX + n: i for i, n in enumerate(geom.body_names)}
    sb, sl = np.asarray(geom.sphere_body), np.asarray(geom.sphere_local, np.float64)
    sr = np.asarray(geom.sphere_radius, np.float64)
    ib, il = np.asarray(inscribed.sphere_body), np.asarray(inscribed.sphere_local, np.float64)
    ir = np.asarray(inscribed.sphere_radius, np.float64)
    checked, inscribed_misses = 0, 0
    sweep_bodies = set(np.unique(sb))
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[g])
        b = body_of.get(name)
        if b is None or b not in sweep_bodies or model.geom_group[g] not in (
                robot.RIGID_GROUP, robot.COMPLIANT_GROUP):
            continue
        pts = _geom_samples(model, g, 4000, rng)
        mine = sb == b
        d = np.linalg.norm(pts[:, None] - sl[mine][None], axis=-1) - sr[mine][None]
        assert np.all(d.min(axis=1) <= 1e-6), mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM,
                                                                 g)
        di = np.linalg.norm(pts[:, None] - il[ib == b][None], axis=-1) - ir[ib == b][None]
        inscribed_misses += int(np.sum(di.min(axis=1) > 1e-6))
        checked += 1
    assert checked >= 16  # sensor, palm and the 15 phalanges
    assert inscribed_misses > 0  # the inscribed model does not cover them (the test can fail)


def test_covering_spheres_exceed_their_geoms_by_little():
    """Excess of the covering model: the largest distance from a sphere surface point to its
    geom is bounded by the cover's construction (capsules: sqrt(r^2 + (d/2)^2) - r)."""
    model = robot.load_robot_model()
    geom = robot.RobotGeometry.from_mjmodel(model, sphere_cover="covering",
                                            sphere_spacing=0.5)
    comp = ~np.asarray(geom.rigid)
    inscribed = robot.RobotGeometry.from_mjmodel(model)
    r_cover = np.asarray(geom.sphere_radius)[comp]
    r_in = np.asarray(inscribed.sphere_radius)[~np.asarray(inscribed.rigid)]
    # Phalanx capsules: radius grows by at most 1/sqrt(1 + 1/16) - 1 of r, about 3 %.
    assert r_cover.max() <= r_in.max() * np.hypot(1, 0.25) + 1e-6
    assert r_cover.min() >= r_in.min() - 1e-7


def test_measured_sweep_keeps_the_exact_spheres_when_the_planner_grows_them():
    import types

    import jax

    from nbpe import actions, episode, scene

    cfg = episode.EpisodeConfig(sphere_margin=0.005)
    model = cfg.execution_model(scene.Scene())
    geom = robot.RobotGeometry.from_mjmodel(model)
    params = robot.SynergyParams.from_mjmodel(model)
    acts = actions.build_actions(geom, params, np.array([0]),
                                 np.array([[0.0, 0.0, 0.06]], np.float32),
                                 np.array([[0.0, 0.0, -1.0]], np.float32), np.zeros(1, np.float32))
    one = jax.tree.map(lambda x: x[0], acts)
    t_n = int(np.shape(one.q_arm)[0])
    result = types.SimpleNamespace(stop_time=t_n // 2, q_arm=np.asarray(one.q_arm),
                                   q_hand=np.zeros((t_n, robot.N_HAND), np.float32))
    measured = cfg.measured_sweep(geom, params, one, result)
    np.testing.assert_array_equal(np.asarray(measured.radii), np.asarray(geom.sphere_radius))
    planned = cfg.planner_sweep_fn()(geom, params, one)
    np.testing.assert_array_equal(np.asarray(planned.radii), np.asarray(geom.sphere_radius))
    assert cfg.gain_config(geom).contact_margin == 0.005  # the stop sees the grown spheres
    # free_space_margin shrinks the measured spheres only (never below 0), centres kept.
    for margin in (0.002, 0.01):
        shrunk = dataclasses.replace(cfg, free_space_margin=margin).measured_sweep(
            geom, params, one, result)
        np.testing.assert_allclose(np.asarray(shrunk.radii),
                                   np.maximum(np.asarray(geom.sphere_radius) - margin, 0.0),
                                   atol=1e-7)
        np.testing.assert_array_equal(np.asarray(shrunk.centers), np.asarray(measured.centers))
        np.testing.assert_array_equal(np.asarray(shrunk.rigid), np.asarray(measured.rigid))
    assert np.min(np.asarray(geom.sphere_radius)) < 0.01  # the clip at 0 was exercised
