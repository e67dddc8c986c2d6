"""Calibrate the outcome model ``p(observed stop | predicted stop, primitive)`` from physics.

Reads one or more JSONs of ``experiments/validate_stop_model.py`` (their ``pairs_detail``: per
(action, hypothesis) pair the physics stop waypoint with the object at the hypothesis, the fast
model's predicted stop and the primitive) or of ``experiments/compare_stop_geometry.py
--keep-stops`` (the fast stops of another hand geometry, with ``--variant``), fits
:class:`nbpe.gain.OutcomeModel` by Dirichlet-smoothed counts of the offset observed - predicted
over ``-K..K`` plus "elsewhere", "missed" and "false stop" mass, and writes it with its
provenance. Given ``--heldout`` files it also reports the mean log-likelihood per pair of the
held-out physics stops under the calibrated model and under ``free_space_and_contact``'s
``eps`` / window model, per primitive.

    python experiments/calibrate_outcome_model.py \\
        experiments/results/validate_stop_model/cpu_c_seed*.json --window 4 \\
        --out assets/outcome_model.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from nbpe.gain import OutcomeModel  # noqa: E402
from nbpe.gain.measurement import _contact_loglik  # noqa: E402
from nbpe.gain.outcome import PRIMITIVE_NAMES, _outcome_loglik  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402


def read_pairs(path: pathlib.Path, variant: str | None) -> tuple[np.ndarray, ...]:
    """``(observed, predicted, primitive, T)`` of one validation (or comparison) file."""
    rec = json.loads(path.read_text())
    det = rec["pairs_detail"]
    fast = det["fast_stop"] if variant is None else det["variant_fast_stop"][variant]
    return (np.asarray(det["physics_stop"]), np.asarray(fast), np.asarray(det["primitive"]),
            int(rec["sizes"]["waypoints"]))


def mean_loglik(model: OutcomeModel | None, obs: np.ndarray, pred: np.ndarray,
                prim: np.ndarray, t_n: int, *, eps: float = 0.01, window: int = 2) -> dict:
    """Mean ``log p(observed | predicted)`` per primitive (``model=None``: the eps / window
    model of ``free_space_and_contact``)."""
    out = {}
    for k, name in enumerate(PRIMITIVE_NAMES):
        sel = prim == k
        if not sel.any():
            continue
        if model is None:
            ll = np.asarray(_contact_loglik(jnp.asarray(pred[sel]), t_n, eps, window))
        else:
            ll = np.asarray(_outcome_loglik(jnp.asarray(pred[sel]), jnp.asarray(k), t_n, model))
        out[name] = float(np.mean(ll[np.arange(sel.sum()), obs[sel]]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", type=pathlib.Path, nargs="+", help="rollouts to calibrate on")
    ap.add_argument("--heldout", type=pathlib.Path, nargs="*", default=[],
                    help="rollouts to evaluate the calibrated model on")
    ap.add_argument("--variant", default=None,
                    help="fast-model variant of compare_stop_geometry.py files (default: the "
                         "validation's own fast stops)")
    ap.add_argument("--window", type=int, default=2, help="K: offsets -K..K")
    ap.add_argument("--prior", type=float, default=1.0, help="Dirichlet concentration")
    ap.add_argument("--out", type=pathlib.Path, required=True)
    args = ap.parse_args(argv)
    parts = [read_pairs(f, args.variant) for f in args.files]
    t_n = {p[3] for p in parts}
    if len(t_n) != 1:
        raise SystemExit(f"files with different waypoint counts: {sorted(t_n)}")
    (t_n,) = t_n
    obs, pred, prim = (np.concatenate([p[i] for p in parts]) for i in range(3))
    model = OutcomeModel.from_counts(obs, pred, prim, t_n, window=args.window, prior=args.prior)
    report = dict(train=dict(pairs=int(len(obs)),
                             calibrated=mean_loglik(model, obs, pred, prim, t_n),
                             eps_window=mean_loglik(None, obs, pred, prim, t_n)))
    if args.heldout:
        held = [read_pairs(f, args.variant) for f in args.heldout]
        ho, hp, hk = (np.concatenate([p[i] for p in held]) for i in range(3))
        report["heldout"] = dict(pairs=int(len(ho)),
                                 calibrated=mean_loglik(model, ho, hp, hk, t_n),
                                 eps_window=mean_loglik(None, ho, hp, hk, t_n))
    for k, name in enumerate(model.primitives):
        print(f"{name:<7} pairs {model.pairs[k]:>5}  offsets "
              + " ".join(f"{p:.3f}" for p in model.offset[k])
              + f"  elsewhere {model.outside[k]:.3f}  missed {model.missed[k]:.3f}  "
              f"false stop {model.false_stop[k]:.3f}")
    print(json.dumps(report, indent=1))
    atomic_write_json(args.out, dict(
        model=model.to_json(), waypoints=t_n, window=args.window, prior=args.prior,
        variant=args.variant, made_by="experiments/calibrate_outcome_model.py",
        files=[str(f) for f in args.files], heldout_files=[str(f) for f in args.heldout],
        loglik_per_pair=report))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
