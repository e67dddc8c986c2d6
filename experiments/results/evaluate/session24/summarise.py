"""Session 24's runs beside the runs they are compared with: the signature check (v3, the
default since session 23) on the seeds session 23 left, and the planner's physics re-ranking
that counts where the hand will be pushed (``--physics-planning 8,16``,
``PhysicsPlanning.signature``) against the loop's defaults on the same seeds.

    python experiments/results/evaluate/session24/summarise.py > summary.log
"""

import importlib.util
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("summarise23",
                                               HERE.parent / "session23" / "summarise.py")
s23 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(s23)

V3_KNOB_CPU = ("session23/device2/r/knob_cpu/knob_hidden/trials.jsonl,"
               "session23/vm/knob_12_19/knob_hidden/trials.jsonl")
RUNS = (
    ("knob, accelerator sizes", "no signature (session 22, H200)",
     "session22/knob_accel/accel/knob_hidden/trials.jsonl"),
    ("knob, accelerator sizes", "v3 (session 23 call 2: 0-14; session 24 call 1: 15-19; H100)",
     "session23/device2/r/accel/knob_hidden/trials.jsonl,"
     "session24/device1/r/accel/knob_hidden/trials.jsonl"),
    ("knob, accelerator sizes", "v3 + physics planning with the signature (call 2, H200)",
     "session24/device2/r/accel/knob_hidden/trials.jsonl"),
    ("knob, CPU sizes", "v3, the defaults (session 23: device CPUs 0-11, VM 12-19)",
     V3_KNOB_CPU),
    ("knob, CPU sizes", "v3 + physics planning with the signature (8,16; VM)",
     "session24/vm/knob_ppsig/knob_hidden/trials.jsonl,"
     "session24/vm/knob_ppsig_rest/knob_hidden/trials.jsonl"),
    ("knob, CPU sizes", "v3 + physics planning, the stop alone (8,16 before ac05a37; VM)",
     "session24/vm/knob_ppstop_s0/knob_hidden/trials.jsonl"),
    ("knob, CPU sizes", "v3 + the turn search over 3 modes (--turn-modes 3; VM)",
     "session24/vm/knob_modes3/knob_hidden/trials.jsonl"),
    ("default scene, CPU sizes", "v3, the defaults (session 23: device CPUs, VM)",
     "session23/device2/r/default_cpu/default/trials.jsonl,"
     "session23/device3/r/default_cpu/default/trials.jsonl,"
     "session23/vm/v3_default_15_19/default/trials.jsonl"),
    ("default scene, CPU sizes", "v3 + the turn search over 3 modes (--turn-modes 3; VM)",
     "session24/vm/default_modes3/default/trials.jsonl"),
    ("default scene, accelerator sizes", "no signature (sessions 20-21, H200)",
     "session20/call*/accel/default/trials.jsonl,session21/call1/accel/default/trials.jsonl"),
    ("default scene, accelerator sizes", "v3 (calls 3-4, H100)",
     "session24/device3/r/accel/default/trials.jsonl"),
    ("default scene, CPU sizes", "no signature (session 20, VM)",
     "session20/vm_default/default_20_39/trials.jsonl"),
    ("default scene, CPU sizes", "v3 (session 24 call 1, device CPUs)",
     "session24/device1/r/default_cpu/default/trials.jsonl"),
    ("default scene, CPU sizes", "v3 (VM)", "session24/vm/default_30_39/default/trials.jsonl"),
    ("bottle, box, bowl, drill hidden", "no signature (session 20, VM)",
     "session20/vm_hidden_10_19/*/trials.jsonl"),
    ("bottle, box, bowl, drill hidden", "v3 (VM)", "session24/vm/hidden_10_19/*/trials.jsonl"),
)


def margins(pattern: str) -> None:
    """Per seed of a ``--turn-modes`` run: how far the estimate's mode's best turn scored
    above the best other mode's (nats; ``TurnSearchResult.mode_scores``), beside whether the
    seed ended within 5 mm / 5 deg."""
    rows = s23.load(pattern)
    print("| seed | solved | final rotation error (deg) | mode reported | margin of the estimate's "
          "mode over the best other (nats) |")
    print("|---|---|---|---|---|")
    for r in rows:
        sc = r["turn_search"]["mode_scores"]
        margin = sc[0] - max(sc[1:]) if len(sc) > 1 else float("inf")
        print(f"| {r['params']['seed']} | {int(r['success_tight'])} | "
              f"{r['rotation_error_deg_final']:.1f} | {r['turn_search']['mode']} | "
              f"{margin:+.1f} |")
    solved = [r for r in rows if r["success_tight"]]
    failed = [r for r in rows if not r["success_tight"]]
    for name, group in (("solved", solved), ("failed", failed)):
        m = [r["turn_search"]["mode_scores"][0] - max(r["turn_search"]["mode_scores"][1:])
             for r in group if len(r["turn_search"]["mode_scores"]) > 1]
        print(f"\n{name}: {len(group)} seeds, margin under 2 nats in "
              f"{sum(x < 2.0 for x in m)} of {len(m)} with another mode")


if __name__ == "__main__":
    s23.table(RUNS)
    print()
    print("The turn search over three modes (knob, CPU sizes):")
    print()
    margins("session24/vm/knob_modes3/knob_hidden/trials.jsonl")
    print()
    print("The turn search over three modes (default scene, CPU sizes):")
    print()
    margins("session24/vm/default_modes3/default/trials.jsonl")
