"""The robot's sphere model along one action (:func:`sweep`, :class:`SweepModel`): what the
fast stop model and the occupancy update see of the hand.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import se3
from nbpe.robot.geometry import RobotGeometry
from nbpe.robot.kinematics import _contact_jacobian, forward_kinematics
from nbpe.robot.synergy import POKE, SynergyParams, hand_compliance, hand_posture
from nbpe.types import Actions, Sweep

Array = jax.Array


def sweep(geom: RobotGeometry, params: SynergyParams, actions_one: Actions, *,
          rigid_hand: bool = False, margin: float = 0.0) -> Sweep:
    """Sphere model, labels and contact Jacobians along one (unbatched) action.

    Args:
      actions_one: ``primitive []``, ``wrist [T, 7]``, ``sigma [T]``, ``q_arm [T, n_arm]``
        (``valid`` is ignored). The arm follows ``q_arm``; the hand takes its contact-free
        configuration q0(t) (:func:`hand_posture`).
      rigid_hand: the hand made rigid (:func:`stiffen_hand`): every sphere is rigid for every
        primitive (:func:`rigid_hand_sweep`), so a touch anywhere stops the action on the
        wrench threshold, like a rigid gripper with an F/T sensor. A position-controlled
        gripper (``geom.description.hand_kind == "position"``) is always rigid.
      margin: added to every sphere radius (m; :func:`inflate_sweep`).
    Returns: :class:`nbpe.types.Sweep`; for poke (or ``rigid_hand``) every sphere is rigid
      (the locked fist) and ``compliance`` is 0; otherwise ``compliance`` is ``E^-1``
      (spring) or ``A`` (grasp).
    """
    q_arm = jnp.asarray(actions_one.q_arm, jnp.float32)
    if q_arm.ndim != 2 or q_arm.shape[-1] != geom.n_arm:
        raise ValueError(f"actions_one.q_arm must be [T, {geom.n_arm}] (unbatched), got "
                         f"{q_arm.shape}")
    primitive = jnp.asarray(actions_one.primitive, jnp.int32)
    q_hand = hand_posture(params, primitive, actions_one.sigma)  # [T, NJ]

    def one(qa, qh):
        poses = forward_kinematics(geom, qa, qh)
        sel = poses[geom.sphere_body]
        centers = se3.quat_rotate(sel[:, 3:], geom.sphere_local) + sel[:, :3]
        return centers, _contact_jacobian(geom, poses, qh)

    centers, jac = jax.vmap(one)(q_arm, q_hand)
    poke = primitive == POKE
    out = Sweep(
        centers=centers,
        radii=geom.sphere_radius,
        rigid=jnp.where(poke, True, geom.rigid),
        link=jnp.where(poke, -1, geom.link).astype(jnp.int32),
        contact_jac=jac,
        compliance=hand_compliance(params, primitive),
    )
    out = inflate_sweep(out, margin)
    rigid = rigid_hand or geom.description.hand_kind == "position"
    return rigid_hand_sweep(out) if rigid else out


def inflate_sweep(sweep_one: Sweep, margin: float) -> Sweep:
    """The same sweep with every active sphere's radius grown by ``margin`` (m; inactive
    spheres, radius <= 0, stay inactive).

    The sphere model is an inner approximation of the hand's collision geoms (spheres inscribed
    in capsules and boxes, at 1.25 radii spacing), so in physics the hand touches an object
    before any sphere does; the margin makes up for that (``EpisodeConfig.sphere_margin``)."""
    if margin == 0:
        return sweep_one
    r = jnp.asarray(sweep_one.radii, jnp.float32)
    return dataclasses.replace(sweep_one, radii=jnp.where(r > 0, r + margin, r))


def rigid_hand_sweep(sweep_one: Sweep) -> Sweep:
    """The same sweep with every sphere a rigid link (``rigid`` all True, ``link`` -1,
    ``compliance`` 0): the fast model of the rigid hand. Centres and Jacobians are kept."""
    rigid = jnp.ones(jnp.shape(sweep_one.rigid), bool)
    return dataclasses.replace(
        sweep_one, rigid=rigid, link=jnp.full(jnp.shape(sweep_one.link), -1, jnp.int32),
        compliance=jnp.zeros_like(jnp.asarray(sweep_one.compliance)))


@dataclasses.dataclass(frozen=True)
class SweepModel:
    """:func:`sweep` with its options bound: a hashable callable that can be a static argument of
    ``jax.jit`` while the geometry and synergy parameters stay traced arguments.

    ``SweepModel(rigid_hand, margin)(geom, params, action_one)`` equals
    ``sweep(geom, params, action_one, rigid_hand=rigid_hand, margin=margin)``. Two instances
    with equal fields are equal and hash equal, so programs compiled for one are reused for the
    other.

    Attributes:
      rigid_hand: every sphere rigid for every primitive (the hand of :func:`stiffen_hand`).
      margin: added to every active sphere radius (m), finite.
    """

    rigid_hand: bool = False
    margin: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.rigid_hand, bool | np.bool_):
            raise TypeError(f"rigid_hand must be a bool, got {self.rigid_hand!r}")
        margin = float(self.margin)
        if not math.isfinite(margin):
            raise ValueError(f"margin must be finite, got {self.margin!r}")
        # Plain Python values, so equal settings hash equal whatever type they came in.
        object.__setattr__(self, "rigid_hand", bool(self.rigid_hand))
        object.__setattr__(self, "margin", margin)

    def __call__(self, geom: RobotGeometry, params: SynergyParams, action_one: Actions) -> Sweep:
        """:func:`sweep` of one (unbatched) action with this model's options."""
        return sweep(geom, params, action_one, rigid_hand=self.rigid_hand, margin=self.margin)
