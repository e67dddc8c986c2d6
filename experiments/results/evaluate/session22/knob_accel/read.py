"""The knob_hidden scene at the accelerator sizes (H 1024, 500 points, A 4096, 300 prior steps),
seeds 0-19, one device call (session 22, 5 GPU workers; adapted from session21/accel_20.py):
the numbers per seed and over the 20 seeds, read from the trial log as it was written.

    python experiments/results/evaluate/session22/knob_accel/read.py
"""

import json
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
LOG = HERE / "accel" / "knob_hidden" / "trials.jsonl"


def main() -> None:
    rows = [json.loads(line) for line in LOG.read_text().splitlines() if line]
    rows.sort(key=lambda r: int(r["params"]["seed"]))
    seeds = [int(r["params"]["seed"]) for r in rows]
    sizes = {json.dumps(r["setting"], sort_keys=True) for r in rows}
    n = len(rows)
    print(f"{n} trials, seeds {seeds}")
    print(f"settings: {sizes}")
    print("seed | tight | tight_prior | success | n_act | pos_err_mm | rot_err_deg | tilt_final_deg"
          " | upside_down | entropy_final | push_max_mm | wall_s")
    for r in rows:
        tilt = r.get("tilt_error_deg")
        tf = tilt[-1] if tilt else float("nan")
        print(f"{r['params']['seed']:4d} | {r['success_tight']:.0f} | "
              f"{r['success_tight_prior']:.0f} | "
              f"{r['success']:.0f} | {r['n_actions']} | {1e3 * r['position_error_final']:.2f} | "
              f"{r['rotation_error_deg_final']:.1f} | {tf:.1f} | {'yes' if tf > 90 else 'no'} | "
              f"{r['entropy_final']:.2f} | {1e3 * r['displacement_max']:.2f} | {r['wall_s']:.0f}")
    tight = [r["success_tight"] for r in rows]
    print(f"within 5 mm / 5 deg: prior {sum(r['success_tight_prior'] for r in rows):.0f}/{n}, "
          f"end {sum(tight):.0f}/{n}")
    print(f"within 1 cm / 15 deg: prior {sum(r['success_prior'] for r in rows):.0f}/{n}, "
          f"end {sum(r['success'] for r in rows):.0f}/{n}")
    ups = sum(1 for r in rows if r.get("tilt_error_deg") and r["tilt_error_deg"][-1] > 90)
    print(f"last estimate upside down (tilt error > 90 deg): {ups}/{n}")
    rot = np.array([r["rotation_error_deg_final"] for r in rows])
    print(f"final rotation error > 90 deg: {int((rot > 90).sum())}/{n}")
    est = sorted({k for r in rows for k in r.get("success_tight_by_estimator", {})})
    print("success_tight by estimator: " + ", ".join(
        f"{k} {sum(r['success_tight_by_estimator'].get(k, 0) for r in rows):.0f}/{n}" for k in est))
    print(f"confident: {sum(r['confident'] for r in rows):.0f}; confident and wrong: "
          f"{sum(r['confident_wrong'] for r in rows):.0f}")
    print(f"realised / expected gain, mean over seeds: "
          f"{np.mean([r['gain_ratio'] for r in rows]):.2f}")
    outside = sum(int(np.sum(r["stop_outside"])) for r in rows)
    checked = sum(int(np.sum(r["stop_outside_checked"])) for r in rows)
    acts = sum(r["n_actions"] for r in rows)
    print(f"stops outside every window: fast model {outside}/{acts}, check {checked}/{acts}")
    disp = np.concatenate([r["displacement"] for r in rows])
    print(f"push per action: mean {1e3 * disp.mean():.2f} mm, largest {1e3 * disp.max():.2f} mm")
    pos = np.array([r["position_error_final"] for r in rows]) * 1e3
    print(f"final error: position mean {pos.mean():.2f} mm (max {pos.max():.2f}), rotation mean "
          f"{rot.mean():.2f} deg (max {rot.max():.2f})")
    ent = np.array([r["entropy_final"] for r in rows])
    print(f"entropy: initial mean {np.mean([r['entropy_initial'] for r in rows]):.2f}, "
          f"final mean {ent.mean():.2f} (min {ent.min():.2f})")
    later = [r["wall_s"] for r in rows if not r.get("first_in_process")]
    first = [r["wall_s"] for r in rows if r.get("first_in_process")]
    print(f"wall per episode: first in its process {min(first):.0f}-{max(first):.0f} s, "
          f"later {min(later):.0f}-{max(later):.0f} s (mean {np.mean(later):.0f} s)")
    print("terminations:", sorted({r["termination"] for r in rows}))
    print("commits:", sorted({r["commit"] for r in rows}))


if __name__ == "__main__":
    main()
