"""``jaxslam simulate`` / ``scenarios`` end to end, the log format and every bad input."""

import math

import numpy as np
import pytest
from npz_edit import rewrite_npz

from experiments.cli import main
from experiments.errors import UserError
from experiments.io.mapio import save_map
from experiments.sim.routes import RouteFollower, read_route, write_route
from experiments.sim.scenarios import load_scenario
from experiments.sim.simlog import load_log
from jaxslam.se2_np import apply_control as apply_control_np


def _run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_scenarios_lists_sizes_and_start(capsys):
    rc, out, _ = _run(capsys, "scenarios")
    assert rc == 0
    assert "paper-office" in out and "7 x 5" in out and "[2.20, 0.65, 80 deg]" in out
    assert "loop" in out and "pillar-hall" in out


@pytest.fixture(scope="module")
def office_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    rc = main(["simulate", "--steps", "25", "--seed", "4", "--out", str(out)])
    assert rc == 0
    return out


def test_simulate_writes_a_consistent_log(office_log):
    log = load_log(office_log / "log.npz")
    assert (office_log / "world.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    t, m = log.n_steps, log.sensor.max_returns
    assert t == 25 and m == 490
    assert log.true_poses.shape == (26, 3) and log.ranges.shape == (26, 490)
    assert np.allclose(log.start_pose, [2.2, 0.65, math.radians(80)])
    assert log.world_name == "paper-office" and log.world_yaml.endswith("paper-office.yaml")
    # Executed controls carry each pose to the next; commanded ones are what the follower
    # would steer from the true pose (closed loop), with |d| <= 0.1.
    for k in range(t):
        assert np.allclose(apply_control_np(log.true_poses[k], log.executed[k]),
                           log.true_poses[k + 1], atol=1e-12)
    assert np.all(np.abs(log.controls[:, 0]) <= 0.1 + 1e-12)
    follower = RouteFollower(load_scenario("paper-office").route)
    for k in range(t):
        assert np.allclose(follower.next_control(log.true_poses[k]), log.controls[k])
    # Beam returns land on walls of the true map (within 5 sigma of an occupied cell).
    world = log.world()
    for k in (0, t):
        s = log.scan(k)
        beam = s.mask[:log.sensor.n_beams]
        p = log.true_poses[k]
        r = s.ranges[:log.sensor.n_beams][beam].astype(float)
        b = s.bearings[:log.sensor.n_beams][beam].astype(float)
        ex, ey = p[0] + r * np.cos(p[2] + b), p[1] + r * np.sin(p[2] + b)
        near_wall = ~world.is_free(ex, ey, 0.05 + 0.02 * 0.71)
        assert beam.sum() > 100 and near_wall.all()


def test_simulate_is_reproducible(office_log, tmp_path):
    assert main(["simulate", "--steps", "25", "--seed", "4", "--out", str(tmp_path)]) == 0
    a, b = load_log(office_log / "log.npz"), load_log(tmp_path / "log.npz")
    assert np.array_equal(a.true_poses, b.true_poses) and np.array_equal(a.ranges, b.ranges)


def test_simulate_a_user_map_and_route(tmp_path, capsys):
    occ = np.zeros((60, 80), dtype=bool)
    occ[[0, -1], :] = True
    occ[:, [0, -1]] = True
    yaml_path = save_map(tmp_path / "box", occ, 0.05, (-1.0, -1.0))
    write_route(tmp_path / "r.txt", [[1.5, 0.0], [1.5, 1.0]])
    rc, out, err = _run(capsys, "simulate", "--world", str(yaml_path), "--start", "0,0,90",
                        "--route", str(tmp_path / "r.txt"), "--out", str(tmp_path / "o"),
                        "--return-model", "exact")
    assert rc == 0, err
    assert "route completed" in out
    log = load_log(tmp_path / "o" / "log.npz")
    assert log.sensor.return_model == "exact"
    assert np.hypot(*(log.true_poses[-1, :2] - [1.5, 1.0])) <= 0.03 + 1e-9


@pytest.fixture()
def box_map(tmp_path):
    occ = np.zeros((50, 50), dtype=bool)
    occ[[0, -1], :] = True
    occ[:, [0, -1]] = True
    occ[20:30, 20:30] = True
    write_route(tmp_path / "r.txt", [[0.3, 0.3]])
    return save_map(tmp_path / "w", occ, 0.02), tmp_path / "r.txt"


@pytest.mark.parametrize("start, message", [
    ("5,5,0", "is outside the map"),
    ("0.5,0.5,0", "is inside a wall"),
    ("0.33,0.5,0", "closer than the robot radius"),
    ("1,2", "expected 'x,y,heading_deg'"),
])
def test_bad_start_exits_2_with_one_line(capsys, box_map, start, message):
    yaml_path, route = box_map
    rc, out, err = _run(capsys, "simulate", "--world", str(yaml_path), "--start", start,
                        "--route", str(route), "--out", str(yaml_path.parent / "o"))
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1
    if "map" in message or "wall" in message or "radius" in message:
        assert str(yaml_path) in err


def test_bad_map_files_exit_2(capsys, box_map):
    yaml_path, route = box_map
    text = yaml_path.read_text()
    cases = {
        "missing field(s) resolution": text.replace("resolution: 0.02\n", ""),
        "resolution must be > 0": text.replace("resolution: 0.02", "resolution: 0"),
        "could not be loaded as an image": text.replace("image: w.pgm", "image: junk.pgm"),
    }
    (yaml_path.parent / "junk.pgm").write_bytes(b"P5 garbage")
    for message, body in cases.items():
        yaml_path.write_text(body)
        rc, _, err = _run(capsys, "simulate", "--world", str(yaml_path), "--start", "0.2,0.2,0",
                          "--route", str(route))
        assert rc == 2 and message in err and str(yaml_path) in err
        assert len(err.strip().splitlines()) == 1


def test_option_errors_exit_2(capsys, box_map, tmp_path):
    yaml_path, route = box_map
    rc, _, err = _run(capsys, "simulate", "--world", str(yaml_path), "--route", str(route))
    assert rc == 2 and "needs --start" in err
    (tmp_path / "bad.txt").write_text("1 2\nthree 4\n")
    rc, _, err = _run(capsys, "simulate", "--route", str(tmp_path / "bad.txt"))
    assert rc == 2 and "bad.txt: line 2: expected a waypoint" in err
    write_route(tmp_path / "wall.txt", [[2.35, 1.5], [3.24, 1.0]])
    rc, _, err = _run(capsys, "simulate", "--route", str(tmp_path / "wall.txt"))
    assert rc == 2 and "waypoint 2" in err and "not free" in err
    assert read_route(tmp_path / "wall.txt").shape == (2, 2)


_rewrite = rewrite_npz


def test_load_log_rejects_broken_logs(office_log, tmp_path):
    src = office_log / "log.npz"
    good = load_log(src)
    nan_ranges = good.ranges.copy()
    nan_ranges[3, 7] = np.nan
    cases = [
        (dict(mask=None), "missing array\\(s\\) mask"),
        (dict(controls=good.controls[:-1]), "array controls must have shape \\(25, 2\\)"),
        (dict(ranges=nan_ranges), "array ranges contains NaN"),
        (dict(mask=good.mask.astype(np.int8)), "array mask must be bool"),
        (dict(true_poses=good.true_poses[:, :2]), "true_poses must have shape"),
        (dict(sensor_p_d=np.float64(2.0)), "bad sensor config"),
    ]
    for i, (change, message) in enumerate(cases):
        path = _rewrite(src, tmp_path / f"b{i}.npz", **change)
        with pytest.raises(UserError, match=message) as info:
            load_log(path)
        assert str(info.value).startswith(str(path))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(UserError, match="not a readable .npz"):
        load_log(tmp_path / "junk.npz")
    with pytest.raises(UserError, match="log file not found"):
        load_log(tmp_path / "none.npz")


GRAZING = np.array([(2.35, 1.5), (2.35, 2.5), (1.25, 2.5), (1.25, 3.6), (1.9, 4.4),
                    (1.25, 3.6), (1.25, 2.5)])
"""The paper-office route's first legs before 2026-12-24: the leg from (1.25, 3.6) to (1.9, 4.4)
passes 0.4 mm from the table's corner for the robot's radius."""


def test_a_robot_stuck_against_a_wall_ends_the_route_with_a_warning(tmp_path, capsys,
                                                                     monkeypatch):
    """On a leg that grazes a corner (:data:`GRAZING`), simulator seed 1, the noise leaves the
    corner between the robot and its waypoint at step 64; the follower would push against it
    to the step cap. The simulation stops after STUCK_MOVES blocked moves in a row, the command
    says so and ``simulate_log`` warns; the built-in route completes (its own test in
    test_scenarios.py)."""
    import dataclasses
    import warnings

    import experiments.sim.scenarios as scenarios
    from experiments.mapping import simulate_log
    from experiments.sim.simulate import STUCK_MOVES, simulate

    sc = load_scenario("paper-office")
    res = simulate(sc.world, sc.start_pose, GRAZING, np.random.default_rng(1))
    assert res.stuck_at == 64 and not res.finished
    assert len(res.controls) == res.stuck_at + STUCK_MOVES
    tail = slice(res.stuck_at, None)
    assert res.collided[tail].all() and np.all(res.executed[tail, 0] == 0.0)
    assert not (res.collided[res.stuck_at - 1] and res.executed[res.stuck_at - 1, 0] == 0.0)
    np.testing.assert_array_equal(res.true_poses[-1, :2], res.true_poses[res.stuck_at, :2])
    route = tmp_path / "grazing.txt"
    write_route(route, GRAZING)
    assert main(["simulate", "--route", str(route), "--seed", "1",
                 "--out", str(tmp_path / "s")]) == 0
    assert "stopped: the robot stuck against a wall from step 64" in capsys.readouterr().out
    monkeypatch.setattr(scenarios, "load_scenario",
                        lambda name: dataclasses.replace(sc, route=GRAZING))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = simulate_log(tmp_path / "log.npz", "paper-office", seed=1)
    assert log.n_steps == len(res.controls)
    assert any("stuck against a wall from step 64" in str(w.message) for w in caught)
    ok = simulate(sc.world, sc.start_pose, sc.route, np.random.default_rng(1))
    assert ok.finished and ok.stuck_at is None
