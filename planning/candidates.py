"""Candidate actions at a decision (the note's section 3.1), as one padded batch.

One file, over 400 lines, because the exploration and re-visiting actions share one padded
batch, one path search and one set of size and safety rules; a third of it is documentation.

From a map estimate and the estimated pose this module builds

* **exploration actions**: a shortest path on the thinned free space to the destination of
  each frontier cluster that survives the size filter, and
* **place re-visiting actions**: paths back to earlier, well-mapped places of the estimated
  trajectory, spread out and away from the robot,

turns each path into controls of at most one step length (:func:`planning.paths.controls_toward`)
and packs them into fixed-size arrays ``controls (K, L, 2)`` float32 and ``mask (K, L)`` bool
(``K = k_max``, ``L = l_max``), so the jitted reward sees the same shapes at every decision.

Destination of a cluster: its cells are taken in order of distance to the cluster's centre,
and the first one that the robot can reach is the cluster's *target*. The thinned space keeps
the robot's radius away from unknown cells, so no frontier cell is itself on it; a frontier
cell counts as reachable when a cell reachable from the robot on the thinned space lies within
``robot_radius + reach_margin`` of it, and the path's end (the *destination*) is the nearest
such cell. (With ``robot_radius = 0`` and ``reach_margin = 0`` the destination is the target.)

Exploration candidates are ranked by path length (nearest first); when more clusters survive
than slots are left after the re-visiting candidates, the farthest are dropped and reported.
A path longer than ``l_max`` controls is cut to its first ``l_max`` (the robot follows those
and decides again) and flagged in ``truncated``.

Why one file of over 400 lines: the candidate batch is built in one pass over one decision's
map (frontier destinations, re-visit targets, paths, blacklist, padding); splitting it would
pass its intermediate rasters between modules.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
from scipy import ndimage

from jaxslam.spec import GridSpec
from planning.cells import UNKNOWN, check_map, pose_cell
from planning.frontiers import FrontierResult, Termination, find_frontiers, termination
from planning.paths import (
    PathField,
    cells_to_points,
    controls_toward,
    extract_path,
    reachable_from,
    shortest_paths,
    simplify_path,
    trajectory_corridor,
    traversable_space,
)
from planning.settings import DEFAULT_SETTINGS, PlannerSettings

__all__ = [
    "Blacklist",
    "Candidates",
    "Skipped",
    "plan_candidates",
    "plan_with_fallback",
    "revisit_targets",
]


class Blacklist:
    """Targets the robot failed to reach, each banned near its position for a while.

    The mission loop keeps one and calls :meth:`add` when it gives up on a candidate (e.g. no
    progress for some steps); :func:`plan_candidates` then skips clusters and re-visit places
    whose target or destination lies within ``radius`` of an active entry.

    A ban can be lifted once (:meth:`lift`): a ban added later within ``radius`` of a lifted
    point is final. The mission lifts the active bans before it would end with only banned
    clusters left, since the map has changed since they were added.

    Args:
        radius: a.u.
        duration: how long an entry stays active, in the caller's clock (the mission step).
    """

    def __init__(self, radius: float, duration: int):
        if not (radius >= 0 and math.isfinite(radius)):
            raise ValueError(f"blacklist radius must be >= 0, got {radius}")
        if duration < 0:
            raise ValueError(f"blacklist duration must be >= 0, got {duration}")
        self.radius = float(radius)
        self.duration = int(duration)
        self._points: list[tuple[float, float, int, bool]] = []  # (x, y, expires at, final)
        self._lifted: list[tuple[float, float]] = []

    @classmethod
    def from_settings(cls, settings: PlannerSettings) -> Blacklist:
        return cls(settings.blacklist_radius, settings.blacklist_duration)

    def add(self, point, now: int) -> None:
        """Ban the neighbourhood of a map-frame point ``(2,)`` from ``now`` on."""
        p = np.asarray(point, dtype=np.float64).reshape(-1)[:2]
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"blacklist point must be a finite (x, y), got {point!r}")
        final = any(math.hypot(p[0] - x, p[1] - y) <= self.radius for x, y in self._lifted)
        self._points.append((float(p[0]), float(p[1]), int(now) + self.duration, final))

    def lift(self, now: int) -> int:
        """Lift the active bans that were never lifted before; returns how many were lifted.

        A ban is final (never lifted) when it was added within ``radius`` of a point lifted
        earlier: the robot went back and failed there again.
        """
        self._forget_expired(now)
        gone = [e for e in self._points if not e[3]]
        self._lifted.extend((e[0], e[1]) for e in gone)
        self._points = [e for e in self._points if e[3]]
        return len(gone)

    def _forget_expired(self, now: int) -> None:
        self._points = [e for e in self._points if e[2] > now]

    def active(self, now: int) -> np.ndarray:
        """``(n, 2)`` the points still banned at ``now`` (expired ones are forgotten)."""
        self._forget_expired(now)
        return np.array([e[:2] for e in self._points], dtype=np.float64).reshape(-1, 2)

    def contains(self, point, now: int) -> bool:
        """True when a map-frame point lies within ``radius`` of an active entry."""
        pts = self.active(now)
        if len(pts) == 0:
            return False
        p = np.asarray(point, dtype=np.float64).reshape(-1)[:2]
        return bool(np.min(np.hypot(*(pts - p).T)) <= self.radius)

    def __len__(self) -> int:
        return len(self._points)


@dataclasses.dataclass(frozen=True)
class Skipped:
    """A cluster or place that got no candidate, and why.

    Attributes:
        kind: ``'explore'`` or ``'revisit'``.
        label: frontier cluster label (0 for a re-visit place).
        size: cluster cell count (0 for a re-visit place).
        point: ``(2,)`` map-frame point of the cluster's centre or the place.
        reason: ``'unreachable'``, ``'blacklisted'``, ``'no_motion'`` (the destination is the
            robot's own cell) or ``'over_k_max'``.
    """

    kind: str
    label: int
    size: int
    point: np.ndarray
    reason: str


@dataclasses.dataclass(frozen=True)
class Candidates:
    """The padded candidate batch of one decision and what it was built from.

    The first ``n = valid.sum()`` slots are the candidates, in the order of the lists below;
    the rest are padding (mask all False).

    Attributes:
        controls: ``[d, dphi]`` per step, zero in padding.        shape=(K, L, 2), float32
        mask: True for a real control.                             shape=(K, L), bool
        valid: True for a real candidate.                          shape=(K,), bool
        kinds: ``'explore'`` / ``'revisit'``, length n.
        paths: full 8-connected cell paths as map-frame cell centres, n arrays ``(m, 2)``.
        waypoints: simplified paths (string pulled), n arrays ``(m', 2)``; the first point is
            the robot's cell centre; the controls follow ``waypoints[1:]``.
        targets: the frontier cell (explore) or trajectory position (revisit).   shape=(n, 2)
        destinations: the cells the paths end at, map frame.                     shape=(n, 2)
        cluster_labels: frontier cluster label, 0 for revisit.                    shape=(n,)
        cluster_sizes: cluster cell count, 0 for revisit.                         shape=(n,)
        path_lengths: shortest-path cost in a.u. (8-connected, Euclidean steps).  shape=(n,)
        n_controls: controls of the full path before cutting to L.                shape=(n,)
        truncated: True where ``n_controls > L``.                                 shape=(n,)
        skipped: clusters and places left out, with reasons.
        frontiers: the :class:`planning.frontiers.FrontierResult` of this map.
        termination: the termination test, counting only plannable clusters.
        field: the goal-bounded shortest-path field from the robot (exact up to the farthest
            destination's cost; for plots and diagnostics).
        traversable: ``(H, W)`` bool, the space the paths were searched on.
        escape: ``(H, W)`` bool, the part of ``traversable`` that is the robot's escape zone
            (:func:`planning.paths.traversable_space`; empty when the robot stands on the
            thinned space).
    """

    controls: np.ndarray
    mask: np.ndarray
    valid: np.ndarray
    kinds: list
    paths: list
    waypoints: list
    targets: np.ndarray
    destinations: np.ndarray
    cluster_labels: np.ndarray
    cluster_sizes: np.ndarray
    path_lengths: np.ndarray
    n_controls: np.ndarray
    truncated: np.ndarray
    skipped: list
    frontiers: FrontierResult
    termination: Termination
    field: PathField
    traversable: np.ndarray
    escape: np.ndarray

    @property
    def n(self) -> int:
        return int(self.valid.sum())


def _nearest_reachable(reachable: np.ndarray):
    """Distance (cells) to and index of the nearest reachable cell, for every cell."""
    dist, idx = ndimage.distance_transform_edt(~reachable, return_indices=True)
    return dist, idx


def revisit_targets(
    trajectory,
    classes: np.ndarray,
    spec: GridSpec,
    pose,
    settings: PlannerSettings = DEFAULT_SETTINGS,
) -> np.ndarray:
    """Indices of trajectory poses to go back to: earlier, well mapped, spread out.

    A pose qualifies when it is at least ``revisit_min_age`` steps old, at least
    ``revisit_min_distance`` from the robot, inside the grid, and at least
    ``revisit_known_fraction`` of the cells in the square of half-side ``revisit_window``
    around it are known (free or occupied). Among those, up to ``n_revisit`` are picked by
    farthest-point sampling (each next pick maximises its distance to the robot and to the
    earlier picks), stopping when no pose is ``revisit_min_distance`` from all of them.

    Args:
        trajectory: ``(T, 3)`` estimated poses so far, oldest first.
        classes: ``(H, W)`` int8 classes.
        spec: the grid.
        pose: ``(3,)`` the current estimated pose.
        settings: the planner settings.

    Returns:
        ``(k,)`` int64 indices into the trajectory, ``k <= n_revisit``.
    """
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != 3 or not np.all(np.isfinite(traj)):
        raise ValueError(f"trajectory must be a finite (T, 3) array, got shape {traj.shape}")
    t = len(traj)
    n_old = t - settings.revisit_min_age
    if n_old <= 0 or settings.n_revisit == 0:
        return np.zeros(0, dtype=np.int64)
    cand = np.arange(n_old)
    xy = traj[:n_old, :2]
    row, col = spec.cell_of(xy[:, 0], xy[:, 1])
    inside = spec.contains(row, col)
    robot = np.asarray(pose, dtype=np.float64)[:2]
    far = np.hypot(*(xy - robot).T) >= settings.revisit_min_distance
    ok = inside & far
    if not ok.any():
        return np.zeros(0, dtype=np.int64)
    known = cv2.integral((classes != UNKNOWN).astype(np.uint8))  # (H+1, W+1)
    half = round(settings.revisit_window / spec.resolution)
    r0 = np.clip(row - half, 0, spec.height)
    r1 = np.clip(row + half + 1, 0, spec.height)
    c0 = np.clip(col - half, 0, spec.width)
    c1 = np.clip(col + half + 1, 0, spec.width)
    total = (half * 2 + 1) ** 2  # cells outside the grid count as not known
    count = known[r1, c1] - known[r0, c1] - known[r1, c0] + known[r0, c0]
    ok &= count >= settings.revisit_known_fraction * total
    cand, xy = cand[ok], xy[ok]
    if len(cand) == 0:
        return np.zeros(0, dtype=np.int64)
    dmin = np.hypot(*(xy - robot).T)
    picks = []
    for _ in range(settings.n_revisit):
        k = int(np.argmax(dmin))
        if dmin[k] < settings.revisit_min_distance:
            break
        picks.append(cand[k])
        dmin = np.minimum(dmin, np.hypot(*(xy - xy[k]).T))
    return np.array(picks, dtype=np.int64)


def plan_candidates(
    prob,
    spec: GridSpec,
    pose,
    trajectory=None,
    settings: PlannerSettings = DEFAULT_SETTINGS,
    blacklist: Blacklist | None = None,
    now: int = 0,
    frontiers: FrontierResult | None = None,
    corridor: np.ndarray | None = None,
) -> Candidates:
    """All candidate actions at one decision, padded to ``(k_max, l_max)``.

    Args:
        prob: ``(H, W)`` map estimate (occupancy probability, 0.5 unknown) in the map frame.
        spec: its :class:`jaxslam.spec.GridSpec`.
        pose: ``(3,)`` the estimated robot pose in the map frame.
        trajectory: ``(T, 3)`` the estimated trajectory so far (for re-visiting), or None.
        settings: the planner settings.
        blacklist: failed targets to avoid, or None.
        now: the caller's clock for the blacklist.
        frontiers: :func:`planning.frontiers.find_frontiers` of ``prob`` with ``settings``
            when the caller has it already (a mission finds them after every step); None:
            found here. Frontiers do not depend on ``settings.robot_radius``.
        corridor: ``(H, W)`` bool cells traversable besides the thinned free space
            (:func:`planning.paths.trajectory_corridor`, :func:`plan_with_fallback`'s last
            try), or None.

    Returns:
        :class:`Candidates`.

    Raises:
        ValueError: on a malformed map, pose or trajectory, or a pose outside the grid.
    """
    p = check_map(prob, spec)
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be a finite (3,) [x, y, phi] array, got {pose!r}")
    start = pose_cell(pose, spec)
    res = spec.resolution
    fr = find_frontiers(p, settings) if frontiers is None else frontiers
    tol = (settings.robot_radius + settings.reach_margin) / res + 1e-9
    trav, escape = traversable_space(fr.classes, start, settings.robot_radius, res,
                                     settings.unknown_speck_cells, also=corridor)
    reachable = reachable_from(trav, start)
    near_dist, near_idx = _nearest_reachable(reachable)

    def to_point(cell):
        return cells_to_points(np.asarray(cell)[None], spec)[0]

    def banned(*points):
        return blacklist is not None and any(blacklist.contains(q, now) for q in points)

    skipped: list[Skipped] = []
    # --- exploration: one target per kept cluster
    explore = []  # (cost, label, size, target_cell, dest_cell)
    if fr.kept.size:
        fcells = np.argwhere(fr.frontier)
        flabels = fr.labels[fcells[:, 0], fcells[:, 1]]
        for lab in fr.kept:
            cells = fcells[flabels == lab]
            size = int(fr.sizes[lab - 1])
            centre = fr.centres[lab - 1]
            order = np.argsort(np.hypot(*(cells - centre).T), kind="stable")
            cells = cells[order]
            ok = near_dist[cells[:, 0], cells[:, 1]] <= tol
            if not ok.any():
                skipped.append(Skipped("explore", int(lab), size, to_point(centre), "unreachable"))
                continue
            target = cells[int(np.argmax(ok))]
            dest = near_idx[:, target[0], target[1]]
            if banned(to_point(target), to_point(dest)):
                skipped.append(Skipped("explore", int(lab), size, to_point(centre), "blacklisted"))
                continue
            if tuple(dest) == start:
                skipped.append(Skipped("explore", int(lab), size, to_point(centre), "no_motion"))
                continue
            explore.append([0.0, int(lab), size, target, dest])
    # --- place re-visiting
    revisit = []  # (cost, 0, 0, target_point, dest_cell)
    if trajectory is not None:
        traj = np.asarray(trajectory, dtype=np.float64)
        for k in revisit_targets(traj, fr.classes, spec, pose, settings):
            cell = pose_cell(traj[k], spec)
            point = traj[k, :2].copy()
            if near_dist[cell] > tol:
                skipped.append(Skipped("revisit", 0, 0, point, "unreachable"))
                continue
            dest = near_idx[:, cell[0], cell[1]]
            if banned(point, to_point(dest)):
                skipped.append(Skipped("revisit", 0, 0, point, "blacklisted"))
                continue
            if tuple(dest) == start:
                skipped.append(Skipped("revisit", 0, 0, point, "no_motion"))
                continue
            revisit.append([0.0, 0, 0, point, dest])
    # One goal-bounded search serves every destination (exact costs, planning.paths).
    dests = np.array([e[4] for e in explore + revisit], dtype=np.int64).reshape(-1, 2)
    field = shortest_paths(trav, start, goals=dests, reachable=reachable)
    for e in explore + revisit:
        e[0] = float(field.cost[e[4][0], e[4][1]])
    explore.sort(key=lambda e: e[0])
    n_explore = min(len(explore), settings.k_max - min(len(revisit), settings.n_revisit))
    for e in explore[n_explore:]:
        skipped.append(Skipped("explore", e[1], e[2], to_point(fr.centres[e[1] - 1]), "over_k_max"))
    chosen = [("explore", e) for e in explore[:n_explore]]
    chosen += [("revisit", e) for e in revisit[: settings.k_max - n_explore]]

    k_max, l_max = settings.k_max, settings.l_max
    controls = np.zeros((k_max, l_max, 2), dtype=np.float32)
    mask = np.zeros((k_max, l_max), dtype=bool)
    valid = np.zeros(k_max, dtype=bool)
    kinds, paths, wps, targets, dests = [], [], [], [], []
    labels, sizes, lengths, n_ctrl = [], [], [], []
    for slot, (kind, (cost, lab, size, target, dest)) in enumerate(chosen):
        cells = extract_path(field, dest)
        way = simplify_path(cells, trav)
        way_pts = cells_to_points(way, spec)
        u = controls_toward(
            pose,
            way_pts[1:],
            settings.step_length,
            turn_in_place_above=settings.turn_in_place_above,
            max_turn=settings.max_turn,
        )
        n = min(len(u), l_max)
        controls[slot, :n] = u[:n]
        mask[slot, :n] = True
        valid[slot] = True
        kinds.append(kind)
        paths.append(cells_to_points(cells, spec))
        wps.append(way_pts)
        targets.append(to_point(target) if kind == "explore" else target)
        dests.append(to_point(dest))
        labels.append(lab)
        sizes.append(size)
        lengths.append(cost * res)
        n_ctrl.append(len(u))
    n_ctrl = np.array(n_ctrl, dtype=np.int64)
    term = termination(
        fr,
        settings,
        n_reachable=sum(1 for k in kinds if k == "explore")
        + sum(1 for s in skipped if s.reason == "over_k_max"),
    )
    return Candidates(
        controls=controls,
        mask=mask,
        valid=valid,
        kinds=kinds,
        paths=paths,
        waypoints=wps,
        targets=np.array(targets, dtype=np.float64).reshape(-1, 2),
        destinations=np.array(dests, dtype=np.float64).reshape(-1, 2),
        cluster_labels=np.array(labels, dtype=np.int64),
        cluster_sizes=np.array(sizes, dtype=np.int64),
        path_lengths=np.array(lengths, dtype=np.float64),
        n_controls=n_ctrl,
        truncated=n_ctrl > l_max,
        skipped=skipped,
        frontiers=fr,
        termination=term,
        field=field,
        traversable=trav,
        escape=escape,
    )


def plan_with_fallback(
    prob: np.ndarray,
    spec: GridSpec,
    pose,
    trajectory,
    settings: PlannerSettings,
    tight_radius: float | None,
    blacklist: Blacklist | None = None,
    now: int = 0,
    frontiers: FrontierResult | None = None,
) -> tuple[Candidates, bool]:
    """:func:`plan_candidates`, again on less thinned space when no cluster is reachable.

    ``settings.robot_radius`` is the planning radius: the robot's own plus a safety margin for
    the error of the pose it drives on. A door mapped a little narrower than it is (the walls'
    blur, two views of one wall from slightly different pose estimates) closes on that radius
    first; the mission would then stop with every cluster unreachable. When that happens (the
    test holds while clusters are kept), the candidates are planned once more with
    ``robot_radius = tight_radius`` (the robot's own; ``None``: no fallback at all).

    A passage can close on the robot's own radius too, behind it: the robot is then
    *stranded*, on a patch of thinned space that holds no point of its own path farther than
    ``settings.revisit_min_distance`` (though it has one). Then the candidates are planned a
    last time with the path's free cells traversable besides the thinned space
    (:func:`planning.paths.trajectory_corridor`): the way back it came by. A robot whose
    clusters are unreachable from the space its path lies in (the usual end) is not stranded,
    and its decision is unchanged.

    ``frontiers``: as for :func:`plan_candidates` (found once for all tries).

    Returns:
        ``(candidates, tight)``; ``tight`` tells whether a fallback's candidates are returned.
    """
    if frontiers is None:
        frontiers = find_frontiers(check_map(prob, spec), settings)
    cands = plan_candidates(prob, spec, pose, trajectory, settings, blacklist, now=now,
                            frontiers=frontiers)
    if not (cands.termination.done and cands.frontiers.kept.size > 0) or tight_radius is None:
        return cands, False
    last = cands
    if 0.0 <= tight_radius < settings.robot_radius:
        tight = dataclasses.replace(settings, robot_radius=float(tight_radius))
        last = plan_candidates(prob, spec, pose, trajectory, tight, blacklist, now=now,
                               frontiers=frontiers)
        if not last.termination.done:
            return last, True
    if trajectory is not None and _stranded(last, pose, trajectory, spec, settings):
        corridor = trajectory_corridor(trajectory, frontiers.classes, spec)
        alt = plan_candidates(prob, spec, pose, trajectory, settings, blacklist, now=now,
                              frontiers=frontiers, corridor=corridor)
        if not alt.termination.done:
            return alt, True
    return cands, False


def _stranded(cands: Candidates, pose, trajectory, spec: GridSpec,
              settings: PlannerSettings) -> bool:
    """Whether none of the path's points farther than ``revisit_min_distance`` from ``pose``
    lies in the space the robot can reach on ``cands``'s traversable cells (and one does)."""
    traj = np.asarray(trajectory, dtype=np.float64).reshape(-1, np.shape(trajectory)[-1])
    far = np.hypot(*(traj[:, :2] - np.asarray(pose, np.float64)[:2]).T) > (
        settings.revisit_min_distance)
    if not far.any():
        return False
    row, col = spec.cell_of(traj[far, 0], traj[far, 1])
    row, col = np.asarray(row), np.asarray(col)
    inside = spec.contains(row, col)
    reach = reachable_from(cands.traversable, pose_cell(pose, spec))
    return not bool(np.any(reach[row[inside], col[inside]]))
