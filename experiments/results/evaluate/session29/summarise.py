"""Session 29's runs beside the runs they are compared with: the planner that re-scores the
fields' best 32 candidates with the cell-free stop (``--sdf-planning 32``,
``EpisodeConfig.sdf_planning``; ``SdfPlanning.arm_links`` 3) against the defaults on the same
seeds, and the knob cylinder at the defaults on the device's CPUs (jax 0.11).

The knob's ``--sdf-planning 32`` trials (``vm/knob_sdf32``) were deleted by a clean-up of this
session before they were committed; what remains of them is eval_pool's printout
(``vm/knob_sdf32/eval_pool.log``: the summary and the per-seed table), which this script
does not read.

    python experiments/results/evaluate/session29/summarise.py > summary.log
"""

import importlib.util
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("summarise26",
                                               HERE.parent / "session26" / "summarise.py")
s26 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(s26)
s25, s23 = s26.s25, s26.s23

KNOB_25 = s25.VFS_KNOB_CPU  # the defaults for the knob (session 27: the edge rule changes none)
KNOB_DEVICE = "session29/device1/knob/knob_hidden/trials.jsonl"
DEFAULT_26 = s26.EDGE_DEFAULT_CPU
DEFAULT_SDF = "session29/vm/default_sdf32/default/trials.jsonl"
RUNS = (
    ("knob cylinder, knob hidden", "the defaults (session 25, VM)", KNOB_25),
    ("knob cylinder, knob hidden", "the defaults (session 29, the device's CPUs, jax 0.11)",
     KNOB_DEVICE),
    ("default scene, CPU sizes", "the defaults (sessions 26-27, VM)", DEFAULT_26),
    ("default scene, CPU sizes", "+ --sdf-planning 32 (VM)", DEFAULT_SDF),
    ("tall bottle, thin plate, D puck, notched box, L bracket, seeds 10-13",
     "the defaults (VM)", "session29/vm/own_10_13/*/trials.jsonl"),
)

if __name__ == "__main__":
    s23.table(RUNS)
    print()
    print("On the same seeds:")
    s25.same_seeds("knob, the device's CPUs against the VM (session 25)", KNOB_25, KNOB_DEVICE)
    s25.same_seeds("default scene, --sdf-planning 32 against the defaults", DEFAULT_26,
                   DEFAULT_SDF)
