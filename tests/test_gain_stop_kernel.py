"""The Pallas deflection kernel (nbpe.gain.stop_kernel) against the matmul form of
nbpe.gain.stop and a numpy loop, in the Pallas interpreter."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nbpe.gain import GainConfig
from nbpe.gain.stop import _deflection_stop, _offset_per_force
from nbpe.gain.stop_kernel import deflection_stops
from nbpe.types import Sweep


def _problem(c_n: int, h_n: int, t_n: int, l_n: int, nj: int, seed: int):
    rng = np.random.default_rng(seed)
    t_link = rng.integers(0, t_n + 1, (h_n, c_n, l_n))
    t_link[rng.random((h_n, c_n, l_n)) < 0.5] = t_n  # half the links never touch
    n_l = rng.normal(size=(h_n, c_n, l_n, 3))
    n_l /= np.linalg.norm(n_l, axis=-1, keepdims=True)
    s_n = 2
    sweeps = Sweep(centers=jnp.zeros((c_n, t_n, s_n, 3)), radii=jnp.full((c_n, s_n), 0.01),
                   rigid=jnp.zeros((c_n, s_n), bool), link=jnp.zeros((c_n, s_n), jnp.int32),
                   contact_jac=jnp.asarray(rng.normal(0, 0.05, (c_n, t_n, l_n, 3, nj)),
                                           jnp.float32),
                   compliance=jnp.asarray(np.broadcast_to(np.eye(nj), (c_n, nj, nj)),
                                          jnp.float32))
    q_weights = jnp.full((nj,), 1.0 / 0.05**2, jnp.float32)
    return (jnp.asarray(t_link, jnp.int32), jnp.asarray(n_l, jnp.float32), sweeps, q_weights)


def _loop(t_link, n_l, k, q_thres):
    """numpy: per action and hypothesis, the first t with ||sum_l [t_l <= t] K_l(t)^T n_l||
    > q_thres."""
    t_link, n_l, k = (np.asarray(x, np.float64) for x in (t_link, n_l, k))
    h_n, c_n, l_n = t_link.shape
    t_n = k.shape[1]
    out = np.full((c_n, h_n), t_n, np.int32)
    for c in range(c_n):
        for h in range(h_n):
            for t in range(t_n):
                dq = sum(n_l[h, c, lk] @ k[c, t, lk] for lk in range(l_n) if t_link[h, c, lk] <= t)
                if np.linalg.norm(dq) > q_thres:
                    out[c, h] = t
                    break
    return out


@pytest.mark.parametrize(("c_n", "h_n", "t_n", "l_n", "nj", "block"),
                         [(2, 37, 9, 3, 5, 16), (1, 64, 6, 15, 19, 32), (3, 20, 4, 1, 2, 16)])
def test_kernel_equals_matmul_form_and_loop(c_n, h_n, t_n, l_n, nj, block) -> None:
    t_link, n_l, sweeps, qw = _problem(c_n, h_n, t_n, l_n, nj, seed=h_n)
    k = jax.vmap(_offset_per_force, in_axes=(0, None))(sweeps, qw)
    # A threshold that the final offsets straddle: about half the hypotheses stop.
    on = np.asarray(t_link) < t_n
    last = np.einsum("hcl,hclm,clmj->chj", on, np.asarray(n_l), np.asarray(k)[:, -1])
    norm = np.linalg.norm(last, axis=-1)
    q_thres = float(np.median(norm[norm > 0]))
    got = np.asarray(deflection_stops(t_link, n_l, k, q_thres, block=block, interpret=True))
    ref = np.asarray(jax.vmap(_deflection_stop, in_axes=(1, 1, 0, None, None))(
        t_link, n_l, sweeps, qw, GainConfig(q_thres=q_thres)))
    assert got.shape == (c_n, h_n)
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(got, _loop(t_link, n_l, k, q_thres))
    assert 0 < np.mean(got < t_n) < 1  # some hypotheses stop, some never do


def test_bad_block_and_config_are_errors() -> None:
    t_link, n_l, sweeps, qw = _problem(1, 4, 3, 1, 2, seed=0)
    k = jax.vmap(_offset_per_force, in_axes=(0, None))(sweeps, qw)
    with pytest.raises(ValueError, match="block"):
        deflection_stops(t_link, n_l, k, 3.0, block=24, interpret=True)
    with pytest.raises(ValueError, match="deflection_kernel"):
        GainConfig(deflection_kernel="triton")
