"""The knob cylinder (knob hidden) with 10 actions against session 20's 5 on the same seeds
0-9 and code: per seed, solved (5 mm / 5 deg) after 5 and after 10 actions, the estimate's
rotation error after each action (deg; > 150 deg is the cylinder upside down), and the
belief weight within 1 cm / 15 deg of the truth. The last entry of each run's per-step errors is
its final (turn-searched, settled) estimate.

    python experiments/results/evaluate/session21/knob_10_actions/compare.py
"""

import json
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
OLD = HERE.parents[1] / "session20" / "vm_knob" / "knob_0_19" / "trials.jsonl"
NEW = HERE / "knob_hidden" / "trials.jsonl"


def _load(path: pathlib.Path) -> dict[int, dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line]
    return {int(r["params"]["seed"]): r for r in rows}


def main() -> None:
    old, new = _load(OLD), _load(NEW)
    seeds = sorted(new)
    same = 0
    for s in seeds:
        o, n = old[s], new[s]
        k = len(o["rotation_error_deg"])
        # The same loop for 5 actions: the same entropies and estimates, but the last entry of a
        # run is its turn-searched estimate, so session 20's step 5 is compared by entropy only.
        agree = (np.allclose(o["entropy"], n["entropy"][:k], atol=1e-4) and np.allclose(
            o["rotation_error_deg"][:-1], n["rotation_error_deg"][:k - 1], atol=1e-3))
        same += int(agree)
        rot = " ".join(f"{x:.0f}" for x in n["rotation_error_deg"])
        print(f"seed {s}: 5 actions solved {bool(o['success_tight'])}, 10 actions solved "
              f"{bool(n['success_tight'])} ({n['rotation_error_deg_final']:.1f} deg, "
              f"{1e3 * n['position_error_final']:.1f} mm); rotation error per step {rot}; "
              f"weight near truth {n['true_mass'][k - 1]:.2f} -> {n['true_mass_final']:.2f}; "
              f"first {k} steps as session 20's: {agree}")
    n = len(seeds)
    flip5 = sum(old[s]["rotation_error_deg"][-1] > 150 for s in seeds)
    flip10 = sum(new[s]["rotation_error_deg"][-1] > 150 for s in seeds)
    print(f"within 5 mm / 5 deg: 5 actions {sum(old[s]['success_tight'] for s in seeds)}/{n}, "
          f"10 actions {sum(new[s]['success_tight'] for s in seeds)}/{n}; last estimate upside "
          f"down {flip5}/{n} -> {flip10}/{n}; confident {sum(new[s]['confident'] for s in seeds)}"
          f" (wrong {sum(new[s]['confident_wrong'] for s in seeds)}); first steps identical to "
          f"session 20's in {same}/{n}")
    d = np.concatenate([new[s]["displacement"] for s in seeds])
    print(f"push per action mean {1e3 * d.mean():.2f} mm, largest {1e3 * d.max():.2f} mm; "
          f"rotation spread at the end {min(new[s]['rotation_spread_deg'][-1] for s in seeds):.0f}"
          f"-{max(new[s]['rotation_spread_deg'][-1] for s in seeds):.0f} deg")


if __name__ == "__main__":
    main()
