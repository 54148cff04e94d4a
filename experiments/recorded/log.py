"""One in-memory form for a recorded laser log (CARMEN, ROS 1 or ROS 2 bag).

Every reader (:mod:`experiments.recorded.carmen`, :mod:`experiments.recorded.bag`) returns a
:class:`RecordedLog`: ``N`` scans of one laser with ``B`` beams, each with its time, its ranges
and a no-return mask, the robot's odometry pose at each scan time, the raw odometry stream, and
the laser's mounting pose on the robot. Scans stay in the order of the file (a real log can
have a few time stamps out of order; the readers count them in :attr:`RecordedLog.warnings`).

Shapes:

==================  =========  =======  ====================================================
field               shape      dtype    meaning
==================  =========  =======  ====================================================
``times``           (N,)       float64  scan time stamps (s), as written in the log
``ranges``          (N, B)     float32  raw ranges (m); meaningful only where not no-return
``no_return``       (N, B)     bool     readings at or beyond ``max_range`` (or not above
                                        ``min_range``): missed detections, never returns
``bearings``        (B,)       float64  beam bearings in the laser frame (rad, counter-
                                        clockwise, 0 straight ahead)
``odom``            (N, 3)     float64  the robot's odometry pose ``[x, y, theta]`` at each
                                        scan time (odometry frame)
``odom_times``      (K,)       float64  the raw odometry stream's times (may be empty)
``odom_poses``      (K, 3)     float64  its poses
``laser_pose``      (3,)       float64  the laser's pose in the robot frame
==================  =========  =======  ====================================================
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from experiments.errors import UserError
from jaxslam import se2_np

__all__ = [
    "RecordedLog",
    "check_times",
    "laser_to_robot",
    "relative_odometry",
    "robot_to_laser",
]


@dataclasses.dataclass(frozen=True, eq=False)
class RecordedLog:
    """A recorded laser log (see the module docstring for the arrays).

    Attributes:
        source: the file it was read from.
        format: ``"carmen"``, ``"ros1"`` or ``"ros2"``.
        times: ``(N,)`` scan times (s).
        ranges: ``(N, B)`` float32 ranges (m).
        no_return: ``(N, B)`` bool, the readings that are no returns.
        bearings: ``(B,)`` beam bearings in the laser frame (rad).
        max_range: the laser's maximum range (m); readings at or beyond it are no returns.
        min_range: readings at or below it are no returns (m).
        odom: ``(N, 3)`` the robot's odometry pose at each scan time.
        odom_times: ``(K,)`` times of the odometry stream.
        odom_poses: ``(K, 3)`` its poses.
        laser_pose: ``(3,)`` the laser's mounting pose in the robot frame.
        scan_kind: what the scans were in the file (``"FLASER"``, ``"ROBOTLASER1"``,
            ``"sensor_msgs/msg/LaserScan"``).
        warnings: imperfections of the file that were tolerated, one line each (counted).
    """

    source: str
    format: str
    times: np.ndarray
    ranges: np.ndarray
    no_return: np.ndarray
    bearings: np.ndarray
    max_range: float
    min_range: float
    odom: np.ndarray
    odom_times: np.ndarray
    odom_poses: np.ndarray
    laser_pose: np.ndarray
    scan_kind: str = ""
    warnings: tuple[str, ...] = ()

    def __post_init__(self):
        n, b = np.shape(self.ranges) if np.ndim(self.ranges) == 2 else (0, 0)
        if n == 0 or b == 0:
            raise UserError(f"{self.source}: no laser scans")
        checks = [
            ("times", self.times, (n,)),
            ("no_return", self.no_return, (n, b)),
            ("bearings", self.bearings, (b,)),
            ("odom", self.odom, (n, 3)),
            ("laser_pose", self.laser_pose, (3,)),
        ]
        for name, arr, shape in checks:
            if np.shape(arr) != shape:
                raise ValueError(f"RecordedLog.{name} must have shape {shape}, "
                                 f"got {np.shape(arr)}")
        if np.shape(self.odom_poses) != (np.shape(self.odom_times)[0], 3):
            raise ValueError("RecordedLog.odom_poses must be (K, 3) beside odom_times (K,)")
        if not (self.max_range > self.min_range >= 0.0):
            raise ValueError(f"need max_range > min_range >= 0, got {self.max_range}, "
                             f"{self.min_range}")

    @property
    def n_scans(self) -> int:
        """N."""
        return int(self.times.shape[0])

    @property
    def n_beams(self) -> int:
        """B."""
        return int(self.bearings.shape[0])

    @property
    def fov(self) -> float:
        """Field of view (rad): the bearings' span plus one beam spacing."""
        return float(self.bearings[-1] - self.bearings[0] + self.beam_spacing)

    @property
    def beam_spacing(self) -> float:
        """The mean angle between neighbouring beams (rad); 2 pi for a single beam."""
        if self.n_beams == 1:
            return 2.0 * math.pi
        return float((self.bearings[-1] - self.bearings[0]) / (self.n_beams - 1))

    @property
    def duration(self) -> float:
        """Time from the first to the last scan (s)."""
        return float(np.max(self.times) - np.min(self.times))

    def returns_mask(self, r_max: float | None = None) -> np.ndarray:
        """``(N, B)`` bool: the readings that are returns, optionally only those below ``r_max``."""
        ok = ~self.no_return
        if r_max is not None:
            ok &= self.ranges < r_max
        return ok

    def summary(self) -> str:
        """One line: scans, beams, field of view, duration, odometry path length."""
        d = np.diff(self.odom[:, :2], axis=0)
        path = float(np.sum(np.hypot(d[:, 0], d[:, 1])))
        return (f"{self.n_scans} scans of {self.n_beams} beams over "
                f"{math.degrees(self.fov):.1f} deg (max range {self.max_range:g} m), "
                f"{self.duration:.1f} s, odometry path {path:.1f} m")


def check_times(times: np.ndarray, where, max_backstep: float, what: str = "scan"):
    """Check that time stamps are finite and (nearly) in order.

    A stamp a little earlier than the one before it (up to ``max_backstep`` seconds: a real
    logger's jitter) is tolerated and counted; a larger step back is an error.

    Args:
        times: ``(N,)`` time stamps in file order.
        where: ``(N,)`` what to name in a message for each stamp (e.g. ``"line 17"``).
        max_backstep: the largest step back in time that is tolerated (s).
        what: the kind of record, for the messages.

    Returns:
        The number of stamps earlier than their predecessor.

    Raises:
        UserError: a non-finite stamp or a step back larger than ``max_backstep``.
    """
    t = np.asarray(times, np.float64)
    bad = ~np.isfinite(t)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise UserError(f"{where[i]}: {what} time is not finite ({t[i]})")
    if t.shape[0] < 2:
        return 0
    d = np.diff(t)
    back = d < 0
    big = d < -max_backstep
    if np.any(big):
        i = int(np.argmax(big)) + 1
        raise UserError(f"{where[i]}: {what} times are not monotonic: {t[i]:.6f} is "
                        f"{-d[i - 1]:.3f} s earlier than the {what} before it (more than "
                        f"{max_backstep:g} s)")
    return int(np.sum(back))


def relative_odometry(odom_from: np.ndarray, odom_to: np.ndarray) -> np.ndarray:
    """The odometry increment ``odom_from^-1 (+) odom_to`` (float64), ``(..., 3)``."""
    return se2_np.between(odom_from, odom_to)


def robot_to_laser(robot_poses: np.ndarray, laser_pose: np.ndarray) -> np.ndarray:
    """Laser poses ``robot (+) laser_pose`` of robot poses, ``(..., 3)`` float64."""
    return se2_np.compose(robot_poses, laser_pose)


def laser_to_robot(laser_poses: np.ndarray, laser_pose: np.ndarray) -> np.ndarray:
    """Robot poses ``laser (+) laser_pose^-1`` of laser poses, ``(..., 3)`` float64."""
    return se2_np.compose(laser_poses, se2_np.inverse(laser_pose))
