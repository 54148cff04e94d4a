"""The filter's step on a window around the robot, for maps the size of a building.

A building at 0.05 m cells has about half a million cells per particle; the filter's step
(:func:`jaxslam.filter.step`) casts rays, tests visibility and updates every cell of the grid
it is given, so its cost grows with the map's area. A scan only reaches ``R_max``: this module
runs the same step on a window around the robot, common to all particles (one plain slice),
and writes the window back.

**Tiled maps.** Each particle's map is a table of tiles (``T x T`` cells) into one shared pool
(:class:`TiledState`), the way GMapping shares map patches between particles: resampling copies
the ``(S, R, C)`` table of tile indices, not ``S`` whole grids; a step gathers the window's
tiles of every particle, runs the filter on them and writes them into fresh pool slots
(copy-on-write: a tile shared by several particles is never written in place). Pool slot 0 is
the unknown tile (the prior log-odds, 0 by default) that every unvisited tile points to; free slots are those no
table entry references. The step's cost is the window's, plus an ``O(S R C)`` integer count of
the references (a few hundred thousand integers for a building), not the map's cells.

**Window.** The window is ``kh x kw`` tiles, cell-aligned (on tile boundaries), placed around
the particles' mean position inside the step (traced tile offsets: moving it never
recompiles); the particles' poses are shifted into the window's frame by the window's traced
origin, the filter steps on a :class:`~jaxslam.spec.GridSpec` with origin 0, and the poses are
shifted back. :func:`window_tiles` sizes it so that every cell within ``R_max`` plus a margin
of the window's centre is inside.

**The step** (:func:`core_step`, the same on the window and on a whole grid):

1. motion: the odometry model (:mod:`jaxslam.odometry`) moves every particle's *robot* pose by
   the odometry increment; the particles carry the *laser* pose (the filter's ray origin), so
   ``laser = robot (+) mount`` before and after (the mount moves the beam origin, not the
   robot);
2. the filter's refined proposal (:func:`jaxslam.filter.refine_pose`, after an optional
   coarse scan-matching search, :func:`search_pose`) and eq. 4's weights
   (:func:`jaxslam.measurement.log_likelihood`): what :func:`jaxslam.filter.step` does with a
   zero control and no map update (with ``visibility="filter"`` the filter's step itself runs,
   with no resampling);
3. the map update, eq. 2 with eq. 3's sums (:func:`jaxslam.measurement.ratio_stencil`,
   :func:`jaxslam.grid.update_logodds`), on the cells a real laser sees
   (``visibility="beams"``, the default, :func:`beam_visibility`): the cells each beam crosses
   up to its return, the return's own cell, and for a beam without a return the cells up to
   ``R_max`` or the first occupied cell of the prior map. ``visibility="filter"`` keeps the
   filter's own update (its polar depth buffer over a full circle, the simulated sensor's),
   with the cells outside the field of view given their prior log-odds back. The depth buffer
   hides the far cells of a wall seen at a grazing angle (the bin's ray meets the wall before
   the cell), so on a real log down a corridor the walls are never mapped (docs/decisions.md);
4. new weights ``w * f(Z | r, theta)^(1 / temperature)`` (``temperature`` 1: eq. 4 itself) and
   systematic resampling when the ESS falls below ``resample_threshold * S``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import filter as F
from jaxslam import grid as grid_ops
from jaxslam import measurement, odometry, resampling, se2
from jaxslam.spec import FilterSpec, GridSpec, Params, Scan

__all__ = [
    "VISIBILITIES",
    "Beams",
    "MapUpdate",
    "StepDiagnostics",
    "StepSpec",
    "TiledSpec",
    "TiledState",
    "WindowInfo",
    "apply_update",
    "assemble",
    "beam_visibility",
    "beams_of",
    "core_step",
    "field_score",
    "fov_mask",
    "full_step",
    "grow",
    "init_tiled",
    "make_windowed_step",
    "search_pose",
    "seen_cells",
    "seen_values",
    "tiles_needed",
    "window_tiles",
    "windowed_step",
]


def _static_pytree(cls):
    jax.tree_util.register_pytree_node(cls, lambda obj: ((), obj), lambda aux, _: aux)
    return cls


VISIBILITIES = ("beams", "filter")
"""Which cells a scan updates (:class:`StepSpec` ``visibility``), default first."""


@_static_pytree
@dataclasses.dataclass(frozen=True)
class StepSpec:
    """Static model of one step (:func:`core_step`) on any grid.

    Attributes:
        filter: the filter spec (grid, sensor, particles, proposal).
        mount: ``(x, y, theta)`` of the laser on the robot.
        fov: ``(lo, hi)`` bearings (rad, laser frame) bounding the cells a scan updates with
            ``visibility="filter"``, or ``None`` for the full circle.
        temperature: the weights use ``loglik / temperature`` (1: eq. 4 as it is).
        visibility: ``"beams"`` or ``"filter"`` (module docstring).
        search: ``(heading_half, heading_step, xy_half, xy_step)`` (rad, rad, m, m) of the
            scan-matching search before the filter's refinement (:func:`search_pose`), or
            ``None`` for none.
        search_sigma: the search score's kernel width (m).
    """

    filter: FilterSpec
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fov: tuple[float, float] | None = None
    temperature: float = 1.0
    visibility: str = "beams"
    search: tuple[float, float, float, float] | None = None
    search_sigma: float = 0.05

    def __post_init__(self):
        if self.search is not None and (len(self.search) != 4 or not all(
                v > 0 and math.isfinite(v) for v in self.search)):
            raise ValueError(f"search must be four positive numbers, got {self.search}")
        if self.visibility not in VISIBILITIES:
            raise ValueError(f"visibility must be one of {', '.join(VISIBILITIES)}, got "
                             f"{self.visibility!r}")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        if self.fov is not None and not (self.fov[0] < self.fov[1] < self.fov[0] + 2 * math.pi):
            raise ValueError(f"fov must be (lo, hi) with lo < hi < lo + 2 pi, got {self.fov}")


@_static_pytree
@dataclasses.dataclass(frozen=True)
class TiledSpec:
    """Static geometry of a windowed filter.

    Attributes:
        filter: the filter spec of the *window* (its grid: ``kh T x kw T`` cells, origin 0).
        tile: T, cells per tile side.
        rows: R, tile rows of the whole map (along +y).
        cols: C, tile columns (along +x).
        origin_x: x of the whole map's lower-left corner (m).
        origin_y: y of it.
        mount: ``(x, y, theta)`` of the laser on the robot.
        fov, temperature, visibility, search, search_sigma: as :class:`StepSpec`.
        max_touched: tiles one particle's scan may write (:attr:`touched_tiles`).
    """

    filter: FilterSpec
    tile: int
    rows: int
    cols: int
    origin_x: float = 0.0
    origin_y: float = 0.0
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fov: tuple[float, float] | None = None
    temperature: float = 1.0
    visibility: str = "beams"
    search: tuple[float, float, float, float] | None = None
    search_sigma: float = 0.05
    max_touched: int | None = None

    def __post_init__(self):
        g = self.filter.grid
        if self.tile <= 0 or g.height % self.tile or g.width % self.tile:
            raise ValueError(f"the window ({g.height} x {g.width} cells) must be whole tiles "
                             f"of {self.tile}")
        if g.origin_x != 0.0 or g.origin_y != 0.0:
            raise ValueError("the window's grid must have origin 0 (poses are shifted into it)")
        if self.rows < self.win_rows or self.cols < self.win_cols:
            raise ValueError(f"the map ({self.rows} x {self.cols} tiles) is smaller than the "
                             f"window ({self.win_rows} x {self.win_cols})")
        _ = self.step  # checks the step's fields

    @property
    def step(self) -> StepSpec:
        """The step's model (:func:`core_step`) on the window."""
        return StepSpec(self.filter, self.mount, self.fov, self.temperature, self.visibility,
                        self.search, self.search_sigma)

    @property
    def resolution(self) -> float:
        return self.filter.grid.resolution

    @property
    def win_rows(self) -> int:
        """kh, tile rows of the window."""
        return self.filter.grid.height // self.tile

    @property
    def win_cols(self) -> int:
        """kw, tile columns of the window."""
        return self.filter.grid.width // self.tile

    @property
    def tile_size(self) -> float:
        """Side of a tile (m)."""
        return self.tile * self.resolution

    @property
    def map_grid(self) -> GridSpec:
        """The whole map as one grid (``R T x C T`` cells)."""
        return GridSpec(self.rows * self.tile, self.cols * self.tile, self.resolution,
                        self.origin_x, self.origin_y)

    @property
    def touched_tiles(self) -> int:
        """Tiles one particle's scan may write: the window's with ``visibility="filter"``;
        with ``"beams"`` ``max_touched`` or a bound on the tiles a sector of the field of view
        and ``R_max`` meets (``fov/2 (R/t + 1.5)^2 + 2 R/t + 4`` for tiles of side ``t``)."""
        k = self.win_rows * self.win_cols
        if self.visibility != "beams":
            return k
        if self.max_touched is not None:
            return min(k, int(self.max_touched))
        q = self.filter.sensor.r_max / self.tile_size
        fov = self.filter.sensor.fov
        return min(k, math.ceil(0.5 * fov * (q + 1.5) ** 2 + 2 * q + 4))

    def slots_per_step(self) -> int:
        """Fresh pool slots one step writes: ``S`` times :attr:`touched_tiles`."""
        return self.filter.n_particles * self.touched_tiles


class TiledState(NamedTuple):
    """Particles with tiled maps.

    Attributes:
        log_weights: normalised log weights.                      shape=(S,), float32
        poses: the particles' *laser* poses, map frame.           shape=(S, 3), float32
        pool: tile store; slot 0 is all zeros (unknown).          shape=(P, T, T), float32
        table: each particle's tile indices into the pool.        shape=(S, R, C), int32
    """

    log_weights: jax.Array
    poses: jax.Array
    pool: jax.Array
    table: jax.Array


class WindowInfo(NamedTuple):
    """Diagnostics of a windowed step.

    Attributes:
        ess: effective sample size before resampling.              shape=(), float32
        resampled: whether the particles were resampled.           shape=(), bool
        log_marginal: log marginal likelihood increment (tempered). shape=(), float32
        log_likelihoods: eq. 4 per particle (untempered).           shape=(S,), float32
        poses: laser poses after the update, before resampling.    shape=(S, 3), float32
        ancestors: the resampled particle ``i`` is ``ancestors[i]``
            of ``poses`` (the identity when not resampled).        shape=(S,), int32
        window: ``(tile_row, tile_col)`` of the window's corner.    shape=(2,), int32
        clamped: the window was pushed inward by the map's edge.   shape=(), bool
        free_slots: free pool slots after the step (a lower bound). shape=(), int32
        overflow: the step touched more tiles than it could copy
            (:attr:`TiledSpec.touched_tiles`; some cells were not
            written: enlarge it).                                  shape=(), bool
    """

    ess: jax.Array
    resampled: jax.Array
    log_marginal: jax.Array
    log_likelihoods: jax.Array
    poses: jax.Array
    ancestors: jax.Array
    window: jax.Array
    clamped: jax.Array
    free_slots: jax.Array
    overflow: jax.Array


class StepDiagnostics(NamedTuple):
    """What :func:`core_step` reports.

    Attributes:
        ess: effective sample size of the tempered weights, before resampling.  shape=()
        resampled: whether the particles were resampled.                        shape=()
        log_marginal: log of the tempered marginal likelihood increment.         shape=()
        log_likelihoods: eq. 4 per particle (untempered).                        shape=(S,)
    """

    ess: jax.Array
    resampled: jax.Array
    log_marginal: jax.Array
    log_likelihoods: jax.Array


class MapUpdate(NamedTuple):
    """A sparse map update: new log-odds at some cells of each particle's grid.

    Attributes:
        seen: flat cell indices (``H * W``: none; repeats carry equal values). shape=(S, N)
        values: the cells' new log-odds.                                     shape=(S, N)
    """

    seen: jax.Array
    values: jax.Array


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


def window_tiles(r_max: float, margin: float, tile_size: float) -> int:
    """Tiles per window side so that a disc of ``r_max + margin`` round any point of the
    centre tile lies inside: ``2 ceil((r_max + margin) / tile_size) + 1``."""
    return 2 * math.ceil((r_max + margin) / tile_size - 1e-9) + 1


def tiles_needed(n_particles: int, rows: int, cols: int, per_step: int) -> int:
    """A pool size that can never run out: every table entry distinct plus one step's slots
    (``per_step`` per particle)."""
    return 1 + n_particles * (rows * cols + per_step)


def init_tiled(spec: TiledSpec, robot_pose=(0.0, 0.0, 0.0), pool_size: int | None = None,
               prior_logodds: float = 0.0):
    """Equal weights, every particle's laser at ``robot_pose (+) mount``, every tile unknown.

    Args:
        spec: the tiled spec.
        robot_pose: ``(3,)`` the robot's start pose in the map frame.
        pool_size: P (default :func:`tiles_needed`: it can never run out).
        prior_logodds: the log-odds of a cell never seen (slot 0's value): 0 is the note's
            occupancy 0.5; below 0 says that most of a building is free space, so that a
            return landing in unexplored space scores less than one on a mapped wall in eq. 4.
    """
    s = spec.filter.n_particles
    p = tiles_needed(s, spec.rows, spec.cols, spec.touched_tiles) \
        if pool_size is None else int(pool_size)
    if p < 1 + spec.slots_per_step():
        raise ValueError(f"pool of {p} tiles is below one step's {1 + spec.slots_per_step()}")
    laser = np.asarray(se2.compose(jnp.asarray(robot_pose, jnp.float32),
                                   jnp.asarray(spec.mount, jnp.float32)))
    return TiledState(
        log_weights=jnp.full((s,), -math.log(s), jnp.float32),
        poses=jnp.broadcast_to(jnp.asarray(laser, jnp.float32), (s, 3)),
        pool=jnp.full((p, spec.tile, spec.tile), prior_logodds, jnp.float32),
        table=jnp.zeros((s, spec.rows, spec.cols), jnp.int32))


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
    grid = spec.grid
    res = grid.resolution
    step = spec.sensor.ray_step * res
    k = math.ceil(spec.sensor.r_max / step)
    dist = (jnp.arange(k, dtype=jnp.float32) + 0.5) * step  # (K,)
    a = pose[2] + scan.bearings
    px = pose[0] + jnp.cos(a)[:, None] * dist[None, :]
    py = pose[1] + jnp.sin(a)[:, None] * dist[None, :]
    row, col, inside = _cell(px, py, grid)
    flat = jnp.where(inside, row * grid.width + col, 0)
    opaque = inside & (logodds.reshape(-1)[flat] > params.opaque_logodds)
    blocked = (jnp.cumsum(opaque.astype(jnp.int32), axis=1) - opaque.astype(jnp.int32)) > 0
    free_end = jnp.where(scan.mask, beams.reach - 0.5 * res, beams.reach)
    seen = inside & (dist[None, :] < free_end[:, None]) & ~(beams.blockable[:, None] & blocked)
    n = grid.n_cells
    idx = jnp.where(seen, flat, n).reshape(-1)
    row0, col0, in0 = _cell(*_endpoint_xy(pose, scan), grid)
    idx0 = jnp.where(scan.mask & in0, row0 * grid.width + col0, n)
    return jnp.concatenate([idx, idx0]).astype(jnp.int32)


def beam_visibility(pose, logodds, scan: Scan, beams: Beams, params: Params,
                    spec: FilterSpec):
    """The cells one scan's beams see (:func:`seen_cells`) as a mask, ``(H*W,)`` bool."""
    n = spec.grid.n_cells
    idx = seen_cells(pose, logodds, scan, beams, params, spec)
    return jnp.zeros((n + 1,), bool).at[idx].set(True)[:n]


def seen_values(logodds, seen, ratio, params: Params):
    """Eq. 2 (:func:`jaxslam.grid.update_logodds`) at the seen cells, one particle, ``(N,)``.

    Writing them at ``seen`` (:func:`apply_update`) gives the same map as
    ``update_logodds(logodds, visible, ratio, params)`` with ``visible`` the mask of ``seen``
    (every other cell keeps its log-odds, which lie within the clamp), for the cost of the
    seen cells rather than of the grid; a repeated cell gets the same value each time.

    Args:
        logodds: ``(H*W,)`` prior log-odds.
        seen: ``(N,)`` flat indices (``H * W``: none), repeats allowed.
        ratio: ``(H*W,)`` eq. 3's sums.
        params: model parameters.
    """
    safe = jnp.minimum(seen, logodds.shape[0] - 1)
    return grid_ops.update_logodds(logodds[safe], jnp.ones(seen.shape, bool), ratio[safe],
                                   params)


def apply_update(logodds, update):
    """Maps ``(S, H, W)`` after an update: dense maps as they are, a :class:`MapUpdate` written
    into ``logodds``."""
    if not isinstance(update, MapUpdate):
        return update
    s = logodds.shape[0]
    flat = jax.vmap(lambda m, i, v: m.at[i].set(v, mode="drop"))(
        logodds.reshape(s, -1), update.seen, update.values)
    return flat.reshape(logodds.shape)


def _cell(x, y, grid: GridSpec):
    """``(row, col, inside)`` of the cells holding points ``(x, y)`` (int32, int32, bool)."""
    col = jnp.floor((x - grid.origin_x) / grid.resolution).astype(jnp.int32)
    row = jnp.floor((y - grid.origin_y) / grid.resolution).astype(jnp.int32)
    inside = (row >= 0) & (row < grid.height) & (col >= 0) & (col < grid.width)
    return row, col, inside


def _endpoint_xy(pose, scan: Scan):
    a = pose[2] + scan.bearings
    return pose[0] + scan.ranges * jnp.cos(a), pose[1] + scan.ranges * jnp.sin(a)


def _ratio(poses, scan: Scan, params: Params, spec: FilterSpec):
    """Eq. 3's ``S_n`` for every particle, ``(S, H*W)``: one flat scatter over the stack."""
    s = poses.shape[0]
    hw = spec.grid.n_cells
    flat, value, _ = jax.vmap(measurement.ratio_stencil, in_axes=(0, None, None, None))(
        poses, scan, params, spec)
    offset = (jnp.arange(s, dtype=jnp.int32) * hw)[:, None, None]
    # As the filter does: the barrier keeps the stencil's arithmetic out of the serial
    # scatter loop (about 5x faster on the CPU).
    index, value = jax.lax.optimization_barrier(((flat + offset).reshape(-1), value.reshape(-1)))
    out = jnp.zeros((s * hw,), value.dtype).at[index].add(value, mode="promise_in_bounds")
    return out.reshape(s, hw)


def field_score(pose, logodds, scan: Scan, grid: GridSpec, sigma: float):
    """A likelihood-field match score of a scan against one map (the search's objective).

    Each return scores ``exp(-d^2 / (2 sigma^2))``, ``d`` the distance from its end point to
    the nearest centre of an occupied cell (log-odds > 0) among the 3 x 3 cells round it (0
    when none is occupied); the score is their sum (GMapping's matcher scores the same way, a
    sum rather than a product, so that a few unexplained returns do not dominate).

    Args:
        pose: ``(3,)`` the laser pose.
        logodds: ``(H, W)`` the map.
        scan: the padded scan ``(M,)``.
        grid: the map's grid.
        sigma: the kernel width (m).

    Returns:
        The score, a scalar.
    """
    x, y = _endpoint_xy(pose, scan)
    res = grid.resolution
    fc = (x - grid.origin_x) / res
    fr = (y - grid.origin_y) / res
    col0 = jnp.floor(fc).astype(jnp.int32)
    row0 = jnp.floor(fr).astype(jnp.int32)
    flat_map = logodds.reshape(-1)
    best = jnp.zeros(x.shape, jnp.float32)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r, c = row0 + dr, col0 + dc
            inside = (r >= 0) & (r < grid.height) & (c >= 0) & (c < grid.width)
            occ = inside & (flat_map[jnp.where(inside, r * grid.width + c, 0)] > 0.0)
            d2 = ((c.astype(jnp.float32) + 0.5 - fc) ** 2
                  + (r.astype(jnp.float32) + 0.5 - fr) ** 2) * (res * res)
            best = jnp.maximum(best, jnp.where(occ, jnp.exp(-0.5 * d2 / (sigma * sigma)), 0.0))
    return jnp.sum(jnp.where(scan.mask, best, 0.0))


def _offsets(half: float, step: float) -> np.ndarray:
    """``0, -step, step, -2 step, ...`` up to ``half``: zero first, so a tie keeps the pose."""
    n = round(half / step)
    k = np.arange(1, n + 1, dtype=np.float64)
    return step * np.concatenate([[0.0], np.stack([-k, k], axis=1).reshape(-1)])


def search_pose(pose, logodds, scan: Scan, spec: StepSpec):
    """Scan matching by a coarse search, for one particle (before the filter's refinement).

    The filter's refined proposal climbs eq. 4 within about a cell of the sampled pose; a real
    robot's odometry between two integrated scans is off by more (Intel: a median of 2.4 deg
    and 6 cm). Three stages, each keeping the best of a fixed set of candidates by
    :func:`field_score` (the pose itself first among them, so the score never falls and a
    tie, as on a map with nothing occupied yet, keeps the pose): the heading in
    ``+-heading_half`` by ``heading_step``; the position on a square grid ``+-xy_half`` by
    ``xy_step`` (in the map frame); the heading again in ``+-heading_step`` by half of it.

    Args:
        pose: ``(3,)`` the sampled laser pose.
        logodds: ``(H, W)`` the particle's prior map.
        scan: the padded scan.
        spec: provides ``search`` and ``search_sigma`` and the grid.

    Returns:
        ``(3,)`` the best pose found.
    """
    h_half, h_step, xy_half, xy_step = spec.search
    grid = spec.filter.grid

    def best_of(p, deltas):
        cand = p[None, :] + jnp.asarray(deltas, jnp.float32)
        scores = jax.vmap(lambda q: field_score(q, logodds, scan, grid, spec.search_sigma))(cand)
        return cand[jnp.argmax(scores)]

    dh = _offsets(h_half, h_step)
    p = best_of(pose, np.stack([0 * dh, 0 * dh, dh], axis=1))
    dx = _offsets(xy_half, xy_step)
    gx, gy = np.meshgrid(dx, dx, indexing="ij")  # (0, 0) first
    p = best_of(p, np.stack([gx.ravel(), gy.ravel(), 0 * gx.ravel()], axis=1))
    dh2 = _offsets(h_step, 0.5 * h_step)
    p = best_of(p, np.stack([0 * dh2, 0 * dh2, dh2], axis=1))
    return p.at[2].set(se2.wrap_angle(p[2]))


def _refine_and_weigh(key, state: F.FilterState, control, scan: Scan, params: Params,
                      fspec: FilterSpec):
    """The filter's step without its map update: refined proposal and eq. 4, ``(poses, loglik)``.

    :func:`jaxslam.filter.step` with ``update_map=False`` computes the same, but passes the
    ``(S, H, W)`` maps through its resampling ``cond``, a copy of every map per step (a third
    of the step at Intel's window); eq. 4 without the occlusion test needs no depth buffer, so
    its pieces are called directly. With the occlusion test (``likelihood_vis_sigmas``) or
    the ``"rfs"`` likelihood the filter's own step is used.
    """
    if fspec.likelihood == "rfs" or fspec.likelihood_vis_sigmas is not None:
        stepped, info = F.step(key, state, control, scan, params,
                               dataclasses.replace(fspec, update_map=False))
        return stepped.poses, info.log_likelihoods
    poses = state.poses
    if fspec.refine_steps > 0:
        refine = F.refine_pose_bhhh if fspec.refine_method == "bhhh" else F.refine_pose
        refined = jax.vmap(refine, in_axes=(0, 0, None, None, None))(
            poses, state.logodds, scan, params, fspec)
        poses = jax.lax.stop_gradient(refined) + (poses - jax.lax.stop_gradient(poses))
    depth = jnp.zeros((fspec.sensor.n_vis_bins,), jnp.float32)
    loglik = jax.vmap(measurement.log_likelihood, in_axes=(0, 0, None, None, None, None))(
        poses, state.logodds, depth, scan, params, fspec)
    return poses, loglik


def core_step(key, state: F.FilterState, inc, scan: Scan, beams: Beams, params: Params,
              spec: StepSpec):
    """One step on a grid (the window, or a whole grid): motion, filter, map update, weights.

    Args:
        key: PRNG key (split into motion, filter and resampling keys).
        state: particles (laser poses) with maps on ``spec.filter.grid``.
        inc: ``(3,)`` the robot's odometry increment since the last step.
        scan: the padded scan (bearings in the laser frame).
        beams: the beams' reach (used with ``visibility="beams"``).
        params: model parameters; ``motion_noise`` holds the odometry model's four alphas.
        spec: the step's model.

    Returns:
        ``(log_weights, poses, update, info, ancestors, poses_before)``: the new log weights
        ``(S,)`` and laser poses ``(S, 3)`` (resampled), the map update *not* resampled
        (particle ``i``'s map is that of ``ancestors[i]``): the ``(S, H, W)`` maps with
        ``visibility="filter"``, a :class:`MapUpdate` with ``"beams"`` (:func:`apply_update`), a
        :class:`StepDiagnostics`, the ``(S,)`` ancestors and the ``(S, 3)`` poses after the
        update and before resampling.
    """
    k_motion, k_filter, k_resample = jax.random.split(key, 3)
    fspec = spec.filter
    s = fspec.n_particles
    mount = jnp.asarray(spec.mount, jnp.float32)
    robot = se2.compose(state.poses, se2.inverse(mount))
    robot = odometry.sample(k_motion, robot, jnp.asarray(inc, jnp.float32), params.motion_noise)
    moved = state._replace(poses=se2.compose(robot, mount))
    if spec.search is not None:
        searched = jax.vmap(search_pose, in_axes=(0, 0, None, None))(
            moved.poses, state.logodds, scan, spec)
        moved = moved._replace(poses=searched)
    no_resampling = params._replace(resample_threshold=jnp.zeros((), jnp.float32))
    zero = jnp.zeros((2,), jnp.float32)
    if spec.visibility == "filter":
        stepped, finfo = F.step(k_filter, moved, zero, scan, no_resampling, fspec)
        loglik = finfo.log_likelihoods
        logodds = stepped.logodds
        if spec.fov is not None:
            logodds = jnp.where(fov_mask(stepped.poses, fspec.grid, spec.fov), logodds,
                                state.logodds)
    else:
        poses, loglik = _refine_and_weigh(k_filter, moved, zero, scan, no_resampling, fspec)
        stepped = moved._replace(poses=poses)
        ratio = _ratio(poses, scan, params, fspec)
        seen = jax.vmap(seen_cells, in_axes=(0, 0, None, None, None, None))(
            poses, state.logodds, scan, beams, params, fspec)
        logodds = MapUpdate(seen, jax.vmap(seen_values, in_axes=(0, 0, 0, None))(
            state.logodds.reshape(s, -1), seen, ratio, params))
    lw, log_marginal = resampling.normalise(state.log_weights + loglik / spec.temperature)
    ess = resampling.effective_sample_size(lw)
    threshold = params.resample_threshold
    do = (ess < threshold * s) | (threshold >= 1.0)
    idx = jnp.where(do, resampling.systematic(k_resample, jnp.exp(lw), s),
                    jnp.arange(s, dtype=jnp.int32))
    a = lw[idx]
    new_lw = jnp.where(do, a - jax.lax.stop_gradient(a) - math.log(s), lw)
    info = StepDiagnostics(ess=ess, resampled=do, log_marginal=log_marginal,
                           log_likelihoods=loglik)
    return new_lw, stepped.poses[idx], logodds, info, idx, stepped.poses


def full_step(key, state: F.FilterState, inc, scan: Scan, beams: Beams, params: Params,
              spec: StepSpec):
    """:func:`core_step` on one whole grid per particle (no window, no tiles).

    The reference the windowed step is tested against, and a plain step for small maps.

    Returns:
        ``(state, info, ancestors, poses_before)`` with the maps resampled.
    """
    lw, poses, update, info, idx, before = core_step(key, state, inc, scan, beams, params, spec)
    return F.FilterState(lw, poses, apply_update(state.logodds, update)[idx]), info, idx, before


def _window_corner(poses, spec: TiledSpec):
    """Tile ``(row, col)`` of the window's lower-left tile round the mean position, clamped."""
    ts = spec.tile_size
    cx = jnp.mean(poses[:, 0])
    cy = jnp.mean(poses[:, 1])
    c = jnp.floor((cx - spec.origin_x) / ts).astype(jnp.int32) - spec.win_cols // 2
    r = jnp.floor((cy - spec.origin_y) / ts).astype(jnp.int32) - spec.win_rows // 2
    rc = jnp.clip(r, 0, spec.rows - spec.win_rows)
    cc = jnp.clip(c, 0, spec.cols - spec.win_cols)
    return rc, cc, (rc != r) | (cc != c)


def _gather(pool, ids, spec: TiledSpec):
    """``(S, kh, kw)`` tile ids -> ``(S, kh T, kw T)`` window grids."""
    s, kh, kw, t = ids.shape[0], spec.win_rows, spec.win_cols, spec.tile
    tiles = pool[ids]  # (S, kh, kw, T, T)
    return tiles.transpose(0, 1, 3, 2, 4).reshape(s, kh * t, kw * t)


def _split(grids, spec: TiledSpec):
    """``(S, kh T, kw T)`` -> ``(S kh kw, T, T)`` tiles in table order."""
    s, kh, kw, t = grids.shape[0], spec.win_rows, spec.win_cols, spec.tile
    return grids.reshape(s, kh, t, kw, t).transpose(0, 1, 3, 2, 4).reshape(s * kh * kw, t, t)


def _free_slots(pool_size: int, table, n: int):
    """The first ``n`` unreferenced pool slots (slot 0 is never free) and how many are free."""
    count = jnp.zeros((pool_size,), jnp.int32).at[table.reshape(-1)].add(1)
    free = (count == 0).at[0].set(False)
    ids = jnp.nonzero(free, size=n, fill_value=0)[0].astype(jnp.int32)
    return ids, jnp.sum(free.astype(jnp.int32))


def windowed_step(key, state: TiledState, inc, scan: Scan, beams: Beams, params: Params,
                  spec: TiledSpec):
    """One filter step on the window round the particles (module docstring).

    Args:
        key: PRNG key.
        state: the particles and their tiled maps.
        inc: ``(3,)`` the robot's odometry increment since the last step (frame of the earlier
            odometry pose).
        scan: the padded scan (bearings in the laser frame).
        beams: the beams' reach (:class:`Beams`).
        params: model parameters (``motion_noise``: the odometry alphas).
        spec: the tiled spec.

    Returns:
        ``(state, info)`` with a :class:`WindowInfo`.
    """
    s = spec.filter.n_particles
    kh, kw = spec.win_rows, spec.win_cols
    # Place the window round where the particles will be: the mean pose moved by the
    # increment (the motion noise is far below the margin).
    mount = jnp.asarray(spec.mount, jnp.float32)
    ahead = se2.compose(se2.compose(se2.compose(state.poses, se2.inverse(mount)),
                                    jnp.asarray(inc, jnp.float32)), mount)
    r0, c0, clamped = _window_corner(ahead, spec)
    ids = jax.lax.dynamic_slice(state.table, (0, r0, c0), (s, kh, kw))
    grids = _gather(state.pool, ids, spec)
    shift = jnp.stack([spec.origin_x + c0.astype(jnp.float32) * spec.tile_size,
                       spec.origin_y + r0.astype(jnp.float32) * spec.tile_size,
                       jnp.zeros((), jnp.float32)])
    local = F.FilterState(state.log_weights, state.poses - shift, grids)
    lw, poses, update, info, idx, before = core_step(key, local, inc, scan, beams, params,
                                                     spec.step)
    n_new = spec.slots_per_step()
    new_ids, n_free = _free_slots(state.pool.shape[0], state.table, n_new)
    if isinstance(update, MapUpdate):
        pool, win_ids, overflow = _write_sparse(state.pool, ids, new_ids, update, spec)
    else:
        pool = state.pool.at[new_ids].set(_split(update, spec))
        win_ids, overflow = new_ids.reshape(s, kh, kw), jnp.zeros((), bool)
    # The fresh tiles belong to the particles before resampling; resampling permutes the
    # table's rows, never the pool.
    table = jax.lax.dynamic_update_slice(state.table, win_ids, (0, r0, c0))
    table = table[idx]
    out = TiledState(lw, poses + shift, pool, table)
    winfo = WindowInfo(ess=info.ess, resampled=info.resampled, log_marginal=info.log_marginal,
                       log_likelihoods=info.log_likelihoods, poses=before + shift,
                       ancestors=idx, window=jnp.stack([r0, c0]), clamped=clamped,
                       free_slots=n_free - n_new, overflow=overflow)
    return out, winfo


def _write_sparse(pool, ids, new_ids, update: MapUpdate, spec: TiledSpec):
    """Copy-on-write of the tiles a sparse update touches, then the cells' new values.

    Args:
        pool: ``(P, T, T)``.
        ids: ``(S, kh, kw)`` the window's tiles before the step.
        new_ids: ``(U,)`` free slots (``U = spec.slots_per_step()``).
        update: window-flat cell indices and values.
        spec: the tiled spec.

    Returns:
        ``(pool, ids, overflow)``: the window's tiles after the step (fresh slots where
        written) and whether more tiles were touched than ``U`` (then some were not written).
    """
    s, kh, kw, t = ids.shape[0], spec.win_rows, spec.win_cols, spec.tile
    w = kw * t
    n_tiles = s * kh * kw
    seen = update.seen
    valid = seen < kh * t * w
    row, col = seen // w, seen % w
    tile = jnp.where(valid, (row // t) * kw + col // t, kh * kw)  # (S, N) window tile
    global_tile = jnp.where(valid, jnp.arange(s, dtype=jnp.int32)[:, None] * (kh * kw) + tile,
                            n_tiles)
    touched = jnp.zeros((n_tiles + 1,), bool).at[global_tile.reshape(-1)].set(True)[:n_tiles]
    u = new_ids.shape[0]
    which = jnp.nonzero(touched, size=u, fill_value=n_tiles)[0]  # the touched tiles, compacted
    flat_ids = ids.reshape(-1)
    ok = which < n_tiles
    fresh = jnp.where(ok, new_ids, pool.shape[0])
    pool = pool.at[fresh].set(pool[flat_ids[jnp.minimum(which, n_tiles - 1)]], mode="drop")
    flat_ids = flat_ids.at[jnp.where(ok, which, n_tiles)].set(new_ids, mode="drop")
    slot = flat_ids[jnp.minimum(global_tile, n_tiles - 1)]
    slot = jnp.where(valid, slot, pool.shape[0])
    pool = pool.at[slot, row % t, col % t].set(update.values, mode="drop")
    overflow = jnp.sum(touched.astype(jnp.int32)) > u
    return pool, flat_ids.reshape(s, kh, kw), overflow


def make_windowed_step(spec: TiledSpec, donate: bool = True):
    """``step(key, state, inc, scan, beams, params) -> (state, info)``, jitted once per spec.

    Args:
        spec: the tiled spec.
        donate: donate the state's buffers (the pool is updated in place).
    """

    def _step(key, state, inc, scan, beams, params):
        return windowed_step(key, state, inc, scan, beams, params, spec)

    jitted = jax.jit(_step, donate_argnums=(1,) if donate else ())

    def step_fn(key, state, inc, scan, beams, params):
        from jaxslam.runtime import as_raw_key

        return jitted(as_raw_key(key), state, inc, scan, beams, params)

    step_fn.jitted = jitted
    return step_fn


def assemble(state: TiledState, spec: TiledSpec, particle: int | None = None,
             weighted: bool = False) -> np.ndarray:
    """A whole map as one grid, ``(R T, C T)`` float32 NumPy.

    Args:
        state: the tiled state.
        spec: its spec.
        particle: one particle's log-odds (its index), or ``None`` for the particles'
            average occupancy (the note's map estimate).
        weighted: weight the average by the particle weights.
    """
    pool = np.asarray(state.pool)
    table = np.asarray(state.table)
    r, c, t = spec.rows, spec.cols, spec.tile

    def grid_of(ids, values):
        return values[ids].transpose(0, 2, 1, 3).reshape(r * t, c * t)

    if particle is not None:
        return grid_of(table[int(particle)], pool)
    s = table.shape[0]
    if weighted:
        lw = np.asarray(state.log_weights, np.float64)
        w = np.exp(lw - lw.max())
        w /= w.sum()
    else:
        w = np.full((s,), 1.0 / s)
    # Occupancy of the referenced slots only (the pool may be mostly free).
    used, inverse = np.unique(table, return_inverse=True)
    occ = (1.0 / (1.0 + np.exp(-pool[used]))).astype(np.float32)
    inverse = inverse.reshape(table.shape)
    acc = np.zeros((r * t, c * t), np.float64)
    for i in range(s):
        acc += w[i] * grid_of(inverse[i], occ)
    return acc.astype(np.float32)


def grow(state: TiledState, spec: TiledSpec, rows_before: int = 0, rows_after: int = 0,
         cols_before: int = 0, cols_after: int = 0, pool_size: int | None = None):
    """Enlarge the map by whole tiles on any side (the new tiles unknown) and the pool.

    Returns:
        ``(state, spec)``: the same particles on the larger map (a new spec: the step
        recompiles once).
    """
    table = np.asarray(state.table)
    table = np.pad(table, ((0, 0), (rows_before, rows_after), (cols_before, cols_after)))
    new_spec = dataclasses.replace(
        spec, rows=spec.rows + rows_before + rows_after,
        cols=spec.cols + cols_before + cols_after,
        origin_x=spec.origin_x - cols_before * spec.tile_size,
        origin_y=spec.origin_y - rows_before * spec.tile_size)
    p_old = state.pool.shape[0]
    p = tiles_needed(spec.filter.n_particles, new_spec.rows, new_spec.cols,
                     spec.touched_tiles) if pool_size is None else int(pool_size)
    pool = state.pool
    if p > p_old:  # fresh slots hold the unknown tile's value (slot 0)
        pool = jnp.concatenate([pool, jnp.broadcast_to(pool[0], (p - p_old,) + pool.shape[1:])])
    return TiledState(state.log_weights, state.poses, pool, jnp.asarray(table)), new_spec
