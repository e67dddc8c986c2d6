"""Scene description: file round trip, validation errors, MuJoCo assembly, hidden handle."""

import dataclasses
import json
import math
import pathlib

import mujoco
import numpy as np
import pytest
import trimesh

from nbpe import scene as sc
from nbpe import se3, sensing
from nbpe.objects import load_object
from nbpe.scene import CameraSpec, Scene, SceneError, TableSpec

REPO = pathlib.Path(__file__).resolve().parent.parent


def _custom_scene() -> Scene:
    q = (math.cos(0.3), 0.0, 0.0, math.sin(0.3))
    return Scene(object="bottle", mass=0.7, scale=1.1, object_pose=(0.01, -0.02, 0.0) + q,
                 table=TableSpec(half_extents=(0.4, 0.3), thickness=0.03),
                 camera=CameraSpec(position=(-0.5, 0.2, 0.5), downsample=4, noise=False,
                                   dropout=0.05, quantize=True, max_range=3.0),
                 grid_lower=(-0.2, -0.2, -0.01), grid_upper=(0.2, 0.2, 0.3), grid_cell=0.01,
                 robot_base=(0.1, -0.6, 0.0, 1.0, 0.0, 0.0, 0.0), seed=5)


def test_shipped_default_toml_is_the_default_scene():
    assert sc.load_scene(REPO / "assets" / "scenes" / "default.toml") == sc.default_scene()


def test_default_grid_covers_the_mug_and_the_table_top():
    grid = sc.default_scene().grid()
    assert grid.shape == (60, 60, 40) and grid.cell == 0.005
    assert grid.lower[2] < 0 < grid.upper[2]
    lo, hi = load_object("mug").mesh.bounds
    assert np.all(np.asarray(grid.lower) < lo) and np.all(hi < np.asarray(grid.upper))


@pytest.mark.parametrize("fmt", ["json", "toml"])
def test_scene_round_trips_through_a_file(tmp_path, fmt):
    scene = _custom_scene()
    path = tmp_path / f"scene.{fmt}"
    text = json.dumps(sc.scene_to_dict(scene)) if fmt == "json" else sc.scene_to_toml(scene)
    path.write_text(text)
    assert sc.load_scene(path) == scene
    # mass None is omitted and comes back as None.
    default = sc.scene_to_toml(sc.default_scene())
    assert "mass" not in default
    (tmp_path / "default.toml").write_text(default)
    assert sc.load_scene(tmp_path / "default.toml").mass is None


def test_empty_file_gives_the_defaults(tmp_path):
    path = tmp_path / "empty.toml"
    path.write_text("")
    assert sc.load_scene(path) == sc.default_scene()


def test_relative_mesh_path_is_relative_to_the_scene_file(tmp_path, monkeypatch):
    box = trimesh.creation.box([0.05, 0.05, 0.05])
    box.apply_translation([0, 0, 0.025])
    box.export(tmp_path / "block.stl")
    (tmp_path / "s.toml").write_text('object = "block.stl"\n')
    monkeypatch.chdir(REPO)
    scene = sc.load_scene(tmp_path / "s.toml")
    assert pathlib.Path(scene.object) == (tmp_path / "block.stl").resolve()
    assert scene.load_object().mesh.volume == pytest.approx(0.05**3, rel=1e-6)


BAD = {
    "unknown_key": ("colour = 3", "unknown scene key 'colour'"),
    "unknown_camera_key": ("[camera]\nfocal = 500.0", "camera.focal"),
    "pose_type": ('object_pose = "upright"', "object_pose"),
    "pose_length": ("object_pose = [0, 0, 0]", "object_pose.*7 numbers"),
    "int_type": ("[camera]\nwidth = 640.5", "camera.width.*integer"),
    "bool_type": ('[camera]\nnoise = "yes"', "camera.noise"),
    "float_type": ('grid_cell = "fine"', "grid_cell"),
    "non_unit_quat": ("object_pose = [0, 0, 0, 1, 1, 0, 0]", "object_pose.*not unit"),
    "robot_quat": ("robot_base = [0, 0, 0, 0, 0, 0, 0]", "robot_base.*not unit"),
    "no_cells": ("grid_lower = [0, 0, 0]\ngrid_upper = [0.1, 0.1, 0.0]", "no cells"),
    "neg_cell": ("grid_cell = -0.01", "grid_cell"),
    "missing_mesh": ('object = "no_such_mesh.stl"', "object.*no_such_mesh"),
    "camera_up": ("[camera]\nposition = [0, 0, 1]\nlook_at = [0, 0, 0]", "camera.up"),
    "dropout": ("[camera]\ndropout = 1.5", "camera.dropout"),
    "table_table": ("table = 3", "table"),
    "nan": ("scale = nan", "scale.*finite"),
    "syntax": ("object = ", "cannot parse"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scene_files_raise_scene_error_naming_the_key(tmp_path, case):
    text, message = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(text + "\n")
    with pytest.raises(SceneError, match=message) as info:
        sc.load_scene(path)
    assert "bad.toml" in str(info.value)


def test_bad_scene_paths(tmp_path):
    with pytest.raises(SceneError, match="file not found"):
        sc.load_scene(tmp_path / "scene.toml")
    (tmp_path / "scene.yaml").write_text("object: mug\n")
    with pytest.raises(SceneError, match="unsupported"):
        sc.load_scene(tmp_path / "scene.yaml")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(SceneError, match="top level"):
        sc.load_scene(tmp_path / "list.json")


def test_model_has_table_free_object_and_camera():
    scene = sc.default_scene()
    model = sc.build_model(scene)
    table = model.geom(sc.TABLE_GEOM)
    assert table.type[0] == mujoco.mjtGeom.mjGEOM_BOX and table.group[0] == 0
    assert table.pos[2] + table.size[2] == pytest.approx(0.0)  # top face at z = 0
    body = model.body(sc.OBJECT_BODY)
    assert model.jnt_type[body.jntadr[0]] == mujoco.mjtJoint.mjJNT_FREE
    assert body.mass[0] == pytest.approx(0.35)
    geoms = [model.geom(i) for i in range(model.ngeom) if model.geom_bodyid[i] == body.id]
    assert len(geoms) == len(load_object("mug").parts)
    assert all(g.type[0] == mujoco.mjtGeom.mjGEOM_MESH and g.group[0] == 1 for g in geoms)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.xpos[body.id], scene.object_pose[:3], atol=1e-12)
    # The MuJoCo camera is the optical frame rotated 180 degrees about x.
    cam = model.camera(sc.CAMERA_NAME)
    optical = np.asarray(se3.quat_to_mat(sensing.camera_pose(scene.camera)[3:]), np.float64)
    np.testing.assert_allclose(data.cam_xmat[cam.id].reshape(3, 3),
                               optical * np.array([1.0, -1.0, -1.0]), atol=1e-6)
    h, _ = scene.camera.image_shape
    assert cam.fovy[0] == pytest.approx(math.degrees(2 * math.atan(h / 2 / (525.0 / 2))))


def test_inertia_agrees_with_mujoco_for_a_single_part_object():
    # For a single convex part MuJoCo's own mesh inertia (the C engine, exact for a convex
    # solid of uniform density) is a reference for ours (trimesh's, via the watertight mesh).
    scene = dataclasses.replace(sc.default_scene(), object="box")
    ours = sc.build_model(scene)
    spec = sc.build_spec(scene)
    body = spec.body(sc.OBJECT_BODY)
    body.explicitinertial = False
    for g in spec.geoms:
        if g.name.startswith(sc.OBJECT_BODY + "/"):
            g.density = 0.3 / load_object("box").mesh.volume
    ref = spec.compile()
    i, j = ours.body(sc.OBJECT_BODY).id, ref.body(sc.OBJECT_BODY).id
    assert ours.body_mass[i] == pytest.approx(ref.body_mass[j], rel=1e-6)
    np.testing.assert_allclose(np.sort(ours.body_inertia[i]), np.sort(ref.body_inertia[j]),
                               rtol=1e-5)
    np.testing.assert_allclose(ours.body_ipos[i], ref.body_ipos[j], atol=1e-9)


@pytest.mark.parametrize("name", ["mug", "drill"])
def test_object_rests_on_the_table(name):
    scene = dataclasses.replace(sc.default_scene(), object=name)
    model = sc.build_model(scene)
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, nstep=250)  # 0.5 s
    qpos = data.qpos[model.jnt_qposadr[model.body(sc.OBJECT_BODY).jntadr[0]]:][:7]
    assert np.linalg.norm(qpos[:3] - np.asarray(scene.object_pose[:3])) < 1e-3
    assert abs(qpos[3]) > 0.9999  # still upright


def test_extras_are_applied_before_compiling():
    def add_marker(spec):
        spec.worldbody.add_body(name="marker").add_geom(size=[0.01, 0, 0], group=2)

    model = sc.build_model(sc.default_scene(), extras=[add_marker])
    assert model.body("marker").id > 0


def _render(spec, camera):
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    return sensing.render_depth(model, data, camera)


def _handle_visible_pixels(scene, camera):
    spec = sc.build_spec(scene)
    full = _render(spec, camera)
    for g in spec.geoms:
        if "handle" in g.name:
            g.group = 4  # a group the camera does not see: the mug minus its handle
    bare = _render(spec, camera)
    same = (full == bare) | (np.isinf(full) & np.isinf(bare))
    return int((~same).sum())


def test_default_view_hides_the_mug_handle():
    scene = sc.default_scene()
    cam = dataclasses.replace(scene.camera, downsample=1)  # full Kinect resolution
    assert _handle_visible_pixels(scene, cam) == 0
    # The check can fail: turned by 90 degrees the handle shows.
    yaw = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
    turned = dataclasses.replace(scene, object_pose=(0.0, 0.0, 0.0) + yaw)
    assert _handle_visible_pixels(turned, cam) > 50


# ---------------------------------------------------------------------------------------------
# Several objects ([[objects]])
# ---------------------------------------------------------------------------------------------

MUG_BOX = (sc.ObjectSpec("mug", pose=(0.0, 0.08, 0.0, 1.0, 0.0, 0.0, 0.0)),
           sc.ObjectSpec("box", mass=0.5, pose=(0.0, -0.08, 0.0, 1.0, 0.0, 0.0, 0.0)))


def test_multi_object_toml_round_trips_and_mirrors_the_first_object(tmp_path):
    scene = sc.Scene(objects=MUG_BOX)
    assert [o.name for o in scene.objects] == ["mug", "box"]
    # The single-object fields are "the object" = the first entry.
    assert (scene.object, scene.object_pose) == ("mug", MUG_BOX[0].pose)
    assert scene.n_objects == 2 and sc.default_scene().n_objects == 1
    path = tmp_path / "two.toml"
    path.write_text(sc.scene_to_toml(scene))
    assert "[[objects]]" in path.read_text() and "object_pose" not in path.read_text()
    assert sc.load_scene(path) == scene
    assert dataclasses.replace(scene, seed=3).objects == scene.objects


def test_repeated_objects_are_numbered_and_duplicates_refused():
    far = (0.0, 0.1, 0.0, 1.0, 0.0, 0.0, 0.0)
    scene = sc.Scene(objects=(sc.ObjectSpec("mug"), sc.ObjectSpec("mug", pose=far)))
    assert [o.name for o in scene.objects] == ["mug", "mug_2"]
    with pytest.raises(sc.SceneError, match="duplicate object name"):
        sc.Scene(objects=(sc.ObjectSpec("mug", name="a"), sc.ObjectSpec("box", name="a",
                                                                        pose=far)))


@pytest.mark.parametrize("data,match", [
    ({"object": "box", "objects": [{"object": "mug"}]}, "both given"),
    ({"objects": []}, "non-empty list"),
    ({"objects": [{"object": "mug", "colour": "red"}]}, "objects\\[\\].colour"),
    ({"objects": [{"object": "no_such_thing"}]}, "objects\\[\\].object"),
    ({"objects": [{"object": "mug", "mass": -1.0}]}, "objects\\[\\].mass"),
    ({"objects": [{"object": "mug"}, {"object": "box", "pose": [0.03, 0, 0, 1, 0, 0, 0]}]},
     "'mug' and 'box' overlap"),
    ({"objects": [{"object": "mug"}, {"object": "box", "pose": [0.5, 0, 0, 1, 0, 0, 0]}]},
     "'box'.*outside the grid box"),
])
def test_bad_multi_object_scenes_raise_scene_error(data, match):
    with pytest.raises(sc.SceneError, match=match):
        sc.scene_from_dict(data)


def test_overlap_check_agrees_with_the_objects_bounds():
    """Boxes side by side along x (14 cm long): overlapping iff the centres are < 14 cm apart
    (MuJoCo's penetration depth is the overlap of the two boxes along x)."""
    def two(dx):
        return sc.Scene(objects=(sc.ObjectSpec("box"),
                                 sc.ObjectSpec("box", pose=(dx, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0))))

    two(0.142)  # 2 mm apart
    two(0.1395)  # 0.5 mm interpenetration: within OVERLAP_TOLERANCE
    with pytest.raises(sc.SceneError, match="overlap by 5.0 mm"):
        two(0.135)


def test_multi_object_model_has_one_free_body_per_object():
    scene = sc.Scene(objects=MUG_BOX)
    model = sc.build_model(scene)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    for k, o in enumerate(scene.objects):
        body = model.body(sc.object_body(k))
        joint = model.joint(sc.object_joint(k))
        assert model.jnt_type[joint.id] == mujoco.mjtJoint.mjJNT_FREE
        assert model.jnt_bodyid[joint.id] == body.id
        np.testing.assert_allclose(data.xpos[body.id], o.pose[:3], atol=1e-9)
        np.testing.assert_allclose(model.body_mass[body.id], o.load().mass, rtol=1e-9)
        geoms = np.flatnonzero(model.geom_bodyid == body.id)
        assert len(geoms) == len(o.load().parts)
        assert all(model.geom(g).name.startswith(sc.object_body(k) + "/") for g in geoms)
    assert sc.object_body(0) == sc.OBJECT_BODY and sc.object_joint(0) == sc.OBJECT_JOINT
