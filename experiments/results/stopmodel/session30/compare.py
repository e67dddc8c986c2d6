"""Session 30's table: the four held-out stop-model problems in MJX under the loop's executor
(``validate_stop_model.py --engine mjx``, ``--gentle``; this folder's
``validate_mjx_gentle_NAME.json``) against the C engine's rollouts of the same pairs
(``../session28/validate_c_gentle_NAME.json``), and every stop model against MJX's physics.

Per problem: MJX's stop waypoint against the C engine's (equal, within +-1, same reason), then
agreement within +-1 waypoint, all / spring / grasp / poke, of the planner's fields (recorded
in the validation), the cell-free stop with 3 arm links (``../session28/sdf_c_gentle_NAME.json``)
and MuJoCo's exact geometry at the planned joints (``kinematic_c_gentle_NAME.json``), with
MJX's physics as the reference and, beside it, the C engine's. Nothing is typed in.

    python experiments/results/stopmodel/session30/compare.py > summary.log
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from nbpe.validation import stop_agreement

HERE = pathlib.Path(__file__).resolve().parent
S28 = HERE.parent / "session28"
PRIMS = ("all", "spring", "grasp", "poke")
T_N = 32


def _models(name: str, c: dict) -> dict[str, np.ndarray]:
    sdf = json.loads((S28 / f"sdf_c_gentle_{name}.json").read_text())["sdf_stop"]
    kin = json.loads((S28 / f"kinematic_c_gentle_{name}.json").read_text())["kinematic_stop"]
    return {"fields": np.asarray(c["pairs_detail"]["fast_stop"]),
            "SDF 3 links": np.asarray(sdf["sdf_covering_0.75_arm3_-1mm"]),
            "kinematic": np.asarray(kin["planned"])}


def _cell(phys: np.ndarray, fast: np.ndarray, prim: np.ndarray) -> str:
    t = stop_agreement(phys, fast, prim, T_N, window=1)
    return " / ".join(f"{t[p]['agreement']:.3f}" for p in PRIMS)


def main() -> None:
    names = sorted(p.name[len("validate_mjx_gentle_"):-len(".json")]
                   for p in HERE.glob("validate_mjx_gentle_*.json"))
    print("MJX under the loop's executor against the C engine, same pairs (4,096 per problem)\n")
    print("| problem | device | pairs per substep count | pairs per lead-in | starts blocked | "
          "MJX = C stop | within +-1 | same reason | MJX = C stop, unblocked | "
          "MJX rollout s (compile s) |")
    print("| --- " * 10 + "|")
    rows = []
    for name in names:
        m = json.loads((HERE / f"validate_mjx_gentle_{name}.json").read_text())
        c = json.loads((S28 / f"validate_c_gentle_{name}.json").read_text())
        pm, pc = m["pairs_detail"], c["pairs_detail"]
        if pm["pairs"] != pc["pairs"]:
            raise SystemExit(f"{name}: the MJX and C pairs differ")
        ms, cs = np.asarray(pm["physics_stop"]), np.asarray(pc["physics_stop"])
        mr, cr = np.asarray(pm["reason"]), np.asarray(pc["reason"])
        st = m["rollout"]
        ok = ~np.asarray(pm["start_blocked"], bool)  # what the loop's executor would run
        print(f"| {name} | {m['device']} | {st.get('substeps')} | {st.get('lead_in')} | "
              f"{int((~ok).sum())} | {np.mean(ms == cs):.3f} | "
              f"{np.mean(np.abs(ms - cs) <= 1):.3f} | {np.mean(mr == cr):.3f} | "
              f"{np.mean(ms[ok] == cs[ok]):.3f} | {m['throughput']['wall_s']:.0f} "
              f"({m['throughput']['compile_in_call_s']:.0f}) |")
        rows.append((name, ms, cs, np.asarray(pm["primitive"]), _models(name, c)))
    print("\nAgreement within +-1 waypoint, all / spring / grasp / poke: against MJX's physics "
          "(against the C engine's)\n")
    models = ("fields", "SDF 3 links", "kinematic")
    print("| problem | " + " | ".join(models) + " |")
    print("| --- " * (len(models) + 1) + "|")
    for name, ms, cs, prim, fast in rows:
        print(f"| {name} | " + " | ".join(
            f"{_cell(ms, fast[k], prim)} ({_cell(cs, fast[k], prim)})" for k in models) + " |")


if __name__ == "__main__":
    main()
