"""Scale: planning time and the chosen action's expected gain against A candidates and H hypotheses.

On one real belief of the default scene (the mug seen by the default camera): the prior
(``nbpe.prior.sample_prior``, ``--prior-chains`` chains) is resampled to ``H`` hypotheses with a
small pose jitter and reweighted by the camera's occupancy grid (eqs. 2-3), and ``A`` candidate
actions are drawn by ``nbpe.actions.sample_candidates`` in batches of ``--batch`` (the same
candidates for every ``H``: the first ``A`` of one stream). For each ``(H, A)`` the scorer of
``nbpe.gain.make_scorer`` is compiled (timed), then timed over ``--repeats`` calls (median).

A size whose scoring time, extrapolated linearly in ``A * H`` from the largest size measured,
exceeds ``--budget`` seconds is skipped and logged as skipped (use a new ``--out`` or delete the
log to retry it with a larger budget). One trial = one ``(H, A)``, appended to
``<out>/trials_<platform>.jsonl`` when it ends; a rerun resumes. Writes
``summary_<platform>.md`` / ``.json`` and ``scale_<platform>.png``.

    python experiments/scale.py --quick                       # CPU, a couple of minutes
    python experiments/scale.py                               # A 64..65536, H 128..8192
    python experiments/scale.py --budget 5 --hypotheses 128 1024 --candidates 64 4096
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import math
import os
import pathlib
import platform
import statistics
import sys
import time
from typing import Any

import numpy as np

DEFAULT_H = (128, 512, 2048, 8192)
DEFAULT_A = (64, 256, 1024, 4096, 16384, 65536)


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--quick", action="store_true", help="small sizes (a couple of CPU minutes)")
    ap.add_argument("--hypotheses", nargs="+", type=int, default=None,
                    help=f"H values (default {' '.join(map(str, DEFAULT_H))})")
    ap.add_argument("--candidates", nargs="+", type=int, default=None,
                    help=f"A values (default {' '.join(map(str, DEFAULT_A))})")
    ap.add_argument("--points", type=int, default=None, help="model points P (default 300)")
    ap.add_argument("--waypoints", type=int, default=None, help="waypoints T (default 32)")
    ap.add_argument("--prior-chains", type=int, default=None, help="prior chains (default 256)")
    ap.add_argument("--prior-steps", type=int, default=None, help="prior steps (default 200)")
    ap.add_argument("--batch", type=int, default=None,
                    help="candidates drawn per sample_candidates call (default 256)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per size (default 3)")
    ap.add_argument("--budget", type=float, default=None,
                    help="skip sizes whose scoring call would exceed this (s; default 60)")
    ap.add_argument("--measurement", default="free_space",
                    choices=["free_space", "free_space_and_contact"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="results folder (default "
                    "experiments/results/scale/<mode>, mode = full or quick)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--no-figures", action="store_true")
    args = ap.parse_args(argv)
    q = args.quick
    defaults = dict(hypotheses=[64, 128] if q else list(DEFAULT_H),
                    candidates=[16, 64] if q else list(DEFAULT_A),
                    points=120 if q else 300, waypoints=12 if q else 32,
                    prior_chains=32 if q else 256, prior_steps=60 if q else 200,
                    batch=16 if q else 256, repeats=1 if q else 3, budget=20.0 if q else 60.0)
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    for name in ("hypotheses", "candidates"):
        vals = getattr(args, name)
        if any(v < 1 for v in vals) or len(set(vals)) != len(vals):
            ap.error(f"--{name}: need distinct positive integers, got {vals}")
        setattr(args, name, sorted(vals))
    for name in ("points", "waypoints", "prior_chains", "prior_steps", "batch", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')}: must be a positive integer")
    if not args.budget > 0:
        ap.error(f"--budget: must be positive, got {args.budget}")
    return args


@dataclasses.dataclass
class _Setup:
    """What every size shares: scene, robot, grid, the camera's log-odds, prior, scorer."""

    geom: Any
    params: Any
    spec: Any
    log_odds: Any
    collision: Any
    prior_poses: np.ndarray
    sensor: Any
    scorer: Any
    act_cfg: Any


def _setup(args: argparse.Namespace) -> _Setup:
    import jax

    from nbpe import episode, pipeline
    from nbpe import scene as scene_mod

    cfg = episode.auto_config(backend="cpu", n_points=args.points, n_waypoints=args.waypoints,
                              n_hypotheses=args.prior_chains, prior_steps=args.prior_steps,
                              measurement=args.measurement)
    k_view, k_prior = jax.random.split(jax.random.key(args.seed))
    pipe = pipeline.Pipeline.from_scene(scene_mod.default_scene(), cfg, seed=args.seed)
    w = pipe.world
    view = pipe.capture(w.new_data(), key=k_view)
    log_odds, _ = pipe.integrate(view)
    stages = pipe.prior_stages(view, log_odds, key=k_prior)
    return _Setup(geom=w.geom, params=w.params, spec=w.spec, log_odds=log_odds,
                  collision=w.collisions[0], prior_poses=np.asarray(stages.sample.poses),
                  sensor=cfg.sensor, scorer=pipe.scorer, act_cfg=cfg.action_config())


def _belief(s: _Setup, h: int, *, key: Any) -> Any:
    """``h`` hypotheses: the prior chains tiled, jittered (5 mm, 0.1 rad) and reweighted."""
    import jax.numpy as jnp

    from nbpe import belief as belief_mod
    from nbpe import se3

    src = jnp.asarray(s.prior_poses[np.arange(h) % s.prior_poses.shape[0]])
    poses = se3.perturb(src, key=key, sigma_pos=0.005, sigma_rot=0.1)
    b = belief_mod.make_belief(poses, jnp.zeros((h,), jnp.float32), s.collision, s.spec)
    return belief_mod.reweight_by_occupancy(b, s.log_odds, s.sensor)


class _Candidates:
    """A growing stream of candidate actions (batches of one compiled size), sliced to ``A``."""

    def __init__(self, s: _Setup, posterior: Any, batch: int, *, key: Any) -> None:
        self.s, self.posterior, self.batch, self.key = s, posterior, batch, key
        self.batches: list[Any] = []
        self.seconds = 0.0

    def first(self, a: int) -> Any:
        import jax
        import jax.numpy as jnp

        from nbpe import actions as actions_mod

        while len(self.batches) * self.batch < a:
            t0 = time.perf_counter()
            c = actions_mod.sample_candidates(
                self.s.geom, self.s.params, key=jax.random.fold_in(self.key, len(self.batches)),
                n=self.batch, posterior=self.posterior, measured_log_odds=self.s.log_odds,
                spec=self.s.spec, config=self.s.act_cfg)
            jax.block_until_ready(c)
            self.seconds += time.perf_counter() - t0
            self.batches.append(c)
        return jax.tree.map(lambda *xs: jnp.concatenate(xs)[:a], *self.batches)

    def seconds_per_action(self) -> float:
        return self.seconds / max(1, len(self.batches) * self.batch)


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    import jax

    from nbpe import belief as belief_mod
    from nbpe.io import atomic_write_json, atomic_write_text
    from nbpe.trials import TrialLog, format_table, run_trials

    plat = jax.default_backend()
    out = pathlib.Path(args.out or pathlib.Path(__file__).resolve().parent / "results" / "scale"
                       / ("quick" if args.quick else "full"))
    out.mkdir(parents=True, exist_ok=True)
    log = TrialLog(out / f"trials_{plat}.jsonl")
    trials = [dict(H=h, A=a, P=args.points, T=args.waypoints, measurement=args.measurement,
                   seed=args.seed, platform=plat)
              for h in args.hypotheses for a in args.candidates]
    state: dict[str, Any] = {}
    # (H, A, seconds) of every size measured, from the log too on a resume: the estimate of a
    # size's scoring time that decides whether it is skipped.
    measured = [(r["params"]["H"], r["params"]["A"], r["score_s"]) for r in log.load()
                if r.get("score_s") is not None]

    def fn(p: dict) -> dict:
        h, a = p["H"], p["A"]
        est = _estimate(measured, h, a)
        if est > args.budget:
            return {"skipped": f"estimated {est:.3g} s > budget {args.budget} s"}
        if "setup" not in state:
            state["setup"] = _setup(args)
            s = state["setup"]
            b0 = _belief(s, args.hypotheses[0], key=jax.random.key(args.seed + 1))
            state["cands"] = _Candidates(s, belief_mod.occupancy_posterior(b0, s.log_odds),
                                         args.batch, key=jax.random.key(args.seed + 2))
        s, cands = state["setup"], state["cands"]
        est_c = cands.seconds_per_action() * max(0, a - len(cands.batches) * args.batch)
        if est_c > 10 * args.budget:
            return {"skipped": f"candidate generation estimated {est_c:.3g} s > 10 x budget"}
        if state.get("H") != h:
            state["H"], state["belief"] = h, _belief(s, h, key=jax.random.key(args.seed + 1))
        b, c = state["belief"], cands.first(a)
        t0 = time.perf_counter()
        res = jax.block_until_ready(s.scorer(b, s.log_odds, c))
        first = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = jax.block_until_ready(s.scorer(b, s.log_odds, c))
            times.append(time.perf_counter() - t0)
        score_s = statistics.median(times)
        measured.append((h, a, score_s))
        n_valid = int(np.sum(np.asarray(c.valid)))
        best = int(res.best)
        return {"score_s": score_s, "estimated_s": est, "compile_s": max(0.0, first - score_s),
                "score_s_per_action_ms": 1000 * score_s / a,
                "best_gain": float(res.gain[best]) if n_valid else None,
                "n_valid": n_valid, "candidates_s_per_action": cands.seconds_per_action(),
                "entropy": float(belief_mod.entropy(b))}

    records = run_trials(trials, fn, log, label="scale", progress=not args.no_progress)
    cols = ("score_s", "compile_s", "best_gain", "n_valid", "skipped")
    rows = [{"H": r["params"]["H"], "A": r["params"]["A"],
             **{k: r.get(k, "") if r.get(k) is not None else "" for k in cols}}
            for r in records]
    env = {"machine": platform.node(), "cpu_count": os.cpu_count(),
           "device": str(jax.devices()[0]), "jax": jax.__version__,
           "sizes": {k: getattr(args, k) for k in ("hypotheses", "candidates", "points",
                                                    "waypoints", "prior_chains",
                                                    "prior_steps", "batch", "repeats",
                                                    "budget")},
           "measurement": args.measurement}
    table = format_table(rows)
    model = cost_model([(r["params"]["H"], r["params"]["A"], r["score_s"]) for r in records
                        if r.get("score_s") is not None])
    atomic_write_text(out / f"summary_{plat}.md",
                      f"# scale ({env['device']}, jax {env['jax']}, {env['machine']}, "
                      f"{env['cpu_count']} CPUs)\n\nsizes {env['sizes']}\n\nscore_s: median "
                      "scoring time of one planning step (s); best_gain: expected gain of the "
                      "chosen action (nats)\n\n" + table + "\n\ncost model (least squares over the "
                      f"sizes measured): {model['text']}\n")
    atomic_write_json(out / f"summary_{plat}.json", {"environment": env, "rows": rows,
                                                      "cost_model": model})
    if not args.no_figures:
        _plot(out / f"scale_{plat}.png", records, title=f"scale on {env['device']}")
    print(table)
    print(f"wrote {out}/trials_{plat}.jsonl, summary_{plat}.md/.json")
    return 0


def cost_model(measured: list[tuple[int, int, float]]) -> dict[str, Any]:
    """Least-squares fits of the scoring time (s) over the sizes measured ``(H, A, seconds)``:
    ``t = a + b A H`` and ``t = a + c A + b A H`` (a per-action part: the sweep's fields),
    each with its largest relative error; ``text`` states both."""
    if len(measured) < 3:
        return {"text": "fewer than 3 sizes measured: no fit", "sizes": len(measured)}
    h, a, t = (np.asarray(v, np.float64) for v in zip(*measured, strict=True))
    out: dict[str, Any] = {"sizes": len(measured)}
    for name, cols in (("a+b*A*H", [np.ones_like(t), a * h]),
                       ("a+c*A+b*A*H", [np.ones_like(t), a, a * h])):
        x = np.stack(cols, axis=1)
        coef = np.linalg.lstsq(x, t, rcond=None)[0]
        rel = np.abs(x @ coef - t) / t
        out[name] = {"coef": dict(zip(("a", "b") if len(cols) == 2 else ("a", "c", "b"),
                                      coef.tolist(), strict=True)),
                     "max_rel_err": float(rel.max())}
    f2, f3 = out["a+b*A*H"], out["a+c*A+b*A*H"]
    out["text"] = (f"t = {f2['coef']['a']:.3g} s + {f2['coef']['b']:.3g} s x A H (largest "
                   f"relative error {f2['max_rel_err']:.0%}); t = {f3['coef']['a']:.3g} s + "
                   f"{f3['coef']['c']:.3g} s x A + {f3['coef']['b']:.3g} s x A H (largest "
                   f"relative error {f3['max_rel_err']:.0%})")
    return out


def _estimate(measured: list[tuple[int, int, float]], h: int, a: int) -> float:
    """Predicted scoring time (s) of ``(H=h, A=a)``: ``A * (alpha + beta * H)`` fitted to the
    per-action times measured (1.2 x for safety), 0 before any measurement.

    The scorer maps over actions (time linear in ``A``); each action pays a fixed part (its
    sweep's fields over the grid) and a part linear in ``H`` (the gathers), so ``H`` is
    extrapolated linearly from the per-action times; with one ``H`` measured, the per-action
    time is taken as proportional to ``H`` above it (an upper bound).
    """
    if not measured:
        return 0.0
    hs = np.asarray([m[0] for m in measured], np.float64)
    per = np.asarray([m[2] / m[1] for m in measured], np.float64)
    if np.unique(hs).size >= 2:
        beta, alpha = np.polyfit(hs, per, 1)
        beta = max(float(beta), 0.0)
        alpha = max(float(np.mean(per - beta * hs)), 0.0)
        pred = alpha + beta * h
    else:
        pred = float(per.max()) * max(1.0, h / float(hs.max()))
    return 1.2 * a * pred


def _plot(path: pathlib.Path, records: list[dict], *, title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from nbpe.io import atomic_write_bytes

    done = [r for r in records if r.get("score_s") is not None]
    fig = Figure(figsize=(11, 4))
    ax1, ax2 = fig.subplots(1, 2)
    for h in sorted({r["params"]["H"] for r in done}):
        rs = sorted((r for r in done if r["params"]["H"] == h), key=lambda r: r["params"]["A"])
        a = [r["params"]["A"] for r in rs]
        ax1.loglog(a, [r["score_s"] for r in rs], "o-", label=f"H={h}")
        g = [r["best_gain"] if r["best_gain"] is not None else math.nan for r in rs]
        ax2.semilogx(a, g, "o-", label=f"H={h}")
    ax1.set_xlabel("candidate actions A")
    ax1.set_ylabel("scoring time per planning step (s)")
    ax2.set_xlabel("candidate actions A")
    ax2.set_ylabel("expected gain of the chosen action (nats)")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


if __name__ == "__main__":
    sys.exit(main())
