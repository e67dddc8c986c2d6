"""Micro-benchmark of the scorer's stages on one chunk of actions, with candidate rewrites.

On the inputs of ``bench_gain.py`` (same sizes and generators), one chunk of ``C`` actions
(the scorer's default chunk on accelerators, 32) is taken through the real fields and row
gathers once; the gathered first times ``[H, P, C, NF]`` are then kept on the device and each
stage, or a rewrite of it, is timed alone on them (median of ``--repeats`` calls of one
compiled program) and scaled to ``A`` actions (``A / C`` chunks):

  * ``fields``: the chunk's fields (raster + scatter-min), ``gather``: fields + the row gather;
  * ``first_contacts``: the min over the points of ``t P + p`` keys (``_first_contacts``);
  * ``deflection_*``: eq. 12's joint offsets and the first threshold crossing per hypothesis
    from the first contacts: ``ref`` (the scorer's batched matmul, float32 ``HIGHEST``),
    ``tf32x3`` (``GainConfig.deflection_precision``), ``unrolled`` (the same sums as one
    elementwise loop over links and force components, no matmul and no ``[T, H, 3 L]``
    operand), ``norm_fused`` (``unrolled`` with the squared norm in the same fusion) and
    ``pallas_<B>`` (one Pallas kernel per action and block of ``B`` hypotheses that builds the
    force vector in registers; interpreted on CPU);
  * ``loglik_*``: the free-space log-likelihood of every outcome: ``ref`` (scatter-add into
    time bins + cumulative sum) and ``dense`` (a masked sum per outcome).

Each rewrite's output is compared with the reference on the same chunk (stop times equal, or
the count that differ; log-likelihoods' largest difference).

    python experiments/bench_stop.py --actions 4096 --hypotheses 1024 --timesteps 64 --grid 96

Writes JSON to ``experiments/results/bench_stop_<platform>.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import pathlib
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import bench_gain as bg  # noqa: E402

from nbpe import gain as gm  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402
from nbpe.occupancy import GridSpec, SensorModel, logit  # noqa: E402

_HI = jax.lax.Precision.HIGHEST


def _private(name: str):
    """A private helper of the scorer, from ``nbpe.gain`` or (once it is a package) one of its
    modules."""
    for mod in (gm, *(getattr(gm, m, None) for m in ("raster", "measurement", "stop"))):
        if mod is not None and hasattr(mod, name):
            return getattr(mod, name)
    raise AttributeError(f"nbpe.gain has no {name}")


def _timed(fn, repeats: int) -> float:
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _gain_matrix(sweep, q_weights: jax.Array) -> jax.Array:
    """``[T, L, 3, NJ]`` ``sqrt(M) C J_l(t)^T`` (as the scorer builds it)."""
    comp = jnp.asarray(sweep.compliance, jnp.float32)
    jac = jnp.asarray(sweep.contact_jac, jnp.float32)
    k = jnp.einsum("jk,tlmk->tlmj", comp, jac, precision=_HI)
    return k * jnp.sqrt(jnp.maximum(q_weights, 0.0))


def deflection_unrolled(t_link, n_l, sweep, q_weights, q_thres: float, *, fuse_norm: bool):
    """``[H]`` first t with ``||dq(t)||_M > q_thres``; ``dq[t, h] = sum_l [t_l <= t]
    sum_m n_l[h, m] K[t, l, m]`` as one elementwise expression (no matmul)."""
    k = _gain_matrix(sweep, q_weights)  # [T, L, 3, NJ]
    t_n, l_n = k.shape[0], k.shape[1]
    ts = jnp.arange(t_n)[:, None, None]  # [T, 1, 1]
    dq = jnp.zeros((t_n, t_link.shape[0], k.shape[3]), jnp.float32)
    for lk in range(l_n):
        on = t_link[None, :, lk, None] <= ts  # [T, H, 1]
        a = (n_l[None, :, lk, 0, None] * k[:, None, lk, 0] + n_l[None, :, lk, 1, None]
             * k[:, None, lk, 1] + n_l[None, :, lk, 2, None] * k[:, None, lk, 2])
        dq = dq + jnp.where(on, a, 0.0)
    if not fuse_norm:
        dq = jax.lax.optimization_barrier(dq)
    exceed = jnp.sum(dq * dq, axis=-1) > q_thres**2
    return jnp.where(jnp.any(exceed, axis=0), jnp.argmax(exceed, axis=0), t_n).astype(jnp.int32)


def deflection_pallas(t_link, n_l, sweeps, q_weights, q_thres: float, *, block: int = 128,
                      interpret: bool = False):
    """``[C, H]`` the deflection stop of ``C`` actions by ``nbpe.gain.stop_kernel``."""
    from nbpe.gain.stop_kernel import deflection_stops

    k = jax.vmap(lambda sw: _gain_matrix(sw, q_weights))(sweeps)  # [C, T, L, 3, NJ]
    return deflection_stops(t_link, n_l, k, q_thres, block=block, interpret=interpret)


def loglik_dense(f_all, llr, t_n: int):
    """``[H, T + 1]``: ``sum_p [f < tau] llr`` per outcome by a masked sum."""
    taus = jnp.arange(t_n + 1, dtype=jnp.int32)
    f = f_all.astype(jnp.int32)
    return jnp.sum(jnp.where(f[:, None, :] < taus[None, :, None], llr[:, None, :], 0.0),
                   axis=2)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--actions", type=int, default=4096)
    ap.add_argument("--hypotheses", type=int, default=1024)
    ap.add_argument("--points", type=int, default=500)
    ap.add_argument("--timesteps", type=int, default=64)
    ap.add_argument("--grid", type=int, default=96)
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--links", type=int, default=15)
    ap.add_argument("--joints", type=int, default=19)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    n, cell, c_n, t_n = args.grid, 0.005, args.chunk, args.timesteps
    half = (n // 2) * cell
    spec = GridSpec(lower=(-half, -half, -4 * cell), cell=cell, shape=(n, n, n))
    belief = bg.make_belief(spec, args.hypotheses, args.points, rng)
    centres_z = np.asarray(spec.cell_centers())[:, 2]
    log_odds = jnp.asarray(np.where(centres_z > 0.14, float(logit(0.3)), 0.0), jnp.float32)
    acts = bg.make_actions(c_n, t_n, 89, args.links, args.joints, rng)
    classes = gm.radius_classes_for(acts["radii"][0], (0.01,))
    config = gm.GainConfig(q_thres=3.0, sensor=SensorModel(), max_radius=0.02,
                           radius_classes=classes, keep_stop_time=True)
    q_weights = jnp.full(args.joints, 1.0 / 0.05**2, jnp.float32)
    region, origin = _private("_belief_region")(belief.cells, spec)
    ctx = _private("_context")(belief, log_odds, q_weights, spec, config, region,
                               jnp.asarray(origin))
    sweeps = jax.tree.map(jnp.asarray, bg.sweep_fn(acts))
    scale = args.actions / c_n

    @jax.jit
    def fields(sw):
        return jax.vmap(lambda s: _private("_fields")(s, spec, config, region=region,
                                             origin=ctx.origin))(sw)

    @jax.jit
    def gather(sw):
        return _private("_point_times_chunk")(ctx, sw, spec, config, region)

    times = jax.block_until_ready(gather(sweeps))  # [H, P, C, NF]
    fc = jax.jit(lambda tm: _private("_first_contacts")(tm, ctx.normals, t_n))
    t_rigid, t_link, n_l = jax.block_until_ready(fc(times))

    def defl(precision: str):
        cfg = gm.GainConfig(q_thres=3.0, deflection_precision=precision)
        return jax.jit(lambda tl, nl, sw: jax.vmap(_private("_deflection_stop"),
                                                   in_axes=(1, 1, 0, None, None))(
            tl, nl, sw, ctx.q_weights, cfg))

    def defl_new(fuse: bool):
        return jax.jit(lambda tl, nl, sw: jax.vmap(
            lambda a, b, s: deflection_unrolled(a, b, s, ctx.q_weights, 3.0, fuse_norm=fuse),
            in_axes=(1, 1, 0))(tl, nl, sw))

    free = _private("_free_times")(times, config)  # [H, P, C]
    ll_ref = jax.jit(lambda f: jax.vmap(lambda x: _private("_swept_loglik")(x, ctx.llr, t_n),
                                        in_axes=2)(f))
    ll_dense = jax.jit(lambda f: jax.vmap(lambda x: loglik_dense(x, ctx.llr, t_n),
                                          in_axes=2)(f))
    stop_chunk = _private("_stop_times_chunk")
    stop_ref = jax.jit(lambda tm, sw: stop_chunk(tm, ctx.normals, sw, ctx.q_weights, config))

    res: dict[str, float] = {}
    res["fields"] = _timed(lambda: fields(sweeps), args.repeats)
    res["gather"] = _timed(lambda: gather(sweeps), args.repeats)
    res["first_contacts"] = _timed(lambda: fc(times), args.repeats)
    variants = {"deflection_ref": defl("float32"), "deflection_tf32x3": defl("tf32x3"),
                "deflection_unrolled": defl_new(False),
                "deflection_norm_fused": defl_new(True)}
    interp = jax.default_backend() == "cpu"
    for blk in (64, 128):
        variants[f"deflection_pallas_{blk}"] = jax.jit(
            lambda tl, nl, sw, blk=blk: deflection_pallas(tl, nl, sw, ctx.q_weights, 3.0,
                                                          block=blk, interpret=interp))
    ref_q = np.asarray(variants["deflection_ref"](t_link, n_l, sweeps))
    checks: dict[str, object] = {"deflection_stops_never": float(np.mean(ref_q == t_n))}
    for name, fn in variants.items():
        try:
            res[name] = _timed(lambda fn=fn: fn(t_link, n_l, sweeps), args.repeats)
            q = np.asarray(fn(t_link, n_l, sweeps))
        except Exception as e:  # a rewrite that does not lower here is reported, not fatal
            checks[name + "_error"] = f"{type(e).__name__}: {str(e)[:400]}"
            print(name, "failed:", checks[name + "_error"])
            continue
        q = q.T if q.shape != ref_q.shape else q
        checks[name + "_differ"] = int(np.sum(q != ref_q))
    res["stop_ref"] = _timed(lambda: stop_ref(times, sweeps), args.repeats)
    res["loglik_ref"] = _timed(lambda: ll_ref(free), args.repeats)
    res["loglik_dense"] = _timed(lambda: ll_dense(free), args.repeats)
    a, b = np.asarray(ll_ref(free)), np.asarray(ll_dense(free))
    checks["loglik_dense_max_abs_diff"] = float(np.max(np.abs(a - b)))
    checks["loglik_max_abs"] = float(np.max(np.abs(a)))
    dev = jax.devices()[0]
    out = dict(benchmark="bench_stop", device=dict(platform=dev.platform, kind=dev.device_kind),
               jax=jax.__version__, machine=platform.node(),
               sizes=dict(A=args.actions, H=args.hypotheses, P=args.points, T=t_n, C=c_n,
                          L=args.links, NJ=args.joints, grid=n),
               chunk_s=res, scaled_to_A_s={k: v * scale for k, v in res.items()},
               checks=checks)
    for k, v in res.items():
        print(f"{k:<26}{v * 1e3:9.3f} ms/chunk {v * scale * 1e3:10.2f} ms at A={args.actions}")
    print(checks)
    path = args.out or (pathlib.Path(__file__).resolve().parent / "results" /
                        f"bench_stop_{dev.platform}.json")
    atomic_write_json(path, out)
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    main()
