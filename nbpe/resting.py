"""The reported pose settled on the table: an object at rest stands on one of its stable faces.

The belief's hypotheses are 6-DoF and the prior perturbs all three rotation axes, so after a
few actions the estimate can be tilted by a few degrees although the object, resting on the
known table, is not: a tilt the view barely constrains (the far side of the object is
hidden) and the touches, which mostly tell the turn about the vertical, do not remove.
:func:`settle_pose` removes it: the estimate is turned by the least rotation that puts its
nearest stable resting orientation upright, about the object's centroid (whose horizontal
position is kept), and lowered or raised until its convex hull touches the table top. It is
left as it is where no stable orientation lies within ``RestConfig.max_tilt_deg`` of it or,
set upright, its lowest point is further than ``max_gap`` from the table (the object leans on
something, or lies on another object).

The stable orientations are trimesh's (``trimesh.poses.compute_stable_poses``: the faces of
the convex hull over which the centre of mass projects, uniform density), each kept as the
body-frame direction that points down when the object rests on it (:func:`resting_downs`).

Shapes: poses ``[7]`` (position m + wxyz quaternion), world frame, z up.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

__all__ = ["RestConfig", "SettledPose", "resting_downs", "settle_pose"]


@dataclasses.dataclass(frozen=True)
class RestConfig:
    """Settings of :func:`settle_pose` (hashable).

    Attributes:
      max_tilt_deg: settle only an estimate tilted less than this (deg) from a stable resting
        orientation.
      max_gap: settle only an estimate whose lowest hull point, once it is set upright about
        its centroid, lies within this (m) of the table top, above or below it.
      min_probability: stable orientations of lower quasi-static probability (trimesh's) are
        not considered.
    """

    max_tilt_deg: float = 10.0
    max_gap: float = 0.01
    min_probability: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.max_tilt_deg) and 0.0 < self.max_tilt_deg <= 90.0):
            raise ValueError(f"RestConfig.max_tilt_deg must lie in (0, 90], got "
                             f"{self.max_tilt_deg}")
        if not (np.isfinite(self.max_gap) and self.max_gap > 0.0):
            raise ValueError(f"RestConfig.max_gap must be positive (m), got {self.max_gap}")
        if not 0.0 <= self.min_probability < 1.0:
            raise ValueError(f"RestConfig.min_probability must lie in [0, 1), got "
                             f"{self.min_probability}")


@dataclasses.dataclass(frozen=True)
class SettledPose:
    """What :func:`settle_pose` did.

    Attributes:
      pose: ``[7]`` the settled pose (the input where ``settled`` is False).
      settled: whether the pose was moved.
      tilt_deg: the input's angle to its nearest stable resting orientation (deg).
      gap: the lowest hull point above the table top (m; negative: below it) of the input
        set upright about its centroid, before it is lowered onto the table.
      why: why the pose was left as it is (``None`` where it was settled).
    """

    pose: np.ndarray
    settled: bool
    tilt_deg: float
    gap: float
    why: str | None = None


@functools.lru_cache(maxsize=32)
def _stable(mesh: trimesh.Trimesh, min_probability: float) -> tuple[np.ndarray, np.ndarray]:
    transforms, prob = trimesh.poses.compute_stable_poses(mesh)
    keep = np.asarray(prob) >= min_probability
    downs = np.einsum("nji,j->ni", np.asarray(transforms)[keep, :3, :3], [0.0, 0.0, -1.0])
    hull = np.array(mesh.convex_hull.vertices, np.float64)
    return downs / np.linalg.norm(downs, axis=1, keepdims=True), hull


def resting_downs(mesh: trimesh.Trimesh, *, min_probability: float = 0.0) -> np.ndarray:
    """``[R, 3]`` unit body-frame directions, one per stable resting orientation of ``mesh``
    (object frame), that point down (world ``-z``) when it rests on that face."""
    return _stable(mesh, float(min_probability))[0].copy()


def _as_rotation(pose: np.ndarray) -> Rotation:
    w, x, y, z = pose[3:7]
    return Rotation.from_quat([x, y, z, w])


def settle_pose(pose: np.ndarray, mesh: trimesh.Trimesh, *, table_z: float,
                config: RestConfig = RestConfig()) -> SettledPose:
    """``pose [7]`` of the object ``mesh`` settled on the table top at height ``table_z``
    (m; module docstring): the least rotation taking its nearest stable orientation upright,
    about its centroid, then the height at which its convex hull touches the table."""
    pose = np.asarray(pose, np.float64)
    if not np.isfinite(table_z):
        raise ValueError(f"settle_pose: table_z must be finite, got {table_z}")
    if pose.shape != (7,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"settle_pose: pose must be 7 finite numbers, got shape {pose.shape}")
    downs, hull = _stable(mesh, float(config.min_probability))
    rot = _as_rotation(pose)
    down_body = rot.inv().apply([0.0, 0.0, -1.0])
    angles = np.degrees(np.arccos(np.clip(downs @ down_body, -1.0, 1.0)))
    k = int(np.argmin(angles))
    tilt = float(angles[k])
    # The least world-frame rotation taking the stable face's down direction to -z, about
    # the centroid.
    d_world = rot.apply(downs[k])
    axis = np.cross(d_world, [0.0, 0.0, -1.0])
    s, c = np.linalg.norm(axis), float(np.clip(-d_world[2], -1.0, 1.0))
    fix = Rotation.identity() if s < 1e-12 else Rotation.from_rotvec(axis / s * np.arctan2(s, c))
    new_rot = fix * rot
    centroid = np.array(mesh.centroid, np.float64)
    pos = rot.apply(centroid) + pose[:3] - new_rot.apply(centroid)
    gap = float(np.min(new_rot.apply(hull)[:, 2]) + pos[2] - table_z)
    if tilt >= config.max_tilt_deg:
        return SettledPose(pose, False, tilt, gap,
                           f"{tilt:.1f} deg from every stable orientation")
    if abs(gap) > config.max_gap:
        return SettledPose(pose, False, tilt, gap,
                           f"{gap * 1000:.1f} mm from the table top, set upright")
    pos[2] -= gap
    x, y, z, w = new_rot.as_quat()
    q = np.array([w, x, y, z])
    q = q if np.dot(q, pose[3:7]) >= 0 else -q  # the hemisphere of the input
    return SettledPose(np.concatenate([pos, q]), True, tilt, gap)
