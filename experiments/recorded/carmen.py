"""Read CARMEN logs (plain, ``.gz``, ``.xz`` or ``.bz2``, detected by content).

Lines end with ``ipc_timestamp ipc_hostname logger_timestamp``; the scan time is the
``ipc_timestamp``. Read:

* ``FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta ...`` (``RLASER`` for the rear
  laser): no angles in the line; by CARMEN's convention a sweep of ``flaser_fov`` (180 deg)
  starting at ``-fov / 2``, beam ``i`` at ``-fov/2 + i fov/n`` for an even ``n`` (180 beams:
  -90 .. 89 deg) and ``-fov/2 + i fov/(n-1)`` for an odd one (181 beams: -90 .. 90 deg). The
  odometry at the scan is the ``odom_*`` triple. The laser sits at
  ``PARAM robot_frontlaser_offset`` (``_side_offset``, ``_angular_offset``; rear:
  ``robot_rearlaser_*``, facing backwards) on the robot. The line carries no maximum range:
  readings at or beyond ``max_range`` (default 80 m, below the SICK "no return" codes 81.83
  and 81.91) are no returns.
* ``ROBOTLASER1 laser_type start_angle fov angular_res max_range accuracy remission_mode n
  r_1 .. r_n m rem_1 .. rem_m laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv
  forward_safety_dist side_safety_dist turn_axis ...`` (``ROBOTLASER2`` the rear one): its
  own angles (beam ``i`` at ``start_angle + i angular_res``), maximum range and laser pose
  (``robot^-1 (+) laser``); the robot triple is the odometry.
* ``ODOM x y theta tv rv accel ...``: the odometry stream.

``ROBOTLASER1`` lines are preferred over ``FLASER`` lines when a log has both. Other message
types (``PARAM`` names not listed, ``TRUEPOS``, ``SYNC``, ``NMEA-GGA``, ...) are ignored;
``#`` lines are comments.

Errors (:class:`experiments.errors.UserError`, one line naming the file and line number): an
empty log, a log without scans, a line with the wrong number of fields (truncated), a field
that is not a number, a NaN or negative range, a scan whose beam geometry differs from the
first scan's, a step back in time of more than ``max_backstep`` seconds. With
``skip_malformed=True`` a malformed line is skipped and counted in the log's warnings instead.
Smaller steps back in time (Intel has 631) are kept in file order and counted.
"""

from __future__ import annotations

import bz2
import gzip
import io
import lzma
import math
from pathlib import Path

import numpy as np

from experiments.errors import UserError
from experiments.recorded.log import RecordedLog, check_times
from jaxslam import se2_np

__all__ = ["flaser_bearings", "is_compressed", "open_text", "read_carmen", "write_carmen"]

_MAGIC = {b"\x1f\x8b": "gzip", b"\xfd7zXZ\x00": "xz", b"BZh": "bz2"}


def is_compressed(head: bytes) -> str | None:
    """``"gzip"``, ``"xz"``, ``"bz2"`` or ``None`` for the first bytes of a file."""
    for magic, name in _MAGIC.items():
        if head.startswith(magic):
            return name
    return None


def open_text(path) -> io.TextIOBase:
    """Open a text file, decompressing gzip, xz or bzip2 transparently (by content).

    Raises:
        UserError: a missing or unreadable file.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: log file not found")
    try:
        with open(path, "rb") as f:
            head = f.read(6)
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror})") from None
    kind = is_compressed(head)
    opener = {"gzip": gzip.open, "xz": lzma.open, "bz2": bz2.open}.get(kind, open)
    return opener(path, "rt", encoding="ascii", errors="strict", newline=None)


def flaser_bearings(n: int, fov: float = math.pi) -> np.ndarray:
    """Bearings of an ``n``-beam FLASER sweep of ``fov`` radians (module docstring), ``(n,)``."""
    step = fov / n if n % 2 == 0 else fov / max(n - 1, 1)
    return -0.5 * fov + step * np.arange(n, dtype=np.float64)


class _Malformed(Exception):
    pass


def _floats(tok, lo, hi, what):
    try:
        return np.array(tok[lo:hi], dtype=np.float64)
    except ValueError:
        for k in range(lo, hi):
            try:
                float(tok[k])
            except ValueError:
                raise _Malformed(f"{what}: field {k} {tok[k]!r} is not a number") from None
        raise


def _int(tok, k, what, name):
    try:
        v = int(tok[k])
    except (ValueError, IndexError):
        got = tok[k] if k < len(tok) else "nothing"
        raise _Malformed(f"{what}: {name} (field {k}) must be an integer, got {got!r}") from None
    if v <= 0:
        raise _Malformed(f"{what}: {name} (field {k}) must be positive, got {v}")
    return v


def _need(tok, n, what, tail=3):
    """Check the field count: ``n`` fields before the ``tail`` trailing time/host fields."""
    # The logger timestamp is missing in some old logs; accept n + tail - 1 fields too.
    if len(tok) not in (n + tail, n + tail - 1):
        raise _Malformed(f"{what} line has {len(tok)} fields, expected {n + tail} "
                         f"({'truncated' if len(tok) < n + tail - 1 else 'extra fields'}?)")


def _check_ranges(r, what):
    if np.any(np.isnan(r)):
        raise _Malformed(f"{what}: range {int(np.argmax(np.isnan(r))) + 1} is NaN")
    if np.any(r < 0):
        raise _Malformed(f"{what}: range {int(np.argmax(r < 0)) + 1} is negative ({r[r < 0][0]})")
    if np.any(np.isinf(r)):
        raise _Malformed(f"{what}: range {int(np.argmax(np.isinf(r))) + 1} is infinite")


def read_carmen(path, *, laser: str = "front", max_range: float | None = None,
                min_range: float = 0.0, flaser_fov: float = math.pi,
                skip_malformed: bool = False, max_backstep: float = 1.0) -> RecordedLog:
    """Read a CARMEN log into a :class:`~experiments.recorded.log.RecordedLog`.

    Args:
        path: the log (plain or compressed).
        laser: ``"front"`` (``FLASER`` / ``ROBOTLASER1``) or ``"rear"`` (``RLASER`` /
            ``ROBOTLASER2``).
        max_range: readings at or beyond it are no returns (m). Default: the
            ``ROBOTLASER`` lines' own maximum range, 80 for ``FLASER``/``RLASER``.
        min_range: readings at or below it are no returns (m).
        flaser_fov: field of view of ``FLASER``/``RLASER`` lines (rad).
        skip_malformed: skip (and count) a malformed line instead of failing on it.
        max_backstep: the largest step back in scan time tolerated (s; counted).

    Returns:
        The log.

    Raises:
        UserError: see the module docstring.
    """
    if laser not in ("front", "rear"):
        raise UserError(f"laser must be 'front' or 'rear', got {laser!r}")
    if max_range is not None and not (max_range > min_range):
        raise UserError(f"max_range ({max_range}) must exceed min_range ({min_range})")
    if not (0 < flaser_fov <= 2 * math.pi):
        raise UserError(f"the FLASER field of view must be in (0, 360] deg, got "
                        f"{math.degrees(flaser_fov)}")
    path = Path(path)
    flaser_tag = "FLASER" if laser == "front" else "RLASER"
    robot_tag = "ROBOTLASER1" if laser == "front" else "ROBOTLASER2"
    prefix = "robot_frontlaser" if laser == "front" else "robot_rearlaser"
    params: dict[str, str] = {}
    scans = {flaser_tag: [], robot_tag: []}  # (lineno, time, ranges, odom, extra)
    odom_t, odom_p = [], []
    skipped: list[str] = []
    n_lines = 0
    try:
        with open_text(path) as f:
            for lineno, line in enumerate(f, start=1):
                n_lines = lineno
                tok = line.split()
                if not tok or tok[0].startswith("#"):
                    continue
                kind = tok[0]
                where = f"{path}: line {lineno}"
                try:
                    if kind == flaser_tag:
                        n = _int(tok, 1, kind, "the number of readings")
                        _need(tok, 2 + n + 6, kind)
                        r = _floats(tok, 2, 2 + n, kind)
                        _check_ranges(r, kind)
                        tail = _floats(tok, 2 + n, 2 + n + 7, kind)
                        scans[kind].append((lineno, tail[6], r, tail[3:6], None))
                    elif kind == robot_tag:
                        n = _int(tok, 8, kind, "the number of readings")
                        if len(tok) < 9 + n + 1:
                            raise _Malformed(f"{kind} line has {len(tok)} fields, too few for "
                                             f"{n} readings (truncated?)")
                        m = int(tok[9 + n]) if tok[9 + n].isdigit() else -1
                        if m < 0:
                            raise _Malformed(f"{kind}: the number of remission values (field "
                                             f"{9 + n}) must be an integer >= 0, got "
                                             f"{tok[9 + n]!r}")
                        lo = 10 + n + m
                        _need(tok, lo + 11, kind)
                        head = _floats(tok, 2, 7, kind)
                        r = _floats(tok, 9, 9 + n, kind)
                        _check_ranges(r, kind)
                        tail = _floats(tok, lo, lo + 12, kind)
                        if not np.all(np.isfinite(head)) or head[2] <= 0 or head[3] <= 0:
                            raise _Malformed(f"{kind}: bad geometry start {head[0]}, fov "
                                             f"{head[1]}, resolution {head[2]}, max range "
                                             f"{head[3]}")
                        laser_in_robot = se2_np.between(tail[3:6], tail[0:3])
                        scans[kind].append((lineno, tail[11], r, tail[3:6],
                                            (head[0], head[2], head[3], laser_in_robot)))
                    elif kind == "ODOM":
                        _need(tok, 7, kind)
                        v = _floats(tok, 1, 8, kind)
                        odom_t.append(v[6])
                        odom_p.append(v[0:3])
                    elif kind == "PARAM" and len(tok) >= 3:
                        params[tok[1]] = tok[2]
                except _Malformed as exc:
                    if not skip_malformed:
                        raise UserError(f"{where}: {exc}") from None
                    skipped.append(f"line {lineno}: {exc}")
    except UnicodeDecodeError as exc:
        raise UserError(f"{path}: not a text log (byte {exc.start} of a line is not ASCII)") \
            from None
    except (OSError, EOFError, lzma.LZMAError) as exc:
        raise UserError(f"{path}: cannot read the log ({exc})") from None
    if n_lines == 0:
        raise UserError(f"{path}: empty log")
    warnings = []
    if skipped:
        warnings.append(f"skipped {len(skipped)} malformed line(s), first: {skipped[0]}")
    kind = robot_tag if scans[robot_tag] else flaser_tag
    rows = scans[kind]
    if not rows:
        raise UserError(f"{path}: no laser scans ({flaser_tag} or {robot_tag} lines)")
    if scans[robot_tag] and scans[flaser_tag]:
        warnings.append(f"{len(scans[flaser_tag])} {flaser_tag} lines ignored: the "
                        f"{robot_tag} lines are read")
    n_b = rows[0][2].shape[0]
    for lineno, _, r, _, _ in rows:
        if r.shape[0] != n_b:
            raise UserError(f"{path}: line {lineno}: {kind} has {r.shape[0]} readings, the "
                            f"first scan {n_b}: one laser geometry per log")
    where = [f"{path}: line {row[0]}" for row in rows]
    times = np.array([row[1] for row in rows])
    n_back = check_times(times, where, max_backstep)
    if n_back:
        warnings.append(f"{n_back} scan time(s) earlier than the scan before (at most "
                        f"{max_backstep:g} s back): kept in file order")
    ranges = np.stack([row[2] for row in rows])
    odom = np.stack([row[3] for row in rows])
    if kind == robot_tag:
        start, res, line_max, _pose0 = rows[0][4]
        for lineno, _, _, _, (s, a, _, lp) in rows:
            if abs(s - start) > 1e-6 or abs(a - res) > 1e-9:
                raise UserError(f"{path}: line {lineno}: {kind} beam angles (start {s}, "
                                f"resolution {a}) differ from the first scan's: one laser "
                                f"geometry per log")
        laser_poses = np.stack([row[4][3] for row in rows])
        spread = np.max(np.abs(laser_poses - np.median(laser_poses, axis=0)), axis=0)
        if spread[0] > 0.01 or spread[1] > 0.01 or spread[2] > 0.01:
            warnings.append(f"the laser pose on the robot varies by up to {spread[0]:.3f} m, "
                            f"{spread[1]:.3f} m, {math.degrees(spread[2]):.2f} deg: its median "
                            f"is used")
        laser_pose = np.median(laser_poses, axis=0)
        bearings = start + res * np.arange(n_b, dtype=np.float64)
        mr = float(line_max) if max_range is None else float(max_range)
    else:
        try:
            fwd = float(params.get(f"{prefix}_offset", 0.0))
            side = float(params.get(f"{prefix}_side_offset", 0.0))
            ang = float(params.get(f"{prefix}_angular_offset", 0.0))
        except ValueError:
            raise UserError(f"{path}: PARAM {prefix}_offset (or _side_offset, _angular_offset) "
                            f"is not a number") from None
        if not all(math.isfinite(v) for v in (fwd, side, ang)):
            raise UserError(f"{path}: PARAM {prefix}_* offsets must be finite")
        laser_pose = np.array([fwd, side, ang]) if laser == "front" else \
            np.array([-fwd, -side, se2_np.wrap_angle(math.pi + ang)])
        bearings = flaser_bearings(n_b, flaser_fov)
        mr = 80.0 if max_range is None else float(max_range)
    if odom_t:
        ot = np.asarray(odom_t)
        op = np.stack(odom_p)
        owhere = [f"{path}: ODOM {i + 1}" for i in range(len(ot))]
        check_times(ot, owhere, max_backstep, what="odometry")
    else:
        ot, op = np.zeros((0,)), np.zeros((0, 3))
    bad = ~np.all(np.isfinite(odom), axis=1)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise UserError(f"{where[i]}: the scan's odometry pose is not finite")
    return RecordedLog(
        source=str(path), format="carmen", times=times,
        ranges=ranges.astype(np.float32),
        no_return=(ranges >= mr) | (ranges <= min_range),
        bearings=bearings, max_range=mr, min_range=float(min_range), odom=odom,
        odom_times=ot, odom_poses=op, laser_pose=laser_pose.astype(np.float64),
        scan_kind=kind, warnings=tuple(warnings))


def write_carmen(path, log: RecordedLog, robot_poses: np.ndarray, hostname: str = "jaxslam",
                 comment: str = "") -> Path:
    """Write a CARMEN log of the scans with corrected robot poses.

    A log whose scans were ``FLASER``/``RLASER`` lines is written as such lines (``x y theta``
    the corrected robot pose, ``odom_*`` the log's odometry); any other as ``ROBOTLASER1``
    lines with their own angles and maximum range (the laser pose is the corrected robot pose
    carried to the laser by the mounting pose; the robot triple is the corrected pose). The
    ``PARAM robot_frontlaser_*`` lines give the mounting pose. Times are the log's; no-return
    readings are written at ``max_range`` or beyond, so the file reads back the same.

    Args:
        path: output file.
        log: the recorded log.
        robot_poses: ``(N, 3)`` corrected robot pose at each scan.
        hostname: the ``ipc_hostname`` field.
        comment: optional comment lines at the top.

    Returns:
        The path written.
    """
    poses = np.asarray(robot_poses, np.float64)
    if poses.shape != (log.n_scans, 3):
        raise ValueError(f"need ({log.n_scans}, 3) robot poses, got {poses.shape}")
    path = Path(path)
    t0 = float(np.min(log.times))
    ranges = np.where(log.no_return, np.maximum(log.ranges, log.max_range), log.ranges)
    lp = log.laser_pose
    flaser = log.scan_kind in ("FLASER", "RLASER")
    res = log.beam_spacing
    lines = [f"# {c}" for c in comment.splitlines()] if comment else []
    if flaser:
        lines.append(f"# {log.scan_kind} num_readings [range_readings] x y theta odom_x "
                     "odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp")
        pre = "robot_frontlaser" if log.scan_kind == "FLASER" else "robot_rearlaser"
        off = lp if log.scan_kind == "FLASER" else np.array(
            [-lp[0], -lp[1], se2_np.wrap_angle(lp[2] - math.pi)])
        for name, v in (("offset", off[0]), ("side_offset", off[1]),
                        ("angular_offset", off[2])):
            lines.append(f"PARAM {pre}_{name} {v:.6f} {hostname} 0")
    else:
        lines.append("# ROBOTLASER1 laser_type start_angle fov angular_res max_range accuracy "
                     "remission_mode num_readings [range_readings] num_remissions laser_x "
                     "laser_y laser_theta robot_x robot_y robot_theta tv rv "
                     "forward_safety_dist side_safety_dist turn_axis ipc_timestamp "
                     "ipc_hostname logger_timestamp")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
        for k in range(log.n_scans):
            rs = " ".join(f"{v:.3f}" for v in ranges[k])
            p = poses[k]
            stamp = f"{log.times[k]:.6f} {hostname} {log.times[k] - t0:.6f}"
            if flaser:
                o = log.odom[k]
                f.write(f"{log.scan_kind} {log.n_beams} {rs} {p[0]:.6f} {p[1]:.6f} "
                        f"{p[2]:.6f} {o[0]:.6f} {o[1]:.6f} {o[2]:.6f} {stamp}\n")
            else:
                lz = se2_np.compose(p, lp)
                f.write(f"ROBOTLASER1 0 {log.bearings[0]:.9f} {log.fov:.9f} {res:.9f} "
                        f"{log.max_range:g} 0.01 0 {log.n_beams} {rs} 0 {lz[0]:.6f} "
                        f"{lz[1]:.6f} {lz[2]:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} 0 0 0 0 "
                        f"1000000 {stamp}\n")
    return path
