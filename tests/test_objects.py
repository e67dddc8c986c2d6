"""Object models: built-in assets, user-mesh validation, surface sampling, scaled model."""

import logging
import pathlib

import jax
import numpy as np
import pytest
import trimesh
from scipy import stats

from nbpe import objects
from nbpe.objects import BUILTIN_OBJECTS, ObjectError, load_object

# Distances from trimesh's float64 proximity queries to points stored as float32 (ulp at
# 0.25 m is 3e-8 m) and to STL vertices stored as float32.
ON_SURFACE_TOL = 1e-6


@pytest.mark.parametrize("name", BUILTIN_OBJECTS)
def test_builtin_is_watertight_solid_made_of_its_convex_parts(name):
    obj = load_object(name)
    mesh = obj.mesh
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert obj.mass > 0 and 1 <= len(obj.parts) <= 16
    assert len(obj.part_labels) == len(obj.parts)
    # Object frame: stands on its base at z = 0, base roughly centred on the z axis.
    assert mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-7)
    for part in obj.parts:
        assert part.is_watertight and part.volume > 0
        # Convex: the hull adds no volume.
        assert part.convex_hull.volume == pytest.approx(part.volume, rel=1e-6)
    # The parts union to the mesh: same volume (manifold3d boolean, an independent library
    # path from the shipped file), and the mesh surface lies on the surface of some part.
    union = trimesh.boolean.union(list(obj.parts), engine="manifold")
    assert union.volume == pytest.approx(mesh.volume, rel=1e-5)
    pts, _ = trimesh.sample.sample_surface(mesh, 200, seed=1)
    dist = np.min([np.abs(trimesh.proximity.signed_distance(p, pts)) for p in obj.parts], 0)
    assert dist.max() < ON_SURFACE_TOL


def test_mug_matches_the_papers_object():
    mug = load_object("mug")
    lo, hi = mug.mesh.bounds
    body = mug.mesh.section(plane_origin=[0, 0, 0.09], plane_normal=[0, 0, 1]).bounds
    assert body[1, 0] - body[0, 0] == pytest.approx(0.08, abs=0.002)  # ~8 cm diameter
    assert hi[2] - lo[2] == pytest.approx(0.10, abs=0.002)  # ~10 cm tall
    assert hi[0] > 0.06 and -lo[0] < 0.041  # the handle sticks out along +x only
    assert "handle" in mug.part_labels
    # Open top: the axis above the base is empty.
    assert not mug.mesh.contains([[0.0, 0.0, 0.05]])[0]


@pytest.mark.parametrize("name", ["mug", "drill"])
def test_surface_samples_lie_on_the_mesh_with_outward_normals(name):
    obj = load_object(name)
    s = objects.sample_surface(obj, 300, seed=3)
    pts, nrm = np.asarray(s.points, np.float64), np.asarray(s.normals, np.float64)
    assert pts.shape == (300, 3) and nrm.shape == (300, 3)
    _, dist, _ = trimesh.proximity.closest_point(obj.mesh, pts)
    assert dist.max() < ON_SURFACE_TOL
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    # 0.5 mm along the normal leaves the solid; 0.5 mm against it enters (walls are >= 3.5 mm).
    assert not obj.mesh.contains(pts + 5e-4 * nrm).any()
    assert obj.mesh.contains(pts - 5e-4 * nrm).mean() > 0.97


def test_sampling_is_uniform_by_area():
    box = load_object("box")
    s = objects.sample_surface(box, 3000, seed=0)
    nrm = np.asarray(s.normals)
    axis = np.argmax(np.abs(nrm), axis=1) * 2 + (nrm[np.arange(len(nrm)),
                                                      np.argmax(np.abs(nrm), axis=1)] > 0)
    counts = np.bincount(axis, minlength=6)
    ex = box.mesh.extents
    face_area = np.repeat([ex[1] * ex[2], ex[0] * ex[2], ex[0] * ex[1]], 2)
    expected = 3000 * face_area / face_area.sum()
    assert stats.chisquare(counts, expected).pvalue > 1e-3


def test_sampling_is_deterministic_per_seed_and_key():
    mug = load_object("mug")
    a = objects.sample_surface(mug, 50, seed=7)
    b = objects.sample_surface(mug, 50, seed=7)
    c = objects.sample_surface(mug, 50, seed=8)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.allclose(a.points, c.points)
    k1 = objects.sample_surface(mug, 50, key=jax.random.key(1))
    k2 = objects.sample_surface(mug, 50, key=jax.random.key(1))
    np.testing.assert_array_equal(k1.points, k2.points)
    with pytest.raises(ValueError, match="n_points"):
        objects.sample_surface(mug, 0)


def test_scale_surface_shrinks_towards_the_axis_at_mid_height():
    box = load_object("box")
    s = objects.sample_surface(box, 400, seed=0)
    small = objects.scale_surface(s, 0.95)
    pts = np.asarray(s.points, np.float64)
    centre = np.array([0.0, 0.0, 0.5 * (pts[:, 2].min() + pts[:, 2].max())])
    np.testing.assert_allclose(small.points, centre + 0.95 * (pts - centre), atol=1e-7)
    np.testing.assert_array_equal(small.normals, s.normals)
    # A convex solid shrunk about an interior point lies inside the original.
    assert box.mesh.contains(np.asarray(small.points)).all()
    custom = objects.scale_surface(s, 0.5, center=np.zeros(3))
    np.testing.assert_allclose(custom.points, 0.5 * pts, atol=1e-7)
    with pytest.raises(ValueError, match="factor"):
        objects.scale_surface(s, 0.0)


@pytest.mark.parametrize("name", BUILTIN_OBJECTS)
def test_object_extent_is_a_bounding_sphere_radius(name):
    obj = load_object(name)
    r = objects.object_extent(obj)
    ext = obj.mesh.extents
    # The smallest enclosing sphere is at least half the longest box side and at most the
    # box's half diagonal.
    assert 0.5 * ext.max() - 1e-9 <= r <= 0.5 * np.linalg.norm(ext) + 1e-9


def test_builtin_scale_and_mass():
    mug = load_object("mug")
    big = load_object("mug", scale=2.0)
    assert big.mesh.volume == pytest.approx(8 * mug.mesh.volume, rel=1e-6)
    assert big.mass == pytest.approx(8 * mug.mass)
    assert load_object("mug", mass=1.0).mass == 1.0
    assert load_object("mug") is mug  # cached: identical arguments give the same model
    with pytest.raises(ObjectError, match="scale"):
        load_object("mug", scale=-1.0)
    with pytest.raises(ObjectError, match="mass"):
        load_object("mug", mass=0.0)


def _box_mesh(size=(0.1, 0.06, 0.04)):
    box = trimesh.creation.box(size)
    box.apply_translation([0, 0, size[2] / 2])
    return box


def test_user_mesh_convex_loads_as_one_part(tmp_path):
    path = tmp_path / "crate.stl"
    _box_mesh().export(path)
    obj = load_object(path)
    assert obj.name == "crate" and len(obj.parts) == 1
    assert obj.mass == pytest.approx(objects.DEFAULT_DENSITY * 0.1 * 0.06 * 0.04, rel=1e-6)
    assert load_object(str(path), scale=0.5).mesh.volume == pytest.approx(
        obj.mesh.volume / 8, rel=1e-6)


def test_user_mesh_non_convex_is_decomposed(tmp_path):
    a = trimesh.creation.box([0.1, 0.02, 0.02])
    a.apply_translation([0.05, 0.01, 0.01])
    b = trimesh.creation.box([0.02, 0.1, 0.02])
    b.apply_translation([0.01, 0.05, 0.01])
    ell = trimesh.boolean.union([a, b], engine="manifold")
    path = tmp_path / "ell.obj"
    ell.export(path)
    obj = load_object(path)
    assert 2 <= len(obj.parts) <= objects.MAX_PARTS
    for p in obj.parts:
        assert p.convex_hull.volume == pytest.approx(p.volume, rel=1e-6)
    # CoACD approximates: the union of its hulls is close to, not exactly, the solid.
    union = trimesh.boolean.union(list(obj.parts), engine="manifold")
    assert union.volume == pytest.approx(ell.volume, rel=0.05)


def test_inside_out_mesh_is_reoriented(tmp_path):
    box = _box_mesh()
    box.invert()
    path = tmp_path / "inverted.ply"
    box.export(path)
    obj = load_object(path)
    assert obj.mesh.volume > 0


def test_open_mesh_can_be_repaired_on_request(tmp_path, caplog):
    box = _box_mesh()
    box.update_faces(np.arange(1, len(box.faces)))  # one triangle missing
    path = tmp_path / "holey.stl"
    box.export(path)
    with pytest.raises(ObjectError, match="not watertight"):
        load_object(path)
    with caplog.at_level(logging.WARNING, logger="nbpe.objects"):
        obj = load_object(path, repair=True)
    assert obj.mesh.is_watertight and "filled holes" in caplog.text


def _write(path, data):
    path.write_bytes(data)
    return path


def _bad_meshes(tmp_path):
    open_box = _box_mesh()
    open_box.update_faces(open_box.face_normals[:, 2] < 0.5)  # no lid
    # An open tube: its 32-edge holes are beyond trimesh.repair.fill_holes.
    tube = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32)
    tube.update_faces(np.abs(tube.face_normals[:, 2]) < 0.5)
    nan_obj = (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 nan\n"
               b"f 1 3 2\nf 1 2 4\nf 2 3 4\nf 1 4 3\n")
    return {
        "missing": (tmp_path / "nope.stl", "file not found"),
        "garbage": (_write(tmp_path / "garbage.stl", bytes(range(256)) * 7), "cannot read|no "
                    "triangles|not watertight|not finite"),
        "empty": (_write(tmp_path / "empty.stl", b""), "empty"),
        "no_faces": (_write(tmp_path / "points.obj", b"v 0 0 0\nv 1 0 0\n"), "no triangles"),
        "nan_vertex": (_write(tmp_path / "nan.obj", nan_obj), "not finite"),
        "open_box": (_write(tmp_path / "open.stl", open_box.export(file_type="stl")),
                     "not watertight"),
        "tube_repair": (_write(tmp_path / "tube.stl", tube.export(file_type="stl")),
                        "could not close"),
        "suffix": (_write(tmp_path / "mesh.dae", b"<xml/>"), "unsupported file type"),
    }


@pytest.mark.parametrize("case", ["missing", "garbage", "empty", "no_faces", "nan_vertex",
                                  "open_box", "tube_repair", "suffix"])
def test_bad_meshes_raise_object_error_naming_the_file(tmp_path, case):
    path, message = _bad_meshes(tmp_path)[case]
    with pytest.raises(ObjectError, match=message) as info:
        load_object(path, repair=(case == "tube_repair"))
    assert path.name in str(info.value)


def test_unknown_builtin_name_lists_the_builtins():
    with pytest.raises(ObjectError, match="mugg.*not a built-in.*mug, bottle"):
        load_object("mugg")


# --- symmetries -------------------------------------------------------------------------------


def _matrices(sym):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(sym.quats[:, [1, 2, 3, 0]]).as_matrix()


def _maps_vertices_onto_vertices(mesh, sym):
    """Independent check for polyhedra: each symmetry (about sym.center) permutes the vertices."""
    from scipy.spatial import cKDTree

    v = np.asarray(mesh.vertices, np.float64)
    tree = cKDTree(v)
    for m in _matrices(sym):
        d, _ = tree.query((v - sym.center) @ m.T + sym.center)
        assert d.max() < 1e-6


def test_box_has_identity_and_the_three_half_turns():
    box = load_object("box")
    sym = objects.symmetries(box)
    assert sym.axis is None and sym.order == 4
    np.testing.assert_allclose(sym.quats[0], [1, 0, 0, 0])
    # Half-turns about x, y, z: diagonal matrices with two -1 entries.
    diags = sorted(tuple(np.round(np.diag(m)).astype(int)) for m in _matrices(sym)[1:])
    assert diags == [(-1, -1, 1), (-1, 1, -1), (1, -1, -1)]
    for m in _matrices(sym):
        np.testing.assert_allclose(m, np.diag(np.diag(m)), atol=1e-9)
    # The flips keep the centroid (mid-height), not the object-frame origin (base centre).
    np.testing.assert_allclose(sym.center, [0, 0, 0.03], atol=1e-6)
    _maps_vertices_onto_vertices(box.mesh, sym)
    assert objects.symmetries(box) is sym  # cached


@pytest.mark.parametrize("name", ["mug", "drill"])
def test_mug_and_drill_have_only_the_identity(name):
    sym = objects.symmetries(load_object(name))
    assert sym.is_trivial
    np.testing.assert_allclose(sym.quats, [[1, 0, 0, 0]])


@pytest.mark.parametrize("name", ["bottle", "bowl"])
def test_bottle_and_bowl_are_bodies_of_revolution_about_z(name):
    sym = objects.symmetries(load_object(name))
    assert sym.axis is not None and abs(sym.axis[2]) == pytest.approx(1.0, abs=1e-6)
    assert sym.order == 1  # neither is the same upside down
    np.testing.assert_allclose(sym.center[:2], 0.0, atol=1e-6)


def test_user_cube_has_24_symmetries(tmp_path):
    path = tmp_path / "cube.stl"
    cube = trimesh.creation.box([0.1, 0.1, 0.1])
    cube.apply_translation([0, 0, 0.05])  # object frame: base at z = 0
    cube.export(path)
    obj = load_object(path)
    sym = objects.symmetries(obj)
    assert sym.axis is None and sym.order == 24
    mats = _matrices(sym)
    # All distinct, all signed permutations with determinant +1.
    assert len({tuple(np.round(m).astype(int).ravel()) for m in mats}) == 24
    np.testing.assert_allclose(np.abs(mats).sum(axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(mats), 1.0, atol=1e-9)
    _maps_vertices_onto_vertices(obj.mesh, sym)


def test_plain_cylinder_is_a_revolution_with_an_upside_down_flip(tmp_path):
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.12, sections=64)
    cyl.apply_translation([0, 0, 0.06])
    path = tmp_path / "can.stl"
    cyl.export(path)
    sym = objects.symmetries(load_object(path))
    assert sym.axis is not None and abs(sym.axis[2]) == pytest.approx(1.0, abs=1e-6)
    assert sym.order == 2  # identity and one flip that maps the axis to -axis
    flip = _matrices(sym)[1]
    assert flip @ sym.axis @ sym.axis == pytest.approx(-1.0, abs=1e-6)


def test_a_small_knob_breaks_the_cylinders_symmetries(tmp_path):
    """A 2 x 1.6 x 1.6 cm knob on a 7 x 10 cm cylinder (3 % of the surface, so the flipped or
    turned cylinder's samples land under the tolerance from the surface on average): only the
    identity is left, no axis of revolution."""
    body = trimesh.creation.cylinder(radius=0.035, height=0.10, sections=48)
    body.apply_translation([0, 0, 0.05])
    knob = trimesh.creation.box(extents=[0.02, 0.016, 0.016])
    knob.apply_translation([0.041, 0, 0.06])
    path = tmp_path / "knob.stl"
    trimesh.util.concatenate([body, knob]).export(path)
    sym = objects.symmetries(load_object(path))
    assert sym.axis is None and sym.is_trivial
    np.testing.assert_allclose(sym.quats, [[1, 0, 0, 0]])
    # Without the knob the same cylinder keeps its axis and its flip.
    body.export(tmp_path / "plain.stl")
    plain = objects.symmetries(load_object(tmp_path / "plain.stl"))
    assert plain.axis is not None and plain.order == 2


EVAL_MESHES = pathlib.Path(__file__).resolve().parents[1] / "assets" / "objects" / "eval"


@pytest.mark.parametrize(("name", "order"), [("notched_box", 1), ("d_puck", 2),
                                             ("l_bracket", 1), ("knob_cylinder", 1)])
def test_evaluation_objects_keep_only_the_symmetries_their_feature_leaves(name, order):
    """The evaluation's own objects (experiments/eval_objects.py): each small feature breaks
    the body's symmetries. The notch leaves the box none of its four; the flat leaves the disc
    no axis, only its upside-down flip about the flat's direction (+x)."""
    sym = objects.symmetries(load_object(EVAL_MESHES / f"{name}.stl"))
    assert sym.axis is None and sym.order == order
    if order == 2:
        flip = _matrices(sym)[1]
        np.testing.assert_allclose(flip @ [1.0, 0, 0], [1.0, 0, 0], atol=1e-6)
        np.testing.assert_allclose(flip @ [0, 0, 1.0], [0, 0, -1.0], atol=1e-6)


def test_symmetries_rejects_bad_tolerance():
    with pytest.raises(ValueError, match="tol"):
        objects.symmetries(load_object("box"), tol=0.0)
