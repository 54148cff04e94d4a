"""Where-to-go policy of a mission, as pure host functions: safety, re-planning, blacklisting.

The mission loop (:mod:`experiments.mission.loop`) asks these questions after (or before)
every step; each takes NumPy arrays and plain numbers and changes nothing.

Re-planning triggers, in the order the loop checks them. Before a control:

* ``obstacle``: the control, tested on the latest scan (:func:`safe_control`), is unsafe,
  and so are its half and its quarter; the robot does not move.

After a step: ``collision`` (the true robot hit a wall), ``path_done`` (every waypoint
reached), ``blocked`` (:func:`path_blocked`), ``frontier_gone``
(:func:`target_is_frontier` is False for an exploration plan), ``periodic`` (``replan_every``
steps since the last decision) and ``stalled`` (:func:`stalled`).

A plan's end may blacklist its target (:func:`ban_on_plan_end`). The reasons behind each rule,
with the missions that showed the need, are in ``docs/decisions.md`` ("Missions").
"""

from __future__ import annotations

import math

import numpy as np

from jaxslam.spec import GridSpec
from planning.candidates import Candidates
from planning.cells import OCCUPIED, erode_disc
from planning.frontiers import FrontierResult
from planning.paths import path_clear, scan_threats

__all__ = [
    "AFTER_STEP_TRIGGERS",
    "SHORTENINGS",
    "ban_on_plan_end",
    "n_banned",
    "path_blocked",
    "pop_reached",
    "safe_control",
    "stalled",
    "stretch_ahead",
    "target_is_frontier",
]

AFTER_STEP_TRIGGERS = ("collision", "path_done", "blocked", "frontier_gone", "periodic",
                       "stalled")
"""The triggers tested after a step, in the order they are tested."""

SHORTENINGS = (0.5, 0.25)
"""Fractions of an unsafe move tried, in order, before the robot stops."""


def threats(scan, control, radius: float) -> int:
    """Returns of ``scan`` (a :class:`jaxslam.spec.Scan` on the host) that ``control`` would
    bring within ``radius`` (:func:`planning.paths.scan_threats`)."""
    return scan_threats(scan.ranges, scan.bearings, scan.mask, control, radius)


def safe_control(control, scan, radius: float, max_threats: int):
    """The control to execute instead of ``control`` on the latest scan, or None to stop.

    A move is unsafe when at least ``max_threats`` returns are threatened
    (:func:`threats`); a pure turn is always safe.

    Args:
        control: ``(2,)`` ``[d, dphi]``.
        scan: the latest scan (host arrays).
        radius: the robot's radius plus the safety margin (a.u.).
        max_threats: threatened returns that make a move unsafe.

    Returns:
        ``(control, shortened)``: ``control`` itself, or its first safe shortening (each of
        :data:`SHORTENINGS`, heading change kept) with ``shortened`` True, or ``(None, False)``
        when none is safe.
    """
    u = np.asarray(control, dtype=np.float64)
    if u[0] == 0.0 or threats(scan, u, radius) < max_threats:
        return u, False
    for f in SHORTENINGS:
        v = np.array([u[0] * f, u[1]])
        if threats(scan, v, radius) < max_threats:
            return v, True
    return None, False


def backoff_is_clear(scan, distance: float, radius: float, max_threats: int) -> bool:
    """Whether reversing ``distance`` a.u. is safe on the latest scan."""
    return threats(scan, np.array([-distance, 0.0]), radius) < max_threats


def pop_reached(last, waypoints, position, tolerance: float):
    """Drop the leading waypoints within ``tolerance`` of ``position``.

    Args:
        last: ``(2,)`` the last waypoint passed (start of the current segment).
        waypoints: ``(n, 2)`` the waypoints still ahead.
        position: ``(2,)`` the estimated position.
        tolerance: a.u.

    Returns:
        ``(last, waypoints)`` after dropping.
    """
    wps = waypoints
    while len(wps) and math.hypot(*(wps[0] - position)) <= tolerance:
        last, wps = wps[0], wps[1:]
    return last, wps


def stretch_ahead(polyline: np.ndarray, position: np.ndarray, length: float) -> np.ndarray:
    """The next ``length`` of a polyline ``(n >= 2, 2)``, from the projection of ``position``
    onto its first segment on, as a polyline ``(m, 2)``."""
    a, ab = polyline[0], polyline[1] - polyline[0]
    t = float(np.clip(np.dot(position - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    pts = np.vstack([a + t * ab, polyline[1:]])
    seg = np.hypot(*np.diff(pts, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.searchsorted(cum, length))  # the first vertex at least ``length`` along
    if k >= len(pts):
        return pts
    if k == 0:
        return pts[:1]
    frac = (length - cum[k - 1]) / max(float(seg[k - 1]), 1e-12)
    return np.vstack([pts[:k], pts[k - 1] + frac * (pts[k] - pts[k - 1])])


def path_blocked(classes: np.ndarray, grid: GridSpec, last, waypoints, position,
                 robot_radius: float, check_length: float, escape=None) -> bool:
    """Trigger ``blocked``: the next ``check_length`` a.u. of the plan come closer than
    ``robot_radius`` to a cell the map now marks occupied.

    Args:
        classes: ``(H, W)`` cell classes of the current map (:mod:`planning.cells`).
        grid: the map's grid.
        last: ``(2,)`` start of the segment the robot drives.
        waypoints: ``(n >= 1, 2)`` the waypoints ahead.
        position: ``(2,)`` the estimated position.
        robot_radius: a.u.
        check_length: a.u. of the plan tested.
        escape: ``(H, W)`` bool, cells the decision allowed regardless (the escape zone
            round a robot that starts too close to a wall), or None.
    """
    space = erode_disc(classes != OCCUPIED, robot_radius, grid.resolution)
    if escape is not None:
        space |= escape
    pts = stretch_ahead(np.vstack([np.asarray(last)[None, :], waypoints]),
                        np.asarray(position), check_length)
    col, row = grid.world_to_cell(pts[:, 0], pts[:, 1])
    return not path_clear(space, np.stack([row, col], axis=1))


def target_is_frontier(frontiers: FrontierResult, grid: GridSpec, target,
                       radius: float) -> bool:
    """Whether a kept frontier cell lies within ``radius`` of ``target`` (else the trigger
    ``frontier_gone``: what the plan was going to see has been seen)."""
    if frontiers.kept.size == 0:
        return False
    res = grid.resolution
    col, row = grid.world_to_cell(*target)
    n = int(math.ceil(radius / res)) + 1
    r0, r1 = max(int(round(row)) - n, 0), min(int(round(row)) + n + 1, grid.height)
    c0, c1 = max(int(round(col)) - n, 0), min(int(round(col)) + n + 1, grid.width)
    if r0 >= r1 or c0 >= c1:
        return False
    kept = np.isin(frontiers.labels[r0:r1, c0:c1], frontiers.kept)
    if not kept.any():
        return False
    rr, cc = np.nonzero(kept)
    dist = np.hypot(rr + r0 - row, cc + c0 - col) * res
    return bool(dist.min() <= radius)


def stalled(steps: int, n_controls: int) -> bool:
    """Trigger ``stalled``: a plan of ``n_controls`` controls has run ``2 n + 20`` steps."""
    return steps >= 2 * n_controls + 20


def ban_on_plan_end(trigger: str, target, still_frontier: bool, history: list,
                    radius: float) -> bool:
    """Whether an exploration plan's target is blacklisted as the plan ends.

    A target is banned when the plan ends with ``path_done`` or ``stalled`` while it is still
    a frontier (it could not be cleared from there), or when it ends with ``frontier_gone``
    after the robot went elsewhere in between: the previous plan's target was not near it,
    and an earlier one near it also ended with ``frontier_gone`` (a frontier that flickers
    at the edge of an unobservable patch would otherwise draw the robot back forever).

    Args:
        trigger: the trigger that ended the plan.
        target: ``(2,)`` the plan's target.
        still_frontier: :func:`target_is_frontier` for the target now.
        history: ``[(target, trigger)]`` of the earlier exploration plans, oldest first.
        radius: targets this close count as the same place (a.u.).
    """
    if trigger == "frontier_gone" and history:
        near = [math.hypot(*(np.asarray(target) - t)) <= radius for t, _ in history]
        return (not near[-1]) and any(n and tr == "frontier_gone"
                                      for n, (_, tr) in zip(near[:-1], history[:-1]))
    return trigger in ("path_done", "stalled") and still_frontier


def n_banned(cands: Candidates) -> int:
    """How many exploration clusters a decision skipped as blacklisted."""
    return sum(1 for s in cands.skipped if s.kind == "explore" and s.reason == "blacklisted")
