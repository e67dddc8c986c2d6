"""Scene description (file format, defaults) and its MuJoCo model (table, object, camera).

World frame: z up, the table's top surface at z = 0 (the table is a box below it). Object
frame: see :mod:`nbpe.objects` (origin at the centre of the base, z up); an upright object
standing on the table has pose position z = 0.

Scene file (TOML or JSON). Every key is optional; omitted keys take the defaults shown, which
are :func:`default_scene` (the paper's case: the mug upright on the table, seen from -x by a
Kinect-like camera 0.7 m away looking down about 30 degrees, so that its handle, along +x,
hides behind the body)::

    object = "mug"              # built-in name (nbpe.objects.BUILTIN_OBJECTS) or mesh path;
                                # a relative path is relative to the scene file
    mass = 0.35                 # kg; omit for the object's default mass
    scale = 1.0                 # uniform scale of the mesh
    repair = false              # try to fill the holes of a mesh that is not watertight
    object_pose = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]   # true pose: x y z (m), qw qx qy qz
    robot_base = [0.0, -0.55, 0.0, 1.0, 0.0, 0.0, 0.0]  # pose of the arm's base, world frame
    grid_lower = [-0.15, -0.15, -0.02]  # occupancy grid box (m), world frame
    grid_upper = [0.15, 0.15, 0.18]
    grid_cell = 0.005           # cubic cell edge (m)
    seed = 0                    # episode seed

    [table]
    half_extents = [0.5, 0.5]   # m, in x and y; the top is at z = 0
    thickness = 0.05            # m

    [camera]
    position = [-0.6, 0.0, 0.4] # optical centre (m), world frame
    look_at = [0.0, 0.0, 0.05]  # point on the optical axis (m)
    up = [0.0, 0.0, 1.0]        # world direction that appears up in the image
    width = 640                 # full sensor resolution (px), Kinect v1
    height = 480
    fx = 525.0                  # focal lengths and principal point at full resolution (px)
    fy = 525.0
    cx = 319.5
    cy = 239.5
    downsample = 2              # integer; 2 renders 320 x 240
    noise = true                # Kinect noise model of nbpe.sensing.kinect_noise
    dropout = 0.01              # probability that a pixel returns nothing
    grazing_deg = 80.0          # no return where the incidence angle exceeds this (degrees)
    quantize = false            # Kinect disparity quantisation
    max_range = 4.0             # m; farther surfaces return nothing

Several objects: instead of ``object`` / ``mass`` / ``scale`` / ``object_pose``, list them as
an array of tables (at least one; every key but ``object`` optional)::

    [[objects]]
    object = "mug"              # built-in name or mesh path, as above
    name = "mug"                # label, unique in the scene (default: the built-in name or the
                                # mesh file's stem, numbered "_2", "_3" ... when repeated)
    mass = 0.35                 # kg; omit for the object's default mass
    scale = 1.0
    pose = [0.0, 0.08, 0.0, 1.0, 0.0, 0.0, 0.0]

    [[objects]]
    object = "box"
    pose = [0.0, -0.08, 0.0, 1.0, 0.0, 0.0, 0.0]

The first object is "the object" of the single-object code paths (``Scene.object``,
``Scene.object_pose`` ... mirror it, and its MuJoCo body keeps the name ``"object"``). A scene
with several objects is also checked for objects whose convex parts interpenetrate at their
true poses (more than ``OVERLAP_TOLERANCE``, MuJoCo's collision detection) and for objects
whose position lies outside the grid box.

Quaternions must be unit length to within 1e-3 (they are then normalised). A key that is not
in the schema, a value of the wrong type, a non-unit quaternion, an empty grid box, a missing
mesh file, both object forms at once, duplicate object names and overlapping objects raise
:class:`SceneError` naming the key, file or objects, as do values outside the ranges of
:mod:`nbpe.limits`: ``seed`` in ``[0, SEED_MAX]``, ``grid_cell`` in ``GRID_CELL_RANGE`` with at
most ``MAX_CELLS_PER_AXIS`` cells along an axis and ``MAX_GRID_CELLS`` in all, camera ``width``
and ``height`` at most ``MAX_IMAGE_SIDE``. Whether the scene is physically plausible (the
object's size, resting on the table, inside the view and the grid, its mass) needs the meshes
and is checked by :func:`nbpe.preflight.check_scene`.
"""

from nbpe.scene.assembly import (
    CAMERA_NAME,
    OBJECT_BODY,
    OBJECT_GROUP,
    OBJECT_JOINT,
    TABLE_GEOM,
    build_model,
    build_spec,
    camera_rotation,
    object_body,
    object_joint,
)
from nbpe.scene.description import (
    OVERLAP_TOLERANCE,
    CameraSpec,
    ObjectSpec,
    Pose,
    Scene,
    SceneError,
    TableSpec,
    Vec3,
    default_scene,
)
from nbpe.scene.file_format import load_scene, scene_from_dict, scene_to_dict, scene_to_toml

__all__ = [
    "CAMERA_NAME", "OBJECT_BODY", "OBJECT_GROUP", "OBJECT_JOINT", "OVERLAP_TOLERANCE", "TABLE_GEOM",
    "CameraSpec", "ObjectSpec", "Pose", "Scene", "SceneError", "TableSpec", "Vec3", "build_model",
    "build_spec", "camera_rotation", "default_scene", "load_scene", "object_body", "object_joint",
    "scene_from_dict", "scene_to_dict", "scene_to_toml",
]
