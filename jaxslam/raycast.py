"""Visibility by ray casting: a polar depth buffer, then a per-cell range comparison.

``docs/model.md``, "Measurement model inside the filter": a cell is visible from a pose when it lies
within ``R_max`` and no opaque cell stands before it on the ray from the pose. The first
opaque cell on a ray is itself visible; unknown cells are transparent.

The fast form used here (``docs/jax-cpu-notes.md``): cast one ray per fine bearing bin and keep the range
of the *centre* of the first opaque cell it meets (the depth buffer), then compare every
cell's own centre range with its bin's depth:

    visible_n  <=>  rho_n <= R_max  and  rho_n <= depth[bin(n)] + res / 2.

The tolerance of half a cell keeps the wall cells of a bin that are a little further than the
one the ray met, while the cell behind a one-cell wall (a whole cell further) stays hidden.

Bins are uniform in the *diamond angle* (a monotone pseudo-angle in [0, 4) that needs one
division instead of an ``atan2``). With ``N`` bins a bin spans between ``4/N`` and ``8/N``
radians of true angle (the pseudo-angle's slope is between 1/2 and 1), i.e. 0.22 to 0.45
degrees for ``N = 1024``: finer than a 0.02 cell seen at 2.5 (0.46 degrees).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.spec import GridSpec, SensorSpec

__all__ = ["diamond_angle", "bin_directions", "beam_hits", "depth_buffer", "widen_depth",
           "cell_visibility", "n_ray_samples", "points_visible", "return_depth", "near_returns"]

_BIG = 1e6


def diamond_angle(dy, dx):
    """Monotone pseudo-angle of the direction ``(dx, dy)`` in [0, 4).

    0 is +x, 1 is +y, 2 is -x, 3 is -y; ``(0, 0)`` maps to 0.
    """
    a = jnp.abs(dx) + jnp.abs(dy)
    a = jnp.where(a > 0, a, 1.0)
    p = jnp.where(
        dy >= 0,
        jnp.where(dx >= 0, dy / a, 1.0 - dx / a),
        jnp.where(dx < 0, 2.0 - dy / a, 3.0 + dx / a),
    )
    return jnp.where(p >= 4.0, 0.0, p)


def bin_directions(n_bins: int) -> np.ndarray:
    """Unit direction of the centre of each diamond-angle bin, ``(n_bins, 2)`` float64."""
    p = 4.0 * (np.arange(n_bins) + 0.5) / n_bins
    q = np.floor(p)
    f = p - q
    dx = np.select([q == 0, q == 1, q == 2, q == 3], [1 - f, -f, -(1 - f), f])
    dy = np.select([q == 0, q == 1, q == 2, q == 3], [f, 1 - f, -f, -(1 - f)])
    v = np.stack([dx, dy], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def n_ray_samples(grid: GridSpec, sensor: SensorSpec) -> int:
    """Samples per visibility ray: spacing ``ray_step * resolution`` up to ``R_max``."""
    return int(math.ceil(sensor.r_max / (sensor.ray_step * grid.resolution)))


def depth_buffer(position, opaque, grid: GridSpec, sensor: SensorSpec, block=None):
    """Range of the first opaque cell centre in each bearing bin, for one particle.

    Args:
        position: ``(2,)`` the ray origin ``[x, y]`` in the map frame.
        opaque: ``(H, W)`` bool, the cells that stop a ray; with ``block``, the block's
            ``(h, w)`` cells only.
        grid: the grid geometry.
        sensor: provides ``r_max``, ``n_vis_bins`` and ``ray_step``.
        block: ``None``, or the :class:`jaxslam.update_window.Block` that ``opaque`` is,
            which must hold every cell of the grid within ``R_max`` of ``position``
            (:func:`jaxslam.update_window.place`); the depths are the same as on the grid.

    Returns:
        ``(n_vis_bins,)`` float32 depths; a large number where a ray meets nothing opaque.
        Rays leave the grid as through transparent cells.
    """
    n_bins = sensor.n_vis_bins
    n_samp = n_ray_samples(grid, sensor)
    step = sensor.ray_step * grid.resolution
    dirs = jnp.asarray(bin_directions(n_bins), dtype=jnp.float32)  # (N, 2)
    flat_opaque = opaque.reshape(-1)
    if block is None:
        index = grid.flat_index
    else:
        corner = block.row * block.width + block.col

        def index(row, col):
            return row * block.width + col - corner

    def sample(k):
        """Range of sample ``k``'s cell centre where that cell is opaque, else _BIG. (N,)"""
        s = (k.astype(jnp.float32) + 0.5) * step
        px = position[0] + dirs[:, 0] * s
        py = position[1] + dirs[:, 1] * s
        row, col = grid.cell_of(px, py)
        inside = grid.contains(row, col)
        hit = inside & flat_opaque[jnp.where(inside, index(row, col), 0)]
        cx, cy = grid.cell_offset(row, col, position[0], position[1])
        return jnp.where(hit, jnp.sqrt(cx * cx + cy * cy), _BIG)

    # A loop along the ray with a running minimum, unrolled by 5: XLA fuses each group of
    # five samples into one pass over the bins and never materialises the (N, K) samples
    # (2.3 ms for 40 particles against 6-8 ms for the (N, K) array and its reduction).
    return jax.lax.fori_loop(0, n_samp, lambda k, acc: jnp.minimum(acc, sample(k)),
                             jnp.full((n_bins,), _BIG, jnp.result_type(position, jnp.float32)),
                             unroll=5)


def beam_hits(pose, opaque, grid: GridSpec, sensor: SensorSpec):
    """The first opaque cell each of the sensor's beams enters, for one particle.

    The filter-side twin of the simulator's beam model (``docs/model.md``: each beam returns the first
    occupied cell it meets, at that cell's centre, when the centre is within ``R_max``): an
    exact grid traversal (Amanatides & Woo), every beam crossing one cell boundary per
    iteration, all beams at once, for the fixed number of crossings a ray of length
    ``R_max`` plus a cell diagonal can make. Sampling the beam instead (every quarter cell)
    missed the corners that beams clip and disagreed with the simulator on 5.6 % of beams.
    Cells outside the grid are transparent. The hit cells are piecewise constant in the
    pose; no gradient flows through the traversal.

    Args:
        pose: ``(3,)`` the sensor pose in the map frame.
        opaque: ``(H, W)`` bool, the cells that stop a beam.
        grid: the grid geometry.
        sensor: provides the beam bearings and ``r_max``.

    Returns:
        ``(centres (B, 2), valid (B,))``: the map-frame centre of each beam's first opaque cell
        and whether there is one with its centre within ``R_max``.
    """
    pose = jax.lax.stop_gradient(pose)
    res = grid.resolution
    ang = pose[2] + jnp.asarray(sensor.beam_bearings(), jnp.float32)  # (B,)
    dx, dy = jnp.cos(ang), jnp.sin(ang)
    # The traversal works in cell units from the grid's corner: the start cell is
    # ``floor(gx), floor(gy)`` (:meth:`GridSpec.cell_of`) and ``fx, fy`` the offsets inside it.
    gx = (pose[0] - grid.origin_x) / res
    gy = (pose[1] - grid.origin_y) / res
    fx, fy = gx - jnp.floor(gx), gy - jnp.floor(gy)
    step_c = jnp.where(dx > 0, 1, -1).astype(jnp.int32)
    step_r = jnp.where(dy > 0, 1, -1).astype(jnp.int32)
    inv_x = jnp.where(dx != 0, 1.0 / jnp.maximum(jnp.abs(dx), 1e-30), _BIG)
    inv_y = jnp.where(dy != 0, 1.0 / jnp.maximum(jnp.abs(dy), 1e-30), _BIG)
    # Range (in cells) to the first vertical / horizontal cell boundary.
    t_x = jnp.where(dx != 0, jnp.where(dx > 0, 1.0 - fx, fx) * inv_x, _BIG)
    t_y = jnp.where(dy != 0, jnp.where(dy > 0, 1.0 - fy, fy) * inv_y, _BIG)
    n_b = ang.shape[0]
    col = jnp.full((n_b,), jnp.floor(gx), jnp.float32).astype(jnp.int32)
    row = jnp.full((n_b,), jnp.floor(gy), jnp.float32).astype(jnp.int32)
    flat_opaque = opaque.reshape(-1)
    # A ray of length L cells crosses at most L (|dx| + |dy|) <= L sqrt 2 boundaries.
    n_iter = math.ceil(math.sqrt(2.0) * (sensor.r_max / res + math.sqrt(2.0))) + 2

    def body(_, carry):
        row, col, t_x, t_y, found, hit_r, hit_c = carry
        inside = grid.contains(row, col)
        occ = inside & flat_opaque[jnp.where(inside, grid.flat_index(row, col), 0)]
        first = occ & ~found
        hit_r = jnp.where(first, row, hit_r)
        hit_c = jnp.where(first, col, hit_c)
        found = found | occ
        go_x = t_x < t_y
        col = col + jnp.where(go_x, step_c, 0)
        t_x = t_x + jnp.where(go_x, inv_x, 0.0)
        row = row + jnp.where(go_x, 0, step_r)
        t_y = t_y + jnp.where(go_x, 0.0, inv_y)
        return row, col, t_x, t_y, found, hit_r, hit_c

    init = (row, col, t_x, t_y, jnp.zeros((n_b,), bool), row, col)
    _, _, _, _, found, hit_r, hit_c = jax.lax.fori_loop(0, n_iter, body, init)
    centres = jnp.stack(grid.cell_centre(hit_r, hit_c), axis=-1)
    d = centres - pose[None, :2]
    valid = found & (jnp.sum(d * d, axis=-1) <= sensor.r_max ** 2)
    return centres, valid


def widen_depth(depth, half_width: int):
    """Minimum of the depth over ``2 half_width + 1`` neighbouring bins (circularly).

    A return occludes the angular footprint of its beam, not only the one bin its cell falls
    in: the beams are 0.8 deg apart and the bins 0.22-0.45 deg wide, so without this the
    bins between two returns from the same wall see through it (and mark the space behind
    the wall free). The cost is a slightly conservative visibility beside depth edges (cells
    within a beam width past a corner are not updated in that scan).

    Args:
        depth: ``(n_bins,)``.
        half_width: bins on each side (0 returns ``depth`` unchanged).
    """
    if half_width <= 0:
        return depth
    wrapped = jnp.concatenate([depth[-half_width:], depth, depth[:half_width]])
    return jax.lax.reduce_window(wrapped, jnp.inf, jax.lax.min, (2 * half_width + 1,), (1,),
                                 "VALID")


def cell_visibility(position, depth, grid: GridSpec, sensor: SensorSpec, slack=0.0,
                    block=None):
    """Cells visible from ``position`` given its depth buffer.

    Args:
        position: ``(2,)``.
        depth: ``(n_vis_bins,)`` from :func:`depth_buffer`.
        grid: grid geometry.
        sensor: sensor geometry.
        slack: extra range behind the depth that still counts as visible (see
            :func:`points_visible`).
        block: ``None`` (every cell), or a :class:`jaxslam.update_window.Block`: its cells
            only, with the grid's own cell centres.

    Returns:
        ``(H, W)`` bool, or the block's ``(h, w)``.
    """
    dx, dy = _cell_offsets(position, grid, block)
    return points_visible(dx, dy, depth, grid, sensor, slack)


def _cell_offsets(position, grid: GridSpec, block=None):
    """Offsets ``(dx, dy)`` of the cell centres from ``position``, ``(1, W)`` and ``(H, 1)``
    (the block's, with a :class:`jaxslam.update_window.Block`)."""
    xs, ys = grid.cell_centres()
    xs, ys = jnp.asarray(xs, dtype=jnp.float32), jnp.asarray(ys, dtype=jnp.float32)
    if block is not None:
        xs = jax.lax.dynamic_slice(xs, (block.col,), (block.width,))
        ys = jax.lax.dynamic_slice(ys, (block.row,), (block.height,))
    return xs[None, :] - position[0], ys[:, None] - position[1]


def _bin(dy, dx, n_bins: int):
    """The diamond-angle bin of the direction ``(dx, dy)``, int32, any shape."""
    return jnp.clip(jnp.floor(diamond_angle(dy, dx) * (n_bins / 4.0)).astype(jnp.int32), 0,
                    n_bins - 1)


def points_visible(dx, dy, depth, grid: GridSpec, sensor: SensorSpec, slack=0.0):
    """Visibility of cell centres at offsets ``(dx, dy)`` from the ray origin (any shape).

    A cell is visible when its centre range is within ``R_max`` and at most
    ``depth + res / 2 + slack`` (``slack`` may be a traced array).
    """
    rng = jnp.sqrt(dx * dx + dy * dy)
    b = _bin(dy, dx, sensor.n_vis_bins)
    return (rng <= sensor.r_max) & (rng <= depth[b] + 0.5 * grid.resolution + slack)


def return_depth(ranges, bearings, mask, heading, sensor: SensorSpec):
    """The scan's own polar depth buffer, ``(n_vis_bins,)``: each bin holds the shortest range
    of the returns whose end points fall in it (:data:`_BIG` where none does).

    Args:
        ranges, bearings, mask: the scan's ``(M,)`` arrays (padding masked out).
        heading: the pose's heading (the bins are map-frame directions from its position).
        sensor: provides ``n_vis_bins``.
    """
    n_bins = sensor.n_vis_bins
    a = heading + bearings
    b = _bin(jnp.sin(a), jnp.cos(a), n_bins)
    return jnp.full((n_bins,), _BIG, jnp.float32).at[b].min(
        jnp.where(mask, ranges, _BIG).astype(jnp.float32))


def near_returns(position, ret_depth, band, grid: GridSpec, sensor: SensorSpec, block=None):
    """Cells whose centre range lies within ``band`` of their bin's ``ret_depth``
    (:func:`return_depth`, usually widened by :func:`widen_depth`), ``(H, W)`` bool (or the
    block's ``(h, w)``, as :func:`cell_visibility`)."""
    dx, dy = _cell_offsets(position, grid, block)
    rng = jnp.sqrt(dx * dx + dy * dy)
    return jnp.abs(rng - ret_depth[_bin(dy, dx, sensor.n_vis_bins)]) <= band
