"""Session 11: the turn search's rules judged from one evaluation run's logged terms.

Each trial of ``evaluate.py --turn-search`` logs, per turn, the physics term, the view term and
the grid term (``turn_search`` in ``trials.jsonl``). Since the search runs after the loop and
changes nothing in it, every rule below is applied to the same turns; the error of a rule's
estimate is the error of the estimator's pose turned by the rule's offset, which is computed
here from the logged errors of the estimate before the search and the turn it took (the turn
is about the vertical through the centroid, so the position error is unchanged; the rotation
error is split into a tilt and a yaw, small angles, from the errors before and after the
logged turn). An estimate to choose a rule by: the chosen one is then run for real.

    python experiments/results/evaluate/session11/turn_rules.py RUN_DIR [RUN_DIR ...]
"""

import json
import pathlib
import sys

import numpy as np


def kept_run(score, keep):
    i = int(np.argmax(score))
    lo = hi = i
    while lo > 0 and score[lo - 1] >= score[i] - keep:
        lo -= 1
    while hi < score.size - 1 and score[hi + 1] >= score[i] - keep:
        hi += 1
    return lo, hi


def rule_offset(ts, *, view=True, grid=True, keep=3.0, bounded=False, peak=False,
                spread=None, spread_deg=None):
    off = np.asarray(ts["offsets_deg"])
    score = np.asarray(ts["check"]) + view * np.asarray(ts["view"]) \
        + grid * np.asarray(ts["grid"])
    if spread is not None:  # turns no further than `spread` times the belief's spread
        reach = max(spread * spread_deg, 2 * (off[1] - off[0]))
        score = np.where(np.abs(off) <= reach + 1e-9, score, -np.inf)
    if peak:  # the best turn, refined by the parabola through it and its neighbours
        i = int(np.argmax(score))
        if 0 < i < off.size - 1:
            a, b, c = score[i - 1], score[i], score[i + 1]
            den = a - 2 * b + c
            frac = 0.5 * (a - c) / den if den < 0 else 0.0
            return float(off[i] + np.clip(frac, -0.5, 0.5) * (off[1] - off[0]))
        return float(off[i])
    lo, hi = kept_run(score, keep)
    if bounded and (lo == 0 or hi == off.size - 1):
        return 0.0
    w = np.exp(score[lo:hi + 1] - score[lo:hi + 1].max())
    return float(np.sum(w * off[lo:hi + 1]) / w.sum())


RULES = {
    "estimator (no search)": None,
    "view+grid+check, 3 nats": dict(),
    "grid+check, 3 nats": dict(view=False),
    "view+check, 3 nats": dict(grid=False),
    "check alone": dict(view=False, grid=False),
    "view+check, 2 nats": dict(grid=False, keep=2.0),
    "view+check, 1 nat": dict(grid=False, keep=1.0),
    "view+check, best turn": dict(grid=False, peak=True),
    "view+check, within 1x the spread": dict(grid=False, spread=1.0),
    "view+check, within 1.5x the spread": dict(grid=False, spread=1.5),
    "view+check, within 2x the spread": dict(grid=False, spread=2.0),
    "view+check, 5 nats": dict(grid=False, keep=5.0),
    "view+grid+check, bounded": dict(bounded=True),
    "grid+check, bounded": dict(view=False, bounded=True),
}

rows = {}
for d in sys.argv[1:]:
    for f in sorted(pathlib.Path(d).glob("**/trials.jsonl")):  # workers' logs and merged ones
        for line in f.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                rows[(d, r["trial_id"])] = r
rows = list(rows.values())
rows.sort(key=lambda r: (r["setting"], r["params"]["seed"]))
print(f"{len(rows)} trials")
for name, rule in RULES.items():
    ok, errs = 0, []
    for r in rows:
        e = r["errors_by_estimator"]
        base = [v for v in e.get("mode_mean", []) if v][-1]
        ts = r.get("turn_search")
        if rule is None or ts is None or ts.get("skipped") or "check" not in ts:
            pos, rot = base
        else:
            # The rotation error as a tilt t and a yaw y about the vertical (small angles):
            # before, b^2 = t^2 + y^2; after the logged turn d0, L^2 = t^2 + (y + d0)^2.
            logged = [v for v in e["turn_search"] if v][-1]
            b, big_l, d0 = base[1], logged[1], ts["offset_deg"]
            d = rule_offset(ts, **rule, spread_deg=r["rotation_spread_deg"][-1])
            if abs(d0) < 1e-6:
                rot = b if abs(d) < 1e-6 else float("nan")
            else:
                y = (big_l ** 2 - b ** 2 - d0 ** 2) / (2 * d0)
                t2 = max(b ** 2 - y ** 2, 0.0)
                rot = float(np.sqrt(t2 + (y + d) ** 2))
            pos = base[0]
        errs.append(rot)
        ok += pos < 0.005 and rot < 5.0 and r["n_actions"] <= 5
    print(f"{name:28s} {ok:2d}/{len(rows)} within 5 mm / 5 deg; median rot {np.median(errs):.1f}"
          f" deg; per seed: " + " ".join(f"{r['params']['seed']}:{x:.1f}"
                                         for r, x in zip(rows, errs, strict=True)))
