"""Session 28-29's table: every stop model against the C engine's stops under the loop's
executor (``validate_stop_model.py --gentle``), per problem and primitive.

Reads, for each problem NAME in this folder, ``validate_c_gentle_NAME.json`` (physics, the
planner's recorded fields), ``sdf_c_gentle_NAME.json`` (``sdf_stops.py``: the cell-free stop
with 2 and 3 arm links) and ``kinematic_c_gentle_NAME.json`` (``kinematic_stops.py``: MuJoCo's
exact geometry at the planned joints), and prints agreement within +-1 waypoint,
all / spring / grasp / poke, with physics' own stop against its first contact and the pushes
at the stop. Nothing is typed in: every number comes from those files.

    python experiments/results/stopmodel/session28/summarise.py > summary.log
"""

from __future__ import annotations

import json
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
PRIMS = ("all", "spring", "grasp", "poke")
COLUMNS = (("the planner's fields", "sdf", "recorded_fast"),
           ("SDF, 2 arm links", "sdf", "sdf_covering_0.75_arm2_-1mm"),
           ("SDF, 3 arm links (SdfPlanning)", "sdf", "sdf_covering_0.75_arm3_-1mm"),
           ("kinematic (planned joints)", "kinematic", "kinematic_planned"),
           ("physics vs its first contact", "sdf", "physics_vs_first_contact"))


def _cell(table: dict) -> str:
    return " / ".join(f"{table[p]['agree_1']:.3f}" if p in table else "-" for p in PRIMS)


def main() -> None:
    names = sorted(p.name[len("validate_c_gentle_"):-len(".json")]
                   for p in HERE.glob("validate_c_gentle_*.json"))
    print("Within +-1 waypoint of the C engine's stop under the loop's executor, "
          "all / spring / grasp / poke (4,096 pairs per problem unless named)\n")
    print("| problem | " + " | ".join(c[0] for c in COLUMNS)
          + " | pairs | contact without stop | push at stop mean / max (mm) |")
    print("| --- " * (len(COLUMNS) + 4) + "|")
    for name in names:
        val = json.loads((HERE / f"validate_c_gentle_{name}.json").read_text())
        files = {k: HERE / f"{k}_c_gentle_{name}.json" for k in ("sdf", "kinematic")}
        res = {k: json.loads(f.read_text())["results"] if f.exists() else {}
               for k, f in files.items()}
        cells = [_cell(res[src][key]) if key in res[src] else "(not scored)"
                 for _, src, key in COLUMNS]
        d = val["diagnostics"]
        print(f"| {name} | " + " | ".join(cells)
              + f" | {val['sizes']['pairs']} | {d['physics_contact_without_stop']} | "
              f"{d['disp_at_stop_mm_mean']:.2f} / {d['disp_at_stop_mm_max']:.1f} |")


if __name__ == "__main__":
    main()
