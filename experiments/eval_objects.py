"""Objects of our own making for the evaluation, beside the five built-in ones.

The built-in objects are what the defaults were developed on; these test shapes the loop has
not been tuned to:

  knob_cylinder  nearly symmetric: a 7 cm x 10 cm cylinder whose only distinguishing feature
                 is a 2 x 1.6 x 1.6 cm knob on its +x side at 6 cm height (the side the
                 "full" occlusion camera cannot see).
  thin_plate     thin: a 12 x 8 x 1 cm plate standing on its 12 x 1 cm edge, 100 g.
  tall_bottle    tall and light: the built-in bottle scaled to 20 cm, 150 g.
  notched_box    nearly symmetric, a missing feature: an 8 x 6 x 5 cm box with a 2 x 2 cm
                 notch cut through its height at the (+x, +y) edge, 200 g; without the notch
                 the box has four symmetries, so the notch alone tells its turn.
  d_puck         low and nearly symmetric: a 9 cm wide, 3 cm tall disc with a flat cut 1 cm
                 deep on its +x side, 150 g.
  l_bracket      thin and asymmetric: two 1 cm plates, 7 cm tall, meeting in an L (10 cm
                 along x, 5 cm along +y from its +x end), 120 g.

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

NAMES = ("knob_cylinder", "thin_plate", "tall_bottle", "notched_box", "d_puck", "l_bracket")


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


def _notched_box():
    import trimesh

    box = trimesh.creation.box(extents=[0.08, 0.06, 0.05])
    box.apply_translation([0.0, 0.0, 0.025])
    notch = trimesh.creation.box(extents=[0.02, 0.02, 0.07])  # taller: a clean cut
    notch.apply_translation([0.04 - 0.01, 0.03 - 0.01, 0.025])
    return trimesh.boolean.difference([box, notch], engine="manifold")


def _d_puck():
    import trimesh

    disc = trimesh.creation.cylinder(radius=0.045, height=0.03, sections=64)
    disc.apply_translation([0.0, 0.0, 0.015])
    cut = trimesh.creation.box(extents=[0.03, 0.12, 0.05])
    cut.apply_translation([0.035 + 0.015, 0.0, 0.015])  # everything beyond x = 3.5 cm
    return trimesh.boolean.difference([disc, cut], engine="manifold")


def _l_bracket():
    import trimesh

    long = trimesh.creation.box(extents=[0.10, 0.01, 0.07])
    long.apply_translation([0.0, 0.0, 0.035])
    short = trimesh.creation.box(extents=[0.01, 0.05, 0.07])
    short.apply_translation([0.045, 0.025 - 0.005, 0.035])
    return trimesh.boolean.union([long, short], engine="manifold")


_MAKERS = {"knob_cylinder": _knob_cylinder, "thin_plate": _thin_plate,
           "notched_box": _notched_box, "d_puck": _d_puck, "l_bracket": _l_bracket}
_MASS = {"knob_cylinder": 0.3, "thin_plate": 0.1, "tall_bottle": 0.15, "notched_box": 0.2,
         "d_puck": 0.15, "l_bracket": 0.12}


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
