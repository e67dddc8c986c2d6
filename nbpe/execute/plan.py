"""The plan of one action: arm targets, synergy motor control and contact-free hand postures per
physics step, shared by the C engine and the MJX engine.

Between waypoints ``t - 1`` and ``t`` the arm's position targets are interpolated linearly over
``substeps`` physics steps; the first segment eases in, ``alpha(s) = 2 s^2 - s^3`` for
``s = k / substeps`` (``alpha'(0) = 0``, so the hand does not jerk at the start). MuJoCo's
``position`` actuators have no velocity target, so the targets carry a velocity lead
``(kv + damping) / kp * qdot_ref`` that cancels the servo's steady following error, then are
clipped to the control range. The synergy motor follows ``nbpe.robot.tendon_ctrl`` of the
interpolated sigma (grasp: tendon held at sigma; spring and poke: slack; poke locks the fist with
its equality constraints), and the synergy model's contact-free hand posture q0 (eq. 12,
``nbpe.robot.hand_posture``) is the ``"synergy"`` reference of the stopping rule.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import robot
from nbpe.robot import SynergyParams
from nbpe.types import Actions, pytree_dataclass

__all__ = ["ControlPlan", "check_action", "plan_action", "plan_actions"]

Array = jax.Array


@pytree_dataclass
class ControlPlan:
    """Controls of one action, per segment ``t = 1..T-1`` and substep ``k = 1..n``.

    Attributes:
      arm0: ``[n_arm]`` pre-action arm configuration (rad; targets while settling).
      motor0: ``[]`` synergy motor ctrl while settling (tendon length target).
      hand0: ``[NJ]`` contact-free hand posture q0(0) (rad).
      arm: ``[T-1, n, n_arm]`` arm position targets (rad; with the velocity lead, clipped).
      motor: ``[T-1, n]`` motor ctrl.
      q_ref: ``[T-1, n, NJ]`` the synergy model's contact-free hand posture at each step (rad).
      poke: ``[]`` bool, lock the poke posture.
    """

    arm0: Array
    motor0: Array
    hand0: Array
    arm: Array
    motor: Array
    q_ref: Array
    poke: Array


def _plan(params: SynergyParams, action: Actions, lead: Array, lo: Array, hi: Array,
          substeps: int, dt: float) -> ControlPlan:
    q = jnp.asarray(action.q_arm, jnp.float32)
    sigma = jnp.asarray(action.sigma, jnp.float32)
    prim = jnp.asarray(action.primitive, jnp.int32)
    t_n = q.shape[0]
    s = jnp.arange(1, substeps + 1, dtype=jnp.float32) / substeps
    first = jnp.arange(1, t_n) == 1  # [T-1]
    # Ease in over the first segment (alpha' = 0 at the start, 1 at its end).
    alpha = jnp.where(first[:, None], 2 * s**2 - s**3, s[None])  # [T-1, n]
    rate = jnp.where(first[:, None], 4 * s - 3 * s**2, 1.0) / (substeps * dt)  # d alpha / dt
    dq = q[1:] - q[:-1]  # [T-1, n_arm]
    arm = q[:-1, None] + alpha[..., None] * dq[:, None]
    arm = jnp.clip(arm + jnp.asarray(lead, jnp.float32) * rate[..., None] * dq[:, None],
                   jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32))
    sig = sigma[:-1, None] + alpha * (sigma[1:] - sigma[:-1])[:, None]  # [T-1, n]
    return ControlPlan(
        arm0=q[0], motor0=robot.tendon_ctrl(params, prim, sigma[0]),
        hand0=robot.hand_posture(params, prim, sigma[0]), arm=arm,
        motor=robot.tendon_ctrl(params, prim, sig), q_ref=robot.hand_posture(params, prim, sig),
        poke=prim == robot.POKE)


@functools.partial(jax.jit, static_argnames=("substeps", "dt"))
def plan_action(params: SynergyParams, action: Actions, lead: Array, lo: Array, hi: Array, *,
                substeps: int, dt: float) -> ControlPlan:
    """The :class:`ControlPlan` of one unbatched action (``q_arm [T, n_arm]``, ``sigma [T]``,
    ``primitive []``). ``lead``, ``lo``, ``hi``: ``[n_arm]`` velocity lead (s) and control range
    (rad) of the arm servos (``nbpe.execute.model.ModelAddresses``); ``substeps`` physics steps
    of ``dt`` seconds per segment."""
    return _plan(params, action, lead, lo, hi, substeps, dt)


@functools.partial(jax.jit, static_argnames=("substeps", "dt"))
def plan_actions(params: SynergyParams, actions: Actions, lead: Array, lo: Array, hi: Array, *,
                 substeps: int, dt: float) -> ControlPlan:
    """:func:`plan_action` over a batch ``[A]`` of actions: every field gets a leading ``A``."""
    return jax.vmap(lambda a: _plan(params, a, lead, lo, hi, substeps, dt))(actions)


def check_action(action: Actions, n_arm: int = robot.N_ARM) -> int:
    """Validate one unbatched action for execution (``n_arm`` arm joints, default the built-in
    arm's 7); returns its waypoint count ``T >= 2``."""
    if not isinstance(action, Actions):
        raise ValueError(f"action must be an nbpe.types.Actions, got {type(action).__name__}")
    q = np.shape(action.q_arm)
    if len(q) != 2 or q[1] != n_arm:
        raise ValueError(f"action.q_arm must be [T, {n_arm}] (one action, unbatched), got "
                         f"{q}")
    t_n = q[0]
    if t_n < 2:
        raise ValueError(f"action needs at least 2 waypoints, got T = {t_n}")
    if np.shape(action.sigma) != (t_n,) or np.shape(action.primitive) != ():
        raise ValueError(f"action.sigma must be [T] = [{t_n}] and action.primitive a scalar, got "
                         f"{np.shape(action.sigma)}, {np.shape(action.primitive)}")
    if not np.all(np.isfinite(np.asarray(action.q_arm))):
        raise ValueError("action.q_arm has non-finite joint angles")
    return t_n
