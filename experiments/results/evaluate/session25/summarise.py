"""Session 25's runs beside the runs they are compared with: the view's free space at its
pixels (``--view-free-space``, ``EpisodeConfig.view_free_space``) and the planner that also
counts each touch's information about the belief's mode (``--mode-planning``,
``EpisodeConfig.mode_planning``) against the loop's session-24 defaults on the same seeds, and
the seeds of those defaults that session 24 left (the default scene's accelerator seeds 8-19,
the own objects' seeds 5-9).

    python experiments/results/evaluate/session25/summarise.py > summary.log
"""

import importlib.util
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("summarise23",
                                               HERE.parent / "session23" / "summarise.py")
s23 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(s23)

V3_KNOB_CPU = ("session23/device2/r/knob_cpu/knob_hidden/trials.jsonl,"
               "session23/vm/knob_12_19/knob_hidden/trials.jsonl")
V3_KNOB_ACCEL = ("session23/device2/r/accel/knob_hidden/trials.jsonl,"
                 "session24/device1/r/accel/knob_hidden/trials.jsonl")
MODE2_KNOB_CPU = "session25/vm/knob_mode2/knob_hidden/trials.jsonl"
MODE1_90_KNOB_CPU = "session25/vm/knob_mode1_90/knob_hidden/trials.jsonl"
MODE2_KNOB_ACCEL = "session25/device1/accel/knob_hidden/trials.jsonl"
VFS_KNOB_CPU = "session25/vm/knob_vfs/knob_hidden/trials.jsonl"
VFS_DEFAULT_CPU = "session25/vm/default_vfs/default/trials.jsonl"
V3_DEFAULT_CPU = ("session23/device2/r/default_cpu/default/trials.jsonl,"
                  "session23/device3/r/default_cpu/default/trials.jsonl,"
                  "session23/vm/v3_default_15_19/default/trials.jsonl")
V3_HIDDEN = (",".join(f"session23/device3/r/objects_cpu/{o}_hidden/trials.jsonl"
                      for o in ("bottle", "box", "bowl", "drill")) + ","
             "session23/vm/hidden_1_2/*/trials.jsonl,session23/vm/hidden_3_9/*/trials.jsonl")
VFS_HIDDEN = "session25/vm/hidden_vfs/*/trials.jsonl"
VFS_HIDDEN_10_19 = "session25/vm/hidden_vfs_10_19/*/trials.jsonl"
VFS_RANDOM = "session25/vm/random_vfs/default/trials.jsonl"
RUNS = (
    ("knob, accelerator sizes", "the defaults (v3; sessions 23-24, H100)", V3_KNOB_ACCEL),
    ("knob, accelerator sizes", "+ mode planning, weight 2, 30 deg, 8 modes (call 1-2, H200)",
     MODE2_KNOB_ACCEL),
    ("knob, CPU sizes", "the defaults (v3; session 23: device CPUs 0-11, VM 12-19)",
     V3_KNOB_CPU),
    ("knob, CPU sizes", "+ mode planning, weight 2, 30 deg, 8 modes (VM)", MODE2_KNOB_CPU),
    ("knob, CPU sizes", "+ mode planning, weight 1, 90 deg, 4 modes (VM, stopped at 6)",
     MODE1_90_KNOB_CPU),
    ("knob, CPU sizes", "+ the view's free space at its pixels (VM)", VFS_KNOB_CPU),
    ("default scene, CPU sizes", "the defaults (v3; session 23: device CPUs, VM)",
     V3_DEFAULT_CPU),
    ("default scene, CPU sizes", "+ the view's free space at its pixels (VM)", VFS_DEFAULT_CPU),
    ("bottle, box, bowl, drill hidden", "the defaults (v3; session 23, VM)", V3_HIDDEN),
    ("bottle, box, bowl, drill hidden", "+ the view's free space at its pixels (VM)",
     VFS_HIDDEN),
    ("bottle, box, bowl, drill hidden", "the view's free space, the default (VM)",
     VFS_HIDDEN_10_19),
    ("default scene, CPU sizes", "random actions, the view's free space the default (VM)",
     VFS_RANDOM),
    ("tall bottle, thin plate, D puck, notched box, L bracket", "the defaults (v3; session 23)",
     "session23/vm/own_1_4/*/trials.jsonl"),
    ("tall bottle, thin plate, D puck, notched box, L bracket",
     "the view's free space, the default (VM)", "session25/vm/own_vfs/*/trials.jsonl"),
    ("default scene, CPU sizes", "+ mode planning, weight 2 (calls 1-2, device CPUs)",
     "session25/device1/default_mode2*/default/trials.jsonl"),
    ("default scene, accelerator sizes", "the defaults (v3; session 24 calls 3-4, H100)",
     "session24/device3/r/accel/default/trials.jsonl"),
    ("default scene, accelerator sizes", "the defaults (v3; calls 3-4, H100)",
     "session25/device2/accel/default/trials.jsonl"),
    ("tall bottle, thin plate, D puck", "no signature (session 21 call 1; session 22 call 3)",
     "session21/call1/objects/tall_bottle/trials.jsonl,"
     "session21/call1/objects/thin_plate/trials.jsonl,"
     "session22/own3/d_puck_hidden/trials.jsonl"),
    ("tall bottle, thin plate, D puck", "the defaults (v3; call 3, device CPUs)",
     "session25/device2/own/*/trials.jsonl"),
)


def same_seeds(name: str, a: str, b: str) -> None:
    """Seeds won and lost by run ``b`` against run ``a`` (within 5 mm / 5 deg)."""
    ra = {(r["_setting"], r["params"]["seed"]): r["success_tight"] for r in s23.load(a)}
    rb = {(r["_setting"], r["params"]["seed"]): r["success_tight"] for r in s23.load(b)}
    common = sorted(set(ra) & set(rb))
    won = [k[1] for k in common if rb[k] and not ra[k]]
    lost = [k[1] for k in common if ra[k] and not rb[k]]
    print(f"- {name}: {int(sum(rb[k] for k in common))} against "
          f"{int(sum(ra[k] for k in common))} of {len(common)} common seeds; won {won}, "
          f"lost {lost}")


def mode_gains(name: str, pattern: str) -> None:
    """The chosen actions' expected and realised information about the mode (nats)."""
    rows = s23.load(pattern)
    exp = np.asarray([x for r in rows for x in r.get("mode_gain_expected", []) if x is not None])
    real = np.asarray([x for r in rows for x in r.get("mode_gain_realised", []) if x is not None])
    gain = np.asarray([x for r in rows for x in r["expected_gain"]])
    if exp.size == 0:
        return
    heaviest = [r["mode_mass"][0][0] for r in rows if r.get("mode_mass") and r["mode_mass"][0]]
    print(f"- {name}: mode gain expected {exp.mean():.3f}, realised {real.mean():.3f} nats per "
          f"action (the whole gain expected {gain.mean():.3f}); the heaviest mode holds "
          f"{np.mean(heaviest):.2f} of the weight before the first action")


def entropy_drops() -> None:
    """Information-gain planning against random actions with the same budget (default scene):
    the mean entropy drop from the prior to the end."""
    for name, pat in (("information gain", VFS_DEFAULT_CPU), ("random", VFS_RANDOM)):
        rows = s23.load(pat)
        if rows:
            drop = np.mean([r["entropy_initial"] - r["entropy_final"] for r in rows])
            print(f"- {name} (the view's free space on): entropy drop {drop:.2f} nats over "
                  f"{len(rows)} seeds")


if __name__ == "__main__":
    s23.table(RUNS)
    print()
    print("Entropy drop, default scene, CPU sizes:")
    entropy_drops()
    print()
    print("Against the defaults on the same seeds:")
    same_seeds("knob, accelerator sizes, mode planning 2", V3_KNOB_ACCEL, MODE2_KNOB_ACCEL)
    same_seeds("knob, CPU sizes, mode planning 2", V3_KNOB_CPU, MODE2_KNOB_CPU)
    same_seeds("knob, CPU sizes, mode planning 1,90,4", V3_KNOB_CPU, MODE1_90_KNOB_CPU)
    same_seeds("knob, CPU sizes, the view's free space", V3_KNOB_CPU, VFS_KNOB_CPU)
    same_seeds("default scene, CPU sizes, the view's free space", V3_DEFAULT_CPU,
               VFS_DEFAULT_CPU)
    same_seeds("hidden objects, CPU sizes, the view's free space", V3_HIDDEN, VFS_HIDDEN)
    print()
    print("The mode gains of the chosen actions:")
    mode_gains("knob, accelerator sizes, mode planning 2", MODE2_KNOB_ACCEL)
    mode_gains("knob, CPU sizes, mode planning 2", MODE2_KNOB_CPU)
    mode_gains("knob, CPU sizes, mode planning 1,90,4", MODE1_90_KNOB_CPU)
    mode_gains("default scene, CPU sizes, mode planning 2",
               "session25/device1/default_mode2*/default/trials.jsonl")
