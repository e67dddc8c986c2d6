"""The physics check of an outcome: the executed action replayed in MuJoCo at the belief's
most likely hypotheses, and the observed stop scored against physics' stop at each.

The planner's fast model (eqs. 10-13 on spheres inscribed in the hand) predicts the stop a
waypoint or two late and misses some contacts altogether, so a contact likelihood built on it
(``measurement="free_space_and_contact"``) sharpens the belief around wrong poses, and the
paper's free-space model (``"free_space"``) learns nothing from an early stop. The action that
was executed is one, and the hypotheses that hold the weight are few: replaying that one
action in the executor's own physics (:func:`nbpe.execute.execute_action`, the robot's MJCF,
its controller and the stop rule of eqs. 10-11) at each of the top hypotheses costs a few
seconds on a CPU, and gives each of them the stop that physics makes there.

Likelihood of the observed stop ``s`` (waypoint in ``[0, T]``, ``T``: completed) for a checked
hypothesis whose replay stopped at ``p``::

    p(s | h) = 1                                         if s = p = T
               eps + (1 - eps) exp(-(s - p)^2 / 2 sigma^2)   if s < T and p < T
               eps                                       otherwise (one stopped, one did not)

or, with ``sigma = 0``, ``1`` within ``window`` waypoints and ``eps`` outside. A particle is
not the object's pose but stands for the poses around it (a few mm and degrees wide after the
prior), whose stops differ by a waypoint or two: the Gaussian's ``sigma`` is that spread, and
``eps`` the chance that the right hypothesis' replay disagrees altogether (sensor noise, model
error).

Where the replay disagrees in kind (it stopped and the robot did not, or the reverse), one
replay is a knife edge: a path that passes a few mm from the handle completes, and the same
path a few mm over it stops, so a particle 3 deg from the truth can get ``eps`` for an action
that missed the true handle narrowly, and the weight goes to hypotheses far from the path that
agree by being elsewhere. With ``neighbour_position`` or ``neighbour_rotation_deg`` set, such a
hypothesis is also replayed at its neighbours in the table's plane (the resting pose's own
freedoms: turned by +-``neighbour_rotation_deg`` about the vertical through its origin, shifted
by +-``neighbour_position`` along the two horizontal axes), and its likelihood is the mean of
the likelihoods of its own and its neighbours' replays: the share of the poses it stands for
that agree. Where the kind agrees, the Gaussian stands for that spread already, and nothing
more is replayed (so the extra cost is paid only where the single replay is the knife edge).

Hypotheses that are not replayed (beyond ``top_k`` or past ``mass`` of the weight) can get
(``unchecked="kinematic"``) the same likelihood at their *kinematic* stop
(``nbpe.kinematic_stop``: the robot posed at each planned waypoint, MuJoCo's collision test in
the executor's geometry, no dynamics; about a millisecond a hypothesis, and within a waypoint
of physics' stop far more often than the fast model: ``experiments/results/stopmodel``), so
the stop weighs
every hypothesis, not only the heaviest few: with a broad belief (an object whose feature is
hidden: a hundred hypotheses alike) the replayed ones hold a fraction of the weight, and an
early stop at a hidden feature said nothing of the rest. By default (``unchecked="agree"``)
they get the likelihood of an exact agreement: neither confirmed nor refuted, they stay behind
the replayed ones that agree. Why that is the default although the kinematic stops agree with
physics: the likelihood, sharp enough for the replayed poses, is then applied to every
particle, and the belief settles on particles a few degrees from the truth before the
evidence can tell them apart (``experiments/results/evaluate/README.md``, session 12). The
free-space
evidence of the swept cells (eqs. 8-9) is applied before, by :func:`nbpe.gain.update_belief`.

**Where the hand was pushed** (``signature_sigma_deg > 0``). A stop says when the hand met
the object, not where on the hand or which way it was pushed; hypotheses that put a feature
in different places are often met at the same waypoint (the knob cylinder upside down: the
knob 2 cm lower, the same stop). What the sensors read at the reading the rule tripped at says
more: the wrist wrench's offset from its contact-free reference (a force's direction is the
contact's normal, the torque its lever arm) and the hand joints' deflection
(``ExecutionResult.signature``, each part scaled by its threshold). Where both the robot and a
replay stopped, the replay's signature is compared to the observed one by the angle ``theta``
between the two vectors, times::

    p(z | h) = eps_z + (1 - eps_z) exp(-theta^2 / 2 sigma_z^2)

(``sigma_z = signature_sigma_deg``, ``eps_z = signature_eps``): the direction, not the size,
since the reading at the trip is an impact's and its size depends on the step it fell on. The
floor is the share of replays near the truth whose contact begins on another part of the hand
(measured on the knob: ``experiments/results/evaluate/session23/signature_probe.log``). The
hypotheses not replayed get this factor's mean over the replayed ones' weights, its expected
value where it is unknown: an exact agreement's would lift them over every replayed one.
Where the first contact falls is a knife edge too: replays 1-2 mm and degrees from the truth
split between two parts of the hand (the knob's grasp: half of them 23 deg from the observed
direction), so with ``signature_turn_deg`` each replayed hypothesis is also replayed turned
both ways about the vertical and its factor is the mean over those of the three that stopped:
the share of the poses it stands for whose contact agrees (three times the replays).

On a real robot the replay is the robot's MuJoCo model, not the robot: the check is as good as
the model of the arm, hand and object (friction, mass); ``eps`` is the knob for that.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from nbpe.belief import Belief, log_normalize
from nbpe.execute import ExecConfig, execute_action
from nbpe.kinematic_stop import kinematic_stops
from nbpe.robot import RobotGeometry, SynergyParams
from nbpe.types import Actions, replace
from nbpe.validation import make_c_rollout

__all__ = ["UNCHECKED", "PhysicsCheck", "PhysicsCheckResult", "PhysicsPlanning", "PushCheck",
           "check_outcome", "check_outcome_table", "expected_check_gain", "physics_gains",
           "predicted_push", "push_refused", "replay_config", "signature_log_likelihood",
           "stop_log_likelihood"]


UNCHECKED = ("kinematic", "agree")
"""What :class:`PhysicsCheck` gives the hypotheses it does not replay (``unchecked``)."""


@dataclasses.dataclass(frozen=True)
class PhysicsCheck:
    """Settings of the physics check (hashable).

    Attributes:
      top_k: most hypotheses replayed per action (the heaviest first).
      mass: stop adding hypotheses once the checked ones hold this fraction of the weight.
      sigma: width (waypoints) of the Gaussian agreement of two stops; ``0``: the hard
        ``window``.
      window: with ``sigma = 0``, waypoints the observed stop may lie from physics' stop at a
        hypothesis and still agree with it.
      eps: likelihood floor, the probability that the right hypothesis' replay disagrees
        altogether (in (0, 0.5)).
      sub_waypoint: compare the stops at the physics step the rule tripped at
        (``ExecutionResult.stop_progress``, fractional waypoints; the observed one from
        ``Outcome.stop_progress``) instead of at the waypoint: a waypoint is ~5 mm of path,
        which at the mug's handle is ~5 deg, the success bound itself.
      neighbour_position: shift (m) of the neighbours replayed where a replay disagrees with
        the observed stop in kind (module docstring); ``0`` with ``neighbour_rotation_deg``
        ``0``: none.
      neighbour_rotation_deg: turn (deg) of those neighbours about the vertical.
      unchecked: the likelihood of the hypotheses not replayed: ``"agree"`` (default: that of
        an exact agreement, no evidence) or ``"kinematic"`` (the same likelihood at their
        kinematic stop, ``nbpe.kinematic_stop``; the waypoint, also with ``sub_waypoint``).
      signature_sigma_deg: width (deg) of the agreement of the observed and a replay's stop
        signature (where the hand was pushed; module docstring); ``0``: not compared. On by
        default (why: ``experiments/results/evaluate/README.md``, session 23: the knob
        cylinder's flip, which the stops alone left open).
      signature_eps: its floor, in (0, 1).
      signature_turn_deg: each replayed hypothesis is also replayed turned by
        ``+-signature_turn_deg`` about the vertical, and its signature term is the mean of
        the three (module docstring); ``0``: its own replay alone.
    """

    top_k: int = 32
    mass: float = 0.999
    sigma: float = 1.5
    window: int = 1
    eps: float = 0.05
    sub_waypoint: bool = False
    neighbour_position: float = 0.0
    neighbour_rotation_deg: float = 0.0
    unchecked: str = "agree"
    signature_sigma_deg: float = 5.0
    signature_eps: float = 0.3
    signature_turn_deg: float = 2.0

    def __post_init__(self) -> None:
        _check_signature_settings(self, "PhysicsCheck")
        if self.unchecked not in UNCHECKED:
            raise ValueError(f"PhysicsCheck.unchecked must be one of {UNCHECKED}, got "
                             f"{self.unchecked!r}")
        if not isinstance(self.top_k, int | np.integer) or self.top_k < 1:
            raise ValueError(f"PhysicsCheck.top_k must be a positive integer, got {self.top_k!r}")
        if not 0.0 < self.mass <= 1.0:
            raise ValueError(f"PhysicsCheck.mass must lie in (0, 1], got {self.mass}")
        if not isinstance(self.window, int | np.integer) or self.window < 0:
            raise ValueError(f"PhysicsCheck.window must be an integer >= 0, got {self.window!r}")
        if not (np.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"PhysicsCheck.sigma must be finite and >= 0, got {self.sigma}")
        if not 0.0 < self.eps < 0.5:
            raise ValueError(f"PhysicsCheck.eps must lie in (0, 0.5), got {self.eps}")
        if not (np.isfinite(self.neighbour_position) and 0.0 <= self.neighbour_position <= 0.05):
            raise ValueError("PhysicsCheck.neighbour_position must lie in [0, 0.05] m, got "
                             f"{self.neighbour_position}")
        if not (np.isfinite(self.neighbour_rotation_deg)
                and 0.0 <= self.neighbour_rotation_deg <= 90.0):
            raise ValueError("PhysicsCheck.neighbour_rotation_deg must lie in [0, 90], got "
                             f"{self.neighbour_rotation_deg}")

    @property
    def neighbours(self) -> int:
        """Neighbours replayed per hypothesis that disagrees in kind (0, 2, 4 or 6)."""
        return 2 * (self.neighbour_rotation_deg > 0) + 4 * (self.neighbour_position > 0)


@dataclasses.dataclass(frozen=True)
class PhysicsPlanning:
    """Settings of the physics re-ranking of the planner's best candidates (hashable).

    The update weighs the stop by physics' replay at the heaviest hypotheses (the check), so
    the information an action will bring is the information of *those* stops; the fast model's
    gain (eq. 18) can promise information that physics does not give: its stops are late and
    scattered where physics' agree (the model points are sparse on the surface the hand
    meets, and the table is not in it). The planner therefore replays its ``candidates`` best
    actions (by eq. 19's score) at the ``top_k`` heaviest hypotheses and executes the one whose
    replayed stops carry the most information under the check's own likelihood
    (:func:`expected_check_gain`).

    With ``stops="kinematic"`` the candidates' stops are their kinematic stops
    (``nbpe.kinematic_stop``) at *every* hypothesis with weight, as the check weighs the ones it
    does not replay (``PhysicsCheck.unchecked = "kinematic"``): one run of the robot alone per
    candidate, then about a millisecond a hypothesis, so the information counts the whole
    belief, not only its heaviest ``top_k``.

    Attributes:
      candidates: the fast model's best valid candidates replayed (``N``).
      top_k: heaviest hypotheses each is replayed at (``K``; the check's ``mass`` applies;
        ``stops="physics"`` only).
      stops: ``"physics"`` (replays) or ``"kinematic"`` (kinematic stops at every hypothesis).
      signature: with ``stops="physics"`` and the check's signature on
        (``PhysicsCheck.signature_sigma_deg > 0``), count the information of where the hand
        is pushed as well as of when it stops (:func:`expected_check_gain`): a touch whose
        stop is the same at two modes but whose contact normal is not (the knob cylinder
        upside down) is worth what the check will learn from it. Each stopped replay's
        turned copies are replayed as the check replays them (up to three times the
        replays). ``False``: the stop alone.
    """

    candidates: int = 8
    top_k: int = 16
    stops: str = "physics"
    signature: bool = True

    def __post_init__(self) -> None:
        if self.stops not in ("physics", "kinematic"):
            raise ValueError(f"PhysicsPlanning.stops must be 'physics' or 'kinematic', got "
                             f"{self.stops!r}")
        for name in ("candidates", "top_k"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"PhysicsPlanning.{name} must be a positive integer, got {v!r}")
        if not isinstance(self.signature, bool):
            raise ValueError(f"PhysicsPlanning.signature must be a bool, got {self.signature!r}")


@dataclasses.dataclass(frozen=True)
class PushCheck:
    """Settings of the push check of a chosen action (hashable).

    Before an action runs, it is replayed in the executor's physics at the belief's ``top_k``
    heaviest hypotheses; if the replays that move the object more than ``limit`` hold more
    than ``mass`` of their weight, the action is refused and the planner's next choice is
    checked, up to ``tries`` candidates. A grasp that closes round a part of the object the
    fast model does not see can drag it by centimetres without tripping the stopping rule.

    Attributes:
      limit: largest object displacement (m) an action may cause at a hypothesis.
      mass: refuse when the replays over ``limit`` hold more than this share of the replayed
        weight.
      top_k: heaviest hypotheses replayed (with positive weight).
      tries: candidates checked per action before the last one is run as it is.
    """

    limit: float = 0.005
    mass: float = 0.1
    top_k: int = 4
    tries: int = 6

    def __post_init__(self) -> None:
        if not (np.isfinite(self.limit) and self.limit > 0):
            raise ValueError(f"PushCheck.limit must be a positive length (m), got {self.limit}")
        if not 0.0 <= self.mass < 1.0:
            raise ValueError(f"PushCheck.mass must lie in [0, 1), got {self.mass}")
        for name in ("top_k", "tries"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"PushCheck.{name} must be a positive integer, got {v!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class PhysicsCheckResult:
    """What the check did for one action.

    Attributes:
      checked: ``[K]`` indices of the replayed hypotheses (heaviest first).
      physics_stop: ``[K]`` physics' stop waypoint at each (``T``: completed).
      agree: ``[K]`` whether the observed stop (and, where compared, the signature) agrees
        with it: its likelihood above one half.
      log_lik: ``[H]`` the log-likelihood applied to every hypothesis.
      checked_mass: weight the checked hypotheses held before the check.
      agreeing_mass: weight of the agreeing ones before the check.
      wall_s: seconds spent replaying.
      neighbour_replays: replays at neighbours of hypotheses that disagreed in kind, and at
        the turned copies of the signature's mean (``signature_turn_deg``).
      kinematic: ``[M]`` indices of the hypotheses scored at their kinematic stop
        (``PhysicsCheck.unchecked = "kinematic"``; empty otherwise).
      kinematic_stop: ``[M]`` their kinematic stop waypoints (``T``: no contact).
      kinematic_s: seconds spent on the kinematic stops.
      stop_distribution: ``[T + 1]`` the probability of each stop waypoint under the weights
        before the check, each hypothesis at its replayed or kinematic stop (the hypotheses
        neither replayed nor scored left out); empty where none was scored.
    """

    checked: np.ndarray
    physics_stop: np.ndarray
    agree: np.ndarray
    log_lik: np.ndarray
    checked_mass: float
    agreeing_mass: float
    wall_s: float
    neighbour_replays: int = 0
    kinematic: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    kinematic_stop: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.int64))
    kinematic_s: float = 0.0
    stop_distribution: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.float64))

    @property
    def scored(self) -> np.ndarray:
        """``[K + M]`` every hypothesis whose likelihood came from a stop: the replayed ones,
        then the kinematic ones."""
        return np.concatenate([self.checked, self.kinematic]).astype(np.int64)


def stop_log_likelihood(observed_stop: float, physics_stop: Any, n_waypoints: int, *,
                        eps: float, sigma: float = 0.0, window: int = 1) -> np.ndarray:
    """``[K]`` log p(observed stop | physics stopped at ``physics_stop [K]``) (module
    docstring). Stops are waypoints, or fractional waypoints (``stop_progress``: ``T``
    exactly when completed)."""
    p = np.asarray(physics_stop, np.float64)
    s = float(observed_stop)
    if s == n_waypoints:
        return np.where(p == n_waypoints, 0.0, np.log(eps))
    stopped = p < n_waypoints
    if sigma > 0:
        close = np.exp(-0.5 * ((p - s) / sigma) ** 2)
    else:
        close = (np.abs(p - s) <= window).astype(np.float64)
    return np.where(stopped, np.log(eps + (1.0 - eps) * close), np.log(eps))


def _check_signature_settings(config: Any, owner: str) -> None:
    """The ``signature_*`` fields shared by :class:`PhysicsCheck` and
    ``nbpe.turn_search.TurnSearch``."""
    sigma, eps, turn = (config.signature_sigma_deg, config.signature_eps,
                        config.signature_turn_deg)
    if not (np.isfinite(sigma) and 0.0 <= sigma <= 180.0):
        raise ValueError(f"{owner}.signature_sigma_deg must lie in [0, 180] deg, got {sigma}")
    if not 0.0 < eps < 1.0:
        raise ValueError(f"{owner}.signature_eps must lie in (0, 1), got {eps}")
    if not (np.isfinite(turn) and 0.0 <= turn <= 30.0):
        raise ValueError(f"{owner}.signature_turn_deg must lie in [0, 30] deg, got {turn}")


def signature_log_likelihood(observed: Any, replayed: Any, *, sigma_deg: float,
                             eps: float) -> np.ndarray:
    """``[K]`` log p(observed signature | a replay's) (module docstring): ``observed [D]``
    and ``replayed [K, D]`` stop signatures (``ExecutionResult.signature``), compared by the
    angle between them; ``0`` where either is all zero or not finite (nothing read: a replay
    that did not stop is scored by the stop alone), and everywhere for ``sigma_deg = 0``."""
    z = np.asarray(observed, np.float64).reshape(-1)
    r = np.asarray(replayed, np.float64)
    if r.ndim != 2 or r.shape[1] != z.shape[0]:
        raise ValueError(f"replayed signatures must be [K, {z.shape[0]}], got {r.shape}")
    if sigma_deg <= 0:
        return np.zeros(r.shape[0])
    return _pairwise_signature_log_lik(z[None], r, sigma_deg, eps)[0]


def _pairwise_signature_log_lik(z: np.ndarray, r: np.ndarray, sigma_deg: float,
                                eps: float) -> np.ndarray:
    """``[..., M, P]`` :func:`signature_log_likelihood` of each of ``z [..., M, D]`` against
    each of ``r [..., P, D]`` (``0`` where either read nothing), in one product."""
    def unit(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        norm = np.where(np.all(np.isfinite(x), axis=-1),
                        np.linalg.norm(np.nan_to_num(x), axis=-1), 0.0)
        read = norm > 1e-9
        return np.nan_to_num(x) / np.where(read, norm, 1.0)[..., None], read

    uz, read_z = unit(np.asarray(z, np.float64))
    ur, read_r = unit(np.asarray(r, np.float64))
    cos = np.einsum("...md,...pd->...mp", uz, ur)
    theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    ll = np.log(eps + (1.0 - eps) * np.exp(-0.5 * (theta / sigma_deg) ** 2))
    return np.where(read_z[..., :, None] & read_r[..., None, :], ll, 0.0)


def replay_config(exec_config: ExecConfig, *, stops_only: bool = False) -> ExecConfig:
    """The executor's settings without measurement noise: a replay is physics' answer at a
    hypothesis, not a second noisy measurement. ``stops_only``: a replay read for its stop
    and its signature alone (the check, the turn search, the planner's replays), so nothing
    after the stop is simulated (no hold, no retract: about a third of a replay's steps; the
    stop and the signature are those of the full replay, its displacements are not)."""
    quiet = dataclasses.replace(exec_config, ft_noise_force=0.0, ft_noise_torque=0.0,
                                joint_noise=0.0)
    return dataclasses.replace(quiet, hold_steps=0, retract=False) if stops_only else quiet


def _choose(w: np.ndarray, top_k: int, mass: float) -> np.ndarray:
    """The heaviest hypotheses of normalised weights ``w [H]`` with positive weight, at most
    ``top_k``, until they hold ``mass``."""
    order = np.argsort(-w, kind="stable")
    order = order[w[order] > 0][:top_k]
    cum = np.cumsum(w[order])
    n = int(np.searchsorted(cum, mass - 1e-12) + 1)
    return order[:min(n, order.size)]


def _neighbour_poses(poses: Any, vertical: Any, *, position: float,
                    rotation_deg: float) -> np.ndarray:
    """``[K, J, 7]`` the neighbours in the table's plane of ``poses [K, 7]`` (module
    docstring): turned by ``+-rotation_deg`` about ``vertical [3]`` (the world's z if it is
    zero, as in a model without gravity) through each pose's origin
    (when positive), then shifted by ``+-position`` (m) along two horizontal axes (when
    positive). ``J = 2 [rotation > 0] + 4 [position > 0]``."""
    poses = np.asarray(poses, np.float64)
    up = np.asarray(vertical, np.float64)
    norm = float(np.linalg.norm(up))
    up = up / norm if norm > 0 else np.array([0.0, 0.0, 1.0])  # no gravity: the world's z
    side = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    side = side / np.linalg.norm(side)
    moves = []  # (turn rad, shift [3])
    if rotation_deg > 0:
        moves += [(s * np.radians(rotation_deg), np.zeros(3)) for s in (1.0, -1.0)]
    if position > 0:
        moves += [(0.0, s * position * a) for a in (side, np.cross(up, side)) for s in (1, -1)]
    out = np.repeat(poses[:, None], len(moves), axis=1)
    rot = Rotation.from_quat(poses[:, [4, 5, 6, 3]])  # scipy's (x, y, z, w)
    for j, (turn, shift) in enumerate(moves):
        out[:, j, 3:] = (Rotation.from_rotvec(turn * up) * rot).as_quat()[:, [3, 0, 1, 2]]
        out[:, j, :3] = poses[:, :3] + shift
    return out


def check_outcome(belief: Belief, model: mujoco.MjModel, geom: RobotGeometry,
                  params: SynergyParams, action_one: Actions, observed_stop: int, *,
                  config: PhysicsCheck = PhysicsCheck(),
                  exec_config: ExecConfig = ExecConfig(),
                  observed_progress: float | None = None,
                  observed_signature: Any = None) -> tuple[Belief, PhysicsCheckResult]:
    """Replay ``action_one`` at the top hypotheses of ``belief`` and reweight by the observed
    stop (module docstring).

    Args:
      belief: the belief after the free-space update (``H`` hypotheses, normalised ``log_w``).
      model: the executor's MuJoCo model (scene + robot; the object is the free body
        ``"object"``).
      geom, params: the robot read from ``model``.
      action_one: the executed action.
      observed_stop: the stop waypoint the robot measured, in ``[0, T]``.
      exec_config: the executor's settings (the same controller and thresholds; measurement
        noise is not replayed).
      observed_progress: the observed stop in fractional waypoints (``stop_progress``), read
        with ``config.sub_waypoint``; ``None``: ``observed_stop``.
      observed_signature: ``[6 + NJ]`` what the sensors read at the stop
        (``ExecutionResult.signature``), compared with ``config.signature_sigma_deg > 0``;
        ``None``: not measured (the stop alone).
    Returns:
      ``(belief with reweighted, normalised log_w, PhysicsCheckResult)``. Poses are unchanged.
    """
    t_n = int(np.shape(action_one.q_arm)[0])
    if not 0 <= int(observed_stop) <= t_n:
        raise ValueError(f"observed_stop must lie in [0, T] = [0, {t_n}], got {observed_stop}")
    log_w = np.asarray(belief.log_w, np.float64)
    if not np.any(np.isfinite(log_w)):
        raise ValueError("check_outcome: every hypothesis has zero weight")
    w = np.exp(np.asarray(log_normalize(belief.log_w), np.float64))
    chosen = _choose(w, config.top_k, config.mass)
    quiet = replay_config(exec_config, stops_only=True)
    # The validation's C rollout: the executor itself, one fresh MjData per hypothesis.
    rollout = make_c_rollout(model, geom, params, quiet)
    one = jax.tree.map(lambda x: np.asarray(x)[None], action_one)
    replays = rollout(one, np.zeros(chosen.size, np.int64),
                      np.asarray(belief.poses, np.float64)[chosen])
    stops = np.asarray(replays.stop_time, np.int64)
    wall = float(rollout.stats["wall_s"])
    observed, replayed = int(observed_stop), stops
    if config.sub_waypoint:
        if observed_progress is not None and not (
                int(observed_stop) - 1 < observed_progress <= int(observed_stop)):
            raise ValueError(f"observed_progress {observed_progress} does not lie in "
                             f"(stop - 1, stop] for observed_stop {observed_stop}")
        observed = int(observed_stop) if observed_progress is None else float(observed_progress)
        replayed = np.asarray(replays.stop_progress, np.float64)
    use_signature = (config.signature_sigma_deg > 0 and observed_signature is not None
                     and int(observed_stop) < t_n)

    def signature_ll(rep: Any) -> np.ndarray:
        if not use_signature:
            return 0.0
        if rep.signature is None:
            raise ValueError("check_outcome: the replays recorded no stop signature")
        ll = signature_log_likelihood(observed_signature, rep.signature,
                                      sigma_deg=config.signature_sigma_deg,
                                      eps=config.signature_eps)
        return np.where(np.asarray(rep.stop_time) < t_n, ll, 0.0)  # stopped replays only

    ll_checked = stop_log_likelihood(observed, replayed, t_n, eps=config.eps,
                                     sigma=config.sigma, window=config.window)
    sig_checked = np.broadcast_to(signature_ll(replays), ll_checked.shape)
    n_turned = 0
    stopped = np.flatnonzero(stops < t_n)
    if use_signature and config.signature_turn_deg > 0 and stopped.size:
        # A particle stands for the poses around it, whose first contact may fall on another
        # part of the hand: its signature term is the mean over it and two turned copies,
        # over those that stopped (a copy that ran through read nothing). A hypothesis whose
        # own replay ran through keeps the stop's likelihood alone: its copies are not run.
        near = _neighbour_poses(np.asarray(belief.poses, np.float64)[chosen[stopped]],
                                -np.asarray(model.opt.gravity, np.float64), position=0.0,
                                rotation_deg=config.signature_turn_deg)
        n_turned = near.shape[0] * 2
        turned = rollout(one, np.zeros(n_turned, np.int64), near.reshape(-1, 7))
        wall += float(rollout.stats["wall_s"])
        sig_near = np.broadcast_to(signature_ll(turned), (n_turned,)).reshape(-1, 2)
        both = np.concatenate([sig_checked[stopped, None], sig_near], axis=1)
        read = np.concatenate([np.ones((stopped.size, 1), bool),
                               np.asarray(turned.stop_time).reshape(-1, 2) < t_n], axis=1)
        mean = np.sum(np.where(read, np.exp(both), 0.0), axis=1) / read.sum(1)
        sig_checked = sig_checked.copy()
        sig_checked[stopped] = np.log(np.maximum(mean, 1e-300))
    ll_checked = ll_checked + sig_checked
    # The unchecked hypotheses' signature is unknown: they get its expected likelihood under
    # the checked ones' weights (neither confirmed nor refuted), not an exact agreement's,
    # which would lift them over every checked one the signature disagrees with a little.
    w_c = w[chosen] / w[chosen].sum()
    sig_unchecked = float(np.log(np.sum(w_c * np.exp(sig_checked))))
    n_nb = 0
    if config.neighbours:
        # The knife edges: replays that stopped where the robot completed, or the reverse.
        edge = np.flatnonzero((stops == t_n) != (int(observed_stop) == t_n))
        if edge.size:
            near = _neighbour_poses(np.asarray(belief.poses, np.float64)[chosen[edge]],
                                   -np.asarray(model.opt.gravity, np.float64),
                                   position=config.neighbour_position,
                                   rotation_deg=config.neighbour_rotation_deg)
            j = near.shape[1]
            again = rollout(one, np.zeros(edge.size * j, np.int64), near.reshape(-1, 7))
            wall += float(rollout.stats["wall_s"])
            n_nb = edge.size * j
            at = (again.stop_progress if config.sub_waypoint else again.stop_time)
            ll_near = stop_log_likelihood(observed, np.asarray(at, np.float64), t_n,
                                          eps=config.eps, sigma=config.sigma,
                                          window=config.window)
            ll_near = (ll_near + signature_ll(again)).reshape(edge.size, j)
            both = np.concatenate([ll_checked[edge, None], ll_near], axis=1)
            ll_checked[edge] = np.logaddexp.reduce(both, axis=1) - np.log(j + 1)
    log_lik = np.full(log_w.shape, sig_unchecked)  # unchecked: the stop as an exact agreement
    log_lik[chosen] = ll_checked
    kin = np.zeros(0, np.int64)
    kin_stop = np.zeros(0, np.int64)
    kin_s = 0.0
    if config.unchecked == "kinematic":
        rest = np.ones(log_w.shape, bool)
        rest[chosen] = False
        kin = np.flatnonzero(rest & (w > 0))
        t0 = time.perf_counter()
        kin_stop = kinematic_stops(model, params, action_one,
                                   np.asarray(belief.poses, np.float64)[kin], exec_config=quiet)
        kin_s = time.perf_counter() - t0
        log_lik[kin] = sig_unchecked + stop_log_likelihood(
            int(observed_stop), kin_stop, t_n, eps=config.eps, sigma=config.sigma,
            window=config.window)
    idx = np.concatenate([chosen, kin])
    dist = np.bincount(np.concatenate([stops, kin_stop]).astype(np.int64),
                       weights=w[idx], minlength=t_n + 1).astype(np.float64)
    dist = dist / dist.sum() if dist.sum() > 0 else np.zeros(0, np.float64)
    new = log_w + log_lik
    new = new - np.logaddexp.reduce(new[np.isfinite(new)])
    agree = ll_checked > np.log(0.5)
    result = PhysicsCheckResult(
        checked=chosen, physics_stop=stops, agree=agree, log_lik=log_lik,
        checked_mass=float(w[chosen].sum()), agreeing_mass=float(w[chosen][agree].sum()),
        wall_s=wall, neighbour_replays=n_nb + n_turned, kinematic=kin, kinematic_stop=kin_stop,
        kinematic_s=kin_s, stop_distribution=dist)
    return replace(belief, log_w=jnp.asarray(new, jnp.float32)), result


def check_outcome_table(n_waypoints: int, config: PhysicsCheck = PhysicsCheck()) -> np.ndarray:
    """``[T + 1, T + 1]`` the check's likelihood as a distribution of the observed stop:
    entry ``[s, p]`` is :func:`stop_log_likelihood` of observing ``s`` where physics stops at
    ``p``, exponentiated and normalised over ``s`` (each column sums to 1)."""
    t_n = int(n_waypoints)
    table = np.stack([np.exp(stop_log_likelihood(s, np.arange(t_n + 1), t_n, eps=config.eps,
                                                 sigma=config.sigma, window=config.window))
                      for s in range(t_n + 1)])
    return table / table.sum(axis=0, keepdims=True)


def expected_check_gain(physics_stop: Any, weights: Any, table: np.ndarray, *,
                        signature: Any = None, read: Any = None, sigma_deg: float = 0.0,
                        eps: float = 0.3) -> np.ndarray:
    """``[N]`` the expected information (nats) of ``N`` actions' observed outcomes about the
    replayed hypotheses: the mutual information ``H(sum_k w_k q(. | p_nk)) - sum_k w_k
    H(q(. | p_nk))`` of the stop, with ``q = table`` (:func:`check_outcome_table`), ``p_nk =
    physics_stop [N, K]`` and ``w = weights [K]`` normalised. Zero when physics stops alike
    at every hypothesis; never negative.

    With ``signature [N, K, C, D]`` (each replay's stop signature and those of its ``C - 1``
    turned copies; ``read [N, K, C]``: which of them stopped and so read one) and
    ``sigma_deg > 0``, the outcome is the stop *and* the signature, weighed as the check
    weighs them (:func:`signature_log_likelihood`; a hypothesis' factor the mean over its
    copies that stopped). The signature's part is a sample: were hypothesis ``k`` the truth,
    the robot would read one of its copies' signatures ``z_kc``, so::

        I = sum_k w_k mean_c sum_s q(s | p_k) log(L_k(s, z_kc) / sum_j w_j L_j(s, z_kc))

    with ``L_j(s, z) = q(s | p_j) g_j(z)`` and ``g_j(z)`` the signature factor of ``j``
    (``1`` where ``s = T``, nothing read, or ``j`` did not stop). Its copies keep a knife edge
    (the contact starting on one part of the hand or another) from looking informative. Not
    below the stop's information where each hypothesis has one copy (``g <= 1 = g_k(z_k)``).
    """
    stops = np.asarray(physics_stop, np.int64)
    w = np.asarray(weights, np.float64)
    w = w / w.sum()
    q = table[:, stops]  # [T + 1, N, K]
    mix = np.einsum("snk,k->sn", q, w)

    def entropy(x: np.ndarray) -> np.ndarray:
        return -np.sum(np.where(x > 0, x * np.log(np.where(x > 0, x, 1.0)), 0.0), axis=0)

    if signature is None or sigma_deg <= 0:
        return np.maximum(entropy(mix) - np.einsum("nk,k->n", entropy(q), w), 0.0)
    sig = np.asarray(signature, np.float64)
    n, k = stops.shape
    if sig.ndim != 4 or sig.shape[:2] != (n, k):
        raise ValueError(f"signature must be [N, K, C, D] = [{n}, {k}, C, D], got {sig.shape}")
    c = sig.shape[2]
    ok = np.ones(sig.shape[:3], bool) if read is None else np.asarray(read, bool)
    t_n = table.shape[0] - 1
    ok = ok & (stops < t_n)[..., None]
    # g[n, k, c, j]: hypothesis j's factor (mean over its copies that read) for the signature
    # z_kc of hypothesis k's copy c; 1 where z_kc was not read or j read nothing.
    flat = sig.reshape(n, k * c, -1)
    pair = np.exp(_pairwise_signature_log_lik(flat, flat, sigma_deg, eps))
    pair = pair.reshape(n, k, c, k, c)  # [n, k, c, j, c']
    mask = ok[:, None, None]  # [n, 1, 1, j, c']: the copies of j that read
    mean = np.sum(np.where(mask, pair, 0.0), axis=4) / np.maximum(mask.sum(4), 1)
    g = np.where(ok[..., None] & ok.any(2)[:, None, None, :], mean, 1.0)
    has = ok.any(2)  # [N, K] hypotheses whose outcome carries a signature
    weight_c = np.where(has[..., None], ok / np.maximum(ok.sum(2, keepdims=True), 1),
                        np.eye(1, c, 0)[0])  # [N, K, C]: each stopped copy, or the first
    # Over the observed stop s: L_k(s, z_kc) and sum_j w_j L_j(s, z_kc), the signature read
    # at a stop (s < T) only.
    own = np.einsum("nkck->nkc", g)
    num = np.concatenate([q[:t_n, :, :, None] * own[None],
                          np.broadcast_to(q[t_n, :, :, None], (1, n, k, c))])
    den = np.concatenate([np.einsum("nkcj,snj,j->snkc", g, q[:t_n], w),
                          np.broadcast_to(np.einsum("nj,j->n", q[t_n], w)[None, :, None, None],
                                          (1, n, k, c))])
    term = np.where(num > 0, np.log(np.where(num > 0, num, 1.0))
                    - np.log(np.where(den > 0, den, 1.0)), 0.0)
    info = np.einsum("snk,nkc,snkc,k->n", q, weight_c, term, w)
    return np.maximum(info, 0.0)


def physics_gains(belief: Belief, model: mujoco.MjModel, geom: RobotGeometry,
                  params: SynergyParams, actions: Actions, *,
                  planning: PhysicsPlanning = PhysicsPlanning(),
                  config: PhysicsCheck = PhysicsCheck(),
                  exec_config: ExecConfig = ExecConfig()) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
    """Replay ``actions [N, ...]`` at the heaviest hypotheses of ``belief`` (or, with
    ``planning.stops = "kinematic"``, take their kinematic stops at every hypothesis with
    weight) and return ``(gain [N], stop [N, K], checked [K])``: the check's expected
    information per action (:func:`expected_check_gain`, times the replayed hypotheses'
    weight, since the unchecked ones learn nothing from the stop), the stops, and the
    hypotheses' indices.

    With ``planning.signature`` (replays only) and the check's ``signature_sigma_deg > 0``
    the information is that of the stop and the signature, each stopped replay's turned
    copies (``config.signature_turn_deg``) replayed too, as the check will replay them."""
    t_n = int(np.shape(actions.q_arm)[1])
    n = int(np.shape(actions.q_arm)[0])
    w = np.exp(np.asarray(log_normalize(belief.log_w), np.float64))
    quiet = replay_config(exec_config, stops_only=True)
    acts = jax.tree.map(np.asarray, actions)
    signature = read = None
    if planning.stops == "kinematic":
        chosen = np.flatnonzero(w > 0)
        poses = np.asarray(belief.poses, np.float64)[chosen]
        scratch = mujoco.MjData(model)
        stops = np.stack([kinematic_stops(model, params, jax.tree.map(lambda x, i=i: x[i], acts),
                                          poses, exec_config=quiet, geom=geom, data=scratch)
                          for i in range(n)])
    else:
        chosen = _choose(w, planning.top_k, config.mass)
        rollout = make_c_rollout(model, geom, params, quiet)
        poses = np.asarray(belief.poses, np.float64)[chosen]
        first = rollout(acts, np.repeat(np.arange(n), chosen.size), np.tile(poses, (n, 1)))
        stops = np.asarray(first.stop_time, np.int64).reshape(n, chosen.size)
        if planning.signature and config.signature_sigma_deg > 0:
            signature, read = _planning_signatures(model, rollout, acts, poses, first, stops,
                                                   config)
    table = check_outcome_table(t_n, config)
    gains = expected_check_gain(stops, w[chosen], table, signature=signature, read=read,
                                sigma_deg=config.signature_sigma_deg,
                                eps=config.signature_eps) * float(w[chosen].sum())
    return gains, stops, chosen


def _planning_signatures(model, rollout, acts, poses, first, stops, config):
    """``(signature [N, K, C, D], read [N, K, C])`` of the planner's replays ``first`` (``N``
    actions at ``K`` poses) and, with ``config.signature_turn_deg``, of the stopped ones'
    copies turned both ways (``C = 3``; else ``C = 1``)."""
    n, k = stops.shape
    t_n = int(np.shape(acts.q_arm)[1])
    own = np.asarray(first.signature, np.float64).reshape(n, k, 1, -1)
    read = (stops < t_n)[..., None]
    if config.signature_turn_deg <= 0 or not read.any():
        return own, read
    where = np.argwhere(stops < t_n)  # [M, 2]: (action, hypothesis)
    near = _neighbour_poses(poses[where[:, 1]], -np.asarray(model.opt.gravity, np.float64),
                            position=0.0, rotation_deg=config.signature_turn_deg)  # [M, 2, 7]
    turned = rollout(acts, np.repeat(where[:, 0], 2), near.reshape(-1, 7))
    sig = np.zeros((n, k, 3, own.shape[-1]))
    ok = np.zeros((n, k, 3), bool)
    sig[:, :, :1], ok[:, :, :1] = own, read
    sig[where[:, 0], where[:, 1], 1:] = np.asarray(turned.signature,
                                                   np.float64).reshape(-1, 2, own.shape[-1])
    ok[where[:, 0], where[:, 1], 1:] = np.asarray(turned.stop_time).reshape(-1, 2) < t_n
    return sig, ok


def predicted_push(belief: Belief, model: mujoco.MjModel, geom: RobotGeometry,
                   params: SynergyParams, action_one: Actions, *,
                   config: PushCheck = PushCheck(),
                   exec_config: ExecConfig = ExecConfig()) -> tuple[float, np.ndarray,
                                                                    np.ndarray]:
    """Replay ``action_one`` at the heaviest hypotheses of ``belief`` (:class:`PushCheck`) and
    return ``(share, displacement [K], checked [K])``: the share of the replayed weight whose
    object moved more than ``config.limit``, each replay's largest object displacement (m;
    at the stop or after backing out, whichever is larger) and the replayed indices."""
    share, disp, chosen = _replay_pushes(belief, model, geom, params, action_one, config,
                                         exec_config, early=False)
    return share, disp, chosen


def push_refused(belief: Belief, model: mujoco.MjModel, geom: RobotGeometry,
                 params: SynergyParams, action_one: Actions, *,
                 config: PushCheck = PushCheck(),
                 exec_config: ExecConfig = ExecConfig()) -> bool:
    """Whether the push check refuses ``action_one``: :func:`predicted_push`'s ``share`` above
    ``config.mass``, decided with as few replays as the weights allow (heaviest first, until
    the pushing weight is over the bound or the weight left cannot bring it there)."""
    share, _, _ = _replay_pushes(belief, model, geom, params, action_one, config, exec_config,
                                 early=True)
    return share > config.mass


def _replay_pushes(belief, model, geom, params, action_one, config, exec_config, *,
                   early: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """The replays of :func:`predicted_push`; with ``early``, stopped once the decision is
    known (the displacements not replayed are NaN, and ``share`` is then only decisive)."""
    w = np.exp(np.asarray(log_normalize(belief.log_w), np.float64))
    chosen = _choose(w, config.top_k, 1.0)
    quiet = replay_config(exec_config)
    jnt = model.body("object").jntadr[0]
    qadr, vadr = int(model.jnt_qposadr[jnt]), int(model.jnt_dofadr[jnt])
    one = jax.tree.map(np.asarray, action_one)
    disp = np.full(chosen.size, np.nan)
    total = float(w[chosen].sum()) if chosen.size else 1.0
    over, left = 0.0, total
    for k, i in enumerate(chosen):
        data = mujoco.MjData(model)
        data.qpos[qadr:qadr + 7] = np.asarray(belief.poses, np.float64)[i]
        data.qvel[vadr:vadr + 6] = 0.0
        mujoco.mj_forward(model, data)
        res = execute_action(model, data, geom, params, one, config=quiet)
        disp[k] = max(float(res.displacement_pos), float(res.displacement_pos_at_stop))
        left -= float(w[i])
        if disp[k] > config.limit:
            over += float(w[i])
        if early and (over / total > config.mass or (over + left) / total <= config.mass):
            break
    return over / total, disp, chosen
