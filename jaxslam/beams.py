"""What a real laser's beams see: the cells a scan updates, and the sparse map update.

The filter's own update (:func:`jaxslam.filter.step`) tests every cell of the grid against a
polar depth buffer over a full circle, the simulated 360° sensor's. A real laser sees a sector,
and the depth buffer hides the far cells of a wall seen at a grazing angle (docs/decisions.md,
"Recorded logs"); here the cells a scan updates are those its beams cross (:func:`seen_cells`),
and eq. 2 is evaluated at those cells only (:func:`seen_values`), a :class:`MapUpdate` of flat
cell indices and values that :func:`apply_update` writes into the grids. :func:`fov_mask` is
the field of view as a cell mask, for the filter's own update on a sector-shaped sensor.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam import grid as grid_ops
from jaxslam import measurement
from jaxslam.spec import FilterSpec, GridSpec, Params, Scan

__all__ = [
    "Beams",
    "MapUpdate",
    "apply_update",
    "beam_visibility",
    "beams_of",
    "fov_mask",
    "seen_cells",
    "seen_cells_and_prior",
    "seen_values",
]


class Beams(NamedTuple):
    """What each beam of a scan says about free space (beam visibility, :func:`beam_visibility`).

    Attributes:
        reach: how far the beam is known to have travelled (m): its return's range for a
            return within ``R_max``, ``R_max`` for a return beyond it or no return.  shape=(M,)
        blockable: the beam had no return at all: it stops at the first occupied cell of the
            prior map (a missed detection of that cell), else it reaches ``reach``.  shape=(M,)
    """

    reach: jax.Array
    blockable: jax.Array


class MapUpdate(NamedTuple):
    """A sparse map update: new log-odds at some cells of each particle's grid.

    Attributes:
        seen: flat cell indices (``H * W``: none; repeats carry equal values). shape=(S, N)
        values: the cells' new log-odds.                                     shape=(S, N)
    """

    seen: jax.Array
    values: jax.Array


def beams_of(ranges, returned, r_max: float) -> Beams:
    """The :class:`Beams` of a scan (NumPy or JAX, any leading shape).

    Args:
        ranges: ``(..., M)`` the readings (m).
        returned: ``(..., M)`` bool, the readings that are returns (not no-returns).
        r_max: the filter's range.
    """
    ranges = jnp.asarray(ranges, jnp.float32)
    returned = jnp.asarray(returned, bool)
    reach = jnp.where(returned & (ranges < r_max), ranges, jnp.float32(r_max))
    return Beams(reach=reach, blockable=~returned)


def fov_mask(poses, grid: GridSpec, fov):
    """Cells inside each pose's field of view, ``(S, H, W)`` bool.

    A cell is inside when its centre's bearing from the pose (relative to the heading) lies
    in ``[lo, hi]``, tested by two half-planes (one or two cross products per cell; a field of
    view wider than pi is the complement of the wedge behind). The cell holding the pose is
    inside.

    Args:
        poses: ``(S, 3)`` sensor poses in the grid's frame.
        grid: the grid.
        fov: ``(lo, hi)`` with ``lo < hi``, ``hi - lo < 2 pi``.
    """
    lo, hi = float(fov[0]), float(fov[1])
    xs, ys = grid.cell_centres()
    dx = jnp.asarray(xs, jnp.float32)[None, None, :] - poses[:, 0, None, None]
    dy = jnp.asarray(ys, jnp.float32)[None, :, None] - poses[:, 1, None, None]
    a_lo = poses[:, 2, None, None] + lo
    a_hi = poses[:, 2, None, None] + hi

    def left_of(a):  # the cell is counter-clockwise of the ray at angle a
        return jnp.cos(a) * dy - jnp.sin(a) * dx >= 0

    def right_of(a):
        return jnp.cos(a) * dy - jnp.sin(a) * dx <= 0

    if hi - lo <= math.pi:
        inside = left_of(a_lo) & right_of(a_hi)
    else:  # the complement of the wedge behind, from hi to lo + 2 pi (narrower than pi)
        inside = ~(left_of(a_hi) & right_of(a_lo + 2.0 * math.pi))
    half = 0.5 * grid.resolution
    here = (jnp.abs(dx) <= half) & (jnp.abs(dy) <= half)
    return inside | here


def seen_cells(pose, logodds, scan: Scan, beams: Beams, params: Params, spec: FilterSpec):
    """The flat indices of the cells one scan's beams see, for one particle.

    Each beam is sampled every ``sensor.ray_step`` cells from the pose (the first sample half
    a step out): a sample is seen when it lies before ``reach`` (``reach - res / 2`` for a
    return within ``R_max``, so that a wall met at a grazing angle is not cleared in front of
    its own return), and for a ``blockable`` beam when no earlier sample met an occupied prior
    cell (the first one is seen: its missed detection). The cell of each return
    (``scan.mask``) is seen.

    Args:
        pose: ``(3,)`` the laser pose.
        logodds: ``(H, W)`` the prior map.
        scan: the padded scan ``(M,)``.
        beams: per-beam reach and blockability.
        params: provides ``opaque_logodds``.
        spec: grid and sensor.

    Returns:
        ``(M K + M,)`` int32 flat cell indices (``K`` samples per beam), ``H * W`` where a
        sample is not seen; a cell may appear more than once.
    """
    return seen_cells_and_prior(pose, logodds, scan, beams, params, spec)[0]


def seen_cells_and_prior(pose, logodds, scan: Scan, beams: Beams, params: Params,
                         spec: FilterSpec):
    """:func:`seen_cells` and the prior log-odds at them, ``((M K + M,), (M K + M,))``.

    The visibility test reads every sample's cell already; the map update needs the same
    values (:func:`seen_values`), so they are returned rather than read twice. Where a sample
    is not seen the value is that of some other cell.
    """
    grid = spec.grid
    res = grid.resolution
    step = spec.sensor.ray_step * res
    k = math.ceil(spec.sensor.r_max / step)
    dist = (jnp.arange(k, dtype=jnp.float32) + 0.5) * step  # (K,)
    a = pose[2] + scan.bearings
    px = pose[0] + jnp.cos(a)[:, None] * dist[None, :]
    py = pose[1] + jnp.sin(a)[:, None] * dist[None, :]
    row, col = grid.cell_of(px, py)
    inside = grid.contains(row, col)
    flat = jnp.where(inside, grid.flat_index(row, col), 0)
    prior = logodds.reshape(-1)[flat]
    opaque = inside & (prior > params.opaque_logodds)
    # An earlier sample of the beam was opaque: the beam's first opaque sample (K if none)
    # lies before. (A minimum along the beam; a cumulative sum is a K-wide reduce-window.)
    samples = jnp.arange(k, dtype=jnp.int32)
    first = jnp.min(jnp.where(opaque, samples[None, :], k), axis=1)
    blocked = samples[None, :] > first[:, None]
    free_end = jnp.where(scan.mask, beams.reach - 0.5 * res, beams.reach)
    seen = inside & (dist[None, :] < free_end[:, None]) & ~(beams.blockable[:, None] & blocked)
    n = grid.n_cells
    idx = jnp.where(seen, flat, n).reshape(-1)
    end = measurement.endpoints(pose, scan)
    row0, col0 = grid.cell_of(end[:, 0], end[:, 1])
    in0 = grid.contains(row0, col0)
    idx0 = jnp.where(scan.mask & in0, grid.flat_index(row0, col0), n)
    prior0 = logodds.reshape(-1)[jnp.minimum(idx0, n - 1)]
    return (jnp.concatenate([idx, idx0]).astype(jnp.int32),
            jnp.concatenate([prior.reshape(-1), prior0]))


def beam_visibility(pose, logodds, scan: Scan, beams: Beams, params: Params,
                    spec: FilterSpec):
    """The cells one scan's beams see (:func:`seen_cells`) as a mask, ``(H*W,)`` bool."""
    n = spec.grid.n_cells
    idx = seen_cells(pose, logodds, scan, beams, params, spec)
    return jnp.zeros((n + 1,), bool).at[idx].set(True)[:n]


def seen_values(logodds, seen, poses, scan: Scan, params: Params, spec: FilterSpec,
                prior=None):
    """Eq. 2 (:func:`jaxslam.grid.update_logodds`) at the seen cells of every particle, ``(S, N)``.

    Writing them at ``seen`` (:func:`apply_update`) gives the same maps as
    ``update_logodds(logodds, visible, ratio, params)`` with ``visible`` the mask of ``seen``
    and ``ratio`` eq. 3's sums (:func:`jaxslam.measurement.ratio_sums`; every other cell keeps
    its log-odds, which lie within the clamp), for the cost of the seen cells rather than of
    the ``(S, H, W)`` grids; a repeated cell gets the same value each time.

    Eq. 3's sums are non-zero only at the cells of the returns' stencils
    (:func:`jaxslam.measurement.ratio_stencil`, ``M G^2`` a particle), so eq. 2's increment
    (:func:`jaxslam.grid.logodds_increment`) is the same at every other seen cell. Each
    particle's sums are scattered (:func:`jaxslam.measurement.scatter_ratio`) into one
    grid-sized buffer carried through a loop over the particles, their increments written into
    a second buffer that holds the ``S_n = 0`` increment elsewhere, and that one is read at the
    particle's seen cells; the stencil cells of both are reset before the next particle's. No
    ``(S, H, W)`` array is made (zeroing one for all particles, 20 MB at Intel's window, was
    the step's largest single operation), and the logarithm is taken at the stencil cells
    only (:func:`jaxslam.grid.add_increment` adds them, as ``update_logodds`` does).

    Args:
        logodds: ``(S, H*W)`` prior log-odds.
        seen: ``(S, N)`` flat indices (``H * W``: none), repeats allowed.
        poses: ``(S, 3)`` the poses the scan is mapped from.
        scan: the padded scan ``(M,)``.
        params: model parameters.
        spec: grid, sensor and ``gate_cells``.
        prior: ``(S, N)`` the log-odds at ``seen`` where seen (:func:`seen_cells_and_prior`),
            or ``None`` to read them from ``logodds``.
    """
    hw = spec.grid.n_cells
    flat, value, _ = jax.vmap(measurement.ratio_stencil, in_axes=(0, None, None, None))(
        poses, scan, params, spec)
    s = flat.shape[0]
    flat = flat.reshape(s, -1)
    safe = jnp.minimum(seen, hw - 1)
    no_return = grid_ops.logodds_increment(jnp.zeros((), jnp.float32), params)

    def one(carry, xs):
        sums, increments, previous = carry
        f, v, cells = xs
        # The previous particle's cells are reset first: a buffer read after its last write
        # in the loop body is copied every iteration.
        sums = sums.at[previous].set(0.0, mode="promise_in_bounds")
        increments = increments.at[previous].set(no_return, mode="promise_in_bounds")
        sums = measurement.scatter_ratio(f, v, hw, buffer=sums)
        increments = increments.at[f].set(grid_ops.logodds_increment(sums[f], params),
                                          mode="promise_in_bounds")
        return (sums, increments, f), increments[cells]

    init = (jnp.zeros((hw,), jnp.float32), jnp.full((hw,), no_return), flat[0])
    _, increment = jax.lax.scan(one, init, (flat, value.reshape(s, -1), safe))
    if prior is None:
        prior = jnp.take_along_axis(logodds, safe, axis=1)
    return grid_ops.add_increment(prior, jnp.ones(seen.shape, bool), increment, params)


def apply_update(logodds, update):
    """Maps ``(S, H, W)`` after an update: dense maps as they are, a :class:`MapUpdate` written
    into ``logodds``."""
    if not isinstance(update, MapUpdate):
        return update
    s = logodds.shape[0]
    flat = jax.vmap(lambda m, i, v: m.at[i].set(v, mode="drop"))(
        logodds.reshape(s, -1), update.seen, update.values)
    return flat.reshape(logodds.shape)
