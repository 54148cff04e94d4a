"""Settings of the host-side planner (the note's section 3.1), one frozen dataclass.

All lengths are in a.u. (the map's units) and are converted to cells with the grid resolution
where they are used. Defaults follow the note where it gives a number (clusters of at most 14
cells are dropped; the mission ends when no cluster has more) and docs/model.md elsewhere.

Cell classes on a probability-valued map estimate are decided by two explicit thresholds
(frontier detectors that expect a ternary map break on probabilities, so we never pass the raw
probabilities to the edge detector):

* free      ``p <  free_below``       (default 0.3)
* occupied  ``p >  occupied_above``   (default 0.7)
* unknown   otherwise (an unobserved cell stays at exactly 0.5).

Why 0.3 / 0.7: the filter clamps log-odds at ``|l| <= 7``; a free cell seen once by a
``P_d = 0.8`` sensor drops to ``l = log(0.2) = -1.6``, i.e. ``p = 0.17``, so one look is enough
to call it free, while an occupied cell seen once jumps above 0.99. The map estimate is the
particles' average, so a cell on which the particles disagree (half think "wall", half "free",
mean about 0.58) stays unknown: the planner neither drives through it nor treats it as mapped.
"""

from __future__ import annotations

import dataclasses
import math

__all__ = ["DEFAULT_SETTINGS", "PlannerSettings"]


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
    """Thresholds, sizes and limits of the planner.

    Attributes:
        free_below: a cell with occupancy ``p < free_below`` is free.
        occupied_above: a cell with ``p > occupied_above`` is occupied; cells in between
            are unknown.
        canny_low: lower hysteresis threshold of ``cv2.Canny`` on the class image
            (free = 255, unknown = 128, occupied = 0; a free/unknown step gives a Sobel
            magnitude of about 512, so any threshold below that keeps every such step).
        canny_high: upper hysteresis threshold of ``cv2.Canny``.
        min_cluster_size: clusters of frontier cells with at most this many cells are
            dropped (the note: 14); the mission ends when no cluster has more.
        occupied_clearance: a frontier cell lies more than this many cells (Chebyshev) from
            every occupied cell (1: "not next to an occupied cell"). The filter's walls are
            a blurred band two or three cells thick with an unobservable unknown interior;
            where the band has a gap, free cells touch that interior and look like a
            frontier that no viewpoint can clear. Missions use 3 for that reason.
        robot_radius: free space is eroded by a disc of this radius (a.u.) before path
            search (the note: "thinned accordingly"); every path cell then keeps all cells
            within this distance free.
        reach_margin: a frontier cell counts as reachable when a reachable thinned cell lies
            within ``robot_radius + reach_margin`` of it (the thinned space never touches a
            frontier cell itself, which borders unknown space); the path goes to that cell.
        unknown_speck_cells: before thinning, unknown components of at most this many cells
            enclosed by free cells count as free (:func:`planning.cells.thin_free_space`):
            cells the particles disagree on dot a SLAM map, and each would otherwise cut a
            robot-sized hole into the free space (0: off).
        step_length: the longest distance ``d`` of one control (a.u.); each control is one
            time step of the mission.
        turn_in_place_above: a waypoint whose bearing from the heading exceeds this (rad) is
            first faced by a pure rotation ``(0, bearing)``; below it the turn is blended
            into the move (see :func:`planning.paths.controls_toward`).
        max_turn: the largest rotation (rad) of one turn-in-place control; longer turns are
            split, so a scan is filtered after each part. Default pi/6: with the default
            motion noise (5 % of the turn) one 85 deg turn at the start of a paper-office
            mission left the estimate 8 deg off, beyond the refined proposal's reach, and
            the mission never recovered (seed 3, 13 collisions).
        k_max: K, the fixed number of candidate slots in a padded batch.
        l_max: L, the fixed number of control slots per candidate; longer paths are cut
            to their first ``l_max`` controls (flagged ``truncated``).
        n_revisit: the most place re-visiting candidates per decision.
        revisit_min_distance: a re-visit target is at least this far (a.u.) from the robot.
        revisit_min_age: a re-visit target is a trajectory pose at least this many steps old.
        revisit_window: radius (a.u.) of the disc around a trajectory pose whose cells must be
            mostly known for the place to count as well mapped.
        revisit_known_fraction: the fraction of non-unknown cells required in that disc.
        blacklist_radius: a frontier cluster whose target lies within this distance (a.u.) of
            a blacklisted point is skipped.
        blacklist_duration: how long (in the caller's clock units, the mission loop's step
            counter) a failed target stays blacklisted.
    """

    free_below: float = 0.3
    occupied_above: float = 0.7
    canny_low: float = 100.0
    canny_high: float = 200.0
    min_cluster_size: int = 14
    occupied_clearance: int = 1
    robot_radius: float = 0.15
    reach_margin: float = 0.05
    unknown_speck_cells: int = 4
    step_length: float = 0.1
    turn_in_place_above: float = math.pi / 6
    max_turn: float = math.pi / 6
    k_max: int = 12
    l_max: int = 120
    n_revisit: int = 3
    revisit_min_distance: float = 1.0
    revisit_min_age: int = 20
    revisit_window: float = 0.4
    revisit_known_fraction: float = 0.9
    blacklist_radius: float = 0.3
    blacklist_duration: int = 200

    def __post_init__(self):
        def bad(name, what):
            raise ValueError(f"PlannerSettings.{name} must be {what}, got {getattr(self, name)!r}")

        for name in dataclasses.fields(self):
            v = getattr(self, name.name)
            if isinstance(v, float) and not math.isfinite(v):
                bad(name.name, "finite")
        if not 0.0 < self.free_below <= 0.5:
            bad("free_below", "in (0, 0.5]")
        if not 0.5 <= self.occupied_above < 1.0:
            bad("occupied_above", "in [0.5, 1)")
        if not 0 <= self.canny_low <= self.canny_high:
            bad("canny_low", "in [0, canny_high]")
        if self.min_cluster_size < 0:
            bad("min_cluster_size", ">= 0")
        if self.occupied_clearance < 0:
            bad("occupied_clearance", ">= 0")
        if self.robot_radius < 0:
            bad("robot_radius", ">= 0")
        if self.reach_margin < 0:
            bad("reach_margin", ">= 0")
        if self.unknown_speck_cells < 0:
            bad("unknown_speck_cells", ">= 0")
        if not self.step_length > 0:
            bad("step_length", "> 0")
        if not 0 <= self.turn_in_place_above <= math.pi:
            bad("turn_in_place_above", "in [0, pi]")
        if not 0 < self.max_turn <= math.pi:
            bad("max_turn", "in (0, pi]")
        if self.k_max < 1:
            bad("k_max", ">= 1")
        if self.l_max < 1:
            bad("l_max", ">= 1")
        if not 0 <= self.n_revisit <= self.k_max:
            bad("n_revisit", "in [0, k_max]")
        for name in ("revisit_min_distance", "revisit_window", "blacklist_radius"):
            if getattr(self, name) < 0:
                bad(name, ">= 0")
        if self.revisit_min_age < 0:
            bad("revisit_min_age", ">= 0")
        if not 0 <= self.revisit_known_fraction <= 1:
            bad("revisit_known_fraction", "in [0, 1]")
        if self.blacklist_duration < 0:
            bad("blacklist_duration", ">= 0")


DEFAULT_SETTINGS = PlannerSettings()
"""The defaults, shared as the default argument of the planning functions."""
