"""Which parts of a robot MJCF nbpe reads, found in a compiled model by a few conventions
(:class:`RobotDescription`, :func:`describe`).

The arm and hand are not given by a list of names: nbpe finds them in the kinematic tree.

- **Base**: the robot's single top-level body (its ancestors carry no joints).
- **Wrist**: the body ``hand_base`` (the hand frame of ``nbpe.types.Actions``: z along the
  fingers; the primitives' lead directions below are in it).
- **Arm joints**: the hinge joints on the chain from the base to the wrist, base first, one per
  body, each with limits and a ``position`` actuator on it (found by its transmission, any
  name). 6 or 7 (any number >= 1) work; the IK is damped least squares on the chain.
- **Hand joints**: every joint below the wrist, in the file's order: hinges with limits and a
  positive ``stiffness`` (``E`` of eq. 12) whose ``springref`` is the open posture. Every other
  joint of the robot is an error.
- **Hand actuation**, one of two kinds (``RobotDescription.hand_kind``):

  - ``"synergy"``: a fixed tendon ``synergy`` over hand joints (``R`` of eq. 12, its
    coefficients) and a ``position`` actuator ``synergy_motor`` on it whose ``ctrlrange`` is
    ``[slack, closed]`` (the SoftHand's adaptive synergy; a tendon-driven underactuated
    gripper the same); the hand joints need a positive ``stiffness``. Such a hand is made
    rigid by stiffening it (``nbpe.robot.stiffen_hand``).
  - ``"position"``: a rigid gripper, no ``synergy`` tendon but a ``position`` actuator on
    every hand joint; the numeric ``nbpe_hand_closed`` (one value per hand joint, rad) is the
    closed posture, ``nbpe_hand_open`` the open one (default the joints' ``qpos0``). The
    fingers follow ``q_open + sigma (q_closed - q_open)``; the hand counts as rigid
    everywhere. It offers grasp and poke (the closed gripper, tip first), no spring: a spring
    needs fingers that give.
- **Poke posture** (synergy hands, optional): a joint equality ``poke_<joint>`` per hand
  joint, inactive, ``polycoef[0]`` the locked posture. Without any, the hand offers no poke.
- **Wrist F/T**: a site ``ft_site`` with a ``force`` sensor ``wrist_force`` and a ``torque``
  sensor ``wrist_torque`` on it, and the F/T sensor body ``ft_sensor`` (the wrist or an
  ancestor of it on the arm chain): the sphere model covers it and everything below it.
- **Sphere model**: collision geoms (spheres, capsules, boxes) in group 2 (rigid links) and
  group 3 (compliant links, capsules) in the subtree of ``ft_sensor``; group 2/3 geoms of the arm
  above it bound the arm for the table check.

Any of the names above can be replaced in the file by ``<custom><text name="nbpe_<role>"
data="<name>"/></custom>`` with role ``wrist_body``, ``sensor_body``, ``ft_site``,
``force_sensor``, ``torque_sensor``, ``tendon``, ``motor`` or ``poke_prefix``. Optional
numerics: ``nbpe_ready_arm`` (one value per arm joint, rad: the IK's seed posture, the hand in
front of the base; default :data:`BUILTIN_READY_ARM` for the built-in arm's joints, else the
joints' ``qpos0`` clipped to their limits), ``nbpe_lead`` (9
values: the hand-frame direction that leads along the approach for spring, grasp and poke;
default ``-x``, ``+x``, ``+z``, the SoftHand's back, palm and index tip), and the text
``nbpe_primitives`` (space-separated subset of spring, grasp, poke; default all the robot
supports).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

PRIMITIVE_NAMES = ("spring", "grasp", "poke")
"""The primitives' names in ``nbpe.actions.PRIMITIVES`` order."""
DEFAULT_LEAD = ((-1.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
"""Hand-frame lead direction of spring, grasp and poke (the SoftHand's back, palm, index)."""
ROLE_DEFAULTS = {"wrist_body": "hand_base", "sensor_body": "ft_sensor", "ft_site": "ft_site",
                 "force_sensor": "wrist_force", "torque_sensor": "wrist_torque",
                 "tendon": "synergy", "motor": "synergy_motor", "poke_prefix": "poke_"}
"""The conventional name of each role (``nbpe_<role>`` custom texts override them)."""
BUILTIN_READY_ARM = {tuple(f"lwr_a{i}" for i in range(1, 8)): (0.0, 0.6, 0.0, 1.2, 0.0, 0.9, 0.0)}
"""The built-in arm's ready posture (rad; its MJCF names the arm joints ``lwr_a1 .. lwr_a7``):
the hand in front of the base, palm down."""
RIGID_GROUP, COMPLIANT_GROUP = 2, 3
_SPHERE_TYPES = tuple(int(t) for t in (mujoco.mjtGeom.mjGEOM_SPHERE,
                                        mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX))


class RobotDescriptionError(ValueError):
    """A model whose robot misses parts nbpe needs; ``problems`` lists them."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__("; ".join(self.problems))


@dataclasses.dataclass(frozen=True)
class RobotDescription:
    """The robot's parts by name (without the model's prefix); hashable, so it can be a static
    field of ``nbpe.robot.RobotGeometry``.

    Attributes:
      base_body, wrist_body, sensor_body: the arm base, the hand frame body, the F/T sensor
        body (root of the sphere model).
      arm_joints: ``[n_arm]`` hinge joints, base to wrist. arm_actuators: their position
        actuators, same order.
      hand_joints: ``[NJ]`` hinge joints below the wrist, in model order.
      ft_site, force_sensor, torque_sensor: as in the module docstring.
      hand_kind: ``"synergy"`` or ``"position"`` (module docstring).
      tendon, motor: the synergy tendon and its actuator (``""`` for a position gripper).
      hand_actuators: ``[NJ]`` the position gripper's finger actuators (empty for synergy).
      hand_open, hand_closed: ``[NJ]`` the position gripper's postures (rad; empty for synergy).
      poke_equalities: ``[NJ]`` joint equalities of the poke posture, or empty.
      tip_sites: sites below the wrist whose names end in ``_tip`` (for test loads).
      ready_arm: ``[n_arm]`` the IK's seed posture (rad).
      lead: ``[3][3]`` hand-frame lead direction per primitive.
      primitives: the primitives the robot offers.
    """

    base_body: str
    wrist_body: str
    sensor_body: str
    arm_joints: tuple[str, ...]
    arm_actuators: tuple[str, ...]
    hand_joints: tuple[str, ...]
    ft_site: str
    force_sensor: str
    torque_sensor: str
    tendon: str
    motor: str
    poke_equalities: tuple[str, ...]
    tip_sites: tuple[str, ...]
    ready_arm: tuple[float, ...]
    lead: tuple[tuple[float, float, float], ...]
    primitives: tuple[str, ...]
    hand_kind: str = "synergy"
    hand_actuators: tuple[str, ...] = ()
    hand_open: tuple[float, ...] = ()
    hand_closed: tuple[float, ...] = ()

    @property
    def n_arm(self) -> int:
        return len(self.arm_joints)

    @property
    def n_hand(self) -> int:
        return len(self.hand_joints)


def describe(model: mujoco.MjModel, *, prefix: str = "robot/",
             require_arm: bool = True) -> RobotDescription:
    """The :class:`RobotDescription` of the robot whose names carry ``prefix`` in ``model``;
    ``RobotDescriptionError`` listing every missing part otherwise. ``require_arm=False``
    accepts a robot without arm joints (the hand on a fixed mount)."""
    desc, problems = discover(model, prefix=prefix, require_arm=require_arm)
    if problems:
        raise RobotDescriptionError(problems)
    assert desc is not None
    return desc


def _name(model: mujoco.MjModel, kind: mujoco.mjtObj, i: int, prefix: str) -> str:
    return (mujoco.mj_id2name(model, kind, i) or "")[len(prefix):]


def _custom(model: mujoco.MjModel, prefix: str, role: str) -> str:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXT, f"{prefix}nbpe_{role}")
    if i < 0:
        return ROLE_DEFAULTS.get(role, "")
    adr, size = model.text_adr[i], model.text_size[i]
    return bytes(model.text_data[adr:adr + size]).split(b"\0")[0].decode().strip()


def _numeric(model: mujoco.MjModel, prefix: str, name: str) -> np.ndarray | None:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, f"{prefix}nbpe_{name}")
    if i < 0:
        return None
    adr, size = model.numeric_adr[i], model.numeric_size[i]
    return np.asarray(model.numeric_data[adr:adr + size], np.float64)


def _subtree(model: mujoco.MjModel, root: int) -> list[int]:
    inside = {root}
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in inside:
            inside.add(b)
    return sorted(inside)


def discover(model: mujoco.MjModel, *, prefix: str = "robot/", require_arm: bool = True
             ) -> tuple[RobotDescription | None, list[str]]:
    """``(description, problems)``: the description (None if a part is missing) and every
    requirement of the module docstring that the model's robot misses, as short phrases."""
    obj = mujoco.mjtObj
    problems: list[str] = []
    role = {r: _custom(model, prefix, r) for r in ROLE_DEFAULTS}

    def find(kind: mujoco.mjtObj, name: str, what: str) -> int:
        i = mujoco.mj_name2id(model, kind, prefix + name)
        if i < 0:
            problems.append(f"no {what} {name!r}")
        return i

    named = [b for b in range(1, model.nbody)
             if (mujoco.mj_id2name(model, obj.mjOBJ_BODY, b) or "").startswith(prefix)]
    roots = [b for b in named if not (mujoco.mj_id2name(
        model, obj.mjOBJ_BODY, int(model.body_parentid[b])) or "").startswith(prefix)]
    if len(roots) != 1:
        problems.append(f"the robot needs exactly one top-level (base) body, found {len(roots)} "
                        f"with prefix {prefix!r} (was the robot attached with it?)")
        return None, problems
    base = roots[0]
    robot_bodies = _subtree(model, base)
    wrist = find(obj.mjOBJ_BODY, role["wrist_body"], "wrist body")
    sensor = find(obj.mjOBJ_BODY, role["sensor_body"], "F/T sensor body")
    site = find(obj.mjOBJ_SITE, role["ft_site"], "F/T site")
    for key, kind in (("force_sensor", mujoco.mjtSensor.mjSENS_FORCE),
                      ("torque_sensor", mujoco.mjtSensor.mjSENS_TORQUE)):
        s = find(obj.mjOBJ_SENSOR, role[key], "wrist sensor")
        if s >= 0 and (model.sensor_type[s] != kind or model.sensor_objid[s] != site):
            problems.append(f"sensor {role[key]!r} must be a {kind.name[7:].lower()} sensor on "
                            f"site {role['ft_site']!r}")
    if wrist < 0:
        return None, problems

    chain = [wrist]
    while chain[-1] != base and chain[-1] > 0:
        chain.append(int(model.body_parentid[chain[-1]]))
    chain = chain[::-1]
    if chain[0] != base:
        problems.append(f"wrist body {role['wrist_body']!r} is not below the base body")
        return None, problems
    if sensor >= 0 and sensor not in chain:
        problems.append(f"F/T sensor body {role['sensor_body']!r} must be the wrist body or an "
                        "ancestor of it")
    if model.body_jntnum[base]:
        problems.append("the base body must not carry joints")
    hand_bodies = _subtree(model, wrist)
    jname = lambda j: _name(model, obj.mjOBJ_JOINT, j, prefix)  # noqa: E731
    arm, arm_act = [], []
    for b in chain[1:]:
        joints = list(range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]))
        if b == wrist or not joints:
            continue
        if len(joints) > 1:
            problems.append(f"arm body {_name(model, obj.mjOBJ_BODY, b, prefix)!r} carries "
                            "more than one joint")
        j = joints[0]
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            problems.append(f"arm joint {jname(j)!r} is not a hinge")
        if not model.jnt_limited[j]:
            problems.append(f"arm joint {jname(j)!r} has no limits")
        acts = [a for a in range(model.nu) if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
                and model.actuator_trnid[a, 0] == j]
        if len(acts) != 1:
            problems.append(f"arm joint {jname(j)!r} needs one (position) actuator, has "
                            f"{len(acts)}")
        else:
            arm_act.append(_name(model, obj.mjOBJ_ACTUATOR, acts[0], prefix))
        arm.append(j)
    if model.body_jntnum[wrist]:
        problems.append(f"the wrist body {role['wrist_body']!r} must not carry joints")
    if require_arm and not arm:
        problems.append(f"no arm joints: no hinge between the base body and the wrist body "
                        f"{role['wrist_body']!r}")
    hand = [j for j in range(model.njnt) if model.jnt_bodyid[j] in hand_bodies]
    other = [j for j in range(model.njnt) if model.jnt_bodyid[j] in robot_bodies
             and j not in hand and j not in arm]
    for j in other:
        problems.append(f"joint {jname(j)!r} is neither on the arm chain nor below the wrist")
    if not hand:
        problems.append(f"no hand joints below the wrist body {role['wrist_body']!r}")
    hand_acts = [[a for a in range(model.nu)
                  if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
                  and model.actuator_trnid[a, 0] == j] for j in hand]
    gripper = bool(hand) and all(len(a) == 1 for a in hand_acts) and mujoco.mj_name2id(
        model, obj.mjOBJ_TENDON, prefix + role["tendon"]) < 0
    for j in hand:
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            problems.append(f"hand joint {jname(j)!r} is not a hinge")
        if not model.jnt_limited[j]:
            problems.append(f"hand joint {jname(j)!r} has no limits")
        if not gripper and not model.jnt_stiffness[j] > 0:
            problems.append(f"hand joint {jname(j)!r} needs a positive stiffness")
    if gripper:
        return _finish_gripper(model, prefix, role, problems, base, wrist, sensor, arm, arm_act,
                               hand, hand_acts, hand_bodies, robot_bodies)

    tendon = mujoco.mj_name2id(model, obj.mjOBJ_TENDON, prefix + role["tendon"])
    if tendon < 0:
        problems.append(f"no synergy tendon {role['tendon']!r} (a rigid gripper instead needs "
                        "a position actuator on every hand joint)")
    if tendon >= 0:
        adr, num = model.tendon_adr[tendon], model.tendon_num[tendon]
        if np.any(model.wrap_type[adr:adr + num] != mujoco.mjtWrap.mjWRAP_JOINT):
            problems.append(f"tendon {role['tendon']!r} must be a fixed (joint) tendon")
        elif not set(model.wrap_objid[adr:adr + num].tolist()) <= set(hand):
            problems.append(f"tendon {role['tendon']!r} couples joints outside the hand")
    motor = find(obj.mjOBJ_ACTUATOR, role["motor"], "synergy actuator")
    if motor >= 0 and tendon >= 0 and (model.actuator_trntype[motor] != mujoco.mjtTrn.mjTRN_TENDON
                                       or model.actuator_trnid[motor, 0] != tendon):
        problems.append(f"actuator {role['motor']!r} must drive tendon {role['tendon']!r}")

    _check_geoms(model, prefix, role, problems, sensor, robot_bodies)
    ready, lead_t = _ready_and_lead(model, prefix, arm, problems)
    poke_names = [role["poke_prefix"] + jname(j) for j in hand]
    poke_ids = [mujoco.mj_name2id(model, obj.mjOBJ_EQUALITY, prefix + n) for n in poke_names]
    has_poke = all(i >= 0 for i in poke_ids)
    if not has_poke and any(i >= 0 for i in poke_ids):
        missing = [n for n, i in zip(poke_names, poke_ids, strict=True) if i < 0]
        problems.append(f"no poke equality {missing[0]!r} (a poke posture needs one per hand "
                        "joint)")
    offered = PRIMITIVE_NAMES if has_poke else PRIMITIVE_NAMES[:2]
    prims = _primitives(model, prefix, offered, problems, "poke needs the poke equalities")
    if problems:
        return None, problems
    return RobotDescription(
        base_body=_name(model, obj.mjOBJ_BODY, base, prefix), wrist_body=role["wrist_body"],
        sensor_body=role["sensor_body"], arm_joints=tuple(jname(j) for j in arm),
        arm_actuators=tuple(arm_act), hand_joints=tuple(jname(j) for j in hand),
        ft_site=role["ft_site"], force_sensor=role["force_sensor"],
        torque_sensor=role["torque_sensor"], tendon=role["tendon"], motor=role["motor"],
        poke_equalities=tuple(poke_names) if has_poke else (),
        tip_sites=_tips(model, prefix, hand_bodies), ready_arm=ready, lead=lead_t,
        primitives=prims), []


def _finish_gripper(model: mujoco.MjModel, prefix: str, role: dict[str, str],
                    problems: list[str], base: int, wrist: int, sensor: int, arm: list[int],
                    arm_act: list[str], hand: list[int], hand_acts: list[list[int]],
                    hand_bodies: list[int], robot_bodies: list[int]
                    ) -> tuple[RobotDescription | None, list[str]]:
    """The rest of :func:`discover` for a position-controlled (rigid) gripper."""
    obj = mujoco.mjtObj
    _check_geoms(model, prefix, role, problems, sensor, robot_bodies)
    ready, lead_t = _ready_and_lead(model, prefix, arm, problems)
    lo, hi = model.jnt_range[hand, 0], model.jnt_range[hand, 1]
    postures = {}
    for key, default in (("open", model.qpos0[model.jnt_qposadr[hand]]), ("closed", None)):
        q = _numeric(model, prefix, f"hand_{key}")
        if q is None and default is None:
            problems.append(f"a position-controlled gripper needs the numeric 'nbpe_hand_{key}' "
                            f"({len(hand)} values, one per hand joint)")
            continue
        q = np.clip(default, lo, hi) if q is None else q
        if q.shape != (len(hand),):
            problems.append(f"numeric 'nbpe_hand_{key}' must hold {len(hand)} values (one per "
                            f"hand joint), has {q.size}")
        elif np.any(q < lo) or np.any(q > hi):
            problems.append(f"numeric 'nbpe_hand_{key}' lies outside the hand joints' limits")
        postures[key] = tuple(float(v) for v in q)
    if postures.get("open") == postures.get("closed"):
        problems.append("the gripper's open and closed postures are the same")
    prims = _primitives(model, prefix, PRIMITIVE_NAMES[1:], problems,
                        "a rigid gripper has no spring")
    if problems:
        return None, problems
    name = lambda kind, i: _name(model, kind, i, prefix)  # noqa: E731
    return RobotDescription(
        base_body=name(obj.mjOBJ_BODY, base), wrist_body=role["wrist_body"],
        sensor_body=role["sensor_body"], arm_joints=tuple(name(obj.mjOBJ_JOINT, j) for j in arm),
        arm_actuators=tuple(arm_act), hand_joints=tuple(name(obj.mjOBJ_JOINT, j) for j in hand),
        ft_site=role["ft_site"], force_sensor=role["force_sensor"],
        torque_sensor=role["torque_sensor"], tendon="", motor="", poke_equalities=(),
        tip_sites=_tips(model, prefix, hand_bodies), ready_arm=ready, lead=lead_t,
        primitives=prims, hand_kind="position",
        hand_actuators=tuple(name(obj.mjOBJ_ACTUATOR, a[0]) for a in hand_acts),
        hand_open=postures["open"], hand_closed=postures["closed"]), []


def _check_geoms(model: mujoco.MjModel, prefix: str, role: dict[str, str], problems: list[str],
                 sensor: int, robot_bodies: list[int]) -> None:
    """The sphere model's collision geoms (module docstring)."""
    obj = mujoco.mjtObj
    if sensor >= 0:
        sub = np.isin(model.geom_bodyid, _subtree(model, sensor))
        for group, what in ((RIGID_GROUP, "rigid (F/T sensor, palm)"),
                            (COMPLIANT_GROUP, "compliant (phalanx)")):
            if not np.any(sub & (model.geom_group == group)):
                problems.append(f"no {what} collision geom in group {group} under "
                                f"{role['sensor_body']!r}")
    in_robot = np.isin(model.geom_bodyid, robot_bodies)
    for g in np.flatnonzero(in_robot & np.isin(model.geom_group, (RIGID_GROUP, COMPLIANT_GROUP))):
        if int(model.geom_type[g]) not in _SPHERE_TYPES:
            problems.append(f"geom {_name(model, obj.mjOBJ_GEOM, g, prefix)!r} in group "
                            f"{model.geom_group[g]}: type "
                            f"{mujoco.mjtGeom(model.geom_type[g]).name[7:].lower()} is not a "
                            "sphere, capsule or box")
        elif model.geom_group[g] == COMPLIANT_GROUP and \
                model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
            problems.append(f"compliant geom {_name(model, obj.mjOBJ_GEOM, g, prefix)!r} must be "
                            "a capsule")


def _ready_and_lead(model: mujoco.MjModel, prefix: str, arm: list[int], problems: list[str]
                    ) -> tuple[tuple[float, ...], tuple[tuple[float, float, float], ...]]:
    """The IK's seed posture and the primitives' lead directions (module docstring)."""
    ready = _numeric(model, prefix, "ready_arm") if arm else np.zeros(0)
    builtin = BUILTIN_READY_ARM.get(tuple(_name(model, mujoco.mjtObj.mjOBJ_JOINT, j, prefix)
                                          for j in arm))
    if ready is None and builtin is not None:
        ready = np.asarray(builtin)
    elif ready is None:
        ready = np.clip(model.qpos0[model.jnt_qposadr[arm]], model.jnt_range[arm, 0],
                        model.jnt_range[arm, 1]) if arm else np.zeros(0)
    elif ready.shape != (len(arm),):
        problems.append(f"numeric 'nbpe_ready_arm' must hold {len(arm)} values (one per arm "
                        f"joint), has {ready.size}")
    lead = _numeric(model, prefix, "lead")
    if lead is None:
        lead_t = DEFAULT_LEAD
    elif lead.shape != (9,) or np.any(np.abs(np.linalg.norm(lead.reshape(3, 3), axis=1) - 1)
                                      > 1e-6):
        problems.append("numeric 'nbpe_lead' must hold 3 unit vectors (9 values)")
        lead_t = DEFAULT_LEAD
    else:
        lead_t = tuple(tuple(float(v) for v in row) for row in lead.reshape(3, 3))
    return tuple(float(v) for v in ready), lead_t


def _primitives(model: mujoco.MjModel, prefix: str, offered: tuple[str, ...],
                problems: list[str], why: str) -> tuple[str, ...]:
    """The primitives of the text ``nbpe_primitives`` (default: all ``offered``)."""
    listed = _custom(model, prefix, "primitives")
    prims = tuple(listed.split()) if listed else offered
    for p in prims:
        if p not in offered:
            problems.append(f"primitive {p!r} in 'nbpe_primitives' is not one the robot offers "
                            f"{offered} ({why})")
    if not prims:
        problems.append("text 'nbpe_primitives' lists no primitive")
    return prims


def _tips(model: mujoco.MjModel, prefix: str, hand_bodies: list[int]) -> tuple[str, ...]:
    return tuple(_name(model, mujoco.mjtObj.mjOBJ_SITE, s, prefix) for s in range(model.nsite)
                 if model.site_bodyid[s] in hand_bodies
                 and _name(model, mujoco.mjtObj.mjOBJ_SITE, s, prefix).endswith("_tip"))
