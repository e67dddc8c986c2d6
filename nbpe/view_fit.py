"""Does the object model explain the depth view at the estimate? A guard against confidence in
a model that is not the object.

The loop's evidence is consistent with itself even when the mesh is not the object in front of
the camera: the prior fits the mesh to the view as well as it can, and touches that agree with
that fit make the belief confident. Measured (session 22): an L bracket simulated as its convex
hull (a filled triangle, where the decomposition of the mesh had failed) while the belief
modelled the L ended confident in a pose 11 mm and 180 deg off in 5 of 10 seeds; 14 % of the
object's view points lay over 5 mm from the model at that pose, against at most 2.4 % for
correct models at the prior's estimate (mug, drill, knob cylinder, thin plate, D-shaped puck,
L bracket). So the pose is "known" only while the model explains the view: few of the points
near the estimate lie far from the model's surface there.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial.transform import Rotation

from nbpe.objects import ObjectModel


@dataclasses.dataclass(frozen=True)
class ViewFitCheck:
    """When the view is explained (hashable).

    Attributes:
      tolerance: m, a view point farther than this from the model's surface at the pose is
        "far" (depth noise and a pose within the 5 mm / 5 deg target stay under it).
      max_far_fraction: the view is explained while at most this fraction of the object's
        points are far (measured: correct models 0-2.4 %, the hull-for-L mismatch 14 %).
      min_points: with fewer object points than this the view says nothing either way, and
        counts as explained.
      table_margin: m, points less than this above the table top (z = 0) are the table's.
      search_margin: m, the object's points are those within the model's bounding sphere
        (about its centroid at the pose) grown by this.
    """

    tolerance: float = 0.005
    max_far_fraction: float = 0.08
    min_points: int = 30
    table_margin: float = 0.005
    search_margin: float = 0.01

    def __post_init__(self) -> None:
        for name in ("tolerance", "table_margin", "search_margin"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"ViewFitCheck.{name} must be a positive number (m), got {v!r}")
        if not 0.0 < self.max_far_fraction < 1.0:
            raise ValueError(f"ViewFitCheck.max_far_fraction must lie in (0, 1), got "
                             f"{self.max_far_fraction!r}")
        if not isinstance(self.min_points, int) or self.min_points < 1:
            raise ValueError(f"ViewFitCheck.min_points must be an int >= 1, got "
                             f"{self.min_points!r}")


@dataclasses.dataclass(frozen=True)
class ViewFit:
    """How well the model explains the view at one pose.

    Attributes:
      n_points: the view's points taken as the object's.
      far_fraction: the fraction of them farther than the tolerance from the model's surface.
      median: m, their median distance to it.
      p95: m, the 95th percentile of that distance.
      explained: ``far_fraction <= max_far_fraction``, or too few points to tell.
    """

    n_points: int
    far_fraction: float
    median: float
    p95: float
    explained: bool

    def summary(self) -> str:
        return (f"{100 * self.far_fraction:.1f} % of the object's {self.n_points} view points "
                f"over the tolerance from the model (median {1e3 * self.median:.1f} mm, 95 % "
                f"within {1e3 * self.p95:.1f} mm)")

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def measure_view_fit(points: np.ndarray, pose: np.ndarray, obj: ObjectModel,
                     center: np.ndarray, *, check: ViewFitCheck = ViewFitCheck()) -> ViewFit:
    """Distances from the view's object points to the model's surface at ``pose``.

    Args:
      points: ``[N, 3]`` the view's valid points (m, world frame).
      pose: ``[7]`` the object's pose (position + wxyz quaternion).
      obj: the object model (its ``mesh``, object frame).
      center: ``[3]`` the model's centroid (object frame; ``Symmetry.center``).
      check: the tolerances.
    Returns:
      :class:`ViewFit`. Exact point-to-triangle distances (trimesh), float64, not jitted: run
      once when a stop rule fires and at the end.
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"measure_view_fit: points must be [N, 3], got {pts.shape}")
    pose = np.asarray(pose, np.float64)
    if pose.shape != (7,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"measure_view_fit: pose must be a finite [7], got {pose.shape}")
    q = pose[3:] / np.linalg.norm(pose[3:])
    rot = Rotation.from_quat([q[1], q[2], q[3], q[0]])
    center = np.asarray(center, np.float64)
    radius = float(np.max(np.linalg.norm(obj.mesh.vertices - center, axis=1)))
    c = pose[:3] + rot.apply(center)
    near = (np.all(np.isfinite(pts), axis=1) & (pts[:, 2] > check.table_margin)
            & (np.linalg.norm(pts - c, axis=1) < radius + check.search_margin))
    n = int(near.sum())
    if n == 0:
        return ViewFit(n_points=0, far_fraction=0.0, median=float("nan"), p95=float("nan"),
                       explained=True)
    local = rot.inv().apply(pts[near] - pose[:3])
    _, dist, _ = obj.mesh.nearest.on_surface(local)
    far = float(np.mean(dist > check.tolerance))
    return ViewFit(n_points=n, far_fraction=far, median=float(np.median(dist)),
                   p95=float(np.percentile(dist, 95)),
                   explained=n < check.min_points or far <= check.max_far_fraction)
