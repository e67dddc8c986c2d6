"""The stop model (eqs. 10-15): first contacts of the fields at a hypothesis' points and the
deflection of the compliant hand under unit contact forces.

**Stop model (eqs. 10-15).** With ``t_rigid(i) = min_p F_0[J_p(x_i)]`` (Gamma of eq. 13: any
rigid sphere overlapping the hypothesis' 95 %-scaled model points), ``t_l(i) = min_p
F_{1+l}[J_p(x_i)]`` and ``n_l(i)`` the table normal ``n(i, j)`` at the *first* point attaining
that minimum, link ``l`` is taken to press with a unit force along ``n_l`` from ``t_l`` on for
the rest of the path (approximation: the contact persists, its magnitude stays 1 N and the
object does not move; the outward normal is the direction in which the object pushes the
finger). The hand deflects by eq. 12 under that force,
``dq(t) = C sum_{l: t_l <= t} J_l(t)^T n_l`` with ``C = Sweep.compliance`` and
``J_l(t) = Sweep.contact_jac[t, l]``, and the joint offset of eq. 10 is
``dq_M(t) = ||dq(t)||_M`` with ``M = diag(q_weights)`` (``q_weights = 1 / sigma_q^2``). The
action stops at ``s(a, i) = min(t_rigid, first t with dq_M(t) > q_thres)``, or runs to the end
(``s = T``, "never"). Eq. 13 is deterministic per hypothesis, so eq. 14 is
``p(stop at tau) = sum_i w_i [s_i = tau]`` and eq. 15 is read as the survival function
``S(tau) = sum_i w_i [s_i > tau]`` (the paper's product over timesteps of per-step "not
stopped" probabilities reduces to this when each hypothesis stops deterministically; its
uniform prior ``1 / tau_max`` over timesteps cancels in the normalisation).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

from nbpe.gain.checks import _sweep_sizes
from nbpe.gain.config import GainConfig
from nbpe.gain.stop_kernel import deflection_stops
from nbpe.types import Sweep

Array = jax.Array

_HI = lax.Precision.HIGHEST  # no TF32/bf16 passes: the deflection is compared to a threshold


def _tree_min(x: Array, axis: int) -> Array:
    """``min`` over ``axis``: on CPU, pairwise elementwise minimums of halves until 8 remain,
    then a reduction. Exact; several times faster there than XLA's reduction of small ints over
    a middle axis, which does not vectorise. The final reduction matters too: a
    consumer can inline elementwise levels (and redo them per element), not a reduction.
    Elsewhere the native reduction is used."""

    def tree(v: Array) -> Array:
        while v.shape[axis] > 8:
            n, half = v.shape[axis], v.shape[axis] // 2
            m = jnp.minimum(lax.slice_in_dim(v, 0, half, axis=axis),
                            lax.slice_in_dim(v, half, 2 * half, axis=axis))
            if n % 2:
                m = jnp.concatenate([m, lax.slice_in_dim(v, 2 * half, n, axis=axis)], axis)
            v = lax.optimization_barrier(m)
        return jnp.min(v, axis=axis)

    return lax.platform_dependent(lax.optimization_barrier(x), cpu=tree,
                                  default=lambda v: jnp.min(v, axis=axis))


def _first_contacts(times: Array, normals: Array, t_n: int) -> tuple[Array, Array, Array]:
    """First contact of every field: ``times [H, P, C, NF]`` (``t_n`` = never) ->
    ``(t_rigid [H, C], t_link [H, C, L] int32, n_l [H, C, L, 3])``: the rigid field's first
    time, and per compliant link (fields ``1 + l``) the first time and the table normal at the
    first point attaining it."""
    h_n, p_n, c_n, nf = times.shape
    l_n = nf - 1
    # min over p of (t P + p): the first contact time and the first point attaining it in one
    # plain min (a variadic argmin is several times slower on CPU). Keys of all NF fields, so
    # the minor axis stays NF wide; int16 whenever (T + 1) P fits, halving the bytes reduced.
    kd = jnp.int16 if (t_n + 1) * p_n - 1 <= int(jnp.iinfo(jnp.int16).max) else jnp.int32
    key = times.astype(kd) * kd(p_n) + jnp.arange(p_n, dtype=kd)[:, None, None]
    kmin = _tree_min(key, 1).astype(jnp.int32)  # [H, C, NF]
    t_first, first_p = kmin // p_n, kmin % p_n
    n_l = jnp.take_along_axis(normals, first_p[..., 1:].reshape(h_n, c_n * l_n, 1), axis=1)
    return t_first[..., 0], t_first[..., 1:], n_l.reshape(h_n, c_n, l_n, 3)


def _offset_per_force(sweep: Sweep, q_weights: Array) -> Array:
    """``K [T, L, 3, NJ]`` with ``K[t, l] = sqrt(M) C J_l(t)^T``: the joint offset
    (Mahalanobis-scaled) per unit force on each compliant link."""
    comp = jnp.asarray(sweep.compliance, jnp.float32)
    jac = jnp.asarray(sweep.contact_jac, jnp.float32)  # [T, L, 3, NJ]
    k = jnp.einsum("jk,tlmk->tlmj", comp, jac, precision=_HI)
    return k * jnp.sqrt(jnp.maximum(q_weights, 0.0))


def _deflection_stop(t_link: Array, n_l: Array, sweep: Sweep, q_weights: Array,
                     config: GainConfig) -> Array:
    """Eqs. 10 and 12 for one action: ``t_link [H, L]``, ``n_l [H, L, 3]`` -> ``[H]`` int32
    first timestep at which the joint offset exceeds ``q_thres`` (``T`` = never)."""
    t_n, _, n_links, nj = _sweep_sizes(sweep)
    k = _offset_per_force(sweep, q_weights).reshape(t_n, n_links * 3, nj)
    on = t_link[None] <= jnp.arange(t_n)[:, None, None]  # [T, H, L]: contact persists
    # Unit forces of the links in contact, flattened to [T, H, 3 L] (no size-3 minor axis);
    # broadcast from [T, H, L, 1], which XLA:CPU builds faster than a repeated mask.
    u = jnp.where(on[..., None], n_l[None], 0.0).reshape(t_n, -1, n_links * 3)

    def deflect(prec: Any) -> Callable[[Array], Array]:
        return lambda u: jnp.einsum("thk,tkj->thj", u, k, precision=prec)  # [T, H, NJ]

    if config.deflection_precision == "float32":
        dq = deflect(_HI)(u)
    else:
        dq = lax.platform_dependent(u, cpu=deflect(_HI),
                                    default=deflect(lax.DotAlgorithmPreset.TF32_TF32_F32_X3))
    exceed = jnp.sum(dq * dq, axis=-1) > config.q_thres**2  # [T, H]
    return jnp.where(jnp.any(exceed, axis=0), jnp.argmax(exceed, axis=0), t_n).astype(jnp.int32)


def _stop_times_chunk(times: Array, normals: Array, sweeps: Sweep, q_weights: Array,
                      config: GainConfig) -> tuple[Array, Array]:
    """Eqs. 10-13 for ``C`` actions. ``times [H, P, C, NF]``, ``sweeps`` batched over ``C`` ->
    ``(stop [C, H] int32, rigid_stop [C, H] bool)``."""
    t_n = int(sweeps.centers.shape[1])
    n_links, nj = int(sweeps.contact_jac.shape[2]), int(sweeps.contact_jac.shape[4])
    if n_links == 0 or nj == 0:
        t_rigid = jnp.min(times[..., 0], axis=1).astype(jnp.int32).T  # [C, H]
        t_q = jnp.full_like(t_rigid, t_n)
    else:
        t_rigid, t_link, n_l = _first_contacts(times, normals, t_n)
        t_rigid = t_rigid.T  # [C, H]

        def matmul(args: tuple[Array, Array]) -> Array:
            return jax.vmap(_deflection_stop, in_axes=(1, 1, 0, None, None))(
                *args, sweeps, q_weights, config)  # [C, H]

        if config.deflection_kernel == "pallas":
            def kernel(args: tuple[Array, Array]) -> Array:
                k = jax.vmap(_offset_per_force, in_axes=(0, None))(sweeps, q_weights)
                return deflection_stops(*args, k, config.q_thres)

            t_q = lax.platform_dependent((t_link, n_l), cuda=kernel, default=matmul)
        else:
            t_q = matmul((t_link, n_l))
    t_table = _table_times(sweeps, config)[:, None]  # [C, 1]
    t_rigid = jnp.minimum(t_rigid, t_table)
    stop = jnp.minimum(t_rigid, t_q)
    return stop, (t_rigid <= t_q) & (t_rigid < t_n)


def _table_times(sweeps: Sweep, config: GainConfig) -> Array:
    """``[C]`` the first waypoint at which a sphere of each action, grown by
    ``config.contact_margin``, reaches below the table top ``config.table_z`` (``T``: never, or
    no table). The table is known: touching it trips the wrench rule like a rigid contact with
    the object, whatever the object's pose. ``sweeps`` batched over ``C``: centres
    ``[C, T, S, 3]``, radii ``[C, S]``."""
    c_n, t_n = int(sweeps.centers.shape[0]), int(sweeps.centers.shape[1])
    if config.table_z is None:
        return jnp.full((c_n,), t_n, jnp.int32)
    bottom = sweeps.centers[..., 2] - (sweeps.radii[:, None, :] + config.contact_margin)
    hit = jnp.any(bottom < config.table_z, axis=-1)  # [C, T]
    return jnp.where(jnp.any(hit, axis=1), jnp.argmax(hit, axis=1), t_n).astype(jnp.int32)
