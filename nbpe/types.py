"""State shared between stages, as immutable PyTree dataclasses.

Each type is produced by one module and consumed by others; the producing module is named in the
docstring. Array fields are PyTree leaves (batched, traced); fields marked ``static`` are
hashable metadata that ``jit`` treats as compile-time constants. Shapes use these names:
``H`` hypotheses, ``P`` model points, ``A`` actions, ``T`` timesteps, ``S`` robot
spheres, ``L`` compliant links, ``NJ`` hand joints, ``N`` cloud points.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax

Array = jax.Array
_T = TypeVar("_T")


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that is PyTree metadata (hashable, not traced)."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls: type[_T]) -> type[_T]:
    """Frozen dataclass registered as a PyTree; fields made with :func:`static_field` are
    metadata, all others are leaves."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def replace(obj: _T, **changes: Any) -> _T:
    """``dataclasses.replace`` for the PyTree dataclasses here."""
    return dataclasses.replace(obj, **changes)


@pytree_dataclass
class SurfaceModel:
    """Points sampled uniformly by area on an object's surface, in the object frame.

    Produced by ``nbpe.objects``.

    Attributes:
      points: ``[P, 3]`` metres.
      normals: ``[P, 3]`` outward unit normals.
    """

    points: Array
    normals: Array


@pytree_dataclass
class DepthView:
    """One depth view as a world-frame point cloud with a static size.

    Produced by ``nbpe.sensing``. Pixels without a return are kept (``valid = False``) so the
    shape is fixed by the camera resolution.

    Attributes:
      origin: ``[3]`` sensor origin (m), world frame.
      points: ``[N, 3]`` measured surface points (m), world frame.
      normals: ``[N, 3]`` estimated unit surface normals, oriented towards the sensor.
      valid: ``[N]`` bool, pixel returned a finite depth.
    """

    origin: Array
    points: Array
    normals: Array
    valid: Array


@pytree_dataclass
class Actions:
    """A batch of candidate actions (the interactive segment of paper §III-E).

    Produced by ``nbpe.actions``.

    Attributes:
      primitive: ``[A]`` int32, index into ``nbpe.actions.PRIMITIVES``.
      wrist: ``[A, T, 7]`` wrist (hand base) pose per waypoint, world frame.
      sigma: ``[A, T]`` synergy (motor) value per waypoint, 0 = open, 1 = closed.
      q_arm: ``[A, T, n_arm]`` arm joint angles (rad) realising ``wrist`` (from IK; 7 for the
        built-in arm).
      valid: ``[A]`` bool, reachable and collision-free at the pre-action pose.
    """

    primitive: Array
    wrist: Array
    sigma: Array
    q_arm: Array
    valid: Array


@pytree_dataclass
class Sweep:
    """Robot geometry along one action (or ``[A]`` of them, with a leading axis), in the form
    the fast stop model consumes.

    Produced by ``nbpe.robot.sweep``; consumed by ``nbpe.gain`` and ``nbpe.execute``.

    Attributes:
      centers: ``[T, S, 3]`` sphere centres (m), world frame, per timestep.
      radii: ``[S]`` sphere radii (m).
      rigid: ``[S]`` bool, sphere belongs to a rigid link (arm, palm, back of hand): any
        overlap with the object stops the action (Gamma of eq. 13).
      link: ``[S]`` int32, compliant link index in ``[0, L)`` of the sphere, -1 if rigid.
      contact_jac: ``[T, L, 3, NJ]`` position Jacobian of each compliant link's contact point
        w.r.t. the hand joints: a contact force ``f`` on link ``l`` gives joint torques
        ``contact_jac[t, l].T @ f``.
      compliance: ``[NJ, NJ]`` joint deflection per unit joint torque in this action's hand
        mode: the matrix ``A(E, R)`` of eq. 12 (tendon held) or ``E^-1`` (slack tendon).
    """

    centers: Array
    radii: Array
    rigid: Array
    link: Array
    contact_jac: Array
    compliance: Array
