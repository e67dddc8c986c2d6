"""Calibrate the stopping thresholds (wrench offset, eq. 11; joint offset, eq. 10) in MJX.

The paper set both by hand; here they are chosen from physics. On the default scene (the mug),
``N`` (action, object pose) pairs - candidate actions from ``nbpe.actions`` around poses of the
object upright on the table with random yaw - are rolled out once in MJX with both rules
disabled and with measurement noise on (F/T noise and joint noise ``sigma_q``, so thresholds
that noise alone crosses show up as false stops). That records, per waypoint, the largest wrench
and joint offsets, whether the robot touches the object, and how far the object has moved.
For every threshold pair of the grid the stop waypoint is then the first whose offsets cross a
threshold, and

- ``false_stop``: fraction of pairs that stop before any robot-object contact (noise, or
  contact-free dynamics);
- ``stop_on_contact``: among pairs with contact, fraction that stop within ``--window``
  waypoints after the first contact;
- ``disp_ok``: among pairs with contact, fraction whose object displacement at the stop is
  within ``--max-disp-mm`` and ``--max-angle-deg`` (read from the no-stop rollout at the end of
  the stop waypoint: an upper bound on the motion up to the detection; the robot's braking
  after it is checked by the confirmation run below).

Chosen: the pair with ``false_stop <= --max-false`` and ``disp_ok >= --min-disp-ok`` that
maximises ``stop_on_contact`` (ties: smaller mean displacement, then the larger wrench threshold,
for margin over F/T noise and unmodelled loads, and the smaller q_thres, keeping the joint rule
as sensitive as the joint noise allows). The chosen values are confirmed by a second MJX run
with the stopping rule on. The sweep table is saved as JSON and markdown.

    python experiments/calibrate_thresholds.py --pairs 48 --candidates 64     # CPU, small
    python experiments/calibrate_thresholds.py --pairs 2048 --batch 512       # GPU

Writes ``experiments/results/calibrate_thresholds_<platform>.{json,md}`` (or ``--out`` stem).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time

# No process-wide XLA flags here: the CPU-only compile options MJX needs are applied per compile
# by nbpe.execute.make_mjx_rollout, and only on the CPU backend (jaxlib 0.11 on a GPU machine
# rejects CPU flags in XLA_FLAGS at start).
import jax

# MJX programs take minutes to compile: keep them across runs (the tests' cache folder).
from nbpe.compile_cache import enable_compile_cache  # noqa: E402

enable_compile_cache(min_compile_secs=1.0)
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from validate_stop_model import build_problem, draw_pairs, machine_info  # noqa: E402

from nbpe import actions, execute  # noqa: E402
from nbpe.io import atomic_write_json, atomic_write_text  # noqa: E402
from nbpe.scene import Scene  # noqa: E402

WRENCH_GRID = (0.5, 1.0, 1.5, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0)  # N
Q_GRID = (3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 15.0, 25.0)  # multiples of sigma_q


def first_crossing(w: np.ndarray, q: np.ndarray, wt: float, qt: float) -> np.ndarray:
    """``[N]`` first waypoint whose offsets cross ``wt`` or ``qt`` (``T`` = none)."""
    hit = (np.nan_to_num(w, nan=-np.inf) > wt) | (np.nan_to_num(q, nan=-np.inf) > qt)
    return np.where(hit.any(axis=1), np.argmax(hit, axis=1), w.shape[1])


def sweep_table(res: execute.MjxRolloutResult, *, window: int, max_disp: float,
                max_angle: float, wrench_grid=WRENCH_GRID, q_grid=Q_GRID) -> list[dict]:
    """One row per threshold pair from a no-stop rollout (see the module docstring)."""
    w, q = np.asarray(res.wrench_offset), np.asarray(res.joint_offset)
    contact = np.asarray(res.contact)
    dp, da = np.asarray(res.disp_pos), np.asarray(res.disp_angle)
    n, t_n = w.shape
    first = np.where(contact.any(axis=1), np.argmax(contact, axis=1), t_n)
    touched = first < t_n
    rows = []
    for wt in wrench_grid:
        for qt in q_grid:
            stop = first_crossing(w, q, wt, qt)
            at = np.minimum(stop, t_n - 1)
            pos, ang = dp[np.arange(n), at], da[np.arange(n), at]
            ok = (pos <= max_disp) & (ang <= max_angle)
            prompt = touched & (stop >= first) & (stop <= first + window)
            false = stop < first
            rows.append(dict(
                wrench_threshold=wt, q_thres=qt, false_stop=float(false.mean()),
                stop_on_contact=float(prompt[touched].mean()) if touched.any() else float("nan"),
                disp_ok=float(ok[touched].mean()) if touched.any() else float("nan"),
                disp_mm_mean=float(pos[touched].mean() * 1e3) if touched.any() else 0.0,
                disp_mm_max=float(pos[touched].max() * 1e3) if touched.any() else 0.0,
                angle_deg_max=float(np.degrees(ang[touched].max())) if touched.any() else 0.0,
                by_joint_offset=float(((q[np.arange(n), at] > qt) & (stop < t_n))[
                    touched].mean()) if touched.any() else 0.0))
    return rows


def choose(rows: list[dict], *, max_false: float, min_disp_ok: float) -> dict | None:
    ok = [r for r in rows if r["false_stop"] <= max_false and r["disp_ok"] >= min_disp_ok]
    if not ok:
        return None
    # Ties: the larger wrench threshold (margin over F/T noise and unmodelled loads) and the
    # smaller q_thres (the joint rule kept as sensitive as the joint noise allows).
    return min(ok, key=lambda r: (-r["stop_on_contact"], round(r["disp_mm_mean"], 2),
                                  -r["wrench_threshold"], r["q_thres"]))


def markdown(rows: list[dict], chosen: dict | None, meta: dict) -> str:
    lines = [
        "# Stopping-threshold calibration (MJX)", "",
        f"Scene object `{meta['object']}`, {meta['pairs']} (action, pose) pairs, "
        f"{meta['pairs_with_contact']} with robot-object contact; T = {meta['waypoints']}, "
        f"{meta['substeps']} substeps; sigma_q = {meta['joint_sigma']} rad, F/T noise "
        f"{meta['ft_noise_force']} N / {meta['ft_noise_torque']} N*m, joint noise "
        f"{meta['joint_noise']} rad; displacement bound {meta['max_disp_mm']} mm / "
        f"{meta['max_angle_deg']} deg; device {meta['device']}.", "",
        "| wrench thr (N) | q_thres | false stop | stop on contact | disp ok | disp mean (mm) | "
        "disp max (mm) | by joint offset |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        mark = " **(chosen)**" if chosen is r else ""
        lines.append(f"| {r['wrench_threshold']:g}{mark} | {r['q_thres']:g} | "
                     f"{r['false_stop']:.3f} | {r['stop_on_contact']:.3f} | {r['disp_ok']:.3f} | "
                     f"{r['disp_mm_mean']:.2f} | {r['disp_mm_max']:.2f} | "
                     f"{r['by_joint_offset']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=48, help="(action, pose) pairs N")
    ap.add_argument("--poses", type=int, default=8, help="object poses (random yaw)")
    ap.add_argument("--candidates", type=int, default=64, help="candidates sampled (valid kept)")
    ap.add_argument("--waypoints", type=int, default=32)
    ap.add_argument("--object", default="mug")
    ap.add_argument("--substeps", type=int, default=execute.ExecConfig.substeps)
    ap.add_argument("--ft-noise-force", type=float, default=0.05, help="N per axis")
    ap.add_argument("--ft-noise-torque", type=float, default=0.0025, help="N*m per axis")
    ap.add_argument("--joint-sigma", type=float, default=execute.ExecConfig.joint_sigma,
                    help="sigma_q = joint noise (rad)")
    ap.add_argument("--max-disp-mm", type=float, default=5.0)
    ap.add_argument("--max-angle-deg", type=float, default=3.0)
    ap.add_argument("--max-false", type=float, default=0.01)
    ap.add_argument("--min-disp-ok", type=float, default=0.95)
    ap.add_argument("--window", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--devices", type=int, default=1)
    ap.add_argument("--xy-noise", type=float, default=0.01, help="pose xy noise (m)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=pathlib.Path, default=None, help="output path stem")
    args = ap.parse_args(argv)
    for name in ("pairs", "poses", "candidates", "substeps", "batch", "devices"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1")
    if args.devices > jax.local_device_count():
        ap.error(f"--devices {args.devices} but only {jax.local_device_count()} local devices")

    base = execute.ExecConfig(substeps=args.substeps, joint_sigma=args.joint_sigma,
                              ft_noise_force=args.ft_noise_force,
                              ft_noise_torque=args.ft_noise_torque,
                              joint_noise=args.joint_sigma)
    scene = Scene(object=args.object)
    t0 = time.perf_counter()
    prob = build_problem(scene, base, n_hypotheses=args.poses, n_candidates=args.candidates,
                         n_waypoints=args.waypoints, xy_noise=args.xy_noise, seed=args.seed)
    a_n = int(np.shape(prob.actions.q_arm)[0])
    pairs = draw_pairs(a_n, args.poses, args.pairs, args.seed)
    rollout = execute.make_mjx_rollout(prob.model, prob.params, base, batch_size=args.batch,
                                       devices=jax.local_devices()[:args.devices])
    key = jax.random.PRNGKey(args.seed)
    k_sweep, k_confirm = jax.random.split(key)
    poses = prob.poses[pairs[:, 1]]
    free = rollout(prob.actions, pairs[:, 0], poses, wrench_threshold=np.inf, q_thres=np.inf,
                   key=k_sweep)
    sweep_stats = dict(rollout.stats)
    rows = sweep_table(free, window=args.window, max_disp=args.max_disp_mm * 1e-3,
                       max_angle=np.radians(args.max_angle_deg))
    chosen = choose(rows, max_false=args.max_false, min_disp_ok=args.min_disp_ok)
    contact = np.asarray(free.contact).any(axis=1)

    confirm = None
    if chosen is not None:
        res = rollout(prob.actions, pairs[:, 0], poses,
                      wrench_threshold=chosen["wrench_threshold"], q_thres=chosen["q_thres"],
                      key=k_confirm)
        t_n = args.waypoints
        first = np.where(contact, np.argmax(np.asarray(free.contact), axis=1), t_n)
        stop = np.asarray(res.stop_time)
        pos, ang = np.asarray(res.disp_pos_at_stop), np.asarray(res.disp_angle_at_stop)
        bound = (pos <= args.max_disp_mm * 1e-3) & (ang <= np.radians(args.max_angle_deg))
        confirm = dict(
            false_stop=float((stop < first).mean()),
            stop_on_contact=float(((stop >= first) & (stop <= first + args.window))[
                contact].mean()) if contact.any() else float("nan"),
            stopped_with_contact=float((stop < t_n)[contact].mean()) if contact.any() else
            float("nan"),
            disp_ok=float(bound[contact].mean()) if contact.any() else float("nan"),
            disp_mm_mean=float(pos[contact].mean() * 1e3) if contact.any() else 0.0,
            disp_mm_max=float(pos[contact].max() * 1e3) if contact.any() else 0.0,
            angle_deg_max=float(np.degrees(ang[contact].max())) if contact.any() else 0.0,
            reasons={r: int((np.asarray(res.reason) == i).sum())
                     for i, r in enumerate(execute.REASONS)},
            nonfinite=int((~np.asarray(res.finite)).sum()))
    total_s = time.perf_counter() - t0

    info = machine_info()
    meta = dict(object=args.object, pairs=len(pairs), pairs_with_contact=int(contact.sum()),
                waypoints=args.waypoints, substeps=args.substeps, joint_sigma=args.joint_sigma,
                ft_noise_force=args.ft_noise_force, ft_noise_torque=args.ft_noise_torque,
                joint_noise=args.joint_sigma, max_disp_mm=args.max_disp_mm,
                max_angle_deg=args.max_angle_deg, device=info["device"])
    print(f"device {jax.devices()[0]}  pairs {len(pairs)} ({int(contact.sum())} with contact)  "
          f"actions {a_n}  T {args.waypoints}  {sweep_stats['steps_per_s']:.3g} physics steps/s")
    print(f"{'wrench':>7}{'q_thr':>7}{'false':>7}{'stop@c':>8}{'dispok':>8}{'mean mm':>9}"
          f"{'max mm':>8}{'by q':>6}")
    for r in rows:
        print(f"{r['wrench_threshold']:>7g}{r['q_thres']:>7g}{r['false_stop']:>7.3f}"
              f"{r['stop_on_contact']:>8.3f}{r['disp_ok']:>8.3f}{r['disp_mm_mean']:>9.2f}"
              f"{r['disp_mm_max']:>8.2f}{r['by_joint_offset']:>6.2f}")
    if chosen is None:
        print("no threshold pair meets the constraints; relax --max-false / --min-disp-ok")
    else:
        print(f"chosen: wrench_threshold = {chosen['wrench_threshold']:g} N, q_thres = "
              f"{chosen['q_thres']:g} (sigma_q = {args.joint_sigma} rad)")
        print("confirmation run (stopping on):", confirm)

    stem = args.out or (pathlib.Path(__file__).resolve().parent / "results" /
                        f"calibrate_thresholds_{jax.devices()[0].platform}")
    atomic_write_json(stem.with_suffix(".json"), dict(
        **info, meta=meta, config=dataclasses.asdict(base), window=args.window,
        constraints=dict(max_false=args.max_false, min_disp_ok=args.min_disp_ok),
        primitives={p: int((np.asarray(prob.actions.primitive)[pairs[:, 0]] == i).sum())
                    for i, p in enumerate(actions.PRIMITIVES)},
        rollout=sweep_stats, total_s=total_s, table=rows, chosen=chosen, confirmation=confirm))
    atomic_write_text(stem.with_suffix(".md"), markdown(rows, chosen, meta))
    print(f"wrote {stem.with_suffix('.json')} and .md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
