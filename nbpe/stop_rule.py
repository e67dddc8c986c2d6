"""The stopping rule of an executed action (eqs. 10-11), one definition for every engine.

While an action runs, two offsets from the contact-free references are monitored:

- eq. 11, the wrench offset (N) of the wrist F/T sensor,
  ``w = ||f - f0|| + ||tau - tau0|| / lambda``, with ``lambda`` (m) trading torque for force
  (about the distance from the sensor to the expected contact points on the hand);
- eq. 10, the joint offset of the compliant hand (dimensionless, in units of sigma_q),
  ``||q - q0||_M`` with ``M = diag(1 / sigma_q^2)`` and sigma_q (rad) the standard deviation
  of the joint measurements.

The action stops at the first waypoint segment ``t`` in which either offset exceeds its
threshold; if both do at the same reading the reason is the wrench (the F/T sensor reacts to
the first touch, the hand's joints only once the fingers deflect).

The functions are pure and array-library-agnostic: with numpy inputs they compute in numpy (the
MuJoCo C engine's float64 loop, no JAX dispatch per physics step), with any ``jax.Array`` among
the inputs (tracers included) in ``jax.numpy`` (the MJX rollout inside ``lax.scan``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

WRENCH_THRESHOLD = 3.0
"""Default threshold (N) on eq. 11's wrench offset (``ExecConfig.wrench_threshold``); an
episode with ``EpisodeConfig.gentle`` lowers it below the least force that slides or tips its
object (``nbpe.gentle``), this value being the upper bound."""
Q_THRES = 8.0
"""Default threshold on eq. 10's joint offset, in units of sigma_q: the executor's
(``ExecConfig.q_thres``) and the fast model's (``GainConfig.q_thres``), one value for both."""

REASONS = ("completed", "wrench", "joint_offset")
"""Stop reasons by code: ``REASONS[COMPLETED] == "completed"`` (no stop), ..."""
COMPLETED, WRENCH, JOINT_OFFSET = 0, 1, 2


def _namespace(*xs: Any) -> Any:
    """``jax.numpy`` if any input is a JAX array (or tracer), else ``numpy``."""
    return jnp if any(isinstance(x, jax.Array) for x in xs) else np


def _norm(xp: Any, v: Any) -> Any:
    return xp.sqrt(xp.sum(xp.square(v), axis=-1))


def wrench_offset_norm(f: Any, tau: Any, f0: Any, tau0: Any, lam: float = 0.2) -> Any:
    """Eq. 11: ``||f - f0|| + ||tau - tau0|| / lam`` (N). ``f, tau, f0, tau0 [..., 3]``
    (N, N*m) -> ``[...]``; ``lam`` (m) > 0."""
    if isinstance(lam, int | float) and not lam > 0:
        raise ValueError(f"lam must be positive, got {lam}")
    xp = _namespace(f, tau, f0, tau0)
    return _norm(xp, xp.asarray(f) - f0) + _norm(xp, xp.asarray(tau) - tau0) / lam


def joint_offset_norm(dq: Any, sigma_q: Any) -> Any:
    """Eq. 10: ``||dq||_M``, ``M = diag(1 / sigma_q^2)``. ``dq [..., NJ]`` (rad), ``sigma_q``
    ``[NJ]`` or scalar (rad) -> ``[...]`` (dimensionless). A JAX ``sigma_q`` is float32."""
    xp = _namespace(dq, sigma_q)
    if xp is jnp:
        sigma_q = jnp.asarray(sigma_q, jnp.float32)
    return xp.sqrt(xp.sum(xp.square(xp.asarray(dq) / sigma_q), axis=-1))


def stop_reason(w: Any, dq: Any, wrench_threshold: Any, q_thres: Any) -> Any:
    """The rule at one reading: ``WRENCH`` if ``w > wrench_threshold``, else ``JOINT_OFFSET`` if
    ``dq > q_thres``, else ``COMPLETED`` (no stop). Broadcasts; ``inf`` disables a rule."""
    xp = _namespace(w, dq, wrench_threshold, q_thres)
    return xp.where(w > wrench_threshold, WRENCH,
                    xp.where(dq > q_thres, JOINT_OFFSET, COMPLETED))


def first_stop(stop: Any, reason: Any, t: Any, w: Any, dq: Any, wrench_threshold: Any,
               q_thres: Any, *, n_waypoints: int, check: Any = True) -> tuple[Any, Any, Any]:
    """Apply the rule to one reading taken in segment ``t`` of an action with ``T =
    n_waypoints`` waypoints: the first reading that stops sets the stop for good.

    Args:
      stop: the stop waypoint so far, ``T`` while the action has not stopped.
      reason: its reason code (:data:`REASONS`).
      t: the segment (waypoint index ``0..T-1``) of this reading.
      w, dq: eq. 11 and eq. 10 offsets of this reading.
      wrench_threshold, q_thres: thresholds (N; units of sigma_q).
      check: whether this reading is evaluated at all (e.g. only the last step of a segment).
    Returns:
      ``(stop, reason, new)``: updated stop and reason, and whether this reading stopped it.
    """
    xp = _namespace(stop, reason, t, w, dq, wrench_threshold, q_thres, check)
    code = stop_reason(w, dq, wrench_threshold, q_thres)
    new = (stop == n_waypoints) & check & (code != COMPLETED)
    return xp.where(new, t, stop), xp.where(new, code, reason), new
