"""The scene's MuJoCo model: the table, each object as a free body with its convex parts,
a light and the depth camera, assembled as a ``mujoco.MjSpec`` (names of its bodies, joints,
geoms and camera are the constants below)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import mujoco
import numpy as np

if TYPE_CHECKING:
    from nbpe.objects import ObjectModel
    from nbpe.scene.description import CameraSpec, ObjectSpec, Scene

OBJECT_BODY = "object"
"""Name of the object's free body in the MuJoCo model."""
OBJECT_JOINT = "object_free"
"""Name of the object's free joint."""
CAMERA_NAME = "depth_camera"
"""Name of the depth camera in the MuJoCo model."""
TABLE_GEOM = "table"
"""Name of the table's box geom (group 0)."""
OBJECT_GROUP = 1
"""Geom group of the object's convex parts (the table is group 0; the robot uses 2-3)."""


def object_body(k: int) -> str:
    """MuJoCo body name of the scene's object ``k``: ``"object"`` for the first (the
    single-object name), ``"object_<k>"`` for the others."""
    return OBJECT_BODY if k == 0 else f"{OBJECT_BODY}_{k}"


def object_joint(k: int) -> str:
    """Free-joint name of object ``k``: ``"object_free"``, then ``"object_<k>_free"``."""
    return OBJECT_JOINT if k == 0 else f"{object_body(k)}_free"


def camera_rotation(camera: CameraSpec) -> np.ndarray:
    """``[3, 3]`` float64 rotation whose columns are the optical frame's x (right), y (down)
    and z (viewing direction) axes in world coordinates."""
    z = np.subtract(camera.look_at, camera.position).astype(np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, camera.up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _mat_to_quat(m: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(m, dtype=np.float64).ravel())
    return q


def _inertial(obj: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass ``[3]`` and ``fullinertia`` (Ixx, Iyy, Izz, Ixy, Ixz, Iyz) about it, for
    the object's mass spread uniformly over the mesh's volume."""
    mesh = obj.mesh.copy()
    mesh.density = obj.mass / mesh.volume
    i = np.asarray(mesh.moment_inertia)  # about the centre of mass, object axes (kg m^2)
    return (np.asarray(mesh.center_mass),
            np.array([i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]))


def _add_object(spec: mujoco.MjSpec, o: ObjectSpec, k: int) -> None:
    """Object ``k`` as a free body with its convex parts (see :func:`build_spec`)."""
    obj = o.load()
    name = object_body(k)
    body = spec.worldbody.add_body(name=name, pos=list(o.pose[:3]), quat=list(o.pose[3:]))
    body.add_freejoint(name=object_joint(k))
    com, inertia = _inertial(obj)
    body.explicitinertial = True
    body.mass = obj.mass
    body.ipos = com
    body.fullinertia = inertia
    for i, (part, label) in enumerate(zip(obj.parts, obj.part_labels, strict=True)):
        mesh_name = f"{name}_part_{i:02d}"
        spec.add_mesh(name=mesh_name, uservert=np.asarray(part.vertices).ravel().tolist(),
                      userface=np.asarray(part.faces).ravel().tolist())
        body.add_geom(name=f"{name}/{i:02d}_{label or 'part'}",
                      type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name, group=OBJECT_GROUP,
                      rgba=[0.85, 0.85, 0.9, 1.0], friction=[0.6, 0.005, 0.0001])


def build_spec(scene: Scene, *,
               extras: Sequence[Callable[[mujoco.MjSpec], None]] = ()) -> mujoco.MjSpec:
    """The scene as an (uncompiled) ``mujoco.MjSpec``.

    Contents: the table box (geom ``"table"``, group 0), each object ``k`` as a free body
    :func:`object_body` ``(k)`` (``"object"``, ``"object_1"``, ...; joint :func:`object_joint`,
    initial pose = its true pose) with one convex mesh geom per part (``"<body>/NN_label"``,
    group 1), its mass and the inertia of a uniform solid of the mesh's shape, a light, and the
    camera
    ``"depth_camera"`` (MuJoCo camera convention: looks along its -z, y up). Each callable in
    ``extras`` is then applied to the spec in order (e.g. ``nbpe.robot.attach``).
    """
    spec = mujoco.MjSpec()
    spec.modelname = "nbpe_scene"
    spec.option.timestep = 0.002
    world = spec.worldbody
    hx, hy = scene.table.half_extents
    t = scene.table.thickness
    world.add_geom(name=TABLE_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, t / 2],
                   pos=[0.0, 0.0, -t / 2], group=0, rgba=[0.55, 0.45, 0.35, 1.0],
                   friction=[0.8, 0.005, 0.0001])
    world.add_light(name="top", pos=[0.0, 0.0, 1.5], dir=[0.0, 0.0, -1.0])
    for k, o in enumerate(scene.object_specs):
        _add_object(spec, o, k)

    cam = scene.camera
    rot = camera_rotation(cam)
    # MuJoCo cameras look along their -z with y up: flip the optical frame's y and z.
    mj_rot = rot * np.array([1.0, -1.0, -1.0])
    h, w = cam.image_shape
    fy = cam.fy / cam.downsample
    world.add_camera(name=CAMERA_NAME, pos=list(cam.position), quat=_mat_to_quat(mj_rot),
                     fovy=math.degrees(2.0 * math.atan(0.5 * h / fy)), resolution=[w, h])
    for extra in extras:
        extra(spec)
    return spec


def build_model(scene: Scene, *,
                extras: Sequence[Callable[[mujoco.MjSpec], None]] = ()) -> mujoco.MjModel:
    """Compile :func:`build_spec` into a ``mujoco.MjModel``."""
    return build_spec(scene, extras=extras).compile()
