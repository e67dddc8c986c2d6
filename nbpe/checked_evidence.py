"""The physics check's replays as evidence of resample-move: moved particles keep what the check
found.

The physics check (``nbpe.physics_check``) weighs the heaviest hypotheses by how well the
executed action's replay at each agrees with the observed stop. Resample-move
(``nbpe.refine``) then moves the particles under a target that knows the view, the grid and, at
best, the fast sphere model's stops: a moved particle forgets the check, and the fast model's
stops, a waypoint or two off physics', pull it elsewhere. Here the check's log-likelihoods
become a term of the target: each executed action keeps its replayed poses and their
log-likelihoods (:class:`CheckedHistory`), and a pose ``x`` gets, per action, the
log-likelihood of the replayed pose nearest to it,

    log pi(x) = log pi_view+grid(x) + sum_k ll_k(nearest_k(x)),

the nearest in ``|dp|^2 / s_p^2 + angle^2 / s_r^2`` (``s_p = 5 mm``, ``s_r = 5 deg``: a
millimetre weighs as a degree, about the handle's shift per degree at the mug's radius). It
is piecewise constant (a Voronoi partition of the replayed poses), so moves within a replayed
pose's cell are free and moves across cells are weighed by the check; moves are local
(``RefineConfig.max_step_*``), and the particles they start from were, for the heaviest,
replayed themselves. It replaces the fast model's stop term (``RefineConfig.stop_evidence``)
when ``RefineConfig.check_evidence`` is on.

Shapes: ``K`` actions (slots), ``C`` replayed poses per action, ``H`` poses.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import refine, se3
from nbpe.types import pytree_dataclass

__all__ = ["CheckedHistory", "CheckEvidence", "accumulated_with_checks", "check_log_likelihood"]

Array = jax.Array

POSE_SCALE = (0.005, np.radians(5.0))
"""(m, rad): the position and rotation that weigh alike in the nearest-replay distance."""


@pytree_dataclass
class CheckedHistory:
    """The physics check's replayed poses and log-likelihoods of each executed action, in
    fixed-size slots (the oldest first) so that a target reading it keeps one compiled program.

    Attributes:
      poses: ``[K, C, 7]`` replayed poses (position + wxyz).
      log_lik: ``[K, C]`` the check's log-likelihood of the observed stop at each.
      valid: ``[K, C]`` bool, filled entries.
    """

    poses: Array
    log_lik: Array
    valid: Array

    @classmethod
    def empty(cls, capacity: int, per_action: int) -> CheckedHistory:
        """No action yet: ``capacity`` slots of ``per_action`` replays (``PhysicsCheck.top_k``)."""
        for name, v in (("capacity", capacity), ("per_action", per_action)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"CheckedHistory.empty: {name} must be an integer >= 1, got "
                                 f"{v!r}")
        return cls(poses=jnp.tile(se3.identity_pose(), (capacity, per_action, 1)),
                   log_lik=jnp.zeros((capacity, per_action), jnp.float32),
                   valid=jnp.zeros((capacity, per_action), bool))

    @property
    def count(self) -> int:
        """Filled slots (actions)."""
        return int(np.sum(np.any(np.asarray(self.valid), axis=1)))

    def append(self, poses: Any, log_lik: Any) -> CheckedHistory:
        """This history with one more action's replays ``poses [n, 7]``, ``log_lik [n]``
        (``n <= C``; the heaviest first, as the check replays them). When full, the oldest
        action is dropped."""
        poses = np.asarray(poses, np.float32).reshape(-1, 7)
        ll = np.asarray(log_lik, np.float32).reshape(-1)
        k, c = (int(s) for s in self.valid.shape)
        n = poses.shape[0]
        if ll.shape != (n,) or n > c:
            raise ValueError(f"CheckedHistory.append: poses [n, 7] and log_lik [n] with n <= "
                             f"{c}, got {poses.shape} and {ll.shape}")
        if not np.all(np.isfinite(ll)):
            raise ValueError("CheckedHistory.append: log_lik must be finite")
        hist = self
        i = self.count
        if i == k:  # full: shift the oldest out
            hist = jax.tree.map(lambda x: jnp.roll(x, -1, axis=0), self)
            i = k - 1
        row_p = np.tile(np.asarray(se3.identity_pose(), np.float32), (c, 1))
        row_p[:n] = poses
        row_l = np.zeros(c, np.float32)
        row_l[:n] = ll
        return CheckedHistory(poses=hist.poses.at[i].set(row_p),
                              log_lik=hist.log_lik.at[i].set(row_l),
                              valid=hist.valid.at[i].set(np.arange(c) < n))


@pytree_dataclass
class CheckEvidence:
    """A base target's evidence plus the checked history, as :func:`accumulated_with_checks`
    reads them.

    Attributes:
      base: the view and the grid (``nbpe.refine.Evidence``).
      history: the check's replays (:class:`CheckedHistory`).
    """

    base: Any
    history: CheckedHistory


def check_log_likelihood(poses: Array, history: CheckedHistory) -> Array:
    """``[H]`` ``sum_k ll_k(nearest_k(x))`` for ``poses [H, 7]`` (module docstring): per
    filled action, the log-likelihood of the replayed pose nearest to each pose; 0 where an
    action has no replay."""
    s_p, s_r = POSE_SCALE
    d_pos = se3.position(poses)[:, None, None] - se3.position(history.poses)[None]  # [H,K,C,3]
    q = se3.quaternion(poses)[:, None, None]
    ang = se3.quat_angle(q, se3.quaternion(history.poses)[None])                    # [H, K, C]
    d2 = jnp.sum(jnp.square(d_pos), axis=-1) / s_p ** 2 + jnp.square(ang) / s_r ** 2
    d2 = jnp.where(history.valid[None], d2, jnp.inf)
    nearest = jnp.argmin(d2, axis=-1)                                               # [H, K]
    ll = jnp.take_along_axis(jnp.broadcast_to(history.log_lik[None], d2.shape),
                             nearest[..., None], axis=-1)[..., 0]
    return jnp.sum(jnp.where(jnp.any(history.valid, axis=-1)[None], ll, 0.0), axis=-1)


def accumulated_with_checks(poses: Array, ev: CheckEvidence) -> Array:
    """``log pi(x)``: ``nbpe.refine.accumulated_log_likelihood`` plus
    :func:`check_log_likelihood`. ``[H]``."""
    poses = se3.make_pose(se3.position(poses), se3.quat_normalize(se3.quaternion(poses)))
    return (refine.accumulated_log_likelihood(poses, ev.base)
            + check_log_likelihood(poses, ev.history))
