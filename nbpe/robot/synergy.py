"""The adaptive-synergy model of the SoftHand (paper eq. 12).

Synergy model (Catalano et al. 2014): with joint stiffness ``E`` (diagonal), tendon
transmission ``R`` (tendon length ``l = R q``) and joint torques ``tau = J^T f_c``, the
equilibrium with the tendon held at ``l = R q_open + s`` is
``q = q_open + A tau + B s``, ``A = E^-1 - E^-1 R^T (R E^-1 R^T)^-1 R E^-1``,
``B = E^-1 R^T (R E^-1 R^T)^-1``; with a slack tendon ``q = q_open + E^-1 tau``. The synergy
value ``sigma in [0, 1]`` maps to ``s = sigma * sigma_scale``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from nbpe.robot.description import describe
from nbpe.robot.mjcf import PREFIX, _id
from nbpe.types import pytree_dataclass

Array = jax.Array

# Hand modes, one per primitive of ``nbpe.actions.PRIMITIVES`` (same order).
SPRING, GRASP, POKE = 0, 1, 2


@pytree_dataclass
class SynergyParams:
    """Adaptive-synergy parameters of the hand, read from the MJCF.

    Attributes:
      E: ``[NJ]`` joint stiffness (diagonal of E), N*m/rad (``NJ = 19`` for the SoftHand).
      R: ``[NJ]`` tendon transmission ratios (tendon length per joint angle), m/rad.
      sigma_scale: ``[]`` tendon displacement (m) at synergy value sigma = 1 (closed hand).
      q_open: ``[NJ]`` spring rest posture (the open hand), rad.
      q_poke: ``[NJ]`` poke posture (fist with the index extended), rad; ``q_open`` for a
        robot without poke equalities (it offers no poke primitive).
      ctrl_slack: ``[]`` motor ctrl (tendon length target, m) that leaves the tendon slack.
    """

    E: Array
    R: Array
    sigma_scale: Array
    q_open: Array
    q_poke: Array
    ctrl_slack: Array

    @classmethod
    def from_mjmodel(cls, model: mujoco.MjModel, *, prefix: str = PREFIX) -> SynergyParams:
        """Read E (joint stiffness), R (tendon coefficients), the open posture (springref), the
        poke posture (poke equality constants) and sigma_scale (motor ctrlrange top minus the
        open-hand tendon length) from ``model``; the parts are found by
        :func:`~nbpe.robot.description.describe`."""
        desc = describe(model, prefix=prefix, require_arm=False)
        if desc.hand_kind == "position":
            return cls._of_gripper(desc)
        jid = [_id(model, mujoco.mjtObj.mjOBJ_JOINT, n, prefix) for n in desc.hand_joints]
        qadr = model.jnt_qposadr[jid]
        stiffness = model.jnt_stiffness[jid]
        if np.any(stiffness <= 0):
            raise ValueError("every hand joint needs a positive stiffness")
        q_open = model.qpos_spring[qadr]
        tendon = _id(model, mujoco.mjtObj.mjOBJ_TENDON, desc.tendon, prefix)
        coef = np.zeros(len(jid))
        pos_of = {j: k for k, j in enumerate(jid)}
        for w in range(model.tendon_adr[tendon], model.tendon_adr[tendon] +
                       model.tendon_num[tendon]):
            if model.wrap_type[w] != mujoco.mjtWrap.mjWRAP_JOINT:
                raise ValueError("synergy tendon must be a fixed (joint) tendon")
            if model.wrap_objid[w] not in pos_of:
                raise ValueError("synergy tendon couples a joint outside the hand")
            coef[pos_of[model.wrap_objid[w]]] = model.wrap_prm[w]
        motor = _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, desc.motor, prefix)
        if model.actuator_trnid[motor, 0] != tendon:
            raise ValueError(f"{desc.motor!r} must drive the {desc.tendon!r} tendon")
        ctrl_lo, ctrl_hi = model.actuator_ctrlrange[motor]
        open_len = float(coef @ q_open)
        q_poke = np.array([model.eq_data[_id(model, mujoco.mjtObj.mjOBJ_EQUALITY, n, prefix), 0]
                           for n in desc.poke_equalities]) if desc.poke_equalities else q_open
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(E=f32(stiffness), R=f32(coef), sigma_scale=f32(ctrl_hi - open_len),
                   q_open=f32(q_open), q_poke=f32(q_poke), ctrl_slack=f32(ctrl_lo))

    @classmethod
    def _of_gripper(cls, desc) -> SynergyParams:
        """A position-controlled gripper as the synergy model's special case: with ``E = 1``,
        ``R = d = q_closed - q_open`` and ``sigma_scale = d^T d``, eq. 12's unloaded posture
        ``q_open + B sigma_scale sigma`` is ``q_open + sigma d`` (``B = d / d^T d``), the
        fingers' position targets; the poke posture is the closed gripper. ``E`` is nominal:
        the gripper counts as rigid (``nbpe.robot.sweep``), so its compliance is never used."""
        q_open = np.asarray(desc.hand_open, np.float64)
        d = np.asarray(desc.hand_closed, np.float64) - q_open
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(E=f32(np.ones_like(d)), R=f32(d), sigma_scale=f32(d @ d), q_open=f32(q_open),
                   q_poke=f32(desc.hand_closed), ctrl_slack=f32(0.0))


def synergy_matrices(params: SynergyParams) -> tuple[Array, Array]:
    """``A [NJ, NJ]`` (rad per N*m) and ``B [NJ]`` (rad per m of tendon) of eq. 12."""
    e_inv = 1.0 / params.E
    er = e_inv * params.R  # E^-1 R^T, [NJ]
    ree = jnp.dot(params.R, er)  # R E^-1 R^T, scalar (one synergy)
    a = jnp.diag(e_inv) - jnp.outer(er, er) / ree
    return a, er / ree


def hand_configuration(params: SynergyParams, sigma: Array, tau: Array) -> Array:
    """Eq. 12 with the tendon held: ``q = q_open + A tau + B sigma_scale sigma``.

    Args:
      sigma: ``[...]`` synergy value (0 open, 1 closed).
      tau: ``[..., NJ]`` joint torques ``J^T f_c`` (N*m).
    Returns: ``[..., NJ]`` rad.
    """
    a, b = synergy_matrices(params)
    sigma = jnp.asarray(sigma, jnp.float32)
    return params.q_open + jnp.asarray(tau) @ a.T + (params.sigma_scale * sigma)[..., None] * b


def slack_hand_configuration(params: SynergyParams, tau: Array) -> Array:
    """Slack tendon (spring primitive): ``q = q_open + E^-1 tau``. ``[..., NJ]``."""
    return params.q_open + jnp.asarray(tau) / params.E


def hand_posture(params: SynergyParams, primitive: Array, sigma: Array) -> Array:
    """Contact-free hand configuration q0 of a primitive at synergy value ``sigma [...]``:
    open (spring), ``q_open + B sigma_scale sigma`` (grasp) or the poke posture. ``[..., NJ]``."""
    _, b = synergy_matrices(params)
    sigma = jnp.asarray(sigma, jnp.float32)[..., None]
    grasp = params.q_open + params.sigma_scale * sigma * b
    primitive = jnp.asarray(primitive)[..., None]
    return jnp.where(primitive == POKE, params.q_poke,
                     jnp.where(primitive == GRASP, grasp,
                               jnp.broadcast_to(params.q_open, grasp.shape)))


def hand_compliance(params: SynergyParams, primitive: Array) -> Array:
    """Joint deflection per unit joint torque in a primitive's hand mode. ``[NJ, NJ]``:
    ``E^-1`` (slack tendon, spring), ``A`` (held tendon, grasp), 0 (locked poke fist)."""
    a, _ = synergy_matrices(params)
    slack = jnp.diag(1.0 / params.E)
    return jnp.where(primitive == POKE, jnp.zeros_like(a), jnp.where(primitive == GRASP, a, slack))


def tendon_ctrl(params: SynergyParams, primitive: Array, sigma: Array) -> Array:
    """Motor ctrl (tendon length target, m) for a primitive at synergy value ``sigma``: the
    slack value for spring and poke (poke locks the hand with the poke equalities instead)."""
    held = jnp.dot(params.R, params.q_open) + params.sigma_scale * jnp.asarray(sigma, jnp.float32)
    return jnp.where(jnp.asarray(primitive) == GRASP, held, params.ctrl_slack)
