"""The separate modes of a belief, modulo the object's symmetries.

A belief over a nearly symmetric object whose feature the camera does not see keeps poses
that look alike but differ by a large turn (the knob cylinder upside down, a mug's handle on
the far side). The weight entropy and the pose spread lump those with the near-duplicates of
one pose. :func:`mode_labels` splits the hypotheses into modes, greedily and heaviest first:
a hypothesis further than :attr:`ModeSplit.separation_deg` (modulo the symmetries) or
:attr:`ModeSplit.separation` (m, at the centroid) from every mode found so far begins a new
one, and every hypothesis belongs to the first mode within both bounds. The planner's mode
gain (``nbpe.gain.ModePlanning``) is the information an action gives about these labels;
``nbpe.turn_search.other_modes`` searches their heaviest hypotheses.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nbpe import se3
from nbpe.belief.spread import _pairwise_rotation

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class ModeSplit:
    """How a belief is split into modes (:func:`mode_labels`).

    Attributes:
      separation_deg: degrees; a hypothesis further than this from every mode's first
        hypothesis (modulo the symmetries) begins a new mode.
      separation: m; the same for the distance between the centroids.
      max_modes: at most this many modes; the hypotheses of any further one join the mode
        whose first hypothesis is nearest (the larger of the rotation and position distances,
        each over its bound).
    """

    separation_deg: float = 30.0
    separation: float = 0.01
    max_modes: int = 8

    def __post_init__(self) -> None:
        if not (isinstance(self.separation_deg, int | float) and math.isfinite(
                self.separation_deg) and 0.0 < self.separation_deg <= 180.0):
            raise ValueError(f"ModeSplit.separation_deg must lie in (0, 180], got "
                             f"{self.separation_deg!r}")
        if not (isinstance(self.separation, int | float) and math.isfinite(self.separation)
                and self.separation > 0):
            raise ValueError(f"ModeSplit.separation must be positive (m), got "
                             f"{self.separation!r}")
        if isinstance(self.max_modes, bool) or not isinstance(self.max_modes, int | np.integer) \
                or self.max_modes < 1:
            raise ValueError(f"ModeSplit.max_modes must be a positive integer, got "
                             f"{self.max_modes!r}")


class Modes(NamedTuple):
    """A belief's modes (:func:`mode_labels`; numpy).

    Attributes:
      labels: ``[H]`` int32, each hypothesis' mode in ``[0, M)``.
      first: ``[M, 7]`` each mode's first hypothesis (the heaviest, or the given pose's).
      mass: ``[M]`` each mode's weight; sums to 1 (0 for a belief without weight).
    """

    labels: np.ndarray
    first: np.ndarray
    mass: np.ndarray

    def one_hot(self, size: int) -> np.ndarray:
        """``[H, size]`` float32 indicator of each hypothesis' mode (``size >= M``), the
        scorer's ``modes=`` argument: a fixed ``size`` keeps the compiled shape."""
        if size < self.first.shape[0]:
            raise ValueError(f"Modes.one_hot: {self.first.shape[0]} modes do not fit {size}")
        return np.eye(size, dtype=np.float32)[self.labels]

    def mass_of(self, log_w: Any) -> np.ndarray:
        """``[M]`` each mode's share of the weights ``log_w [H]`` (e.g. after an update of
        the same hypotheses); zeros for a belief without weight."""
        return _mass(self.labels, np.asarray(log_w, np.float64), self.first.shape[0])


def _weights(log_w: np.ndarray) -> np.ndarray:
    ok = np.isfinite(log_w)
    w = np.where(ok, np.exp(log_w - (log_w[ok].max() if ok.any() else 0.0)), 0.0)
    return w / w.sum() if w.sum() > 0 else w


def _mass(labels: np.ndarray, log_w: np.ndarray, m: int) -> np.ndarray:
    return np.bincount(labels, weights=_weights(log_w), minlength=m)


@jax.jit
def _distances(poses: Array, pose: Array, quats: Array, axis: Array, has_axis: Array,
               center: Array) -> tuple[Array, Array]:
    """``[H + 1, H + 1]`` rotation (rad) and centroid (m) distances between ``pose [7]``
    (index 0) and ``poses [H, 7]``, modulo the symmetries."""
    p = jnp.concatenate([pose[None], poses], axis=0)
    q = se3.quat_normalize(se3.quaternion(p))
    c = se3.position(p) + se3.quat_rotate(q, center)
    pos = jnp.linalg.norm(c[:, None] - c[None], axis=-1)
    return _pairwise_rotation(q, quats, axis, has_axis), pos


def mode_labels(poses: Any, log_w: Any, symmetry: se3.Symmetry, split: ModeSplit = ModeSplit(),
                *, first: Any = None) -> Modes:
    """The modes of the belief ``poses [H, 7]``, ``log_w [H]`` (module docstring).

    Args:
      poses, log_w: the hypotheses and their log-weights (-inf: pruned; any normalisation).
      symmetry: the object's symmetries (``nbpe.objects.symmetries``).
      split: the bounds and the most modes.
      first: ``[7]`` a pose that begins mode 0 (e.g. the reported estimate); default the
        heaviest hypothesis.
    Returns:
      :class:`Modes`; ``O(H^2 K)`` work.
    """
    p = np.asarray(poses, np.float32)
    lw = np.asarray(log_w, np.float64)
    if p.ndim != 2 or p.shape[1] != 7 or lw.shape != (p.shape[0],):
        raise ValueError(f"mode_labels: poses must be [H, 7] and log_w [H], got {p.shape} and "
                         f"{lw.shape}")
    if not isinstance(symmetry, se3.Symmetry):
        raise ValueError(f"mode_labels: symmetry must be an nbpe.se3.Symmetry, got "
                         f"{type(symmetry).__name__}")
    w = _weights(lw)
    order = np.argsort(-w, kind="stable")
    start = p[order[0]] if first is None else np.asarray(first, np.float32).reshape(7)
    has_axis = symmetry.axis is not None
    rot, pos = _distances(jnp.asarray(p), jnp.asarray(start),
                          jnp.asarray(symmetry.quats, jnp.float32),
                          jnp.asarray(symmetry.axis if has_axis else (0.0, 0.0, 1.0),
                                      jnp.float32),
                          jnp.asarray(has_axis), jnp.asarray(symmetry.center, jnp.float32))
    # Each bound's distance over the bound: within both bounds <=> the larger <= 1.
    far = np.maximum(np.asarray(rot) / math.radians(split.separation_deg),
                     np.asarray(pos) / split.separation)
    centres = [0]  # rows of ``far``: 0 is ``start``, hypothesis i is row i + 1
    labels = np.full(p.shape[0], -1, np.int32)
    labels[far[0, 1:] <= 1.0] = 0
    for i in order:
        if labels[i] >= 0:
            continue
        if len(centres) == split.max_modes:
            break
        centres.append(i + 1)
        free = labels < 0
        labels[free & (far[i + 1, 1:] <= 1.0)] = len(centres) - 1
        labels[i] = len(centres) - 1
    rest = labels < 0
    if rest.any():
        labels[rest] = np.argmin(far[np.asarray(centres)][:, 1:][:, rest], axis=0)
    firsts = np.stack([start if c == 0 else p[c - 1] for c in centres])
    return Modes(labels=labels, first=firsts.astype(np.float64),
                 mass=_mass(labels, lw, len(centres)))


def mode_gain(mass_after: Any, mass_before: Any) -> float:
    """KL (nats) of the modes' weights after an update from before, ``sum_m W'_m log(W'_m /
    W_m)``: the realised information about which mode holds the pose (0 where either is
    empty)."""
    a = np.asarray(mass_after, np.float64)
    b = np.asarray(mass_before, np.float64)
    if a.sum() <= 0 or b.sum() <= 0:
        return 0.0
    a, b = a / a.sum(), b / b.sum()
    m = a > 0
    return float(np.sum(a[m] * (np.log(a[m]) - np.log(np.maximum(b[m], 1e-300)))))
