"""The calibration problem of a recorded log (CARMEN or bag): a segment's scans, odometry, grid.

``jaxslam calibrate --log FILE`` on a recorded log fits the RFS sensor (``P_d``, ``lambda``,
``sigma_r``, ``sigma_b``) and the odometry model's alphas on a segment of it, with each
particle building its map as the segment goes (:mod:`jaxslam.laplace_replay`,
``ReplaySpec(build_map=True)``). This module turns the log into that replay's input:

* the segment: the first ``max_scans`` scans of the log, or those whose times lie in
  ``[t0, t1]`` seconds after the first scan;
* the scans to integrate in it: every ``linear_update`` m or ``angular_update`` rad of
  odometry (:func:`experiments.recorded.run.select_scans`, as ``jaxslam map --log``);
* the scans as :class:`~jaxslam.spec.Scan` rows (returns at or beyond ``r_max`` and the log's
  no-returns masked out: :func:`experiments.recorded.run.scan_arrays`), the controls the
  odometry increments between them (the first zero), the sensor's beams and mount from the
  log;
* a grid covering the segment's odometry plus ``r_max`` and a margin, in the odometry frame
  (the particles start at the first scan's odometry pose).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from experiments.errors import UserError
from experiments.recorded.log import RecordedLog, relative_odometry
from experiments.recorded.run import scan_arrays, select_scans
from jaxslam.laplace_replay import ReplaySpec
from jaxslam.spec import GridSpec, Scan, SensorSpec

__all__ = ["LogProblem", "log_problem", "segment_indices"]


@dataclasses.dataclass(frozen=True, eq=False)
class LogProblem:
    """A recorded log's segment as the replay's input.

    Attributes:
        spec: the replay spec (grid, sensor, mount, odometry model, built maps).
        controls: ``(K, 3)`` float32 odometry increments, the first zero.
        scans: :class:`Scan` of ``(K, B')``.
        init_pose: ``(3,)`` the first integrated scan's odometry pose.
        scan_indices: ``(K,)`` the integrated scans' indices in the log.
        segment: ``(first, last)`` indices of the segment's scans in the log.
    """

    spec: ReplaySpec
    controls: jnp.ndarray
    scans: Scan
    init_pose: jnp.ndarray
    scan_indices: np.ndarray
    segment: tuple[int, int]


def segment_indices(log: RecordedLog, max_scans: int | None = None,
                    time_range: tuple[float, float] | None = None) -> np.ndarray:
    """Indices of the segment's scans: the first ``max_scans``, or those in ``time_range``
    (seconds after the first scan). UserError when the segment is empty or too short."""
    n = log.n_scans
    idx = np.arange(n)
    if time_range is not None:
        t0, t1 = time_range
        if not (math.isfinite(t0) and math.isfinite(t1) and 0 <= t0 < t1):
            raise UserError(f"--time-range: expected 0 <= T0 < T1 seconds, got {t0}:{t1}")
        rel = np.asarray(log.times, np.float64) - float(log.times[0])
        idx = idx[(rel >= t0) & (rel <= t1)]
        if idx.size == 0:
            raise UserError(f"--time-range {t0:g}:{t1:g}: no scan of {log.source} lies in it "
                            f"(the log spans {rel[-1]:.1f} s)")
    if max_scans is not None:
        if max_scans > idx.size:
            raise UserError(f"--max-scans {max_scans}: the log (segment) has only {idx.size} "
                            f"scans")
        idx = idx[:max_scans]
    if idx.size < 2:
        raise UserError(f"{log.source}: a segment of {idx.size} scan cannot be calibrated on "
                        f"(at least 2)")
    return idx


def _sub_log(log: RecordedLog, idx: np.ndarray) -> RecordedLog:
    return dataclasses.replace(log, times=log.times[idx], ranges=log.ranges[idx],
                               no_return=log.no_return[idx], odom=log.odom[idx])


def log_problem(log: RecordedLog, particles: int, max_scans: int | None = None,
                time_range: tuple[float, float] | None = None, steps: int | None = None,
                linear_update: float = 0.2, angular_update: float = 0.1, r_max: float = 8.0,
                resolution: float = 0.05, beam_stride: int = 1, margin: float = 1.0,
                newton_scales: tuple[float, ...] = (32.0, 16.0, 8.0, 4.0, 2.0, 1.0, 1.0, 1.0)) -> LogProblem:
    """The replay's input for a segment of a recorded log (module docstring).

    Args:
        log: the recorded log.
        particles: S.
        max_scans, time_range: the segment (:func:`segment_indices`).
        steps: use only the first ``steps`` moves between integrated scans; UserError if the
            segment has fewer.
        linear_update, angular_update: integrate a scan after this much travel / turn.
        r_max: the range used (m), capped at the log's maximum range.
        resolution: cell side (m).
        beam_stride: every k-th beam.
        margin: the grid's margin beyond the odometry's extent plus ``r_max`` (m).
        newton_scales: the proposal's coarse-to-fine schedule.

    Returns:
        :class:`LogProblem`.
    """
    seg = segment_indices(log, max_scans, time_range)
    sub = _sub_log(log, seg)
    r_max = float(min(r_max, log.max_range))
    chosen = select_scans(sub, linear_update, angular_update)
    if steps is not None:
        if steps > len(chosen) - 1:
            raise UserError(f"--steps {steps}: the segment gives only {len(chosen) - 1} moves "
                            f"between integrated scans (every {linear_update:g} m or "
                            f"{angular_update:g} rad); ask for fewer or a longer segment")
        chosen = chosen[: steps + 1]
    if len(chosen) < 2:
        raise UserError(f"{log.source}: the segment's odometry never moves "
                        f"{linear_update:g} m or turns {angular_update:g} rad, so it has no "
                        f"move to calibrate on")
    ranges, bearings, mask, _, _ = scan_arrays(sub, chosen, r_max, beam_stride)
    cols = np.arange(0, log.n_beams, beam_stride)
    b = np.asarray(log.bearings[cols], np.float64)
    centre = 0.5 * (b[0] + b[-1])
    if len(b) > 1 and not np.allclose(np.diff(b), b[1] - b[0], atol=1e-6):
        raise UserError(f"{log.source}: the beams are not evenly spaced; the calibration's "
                        f"beam model needs them so")
    fov = float(b[-1] - b[0]) if len(b) > 1 else 1e-3
    full = fov + (b[1] - b[0] if len(b) > 1 else 0.0) >= 2 * math.pi - 1e-6
    sensor = SensorSpec(n_beams=len(b), r_max=r_max, fov=2 * math.pi if full else fov,
                        max_clutter=0)
    if full:
        raise UserError(f"{log.source}: a 360 deg laser is not supported by the calibration "
                        f"(its beam model takes a field of view under a full circle)")
    if not np.allclose(sensor.beam_bearings() + centre, b, atol=1e-5):
        raise UserError(f"{log.source}: a {math.degrees(fov):.0f} deg laser whose beams do not "
                        f"lie at evenly spaced bearings from {math.degrees(b[0]):.1f} deg to "
                        f"{math.degrees(b[-1]):.1f} deg is not supported by the calibration")
    # Bearings relative to the sensor's centre line; the mount turns by the centre.
    mount = np.asarray(log.laser_pose, np.float64).copy()
    mount[2] += centre
    bearings = (bearings - np.float32(centre)).astype(np.float32)
    odom = sub.odom[chosen]
    ext = r_max + margin
    x0, y0 = odom[:, :2].min(axis=0) - ext
    x1, y1 = odom[:, :2].max(axis=0) + ext
    grid = GridSpec(math.ceil((y1 - y0) / resolution), math.ceil((x1 - x0) / resolution),
                    resolution, float(x0), float(y0))
    incs = np.zeros((len(chosen), 3), np.float32)
    incs[1:] = relative_odometry(odom[:-1], odom[1:])
    spec = ReplaySpec(grid=grid, sensor=sensor, n_particles=particles, motion_model="odometry",
                      mount=tuple(float(v) for v in mount), build_map=True,
                      newton_scales=tuple(newton_scales))
    scans = Scan(jnp.asarray(ranges), jnp.asarray(bearings), jnp.asarray(mask))
    return LogProblem(spec=spec, controls=jnp.asarray(incs), scans=scans,
                      init_pose=jnp.asarray(odom[0], jnp.float32),
                      scan_indices=seg[chosen], segment=(int(seg[0]), int(seg[-1])))
