"""Benchmark: drawing and building candidate actions (``nbpe.actions.sample_candidates``) per
proposal setting, stage by stage, at the sizes ``nbpe run`` uses on this backend.

From one scene's prior (``evaluate.py``'s settings; the view and the prior of ``nbpe run``'s
seed), for each ``K x N`` of ``--configs`` (``ActionConfig.sweep_directions = K``,
``oversample = N``) the four jitted stages of ``sample_candidates`` are compiled ahead of time
and run:

  * ``hand``: the hand's tool points and sphere centres (``_hand_points``);
  * ``draw``: targets, approach, roll, aimed point for ``N x A`` candidates (the sweep score
    when ``K > 1``);
  * ``paths``: IK along every drawn path and its validity;
  * ``keep``: the first ``A`` valid (only when ``N > 1``);

then the scorer (eqs. 12-19) on the ``A`` kept. Per stage: XLA compile time, run time (median
of ``--repeat`` runs with fresh keys, after one warm-up), and the compiled program's temporary
memory (``memory_analysis``); per setting the valid count and the best expected gain. Rows are
printed as they finish and the JSON (machine, device, versions, sizes, rows) is rewritten after
each, so a run cut short keeps what it measured.

    python experiments/bench_candidates.py                       # CPU sizes, default scene
    python experiments/bench_candidates.py --configs 1x1,8x4 --setting knob_hidden
    python experiments/bench_candidates.py --out /tmp/bench.json  # GPU: accelerator sizes
    python experiments/bench_candidates.py --configs 1x1 --prior-overlap matmul   # the prior's
        # other overlap form (PriorConfig.overlap_form): compare setup_s
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import statistics
import sys
import time
from typing import Any

HERE = pathlib.Path(__file__).resolve().parent


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--setting", default="default", help="an evaluate.py setting")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--configs", default="1x1,1x4,8x1,8x4",
                    help="comma-separated KxN: sweep_directions x oversample")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per stage")
    ap.add_argument("--candidates", type=int, default=None,
                    help="A (default: nbpe run's for this backend)")
    ap.add_argument("--hypotheses", type=int, default=None, help="H (default: nbpe run's)")
    ap.add_argument("--no-score", action="store_true", help="skip the scorer")
    ap.add_argument("--compare-overlap", type=int, default=0, metavar="N",
                    help="score the prior's first N poses with both overlap forms and report "
                         "the largest difference (default 0: skip)")
    ap.add_argument("--prior-overlap", choices=("matmul", "fused"), default="matmul",
                    help="PriorConfig.overlap_form of the prior the bench starts from (its "
                         "time, compile included, is the JSON's setup_s)")
    ap.add_argument("--out", type=pathlib.Path, default=None,
                    help="JSON (default experiments/results/bench_candidates_<platform>.json)")
    args = ap.parse_args(argv)
    try:
        args.pairs = [tuple(int(v) for v in c.lower().split("x")) for c in args.configs.split(",")]
    except ValueError:
        ap.error(f"--configs must be KxN pairs like 8x4, got {args.configs!r}")
    if any(len(p) != 2 or min(p) < 1 for p in args.pairs):
        ap.error(f"--configs must be KxN pairs of positive ints, got {args.configs!r}")
    if args.repeat < 1:
        ap.error("--repeat must be >= 1")
    if args.compare_overlap < 0:
        ap.error("--compare-overlap must be >= 0")
    return args


def _timed(fn, *a, repeat: int, keys=None):
    """Median wall time (s) of ``fn`` over ``repeat`` runs after one warm-up, and the last
    output. ``keys``: a PRNG key per run, passed first (fresh draws each run)."""
    import jax

    out = fn(*((keys[0],) if keys is not None else ()), *a)
    jax.block_until_ready(out)
    times = []
    for r in range(repeat):
        t = time.perf_counter()
        out = fn(*((keys[r + 1],) if keys is not None else ()), *a)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def _compile(jitted, *a, **static):
    """AOT-compiled program, its compile seconds and temporary bytes (None when unknown)."""
    t = time.perf_counter()
    compiled = jitted.lower(*a, **static).compile()
    secs = time.perf_counter() - t
    try:
        temp = int(compiled.memory_analysis().temp_size_in_bytes)
    except Exception:  # noqa: BLE001 - backends without memory_analysis
        temp = None
    return compiled, secs, temp


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    sys.path.insert(0, str(HERE))
    import evaluate
    import jax
    import numpy as np
    from _sweep import environment

    from nbpe import actions, belief, episode, pipeline, prior
    from nbpe.io import atomic_write_text

    overrides = {k: v for k, v in (("n_candidates", args.candidates),
                                   ("n_hypotheses", args.hypotheses)) if v is not None}
    cfg = episode.auto_config(**overrides)
    cfg = dataclasses.replace(cfg, prior=dataclasses.replace(cfg.prior,
                                                             overlap_form=args.prior_overlap))
    out = args.out or HERE / "results" / f"bench_candidates_{jax.default_backend()}.json"
    scene = evaluate.scene_of(args.setting)
    t = time.perf_counter()
    pipe = pipeline.Pipeline.from_scene(scene, cfg, seed=args.seed)
    k_view, k_prior, k_plan, _ = episode.episode_keys(args.seed)
    view = pipe.capture(pipe.world.new_data(), key=k_view)
    state = pipe.observe(view, key=k_prior)
    jax.block_until_ready(state.belief)
    setup_s = time.perf_counter() - t
    w = pipe.world
    # The two overlap forms' final scores of the same poses on this device (one key: the same
    # scene subsample), so a form's speed is weighed with its agreement; chunks of 8 poses,
    # not the prior's program's shape (whose fused form compiles slowly on a GPU).
    overlap_diff, n_finite = None, 0
    if args.compare_overlap:
        poses = state.belief.poses[:args.compare_overlap]
        scores = {form: np.asarray(prior.score_poses(
            w.surfaces[0], view, poses, key=k_prior,
            config=dataclasses.replace(cfg.prior_config(), overlap_form=form, chunk=8)))
            for form in ("fused", "matmul")}
        finite = np.isfinite(scores["fused"]) & np.isfinite(scores["matmul"])
        n_finite = int(finite.sum())
        overlap_diff = float(np.max(np.abs(scores["fused"] - scores["matmul"])[finite]))
        print(f"overlap forms on {len(poses)} poses: largest |fused - matmul| "
              f"{overlap_diff:.3g} ({n_finite} finite)", flush=True)
    posterior = belief.occupancy_posterior(state.belief, state.log_odds)
    n = cfg.n_candidates
    report: dict[str, Any] = {
        "environment": environment({"n_candidates": n, "n_hypotheses": cfg.n_hypotheses,
                                    "n_points": cfg.n_points, "n_waypoints": cfg.n_waypoints},
                                   "bench_candidates"),
        "setting": args.setting, "seed": args.seed, "prior_overlap": args.prior_overlap,
        "setup_s": setup_s, "overlap_forms_max_abs_diff": overlap_diff,
        "overlap_forms_finite": n_finite, "rows": []}
    print(f"{report['environment']['device']}, A {n}, H {cfg.n_hypotheses}, "
          f"T {cfg.n_waypoints}; prior in {setup_s:.1f} s", flush=True)
    header = ("K x N", "stage", "compile s", "run s", "temp MiB")
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header), flush=True)
    keys = jax.random.split(jax.random.fold_in(k_plan, 0), args.repeat + 1)
    for k_dirs, over in args.pairs:
        acfg = dataclasses.replace(pipe.config.action_config(), sweep_directions=k_dirs,
                                   oversample=over)
        row: dict[str, Any] = {"sweep_directions": k_dirs, "oversample": over, "stages": {}}

        def stage(name, jitted, dyn, *, static, keyed, row=row, label=f"{k_dirs}x{over}"):
            compiled, c_s, temp = _compile(jitted, *((keys[0],) if keyed else ()), *dyn,
                                           **static)
            run_s, res = _timed(compiled, *dyn, repeat=args.repeat,
                                keys=keys if keyed else None)
            row["stages"][name] = {"compile_s": c_s, "run_s": run_s, "temp_bytes": temp}
            mib = "-" if temp is None else f"{temp / 2**20:.0f}"
            print(f"| {label} | {name} | {c_s:.2f} | {run_s:.4f} | {mib} |", flush=True)
            return res

        drawn = n * over
        tools, local = stage("hand", actions._hand_points, (w.geom, w.params),
                             static=dict(grasp_depth=acfg.grasp_depth), keyed=False)
        params = stage("draw", actions._sample_parameters, (w.geom, tools, local, posterior),
                       static=dict(n=drawn, spec=w.spec, config=acfg), keyed=True)
        cands = stage("paths", actions._build,
                      (w.geom, w.params, *params, state.log_odds),
                      static=dict(config=actions._path_config(acfg), spec=w.spec),
                      keyed=False)
        row["valid_drawn"] = int(np.sum(np.asarray(cands.valid)))
        if over > 1:
            cands = stage("keep", actions._first_valid, (cands,), static=dict(n=n),
                          keyed=False)
        row["valid"] = int(np.sum(np.asarray(cands.valid)))
        if not args.no_score:
            t = time.perf_counter()
            res = pipe.score(state.belief, state.log_odds, cands)
            gain = np.asarray(res.gain)
            row["score_first_s"] = time.perf_counter() - t
            ok = np.asarray(res.valid) & np.isfinite(gain)
            row["best_gain"] = float(gain[ok].max()) if ok.any() else float("nan")
        print(f"  {k_dirs}x{over}: {row['valid']} of {n} valid ({row['valid_drawn']} of "
              f"{drawn} drawn); best expected gain {row.get('best_gain', float('nan')):.3f}",
              flush=True)
        report["rows"].append(row)
        atomic_write_text(out, json.dumps(report, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
