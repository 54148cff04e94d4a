"""Processes seen through Linux ``/proc``, for the tests that kill or interrupt batch workers."""

from __future__ import annotations

from pathlib import Path

HAS_PROC = Path("/proc/self/stat").exists()
"""Whether this machine has Linux ``/proc`` (the tests that use this module skip without it)."""


def _stat_fields(pid: int) -> list[str]:
    """The fields of ``/proc/PID/stat`` after the command name (state first)."""
    return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        return _stat_fields(pid)[0] != "Z"
    except OSError:
        return False


def children(pid: int) -> list[int]:
    """PIDs whose parent is ``pid``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent = int(_stat_fields(int(d.name))[1])
            except OSError:
                continue
            if parent == pid:
                out.append(int(d.name))
    return out
