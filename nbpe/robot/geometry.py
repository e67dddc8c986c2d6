"""The robot's kinematic tree and sphere model as a PyTree (:class:`RobotGeometry`), built once
from a compiled model so the analytic models and the physics use the same numbers.

The sphere model covers the F/T sensor and the hand (the description's ``sensor_body``, the
built-in :data:`~nbpe.robot.mjcf.SWEEP_ROOT_BODY`, and distal) with spheres fitted to the
collision geoms of groups
:data:`~nbpe.robot.mjcf.RIGID_GROUP` (sensor, palm) and
:data:`~nbpe.robot.mjcf.COMPLIANT_GROUP` (finger phalanges): inscribed in them (an inner
approximation, ``"inscribed"``) or covering them (the union of the spheres contains every geom,
``"covering"``); the arm links outside it get bounding points for the table check. The last
``arm_links`` links of the arm above the sensor (:meth:`RobotGeometry.from_mjmodel`) can join
the sphere model too, as rigid spheres: in physics the wrist's links touch an object the hand
reaches around, and the executor stops there (the arm's joints are held back), so a stop model
without them predicts such stops late or never.
"""

from __future__ import annotations

import math
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from nbpe.robot.description import RobotDescription, describe
from nbpe.robot.mjcf import COMPLIANT_GROUP, PREFIX, RIGID_GROUP, _id
from nbpe.types import pytree_dataclass, static_field

Array = jax.Array

SphereCover = Literal["inscribed", "covering"]
SPHERE_COVERS: tuple[str, ...] = ("inscribed", "covering")


@pytree_dataclass
class RobotGeometry:
    """Kinematic tree and sphere model of the robot, from the compiled MJCF.

    Bodies are the robot's own (``nb`` of them, root first, parents before children), indexed
    locally; ``body_names`` gives the order. Joint slots index the full joint vector
    ``concat(q_arm, q_hand)`` ``[n_arm + NJ]`` (``[26]`` for the built-in robot); index
    ``n_arm + NJ`` means "no joint".

    Attributes:
      body_parent: ``[nb]`` int32 local parent index, -1 for the root.
      body_pos, body_quat: ``[nb, 3]``, ``[nb, 4]`` pose of each body in its parent (the root's
        in the world, i.e. the base pose).
      jnt_q: ``[nb, 2]`` int32 joint-vector index of the body's (up to two) hinge joints.
      jnt_axis, jnt_anchor: ``[nb, 2, 3]`` hinge axis (unit) and anchor in the body frame.
      jnt_ref: ``[nb, 2]`` joint reference angle (MuJoCo ``qpos0``; rotation is ``q - ref``).
      arm_lower, arm_upper: ``[n_arm]`` arm joint limits (rad).
      hand_lower, hand_upper: ``[NJ]`` hand joint limits (rad).
      arm_axis, arm_anchor: ``[n_arm, 3]`` arm joint axes / anchors in their bodies.
      sphere_body: ``[S]`` int32 local body of each sphere.
      sphere_local: ``[S, 3]`` sphere centre in its body frame (m).
      sphere_radius: ``[S]`` m.
      rigid: ``[S]`` bool, rigid link (sensor, palm) vs compliant finger phalanx.
      link: ``[S]`` int32 compliant link index in ``[0, L)``, -1 for rigid spheres.
      in_hand: ``[S]`` bool, sphere on ``hand_base`` or a finger (not the F/T sensor, not an
        arm link).
      link_body: ``[L]`` int32 local body of each compliant link (one per phalanx, L = 15).
      link_point: ``[L, 3]`` representative contact point (centre of the phalanx capsule axis)
        in the body frame.
      link_joints: ``[L, NJ]`` bool, hand joint j moves link l (j is on the path from the hand
        base to l): the sparsity pattern of the contact Jacobian.
      hand_jnt_body, hand_jnt_slot: ``[NJ]`` int32 local body and joint slot of each hand joint.
      arm_point_body, arm_point_local, arm_point_radius: ``[K]``, ``[K, 3]``, ``[K]`` points
        with clearance radii bounding the arm links outside the sphere model (capsule end
        points, box corners), for the table check.
      body_names: static, local body names without prefix.
      wrist_chain: static, local body indices from the root to ``hand_base``.
      arm_chain_pos: static, position in ``wrist_chain`` of each arm joint's body.
      depth_rounds: static, pointer-jumping rounds that cover the tree depth.
      description: static, the robot's parts by name
        (:class:`~nbpe.robot.description.RobotDescription`: joint names, the IK seed posture,
        the primitives' lead directions, the primitives it offers).
    """

    body_parent: Array
    body_pos: Array
    body_quat: Array
    jnt_q: Array
    jnt_axis: Array
    jnt_anchor: Array
    jnt_ref: Array
    arm_lower: Array
    arm_upper: Array
    hand_lower: Array
    hand_upper: Array
    arm_axis: Array
    arm_anchor: Array
    sphere_body: Array
    sphere_local: Array
    sphere_radius: Array
    rigid: Array
    link: Array
    in_hand: Array
    link_body: Array
    link_point: Array
    link_joints: Array
    hand_jnt_body: Array
    hand_jnt_slot: Array
    arm_point_body: Array
    arm_point_local: Array
    arm_point_radius: Array
    body_names: tuple[str, ...] = static_field()
    wrist_chain: tuple[int, ...] = static_field()
    arm_chain_pos: tuple[int, ...] = static_field()
    depth_rounds: int = static_field()
    description: RobotDescription = static_field()

    @property
    def n_arm(self) -> int:
        """Arm joints."""
        return int(self.arm_lower.shape[0])

    @property
    def n_hand(self) -> int:
        """NJ, hand joints."""
        return int(self.hand_lower.shape[0])

    @property
    def num_spheres(self) -> int:
        """S."""
        return int(self.sphere_radius.shape[0])

    @property
    def num_links(self) -> int:
        """L, the number of compliant links."""
        return int(self.link_body.shape[0])

    def body_index(self, name: str) -> int:
        """Local index of body ``name`` (without prefix)."""
        if name not in self.body_names:
            raise ValueError(f"robot has no body {name!r}; bodies: {self.body_names}")
        return self.body_names.index(name)

    @classmethod
    def from_mjmodel(cls, model: mujoco.MjModel, *, prefix: str = PREFIX,
                     sphere_spacing: float = 1.25,
                     sphere_cover: SphereCover = "inscribed",
                     arm_links: int = 0) -> RobotGeometry:
        """Build from a compiled model that contains the robot (alone or in a scene).

        Args:
          model: compiled model; the robot's ancestors must be static (no joints above it).
          prefix: the robot's name prefix in ``model``.
          sphere_spacing: distance between neighbouring sphere centres along a capsule or box,
            in units of the capsule radius or the box's smallest half-size.
            ``"inscribed"``: 1.25 leaves at least 78 % of the capsule radius covered between
            two centres. ``"covering"``: each sphere's radius grows to cover its share of the
            geom, ``sqrt(r^2 + (d / 2)^2)`` for centres ``d`` apart along a capsule of radius
            ``r``, so a smaller spacing (e.g. 0.5: 3 % larger radii) means less excess.
          sphere_cover: ``"inscribed"`` (every sphere inside its geom: the hand as the fast
            model sees it touches late) or ``"covering"`` (the union of the spheres contains
            every geom: a capsule by spheres on its axis, a box by the circumscribed spheres of
            a grid of near-cubic cells, of side at most ``sphere_spacing`` times its smallest
            half-size; the hand as the fast model sees it touches no later than the real one).
          arm_links: how many of the arm's links nearest the sensor (on the chain from the
            base to the sensor body, counting the bodies with collision geoms) join the sphere
            model as rigid spheres (``in_hand`` false), fitted like the hand's; 0: the hand
            alone. Their bounding points for the table check stay.
        """
        if isinstance(arm_links, bool) or not isinstance(arm_links, int | np.integer) or \
                arm_links < 0:
            raise ValueError(f"arm_links must be an int >= 0, got {arm_links!r}")
        if not 0.2 <= sphere_spacing <= 2.0:
            raise ValueError(f"sphere_spacing must lie in [0.2, 2], got {sphere_spacing}")
        if sphere_cover not in SPHERE_COVERS:
            raise ValueError(f"sphere_cover must be one of {SPHERE_COVERS}, got {sphere_cover!r}")
        return _build_geometry(model, prefix, sphere_spacing, sphere_cover, int(arm_links))


def _subtree(model: mujoco.MjModel, root: int) -> list[int]:
    inside = {root}
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in inside:
            inside.add(b)
    return sorted(inside)


def _geom_spheres(model: mujoco.MjModel, g: int, spacing: float,
                  cover: SphereCover = "inscribed") -> list[tuple[np.ndarray, float]]:
    """Spheres (body-frame centre, radius) approximating geom ``g``: inscribed in it or, for
    ``cover="covering"``, with a union that contains it."""
    gtype, size = model.geom_type[g], model.geom_size[g]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[g])
    rot = rot.reshape(3, 3)
    if gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        local, radius = np.zeros((1, 3)), float(size[0])
    elif cover == "covering" and gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        # Centres d apart on the axis; a capsule point is within r of an axis point, which is
        # within d / 2 of a centre: radius sqrt(r^2 + (d / 2)^2) covers it.
        r, half = float(size[0]), float(size[1])
        n = max(1, math.ceil(2 * half / (spacing * r)) + 1)
        d = 2 * half / (n - 1) if n > 1 else 0.0
        local = np.stack([np.zeros(n), np.zeros(n), np.linspace(-half, half, n)], -1)
        radius = math.hypot(r, d / 2)
    elif cover == "covering" and gtype == mujoco.mjtGeom.mjGEOM_BOX:
        # A grid of cells of side <= spacing * min half-size; each cell is contained in its
        # circumscribed sphere (radius = half its diagonal), so their union contains the box.
        h = np.asarray(size[:3], np.float64)
        n = np.maximum(1, np.ceil(2 * h / (spacing * h.min()) - 1e-9)).astype(int)
        cell = h / n  # half sizes of one cell
        axes = [np.linspace(-hk + ck, hk - ck, nk) for hk, ck, nk in zip(h, cell, n, strict=True)]
        local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        radius = float(np.linalg.norm(cell))
    elif gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        radius, half = float(size[0]), float(size[1])
        n = max(1, math.ceil(2 * half / (spacing * radius)) + 1)
        local = np.stack([np.zeros(n), np.zeros(n), np.linspace(-half, half, n)], -1)
    elif gtype == mujoco.mjtGeom.mjGEOM_BOX:
        radius = float(np.min(size[:3]))
        axes = []
        for h in size[:3]:
            span = float(h) - radius
            n = 1 if span < 1e-9 else math.ceil(2 * span / (spacing * radius)) + 1
            axes.append(np.linspace(-span, span, n) if n > 1 else np.zeros(1))
        local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    else:
        raise ValueError(f"geom {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)!r}: type "
                         f"{mujoco.mjtGeom(gtype).name} has no sphere approximation")
    centers = local @ rot.T + model.geom_pos[g]
    return [(c, radius) for c in centers]


def _geom_bound_points(model: mujoco.MjModel, g: int) -> list[tuple[np.ndarray, float]]:
    """Points + clearance radii whose balls contain the arm geom ``g`` near its extremes."""
    gtype, size = model.geom_type[g], model.geom_size[g]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[g])
    rot = rot.reshape(3, 3)
    if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        local, radius = np.array([[0, 0, -size[1]], [0, 0, size[1]]]), float(size[0])
    elif gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        local, radius = np.zeros((1, 3)), float(size[0])
    elif gtype == mujoco.mjtGeom.mjGEOM_BOX:
        signs = np.stack(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij"), -1)
        local, radius = signs.reshape(-1, 3) * size[:3], 0.0
    else:
        raise ValueError(f"arm geom {g}: type {mujoco.mjtGeom(gtype).name} not supported")
    return [(c, radius) for c in local @ rot.T + model.geom_pos[g]]


def _geom_ids(model: mujoco.MjModel, b: int) -> range:
    return range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b])


def _arm_sphere_bodies(model: mujoco.MjModel, root: int, sensor: int, n: int) -> set[int]:
    """The ``n`` bodies with collision geoms nearest ``sensor`` on its chain to ``root``
    (neither included)."""
    out: list[int] = []
    b = int(model.body_parentid[sensor])
    while b != root and b > 0 and len(out) < n:
        if any(model.geom_group[g] in (RIGID_GROUP, COMPLIANT_GROUP) for g in _geom_ids(model, b)):
            out.append(b)
        b = int(model.body_parentid[b])
    if len(out) < n:
        raise ValueError(f"arm_links={n}: the arm has only {len(out)} links with collision "
                         "geoms above the sensor")
    return set(out)


def _build_geometry(model: mujoco.MjModel, prefix: str, spacing: float,
                    cover: SphereCover, arm_links: int = 0) -> RobotGeometry:
    body_id = mujoco.mjtObj.mjOBJ_BODY
    desc = describe(model, prefix=prefix)
    n_arm, n_hand = desc.n_arm, desc.n_hand
    root = _id(model, body_id, desc.base_body, prefix)
    bodies = _subtree(model, root)
    local = {b: i for i, b in enumerate(bodies)}
    names = tuple(mujoco.mj_id2name(model, body_id, b)[len(prefix):] for b in bodies)

    # The root's pose in the world: its ancestors carry no joints, so qpos0 kinematics is exact.
    b = model.body_parentid[root]
    while b != 0:
        if model.body_jntnum[b]:
            raise ValueError("robot base must be static: an ancestor body has joints")
        b = model.body_parentid[b]
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)

    qnames = [prefix + n for n in desc.arm_joints + desc.hand_joints]
    qindex = {}
    for k, n in enumerate(qnames):
        j = _id(model, mujoco.mjtObj.mjOBJ_JOINT, n[len(prefix):], prefix)
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"joint {n!r} must be a hinge")
        qindex[j] = k
    nq = len(qnames)

    nb = len(bodies)
    parent = np.full(nb, -1, np.int32)
    pos = np.zeros((nb, 3))
    quat = np.zeros((nb, 4))
    jnt_q = np.full((nb, 2), nq, np.int32)
    jnt_axis = np.tile(np.array([0.0, 0.0, 1.0]), (nb, 2, 1))
    jnt_anchor = np.zeros((nb, 2, 3))
    jnt_ref = np.zeros((nb, 2))
    depth = np.zeros(nb, int)
    for i, b in enumerate(bodies):
        if i == 0:
            pos[i], quat[i] = data.xpos[b], data.xquat[b]
        else:
            parent[i] = local[model.body_parentid[b]]
            depth[i] = depth[parent[i]] + 1
            pos[i], quat[i] = model.body_pos[b], model.body_quat[b]
        joints = range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b])
        if len(joints) > 2:
            raise ValueError(f"body {names[i]!r} has more than two joints")
        for s, j in enumerate(joints):
            if j not in qindex:
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
                raise ValueError(f"robot joint {name!r} is neither an arm nor a hand joint")
            jnt_q[i, s] = qindex[j]
            jnt_axis[i, s] = model.jnt_axis[j]
            jnt_anchor[i, s] = model.jnt_pos[j]
            jnt_ref[i, s] = model.qpos0[model.jnt_qposadr[j]]

    jid = [_id(model, mujoco.mjtObj.mjOBJ_JOINT, n, prefix)
           for n in desc.arm_joints + desc.hand_joints]
    lower = model.jnt_range[jid, 0]
    upper = model.jnt_range[jid, 1]
    if not np.all(model.jnt_limited[jid]):
        raise ValueError("all robot joints must have limits")

    wrist = local[_id(model, body_id, desc.wrist_body, prefix)]
    chain = [wrist]
    while parent[chain[-1]] >= 0:
        chain.append(int(parent[chain[-1]]))
    chain = tuple(reversed(chain))
    chain_q = jnt_q[list(chain)]
    if np.any(chain_q[:, 1] < nq) or np.any((chain_q[:, 0] >= n_arm) & (chain_q[:, 0] < nq)):
        raise ValueError("bodies from the base to the wrist may carry only one arm joint each")
    arm_chain_pos, arm_axis, arm_anchor = [], [], []
    for k in range(n_arm):
        hits = [(c, s) for c, i in enumerate(chain) for s in range(2) if jnt_q[i, s] == k]
        if len(hits) != 1 or (jnt_q[chain[hits[0][0]]] < nq).sum() != 1:
            raise ValueError(f"arm joint {desc.arm_joints[k]!r} must be the only joint of a "
                             "body on "
                             "the base-to-wrist chain")
        c, s = hits[0]
        arm_chain_pos.append(c)
        arm_axis.append(jnt_axis[chain[c], s])
        arm_anchor.append(jnt_anchor[chain[c], s])

    sweep_root = _id(model, body_id, desc.sensor_body, prefix)
    sweep_bodies = set(_subtree(model, sweep_root))
    hand_bodies = set(_subtree(model, _id(model, body_id, desc.wrist_body, prefix)))
    s_body, s_local, s_radius, s_rigid, s_link, s_hand = [], [], [], [], [], []
    link_body, link_point, a_body, a_local, a_radius = [], [], [], [], []
    link_of_body: dict[int, int] = {}
    arm_sphere = _arm_sphere_bodies(model, root, sweep_root, arm_links) if arm_links else set()
    for b in bodies:
        for g in _geom_ids(model, b):
            group = model.geom_group[g]
            if group not in (RIGID_GROUP, COMPLIANT_GROUP):
                continue
            if b not in sweep_bodies:
                if b != root:  # the base sits on the table by construction
                    for c, r in _geom_bound_points(model, g):
                        a_body.append(local[b])
                        a_local.append(c)
                        a_radius.append(r)
                if b not in arm_sphere:
                    continue
                group = RIGID_GROUP  # an arm link is rigid whatever its group
            compliant = group == COMPLIANT_GROUP
            if compliant and b not in link_of_body:
                if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
                    raise ValueError(f"compliant geom {g} must be a capsule")
                link_of_body[b] = len(link_body)
                link_body.append(local[b])
                link_point.append(model.geom_pos[g].copy())
            for c, r in _geom_spheres(model, g, spacing, cover):
                s_body.append(local[b])
                s_local.append(c)
                s_radius.append(r)
                s_rigid.append(not compliant)
                s_link.append(link_of_body[b] if compliant else -1)
                s_hand.append(b in hand_bodies)
    if not link_body:
        raise ValueError("robot has no compliant (group 3) geoms")

    hand_body = np.zeros(n_hand, np.int32)
    hand_slot = np.zeros(n_hand, np.int32)
    for i in range(nb):
        for s in range(2):
            if n_arm <= jnt_q[i, s] < nq:
                hand_body[jnt_q[i, s] - n_arm], hand_slot[jnt_q[i, s] - n_arm] = i, s
    link_joints = np.zeros((len(link_body), n_hand), bool)
    for li, b in enumerate(link_body):
        while b >= 0:
            link_joints[li, hand_body == b] = True
            b = parent[b]

    f32 = lambda x: jnp.asarray(np.asarray(x), jnp.float32)  # noqa: E731
    i32 = lambda x: jnp.asarray(np.asarray(x), jnp.int32)  # noqa: E731
    return RobotGeometry(
        body_parent=i32(parent), body_pos=f32(pos), body_quat=f32(quat), jnt_q=i32(jnt_q),
        jnt_axis=f32(jnt_axis), jnt_anchor=f32(jnt_anchor), jnt_ref=f32(jnt_ref),
        arm_lower=f32(lower[:n_arm]), arm_upper=f32(upper[:n_arm]),
        hand_lower=f32(lower[n_arm:]), hand_upper=f32(upper[n_arm:]),
        arm_axis=f32(arm_axis), arm_anchor=f32(arm_anchor),
        sphere_body=i32(s_body), sphere_local=f32(s_local), sphere_radius=f32(s_radius),
        rigid=jnp.asarray(np.asarray(s_rigid, bool)), link=i32(s_link),
        in_hand=jnp.asarray(np.asarray(s_hand, bool)),
        link_body=i32(link_body), link_point=f32(link_point),
        link_joints=jnp.asarray(link_joints), hand_jnt_body=i32(hand_body),
        hand_jnt_slot=i32(hand_slot),
        arm_point_body=i32(a_body), arm_point_local=f32(a_local),
        arm_point_radius=f32(a_radius),
        body_names=names, wrist_chain=chain, arm_chain_pos=tuple(arm_chain_pos),
        depth_rounds=max(1, math.ceil(math.log2(int(depth.max()) + 1))),
        description=desc,
    )
