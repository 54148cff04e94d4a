"""Shortest paths on the thinned free space, path simplification and controls.

One file, over 400 lines, because search, thinning, simplification and controls are one pipeline
(free cells in, controls out) that the tests check end to end; two fifths of it is the
documentation of its measured choices.

Search. All destinations of a decision are served by **one** single-source Dijkstra search
from the robot's cell on the 8-connected grid graph of the traversable cells, with exact
Euclidean step costs (1 cell for a side step, sqrt(2) for a diagonal one), using
``scipy.sparse.csgraph.dijkstra`` (SciPy is already a dependency; its Dijkstra is compiled
code; scikit-image's ``MCP_Geometric``, the other well-kept grid search, took 70 ms against
SciPy's 50 ms on the open 500 x 500 grid here, so SciPy stays). A* with an admissible heuristic returns optimal paths, so the costs it gives for each
destination are exactly the single-source Dijkstra distances: one search replaces one A* per
destination. The graph topology of an ``H x W`` grid (CSR ``indptr`` / ``indices`` of every
in-bounds 8-neighbour) is built once per grid shape and cached; a decision only writes the edge
weights, ``inf`` for an edge into a non-traversable cell (never relaxed, so such cells are
never reached).

Goal-bounded search. A decision needs the costs of a handful of destinations, not of every
cell. With ``goals`` given, :func:`shortest_paths` first drops the goals outside the start's
8-connected component of the traversable cells (OpenCV connected components: exactly the cells
a search would reach, since both use the same 8-neighbourhood with corner cutting), then runs
the same Dijkstra with SciPy's ``limit`` set to a bound ``L`` on the path cost, starting from
the largest octile distance to a goal (a lower bound of every path cost, so never too high).
Dijkstra settles cells in order of cost, so every cell of cost ``<= L`` gets its exact cost
and predecessor, and cells beyond are left at ``inf``; if a reachable goal is still at ``inf``
the bound doubles and the search reruns. The result is exact for every goal, and the search
stops at the farthest goal's cost instead of sweeping the whole free space (see
``benchmarks/paths.py``).

Controls. A path (cells) is first simplified by string pulling: from each waypoint the path
jumps to the farthest later path cell in straight line of sight over traversable cells (the
segment sampled every quarter cell), so straight segments keep the thinned space's clearance.
The waypoints are then followed by simulating the noise-free motion
(turn ``dphi/2``, move ``d``, turn ``dphi/2``) with controls of at most ``step_length``:

* if the bearing ``b`` of the next waypoint from the heading exceeds ``turn_in_place_above``,
  a pure rotation faces it: ``(0, b)``, split into rotations of at most ``max_turn`` (one time
  step each) so the filter sees a scan after every part of a long turn (the motion noise on
  the heading grows with the turn, and a scan matched after every 30 deg keeps the heading
  error within the basin of the refined proposal, where one 85 deg turn can leave it 8 deg
  off for good);
* else if the waypoint is within one step, ``(dist, 2 b)``: the travel direction
  ``phi + b`` points exactly at it, so the control ends exactly on the waypoint;
* else ``(step_length, b)``: the turn is blended into the move (travel direction
  ``phi + b/2``, final heading ``phi + b``, the heading of the waypoint from the start of the
  step), a chase that takes the heading error to zero within a few steps while drifting at most
  ``step_length * sin(b / 2)`` off the straight segment (0.026 a.u. for the defaults).

Why one file of over 400 lines: the path search, its graph, the line-of-sight tests on the
same traversable raster and the controls that follow its paths are one stage of the data flow
(thinned free space -> path -> controls) and share their cell conventions.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import NamedTuple

import cv2
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from jaxslam.se2_np import apply_control, wrap_angle
from planning.cells import FREE, disc_kernel, thin_free_space

__all__ = [
    "PathField",
    "cells_to_points",
    "controls_toward",
    "extract_path",
    "grid_topology",
    "line_of_sight",
    "octile_distance",
    "path_clear",
    "reachable_from",
    "scan_threats",
    "shortest_paths",
    "simplify_path",
    "trajectory_corridor",
    "traversable_space",
]

_OFFSETS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


class PathField(NamedTuple):
    """Single-source shortest paths over a grid.

    Attributes:
        cost: path cost from the start, in cells (inf where unreachable).  shape=(H, W), float64
        predecessor: flat index of the previous cell on a shortest path, -1 at the start and
            at unreachable cells.                                          shape=(H, W), int64
        start: ``(row, col)`` of the start cell.
    """

    cost: np.ndarray
    predecessor: np.ndarray
    start: tuple[int, int]


@functools.lru_cache(maxsize=8)
def grid_topology(height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR structure of the 8-connected ``height x width`` grid graph (cached per shape).

    Returns:
        ``(indptr (H W + 1,), indices (E,), lengths (E,))``: neighbour lists of the flat cell
        indices in row-major order, each neighbour's step length in cells (1 or sqrt(2)).
        Read-only arrays.
    """
    n = height * width
    ii, jj = np.divmod(np.arange(n, dtype=np.int64), width)
    nb = np.empty((n, 8), dtype=np.int32)
    ok = np.empty((n, 8), dtype=bool)
    lengths = np.empty(8)
    for k, (di, dj) in enumerate(_OFFSETS):
        a, b = ii + di, jj + dj
        ok[:, k] = (a >= 0) & (a < height) & (b >= 0) & (b < width)
        nb[:, k] = a * width + b
        lengths[k] = math.hypot(di, dj)
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(ok.sum(axis=1), out=indptr[1:])
    indices = np.ascontiguousarray(nb[ok])
    lens = np.ascontiguousarray(np.broadcast_to(lengths, (n, 8))[ok])
    for arr in (indptr, indices, lens):
        arr.setflags(write=False)
    return indptr, indices, lens


def reachable_from(traversable: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Cells joined to ``start`` by an 8-connected walk over traversable cells, ``(H, W)`` bool.

    The same cells a search from ``start`` reaches (the start itself counts as traversable).
    """
    trav = np.asarray(traversable, dtype=bool).copy()
    r, c = int(start[0]), int(start[1])
    trav[r, c] = True
    _, labels = cv2.connectedComponents(trav.view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    return labels == labels[r, c]


def octile_distance(a, b) -> np.ndarray:
    """8-connected grid distance without obstacles, ``max + (sqrt 2 - 1) min`` of the offsets.

    A lower bound of the shortest-path cost between two cells on any mask. ``a``, ``b``:
    ``(..., 2)`` cells; returns ``(...)`` float64.
    """
    d = np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))
    return d.max(axis=-1) + (math.sqrt(2.0) - 1.0) * d.min(axis=-1)


def shortest_paths(traversable: np.ndarray, start: tuple[int, int], goals=None,
                   reachable: np.ndarray | None = None) -> PathField:
    """Costs and predecessors of the shortest 8-connected paths from one cell.

    The start cell is always treated as traversable. Without ``goals`` the search covers every
    reachable cell. With ``goals`` it is goal-bounded (module docstring): the costs and
    predecessors are exact for every goal and for every cell no farther than the farthest
    reachable goal; farther cells may be left at ``inf``. An unreachable goal is ``inf``.

    Args:
        traversable: ``(H, W)`` bool, the cells a path may use.
        start: ``(row, col)`` of the start.
        goals: optional ``(n, 2)`` cells whose costs are needed.
        reachable: optional :func:`reachable_from` of the same mask and start, when the
            caller has it already (it is computed here otherwise).

    Returns:
        :class:`PathField` with costs in cells (multiply by the resolution for a.u.).

    Raises:
        ValueError: if the mask is not 2-D, or the start or a goal lies outside it.
    """
    trav = np.asarray(traversable, dtype=bool)
    if trav.ndim != 2:
        raise ValueError(f"traversable mask must be 2-D, got shape {trav.shape}")
    h, w = trav.shape
    r, c = int(start[0]), int(start[1])
    if not (0 <= r < h and 0 <= c < w):
        raise ValueError(f"start cell {(r, c)} outside the {h} x {w} grid")
    limit = np.inf
    if goals is not None:
        goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
        if goals.size and (goals.min() < 0 or goals[:, 0].max() >= h or goals[:, 1].max() >= w):
            raise ValueError(f"a goal cell lies outside the {h} x {w} grid")
        if reachable is None:
            reachable = reachable_from(trav, (r, c))
        goals = goals[reachable[goals[:, 0], goals[:, 1]]]
        limit = float(octile_distance(goals, (r, c)).max()) if goals.size else 0.0
    trav = trav.copy()
    trav[r, c] = True
    indptr, indices, lens = grid_topology(h, w)
    data = np.where(trav.reshape(-1)[indices], lens, np.inf)
    graph = sp.csr_matrix((data, indices, indptr), shape=(h * w, h * w))
    graph.has_sorted_indices = True
    while True:
        # The 1e-6 keeps a goal whose cost equals the bound inside it despite rounding.
        cost, pred = dijkstra(graph, directed=True, indices=r * w + c, return_predecessors=True,
                              limit=limit + 1e-6)
        if goals is None or np.isfinite(cost[goals[:, 0] * w + goals[:, 1]]).all():
            break
        limit = 2.0 * limit + 1.0
    pred = pred.astype(np.int64)
    pred[pred < 0] = -1
    return PathField(cost.reshape(h, w), pred.reshape(h, w), (r, c))


def extract_path(field: PathField, goal: tuple[int, int]) -> np.ndarray | None:
    """The shortest path from the field's start to ``goal``.

    Args:
        field: a :class:`PathField`.
        goal: ``(row, col)``.

    Returns:
        ``(n, 2)`` int64 ``(row, col)`` cells from start to goal, or None if unreachable.
    """
    h, w = field.cost.shape
    gr, gc = int(goal[0]), int(goal[1])
    if not (0 <= gr < h and 0 <= gc < w) or not np.isfinite(field.cost[gr, gc]):
        return None
    pred = field.predecessor.reshape(-1)
    start = field.start[0] * w + field.start[1]
    node = gr * w + gc
    out = [node]
    while node != start:
        node = int(pred[node])
        out.append(node)
    flat = np.array(out[::-1], dtype=np.int64)
    return np.stack(np.divmod(flat, w), axis=1)


def traversable_space(
    classes: np.ndarray, start: tuple[int, int], robot_radius: float, resolution: float,
    speck_cells: int = 0, also: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Thinned free space, plus an escape zone joining the robot to it when it is off it.

    When the robot's cell is not in the thinned space (the robot stands closer than its radius
    to an obstacle or unknown cell, e.g. after localisation noise or a collision), free cells
    within ``robot_radius + 2`` cells of it are added, so the robot can drive out along free
    space to the nearest thinned cell: those at least as far from the nearest non-free cell
    as the robot's own cell (so it drives away from what it stands next to), or, when they
    do not join the robot to the thinned space, all of them. The start cell itself is always
    traversable.

    Args:
        classes: ``(H, W)`` int8 classes.
        start: ``(row, col)`` of the robot.
        robot_radius: a.u.
        resolution: a.u. per cell.
        speck_cells: unknown specks up to this size count as free
            (:func:`planning.cells.thin_free_space`).
        also: ``(H, W)`` bool cells traversable besides the thinned space (e.g. a
            :func:`trajectory_corridor`), or None.

    Returns:
        ``(traversable (H, W) bool, escape (H, W) bool)``; ``escape`` marks the added cells
        (empty when the robot is on the thinned space).
    """
    thinned = thin_free_space(classes, robot_radius, resolution, speck_cells)
    if also is not None:
        thinned = thinned | also
    escape = np.zeros_like(thinned)
    r, c = start
    if not thinned[r, c]:
        seed = np.zeros(thinned.shape, dtype=np.uint8)
        seed[r, c] = 1
        zone = cv2.dilate(seed, disc_kernel(robot_radius / resolution + 2.0)) > 0
        free = classes == FREE
        escape = zone & free & ~thinned
        # Drive out uphill: only the zone's cells at least as far from every non-free cell
        # as the robot is, so the way out does not graze the obstacle it stands next to
        # (with the whole zone the shortest path hugs a wall corner the robot just hit).
        clear = cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, 5)
        uphill = escape & (clear >= clear[r, c] - 1e-6)
        uphill[r, c] = True
        _, labels = cv2.connectedComponents((thinned | uphill).astype(np.uint8), connectivity=8)
        if np.any(thinned & (labels == labels[r, c])):
            escape = uphill
        escape[r, c] = True
    return thinned | escape, escape


def trajectory_corridor(trajectory, classes: np.ndarray, spec) -> np.ndarray:
    """The free cells on the robot's estimated path so far, ``(H, W)`` bool.

    The polyline through the trajectory's positions, drawn 8-connected on the grid
    (``cv2.polylines``), where the map now holds free cells: ground the robot's centre has
    crossed, so a way back however narrow the map draws the passage it came through (the
    fallback of :func:`planning.candidates.plan_with_fallback`). Positions off the grid are
    clipped to its border (the cells there are not free, so they add nothing).

    Args:
        trajectory: ``(T, 3)`` or ``(T, 2)`` estimated poses in the map frame.
        classes: ``(H, W)`` int8 cell classes.
        spec: the grid.
    """
    traj = np.asarray(trajectory, dtype=np.float64).reshape(-1, np.shape(trajectory)[-1])
    h, w = classes.shape
    row, col = spec.cell_of(traj[:, 0], traj[:, 1])
    pts = np.stack([np.clip(col, 0, w - 1), np.clip(row, 0, h - 1)], axis=1)
    pts = pts.astype(np.int32).reshape(-1, 1, 2)
    line = np.zeros((h, w), dtype=np.uint8)
    cv2.polylines(line, [pts], False, 1, thickness=1, lineType=cv2.LINE_8)
    return (line > 0) & (classes == FREE)


def line_of_sight(traversable: np.ndarray, a, b, samples_per_cell: int = 4) -> bool:
    """True when the straight segment between two cell centres stays on traversable cells.

    Args:
        traversable: ``(H, W)`` bool.
        a: ``(row, col)`` (float allowed).
        b: ``(row, col)``.
        samples_per_cell: samples per cell length along the segment.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    n = math.ceil(np.hypot(*(b - a)) * samples_per_cell) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = np.floor(a + t * (b - a) + 0.5).astype(np.int64)
    h, w = traversable.shape
    if pts.min() < 0 or pts[:, 0].max() >= h or pts[:, 1].max() >= w:
        return False
    return bool(traversable[pts[:, 0], pts[:, 1]].all())


def path_clear(traversable: np.ndarray, cells) -> bool:
    """True when every segment of a polyline of cells stays on traversable cells.

    The mission checks the rest of its plan with this after every step
    (:meth:`experiments.mission.Mission.advance`, trigger ``blocked``).

    Args:
        traversable: ``(H, W)`` bool.
        cells: ``(n, 2)`` ``(row, col)`` polyline vertices (float allowed); with one vertex the
            test is whether its cell is traversable.
    """
    cells = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
    if len(cells) == 1:
        return line_of_sight(traversable, cells[0], cells[0])
    return all(line_of_sight(traversable, a, b) for a, b in itertools.pairwise(cells))


def scan_threats(ranges, bearings, mask, control, radius: float,
                 sample: float = 0.01) -> int:
    """How many returns of a scan the straight part of a control would bring within ``radius``.

    The safety test of a real robot's bumper-free controller, on the raw scan in the robot's
    frame (so neither the map nor the pose estimate enters): a control ``[d, dphi]`` turns
    ``dphi / 2`` in place, then moves ``d`` along the new heading. A return threatens when
    the moving disc's centre comes closer to it than ``radius`` at some point of the move,
    and closer than it is now (a wall the robot drives along, or away from, does not count).

    Args:
        ranges, bearings: ``(M,)`` the scan, bearings relative to the heading.
        mask: ``(M,)`` bool, the real returns.
        control: ``(2,)`` ``[d, dphi]``.
        radius: a.u.
        sample: spacing of the tested points along the move (a.u.).

    Returns:
        The number of threatening returns.
    """
    r = np.asarray(ranges, dtype=np.float64)[np.asarray(mask, dtype=bool)]
    b = np.asarray(bearings, dtype=np.float64)[np.asarray(mask, dtype=bool)]
    d, dphi = float(control[0]), float(control[1])
    if d == 0.0 or r.size == 0:
        return 0
    heading = 0.5 * dphi
    pts = np.stack([r * np.cos(b), r * np.sin(b)], axis=1)  # (n, 2) robot frame
    n = max(1, math.ceil(abs(d) / sample))
    s = np.arange(1, n + 1) / n * d
    path = np.stack([s * math.cos(heading), s * math.sin(heading)], axis=1)  # (k, 2)
    near = np.min(np.hypot(pts[:, None, 0] - path[None, :, 0],
                           pts[:, None, 1] - path[None, :, 1]), axis=1)
    return int(np.sum((near < radius) & (near < r - 1e-3)))


def simplify_path(cells: np.ndarray, traversable: np.ndarray) -> np.ndarray:
    """String pulling: keep the path cells where the straight line of sight breaks.

    Args:
        cells: ``(n, 2)`` int path from :func:`extract_path`.
        traversable: ``(H, W)`` bool, the space the path lies on.

    Returns:
        ``(m, 2)`` int waypoints, a subsequence of ``cells`` with the same first and last cell.
    """
    cells = np.asarray(cells)
    if len(cells) <= 2:
        return cells.copy()
    keep = [0]
    anchor = 0
    j = anchor + 1
    while j < len(cells) - 1:
        if line_of_sight(traversable, cells[anchor], cells[j + 1]):
            j += 1
        else:
            keep.append(j)
            anchor = j
            j = anchor + 1
    keep.append(len(cells) - 1)
    return cells[keep].copy()


def cells_to_points(cells: np.ndarray, spec) -> np.ndarray:
    """Cell centres ``(n, 2)`` ``(row, col)`` -> map-frame points ``(n, 2)`` ``(x, y)``."""
    cells = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
    x = spec.origin_x + (cells[:, 1] + 0.5) * spec.resolution
    y = spec.origin_y + (cells[:, 0] + 0.5) * spec.resolution
    return np.stack([x, y], axis=1)


def controls_toward(
    pose,
    waypoints,
    step_length: float,
    *,
    turn_in_place_above: float = math.pi / 6,
    max_turn: float = math.inf,
    tolerance: float = 0.0,
    max_controls: int = 100_000,
) -> np.ndarray:
    """Controls that drive a pose through waypoints (the scheme in the module docstring).

    Open loop: ``controls_toward(pose, waypoints, step)`` gives the whole control sequence,
    which, applied without noise, ends exactly on the last waypoint (up to rounding). Closed
    loop (mission): call it at every step with the current *estimated* pose and the remaining
    waypoints and execute the first control; leading waypoints within ``tolerance`` of the
    pose count as reached and are skipped, so a noisy pose does not circle a passed waypoint.

    Args:
        pose: ``(3,)`` the start pose ``[x, y, phi]``.
        waypoints: ``(n, 2)`` map-frame points ``(x, y)`` to visit in order.
        step_length: the longest ``d`` of a control (a.u., > 0).
        turn_in_place_above: bearing (rad) above which the robot first turns in place.
        max_turn: the largest rotation of one turn-in-place control (rad, > 0); a longer
            turn becomes several controls (default: no limit).
        tolerance: a waypoint within this distance of the pose counts as reached.
        max_controls: a guard against a non-terminating chase.

    Returns:
        ``(L, 2)`` float64 controls ``[d, dphi]`` (``L = 0`` when all waypoints are reached).

    Raises:
        ValueError: on malformed input, or if the guard is hit.
    """
    pose = np.asarray(pose, dtype=np.float64)
    wps = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be a finite (3,) array, got {pose!r}")
    if not np.all(np.isfinite(wps)):
        raise ValueError("waypoints must be finite")
    if not (step_length > 0 and math.isfinite(step_length)):
        raise ValueError(f"step_length must be > 0, got {step_length}")
    if not max_turn > 0:
        raise ValueError(f"max_turn must be > 0, got {max_turn}")
    eps = 1e-9
    tol = max(float(tolerance), eps)
    k = 0
    while k < len(wps) and math.hypot(*(wps[k] - pose[:2])) <= tol:
        k += 1
    out = []
    while k < len(wps):
        dx, dy = wps[k] - pose[:2]
        dist = math.hypot(dx, dy)
        if dist <= eps:
            k += 1
            continue
        bearing = float(wrap_angle(math.atan2(dy, dx) - pose[2]))
        if abs(bearing) > turn_in_place_above:
            u = (0.0, max(-max_turn, min(max_turn, bearing)))
        elif dist <= step_length:
            u = (dist, 2.0 * bearing)
        else:
            u = (step_length, bearing)
        out.append(u)
        pose = apply_control(pose, u)
        if u[0] == dist:
            pose[:2] = wps[k]  # snap away the rounding of cos/sin so the next bearing is clean
            k += 1
        if len(out) > max_controls:
            raise ValueError(f"controls_toward: no arrival after {max_controls} controls")
    return np.array(out, dtype=np.float64).reshape(-1, 2)
