"""Summarise ``experiments/evaluate.py`` folders (or ``*_trials.jsonl`` files) the way this
folder's README reports them: solved at 1 cm / 15 deg and 5 mm / 5 deg (prior and final),
expected vs realised gain, uninformative actions, stops outside the planner's prediction,
confident-and-wrong seeds.

    python experiments/results/stopmodel/summarize_evaluations.py /tmp/eval_a /tmp/eval_b
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np


def _within(pos: float, rot: float, pos_tol: float, rot_tol: float) -> bool:
    return pos <= pos_tol and rot <= rot_tol


def summarize(path: pathlib.Path) -> str:
    trials = path / "trials.jsonl" if path.is_dir() else path
    rows = [json.loads(line) for line in trials.read_text().splitlines() if line.strip()]
    final = [(r["position_error_final"], r["rotation_error_deg_final"]) for r in rows]
    prior = [(r["position_error"][0], r["rotation_error_deg"][0]) for r in rows]
    count = lambda errs, p, q: sum(_within(a, b, p, q) for a, b in errs)  # noqa: E731
    eg = np.concatenate([r["expected_gain"] for r in rows])
    rg = np.concatenate([r["realised_gain"] for r in rows])
    p_obs = np.concatenate([r["p_predicted_observed_stop"] for r in rows])
    p_by = np.concatenate([r["p_predicted_stop_by_observed"] for r in rows])
    wrong = [r["params"]["seed"] for r, e in zip(rows, final, strict=True)
             if r["entropy_final"] < 0.5 and not _within(*e, 0.01, 15.0)]
    return "\n".join([
        f"{path}: {len(rows)} seeds",
        f"  within 1 cm / 15 deg: prior {count(prior, 0.01, 15)}, final {count(final, 0.01, 15)}",
        f"  within 5 mm / 5 deg: prior {count(prior, 0.005, 5)}, final {count(final, 0.005, 5)}",
        f"  actions {len(eg)}: mean expected {eg.mean():.3f}, realised {rg.mean():.3f} nats "
        f"(ratio {rg.mean() / eg.mean():.2f}); realised < 0.01 nats: {int(np.sum(rg < 0.01))}",
        f"  observed stop with predicted probability < 0.01: {int(np.sum(p_obs < 0.01))}; "
        f"stopped earlier than every hypothesis: {int(np.sum(p_by < 0.01))}",
        f"  entropy {np.mean([r['entropy_initial'] for r in rows]):.2f} -> "
        f"{np.mean([r['entropy_final'] for r in rows]):.2f}; final rotation error "
        f"{np.mean([e[1] for e in final]):.1f} deg; largest displacement "
        f"{1e3 * max(r['displacement_max'] for r in rows):.1f} mm",
        f"  confident (< 0.5 nats) and wrong: {wrong or 'none'}",
    ])


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print(summarize(pathlib.Path(arg)))
