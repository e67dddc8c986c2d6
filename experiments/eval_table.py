"""One markdown table from several ``evaluate.py`` result folders (their ``trials.jsonl``), a
column per folder: the mission-level outcome and the loop's health, as the README and the
results READMEs report them.

    python experiments/eval_table.py before=experiments/results/evaluate/session4/default \\
        after=/tmp/pool/default [--seeds 0-19] [--json out.json]

``--seeds a-b`` (or ``a,b,c``, or a mix like ``0-3,7``) keeps only those seeds (the same
trials in every column).
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from nbpe.episode import ESTIMATORS

PUSH_DETECT = 0.005  # m: a push above this must be detected (issue's bound)

def load(folder: str | pathlib.Path) -> list[dict[str, Any]]:
    """The trial records of ``folder/trials.jsonl`` (or of the file itself), by seed."""
    path = pathlib.Path(folder)
    if path.is_dir():
        path = path / "trials.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return sorted(rows, key=lambda r: int(r["params"]["seed"]))


def _frac(flags: Sequence[bool]) -> str:
    return f"{int(sum(flags))}/{len(flags)}"


def column(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The table's numbers for one folder's records."""
    n = len(records)
    disp = [d for r in records for d in r["displacement"]]
    pushes = [(d, m) for r in records
              for d, m in zip(r["displacement"], r.get("motion_detected") or
                              [None] * len(r["displacement"]), strict=True)]
    big = [m for d, m in pushes if d > PUSH_DETECT]
    expected = sum(float(np.sum(r["expected_gain"])) for r in records)
    realised = sum(float(np.sum(r["realised_gain"])) for r in records)
    outside = [o for r in records for o in (r.get("stop_outside") or [])]
    checked = [o for r in records for o in (r.get("stop_outside_checked") or [])
               if o is not None]
    walls = [r["wall_s"] for r in records if not r.get("first_in_process")]
    return {
        "seeds": n,
        "tight_prior": int(sum(r["success_tight_prior"] for r in records)),
        "tight_end": int(sum(r["success_tight"] for r in records)),
        "loose_prior": int(sum(r["success_prior"] for r in records)),
        "loose_end": int(sum(r["success"] for r in records)),
        "confident_wrong": int(sum(r["confident_wrong"] for r in records)),
        "confident": int(sum(r["confident"] for r in records)),
        "actions": float(np.mean([r["n_actions"] for r in records])),
        "entropy_drop": float(np.mean([r["entropy"][0] - r["entropy"][-1] for r in records])),
        # Pooled over every action of every seed (a per-seed ratio explodes where the
        # expected gain is ~0, as for random actions).
        "gain_ratio": realised / expected if expected > 0 else math.nan,
        "stops_outside": f"{int(sum(outside))}/{len(outside)}",
        "stops_outside_checked": f"{int(sum(checked))}/{len(checked)}" if checked else "-",
        "mean_push_mm": 1e3 * float(np.mean(disp)) if disp else 0.0,
        "max_push_mm": 1e3 * float(np.max(disp)) if disp else 0.0,
        "pushes_over_5mm_detected": (f"{sum(1 for m in big if m)}/{len(big)}"
                                     if all(m is not None for m in big) else "-"),
        "false_detections": sum(1 for d, m in pushes if m and d <= PUSH_DETECT),
        "final_rot_err_deg_median": float(np.median([r["rotation_error_deg_final"]
                                                     for r in records])),
        "final_pos_err_mm_median": 1e3 * float(np.median([r["position_error_final"]
                                                          for r in records])),
        "wall_s": float(np.mean(walls)) if walls else math.nan,
        # Each estimator's end result, whichever the episode reported (older records lack
        # some: "-").
        "tight_by_estimator": {
            name: (int(sum(r["success_tight_by_estimator"][name] for r in records))
                   if all(name in (r.get("success_tight_by_estimator") or {})
                          for r in records) else None)
            for name in ESTIMATORS},
    }


ROWS = (
    ("within 5 mm / 5 deg, prior -> end", lambda c: f"{c['tight_prior']} -> **{c['tight_end']}**"
     f" /{c['seeds']}"),
    ("within 1 cm / 15 deg, prior -> end", lambda c: f"{c['loose_prior']} -> {c['loose_end']}"
     f" /{c['seeds']}"),
    ("confident and wrong (confident)", lambda c: f"**{c['confident_wrong']}** "
     f"({c['confident']})"),
    ("actions per episode (mean)", lambda c: f"{c['actions']:.1f}"),
    ("entropy drop (nats, mean)", lambda c: f"{c['entropy_drop']:.2f}"),
    ("realised / expected gain (all actions)", lambda c: f"{c['gain_ratio']:.2f}"),
    ("stops outside every prediction (+-1): fast model; check's stops", lambda c:
     f"{c['stops_outside']}; {c['stops_outside_checked']}"),
    ("push per action mean / largest (mm)", lambda c: f"{c['mean_push_mm']:.2f} / "
     f"{c['max_push_mm']:.1f}"),
    ("pushes > 5 mm detected; detections without one", lambda c:
     f"{c['pushes_over_5mm_detected']}; {c['false_detections']}"),
    ("final error, median (mm / deg)", lambda c: f"{c['final_pos_err_mm_median']:.1f} / "
     f"{c['final_rot_err_deg_median']:.1f}"),
    ("wall per episode after the first (s)", lambda c: f"{c['wall_s']:.0f}"),
    ("within 5 mm / 5 deg at the end by estimator (" + " / ".join(ESTIMATORS) + ")",
     lambda c: " / ".join("-" if v is None else str(v)
                          for v in c["tight_by_estimator"].values())),
)


def table(columns: Mapping[str, Mapping[str, Any]]) -> str:
    names = list(columns)
    lines = ["| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, fmt in ROWS:
        lines.append(f"| {label} | " + " | ".join(fmt(columns[n]) for n in names) + " |")
    return "\n".join(lines)


def _seeds(spec: str | None) -> set[int] | None:
    """``"a-b"``, ``"a,b,c"`` or a mix (``"0-3,7"``) -> the set of seeds; ``None``: all."""
    if spec is None:
        return None
    out: set[int] = set()
    for part in spec.split(","):
        lo, _, hi = part.strip().partition("-")
        out.update(range(int(lo), int(hi or lo) + 1))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("columns", nargs="+", help="LABEL=FOLDER")
    ap.add_argument("--seeds", default=None, help="keep these seeds only: a-b, a,b,c or a mix")
    ap.add_argument("--json", default=None, help="also write the numbers here")
    args = ap.parse_args(argv)
    keep = _seeds(args.seeds)
    cols = {}
    for spec in args.columns:
        label, sep, folder = spec.partition("=")
        if not sep:
            ap.error(f"{spec!r}: expected LABEL=FOLDER")
        recs = [r for r in load(folder) if keep is None or int(r["params"]["seed"]) in keep]
        if not recs:
            ap.error(f"{folder}: no trials (with --seeds {args.seeds})")
        cols[label] = column(recs)
    print(table(cols))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(cols, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
