"""The view's free space at its pixels (``nbpe.belief.view_space``): the range image against a
loop over the points and scipy's minimum filter, the points in front against a loop with
scipy's rotations, and the geometry of a wall seen head-on (on it, in front of it, behind it,
beside it)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import minimum_filter
from scipy.spatial.transform import Rotation

from nbpe import belief as bm
from nbpe.types import DepthView

CONFIG = bm.ViewFreeSpace(margin=0.006, bin_rad=0.01, spread=1, size=32)


def _wall_view(distance: float = 1.0, n: int = 41, half: float = 0.2) -> DepthView:
    """A wall at ``x = distance`` seen from the origin: ``n x n`` points, every 10th invalid."""
    y, z = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    pts = np.stack([np.full(y.size, distance), y.ravel(), z.ravel()], axis=1)
    valid = np.ones(len(pts), bool)
    valid[::10] = False
    return DepthView(origin=np.zeros(3, np.float32), points=pts.astype(np.float32),
                     normals=np.tile([-1.0, 0.0, 0.0], (len(pts), 1)).astype(np.float32),
                     valid=valid)


def _patch(half: float = 0.03, n: int = 7) -> np.ndarray:
    """An object-frame square patch in its y-z plane, ``[n * n, 3]``."""
    y, z = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    return np.stack([np.zeros(y.size), y.ravel(), z.ravel()], axis=1).astype(np.float32)


def _pose(position, rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    q = Rotation.from_rotvec(rotvec).as_quat()  # xyzw
    return np.r_[position, q[3], q[:3]].astype(np.float32)


def _bin(image, x, config):
    v = x - np.asarray(image.origin, np.float64)
    local = v @ np.asarray(image.axes, np.float64).T
    if local[2] <= 1e-6:
        return None
    i = int(np.floor(local[0] / local[2] / config.bin_rad + config.size / 2))
    j = int(np.floor(local[1] / local[2] / config.bin_rad + config.size / 2))
    return (i, j) if 0 <= i < config.size and 0 <= j < config.size else None


def test_range_image_is_the_nearest_range_per_bin_then_the_least_around():
    rng = np.random.default_rng(0)
    view = _wall_view()
    pts = np.asarray(view.points).copy()
    pts[:, 0] += rng.uniform(-0.05, 0.05, len(pts))  # a rough wall
    view = DepthView(origin=view.origin, points=pts, normals=view.normals, valid=view.valid)
    image = bm.range_image(view, np.asarray([1.0, 0.0, 0.0], np.float32), CONFIG)
    np.testing.assert_allclose(np.asarray(image.axes)[2], [1.0, 0.0, 0.0], atol=1e-6)
    raw = np.full((CONFIG.size, CONFIG.size), np.inf)
    for p, ok in zip(pts, np.asarray(view.valid), strict=True):
        b = _bin(image, p.astype(np.float64), CONFIG)
        if ok and b is not None:
            raw[b] = min(raw[b], float(np.linalg.norm(p)))
    want = minimum_filter(raw, size=2 * CONFIG.spread + 1, mode="constant", cval=np.inf)
    got = np.asarray(image.ranges)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_points_in_front_match_a_loop(seed):
    rng = np.random.default_rng(seed)
    view = _wall_view()
    image = bm.range_image(view, np.asarray([1.0, 0.0, 0.0], np.float32), CONFIG)
    patch = _patch()
    poses = np.stack([_pose([rng.uniform(0.9, 1.1), *rng.uniform(-0.15, 0.15, 2)],
                            rng.normal(scale=0.5, size=3)) for _ in range(12)])
    got = np.asarray(bm.points_in_front(image, poses, patch, CONFIG))
    ranges = np.asarray(image.ranges)
    want = []
    for pose in poses:
        rot = Rotation.from_quat(np.r_[pose[4:], pose[3]])
        count = 0
        for x in rot.apply(patch) + pose[:3]:
            b = _bin(image, x, CONFIG)
            if b is not None and np.isfinite(ranges[b]) and \
                    np.linalg.norm(x) < ranges[b] - CONFIG.margin:
                count += 1
        want.append(count)
    np.testing.assert_array_equal(got, want)
    assert 0 < got.max() and got.min() < len(patch)  # the poses exercise both sides


def test_a_wall_seen_head_on():
    view = _wall_view()
    image = bm.range_image(view, np.asarray([1.0, 0.0, 0.0], np.float32), CONFIG)
    patch = _patch()
    poses = np.stack([_pose([1.0, 0.0, 0.0]),      # on the wall: what the camera saw
                      _pose([0.97, 0.0, 0.0]),     # 3 cm in front: in the seen free space
                      _pose([1.10, 0.0, 0.0]),     # behind it: hidden, not contradicted
                      _pose([0.97, 2.0, 0.0])])    # far to the side: outside the image
    count = np.asarray(bm.points_in_front(image, poses, patch, CONFIG))
    assert count[0] == 0 and count[2] == 0 and count[3] == 0
    assert count[1] == len(patch)
    b = bm.make_belief(poses, np.zeros(4), _surface(patch), _spec())
    out = bm.reweight_by_view(b, image, patch, CONFIG)
    lw = np.asarray(out.log_w)
    np.testing.assert_allclose(np.exp(lw).sum(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(lw[0] - lw[1], CONFIG.nats * len(patch), rtol=1e-5)
    np.testing.assert_allclose(lw[0], lw[2], atol=1e-6)
    dead = bm.reweight_by_view(type(b)(poses=b.poses, log_w=np.full(4, -np.inf, np.float32),
                                       cells=b.cells, normals=b.normals), image, patch, CONFIG)
    assert np.all(np.asarray(dead.log_w) == -np.inf)


def _surface(points: np.ndarray):
    from nbpe.types import SurfaceModel

    return SurfaceModel(points=points, normals=np.tile([-1.0, 0.0, 0.0], (len(points), 1)))


def _spec():
    from nbpe.occupancy import GridSpec

    return GridSpec(lower=(0.8, -0.3, -0.3), cell=0.02, shape=(20, 30, 30))


def test_config_is_checked():
    for bad in (dict(margin=0.0), dict(bin_rad=-1.0), dict(nats=float("nan")), dict(spread=-1),
                dict(size=4), dict(size=True)):
        with pytest.raises(ValueError, match="ViewFreeSpace"):
            bm.ViewFreeSpace(**bad)
    with pytest.raises(ValueError, match="ViewFreeSpace"):
        bm.reweight_by_view(None, None, None, config="no")
    image = bm.range_image(_wall_view(), np.asarray([1.0, 0.0, 0.0], np.float32), CONFIG)
    with pytest.raises(ValueError, match="image must be"):
        bm.reweight_by_view(None, None, _patch(), CONFIG)
    with pytest.raises(ValueError, match="points must be"):
        bm.reweight_by_view(None, image, _patch()[:, :2], CONFIG)
