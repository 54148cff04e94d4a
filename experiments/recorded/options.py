"""The options of mapping a recorded log, each declared once: how to read it, how to map it.

:class:`ReadOptions` (the readers' options, :func:`experiments.recorded.formats.read_log`) and
:class:`MapOptions` (:func:`experiments.recorded.run.map_log`) declare every field with
:func:`experiments.options.option`: its default, help and check. The command line's options
are built from the same declarations (:func:`add_options`, ``--name-with-dashes``) and
:func:`options_from_args` reads them back, so an option is added in one place. Why the map
defaults are what they are: docs/decisions.md, "Recorded logs" (the Intel measurements).
"""

from __future__ import annotations

import argparse
import dataclasses
import math

from experiments.options import (
    add_field_options,
    check_fields,
    int_at_least,
    number,
    one_of,
    option,
)
from experiments.recorded.formats import FORMATS
from jaxslam.laser_step import VISIBILITIES
from jaxslam.spec import REFINE_METHODS

__all__ = ["MapOptions", "ReadOptions", "add_options", "options_from_args"]

LIKELIHOODS = ("nearest", "bilinear")
TRAJECTORIES = ("best", "mean")


def _floats_text(text: str, n: int) -> tuple[float, ...] | None:
    try:
        v = tuple(float(x) for x in text.replace(" ", "").split(","))
    except ValueError:
        return None
    return v if len(v) == n and all(math.isfinite(x) for x in v) else None


def _parse_floats(n: int, what: str):
    """An argparse ``type``: ``n`` comma-separated finite numbers."""

    def parse(text: str) -> tuple[float, ...]:
        v = _floats_text(text, n)
        if v is None:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return v

    return parse


def _parse_search(text: str):
    if text.strip().lower() == "none":
        return None
    return _parse_floats(4, "four comma-separated numbers or 'none'")(text)


def _parse_laser_pose(text: str) -> tuple[float, float, float]:
    x, y, th = _parse_floats(3, "three comma-separated numbers x,y,theta_deg")(text)
    return (x, y, math.radians(th))


def _optional(check):
    """``check``, or ``None`` allowed."""
    return lambda v: None if v is None else check(v)


def _numbers(n: int, lo: float):
    def check(v):
        ok = (isinstance(v, (tuple, list)) and len(v) == n
              and all(isinstance(x, (int, float)) and math.isfinite(x) and x >= lo for x in v))
        return None if ok else f"{n} numbers >= {lo:g}"
    return check


def _search_check(v):
    ok = v is None or (_numbers(4, 0.0)(v) is None and all(x > 0 for x in v))
    return None if ok else "four numbers > 0, or None"


def _text(v):
    return None if v is None or isinstance(v, str) else "a string"


_positive = number(0.0, lo_open=True)
_non_negative = number(0.0)
_probability = number(0.0, 1.0, lo_open=True, hi_open=True)


@dataclasses.dataclass(frozen=True)
class ReadOptions:
    """How to read a recorded log; ``None``: the reader's default (:func:`read_log`)."""

    format: str | None = option(None, "force the log format; None: detected from the content",
                                _optional(one_of(FORMATS)), choices=FORMATS)
    scan_topic: str | None = option(None, "bag: the LaserScan topic; None: the only one", _text)
    odom_topic: str | None = option(None, "bag: a nav_msgs/Odometry topic or /tf; None: the "
                                    "only Odometry topic, else /tf", _text)
    odom_frame: str | None = option(None, "bag, /tf odometry: the odometry frame; None: the "
                                    "parent of the robot frame", _text)
    base_frame: str | None = option(None, "bag: the robot frame; None: base_footprint or "
                                    "base_link", _text)
    laser_pose: tuple | None = option(None, "bag: the laser's pose on the robot, x,y in m and "
                                      "the heading in degrees; None: from /tf_static",
                                      _optional(_numbers(3, -math.inf)),
                                      metavar="X,Y,THETA_DEG", parse=_parse_laser_pose)
    laser: str | None = option(None, "CARMEN: which laser; None: front",
                               _optional(one_of(("front", "rear"))), choices=("front", "rear"))
    max_range: float | None = option(None, "readings at or beyond it are no returns (m); "
                                     "None: the log's, 80 for CARMEN FLASER lines",
                                     _optional(_positive), parse=float)
    min_range: float | None = option(None, "readings at or below it are no returns (m); "
                                     "None: 0", _optional(_non_negative), parse=float)
    flaser_fov_deg: float | None = option(None, "CARMEN FLASER field of view (deg); None: 180",
                                          _optional(number(0.0, 360.0, lo_open=True)),
                                          parse=float)
    skip_malformed: bool = option(False, "CARMEN: skip (and count) malformed lines instead of "
                                  "failing")
    max_backstep: float | None = option(None, "the largest step back in scan time tolerated "
                                        "and counted (s); None: 1",
                                        _optional(_non_negative), parse=float)
    nan_as_no_return: bool = option(False, "bag: NaN readings are no returns (REP 117) "
                                    "instead of an error")

    def reader_kwargs(self) -> dict:
        """``fmt`` and the readers' keyword arguments (``None``: the reader's default)."""
        return {
            "fmt": self.format, "scan_topic": self.scan_topic, "odom_topic": self.odom_topic,
            "odom_frame": self.odom_frame, "base_frame": self.base_frame,
            "laser_pose": self.laser_pose, "laser": self.laser, "max_range": self.max_range,
            "min_range": self.min_range,
            "flaser_fov": None if self.flaser_fov_deg is None else math.radians(
                self.flaser_fov_deg),
            "skip_malformed": True if self.skip_malformed else None,
            "max_backstep": self.max_backstep,
            "nan_as_no_return": True if self.nan_as_no_return else None,
        }


@dataclasses.dataclass(frozen=True)
class MapOptions:
    """Options of :func:`~experiments.recorded.run.map_log` (defaults: the Intel settings of
    docs/decisions.md). Every field's meaning is its ``help`` (``jaxslam map --help``)."""

    particles: int = option(30, "S, number of particles", int_at_least(1))
    resolution: float = option(0.05, "cell side (m)", _positive)
    r_max: float = option(8.0, "the range the filter uses (m, capped at the log's maximum "
                          "range): returns beyond it count as no returns", _positive)
    linear_update: float = option(0.5, "integrate a scan after this much travel (m)",
                                  _non_negative)
    angular_update: float = option(0.25, "... or this much turning (rad)", _non_negative)
    temporal_update: float | None = option(None, "... or this much time (s; None: never by "
                                           "time alone)", _optional(_positive), parse=float)
    beam_stride: int = option(1, "use every k-th beam", int_at_least(1))
    likelihood: str = option("nearest", "eq. 4 on the nearest cell or bilinear",
                             choices=LIKELIHOODS)
    refine_steps: int = option(0, "refined-proposal steps (0: the search's pose as it is)",
                               int_at_least(0))
    refine_method: str = option("bhhh", "curvature of the refined proposal's steps",
                                choices=REFINE_METHODS)
    refine_stride: int = option(1, "the refinement climbs eq. 4 on every k-th return",
                                int_at_least(1))
    gate_cells: int = option(0, "eq. 3 credits each return to the (2 G + 1)^2 cells around "
                             "it; 0 = only the cell it lands in", int_at_least(0))
    alphas: tuple[float, float, float, float] = option(
        (0.01, 0.005, 0.01, 0.001), "odometry noise a1..a4 (Probabilistic Robotics table 5.6)",
        _numbers(4, 0.0), metavar="A1,A2,A3,A4",
        parse=_parse_floats(4, "four comma-separated numbers"))
    p_d: float = option(0.8, "detection probability", _probability)
    prior_occupancy: float = option(0.1, "occupancy of a cell never seen", _probability)
    clutter_rate: float = option(1.0, "clutter per scan", _positive)
    sigma_r: float = option(0.05, "range noise (m)", _positive)
    sigma_b: float = option(0.01, "bearing noise (rad)", _positive)
    logodds_clamp: float = option(7.0, "log-odds bound", _positive)
    resample_threshold: float = option(0.5, "resample when ESS < this * S", _non_negative)
    temperature: float = option(50.0, "weights f(Z)^(1/temperature) (the missions' "
                                "--likelihood-temperature)", _positive,
                                aliases=("--likelihood-temperature",))
    tile: int = option(32, "map tile side in cells", int_at_least(1))
    visibility: str = option("beams", "cells a scan updates: those the beams cross or the "
                             "filter's own depth buffer", choices=VISIBILITIES)
    search: tuple[float, float, float, float] | None = option(
        (0.1, 0.01, 0.06, 0.03), "the scan-matching search before the refinement: heading "
        "half-width and step (rad), position half-width and step (m); 'none' to skip",
        _search_check, metavar="H_HALF,H_STEP,XY_HALF,XY_STEP", parse=_parse_search)
    search_sigma: float = option(0.05, "the search score's kernel width (m)", _positive)
    window_margin: float = option(1.0, "the window covers r_max plus this round its centre "
                                  "(m)", _non_negative)
    map_margin: float = option(5.0, "the map covers the odometry's extent plus r_max plus "
                               "this (m)", _non_negative)
    trajectory: str = option("best", "the best particle's path or the filtered means",
                             choices=TRAJECTORIES)
    seed: int = option(0, "PRNG seed", int_at_least(0))
    max_scans: int | None = option(None, "use only the first N scans",
                                   _optional(int_at_least(1)), parse=int)

    def check(self) -> None:
        """Raise :class:`~experiments.errors.UserError` naming the first bad option."""
        check_fields(self)


_READ_GROUP = ("max_scans",)  # a MapOptions field listed with the reading options


def add_options(parser) -> None:
    """Add every :class:`ReadOptions` and :class:`MapOptions` field as an option of ``parser``
    (two groups: reading the log, the filter)."""
    g = parser.add_argument_group("reading the log")
    add_field_options(g, ReadOptions)
    add_field_options(g, MapOptions, exclude=[f.name for f in dataclasses.fields(MapOptions)
                                              if f.name not in _READ_GROUP])
    add_field_options(parser.add_argument_group("the filter"), MapOptions, exclude=_READ_GROUP)


def options_from_args(args) -> tuple[ReadOptions, MapOptions]:
    """The checked :class:`ReadOptions` and :class:`MapOptions` of options parsed by
    :func:`add_options`.

    Raises:
        UserError: the first bad option.
    """
    out = []
    for cls in (ReadOptions, MapOptions):
        opts = cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})
        check_fields(opts)
        out.append(opts)
    return out[0], out[1]
