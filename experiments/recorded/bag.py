"""Read ROS 1 and ROS 2 bags (``rosbags``, no ROS install) into a recorded log.

Scans are ``sensor_msgs/LaserScan`` messages of one topic (``scan_topic``; default the bag's
only LaserScan topic), in the order the bag was written, timed by their header stamps. A
reading is a no return
when it is not finite (REP 117: ``+inf`` no return, ``-inf`` too close), at or above the
message's ``range_max`` (or ``max_range``), or below ``range_min`` or not above 0. A NaN
reading is an error unless ``nan_as_no_return`` (REP 117 calls it an invalid measurement).

The odometry is ``nav_msgs/Odometry`` (``odom_topic``; default the only Odometry topic) or,
with ``odom_topic="/tf"`` or where the bag has no Odometry topic, the ``/tf`` transforms from
``odom_frame`` to ``base_frame`` (defaults: the first transform whose child is
``base_footprint`` or ``base_link``). Its poses are interpolated at the scan stamps (linear in
x, y and the unwrapped heading); a scan more than ``max_odom_gap`` seconds outside the
odometry's time span is an error.

**Order.** rosbags yields a bag's messages sorted by their record (receive) time. A recorder
writes them as they arrive, so that order is the write order, and stamps that step back in it
are sensor jitter. A bag converted from another log may have had its record times set to the
header stamps, and then sorting by them reorders the messages: the Intel bag's 631 scans and
602 odometry messages stamped later than the ones written after them come out of place, and
the odometry interpolated at those stamps has a 593 m path against the log's 508 m
(docs/decisions.md, "Recorded logs"). So the messages are read in the bag's write order (a
ROS 1 bag's chunk positions and offsets; a ROS 2 bag's record times, its write order) and,
where the scan or odometry stamps step back in that order, they are not used to match the
two: each scan takes the odometry pose written last before it (what a CARMEN logger writes
into its ``FLASER`` lines), with a counted warning. With stamps in order the odometry is
interpolated at the scan stamps as above.

The laser's mounting pose is the transform from the base frame to the scans' ``frame_id``,
chained through ``/tf_static`` (and constant ``/tf``) transforms; identity when the scans are
in the base frame; ``laser_pose`` overrides it.

A bag compressed as a whole (``.bag.xz``, ``.bag.gz``) is unpacked into a temporary folder
first. Every problem is a one-line :class:`experiments.errors.UserError`.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from experiments.errors import UserError
from experiments.recorded.log import RecordedLog, check_times
from jaxslam import se2_np

__all__ = ["LASERSCAN", "ODOMETRY", "TFMESSAGE", "read_bag"]

LASERSCAN = ("sensor_msgs/msg/LaserScan", "sensor_msgs/LaserScan")
ODOMETRY = ("nav_msgs/msg/Odometry", "nav_msgs/Odometry")
TFMESSAGE = ("tf2_msgs/msg/TFMessage", "tf2_msgs/TFMessage", "tf/tfMessage")


def _stamp(header) -> float:
    st = header.stamp
    return float(st.sec) + 1e-9 * float(st.nanosec)


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _pose2d(translation, rotation) -> np.ndarray:
    return np.array([translation.x, translation.y, _yaw(rotation)], np.float64)


def _unpacked(path: Path, tmp: Path) -> Path:
    """A compressed single-file bag unpacked into ``tmp``; other paths as they are."""
    from experiments.recorded.carmen import is_compressed

    if path.is_dir():
        return path
    with open(path, "rb") as f:
        kind = is_compressed(f.read(6))
    if kind is None:
        return path
    import bz2
    import gzip
    import lzma

    opener = {"gzip": gzip.open, "xz": lzma.open, "bz2": bz2.open}[kind]
    name = path.name
    for suffix in (".xz", ".gz", ".bz2"):
        name = name.removesuffix(suffix)
    out = tmp / (name if name.endswith(".bag") else name + ".bag")
    try:
        with opener(path, "rb") as src, open(out, "wb") as dst:
            shutil.copyfileobj(src, dst, 1 << 20)
    except (OSError, EOFError, lzma.LZMAError) as exc:
        raise UserError(f"{path}: cannot unpack the bag ({exc})") from None
    return out


def _interp_poses(t_query, t, poses):
    """Poses ``(K, 3)`` at sorted times ``t`` interpolated at ``t_query`` (heading unwrapped)."""
    th = np.unwrap(poses[:, 2])
    out = np.stack([np.interp(t_query, t, poses[:, 0]), np.interp(t_query, t, poses[:, 1]),
                    np.interp(t_query, t, th)], axis=1)
    out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return out


def _write_keys(connections):
    """The write positions of the messages ``reader.messages(connections=...)`` yields, in
    its order, or ``None`` where the bag's record times are its write order (ROS 2).

    A ROS 1 bag is read in record-time order from its index (``(time, chunk position,
    offset)`` entries merged over the connections); the same merge gives each message's chunk
    position and offset, which sort as the bag was written (one integer,
    ``position * 2^32 + offset``).
    """
    import heapq

    owners = {id(c.owner) for c in connections}
    owner = connections[0].owner if connections else None
    indexes = getattr(owner, "indexes", None)
    if len(owners) != 1 or not isinstance(indexes, dict):
        return None
    entries = heapq.merge(*[indexes[c.id] for c in connections])
    return ((int(e.chunk_pos) << 32) + int(e.offset) for e in entries)


def _chain(edges: dict, parent: str, child: str):
    """The transform ``parent -> child`` through ``edges[(p, c)]`` (either direction), or None."""
    adj = defaultdict(list)
    for (p, c), tf in edges.items():
        adj[p].append((c, tf))
        adj[c].append((p, se2_np.inverse(tf)))
    seen = {parent: np.zeros(3)}
    queue = [parent]
    while queue:
        f = queue.pop(0)
        for g, tf in adj[f]:
            if g not in seen:
                seen[g] = se2_np.compose(seen[f], tf)
                queue.append(g)
    return seen.get(child)


def read_bag(path, *, scan_topic: str | None = None, odom_topic: str | None = None,
             odom_frame: str | None = None, base_frame: str | None = None,
             laser_pose=None, max_range: float | None = None, min_range: float = 0.0,
             nan_as_no_return: bool = False, max_backstep: float = 1.0,
             max_odom_gap: float = 0.5) -> RecordedLog:
    """Read a ROS 1 bag file or a ROS 2 bag folder (see the module docstring).

    Args:
        path: the bag (a ``.bag`` file, possibly compressed, or a ROS 2 bag folder).
        scan_topic: the LaserScan topic (default: the only one).
        odom_topic: a ``nav_msgs/Odometry`` topic or ``"/tf"`` (default: the only Odometry
            topic, else ``/tf``).
        odom_frame, base_frame: the ``/tf`` frames of the odometry (defaults in the module
            docstring).
        laser_pose: ``(x, y, theta)`` of the laser on the robot, overriding ``/tf_static``.
        max_range: readings at or beyond it are no returns (default: each message's
            ``range_max``).
        min_range: readings below it (and below each message's ``range_min``) are no returns.
        nan_as_no_return: treat NaN readings as no returns (counted) instead of an error.
        max_backstep: the largest step back in scan time tolerated (s; counted).
        max_odom_gap: how far outside the odometry's time span a scan may lie (s).

    Returns:
        The :class:`~experiments.recorded.log.RecordedLog`.

    Raises:
        UserError: a bag that does not open, a missing or ambiguous topic, a bag without
            scans or odometry, changing beam geometry, NaN readings, disordered times.
    """
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: bag not found")
    with tempfile.TemporaryDirectory(prefix="jaxslam-bag-") as tmp:
        bag_path = _unpacked(path, Path(tmp))
        try:
            reader = AnyReader([bag_path])
            reader.open()
        except Exception as exc:  # noqa: BLE001 (rosbags raises its own types per format)
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise UserError(f"{path}: cannot open as a ROS bag ({first})") from None
        try:
            return _read(reader, path, scan_topic, odom_topic, odom_frame, base_frame,
                         laser_pose, max_range, min_range, nan_as_no_return, max_backstep,
                         max_odom_gap)
        finally:
            reader.close()


def _read(reader, path, scan_topic, odom_topic, odom_frame, base_frame, laser_pose,
          max_range, min_range, nan_as_no_return, max_backstep, max_odom_gap):
    conns = reader.connections
    topics = defaultdict(set)
    for c in conns:
        topics[c.topic].add(c.msgtype)
    scan_topics = sorted(t for t, types in topics.items() if types & set(LASERSCAN))
    odom_topics = sorted(t for t, types in topics.items() if types & set(ODOMETRY))
    tf_topics = sorted(t for t, types in topics.items() if types & set(TFMESSAGE))
    listing = ", ".join(f"{t} ({'/'.join(sorted(topics[t]))})" for t in sorted(topics)) or "none"
    if scan_topic is None:
        if not scan_topics:
            raise UserError(f"{path}: no sensor_msgs/LaserScan topic (topics: {listing})")
        if len(scan_topics) > 1:
            raise UserError(f"{path}: several LaserScan topics ({', '.join(scan_topics)}): "
                            f"choose one with --scan-topic")
        scan_topic = scan_topics[0]
    elif scan_topic not in topics:
        raise UserError(f"{path}: no topic {scan_topic} (topics: {listing})")
    elif scan_topic not in scan_topics:
        raise UserError(f"{path}: topic {scan_topic} is {'/'.join(sorted(topics[scan_topic]))}, "
                        f"not sensor_msgs/LaserScan")
    use_tf = False
    if odom_topic is None:
        if len(odom_topics) > 1:
            raise UserError(f"{path}: several Odometry topics ({', '.join(odom_topics)}): "
                            f"choose one with --odom-topic")
        if odom_topics:
            odom_topic = odom_topics[0]
        elif "/tf" in tf_topics:
            odom_topic, use_tf = "/tf", True
        else:
            raise UserError(f"{path}: no odometry: no nav_msgs/Odometry topic and no /tf "
                            f"(topics: {listing})")
    elif odom_topic not in topics:
        raise UserError(f"{path}: no topic {odom_topic} (topics: {listing})")
    elif odom_topic in tf_topics:
        use_tf = True
    elif odom_topic not in odom_topics:
        raise UserError(f"{path}: topic {odom_topic} is {'/'.join(sorted(topics[odom_topic]))}, "
                        f"neither nav_msgs/Odometry nor tf2_msgs/TFMessage")

    wanted = {scan_topic, odom_topic} | set(tf_topics)
    sel = [c for c in conns if c.topic in wanted]
    times, rows, frames = [], [], set()
    geometry = None
    n_nan = 0
    o_t, o_p = [], []
    tf_t, tf_edges, tf_moving = defaultdict(list), {}, set()
    written = _write_keys(sel)
    s_key, o_key, tf_key = [], [], defaultdict(list)
    for k, (con, _, raw) in enumerate(reader.messages(connections=sel)):
        key = next(written) if written is not None else k
        try:
            msg = reader.deserialize(raw, con.msgtype)
        except Exception as exc:  # noqa: BLE001 (any deserializer failure)
            raise UserError(f"{path}: a {con.msgtype} message on {con.topic} does not "
                            f"deserialize ({type(exc).__name__})") from None
        if con.topic == scan_topic:
            r = np.asarray(msg.ranges, np.float64)
            geo = (r.shape[0], float(msg.angle_min), float(msg.angle_increment))
            if geometry is None:
                geometry = geo
            elif geo[0] != geometry[0] or abs(geo[1] - geometry[1]) > 1e-6 or \
                    abs(geo[2] - geometry[2]) > 1e-9:
                raise UserError(f"{path}: {scan_topic} message {len(rows) + 1}: beam geometry "
                                f"({geo[0]} beams from {geo[1]:.6f} by {geo[2]:.6f} rad) "
                                f"differs from the first message's: one laser per log")
            nan = np.isnan(r)
            if np.any(nan):
                if not nan_as_no_return:
                    raise UserError(f"{path}: {scan_topic} message {len(rows) + 1}: reading "
                                    f"{int(np.argmax(nan)) + 1} is NaN (nan_as_no_return treats "
                                    f"NaN as no return)")
                n_nan += int(np.sum(nan))
            hi = float(msg.range_max) if max_range is None else float(max_range)
            lo = max(float(msg.range_min), float(min_range))
            rows.append((r, hi, lo))
            times.append(_stamp(msg.header))
            s_key.append(key)
            frames.add(msg.header.frame_id)
        elif con.topic == odom_topic and not use_tf:
            o_t.append(_stamp(msg.header))
            o_key.append(key)
            o_p.append(_pose2d(msg.pose.pose.position, msg.pose.pose.orientation))
            if base_frame is None and msg.child_frame_id:
                base_frame = msg.child_frame_id
        else:
            for tr in msg.transforms:
                edge = (tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))
                pose = _pose2d(tr.transform.translation, tr.transform.rotation)
                if con.topic == odom_topic and use_tf:
                    tf_t[edge].append((_stamp(tr.header), pose))
                    tf_key[edge].append(key)
                old = tf_edges.get(edge)
                if old is not None and np.max(np.abs(old - pose)) > 1e-9:
                    tf_moving.add(edge)
                tf_edges[edge] = pose
    if not rows:
        raise UserError(f"{path}: topic {scan_topic} has no messages")
    n_b, a0, da = geometry
    if n_b == 0:
        raise UserError(f"{path}: {scan_topic} messages have no readings")
    if use_tf:
        if base_frame is None:
            children = {c for (_, c) in tf_t}
            base_frame = next((b for b in ("base_footprint", "base_link") if b in children), None)
            if base_frame is None:
                raise UserError(f"{path}: no /tf transform to base_footprint or base_link: "
                                f"name the robot frame (base_frame)")
        keys = [k for k in tf_t if k[1] == base_frame.lstrip("/")
                and (odom_frame is None or k[0] == odom_frame.lstrip("/"))]
        if not keys:
            raise UserError(f"{path}: no /tf transform "
                            f"{odom_frame or '<odom>'} -> {base_frame}")
        odom_frame = keys[0][0]
        stream = tf_t[keys[0]]
        o_t = [s[0] for s in stream]
        o_p = [s[1] for s in stream]
        o_key = tf_key[keys[0]]
    if not o_t:
        raise UserError(f"{path}: topic {odom_topic} has no odometry messages")
    # The bag's write order (module docstring).
    s_order = np.argsort(np.asarray(s_key), kind="stable")
    rows = [rows[i] for i in s_order]
    times = np.asarray(times)[s_order]
    s_written = np.asarray(s_key)[s_order]
    o_order = np.argsort(np.asarray(o_key), kind="stable")
    o_written = np.asarray(o_key)[o_order]
    where = [f"{path}: {scan_topic} message {i + 1}" for i in range(len(times))]
    warnings = []
    n_back = check_times(times, where, max_backstep)
    if n_back:
        warnings.append(f"{n_back} scan stamp(s) earlier than the scan before (at most "
                        f"{max_backstep:g} s back): kept in the bag's write order")
    ot = np.asarray(o_t)[o_order]
    op = np.stack(o_p)[o_order]
    if not np.all(np.isfinite(ot)) or not np.all(np.isfinite(op)):
        raise UserError(f"{path}: {odom_topic}: an odometry pose or stamp is not finite")
    n_oback = int(np.sum(np.diff(ot) < 0))
    order = np.argsort(ot, kind="stable")
    ot_s, op_s = ot[order], op[order]
    early = times < ot_s[0] - max_odom_gap
    late = times > ot_s[-1] + max_odom_gap
    if np.any(early | late):
        i = int(np.argmax(early | late))
        raise UserError(f"{where[i]}: stamp {times[i]:.6f} lies outside the odometry's time "
                        f"span [{ot_s[0]:.6f}, {ot_s[-1]:.6f}] by more than {max_odom_gap:g} s")
    if n_back or n_oback:
        # Stamps out of write order: each scan takes the odometry written last before it.
        before = np.maximum(np.searchsorted(o_written, s_written) - 1, 0)
        odom = op[before]
        warnings.append(f"{n_back} scan and {n_oback} odometry stamp(s) out of the bag's "
                        f"write order: each scan takes the odometry pose written last before "
                        f"it, not the one interpolated at its stamp")
    else:
        odom = _interp_poses(times, ot_s, op_s)
    if n_nan:
        warnings.append(f"{n_nan} NaN reading(s) taken as no returns")
    if laser_pose is not None:
        lp = np.asarray(laser_pose, np.float64)
        if lp.shape != (3,) or not np.all(np.isfinite(lp)):
            raise UserError(f"laser_pose must be three finite numbers x, y, theta, got {laser_pose}")
    else:
        frame = next(iter(frames)).lstrip("/")
        if len(frames) > 1:
            raise UserError(f"{path}: {scan_topic} messages come in several frames "
                            f"({', '.join(sorted(frames))})")
        base = (base_frame or frame).lstrip("/")
        static = {k: v for k, v in tf_edges.items() if k not in tf_moving and k not in tf_t}
        lp = np.zeros(3) if frame in ("", base) else _chain(static, base, frame)
        if lp is None:
            raise UserError(f"{path}: no transform from {base} to the laser frame {frame} in "
                            f"/tf_static or /tf: give the laser pose (laser_pose)")
    ranges = np.stack([row[0] for row in rows])
    hi = np.array([row[1] for row in rows])[:, None]
    lo = np.array([row[2] for row in rows])[:, None]
    with np.errstate(invalid="ignore"):
        no_return = ~np.isfinite(ranges) | (ranges >= hi) | (ranges < lo) | (ranges <= 0)
    mr = float(np.max(hi))
    if not np.isfinite(mr) or mr <= 0:
        raise UserError(f"{path}: {scan_topic}: range_max must be a positive number, got {mr}")
    ranges = np.where(np.isfinite(ranges), ranges, mr).astype(np.float32)
    return RecordedLog(
        source=str(path), format="ros2" if reader.is2 else "ros1",
        times=times, ranges=ranges, no_return=no_return,
        bearings=a0 + da * np.arange(n_b, dtype=np.float64), max_range=mr,
        min_range=float(min_range), odom=odom, odom_times=ot_s, odom_poses=op_s,
        laser_pose=lp, scan_kind="sensor_msgs/msg/LaserScan", warnings=tuple(warnings))
