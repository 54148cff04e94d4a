"""Recorded laser logs of real robots: readers (CARMEN, ROS 1 and ROS 2 bags), one in-memory
form (:class:`~experiments.recorded.log.RecordedLog`), and mapping them with the filter
(:mod:`experiments.recorded.run`)."""

from experiments.recorded.formats import detect_format, read_log
from experiments.recorded.log import RecordedLog

__all__ = ["RecordedLog", "detect_format", "read_log"]
