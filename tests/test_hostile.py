"""Hostile input, end to end: every malformed or implausible argument, mesh and scene file is
refused by ``nbpe.cli.main`` with exit status 2, exactly one line on stderr that names the
input, no traceback, and nothing left behind; before any heavy computation (each case fails in
the validation pass, seconds).

The refusals run ``cli.main`` in this process (stdout, stderr and the working folder redirected
for the call; an exception escaping it fails the test), so the interpreter and JAX start once
for the file; the one real run and the umask check start ``python -c`` as a user would."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import pathlib
import struct
import subprocess
import sys
import warnings

import numpy as np
import pytest
import trimesh
from _tiny import GROUP, TINY_CLI

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)

REPO = pathlib.Path(__file__).resolve().parent.parent
LIMIT_S = 300  # a validation failure takes seconds; this bounds a loaded 2-core machine


def _nbpe(args: list[str], cwd: pathlib.Path) -> subprocess.CompletedProcess:
    """``nbpe args`` run in ``cwd`` by ``cli.main`` in this process: its exit status (argparse's
    ``SystemExit`` included) and what it wrote to stdout and stderr. The CLI's warning handler
    is made afresh for the call, so its lines land in the captured stderr."""
    from nbpe import cli

    log = logging.getLogger("nbpe")
    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    saved = [h for h in log.handlers if getattr(h, "_nbpe_cli", False)]
    for h in saved:
        log.removeHandler(h)
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
                warnings.catch_warnings():
            warnings.simplefilter("default")
            try:
                code = cli.main(args)
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else 2
    finally:
        os.chdir(here)
        for h in [h for h in log.handlers if getattr(h, "_nbpe_cli", False)]:
            log.removeHandler(h)
        for h in saved:
            log.addHandler(h)
    return subprocess.CompletedProcess(["nbpe", *args], code, out.getvalue(), err.getvalue())


def _tree(folder: pathlib.Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def _refused(args: list[str], cwd: pathlib.Path, *names: str, warnings: int = 0) -> str:
    """Run ``nbpe args`` in ``cwd``; assert the refusal contract (after ``warnings`` warning
    lines); return the error line."""
    before = _tree(cwd)
    r = _nbpe(args, cwd)
    lines = r.stderr.strip().splitlines()
    assert all(w.startswith("nbpe: warning:") for w in lines[:warnings]), r.stderr
    lines = lines[warnings:]
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr
    assert len(lines) == 1, r.stderr
    assert "error" in lines[0], lines[0]
    for name in names:
        assert name in lines[0], (name, lines[0])
    assert _tree(cwd) == before, "output left behind"
    assert r.stdout == "", r.stdout
    return lines[0]


@pytest.fixture
def work(tmp_path):
    d = tmp_path / "work"
    d.mkdir()
    return d


# --- arguments ----------------------------------------------------------------------------

ARGS = {
    "seed_negative": (["run", "--seed", "-1"], ["--seed", "4294967295"]),
    "seed_overflow": (["run", "--seed", str(2**70)], ["--seed"]),
    "seed_repeats_a_smaller_one": (["run", "--seed", str(2**32)], ["--seed"]),
    "seed_not_integer": (["run", "--seed", "1.5"], ["--seed"]),
    "waypoints_one": (["run", "--waypoints", "1"], ["--waypoints", "[2,"]),
    "hypotheses_zero": (["run", "--hypotheses", "0"], ["--hypotheses"]),
    "hypotheses_huge": (["run", "--hypotheses", "100000000"], ["--hypotheses"]),
    "candidates_text": (["run", "--candidates", "many"], ["--candidates"]),
    "points_negative": (["run", "--points", "-5"], ["--points"]),
    "max_actions_zero": (["run", "--max-actions", "0"], ["--max-actions"]),
    "entropy_nan": (["run", "--entropy-threshold", "nan"], ["--entropy-threshold"]),
    "entropy_negative": (["run", "--entropy-threshold", "-1"], ["--entropy-threshold"]),
    "scale_zero": (["run", "--scale", "0"], ["--scale"]),
    "scale_inf": (["run", "--scale", "inf"], ["--scale"]),
    "object_empty": (["run", "--object", ""], ["--object", "empty"]),
    "object_blank": (["run", "--object", "  "], ["--object", "empty"]),
    "scene_empty": (["run", "--scene", ""], ["--scene"]),
    "out_empty": (["run", "--out", ""], ["--out"]),
    "hand_unknown": (["run", "--hand", "claw"], ["--hand"]),
    "unknown_flag": (["run", "--hypothesis", "5"], ["--hypothesis"]),
    "unknown_command": (["fly"], ["fly"]),
    "no_command": ([], ["command"]),
}


@pytest.mark.parametrize("case", sorted(ARGS))
def test_bad_argument_is_refused_by_the_parser(work, case):
    args, names = ARGS[case]
    _refused(args, work, *names)


def test_out_is_checked_before_the_run(work):
    (work / "file.txt").write_text("x")
    _refused(["run", "--out", "file.txt"], work, "--out", "existing file")
    _refused(["run", "--out", "file.txt/run"], work, "--out", "is a file")
    (work / "old").mkdir()
    (work / "old" / "metrics.json").write_text("{}")
    _refused(["run", "--out", "old"], work, "--out", "already holds a run")
    _refused(["run", "--out", "/proc/nbpe-run"], work, "--out", "cannot write")


def test_scene_write_target_is_checked(work):
    (work / "folder").mkdir()
    _refused(["scene", "--write", "folder"], work, "--write", "is a folder")
    (work / "file.txt").write_text("x")
    _refused(["scene", "--write", "file.txt/s.toml"], work, "--write", "is a file")


def test_flags_that_need_one_object_are_refused_for_several(work):
    (work / "two.toml").write_text(
        '[[objects]]\nobject = "mug"\npose = [0.0, 0.08, 0.0, 1.0, 0.0, 0.0, 0.0]\n'
        '[[objects]]\nobject = "box"\npose = [0.0, -0.08, 0.0, 1.0, 0.0, 0.0, 0.0]\n')
    _refused(["run", "--scene", "two.toml", "--object", "bowl"], work, "--object", "2")
    _refused(["run", "--scene", "two.toml", "--scale", "2"], work, "--scale")


# --- meshes -------------------------------------------------------------------------------

def _box(size=(0.06, 0.05, 0.04)) -> trimesh.Trimesh:
    m = trimesh.creation.box(size)
    m.apply_translation((0.0, 0.0, size[2] / 2))
    return m


def _write_mesh(folder: pathlib.Path, name: str) -> str:
    """A malformed or implausible mesh file ``name`` (its case) in ``folder``."""
    path = folder / name
    rng = np.random.default_rng(0)
    stem, suffix = name.rsplit(".", 1)
    if stem == "random":
        path.write_bytes(rng.bytes(3000))  # not UTF-8: trimesh's text decoding path
    elif stem == "lying_count":  # binary STL header claiming 1000 triangles, holding 3
        path.write_bytes(b"\0" * 80 + struct.pack("<I", 1000) + rng.bytes(50 * 3))
    elif stem == "truncated":
        data = _box().export(file_type=suffix)
        data = data.encode() if isinstance(data, str) else data
        path.write_bytes(data[: len(data) // 3])
    elif stem == "latin1":  # text with a non-UTF-8 byte and a short vertex
        path.write_bytes(b"# caf\xe9\nv 0 0\nf 1 2 3\n" if suffix == "obj" else
                         b"solid caf\xe9\n facet normal 0 0 1\n  outer loop\n   vertex 0 0\n")
    elif stem == "empty":
        path.write_bytes(b"")
    elif stem == "nan":
        path.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\n"
                        "f 2 3 4\n")
    elif stem == "open":
        m = _box()
        m.update_faces(np.arange(1, len(m.faces)))
        m.export(path)
    elif stem == "huge":  # a mesh in millimetres: 60 mm read as 60 m
        m = _box()
        m.apply_scale(1000.0)
        m.export(path)
    elif stem == "flat":  # a 5 cm plate 10 um thick: no point of it above the table crop
        m = _box((0.05, 0.05, 1e-5))
        m.export(path)
    elif stem == "dense":  # 327,680 triangles
        m = trimesh.creation.icosphere(subdivisions=7, radius=0.03)
        m.apply_translation((0.0, 0.0, 0.03))
        m.export(path)
    elif stem == "tiny":  # 0.5 mm
        m = _box((0.0005, 0.0005, 0.0005))
        m.export(path)
    else:
        raise AssertionError(name)
    return name


MESHES = {
    "random.stl": ["random.stl"], "random.obj": ["random.obj"], "random.ply": ["random.ply"],
    "lying_count.stl": ["lying_count.stl"], "truncated.ply": ["truncated.ply"],
    "truncated.stl": ["truncated.stl"], "latin1.obj": ["latin1.obj"],
    "latin1.stl": ["latin1.stl"], "empty.obj": ["empty.obj", "empty"],
    "nan.obj": ["nan.obj", "not finite"], "open.stl": ["open.stl", "--repair"],
    "huge.stl": ["huge.stl", "scale = 0.001"], "tiny.stl": ["tiny.stl", "scale ="],
    "flat.stl": ["flat.stl", "pixels"], "dense.stl": ["dense.stl", "triangles", "decimate"],
}


@pytest.mark.parametrize("name", sorted(MESHES))
def test_bad_mesh_is_refused(work, name):
    _write_mesh(work, name)
    line = _refused(["run", "--object", name], work, *MESHES[name])
    assert "No module named" not in line and "import of" not in line, line


def test_unsupported_and_missing_mesh(work):
    (work / "mesh.gltf").write_text("{}")
    _refused(["run", "--object", "mesh.gltf"], work, "mesh.gltf")
    _refused(["run", "--object", "missing.stl"], work, "missing.stl")
    _refused(["run", "--object", "teapot"], work, "teapot")


def test_repair_flag_reaches_the_mesh(work):
    """``--repair`` fills the hole, so the (floating) repaired mesh reaches the next check."""
    m = _box()
    m.apply_translation((0.0, 0.0, 0.05))
    m.update_faces(np.arange(1, len(m.faces)))
    m.export(work / "open_floating.stl")
    _refused(["run", "--object", "open_floating.stl"], work, "--repair")
    _refused(["run", "--object", "open_floating.stl", "--repair"], work, "floats",
             warnings=1)


def test_scale_flag_reaches_the_mesh(work):
    _write_mesh(work, "huge.stl")
    # scaled to 6 cm it passes the size check and fails the next one: it floats 20 mm
    m = _box()
    m.apply_translation((0.0, 0.0, 0.02))
    m.apply_scale(1000.0)
    m.export(work / "huge_floating.stl")
    _refused(["run", "--object", "huge_floating.stl", "--scale", "0.001"], work, "floats")


# --- scene files --------------------------------------------------------------------------

SCENES = {
    "sunk": ("object_pose = [0.0, 0.0, -0.03, 1.0, 0.0, 0.0, 0.0]\n", ["sunk", "z = 0"]),
    "floating": ("object_pose = [0.0, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0]\n", ["floats"]),
    "off_table": ("object_pose = [0.0, 0.7, 0.0, 1.0, 0.0, 0.0, 0.0]\n", ["table"]),
    "outside_grid": ("object_pose = [1.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]\n"
                     "[table]\nhalf_extents = [2.0, 2.0]\n", ["grid box", "grid_upper"]),
    "behind_camera": ("[camera]\nlook_at = [-1.0, 0.0, 0.4]\n", ["behind the camera"]),
    "beyond_range": ("[camera]\nmax_range = 0.3\n", ["max_range"]),
    "outside_image": ("[camera]\nlook_at = [0.0, 0.6, 0.05]\n", ["image"]),
    "camera_inside": ("object = \"bottle\"\n[camera]\nposition = [0.0, 0.0, 0.1]\n"
                      "look_at = [1.0, 0.0, 0.1]\n", ["camera", "inside"]),
    "cell_tiny": ("grid_cell = 1e-9\n", ["grid_cell"]),
    "cells_per_axis": ("grid_cell = 0.001\ngrid_lower = [-1.5, -0.15, -0.02]\n"
                       "grid_upper = [1.5, 0.15, 0.18]\n", ["grid_cell", "cells"]),
    "cells_in_all": ("grid_cell = 0.001\ngrid_lower = [-0.5, -0.5, -0.02]\n"
                     "grid_upper = [0.5, 0.5, 0.18]\n", ["grid_cell", "cells"]),
    "camera_huge": ("[camera]\nwidth = 200000\nheight = 150000\n", ["camera.width"]),
    "mass_tiny": ("object = \"box\"\nmass = 1e-9\n", ["mass", "density"]),
    "mass_huge": ("object = \"box\"\nmass = 1e6\n", ["mass", "density"]),
    "seed_large": ("seed = 4294967296\n", ["seed"]),
    "seed_negative": ("seed = -1\n", ["seed"]),
    "object_empty": ("object = \"\"\n", ["object", "non-empty"]),
    "unknown_key": ("objekt = \"mug\"\n", ["objekt"]),
    "bad_quaternion": ("object_pose = [0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0]\n", ["quaternion"]),
    "toml_syntax": ("object = \n", ["cannot parse"]),
    "wrong_type": ("grid_cell = \"fine\"\n", ["grid_cell"]),
    "nan_pose": ("object_pose = [nan, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]\n", ["object_pose"]),
    "objects_overlap": ("[[objects]]\nobject = \"mug\"\n[[objects]]\nobject = \"box\"\n",
                        ["overlap"]),
    "objects_one_sunk": ("[[objects]]\nobject = \"mug\"\npose = [0.0, 0.08, 0.0, 1.0, 0.0, "
                         "0.0, 0.0]\n[[objects]]\nobject = \"box\"\npose = [0.0, -0.08, "
                         "-0.02, 1.0, 0.0, 0.0, 0.0]\n", ["'box'", "sunk"]),
}


@pytest.mark.parametrize("case", sorted(SCENES))
def test_bad_scene_file_is_refused(work, case):
    text, names = SCENES[case]
    (work / f"{case}.toml").write_text(text)
    _refused(["run", "--scene", f"{case}.toml"], work, *names)


def test_unreadable_scene_files(work):
    (work / "latin1.toml").write_bytes(b"object = \"caf\xe9\"\n")
    _refused(["run", "--scene", "latin1.toml"], work, "latin1.toml")
    (work / "list.json").write_text("[1, 2]")
    _refused(["run", "--scene", "list.json"], work, "list.json")
    (work / "scene.yaml").write_text("object: mug\n")
    _refused(["run", "--scene", "scene.yaml"], work, "scene.yaml")
    _refused(["run", "--scene", "missing.toml"], work, "missing.toml")
    (work / "dir.toml").mkdir()
    _refused(["run", "--scene", "dir.toml"], work, "dir.toml")


# --- resources ----------------------------------------------------------------------------

@pytest.mark.slow
def test_run_too_large_for_the_memory_is_refused(work):
    """The estimate (belief and scorer) is refused before anything is allocated, naming the
    number and the flags (imports JAX and compiles the robot model: slower than the rest)."""
    line = _refused(["run", "--hypotheses", "1000000", "--points", "100000"], work,
                    "GB", "--hypotheses")
    assert "available" in line


# --- the command line itself ------------------------------------------------------------

def test_help_imports_no_heavy_module(tmp_path):
    code = ("import sys, time\nt = time.process_time()\nfrom nbpe import cli\n"
            "for argv in (['--help'], ['run', '--help'], ['run', '--seed', '-1']):\n"
            "    try:\n        cli.main(argv)\n    except SystemExit:\n        pass\n"
            "heavy = [m for m in ('jax', 'mujoco', 'trimesh', 'numpy', 'scipy', 'nbpe.scene')"
            " if m in sys.modules]\n"
            "print('HEAVY', heavy, 'CPU', time.process_time() - t, file=sys.stderr)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                       text=True, env=dict(os.environ, PYTHONPATH=str(REPO)), timeout=LIMIT_S)
    line = [t for t in r.stderr.splitlines() if t.startswith("HEAVY")][0]
    assert line.startswith("HEAVY []"), line
    assert float(line.split()[-1]) < 1.0, line  # CPU seconds: what the load does not inflate


def test_import_nbpe_is_lazy_and_complete(tmp_path):
    code = ("import sys\nimport nbpe\nassert 'jax' not in sys.modules, 'jax imported'\n"
            "from nbpe import gain, se3, make_scorer\nassert gain.make_scorer is make_scorer\n"
            "assert nbpe.episode.run_episode is nbpe.run_episode\n"
            "missing = [n for n in nbpe.__all__ if not hasattr(nbpe, n)]\n"
            "assert not missing, missing\nassert nbpe.__all__ == sorted(nbpe.__all__)\n"
            "assert set(nbpe.__all__) <= set(dir(nbpe))\n"
            "try:\n    nbpe.no_such_name\nexcept AttributeError:\n    pass\n"
            "else:\n    raise SystemExit('no AttributeError')\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                       text=True, env=dict(os.environ, PYTHONPATH=str(REPO)), timeout=LIMIT_S)
    assert r.returncode == 0, r.stderr[-3000:]


# --- point clouds (nbpe.sensing.load_cloud) ---------------------------------------------

CLOUDS = {
    "random.ply": b"\x00\xff" * 500,
    "truncated.ply": b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                     b"property float y\nproperty float z\nend_header\n0 0 0\n1 1\n",
    "empty.xyz": b"",
    "two_columns.xyz": b"1 2\n3 4\n",
    "words.txt": b"one two three\n",
    "nan_only.xyz": b"nan nan nan\ninf 0 0\n",
    "latin1.xyz": b"0 0 0\ncaf\xe9 1 2\n",
    "binary.pcd": b"VERSION .7\nFIELDS x y z\nDATA binary\n" + b"\x01" * 64,
    "cloud.las": b"LASF",
}


@pytest.mark.parametrize("name", sorted(CLOUDS))
def test_bad_cloud_is_one_line_naming_the_file(tmp_path, name):
    from nbpe import limits, sensing

    path = tmp_path / name
    path.write_bytes(CLOUDS[name])
    with pytest.raises(limits.InputError) as info:
        sensing.load_cloud(path, origin=(0.0, 0.0, 1.0))
    message = str(info.value)
    assert name in message and "\n" not in message, message


def test_cloud_origin_and_neighbours_are_checked(tmp_path):
    from nbpe import limits, sensing

    path = tmp_path / "ok.xyz"
    path.write_text("\n".join(f"{i * 0.01} {j * 0.01} 0" for i in range(5) for j in range(5)))
    for origin in ((0.0, float("nan"), 1.0), (0.0, 1.0)):
        with pytest.raises(limits.InputError, match="origin"):
            sensing.load_cloud(path, origin=origin)
    with pytest.raises(limits.InputError, match="k must be"):
        sensing.load_cloud(path, origin=(0.0, 0.0, 1.0), k=2)


# --- files written follow the umask ---------------------------------------------------------

@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_written_files_follow_the_umask(tmp_path, umask):
    from nbpe import io

    old = os.umask(umask)
    try:
        io.atomic_write_text(tmp_path / "a.txt", "x")
        io.atomic_write_json(tmp_path / "sub" / "b.json", {"a": 1})
        with open(tmp_path / "reference.txt", "w") as f:  # what any other file gets
            f.write("x")
    finally:
        os.umask(old)
    want = (tmp_path / "reference.txt").stat().st_mode & 0o777
    assert want == 0o666 & ~umask
    for p in (tmp_path / "a.txt", tmp_path / "sub" / "b.json"):
        assert p.stat().st_mode & 0o777 == want, (p, oct(p.stat().st_mode))
    assert not list(tmp_path.rglob("*.tmp"))


# --- every mesh path runs on the declared dependencies --------------------------------------

_BLOCKER = '''
import importlib.abc, sys
BLOCKED = set(sys.argv[1].split(","))
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (undeclared)", name=name)
        return None
sys.meta_path.insert(0, Block())
import pathlib
from nbpe import objects
bad = []
for f in sorted(pathlib.Path(sys.argv[2]).iterdir()):
    try:
        objects.load_object(f, repair=True)
    except objects.ObjectError as exc:
        if "No module named" in str(exc) or "undeclared" in str(exc):
            bad.append(f"{f.name}: {exc}")
    except ModuleNotFoundError as exc:
        bad.append(f"{f.name}: {exc}")
print("BAD", bad)
'''


def _undeclared_modules() -> set[str]:
    """Top-level modules installed here whose distribution is not nbpe's declared runtime
    dependency, nor one of theirs (transitively)."""
    import importlib.metadata as md
    import re
    import tomllib

    def canon(name: str) -> str:
        return re.sub(r"[-_.]+", "-", name).lower()

    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    stack = [re.split(r"[ ;<>=!~\[(]", r, maxsplit=1)[0] for r in declared]
    closure: set[str] = set()
    while stack:
        name = canon(stack.pop())
        if name in closure:
            continue
        closure.add(name)
        try:
            reqs = md.requires(name) or []
        except md.PackageNotFoundError:
            continue
        stack += [re.split(r"[ ;<>=!~\[(]", r, maxsplit=1)[0] for r in reqs if "extra" not in r]
    return {mod for mod, dists in md.packages_distributions().items()
            if not any(canon(d) in closure for d in dists) and mod.isidentifier()
            and mod not in sys.stdlib_module_names and canon(mod) != "nbpe"}


def test_every_mesh_path_needs_only_declared_dependencies(tmp_path):
    """Each mesh format's load (good files, corrupt ones that take the text-decoding path, a
    mesh with a hole to repair, a non-convex one to decompose) with every undeclared module
    made unimportable: no error may be a missing module."""
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    box = _box()
    for fmt in ("obj", "ply", "stl"):
        box.export(meshes / f"box.{fmt}")
    box.export(meshes / "box_ascii.stl", file_type="stl_ascii")
    box.export(meshes / "box_ascii.ply", encoding="ascii")
    ring = trimesh.creation.annulus(0.02, 0.04, 0.05)
    ring.apply_translation((0.0, 0.0, 0.025))
    ring.export(meshes / "ring.stl")
    for name in ("random.stl", "random.obj", "random.ply", "lying_count.stl", "latin1.obj",
                 "latin1.stl", "open.stl"):
        _write_mesh(meshes, name)
    blocked = _undeclared_modules()
    r = subprocess.run([sys.executable, "-c", _BLOCKER, ",".join(sorted(blocked)), str(meshes)],
                       capture_output=True, text=True, cwd=tmp_path, timeout=LIMIT_S,
                       env=dict(os.environ, PYTHONPATH=str(REPO)))
    out = [t for t in r.stdout.splitlines() if t.startswith("BAD")]
    assert out == ["BAD []"], (r.stdout[-3000:], r.stderr[-3000:])


# --- plausible scenes pass -------------------------------------------------------------------

def test_plausible_scenes_pass_the_checks():
    """What the experiments and the shipped scene use is accepted: every built-in in the
    default scene and the experiments' grid of objects x masses x sizes x camera placements,
    the multi-object scenes, the shipped default scene file."""
    import dataclasses
    import itertools

    sys.path.insert(0, str(REPO / "experiments"))
    try:
        import _sweep
        import ablate_primitives
        import multi_object
    finally:
        sys.path.remove(str(REPO / "experiments"))
    from nbpe import objects, preflight
    from nbpe import scene as sc

    for name in objects.BUILTIN_OBJECTS:
        preflight.check_scene(dataclasses.replace(sc.default_scene(), object=name))
    for name, mass, scale, occ in itertools.product(
            objects.BUILTIN_OBJECTS, ablate_primitives.MASSES, ablate_primitives.SCALES,
            _sweep.OCCLUSION_CAMERAS):
        preflight.check_scene(_sweep.make_scene(object=name, mass=mass, scale=scale,
                                                occlusion=occ))
    for name in multi_object.SCENES:
        preflight.check_scene(multi_object.make_scene(name))
    preflight.check_scene(sc.load_scene(REPO / "assets" / "scenes" / "default.toml"))


def test_memory_estimate_of_the_default_run_fits_and_grows_with_the_sizes():
    from nbpe import episode, preflight
    from nbpe import scene as sc

    scene = sc.default_scene()
    small = preflight.check_memory(scene, episode.auto_config())
    assert small["total"] < 2**30  # the default run: well under a gigabyte
    big = preflight.check_memory(scene, episode.auto_config(n_hypotheses=4096), host=2**50)
    assert big["belief"] == 16 * small["belief"] and big["scorer"] > small["scorer"]
    assert big["grid"] == small["grid"] and big["camera"] == small["camera"]
    from nbpe import limits

    with pytest.raises(limits.InputError, match="--hypotheses"):
        preflight.check_memory(scene, episode.auto_config(n_hypotheses=4096),
                               host=small["total"])


def test_table_crop_is_the_priors_and_the_segmentations():
    from nbpe import multi, preflight, prior

    assert preflight.TABLE_CROP == prior.PriorConfig().table_crop == multi.MultiConfig(
    ).table_crop
    assert preflight.MIN_VISIBLE_PIXELS >= multi.MultiConfig().min_segment_points


# --- the state-folder commands: estimate, plan, update ----------------------------------------

NEW_COMMAND_ARGS = {
    "estimate_no_source": (["estimate", "--out", "st"], ["--cloud"]),
    "estimate_no_out": (["estimate", "--cloud", "c.xyz"], ["--out"]),
    "estimate_both_sources": (["estimate", "--cloud", "c.xyz", "--depth", "d.npy", "--out",
                               "st"], ["--depth"]),
    "estimate_seed": (["estimate", "--cloud", "c.xyz", "--out", "st", "--seed", "-3"],
                      ["--seed"]),
    "estimate_cloud_scale": (["estimate", "--cloud", "c.xyz", "--out", "st", "--cloud-scale",
                              "0"], ["--cloud-scale"]),
    "estimate_frame": (["estimate", "--cloud", "c.xyz", "--out", "st", "--cloud-frame", "moon"],
                       ["--cloud-frame"]),
    "estimate_waypoints": (["estimate", "--cloud", "c.xyz", "--out", "st", "--waypoints", "1"],
                           ["--waypoints"]),
    "estimate_empty_object": (["estimate", "--cloud", "c.xyz", "--out", "st", "--object", ""],
                              ["--object"]),
    "plan_no_state": (["plan"], ["state"]),
    "update_no_outcome": (["update", "st"], ["outcome"]),
}


@pytest.mark.parametrize("case", sorted(NEW_COMMAND_ARGS))
def test_bad_argument_of_the_state_commands(work, case):
    args, names = NEW_COMMAND_ARGS[case]
    _refused(args, work, *names)


@pytest.mark.parametrize("name", ["random.ply", "empty.xyz", "two_columns.xyz", "latin1.xyz",
                                  "binary.pcd", "cloud.las"])
def test_bad_cloud_file_of_estimate(work, name):
    (work / name).write_bytes(CLOUDS[name])
    _refused(["estimate", "--cloud", name, "--out", "st"], work, name)


def test_bad_inputs_of_plan_and_update(work):
    _refused(["plan", "nothing"], work, "nothing")
    (work / "file.txt").write_text("x")
    _refused(["plan", "file.txt"], work, "file.txt")
    (work / "outcome.json").write_text("{not json")
    _refused(["update", "nothing", "outcome.json"], work, "nothing")


@pytest.mark.slow
def test_a_plausible_run_passes_the_checks_and_writes_files_by_the_umask(work):
    """The checks let a real (tiny) run through; its files follow the umask, and the same
    --out is then refused as a previous run."""
    # The suite's tiny loop (tests/_tiny.py: compiled once in this file's worker group), and
    # without the physics check's and the turn search's replays, which the checks and the
    # files' modes do not depend on. The umask is the process's: set for the run, then restored
    # (a pytest worker runs one test at a time).
    args = ["run", *TINY_CLI, "--max-actions", "1", "--no-physics-check", "--no-turn-search",
            "--no-figures", "--quiet", "--out", "run"]
    old = os.umask(0o027)
    try:
        r = _nbpe(args, work)
    finally:
        os.umask(old)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    files = [p for p in (work / "run").rglob("*") if p.is_file()]
    assert (work / "run" / "metrics.json") in files
    assert {p.stat().st_mode & 0o777 for p in files} == {0o640}
    _refused(args, work, "--out", "already holds a run")


def test_a_long_decomposition_is_announced(tmp_path, monkeypatch, caplog):
    from nbpe import limits, objects

    ring = trimesh.creation.annulus(0.02, 0.04, 0.05, sections=24)
    ring.apply_translation((0.0, 0.0, 0.025))
    ring.export(tmp_path / "ring.stl")
    monkeypatch.setattr(limits, "SLOW_MESH_FACES", 10)
    with caplog.at_level("WARNING", logger="nbpe.objects"):
        objects.load_object(tmp_path / "ring.stl")
    assert any("can take minutes" in r.getMessage() for r in caplog.records)


def test_out_of_estimate_and_plan_is_checked_first(work):
    """Before the cloud is even read (it is absent here)."""
    (work / "file.txt").write_text("x")
    _refused(["estimate", "--cloud", "absent.xyz", "--out", "file.txt"], work, "--out",
             "existing file")
    _refused(["estimate", "--cloud", "absent.xyz", "--out", "/proc/nbpe-state"], work, "--out",
             "cannot write")
    (work / "old").mkdir()
    (work / "old" / "state.json").write_text("{}")
    _refused(["estimate", "--cloud", "absent.xyz", "--out", "old"], work, "--out",
             "already holds a state")
    (work / "folder").mkdir()
    _refused(["plan", "nothing", "--out", "folder"], work, "--out", "is a folder")


def test_a_mujoco_compile_error_becomes_one_line_with_the_fix(monkeypatch):
    """MuJoCo's own (two-line) wording never reaches the user as a traceback."""
    from nbpe import preflight
    from nbpe import scene as sc

    class _Refusing:
        def compile(self):
            raise ValueError("Error: inertia must have positive eigenvalues\nElement 'object'")

    monkeypatch.setattr(preflight, "build_spec", lambda scene: _Refusing())
    with pytest.raises(sc.SceneError) as info:
        preflight.check_scene(sc.default_scene())
    message = str(info.value)
    assert "\n" not in message and "MuJoCo cannot simulate" in message and "scale" in message
