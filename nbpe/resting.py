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

__all__ = ["RestConfig", "SettledPose", "resting_downs", "settle_pose", "settle_poses"]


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
      hypotheses: also settle the prior's hypotheses (``nbpe.Pipeline.prior_stages``, before
        they are weighed), so the belief holds only poses at rest on the table, and the
        physics check replays the object where physics could find it. Their eq. 1 scores
        are those of the poses before settling. Off by default: on the default scene it
        solved 37 of 40 seeds against 34 with the estimate settled alone, but on the knob
        cylinder 5 of 16 against 7 (8 against 13 within 1 cm / 15 deg;
        ``experiments/results/evaluate/README.md``, session 15).
    """

    max_tilt_deg: float = 10.0
    max_gap: float = 0.01
    min_probability: float = 0.0
    hypotheses: bool = False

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


def _settle(poses: np.ndarray, mesh: trimesh.Trimesh, table_z: float, config: RestConfig
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``poses [N, 7]`` -> ``(settled poses [N, 7], moved [N] bool, tilt [N] deg, gap [N] m)``;
    a pose not moved is returned as it is."""
    downs, hull = _stable(mesh, float(config.min_probability))
    rot = Rotation.from_quat(poses[:, [4, 5, 6, 3]])
    down_body = rot.inv().apply(np.tile([0.0, 0.0, -1.0], (len(poses), 1)))  # [N, 3]
    angles = np.degrees(np.arccos(np.clip(down_body @ downs.T, -1.0, 1.0)))  # [N, R]
    k = np.argmin(angles, axis=1)
    tilt = angles[np.arange(len(poses)), k]
    # The least world-frame rotation taking the stable face's down direction to -z, about
    # the centroid.
    d_world = rot.apply(downs[k])
    axis = np.cross(d_world, [0.0, 0.0, -1.0])
    s = np.linalg.norm(axis, axis=1)
    c = np.clip(-d_world[:, 2], -1.0, 1.0)
    unit = np.where(s[:, None] > 1e-12, axis / np.maximum(s, 1e-12)[:, None], 0.0)
    new_rot = Rotation.from_rotvec(unit * np.arctan2(s, c)[:, None]) * rot
    centroid = np.array(mesh.centroid, np.float64)
    pos = rot.apply(centroid) + poses[:, :3] - new_rot.apply(centroid)
    lowest = np.min(new_rot.as_matrix()[:, 2, :] @ hull.T, axis=1)  # [N]: hull heights
    gap = lowest + pos[:, 2] - table_z
    moved = (tilt < config.max_tilt_deg) & (np.abs(gap) <= config.max_gap)
    pos[:, 2] -= gap
    q = new_rot.as_quat()[:, [3, 0, 1, 2]]
    q = np.where(np.sum(q * poses[:, 3:7], axis=1, keepdims=True) >= 0, q, -q)  # the input's
    out = np.where(moved[:, None], np.concatenate([pos, q], axis=1), poses)     # hemisphere
    return out, moved, tilt, gap


def _checked(poses: np.ndarray, table_z: float, what: str) -> np.ndarray:
    if not np.isfinite(table_z):
        raise ValueError(f"{what}: table_z must be finite, got {table_z}")
    if poses.ndim != 2 or poses.shape[1] != 7 or not np.all(np.isfinite(poses)):
        raise ValueError(f"{what}: poses must be finite 7-vectors, got shape {poses.shape}")
    return poses


def settle_pose(pose: np.ndarray, mesh: trimesh.Trimesh, *, table_z: float,
                config: RestConfig = RestConfig()) -> SettledPose:
    """``pose [7]`` of the object ``mesh`` settled on the table top at height ``table_z``
    (m; module docstring): the least rotation taking its nearest stable orientation upright,
    about its centroid, then the height at which its convex hull touches the table."""
    pose = np.asarray(pose, np.float64)
    if pose.shape != (7,):
        raise ValueError(f"settle_pose: pose must be 7 finite numbers, got shape {pose.shape}")
    _checked(pose[None], table_z, "settle_pose")
    out, moved, tilt, gap = _settle(pose[None], mesh, float(table_z), config)
    why = None
    if tilt[0] >= config.max_tilt_deg:
        why = f"{tilt[0]:.1f} deg from every stable orientation"
    elif not moved[0]:
        why = f"{gap[0] * 1000:.1f} mm from the table top, set upright"
    return SettledPose(out[0], bool(moved[0]), float(tilt[0]), float(gap[0]), why)


def settle_poses(poses: np.ndarray, mesh: trimesh.Trimesh, *, table_z: float,
                 config: RestConfig = RestConfig()) -> tuple[np.ndarray, np.ndarray]:
    """:func:`settle_pose` of every row of ``poses [N, 7]``: ``(poses [N, 7], moved [N])``."""
    poses = _checked(np.asarray(poses, np.float64), table_z, "settle_poses")
    out, moved, _, _ = _settle(poses, mesh, float(table_z), config)
    return out, moved
