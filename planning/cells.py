"""Cell classes and thinned free space on a map estimate (the note's section 3.1).

Host-side NumPy/OpenCV; never called under ``jit``. A map estimate is a ``(H, W)`` float array
of occupancy probabilities in the filter's map frame (0.5 = unknown), laid out as
:class:`jaxslam.spec.GridSpec` says (row i along +y, column j along +x).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from jaxslam.spec import GridSpec
from planning.settings import DEFAULT_SETTINGS, PlannerSettings

__all__ = [
    "FREE",
    "OCCUPIED",
    "UNKNOWN",
    "check_map",
    "class_image",
    "classify",
    "disc_kernel",
    "erode_disc",
    "pose_cell",
    "thin_free_space",
    "unknown_specks",
]

FREE = np.int8(0)
UNKNOWN = np.int8(1)
OCCUPIED = np.int8(2)


def check_map(prob, spec: GridSpec | None = None) -> np.ndarray:
    """Validate a map estimate and return it as float64.

    Args:
        prob: ``(H, W)`` occupancy probabilities in [0, 1].
        spec: if given, ``prob`` must have ``spec.shape``.

    Raises:
        ValueError: naming the problem (dimension, shape, non-finite or out-of-range values).
    """
    p = np.asarray(prob, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(f"map estimate must be a 2-D (H, W) array, got shape {p.shape}")
    if spec is not None and p.shape != spec.shape:
        raise ValueError(f"map estimate has shape {p.shape} but the GridSpec says {spec.shape}")
    if p.size == 0:
        raise ValueError("map estimate is empty")
    if not np.all(np.isfinite(p)):
        raise ValueError("map estimate has non-finite values")
    if p.min() < 0.0 or p.max() > 1.0:
        raise ValueError(
            f"map estimate must hold probabilities in [0, 1], got range [{p.min()}, {p.max()}]"
        )
    return p


def classify(prob, settings: PlannerSettings = DEFAULT_SETTINGS) -> np.ndarray:
    """Free / unknown / occupied class of every cell, with the explicit thresholds.

    ``FREE`` where ``p < settings.free_below``, ``OCCUPIED`` where
    ``p > settings.occupied_above``, ``UNKNOWN`` otherwise (see :mod:`planning.settings` for
    why 0.3 / 0.7).

    Args:
        prob: ``(H, W)`` occupancy probabilities.
        settings: the planner settings.

    Returns:
        ``(H, W)`` int8 classes.
    """
    p = check_map(prob)
    classes = np.full(p.shape, UNKNOWN, dtype=np.int8)
    classes[p < settings.free_below] = FREE
    classes[p > settings.occupied_above] = OCCUPIED
    return classes


def class_image(classes: np.ndarray) -> np.ndarray:
    """The uint8 image fed to the edge detector: free 255, unknown 128, occupied 0.

    Args:
        classes: ``(H, W)`` int8 classes.

    Returns:
        ``(H, W)`` uint8.
    """
    lut = np.array([255, 128, 0], dtype=np.uint8)
    return lut[classes]


def disc_kernel(radius_cells: float) -> np.ndarray:
    """Structuring element of the cells whose centre offset has norm ``<= radius_cells``.

    Args:
        radius_cells: the radius in cells (>= 0); below 1 the disc is the single centre cell.

    Returns:
        ``(2r+1, 2r+1)`` uint8 with ``r = floor(radius_cells)``.
    """
    if not (radius_cells >= 0 and math.isfinite(radius_cells)):
        raise ValueError(f"disc radius must be finite and >= 0, got {radius_cells}")
    r = math.floor(radius_cells + 1e-9)
    o = np.arange(-r, r + 1)
    return ((o[:, None] ** 2 + o[None, :] ** 2) <= radius_cells**2 + 1e-9).astype(np.uint8)


def erode_disc(mask: np.ndarray, radius: float, resolution: float) -> np.ndarray:
    """Cells whose every cell within ``radius`` (a.u., centre to centre) is in ``mask``.

    Everything outside the grid counts as not in ``mask``.

    Args:
        mask: ``(H, W)`` bool.
        radius: a.u. (>= 0).
        resolution: the cell size in a.u.

    Returns:
        ``(H, W)`` bool.
    """
    kernel = disc_kernel(radius / resolution)
    out = cv2.erode(np.asarray(mask).astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT,
                    borderValue=0)
    return out.astype(bool)


def thin_free_space(classes: np.ndarray, robot_radius: float, resolution: float,
                    speck_cells: int = 0) -> np.ndarray:
    """Free space eroded by the robot's disc (the note: "thinned accordingly").

    A cell is kept when every cell whose centre lies within ``robot_radius`` of its centre is
    free; unknown and occupied cells, and everything outside the grid, are not traversable.
    With ``speck_cells > 0``, unknown *specks* (8-connected unknown components of at most that
    many cells whose every neighbour is free) count as free for the erosion. Single cells that
    the particles disagree on (their average occupancy between the thresholds) dot the free
    space of a SLAM map, and each would punch a hole of the robot's size into it: two of them
    in a doorway close the door. A speck of unknown in free space cannot hide an obstacle
    bigger than itself; occupied cells always stay obstacles.

    Args:
        classes: ``(H, W)`` int8 classes.
        robot_radius: the robot's radius in a.u. (>= 0).
        resolution: the cell size in a.u.
        speck_cells: largest unknown speck treated as free (0: none).

    Returns:
        ``(H, W)`` bool, the thinned free space.
    """
    free = classes == FREE
    if speck_cells > 0:
        free = free | unknown_specks(classes, speck_cells)
    return erode_disc(free, robot_radius, resolution)


def unknown_specks(classes: np.ndarray, max_cells: int) -> np.ndarray:
    """Unknown components of at most ``max_cells`` cells enclosed by free cells, ``(H, W)`` bool.

    A component is enclosed when all cells 8-adjacent to it are free and it does not touch the
    grid's border.
    """
    unknown = (classes == UNKNOWN).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(unknown, connectivity=8)
    small = np.zeros(n, bool)
    small[1:] = stats[1:, cv2.CC_STAT_AREA] <= max_cells
    if not small.any():
        return np.zeros(classes.shape, bool)
    cand = small[labels]
    # Components next to a non-free, non-candidate cell (occupied, a big unknown region, the
    # border) are not specks: dilate the "blocking" cells and drop the labels they touch.
    blocking = ~((classes == FREE) | cand)
    blocking = np.pad(blocking, 1, constant_values=True)
    near = cv2.dilate(blocking.astype(np.uint8), np.ones((3, 3), np.uint8))[1:-1, 1:-1] > 0
    touched = np.unique(labels[cand & near])
    small[touched] = False
    return small[labels]


def pose_cell(pose, spec: GridSpec) -> tuple[int, int]:
    """The ``(row, col)`` of the cell holding a pose's position.

    Args:
        pose: ``(3,)`` or ``(2,)`` position/pose in the map frame.
        spec: the grid.

    Raises:
        ValueError: if the pose is malformed or outside the grid.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape not in ((2,), (3,)) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be a finite (3,) [x, y, phi] array, got {pose!r}")
    row, col = spec.cell_of(pose[0], pose[1])
    if not spec.contains(row, col):
        x0, x1, y0, y1 = spec.extent
        raise ValueError(
            f"pose ({pose[0]:.3f}, {pose[1]:.3f}) lies outside the grid [{x0}, {x1}] x [{y0}, {y1}]"
        )
    return int(row), int(col)
