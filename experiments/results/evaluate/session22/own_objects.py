"""Session 22's three new objects (experiments/eval_objects.py), CPU sizes, the loop's defaults:

- the D-shaped puck, seeds 0-10 and 12 (``own3/d_puck_hidden``; the device's 16 CPUs, call 3);
- the notched box and the L bracket, seeds 0-9 (``vm_own``; the 2-core VM), rerun there because
  call 3 simulated them as their convex hulls (``own3/WARNING_convex_hull_physics.txt``: the
  device's coacd stand-in had no decomposition for them), which the belief does not model;
  call 3's trials of them are kept beside the warning and counted here apart.

    python experiments/results/evaluate/session22/own_objects.py > own_objects.log
"""

import json
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
RUNS = (("D-shaped puck, flat hidden", HERE / "own3/d_puck_hidden/trials.jsonl"),
        ("notched box, notch hidden", HERE / "vm_own/notched_box_hidden/trials.jsonl"),
        ("L bracket", HERE / "vm_own/l_bracket/trials.jsonl"),
        ("(invalid: hull physics) notched box", HERE / "own3/notched_box_hidden/trials.jsonl"),
        ("(invalid: hull physics) L bracket", HERE / "own3/l_bracket/trials.jsonl"))


def main() -> None:
    print("| object | seeds | within 5 mm / 5 deg, prior -> end | within 1 cm / 15 deg | "
          "confident (and wrong) | stopped by the spread | final error mean (largest) | "
          "push per action mean, largest |")
    print("|---|---|---|---|---|---|---|---|")
    for name, path in RUNS:
        rows = sorted((json.loads(line) for line in path.read_text().splitlines()
                       if line.strip()), key=lambda r: r["params"]["seed"])
        seeds = [r["params"]["seed"] for r in rows]
        n = len(rows)

        def count(key, rows=rows):
            return int(sum(r[key] for r in rows))

        pos = np.array([r["position_error_final"] for r in rows]) * 1e3
        rot = np.array([r["rotation_error_deg_final"] for r in rows])
        d = np.concatenate([r["displacement"] for r in rows]) * 1e3
        spread = sum("pose spread" in r["termination"] for r in rows)
        print(f"| {name} | {min(seeds)}-{max(seeds)} ({n}) | {count('success_tight_prior')} -> "
              f"**{count('success_tight')}** /{n} | {count('success')}/{n} | "
              f"{count('confident')} ({count('confident_wrong')}) | {spread} | "
              f"{pos.mean():.1f} ({pos.max():.1f}) mm, {rot.mean():.1f} ({rot.max():.1f}) deg | "
              f"{d.mean():.2f} mm, {d.max():.1f} mm |")


if __name__ == "__main__":
    main()
