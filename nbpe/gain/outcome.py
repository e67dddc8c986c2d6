"""A calibrated outcome model: ``p(observed stop | the hypothesis' predicted stop, primitive)``,
estimated from physics rollouts, for the ``"calibrated"`` measurement model.

Shapes: ``H`` hypotheses, ``T`` timesteps (outcomes ``tau = 0..T``; ``T``: the action ran to
its end without stopping), ``K`` the offset window, ``NP`` primitives.

For a hypothesis whose fast model predicts a stop at ``s < T`` under primitive ``k``:

- ``p(tau = s + d) ∝ offset[k][d + K]`` for ``|d| <= K`` and ``tau < T``;
- ``p(tau) ∝ outside[k] / (T - n_in(s))`` for each stop ``tau < T`` farther than ``K`` from
  ``s`` (``n_in(s)``: the stops within the window), the physics stopping somewhere else;
- ``p(tau = T) ∝ missed[k]``, the physics not stopping at all;

normalised over ``tau = 0..T`` (offsets that fall outside ``[0, T)`` near the ends lose their
mass to the rest). For a hypothesis that predicts no stop (``s = T``):
``p(tau = T) = 1 - false_stop[k]`` and ``false_stop[k] / T`` for each ``tau < T``.

The tables are Dirichlet-smoothed counts of the offset ``observed - predicted`` over
(action, hypothesis) pairs rolled out in physics with the object at the hypothesis
(:meth:`OutcomeModel.from_counts`), so the stop evidence is trusted as much as the fast model
earned. ``experiments/calibrate_outcome_model.py`` makes one from
``experiments/validate_stop_model.py`` rollouts.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import pathlib
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

PRIMITIVE_NAMES = ("spring", "grasp", "poke")  # nbpe.actions.PRIMITIVES, by index


def _probabilities(x: Sequence[float], name: str) -> tuple[float, ...]:
    v = tuple(float(p) for p in x)
    if not all(math.isfinite(p) and p >= 0 for p in v):
        raise ValueError(f"OutcomeModel.{name} must hold finite probabilities >= 0, got {v}")
    return v


@dataclasses.dataclass(frozen=True)
class OutcomeModel:
    """Per-primitive outcome tables (hashable, so a :class:`~nbpe.gain.GainConfig` can hold it).

    Attributes:
      window: ``K``, offsets ``-K..K`` have their own probability.
      offset: ``NP`` tuples of ``2K + 1`` probabilities, ``p(observed = predicted + d)`` for
        ``d = -K..K`` given a predicted stop.
      outside: ``[NP]`` given a predicted stop, probability that physics stops farther than
        ``K`` from it.
      missed: ``[NP]`` given a predicted stop, probability that physics does not stop.
      false_stop: ``[NP]`` given no predicted stop, probability that physics stops.
      primitives: names by primitive index.
      pairs: ``[NP]`` rollouts behind each primitive's table (provenance).
    For each primitive ``sum(offset) + outside + missed = 1`` and ``false_stop`` lies in
    ``(0, 1)``; every probability is positive (smoothed), so no outcome is impossible.
    """

    window: int
    offset: tuple[tuple[float, ...], ...]
    outside: tuple[float, ...]
    missed: tuple[float, ...]
    false_stop: tuple[float, ...]
    primitives: tuple[str, ...] = PRIMITIVE_NAMES
    pairs: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not (isinstance(self.window, int | np.integer) and self.window >= 0):
            raise ValueError(f"OutcomeModel.window must be an int >= 0, got {self.window!r}")
        object.__setattr__(self, "window", int(self.window))
        n = len(self.primitives)
        offset = tuple(_probabilities(row, "offset") for row in self.offset)
        if len(offset) != n or any(len(row) != 2 * self.window + 1 for row in offset):
            raise ValueError(f"OutcomeModel.offset must be {n} rows of 2 * window + 1 = "
                             f"{2 * self.window + 1} probabilities")
        object.__setattr__(self, "offset", offset)
        for name in ("outside", "missed", "false_stop"):
            v = _probabilities(getattr(self, name), name)
            if len(v) != n:
                raise ValueError(f"OutcomeModel.{name} must have {n} entries, got {len(v)}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "primitives", tuple(str(p) for p in self.primitives))
        object.__setattr__(self, "pairs", tuple(int(p) for p in self.pairs))
        for k in range(n):
            total = sum(offset[k]) + self.outside[k] + self.missed[k]
            if abs(total - 1.0) > 1e-6 or min(*offset[k], self.outside[k], self.missed[k]) <= 0:
                raise ValueError(f"OutcomeModel: primitive {self.primitives[k]!r}'s offsets, "
                                 f"outside and missed must be positive and sum to 1, got {total}")
            if not 0.0 < self.false_stop[k] < 1.0:
                raise ValueError(f"OutcomeModel.false_stop must lie in (0, 1), got "
                                 f"{self.false_stop[k]}")

    @classmethod
    def from_counts(cls, observed: Any, predicted: Any, primitive: Any, n_waypoints: int, *,
                    window: int, prior: float = 1.0,
                    primitives: Sequence[str] = PRIMITIVE_NAMES) -> OutcomeModel:
        """Dirichlet-smoothed estimate from rollouts.

        Args:
          observed, predicted: ``[N]`` physics and fast-model stop waypoints in ``[0, T]``.
          primitive: ``[N]`` primitive index of each pair.
          n_waypoints: ``T``.
          window: ``K``.
          prior: Dirichlet concentration added to every category (the ``2K + 3`` of a predicted
            stop, the 2 of no predicted stop), > 0.
        """
        obs, pred, prim = (np.asarray(x, np.int64).reshape(-1)
                           for x in (observed, predicted, primitive))
        if not obs.shape == pred.shape == prim.shape:
            raise ValueError("observed, predicted and primitive must all be [N]")
        t_n = int(n_waypoints)
        if np.any((obs < 0) | (obs > t_n) | (pred < 0) | (pred > t_n)):
            raise ValueError(f"stop waypoints must lie in [0, T] = [0, {t_n}]")
        if not prior > 0:
            raise ValueError(f"prior must be > 0, got {prior}")
        offset, outside, missed, false_stop, pairs = [], [], [], [], []
        for k in range(len(primitives)):
            sel = prim == k
            o, p = obs[sel], pred[sel]
            stop = p < t_n
            d = o[stop] - p[stop]
            hit = o[stop] < t_n
            counts = np.array([np.sum(hit & (d == j)) for j in range(-window, window + 1)],
                              np.float64)
            n_out = float(np.sum(hit & (np.abs(d) > window)))
            n_miss = float(np.sum(~hit))
            cats = np.concatenate([counts, [n_out, n_miss]]) + prior
            cats /= cats.sum()
            offset.append(tuple(cats[:-2]))
            outside.append(float(cats[-2]))
            missed.append(float(cats[-1]))
            n_false = float(np.sum(o[~stop] < t_n))
            false_stop.append((n_false + prior) / (float(np.sum(~stop)) + 2 * prior))
            pairs.append(int(sel.sum()))
        return cls(window=window, offset=tuple(offset), outside=tuple(outside),
                   missed=tuple(missed), false_stop=tuple(false_stop),
                   primitives=tuple(primitives), pairs=tuple(pairs))

    def to_json(self) -> dict:
        """The tables as a JSON-able dict (:meth:`from_json` reads it back)."""
        return dict(window=self.window, primitives=list(self.primitives),
                    offset=[list(r) for r in self.offset], outside=list(self.outside),
                    missed=list(self.missed), false_stop=list(self.false_stop),
                    pairs=list(self.pairs))

    @classmethod
    def from_json(cls, data: dict) -> OutcomeModel:
        """Inverse of :meth:`to_json` (extra keys, e.g. provenance, are ignored)."""
        return cls(window=int(data["window"]), offset=tuple(tuple(r) for r in data["offset"]),
                   outside=tuple(data["outside"]), missed=tuple(data["missed"]),
                   false_stop=tuple(data["false_stop"]),
                   primitives=tuple(data.get("primitives", PRIMITIVE_NAMES)),
                   pairs=tuple(data.get("pairs", ())))

    @classmethod
    def load(cls, path: str | pathlib.Path) -> OutcomeModel:
        """Read a JSON written by ``experiments/calibrate_outcome_model.py`` (its ``model``)."""
        data = json.loads(pathlib.Path(path).read_text())
        return cls.from_json(data.get("model", data))


_ASSETS = pathlib.Path(__file__).resolve().parents[2] / "assets"
DEFAULT_OUTCOME_MODEL_PATH = _ASSETS / "outcome_model.json"
# The shipped tables by the contact margin (m) of the fast model they were fitted to.
OUTCOME_MODEL_PATHS = {0.0: DEFAULT_OUTCOME_MODEL_PATH,
                       0.005: _ASSETS / "outcome_model_margin_5mm.json"}


def default_outcome_model(contact_margin: float = 0.0) -> OutcomeModel:
    """The outcome model shipped for the fast model whose contact spheres are grown by
    ``contact_margin`` (m; ``GainConfig.contact_margin``): ``assets/outcome_model.json`` for
    the inscribed spheres, ``assets/outcome_model_margin_5mm.json`` for 5 mm (each file records
    how it was made: ``experiments/calibrate_outcome_model.py`` on physics rollouts of the
    default scene). A margin without its own table gets the nearest one's, with a warning
    (a table for it: ``calibrate_outcome_model.py --variant``)."""
    margin = min(OUTCOME_MODEL_PATHS, key=lambda m: abs(m - float(contact_margin)))
    if abs(margin - float(contact_margin)) > 1e-9:
        logging.getLogger("nbpe").warning(
            "no outcome model was calibrated for a %.1f mm contact margin; using the %.1f mm "
            "one", 1e3 * contact_margin, 1e3 * margin)
    return OutcomeModel.load(OUTCOME_MODEL_PATHS[margin])


def _outcome_loglik(stop: Array, primitive: Array, t_n: int, model: OutcomeModel) -> Array:
    """``[H, T + 1]`` ``log p(tau | s_i, primitive)`` of the calibrated model for predicted
    stops ``stop [H]`` (``T``: none) of one action of primitive index ``primitive []``; each
    row is normalised over ``tau = 0..T``."""
    k = jnp.clip(jnp.asarray(primitive, jnp.int32), 0, len(model.primitives) - 1)
    offset = jnp.asarray(model.offset, jnp.float32)[k]  # [2K + 1]
    outside = jnp.asarray(model.outside, jnp.float32)[k]
    missed = jnp.asarray(model.missed, jnp.float32)[k]
    false_stop = jnp.asarray(model.false_stop, jnp.float32)[k]
    kw = model.window
    taus = jnp.arange(t_n + 1)
    s = jnp.asarray(stop, jnp.int32)[:, None]  # [H, 1]
    d = taus - s  # [H, T + 1]
    is_stop = taus < t_n
    inside = is_stop & (jnp.abs(d) <= kw)
    n_in = jnp.sum(inside, axis=1, keepdims=True)
    n_out = jnp.maximum(t_n - n_in, 1).astype(jnp.float32)
    p_pred = jnp.where(inside, offset[jnp.clip(d + kw, 0, 2 * kw)],
                       jnp.where(is_stop, outside / n_out, missed))
    p_none = jnp.where(is_stop, false_stop / t_n, 1.0 - false_stop)
    p = jnp.where(s < t_n, p_pred, p_none)
    return (jnp.log(p) - jnp.log(jnp.sum(p, axis=1, keepdims=True))).astype(jnp.float32)
