"""Metrics of a run against the ground truth, in the world frame.

The filter works in the robot's start frame (docs/model.md, "Initialisation and frames"); every
estimate is carried into the world frame through the known true start pose before it is
compared with the truth:

* ``map_to_world``: the map estimate resampled (bilinear) onto the world's grid;
* ``trajectory_to_world``: ``start (+) pose`` for every estimated pose.

Definitions (all on the world grid):

* *reachable free space*: the true free cells 8-connected to the start cell through free
  cells;
* *observable cells*: the reachable free cells and the occupied cells touching them (the
  wall surfaces), i.e. every cell a sensor could ever see from the reachable space;
* ``coverage``: the fraction of the reachable free space the estimate marks free
  (``p < FREE_BELOW``);
* ``map_accuracy``: over the observable cells the estimate has decided (``p < FREE_BELOW`` or
  ``p > OCCUPIED_ABOVE``), the fraction whose class matches the truth;
* ``entropy_observable``: the note's entropy in bits per cell over the observable cells.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = [
    "FREE_BELOW",
    "OCCUPIED_ABOVE",
    "coverage",
    "entropy_bits_np",
    "entropy_observable",
    "map_accuracy",
    "map_to_world",
    "observable_cells",
    "pose_errors",
    "reachable_free",
    "trajectory_to_world",
]

FREE_BELOW = 0.3
OCCUPIED_ABOVE = 0.7


def world_remap(grid, start_pose, world) -> tuple[np.ndarray, np.ndarray]:
    """Where each world cell centre falls on the filter's grid: ``(col, row)`` float32
    ``(Hw, Ww)`` continuous cell coordinates, for :func:`map_to_world` (compute once per
    mission)."""
    xs, ys = world.grid_spec.cell_centres()
    wx, wy = np.meshgrid(xs, ys)
    sx, sy, sphi = np.asarray(start_pose, np.float64)
    c, s = math.cos(sphi), math.sin(sphi)
    lx = c * (wx - sx) + s * (wy - sy)
    ly = -s * (wx - sx) + c * (wy - sy)
    col, row = grid.world_to_cell(lx, ly)
    return col.astype(np.float32), row.astype(np.float32)


def map_to_world(prob, grid, start_pose, world, remap=None) -> np.ndarray:
    """Resample a start-frame map estimate onto the world grid.

    Args:
        prob: ``(H, W)`` occupancy probabilities on ``grid`` (start frame).
        grid: the filter's :class:`~jaxslam.spec.GridSpec`.
        start_pose: ``(3,)`` the true start pose in the world frame.
        world: the :class:`~experiments.sim.world.World`.
        remap: :func:`world_remap` of the same three, when the caller has it.

    Returns:
        ``(Hw, Ww)`` float32 probabilities; 0.5 where the estimate does not reach.
    """
    col, row = world_remap(grid, start_pose, world) if remap is None else remap
    return cv2.remap(np.asarray(prob, np.float32), col, row, interpolation=cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0.5)


def steps_to_fraction(series, fraction: float) -> int | None:
    """The first index at which ``series`` reaches ``fraction`` (None if it never does)."""
    hit = np.nonzero(np.asarray(series) >= fraction)[0]
    return int(hit[0]) if hit.size else None


def trajectory_to_world(poses, start_pose) -> np.ndarray:
    """``start (+) pose`` for start-frame poses ``(T, 3)``; returns ``(T, 3)`` float64."""
    p = np.asarray(poses, np.float64).reshape(-1, 3)
    sx, sy, sphi = np.asarray(start_pose, np.float64)
    c, s = math.cos(sphi), math.sin(sphi)
    x = sx + c * p[:, 0] - s * p[:, 1]
    y = sy + s * p[:, 0] + c * p[:, 1]
    phi = np.mod(p[:, 2] + sphi + np.pi, 2 * np.pi) - np.pi
    return np.stack([x, y, phi], axis=1)


def pose_errors(est, true):
    """Position error (a.u.) and absolute heading error (degrees) per pose, ``(T,)`` each."""
    est = np.asarray(est, np.float64)
    true = np.asarray(true, np.float64)
    pos = np.hypot(est[:, 0] - true[:, 0], est[:, 1] - true[:, 1])
    dh = np.mod(est[:, 2] - true[:, 2] + np.pi, 2 * np.pi) - np.pi
    return pos, np.degrees(np.abs(dh))


def reachable_free(world, start_pose) -> np.ndarray:
    """True free cells 8-connected to the start cell, ``(Hw, Ww)`` bool."""
    free = (~world.occupied).astype(np.uint8)
    _, labels = cv2.connectedComponents(free, connectivity=8)
    i, j = world.cell_of(start_pose[0], start_pose[1])
    lab = labels[int(i), int(j)]
    if lab == 0:
        raise ValueError(f"start pose {tuple(start_pose[:2])} lies in an occupied cell")
    return labels == lab


def observable_cells(world, start_pose) -> np.ndarray:
    """Reachable free cells and the occupied cells touching them, ``(Hw, Ww)`` bool."""
    free = reachable_free(world, start_pose)
    grown = cv2.dilate(free.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return free | (grown & world.occupied)


def coverage(prob_world, world, start_pose) -> float:
    """Fraction of the reachable free space that the estimate marks free."""
    free = reachable_free(world, start_pose)
    return float(np.mean(np.asarray(prob_world)[free] < FREE_BELOW))


def map_accuracy(prob_world, world, start_pose, observed=None) -> float:
    """Fraction of decided observable cells whose class matches the truth.

    Args:
        prob_world: ``(Hw, Ww)`` estimate in the world frame.
        world: the ground truth.
        start_pose: true start pose (defines the observable cells).
        observed: optional ``(Hw, Ww)`` bool restricting the cells further.
    """
    p = np.asarray(prob_world)
    cells = observable_cells(world, start_pose)
    if observed is not None:
        cells &= np.asarray(observed, bool)
    decided = cells & ((p < FREE_BELOW) | (p > OCCUPIED_ABOVE))
    if not decided.any():
        return float("nan")
    return float(np.mean((p[decided] > 0.5) == world.occupied[decided]))


def entropy_bits_np(prob, where=None) -> float:
    """The note's entropy per cell in bits (``H_0 = 1``), over ``where`` (default all)."""
    p = np.clip(np.asarray(prob, np.float64), 1e-12, 1 - 1e-12)
    h = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
    if where is not None:
        h = h[np.asarray(where, bool)]
    return float(np.mean(h))


def entropy_observable(prob_world, world, start_pose) -> float:
    """Entropy in bits per cell over the observable cells of the true map."""
    return entropy_bits_np(prob_world, observable_cells(world, start_pose))
