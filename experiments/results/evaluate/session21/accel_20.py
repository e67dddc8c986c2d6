"""The default scene at the accelerator sizes with the sweep default, seeds 0-19 over three device
calls (session 20's call 1: seeds 0-7, call 2: 8, 9, 12, 13; session 21's call 1: 10, 11, 14-19):
the issue's numbers over the 20 seeds, read from the three trial logs as they were written.

    python experiments/results/evaluate/session21/accel_20.py
"""

import json
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
LOGS = [HERE.parent / "session20" / "call1" / "accel" / "default" / "trials.jsonl",
        HERE.parent / "session20" / "call2" / "accel" / "default" / "trials.jsonl",
        HERE / "call1" / "accel" / "default" / "trials.jsonl"]


def main() -> None:
    rows = [json.loads(line) for log in LOGS for line in log.read_text().splitlines() if line]
    seeds = sorted(int(r["params"]["seed"]) for r in rows)
    assert seeds == list(range(20)), seeds
    sizes = {json.dumps({k: v for k, v in r["setting"].items() if k != "prior_overlap"},
                        sort_keys=True) for r in rows}
    assert len(sizes) == 1, sizes
    n = len(rows)
    tight = [r["success_tight"] for r in rows]
    print(f"seeds 0-19 at {sizes.pop()}")
    print(f"within 5 mm / 5 deg: prior {sum(r['success_tight_prior'] for r in rows):.0f}/{n}, "
          f"end {sum(tight):.0f}/{n}")
    print(f"within 1 cm / 15 deg: prior {sum(r['success_prior'] for r in rows):.0f}/{n}, "
          f"end {sum(r['success'] for r in rows):.0f}/{n}")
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
    rot = np.array([r["rotation_error_deg_final"] for r in rows])
    print(f"final error: position mean {pos.mean():.2f} mm (max {pos.max():.2f}), rotation mean "
          f"{rot.mean():.2f} deg (max {rot.max():.2f})")
    later = [r["wall_s"] for r in rows if not r.get("first_in_process")]
    first = [r["wall_s"] for r in rows if r.get("first_in_process")]
    print(f"wall per episode: first in its process {min(first):.0f}-{max(first):.0f} s, "
          f"later {min(later):.0f}-{max(later):.0f} s (mean {np.mean(later):.0f} s)")
    print("devices / commits:", sorted({r["commit"] for r in rows}))


if __name__ == "__main__":
    main()
