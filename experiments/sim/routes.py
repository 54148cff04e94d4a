"""Waypoint routes: reading route files, checking them, turning them into controls.

A route file is plain text, one waypoint ``x y`` (or ``x, y``) per line in world
coordinates; blank lines and text after ``#`` are ignored.

Two ways to drive a route:

* :func:`waypoints_to_controls` plans open-loop controls from a pose: for each waypoint a
  turn in place toward it (``u = [0, dphi]``), then straight steps ``u = [d, 0]`` with
  ``d <= max_step``. Applied without noise they end exactly on each waypoint.
* :class:`RouteFollower` steers closed-loop from the current true pose (the simulator uses
  it, so a noisy robot still follows the corridors): one control per step, each with
  ``|d| <= max_step``. The filter only ever receives the commanded controls, and the executed
  ones are drawn around them from the motion model, so the feedback does not change the
  transition density.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from experiments.errors import UserError
from experiments.io.text import finite_numbers, read_text
from experiments.sim.world import ROBOT_RADIUS_DEFAULT, World
from jaxslam.se2_np import wrap_angle as wrap_angle_np

__all__ = [
    "MAX_STEP_DEFAULT",
    "RouteFollower",
    "read_route",
    "route_length",
    "validate_route",
    "waypoints_to_controls",
    "write_route",
]

MAX_STEP_DEFAULT = 0.1
"""Longest straight move of one control (a.u.)."""


def read_route(path) -> np.ndarray:
    """Read a route file. Returns ``(N, 2)`` float64 waypoints.

    Raises:
        UserError: missing file, a line that is not two numbers, non-finite values, no
            waypoint at all.
    """
    path = Path(path)
    text = read_text(path, "route file")
    points = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        values = finite_numbers(line.replace(",", " ").split(), 2)
        if values is None:
            raise UserError(f"{path}: line {lineno}: expected a waypoint 'x y', got {line!r}")
        points.append(values)
    if not points:
        raise UserError(f"{path}: route file has no waypoints")
    return np.asarray(points, dtype=np.float64)


def write_route(path, waypoints, header: str = "") -> None:
    """Write ``(N, 2)`` waypoints as a route file (``header`` lines become comments)."""
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    lines += [f"{x:.4f} {y:.4f}" for x, y in np.asarray(waypoints, dtype=np.float64)]
    Path(path).write_text("\n".join(lines) + "\n")


def validate_route(world: World, start_pose, waypoints, radius: float = ROBOT_RADIUS_DEFAULT,
                   source: str = "route") -> None:
    """Check that the start, every waypoint and every straight leg between them are free.

    Legs are checked every ``resolution / 4`` with :meth:`World.is_free`.

    Raises:
        UserError: ``"<source>: ..."`` naming the first blocked waypoint or leg.
    """
    start = np.asarray(start_pose, dtype=np.float64)
    if not world.is_free(start[0], start[1], radius):
        raise UserError(f"{source}: start position ({start[0]:.3f}, {start[1]:.3f}) is not free "
                        f"for a robot of radius {radius}")
    pts = np.asarray(waypoints, dtype=np.float64)
    free = world.is_free(pts[:, 0], pts[:, 1], radius)
    if not np.all(free):
        i = int(np.argmin(free))
        raise UserError(f"{source}: waypoint {i + 1} ({pts[i, 0]:.3f}, {pts[i, 1]:.3f}) is not "
                        f"free for a robot of radius {radius}")
    chain = np.vstack([start[None, :2], pts])
    for i in range(len(pts)):
        a, b = chain[i], chain[i + 1]
        n = max(2, int(math.ceil(np.hypot(*(b - a)) / (world.resolution / 4))) + 1)
        s = np.linspace(0.0, 1.0, n)[:, None]
        seg = a + s * (b - a)
        if not np.all(world.is_free(seg[:, 0], seg[:, 1], radius)):
            what = "start" if i == 0 else f"waypoint {i}"
            raise UserError(f"{source}: the straight leg from {what} ({a[0]:.3f}, {a[1]:.3f}) to "
                            f"waypoint {i + 1} ({b[0]:.3f}, {b[1]:.3f}) crosses a wall")


def route_length(start_pose, waypoints) -> float:
    """Length of the polyline start -> waypoints (a.u.)."""
    chain = np.vstack([np.asarray(start_pose, dtype=np.float64)[None, :2],
                       np.asarray(waypoints, dtype=np.float64)])
    return float(np.sum(np.hypot(*np.diff(chain, axis=0).T)))


def waypoints_to_controls(start_pose, waypoints, max_step: float = MAX_STEP_DEFAULT,
                          min_turn: float = 1e-9) -> np.ndarray:
    """Open-loop controls that drive a noise-free robot through the waypoints.

    Args:
        start_pose: ``(3,)``.
        waypoints: ``(N, 2)``.
        max_step: longest straight move per control (> 0).
        min_turn: turns smaller than this are skipped.

    Returns:
        ``(L, 2)`` float64 controls ``[d, dphi]``: turns ``[0, dphi]`` and steps ``[d, 0]``
        with ``0 < d <= max_step``; each leg is split into equal steps.
    """
    if not max_step > 0:
        raise ValueError(f"max_step must be > 0, got {max_step}")
    x, y, phi = (float(v) for v in np.asarray(start_pose, dtype=np.float64))
    controls = []
    for wx, wy in np.asarray(waypoints, dtype=np.float64):
        dist = math.hypot(wx - x, wy - y)
        if dist < 1e-12:
            continue
        heading = math.atan2(wy - y, wx - x)
        turn = float(wrap_angle_np(heading - phi))
        if abs(turn) > min_turn:
            controls.append((0.0, turn))
        phi = heading
        n = int(math.ceil(dist / max_step - 1e-9))
        controls += [(dist / n, 0.0)] * n
        x, y = wx, wy
    return np.asarray(controls, dtype=np.float64).reshape(-1, 2)


class RouteFollower:
    """Closed-loop steering through waypoints, one control per step.

    At each step, with ``e`` the bearing of the current waypoint from the pose: if
    ``|e| > turn_first`` the control is a turn in place ``[0, e]``; otherwise
    ``[min(dist, max_step), e]`` (turn e/2, move, turn e/2). A waypoint counts as reached
    within ``tolerance``.

    Args:
        waypoints: ``(N, 2)``.
        max_step: longest straight move per control.
        tolerance: distance at which a waypoint is reached.
        turn_first: heading error (rad) above which the robot turns in place first.
    """

    def __init__(self, waypoints, max_step: float = MAX_STEP_DEFAULT, tolerance: float = 0.03,
                 turn_first: float = 0.3):
        self.waypoints = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        self.max_step = float(max_step)
        self.tolerance = float(tolerance)
        self.turn_first = float(turn_first)
        self.index = 0

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints)

    def next_control(self, pose) -> np.ndarray | None:
        """The control for the next step from ``pose`` (``(2,)``), or None when finished."""
        x, y, phi = (float(v) for v in pose)
        while not self.done:
            wx, wy = self.waypoints[self.index]
            dist = math.hypot(wx - x, wy - y)
            if dist > self.tolerance:
                break
            self.index += 1
        if self.done:
            return None
        e = float(wrap_angle_np(math.atan2(wy - y, wx - x) - phi))
        if abs(e) > self.turn_first:
            return np.array([0.0, e])
        return np.array([min(dist, self.max_step), e])
