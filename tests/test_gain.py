"""Stop model, measurement update and expected information gain (``nbpe.gain``) against a
brute-force numpy reference (loops over actions, hypotheses, timesteps, spheres and points, every
cell tested against every sphere), plus properties and the issue's analytic cases."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nbpe import gain as gm
from nbpe.belief import Belief
from nbpe.gain import measurement, raster
from nbpe.gain import stop as stop_model
from nbpe.occupancy import GridSpec, SensorModel, integrate_swept, swept_log_odds
from nbpe.types import Actions, Sweep, replace

# One xdist group with tests/test_gain_sharding.py (its file alone sorts last; conftest.py).
XDIST_GROUP = "gain"

# float32 scorer vs float64 reference: log-sum-exps over tens of nats lose ~1e-6 relative, so
# KLs and gains (O(1) nats) agree to ~1e-5; 1e-4 leaves a margin without hiding model errors.
GAIN_TOL = 1e-4
# KL >= 0 holds exactly; float32 round-off of sum_i w'_i d_i may dip below 0 by ~1e-6.
KL_ROUNDOFF = 1e-5

SPEC = GridSpec(lower=(0.0, 0.0, 0.0), cell=0.01, shape=(6, 5, 4))
SENSOR = SensorModel(beta=0.05)
SIZES = dict(A=5, H=7, P=12, T=9, S=4, L=2, NJ=3)
Q_WEIGHTS = np.asarray([0.5, 1.25, 2.0, 0.8], np.float32)  # diag(M) of eq. 10, per joint


def _sweep_fn(a: dict) -> Sweep:
    return Sweep(**a)


def make_problem(seed: int, *, A=SIZES["A"], H=SIZES["H"], P=SIZES["P"], T=SIZES["T"],
                 S=SIZES["S"], L=SIZES["L"], NJ=SIZES["NJ"], spec=SPEC, prune=0.2):
    """A random tiny problem: belief, grid, synthetic sweeps (random walks of spheres through
    the grid) as the 'actions' PyTree, and joint weights."""
    rng = np.random.default_rng(seed)
    g = spec.num_cells
    cells = np.stack([rng.choice(g, size=P, replace=False) for _ in range(H)]).astype(np.int32)
    cells[rng.random((H, P)) < 0.15] = -1  # outside / repeated points
    normals = rng.normal(size=(H, P, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    log_w = rng.normal(size=H)
    log_w[rng.random(H) < prune] = -np.inf
    if not np.isfinite(log_w).any():
        log_w[0] = 0.0
    log_w = log_w - np.logaddexp.reduce(log_w[np.isfinite(log_w)])
    belief = Belief(poses=jnp.zeros((H, 7)), log_w=jnp.asarray(log_w, jnp.float32),
                    cells=jnp.asarray(cells), normals=jnp.asarray(normals, jnp.float32))
    log_odds = jnp.asarray(rng.uniform(-2.0, 2.0, size=g), jnp.float32)
    upper = np.asarray(spec.upper)
    # Spheres enter from the -x side and cross the grid in T steps (with jitter), so contacts
    # happen at many different timesteps.
    start = rng.uniform([-0.03, 0.0, 0.0], [-0.01, upper[1], upper[2]], size=(A, 1, S, 3))
    drift = np.asarray([(upper[0] + 0.03) / T, 0.0, 0.0])
    steps = drift + rng.normal(scale=0.003, size=(A, T, S, 3))
    steps[:, 0] = 0.0
    centers = start + np.cumsum(steps, axis=1)
    rigid = rng.random((A, S)) < 0.4
    link = np.where(rigid, -1, rng.integers(0, max(L, 1), size=(A, S))).astype(np.int32)
    if L == 0:
        rigid[:] = True
        link[:] = -1
    b = rng.normal(size=(A, NJ, NJ))
    compliance = 2.0 * (b @ np.swapaxes(b, 1, 2) / NJ + 0.1 * np.eye(NJ))
    actions = dict(
        centers=jnp.asarray(centers, jnp.float32),
        radii=jnp.asarray(rng.uniform(0.005, 0.012, size=(A, S)), jnp.float32),
        rigid=jnp.asarray(rigid),
        link=jnp.asarray(link),
        contact_jac=jnp.asarray(rng.normal(scale=0.05, size=(A, T, L, 3, NJ)), jnp.float32),
        compliance=jnp.asarray(compliance, jnp.float32),
    )
    return belief, log_odds, actions, Q_WEIGHTS[:NJ]


def config_for(measurement: str, **kw) -> gm.GainConfig:
    # A table 8 mm below the grid's floor: some random walks dip below it mid-action (a
    # table stop for every hypothesis), most never do.
    base = dict(measurement=measurement, contact_noise=0.05, q_thres=0.12, sensor=SENSOR,
                max_radius=0.02, table_z=-0.008)
    base.update(kw)
    return gm.GainConfig(**base)


@functools.cache
def scorer_for(config: gm.GainConfig, nj: int = SIZES["NJ"]):
    """One scorer (one compilation per shape) per config, shared by the tests."""
    return gm.make_scorer(SPEC, config, sweep_fn=_sweep_fn, sweep_args=(), q_weights=Q_WEIGHTS[:nj])


def score(config, belief, log_odds, actions, q_weights):
    return scorer_for(config, len(q_weights))(belief, log_odds, actions)


# --------------------------------------------------------------------------------------------
# Brute-force reference (float64, plain loops)
# --------------------------------------------------------------------------------------------


class Reference:
    """Everything the scorer computes, from the model's definitions, one loop at a time."""

    def __init__(self, spec, belief, log_odds, actions, q_weights, config):
        self.spec, self.config = spec, config
        self.cells = np.asarray(belief.cells)
        self.normals = np.asarray(belief.normals, np.float64)
        self.log_w = np.asarray(belief.log_w, np.float64)
        lo = np.asarray(log_odds, np.float64)
        swept = np.asarray(swept_log_odds(jnp.asarray(log_odds), config.sensor), np.float64)
        self.llr_grid = -np.logaddexp(0, -swept) + np.logaddexp(0, -lo)  # log p' - log p
        self.actions = {k: np.asarray(v) for k, v in actions.items()}
        self.q_weights = np.asarray(q_weights, np.float64)
        g = spec.num_cells
        ijk = np.stack(np.unravel_index(np.arange(g), spec.shape), axis=-1)
        self.centres = np.asarray(spec.lower) + (ijk + 0.5) * spec.cell  # [G, 3]
        self.min_dist_gap = np.inf  # closest |d^2 - r^2| seen: ties would be float-ambiguous
        self.min_q_gap = np.inf  # closest |dq_M - q_thres| seen
        self.table_margin = config.contact_margin  # the stop's spheres are grown by this

    def fields(self, a: int) -> np.ndarray:
        """[NF, G] first timestep each field's spheres occupy each cell (T = never)."""
        act = self.actions
        t_n, s_n = act["centers"][a].shape[:2]
        n_links = act["contact_jac"].shape[2]
        f = np.full((1 + n_links, self.spec.num_cells), t_n, np.int64)
        for t in range(t_n):
            for s in range(s_n):
                r = min(float(act["radii"][a, s]), self.config.max_radius)
                rigid, link = bool(act["rigid"][a, s]), int(act["link"][a, s])
                if r <= 0 or not (rigid or 0 <= link < n_links):
                    continue
                slot = 0 if rigid else 1 + link
                d2 = np.sum((self.centres - act["centers"][a, t, s].astype(np.float64)) ** 2, 1)
                self.min_dist_gap = min(self.min_dist_gap, np.min(np.abs(d2 - r * r)))
                cover = d2 <= r * r
                f[slot, cover] = np.minimum(f[slot, cover], t)
        return f

    def stop_times(self, a: int, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        act = self.actions
        t_n = act["centers"][a].shape[0]
        n_links = f.shape[0] - 1
        jac = act["contact_jac"][a].astype(np.float64)  # [T, L, 3, NJ]
        comp = act["compliance"][a].astype(np.float64)
        h_n, p_n = self.cells.shape
        stop = np.zeros(h_n, np.int64)
        rigid_stop = np.zeros(h_n, bool)
        # The table is a known obstacle: the first waypoint a sphere (grown by the contact
        # margin) reaches below its top stops the action for every hypothesis.
        t_table = t_n
        if self.config.table_z is not None:
            for t in range(t_n):
                bottoms = [float(act["centers"][a, t, k, 2]) - float(act["radii"][a, k])
                           - self.table_margin for k in range(act["radii"].shape[1])]
                if min(bottoms) < self.config.table_z:
                    t_table = t
                    break
        for h in range(h_n):
            def at(slot, p, h=h):
                c = self.cells[h, p]
                return t_n if c < 0 else f[slot, c]

            t_rigid = min([at(0, p) for p in range(p_n)] + [t_table])
            t_link, n_link = [], []
            for l in range(n_links):
                times = [at(1 + l, p) for p in range(p_n)]
                p_first = int(np.argmin(times))  # first point attaining the minimum
                t_link.append(min(times))
                n_link.append(self.normals[h, p_first])
            t_q = t_n
            for t in range(t_n):
                tau = np.zeros(comp.shape[0])
                for l in range(n_links):
                    if t_link[l] <= t:
                        tau += jac[t, l].T @ n_link[l]
                dq = comp @ tau
                dq_m = np.sqrt(np.sum(self.q_weights * dq * dq))
                if n_links:
                    self.min_q_gap = min(self.min_q_gap, abs(dq_m - self.config.q_thres))
                if dq_m > self.config.q_thres:
                    t_q = t
                    break
            stop[h] = min(t_rigid, t_q)
            rigid_stop[h] = t_rigid <= t_q and t_rigid < t_n
        return stop, rigid_stop

    def loglik(self, a: int, f: np.ndarray, stop: np.ndarray) -> np.ndarray:
        """[H, T + 1] outcome log-likelihoods."""
        t_n = self.actions["centers"][a].shape[0]
        f_all = f[0] if self.config.free_space_from == "rigid" else f.min(axis=0)
        h_n, p_n = self.cells.shape
        out = np.zeros((h_n, t_n + 1))
        for h in range(h_n):
            for tau in range(t_n + 1):
                for p in range(p_n):
                    c = self.cells[h, p]
                    if c >= 0 and f_all[c] < tau:
                        out[h, tau] += self.llr_grid[c]
                if self.config.measurement == "free_space_and_contact":
                    out[h, tau] += np.log(self.contact_lik(stop[h], t_n)[tau])
        return out

    def contact_lik(self, s: int, t_n: int) -> np.ndarray:
        """[T + 1] p(tau | stop s) of the noisy, windowed stop observation."""
        eps, k = self.config.contact_noise, self.config.contact_window
        hit = np.array([(abs(tau - s) <= k and tau < t_n) if s < t_n else tau == t_n
                        for tau in range(t_n + 1)])
        return np.where(hit, (1 - eps) / hit.sum(), eps / (t_n + 1 - hit.sum()))

    def score(self):
        a_n = self.actions["centers"].shape[0]
        t_n = self.actions["centers"].shape[1]
        w = np.exp(self.log_w)
        res = {k: [] for k in ("gain", "stop", "p_stop", "p_outcome", "survival", "kl",
                               "impact", "log_post")}
        for a in range(a_n):
            f = self.fields(a)
            stop, rigid_stop = self.stop_times(a, f)
            ll = self.loglik(a, f, stop)
            kl = np.zeros(t_n + 1)
            log_post = np.full(ll.shape, -np.inf)
            for tau in range(t_n + 1):
                lp = self.log_w + ll[:, tau]
                lse = np.logaddexp.reduce(lp)
                log_post[:, tau] = lp - lse
                for h in range(len(w)):
                    if w[h] > 0:
                        kl[tau] += np.exp(log_post[h, tau]) * (log_post[h, tau] - self.log_w[h])
            p_stop = np.array([w[stop == tau].sum() for tau in range(t_n + 1)])
            survival = np.array([w[stop > tau].sum() for tau in range(t_n + 1)])
            if self.config.measurement == "free_space_and_contact":
                p_out = sum(w[h] * self.contact_lik(stop[h], t_n) for h in range(len(w)))
            else:
                p_out = p_stop
            res["gain"].append(float(np.sum(p_out * kl)))
            for k, v in (("stop", stop), ("p_stop", p_stop), ("p_outcome", p_out),
                         ("survival", survival), ("kl", kl), ("log_post", log_post),
                         ("impact", w[rigid_stop].sum())):
                res[k].append(v)
        return {k: np.asarray(v) for k, v in res.items()}


def _assert_unambiguous(ref: Reference) -> None:
    # A float64 reference and a float32 scorer may only disagree on exact ties; the seeds here
    # have none (if a new seed hits one, pick another — it is not a model error).
    assert ref.min_dist_gap > 1e-9, "near-tie between a cell centre distance and a radius"
    assert ref.min_q_gap > 1e-4, "near-tie between a joint offset and q_thres"


# --------------------------------------------------------------------------------------------
# Agreement with the reference
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("measurement", "seed", "free_space_from"), [
    (m, s, "rigid") for m in ("free_space", "free_space_and_contact") for s in (0, 1, 2)
] + [("free_space", 0, "all"), ("free_space_and_contact", 1, "all"),
       ("free_space_and_contact_window", 2, "rigid")])
def test_matches_brute_force(measurement, seed, free_space_from):
    belief, log_odds, actions, qw = make_problem(seed)
    window = 2 if measurement.endswith("_window") else 0
    config = config_for(measurement.removesuffix("_window"), free_space_from=free_space_from,
                        contact_window=window)
    res = score(config, belief, log_odds, actions, qw)
    ref = Reference(SPEC, belief, log_odds, actions, qw, config)
    want = ref.score()
    _assert_unambiguous(ref)
    np.testing.assert_array_equal(np.asarray(res.stop_time), want["stop"])
    for key in ("p_stop", "p_outcome", "survival", "impact"):
        np.testing.assert_allclose(np.asarray(getattr(res, key)), want[key], atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.kl), want["kl"], atol=GAIN_TOL, rtol=GAIN_TOL)
    np.testing.assert_allclose(np.asarray(res.gain), want["gain"], atol=GAIN_TOL, rtol=GAIN_TOL)
    assert int(res.best) == int(np.argmax(want["gain"]))


def test_problem_exercises_every_stop_kind():
    """The random problems above must contain rigid stops, compliant (joint-offset) stops and
    never-stopping hypotheses, or the agreement test would not cover the whole model."""
    kinds = set()
    for seed in (0, 1, 2):
        belief, log_odds, actions, qw = make_problem(seed)
        ref = Reference(SPEC, belief, log_odds, actions, qw, config_for("free_space"))
        t_n = actions["centers"].shape[1]
        for a in range(actions["centers"].shape[0]):
            f = ref.fields(a)
            stop, rigid = ref.stop_times(a, f)
            kinds |= {"rigid" if r else ("never" if s == t_n else "compliant")
                      for s, r in zip(stop, rigid, strict=True)}
    assert kinds == {"rigid", "compliant", "never"}


def test_direct_occupancy_and_chunking_agree():
    """The baseline (every point against every sphere), vmapped chunks with padding (A = 5 is
    no multiple of 2) and int32 fields give the same results as the default path."""
    belief, log_odds, actions, qw = make_problem(3)
    base = score(config_for("free_space_and_contact"), belief, log_odds, actions, qw)
    other = score(config_for("free_space_and_contact", occupancy="direct", chunk_size=2,
                             field_dtype="int32"), belief, log_odds, actions, qw)
    np.testing.assert_array_equal(np.asarray(other.stop_time), np.asarray(base.stop_time))
    np.testing.assert_allclose(np.asarray(other.gain), np.asarray(base.gain), atol=1e-6)


def test_first_occupancy_matches_brute_force_at_max_radius():
    """Spheres exactly at max_radius (the stencil's edge case) and beyond it (clipped, flagged)."""
    belief, log_odds, actions, qw = make_problem(4)
    config = config_for("free_space", max_radius=0.015)
    actions = dict(actions)
    radii = np.asarray(actions["radii"]).copy()
    radii[:, 0] = 0.015
    radii[0, 1] = 0.03  # clipped to 0.015
    actions["radii"] = jnp.asarray(radii)
    ref = Reference(SPEC, belief, log_odds, actions, qw, config)
    for a in range(actions["centers"].shape[0]):
        one = Sweep(**{k: v[a] for k, v in actions.items()})
        got = np.asarray(gm.first_occupancy(one, SPEC, config))
        np.testing.assert_array_equal(got, ref.fields(a).min(axis=0))
        # The accelerator path (single cells, uncovered ones dropped) builds the same fields as
        # the CPU path (whole windows).
        np.testing.assert_array_equal(
            np.asarray(_fields_jit(one, config, True)), np.asarray(_fields_jit(one, config,
                                                                                False)))
    truncated = [bool(raster._truncated(Sweep(**{k: v[a] for k, v in actions.items()}), config))
                 for a in range(actions["centers"].shape[0])]
    assert truncated == [True, False, False, False, False]


def test_radius_classes_are_exact_and_flag_misfits():
    """Smaller stencils for the small spheres give the same results; a sphere placed in a class
    too small for it is clipped and flagged."""
    belief, log_odds, actions, qw = make_problem(14)
    actions = dict(actions)
    radii = np.broadcast_to(np.asarray(actions["radii"][0]), actions["radii"].shape)
    actions["radii"] = jnp.asarray(radii)  # one robot: the same spheres in every action
    classes = gm.radius_classes_for(radii[0], (0.008, 0.01))
    assert sum(n for _, n in classes) < radii.shape[1]  # some spheres stay at max_radius
    base = score(config_for("free_space"), belief, log_odds, actions, qw)
    fine = score(config_for("free_space", radius_classes=classes), belief, log_odds, actions, qw)
    np.testing.assert_array_equal(np.asarray(fine.stop_time), np.asarray(base.stop_time))
    np.testing.assert_allclose(np.asarray(fine.gain), np.asarray(base.gain), atol=1e-6)
    assert not np.any(np.asarray(fine.truncated))
    one = Sweep(**{k: v[0] for k, v in actions.items()})
    cfg = config_for("free_space", radius_classes=classes)
    np.testing.assert_array_equal(np.asarray(_fields_jit(one, cfg, True)),
                                  np.asarray(_fields_jit(one, cfg, False)))
    wrong = ((0.008, radii.shape[1]),)  # every sphere in the 8 mm class
    assert radii.max() > 0.008
    assert bool(raster._truncated(one, config_for("free_space", radius_classes=wrong)))


@pytest.mark.parametrize("combine", ["min", "add"])
def test_masked_scatter_variants_agree(combine):
    """The CPU (dump slot) and accelerator (drop) variants of the masked scatter agree with a
    numpy loop on the real slots."""
    rng = np.random.default_rng(15)
    idx = rng.integers(0, 20, size=200)
    val = rng.integers(0, 9, size=200).astype(np.float32)
    keep = rng.random(200) < 0.5
    target = np.full(21, 9.0, np.float32)  # 20 slots + the dump slot
    want = target[:20].copy()
    for i, v, k in zip(idx, val, keep, strict=True):
        if k:
            want[i] = min(want[i], v) if combine == "min" else want[i] + v
    for drop in (False, True):
        got = raster._masked_scatter(jnp.asarray(target), jnp.asarray(idx), jnp.asarray(val),
                                 jnp.asarray(keep), combine, drop=drop)
        np.testing.assert_array_equal(np.asarray(got)[:20], want)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _fields_jit(sweep, config, elementwise):
    return raster._fields(sweep, SPEC, config, elementwise=elementwise)


# --------------------------------------------------------------------------------------------
# Properties
# --------------------------------------------------------------------------------------------


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), prune=st.sampled_from([0.0, 0.5, 0.9]),
       measurement=st.sampled_from(["free_space", "free_space_and_contact"]))
def test_properties(seed, prune, measurement):
    belief, log_odds, actions, qw = make_problem(seed, prune=prune)
    res = scorer_for(config_for(measurement))(belief, log_odds, actions)
    for leaf in jax.tree.leaves(res):
        assert not np.any(np.isnan(np.asarray(leaf, np.float64)))
    gain = np.asarray(res.gain)
    assert np.all(gain >= 0)
    np.testing.assert_allclose(np.asarray(res.p_outcome).sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(res.p_stop).sum(1), 1.0, atol=1e-5)
    surv = np.asarray(res.survival)
    assert np.all(np.diff(surv, axis=1) <= 1e-6)
    np.testing.assert_allclose(surv[:, -1], 0.0, atol=1e-7)
    np.testing.assert_allclose(surv, 1.0 - np.cumsum(np.asarray(res.p_stop), 1), atol=1e-5)
    # Valid actions score finitely; an action invalid for the scorer (e.g. one likely to start
    # inside the object, GainConfig.max_start_contact) scores -inf and is never the best.
    score, valid = np.asarray(res.score), np.asarray(res.valid)
    assert np.all(np.isfinite(score[valid]))
    assert np.all(score[~valid] == -np.inf)
    assert not valid.any() or bool(valid[int(res.best)])
    raw = _raw_kl(belief, log_odds, actions, config_for(measurement))
    assert raw.min() >= -KL_ROUNDOFF, raw.min()
    np.testing.assert_allclose(np.maximum(raw, 0.0), np.asarray(res.kl), atol=1e-6)


@functools.partial(jax.jit, static_argnames="config")
def _raw_kl_one(belief, log_odds, sweep, config):
    ctx = measurement._context(belief, log_odds, Q_WEIGHTS[:SIZES["NJ"]], SPEC, config)
    ev = measurement._evaluate(ctx, sweep, SPEC, config)
    return measurement._outcome_terms(ctx.log_w, ev, config)["kl_raw"]


def _raw_kl(belief, log_odds, actions, config):
    """The unclamped KL per outcome, [A, T + 1] (the scorer clamps it at 0)."""
    a_n = actions["centers"].shape[0]
    return np.stack([np.asarray(_raw_kl_one(belief, log_odds,
                                            Sweep(**{k: v[a] for k, v in actions.items()}),
                                            config)) for a in range(a_n)])


@pytest.mark.parametrize("measurement", ["free_space", "free_space_and_contact"])
def test_collapsed_belief_gives_zero_and_no_nan(measurement):
    belief, log_odds, actions, qw = make_problem(5)
    dead = Belief(poses=belief.poses, log_w=jnp.full_like(belief.log_w, -jnp.inf),
                  cells=belief.cells, normals=belief.normals)
    res = scorer_for(config_for(measurement))(dead, log_odds, actions)
    for leaf in jax.tree.leaves(res):
        assert not np.any(np.isnan(np.asarray(leaf, np.float64)))
    np.testing.assert_array_equal(np.asarray(res.gain), 0.0)


@pytest.mark.parametrize("measurement", ["free_space", "free_space_and_contact"])
def test_gain_zero_when_hypotheses_coincide(measurement):
    belief, log_odds, actions, qw = make_problem(6, prune=0.0)
    h = belief.cells.shape[0]
    same = Belief(poses=belief.poses, log_w=belief.log_w,
                  cells=jnp.broadcast_to(belief.cells[:1], belief.cells.shape),
                  normals=jnp.broadcast_to(belief.normals[:1], belief.normals.shape))
    res = scorer_for(config_for(measurement))(same, log_odds, actions)
    stop = np.asarray(res.stop_time)
    assert np.all(stop == stop[:, :1]) and h > 1
    # Identical hypotheses get identical likelihoods: the posterior is the prior up to float
    # round-off of log-sum-exp (~1e-6 nats).
    np.testing.assert_allclose(np.asarray(res.gain), 0.0, atol=1e-5)
    assert np.any(stop < SIZES["T"]), "the actions should touch the (common) hypothesis"


@pytest.mark.parametrize("measurement", ["free_space", "free_space_and_contact"])
def test_gain_zero_when_action_misses_every_hypothesis(measurement):
    belief, log_odds, actions, qw = make_problem(7)
    far = dict(actions)
    far["centers"] = actions["centers"] + jnp.asarray([1.0, 0.0, 0.0])  # 1 m away
    # No table: some of these walks dip below it, which would stop them on the table.
    res = scorer_for(config_for(measurement, table_z=None))(belief, log_odds, far)
    np.testing.assert_array_equal(np.asarray(res.stop_time), SIZES["T"])
    np.testing.assert_array_equal(np.asarray(res.gain), 0.0)
    np.testing.assert_allclose(np.asarray(res.p_stop)[:, -1], 1.0, atol=1e-6)


def _two_modes(t_n=8):
    """Modes A and B, equal weight, disjoint cells; one rigid sphere sweeps along x through B's
    cells at y = 0.5 cm (row y = 0) and never comes near A (row y = 4)."""
    spec = SPEC
    b_cells = [spec.ravel(jnp.asarray([ix, 0, 1])) for ix in (3, 4, 5)]
    a_cells = [spec.ravel(jnp.asarray([ix, 4, 1])) for ix in (3, 4, 5)]
    p_n = 4
    cells = np.full((2, p_n), -1, np.int32)
    cells[0, :3] = np.asarray(a_cells)
    cells[1, :3] = np.asarray(b_cells)
    normals = np.tile(np.asarray([0.0, 0.0, 1.0]), (2, p_n, 1))
    belief = Belief(poses=jnp.zeros((2, 7)), log_w=jnp.log(jnp.asarray([0.5, 0.5])),
                    cells=jnp.asarray(cells), normals=jnp.asarray(normals, jnp.float32))
    x = np.linspace(0.002, 0.058, t_n)
    centers = np.stack([x, np.full(t_n, 0.005), np.full(t_n, 0.015)], -1)[:, None, :]
    actions = dict(
        centers=jnp.asarray(centers[None], jnp.float32),
        radii=jnp.asarray([[0.006]], jnp.float32),
        rigid=jnp.asarray([[True]]),
        link=jnp.asarray([[-1]], jnp.int32),
        contact_jac=jnp.zeros((1, t_n, 0, 3, 1), jnp.float32),
        compliance=jnp.zeros((1, 1, 1), jnp.float32),
    )
    return belief, jnp.zeros(spec.num_cells, jnp.float32), actions


def test_two_modes_free_space_is_half_log2():
    belief, log_odds, actions = _two_modes()
    sensor = SensorModel(beta=1e-4)
    config = gm.GainConfig(measurement="free_space", sensor=sensor)
    res = score(config, belief, log_odds, actions, np.ones(1, np.float32))
    t_n = actions["centers"].shape[1]
    stop = np.asarray(res.stop_time)[0]
    assert stop[0] == t_n and stop[1] < t_n  # A never stops, B stops on contact
    # tau = T (world A): B's 3 swept cells each carry beta/psi = 2e-4, so w'_B ~ 1e-11 and
    # KL = log 2 to ~1e-10; tau = s_B (world B): nothing of A or B was swept yet, KL = 0.
    np.testing.assert_allclose(float(res.gain[0]), 0.5 * np.log(2.0), atol=1e-5)


def test_two_modes_free_space_and_contact_is_log2():
    belief, log_odds, actions = _two_modes()
    eps = 1e-4
    config = gm.GainConfig(measurement="free_space_and_contact", contact_noise=eps,
                           sensor=SensorModel(beta=1e-4))
    res = score(config, belief, log_odds, actions, np.ones(1, np.float32))
    # Each outcome now identifies its mode up to the noise: the gain is the mutual information
    # log 2 - O(eps log(T / eps)) ~ log 2 - 1e-3 for eps = 1e-4, T = 8; 5e-3 bounds that.
    np.testing.assert_allclose(float(res.gain[0]), np.log(2.0), atol=5e-3)
    assert float(res.gain[0]) < np.log(2.0) + 1e-6


# --------------------------------------------------------------------------------------------
# The real update after execution
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("measurement", ["free_space", "free_space_and_contact"])
def test_update_belief_matches_scorer_and_reference(measurement):
    belief, log_odds, actions, qw = make_problem(8)
    config = config_for(measurement)
    res = score(config, belief, log_odds, actions, qw)
    ref = Reference(SPEC, belief, log_odds, actions, qw, config)
    want = ref.score()
    t_n = actions["centers"].shape[1]
    for a in (0, 3):
        one = Sweep(**{k: v[a] for k, v in actions.items()})
        log_post, stop = gm.outcome_posteriors(belief, log_odds, one, SPEC, config, q_weights=qw)
        np.testing.assert_array_equal(np.asarray(stop), np.asarray(res.stop_time[a]))
        f_all = ref.fields(a).min(axis=0)
        for tau in (0, 2, int(np.asarray(stop).min()), t_n):
            new_b, new_grid = gm.update_belief(belief, log_odds, one, tau, SPEC, config,
                                               predicted_stop=res.stop_time[a])
            np.testing.assert_allclose(np.asarray(new_b.log_w), np.asarray(log_post[:, tau]),
                                       atol=1e-6)
            finite = np.isfinite(want["log_post"][a][:, tau])
            np.testing.assert_allclose(np.asarray(new_b.log_w)[finite],
                                       want["log_post"][a][finite, tau], atol=GAIN_TOL)
            assert np.all(np.isneginf(np.asarray(new_b.log_w)[~finite]))
            cells = np.asarray(gm.swept_cells(one, SPEC, tau, config))
            np.testing.assert_array_equal(cells[cells >= 0], np.flatnonzero(f_all < tau))
            assert np.all(cells[len(np.flatnonzero(f_all < tau)):] == -1)
            # The grid learns the cells measured free: the rigid spheres' by default.
            fields = ref.fields(a)
            f_free = fields[0] if config.free_space_from == "rigid" else fields.min(axis=0)
            free = jnp.asarray(np.flatnonzero(f_free < tau), jnp.int32)
            np.testing.assert_array_equal(
                np.asarray(new_grid),
                np.asarray(integrate_swept(log_odds, free, config.sensor)))
        if measurement == "free_space_and_contact":
            # Recomputing the stops from the model (q_weights) gives the same update.
            b1, _ = gm.update_belief(belief, log_odds, one, 2, SPEC, config, q_weights=qw)
            np.testing.assert_allclose(np.asarray(b1.log_w), np.asarray(log_post[:, 2]),
                                       atol=1e-6)


# --------------------------------------------------------------------------------------------
# Compilation, validity, impact, errors
# --------------------------------------------------------------------------------------------


def test_second_call_with_new_values_does_not_recompile():
    traces = []

    def counting_sweep(a):
        traces.append(1)  # runs only while tracing
        return Sweep(**a)

    config = config_for("free_space_and_contact")
    qw = np.ones(SIZES["NJ"], np.float32)
    sc = gm.make_scorer(SPEC, config, sweep_fn=counting_sweep, sweep_args=(), q_weights=qw)
    b0, g0, a0, _ = make_problem(10)
    jax.block_until_ready(sc(b0, g0, a0).gain)
    n_first = len(traces)
    assert n_first >= 1
    b1, g1, a1, _ = make_problem(11)
    r1 = sc(b1, g1, a1, valid=jnp.asarray([True, False, True, True, False]))
    jax.block_until_ready(r1.gain)
    assert len(traces) == n_first


def test_valid_mask_and_impact_weight():
    belief, log_odds, actions, qw = make_problem(12)
    res = score(config_for("free_space"), belief, log_odds, actions, qw)
    gain, impact = np.asarray(res.gain), np.asarray(res.impact)
    best = int(np.argmax(gain))
    valid = np.ones(len(gain), bool)
    valid[best] = False
    masked = scorer_for(config_for("free_space"))(belief, log_odds, actions,
                                                  valid=jnp.asarray(valid))
    assert np.isneginf(float(masked.score[best]))
    assert int(masked.best) == int(np.argmax(np.where(valid, gain, -np.inf)))
    assert np.all((impact >= 0) & (impact <= 1 + 1e-6))
    # An nbpe.types.Actions batch supplies its own validity.
    acts = Actions(primitive=jnp.zeros(5, jnp.int32), wrist=jnp.zeros((5, 2, 7)),
                   sigma=jnp.zeros((5, 2)), q_arm=jnp.zeros((5, 2, 7)),
                   valid=jnp.asarray(valid))
    one = Sweep(**{k: v[0] for k, v in actions.items()})

    def from_actions(act_one):
        del act_one
        return one

    sc2 = gm.make_scorer(SPEC, config_for("free_space", impact_weight=10.0),
                         sweep_fn=from_actions, sweep_args=(), q_weights=qw)
    r2 = sc2(belief, log_odds, acts)
    np.testing.assert_array_equal(np.asarray(r2.valid), valid)
    assert np.isneginf(float(r2.score[best]))
    # The impact-aware score: every action here is action 0.
    np.testing.assert_allclose(np.asarray(r2.score)[valid],
                               gain[0] - 10.0 * impact[0], atol=1e-6)


def test_bytes_per_action_counts_the_fields():
    spec = GridSpec(lower=(0, 0, 0), cell=0.005, shape=(64, 64, 64))
    b = gm.bytes_per_action(spec, gm.GainConfig(), hypotheses=512, points=500, timesteps=32,
                            spheres=80, links=15, joints=19)
    lay = raster._stencil(spec, 0.02)
    assert b["fields"] == lay.rows * 16 >= 64**3 * 16
    assert b["gathered"] == 512 * 500 * 16
    assert b["total"] == sum(v for k, v in b.items() if k != "total")


def test_errors_name_the_input():
    belief, log_odds, actions, qw = make_problem(13)
    bad_configs = [dict(measurement="touch"), dict(contact_noise=0.0), dict(q_thres=-1.0),
                   dict(chunk_size=0), dict(impact_weight=-1.0), dict(max_radius=0.0),
                   dict(field_dtype="float32"), dict(occupancy="mesh"), dict(contact_window=-1),
                   dict(radius_classes=((0.03, 2),))]
    for kw in bad_configs:
        with pytest.raises(ValueError, match=next(iter(kw))):
            gm.GainConfig(**kw)
    sc = scorer_for(config_for("free_space"))
    with pytest.raises(ValueError, match="log_odds"):
        sc(belief, log_odds[:-1], actions)
    bad = Belief(poses=belief.poses, log_w=belief.log_w[:-1], cells=belief.cells,
                 normals=belief.normals)
    with pytest.raises(ValueError, match="log_w"):
        sc(belief=bad, log_odds=log_odds, actions=actions)
    with pytest.raises(ValueError, match="valid"):
        sc(belief, log_odds, actions, valid=jnp.ones(3, bool))
    uneven = dict(actions, radii=actions["radii"][:2])
    with pytest.raises(ValueError, match="leading"):
        sc(belief, log_odds, uneven)
    with pytest.raises(ValueError, match="q_weights"):
        gm.make_scorer(SPEC, config_for("free_space"), sweep_fn=_sweep_fn,
                       sweep_args=(), q_weights=np.ones(5))(belief, log_odds, actions)
    with pytest.raises(ValueError, match="q_weights"):
        gm.make_scorer(SPEC, sweep_fn=_sweep_fn, sweep_args=(), q_weights=-np.ones(3))
    long = dict(actions, centers=jnp.zeros((5, 130, SIZES["S"], 3)),
                contact_jac=jnp.zeros((5, 130, SIZES["L"], 3, SIZES["NJ"])))
    with pytest.raises(ValueError, match="field_dtype"):
        sc(belief, log_odds, long)
    one = Sweep(**{k: v[0] for k, v in actions.items()})
    with pytest.raises(ValueError, match="stop_time"):
        gm.update_belief(belief, log_odds, one, SIZES["T"] + 1, SPEC, config_for("free_space"))
    with pytest.raises(ValueError, match="predicted_stop or q_weights"):
        gm.update_belief(belief, log_odds, one, 1, SPEC, config_for("free_space_and_contact"))
    with pytest.raises(ValueError, match="until"):
        gm.swept_cells(one, SPEC, -1)
    broken = Sweep(**dict({k: v[0] for k, v in actions.items()}, radii=jnp.ones(2)))
    with pytest.raises(ValueError, match="radii"):
        gm.first_occupancy(broken, SPEC)


# --------------------------------------------------------------------------------------------
# The fields' region (GainConfig.region)
# --------------------------------------------------------------------------------------------

BIG_SPEC = GridSpec(lower=(0.0, 0.0, 0.0), cell=0.01, shape=(24, 18, 14))


def _boxed_problem(seed: int, lo: tuple[int, int, int], hi: tuple[int, int, int], **kw):
    """make_problem on BIG_SPEC with every hypothesis cell inside the box ``[lo, hi]`` (cell
    coordinates), so the belief's region is a proper sub-box with a non-zero origin."""
    belief, log_odds, actions, qw = make_problem(seed, spec=BIG_SPEC, **kw)
    rng = np.random.default_rng(seed + 1000)
    ijk = rng.integers(lo, np.asarray(hi) + 1, size=(*belief.cells.shape, 3))
    cells = np.array(BIG_SPEC.ravel(jnp.asarray(ijk)), np.int32)
    cells[np.asarray(belief.cells) < 0] = -1
    return replace(belief, cells=jnp.asarray(cells)), log_odds, actions, qw


def test_region_of_the_belief_is_its_bounding_box():
    belief, *_ = _boxed_problem(30, (5, 4, 3), (12, 10, 8))
    region, origin = raster._belief_region(belief.cells, BIG_SPEC)
    assert region == (8, 8, 8)  # extents 8, 7, 6 rounded up to the step of 8
    np.testing.assert_array_equal(origin, [5, 4, 3])
    # Near the far corner the region is shifted inward to stay inside the grid.
    belief, *_ = _boxed_problem(31, (20, 15, 10), (23, 17, 13))
    region, origin = raster._belief_region(belief.cells, BIG_SPEC)
    assert np.all(origin + np.asarray(region) <= np.asarray(BIG_SPEC.shape))
    assert np.all(origin <= [20, 15, 10])


@pytest.mark.parametrize("elementwise", [False, True])
def test_fields_of_a_region_equal_the_grid_fields_there(elementwise):
    _, _, actions, _ = _boxed_problem(32, (5, 4, 3), (12, 10, 8))
    cfg = config_for("free_space")
    region, origin = (8, 8, 8), np.asarray([5, 4, 3], np.int32)
    big = raster._stencil(BIG_SPEC, cfg.max_radius)
    lay = raster._stencil(BIG_SPEC, cfg.max_radius, region)
    for a in range(actions["centers"].shape[0]):
        sw = Sweep(**{k: v[a] for k, v in actions.items()})
        full = raster._fields(sw, BIG_SPEC, cfg, elementwise=elementwise)
        part = raster._fields(sw, BIG_SPEC, cfg, elementwise=elementwise, region=region,
                          origin=origin)
        nx, ny, nz = BIG_SPEC.shape
        full = np.asarray(full).reshape(nx + 1, ny, big.nzp, -1)[:nx, :, big.pad:big.pad + nz]
        part = np.asarray(part).reshape(9, 8, lay.nzp, -1)[:8, :, lay.pad:lay.pad + 8]
        np.testing.assert_array_equal(part, full[5:13, 4:12, 3:11])


@pytest.mark.parametrize("chunk", [1, 3])
def test_scorer_region_equals_whole_grid(chunk):
    belief, log_odds, actions, qw = _boxed_problem(33, (5, 4, 3), (12, 10, 8))
    out = {}
    for region in ("grid", "belief"):
        cfg = config_for("free_space_and_contact", region=region, chunk_size=chunk)
        sc = gm.make_scorer(BIG_SPEC, cfg, sweep_fn=_sweep_fn, sweep_args=(), q_weights=qw)
        out[region] = sc(belief, log_odds, actions)
    np.testing.assert_array_equal(np.asarray(out["grid"].stop_time),
                                  np.asarray(out["belief"].stop_time))
    np.testing.assert_array_equal(np.asarray(out["grid"].gain), np.asarray(out["belief"].gain))
    assert np.asarray(out["grid"].stop_time).min() < SIZES["T"]  # contacts do happen


def test_region_only_grows_so_a_shrinking_belief_does_not_recompile():
    traces = []

    def counting_sweep(a):
        traces.append(1)  # runs only while tracing
        return Sweep(**a)

    cfg = config_for("free_space")
    b0, g0, a0, qw = _boxed_problem(34, (3, 3, 2), (14, 12, 9))
    sc = gm.make_scorer(BIG_SPEC, cfg, sweep_fn=counting_sweep, sweep_args=(), q_weights=qw)
    jax.block_until_ready(sc(b0, g0, a0).gain)
    n_first = len(traces)
    b1, g1, a1, _ = _boxed_problem(35, (6, 5, 4), (10, 9, 7))  # inside a smaller box
    r1 = sc(b1, g1, a1)
    assert len(traces) == n_first
    # A belief that outgrows the region recompiles once and is still exact.
    b2, g2, a2, _ = _boxed_problem(36, (0, 0, 0), (23, 17, 13))
    r2 = sc(b2, g2, a2)
    ref = gm.make_scorer(BIG_SPEC, dataclasses.replace(cfg, region="grid"),
                         sweep_fn=_sweep_fn, sweep_args=(), q_weights=qw)
    for b, g, a, r in ((b1, g1, a1, r1), (b2, g2, a2, r2)):
        np.testing.assert_array_equal(np.asarray(r.stop_time),
                                      np.asarray(ref(b, g, a).stop_time))


@pytest.mark.parametrize(("t_n", "p_n"), [(12, 40), (70, 500)])  # int16 keys; int32 keys
def test_first_contacts_match_a_loop(t_n, p_n):
    """First time per field and the normal at the lowest-index point attaining it, for both
    key widths, against plain loops (ties are common: times are small integers)."""
    rng = np.random.default_rng(t_n)
    h_n, c_n, nf = 5, 2, 4
    times = rng.integers(t_n // 2, t_n + 1, (h_n, p_n, c_n, nf)).astype(np.int8)
    normals = rng.normal(size=(h_n, p_n, 3)).astype(np.float32)
    t_rigid, t_link, n_l = jax.jit(stop_model._first_contacts, static_argnums=2)(
        jnp.asarray(times), jnp.asarray(normals), t_n)
    for h in range(h_n):
        for c in range(c_n):
            assert t_rigid[h, c] == times[h, :, c, 0].min()
            for f in range(1, nf):
                col = times[h, :, c, f]
                assert t_link[h, c, f - 1] == col.min()
                np.testing.assert_array_equal(n_l[h, c, f - 1], normals[h, np.argmin(col)])


def test_matches_brute_force_with_a_region_off_the_grid_origin():
    """The reference on a belief whose region (the fields' sub-box) starts away from the grid's
    origin: the region's offsets and the rows outside it change nothing."""
    belief, log_odds, actions, qw = _boxed_problem(37, (5, 4, 3), (12, 10, 8))
    region, origin = raster._belief_region(belief.cells, BIG_SPEC)
    assert np.all(origin > 0) and region != BIG_SPEC.shape
    config = config_for("free_space_and_contact", region="belief")
    res = gm.make_scorer(BIG_SPEC, config, sweep_fn=_sweep_fn, sweep_args=(), q_weights=qw)(
        belief, log_odds, actions)
    ref = Reference(BIG_SPEC, belief, log_odds, actions, qw, config)
    want = ref.score()
    _assert_unambiguous(ref)
    np.testing.assert_array_equal(np.asarray(res.stop_time), want["stop"])
    assert want["stop"].min() < SIZES["T"]  # contacts do happen
    np.testing.assert_allclose(np.asarray(res.p_stop), want["p_stop"], atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.gain), want["gain"], atol=GAIN_TOL, rtol=GAIN_TOL)


@functools.cache
def _real_robot():
    """The real arm + SoftHand geometry and three short joint-space paths (poke, spring, grasp)
    that lower the hand, with a 1 cm grid around everything the sweep's spheres reach."""
    from nbpe import robot

    model = robot.load_robot_model(base_pose=(0.0, -0.55, 0.0, 1.0, 0.0, 0.0, 0.0))
    geom = robot.RobotGeometry.from_mjmodel(model)
    params = robot.SynergyParams.from_mjmodel(model)
    t_n, a_n = 8, 3
    s = np.linspace(0.0, 1.0, t_n)[:, None]
    dq = np.zeros(7)
    dq[1], dq[3] = 0.35, -0.3
    q_arm = np.stack([np.asarray(robot.default_arm_posture()) + s * dq * (1 + 0.3 * a)
                      for a in range(a_n)]).astype(np.float32)
    acts = Actions(primitive=jnp.arange(a_n, dtype=jnp.int32), wrist=jnp.zeros((a_n, t_n, 7)),
                   sigma=jnp.asarray(np.tile(np.linspace(0.0, 1.0, t_n), (a_n, 1)), jnp.float32),
                   q_arm=jnp.asarray(q_arm), valid=jnp.ones(a_n, bool))
    sweeps = jax.vmap(robot.sweep, in_axes=(None, None, 0))(geom, params, acts)
    c = np.asarray(sweeps.centers).reshape(-1, 3)
    lower = np.floor(c.min(0) / 0.01) * 0.01 - 0.02
    shape = tuple(int(v) for v in np.ceil((c.max(0) + 0.02 - lower) / 0.01))
    spec = GridSpec(lower=tuple(float(v) for v in lower), cell=0.01, shape=shape)
    return geom, params, acts, sweeps, spec


def test_matches_brute_force_with_the_real_robot_sweep():
    """The reference on the real robot's sweep (89 spheres, 15 compliant links, 19 hand joints,
    the synergy compliance), scored through ``sweep_fn=robot.sweep`` with ``(geom, params)`` as
    arguments; hypotheses are small clusters of cells around the hand's final positions."""
    from nbpe import execute, robot

    geom, params, acts, sweeps, spec = _real_robot()
    rng = np.random.default_rng(40)
    h_n, p_n = 12, 18
    ends = np.asarray(sweeps.centers)[:, -3:].reshape(-1, 3)
    seeds = ends[rng.integers(0, len(ends), h_n)] + rng.normal(scale=0.02, size=(h_n, 3))
    pts = seeds[:, None] + rng.normal(scale=0.01, size=(h_n, p_n, 3))
    ijk = np.clip(np.floor((pts - np.asarray(spec.lower)) / spec.cell), 0,
                  np.asarray(spec.shape) - 1).astype(np.int32)
    cells = np.asarray(spec.ravel(jnp.asarray(ijk)), np.int32)
    normals = rng.normal(size=(h_n, p_n, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    log_w = rng.normal(size=h_n)
    belief = Belief(poses=jnp.zeros((h_n, 7)), log_w=jnp.asarray(log_w - np.logaddexp.reduce(
        log_w), jnp.float32), cells=jnp.asarray(cells), normals=jnp.asarray(normals, jnp.float32))
    log_odds = jnp.asarray(rng.uniform(-2.0, 2.0, spec.num_cells), jnp.float32)
    qw = execute.ExecConfig().q_weights(params)
    config = config_for("free_space", q_thres=3.0, max_radius=float(np.max(geom.sphere_radius))
                        + 1e-6)
    res = gm.make_scorer(spec, config, sweep_fn=robot.sweep, sweep_args=(geom, params),
                         q_weights=qw)(belief, log_odds, acts)
    ref = Reference(spec, belief, log_odds, {k: getattr(sweeps, k) for k in (
        "centers", "radii", "rigid", "link", "contact_jac", "compliance")}, qw, config)
    want = ref.score()
    _assert_unambiguous(ref)
    np.testing.assert_array_equal(np.asarray(res.stop_time), want["stop"])
    kinds, t_n = set(), int(acts.q_arm.shape[1])
    for a in range(3):  # the problem must exercise rigid, compliant and no stops
        stop, rigid = ref.stop_times(a, ref.fields(a))
        kinds |= {"rigid" if r else ("never" if s == t_n else "compliant")
                  for s, r in zip(stop, rigid, strict=True)}
    assert kinds == {"rigid", "compliant", "never"}, kinds
    np.testing.assert_allclose(np.asarray(res.p_stop), want["p_stop"], atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.gain), want["gain"], atol=GAIN_TOL, rtol=GAIN_TOL)


_TRACES: list[str] = []  # test-only: which counting sweep model was traced, once per trace


@dataclasses.dataclass(frozen=True)
class _CountingSweep:
    """A hashable sweep model ``(offset [3], action_one) -> Sweep`` that records each trace:
    the sphere centres shifted by ``offset`` (m), a jit argument of the scorer."""

    tag: str

    def __call__(self, offset, a):
        _TRACES.append(self.tag)  # runs only while tracing
        return Sweep(**dict(a, centers=a["centers"] + offset))


def test_equal_scorers_share_one_compiled_program():
    """Two scorers with equal (spec, config, sweep model) compile once between them; new belief,
    grid, actions, sweep arguments and q_weights of the same shapes reuse the program, and the
    sweep arguments are data (a new offset gives the results of shifted actions)."""
    model = _CountingSweep("share")
    b0, g0, a0, qw = make_problem(41)
    zero = jnp.zeros(3, jnp.float32)
    first = gm.make_scorer(SPEC, config_for("free_space_and_contact"), sweep_fn=model,
                           sweep_args=(zero,), q_weights=qw)
    jax.block_until_ready(first(b0, g0, a0).gain)
    n_first = _TRACES.count("share")
    assert n_first >= 1
    b1, g1, a1, _ = make_problem(42)
    r1 = first(b1, g1, a1)
    shift = jnp.asarray([0.004, -0.003, 0.002], jnp.float32)
    second = gm.make_scorer(SPEC, config_for("free_space_and_contact"),
                            sweep_fn=_CountingSweep("share"), sweep_args=(shift,),
                            q_weights=qw * 1.5)
    r2 = second(b1, g1, a1)
    jax.block_until_ready((r1.gain, r2.gain))
    assert _TRACES.count("share") == n_first
    # Same program, new data: equal to the unshifted model on shifted actions.
    moved = dict(a1, centers=a1["centers"] + shift)
    want = gm.make_scorer(SPEC, config_for("free_space_and_contact"), sweep_fn=_sweep_fn,
                          sweep_args=(), q_weights=qw * 1.5)(b1, g1, moved)
    np.testing.assert_array_equal(np.asarray(r2.stop_time), np.asarray(want.stop_time))
    np.testing.assert_allclose(np.asarray(r2.gain), np.asarray(want.gain), atol=1e-6)
    assert not np.array_equal(np.asarray(r2.stop_time), np.asarray(r1.stop_time))
    # A different config is a different program.
    third = gm.make_scorer(SPEC, config_for("free_space"), sweep_fn=model, sweep_args=(zero,),
                           q_weights=qw)
    jax.block_until_ready(third(b1, g1, a1).gain)
    assert _TRACES.count("share") > n_first


def test_unhashable_sweep_model_is_refused():
    @dataclasses.dataclass  # not frozen: unhashable
    class Loose:
        def __call__(self, a):
            return Sweep(**a)

    with pytest.raises(ValueError, match="hashable"):
        gm.make_scorer(SPEC, config_for("free_space"), sweep_fn=Loose(), sweep_args=(),
                       q_weights=Q_WEIGHTS[:3])
    with pytest.raises(ValueError, match="sweep_args"):
        gm.make_scorer(SPEC, config_for("free_space"), sweep_fn=_sweep_fn, sweep_args=None,
                       q_weights=Q_WEIGHTS[:3])


def test_is_traced_tells_tracers_from_values():
    """The package's one use of ``jax.core.Tracer``: a JAX release that moves it fails here."""
    from nbpe.gain.checks import _is_traced

    assert not any(_is_traced(x) for x in (3, np.int32(3), np.ones(2), jnp.ones(2)))
    seen = []

    def probe(x):
        seen.append(_is_traced(x))
        return x

    jax.jit(probe)(jnp.ones(2))
    jax.vmap(probe)(jnp.ones(2))
    assert seen == [True, True]
    # The checks it guards: a traced stop time is not range-checked, a concrete one is.
    _, log_odds, actions, _ = make_problem(43)
    one = Sweep(**{k: v[0] for k, v in actions.items()})
    jax.jit(lambda u: gm.swept_cells(one, SPEC, u))(jnp.int32(SIZES["T"] + 5))
    with pytest.raises(ValueError, match="until"):
        gm.swept_cells(one, SPEC, SIZES["T"] + 5)


@pytest.mark.parametrize("measurement", ["free_space", "free_space_and_contact"])
def test_stop_override_with_the_fields_own_rigid_stops_changes_nothing(measurement):
    """``scorer(..., stop=)``: given the stops the fields predict for an all-rigid hand, the
    scores are the same; given other stops, the outcome distribution follows them (a
    hypothesis' stop is the override's, or the table's where that comes first)."""
    belief, log_odds, actions, qw = make_problem(21, L=0)
    config = config_for(measurement)
    scorer = scorer_for(config, len(qw))
    res = scorer(belief, log_odds, actions)
    again = scorer(belief, log_odds, actions, stop=res.stop_time)
    for f in ("gain", "kl", "p_stop", "survival", "impact", "expected_stop"):
        np.testing.assert_allclose(np.asarray(getattr(again, f)), np.asarray(getattr(res, f)),
                                   atol=1e-6, err_msg=f)
    t_n = SIZES["T"]
    never = np.full(np.shape(res.stop_time), t_n, np.int32)
    free = scorer(belief, log_odds, actions, stop=never)
    # Only the table can stop an action now, for every hypothesis at once.
    table = np.asarray(res.stop_time).min(axis=1, initial=t_n)
    got = np.asarray(free.stop_time)
    assert np.all((got == t_n) | (got == got[:, :1]))
    assert np.all(got[:, 0] >= table)
    with pytest.raises(ValueError, match="stop must be"):
        scorer(belief, log_odds, actions, stop=never[:, :2])
