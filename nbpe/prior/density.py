"""The gridded scene density the chains score on: per bandwidth level, the scene points splatted
(trilinear) onto a lattice and blurred with the position kernel (:class:`SceneDensity`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nbpe import se3
from nbpe.prior.config import PriorConfig
from nbpe.prior.overlap import _SCORE_FLOOR, _table_penalty
from nbpe.types import pytree_dataclass, static_field

Array = jax.Array


@pytree_dataclass
class SceneDensity:
    """The scene density of eq. 1 on lattices, one per bandwidth level (see module docstring).

    Attributes:
      lower: ``[L, 3]`` world position (m) of node ``(0, 0, 0)`` of each level.
      cell: ``[L]`` node spacing (m).
      sigma: ``[L]`` position bandwidth (m).
      values: ``[L * G^3, 4]`` density ``D`` (channel 0) and normal-weighted density ``V``
        (channels 1-3) at the nodes, flat over (level, x, y, z) in C order, for the
        unnormalised kernels, divided by the number of scene points (so ``D`` matches
        ``phi_B`` of the exact estimate). Flat, so a lookup is one row gather with no slicing.
      grid_size: ``G``, nodes per axis.
    """

    lower: Array
    cell: Array
    sigma: Array
    values: Array
    grid_size: int = static_field()


def _blur_matrix(g: int, cell: Array, sigma: Array) -> Array:
    """``[g, g]`` 1-D Gaussian blur with the splat and interpolation blur taken out.

    Trilinear splatting and interpolation each add a hat kernel (variance ``h^2 / 6`` per
    axis), so the taps use ``sigma_b^2 = sigma^2 - h^2 / 3`` (floored at ``(h / 2)^2``) and are
    scaled by ``sigma / sigma_b`` so that a point's blurred peak stays ~1, as for the
    unnormalised kernel of the exact estimate.
    """
    var_b = jnp.maximum(jnp.square(sigma) - jnp.square(cell) / 3.0, jnp.square(0.5 * cell))
    d = jnp.arange(g, dtype=jnp.float32)
    diff = (d[:, None] - d[None, :]) * cell
    return jnp.exp(-0.5 * jnp.square(diff) / var_b) * (sigma / jnp.sqrt(var_b))


def _corners(u: Array, g: int) -> tuple[Array, Array, Array]:
    """Trilinear stencil of lattice coordinates ``u [K, 3]``: flat node ids ``[K, 8]``,
    weights ``[K, 8]`` and whether each point lies inside the lattice ``[K]``."""
    inside = jnp.all((u >= 0.0) & (u <= g - 1.0), axis=-1)
    i0 = jnp.clip(jnp.floor(u), 0, g - 2).astype(jnp.int32)
    f = jnp.clip(u - i0, 0.0, 1.0)
    offs = jnp.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], jnp.int32)
    ijk = i0[:, None, :] + offs[None]                       # [K, 8, 3]
    w = jnp.prod(jnp.where(offs[None] == 1, f[:, None, :], 1.0 - f[:, None, :]), axis=-1)
    flat = (ijk[..., 0] * g + ijk[..., 1]) * g + ijk[..., 2]
    return flat, w, inside


def build_scene_density(scene_pts: Array, scene_nrm: Array, scene_valid: Array,
                        sigmas: Array, grid_size: int) -> SceneDensity:
    """Grid the scene density at bandwidths ``sigmas [L]`` (m) on ``grid_size^3`` lattices.

    Each level is a cube centred on the bounding box of the valid points, padded by
    ``3 sigma``; the node spacing is the cube's edge over ``grid_size - 1``.
    Args:
      scene_pts, scene_nrm: ``[N, 3]`` world frame; scene_valid: ``[N]`` bool.
    """
    g = int(grid_size)
    valid = jnp.asarray(scene_valid, bool)
    pts = jnp.where(valid[:, None], scene_pts, 0.0).astype(jnp.float32)
    nrm = jnp.where(valid[:, None], scene_nrm, 0.0).astype(jnp.float32)
    big = jnp.float32(1e9)
    lo = jnp.min(jnp.where(valid[:, None], pts, big), axis=0)
    hi = jnp.max(jnp.where(valid[:, None], pts, -big), axis=0)
    any_valid = jnp.any(valid)
    lo, hi = jnp.where(any_valid, lo, 0.0), jnp.where(any_valid, hi, 0.0)
    centre, half = 0.5 * (lo + hi), 0.5 * jnp.max(hi - lo)
    mass = valid.astype(jnp.float32) / jnp.maximum(jnp.sum(valid), 1)
    chans = mass[:, None] * jnp.concatenate([jnp.ones_like(pts[:, :1]), nrm], axis=-1)

    def level(sigma):
        edge = 2.0 * (half + 3.0 * sigma)
        cell = edge / (g - 1)
        lower = centre - 0.5 * edge
        flat, w, _ = _corners((pts - lower) / cell, g)
        grid = jnp.zeros((g * g * g, 4), jnp.float32).at[flat.reshape(-1)].add(
            (w[..., None] * chans[:, None, :]).reshape(-1, 4))
        b = _blur_matrix(g, cell, sigma)
        grid = grid.reshape(g, g, g, 4)
        grid = jnp.einsum("ai,ijkc->ajkc", b, grid)
        grid = jnp.einsum("bj,ajkc->abkc", b, grid)
        grid = jnp.einsum("ck,abkd->abcd", b, grid)
        return lower, cell, grid

    sigmas = jnp.asarray(sigmas, jnp.float32)
    lower, cell, values = jax.vmap(level)(sigmas)
    return SceneDensity(lower=lower, cell=cell, sigma=sigmas, values=values.reshape(-1, 4),
                        grid_size=g)


def _grid_log_overlap(world_pts: Array, world_nrm: Array, density: SceneDensity, level: Array,
                      kappa: Array) -> Array:
    """Gridded log of mean_m phi_B at ``world_pts [M, 3]`` with normals ``[M, 3]``."""
    g = density.grid_size
    u = (world_pts - density.lower[level]) / density.cell[level]
    flat, w, inside = _corners(u, g)
    vals = density.values[flat + level * g ** 3]            # [M, 8, 4]
    interp = jnp.sum(w[..., None] * vals, axis=1)           # [M, 4]
    # Far from the scene D and V vanish; every division is guarded with a where on both
    # sides so that the gradient stays finite there too (the refinement differentiates this).
    d_ok = interp[:, 0] > 1e-20
    d = jnp.where(inside & d_ok, interp[:, 0], 0.0)
    v2 = jnp.sum(jnp.square(interp[:, 1:]), axis=-1)
    v_ok = d_ok & (v2 > 1e-36)
    v_norm = jnp.sqrt(jnp.where(v_ok, v2, 1.0))
    mean_dir = jnp.where(v_ok[:, None], interp[:, 1:] / v_norm[:, None], 0.0)
    # Scene normals spread around their mean (resultant length r < 1) widen the effective
    # normal kernel: convolving vMF(kappa) with a spread of concentration ~1/(1 - r) gives
    # ~vMF(kappa_eff), 1/kappa_eff = 1/kappa + (1 - r), with peak kappa_eff/kappa.
    r = jnp.clip(jnp.where(v_ok, v_norm / jnp.where(d_ok, interp[:, 0], 1.0), 0.0), 0.0, 1.0)
    kappa_eff = kappa / (1.0 + kappa * (1.0 - r))
    cos = jnp.clip(jnp.sum(world_nrm * mean_dir, axis=-1), -1.0, 1.0)
    amp = jnp.where(kappa > 0, kappa_eff / jnp.maximum(kappa, 1e-30), 1.0)
    phi = d * amp * jnp.exp(kappa_eff * (cos - 1.0))
    return jnp.log(jnp.mean(phi) + _SCORE_FLOOR)


def _grid_score(pose: Array, model_pts: Array, model_nrm: Array, density: SceneDensity,
                level: Array, kappa: Array, config: PriorConfig, support: Array) -> Array:
    world_pts = se3.pose_apply(pose, model_pts)
    world_nrm = se3.pose_rotate(pose, model_nrm)
    return (_grid_log_overlap(world_pts, world_nrm, density, level, kappa)
            - _table_penalty(pose, support, config))
