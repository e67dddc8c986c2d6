"""Depth camera: ray casting vs trimesh, intrinsics, noise statistics, point clouds."""

import dataclasses
import math

import jax
import mujoco
import numpy as np
import pytest
import trimesh
from scipy import stats

from nbpe import scene as sc
from nbpe import se3, sensing
from nbpe.objects import load_object
from nbpe.scene import CameraSpec, Scene
from nbpe.sensing import SensingError

# MuJoCo stores mesh vertices as float32 (~1e-8 m at these sizes) and intersects in float64;
# trimesh intersects the float64 mesh. Depths must agree far below a 5 mm voxel.
RAY_DEPTH_TOL = 1e-5


def _model(scene, extras=()):
    model = sc.build_model(scene, extras=extras)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    return model, data


def _tilted_mug_scene(**camera):
    q = np.asarray(se3.quat_from_axis_angle(np.array([1.0, 1.0, 0.0]), 0.4), np.float64)
    return Scene(object_pose=(0.02, 0.01, 0.03, *q.tolist()),
                 camera=CameraSpec(noise=False, **camera))


def _trimesh_scene(scene):
    """The same geometry in trimesh: the posed mug mesh and the table box."""
    mug = load_object(scene.object).mesh.copy()
    pose = np.asarray(scene.object_pose, np.float32)
    mug.apply_transform(np.asarray(se3.pose_to_matrix(pose), np.float64))
    hx, hy = scene.table.half_extents
    table = trimesh.creation.box([2 * hx, 2 * hy, scene.table.thickness])
    table.apply_translation([0, 0, -scene.table.thickness / 2])
    return trimesh.util.concatenate([mug, table])


def test_render_depth_agrees_with_trimesh_ray_casting():
    scene = _tilted_mug_scene()
    cam = scene.camera
    depth = sensing.render_depth(*_model(scene), cam)
    h, w = cam.image_shape
    assert depth.shape == (h, w)
    # Rays: every pixel of a window around the mug plus a random sample of the image.
    rng = np.random.default_rng(0)
    vv, uu = np.mgrid[h // 2 - 25:h // 2 + 25, w // 2 - 25:w // 2 + 25]
    pix = np.concatenate([(vv * w + uu).ravel(), rng.integers(0, h * w, 400)])
    rays = sensing.pixel_rays(cam)[pix] @ sc.camera_rotation(cam).T
    origins = np.broadcast_to(np.asarray(cam.position, np.float64), rays.shape)
    mesh = _trimesh_scene(scene)
    loc, idx, _ = mesh.ray.intersects_location(origins, rays, multiple_hits=True)
    ref = np.full(len(pix), np.inf)
    z_axis = sc.camera_rotation(cam)[:, 2]
    np.minimum.at(ref, idx, (loc - origins[idx]) @ z_axis)
    got = depth.ravel()[pix]
    hit = np.isfinite(ref)
    assert hit.sum() > 2000 and (~hit).sum() > 50  # both hits and misses are exercised
    np.testing.assert_array_equal(np.isfinite(got), hit)
    np.testing.assert_allclose(got[hit], ref[hit], atol=RAY_DEPTH_TOL, rtol=0)


def test_robot_geom_groups_are_invisible():
    # A wall in front of the camera in group 2 (where the robot's geoms go).
    cam = CameraSpec(noise=False)

    def add_wall(spec):
        spec.worldbody.add_geom(name="wall", type=mujoco.mjtGeom.mjGEOM_BOX, group=2,
                                size=[0.01, 0.5, 0.5], pos=[-0.4, 0.0, 0.3])

    scene = Scene(camera=cam)
    model, data = _model(scene, extras=[add_wall])
    seen_default = sensing.render_depth(model, data, cam)
    plain = sensing.render_depth(*_model(scene), cam)
    np.testing.assert_array_equal(seen_default, plain)
    with_robot = sensing.render_depth(model, data, cam, geomgroup=(1, 1, 1, 0, 0, 0))
    assert np.all(np.isfinite(with_robot)) and with_robot.max() < 0.35  # the wall, not the mug


def test_camera_pose_projects_look_at_to_the_principal_point():
    cam = CameraSpec(position=(0.3, -0.5, 0.6), look_at=(0.05, 0.02, 0.0), downsample=1)
    pose = sensing.camera_pose(cam)
    world_to_cam = se3.pose_inverse(pose)
    p_cam = np.asarray(se3.pose_apply(world_to_cam, np.asarray([cam.look_at])))[0]
    assert p_cam[2] > 0  # in front of the camera (+z forward)
    k = sensing.intrinsics(cam)
    u = k.fx * p_cam[0] / p_cam[2] + k.cx
    v = k.fy * p_cam[1] / p_cam[2] + k.cy
    np.testing.assert_allclose([u, v], [cam.cx, cam.cy], atol=1e-3)
    # Image "up" is world +z: a point above look_at lands in a smaller row (y down).
    above = np.asarray(se3.pose_apply(world_to_cam, np.asarray([cam.look_at]) + [0, 0, 0.05]))[0]
    assert k.fy * above[1] / above[2] + k.cy < cam.cy


def test_downsampled_rays_pass_through_the_centre_of_full_resolution_blocks():
    full = CameraSpec(downsample=1)
    half = CameraSpec(downsample=2)
    r_full = sensing.pixel_rays(full).reshape(480, 640, 3)
    r_half = sensing.pixel_rays(half).reshape(240, 320, 3)
    block = r_full.reshape(240, 2, 320, 2, 3).mean(axis=(1, 3))  # centre of each 2x2 block
    np.testing.assert_allclose(r_half, block, atol=1e-12)


def _wall_model(distance):
    """Camera at the origin looking along +x at a wall perpendicular to the view."""
    cam = CameraSpec(position=(0.0, 0.0, 0.0), look_at=(1.0, 0.0, 0.0), noise=True,
                     downsample=2)
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01, 5.0, 5.0],
                            pos=[distance + 0.01, 0.0, 0.0], group=0)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    return model, data, cam


@pytest.mark.parametrize("distance", [0.8, 2.5])
def test_noise_on_a_flat_wall_matches_sigma_of_z(distance):
    model, data, cam = _wall_model(distance)
    depth, inc = sensing.render_depth(model, data, cam, with_incidence=True)
    np.testing.assert_allclose(depth, distance, atol=1e-9)  # fronto-parallel: constant depth
    noisy = sensing.kinect_noise(depth, key=jax.random.key(0))
    sigma = 0.0012 + 0.0019 * (distance - 0.4) ** 2  # Nguyen et al. 2012, written out
    err = (noisy - depth).ravel()
    n = err.size
    # Standard error of a sample std is sigma / sqrt(2 n) (0.26% here): 2% is > 7 of them.
    assert err.std() == pytest.approx(sigma, rel=0.02)
    assert abs(err.mean()) < 5 * sigma / math.sqrt(n)
    assert stats.kstest(err / sigma, "norm").pvalue > 1e-3
    # The angle term vanishes at normal incidence (the wall faces the camera at the centre).
    centre = sensing.kinect_sigma(np.float32(distance), np.float32(0.0))
    assert float(centre) == pytest.approx(sigma, rel=1e-6)
    assert np.all(np.isfinite(inc)) and inc.max() < math.radians(40)


def test_noise_is_deterministic_and_keeps_missing_returns():
    depth = np.full((24, 32), 1.0)
    depth[0, :5] = np.inf
    a = sensing.kinect_noise(depth, key=jax.random.key(3))
    b = sensing.kinect_noise(depth, key=jax.random.key(3))
    c = sensing.kinect_noise(depth, key=jax.random.key(4))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(np.isinf(a[0, :5])) and np.all(np.isfinite(a[1:]))


def test_dropout_rate_and_grazing_returns():
    depth = np.full((200, 200), 1.5)
    incidence = np.tile(np.linspace(0.0, 1.5, 200), (200, 1))
    out = sensing.kinect_noise(depth, key=jax.random.key(1), incidence=incidence, dropout=0.1,
                               grazing_deg=70.0)
    grazing = incidence > math.radians(70.0)
    assert np.all(np.isnan(out[grazing]))
    rate = np.isnan(out[~grazing]).mean()
    n = (~grazing).sum()
    assert abs(rate - 0.1) < 5 * math.sqrt(0.1 * 0.9 / n)  # binomial, 5 standard errors
    with pytest.raises(ValueError, match="incidence"):
        sensing.kinect_noise(depth, key=jax.random.key(1), grazing_deg=70.0)
    with pytest.raises(ValueError, match="dropout"):
        sensing.kinect_noise(depth, key=jax.random.key(1), dropout=1.0)


def test_quantisation_lands_on_the_disparity_lattice():
    depth = np.linspace(0.5, 3.0, 1000).reshape(20, 50)
    out = sensing.kinect_noise(depth, key=jax.random.key(2), quantize=True)
    steps = 8 * 580.0 * 0.075 / out  # 1/8 px disparity units of a Kinect v1
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    assert np.abs(out - depth).max() < 0.05


def test_depth_to_view_matches_a_brute_force_back_projection():
    cam = CameraSpec(width=16, height=12, fx=20.0, fy=22.0, cx=7.5, cy=5.0, downsample=1,
                     position=(0.1, -0.3, 0.5), look_at=(0.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 1.0, (12, 16))
    depth[2, 3] = np.inf
    depth[5, 7] = np.nan
    view = sensing.depth_to_view(depth, cam)
    rot = sc.camera_rotation(cam)
    expected = np.zeros((12 * 16, 3))
    valid = np.zeros(12 * 16, bool)
    for v in range(12):
        for u in range(16):
            z = depth[v, u]
            i = v * 16 + u
            valid[i] = np.isfinite(z)
            p = np.array([(u - 7.5) / 20.0 * z, (v - 5.0) / 22.0 * z, z]) if valid[i] else None
            expected[i] = rot @ p + cam.position if valid[i] else cam.position
    np.testing.assert_array_equal(view.valid, valid)
    np.testing.assert_allclose(view.points, expected, atol=1e-6)
    np.testing.assert_allclose(view.origin, cam.position, atol=1e-7)
    nrm = np.asarray(view.normals)
    np.testing.assert_allclose(np.linalg.norm(nrm[valid], axis=1), 1.0, atol=1e-5)
    assert np.all(nrm[~valid] == 0)
    to_sensor = np.asarray(cam.position) - expected
    assert np.all(np.sum(nrm[valid] * to_sensor[valid], axis=1) > 0)
    with pytest.raises(ValueError, match="shape"):
        sensing.depth_to_view(depth[:-1], cam)


def test_view_normals_on_table_and_sphere():
    cam = CameraSpec(noise=False)

    def add_ball(spec):
        spec.worldbody.add_geom(name="ball", type=mujoco.mjtGeom.mjGEOM_SPHERE, group=0,
                                size=[0.06, 0, 0], pos=[0.0, 0.15, 0.1])

    scene = Scene(object="box", camera=cam)
    depth = sensing.render_depth(*_model(scene, extras=[add_ball]), cam)
    view = sensing.depth_to_view(depth, cam)
    pts, nrm, ok = (np.asarray(a) for a in (view.points, view.normals, view.valid))
    # Table top away from the objects' silhouettes: normal +z to within 1 degree.
    table = ok & (np.abs(pts[:, 2]) < 1e-6) & (np.abs(pts[:, 0]) > 0.15) & (
        np.abs(pts[:, 0]) < 0.4) & (np.abs(pts[:, 1]) < 0.4)
    assert table.sum() > 1000
    assert np.degrees(np.arccos(np.clip(nrm[table, 2], -1, 1))).max() < 1.0
    # Sphere: the analytic normal (p - c) / r away from its silhouette, to within 5 degrees.
    c = np.array([0.0, 0.15, 0.1])
    radial = (pts - c) / 0.06
    on_ball = ok & (np.abs(np.linalg.norm(pts - c, axis=1) - 0.06) < 1e-6)
    to_cam = np.asarray(cam.position) - pts
    facing = np.sum(radial * to_cam, 1) / np.linalg.norm(to_cam, axis=1) > 0.5
    sel = on_ball & facing
    assert sel.sum() > 100
    cos = np.sum(nrm[sel] * radial[sel], axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 5.0


def test_capture_of_the_default_scene():
    scene = sc.default_scene()
    model, data = _model(scene)
    view = sensing.capture(scene, model, key=jax.random.key(0), data=data)
    n = math.prod(scene.camera.image_shape)
    assert view.points.shape == (n, 3) and view.normals.shape == (n, 3)
    assert view.valid.shape == (n,) and view.valid.dtype == bool
    assert 0.3 < float(view.valid.mean()) < 0.95
    assert np.all(np.isfinite(view.points)) and np.all(np.isfinite(view.normals))
    # Noise-free, every return lies on the table top or on the mug surface.
    clean = sensing.capture(dataclasses.replace(
        scene, camera=dataclasses.replace(scene.camera, noise=False)), model,
        key=jax.random.key(0), data=data)
    pts = np.asarray(clean.points)[np.asarray(clean.valid)]
    on_table = np.abs(pts[:, 2]) < 1e-5
    _, dist, _ = trimesh.proximity.closest_point(load_object("mug").mesh, pts[~on_table])
    assert (~on_table).sum() > 300 and dist.max() < 1e-4
    # The same key gives the same noisy view.
    again = sensing.capture(scene, model, key=jax.random.key(0), data=data)
    np.testing.assert_array_equal(again.points, view.points)


def _plane_points(n=60, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n),
                            np.full(n, 0.02)])


def test_load_cloud_formats(tmp_path):
    pts = _plane_points()
    bad = [3, 17]
    with_nan = pts.copy()
    with_nan[bad[0], 1] = np.nan
    with_nan[bad[1], 2] = np.inf
    # XYZ with commas and a comment.
    xyz = tmp_path / "c.xyz"
    xyz.write_text("# x, y, z\n" + "\n".join(",".join(f"{v:.17g}" for v in p) for p in with_nan))
    # ASCII PCD with an extra rgb field first.
    pcd = tmp_path / "c.pcd"
    header = ["# .PCD v0.7", "VERSION 0.7", "FIELDS rgb x y z", "SIZE 4 4 4 4",
              "TYPE F F F F", "COUNT 1 1 1 1", f"WIDTH {len(pts)}", "HEIGHT 1",
              "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {len(pts)}", "DATA ascii"]
    pcd.write_text("\n".join(header + ["0 " + " ".join(f"{v:.17g}" for v in p) for p in with_nan]))
    # ASCII PLY written by hand (keeps the NaN row), binary PLY via trimesh.
    ply = tmp_path / "c.ply"
    ply.write_text("\n".join(["ply", "format ascii 1.0", f"element vertex {len(pts)}",
                              "property float x", "property float y", "property float z",
                              "end_header"] + [" ".join(f"{v:.17g}" for v in p) for p in with_nan]))
    binary = tmp_path / "b.ply"
    trimesh.PointCloud(pts).export(binary)
    origin = np.array([0.0, 0.0, 1.0])
    for path, n_bad in ((xyz, 2), (pcd, 2), (ply, 2), (binary, 0)):
        view = sensing.load_cloud(path, origin=origin)
        valid = np.asarray(view.valid)
        assert valid.shape == (len(pts),) and (~valid).sum() == n_bad, path.name
        np.testing.assert_allclose(np.asarray(view.points)[valid], pts[valid], atol=1e-6)
        assert np.all(np.isfinite(view.points))
        # A plane below the sensor: normals +z (towards the origin).
        np.testing.assert_allclose(np.asarray(view.normals)[valid], [[0, 0, 1]] * valid.sum(),
                                   atol=1e-5)


def test_pca_normals_match_a_brute_force_fit(tmp_path):
    rng = np.random.default_rng(1)
    theta = rng.uniform(0, np.pi / 2, 80)
    phi = rng.uniform(0, 2 * np.pi, 80)
    pts = 0.1 * np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                                 np.cos(theta)])
    path = tmp_path / "dome.txt"
    np.savetxt(path, pts)
    origin = np.array([0.0, 0.0, 2.0])
    view = sensing.load_cloud(path, origin=origin, k=8)
    got = np.asarray(view.normals)
    for i in range(len(pts)):
        nb = pts[np.argsort(np.linalg.norm(pts - pts[i], axis=1))[:8]]
        n = np.linalg.svd(nb - nb.mean(0))[2][-1]
        n = n if n @ (origin - pts[i]) > 0 else -n
        np.testing.assert_allclose(got[i], n, atol=1e-4)


def test_load_cloud_errors(tmp_path):
    origin = np.zeros(3)
    (tmp_path / "empty.xyz").write_text("# nothing\n")
    (tmp_path / "nan.xyz").write_text("nan nan nan\ninf 0 0\n")
    (tmp_path / "two.xyz").write_text("1 2\n3 4\n")
    (tmp_path / "words.xyz").write_text("a b c\n")
    (tmp_path / "bin.pcd").write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                                      "POINTS 1\nDATA binary\n")
    (tmp_path / "c.las").write_text("")
    cases = {"missing.xyz": "file not found", "empty.xyz": "no points",
             "nan.xyz": "none of its 2 points is finite", "two.xyz": "3 columns",
             "words.xyz": "cannot read", "bin.pcd": "binary", "c.las": "unsupported"}
    for name, message in cases.items():
        with pytest.raises(SensingError, match=message) as info:
            sensing.load_cloud(tmp_path / name, origin=origin)
        assert name in str(info.value)
    with pytest.raises(SensingError, match="origin"):
        sensing.load_cloud(tmp_path / "nan.xyz", origin=[0.0, np.nan, 0.0])


# ---------------------------------------------------------------------------------------------
# Several objects: per-object labels
# ---------------------------------------------------------------------------------------------


def _cloud_view(points):
    from nbpe.types import DepthView

    pts = np.asarray(points, np.float32)
    return DepthView(origin=np.zeros(3, np.float32), points=pts,
                     normals=np.zeros_like(pts), valid=np.ones(len(pts), bool))


def test_segment_view_splits_components_and_names_them_by_majority():
    """Two blobs 10 cm apart on a table, a stray point and table points: the blobs become two
    components, each named by the majority id, whatever a minority of wrong ids says."""
    rng = np.random.default_rng(0)
    blob_a = rng.normal([0.0, 0.0, 0.05], 0.01, size=(200, 3))
    blob_b = rng.normal([0.0, 0.15, 0.05], 0.01, size=(150, 3))
    table = np.c_[rng.uniform(-0.2, 0.2, (300, 2)), rng.normal(0.0, 0.001, 300)]
    stray = np.asarray([[0.3, 0.3, 0.1]])
    view = _cloud_view(np.concatenate([blob_a, blob_b, table, stray]))
    truth = np.concatenate([np.full(200, 1), np.full(150, 0), np.full(300, -1), [0]])
    truth[:20] = 0  # wrong ids on 10 % of blob A: the majority still names it 1
    labels = sensing.segment_view(view, truth, 2, link_radius=0.02, min_points=5)
    assert np.all(labels[:200] == 1) and np.all(labels[200:350] == 0)
    assert np.all(labels[350:] == -1)  # table band and the isolated stray point
    # Touching blobs merge into one component: the majority object takes it.
    near = _cloud_view(np.concatenate([blob_a, blob_a[:150] + [0.0, 0.015, 0.0]]))
    merged = sensing.segment_view(near, np.r_[np.full(200, 1), np.full(150, 0)], 2,
                                  link_radius=0.02, min_points=5)
    assert np.all(merged == 1)


def test_capture_objects_labels_follow_the_ray_caster_and_keep_the_view():
    scene = Scene(objects=(sc.ObjectSpec("mug", pose=(0.0, 0.08, 0.0, 1.0, 0.0, 0.0, 0.0)),
                           sc.ObjectSpec("box", pose=(0.0, -0.08, 0.0, 1.0, 0.0, 0.0, 0.0))))
    model, data = _model(scene)
    key = jax.random.key(3)
    view, labels = sensing.capture_objects(scene, model, key=key, data=data)
    plain = sensing.capture(scene, model, key=key, data=data)
    np.testing.assert_array_equal(np.asarray(view.points), np.asarray(plain.points))
    # Ground truth: the object each noise-free ray hits (geom -> body).
    owner = sensing.object_of_geom(model, 2)
    _, _, geomid = sensing._cast(model, data, scene.camera, (1, 1, 0, 0, 0, 0))
    truth = owner[geomid.reshape(-1)]
    seen = np.asarray(view.valid) & (np.asarray(view.points)[:, 2] > 0.005)
    for k in range(2):
        assert np.all(truth[labels == k] == k)  # the objects are apart: no mixed component
        assert np.mean(labels[seen & (truth == k)] == k) > 0.97  # few points lost as clutter
        pts = np.asarray(view.points)[labels == k]
        assert len(pts) > 500
        # Every point labelled k lies on object k's side of the table (y of the true pose).
        assert np.all(np.sign(pts[:, 1]) == np.sign(scene.objects[k].pose[1]))
        sub = sensing.object_view(view, labels, k)
        assert int(np.sum(np.asarray(sub.valid))) == len(pts)
    assert owner[-1] == -1 and set(np.unique(owner)) == {-1, 0, 1}
