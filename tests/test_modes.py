"""The belief's modes (``nbpe.belief.mode_labels``) and the scorer's expected information about
them (``GainResult.mode_gain``, ``GainConfig.mode_weight``): brute-force loops over the tiny
problems of ``test_gain``, the chain rule's bound ``I(mode; y) <= I(pose; y)``, and the modes
of poses built to be apart or alike modulo a symmetry (scipy's rotations as the reference)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_gain import GAIN_TOL, SPEC, Reference, config_for, make_problem, scorer_for

from nbpe import belief as bm
from nbpe import gain as gm
from nbpe import se3

NO_SYMMETRY = se3.Symmetry(quats=np.asarray([[1.0, 0.0, 0.0, 0.0]]), axis=None,
                           center=np.zeros(3), tol=0.0, residuals=np.zeros(1))


def _one_hot(labels: np.ndarray, m: int) -> np.ndarray:
    return np.eye(m, dtype=np.float32)[labels]


def _mode_gain_loops(ref_out: dict, log_w: np.ndarray, labels: np.ndarray, m: int) -> np.ndarray:
    """``[A]`` sum_tau p(tau) sum_m W'_m(tau) log(W'_m(tau) / W_m), one loop at a time."""
    w = np.exp(log_w)
    out = []
    for a in range(ref_out["log_post"].shape[0]):
        total = 0.0
        for tau in range(ref_out["log_post"].shape[2]):
            kl = 0.0
            for k in range(m):
                before = sum(w[h] for h in range(len(w)) if labels[h] == k)
                after = sum(np.exp(ref_out["log_post"][a, h, tau]) for h in range(len(w))
                            if labels[h] == k)
                if after > 0:
                    kl += after * np.log(after / before)
            total += ref_out["p_outcome"][a, tau] * kl
        out.append(total)
    return np.asarray(out)


@pytest.mark.parametrize(("measurement", "seed"), [("free_space", 0),
                                                   ("free_space_and_contact", 1)])
def test_mode_gain_matches_brute_force(measurement, seed):
    belief, log_odds, actions, qw = make_problem(seed)
    h = int(belief.log_w.shape[0])
    labels = np.random.default_rng(seed).integers(0, 3, size=h)
    config = config_for(measurement)
    res = scorer_for(config)(belief, log_odds, actions, modes=_one_hot(labels, 4))
    ref = Reference(SPEC, belief, log_odds, actions, qw, config)
    want = _mode_gain_loops(ref.score(), np.asarray(belief.log_w, np.float64), labels, 4)
    np.testing.assert_allclose(np.asarray(res.mode_gain), want, atol=GAIN_TOL, rtol=GAIN_TOL)
    assert want.max() > 1e-3  # the problem tells some modes apart


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_mode_gain_is_bounded_by_the_gain(seed):
    """I(mode; y) is non-negative, at most I(pose; y), zero for one mode and equal to it when
    every hypothesis is its own mode."""
    belief, log_odds, actions, _ = make_problem(seed)
    h = int(belief.log_w.shape[0])
    scorer = scorer_for(config_for("free_space_and_contact"))
    labels = np.random.default_rng(seed).integers(0, 2, size=h)
    res = scorer(belief, log_odds, actions, modes=_one_hot(labels, h))
    gain, mode = np.asarray(res.gain), np.asarray(res.mode_gain)
    assert np.all(mode >= 0) and np.all(mode <= gain + 1e-5)
    one = scorer(belief, log_odds, actions, modes=_one_hot(np.zeros(h, int), h))
    np.testing.assert_allclose(np.asarray(one.mode_gain), 0.0, atol=1e-6)
    own = scorer(belief, log_odds, actions, modes=_one_hot(np.arange(h), h))
    np.testing.assert_allclose(np.asarray(own.mode_gain), gain, atol=1e-5, rtol=1e-4)
    without = scorer(belief, log_odds, actions)
    np.testing.assert_array_equal(np.asarray(without.mode_gain), 0.0)
    np.testing.assert_array_equal(np.asarray(without.gain), gain)


def test_mode_weight_adds_the_mode_gain_to_the_score():
    belief, log_odds, actions, _ = make_problem(1)
    h = int(belief.log_w.shape[0])
    modes = _one_hot(np.random.default_rng(1).integers(0, 3, size=h), 4)
    res = scorer_for(config_for("free_space_and_contact", mode_weight=2.0))(
        belief, log_odds, actions, modes=modes)
    valid = np.asarray(res.valid)
    want = np.asarray(res.gain) + 2.0 * np.asarray(res.mode_gain)
    np.testing.assert_allclose(np.asarray(res.score)[valid], want[valid], rtol=1e-6)
    assert int(res.best) == int(np.argmax(np.where(valid, want, -np.inf)))


def test_modes_argument_is_checked():
    belief, log_odds, actions, _ = make_problem(0)
    h = int(belief.log_w.shape[0])
    scorer = scorer_for(config_for("free_space"))
    with pytest.raises(ValueError, match="modes must be"):
        scorer(belief, log_odds, actions, modes=np.ones((h + 1, 2), np.float32))
    with pytest.raises(ValueError, match="modes must be"):
        scorer(belief, log_odds, actions, modes=np.ones((h, 2), np.float32))
    with pytest.raises(ValueError, match="mode_weight"):
        gm.GainConfig(mode_weight=-1.0)
    with pytest.raises(ValueError, match="weight"):
        gm.ModePlanning(weight=0.0)


# ------------------------------------------------------------------------------- mode labels


def _poses(rotvecs_deg, positions) -> np.ndarray:
    q = Rotation.from_rotvec(np.radians(np.asarray(rotvecs_deg, float))).as_quat()  # xyzw
    return np.concatenate([np.asarray(positions, float), q[:, [3, 0, 1, 2]]], axis=1)


def test_mode_labels_split_far_poses_and_join_near_ones():
    rng = np.random.default_rng(0)
    n = 12
    jitter = rng.normal(scale=2.0, size=(n, 3))  # deg
    flip = np.tile([180.0, 0.0, 0.0], (n, 1))
    rot = np.concatenate([jitter, flip + jitter * 0.5], axis=0)
    pos = rng.normal(scale=0.001, size=(2 * n, 3))
    poses = _poses(rot, pos)
    log_w = np.log(np.r_[np.full(n, 0.6 / n), np.full(n, 0.4 / n)])
    modes = bm.mode_labels(poses, log_w, NO_SYMMETRY)
    np.testing.assert_array_equal(modes.labels, np.r_[np.zeros(n, int), np.ones(n, int)])
    np.testing.assert_allclose(modes.mass, [0.6, 0.4], atol=1e-9)
    # The heaviest hypothesis begins mode 0.
    np.testing.assert_allclose(modes.first[0], poses[int(np.argmax(log_w))], atol=1e-6)
    # Modulo a symmetry that maps the flip onto the identity, they are one mode.
    flip_sym = se3.Symmetry(quats=np.asarray([[1.0, 0, 0, 0], [0.0, 1.0, 0, 0]]), axis=None,
                            center=np.zeros(3), tol=0.0, residuals=np.zeros(2))
    joined = bm.mode_labels(poses, log_w, flip_sym)
    np.testing.assert_array_equal(joined.labels, 0)
    # A shift by more than the position bound splits too.
    shifted = poses.copy()
    shifted[n:, :3] = poses[:n, :3] + np.asarray([0.03, 0.0, 0.0])
    shifted[n:, 3:] = poses[:n, 3:]
    apart = bm.mode_labels(shifted, log_w, NO_SYMMETRY)
    assert set(apart.labels[n:]) == {1} and set(apart.labels[:n]) == {0}


def test_mode_labels_respect_max_modes_and_a_given_first_pose():
    turns = np.arange(6) * 60.0  # six poses 60 deg apart about z
    poses = _poses(np.stack([np.zeros(6), np.zeros(6), turns], axis=1), np.zeros((6, 3)))
    log_w = np.log(np.asarray([0.3, 0.25, 0.2, 0.1, 0.1, 0.05]))
    full = bm.mode_labels(poses, log_w, NO_SYMMETRY)
    np.testing.assert_array_equal(full.labels, np.arange(6))
    capped = bm.mode_labels(poses, log_w, NO_SYMMETRY, bm.ModeSplit(max_modes=3))
    assert capped.first.shape == (3, 7) and set(capped.labels) <= {0, 1, 2}
    # Each of the poses left over joins its nearest mode: 180 deg (index 3) is 60 deg from
    # 120 deg (mode 2), 240 deg from 0; 300 deg (index 5) is 60 deg from 0 deg.
    assert capped.labels[3] == 2 and capped.labels[5] == 0
    np.testing.assert_allclose(capped.mass.sum(), 1.0)
    np.testing.assert_allclose(capped.mass_of(log_w), capped.mass)
    given = bm.mode_labels(poses, log_w, NO_SYMMETRY, first=poses[4])
    assert given.labels[4] == 0 and given.labels[0] == 1
    one_hot = capped.one_hot(5)
    assert one_hot.shape == (6, 5) and np.all(one_hot.sum(1) == 1)
    with pytest.raises(ValueError, match="do not fit"):
        full.one_hot(4)


def test_realised_mode_gain():
    assert bm.mode_gain([0.5, 0.5], [0.5, 0.5]) == pytest.approx(0.0)
    assert bm.mode_gain([1.0, 0.0], [0.5, 0.5]) == pytest.approx(np.log(2.0))
    assert bm.mode_gain([0.0, 0.0], [0.5, 0.5]) == 0.0


def test_mode_split_is_checked():
    for bad in (dict(separation_deg=0.0), dict(separation=-1.0), dict(max_modes=0),
                dict(max_modes=True)):
        with pytest.raises(ValueError, match="ModeSplit"):
            bm.ModeSplit(**bad)
    with pytest.raises(ValueError, match="poses must be"):
        bm.mode_labels(np.zeros((3, 6)), np.zeros(3), NO_SYMMETRY)
