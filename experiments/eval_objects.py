"""Objects of our own making for the evaluation, beside the five built-in ones.

The built-in objects are what the defaults were developed on; these test shapes the loop has
not been tuned to:

  knob_cylinder  nearly symmetric: a 7 cm x 10 cm cylinder whose only distinguishing feature
                 is a 2 x 1.6 x 1.6 cm knob on its +x side at 6 cm height (the side the
                 "full" occlusion camera cannot see).
  thin_plate     thin: a 12 x 8 x 1 cm plate standing on its 12 x 1 cm edge, 100 g.
  tall_bottle    tall and light: the built-in bottle scaled to 20 cm, 150 g.

The meshes are written to ``assets/objects/eval/`` (STL, watertight) by
``python experiments/eval_objects.py``; :func:`object_args` gives the scene keys
(``object``, ``mass``, ``scale``) of each.
"""

from __future__ import annotations

import pathlib
import sys
from typing import Any

ROOT = pathlib.Path(__file__).resolve().parents[1]
MESH_DIR = ROOT / "assets" / "objects" / "eval"

NAMES = ("knob_cylinder", "thin_plate", "tall_bottle")


def _knob_cylinder():
    import trimesh

    body = trimesh.creation.cylinder(radius=0.035, height=0.10, sections=48)
    body.apply_translation([0.0, 0.0, 0.05])
    knob = trimesh.creation.box(extents=[0.02, 0.016, 0.016])
    knob.apply_translation([0.035 + 0.006, 0.0, 0.06])
    return trimesh.boolean.union([body, knob], engine="manifold")


def _thin_plate():
    import trimesh

    plate = trimesh.creation.box(extents=[0.12, 0.01, 0.08])
    plate.apply_translation([0.0, 0.0, 0.04])
    return plate


_MAKERS = {"knob_cylinder": _knob_cylinder, "thin_plate": _thin_plate}
_MASS = {"knob_cylinder": 0.3, "thin_plate": 0.1, "tall_bottle": 0.15}


def mesh_path(name: str) -> pathlib.Path:
    return MESH_DIR / f"{name}.stl"


def object_args(name: str) -> dict[str, Any]:
    """The scene keys of an evaluation object: ``object`` (a built-in name or a mesh path),
    ``mass`` (kg) and ``scale``."""
    if name not in NAMES:
        raise ValueError(f"unknown evaluation object {name!r}; one of {NAMES}")
    if name == "tall_bottle":
        return {"object": "bottle", "mass": _MASS[name], "scale": 0.2 / 0.25}
    path = mesh_path(name)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: run python experiments/eval_objects.py")
    return {"object": str(path), "mass": _MASS[name], "scale": 1.0}


def write_meshes() -> list[pathlib.Path]:
    """Write the mesh objects' STL files (idempotent)."""
    MESH_DIR.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, make in _MAKERS.items():
        mesh = make()
        if not mesh.is_watertight:
            raise RuntimeError(f"{name}: the generated mesh is not watertight")
        mesh.export(mesh_path(name))
        paths.append(mesh_path(name))
    return paths


if __name__ == "__main__":
    for p in write_meshes():
        print(f"wrote {p.relative_to(ROOT)}")
    sys.exit(0)
