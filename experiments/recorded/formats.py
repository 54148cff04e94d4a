"""Recognise a recorded log's format and read it with the right reader.

``detect_format(path)`` looks at the content, not the name: a folder with ``metadata.yaml``
(or a ``.db3``/``.mcap`` file inside one) is a ROS 2 bag; a file starting ``#ROSBAG V2.0``
(after gzip, xz or bzip2 decompression) a ROS 1 bag; an SQLite or MCAP file a ROS 2 bag's
storage; anything else that decodes as text a CARMEN log.
"""

from __future__ import annotations

import bz2
import gzip
import lzma
from pathlib import Path

from experiments.errors import UserError
from experiments.recorded.log import RecordedLog

__all__ = ["FORMATS", "detect_format", "read_log"]

FORMATS = ("carmen", "ros1", "ros2")
_CARMEN_OPTIONS = {"laser", "max_range", "min_range", "flaser_fov", "skip_malformed",
                   "max_backstep"}
_BAG_OPTIONS = {"scan_topic", "odom_topic", "odom_frame", "base_frame", "laser_pose",
                "max_range", "min_range", "nan_as_no_return", "max_backstep", "max_odom_gap"}


def _head(path: Path, n: int = 16) -> bytes:
    from experiments.recorded.carmen import is_compressed

    try:
        with open(path, "rb") as f:
            head = f.read(n)
        kind = is_compressed(head)
        if kind is not None:
            opener = {"gzip": gzip.open, "xz": lzma.open, "bz2": bz2.open}[kind]
            with opener(path, "rb") as f:
                head = f.read(n)
    except (OSError, EOFError, lzma.LZMAError) as exc:
        raise UserError(f"{path}: cannot read ({exc})") from None
    return head


def detect_format(path) -> str:
    """``"carmen"``, ``"ros1"`` or ``"ros2"`` for a log file or bag folder.

    Raises:
        UserError: a path that does not exist, a folder that is not a ROS 2 bag.
    """
    path = Path(path)
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "ros2"
        raise UserError(f"{path}: a folder, but not a ROS 2 bag (no metadata.yaml)")
    if not path.is_file():
        raise UserError(f"{path}: log file not found")
    head = _head(path)
    if head.startswith(b"#ROSBAG V2"):
        return "ros1"
    if head.startswith((b"SQLite format 3", b"\x89MCAP")):
        if (path.parent / "metadata.yaml").is_file():
            return "ros2"
        raise UserError(f"{path}: a ROS 2 bag's storage file without its metadata.yaml: give "
                        f"the bag's folder")
    return "carmen"


def read_log(path, fmt: str | None = None, **options) -> RecordedLog:
    """Read a recorded log of any supported format.

    Args:
        path: a CARMEN log (plain or compressed), a ROS 1 bag (plain or compressed) or a
            ROS 2 bag folder.
        fmt: force a format (``"carmen"``, ``"ros1"``, ``"ros2"``); default detected.
        **options: reader options (:func:`experiments.recorded.carmen.read_carmen`,
            :func:`experiments.recorded.bag.read_bag`); ``None`` values are dropped, and an
            option the format does not take is an error.

    Returns:
        The :class:`~experiments.recorded.log.RecordedLog`.
    """
    path = Path(path)
    if fmt is None:
        fmt = detect_format(path)
    if fmt not in FORMATS:
        raise UserError(f"unknown log format {fmt!r}; known: {', '.join(FORMATS)}")
    options = {k: v for k, v in options.items() if v is not None}
    if fmt == "carmen":
        from experiments.recorded.carmen import read_carmen

        allowed, reader = _CARMEN_OPTIONS, read_carmen
    else:
        if path.is_file() and fmt == "ros2":
            path = path.parent
        from experiments.recorded.bag import read_bag

        allowed, reader = _BAG_OPTIONS, read_bag
    extra = sorted(set(options) - allowed)
    if extra:
        raise UserError(f"{path}: option(s) {', '.join(extra)} do not apply to a {fmt} log")
    return reader(path, **options)
