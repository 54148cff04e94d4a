"""Shortest paths, thinned space, string pulling and controls."""

import heapq
import itertools
import math

import cv2
import numpy as np
import pytest

from jaxslam import se2
from planning.cells import FREE, OCCUPIED, UNKNOWN, disc_kernel, erode_disc, thin_free_space
from planning.paths import (
    controls_toward,
    extract_path,
    line_of_sight,
    octile_distance,
    path_clear,
    reachable_from,
    scan_threats,
    shortest_paths,
    simplify_path,
    traversable_space,
)

SQ2 = math.sqrt(2.0)


def heapq_dijkstra(trav, start):
    """Plain 8-connected Dijkstra with Euclidean steps, the test's own reference."""
    h, w = trav.shape
    dist = np.full((h, w), np.inf)
    dist[start] = 0.0
    heap = [(0.0, start)]
    while heap:
        d, (i, j) = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for a in (-1, 0, 1):
            for b in (-1, 0, 1):
                if a == b == 0:
                    continue
                u, v = i + a, j + b
                if 0 <= u < h and 0 <= v < w and trav[u, v]:
                    nd = d + (SQ2 if a and b else 1.0)
                    if nd < dist[u, v]:
                        dist[u, v] = nd
                        heapq.heappush(heap, (nd, (u, v)))
    return dist


def parse(rows):
    return np.array([[ch == "." for ch in r] for r in rows])


def test_hand_drawn_costs():
    trav = parse(
        [
            "#######",
            "#.....#",
            "#.###.#",
            "#.....#",
            "#######",
        ]
    )
    f = shortest_paths(trav, (1, 1))
    assert f.cost[3, 3] == pytest.approx(2.0 + SQ2)  # (1,1)->(2,1)->(3,2)->(3,3)
    assert f.cost[1, 5] == pytest.approx(4.0)
    # around the wall: 3 along row 1, a diagonal to (2,5), 1 down (the open grid would be 2 + 2 sqrt2)
    assert f.cost[3, 5] == pytest.approx(4.0 + SQ2)
    assert np.isinf(f.cost[2, 3])  # a wall cell
    path = extract_path(f, (3, 3))
    assert path.tolist() == [[1, 1], [2, 1], [3, 2], [3, 3]]
    assert extract_path(f, (2, 3)) is None


def test_hand_drawn_open_grid_cost():
    trav = np.ones((6, 6), bool)
    f = shortest_paths(trav, (0, 0))
    assert f.cost[4, 3] == pytest.approx(3 * SQ2 + 1.0)
    assert f.cost[5, 5] == pytest.approx(5 * SQ2)


def test_costs_equal_reference_on_random_maps():
    rng = np.random.default_rng(1)
    for trial in range(6):
        h, w = (int(v) for v in rng.integers(5, 40, size=2))
        trav = rng.uniform(size=(h, w)) > rng.uniform(0.1, 0.45)
        start = (int(rng.integers(h)), int(rng.integers(w)))
        f = shortest_paths(trav, start)
        ref = heapq_dijkstra(
            np.where(np.arange(h * w).reshape(h, w) == start[0] * w + start[1], True, trav), start
        )
        np.testing.assert_allclose(f.cost, ref, rtol=1e-12, atol=1e-12)
        # every extracted path is an 8-connected walk on traversable cells whose length is the cost
        for goal in np.argwhere(np.isfinite(ref))[:50]:
            p = extract_path(f, tuple(goal))
            steps = np.diff(p, axis=0)
            assert np.all(np.abs(steps).max(axis=1) == 1)
            assert np.all(trav[p[1:, 0], p[1:, 1]])
            assert np.hypot(*steps.T).sum() == pytest.approx(ref[tuple(goal)], abs=1e-9)


def blob_classes(rng, shape=(60, 60), block=6):
    base = rng.uniform(size=(shape[0] // block, shape[1] // block))
    big = np.kron(base, np.ones((block, block)))
    return np.where(big < 0.6, FREE, np.where(big < 0.8, UNKNOWN, OCCUPIED)).astype(np.int8)


def test_path_cells_keep_the_robot_radius_clear():
    rng = np.random.default_rng(7)
    res, radius = 0.02, 0.07  # 3.5 cells
    checked = 0
    for _ in range(8):
        classes = blob_classes(rng)
        # non-free cells, including a ring of cells just outside the grid
        padded = np.pad(classes, 1, constant_values=UNKNOWN)
        blocked = np.argwhere(padded != FREE) - 1
        trav, escape = traversable_space(classes, (0, 0), radius, res)
        cand = np.argwhere(trav & ~escape)
        if len(cand) == 0:
            continue
        start = tuple(cand[rng.integers(len(cand))])
        trav, escape = traversable_space(classes, start, radius, res)
        assert not escape.any()
        f = shortest_paths(trav, start)
        goals = np.argwhere(np.isfinite(f.cost))
        for goal in goals[rng.choice(len(goals), size=min(20, len(goals)), replace=False)]:
            p = extract_path(f, tuple(goal))
            d = np.hypot(*(p[:, None, :] - blocked[None, :, :]).transpose(2, 0, 1))
            assert d.min() * res > radius
            checked += 1
    assert checked > 50


def test_erode_disc_keeps_the_cells_a_radius_clear_of_the_mask_and_the_border():
    mask = np.ones((21, 21), dtype=bool)
    mask[10, 10] = False
    out = erode_disc(mask, 0.06, 0.02)  # 3 cells
    rr, cc = np.mgrid[:21, :21]
    # brute force: every cell within 3 cells (centre to centre) in the mask, and on the grid
    near_hole = np.hypot(rr - 10, cc - 10) <= 3 + 1e-9
    near_edge = (rr < 3) | (rr > 17) | (cc < 3) | (cc > 17)
    np.testing.assert_array_equal(out, ~near_hole & ~near_edge)


def test_robot_off_the_thinned_space_is_connected():
    classes = np.full((20, 30), FREE, dtype=np.int8)
    classes[:, 0] = OCCUPIED
    trav, escape = traversable_space(classes, (10, 1), 0.1, 0.02)  # 5 cells
    assert escape[10, 1] and escape.any()
    f = shortest_paths(trav, (10, 1))
    assert np.isfinite(f.cost[10, 20])
    p = extract_path(f, (10, 20))
    # leaves the wall straight away: once on the thinned space it stays there
    on_thin = trav[p[:, 0], p[:, 1]] & ~escape[p[:, 0], p[:, 1]]
    first = int(np.argmax(on_thin))
    assert on_thin[first:].all()


def test_goal_bounded_search_is_exact_at_every_goal():
    """Goal-bounded costs and paths equal the plain Dijkstra's, including around detours."""
    rng = np.random.default_rng(11)
    bounded_fewer = 0
    for trial in range(12):
        h, w = (int(v) for v in rng.integers(8, 45, size=2))
        trav = rng.uniform(size=(h, w)) > rng.uniform(0.1, 0.4)
        if trial % 3 == 0:  # a wall with one gap forces detours far beyond the octile bound
            trav[:, w // 2] = False
            trav[int(rng.integers(h)), w // 2] = True
        start = (int(rng.integers(h)), int(rng.integers(w)))
        ref = heapq_dijkstra(
            np.where(np.arange(h * w).reshape(h, w) == start[0] * w + start[1], True, trav), start
        )
        goals = np.stack([rng.integers(h, size=5), rng.integers(w, size=5)], axis=1)
        f = shortest_paths(trav, start, goals=goals)
        np.testing.assert_allclose(f.cost[goals[:, 0], goals[:, 1]],
                                   ref[goals[:, 0], goals[:, 1]], rtol=1e-12, atol=1e-12)
        for g in goals:
            p = extract_path(f, tuple(g))
            if not np.isfinite(ref[tuple(g)]):
                assert p is None
                continue
            assert np.hypot(*np.diff(p, axis=0).T).sum() == pytest.approx(ref[tuple(g)], abs=1e-9)
        # every cell it did settle carries the exact cost
        done = np.isfinite(f.cost)
        np.testing.assert_allclose(f.cost[done], ref[done], rtol=1e-12, atol=1e-12)
        bounded_fewer += int(done.sum() < np.isfinite(ref).sum())
    assert bounded_fewer > 0  # the bound does cut the search short


def test_reachable_and_octile_bound():
    trav = parse(
        [
            "..#..",
            "..#..",
            "###..",
            "....#",
        ]
    )
    got = reachable_from(trav, (0, 0))
    assert got.sum() == 4 and got[:2, :2].all()
    assert reachable_from(trav, (3, 0))[0, 3]  # along the bottom row and up the right side
    # diagonal steps between two blocked side cells count, as in the search's graph
    diag = np.array([[True, False], [False, True]])
    assert reachable_from(diag, (0, 0))[1, 1]
    assert shortest_paths(diag, (0, 0)).cost[1, 1] == pytest.approx(SQ2)
    assert octile_distance((0, 0), (3, 5)) == pytest.approx(5 + 3 * (SQ2 - 1))
    rng = np.random.default_rng(2)
    trav = rng.uniform(size=(30, 30)) > 0.3
    ref = heapq_dijkstra(np.where(np.arange(900).reshape(30, 30) == 0, True, trav), (0, 0))
    ok = np.isfinite(ref)
    np.testing.assert_array_equal(reachable_from(trav, (0, 0)), ok)
    cells = np.argwhere(ok)
    assert np.all(octile_distance(cells, (0, 0)) <= ref[ok] + 1e-12)


def test_goal_outside_grid_is_named():
    with pytest.raises(ValueError, match="goal cell lies outside"):
        shortest_paths(np.ones((3, 3), bool), (0, 0), goals=[(0, 3)])


def test_start_outside_grid_is_named():
    with pytest.raises(ValueError, match="outside"):
        shortest_paths(np.ones((3, 3), bool), (3, 0))


def test_path_clear_tests_every_segment():
    trav = np.ones((20, 20), dtype=bool)
    trav[10, 5] = False
    assert path_clear(trav, [[2, 2], [2, 17], [17, 17]])
    assert not path_clear(trav, [[2, 2], [2, 17], [10, 17], [10, 0]])  # last leg crosses (10, 5)
    assert not path_clear(trav, [[10.2, 5.3]])  # one vertex: its own cell
    assert path_clear(trav, [[3.0, 3.0]])
    assert not path_clear(trav, [[2, 2], [2, 25]])  # leaves the grid


def test_scan_threats_counts_the_returns_a_move_comes_too_close_to():
    """A straight wall of returns at x = 0.3 in the robot frame, one every 0.01 a.u."""
    y = np.arange(-100, 101) * 0.01
    ranges, bearings = np.hypot(0.3, y), np.arctan2(y, 0.3)
    mask = np.ones(y.shape, dtype=bool)
    # moving 0.2 ahead: the returns within 0.175 of (0.2, 0), |y| < sqrt(0.175^2 - 0.1^2)
    expect = int(np.sum(np.abs(y) < math.sqrt(0.175 ** 2 - 0.1 ** 2)))
    assert expect > 10
    assert scan_threats(ranges, bearings, mask, [0.2, 0.0], 0.175) == expect
    assert scan_threats(ranges, bearings, mask, [0.1, 0.0], 0.175) == 0  # stays 0.2 away
    assert scan_threats(ranges, bearings, mask, [-0.2, 0.0], 0.175) == 0  # backs away
    assert scan_threats(ranges, bearings, mask, [0.2, math.pi], 0.175) == 0  # turns to +y
    assert scan_threats(ranges, bearings, mask, [0.0, 1.0], 0.175) == 0  # turning in place
    assert scan_threats(ranges, bearings, np.zeros_like(mask), [0.2, 0.0], 0.175) == 0
    # a wall the robot already stands closer to than the radius: only moves towards it count
    near_wall = np.hypot(0.12, y), np.arctan2(y, 0.12)
    assert scan_threats(*near_wall, mask, [-0.05, 0.0], 0.175) == 0
    assert scan_threats(*near_wall, mask, [0.05, 0.0], 0.175) > 0


def test_simplify_keeps_line_of_sight():
    rng = np.random.default_rng(5)
    for _ in range(10):
        trav = np.kron(rng.uniform(size=(8, 8)) > 0.3, np.ones((4, 4), bool))
        cells = np.argwhere(trav)
        start = tuple(cells[0])
        f = shortest_paths(trav, start)
        goal = np.argwhere(np.isfinite(f.cost))[-1]
        p = extract_path(f, tuple(goal))
        s = simplify_path(p, trav)
        assert s[0].tolist() == p[0].tolist() and s[-1].tolist() == p[-1].tolist()
        assert len(s) <= len(p)
        for a, b in itertools.pairwise(s):
            assert line_of_sight(trav, a, b)
    # straight corridor: only the ends survive
    trav = np.ones((3, 10), bool)
    p = np.array([[1, j] for j in range(10)])
    assert simplify_path(p, trav).tolist() == [[1, 0], [1, 9]]


def apply_np(pose, u):
    """Float64 re-implementation of the motion: turn dphi/2, move d, turn dphi/2."""
    x, y, phi = pose
    d, dphi = u
    return np.array(
        [x + d * math.cos(phi + dphi / 2), y + d * math.sin(phi + dphi / 2), phi + dphi]
    )


@pytest.mark.parametrize("seed", range(6))
def test_controls_reach_every_waypoint(seed):
    rng = np.random.default_rng(seed)
    step = 0.1
    pose = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi)])
    wps = pose[:2] + np.cumsum(rng.uniform(-0.8, 0.8, size=(5, 2)), axis=0)
    u = controls_toward(pose, wps, step)
    assert u.shape[1] == 2 and np.all(np.abs(u[:, 0]) <= step + 1e-12) and np.all(u[:, 0] >= 0)
    q = pose.copy()
    visited = []
    for c in u:
        q = apply_np(q, c)
        visited.append(q[:2].copy())
    visited = np.array(visited)
    for w in wps:  # each waypoint is hit (the final control to it lands on it)
        assert np.min(np.hypot(*(visited - w).T)) < 1e-9
    assert np.hypot(*(q[:2] - wps[-1])) < 1e-9
    # not wasteful: within the straight-line distance / step + turns at waypoints + chase slack
    length = np.hypot(*np.diff(np.vstack([pose[:2], wps]), axis=0).T).sum()
    assert len(u) <= math.ceil(length / step) + 3 * len(wps)
    # the same with JAX's own noise-free motion, in float32
    qj = np.asarray(pose, np.float32)
    for c in u:
        qj = se2.apply_control(qj, c.astype(np.float32))
    assert np.hypot(*(np.asarray(qj)[:2] - wps[-1])) < step


def test_controls_closed_loop_tolerance_and_empty():
    pose = np.array([0.0, 0.0, 0.0])
    assert controls_toward(pose, np.array([[0.02, 0.0]]), 0.1, tolerance=0.05).shape == (0, 2)
    u = controls_toward(pose, np.array([[0.02, 0.0], [1.0, 0.0]]), 0.1, tolerance=0.05)
    assert u.shape == (10, 2) and np.all(u[:, 1] == 0.0)  # skips the first, goes straight
    u = controls_toward(pose, np.array([[0.0, 1.0]]), 0.1)
    assert u[0].tolist() == [0.0, pytest.approx(math.pi / 2)]  # turns in place first
    assert np.allclose(u[1:, 1], 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="step_length"):
        controls_toward(pose, np.array([[1.0, 0.0]]), 0.0)
    with pytest.raises(ValueError, match="max_turn"):
        controls_toward(pose, np.array([[1.0, 0.0]]), 0.1, max_turn=0.0)


def test_long_turns_are_split_into_max_turn_parts():
    """A 150 deg turn with max_turn = 30 deg is five rotations of 30 deg, then straight on."""
    pose = np.array([0.0, 0.0, 0.0])
    target = np.array([[math.cos(math.radians(150)), math.sin(math.radians(150))]])
    u = controls_toward(pose, target, 0.1, max_turn=math.radians(30))
    turns = u[u[:, 0] == 0.0]
    assert len(turns) == 5
    np.testing.assert_allclose(turns[:, 1], math.radians(30), atol=1e-12)
    np.testing.assert_allclose(u[5:, 1], 0.0, atol=1e-9)
    assert len(u) == 5 + 10
    q = pose.copy()
    for c in u:
        q = apply_np(q, c)
    np.testing.assert_allclose(q[:2], target[0], atol=1e-9)
    # the same turn unsplit is one rotation of 150 deg
    assert controls_toward(pose, target, 0.1)[0, 1] == pytest.approx(math.radians(150))


@pytest.mark.parametrize("seed", range(4))
def test_split_turns_reach_every_waypoint(seed):
    rng = np.random.default_rng(100 + seed)
    pose = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi)])
    wps = pose[:2] + np.cumsum(rng.uniform(-0.8, 0.8, size=(5, 2)), axis=0)
    u = controls_toward(pose, wps, 0.1, max_turn=0.4)
    assert np.all(np.abs(u[u[:, 0] == 0.0, 1]) <= 0.4 + 1e-12)
    q = pose.copy()
    for c in u:
        q = apply_np(q, c)
    assert np.hypot(*(q[:2] - wps[-1])) < 1e-9


def test_escape_from_a_wall_corner_drives_away_from_it():
    """A robot that stopped closer than its radius to a wall corner (after a collision) and
    plans around that corner leaves along cells no nearer the wall than it is; the shortest
    way through the whole escape disc would graze the corner it just hit."""
    res, radius = 0.02, 0.15
    classes = np.full((70, 70), FREE, dtype=np.int8)
    classes[:30, :30] = OCCUPIED  # corner cell (29, 29)
    start, goal = (34, 33), (10, 55)
    trav, escape = traversable_space(classes, start, radius, res)
    assert escape[start] and trav[start]
    p = extract_path(shortest_paths(trav, start), goal)
    assert tuple(p[-1]) == goal
    block = np.argwhere(classes == OCCUPIED)
    dist = [np.min(np.hypot(*(block - q).T)) for q in p]
    in_escape = escape[p[:, 0], p[:, 1]]
    assert min(np.array(dist)[in_escape]) >= dist[0] - 1e-9
    # the whole free disc around the robot would let the shortest path come closer
    seed = np.zeros(classes.shape, np.uint8)
    seed[start] = 1
    thinned = thin_free_space(classes, radius, res)
    zone = (cv2.dilate(seed, disc_kernel(radius / res + 2.0)) > 0) & (classes == FREE)
    q = extract_path(shortest_paths(thinned | zone, start), goal)
    assert min(np.min(np.hypot(*(block - c).T)) for c in q) < dist[0] - 0.5


def test_trajectory_corridor_is_the_free_cells_on_the_path():
    """The 8-connected polyline through the poses' cells, less the cells now not free; a
    pose off the grid is clipped to its border."""
    from jaxslam.spec import GridSpec
    from planning.paths import trajectory_corridor

    spec = GridSpec(height=10, width=12, resolution=0.5)
    classes = np.full(spec.shape, FREE, dtype=np.int8)
    classes[4, 6] = OCCUPIED
    classes[4, 9] = UNKNOWN
    # Cells (row 4, cols 1..10) then (rows 5..7, col 10), then off the grid to the right.
    traj = np.array([[0.75, 2.25, 0.0], [5.25, 2.25, 0.0], [5.25, 3.75, 1.0], [9.0, 3.75, 0.0]])
    got = trajectory_corridor(traj, classes, spec)
    want = np.zeros(spec.shape, bool)
    want[4, 1:11] = True
    want[4:8, 10] = True
    want[7, 10:12] = True  # to the border column 11
    want[4, 6] = want[4, 9] = False  # occupied, unknown
    np.testing.assert_array_equal(got, want)
