"""The belief's footprint on the grid: the occupancy posterior of its cells (eqs. 4-5) and the
cell-to-hypotheses and normal tables (eqs. 6-7)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from nbpe.belief.particles import Belief, _check_grid, _weights
from nbpe.occupancy import GridSpec
from nbpe.types import pytree_dataclass

Array = jax.Array



@pytree_dataclass
class CellTable:
    """Cell-to-hypotheses lookup tables of eqs. 6-7 as flat sorted arrays (static shapes).

    The ``H * P`` (cell, hypothesis) pairs of a belief, sorted by cell and, within a cell, by
    hypothesis. Pairs of hypotheses with zero weight and entries of ``J(x)`` that are -1 (outside
    the grid, repeats) carry ``cell = -1`` and sit at the end, beyond ``offsets[G]``.

    Attributes:
      cell: ``[H * P]`` int32 sorted flat cell ids; -1 for the unused tail.
      hypothesis: ``[H * P]`` int32 hypothesis index i of each pair.
      normal: ``[H * P, 3]`` world normal n(i, j) of each pair (eq. 7).
      offsets: ``[G + 1]`` int32: the pairs of cell j are ``offsets[j]:offsets[j + 1]``
        (eq. 6: I(j)); ``offsets[G]`` is the number of used pairs.
    """

    cell: Array
    hypothesis: Array
    normal: Array
    offsets: Array


@jax.jit
def _posterior(belief: Belief, log_odds: Array) -> Array:
    g = log_odds.shape[0]
    w = _weights(belief.log_w)
    valid = (belief.cells >= 0) & (belief.cells < g)
    idx = jnp.where(valid, belief.cells, g).reshape(-1)
    wv = jnp.broadcast_to(w[:, None], belief.cells.shape).reshape(-1)
    # J(x_i) lists each cell once, so this is sum_{i: j in J(x_i)} w_i.
    mass = jnp.zeros((g,), jnp.float32).at[idx].add(wv, mode="drop")
    p = jax.nn.sigmoid(log_odds)
    return jnp.clip(p + (1.0 - p) * mass, 0.0, 1.0)


def occupancy_posterior(belief: Belief, log_odds: Array) -> Array:
    """Eqs. 4-5: ``p(m_j | z) = p_j + (1 - p_j) * sum_{i: j in J(x_i)} w_i``.

    A cell covered by hypothesis i is occupied if the object is at ``x_i`` and otherwise
    keeps its measured probability ``p_j = sigmoid(log_odds_j)``.

    Args:
      belief: the belief (normalised weights; a collapsed belief adds nothing).
      log_odds: ``[G]`` occupancy grid.
    Returns:
      ``[G]`` float32 occupancy probabilities in ``[0, 1]``.
    """
    _check_grid(belief, log_odds, "occupancy_posterior")
    return _posterior(belief, jnp.asarray(log_odds, jnp.float32))


@functools.partial(jax.jit, static_argnames=("num_cells",))
def _cell_table(belief: Belief, num_cells: int) -> CellTable:
    h, p = belief.cells.shape
    g = num_cells
    alive = belief.log_w > -jnp.inf
    cells = jnp.where(alive[:, None] & (belief.cells >= 0) & (belief.cells < g),
                      belief.cells, -1).reshape(-1)
    hyp = jnp.broadcast_to(jnp.arange(h, dtype=jnp.int32)[:, None], (h, p)).reshape(-1)
    key = jnp.where(cells >= 0, cells, g)
    # Pairs are laid out hypothesis-major, so a stable sort by cell keeps hypotheses ordered
    # within each cell; unused pairs (key g) go to the end.
    order = jnp.argsort(key, stable=True)
    skey = key[order]
    offsets = jnp.searchsorted(skey, jnp.arange(g + 1, dtype=skey.dtype), side="left")
    return CellTable(cell=jnp.where(skey < g, skey, -1).astype(jnp.int32),
                     hypothesis=hyp[order],
                     normal=belief.normals.reshape(-1, 3)[order],
                     offsets=offsets.astype(jnp.int32))


def cell_table(belief: Belief, spec: GridSpec) -> CellTable:
    """Eqs. 6-7: the cell-to-hypotheses table I(j) and the normal table n(i, j).

    Built in JAX with static shapes (``H * P`` pairs). Hypotheses with zero weight are left
    out (their pairs are in the unused tail), so I(j) lists only live hypotheses.

    Args:
      belief: the belief (``cells`` must index ``spec``'s grid).
      spec: the occupancy grid.
    """
    if not isinstance(belief, Belief):
        raise ValueError(f"cell_table: belief must be a Belief, got {type(belief).__name__}")
    if not isinstance(spec, GridSpec):
        raise ValueError(f"cell_table: spec must be a GridSpec, got {type(spec).__name__}")
    return _cell_table(belief, spec.num_cells)


def _check_cell(table: CellTable, j: int) -> int:
    g = int(np.shape(table.offsets)[0]) - 1
    j = int(j)
    if not 0 <= j < g:
        raise ValueError(f"cell index j must lie in [0, {g}), got {j}")
    return j


def hypotheses_of(table: CellTable, j: int) -> np.ndarray:
    """I(j): the (live) hypotheses whose footprint covers cell ``j``, ascending. For
    inspection and tests (Python level, dynamic size)."""
    j = _check_cell(table, j)
    off = np.asarray(table.offsets)
    return np.asarray(table.hypothesis)[off[j]:off[j + 1]]


def normals_of(table: CellTable, j: int) -> np.ndarray:
    """n(i, j) for the hypotheses of :func:`hypotheses_of` (same order), ``[l_j, 3]``."""
    j = _check_cell(table, j)
    off = np.asarray(table.offsets)
    return np.asarray(table.normal)[off[j]:off[j + 1]]
