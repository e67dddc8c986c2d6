"""The loop with a real sensor and a real robot: ``estimate``, ``plan``, ``update``.

    measured cloud --estimate--> state folder --plan--> plan-<k>.json --(your robot)-->
    outcome.json --update--> state folder (step k + 1) --plan--> ...

Each function reads and writes a state folder (:mod:`nbpe.state`) and drives the same
:class:`nbpe.Pipeline` that ``nbpe run`` drives, with the same key streams
(:func:`nbpe.episode.episode_keys`): for a cloud the simulation rendered, and the outcomes its
executor measured, the file-driven loop gives ``nbpe run``'s beliefs.

Input checks (``StateError`` or ``nbpe.sensing.SensingError``, one line each): a camera pose
that is not a rigid transform, non-finite numbers, a cloud that looks like millimetres (its
median distance from the camera is above 20 m; :mod:`nbpe.measured`), no table plane, no points
above the table inside the scene's grid box, an outcome that does not answer the pending plan.

Frames: the cloud is given in the camera's optical frame (OpenCV: z forward, x right, y down)
with ``camera_pose`` (the optical frame's pose in the world), or in the world frame. The table
plane (given, or fitted by RANSAC) defines the table frame nbpe computes in (table top z = 0,
z up; the scene's grid box and robot base are in it). Plans give wrist poses in both frames.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
from typing import Any

import numpy as np

from nbpe import state as state_mod
from nbpe.measured import (
    check_object_points,
    matrix_to_pose7,
    pose_matrix,
    read_cloud_view,
    read_depth_view,
    table_frame,
    transform_view,
)
from nbpe.state import SavedState, StateError

PLAN_FORMAT = "nbpe-plan"
OUTCOME_FORMAT = "nbpe-outcome"


# ------------------------------------------------------------------ estimate


def estimate(out: str | pathlib.Path, *, scene: Any, config: Any, seed: int, view: Any,
             table_plane: Any = None, inputs: dict[str, Any] | None = None,
             figures: bool = True) -> SavedState:
    """The prior belief of ``scene``'s object from a measured world-frame ``view``, written
    as a new state folder ``out`` (step 0).

    The view is moved into the table frame (``table_plane``, or fitted), checked (points above
    the table inside the grid box), integrated into the occupancy grid, and the prior of eq. 1
    sampled with the key ``nbpe run`` uses for the seed (:func:`nbpe.episode.episode_keys`).
    Writes the belief, the best pose (in both frames), the spread and (``figures``)
    ``belief.png``. Returns the saved state."""
    from nbpe import belief as belief_mod
    from nbpe import episode
    from nbpe import scene as scene_mod
    from nbpe.pipeline import LoopState, Pipeline

    out = pathlib.Path(out)
    if (out / state_mod.STATE_FILE).exists():
        raise StateError(f"--out {str(out)!r}: already holds a state; give a new or empty "
                         "folder")
    t_tw, table = table_frame(view, scene, table_plane, seed)
    view = transform_view(view, t_tw)
    n_obj = check_object_points(view, scene, config)
    pipe = Pipeline.from_scene(scene, config, seed=seed)
    _, k_prior, _, _ = episode.episode_keys(seed)
    log_odds, _ = pipe.integrate(view)
    b = pipe.prior_belief(view, log_odds, key=k_prior)
    world_from_table = matrix_to_pose7(np.linalg.inv(t_tw))
    summary = _belief_summary(pipe, LoopState(belief=b, log_odds=log_odds), world_from_table)
    summary.update(table=table, object_points=n_obj, inputs=inputs or {})
    view_arrays = {name: np.asarray(getattr(view, name))
                   for name in ("origin", "points", "normals", "valid")}
    saved = state_mod.create(out, scene_dict=scene_mod.scene_to_dict(scene),
                             config_dict=state_mod.config_to_dict(config), seed=seed,
                             world_from_table=world_from_table, poses=b.poses, log_w=b.log_w,
                             log_odds=log_odds, estimate=summary, view=view_arrays)
    cloud = np.asarray(view.points)[np.asarray(view.valid)]
    from nbpe import io as nbpe_io

    nbpe_io.atomic_write_bytes(out / "cloud.npy", _npy_bytes(cloud.astype(np.float32)))
    if figures:
        from nbpe import report

        w = np.exp(np.asarray(b.log_w, np.float64))
        report.plot_belief_cloud(out / "belief.png", _crop(cloud, scene),
                                 np.asarray(pipe.world.surfaces[0].points),
                                 np.asarray(b.poses), w,
                                 title=f"prior belief: H = {config.n_hypotheses}, entropy "
                                       f"{float(belief_mod.entropy(b)):.2f} nats")
    return saved


def _crop(cloud: np.ndarray, scene: Any) -> np.ndarray:
    lo, hi = np.asarray(scene.grid_lower), np.asarray(scene.grid_upper)
    return cloud[np.all((cloud >= lo) & (cloud <= hi), axis=1)]


def _npy_bytes(arr: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _belief_summary(pipe: Any, state: Any, world_from_table: np.ndarray,
                    searched: Any = None) -> dict[str, Any]:
    """The estimate (``EpisodeConfig.estimator``, settled on the table with
    ``EpisodeConfig.rest``; ``searched``: refined by that turn search,
    ``nbpe.turn_search.TurnSearchResult``, or why it could not run) and the best pose (table
    and world frame), entropy, ESS, spread of a loop state."""
    from nbpe import belief as belief_mod
    from nbpe import se3
    from nbpe.episode import estimate as estimate_pose

    b = state.belief
    symmetry = pipe.world.symmetries[0]
    world = np.asarray(world_from_table, np.float32)

    def in_world(pose: np.ndarray) -> list[float]:
        return np.asarray(se3.pose_compose(world, np.asarray(pose, np.float32)),
                          np.float64).tolist()

    best = np.asarray(belief_mod.best_pose(b), np.float64)
    est = np.asarray(estimate_pose(b, symmetry, pipe.config.estimator), np.float64)
    rest = None
    if pipe.config.rest is not None:
        settled = pipe.settle(est)
        rest = {"settled": settled.settled, "tilt_deg": settled.tilt_deg,
                "gap_m": settled.gap, "why": settled.why,
                "estimator_pose_table": est.tolist()}
        est = np.asarray(settled.pose, np.float64)
    turn = None
    if isinstance(searched, str):  # the search could not run: why
        turn = {"skipped": searched}
    elif searched is not None:
        turn = {**searched.summary(), "estimator_pose_table": est.tolist()}
        est = np.asarray(searched.pose, np.float64)
    spread = belief_mod.pose_spread(b, symmetry)
    return {"estimator": pipe.config.estimator, "rest": rest, "turn_search": turn,
            "estimate_pose_table": est.tolist(),
            "estimate_pose_world": in_world(est),
            "best_pose_table": best.tolist(), "best_pose_world": in_world(best),
            "entropy_nats": float(belief_mod.entropy(b)),
            "effective_sample_size": float(belief_mod.effective_sample_size(b)),
            "alive_hypotheses": int(np.sum(np.isfinite(np.asarray(b.log_w)))),
            "spread": _plain(spread)}


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    arr = np.asarray(obj)
    return arr.item() if arr.ndim == 0 else arr.tolist()


# ------------------------------------------------------------------ restore, plan, update


def restore(saved: SavedState) -> tuple[Any, Any]:
    """``(Pipeline, LoopState)`` of a saved state: the pipeline of its scene, configuration
    and seed, the belief rebuilt from its poses (the cells ``J(x)`` are a function of them)
    with the stored weights exactly."""
    import jax.numpy as jnp

    from nbpe import belief as belief_mod
    from nbpe.pipeline import LoopState, Pipeline

    pipe = Pipeline.from_scene(saved.scene(), saved.config(), seed=saved.seed)
    b = belief_mod.make_belief(jnp.asarray(saved.poses), jnp.asarray(saved.log_w),
                               pipe.world.collisions[0], pipe.world.spec)
    b = dataclasses.replace(b, log_w=jnp.asarray(saved.log_w))
    if int(np.size(saved.log_odds)) != pipe.world.spec.num_cells:
        raise StateError(f"state folder {str(saved.folder)!r}: its grid has "
                         f"{np.size(saved.log_odds)} cells, the scene's "
                         f"{pipe.world.spec.num_cells}")
    return pipe, LoopState(belief=b, log_odds=jnp.asarray(saved.log_odds))


@dataclasses.dataclass(frozen=True)
class PlannedAction:
    """What :meth:`nbpe.Pipeline.update` reads of a plan: the action (``nbpe.types.Actions``
    without the leading axis) and ``predicted_stop [H]`` (each hypothesis' stop waypoint)."""

    action: Any
    predicted_stop: Any


_ACTION_FIELDS = ("primitive", "wrist", "sigma", "q_arm", "valid")


def plan_id(fingerprint: str, step: int, arrays: dict[str, np.ndarray]) -> str:
    """16 hex digits naming a plan: a hash of the state's fingerprint, the step and the
    action's arrays."""
    h = hashlib.sha256(f"{fingerprint}:{step}".encode())
    for name in sorted(arrays):
        h.update(np.ascontiguousarray(arrays[name]).tobytes())
    return h.hexdigest()[:16]


def known_reason(config: Any, entropy: float, spread: Any, fit: Any = None) -> str | None:
    """Why ``nbpe run`` would stop before this step (``nbpe.episode.known``: entropy below
    the threshold, or the pose spread below ``spread_stop``), or None; None too where ``fit``
    (``nbpe.view_fit.ViewFit`` at the estimate) says the model does not explain the view."""
    from nbpe import episode

    why = episode.known(config, entropy, float(spread.position), float(spread.rotation_deg))
    return None if fit is not None and not fit.explained else why


def _view_fit(pipe: Any, loop: Any, saved: SavedState) -> Any:
    """``nbpe.view_fit.ViewFit`` of the saved view at the belief's estimate, as ``nbpe run``
    checks it before a stop rule stops it; None when ``EpisodeConfig.view_fit`` is off or the
    state holds no view."""
    from nbpe import episode
    from nbpe import view_fit as view_fit_mod

    arrays = state_mod.load_view(saved)
    if pipe.config.view_fit is None or arrays is None:
        return None
    sym = pipe.world.symmetries[0]
    est = episode.estimate(loop.belief, sym, pipe.config.estimator)
    pts = np.asarray(arrays["points"])[np.asarray(arrays["valid"], bool)]
    return view_fit_mod.measure_view_fit(pts, est, pipe.world.shapes[0], sym.center,
                                         check=pipe.config.view_fit)


def plan_document(pipe: Any, plan: Any, *, world_from_table: Any, step: int, pid: str,
                  entropy: float, known: str | None = None, view_fit: Any = None
                  ) -> dict[str, Any]:
    """The JSON a robot driver executes: per waypoint the wrist pose (world and table frame),
    the synergy value and the arm's IK joints; the primitive, the stop rule's thresholds, the
    predicted stop distribution (index ``T``: the action completes) and the expected gain."""
    from nbpe import se3

    a = plan.action
    wrist = np.asarray(a.wrist, np.float32)
    t_w = np.asarray(world_from_table, np.float32)
    wrist_world = np.asarray(se3.pose_compose(np.broadcast_to(t_w, wrist.shape), wrist))
    cfg = pipe.config.execute
    p_stop = plan.stop_distribution
    t_n = int(wrist.shape[0])
    desc = pipe.world.geom.description
    robot_file = pipe.config.robot or "built-in (assets/robot/lwr4_softhand.xml)"
    return {
        "format": PLAN_FORMAT, "version": state_mod.FORMAT_VERSION, "plan_id": pid,
        "step": int(step), "primitive": plan.primitive, "n_waypoints": t_n,
        "expected_gain_nats": plan.expected_gain, "belief_entropy_nats": float(entropy),
        "converged": known is not None, "converged_because": known,
        "view_fit": None if view_fit is None else view_fit.as_dict(),
        "actions_left": max(int(pipe.config.max_actions) - int(step), 0),
        "valid": bool(np.asarray(a.valid)), "n_valid_candidates": int(plan.n_valid),
        "robot": {"mjcf": robot_file, "arm_joints": list(desc.arm_joints),
                  "hand_joints": list(desc.hand_joints), "wrist_body": desc.wrist_body,
                  "synergy_tendon": desc.tendon, "synergy_actuator": desc.motor},
        "frames": {"wrist_pose": "world (the robot's) frame: x, y, z (m), qw, qx, qy, qz",
                   "wrist_pose_table": "table frame (table top z = 0), the planner's",
                   "arm_joints": f"the robot's {len(desc.arm_joints)} arm joints "
                                 "(robot.arm_joints order), rad, base at the scene's "
                                 "robot_base (table frame)",
                   "synergy": "hand synergy (motor) value, 0 open .. 1 closed"},
        "waypoints": [{"index": t, "wrist_pose": wrist_world[t].tolist(),
                       "wrist_pose_table": wrist[t].tolist(),
                       "synergy": float(np.asarray(a.sigma)[t]),
                       "arm_joints": np.asarray(a.q_arm)[t].tolist()} for t in range(t_n)],
        "stop_rule": {"wrench_threshold_N": cfg.wrench_threshold, "lambda_m": cfg.lam,
                      "joint_offset_threshold": cfg.q_thres, "joint_sigma_rad": cfg.joint_sigma},
        "predicted_stop": {"probability": [float(v) for v in p_stop],
                           "most_likely_waypoint": int(np.argmax(p_stop)),
                           "never_stops_index": t_n},
        "outcome": {"format": OUTCOME_FORMAT, "plan_id": pid,
                    "stop_time": "waypoint of the stop in [0, T]; T if the action completed",
                    "reason": "completed | wrench | joint_offset",
                    "stop_progress": "optional: the stop in fractional waypoints, the control "
                                     "step the rule tripped at, in (stop_time - 1, "
                                     "stop_time] (default: stop_time)",
                    "q_arm": f"[T][{len(desc.arm_joints)}] measured arm joints per waypoint "
                             "up to the stop (null after it)",
                    "q_hand": "optional [T][NJ] measured hand joints (default: the nominal "
                              "synergy posture)",
                    "signature": "optional [6 + NJ] at the reading the rule tripped at: the "
                                 "wrist's force and torque / lambda_m offsets from the "
                                 "contact-free reference over wrench_threshold_N, then the hand "
                                 "joints' offsets over joint_sigma_rad * "
                                 "joint_offset_threshold (compared with physics' replays; "
                                 "default: not measured)",
                    "cloud": "optional path of a new cloud (same frame and camera as the "
                             "first)"},
    }


def plan_step(folder: str | pathlib.Path, *, out: str | pathlib.Path | None = None
              ) -> dict[str, Any]:
    """Plan the next action of the state in ``folder``: sample and score candidates with the
    key stream of ``nbpe run``'s step ``k``, choose by the configured planner, commit the plan
    (``plan-<k>.json``/``.npz``; a plan already pending is replaced) and, with ``out``, also
    write the JSON there. Returns the plan document."""
    import jax

    from nbpe import belief as belief_mod
    from nbpe import episode

    saved = state_mod.load(folder)
    pipe, loop = restore(saved)
    _, _, k_plan, k_choose = episode.episode_keys(saved.seed)
    k = saved.step
    plan = pipe.plan(loop, key=jax.random.fold_in(k_plan, k),
                     choice_key=jax.random.fold_in(k_choose, k))
    if plan.n_valid == 0:
        raise StateError(f"state folder {str(saved.folder)!r}: no candidate action is valid "
                         "(reachable and collision-free) at this step")
    arrays = {name: np.asarray(getattr(plan.action, name)) for name in _ACTION_FIELDS}
    arrays["predicted_stop"] = np.asarray(plan.predicted_stop)
    pid = plan_id(saved.meta["fingerprint"], k, arrays)
    entropy = float(belief_mod.entropy(loop.belief))
    spread = belief_mod.pose_spread(loop.belief, pipe.world.symmetries[0])
    # The view is measured only where a stop rule would stop, as nbpe run does.
    why = known_reason(pipe.config, entropy, spread)
    fit = _view_fit(pipe, loop, saved) if why else None
    doc = plan_document(pipe, plan, world_from_table=saved.world_from_table, step=k, pid=pid,
                        entropy=entropy, known=None if fit is not None and not fit.explained
                        else why, view_fit=fit)
    state_mod.save_plan(saved, doc, arrays)
    if out is not None:
        from nbpe import io as nbpe_io

        nbpe_io.atomic_write_json(out, doc)
    return doc


def outcome_document(plan_doc: dict[str, Any], outcome: Any) -> dict[str, Any]:
    """The outcome JSON for ``plan_doc`` from an :class:`nbpe.Outcome` (what a robot driver
    writes; rows after the stop become null)."""
    t = int(outcome.stop_time)

    def rows(a: np.ndarray) -> list[Any]:
        a = np.asarray(a, np.float64)
        return [a[i].tolist() if i <= t and np.all(np.isfinite(a[i])) else None
                for i in range(len(a))]

    doc = {"format": OUTCOME_FORMAT, "plan_id": plan_doc["plan_id"], "stop_time": t,
           "reason": str(outcome.reason), "q_arm": rows(outcome.q_arm),
           "q_hand": rows(outcome.q_hand)}
    if outcome.stop_progress is not None:
        doc["stop_progress"] = float(outcome.stop_progress)
    if outcome.signature is not None:
        doc["signature"] = np.asarray(outcome.signature, np.float64).tolist()
    return doc


def _outcome_from_document(doc: dict[str, Any], arrays: dict[str, np.ndarray], pipe: Any,
                           where: str) -> Any:
    from nbpe import robot
    from nbpe.pipeline import Outcome

    t_n = int(arrays["q_arm"].shape[0])
    n_hand = int(np.shape(pipe.world.params.E)[0])
    for key in ("stop_time", "reason", "q_arm"):
        if key not in doc:
            raise StateError(f"{where}: lacks {key!r}")
    try:
        stop = int(doc["stop_time"])
    except (TypeError, ValueError):
        raise StateError(f"{where}: stop_time must be an integer, got "
                         f"{doc['stop_time']!r}") from None

    def matrix(name: str, width: int) -> np.ndarray:
        rows = doc[name]
        if not isinstance(rows, list) or not rows or len(rows) > t_n:
            raise StateError(f"{where}: {name} must be a list of 1 to T = {t_n} rows")
        out = np.full((t_n, width), np.nan)
        for i, row in enumerate(rows):
            if row is None:
                continue
            try:
                r = np.asarray(row, np.float64)
            except (TypeError, ValueError):
                raise StateError(f"{where}: {name}[{i}] is not numbers") from None
            if r.shape != (width,):
                raise StateError(f"{where}: {name}[{i}] has {r.size} values, expected {width}")
            out[i] = r
        return out

    q_arm = matrix("q_arm", int(arrays["q_arm"].shape[1]))
    if doc.get("q_hand") is None:
        import jax.numpy as jnp

        q_hand = np.asarray(robot.hand_posture(pipe.world.params,
                                               jnp.asarray(arrays["primitive"]),
                                               jnp.asarray(arrays["sigma"])), np.float64)
    else:
        q_hand = matrix("q_hand", n_hand)
    progress = doc.get("stop_progress")
    if progress is not None:
        try:
            progress = float(progress)
        except (TypeError, ValueError):
            raise StateError(f"{where}: stop_progress must be a number, got "
                             f"{doc['stop_progress']!r}") from None
        if not stop - 1 < progress <= stop:
            raise StateError(f"{where}: stop_progress {progress} must lie in (stop_time - 1, "
                             f"stop_time] = ({stop - 1}, {stop}]")
    signature = doc.get("signature")
    if signature is not None:
        try:
            signature = np.asarray(signature, np.float64)
        except (TypeError, ValueError):
            raise StateError(f"{where}: signature is not numbers") from None
        if signature.shape != (6 + n_hand,) or not np.all(np.isfinite(signature)):
            raise StateError(f"{where}: signature must be {6 + n_hand} finite numbers (6 + NJ), "
                             f"got shape {signature.shape}")
    return Outcome(stop_time=stop, reason=str(doc["reason"]), q_arm=q_arm, q_hand=q_hand,
                   stop_progress=progress, signature=signature)


def _actions(arrays: dict[str, np.ndarray]) -> Any:
    import jax.numpy as jnp

    from nbpe.types import Actions

    return Actions(**{name: jnp.asarray(arrays[name]) for name in _ACTION_FIELDS})


def update_step(folder: str | pathlib.Path, outcome: str | pathlib.Path | dict[str, Any], *,
                cloud_view: Any = None, _before_commit: Any = None) -> SavedState:
    """Fold the robot's measured ``outcome`` (a dict or a JSON file: the pending plan's id,
    stop waypoint and reason, the measured joints) into the state in ``folder``: eqs. 8-9's
    Bayes update and pruning (:meth:`nbpe.Pipeline.update`), then, with ``cloud_view`` (a
    world-frame ``DepthView``) or the outcome's ``"cloud"``, the new view's free-space evidence.
    Commits step ``k + 1`` (``StateError`` for a stale or malformed outcome or a belief every
    hypothesis of which the outcome contradicts; the state is then unchanged)."""
    from nbpe import belief as belief_mod
    from nbpe.pipeline import realised_gain

    saved = state_mod.load(folder)
    where = "outcome"
    if not isinstance(outcome, dict):
        where = f"outcome {str(outcome)!r}"
        try:
            outcome = json.loads(pathlib.Path(outcome).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise StateError(f"{where}: cannot read ({exc})") from exc
        if not isinstance(outcome, dict):
            raise StateError(f"{where}: expected a JSON object")
    doc, arrays = state_mod.load_plan(saved)
    pending = saved.pending_plan
    if outcome.get("plan_id") != pending["id"]:
        raise StateError(f"{where}: answers plan {outcome.get('plan_id')!r}, but the state "
                         f"waits for plan {pending['id']!r} (step {saved.step}); a stale or "
                         "mixed-up outcome is not applied")
    pipe, loop = restore(saved)
    out = _outcome_from_document(outcome, arrays, pipe, where)
    planned = PlannedAction(action=_actions(arrays), predicted_stop=arrays["predicted_stop"])
    try:
        new = pipe.update(loop, planned, out)
    except ValueError as exc:
        raise StateError(f"{where}: {exc}") from exc
    if cloud_view is None and outcome.get("cloud"):
        inputs = saved.meta["estimate"].get("inputs", {})
        pose = pose_matrix(inputs.get("camera_pose_matrix", np.eye(4).tolist()))
        cloud_view = read_cloud_view(outcome["cloud"], camera_pose=pose,
                                     frame=inputs.get("cloud_frame", "world"),
                                     scale=float(inputs.get("cloud_scale", 1.0)))
    if cloud_view is not None:
        new = _fold_view(pipe, new, cloud_view, saved)
    try:
        belief_mod.check_belief(new.belief)
    except belief_mod.BeliefCollapsed:
        raise StateError(f"{where}: contradicts every hypothesis of the belief (stop "
                         f"{out.stop_time}, {out.reason}); the state is unchanged at step "
                         f"{saved.step}: re-estimate from a new cloud") from None
    record = {"step": saved.step, "plan_id": pending["id"], "primitive": doc["primitive"],
              "expected_gain_nats": doc["expected_gain_nats"], "stop_time": out.stop_time,
              "stop_progress": out.stop_progress, "reason": out.reason,
              "signature": None if out.signature is None else
              np.asarray(out.signature, np.float64).tolist(),
              "n_waypoints": doc["n_waypoints"],
              "plan_npz": pending["npz"], "plan_npz_sha256": pending["npz_sha256"],
              "realised_gain_nats": realised_gain(new.belief.log_w, loop.belief.log_w),
              "new_cloud": cloud_view is not None}
    searched = None
    if pipe.config.turn_search is not None:
        records = [*saved.meta["history"], record]
        if all("plan_npz" in r for r in records):
            searched = _search_turn(pipe, new, saved, records)
        else:  # a state folder an older nbpe began: its first plans were not kept
            searched = ("the first steps' plans were not kept (the state folder was begun by "
                        "an older nbpe)")
    record.update(_belief_summary(pipe, new, saved.world_from_table, searched))
    return state_mod.save_update(saved, poses=new.belief.poses, log_w=new.belief.log_w,
                                 log_odds=new.log_odds, record=record,
                                 _before_commit=_before_commit)


def _search_turn(pipe: Any, state: Any, saved: SavedState, records: list[dict[str, Any]]
                 ) -> Any:
    """``EpisodeConfig.turn_search`` of the state's estimate over every executed action of
    ``records`` (the history and the step just updated), with the view the state was
    estimated from (none for a state written without it), as :func:`nbpe.run_episode` does
    at the end of its loop (the same key)."""
    import jax.numpy as jnp

    from nbpe import episode
    from nbpe.types import DepthView

    actions = [_actions(state_mod.load_executed_plan(saved, r)) for r in records]
    stops = [(int(r["stop_time"]), r.get("stop_progress")) for r in records]
    signatures = [None if r.get("signature") is None else np.asarray(r["signature"], np.float64)
                  for r in records]
    arrays = state_mod.load_view(saved)
    view = None if arrays is None else DepthView(
        **{k: jnp.asarray(v) for k, v in arrays.items()})
    est = episode.estimate(state.belief, pipe.world.symmetries[0], pipe.config.estimator)
    if pipe.config.rest is not None:  # the search starts from the settled pose, as in run_episode
        est = pipe.settle(est).pose
    return pipe.search_turn(state, view, est, actions, stops,
                            key=episode.turn_search_key(saved.seed), signatures=signatures)


def _fold_view(pipe: Any, state: Any, view: Any, saved: SavedState) -> Any:
    """Integrate a new world-frame view into the grid and reweight the belief by the change
    of the free-space evidence it brings (eqs. 2-3 for that view alone)."""
    import jax.numpy as jnp

    from nbpe import belief as belief_mod
    from nbpe.pipeline import LoopState

    t_tw = np.linalg.inv(pose_matrix(saved.world_from_table, what="world_from_table"))
    view = transform_view(view, t_tw)
    log_odds, _ = pipe.integrate(view, state.log_odds)
    sensor = pipe.config.sensor
    delta = (belief_mod.occupancy_log_ratio(log_odds, sensor)
             - belief_mod.occupancy_log_ratio(state.log_odds, sensor))
    b = state.belief
    g = delta.shape[0]
    ok = (b.cells >= 0) & (b.cells < g)
    lik = jnp.sum(jnp.where(ok, delta[jnp.clip(b.cells, 0, g - 1)], 0.0), axis=1)
    b = dataclasses.replace(b, log_w=belief_mod.log_normalize(b.log_w + lik))
    b = belief_mod.prune(b, threshold=pipe.config.prune_threshold)
    return LoopState(belief=b, log_odds=log_odds)


# ------------------------------------------------------------------ command line


def _numbers(text: str | None, n: int, flag: str) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.replace(" ", "").split(",") if v)
    except ValueError:
        raise StateError(f"{flag}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(np.isfinite(vals)):
        raise StateError(f"{flag}: expected {n} finite comma-separated numbers, got {text!r}")
    return vals


def cli_estimate(args: Any) -> int:
    """``nbpe estimate``: parse, check every input, then :func:`estimate`."""
    from nbpe import episode, sensing
    from nbpe import scene as scene_mod

    robot_config: dict[str, Any] = {}
    if args.robot is not None:
        from nbpe import robot_file

        robot_config = robot_file.robot_overrides(args.robot)
    sc = scene_mod.load_scene(args.scene) if args.scene else scene_mod.default_scene()
    if args.object:
        sc = dataclasses.replace(sc, object=args.object, mass=None)
    if sc.n_objects > 1:
        raise StateError("nbpe estimate takes a scene with one object")
    seed = sc.seed if args.seed is None else int(args.seed)
    overrides = {"n_hypotheses": args.hypotheses, "n_points": args.points,
                 "n_candidates": args.candidates, "n_waypoints": args.waypoints,
                 "prior_steps": args.prior_steps, "max_actions": args.max_actions,
                 "entropy_threshold": args.entropy_threshold,
                 "measurement": args.measurement, **robot_config}
    config = episode.auto_config(**{k: v for k, v in overrides.items() if v is not None})
    if args.no_turn_search:
        config = dataclasses.replace(config, turn_search=None)
    from nbpe import cli as cli_mod
    from nbpe import preflight

    config = cli_mod.rest_option(config, args.rest)

    preflight.check_memory(sc, config)
    if args.camera_pose is not None:
        pose = pose_matrix(args.camera_pose)
    else:
        pose = pose_matrix(np.asarray(sensing.camera_pose(sc.camera), np.float64),
                           what="the scene's camera pose")
    frame = args.cloud_frame or ("camera" if args.camera_pose is not None else "world")
    plane = _numbers(args.table_plane, 4, "--table-plane")
    inputs: dict[str, Any] = {"camera_pose_matrix": pose.tolist(), "cloud_frame": frame,
                              "cloud_scale": args.cloud_scale}
    if args.cloud is not None:
        inputs["cloud"] = str(args.cloud)
        view = read_cloud_view(args.cloud, camera_pose=pose, frame=frame,
                               scale=args.cloud_scale)
    else:
        intr = _numbers(args.intrinsics, 4, "--intrinsics")
        if intr is None:
            raise StateError("--depth needs --intrinsics fx,fy,cx,cy")
        inputs.update(depth=str(args.depth), intrinsics=list(intr), cloud_frame="camera")
        view = read_depth_view(args.depth, camera_pose=pose, intrinsics=intr,
                               depth_scale=args.depth_scale)
    from nbpe.compile_cache import enable_compile_cache

    enable_compile_cache()
    saved = estimate(args.out, scene=sc, config=config, seed=seed, view=view,
                     table_plane=plane, inputs=inputs, figures=not args.no_figures)
    est = saved.meta["estimate"]
    pose = ", ".join(f"{v:.4f}" for v in est["estimate_pose_world"])
    print(f"nbpe: pose estimate ({est['estimator']}, world) {pose}; entropy "
          f"{est['entropy_nats']:.2f} nats, "
          f"{est['alive_hypotheses']} hypotheses alive")
    print(f"nbpe: state folder {saved.folder} (step 0); next: nbpe plan {saved.folder}")
    return 0


def cli_plan(args: Any) -> int:
    """``nbpe plan``: :func:`plan_step`, then one line per result."""
    from nbpe.compile_cache import enable_compile_cache

    enable_compile_cache()
    doc = plan_step(args.state, out=args.out)
    saved = state_mod.load(args.state)
    where = args.out or saved.folder / saved.pending_plan["json"]
    print(f"nbpe: step {doc['step']}: {doc['primitive']}, expected gain "
          f"{doc['expected_gain_nats']:.3f} nats, most likely stop at waypoint "
          f"{doc['predicted_stop']['most_likely_waypoint']} of {doc['n_waypoints']}")
    print(f"nbpe: plan {doc['plan_id']} written to {where}")
    fit = doc.get("view_fit")
    if fit is not None and not fit["explained"]:
        print(f"nbpe: the model does not explain the view at the estimate "
              f"({100 * fit['far_fraction']:.1f} % of the object's {fit['n_points']} view points "
              "farther than the tolerance from it): the pose is not taken as known; is the mesh "
              "the object's?")
    if doc["converged"] or doc["actions_left"] == 0:
        why = doc["converged_because"] or "the configured number of actions is spent"
        print(f"nbpe: {why}; nbpe run would stop here (executing this plan is optional)")
    return 0


def cli_update(args: Any) -> int:
    """``nbpe update``: :func:`update_step` with the outcome file (and ``--cloud``)."""
    from nbpe.compile_cache import enable_compile_cache

    enable_compile_cache()
    view = None
    if args.cloud is not None:
        saved = state_mod.load(args.state)
        inputs = saved.meta["estimate"].get("inputs", {})
        view = read_cloud_view(args.cloud, camera_pose=pose_matrix(
            inputs.get("camera_pose_matrix", np.eye(4).tolist())),
            frame=inputs.get("cloud_frame", "world"),
            scale=float(inputs.get("cloud_scale", 1.0)))
    saved = update_step(args.state, args.outcome, cloud_view=view)
    last = saved.meta["history"][-1]
    print(f"nbpe: step {saved.step}: stop {last['stop_time']} ({last['reason']}), realised "
          f"gain {last['realised_gain_nats']:.3f} nats, entropy {last['entropy_nats']:.2f} "
          f"nats")
    return 0
