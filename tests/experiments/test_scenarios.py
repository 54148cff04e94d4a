"""Built-in scenarios: they load, start free, their free space is one connected region for the
default robot and every free cell can be reached or seen from close by; the committed files
are exactly what the builder makes; routes are drivable."""

import math

import cv2
import numpy as np
import pytest

from experiments.errors import UserError
from experiments.sim.routes import route_length, validate_route, waypoints_to_controls
from experiments.sim.scenarios import SCENARIO_DIR, SCENARIOS, build_all, load_scenario
from experiments.sim.world import ROBOT_RADIUS_DEFAULT, World
from jaxslam.se2_np import apply_control as apply_control_np

NAMES = list(SCENARIOS)


@pytest.fixture(scope="module", params=NAMES)
def scenario(request):
    return load_scenario(request.param)


def test_three_scenarios_with_paper_office_default():
    from experiments.sim.scenarios import DEFAULT_SCENARIO

    assert DEFAULT_SCENARIO == "paper-office"
    assert {"paper-office", "loop"} <= set(NAMES) and len(NAMES) >= 3


def test_start_pose_is_free(scenario):
    x, y, _ = scenario.start_pose
    assert scenario.world.is_free(x, y, ROBOT_RADIUS_DEFAULT)


def test_outer_boundary_is_closed(scenario):
    occ = scenario.world.occupied
    assert occ[0].all() and occ[-1].all() and occ[:, 0].all() and occ[:, -1].all()


def test_free_space_is_connected_for_the_default_robot(scenario):
    w = scenario.world
    cfree = w.config_free(ROBOT_RADIUS_DEFAULT)
    n, labels = cv2.connectedComponents(cfree.astype(np.uint8), connectivity=4)
    assert n == 2  # background + one region
    row, col = w.cell_of(scenario.start_pose[0], scenario.start_pose[1])
    assert labels[row, col] == 1
    # Every free cell lies within reach of the robot's body from a reachable position: the
    # reachable positions dilated by the robot radius (plus a cell, for corners) cover all
    # free cells, so there is no pocket or room the robot cannot enter.
    reach = ROBOT_RADIUS_DEFAULT * math.sqrt(2) + 2 * w.resolution
    k = int(math.ceil(reach / w.resolution))
    o = np.arange(-k, k + 1) * w.resolution
    disc = (o[:, None] ** 2 + o[None, :] ** 2 <= reach**2).astype(np.uint8)
    covered = cv2.dilate(cfree.astype(np.uint8), disc) > 0
    assert np.all(covered | w.occupied)


def test_committed_files_match_the_builder(tmp_path):
    written = build_all(tmp_path)
    assert len(written) == 3 * len(NAMES)
    for path in written:
        assert path.read_bytes() == (SCENARIO_DIR / path.name).read_bytes(), path.name


def test_route_is_valid_and_drivable(scenario):
    validate_route(scenario.world, scenario.start_pose, scenario.route)
    controls = waypoints_to_controls(scenario.start_pose, scenario.route)
    assert np.all(np.abs(controls[:, 0]) <= 0.1 + 1e-12)
    pose = scenario.start_pose.copy()
    visited = []
    for u in controls:
        pose = apply_control_np(pose, u)
        visited.append(pose[:2].copy())
    visited = np.array(visited)
    # Noise-free, the controls pass through every waypoint and stay free.
    for wp in scenario.route:
        assert np.min(np.hypot(*(visited - wp).T)) < 1e-9
    assert scenario.world.is_free(visited[:, 0], visited[:, 1], ROBOT_RADIUS_DEFAULT).all()


def test_scenario_sizes():
    sizes = {n: load_scenario(n).world.extent for n in NAMES}
    assert sizes["paper-office"] == (0.0, 7.0, 0.0, 5.0)
    office = load_scenario("paper-office")
    assert office.world.shape == (250, 350)
    assert np.allclose(office.start_pose, [2.2, 0.65, math.radians(80)])


def test_loop_is_long():
    sc = load_scenario("loop")
    assert route_length(sc.start_pose, sc.route) >= 15.0
    # The route returns past its start (loop closure).
    leg = np.vstack([sc.route[-2], sc.route[-1]])
    assert leg[0, 1] == leg[1, 1] == sc.start_pose[1]
    assert min(leg[:, 0]) < sc.start_pose[0] < max(leg[:, 0])


def test_doors_are_wider_than_the_robot():
    # paper-office's doors are 0.7 wide: a probe at the door centre has clearance >= 0.3.
    w = load_scenario("paper-office").world
    for x, y in [(0.85, 2.0), (2.35, 2.0), (4.05, 2.0), (5.95, 2.0), (1.25, 3.0), (3.65, 3.0),
                 (5.85, 3.0), (1.54, 0.95), (5.04, 0.65), (4.64, 4.15)]:
        assert w.is_free(x, y, 0.3) and not w.is_free(x, y, 0.4)


def test_unknown_scenario_and_bad_route(tmp_path):
    with pytest.raises(UserError, match="unknown scenario 'nope'; known: paper-office"):
        load_scenario("nope")
    w = load_scenario("paper-office").world
    with pytest.raises(UserError, match="r.txt: waypoint 2 .* not free"):
        validate_route(w, [2.2, 0.65, 0], [[2.35, 1.5], [3.24, 1.0]], source="r.txt")
    with pytest.raises(UserError, match="leg from waypoint 1 .* crosses a wall"):
        validate_route(w, [2.2, 0.65, 0], [[2.35, 1.5], [4.5, 1.5]], source="r.txt")
    assert isinstance(w, World)


@pytest.mark.parametrize("name", ["paper-office", "loop", "pillar-hall"])
def test_every_built_in_route_is_driven_to_its_end(name):
    """The route follower steers at its waypoints without avoiding walls, so a leg that grazes
    a wall's inflated corner strands the robot whenever the noise pushes it to that side (the
    paper-office route did on 17 of 30 seeds before its waypoint (1.6, 3.6)). Simulator seeds
    0-5: every route is completed, never stuck."""
    from experiments.sim.simulate import simulate

    sc = load_scenario(name)
    for seed in range(6):
        res = simulate(sc.world, sc.start_pose, sc.route, np.random.default_rng(seed))
        assert res.stuck_at is None and res.finished, (name, seed, res.stuck_at)
