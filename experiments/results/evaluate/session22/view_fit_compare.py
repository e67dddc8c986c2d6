"""The L bracket with the view-fit guard (``view_fit/``, this session's default loop, 2-core VM)
against the same loop before it: call 3's hull-physics trials (``own3/l_bracket``, the device's
CPUs) and the VM's mesh-physics trials (``vm_own/l_bracket``), seeds 0-9 each.

    python experiments/results/evaluate/session22/view_fit_compare.py > view_fit_compare.log
"""

import json
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
RUNS = (("hull physics, no guard (call 3)", HERE / "own3/l_bracket/trials.jsonl"),
        ("hull physics, guard", HERE / "view_fit/l_bracket_hull/trials.jsonl"),
        ("mesh physics, no guard (VM)", HERE / "vm_own/l_bracket/trials.jsonl"),
        ("mesh physics, guard", HERE / "view_fit/l_bracket_true/trials.jsonl"))


def main() -> None:
    print("| L bracket, seeds 0-9 | within 5 mm / 5 deg | confident (and wrong) | stopped by a "
          "rule | view explained at the end | far share at the end (min-max) |")
    print("|---|---|---|---|---|---|")
    for name, path in RUNS:
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        n = len(rows)
        fits = [r.get("view_fit") for r in rows]
        known = [f for f in fits if f is not None]
        share = (f"{100 * min(f['far_fraction'] for f in known):.1f}-"
                 f"{100 * max(f['far_fraction'] for f in known):.1f} %" if known else "-")
        stopped = sum(not r["termination"].startswith("max_actions") for r in rows)
        print(f"| {name} | {sum(r['success_tight'] for r in rows):.0f}/{n} | "
              f"{sum(r['confident'] for r in rows):.0f} "
              f"({sum(r['confident_wrong'] for r in rows):.0f}) | {stopped} | "
              f"{sum(f['explained'] for f in known) if known else '-'}"
              f"{'/' + str(len(known)) if known else ''} | {share} |")


if __name__ == "__main__":
    main()
