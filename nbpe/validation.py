"""Validating the fast stop model of :mod:`nbpe.gain` against physics: stop agreement
statistics over (action, hypothesis) pairs, and a C-engine rollout with the MJX rollout's
interface (experiments/validate_stop_model.py and calibrate_thresholds.py; the closed loop's
physics check, ``nbpe.physics_check``, replays the executed action with it).

A pair agrees when physics and the fast model both stop within ``window`` waypoints of each
other, or neither stops (``stop_time = T``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import mujoco
import numpy as np

from nbpe.execute import ExecConfig, MjxRolloutResult, execute_action
from nbpe.robot import RobotGeometry, SynergyParams
from nbpe.stop_rule import REASONS
from nbpe.types import Actions

__all__ = ["StopValidation", "make_c_rollout", "stop_agreement", "validate_stop_model"]


def make_c_rollout(model: mujoco.MjModel, geom: RobotGeometry, params: SynergyParams,
                   config: ExecConfig = ExecConfig()) -> Callable[..., MjxRolloutResult]:
    """The rollout of :func:`nbpe.execute.make_mjx_rollout`, one pair at a time in MuJoCo's C
    engine.

    Each pair is :func:`nbpe.execute.execute_action` on a fresh ``MjData`` with the object's
    free joint at the pair's pose, so it is exactly the executor of the closed loop. On a CPU it
    needs no compilation, which makes it the cheap reference there; MJX is for thousands of
    pairs on a GPU.

    Returns:
      ``rollout(actions, pair_action, poses) -> MjxRolloutResult`` (same arguments as the MJX
      rollout, without per-pair thresholds). ``disp_pos`` / ``disp_angle`` per segment are not
      recorded by the C executor and are NaN; ``start_blocked`` is ``None`` unless
      ``config.lead_in > 0`` (only then does the executor search the start); everything else
      is filled.
    """
    stats: dict[str, Any] = {}
    jnt = model.body("object").jntadr[0]
    qadr, vadr = int(model.jnt_qposadr[jnt]), int(model.jnt_dofadr[jnt])

    def rollout(actions: Actions, pair_action: Any, poses: Any) -> MjxRolloutResult:
        sel = np.asarray(pair_action, np.int64)
        poses = np.asarray(poses, np.float64)
        if sel.ndim != 1 or poses.shape != (sel.shape[0], 7):
            raise ValueError(f"pair_action must be [N] and poses [N, 7], got {sel.shape} and "
                             f"{poses.shape}")
        t0 = time.perf_counter()
        acts = jax.tree.map(np.asarray, actions)  # once, not per pair
        rows, steps = [], 0
        for a, pose in zip(sel, poses, strict=True):
            data = mujoco.MjData(model)
            data.qpos[qadr:qadr + 7] = pose
            data.qvel[vadr:vadr + 6] = 0.0
            mujoco.mj_forward(model, data)
            one = jax.tree.map(lambda x, a=a: x[a], acts)
            res = execute_action(model, data, geom, params, one, config=config)
            steps += res.steps
            rows.append(res)
        t_n = int(np.shape(actions.q_arm)[1])
        nan = np.full((len(rows), t_n), np.nan, np.float32)
        out = MjxRolloutResult(
            stop_time=np.asarray([r.stop_time for r in rows], np.int32),
            reason=np.asarray([REASONS.index(r.reason) for r in rows], np.int32),
            wrench_offset=np.stack([r.wrench_offset for r in rows]).astype(np.float32),
            joint_offset=np.stack([r.joint_offset for r in rows]).astype(np.float32),
            contact=np.stack([r.contact for r in rows]).astype(bool),
            disp_pos=nan, disp_angle=nan.copy(),
            disp_pos_at_stop=np.asarray([r.displacement_pos_at_stop for r in rows], np.float32),
            disp_angle_at_stop=np.asarray([r.displacement_angle_at_stop for r in rows],
                                          np.float32),
            finite=np.asarray([np.all(np.isfinite(r.object_after)) for r in rows]),
            stop_progress=np.asarray([r.stop_progress for r in rows], np.float32),
            signature=np.stack([r.signature for r in rows]).astype(np.float32),
            start_blocked=None if any(r.start_blocked is None for r in rows) else
            np.asarray([r.start_blocked for r in rows], bool))
        wall = time.perf_counter() - t0
        stats.update(wall_s=wall, lanes=len(rows), physics_steps=steps,
                     steps_per_s=steps / wall if wall > 0 else float("nan"), chunk=1,
                     devices=1, platform="mujoco-c")
        return out

    rollout.stats = stats
    return rollout


def _first_true(mask: np.ndarray, n: int) -> np.ndarray:
    """``[N]`` index of the first True along the last axis, ``n`` where there is none."""
    mask = np.asarray(mask, bool)
    return np.where(mask.any(axis=-1), np.argmax(mask, axis=-1), n)


def stop_agreement(physics_stop: Any, fast_stop: Any, primitive: Any, n_waypoints: int, *,
                   window: int = 2, names: Sequence[str] = ("spring", "grasp", "poke")
                   ) -> dict[str, dict[str, float]]:
    """Agreement between physics and fast-model stop times, overall and per primitive.

    A pair agrees when both stop (``< T``) within ``window`` waypoints of each other, or
    neither stops. The confusion counts use "stop" = ``stop_time < T``.

    Args:
      physics_stop, fast_stop: ``[N]`` stop waypoints in ``[0, T]``.
      primitive: ``[N]`` primitive index per pair.
      n_waypoints: ``T``.
      names: primitive names by index (``nbpe.actions.PRIMITIVES``).
    Returns:
      ``{"all": row, name: row, ...}`` with row keys ``pairs``, ``agreement`` (fraction, NaN for
      no pairs), ``both_stop``, ``physics_only``, ``fast_only``, ``neither`` (counts),
      ``stop_agreement`` (fraction of pairs where both stop that lie within the window) and
      ``mean_abs_diff`` (waypoints, over pairs where both stop).
    """
    ps, fs = np.asarray(physics_stop), np.asarray(fast_stop)
    prim = np.asarray(primitive)
    if not (ps.shape == fs.shape == prim.shape and ps.ndim == 1):
        raise ValueError(f"physics_stop, fast_stop and primitive must all be [N], got "
                         f"{ps.shape}, {fs.shape}, {prim.shape}")
    if window < 0:
        raise ValueError(f"window must be >= 0, got {window}")
    p_stop, f_stop = ps < n_waypoints, fs < n_waypoints
    close = np.abs(ps - fs) <= window
    agree = (p_stop & f_stop & close) | (~p_stop & ~f_stop)

    def row(sel: np.ndarray) -> dict[str, float]:
        both = sel & p_stop & f_stop
        return dict(
            pairs=int(sel.sum()),
            agreement=float(agree[sel].mean()) if sel.any() else float("nan"),
            both_stop=int(both.sum()), physics_only=int((sel & p_stop & ~f_stop).sum()),
            fast_only=int((sel & ~p_stop & f_stop).sum()),
            neither=int((sel & ~p_stop & ~f_stop).sum()),
            stop_agreement=float(close[both].mean()) if both.any() else float("nan"),
            mean_abs_diff=float(np.abs(ps - fs)[both].mean()) if both.any() else float("nan"))

    out = {"all": row(np.ones_like(agree))}
    for k, name in enumerate(names):
        out[name] = row(prim == k)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class StopValidation:
    """Physics vs fast-model stop times for ``N`` (action, hypothesis) pairs.

    Attributes:
      pairs: ``[N, 2]`` (action index, hypothesis index).
      primitive: ``[N]`` primitive per pair.
      physics_stop, fast_stop: ``[N]`` stop waypoints (``T`` = none).
      physics_reason: ``[N]`` index into :data:`REASONS`.
      first_contact: ``[N]`` first waypoint with a robot-object penetration in physics (``T``:
        none before the stop).
      agree: ``[N]`` bool (see :func:`stop_agreement`).
      table: :func:`stop_agreement` output.
      rollout: the raw :class:`MjxRolloutResult`.
      stats: the rollout's timing (``wall_s``, ``physics_steps``, ``steps_per_s``, ...).
    """

    pairs: np.ndarray
    primitive: np.ndarray
    physics_stop: np.ndarray
    fast_stop: np.ndarray
    physics_reason: np.ndarray
    first_contact: np.ndarray
    agree: np.ndarray
    table: dict
    rollout: MjxRolloutResult
    stats: dict


def validate_stop_model(rollout: Callable[..., MjxRolloutResult], actions: Actions,
                        poses: Any, fast_stop: Any, pairs: Any, *, window: int = 2
                        ) -> StopValidation:
    """Roll out ``pairs`` of (action, hypothesis) in physics and compare with the fast model.

    Args:
      rollout: from :func:`nbpe.execute.make_mjx_rollout` or :func:`make_c_rollout` (its
        config's controller and thresholds).
      actions: ``[A]`` the scored actions.
      poses: ``[H, 7]`` hypothesis poses (the object's free joint is placed there).
      fast_stop: ``[A, H]`` the fast model's ``s(a, i)`` (``nbpe.gain``'s
        ``GainResult.stop_time``), ``T`` = never.
      pairs: ``[N, 2]`` int (action, hypothesis).
      window: agreement tolerance (waypoints).
    Returns: :class:`StopValidation`.
    """
    pairs = np.asarray(pairs)
    poses = np.asarray(poses, np.float32)
    fast_stop = np.asarray(fast_stop)
    a_n, t_n = np.shape(actions.q_arm)[:2]
    if pairs.ndim != 2 or pairs.shape[1] != 2 or pairs.shape[0] < 1:
        raise ValueError(f"pairs must be [N, 2] (action, hypothesis), got {pairs.shape}")
    if poses.ndim != 2 or poses.shape[1] != 7:
        raise ValueError(f"poses must be [H, 7], got {poses.shape}")
    if fast_stop.shape != (a_n, poses.shape[0]):
        raise ValueError(f"fast_stop must be [A, H] = [{a_n}, {poses.shape[0]}], got "
                         f"{fast_stop.shape}")
    if np.any(pairs[:, 1] < 0) or np.any(pairs[:, 1] >= poses.shape[0]):
        raise ValueError(f"pairs[:, 1] must index hypotheses in [0, {poses.shape[0]})")
    res = rollout(actions, pairs[:, 0], poses[pairs[:, 1]])
    phys = np.asarray(res.stop_time)
    fast = fast_stop[pairs[:, 0], pairs[:, 1]]
    prim = np.asarray(actions.primitive)[pairs[:, 0]]
    table = stop_agreement(phys, fast, prim, t_n, window=window)
    p_stop, f_stop = phys < t_n, fast < t_n
    agree = (p_stop & f_stop & (np.abs(phys - fast) <= window)) | (~p_stop & ~f_stop)
    return StopValidation(
        pairs=pairs, primitive=prim, physics_stop=phys, fast_stop=fast,
        physics_reason=np.asarray(res.reason), first_contact=_first_true(res.contact, t_n),
        agree=agree, table=table, rollout=res, stats=dict(rollout.stats))
