"""Session 23's runs of the stop-signature check against the loop without it, per setting:
solved within 5 mm / 5 deg (prior -> end), upside down (> 170 deg), confident and wrong,
push per action, wall per episode. The baselines are the earlier sessions' runs of the same
seeds with the loop's defaults of then (no signature), whose trajectories the later commits
did not change (session 22 reran the default scene's seeds identical).

    python experiments/results/evaluate/session23/summarise.py > summary.log
"""

import json
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
EVAL = HERE.parent
RUNS = (
    ("knob, accelerator sizes", "no signature (session 22, H200)",
     "session22/knob_accel/accel/knob_hidden/trials.jsonl"),
    ("knob, accelerator sizes", "v2: 5 deg, floor 0.3 (call 1, H100)",
     "session23/device1/r/accel/knob_hidden/trials.jsonl"),
    ("knob, accelerator sizes", "v3: v2 + copies turned 2 deg (call 2, H100)",
     "session23/device2/r/accel/knob_hidden/trials.jsonl"),
    ("knob, CPU sizes", "no signature (session 20, VM)",
     "session20/vm_knob/knob_0_19/trials.jsonl"),
    ("knob, CPU sizes", "v1: 5 deg, floor 0.2, unchecked as agreeing (VM)",
     "session23/vm/sig5/knob_hidden/trials.jsonl"),
    ("knob, CPU sizes", "v2 (call 1, device CPUs)",
     "session23/device1/r/knob_cpu/knob_hidden/trials.jsonl"),
    ("knob, CPU sizes", "v3 (call 2, device CPUs: 0-11; VM: 12-19)",
     "session23/device2/r/knob_cpu/knob_hidden/trials.jsonl,"
     "session23/vm/knob_12_19/knob_hidden/trials.jsonl"),
    ("default scene, CPU sizes", "no signature (session 20, VM)",
     "session20/vm_default/default_0_19/trials.jsonl"),
    ("default scene, CPU sizes", "v2 (call 1, device CPUs)",
     "session23/device1/r/default_cpu/default/trials.jsonl"),
    ("default scene, CPU sizes", "v3 (calls 2-3, device CPUs; VM)",
     "session23/device2/r/default_cpu/default/trials.jsonl,"
     "session23/device3/r/default_cpu/default/trials.jsonl,"
     "session23/vm/v3_default_15_19/default/trials.jsonl"),
    ("other objects, seed 0", "v3 (call 3, device CPUs)",
     "session23/device3/r/objects_cpu/*/trials.jsonl"),
    ("bottle, box, bowl, drill hidden", "v3 (VM)",
     "session23/vm/hidden_1_2/*/trials.jsonl,session23/vm/hidden_3_9/*/trials.jsonl"),
    ("D puck, notched box, L bracket, thin plate, tall bottle", "v3 (VM)",
     "session23/vm/own_1_4/*/trials.jsonl"),
)


def load(patterns):
    rows = {}
    for pat in patterns.split(","):
        for f in sorted(EVAL.glob(pat)):
            for line in f.read_text().splitlines():
                if line.strip():
                    r = json.loads(line)
                    r["_setting"] = f.parent.name
                    rows[(f.parent.name, r["params"]["seed"])] = r
    if not rows:
        return []
    return [rows[k] for k in sorted(rows)]


def table(runs) -> None:
    """Print the summary table and the per-seed marks of ``runs`` ((setting, run name,
    comma-separated globs under experiments/results/evaluate), ...)."""
    print("| setting | run | seeds | within 5 mm / 5 deg, prior -> end | upside down | "
          "confident (wrong) | push per action mean / largest (mm) | wall per episode, "
          "median (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for setting, name, pat in runs:
        rows = load(pat)
        if not rows:
            continue
        seeds = sorted({r["params"]["seed"] for r in rows})
        n = len(rows)
        prior = int(sum(r["success_tight_prior"] for r in rows))
        end = int(sum(r["success_tight"] for r in rows))
        flip = int(sum(r["rotation_error_deg_final"] > 170 for r in rows))
        conf = int(sum(bool(r["confident"]) for r in rows))
        wrong = int(sum(bool(r["confident_wrong"]) for r in rows))
        disp = np.concatenate([np.asarray(r["displacement"], float) for r in rows]) * 1e3
        wall = float(np.median([r["wall_s"] for r in rows]))
        span = f"{seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) \
            else ",".join(map(str, seeds))
        print(f"| {setting} | {name} | {span} | {prior} -> **{end}** /{n} | {flip} | "
              f"{conf} ({wrong}) | {disp.mean():.2f} / {disp.max():.2f} | {wall:.0f} |")
    print()
    print("Per seed, within 5 mm / 5 deg at the end (1) or not (0):")
    for setting, name, pat in runs:
        rows = load(pat)
        several = len({r["_setting"] for r in rows}) > 1
        marks = " ".join(f"{r['_setting'] + ' ' if several else ''}{r['params']['seed']}:"
                         f"{int(r['success_tight'])}" for r in rows)
        print(f"- {setting}, {name}: {marks}")


def main() -> None:
    table(RUNS)
    objs = load("session23/device3/r/objects_cpu/*/trials.jsonl")
    print()
    print("Other objects (v3, seed 0), final error: " + ", ".join(
        f"{r['_setting']} {1e3 * r['position_error_final']:.1f} mm / "
        f"{r['rotation_error_deg_final']:.1f} deg ({r['termination']})" for r in objs))


if __name__ == "__main__":
    main()
