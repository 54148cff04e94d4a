"""The windowed step on tiled maps: the filter on a window round the robot, for building-sized maps.

One file, over 400 lines, because the tiled state's layout (the pool, the tables, the window's
corner) is what the jitted step reads and writes and what the host's :func:`assemble` and
:func:`grow` read and enlarge: they change together.

A building at 0.05 m cells has about half a million cells per particle; the filter's step
(:func:`jaxslam.filter.step`) casts rays, tests visibility and updates every cell of the grid
it is given, so its cost grows with the map's area. A scan only reaches ``R_max``: this module
runs the step of :mod:`jaxslam.laser_step` on a window around the robot, common to all
particles (one plain slice), and writes the window back.

**Tiled maps.** Each particle's map is a table of tiles (``T x T`` cells) into one shared pool
(:class:`TiledState`), the way GMapping shares map patches between particles: resampling copies
the ``(S, R, C)`` table of tile indices, not ``S`` whole grids; a step gathers the window's
tiles of every particle, runs the filter on them and writes them into fresh pool slots
(copy-on-write: a tile shared by several particles is never written in place). Pool slot 0 is
the unknown tile (the prior log-odds, 0 by default) that every unvisited tile points to; free
slots are those no table entry references. The step's cost is the window's, plus an
``O(S R C)`` integer count of the references (a few hundred thousand integers for a
building), not the map's cells.

**Window.** The window is ``kh x kw`` tiles, cell-aligned (on tile boundaries), placed around
the particles' mean position inside the step (traced tile offsets: moving it never
recompiles); the particles' poses are shifted into the window's frame by the window's traced
origin, the step runs on a :class:`~jaxslam.spec.GridSpec` with origin 0, and the poses are
shifted back. :func:`window_tiles` sizes it so that every cell within ``R_max`` plus a margin
of the window's centre is inside.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import filter as F
from jaxslam import se2
from jaxslam.beams import Beams, MapUpdate
from jaxslam.laser_step import StepSpec, core_step
from jaxslam.runtime import as_raw_key
from jaxslam.spec import FilterSpec, GridSpec, Params, Scan, _static_pytree

__all__ = [
    "TiledSpec",
    "TiledState",
    "WindowInfo",
    "assemble",
    "grow",
    "init_tiled",
    "WindowedStep",
    "make_windowed_step",
    "tiles_needed",
    "window_tiles",
    "windowed_step",
]


@_static_pytree
@dataclasses.dataclass(frozen=True)
class TiledSpec:
    """Static geometry of a windowed filter.

    Attributes:
        step: the step's model on the *window*: its filter's grid is ``kh T x kw T`` cells
            with origin 0; the laser mount, field of view, temperature, visibility and search
            (:class:`~jaxslam.laser_step.StepSpec`).
        tile: T, cells per tile side.
        rows: R, tile rows of the whole map (along +y).
        cols: C, tile columns (along +x).
        origin_x: x of the whole map's lower-left corner (m).
        origin_y: y of it.
        max_touched: tiles one particle's scan may write (:attr:`touched_tiles`).
    """

    step: StepSpec
    tile: int
    rows: int
    cols: int
    origin_x: float = 0.0
    origin_y: float = 0.0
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

    @property
    def filter(self) -> FilterSpec:
        """The filter spec of the window."""
        return self.step.filter

    @property
    def mount(self) -> tuple[float, float, float]:
        """``(x, y, theta)`` of the laser on the robot."""
        return self.step.mount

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
        if self.step.visibility != "beams":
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
        step: the step's (:func:`~jaxslam.laser_step.core_step`; its pose mean and
            covariance in the map frame).                          a StepInfo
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

    step: F.StepInfo
    poses: jax.Array
    ancestors: jax.Array
    window: jax.Array
    clamped: jax.Array
    free_slots: jax.Array
    overflow: jax.Array


def window_tiles(r_max: float, margin: float, tile_size: float) -> int:
    """Tiles per window side so that a disc of ``r_max + margin`` round any point of the
    centre tile lies inside: ``2 ceil((r_max + margin) / tile_size) + 1``."""
    return 2 * math.ceil((r_max + margin) / tile_size - 1e-9) + 1


def tiles_needed(n_particles: int, rows: int, cols: int, per_step: int) -> int:
    """A pool size that can never run out: every table entry distinct plus one step's slots
    (``per_step`` per particle)."""
    return 1 + n_particles * (rows * cols + per_step)


def _check_pool(pool_size: int, tile: int) -> None:
    """The step indexes the pool's cells with int32 (:func:`_write_sparse`)."""
    if pool_size * tile * tile >= 2**31:
        raise ValueError(f"a pool of {pool_size} tiles of {tile} x {tile} cells has more cells "
                         f"than int32 indexes: use larger tiles or a smaller pool_size")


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
    _check_pool(p, spec.tile)
    laser = np.asarray(se2.compose(jnp.asarray(robot_pose, jnp.float32),
                                   jnp.asarray(spec.mount, jnp.float32)))
    return TiledState(
        log_weights=jnp.full((s,), -math.log(s), jnp.float32),
        poses=jnp.broadcast_to(jnp.asarray(laser, jnp.float32), (s, 3)),
        pool=jnp.full((p, spec.tile, spec.tile), prior_logodds, jnp.float32),
        table=jnp.zeros((s, spec.rows, spec.cols), jnp.int32))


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
    # One flat take (2x faster than indexing the pool with the (S, kh, kw) ids).
    tiles = jnp.take(pool, ids.reshape(-1), axis=0).reshape(s, kh, kw, t, t)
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
    if isinstance(update, MapUpdate):  # visibility="beams"
        pool, win_ids, overflow = _write_sparse(state.pool, ids, new_ids, update, spec)
    else:
        pool = state.pool.at[new_ids].set(_split(update, spec))
        win_ids, overflow = new_ids.reshape(s, kh, kw), jnp.zeros((), bool)
    # The fresh tiles belong to the particles before resampling; resampling permutes the
    # table's rows, never the pool.
    table = jax.lax.dynamic_update_slice(state.table, win_ids, (0, r0, c0))
    table = table[idx]
    out = TiledState(lw, poses + shift, pool, table)
    step_info = info._replace(pose_mean=info.pose_mean + shift)
    winfo = WindowInfo(step=step_info, poses=before + shift,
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
    # The cells' flat index in the pool (one integer per cell, not three; P T T: none).
    cell = jnp.where(valid, slot * (t * t) + (row % t) * t + col % t, pool.size)
    pool = pool.reshape(-1).at[cell].set(update.values, mode="drop").reshape(pool.shape)
    overflow = jnp.sum(touched.astype(jnp.int32)) > u
    return pool, flat_ids.reshape(s, kh, kw), overflow


class WindowedStep(NamedTuple):
    """The windowed step for one :class:`TiledSpec`, as :func:`make_windowed_step` builds it.

    Calling it calls ``step``: ``step(key, state, inc, scan, beams, params) -> (state, info)``.

    Attributes:
        step: the step; ``key`` a PRNG key (typed or raw), the rest as :func:`windowed_step`.
        jitted: the compiled core, raw keys only (``jitted._cache_size()`` counts its
            compilations).
    """

    step: Callable
    jitted: Callable

    def __call__(self, key, state, inc, scan, beams, params):
        return self.step(key, state, inc, scan, beams, params)


def make_windowed_step(spec: TiledSpec, donate: bool = True) -> WindowedStep:
    """The windowed step, jitted once per spec (:class:`WindowedStep`).

    Args:
        spec: the tiled spec.
        donate: donate the state's buffers (the pool is updated in place).
    """

    def _step(key, state, inc, scan, beams, params):
        return windowed_step(key, state, inc, scan, beams, params, spec)

    jitted = jax.jit(_step, donate_argnums=(1,) if donate else ())

    def step_fn(key, state, inc, scan, beams, params):
        return jitted(as_raw_key(key), state, inc, scan, beams, params)

    return WindowedStep(step=step_fn, jitted=jitted)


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
    _check_pool(p, spec.tile)
    pool = state.pool
    if p > p_old:  # fresh slots hold the unknown tile's value (slot 0)
        pool = jnp.concatenate([pool, jnp.broadcast_to(pool[0], (p - p_old,) + pool.shape[1:])])
    return TiledState(state.log_weights, state.poses, pool, jnp.asarray(table)), new_spec
