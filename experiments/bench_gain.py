"""Benchmark: scoring candidate actions by expected information gain (``nbpe.gain``).

Synthetic but realistic inputs: a mug-sized object (cylinder with a handle, 95 %-scaled model
points) with ``H`` pose hypotheses clustered within a few cm and any yaw, in an ``n^3`` grid of
5 mm cells, and a robot of ``S`` spheres (radius 1-2 cm: arm and palm rigid, ``L`` compliant
finger links) translating along ``A`` straight paths of ``T`` steps through the cluster from
random directions of the upper hemisphere.

Reported, on whatever device JAX picks:
  * scoring time per planning step (median of repeats after compilation) and the compile time
    (trace + lowering + XLA compile, from ``jax.monitoring``);
  * a naive baseline on the same inputs: every hypothesis' model points against every robot
    sphere at every timestep (``GainConfig(occupancy="direct")``), timed on a subset of the
    actions and scaled to ``A``; it must give the same stop times; the speed-up;
  * the device's random-gather rate (``A*H*P`` random int32 indices into a ``[G]`` int8 array
    and into ``[G, NF]`` rows, as the scorer reads them) and the fraction of it the scorer
    reaches (one row per model point per action);
  * optionally (``--breakdown``) cumulative stage times: fields only, + gathers, full.

    python experiments/bench_gain.py                       # CPU target: A=256 H=512 P=500 T=32
    python experiments/bench_gain.py --actions 4096 --hypotheses 1024 --timesteps 64  # GPU
    python experiments/bench_gain.py --devices 4           # shard A over 4 local devices

With ``--devices N`` on a CPU-only machine, N host devices are forced (``XLA_FLAGS``) before JAX
starts. Prints a table and writes JSON (machine, device, versions, sizes, timings) to
``experiments/results/bench_gain_<platform>[_<N>dev].json`` (or ``--out``).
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


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actions", type=int, default=256, help="candidate actions A")
    ap.add_argument("--hypotheses", type=int, default=512, help="pose hypotheses H")
    ap.add_argument("--points", type=int, default=500, help="model points P")
    ap.add_argument("--timesteps", type=int, default=32, help="timesteps per action T")
    ap.add_argument("--grid", type=int, default=64, help="cells per axis (n^3 grid)")
    ap.add_argument("--cell", type=float, default=0.005, help="cell edge (m)")
    ap.add_argument("--spheres", type=int, default=89, help="robot spheres S")
    ap.add_argument("--links", type=int, default=15, help="compliant links L")
    ap.add_argument("--joints", type=int, default=19, help="hand joints NJ")
    ap.add_argument("--chunk", type=int, default=None,
                    help="actions per chunk (default: 1 on CPU, 32 on accelerators)")
    ap.add_argument("--devices", type=int, default=1, help="shard actions over N local devices")
    ap.add_argument("--measurement", default="free_space",
                    choices=["free_space", "free_space_and_contact"])
    ap.add_argument("--field-dtype", default="int8", choices=["int8", "int16", "int32"])
    ap.add_argument("--small-radius", type=float, default=0.01,
                    help="radius class for the small spheres (m; GainConfig.radius_classes via "
                         "radius_classes_for); 0: one 2 cm stencil for all")
    ap.add_argument("--region", default="belief", choices=["belief", "grid"],
                    help="cells the fields cover (GainConfig.region)")
    ap.add_argument("--deflection-precision", default="float32", choices=["float32", "tf32x3"],
                    help="matmul algorithm of the deflection on accelerators")
    ap.add_argument("--deflection-kernel", default="matmul", choices=["matmul", "pallas"],
                    help="the deflection stop on NVIDIA GPUs (GainConfig.deflection_kernel)")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats (median)")
    ap.add_argument("--naive-actions", type=int, default=4,
                    help="actions the naive baseline is timed on (0: skip it)")
    ap.add_argument("--breakdown", action="store_true", help="also time cumulative stages")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=None, help="JSON output path")
    args = ap.parse_args(argv)
    for name in ("actions", "hypotheses", "points", "timesteps", "grid", "spheres", "joints",
                 "devices", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be at least 1")
    if args.links < 0 or args.naive_actions < 0:
        ap.error("--links and --naive-actions must be >= 0")
    if args.chunk is not None and args.chunk < 1:
        ap.error("--chunk must be at least 1")
    if not args.cell > 0:
        ap.error("--cell must be positive")
    return args


ARGS = _parse(None if __name__ == "__main__" else [])
if __name__ == "__main__" and ARGS.devices > 1:
    # Only affects the CPU backend: lets a CPU-only machine stand in for N devices. It must be
    # set before JAX initialises its backends.
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               f" --xla_force_host_platform_device_count={ARGS.devices}").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from _timing import CompileClock  # noqa: E402

from nbpe import gain as gm  # noqa: E402
from nbpe.belief import Belief  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402
from nbpe.occupancy import GridSpec, SensorModel, logit  # noqa: E402
from nbpe.types import Sweep  # noqa: E402

# --------------------------------------------------------------------------------------------
# Synthetic inputs
# --------------------------------------------------------------------------------------------


def mug_points(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points + outward normals on a mug: cylinder (r 4 cm, h 10 cm), bottom disc and a
    box handle at +x, by area; scaled to 95 % about the axis at mid-height (paper §IV)."""
    r, h = 0.04, 0.10
    a_side, a_bot, a_handle = 2 * np.pi * r * h, np.pi * r * r, 2 * (0.06 * 0.02 + 0.06 * 0.01)
    k = rng.choice(3, size=n, p=np.asarray([a_side, a_bot, a_handle]) / (a_side + a_bot +
                                                                        a_handle))
    phi = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, h, n)
    side = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    side_n = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], -1)
    rho = r * np.sqrt(rng.random(n))
    bot = np.stack([rho * np.cos(phi), rho * np.sin(phi), np.zeros(n)], -1)
    bot_n = np.tile([0.0, 0.0, -1.0], (n, 1))
    hz = rng.uniform(0.02, 0.08, n)
    hy = rng.choice([-0.01, 0.01], n)
    handle = np.stack([np.full(n, r + 0.02), hy, hz], -1)
    handle_n = np.stack([np.zeros(n), np.sign(hy), np.zeros(n)], -1)
    pts = np.where(k[:, None] == 0, side, np.where(k[:, None] == 1, bot, handle))
    nrm = np.where(k[:, None] == 0, side_n, np.where(k[:, None] == 1, bot_n, handle_n))
    centre = np.asarray([0.0, 0.0, h / 2])
    return centre + 0.95 * (pts - centre), nrm


def _rot_z_tilt(yaw: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """``[H, 3, 3]`` rotations: yaw about z, then a small tilt about x."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.stack([np.stack([c, -s, 0 * c], -1), np.stack([s, c, 0 * c], -1),
                   np.stack([0 * c, 0 * c, 1 + 0 * c], -1)], -2)
    ct, st = np.cos(tilt), np.sin(tilt)
    rx = np.stack([np.stack([1 + 0 * ct, 0 * ct, 0 * ct], -1), np.stack([0 * ct, ct, -st], -1),
                   np.stack([0 * ct, st, ct], -1)], -2)
    return rz @ rx


def make_belief(spec: GridSpec, h_n: int, p_n: int, rng: np.random.Generator) -> Belief:
    pts, nrm = mug_points(p_n, rng)
    rot = _rot_z_tilt(rng.uniform(0, 2 * np.pi, h_n), rng.normal(0, 0.05, h_n))
    pos = np.concatenate([rng.normal(0, 0.015, (h_n, 2)), np.zeros((h_n, 1))], -1)
    world = np.einsum("hij,pj->hpi", rot, pts) + pos[:, None]
    normals = np.einsum("hij,pj->hpi", rot, nrm)
    cells = np.asarray(spec.flat_index(jnp.asarray(world, jnp.float32)))
    # J(x) counts each cell once per hypothesis: keep the first point of each cell.
    order = np.argsort(cells, axis=1, kind="stable")
    srt = np.take_along_axis(cells, order, 1)
    dup = np.concatenate([np.zeros((h_n, 1), bool), srt[:, 1:] == srt[:, :-1]], 1)
    srt[dup] = -1
    cells = srt
    normals = np.take_along_axis(normals, order[..., None], 1)
    log_w = rng.normal(0, 1, h_n)
    log_w -= np.logaddexp.reduce(log_w)
    quat = np.zeros((h_n, 4))
    quat[:, 0] = 1.0
    return Belief(poses=jnp.asarray(np.concatenate([pos, quat], -1), jnp.float32),
                  log_w=jnp.asarray(log_w, jnp.float32), cells=jnp.asarray(cells, jnp.int32),
                  normals=jnp.asarray(normals, jnp.float32))


def make_actions(a_n: int, t_n: int, s_n: int, l_n: int, nj: int,
                 rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Sphere hands on straight paths, shaped like ``nbpe.robot``'s arm + SoftHand (89 spheres:
    24 rigid of 1.5-2 cm for palm and wrist, 65 compliant of 8-10 mm on 15 phalanges): a rigid
    palm + forearm and ``L`` compliant finger links ahead of it, all translating along the
    approach direction from 20 cm before to 8 cm past a target near the cluster."""
    n_fing = 0 if l_n == 0 else int(round(s_n * 65 / 89))
    n_rigid = s_n - n_fing
    # Local frame: approach along +x; palm spheres in the y-z plane behind the fingers.
    palm = np.stack([np.full(n_rigid, -0.06) - 0.02 * (np.arange(n_rigid) % 3),
                     np.linspace(-0.04, 0.04, n_rigid), np.tile([-0.01, 0.0, 0.01],
                                                                n_rigid)[:n_rigid]], -1)
    palm_r = rng.uniform(0.015, 0.02, n_rigid)
    links = np.arange(n_fing) % max(l_n, 1)
    fing = np.stack([-0.05 + 0.025 * (np.arange(n_fing) // max(l_n, 1)),
                     np.linspace(-0.04, 0.04, max(l_n, 1))[links], np.zeros(n_fing)], -1)
    fing_r = rng.uniform(0.008, 0.010, n_fing)
    local = np.concatenate([palm, fing])
    radii = np.concatenate([palm_r, fing_r]).astype(np.float32)
    rigid = np.concatenate([np.ones(n_rigid, bool), np.zeros(n_fing, bool)])
    link = np.concatenate([np.full(n_rigid, -1), links]).astype(np.int32)
    if l_n == 0:
        rigid[:] = True
        link[:] = -1
    # Approach directions: the upper hemisphere, pointing down/inwards at the cluster.
    d = rng.normal(size=(a_n, 3))
    d[:, 2] = -np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    up = np.where(np.abs(d[:, 2:3]) > 0.9, [[1.0, 0, 0]], [[0, 0, 1.0]])
    y = np.cross(up, d)
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    z = np.cross(d, y)
    rot = np.stack([d, y, z], -1)  # [A, 3, 3] local -> world
    target = np.concatenate([rng.normal(0, 0.03, (a_n, 2)), rng.uniform(0.02, 0.09,
                                                                       (a_n, 1))], -1)
    s = np.linspace(-0.20, 0.08, t_n)
    path = target[:, None] + s[None, :, None] * d[:, None]  # [A, T, 3]
    centers = path[:, :, None] + np.einsum("aij,sj->asi", rot, local)[:, None]
    jac = rng.normal(0, 0.03, (a_n, 1, l_n, 3, nj)) + rng.normal(0, 0.005, (a_n, t_n, l_n, 3,
                                                                             nj))
    b = rng.normal(size=(nj, nj))
    compliance = 0.5 * (b @ b.T / nj + 0.2 * np.eye(nj))
    return dict(centers=centers.astype(np.float32),
                radii=np.broadcast_to(radii, (a_n, s_n)).copy(),
                rigid=np.broadcast_to(rigid, (a_n, s_n)).copy(),
                link=np.broadcast_to(link, (a_n, s_n)).copy(),
                contact_jac=jac.astype(np.float32),
                compliance=np.broadcast_to(compliance, (a_n, nj, nj)).astype(np.float32))


def sweep_fn(a: dict) -> Sweep:
    return Sweep(**a)


# --------------------------------------------------------------------------------------------
# Timing helpers
# --------------------------------------------------------------------------------------------


def _timed(fn, repeats: int, cpu: list[float] | None = None) -> tuple[float, list[float]]:
    """Median wall time of ``fn`` over repeats; appends the process CPU times to ``cpu`` (all
    threads; on a shared machine the wall time also counts other programs' load)."""
    times = []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
        if cpu is not None:
            cpu.append(time.process_time() - c0)
    return statistics.median(times), times


def gather_rates(g: int, nf: int, n: int, repeats: int, seed: int) -> dict[str, float]:
    """Random gathers per second: ``n`` int32 indices into a ``[G]`` int8 array and into
    ``[G, NF]`` int8 rows, each reduced (min) so the output costs nothing."""
    key = jax.random.key(seed)
    k1, k2, k3 = jax.random.split(key, 3)
    idx = jax.random.randint(k1, (n,), 0, g, jnp.int32)
    flat = jax.random.randint(k2, (g,), 0, 100, jnp.int32).astype(jnp.int8)
    rows = jax.random.randint(k3, (g, nf), 0, 100, jnp.int32).astype(jnp.int8)
    f_elem = jax.jit(lambda i, f: jnp.min(f[i]))
    f_rows = jax.jit(lambda i, f: jnp.min(f[i], axis=0))
    jax.block_until_ready(f_elem(idx, flat))
    jax.block_until_ready(f_rows(idx, rows))
    t_e, _ = _timed(lambda: f_elem(idx, flat), repeats)
    t_r, _ = _timed(lambda: f_rows(idx, rows), repeats)
    return {"elements_per_s": n / t_e, "rows_per_s": n / t_r, "n": n}


# --------------------------------------------------------------------------------------------


def main(args: argparse.Namespace) -> dict:
    rng = np.random.default_rng(args.seed)
    n, cell = args.grid, args.cell
    half = (n // 2) * cell
    spec = GridSpec(lower=(-half, -half, -4 * cell), cell=cell, shape=(n, n, n))
    sensor = SensorModel()
    belief = make_belief(spec, args.hypotheses, args.points, rng)
    # Grid: unknown, except cells well above the cluster seen free by the camera.
    centres_z = np.asarray(spec.cell_centers())[:, 2]
    log_odds = jnp.asarray(np.where(centres_z > 0.14, float(logit(0.3)), 0.0), jnp.float32)
    actions_np = make_actions(args.actions, args.timesteps, args.spheres, args.links,
                              args.joints, rng)
    actions = jax.tree.map(jnp.asarray, actions_np)
    classes = (gm.radius_classes_for(actions_np["radii"][0], (args.small_radius,))
               if args.small_radius > 0 else ())
    config = gm.GainConfig(measurement=args.measurement, chunk_size=args.chunk, q_thres=3.0,
                           sensor=sensor, max_radius=0.02, field_dtype=args.field_dtype,
                           keep_stop_time=True, radius_classes=classes, region=args.region,
                           deflection_precision=args.deflection_precision,
                           deflection_kernel=args.deflection_kernel)
    q_weights = np.full(args.joints, 1.0 / 0.05**2, np.float32)  # sigma_q = 0.05 rad
    devices = jax.local_devices()[: args.devices]
    if len(devices) < args.devices:
        raise SystemExit(f"--devices {args.devices}: only {len(devices)} local devices")
    mesh_kw = {"devices": devices} if args.devices > 1 else {}

    clock = CompileClock()
    scorer = gm.make_scorer(spec, config, sweep_fn=sweep_fn, sweep_args=(), q_weights=q_weights,
                            **mesh_kw)
    clock.active = True
    t0 = time.perf_counter()
    res = jax.block_until_ready(scorer(belief, log_odds, actions))
    first_call = time.perf_counter() - t0
    clock.active = False
    load_before = os.getloadavg()
    step_cpu: list[float] = []
    step, step_all = _timed(lambda: scorer(belief, log_odds, actions).gain, args.repeats,
                            step_cpu)
    stop = np.asarray(res.stop_time)
    t_n = args.timesteps
    h_n, p_n, a_n = args.hypotheses, args.points, args.actions
    nf = 1 + args.links
    out = {
        "benchmark": "bench_gain",
        "machine": {"node": platform.node(), "processor": platform.processor(),
                    "machine": platform.machine(), "cpu_count": os.cpu_count(),
                    "python": platform.python_version()},
        "device": {"platform": devices[0].platform, "kind": devices[0].device_kind,
                   "count": len(devices)},
        "versions": {"jax": jax.__version__, "jaxlib": jax.lib.__version__
                     if hasattr(jax.lib, "__version__") else None, "numpy": np.__version__},
        "sizes": {"A": a_n, "H": h_n, "P": p_n, "T": t_n, "S": args.spheres, "L": args.links,
                  "NJ": args.joints, "grid": list(spec.shape), "cell_m": cell,
                  "chunk": config.chunk_size, "devices": args.devices,
                  "measurement": args.measurement, "field_dtype": args.field_dtype,
                  "region": args.region,
                  "region_cells": list(gm.raster._belief_region(belief.cells, spec)[0])
                  if args.region == "belief" else list(spec.shape),
                  "deflection_precision": args.deflection_precision,
                  "deflection_kernel": args.deflection_kernel,
                  "radius_classes": [list(c) for c in config.radius_classes]},
        "bytes_per_action": gm.bytes_per_action(
            spec, config, hypotheses=h_n, points=p_n, timesteps=t_n, spheres=args.spheres,
            links=args.links, joints=args.joints,
            region=gm.raster._belief_region(belief.cells, spec)[0] if args.region == "belief"
            else None),
        "raster_cells_per_step": int(sum(
            (b - a) * len(gm.raster._stencil(spec, r).cols) * gm.raster._stencil(spec, r).width
            for a, b, r in gm.raster._class_bounds(config, args.spheres))),
        "compile_s": clock.total,
        "first_call_s": first_call,
        "step_s": step,
        "step_all_s": step_all,
        "step_cpu_s": statistics.median(step_cpu),
        "load_average_1min": load_before[0],
        "per_action_ms": 1e3 * step / a_n,
        "stops": {"never": float(np.mean(stop == t_n)), "at_0": float(np.mean(stop == 0)),
                  "mean_gain": float(np.mean(np.asarray(res.gain))),
                  "max_gain": float(np.max(np.asarray(res.gain))),
                  "best": int(res.best)},
    }

    if args.breakdown:
        out["breakdown_s"] = breakdown(spec, config, belief, log_odds, actions, q_weights,
                                       args.repeats)

    if args.naive_actions:
        k = min(args.naive_actions, a_n)
        sub = jax.tree.map(lambda x: x[:k], actions)
        naive_cfg = dataclasses.replace(config, chunk_size=1, occupancy="direct")
        naive = gm.make_scorer(spec, naive_cfg, sweep_fn=sweep_fn, sweep_args=(),
                               q_weights=q_weights)
        nres = jax.block_until_ready(naive(belief, log_odds, sub))
        same = bool(np.array_equal(np.asarray(nres.stop_time), stop[:k]))
        gain_err = float(np.max(np.abs(np.asarray(nres.gain) - np.asarray(res.gain)[:k])))
        t_naive, _ = _timed(lambda: naive(belief, log_odds, sub).gain, max(1, args.repeats // 2))
        naive_step = t_naive * a_n / k
        out["naive"] = {"actions_timed": k, "time_s": t_naive, "step_s_scaled": naive_step,
                        "speedup": naive_step / step, "same_stop_times": same,
                        "max_gain_diff": gain_err}

    n_gather = min(a_n * h_n * p_n, 1 << 27)
    rates = gather_rates(spec.num_cells + 2, nf, n_gather, args.repeats, args.seed)
    achieved = a_n * h_n * p_n / step
    out["gather"] = {**rates, "scorer_rows_per_s": achieved,
                     "fraction_of_row_rate": achieved / rates["rows_per_s"],
                     "fraction_of_element_rate": achieved / rates["elements_per_s"]}
    _print_table(out)
    path = args.out or (pathlib.Path(__file__).resolve().parent / "results" /
                        (f"bench_gain_{devices[0].platform}" +
                         (f"_{args.devices}dev" if args.devices > 1 else "") + ".json"))
    atomic_write_json(path, out)
    print(f"wrote {path}")
    return out


def breakdown(spec, config, belief, log_odds, actions, q_weights, repeats) -> dict[str, float]:
    """Cumulative stage times over all actions, chunked as the scorer chunks them (one device):
    raster + scatter of the fields; + the per-point row gathers and their reductions; + the
    compliant deflection and stop times; the full scorer is ``step_s``."""
    chunk = config.chunk_size or (1 if jax.default_backend() == "cpu" else 32)
    a_n = jax.tree.leaves(actions)[0].shape[0]
    a_n -= a_n % chunk
    chunks = jax.tree.map(lambda x: x[:a_n].reshape(a_n // chunk, chunk, *x.shape[1:]), actions)
    region, origin = (gm.raster._belief_region(belief.cells, spec) if config.region == "belief"
                      else (None, np.zeros(3, np.int32)))
    ctx = gm.measurement._context(belief, log_odds, jnp.asarray(q_weights), spec, config, region,
                      jnp.asarray(origin))

    def fields_only(a):
        sw = jax.vmap(sweep_fn)(a)
        f = jax.vmap(lambda s: gm.raster._fields(s, spec, config, region=region,
                                          origin=ctx.origin))(sw)
        return jnp.min(f[:, :8])

    def gathers(a):
        pt = gm.measurement._point_times_chunk(ctx, jax.vmap(sweep_fn)(a), spec, config, region)
        return jnp.min(pt, axis=(0, 1)).sum() + jnp.min(pt, axis=3).sum()

    def stops(a):
        sw = jax.vmap(sweep_fn)(a)
        pt = gm.measurement._point_times_chunk(ctx, sw, spec, config, region)
        s, r = gm.stop._stop_times_chunk(pt, ctx.normals, sw, ctx.q_weights, config)
        return s.sum() + r.sum()

    out = {}
    for name, f in (("fields", fields_only), ("fields+gathers", gathers),
                    ("fields+gathers+stops", stops)):
        fn = jax.jit(lambda acts, f=f: jax.lax.map(f, acts))
        jax.block_until_ready(fn(chunks))
        out[name], _ = _timed(lambda fn=fn: fn(chunks), repeats)
    return out


def _print_table(out: dict) -> None:
    s = out["sizes"]
    rows = [
        ("device", f"{out['device']['kind']} x{out['device']['count']} "
                   f"({out['device']['platform']})"),
        ("sizes", f"A={s['A']} H={s['H']} P={s['P']} T={s['T']} S={s['S']} L={s['L']} "
                  f"NJ={s['NJ']} grid={'x'.join(map(str, s['grid']))} chunk={s['chunk']}"),
        ("compile (s)", f"{out['compile_s']:.2f}"),
        ("first call (s)", f"{out['first_call_s']:.2f}"),
        ("step (s, median)", f"{out['step_s']:.4f}"),
        ("step CPU time (s)", f"{out['step_cpu_s']:.4f} (load average "
                              f"{out['load_average_1min']:.1f})"),
        ("per action (ms)", f"{out['per_action_ms']:.3f}"),
        ("bytes/action (MB)", f"{out['bytes_per_action']['total'] / 2**20:.1f}"),
        ("stops: never / at 0", f"{out['stops']['never']:.2f} / {out['stops']['at_0']:.2f}"),
        ("gain mean / max", f"{out['stops']['mean_gain']:.4f} / {out['stops']['max_gain']:.4f}"),
    ]
    if "breakdown_s" in out:
        rows += [(f"  stage: {k} (s)", f"{v:.4f}") for k, v in out["breakdown_s"].items()]
    if "naive" in out:
        nv = out["naive"]
        rows += [("naive step (s, scaled)", f"{nv['step_s_scaled']:.3f} "
                                            f"(timed on {nv['actions_timed']} actions)"),
                 ("speed-up", f"{nv['speedup']:.1f}x"),
                 ("naive == fields", f"{nv['same_stop_times']} (max gain diff "
                                     f"{nv['max_gain_diff']:.1e})")]
    gt = out["gather"]
    rows += [("gather rate, int8 elems/s", f"{gt['elements_per_s']:.3e}"),
             ("gather rate, rows/s", f"{gt['rows_per_s']:.3e}"),
             ("scorer rows/s", f"{gt['scorer_rows_per_s']:.3e}"),
             ("  fraction of row rate", f"{gt['fraction_of_row_rate']:.2f}"),
             ("  fraction of elem rate", f"{gt['fraction_of_element_rate']:.2f}")]
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{w}}  {v}")


if __name__ == "__main__":
    main(ARGS)
