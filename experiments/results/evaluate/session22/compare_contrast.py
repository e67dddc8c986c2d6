"""Session 22, device call 2: the mode-contrast proposal (``--contrast-fraction 0.5``) against the
default sampler on the same seeds, and where the default loop's weight lies at the end.

    python experiments/results/evaluate/session22/compare_contrast.py > compare_contrast.log

- knob cylinder (knob hidden) and the default scene at the CPU sizes, contrast 0.5
  (``call2/knob_contrast``, ``call2/default_contrast``; the device's CPUs) against session 20's
  trials of the same seeds with the default sampler (``session20/vm_knob/knob_0_19``,
  ``session20/vm_default/default_0_19``; the 2-core VM; the loop's library code then differed
  from this call's only in the knob's symmetries, fixed at c8a36da before the knob run, and the
  executor's refactor, which reproduced session 20's default trials exactly).
- the default scene at the accelerator sizes (``call2/accel/default``, H100), default loop: the
  belief's weight by rotation error from the truth at the prior and at the end.
"""

import json
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
EVAL = HERE.parent


def load(path: pathlib.Path) -> dict[int, dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {int(r["params"]["seed"]): r for r in rows}


def table(name: str, base: dict, new: dict) -> None:
    seeds = sorted(set(base) & set(new))
    n = len(seeds)

    def count(rows, key):
        return int(sum(rows[s][key] for s in seeds))

    def mean(rows, key):
        vals = [rows[s][key] for s in seeds if rows[s][key] is not None]
        return float(np.mean(vals)) if vals else float("nan")

    def flips(rows):
        return sum(rows[s]["rotation_error_deg"][-1] > 150 for s in seeds)

    def push(rows):
        d = np.concatenate([rows[s]["displacement"] for s in seeds])
        return f"{1e3 * d.mean():.2f} / {1e3 * d.max():.2f}"

    def outside(rows):
        o = [x for s in seeds for x in rows[s]["stop_outside"]]
        return f"{sum(o)}/{len(o)}"

    print(f"\n{name}, seeds {seeds[0]}-{seeds[-1]} ({n})\n")
    print("| | default sampler | contrast 0.5 |\n|---|---|---|")
    for label, f in (
            ("within 5 mm / 5 deg, prior -> end",
             lambda r: f"{count(r, 'success_tight_prior')} -> {count(r, 'success_tight')}"),
            ("within 1 cm / 15 deg, end", lambda r: f"{count(r, 'success')}"),
            ("last estimate upside down (> 150 deg)", flips),
            ("confident (and wrong)",
             lambda r: f"{count(r, 'confident')} ({count(r, 'confident_wrong')})"),
            ("entropy drop (nats, mean)", lambda r: f"{mean(r, 'entropy_drop'):.2f}"),
            ("realised / expected gain (mean of seeds)", lambda r: f"{mean(r, 'gain_ratio'):.2f}"),
            ("weight near the truth, end (mean)", lambda r: f"{mean(r, 'true_mass_final'):.2f}"),
            ("stops outside every window", outside),
            ("push per action mean / largest (mm)", push)):
        print(f"| {label} | {f(base)} | {f(new)} |")
    changed = [s for s in seeds if base[s]["success_tight"] != new[s]["success_tight"]]
    print("\nseeds whose 5 mm / 5 deg outcome differs: "
          + (", ".join(f"{s} ({int(base[s]['success_tight'])} -> {int(new[s]['success_tight'])})"
                       for s in changed) or "none"))


def profile(rows: dict) -> None:
    seeds = sorted(rows)
    bins = rows[seeds[0]]["weight_by_error_final"]["rotation_bins_deg"]
    edges = [0, *bins, 180]
    labels = [f"{a:g}-{b:g}" for a, b in zip(edges[:-1], edges[1:], strict=True)]
    print(f"\ndefault scene, accelerator sizes (H100), seeds {seeds[0]}-{seeds[-1]}: the belief's "
          "weight by rotation error from the truth (deg), prior -> end\n")
    print("| seed | " + " | ".join(labels) + " | > 1 cm off | solved |")
    print("|---" * (len(labels) + 3) + "|")
    tot0, tot1 = np.zeros(len(labels)), np.zeros(len(labels))
    for s in seeds:
        r = rows[s]
        a, b = (np.array(r[k]["by_rotation"]) for k in ("weight_by_error_initial",
                                                         "weight_by_error_final"))
        tot0 += a
        tot1 += b
        cells = " | ".join(f"{x:.2f} -> {y:.2f}" for x, y in zip(a, b, strict=True))
        print(f"| {s} | {cells} | {r['weight_by_error_initial']['position_over_1cm']:.2f} -> "
              f"{r['weight_by_error_final']['position_over_1cm']:.2f} | "
              f"{int(r['success_tight'])} |")
    cells = " | ".join(f"{x / len(seeds):.2f} -> {y / len(seeds):.2f}"
                       for x, y in zip(tot0, tot1, strict=True))
    print(f"| mean | {cells} | | {sum(rows[s]['success_tight'] for s in seeds):.0f}/"
          f"{len(seeds)} |")
    spread = [rows[s]["rotation_spread_deg"][-1] for s in seeds]
    print(f"\nrotation spread at the end {min(spread):.0f}-{max(spread):.0f} deg; terminations: "
          + ", ".join(sorted({rows[s]['termination'] for s in seeds})))


def main() -> None:
    table("knob cylinder, knob hidden, CPU sizes",
          load(EVAL / "session20/vm_knob/knob_0_19/trials.jsonl"),
          load(HERE / "call2/knob_contrast/knob_hidden/trials.jsonl"))
    table("default scene, CPU sizes",
          load(EVAL / "session20/vm_default/default_0_19/trials.jsonl"),
          load(HERE / "call2/default_contrast/default/trials.jsonl"))
    profile(load(HERE / "call2/accel/default/trials.jsonl"))


if __name__ == "__main__":
    main()
