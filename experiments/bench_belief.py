"""Benchmark: the prior sampler (eq. 1) and the belief operations of eqs. 2-7.

1. Prior: chains x steps per second of ``nbpe.prior.sample_prior`` for each ``--chains`` at
   ``--steps`` annealing steps. The fixed cost (scene preparation, gridded density, exact final
   scores, refinement) is separated by also timing a 1-step run: ``marginal`` is
   ``H * (steps - 1) / (t(steps) - t(1))``, ``overall`` is ``H * steps / t(steps)``.
2. Belief at ``H = --hypotheses``, ``P = --points`` on a ``--grid``^3 grid (5 mm cells):
   ``make_belief`` (J(x), dedupe, normals), ``reweight_by_occupancy`` (eqs. 2-3),
   ``occupancy_posterior`` (eqs. 4-5) and ``cell_table`` (eqs. 6-7), each jitted.

Compilation is timed separately (``lower().compile()``); run times are medians over
``--repeats``, each ended with ``block_until_ready``. Inputs are synthetic and analytic (a
cylinder "mug" with its visible half as the scene cloud on a table; random poses and grid), so
only JAX is needed and the script runs on CPU or GPU alike.

    python experiments/bench_belief.py                      # defaults
    python experiments/bench_belief.py --chains 256 --steps 50 --hypotheses 1024 --repeats 2

Prints a table and writes JSON (machine, device, versions, sizes, timings) to
``experiments/results/bench_belief_<platform>.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from nbpe import belief as bm  # noqa: E402
from nbpe import prior  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402
from nbpe.occupancy import GridSpec, SensorModel  # noqa: E402
from nbpe.types import DepthView, SurfaceModel  # noqa: E402


def cylinder_surface(p: int, seed: int, radius=0.04, height=0.1) -> SurfaceModel:
    """``p`` points + outward normals on a closed cylinder (side, bottom, top), area-uniform."""
    rng = np.random.default_rng(seed)
    side, disc = 2 * np.pi * radius * height, np.pi * radius**2
    kind = rng.choice(3, p, p=np.array([side, disc, disc]) / (side + 2 * disc))
    theta, z = rng.uniform(0, 2 * np.pi, p), rng.uniform(0, height, p)
    r = radius * np.sqrt(rng.uniform(0, 1, p))
    pts = np.where(kind[:, None] == 0,
                   np.stack([radius * np.cos(theta), radius * np.sin(theta), z], 1),
                   np.stack([r * np.cos(theta), r * np.sin(theta),
                             np.where(kind == 1, 0.0, height)], 1))
    nrm = np.where(kind[:, None] == 0, np.stack([np.cos(theta), np.sin(theta), 0 * z], 1),
                   np.stack([0 * z, 0 * z, np.where(kind == 1, -1.0, 1.0)], 1))
    return SurfaceModel(points=jnp.asarray(pts, jnp.float32), normals=jnp.asarray(nrm, jnp.float32))


def cylinder_view(n: int, seed: int, radius=0.04, height=0.1) -> DepthView:
    """``n`` cloud points: the cylinder's camera-facing half (-x side) and top, plus table
    points around it, with 1.5 mm noise; a quarter of the slots invalid (no return)."""
    rng = np.random.default_rng(seed)
    k = n // 2
    theta = rng.uniform(np.pi / 2, 3 * np.pi / 2, k)
    z = rng.uniform(0, height, k)
    obj = np.stack([radius * np.cos(theta), radius * np.sin(theta), z], 1)
    obj_n = np.stack([np.cos(theta), np.sin(theta), 0 * z], 1)
    table = np.stack([rng.uniform(-0.3, 0.3, n - k), rng.uniform(-0.3, 0.3, n - k),
                      np.zeros(n - k)], 1)
    pts = np.concatenate([obj, table]) + rng.normal(scale=0.0015, size=(n, 3))
    nrm = np.concatenate([obj_n, np.tile([0, 0, 1.0], (n - k, 1))])
    valid = rng.random(n) > 0.25
    return DepthView(origin=jnp.array([-0.6, 0.0, 0.4]), points=jnp.asarray(pts, jnp.float32),
                     normals=jnp.asarray(nrm, jnp.float32), valid=jnp.asarray(valid))


def _timed(fn, args, repeats: int) -> dict:
    """Compile ``jax.jit(fn)`` for ``args`` (timed), then median run time over repeats."""
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    t_compile = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))              # warm-up
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
    return {"compile_s": t_compile, "run_s": statistics.median(runs), "runs_s": runs}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--chains", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--model-points", type=int, default=500, help="surface points P (prior)")
    ap.add_argument("--cloud", type=int, default=320 * 240, help="cloud size N")
    ap.add_argument("--hypotheses", type=int, default=4096)
    ap.add_argument("--points", type=int, default=500, help="points per hypothesis (belief)")
    ap.add_argument("--grid", type=int, default=96)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)
    if min(args.chains) < 1 or args.steps < 2 or args.hypotheses < 1 or args.grid < 1:
        ap.error("--chains, --hypotheses and --grid must be positive and --steps >= 2")

    surface = cylinder_surface(args.model_points, 0)
    view = cylinder_view(args.cloud, 1)
    key = jax.random.key(0)
    prior_rows = []
    for h in args.chains:
        cfg = prior.PriorConfig(n_chains=h, n_steps=args.steps)
        one = dataclasses.replace(cfg, n_steps=1)
        full = _timed(lambda s, v, k, c=cfg: prior.sampler._sample_prior(s, v, k, c),
                      (surface, view, key), args.repeats)
        base = _timed(lambda s, v, k, c=one: prior.sampler._sample_prior(s, v, k, c),
                      (surface, view, key), args.repeats)
        extra = full["run_s"] - base["run_s"]
        # Not resolvable when the steps cost less than the timing noise of the fixed part.
        marginal = h * (args.steps - 1) / extra if extra > 0.05 * full["run_s"] else float("nan")
        prior_rows.append({"chains": h, "steps": args.steps, "full": full, "one_step": base,
                           "chain_steps_per_s_overall": h * args.steps / full["run_s"],
                           "chain_steps_per_s_marginal": marginal})

    h, p, n = args.hypotheses, args.points, args.grid
    spec = GridSpec(lower=(-0.24, -0.24, -0.02), cell=0.005, shape=(n, n, n))
    sensor = SensorModel()
    rng = np.random.default_rng(2)
    ang = rng.uniform(-np.pi, np.pi, h)
    poses = np.zeros((h, 7), np.float32)
    poses[:, :2] = rng.normal(scale=0.01, size=(h, 2))
    poses[:, 3], poses[:, 6] = np.cos(ang / 2), np.sin(ang / 2)
    log_w = jnp.asarray(rng.normal(size=h), jnp.float32)
    surf_b = cylinder_surface(p, 3)
    log_odds = jnp.asarray(rng.normal(scale=1.0, size=spec.num_cells), jnp.float32)
    poses = jnp.asarray(poses)

    make = _timed(lambda a, w, pt, nr: bm.particles._make_belief(a, w, pt, nr, spec),
                  (poses, log_w, surf_b.points, surf_b.normals), args.repeats)
    b = bm.make_belief(poses, log_w, surf_b, spec)
    reweight = _timed(lambda bb, lo: bm.evidence._reweight(bb, lo, sensor), (b, log_odds),
                      args.repeats)
    posterior = _timed(bm.cells._posterior, (b, log_odds), args.repeats)
    table = _timed(lambda bb: bm.cells._cell_table(bb, spec.num_cells), (b,), args.repeats)

    def pipeline(bb, lo):
        bb = bm.evidence._reweight(bb, lo, sensor)
        return bb, bm.cells._posterior(bb, lo), bm.cells._cell_table(bb, spec.num_cells)

    chain = _timed(pipeline, (b, log_odds), args.repeats)
    belief_rows = {"make_belief": make, "reweight": reweight, "posterior": posterior,
                   "cell_table": table, "reweight+posterior+table": chain}

    dev = jax.devices()[0]
    result = {
        "benchmark": "bench_belief",
        "machine": {"node": platform.node(), "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine(),
                    "cpu_count": os.cpu_count(), "python": platform.python_version()},
        "device": {"platform": dev.platform, "kind": dev.device_kind, "name": str(dev),
                   "count": jax.device_count()},
        "versions": {"jax": jax.__version__, "numpy": np.__version__},
        "sizes": {"chains": args.chains, "steps": args.steps,
                  "model_points": args.model_points, "cloud": args.cloud,
                  "hypotheses": h, "points": p, "grid": [n, n, n], "cells": spec.num_cells,
                  "repeats": args.repeats},
        "prior": prior_rows,
        "belief": belief_rows,
    }
    out = args.out or (pathlib.Path(__file__).resolve().parent / "results"
                       / f"bench_belief_{dev.platform}.json")
    atomic_write_json(out, result)

    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, "
          f"{os.cpu_count()} CPUs")
    print(f"prior (P = {args.model_points}, N = {args.cloud}, {args.steps} steps)")
    print(f"{'chains':>8} {'compile s':>10} {'run s':>8} {'1-step s':>9} "
          f"{'chain-steps/s':>14} {'marginal':>12}")
    for r in prior_rows:
        print(f"{r['chains']:>8} {r['full']['compile_s']:>10.1f} {r['full']['run_s']:>8.2f} "
              f"{r['one_step']['run_s']:>9.2f} {r['chain_steps_per_s_overall']:>14.0f} "
              f"{r['chain_steps_per_s_marginal']:>12.0f}")
    print(f"belief (H = {h}, P = {p}, grid {n}^3 = {spec.num_cells} cells)")
    print(f"{'operation':<26} {'compile s':>10} {'run ms':>10}")
    for name, r in belief_rows.items():
        print(f"{name:<26} {r['compile_s']:>10.2f} {r['run_s'] * 1e3:>10.1f}")
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
