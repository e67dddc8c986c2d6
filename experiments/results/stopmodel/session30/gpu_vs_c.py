"""Session 30's GPU runs against the C engine on the same pairs, from what came back.

The device call (``device_call.sh``, one H200) ran the held-out problems in MJX under the
loop's executor, but only eight files per call come back: the per-pair JSONs (and the tall
bottle's log) did not, so ``compare.py``'s pair-by-pair table cannot be made. This reads the
logs that did come back (``gpu/validate_NAME.log``: the agreement table, within +-2 waypoints,
and the diagnostics) and prints them beside the same figures of the C engine's run of the same
pairs (``../session28/validate_c_gentle_NAME_seedS.json``). Nothing is typed in.

    python experiments/results/stopmodel/session30/gpu_vs_c.py > gpu_vs_c.log
"""

from __future__ import annotations

import ast
import json
import pathlib
import re

HERE = pathlib.Path(__file__).resolve().parent
S28 = HERE.parent / "session28"
PRIMS = ("all", "spring", "grasp", "poke")
SEEDS = {"bottle": 13, "knob": 12, "l_bracket": 22, "tall_bottle": 21}


def _from_log(text: str) -> dict:
    rows = {}
    for p in PRIMS:
        m = re.search(rf"^{p}\s+(\d+)\s+([\d.]+)\s+(\d+)\s+(\d+)\s+(\d+)\s+(\d+)", text, re.M)
        rows[p] = dict(pairs=int(m[1]), agreement=float(m[2]), both_stop=int(m[3]),
                       physics_only=int(m[4]), fast_only=int(m[5]), neither=int(m[6]))
    diag = ast.literal_eval(re.search(r"^diagnostics: (\{.*\})$", text, re.M)[1])
    counts = re.search(r"pairs per substep count (\{.*?\}), per lead-in \(segments\) (\{.*?\})",
                       text)
    run = re.search(r"rollouts ([\d.]+) s .*compile inside it ([\d.]+) s", text)
    return dict(agreement=rows, diagnostics=diag, substeps=counts[1], lead_in=counts[2],
                rollout_s=float(run[1]), compile_s=float(run[2]))


def main() -> None:
    print("Same 4,096 pairs per problem: MJX on the GPU (this session) / the C engine "
          "(session 28), the loop's executor; the planner's fields within +-2 waypoints\n")
    print("| problem | pairs per substep count (MJX) | per lead-in | blocked starts | "
          "fields agree all / spring / grasp / poke | physics stops | fast stops | "
          "push at stop mean / max (mm) | MJX rollout s (compile s) |")
    print("| --- " * 9 + "|")
    for name, seed in SEEDS.items():
        log = HERE / "gpu" / f"validate_{name}.log"
        if not log.exists():
            print(f"| {name} | (log not returned) |" + " |" * 7)
            continue
        g = _from_log(log.read_text())
        c = json.loads((S28 / f"validate_c_gentle_{name}_seed{seed}.json").read_text())
        ga, ca, gd, cd = g["agreement"], c["agreement"], g["diagnostics"], c["diagnostics"]

        def fast(a):
            return a["all"]["both_stop"] + a["all"]["fast_only"]

        agree = " / ".join(f"{ga[p]['agreement']:.3f} / {ca[p]['agreement']:.3f}"
                           for p in PRIMS)
        print(f"| {name} | {g['substeps']} | {g['lead_in']} | {gd.get('start_blocked')} | "
              f"{agree} | {gd['physics_stops']} / {cd['physics_stops']} | "
              f"{fast(ga)} / {fast(ca)} | {gd['disp_at_stop_mm_mean']:.2f} / "
              f"{gd['disp_at_stop_mm_max']:.1f} against {cd['disp_at_stop_mm_mean']:.2f} / "
              f"{cd['disp_at_stop_mm_max']:.1f} | {g['rollout_s']:.0f} ({g['compile_s']:.0f}) |")


if __name__ == "__main__":
    main()
