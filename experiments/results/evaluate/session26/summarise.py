"""Sessions 26-27's runs beside the runs they are compared with: the turn search that
follows its best turn past the belief's spread (``TurnSearch.follow_edge``, the default from
these runs on) against session 25's defaults on the same seeds.

    python experiments/results/evaluate/session26/summarise.py > summary.log

``turn_reach_probe.log`` (``turn_reach_probe.py --report probe/*``) compares the reach rules
on the same evidence; this compares whole episodes.
"""

import importlib.util
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("summarise25",
                                               HERE.parent / "session25" / "summarise.py")
s25 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(s25)
s23 = s25.s23

VFS_DEFAULT_CPU = s25.VFS_DEFAULT_CPU
EDGE_DEFAULT_CPU = "session26/vm/edge_def*/default/trials.jsonl"
VFS_OWN = "session25/vm/own_vfs/l_bracket/trials.jsonl"
VFS_DRILL = "session25/vm/hidden_vfs/drill_hidden/trials.jsonl"
EDGE_OWN = "session26/vm/edge_own/l_bracket/trials.jsonl"
EDGE_DRILL = "session26/vm/edge_own/drill_hidden/trials.jsonl"
RUNS = (
    ("default scene, CPU sizes", "session 25's defaults (the view's free space; VM)",
     VFS_DEFAULT_CPU),
    ("default scene, CPU sizes", "+ the turn search follows its best turn (VM)",
     EDGE_DEFAULT_CPU),
    ("drill hidden", "session 25's defaults (VM)", VFS_DRILL),
    ("drill hidden", "+ the turn search follows its best turn (VM)", EDGE_DRILL),
    ("L bracket", "session 25's defaults (VM)", VFS_OWN),
    ("L bracket", "+ the turn search follows its best turn (VM)", EDGE_OWN),
    ("tall bottle, thin plate, D puck, notched box, L bracket, seeds 4-9",
     "the defaults with the edge rule (VM)", "session26/vm/own_4_9/*/trials.jsonl"),
)


if __name__ == "__main__":
    s23.table(RUNS)
    print()
    print("Against session 25's defaults on the same seeds:")
    s25.same_seeds("default scene, CPU sizes", VFS_DEFAULT_CPU, EDGE_DEFAULT_CPU)
    s25.same_seeds("drill hidden", VFS_DRILL, EDGE_DRILL)
    s25.same_seeds("L bracket", VFS_OWN, EDGE_OWN)
