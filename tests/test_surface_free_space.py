"""The update's free space tested at each hypothesis' surface (``update_belief(points=...)``,
``EpisodeConfig.free_space_test = "surface"``) against a brute-force loop over hypotheses,
cells, points, spheres and timesteps, plus the case that motivates it: a sphere that covers a
cell's centre but not the surface in that cell."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from nbpe import belief as belief_mod
from nbpe import gain as gm
from nbpe import se3
from nbpe.episode import EpisodeConfig
from nbpe.occupancy import GridSpec, SensorModel, swept_log_odds
from nbpe.types import SurfaceModel, Sweep

SPEC = GridSpec(lower=(0.0, 0.0, 0.0), cell=0.01, shape=(6, 5, 4))
CONFIG = gm.GainConfig(measurement="free_space", sensor=SensorModel(beta=0.05), max_radius=0.02)


def _problem(seed: int, h: int = 6, p: int = 40, t: int = 9, s: int = 5):
    rng = np.random.default_rng(seed)
    upper = np.asarray(SPEC.upper)
    pos = rng.uniform(0.015, upper - 0.015, size=(h, 3))
    quat = np.asarray(se3.random_quat(jnp.asarray(np.array([0, seed], np.uint32)), (h,)))
    poses = np.concatenate([pos, quat], axis=1).astype(np.float32)
    pts = rng.uniform(-0.012, 0.012, size=(p, 3)).astype(np.float32)
    nrm = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    surface = SurfaceModel(points=jnp.asarray(pts), normals=jnp.asarray(nrm))
    log_w = rng.normal(size=h).astype(np.float32)
    b = belief_mod.make_belief(jnp.asarray(poses), jnp.asarray(log_w), surface, SPEC)
    start = rng.uniform([-0.02, 0.0, 0.0], [0.0, upper[1], upper[2]], size=(1, s, 3))
    steps = np.asarray([(upper[0] + 0.02) / t, 0, 0]) + rng.normal(scale=0.003, size=(t, s, 3))
    steps[0] = 0.0
    sweep = Sweep(centers=jnp.asarray(start + np.cumsum(steps, axis=0), jnp.float32),
                  radii=jnp.asarray(rng.uniform(0.004, 0.012, size=s), jnp.float32),
                  rigid=jnp.asarray(rng.random(s) < 0.6), link=jnp.zeros((s,), jnp.int32),
                  contact_jac=jnp.zeros((t, 1, 3, 2), jnp.float32),
                  compliance=jnp.eye(2, dtype=jnp.float32))
    log_odds = jnp.asarray(rng.uniform(-2.0, 2.0, size=SPEC.num_cells), jnp.float32)
    return b, pts, sweep, log_odds


def _reference(b, pts, sweep, log_odds, tau, config):
    """float64 loops: a cell of hypothesis i is swept before ``tau`` when one of i's points in
    that cell lies within a counted sphere at some ``t < tau``; each swept cell adds its
    log-ratio once (eq. 3), then the weights are normalised."""
    lo = np.asarray(log_odds, np.float64)
    swept = np.asarray(swept_log_odds(jnp.asarray(log_odds), config.sensor), np.float64)
    llr = -np.logaddexp(0, -swept) + np.logaddexp(0, -lo)
    poses = np.asarray(b.poses, np.float64)
    centers = np.asarray(sweep.centers, np.float64)
    radii = np.asarray(sweep.radii, np.float64)
    rigid = np.asarray(sweep.rigid)
    counted = rigid if config.free_space_from == "rigid" else np.ones_like(rigid)
    lw = np.asarray(b.log_w, np.float64).copy()
    for i in range(len(poses)):
        world = np.asarray(se3.pose_apply(jnp.asarray(poses[i], jnp.float32),
                                          jnp.asarray(pts)), np.float64)
        own = np.asarray(SPEC.flat_index(jnp.asarray(world, jnp.float32)))
        total = 0.0
        for cell in sorted(set(own[own >= 0].tolist())):
            hit = False
            for k in np.flatnonzero(own == cell):
                for t in range(tau):
                    for j in range(len(radii)):
                        if counted[j] and radii[j] > 0 and \
                                np.linalg.norm(world[k] - centers[t, j]) <= radii[j]:
                            hit = True
            total += llr[cell] if hit else 0.0
        lw[i] += total
    return lw - np.logaddexp.reduce(lw)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("free_space_from", ["rigid", "all"])
def test_surface_update_matches_brute_force(seed, free_space_from):
    b, pts, sweep, log_odds = _problem(seed)
    config = dataclasses.replace(CONFIG, free_space_from=free_space_from)
    t_n = int(sweep.centers.shape[0])
    cells_only = None
    for tau in (0, 3, t_n):
        new_b, grid = gm.update_belief(b, log_odds, sweep, tau, SPEC, config, points=pts)
        want = _reference(b, pts, sweep, log_odds, tau, config)
        np.testing.assert_allclose(np.asarray(new_b.log_w), want, atol=2e-5)
        # The grid is the cell test's either way.
        _, grid_cells = gm.update_belief(b, log_odds, sweep, tau, SPEC, config)
        np.testing.assert_array_equal(np.asarray(grid), np.asarray(grid_cells))
        if tau == t_n:
            cells_only = gm.update_belief(b, log_odds, sweep, tau, SPEC, config)[0]
    # The sweep crosses the grid: the two tests differ somewhere on these problems.
    assert not np.allclose(np.asarray(cells_only.log_w), np.asarray(new_b.log_w), atol=1e-4)
    w = np.exp(np.asarray(new_b.log_w, np.float64))
    assert np.isclose(w.sum(), 1.0, atol=1e-5) and np.all(np.isfinite(np.asarray(new_b.log_w)))


def test_sphere_over_the_cell_centre_but_not_the_surface():
    """One hypothesis' only point sits 4.5 mm from its cell's centre, a sphere of radius 3 mm
    sits on that centre: the cell test frees the cell under the hypothesis, the surface test
    does not; a second hypothesis with its point at the centre is freed by both."""
    centre = np.asarray(SPEC.cell_center(jnp.asarray([2, 2, 1])), np.float32)
    pts = np.zeros((1, 3), np.float32)
    surface = SurfaceModel(points=jnp.asarray(pts), normals=jnp.asarray([[0.0, 0.0, 1.0]]))
    poses = np.asarray([[*(centre + [0.0045, 0.0, 0.0]), 1, 0, 0, 0],
                        [*centre, 1, 0, 0, 0]], np.float32)
    b = belief_mod.make_belief(jnp.asarray(poses), jnp.zeros(2), surface, SPEC)
    assert int(b.cells[0, 0]) == int(b.cells[1, 0])  # the same cell
    sweep = Sweep(centers=jnp.asarray(np.tile(centre, (2, 1, 1))),
                  radii=jnp.asarray([0.003], jnp.float32), rigid=jnp.asarray([True]),
                  link=jnp.zeros((1,), jnp.int32), contact_jac=jnp.zeros((2, 1, 3, 2)),
                  compliance=jnp.eye(2))
    log_odds = jnp.full((SPEC.num_cells,), 1.0, jnp.float32)  # believed occupied
    cells_b, _ = gm.update_belief(b, log_odds, sweep, 2, SPEC, CONFIG)
    surf_b, _ = gm.update_belief(b, log_odds, sweep, 2, SPEC, CONFIG, points=pts)
    np.testing.assert_allclose(np.asarray(cells_b.log_w), np.log([0.5, 0.5]), atol=1e-6)
    # Only the hypothesis whose surface was swept loses, by the cell's eq. 3 ratio.
    lo = 1.0
    swept = float(swept_log_odds(jnp.asarray([lo]), CONFIG.sensor)[0])
    llr = -np.logaddexp(0, -swept) + np.logaddexp(0, -lo)
    assert llr < -0.5
    lw = np.asarray(surf_b.log_w, np.float64)
    np.testing.assert_allclose(lw[1] - lw[0], llr, atol=1e-5)


def test_bad_points_and_config_are_refused():
    b, pts, sweep, log_odds = _problem(0)
    with pytest.raises(ValueError, match="points must be"):
        gm.update_belief(b, log_odds, sweep, 2, SPEC, CONFIG, points=pts[:-1])
    with pytest.raises(ValueError, match="free_space_test"):
        EpisodeConfig(free_space_test="centres")
