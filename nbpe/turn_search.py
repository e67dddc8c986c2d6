"""The reported pose refined past the particles: a search over the turn about the vertical,
scored by physics' replays of every executed action.

After a few actions the belief's weight sits on a handful of the prior's particles, a few
degrees apart, and the estimate can be no finer than they are: on the default scene the
seeds that end 5-8 deg off have most of their weight within 15 deg of the truth but no
particle within 4 deg of it (``experiments/results/evaluate/README.md``, session 11). The
evidence itself is finer. The stop of an action, measured at the control step the rule tripped at
(``Outcome.stop_progress``, 1/25 of a waypoint), moves with the object's turn about the
vertical by about a waypoint per 5 deg where the hand meets the mug's handle, and physics
reproduces it: replayed at poses turned 1 deg apart around the truth, the replays' stops
agree with the observed ones best within a degree or two of it.

So, once the loop has ended, the reported estimate ``x`` (``EpisodeConfig.estimator``) is
turned about the vertical through its centroid (the resting pose's free rotation; the
position of the centroid is kept) by the offsets ``d_i`` of a grid of ``step_deg`` over
``+-range_deg``, those no further than ``spread_factor`` times the belief's rotation spread
(the search refines within the belief's own uncertainty) and, while the best turn is the
outermost one on a side, a step further on that side (``follow_edge``: a belief collapsed to
one particle understates its own error), and each turned pose ``x_i`` is scored by
everything measured:

    log pi(x_i) = log p(view | x_i) + sum_k log p(s_k | physics' stop at x_i, action k)

the first term is eq. 1's score of the view (``nbpe.refine.view_log_score``; with
``TurnSearch.grid`` also the grid's occupancy term of eqs. 2-3 on the final grid, resample-
move's ``footprint_log_ratio``), the second the physics check's likelihood of each observed
stop against the
action replayed at ``x_i`` in the executor's physics (``nbpe.physics_check.
stop_log_likelihood``, at the physics step, width ``sigma`` waypoints, floor ``eps``). The
refined estimate is the turn by the posterior mean of the offsets over the contiguous run of
the grid around the best score within ``keep_nats`` of it (a 1-D quadrature of the mode; the
run keeps a second, separate mode out of the mean).

**Other modes** (``TurnSearch.modes > 1``). A belief over a nearly symmetric object whose
feature the camera does not see keeps separate modes (the knob cylinder upside down: the same
view, the knob 2 cm lower) that five touches seldom settle, and the estimator reports the
heavier. The belief weighed each touch by replays at its heaviest hypotheses of the time
only (the rest got the check's mean term), and at particles a few degrees apart, where the
first contact's place is a knife edge. So the heaviest hypothesis of each other mode holding
``mode_mass`` of the weight (:func:`other_modes`) is searched too, on the same evidence, and
reported instead where its best turn scores more than ``switch_nats`` above the estimate's
(:func:`choose_mode`): every executed action replayed at the same turns around each mode.

A body of revolution about the vertical is unchanged by the turn: the search is skipped
(:func:`search_turn` returns the estimate with ``skipped`` set). Cost: ``N x K`` replays in
MuJoCo's C engine (``N = 2 range / step + 1`` turns, ``K`` executed actions), about a second
each on a CPU; the episode reports them under ``"turn search"``.

Shapes: ``N`` turns, ``K`` executed actions.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from nbpe import belief as belief_mod
from nbpe import physics_check, refine, se3
from nbpe.execute import ExecConfig
from nbpe.robot import RobotGeometry, SynergyParams
from nbpe.types import Actions
from nbpe.validation import make_c_rollout

__all__ = ["TurnSearch", "TurnSearchResult", "choose_mode", "other_modes", "search_turn",
           "turned_poses"]


@dataclasses.dataclass(frozen=True)
class TurnSearch:
    """Settings of the turn search of the reported pose (hashable; module docstring).

    Attributes:
      range_deg: the largest turn searched, either way (deg).
      step_deg: spacing of the turns (deg).
      sigma: width of the agreement of the observed and the replayed stop, in waypoints at
        the physics step (``PhysicsCheck.sigma`` with ``sub_waypoint``).
      eps: the likelihood floor of a replay that disagrees altogether (``PhysicsCheck.eps``).
      keep_nats: the turns averaged are the contiguous run around the best one scoring within
        this of it.
      spread_factor: turn the estimate no further than this many times the belief's
        weighted rotation spread (``nbpe.belief.pose_spread``, modulo the object's
        symmetries; at least two steps); turns beyond are neither replayed nor kept.
        ``None``: the whole range. The search refines the estimate within the belief's own
        uncertainty: the belief holds evidence its terms do not (the prior's full eq. 1
        score, the grid), and where that has pinned the turn (a thin plate in view: a
        spread of 2-3 deg) a broad, lopsided score over the whole range would pull the mean
        off by a degree or two.
      follow_edge: while the best turn is the outermost one searched on a side, search one
        step further on that side (up to ``range_deg``): the evidence then says the pose
        lies beyond the belief's spread, which a collapsed belief (one particle left, its
        spread a degree or two) understates. The turns kept stay those searched, so a broad
        score with its best inside the reach still cannot pull the mean past it.
      view: include the view's eq. 1 term.
      grid: include the grid's occupancy term (eqs. 2-3 with the swept free space). Off by
        default: the replays already say where the hand could pass at each turn, with the
        robot's and the object's exact geometry, and the grid says it again in 5 mm cells,
        whose footprint changes cell by cell as the pose turns (steps of 0.2-0.5 nats per
        degree, as large as the replays' signal; session 11 in
        ``experiments/results/evaluate/README.md``).
      signature_sigma_deg, signature_eps: the agreement of the observed and the replayed
        stop signatures (where the hand was pushed; ``PhysicsCheck.signature_sigma_deg`` and
        ``signature_eps``), added to each action's stop term where both stopped; ``0``: not
        compared.
      signature_turn_deg: the signature term at each turn is the mean of the agreements at
        the turns within this of it that stopped (``PhysicsCheck.signature_turn_deg``: the
        poses a turn stands for); ``0``: its own.
      modes: the estimate's mode and up to ``modes - 1`` others of the belief are searched,
        and the one whose best turn scores highest is reported (:func:`other_modes`,
        :func:`choose_mode`; module docstring); ``1``: the estimate's alone.
      mode_mass: a mode is searched when it holds at least this share of the weight.
      mode_separation_deg: hypotheses more than this (deg, modulo the symmetries) or
        ``mode_separation`` (m, at the centroid) from every mode found so far begin a new one.
      mode_separation: see ``mode_separation_deg``.
      switch_nats: another mode is reported only where its best score beats the estimate's
        by more than this (the estimate's mode holds the belief's weight, which the score
        does not count).
    """

    range_deg: float = 12.0
    step_deg: float = 1.0
    sigma: float = 0.5
    eps: float = 0.05
    keep_nats: float = 3.0
    spread_factor: float | None = 1.5
    follow_edge: bool = True
    view: bool = True
    grid: bool = False
    signature_sigma_deg: float = 5.0
    signature_eps: float = 0.3
    signature_turn_deg: float = 2.0
    modes: int = 1
    mode_mass: float = 0.05
    mode_separation_deg: float = 30.0
    mode_separation: float = 0.01
    switch_nats: float = 2.0

    def __post_init__(self) -> None:
        physics_check._check_signature_settings(self, "TurnSearch")
        if isinstance(self.modes, bool) or not isinstance(self.modes, int | np.integer) or \
                self.modes < 1:
            raise ValueError(f"TurnSearch.modes must be a positive integer, got {self.modes!r}")
        if not 0.0 < self.mode_mass <= 1.0:
            raise ValueError(f"TurnSearch.mode_mass must lie in (0, 1], got {self.mode_mass}")
        if not (np.isfinite(self.mode_separation_deg) and 0.0 < self.mode_separation_deg
                <= 180.0):
            raise ValueError("TurnSearch.mode_separation_deg must lie in (0, 180], got "
                             f"{self.mode_separation_deg}")
        if not (np.isfinite(self.mode_separation) and self.mode_separation > 0):
            raise ValueError("TurnSearch.mode_separation must be positive (m), got "
                             f"{self.mode_separation}")
        if not (np.isfinite(self.switch_nats) and self.switch_nats >= 0):
            raise ValueError(f"TurnSearch.switch_nats must be >= 0, got {self.switch_nats}")
        if not (np.isfinite(self.range_deg) and 0.0 < self.range_deg <= 90.0):
            raise ValueError(f"TurnSearch.range_deg must lie in (0, 90], got {self.range_deg}")
        if not (np.isfinite(self.step_deg) and 0.0 < self.step_deg <= self.range_deg):
            raise ValueError(f"TurnSearch.step_deg must lie in (0, range_deg], got "
                             f"{self.step_deg}")
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"TurnSearch.sigma must be positive (waypoints), got {self.sigma}")
        if not 0.0 < self.eps < 0.5:
            raise ValueError(f"TurnSearch.eps must lie in (0, 0.5), got {self.eps}")
        if not isinstance(self.follow_edge, bool | np.bool_):
            raise ValueError(f"TurnSearch.follow_edge must be a bool, got {self.follow_edge!r}")
        if not (np.isfinite(self.keep_nats) and self.keep_nats >= 0):
            raise ValueError(f"TurnSearch.keep_nats must be >= 0, got {self.keep_nats}")
        if self.spread_factor is not None and not (np.isfinite(self.spread_factor)
                                                   and self.spread_factor > 0):
            raise ValueError(f"TurnSearch.spread_factor must be positive or None, got "
                             f"{self.spread_factor}")

    def reach_deg(self, spread_deg: float | None) -> float:
        """The largest turn searched (deg) for a belief of rotation spread ``spread_deg``
        (``None``: unknown, the whole range)."""
        if self.spread_factor is None or spread_deg is None or not np.isfinite(spread_deg):
            return self.range_deg
        return float(min(self.range_deg, max(self.spread_factor * spread_deg,
                                             2.0 * self.step_deg)))

    @property
    def offsets_deg(self) -> np.ndarray:
        """``[N]`` the turns searched (deg), symmetric about 0 and including it."""
        n = int(np.floor(self.range_deg / self.step_deg + 1e-9))
        return self.step_deg * np.arange(-n, n + 1, dtype=np.float64)


@dataclasses.dataclass(frozen=True, eq=False)
class TurnSearchResult:
    """What the search found.

    Attributes:
      pose: ``[7]`` the refined estimate (position + wxyz).
      offset_deg: its turn from the estimate searched from (deg).
      offsets_deg: ``[N]`` the turns searched.
      log_lik: ``[N]`` the total score of each turn (NaN where skipped; ``-inf`` beyond the
        reach).
      reach_deg: the largest turn searched (``TurnSearch.reach_deg``, or further with
        ``TurnSearch.follow_edge``).
      check: ``[N]`` its physics term, ``sum_k log p(s_k | replay)``.
      view, grid: ``[N]`` the view and grid terms, each less its largest value, computed
        whenever ``evidence`` is given (the view's where it holds one) and included in
        ``log_lik`` as ``TurnSearch.view`` / ``grid`` say; zeros otherwise.
      stops: ``[K, N]`` the replayed stop (fractional waypoints, ``T``: completed) of each
        action at each turn (NaN beyond the reach).
      kept: ``(first, last)`` indices of the run averaged.
      replays: replays run.
      wall_s: seconds spent.
      skipped: why the search did not run (``None``: it ran).
      best_score: the best turn's score, ``max(log_lik)`` with the maxima the view and grid
        terms are reported less added back: comparable between searches from other poses on
        the same evidence (:func:`choose_mode`); NaN where skipped.
      start: ``[7]`` the pose searched from (the estimate, or another mode's hypothesis).
      mode: which pose was reported: 0 the estimate's mode, ``i`` the ``i``-th other mode.
      mode_scores: each searched mode's ``best_score`` (the estimate's first).
    """

    pose: np.ndarray
    offset_deg: float
    offsets_deg: np.ndarray
    log_lik: np.ndarray
    reach_deg: float
    check: np.ndarray
    view: np.ndarray
    grid: np.ndarray
    stops: np.ndarray
    kept: tuple[int, int]
    replays: int
    wall_s: float
    skipped: str | None = None
    best_score: float = float("nan")
    start: np.ndarray | None = None
    mode: int = 0
    mode_scores: tuple[float, ...] = ()

    @property
    def mode_margin(self) -> float:
        """How much better (nats) the reported mode's best turn scored than the best other
        mode searched (``mode_scores``): small where the executed actions cannot tell the
        modes apart (the knob cylinder upside down, ``experiments/results/evaluate/
        README.md``, session 24); ``inf`` where no other mode was searched."""
        others = [x for i, x in enumerate(self.mode_scores) if i != self.mode]
        if not others:
            return float("inf")
        return float(self.mode_scores[self.mode] - max(others))

    def summary(self) -> dict[str, Any]:
        """The JSON-ready record of the search that ``metrics.json``, the state folder's
        history and the evaluation logs keep: ``offset_deg``, ``kept_deg`` (the first and
        last turn averaged), ``replays``, ``wall_s``, ``reach_deg``, ``skipped``, ``mode``,
        ``mode_scores`` and ``mode_margin`` (``None`` where no other mode was searched)."""
        margin = self.mode_margin
        return {"offset_deg": float(self.offset_deg),
                "kept_deg": [float(self.offsets_deg[i]) for i in self.kept],
                "replays": int(self.replays), "wall_s": float(self.wall_s),
                "reach_deg": float(self.reach_deg), "skipped": self.skipped,
                "mode": int(self.mode), "mode_scores": [float(x) for x in self.mode_scores],
                "mode_margin": margin if np.isfinite(margin) else None}


def turned_poses(pose: np.ndarray, center: np.ndarray, up: np.ndarray,
                 offsets_deg: np.ndarray) -> np.ndarray:
    """``[N, 7]`` ``pose [7]`` turned about the axis ``up [3]`` (world) through its point
    ``center [3]`` (object frame) by each of ``offsets_deg [N]``; that point stays put."""
    pose = np.asarray(pose, np.float64)
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    rot = Rotation.from_quat(pose[[4, 5, 6, 3]])  # scipy's (x, y, z, w)
    c = pose[:3] + rot.apply(np.asarray(center, np.float64))
    turns = Rotation.from_rotvec(np.radians(np.asarray(offsets_deg, np.float64))[:, None]
                                 * up[None])
    out = np.empty((turns.as_quat().shape[0], 7))
    out[:, :3] = c + turns.apply(pose[:3] - c)
    out[:, 3:] = (turns * rot).as_quat()[:, [3, 0, 1, 2]]
    return out


def _kept_run(score: np.ndarray, keep_nats: float) -> tuple[int, int]:
    """``(first, last)``: the contiguous run around the argmax of ``score`` within
    ``keep_nats`` of its maximum."""
    i = int(np.argmax(score))
    lo = hi = i
    floor = score[i] - keep_nats
    while lo > 0 and score[lo - 1] >= floor:
        lo -= 1
    while hi < score.size - 1 and score[hi + 1] >= floor:
        hi += 1
    return lo, hi


def _turn_mean(log_p: np.ndarray, read: np.ndarray, half: int) -> np.ndarray:
    """``[M]`` the log of the mean of ``exp(log_p)`` over the turns within ``half`` grid
    steps of each (consecutive turns) that ``read`` a signature; ``0`` where the turn itself
    read none."""
    p = np.where(read, np.exp(log_p), 0.0)
    n = read.astype(np.float64)
    if half > 0:
        kernel = np.ones(2 * half + 1)
        p, n = np.convolve(p, kernel, "same"), np.convolve(n, kernel, "same")
    return np.where(read, np.log(np.maximum(p / np.maximum(n, 1.0), 1e-300)), 0.0)


def search_turn(estimate: np.ndarray, *, model: mujoco.MjModel, geom: RobotGeometry,
                params: SynergyParams, actions: Sequence[Actions],
                stops: Sequence[tuple[int, float | None]], symmetry: se3.Symmetry,
                evidence: refine.Evidence | None = None,
                spread_deg: float | None = None,
                config: TurnSearch = TurnSearch(),
                exec_config: ExecConfig = ExecConfig(),
                signatures: Sequence[Any] | None = None) -> TurnSearchResult:
    """Refine ``estimate [7]`` by the turn search (module docstring).

    Args:
      estimate: the pose to search from (the belief's reported estimate).
      model, geom, params: the executor's MuJoCo model (scene + robot, the object the free
        body ``"object"``) and the robot read from it.
      actions: the ``K`` executed actions (each with no batch axis), in order.
      stops: each one's observed stop, ``(stop_time, stop_progress)`` (waypoints; ``T``:
        completed).
      symmetry: the object's symmetries; its ``center`` is the point the turn keeps in place.
      evidence: the view + grid evidence on the final grid (``nbpe.refine.evidence``);
        ``None``: physics' stops alone (``config.view`` / ``grid`` pick the terms).
      spread_deg: the belief's rotation spread (deg), which bounds the turns searched
        (``TurnSearch.spread_factor``); ``None``: the whole range.
      exec_config: the executor's settings (replayed without measurement noise).
      signatures: each action's observed stop signature (``[6 + NJ]``, or ``None`` where not
        measured), compared with ``config.signature_sigma_deg > 0``; ``None``: none.
    Returns:
      :class:`TurnSearchResult`; with no action, or a body of revolution about the vertical,
      the estimate itself (``skipped`` says why).
    """
    t0 = time.perf_counter()
    est = np.asarray(estimate, np.float64)
    if est.shape != (7,) or not np.all(np.isfinite(est)):
        raise ValueError(f"search_turn: estimate must be a finite [7] pose, got {est.shape}")
    if len(actions) != len(stops):
        raise ValueError(f"search_turn: {len(actions)} actions but {len(stops)} stops")
    if signatures is None:
        signatures = [None] * len(actions)
    if len(signatures) != len(actions):
        raise ValueError(f"search_turn: {len(actions)} actions but {len(signatures)} "
                         f"signatures")
    offsets = config.offsets_deg
    n = offsets.size
    up = -np.asarray(model.opt.gravity, np.float64)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 0 else np.array([0.0, 0.0, 1.0])

    def unchanged(why: str) -> TurnSearchResult:
        return TurnSearchResult(pose=est, offset_deg=0.0, offsets_deg=offsets,
                                log_lik=np.full(n, np.nan), reach_deg=0.0,
                                check=np.zeros(n),
                                view=np.zeros(n), grid=np.zeros(n),
                                stops=np.zeros((len(actions), n)), kept=(n // 2, n // 2),
                                replays=0, wall_s=time.perf_counter() - t0, skipped=why,
                                start=est)

    if not actions:
        return unchanged("no action was executed")
    if symmetry.axis is not None:
        axis = Rotation.from_quat(est[[4, 5, 6, 3]]).apply(np.asarray(symmetry.axis))
        if abs(float(axis @ up)) > np.cos(np.radians(1.0)):
            return unchanged("the object is a body of revolution about the vertical")
    poses = turned_poses(est, symmetry.center, up, offsets)
    quiet = physics_check.replay_config(exec_config, stops_only=True)
    rollout = make_c_rollout(model, geom, params, quiet)
    t_ns = [int(np.shape(a.q_arm)[0]) for a in actions]
    for k, (t_n, (stop_time, _)) in enumerate(zip(t_ns, stops, strict=True)):
        if not 0 <= int(stop_time) <= t_n:
            raise ValueError(f"search_turn: stop {stop_time} of action {k} outside [0, {t_n}]")
    half = int(round(config.signature_turn_deg / config.step_deg))
    stop_ll = np.zeros((len(actions), n))     # each action's stop term per turn
    sig_ll = np.zeros((len(actions), n))      # its signature term, where the turn stopped
    sig_read = np.zeros((len(actions), n), bool)
    replayed = np.full((len(actions), n), np.nan)
    done = np.zeros(n, bool)

    def replay(new: np.ndarray) -> None:
        """Replay every action at the turns ``new`` (a mask of turns not yet replayed)."""
        for k, (action, (stop_time, progress)) in enumerate(zip(actions, stops, strict=True)):
            one = jax.tree.map(lambda x: np.asarray(x)[None], action)
            rep = rollout(one, np.zeros(int(new.sum()), np.int64), poses[new])
            replayed[k, new] = np.asarray(rep.stop_progress, np.float64)
            observed = float(stop_time) if progress is None else float(progress)
            stop_ll[k, new] = physics_check.stop_log_likelihood(
                observed, replayed[k, new], t_ns[k], eps=config.eps, sigma=config.sigma)
            if config.signature_sigma_deg > 0 and signatures[k] is not None \
                    and stop_time < t_ns[k]:
                sig_ll[k, new] = physics_check.signature_log_likelihood(
                    signatures[k], rep.signature, sigma_deg=config.signature_sigma_deg,
                    eps=config.signature_eps)
                sig_read[k, new] = np.asarray(rep.stop_time) < t_ns[k]
        done[new] = True

    def physics_term() -> np.ndarray:
        """``[N]`` the stop and signature terms summed over the actions (``-inf`` at turns
        not replayed): the signature averaged over the replayed turns within ``half``."""
        total = stop_ll.sum(axis=0)
        for k in range(len(actions)):
            total = total + _turn_mean(sig_ll[k], sig_read[k] & done, half)
        return np.where(done, total, -np.inf)

    view, grid = np.zeros(n), np.zeros(n)
    top = 0.0  # the view and grid terms' maxima, which they are reported less
    if evidence is not None:
        x = jnp.asarray(poses, jnp.float32)
        x = se3.make_pose(se3.position(x), se3.quat_normalize(se3.quaternion(x)))
        if evidence.view is not None:
            view = np.asarray(refine.view_log_score(x, evidence.view), np.float64)
            top += config.view * float(np.max(view))
            view = view - np.max(view)
        # The grid term is computed (and reported) even where the score leaves it out.
        grid = np.asarray(refine.footprint_log_ratio(
            x, evidence.collision_points, evidence.cell_log_ratio, evidence.spec), np.float64)
        top += config.grid * float(np.max(grid))
        grid = grid - np.max(grid)
    reach = config.reach_deg(spread_deg)
    below, above = reach, reach  # the turns searched: -below <= d <= above
    while True:
        inside = (offsets >= -below - 1e-9) & (offsets <= above + 1e-9)
        if (inside & ~done).any():
            replay(inside & ~done)
        check = physics_term()
        score = check + config.view * view + config.grid * grid
        if not config.follow_edge:
            break
        # The best turn on an edge of the turns searched: the evidence points past the
        # belief's spread, so the search goes one step further on that side.
        # (The outermost turns are offsets[0] and offsets[-1], within range_deg: the range
        # need not be a multiple of the step.)
        best = offsets[int(np.argmax(score))]
        first, last = offsets[inside][[0, -1]]
        if best <= first + 1e-9 and first > offsets[0] + 1e-9:
            below = -first + config.step_deg
        elif best >= last - 1e-9 and last < offsets[-1] - 1e-9:
            above = last + config.step_deg
        else:
            break
    lo, hi = _kept_run(score, config.keep_nats)
    w = np.exp(score[lo:hi + 1] - score[lo:hi + 1].max())
    offset = float(np.sum(w * offsets[lo:hi + 1]) / np.sum(w))
    pose = turned_poses(est, symmetry.center, up, np.array([offset]))[0]
    return TurnSearchResult(pose=pose, offset_deg=offset, offsets_deg=offsets, log_lik=score,
                            reach_deg=float(max(below, above)), check=check, view=view,
                            grid=grid, stops=replayed, kept=(lo, hi),
                            replays=int(done.sum()) * len(actions),
                            wall_s=time.perf_counter() - t0,
                            best_score=float(np.max(score)) + top, start=est)


def other_modes(poses: Any, log_w: Any, estimate: Any, symmetry: se3.Symmetry, *,
                config: TurnSearch = TurnSearch()) -> np.ndarray:
    """``[M, 7]`` the heaviest hypothesis of each of the belief's other modes, heaviest mode
    first, at most ``config.modes - 1`` (``M = 0`` for ``modes = 1``).

    Greedy, heaviest hypothesis first: one further than ``config.mode_separation_deg`` (or
    ``mode_separation`` m at the centroid, modulo ``symmetry``) from ``estimate [7]`` and from
    every mode found so far begins a new mode; every hypothesis counts towards the first mode
    within those bounds (the estimate's first): ``nbpe.belief.mode_labels`` with ``first =
    estimate`` and no cap on the modes. A mode is kept when it holds ``config.mode_mass`` of
    the weight of ``poses [H, 7]``, ``log_w [H]``."""
    if config.modes <= 1:
        return np.zeros((0, 7))
    p = np.asarray(poses, np.float64)
    lw = np.asarray(log_w, np.float64)
    if p.ndim != 2 or p.shape[1] != 7 or lw.shape != (p.shape[0],):
        raise ValueError(f"other_modes: poses must be [H, 7] and log_w [H], got {p.shape} and "
                         f"{lw.shape}")
    if not np.isfinite(lw).any():
        return np.zeros((0, 7))
    # Every mode found (no cap), mode 0 the estimate's: the belief's own split.
    modes = belief_mod.mode_labels(p, lw, symmetry, belief_mod.ModeSplit(
        config.mode_separation_deg, config.mode_separation, max_modes=p.shape[0] + 1),
        first=estimate)
    others = np.arange(1, modes.first.shape[0])
    keep = [j for j in others[np.argsort(-modes.mass[1:], kind="stable")]
            if modes.mass[j] >= config.mode_mass][:config.modes - 1]
    return modes.first[keep].reshape(-1, 7)


def choose_mode(results: Sequence[TurnSearchResult], *,
                config: TurnSearch = TurnSearch()) -> TurnSearchResult:
    """The search to report of ``results`` (the estimate's first, then other modes'): the
    estimate's, unless another's ``best_score`` beats it by more than ``config.switch_nats``;
    then the best of those. The result carries ``mode`` and every search's ``mode_scores``,
    and its ``replays`` and ``wall_s`` are the sums over all."""
    if not results:
        raise ValueError("choose_mode: no search to choose from")
    scores = tuple(float(r.best_score) for r in results)
    base = scores[0]
    pick = 0
    if results[0].skipped is None and np.isfinite(base):
        better = [i for i in range(1, len(results))
                  if results[i].skipped is None and scores[i] > base + config.switch_nats]
        if better:
            pick = max(better, key=lambda i: scores[i])
    return dataclasses.replace(results[pick], mode=pick, mode_scores=scores,
                               replays=sum(r.replays for r in results),
                               wall_s=sum(r.wall_s for r in results))
