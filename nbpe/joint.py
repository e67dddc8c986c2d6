"""The joint gain of several objects' beliefs (the maths of :mod:`nbpe.multi`).

**Joint gain (free_space).** With independent beliefs, ``p(i_1, ..., i_K) = prod_k w_k(i_k)``,
and the paper's measurement model (only the space swept before the stop is evidence), the
likelihood of "stopped at tau" given the joint hypothesis is ``prod_k exp(L_k(i_k, tau))``: the
cells swept before ``tau`` are free whichever object stopped the hand. The joint posterior given
``tau`` is therefore the product of the per-object posteriors ``w'_k(. | tau)`` that
``nbpe.gain`` already computes, and its KL divergence from the joint prior is additive:

    KL_joint(tau) = sum_k KL_k(tau).

The global stop has survival ``S(tau) = P(min_k s_k > tau) = prod_k S_k(tau)`` (independence),
so ``p_joint(tau) = S(tau - 1) - S(tau)`` with ``S(-1) = 1`` (``S(T) = 0``: "never stopped" is
the outcome ``tau = T``, reached when no object stops the hand earlier), and the expected joint
gain is

    G(a) = sum_{tau = 0..T} p_joint(tau) sum_k KL_k(a, tau),

computed from each object's :class:`nbpe.gain.GainResult` (``kl``, ``survival``) for the same
candidates by :func:`joint_gain`. Approximation shared with the single-object model: a cell
covered by two objects' hypotheses counts once per object (the per-object likelihoods are
multiplied), which only matters where hypotheses of different objects overlap.

**free_space_and_contact** (the stop time is evidence too, ``nbpe.gain``): the joint does not
factorise, because the observed stop tells which object stopped the hand. With
``c(tau; s) = 1 - eps`` if ``s = tau`` else ``eps / T`` and ``s = min_k s_k``,

    [min_k s_k = tau] = prod_k [s_k >= tau] - prod_k [s_k > tau],

so every joint sum reduces to per-object sums. With ``u_k(i) = w'_k(i | tau)`` the per-object
free-space posterior (normalised), ``B_k = sum_i u_k [s_k >= tau]``, ``C_k = sum_i u_k [s_k >
tau]``, ``Q = prod_k B_k - prod_k C_k`` and ``l_k = log u_k - log w_k``, the joint posterior
``prod_k u_k c(tau; min_k s_k) / Z`` has ``Z = c_lo + (c_hi - c_lo) Q`` and

    KL_joint(tau) = E[sum_k l_k + log c] - log Z,
    E[l_k] = (c_lo M_k + (c_hi - c_lo) (M_k^B prod_{j!=k} B_j - M_k^C prod_{j!=k} C_j)) / Z,
    E[log c] = (c_hi log c_hi Q + c_lo log c_lo (1 - Q)) / Z,

(``M_k``, ``M_k^B``, ``M_k^C``: sums of ``u_k l_k`` over all, ``s_k >= tau``, ``s_k > tau``);
the outcome distribution is ``p(tau) = c_lo + (c_hi - c_lo) p_min(tau)`` with ``p_min`` from the
joint survival above, and the gain is ``sum_tau p(tau) KL_joint(tau)`` (the mutual information
of the joint pose and the outcome), exact for any ``K``: :func:`joint_gain_contact`. It needs
per-hypothesis posteriors ``[A, H, T + 1]`` per object, which the scorer does not return; they
come from ``nbpe.gain.outcome_posteriors`` mapped over the candidates (about one more scoring
pass per object). After the real stop, each belief becomes the exact *marginal* of the joint
posterior (:func:`joint_contact_update`); the correlation between objects that the stop
creates is dropped (the beliefs stay independent).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import belief as belief_mod
from nbpe import gain
from nbpe.types import pytree_dataclass

Array = jax.Array


@pytree_dataclass
class JointGain:
    """Joint scores of ``A`` candidate actions over ``K`` objects (see the module docstring).

    Attributes:
      gain: ``[A]`` expected joint information gain (nats), >= 0.
      kl: ``[A, T + 1]`` ``sum_k KL_k(tau)``: the joint posterior's KL from the joint prior.
      survival: ``[A, T + 1]`` ``prod_k S_k(tau)``: probability that no object has stopped the
        hand by ``tau``.
      p_outcome: ``[A, T + 1]`` ``p_joint(tau) = S(tau - 1) - S(tau)``; sums to 1.
    """

    gain: Array
    kl: Array
    survival: Array
    p_outcome: Array


@jax.jit
def joint_gain_terms(kl: Array, survival: Array) -> JointGain:
    """The joint gain from per-object outcome terms of the same candidates.

    Args:
      kl: ``[K, A, T + 1]`` each object's KL per outcome (``GainResult.kl``), nats.
      survival: ``[K, A, T + 1]`` each object's survival (``GainResult.survival``).
    Returns: :class:`JointGain`.
    """
    kl = jnp.asarray(kl, jnp.float32)
    surv = jnp.prod(jnp.asarray(survival, jnp.float32), axis=0)  # [A, T + 1]
    before = jnp.concatenate([jnp.ones_like(surv[:, :1]), surv[:, :-1]], axis=1)  # S(tau - 1)
    # Survival is non-increasing; clamp float round-off of the difference.
    p = jnp.maximum(before - surv, 0.0)
    kl_joint = jnp.sum(kl, axis=0)
    return JointGain(gain=jnp.sum(p * kl_joint, axis=1), kl=kl_joint, survival=surv,
                     p_outcome=p)


def joint_gain(results: Sequence[gain.GainResult], *,
               measurement: str = "free_space") -> JointGain:
    """:func:`joint_gain_terms` of the objects' :class:`nbpe.gain.GainResult` (same candidates,
    same ``T``, from a scorer with ``measurement``).

    Raises:
      NotImplementedError: ``measurement = "free_space_and_contact"`` (the joint posterior does
        not factorise, GainResults are not enough: :func:`joint_gain_contact`).
      ValueError: no results, or results of different shapes.
    """
    if measurement == "free_space_and_contact":
        raise NotImplementedError(
            "joint gain under free_space_and_contact: the stop time couples the objects' "
            "posteriors (it tells which object stopped the hand), so the joint gain does not "
            "factorise into per-object GainResults; use joint_gain_contact on per-hypothesis "
            "posteriors (outcome_tables)")
    if measurement != "free_space":
        raise ValueError(f"measurement must be 'free_space' or 'free_space_and_contact', got "
                         f"{measurement!r}")
    if not results:
        raise ValueError("joint_gain: needs at least one GainResult")
    shapes = {tuple(np.shape(r.kl)) for r in results} | {tuple(np.shape(r.survival))
                                                         for r in results}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"joint_gain: every result needs kl and survival of one shape "
                         f"[A, T + 1], got {sorted(shapes)}")
    return joint_gain_terms(jnp.stack([r.kl for r in results]),
                            jnp.stack([r.survival for r in results]))


def _contact_probs(t_n: int, eps: float) -> tuple[float, float]:
    """``(c_hi, c_lo)``: likelihood of the observed stop when it is / is not the predicted one."""
    return 1.0 - eps, eps / t_n


def _exclusive_products(x: Array) -> Array:
    """``[K, ...]``: for each ``k`` the product of ``x`` over the other objects."""
    k_n = x.shape[0]
    return jnp.stack([jnp.prod(jnp.concatenate([x[:k], x[k + 1:]], axis=0), axis=0)
                      for k in range(k_n)])


@functools.partial(jax.jit, static_argnames=("eps",))
def joint_gain_contact(log_post: Array, log_w: Array, stop: Array, *, eps: float) -> JointGain:
    """Exact joint gain under ``free_space_and_contact`` (module docstring), any ``K``.

    Args:
      log_post: ``[K, A, H, T + 1]`` each object's normalised *free-space* posterior log-weights
        per outcome (``nbpe.gain.outcome_posteriors`` with ``measurement="free_space"``).
      log_w: ``[K, H]`` normalised prior log-weights (-inf: pruned).
      stop: ``[K, A, H]`` int predicted stop times (``T`` = never).
      eps: ``GainConfig.contact_noise``.
    Returns: :class:`JointGain` (``p_outcome`` the noisy predictive).
    """
    log_post = jnp.asarray(log_post, jnp.float32)
    t1 = log_post.shape[-1]
    c_hi, c_lo = _contact_probs(t1 - 1, eps)
    taus = jnp.arange(t1)
    stop = jnp.asarray(stop, jnp.int32)[..., None]  # [K, A, H, 1]
    ge, gt = stop >= taus, stop > taus  # [K, A, H, T + 1]
    w = jnp.exp(jnp.asarray(log_w, jnp.float32))[:, None, :, None]  # [K, 1, H, 1]
    lw = jnp.where(w > 0, jnp.log(jnp.maximum(w, 1e-38)), 0.0)
    u = jnp.exp(log_post)
    ell = jnp.where(u > 0, log_post - lw, 0.0)  # l_k = log u_k - log w_k
    b, c = jnp.sum(u * ge, axis=2), jnp.sum(u * gt, axis=2)  # [K, A, T + 1]
    m, m_b, m_c = (jnp.sum(u * ell, axis=2), jnp.sum(u * ell * ge, axis=2),
                   jnp.sum(u * ell * gt, axis=2))
    q = jnp.prod(b, axis=0) - jnp.prod(c, axis=0)  # [A, T + 1]
    z = c_lo + (c_hi - c_lo) * q
    e_ell = jnp.sum(c_lo * m + (c_hi - c_lo) * (m_b * _exclusive_products(b)
                                                 - m_c * _exclusive_products(c)), axis=0) / z
    e_logc = (c_hi * np.log(c_hi) * q + c_lo * np.log(c_lo) * (1.0 - q)) / z
    kl = jnp.maximum(e_ell + e_logc - jnp.log(z), 0.0)
    surv = jnp.prod(jnp.sum(w * gt, axis=2), axis=0)  # [A, T + 1] prior joint survival
    before = jnp.concatenate([jnp.ones_like(surv[:, :1]), surv[:, :-1]], axis=1)
    p_min = jnp.maximum(before - surv, 0.0)
    p = c_lo + (c_hi - c_lo) * p_min
    return JointGain(gain=jnp.sum(p * kl, axis=1), kl=kl, survival=surv, p_outcome=p)


@functools.partial(jax.jit, static_argnames=("eps", "t_n"))
def joint_contact_update(log_u: Array, stop: Array, stop_time: Array, *, eps: float,
                         t_n: int) -> Array:
    """Each object's exact marginal of the joint posterior after the observed stop.

    Args:
      log_u: ``[K, H]`` each belief after the free-space update for the observed stop
        (normalised; ``nbpe.gain.update_belief`` with ``measurement="free_space"``).
      stop: ``[K, H]`` predicted stop times of the executed action.
      stop_time: ``[]`` observed stop; t_n: ``T``; eps: contact noise.
    Returns: ``[K, H]`` normalised log-weights.
    """
    c_hi, c_lo = _contact_probs(t_n, eps)
    u = jnp.exp(jnp.asarray(log_u, jnp.float32))
    ge, gt = stop >= stop_time, stop > stop_time
    b, c = jnp.sum(u * ge, axis=1), jnp.sum(u * gt, axis=1)  # [K]
    # u_k(i) times the other objects' summed likelihood of the stop, per the decomposition of
    # [min_k s_k = tau] (the other objects' u are normalised: their c_lo term sums to c_lo).
    lik = (c_lo + (c_hi - c_lo) * (ge * _exclusive_products(b)[:, None]
                                    - gt * _exclusive_products(c)[:, None]))
    out = log_u + jnp.log(jnp.maximum(lik, 1e-38))
    return out - jax.nn.logsumexp(out, axis=1, keepdims=True)


def outcome_tables(scorer_config: gain.GainConfig, spec: Any, sweep_fn: Any, q_weights: Any,
                   sweep_args: tuple[Any, ...] = ()):
    """A jitted ``tables(belief, log_odds, actions) -> (log_post [A, H, T + 1], stop [A, H])``:
    :func:`nbpe.gain.outcome_posteriors` with the *free-space* part of ``scorer_config``,
    mapped over the candidates (one action at a time, like the CPU scorer)."""
    fs_cfg = dataclasses.replace(scorer_config, measurement="free_space")
    qw = jnp.asarray(q_weights, jnp.float32)

    @jax.jit
    def tables(belief: belief_mod.Belief, log_odds: Array, actions: Any) -> tuple[Array, Array]:
        def one(a: Any) -> tuple[Array, Array]:
            return gain.outcome_posteriors(belief, log_odds, sweep_fn(*sweep_args, a), spec, fs_cfg,
                                           q_weights=qw)
        return jax.lax.map(one, actions)

    return tables
