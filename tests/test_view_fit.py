"""nbpe.view_fit: the distance of the view's object points to the model at a pose, against the
analytic distance to a box, and the "explained" verdict."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from nbpe import view_fit as vf  # the module (nbpe.view_fit)
from nbpe.objects import ObjectModel

HALF = np.array([0.04, 0.03, 0.025])  # the box's half extents (m); its base on the table
CENTER = np.array([0.0, 0.0, 0.025])  # its centroid in the object frame


def _box() -> ObjectModel:
    mesh = trimesh.creation.box(extents=2 * HALF)
    mesh.apply_translation(CENTER)
    return ObjectModel(name="box", mesh=mesh, parts=(mesh,), mass=0.2)


def _box_distance(local: np.ndarray) -> np.ndarray:
    """Unsigned distance (m) from object-frame points to the box's surface, analytically."""
    q = np.abs(local - CENTER) - HALF
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(np.max(q, axis=1), 0.0)
    return np.where(np.any(q > 0, axis=1), outside, -inside)


def _pose(xyz, yaw_deg) -> np.ndarray:
    x, y, z, w = Rotation.from_euler("z", yaw_deg, degrees=True).as_quat()
    return np.array([*xyz, w, x, y, z])


def _view_points(pose: np.ndarray, n: int = 400, seed: int = 0) -> np.ndarray:
    """Points on the box's faces other than the base, placed by ``pose`` (world)."""
    mesh = _box().mesh
    pts, faces = trimesh.sample.sample_surface(mesh, 4 * n, seed=seed)
    pts = pts[mesh.face_normals[faces][:, 2] > -0.5][:n]
    q = pose[3:]
    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).apply(pts) + pose[:3]


@pytest.mark.parametrize("yaw", [0.0, 37.0])
def test_distances_match_the_analytic_box_distance(yaw):
    true = _pose([0.1, -0.05, 0.0], yaw)
    pts = _view_points(true)
    off = _pose([0.1 + 0.008, -0.05, 0.0], yaw + 6.0)  # 8 mm and 6 deg away
    check = vf.ViewFitCheck()
    obj = pts[pts[:, 2] > check.table_margin]  # the rest is the table's (its top is z = 0)
    q = off[3:]
    local = Rotation.from_quat([q[1], q[2], q[3], q[0]]).inv().apply(obj - off[:3])
    d = _box_distance(local)
    fit = vf.measure_view_fit(pts, off, _box(), CENTER)
    assert 0 < fit.n_points == len(obj) < len(pts)
    assert fit.far_fraction == pytest.approx(np.mean(d > check.tolerance), abs=1e-12)
    assert fit.median == pytest.approx(np.median(d), abs=1e-7)
    assert fit.p95 == pytest.approx(np.percentile(d, 95), abs=1e-7)


def test_the_true_pose_explains_the_view_and_a_wrong_model_does_not():
    true = _pose([0.0, 0.0, 0.0], 20.0)
    pts = _view_points(true)
    at_truth = vf.measure_view_fit(pts, true, _box(), CENTER)
    assert at_truth.explained and at_truth.far_fraction == 0.0 and at_truth.p95 < 1e-6
    # The view of a box 2 cm longer than the model (the model is not the object).
    long = trimesh.creation.box(extents=2 * HALF + [0.02, 0.0, 0.0])
    long.apply_translation(CENTER)
    pts_long, faces = trimesh.sample.sample_surface(long, 1600, seed=1)
    pts_long = pts_long[long.face_normals[faces][:, 2] > -0.5][:400]
    fit = vf.measure_view_fit(pts_long, _pose([0, 0, 0], 0.0), _box(), CENTER)
    assert not fit.explained and fit.far_fraction > vf.ViewFitCheck().max_far_fraction
    assert "view points" in fit.summary() and set(fit.as_dict()) == {
        "n_points", "far_fraction", "median", "p95", "explained"}


def test_table_and_distant_points_are_not_the_objects_and_few_points_tell_nothing():
    true = _pose([0.0, 0.0, 0.0], 0.0)
    pts = _view_points(true)
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-0.2, 0.2, (300, 2)), np.full(300, 0.001)]
    far_away = rng.uniform(0.3, 0.5, (300, 3))
    fit = vf.measure_view_fit(np.vstack([pts, table, far_away, [[np.nan, 0, 0.1]]]), true, _box(),
                      CENTER)
    assert fit.n_points == int(np.sum(pts[:, 2] > 0.005)) and fit.explained
    # 2 cm off, but 5 points only.
    few = vf.measure_view_fit(pts[:5] + [0.0, 0.0, 0.02], true, _box(), CENTER)
    assert few.n_points == 5 and few.far_fraction > 0 and few.explained
    none = vf.measure_view_fit(far_away, true, _box(), CENTER)
    assert none.n_points == 0 and none.explained


@pytest.mark.parametrize("kw", [dict(tolerance=0.0), dict(max_far_fraction=1.0),
                                dict(min_points=0), dict(search_margin=-1.0)])
def test_bad_settings_are_rejected(kw):
    with pytest.raises(ValueError, match="ViewFitCheck"):
        vf.ViewFitCheck(**kw)


def test_bad_pose_and_points_are_rejected():
    with pytest.raises(ValueError, match="pose"):
        vf.measure_view_fit(np.zeros((3, 3)), np.zeros(6), _box(), CENTER)
    with pytest.raises(ValueError, match="points"):
        vf.measure_view_fit(np.zeros(9), _pose([0, 0, 0], 0.0), _box(), CENTER)
