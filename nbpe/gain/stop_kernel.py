"""The deflection stop of eqs. 10 and 12 as one Pallas kernel (for GPUs).

For each action ``c`` and hypothesis ``h`` the hand's Mahalanobis-scaled joint offset at
timestep ``t`` is ``dq(t) = sum_k u_k(t) K[t, k]`` with ``k = (l, m)`` a compliant link and a
force component, ``u_k(t) = n_l[m] [t_l <= t]`` (a unit force along the table normal from the
link's first contact on) and ``K[t, l, m] = sqrt(M) C J_l(t)^T e_m``; the stop is the first
``t`` with ``||dq(t)||^2 > q_thres^2`` (``T``: never).

The matmul form of ``nbpe.gain.stop`` writes ``u`` as a ``[T, H, 3 L]`` array and ``dq`` as
``[T, H, NJ]`` per action (about 17 MB at ``T = 64``, ``H = 1024``, ``L = 15``, ``NJ = 19``)
and reads them back; on a GPU that traffic, not the arithmetic, bounds it. Here one program
handles one action and a block of ``B`` hypotheses: it keeps their contact times and normals
in registers, walks the timesteps, builds ``u(t)`` there and multiplies it with ``K[t]``
(float32 products, ``HIGHEST`` precision: no TF32 rounding, since the result is compared with a
threshold), so only ``t_link``, ``n_l``, ``K`` and the stops touch memory. The contraction
(``3 L`` padded to a power of two, ``NJ`` padded likewise) sums in a different order than the
matmul form, so a hypothesis whose offset lies within float rounding of the threshold may
stop one timestep apart between the two.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

Array = jax.Array

_HI = lax.Precision.HIGHEST


def _pad_to(x: Array, axis: int, n: int, value: float | int = 0) -> Array:
    pad = [(0, 0)] * x.ndim
    pad[axis] = (0, n - x.shape[axis])
    return jnp.pad(x, pad, constant_values=value)


def _pow2(n: int, least: int = 16) -> int:
    return max(least, 1 << max(0, (int(n) - 1).bit_length()))


def deflection_stops(t_link: Array, n_l: Array, k: Array, q_thres: float, *,
                     block: int = 128, interpret: bool = False) -> Array:
    """``[C, H]`` int32 first timestep whose joint offset exceeds ``q_thres`` (``T``: never).

    Args:
      t_link: ``[H, C, L]`` int first contact time of each compliant link (``T``: none).
      n_l: ``[H, C, L, 3]`` the unit force direction of each link's contact.
      k: ``[C, T, L, 3, NJ]`` joint offset per unit force, ``sqrt(M) C J_l(t)^T``.
      q_thres: the joint-offset threshold of eq. 10 (Mahalanobis units).
      block: hypotheses per program (a power of two, at least 16).
      interpret: run the kernel in the Pallas interpreter (any backend; for tests).
    """
    from jax.experimental import pallas as pl

    c_n, t_n, l_n, _, nj = k.shape
    h_n = t_link.shape[0]
    if block < 16 or block & (block - 1):
        raise ValueError(f"block must be a power of two >= 16, got {block}")
    kp, jp = _pow2(3 * l_n), _pow2(nj)
    hp = -(-h_n // block) * block
    kk = _pad_to(_pad_to(jnp.asarray(k, jnp.float32).reshape(c_n, t_n, 3 * l_n, nj), 2, kp),
                 3, jp)
    # Per (action, hypothesis) the contact time of every force component k = 3 l + m, the
    # padding never in contact.
    tk = jnp.repeat(jnp.swapaxes(jnp.asarray(t_link, jnp.int32), 0, 1), 3, axis=2)
    tk = _pad_to(_pad_to(tk, 2, kp, t_n), 1, hp, t_n)
    nf = jnp.swapaxes(jnp.asarray(n_l, jnp.float32), 0, 1).reshape(c_n, h_n, 3 * l_n)
    nf = _pad_to(_pad_to(nf, 2, kp), 1, hp)
    thr2 = float(q_thres) ** 2

    def kernel(tk_ref, n_ref, k_ref, o_ref):
        tks, ns = tk_ref[0], n_ref[0]  # [B, KP]

        def step(t, first):
            u = jnp.where(tks <= t, ns, 0.0)
            dq = jnp.dot(u, k_ref[0, t], precision=_HI)  # [B, JP]
            over = jnp.sum(dq * dq, axis=1) > thr2
            return jnp.where(over & (first == t_n), t, first)

        o_ref[0] = lax.fori_loop(0, t_n, step, jnp.full((block,), t_n, jnp.int32))

    out = pl.pallas_call(
        kernel, out_shape=jax.ShapeDtypeStruct((c_n, hp), jnp.int32),
        grid=(c_n, hp // block),
        in_specs=[pl.BlockSpec((1, block, kp), lambda c, i: (c, i, 0)),
                  pl.BlockSpec((1, block, kp), lambda c, i: (c, i, 0)),
                  pl.BlockSpec((1, t_n, kp, jp), lambda c, i: (c, 0, 0, 0))],
        out_specs=pl.BlockSpec((1, block), lambda c, i: (c, i)),
        interpret=interpret)(tk, nf, kk)
    return out[:, :h_n]
