"""The mission's where-to-go policy (planning.policy) on hand-computed cases."""

import numpy as np
import pytest

from jaxslam.spec import GridSpec, Scan
from planning import policy
from planning.cells import FREE, OCCUPIED
from planning.frontiers import FrontierResult


def _wall_scan(x: float, n: int = 5, spacing: float = 0.02) -> Scan:
    """``n`` returns on a wall across the heading at distance ``x`` (robot frame)."""
    y = (np.arange(n) - (n - 1) / 2) * spacing
    return Scan(ranges=np.hypot(x, y), bearings=np.arctan2(y, x), mask=np.ones(n, bool))


def test_stretch_ahead_follows_the_polyline_from_the_robot():
    line = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [3.0, 1.0]])
    robot = np.array([0.5, 0.2])  # projects onto (0.5, 0) of the first segment
    np.testing.assert_allclose(policy.stretch_ahead(line, robot, 0.3), [[0.5, 0.0], [0.8, 0.0]])
    np.testing.assert_allclose(policy.stretch_ahead(line, robot, 1.0),
                               [[0.5, 0.0], [1.0, 0.0], [1.0, 0.5]])
    np.testing.assert_allclose(policy.stretch_ahead(line, robot, 10.0),
                               np.vstack([[0.5, 0.0], line[1:]]))
    # behind the first vertex: from the vertex itself
    np.testing.assert_allclose(policy.stretch_ahead(line, np.array([-1.0, 0.3]), 0.5),
                               [[0.0, 0.0], [0.5, 0.0]])


def test_safe_control_shortens_then_stops_before_a_wall():
    scan = _wall_scan(0.35)  # five returns 0.35 ahead
    r = 0.175
    # 0.1 ahead ends 0.25 from the wall: safe, unchanged
    u, short = policy.safe_control([0.1, 0.0], scan, r, 3)
    np.testing.assert_array_equal(u, [0.1, 0.0])
    assert not short
    # 0.4 would end past the wall; its half ends 0.15 short of it (< r); its quarter 0.25: safe
    u, short = policy.safe_control([0.4, 0.2], scan, r, 3)
    np.testing.assert_allclose(u, [0.1, 0.2])
    assert short
    # against the wall (0.2 ahead): even a quarter of 0.4 comes within r
    u, short = policy.safe_control([0.4, 0.0], _wall_scan(0.2), r, 3)
    assert u is None and not short
    # a pure turn is always safe; two threatening returns are not enough at max_threats 3
    assert policy.safe_control([0.0, 1.0], _wall_scan(0.2), r, 3)[0] is not None
    assert policy.safe_control([0.4, 0.0], _wall_scan(0.2, n=2), r, 3)[0] is not None


def test_backoff_is_clear_only_without_returns_behind():
    behind = Scan(ranges=np.full(5, 0.2), bearings=np.full(5, np.pi), mask=np.ones(5, bool))
    assert not policy.backoff_is_clear(behind, 0.1, 0.175, 3)
    assert policy.backoff_is_clear(_wall_scan(0.2), 0.1, 0.175, 3)


def test_pop_reached_drops_only_the_leading_waypoints_in_tolerance():
    wps = np.array([[0.03, 0.0], [0.04, 0.01], [1.0, 0.0], [0.0, 0.0]])
    last, rest = policy.pop_reached(np.zeros(2), wps, np.zeros(2), 0.05)
    np.testing.assert_array_equal(last, [0.04, 0.01])
    np.testing.assert_array_equal(rest, wps[2:])  # the last one is near but not leading
    last, rest = policy.pop_reached(np.zeros(2), wps[2:3], np.zeros(2), 0.05)
    assert len(rest) == 1 and np.array_equal(last, np.zeros(2))


def test_stalled_after_twice_the_plan_plus_twenty():
    assert not policy.stalled(29, 5)
    assert policy.stalled(30, 5)


@pytest.mark.parametrize("trigger, still, history, expected", [
    ("path_done", True, [], True),           # reached, still a frontier: cannot be cleared
    ("stalled", True, [], True),
    ("path_done", False, [], False),
    ("collision", True, [], False),
    ("frontier_gone", True, [], False),      # no history: a frontier receding
    # went elsewhere (B far) after an earlier frontier_gone here (A near): flickering
    ("frontier_gone", False, [((0.0, 0.0), "frontier_gone"), ((5.0, 5.0), "path_done")], True),
    # the previous plan was here too: the frontier recedes as the robot advances
    ("frontier_gone", False, [((0.0, 0.0), "frontier_gone"), ((0.1, 0.0), "frontier_gone")],
     False),
    # elsewhere in between, but never gone here before
    ("frontier_gone", False, [((0.0, 0.0), "path_done"), ((5.0, 5.0), "path_done")], False),
])
def test_ban_on_plan_end(trigger, still, history, expected):
    hist = [(np.asarray(t, float), tr) for t, tr in history]
    assert policy.ban_on_plan_end(trigger, np.array([0.05, 0.0]), still, hist, 0.3) is expected


def _frontiers_with_cell(shape, cell) -> FrontierResult:
    labels = np.zeros(shape, np.int32)
    labels[cell] = 1
    return FrontierResult(classes=np.zeros(shape, np.int8), frontier=labels > 0, labels=labels,
                          sizes=np.array([20]), centres=np.array([cell], float),
                          kept=np.array([1]))


def test_target_is_frontier_measures_to_the_nearest_kept_cell():
    grid = GridSpec(height=20, width=20, resolution=0.1)
    fr = _frontiers_with_cell((20, 20), (5, 10))  # cell centre (1.05, 0.55)
    assert policy.target_is_frontier(fr, grid, (1.05, 0.75), 0.2 + 1e-9)
    assert not policy.target_is_frontier(fr, grid, (1.05, 0.85), 0.2)
    dropped = fr._replace(kept=np.array([], np.int64))
    assert not policy.target_is_frontier(dropped, grid, (1.05, 0.55), 0.2)


def test_path_blocked_by_a_mapped_wall_ahead_not_behind():
    grid = GridSpec(height=20, width=40, resolution=0.05)  # 2 x 1 a.u.
    classes = np.full((20, 40), FREE, np.int8)
    classes[:, 20] = OCCUPIED  # a wall across the corridor at x = 1.025
    last, wps = np.array([0.2, 0.5]), np.array([[1.8, 0.5]])
    # 0.5 ahead of x = 0.3 ends at 0.8: 0.2 short of the wall, more than the radius 0.1
    assert not policy.path_blocked(classes, grid, last, wps, np.array([0.3, 0.5]), 0.1, 0.5)
    # from x = 0.6 the stretch reaches 1.1, across the wall
    assert policy.path_blocked(classes, grid, last, wps, np.array([0.6, 0.5]), 0.1, 0.5)
    # the decision's escape zone lets the robot through
    escape = np.zeros((20, 40), bool)
    escape[:, 17:24] = True
    assert not policy.path_blocked(classes, grid, last, wps, np.array([0.6, 0.5]), 0.1, 0.5,
                                   escape)
