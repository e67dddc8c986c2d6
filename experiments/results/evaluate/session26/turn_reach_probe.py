"""How far should the turn search turn? The reach rule against alternatives, on the same episodes.

``evaluate.py``'s trials are run as they are (the defaults, the reported estimate unchanged),
and every call of ``nbpe.turn_search.search_turn`` is made again with other reach rules on the
same evidence (the episode goes on with the default's); ``turn_reach_probe.py --report``
prints the rotation errors of:

- ``spread``: the default, turns up to ``1.5 x`` the belief's rotation spread (at least 2);
- ``edge``: the same, but while the best turn is the outermost one searched, one step further,
  up to the range (``TurnSearch(follow_edge=True)``, run beside the default);
- ``full``: the whole range, +-12 deg.

    python turn_reach_probe.py --setting default --first-seed 0 --seeds 10 --out DIR
    python turn_reach_probe.py --report DIR [DIR ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2]))  # experiments/


def _record_calls(out: pathlib.Path, setting: str) -> None:
    from nbpe import turn_search as ts

    original = ts.search_turn

    def search_turn(estimate, *, config=None, spread_deg=None, **kw):
        config = ts.TurnSearch() if config is None else config
        res = original(estimate, config=config, spread_deg=spread_deg, **kw)
        full = original(estimate, config=dataclasses.replace(config, spread_factor=None),
                        spread_deg=spread_deg, **kw)
        edge = original(estimate, config=dataclasses.replace(config, follow_edge=True),
                        spread_deg=spread_deg, **kw)
        sym = kw["symmetry"]
        with open(out / "turn_calls.jsonl", "a") as f:
            f.write(json.dumps({
                "setting": setting, "seed": _SEED[0], "start": np.asarray(estimate).tolist(),
                "spread_deg": spread_deg, "reach_deg": res.reach_deg,
                "reported_offset_deg": res.offset_deg, "skipped": res.skipped,
                "edge_offset_deg": edge.offset_deg, "edge_reach_deg": edge.reach_deg,
                "full_offset_deg": full.offset_deg,
                "offsets_deg": full.offsets_deg.tolist(),
                "log_lik": [None if not np.isfinite(x) else float(x) for x in full.log_lik],
                "keep_nats": config.keep_nats, "step_deg": config.step_deg,
                "range_deg": config.range_deg,
                "symmetry": {"quats": np.asarray(sym.quats).tolist(),
                             "axis": None if sym.axis is None else list(map(float, sym.axis)),
                             "center": np.asarray(sym.center).tolist()},
                "up": (-np.asarray(kw["model"].opt.gravity)
                       / np.linalg.norm(kw["model"].opt.gravity)).tolist()}) + "\n")
        return res

    ts.search_turn = search_turn


_SEED = [None]


def run(setting: str, first: int, n: int, out: pathlib.Path, extra: list[str]) -> None:
    import evaluate

    out.mkdir(parents=True, exist_ok=True)
    _record_calls(out, setting)
    run_one = evaluate.run_one

    def traced(params, sizes, **kw):
        _SEED[0] = int(params["seed"])
        return run_one(params, sizes, **kw)

    evaluate.run_one = traced
    evaluate.main(["--setting", setting, "--first-seed", str(first), "--seeds", str(n),
                   "--out", str(out / setting), "--no-progress", "--no-figures", *extra])


def _choose(offsets: np.ndarray, score: np.ndarray, reach: float, keep: float) -> float:
    from nbpe.turn_search import _kept_run

    s = np.where(np.abs(offsets) <= reach + 1e-9, score, -np.inf)
    lo, hi = _kept_run(s, keep)
    w = np.exp(s[lo:hi + 1] - s[lo:hi + 1].max())
    return float(np.sum(w * offsets[lo:hi + 1]) / np.sum(w))


def _edge_reach(offsets: np.ndarray, score: np.ndarray, reach: float,
                step: float) -> tuple[float, float]:
    """The turns ``TurnSearch(follow_edge=True)`` ends with (``-below <= d <= above``), read
    off the whole range's scores: while the best turn searched is the first or last one, one
    step further on that side. (The runs before 2026-12-25 recorded ``edge_offset_deg`` from
    a search that compared the best turn with the reach, not with the outermost turn, and so
    never went on where the reach is not a multiple of the step.)"""
    below = above = reach
    while True:
        inside = (offsets >= -below - 1e-9) & (offsets <= above + 1e-9)
        best = offsets[int(np.argmax(np.where(inside, score, -np.inf)))]
        first, last = offsets[inside][[0, -1]]
        if best <= first + 1e-9 and first > offsets[0] + 1e-9:
            below = -first + step
        elif best >= last - 1e-9 and last < offsets[-1] - 1e-9:
            above = last + step
        else:
            return below, above


def _choose_between(offsets: np.ndarray, score: np.ndarray, below: float, above: float,
                    keep: float) -> float:
    from nbpe.turn_search import _kept_run

    s = np.where((offsets >= -below - 1e-9) & (offsets <= above + 1e-9), score, -np.inf)
    lo, hi = _kept_run(s, keep)
    w = np.exp(s[lo:hi + 1] - s[lo:hi + 1].max())
    return float(np.sum(w * offsets[lo:hi + 1]) / np.sum(w))


def report(dirs: list[pathlib.Path]) -> None:
    import evaluate
    import jax.numpy as jnp

    from nbpe import se3
    from nbpe import turn_search as ts

    rows = {}
    for d in dirs:
        calls = d / "turn_calls.jsonl"  # none where every episode stopped before a touch
        for line in open(calls) if calls.exists() else ():
            c = json.loads(line)
            rows[(c["setting"], c["seed"])] = c
    print(f"{'setting':<20} {'seed':>4} {'reach':>6} | error deg: {'spread':>7} {'edge':>7} "
          f"{'full':>7} | edge reach")
    tally = {"spread": 0, "edge": 0, "full": 0}
    n = 0
    for (setting, seed), c in sorted(rows.items()):
        if c["skipped"] is not None:
            continue
        scene = evaluate.scene_of(setting)
        s = c["symmetry"]
        sym = se3.Symmetry(quats=np.asarray(s["quats"]),
                           axis=None if s["axis"] is None else np.asarray(s["axis"]),
                           center=np.asarray(s["center"]))
        offsets = np.asarray(c["offsets_deg"])
        score = np.array([-np.inf if x is None else x for x in c["log_lik"]])
        start = np.asarray(c["start"])
        up = np.asarray(c["up"])
        below, above = _edge_reach(offsets, score, c["reach_deg"], c["step_deg"])
        c["edge_offset_deg"] = _choose_between(offsets, score, below, above, c["keep_nats"])
        edge = max(below, above)
        # The emulation from the whole range's scores agrees with the search itself.
        assert abs(_choose(offsets, score, c["reach_deg"], c["keep_nats"])
                   - c["reported_offset_deg"]) < 0.2
        errs = {}
        for name in ("spread", "edge", "full"):
            off = c[{"spread": "reported_offset_deg"}.get(name, f"{name}_offset_deg")]
            pose = ts.turned_poses(start, np.asarray(sym.center), up, np.array([off]))[0]
            _, rot = se3.pose_error_sym(jnp.asarray(scene.object_pose, jnp.float32),
                                        jnp.asarray(pose, jnp.float32), sym)
            errs[name] = float(np.degrees(float(rot)))
            tally[name] += errs[name] < 5.0
        n += 1
        print(f"{setting:<20} {seed:>4} {c['reach_deg']:>6.1f} | {errs['spread']:>18.1f} "
              f"{errs['edge']:>7.1f} {errs['full']:>7.1f} | {edge:.0f}")
    print(f"rotation within 5 deg (of {n} searches): " + ", ".join(
        f"{k} {v}" for k, v in tally.items()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--setting", default="default")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--out", type=pathlib.Path)
    ap.add_argument("--report", type=pathlib.Path, nargs="+")
    args, extra = ap.parse_known_args()
    if args.report:
        report(args.report)
    else:
        run(args.setting, args.first_seed, args.seeds, args.out, extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())
