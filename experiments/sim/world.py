"""The simulated world: the ground-truth map and the ranging sensor (the robot: ``robot.py``).

One file, over 400 lines, because the ground-truth raster, the sensor that casts into it and the
start-pose checks share the raster's conventions; a third of it is documentation of the sensor
model.

Everything here is host-side float64 NumPy, driven by a ``numpy.random.Generator``
(``np.random.default_rng(seed)``); nothing is jitted. docs/model.md, "Simulated world and sensor",
is followed exactly:

* The truth is a boolean raster (row 0 = lowest y). Unknown cells of a ROS map count as
  occupied (they cannot be entered and they stop beams). The region outside the raster is
  empty: a beam that leaves the map returns nothing.
* Sensor (:func:`World.simulate_scan`): ``n_beams`` beams over 360 deg at the bearings of
  :meth:`jaxslam.spec.SensorSpec.beam_bearings`. Each beam finds the first occupied cell it
  enters (exact grid traversal, Amanatides & Woo, vectorised across beams). That cell gives a
  return only if its centre lies within ``r_max`` of the sensor, and then with probability
  ``p_d``; the return is the cell centre's range and bearing plus Gaussian noise
  ``sigma_r``, ``sigma_b`` (``return_model="cell_centre"``, the filter's model). With
  ``return_model="exact"`` it is the range where the beam enters the cell and the beam's own
  bearing, plus the same noise (a model mismatch for the filter).
* Clutter: ``K ~ Poisson(clutter_rate)`` false returns, ``K`` capped at ``max_clutter``
  (P(Poisson(8) > 40) < 1e-14), range ``r_max * sqrt(U)``, bearing uniform in (-pi, pi]:
  uniform over the disc, density ``rho / (pi r_max^2)`` in (range, bearing), as the filter's
  ``c(z)``.
* Scan layout (:class:`jaxslam.spec.Scan`, ``M = n_beams + max_clutter`` slots): slot ``b <
  n_beams`` holds beam ``b``'s return (masked out when there is none), slots ``n_beams ...``
  hold the clutter returns first, then padding. Padding has range and bearing 0. The filter
  must not rely on this order (it treats a scan as a set); tests do.

Why one file of over 400 lines: :class:`World` is one object, the raster, its geometry and
what the sensor sees in it (the exact grid traversal serves both the free-space tests and the
scans); the robot that moves on it is in ``robot.py``.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from jaxslam.se2_np import wrap_angle as wrap_angle_np
from jaxslam.spec import GridSpec, Scan, SensorSpec, default_params

__all__ = [
    "ROBOT_RADIUS_DEFAULT",
    "SensorConfig",
    "World",
    "filter_grid_spec",
]

ROBOT_RADIUS_DEFAULT = 0.15
"""Radius of the (disc) robot in a.u., used for collisions, free-space checks and planning."""


@dataclasses.dataclass(frozen=True)
class SensorConfig:
    """All the simulated sensor's numbers (the note's section 4 as defaults).

    Attributes:
        p_d: detection probability of the first occupied cell on a beam (0.8).
        clutter_rate: lambda, mean number of clutter returns per scan (8).
        sigma_r: range noise standard deviation in a.u. (0.01).
        sigma_b: bearing noise standard deviation in rad (0.3 deg).
        n_beams: beams over 360 deg (450: one every 0.8 deg).
        r_max: maximum range R_max (2.5); a cell is seen only if its centre is within it.
        max_clutter: cap on the clutter count (the scan's padding; 40).
        return_model: ``"cell_centre"`` (docs/model.md default) or ``"exact"`` (ray-boundary
            intersection range, beam bearing).
    """

    p_d: float = 0.8
    clutter_rate: float = 8.0
    sigma_r: float = 0.01
    sigma_b: float = math.radians(0.3)
    n_beams: int = 450
    r_max: float = 2.5
    max_clutter: int = 40
    return_model: str = "cell_centre"

    def __post_init__(self):
        checks = [
            ("p_d", 0.0 <= self.p_d <= 1.0, "in [0, 1]"),
            ("clutter_rate", self.clutter_rate >= 0, ">= 0"),
            ("sigma_r", self.sigma_r >= 0, ">= 0"),
            ("sigma_b", self.sigma_b >= 0, ">= 0"),
            ("n_beams", self.n_beams > 0, "> 0"),
            ("r_max", self.r_max > 0, "> 0"),
            ("max_clutter", self.max_clutter >= 0, ">= 0"),
        ]
        for name, ok, what in checks:
            value = getattr(self, name)
            if not (ok and math.isfinite(value)):
                raise ValueError(f"sensor {name} must be finite and {what}, got {value}")
        if self.return_model not in ("cell_centre", "exact"):
            raise ValueError(f"sensor return_model must be 'cell_centre' or 'exact', "
                             f"got {self.return_model!r}")

    @property
    def max_returns(self) -> int:
        """M = n_beams + max_clutter."""
        return self.n_beams + self.max_clutter

    def sensor_spec(self, **overrides) -> SensorSpec:
        """The matching static :class:`jaxslam.spec.SensorSpec`."""
        kw = dict(n_beams=self.n_beams, r_max=self.r_max, max_clutter=self.max_clutter)
        kw.update(overrides)
        return SensorSpec(**kw)

    def params(self, **overrides):
        """The matching :class:`jaxslam.spec.Params` (sensor fields set, others default)."""
        kw = dict(p_d=self.p_d, clutter_rate=self.clutter_rate, sigma_r=self.sigma_r,
                  sigma_b=self.sigma_b)
        kw.update(overrides)
        return default_params(**kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> SensorConfig:
        fields = {f.name: f.type for f in dataclasses.fields(SensorConfig)}
        kw = {}
        for k in fields:
            if k in d:
                v = d[k]
                if k in ("n_beams", "max_clutter"):
                    kw[k] = int(v)
                elif k == "return_model":
                    kw[k] = str(v)
                else:
                    kw[k] = float(v)
        return SensorConfig(**kw)


def _disc_kernel(radius_cells: float) -> np.ndarray:
    """Offsets (di, dj) of cells whose square comes closer than ``radius_cells`` to the centre
    of cell (0, 0), as a ``(2n+1, 2n+1)`` uint8 kernel."""
    n = int(math.ceil(radius_cells + 0.5))
    o = np.arange(-n, n + 1, dtype=np.float64)
    gap = np.maximum(np.abs(o) - 0.5, 0.0)
    dist = np.sqrt(gap[:, None] ** 2 + gap[None, :] ** 2)
    return (dist < radius_cells).astype(np.uint8)


class World:
    """A ground-truth world: a boolean occupancy raster with geometry.

    Args:
        occupied: ``(H, W)`` bool, row 0 = lowest y (True = occupied or unknown).
        resolution: cell side in a.u.
        origin: ``(x, y)`` (or ``(x, y, 0)``) of the lower-left corner of cell ``[0, 0]``.
        name: a label (the scenario or file name).
    """

    def __init__(self, occupied, resolution: float, origin=(0.0, 0.0), name: str = "world"):
        occ = np.asarray(occupied)
        if occ.ndim != 2 or occ.size == 0:
            raise ValueError(f"occupied must be a non-empty (H, W) array, got {occ.shape}")
        if not (resolution > 0 and math.isfinite(resolution)):
            raise ValueError(f"resolution must be > 0, got {resolution}")
        self.occupied = np.ascontiguousarray(occ.astype(bool))
        self.resolution = float(resolution)
        self.origin_x = float(origin[0])
        self.origin_y = float(origin[1])
        self.name = name
        self._clearance_cache: dict[float, np.ndarray] = {}

    @classmethod
    def from_map(cls, occ_map, name: str | None = None) -> World:
        """From an :class:`experiments.io.mapio.OccupancyMap` (unknown cells become occupied)."""
        return cls(occ_map.occupied_mask(unknown_as_occupied=True), occ_map.resolution,
                   occ_map.origin[:2], name=name or (occ_map.source or "world"))

    @classmethod
    def from_yaml(cls, yaml_path, name: str | None = None) -> World:
        """Load a ROS map file as a world (errors as :func:`experiments.io.mapio.load_map`)."""
        from experiments.io.mapio import load_map

        return cls.from_map(load_map(yaml_path), name=name or str(yaml_path))

    # -- geometry ---------------------------------------------------------------------------
    @property
    def truth(self) -> np.ndarray:
        """``(H, W)`` float64: 1.0 occupied, 0.0 free."""
        return self.occupied.astype(np.float64)

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x0, x1, y0, y1)`` of the raster."""
        return self.grid_spec.extent

    @property
    def grid_spec(self) -> GridSpec:
        h, w = self.shape
        return GridSpec(height=h, width=w, resolution=self.resolution,
                        origin_x=self.origin_x, origin_y=self.origin_y)

    def cell_of(self, x, y):
        """Integer cell ``(row, col)`` containing each point (may be outside the raster)."""
        return self.grid_spec.cell_of(x, y)

    def inside(self, x, y):
        """Whether each point lies on the raster."""
        row, col = self.cell_of(x, y)
        h, w = self.shape
        return (row >= 0) & (row < h) & (col >= 0) & (col < w)

    def is_free(self, x, y, radius: float = ROBOT_RADIUS_DEFAULT):
        """Whether a disc of ``radius`` at each point keeps clear of all occupied cells.

        The disc must not come closer than ``radius`` to any occupied cell's square and the
        point must lie on the raster, at least ``radius`` from its edge (off the raster
        counts as blocked). Exact, vectorised over points.

        Args:
            x, y: arrays of the same shape (any), world coordinates.
            radius: disc radius in a.u. (>= 0; 0 tests the point's own cell).

        Returns:
            bool array of the same shape.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        shape = np.broadcast(x, y).shape
        x, y = np.broadcast_to(x, shape).ravel(), np.broadcast_to(y, shape).ravel()
        res = self.resolution
        n = int(math.ceil(radius / res)) + 1
        padded = np.pad(self.occupied, n, constant_values=True)
        gx = (x - self.origin_x) / res  # continuous cell coords, cell edges at integers
        gy = (y - self.origin_y) / res
        x0, x1, y0, y1 = self.extent
        on_map = ((x - radius >= x0) & (x + radius <= x1) & (y - radius >= y0)
                  & (y + radius <= y1) & np.isfinite(gx) & np.isfinite(gy))
        out = np.zeros(x.shape, dtype=bool)
        if not np.any(on_map):
            return out.reshape(shape)
        gx, gy = gx[on_map], gy[on_map]
        ci, cj = np.floor(gy).astype(np.int64), np.floor(gx).astype(np.int64)
        off = np.arange(-n, n + 1)
        rows = ci[:, None, None] + off[None, :, None]  # (P, 2n+1, 1)
        cols = cj[:, None, None] + off[None, None, :]  # (P, 1, 2n+1)
        # Distance from the point to the square [col, col+1] x [row, row+1] (cell units).
        dx = np.maximum(np.maximum(cols - gx[:, None, None], gx[:, None, None] - (cols + 1)), 0)
        dy = np.maximum(np.maximum(rows - gy[:, None, None], gy[:, None, None] - (rows + 1)), 0)
        near = (dx ** 2 + dy ** 2) < (radius / res) ** 2
        if radius == 0:
            near = (dx == 0) & (dy == 0) & (off[None, :, None] == 0) & (off[None, None, :] == 0)
        occ = padded[rows + n, cols + n]
        out[on_map] = ~np.any(near & occ, axis=(1, 2))
        return out.reshape(shape)

    def config_free(self, radius: float = ROBOT_RADIUS_DEFAULT) -> np.ndarray:
        """``(H, W)`` bool: cells whose centre is a free position for a disc of ``radius``.

        The free space eroded by the robot (a morphological dilation of the occupied cells by
        the disc, with cells outside the raster counted as occupied). Equal to
        :meth:`is_free` at the cell centres.
        """
        key = float(radius)
        if key <= 0:
            return ~self.occupied
        if key not in self._clearance_cache:
            kernel = _disc_kernel(radius / self.resolution)
            n = kernel.shape[0] // 2
            padded = np.pad(self.occupied, n, constant_values=True).astype(np.uint8)
            blocked = cv2.dilate(padded, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=1)
            self._clearance_cache[key] = blocked[n:-n, n:-n] == 0
        return self._clearance_cache[key]

    # -- sensor -----------------------------------------------------------------------------
    def first_hits(self, pose, bearings, r_max: float):
        """First occupied cell entered by each beam (exact grid traversal, vectorised).

        Amanatides & Woo's traversal: every beam steps from cell to cell across the nearer
        of the next vertical/horizontal cell boundary, all beams at once, until it enters an
        occupied cell, leaves the raster, or has gone beyond ``r_max + cell diagonal`` (no
        cell beyond can have its centre within ``r_max``).

        Args:
            pose: ``(3,)`` sensor pose ``[x, y, phi]`` (world frame).
            bearings: ``(B,)`` beam bearings relative to the heading (rad).
            r_max: maximum range.

        Returns:
            ``(hit (B,) bool, row (B,) int, col (B,) int, t_enter (B,) float64)``: whether a
            cell was found, its indices (-1 if none) and the range at which the beam enters
            it. ``hit`` does not yet check that the centre is within ``r_max``.
        """
        pose = np.asarray(pose, dtype=np.float64)
        bearings = np.asarray(bearings, dtype=np.float64)
        res = self.resolution
        h, w = self.shape
        ang = pose[2] + bearings
        dx, dy = np.cos(ang), np.sin(ang)
        gx = (pose[0] - self.origin_x) / res
        gy = (pose[1] - self.origin_y) / res
        n_b = bearings.shape[0]
        col = np.full(n_b, math.floor(gx), dtype=np.int64)
        row = np.full(n_b, math.floor(gy), dtype=np.int64)
        step_c = np.where(dx > 0, 1, -1)
        step_r = np.where(dy > 0, 1, -1)
        with np.errstate(divide="ignore"):
            inv_x = np.where(dx != 0, 1.0 / np.abs(dx), np.inf)
            inv_y = np.where(dy != 0, 1.0 / np.abs(dy), np.inf)
        fx, fy = gx - math.floor(gx), gy - math.floor(gy)
        # Range (in cells) to the first vertical / horizontal cell boundary.
        with np.errstate(invalid="ignore"):
            t_max_x = np.where(dx != 0, np.where(dx > 0, 1.0 - fx, fx) * inv_x, np.inf)
            t_max_y = np.where(dy != 0, np.where(dy > 0, 1.0 - fy, fy) * inv_y, np.inf)
        t_enter = np.zeros(n_b)
        t_limit = r_max / res + math.sqrt(2.0)
        hit = np.zeros(n_b, dtype=bool)
        out_row = np.full(n_b, -1, dtype=np.int64)
        out_col = np.full(n_b, -1, dtype=np.int64)
        out_t = np.full(n_b, np.inf)
        active = np.arange(n_b)
        while active.size:
            r, c = row[active], col[active]
            on = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            occ = np.zeros(active.size, dtype=bool)
            occ[on] = self.occupied[r[on], c[on]]
            found = active[occ]
            hit[found] = True
            out_row[found], out_col[found] = row[found], col[found]
            out_t[found] = t_enter[found] * res
            keep = on & ~occ & (t_enter[active] <= t_limit)
            active = active[keep]
            if not active.size:
                break
            tx, ty = t_max_x[active], t_max_y[active]
            go_x = tx < ty
            ax, ay = active[go_x], active[~go_x]
            t_enter[ax] = tx[go_x]
            col[ax] += step_c[ax]
            t_max_x[ax] += inv_x[ax]
            t_enter[ay] = ty[~go_x]
            row[ay] += step_r[ay]
            t_max_y[ay] += inv_y[ay]
        return hit, out_row, out_col, out_t

    def cell_centre(self, row, col):
        """World ``(x, y)`` of cell centres."""
        return self.grid_spec.cell_centre(row, col)

    def visible_cells(self, pose, config: SensorConfig):
        """The noise-free detectable cell of every beam.

        Returns:
            ``(valid (B,) bool, row (B,), col (B,), centre_range (B,), centre_bearing (B,),
            t_enter (B,))``; ``valid`` is a first occupied cell whose centre is within
            ``r_max``. Bearings relative to the heading, wrapped to (-pi, pi].
        """
        pose = np.asarray(pose, dtype=np.float64)
        beams = config.sensor_spec().beam_bearings()
        hit, row, col, t_enter = self.first_hits(pose, beams, config.r_max)
        cx, cy = self.cell_centre(row, col)
        rng_c = np.hypot(cx - pose[0], cy - pose[1])
        brg_c = wrap_angle_np(np.arctan2(cy - pose[1], cx - pose[0]) - pose[2])
        valid = hit & (rng_c <= config.r_max)
        return valid, row, col, rng_c, brg_c, t_enter

    def simulate_scan(self, rng: np.random.Generator, pose, config: SensorConfig | None = None
                      ) -> Scan:
        """One scan from ``pose`` (docs/model.md sensor; layout in the module docstring).

        Args:
            rng: NumPy generator.
            pose: ``(3,)`` true pose ``[x, y, phi]`` in the world frame.
            config: the sensor's numbers (default: the note's, ``SensorConfig()``).

        Returns:
            :class:`jaxslam.spec.Scan` of NumPy arrays: ranges, bearings ``(M,)`` float32,
            mask ``(M,)`` bool, ``M = config.max_returns``.
        """
        config = SensorConfig() if config is None else config
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"pose must be a finite (3,) array, got {pose!r}")
        n_b, m = config.n_beams, config.max_returns
        valid, _, _, rng_c, brg_c, t_enter = self.visible_cells(pose, config)
        if config.return_model == "exact":
            rng_c = t_enter
            brg_c = config.sensor_spec().beam_bearings()
        detected = valid & (rng.random(n_b) < config.p_d)
        ranges = np.zeros(m)
        bearings = np.zeros(m)
        mask = np.zeros(m, dtype=bool)
        noise = rng.standard_normal((2, n_b))
        ranges[:n_b] = np.where(detected, rng_c + config.sigma_r * noise[0], 0.0)
        bearings[:n_b] = np.where(detected, wrap_angle_np(brg_c + config.sigma_b * noise[1]), 0.0)
        mask[:n_b] = detected
        k, cr, cb = sample_clutter(rng, config)
        ranges[n_b:n_b + k] = cr
        bearings[n_b:n_b + k] = cb
        mask[n_b:n_b + k] = True
        return Scan(ranges.astype(np.float32), bearings.astype(np.float32), mask)


def sample_clutter(rng: np.random.Generator, config: SensorConfig):
    """Clutter of one scan: ``K = min(Poisson(lambda), max_clutter)`` returns uniform on the disc.

    Returns:
        ``(K, ranges (K,), bearings (K,))``, ranges ``r_max sqrt(U)``, bearings in (-pi, pi].
    """
    k = min(int(rng.poisson(config.clutter_rate)), config.max_clutter)
    u = rng.random((2, k))
    return k, config.r_max * np.sqrt(u[0]), np.pi - 2.0 * np.pi * u[1]


def filter_grid_spec(world: World, start_pose, resolution: float = 0.02,
                     margin: float = 0.3) -> GridSpec:
    """The filter's grid, in the robot's start frame, covering the whole world.

    The four corners of the world raster are carried into the start frame
    (``inverse(start) (+) corner``) and the grid is their bounding box plus ``margin`` on
    every side, on multiples of ``resolution``.

    Args:
        world: the ground truth.
        start_pose: ``(3,)`` true start pose (world frame).
        resolution: the filter's cell side.
        margin: extra border (a.u.), room for drift.

    Returns:
        :class:`jaxslam.spec.GridSpec` in the start frame.
    """
    sx, sy, sphi = np.asarray(start_pose, dtype=np.float64)
    x0, x1, y0, y1 = world.extent
    cx = np.array([x0, x1, x1, x0]) - sx
    cy = np.array([y0, y0, y1, y1]) - sy
    c, s = math.cos(sphi), math.sin(sphi)
    lx = c * cx + s * cy
    ly = -s * cx + c * cy
    return GridSpec.centred((lx.min(), lx.max()), (ly.min(), ly.max()), resolution=resolution,
                            margin=margin)


def known_map_logodds(world: World, start_pose, grid: GridSpec, value: float = 7.0) -> np.ndarray:
    """The true world as a filter map: log-odds in the start frame of ``grid``.

    Each filter cell takes the class of the world cell under its centre (carried into the
    world frame through the true start pose): ``+value`` occupied, ``-value`` free, 0 (unknown)
    outside the world raster. With the start on a world cell corner and heading 0 the two
    grids coincide cell for cell; otherwise the rotation resamples the walls.

    Args:
        world: the ground truth.
        start_pose: ``(3,)`` true start pose (world frame), the filter's map-frame origin.
        grid: the filter's grid (e.g. :func:`filter_grid_spec`).
        value: the magnitude of the log-odds (default 7, the filter's clamp).

    Returns:
        ``(H, W)`` float32 log-odds.
    """
    sx, sy, sphi = np.asarray(start_pose, dtype=np.float64)
    xs, ys = np.meshgrid(*grid.cell_centres())  # (H, W) each
    c, s = math.cos(sphi), math.sin(sphi)
    wx = sx + c * xs - s * ys
    wy = sy + s * xs + c * ys
    row, col = world.cell_of(wx, wy)
    inside = world.inside(wx, wy)
    occ = np.zeros(xs.shape, dtype=bool)
    occ[inside] = world.occupied[row[inside], col[inside]]
    out = np.where(occ, value, -value).astype(np.float32)
    out[~inside] = 0.0
    return out

