"""Eq. 2-3's map update on a block of each particle's grid round it, bit for bit.

A scan reaches ``R_max``, so a step can change only the cells within ``R_max`` of a particle,
yet the dense form of steps 2-5 (:func:`jaxslam.filter.step`) zeroes eq. 3's sums, builds the
opaque cells and tests the visibility of every cell of every particle's grid. Here those steps
run on an ``h x w`` block of each particle's grid, placed round the particle inside the step
(clamped to the grid), sliced out and written back.

The block holds every cell that can matter (:func:`_reach`): a visible cell's centre lies
within ``R_max`` of the particle, and the depth buffer's last sample is half a ray step past
``R_max``. Eq. 3's terms for cells outside the block, and the opaque marks of returns outside
it, are dropped: beyond the reach no visibility ray samples a cell and no cell is visible, so
the dense form never uses them either. Only indices change: every value comes from the full
grid's coordinates (a cell's row and column, its centre from
:meth:`~jaxslam.spec.GridSpec.cell_centres`), by the same operations in the same order, and
eq. 3's scatter adds the same terms to each cell in the same order. So the block update gives
the dense update's maps bit for bit (``tests/jaxslam/test_update_window.py``) with no fallback
to the dense form.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam.spec import FilterSpec, GridSpec

__all__ = ["BLOCK_AXES", "Block", "block_shape", "place", "slice_map", "to_block", "write_maps"]

# Cells beyond R_max / resolution + ray_step (the depth buffer's last sample, in cells) that
# the reach adds: the particle's position inside its cell and the distance from a point to the
# centre of its cell are each under a cell.
_REACH_SLACK = 2


class Block(NamedTuple):
    """Each particle's block: first rows and columns (traced int32, ``(S,)`` or scalars
    inside a ``vmap``) and the static size."""

    row: jax.Array
    col: jax.Array
    height: int
    width: int


# ``vmap``'s ``in_axes`` for a Block of every particle: its corners mapped, its size shared.
BLOCK_AXES = Block(0, 0, None, None)


def _reach(spec: FilterSpec) -> int:
    """Rows (and columns) on each side of a particle's cell that one step can touch."""
    sensor, res = spec.sensor, spec.grid.resolution
    return math.ceil(sensor.r_max / res + sensor.ray_step) + _REACH_SLACK


def block_shape(spec: FilterSpec) -> tuple[int, int] | None:
    """The blocks' ``(h, w)``, or ``None`` (the dense update) where a block would cover most
    of the grid anyway or ``FilterSpec.update_window`` is False."""
    if not spec.update_window:
        return None
    h, w = spec.grid.shape
    side = 2 * _reach(spec) + 1
    bh, bw = min(side, h), min(side, w)
    if bh * bw > 0.8 * h * w:
        return None
    return bh, bw


def place(poses, spec: FilterSpec, shape: tuple[int, int]) -> Block:
    """Each particle's block round its cell, ``poses`` ``(S, 3)``.

    The block starts :func:`_reach` rows before the particle's row, moved into the grid where
    that would leave it; either way it holds every row of the grid within the reach (the
    same for columns), since it is ``2 reach + 1`` rows tall or the grid's height.
    """
    grid = spec.grid
    reach = _reach(spec)
    rows, cols = grid.cell_of(poses[:, 0], poses[:, 1])
    r0 = jnp.clip(rows - reach, 0, grid.height - shape[0]).astype(jnp.int32)
    c0 = jnp.clip(cols - reach, 0, grid.width - shape[1]).astype(jnp.int32)
    return Block(r0, c0, shape[0], shape[1])


def to_block(flat, block: Block, grid: GridSpec):
    """One particle's flat grid indices (:meth:`GridSpec.flat_index`) as flat indices into
    its block.

    Returns:
        ``(index, inside)``: the block's row-major index (0 where the cell is outside it) and
        whether the cell lies in the block. Negative ``flat`` (no cell) is outside.
    """
    row, col = grid.unflatten(flat)
    row, col = row - block.row, col - block.col
    inside = (flat >= 0) & (row >= 0) & (row < block.height) & (col >= 0) & (col < block.width)
    return jnp.where(inside, row * block.width + col, 0), inside


def slice_map(logodds, block: Block):
    """One particle's block of its map ``(H, W)``, ``(h, w)``."""
    return jax.lax.dynamic_slice(logodds, (block.row, block.col), (block.height, block.width))


def write_maps(logodds, new_block, block: Block):
    """``logodds`` ``(S, H, W)`` with each particle's block replaced by ``new_block``."""
    return jax.vmap(lambda m, b, r, c: jax.lax.dynamic_update_slice(m, b, (r, c)))(
        logodds, new_block, block.row, block.col)
