"""Frontier cells, their clusters and the termination test (the note's section 3.1 and 4).

Frontier cells are found as in the note, with the Canny edge detector on the map image, but
the image is the *class* image (free / unknown / occupied decided by explicit thresholds, see
:mod:`planning.settings`), not the raw probabilities: a probability-valued map has soft,
uneven steps on which edge thresholds mean nothing.

A frontier cell is a **free** cell that

* has an unknown 4-neighbour (it lies on the free/unknown boundary),
* lies within one cell (8-neighbourhood) of a Canny edge pixel: Canny's non-maximum
  suppression puts a step edge on either side of the step, so the one-cell tolerance makes the
  result independent of which side it picked,
* has no occupied cell among its 8 neighbours.

Clusters are the 8-connected components of frontier cells; clusters of at most
``min_cluster_size`` cells (the note: 14) are dropped, and the mission ends when no cluster is
left (:func:`termination`).
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from planning.cells import FREE, OCCUPIED, UNKNOWN, class_image, classify
from planning.settings import DEFAULT_SETTINGS, PlannerSettings

__all__ = ["FrontierResult", "Termination", "find_frontiers", "frontier_cells", "termination"]

_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=np.uint8)
_SQUARE = np.ones((3, 3), dtype=np.uint8)


class FrontierResult(NamedTuple):
    """Frontier cells and their clusters on one map estimate.

    Attributes:
        classes: cell classes (``planning.cells.FREE/UNKNOWN/OCCUPIED``).  shape=(H, W), int8
        frontier: frontier-cell mask.                                     shape=(H, W), bool
        labels: cluster label of each frontier cell, 0 elsewhere; labels run
            ``1 .. n_clusters``.                                          shape=(H, W), int32
        sizes: cell count of cluster ``c`` at index ``c - 1``.            shape=(C,), int64
        centres: mean ``(row, col)`` of each cluster, same indexing.      shape=(C, 2), float64
        kept: labels of the clusters with more than ``min_cluster_size`` cells, largest
            first.                                                        shape=(C',), int64
    """

    classes: np.ndarray
    frontier: np.ndarray
    labels: np.ndarray
    sizes: np.ndarray
    centres: np.ndarray
    kept: np.ndarray


class Termination(NamedTuple):
    """Outcome of the termination test.

    Attributes:
        done: True when the mission should end.
        reason: one line saying why (or why not).
        largest: cell count of the largest cluster (0 if none).
    """

    done: bool
    reason: str
    largest: int


def frontier_cells(classes: np.ndarray, settings: PlannerSettings = DEFAULT_SETTINGS) -> np.ndarray:
    """Frontier-cell mask of a class map (see the module docstring for the definition).

    Args:
        classes: ``(H, W)`` int8 classes from :func:`planning.cells.classify`.
        settings: Canny thresholds.

    Returns:
        ``(H, W)`` bool.
    """
    img = class_image(classes)
    edges = cv2.Canny(img, settings.canny_low, settings.canny_high, L2gradient=True)
    near_edge = cv2.dilate(edges, _SQUARE, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    unknown = (classes == UNKNOWN).astype(np.uint8)
    occupied = (classes == OCCUPIED).astype(np.uint8)
    next_to_unknown = cv2.dilate(unknown, _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    k = 2 * int(settings.occupied_clearance) + 1
    next_to_occupied = cv2.dilate(occupied, np.ones((k, k), np.uint8),
                                  borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return (classes == FREE) & (next_to_unknown > 0) & near_edge & (next_to_occupied == 0)


def find_frontiers(prob, settings: PlannerSettings = DEFAULT_SETTINGS) -> FrontierResult:
    """Classify cells, find frontier cells and cluster them by 8-connectivity.

    Args:
        prob: ``(H, W)`` occupancy probabilities (the map estimate).
        settings: thresholds and ``min_cluster_size``.

    Returns:
        :class:`FrontierResult`.
    """
    classes = classify(prob, settings)
    frontier = frontier_cells(classes, settings)
    _, labels, stats, centroids = cv2.connectedComponentsWithStats(
        frontier.astype(np.uint8), connectivity=8, ltype=cv2.CV_32S
    )
    sizes = stats[1:, cv2.CC_STAT_AREA].astype(np.int64)
    centres = centroids[1:, ::-1].astype(np.float64)  # OpenCV gives (x=col, y=row)
    big = np.nonzero(sizes > settings.min_cluster_size)[0]
    kept = (big[np.argsort(-sizes[big], kind="stable")] + 1).astype(np.int64)
    return FrontierResult(classes, frontier, labels.astype(np.int32), sizes, centres, kept)


def termination(
    frontiers: FrontierResult,
    settings: PlannerSettings = DEFAULT_SETTINGS,
    n_reachable: int | None = None,
) -> Termination:
    """The note's termination test: stop when no cluster has more than 14 cells.

    Args:
        frontiers: the current :class:`FrontierResult`.
        settings: ``min_cluster_size``.
        n_reachable: optionally, the number of exploration candidates that could actually be
            planned (from :func:`planning.candidates.plan_candidates`); when every kept cluster
            is unreachable or blacklisted the mission also stops, so it cannot stall.

    Returns:
        :class:`Termination`.
    """
    largest = int(frontiers.sizes.max()) if frontiers.sizes.size else 0
    m = settings.min_cluster_size
    if frontiers.sizes.size == 0:
        return Termination(True, "no cluster: the map has no frontier cells", 0)
    if frontiers.kept.size == 0:
        return Termination(
            True, f"no cluster: no cluster has more than {m} cells (largest {largest})", largest
        )
    if n_reachable is not None and n_reachable == 0:
        return Termination(
            True,
            f"unreachable: all {frontiers.kept.size} clusters with more than {m} cells are "
            "unreachable or blacklisted",
            largest,
        )
    return Termination(
        False,
        f"{frontiers.kept.size} clusters with more than {m} cells (largest {largest})",
        largest,
    )
