"""The depth view's free space at the scale of its pixels: a hypothesis that puts part of the
object between the camera and the surface it measured is contradicted by the view.

Eq. 1 scores only where the model's points land on the scene, and the occupancy evidence
(eqs. 2-3, :mod:`nbpe.belief.evidence`) sees the free space at the grid's scale: a small
feature turned towards the camera (the knob cylinder's 1.6 cm knob, a mug's handle) stands a
cell or two in front of the body it sits on, of which the view saw one free at most, and a
hypothesis that shows it keeps most of its weight (29 % of the knob's prior weight on one seed,
every one of those hypotheses with at least 3 of 300 model points in front of the measured
surface; the truth, over 12 objects x 6 seeds, with none).

The view's points are binned by direction from the sensor origin into a :class:`RangeImage`
(a virtual pinhole image about the direction of a given centre, ``size x size`` bins of
``bin_rad`` radians: static shapes for every view), each bin holding the nearest measured range;
each bin then takes the least range within ``spread`` bins (a silhouette a few mm off does not
count: without it, the truth of a bottle had up to 6 points in front at its rim, with it none).
A model point of hypothesis ``x`` whose range is below its bin's by more than ``margin`` is in
front of the view; bins without a measurement say nothing. The log-likelihood is ``-nats`` per
point in front (:func:`points_in_front`, :func:`reweight_by_view`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax import lax

from nbpe import se3
from nbpe.belief.particles import Belief, log_normalize
from nbpe.types import DepthView, pytree_dataclass, replace

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class ViewFreeSpace:
    """The view's free space at the pixel scale (module docstring).

    Attributes:
      margin: m; a model point nearer to the sensor than the measured surface in its bin by
        more than this is in front of the view (the depth noise is about 1.5 mm at 0.7 m).
      bin_rad: the range image's bin, radians (the default camera's pixel is 2 / 525 rad).
      spread: bins; each bin's range is the least within this many bins either way.
      size: bins per side of the range image (``size * bin_rad`` radians across).
      nats: log-likelihood lost per model point in front of the view.
    """

    margin: float = 0.006
    bin_rad: float = 0.004
    spread: int = 2
    size: int = 256
    nats: float = 1.0

    def __post_init__(self) -> None:
        for name in ("margin", "bin_rad", "nats"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v > 0):
                raise ValueError(f"ViewFreeSpace.{name} must be a positive finite number, got "
                                 f"{v!r}")
        for name, least in (("spread", 0), ("size", 8)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise ValueError(f"ViewFreeSpace.{name} must be an integer >= {least}, got "
                                 f"{v!r}")


@pytree_dataclass
class RangeImage:
    """The nearest measured range per direction from the sensor (:func:`range_image`).

    Attributes:
      origin: ``[3]`` the sensor origin (m, world frame).
      axes: ``[3, 3]`` rows: the image's right, up and forward unit vectors (world frame).
      ranges: ``[S, S]`` m, the least measured range within ``spread`` bins; ``inf`` where
        nothing was measured.
    """

    origin: Array
    axes: Array
    ranges: Array


def _axes(forward: Array) -> Array:
    forward = forward / jnp.linalg.norm(forward)
    helper = jnp.where(jnp.abs(forward[2]) > 0.9, jnp.asarray([1.0, 0.0, 0.0]),
                       jnp.asarray([0.0, 0.0, 1.0]))
    right = jnp.cross(forward, helper)
    right = right / jnp.linalg.norm(right)
    return jnp.stack([right, jnp.cross(right, forward), forward])


def _bins(image_axes: Array, origin: Array, x: Array, config: ViewFreeSpace
          ) -> tuple[Array, Array, Array]:
    """``(flat bin [...], inside [...], range [...])`` of world points ``x [..., 3]``."""
    v = x - origin
    local = v @ image_axes.T                                  # [..., 3] right, up, forward
    ahead = local[..., 2] > 1e-6
    z = jnp.where(ahead, local[..., 2], 1.0)
    half = config.size / 2
    i = jnp.floor(local[..., 0] / z / config.bin_rad + half).astype(jnp.int32)
    j = jnp.floor(local[..., 1] / z / config.bin_rad + half).astype(jnp.int32)
    inside = ahead & (i >= 0) & (i < config.size) & (j >= 0) & (j < config.size)
    flat = jnp.where(inside, i * config.size + j, config.size * config.size)
    return flat, inside, jnp.linalg.norm(v, axis=-1)


@functools.partial(jax.jit, static_argnames="config")
def range_image(view: DepthView, centre: Array, config: ViewFreeSpace = ViewFreeSpace()
                ) -> RangeImage:
    """The :class:`RangeImage` of ``view`` about the direction of ``centre [3]`` (m, world
    frame; e.g. the belief's mean position)."""
    origin = jnp.asarray(view.origin, jnp.float32)
    image_axes = _axes(jnp.asarray(centre, jnp.float32) - origin)
    flat, inside, rng = _bins(image_axes, origin, jnp.asarray(view.points, jnp.float32), config)
    keep = inside & jnp.asarray(view.valid, bool) & jnp.isfinite(rng)
    n = config.size * config.size
    img = jnp.full((n + 1,), jnp.inf, jnp.float32).at[jnp.where(keep, flat, n)].min(
        jnp.where(keep, rng, jnp.inf))[:n].reshape(config.size, config.size)
    w = 2 * config.spread + 1
    img = lax.reduce_window(img, jnp.inf, lax.min, (w, w), (1, 1), "SAME")
    return RangeImage(origin=origin, axes=image_axes, ranges=img)


@functools.partial(jax.jit, static_argnames="config")
def points_in_front(image: RangeImage, poses: Array, points: Array,
                    config: ViewFreeSpace = ViewFreeSpace()) -> Array:
    """``[H]`` int32: how many of the object-frame ``points [P, 3]`` (m) placed at each of
    ``poses [H, 7]`` lie in front of the view by more than ``config.margin``."""
    q = se3.quat_normalize(se3.quaternion(poses))[:, None]
    x = se3.quat_rotate(q, points[None]) + se3.position(poses)[:, None]   # [H, P, 3]
    flat, inside, rng = _bins(image.axes, image.origin, x, config)
    n = config.size * config.size
    seen = jnp.concatenate([image.ranges.reshape(n), jnp.full((1,), jnp.inf)])[flat]
    front = inside & jnp.isfinite(seen) & (rng < seen - config.margin)
    return jnp.sum(front, axis=1).astype(jnp.int32)


def reweight_by_view(belief: Belief, image: RangeImage, points: Array,
                     config: ViewFreeSpace = ViewFreeSpace()) -> Belief:
    """``log_w_i -= config.nats * points_in_front(x_i)`` (renormalised; all ``-inf`` stays so):
    the view's free space at its pixels, for the object-frame surface ``points [P, 3]``."""
    if not isinstance(config, ViewFreeSpace):
        raise ValueError(f"reweight_by_view: config must be a ViewFreeSpace, got "
                         f"{type(config).__name__}")
    if not isinstance(image, RangeImage):
        raise ValueError(f"reweight_by_view: image must be a RangeImage (range_image), got "
                         f"{type(image).__name__}")
    if jnp.ndim(points) != 2 or jnp.shape(points)[1] != 3:
        raise ValueError(f"reweight_by_view: points must be [P, 3] (object frame, m), got "
                         f"shape {jnp.shape(points)}")
    count = points_in_front(image, jnp.asarray(belief.poses, jnp.float32),
                            jnp.asarray(points, jnp.float32), config)
    return replace(belief, log_w=log_normalize(
        belief.log_w - config.nats * count.astype(jnp.float32)))
