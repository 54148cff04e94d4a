"""Map a recorded log end to end: choose scans, run the windowed filter, pose every scan.

:func:`map_log` takes a :class:`~experiments.recorded.log.RecordedLog` and
:class:`~experiments.recorded.options.MapOptions` and returns a :class:`LogMapResult`
(:func:`experiments.recorded.outputs.write_outputs` writes its files).

* **Which scans** (:func:`select_scans`): the first, then each scan after the robot has
  travelled ``linear_update`` metres or turned ``angular_update`` radians (accumulated over
  the odometry between consecutive scans, as GMapping's ``linearUpdate``/``angularUpdate``),
  or ``temporal_update`` seconds have passed.
* **The filter**: :mod:`jaxslam.window` (the step of :mod:`jaxslam.laser_step`) on tiled maps
  sized from the odometry's extent plus the sensor's range (grown when the robot leaves
  them); the control of a step is the odometry increment since the last integrated scan; the
  sensor's beams, field of view and range come from the log (``r_max`` caps the range the filter uses: returns beyond it count as no
  returns there, as GMapping's ``maxUrange``).
* **Every scan gets a pose**: the trajectory of the best particle at the end (its ancestors'
  poses at the integrated scans, as GMapping reports), or the weighted mean after each step
  (``trajectory="mean"``); a scan between two integrated ones gets the last integrated scan's
  corrected pose carried forward by the odometry increment since then.
"""

from __future__ import annotations

import dataclasses
import math
import resource
import time

import jax
import numpy as np

from experiments.recorded.log import RecordedLog, laser_to_robot, relative_odometry
from experiments.recorded.options import MapOptions
from jaxslam import se2_np
from jaxslam import window as W
from jaxslam.beams import Beams
from jaxslam.laser_step import StepSpec
from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec, default_params

__all__ = [
    "LogMapResult",
    "carry_forward",
    "map_log",
    "scan_arrays",
    "select_scans",
]


@dataclasses.dataclass
class LogMapResult:
    """What mapping a recorded log produced (host arrays).

    Attributes:
        log: the (possibly truncated) log.
        options: the options used.
        robot_poses: ``(N, 3)`` the estimated robot pose at every scan, map frame (= the
            odometry frame of the first scan).
        integrated: ``(N,)`` bool, the scans the filter integrated.
        step_poses: ``(K, 3)`` the robot pose at each integrated scan (the reported path).
        mean_poses: ``(K, 3)`` the filter's weighted mean robot pose after each step.
        ess: ``(K,)`` effective sample size of each step (before resampling).
        resampled: ``(K,)`` bool.
        prob: ``(H, W)`` the map estimate (mean occupancy over the particles), cropped to the
            observed cells (NaN: never observed).
        best_prob: ``(H, W)`` the best particle's occupancy, same crop.
        origin: ``(x, y)`` of ``prob``'s lower-left corner.
        wall_time_s: the filter's wall time, compilation included.
        first_step_s: the first step's wall time (mostly compilation).
        compiles: how many times the step was compiled (1 + map growths).
        peak_rss_mib: the process's peak resident memory after the run.
    """

    log: RecordedLog
    options: MapOptions
    robot_poses: np.ndarray
    integrated: np.ndarray
    step_poses: np.ndarray
    mean_poses: np.ndarray
    ess: np.ndarray
    resampled: np.ndarray
    prob: np.ndarray
    best_prob: np.ndarray
    origin: tuple[float, float]
    wall_time_s: float
    first_step_s: float
    compiles: int
    peak_rss_mib: float

    def metrics(self) -> dict:
        """The ``metrics.json`` numbers."""
        k = int(np.sum(self.integrated))
        s = self.options.particles
        steady = (self.wall_time_s - self.first_step_s) / max(k - 1, 1)
        ess = np.asarray(self.ess, np.float64)
        return {
            "source": self.log.source,
            "format": self.log.format,
            "scans_read": int(self.log.n_scans),
            "scans_integrated": k,
            "beams": int(self.log.n_beams),
            "particles": s,
            "wall_time_s": round(float(self.wall_time_s), 3),
            "first_step_s": round(float(self.first_step_s), 3),
            "ms_per_integrated_scan": round(1000.0 * float(self.wall_time_s) / max(k, 1), 2),
            "ms_per_integrated_scan_after_compile": round(1000.0 * steady, 2),
            "compiles": int(self.compiles),
            "ess_median": round(float(np.median(ess)), 3),
            "ess_mean": round(float(np.mean(ess)), 3),
            "ess_min": round(float(np.min(ess)), 3),
            "ess_median_over_particles": round(float(np.median(ess)) / s, 4),
            "resample_fraction": round(float(np.mean(self.resampled)), 4),
            "peak_rss_mib": round(float(self.peak_rss_mib), 1),
            "map_cells": [int(self.prob.shape[0]), int(self.prob.shape[1])],
            "log_warnings": list(self.log.warnings),
            "options": dataclasses.asdict(self.options),
        }


def select_scans(log: RecordedLog, linear_update: float, angular_update: float,
                 temporal_update: float | None = None) -> np.ndarray:
    """Indices of the scans to integrate (module docstring), ``(K,)`` int, starting with 0.

    The travel and turn are accumulated over the odometry increments between consecutive
    scans (as GMapping does), and reset at every integrated scan.
    """
    inc = relative_odometry(log.odom[:-1], log.odom[1:])
    step_lin = np.hypot(inc[:, 0], inc[:, 1])
    step_ang = np.abs(inc[:, 2])
    chosen = [0]
    lin = ang = 0.0
    t_last = log.times[0]
    for i in range(1, log.n_scans):
        lin += step_lin[i - 1]
        ang += step_ang[i - 1]
        due = lin >= linear_update or ang >= angular_update
        if temporal_update is not None and log.times[i] - t_last >= temporal_update:
            due = True
        if due:
            chosen.append(i)
            lin = ang = 0.0
            t_last = log.times[i]
    return np.asarray(chosen, np.int64)


def carry_forward(odom: np.ndarray, chosen: np.ndarray, step_poses: np.ndarray) -> np.ndarray:
    """A pose at every scan: the last integrated scan's pose moved on by the odometry.

    Args:
        odom: ``(N, 3)`` odometry pose at each scan.
        chosen: ``(K,)`` increasing indices of the integrated scans, ``chosen[0] == 0``.
        step_poses: ``(K, 3)`` corrected poses at those scans.

    Returns:
        ``(N, 3)`` float64.
    """
    n = odom.shape[0]
    anchor = np.searchsorted(chosen, np.arange(n), side="right") - 1
    if np.any(anchor < 0):
        raise ValueError("the first scan must be integrated")
    rel = relative_odometry(odom[chosen[anchor]], odom)
    return se2_np.compose(np.asarray(step_poses, np.float64)[anchor], rel)


def scan_arrays(log: RecordedLog, indices: np.ndarray, r_max: float, beam_stride: int = 1):
    """The filter's scans of the chosen scans (NumPy, ``(K, B')`` each).

    Returns whose range is at or beyond ``r_max`` (and the log's no returns) are masked out;
    the bearings are wrapped to (-pi, pi].

    Returns:
        ``(ranges, bearings, mask, reach, blockable)``: the scans and their
        :class:`~jaxslam.beams.Beams` fields.
    """
    cols = np.arange(0, log.n_beams, beam_stride)
    r = log.ranges[indices][:, cols].astype(np.float32)
    returned = ~log.no_return[indices][:, cols]
    ok = returned & (r < r_max)
    b = np.asarray(log.bearings[cols], np.float64)
    b = np.where(b <= -np.pi, b + 2 * np.pi, np.where(b > np.pi, b - 2 * np.pi, b))
    bearings = np.broadcast_to(b.astype(np.float32), r.shape)
    reach = np.where(ok, r, np.float32(r_max)).astype(np.float32)
    return (np.where(ok, r, 0.0).astype(np.float32), np.ascontiguousarray(bearings), ok,
            reach, ~returned)


def _specs(log: RecordedLog, opts: MapOptions, r_max: float):
    cols = np.arange(0, log.n_beams, opts.beam_stride)
    b = log.bearings[cols]
    spacing = log.beam_spacing
    fov_span = float(b[-1] - b[0] + spacing * opts.beam_stride)
    full = fov_span >= 2 * math.pi - 1e-6
    sensor = SensorSpec(n_beams=len(cols), r_max=float(r_max),
                        fov=2 * math.pi if full else min(fov_span, 2 * math.pi), max_clutter=0)
    ts = opts.tile * opts.resolution
    k = W.window_tiles(r_max, opts.window_margin, ts)
    fspec = FilterSpec(
        grid=GridSpec(k * opts.tile, k * opts.tile, opts.resolution, 0.0, 0.0),
        sensor=sensor, n_particles=opts.particles, likelihood=opts.likelihood,
        gate_cells=opts.gate_cells, refine_steps=opts.refine_steps,
        refine_method=opts.refine_method, refine_stride=opts.refine_stride)
    half = 0.5 * log.beam_spacing
    fov = None if full else (float(log.bearings[0] - half), float(log.bearings[-1] + half))
    # The map: the odometry's extent (relative to the first scan's pose, where the map frame
    # starts) plus the sensor's range and a margin, on whole tiles.
    ext = r_max + opts.window_margin + opts.map_margin
    xy = log.odom[:, :2]
    x0, y0 = xy.min(axis=0) - ext
    x1, y1 = xy.max(axis=0) + ext
    c0 = math.floor(x0 / ts)
    r0 = math.floor(y0 / ts)
    cols_n = max(math.ceil(x1 / ts) - c0, k)
    rows_n = max(math.ceil(y1 / ts) - r0, k)
    step = StepSpec(fspec, mount=tuple(float(v) for v in log.laser_pose), fov=fov,
                    temperature=float(opts.temperature), visibility=opts.visibility,
                    search=None if opts.search is None else tuple(float(v) for v in opts.search),
                    search_sigma=float(opts.search_sigma))
    return W.TiledSpec(step=step, tile=opts.tile, rows=rows_n, cols=cols_n,
                       origin_x=c0 * ts, origin_y=r0 * ts)


def _growth(info_window, spec: W.TiledSpec):
    """Tiles to add on each side when the window touched the map's edge (a quarter more)."""
    r, c = int(info_window[0]), int(info_window[1])
    add_r = max(spec.rows // 4, spec.win_rows)
    add_c = max(spec.cols // 4, spec.win_cols)
    return (add_r if r <= 0 else 0, add_r if r >= spec.rows - spec.win_rows else 0,
            add_c if c <= 0 else 0, add_c if c >= spec.cols - spec.win_cols else 0)


def map_log(log: RecordedLog, options: MapOptions | None = None, progress=None,
            params=None) -> LogMapResult:
    """Map a recorded log with the windowed filter (module docstring).

    Args:
        log: the recorded log.
        options: see :class:`~experiments.recorded.options.MapOptions` (default: its
            defaults).
        progress: optional ``progress(n)`` called with the number of scans just done.
        params: a :class:`~jaxslam.spec.Params` overriding the model numbers of ``options``
            (e.g. from ``jaxslam calibrate``); its ``motion_noise`` must be the odometry alphas.

    Returns:
        A :class:`LogMapResult`.
    """
    options = MapOptions() if options is None else options
    options.check()
    if options.max_scans is not None and options.max_scans < log.n_scans:
        log = _truncate(log, options.max_scans)
    r_max = float(min(options.r_max, log.max_range))
    if params is None:
        params = default_params(
            p_d=options.p_d, clutter_rate=options.clutter_rate, sigma_r=options.sigma_r,
            sigma_b=options.sigma_b, motion_noise=tuple(options.alphas),
            logodds_clamp=options.logodds_clamp, resample_threshold=options.resample_threshold)
    spec = _specs(log, options, r_max)
    chosen = select_scans(log, options.linear_update, options.angular_update,
                          options.temporal_update)
    ranges, bearings, mask, reach, blockable = scan_arrays(log, chosen, r_max,
                                                           options.beam_stride)
    incs = np.zeros((len(chosen), 3), np.float32)
    incs[1:] = relative_odometry(log.odom[chosen[:-1]], log.odom[chosen[1:]])
    t0 = time.perf_counter()
    l0 = math.log(options.prior_occupancy / (1.0 - options.prior_occupancy))
    state = W.init_tiled(spec, robot_pose=log.odom[0], prior_logodds=l0)
    step = W.make_windowed_step(spec)
    compiles = 1
    key = jax.random.PRNGKey(options.seed)
    keys = np.asarray(jax.random.split(key, len(chosen)))  # host arrays: no dispatch per step
    k = len(chosen)
    before = np.zeros((k, spec.filter.n_particles, 3), np.float32)
    ancestors = np.zeros((k, spec.filter.n_particles), np.int32)
    ess = np.zeros((k,), np.float32)
    resampled = np.zeros((k,), bool)
    mean_laser = np.zeros((k, 3), np.float64)
    first_step = 0.0
    done = 0
    for i in range(k):
        state, info = step(keys[i], state, incs[i], Scan(ranges[i], bearings[i], mask[i]),
                           Beams(reach[i], blockable[i]), params)
        # One transfer (and one wait) for everything the host keeps of the step.
        (before[i], ancestors[i], ess[i], resampled[i], lw, poses, clamped, window,
         free) = jax.device_get((info.poses, info.ancestors, info.step.ess,
                                 info.step.resampled, state.log_weights, state.poses,
                                 info.clamped, info.window, info.free_slots))
        mean_laser[i] = _weighted_mean(np.asarray(poses, np.float64),
                                       np.asarray(lw, np.float64))
        if i == 0:
            first_step = time.perf_counter() - t0
        grow = _growth(window, spec) if bool(clamped) else (0, 0, 0, 0)
        if int(free) < spec.slots_per_step() or any(grow):
            state, spec = W.grow(state, spec, *grow)
            step = W.make_windowed_step(spec)
            compiles += 1
        if progress is not None:
            n_next = chosen[i + 1] if i + 1 < k else log.n_scans
            progress(int(n_next - done))
            done = int(n_next)
    wall = time.perf_counter() - t0
    lw = np.asarray(state.log_weights, np.float64)
    best = int(np.argmax(lw))
    if options.trajectory == "best":
        laser_path = _backtrack(before, ancestors, best)
    else:
        laser_path = mean_laser
    mount = log.laser_pose
    step_poses = laser_to_robot(laser_path, mount)
    robot_poses = carry_forward(log.odom, chosen, step_poses)
    integrated = np.zeros((log.n_scans,), bool)
    integrated[chosen] = True
    prob_full = W.assemble(state, spec)
    best_full = 1.0 / (1.0 + np.exp(-W.assemble(state, spec, particle=best).astype(np.float64)))
    known = (np.asarray(state.table) > 0).any(axis=0)
    prob, best_prob, origin = _crop(prob_full, best_full, known, spec, options.prior_occupancy)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return LogMapResult(log=log, options=options, robot_poses=robot_poses,
                        integrated=integrated, step_poses=step_poses,
                        mean_poses=laser_to_robot(mean_laser, mount), ess=ess,
                        resampled=resampled, prob=prob, best_prob=best_prob, origin=origin,
                        wall_time_s=wall, first_step_s=first_step, compiles=compiles,
                        peak_rss_mib=rss)


def _truncate(log: RecordedLog, n: int) -> RecordedLog:
    return dataclasses.replace(log, times=log.times[:n], ranges=log.ranges[:n],
                               no_return=log.no_return[:n], odom=log.odom[:n])


def _weighted_mean(poses, lw):
    w = np.exp(lw - lw.max())
    w /= w.sum()
    return np.array([np.sum(w * poses[:, 0]), np.sum(w * poses[:, 1]),
                     math.atan2(np.sum(w * np.sin(poses[:, 2])), np.sum(w * np.cos(poses[:, 2])))])


def _backtrack(before, ancestors, final: int) -> np.ndarray:
    """The laser path of final particle ``final`` through the resampling ancestry, ``(K, 3)``."""
    k = before.shape[0]
    path = np.zeros((k, 3), np.float64)
    m = int(ancestors[k - 1, final])
    for i in range(k - 1, -1, -1):
        path[i] = before[i, m]
        if i > 0:
            m = int(ancestors[i - 1, m])
    return path


def _crop(prob_full, best_full, known_tiles, spec: W.TiledSpec, prior: float):
    """Crop to the tiles any particle has visited; NaN where a cell was never observed."""
    t = spec.tile
    rows = np.nonzero(known_tiles.any(axis=1))[0]
    cols = np.nonzero(known_tiles.any(axis=0))[0]
    if rows.size == 0:
        rows = cols = np.array([0])
    r0, r1 = rows[0] * t, (rows[-1] + 1) * t
    c0, c1 = cols[0] * t, (cols[-1] + 1) * t
    p = prob_full[r0:r1, c0:c1].astype(np.float64)
    b = best_full[r0:r1, c0:c1]
    unknown = np.abs(p - prior) < 1e-6
    p = np.where(unknown, np.nan, p)
    b = np.where(np.abs(b - prior) < 1e-6, np.nan, b)
    origin = (spec.origin_x + c0 * spec.resolution, spec.origin_y + r0 * spec.resolution)
    return p, b, origin
