"""Settling the reported pose on the table: against trimesh's stable poses and geometry."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from _tiny import GROUP, TINY_SIZES
from scipy.spatial.transform import Rotation

from nbpe import objects, resting

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)

NAMES = ("mug", "bottle", "box", "bowl", "drill")
TABLE_Z = 0.0


def _pose(rot: Rotation, pos) -> np.ndarray:
    x, y, z, w = rot.as_quat()
    return np.array([*pos, w, x, y, z], np.float64)


def _rot(pose: np.ndarray) -> Rotation:
    w, x, y, z = pose[3:7]
    return Rotation.from_quat([x, y, z, w])


def _lowest(mesh: trimesh.Trimesh, pose: np.ndarray) -> float:
    return float(np.min(_rot(pose).apply(np.array(mesh.vertices)) + pose[:3], axis=0)[2])


def _up_in_body(pose: np.ndarray) -> np.ndarray:
    return _rot(pose).inv().apply([0.0, 0.0, 1.0])


def _resting(mesh: trimesh.Trimesh, k: int, yaw_deg: float, xy) -> np.ndarray:
    """trimesh's ``k``-th stable pose of ``mesh``, turned about the vertical, moved to ``xy``."""
    transforms, _ = trimesh.poses.compute_stable_poses(mesh)
    t = transforms[k]
    rot = Rotation.from_euler("z", yaw_deg, degrees=True) * Rotation.from_matrix(t[:3, :3])
    pos = Rotation.from_euler("z", yaw_deg, degrees=True).apply(t[:3, 3]) + [*xy, TABLE_Z]
    return _pose(rot, pos)


@pytest.mark.parametrize("name", NAMES)
def test_trimesh_stable_poses_are_left_as_they_are(name: str) -> None:
    """A pose trimesh says rests on the table is already settled: no tilt, no gap, and
    settling it again changes nothing."""
    mesh = objects.load_object(name).mesh
    rng = np.random.default_rng(1)
    for k in range(min(3, len(resting.resting_downs(mesh)))):
        pose = _resting(mesh, k, rng.uniform(-180, 180), rng.uniform(-0.1, 0.1, 2))
        out = resting.settle_pose(pose, mesh, table_z=TABLE_Z)
        assert out.settled and out.tilt_deg == pytest.approx(0.0, abs=1e-4)
        assert out.gap == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_allclose(out.pose[:3], pose[:3], atol=1e-9)
        assert abs(float(np.dot(out.pose[3:], pose[3:]))) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_a_tilted_estimate_is_set_upright_on_the_table(name: str) -> None:
    """Tilted by up to 8 deg about a random horizontal axis, shifted by up to 5 mm: the
    settled pose is upright again (the world's vertical in its frame is the rest's), its
    mesh touches the table top, its centroid keeps its horizontal place and the turn about
    the vertical is kept to within the tilt's own coupling."""
    mesh = objects.load_object(name).mesh
    rng = np.random.default_rng(2)
    for _ in range(6):
        true = _resting(mesh, 0, rng.uniform(-180, 180), rng.uniform(-0.1, 0.1, 2))
        axis = np.array([*rng.normal(size=2), 0.0])
        tilt_deg = rng.uniform(0.5, 8.0)
        tilt = Rotation.from_rotvec(np.radians(tilt_deg) * axis / np.linalg.norm(axis))
        est = _pose(tilt * _rot(true), true[:3] + rng.uniform(-0.005, 0.005, 3))
        out = resting.settle_pose(est, mesh, table_z=TABLE_Z)
        assert out.settled and out.why is None
        assert out.tilt_deg == pytest.approx(tilt_deg, abs=1e-6)
        up = np.clip(np.dot(_up_in_body(out.pose), _up_in_body(true)), -1, 1)
        assert np.degrees(np.arccos(up)) < 1e-5
        assert _lowest(mesh, out.pose) == pytest.approx(TABLE_Z, abs=1e-9)
        centroid = np.array(mesh.centroid)
        c_est = _rot(est).apply(centroid) + est[:3]
        c_out = _rot(out.pose).apply(centroid) + out.pose[:3]
        np.testing.assert_allclose(c_out[:2], c_est[:2], atol=1e-9)
        turn = (_rot(out.pose) * _rot(true).inv()).magnitude()
        assert np.degrees(turn) < 0.5 * tilt_deg + 1e-6


def test_poses_far_from_every_rest_or_from_the_table_are_left_as_they_are() -> None:
    mesh = objects.load_object("box").mesh
    upright = _resting(mesh, 0, 0.0, (0.0, 0.0))
    tilted = _pose(Rotation.from_euler("x", 30, degrees=True) * _rot(upright), upright[:3])
    out = resting.settle_pose(tilted, mesh, table_z=TABLE_Z)
    assert not out.settled and "stable orientation" in out.why
    np.testing.assert_array_equal(out.pose, tilted)
    lifted = upright + np.array([0, 0, 0.03, 0, 0, 0, 0])
    out = resting.settle_pose(lifted, mesh, table_z=TABLE_Z)
    assert not out.settled and "table top" in out.why and out.gap == pytest.approx(0.03)
    # The same pose on a table 3 cm higher rests on it.
    assert resting.settle_pose(lifted, mesh, table_z=0.03).settled


def test_resting_downs_are_unit_and_include_the_base() -> None:
    downs = resting.resting_downs(objects.load_object("mug").mesh)
    np.testing.assert_allclose(np.linalg.norm(downs, axis=1), 1.0, atol=1e-9)
    assert np.max(downs @ [0.0, 0.0, -1.0]) == pytest.approx(1.0, abs=1e-6)  # standing on its base


@pytest.mark.parametrize("kwargs", [dict(max_tilt_deg=0.0), dict(max_tilt_deg=91.0),
                                    dict(max_gap=0.0), dict(min_probability=1.0)])
def test_bad_settings_are_refused(kwargs) -> None:
    with pytest.raises(ValueError):
        resting.RestConfig(**kwargs)


def test_bad_poses_are_refused() -> None:
    mesh = objects.load_object("box").mesh
    with pytest.raises(ValueError, match="7 finite"):
        resting.settle_pose(np.zeros(6), mesh, table_z=0.0)
    with pytest.raises(ValueError, match="table_z"):
        resting.settle_pose(np.array([0, 0, 0, 1.0, 0, 0, 0]), mesh, table_z=float("nan"))


@pytest.mark.parametrize("flag, want", [([], None), (["--rest"], True), (["--no-rest"], False)])
def test_run_flags_set_episode_rest(flag, want) -> None:
    """``nbpe run --rest / --no-rest`` switch ``EpisodeConfig.rest``; neither keeps the
    default."""
    from nbpe import cli, episode

    plan = cli._check_run(cli._parser().parse_args(["run", *flag]))
    default = episode.EpisodeConfig().rest is not None
    assert (plan.config.rest is not None) == (default if want is None else want)


def test_settle_poses_is_settle_pose_row_by_row() -> None:
    mesh = objects.load_object("mug").mesh
    rng = np.random.default_rng(5)
    rows = []
    for k in range(12):
        true = _resting(mesh, 0, rng.uniform(-180, 180), rng.uniform(-0.1, 0.1, 2))
        axis = np.array([*rng.normal(size=2), 0.0])
        tilt = Rotation.from_rotvec(np.radians(rng.uniform(0, 20)) * axis / np.linalg.norm(axis))
        rows.append(_pose(tilt * _rot(true), true[:3] + [0, 0, 0.02 * (k % 4 == 0)]))
    poses = np.array(rows)
    out, moved = resting.settle_poses(poses, mesh, table_z=TABLE_Z)
    singles = [resting.settle_pose(p, mesh, table_z=TABLE_Z) for p in poses]
    np.testing.assert_allclose(out, np.array([s.pose for s in singles]), atol=1e-12)
    np.testing.assert_array_equal(moved, [s.settled for s in singles])
    assert 0 < moved.sum() < len(poses)  # some settled, some left (tilt or lifted)


def test_prior_hypotheses_are_settled_with_rest_hypotheses() -> None:
    """``RestConfig(hypotheses=True)``: every chain pose of the prior is at rest on the table
    (no tilt from its nearest stable face, its mesh on the table top) unless it was too far
    from any rest to be settled."""
    from nbpe import episode, pipeline
    from nbpe.scene import default_scene

    cfg = episode.auto_config(backend="cpu", **TINY_SIZES, max_actions=1,
                              rest=resting.RestConfig(hypotheses=True))
    pipe = pipeline.Pipeline.from_scene(default_scene(), cfg, seed=0)
    k_view, k_prior, _, _ = episode.episode_keys(0)
    view = pipe.capture(pipe.world.new_data(), key=k_view)
    log_odds, _ = pipe.integrate(view)
    poses = np.asarray(pipe.prior_stages(view, log_odds, key=k_prior).sample.poses, np.float64)
    mesh = pipe.world.shapes[0].mesh
    again = [resting.settle_pose(p, mesh, table_z=0.0) for p in poses]
    settled = [a for a in again if a.tilt_deg < 1e-3]
    assert len(settled) >= len(poses) // 2
    for a, p in zip(again, poses, strict=True):
        if a.tilt_deg < 1e-3:
            assert _lowest(mesh, p) == pytest.approx(0.0, abs=1e-5)  # float32 poses
        else:
            assert a.tilt_deg >= 10.0 - 1e-3 or abs(a.gap) > 0.01 - 1e-6
