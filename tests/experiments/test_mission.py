"""The autonomous mission loop, its files, its planners and the explore command.

Missions run on ``tests/data/small_room.yaml``: a 2.4 x 1.5 a.u. room with a partition from the
floor to y = 0.8 at x = 1.2, so that the part behind it is only seen after a move. Sixteen
particles and a tiny reward (J = 2, two evaluated steps) keep each mission at a few seconds.
"""

import dataclasses
import json
import math
import platform

import jax
import numpy as np
import pytest
from worlds import SMALL_ROOM

from experiments import cli
from experiments.io.mapio import load_map
from experiments.io.tum import read_tum
from experiments.mission import METRIC_KEYS, TIMING_KEYS, Mission, MissionConfig, run_mission
from jaxslam.spec import FilterSpec, GridSpec, SensorSpec
from planning.planners import PLANNERS, BaselineSettings, gains_at_points, make_planner

ROOM = SMALL_ROOM
SMALL = MissionConfig(world=ROOM, start=(0.6, 0.6, 0.0), particles=16, draws=2, eval_steps=2,
                      max_steps=120, decision_figures=2)

FILES = ("metrics.json", "map.pgm", "map.yaml", "map_prob.npz", "history.npz",
         "trajectory_est.tum", "trajectory_true.tum", "map.png")


def _wrap_deg(a):
    return np.degrees(np.abs((a + np.pi) % (2 * np.pi) - np.pi))


def test_short_mission_terminates_and_writes_every_file(tmp_path):
    out = tmp_path / "m"
    result = run_mission(SMALL, out)
    m = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(m)
    inst = m["settings"]["installation"]  # what a mission's bits depend on, recorded
    assert inst["jax"] == jax.__version__ and inst["numpy"] == np.__version__
    assert inst["python"] == platform.python_version()
    assert inst["jax_backend"] == jax.default_backend()
    assert m["terminated"] is True and m["termination_reason"] == "frontier"
    assert m["collisions"] == 0
    assert 1 <= m["steps"] < SMALL.max_steps
    assert m["decisions"] >= 2  # the partition hides part of the room: at least one move
    for f in FILES:
        assert (out / f).is_file(), f
    assert sorted(p.name for p in out.glob("decision_*.png")) == ["decision_000.png",
                                                                 "decision_001.png"]
    assert m["config"] == json.loads(json.dumps(SMALL.to_dict()))
    assert m["seed"] == SMALL.seed and m["alpha"] == SMALL.alpha and m["planner"] == "renyi"
    # The map file is the world-frame estimate on the world's grid.
    occ = load_map(out / "map.yaml")
    assert occ.shape == result.world.shape
    assert occ.resolution == pytest.approx(result.world.resolution)
    # Trajectories: T + 1 poses for T steps; the metrics agree with a recomputation from the
    # TUM files (float64 NumPy here, independently of the mission's code).
    _, est = read_tum(out / "trajectory_est.tum")
    _, true = read_tum(out / "trajectory_true.tum")
    assert est.shape == true.shape == (m["steps"] + 1, 3)
    np.testing.assert_allclose(true[0], SMALL.start, atol=1e-9)
    pos = np.hypot(est[:, 0] - true[:, 0], est[:, 1] - true[:, 1])
    assert m["mean_position_error"] == pytest.approx(pos.mean(), abs=1e-6)
    assert m["mean_heading_error_deg"] == pytest.approx(_wrap_deg(est[:, 2] - true[:, 2]).mean(),
                                                        abs=1e-4)
    travelled = np.sum(np.hypot(*np.diff(true[:, :2], axis=0).T))
    assert m["path_length"] == pytest.approx(travelled, rel=1e-6)
    # The true path never enters a wall: every true pose keeps the robot's clearance.
    assert np.all(result.world.is_free(true[:, 0], true[:, 1], SMALL.robot_radius))
    # Most of the room is mapped, and correctly.
    assert m["coverage"] > 0.8
    assert m["map_accuracy"] > 0.85
    assert 0.0 < m["final_entropy"] < 1.0
    h = np.load(out / "history.npz")
    assert h["entropy"].shape == (m["steps"] + 1,)
    assert h["entropy"][-1] == pytest.approx(m["final_entropy"], abs=1e-6)
    assert h["entropy"][-1] < h["entropy"][0]  # the map gained information


def test_same_seed_same_mission():
    cfg = dataclasses.replace(SMALL, planner="nearest", decision_figures=0, figures=False)
    a = run_mission(cfg)
    b = run_mission(cfg)
    np.testing.assert_array_equal(a.true_world, b.true_world)
    np.testing.assert_array_equal(a.est_world, b.est_world)
    np.testing.assert_array_equal(a.prob, b.prob)
    drop = TIMING_KEYS
    assert {k: v for k, v in a.metrics.items() if k not in drop} == \
        {k: v for k, v in b.metrics.items() if k not in drop}
    c = run_mission(dataclasses.replace(cfg, seed=cfg.seed + 1))
    assert c.true_world.shape != a.true_world.shape or not np.array_equal(c.true_world,
                                                                          a.true_world)


def _explore_slots(c):
    return np.array([k == "explore" for k in c.kinds] + [False] * (len(c.valid) - c.n))


@pytest.mark.parametrize("planner", PLANNERS)
def test_each_planner_runs_through_the_loop(planner):
    """Every planner ends the same small mission by the frontier criterion, and each of its
    choices is the one its rule gives on the decision's candidates."""
    cfg = dataclasses.replace(SMALL, planner=planner, decision_figures=0, figures=False)
    mission = Mission(cfg, keep_decisions=True)
    result = mission.run()
    assert result.metrics["termination_reason"] == "frontier"
    assert result.metrics["collisions"] == 0
    chosen = [d for d in mission.decisions if d.chosen is not None]
    assert chosen
    res = mission.grid.resolution
    for d in chosen:
        c, k = d.candidates, d.chosen
        assert c.valid[k]
        ok = _explore_slots(c)
        lengths = np.where(ok[: c.n], c.path_lengths, np.inf)
        if planner == "renyi":
            # the planner's rule: among the candidates within tie_tolerance of the best
            # reward, the shortest exploration path (a re-visit only if none ties)
            best = np.max(d.scores[c.valid])
            tied = c.valid & (d.scores >= best - cfg.tie_tolerance * max(abs(best), 1.0))
            assert tied[k]
            pool = tied & ok if (tied & ok).any() else tied
            slot_len = np.concatenate([c.path_lengths, np.full(len(c.valid) - c.n, np.inf)])
            assert slot_len[k] == np.min(np.where(pool, slot_len, np.inf))
        elif planner == "nearest":
            assert c.path_lengths[k] == lengths.min()
        elif planner == "explore_lite":
            cost = 3.0 * c.path_lengths - 1.0 * c.cluster_sizes * res
            assert cost[k] == np.min(np.where(ok[: c.n], cost, np.inf))
        else:
            assert c.kinds[k] == "explore"
        if planner == "shannon":
            assert d.scores[k] == np.max(d.scores[ok])


def test_shannon_gain_counts_the_visible_unknown_cells():
    """A hand case: a free room (p = 0) with a 10 x 10 unknown block (p = 0.5, 1 bit per cell)
    in view gives 100 bits; behind a wall (p = 1) it gives none; out of range none."""
    grid = GridSpec(height=100, width=160, resolution=0.02)
    sensor = SensorSpec(r_max=2.5)
    prob = np.zeros(grid.shape)
    prob[40:50, 100:110] = 0.5  # cells x in [2.0, 2.2], y in [0.8, 1.0]
    pts = np.array([[[1.0, 0.9]], [[0.2, 0.9]], [[1.0, 0.9]]], dtype=np.float32)
    mask = np.ones((3, 1), bool)
    base = gains_at_points(prob, grid, pts, mask, sensor)
    walled = prob.copy()
    walled[:, 80:82] = 1.0  # a full-height wall at x = 1.6 .. 1.64
    hidden = gains_at_points(walled, grid, pts, mask, sensor)
    eps = prob.size * 3e-6  # the clip at 1e-7 leaves ~2.5e-6 bits in a certain cell
    assert base[0] == pytest.approx(100.0, abs=eps)
    # From x = 0.2 the block's far corner is 2.2 away (inside R_max = 2.5) and its near
    # corner 1.8: all of it in range.
    assert base[1] == pytest.approx(100.0, abs=eps)
    assert hidden[0] == pytest.approx(0.0, abs=eps)
    far = gains_at_points(prob, grid, np.array([[[0.2, 0.9]]], np.float32), np.ones((1, 1), bool),
                          SensorSpec(r_max=1.0))
    assert far[0] == pytest.approx(0.0, abs=eps)
    # A masked point does not count.
    assert gains_at_points(prob, grid, pts[:1], np.zeros((1, 1), bool), sensor)[0] == 0.0


def test_make_planner_rejects_an_unknown_name():
    from jaxslam.spec import FilterSpec

    spec = FilterSpec(grid=GridSpec(height=10, width=10))
    with pytest.raises(ValueError, match="unknown planner 'greedy'"):
        make_planner("greedy", spec)
    with pytest.raises(ValueError, match="distance_weight"):
        BaselineSettings(distance_weight=-1.0)


@pytest.mark.parametrize("argv, message", [
    (["explore", "--alpha", "-1"], "--alpha must be a finite number >= 0"),
    (["explore", "--world", "no/such/map.yaml", "--start", "1,1,0"], "world file not found"),
    (["explore", "--world", ROOM], "--world needs --start"),
    (["explore", "--world", ROOM, "--start", "0.05,0.6,0"], "inside a wall"),
    (["explore", "--particles", "0"], "--particles must be an integer >= 1"),
    (["explore", "--gate-cells", "-1"], "--gate-cells must be an integer >= 0"),
    (["explore", "--max-turn-deg", "0"], "--max-turn-deg must be a number in (0, 180]"),
    (["explore", "--backoff", "nan"], "--backoff must be a finite number >= 0"),
    (["explore", "--path-check", "-0.5"], "--path-check must be a finite number >= 0"),
    (["explore", "--safety-margin", "inf"], "--safety-margin must be a finite number >= 0"),
    (["explore", "--refine-stride", "0"], "--refine-stride must be an integer >= 1"),
    (["explore", "--proposal-search-stride", "0"],
     "--proposal-search-stride must be an integer >= 1"),
    (["explore", "--proposal-search-stride", "2", "--proposal", "motion"],
     "--proposal-search-stride 2 needs --proposal gmapping or gmapping-is"),
    (["explore", "--scan-slots", "-1"], "--scan-slots must be an integer >= 0"),
    (["explore", "--tie-se", "-1"], "--tie-se must be"),
    (["explore", "--tie-se", "2", "--draws", "1"], "--tie-se 2 needs --draws >= 2"),
    (["map", "--refine-stride", "0"], "--refine-stride must be an integer >= 1, got 0"),
    (["map", "--gate-cells", "-1"], "--gate-cells must be an integer >= 0, got -1"),
    (["map", "--scan-slots", "-1"], "--scan-slots must be >= 0, got -1"),
    (["mc", "--runs", "0"], "--runs must be >= 1"),
    (["sweep", "--alpha", "0.5", "-2"], "--alpha values must be finite and >= 0"),
    (["sweep", "--planner", "renyi", "greedy"], "unknown planner 'greedy'"),
])
def test_bad_options_are_clear_errors_with_status_2(argv, message, capsys, tmp_path):
    assert cli.main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_unknown_planner_is_an_argparse_error_with_status_2(capsys):
    assert cli.main(["explore", "--planner", "greedy"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "invalid choice: 'greedy'" in err[0]


def test_explore_command_writes_the_mission(tmp_path, capsys):
    out = tmp_path / "e"
    rc = cli.main(["explore", "--world", ROOM, "--start", "0.6,0.6,0", "--particles", "16",
                   "--planner", "nearest", "--decision-figures", "1", "--seed", "3",
                   "--out", str(out)])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["seed"] == 3 and m["planner"] == "nearest" and m["terminated"]
    assert m["config"]["start"] == [0.6, 0.6, 0.0]
    assert math.isfinite(m["coverage"])
    assert (out / "decision_000.png").is_file()
    assert "ended by frontier criterion" in capsys.readouterr().out


@pytest.mark.parametrize("bumper", [True, False])
def test_bumper_keeps_the_estimate_at_the_wall(bumper):
    """Drive into the partition: with the bumper the filter is told how far the robot got,
    so its estimate stays with the true robot; without it, it runs on by about one step
    length per bump (the filter believes the commanded 0.1 a.u.)."""
    # path check and scan test off: either would stop the robot before the partition
    cfg = dataclasses.replace(SMALL, bumper=bumper, decision_figures=0, figures=False,
                              path_check=0.0, safety_check=False)
    m = Mission(cfg)
    m.decide("start")
    # start (0.6, 0.6, 0) in the world, so the map frame is the world shifted by the start;
    # the partition at world x = 1.2 lies between the robot and this waypoint
    m.follow([[1.4, 0.0]])
    bumps = sum(m.advance() == "collision" for _ in range(12))
    true_map = m.robot.pose[:2] - np.array(cfg.start[:2])
    err = float(np.hypot(*(m.pose[:2] - true_map)))
    assert bumps >= 5 and m.robot.collisions == bumps
    if bumper:
        assert err < 0.03
    else:
        assert err > 0.05 * bumps


def _drive_into_the_partition(**options):
    """Triggers of up to 8 steps of a plan through the partition (stops at the first)."""
    m = Mission(dataclasses.replace(SMALL, decision_figures=0, figures=False, **options))
    m.decide("start")
    m.follow([[1.4, 0.0]])
    triggers = []
    for _ in range(8):
        triggers.append(m.advance())
        if triggers[-1] is not None:
            break
    return m, triggers


def test_a_plan_into_a_mapped_wall_is_blocked_before_the_robot_touches_it():
    """With the path check on (the scan test off), the mission re-plans ('blocked') as soon
    as the next 0.5 a.u. of the plan come within the robot's radius of the mapped partition,
    before any collision; with both off the robot drives into it."""
    m, triggers = _drive_into_the_partition(safety_check=False)
    assert triggers[-1] == "blocked" and m.robot.collisions == 0
    m, triggers = _drive_into_the_partition(safety_check=False, path_check=0.0)
    assert triggers[-1] == "collision" and m.robot.collisions == 1


def test_the_scan_test_stops_the_robot_short_of_the_wall():
    """With the path check off, the scan test alone keeps the robot off the partition (its
    face at world x = 1.16): the robot stops ('obstacle', the control not executed) within
    the safety radius plus a step of the face and without a collision, then backs off."""
    m, triggers = _drive_into_the_partition(path_check=0.0)
    assert triggers[-1] == "obstacle" and m.robot.collisions == 0
    face = 1.16
    x = m.robot.pose[0]
    safety = m.config.robot_radius + m.config.safety_margin
    assert face - safety - m.config.step_length - 0.02 < x
    assert x < face - m.config.robot_radius
    t = m.t
    m.end_plan("obstacle")  # backs off: the scan shows nothing behind the robot
    assert m.t == t + 1 and m.robot.collisions == 0 and m.robot.pose[0] < x


def test_a_boxed_in_robot_stops_once_then_moves():
    """A scan with returns all round at 0.16 a.u. (inside the safety radius): the first
    control is not made ('obstacle'), the back-off is not made either (the way back is as
    close), and the next control at the same step is executed regardless, so the mission
    loop cannot stall."""
    from jaxslam.spec import Scan

    m = Mission(dataclasses.replace(SMALL, decision_figures=0, figures=False, path_check=0.0))
    m.decide("start")
    m.follow([[0.5, 0.0]])
    b = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    m.scan = Scan(np.full(b.shape, 0.16), b, np.ones(b.shape, dtype=bool))
    t = m.t
    assert m.advance() == "obstacle" and m.t == t
    m.end_plan("obstacle")
    assert m.t == t  # no back-off into the ring
    m.scan = Scan(np.full(b.shape, 0.16), b, np.ones(b.shape, dtype=bool))
    m.follow([[0.5, 0.0]])
    m.advance()
    assert m.t == t + 1


def test_only_banned_clusters_left_lifts_the_bans_once():
    """Ban every cluster at the start: the decision lifts the bans and plans (a mission no
    longer ends on bans older than the map); banned again at the same places, the bans are
    final and the mission ends 'blacklisted'."""
    cfg = dataclasses.replace(SMALL, decision_figures=0, figures=False)
    m = Mission(cfg, keep_decisions=True)
    probe = m.decide("start").candidates
    targets = [probe.targets[i] for i in range(probe.n) if probe.kinds[i] == "explore"]
    assert targets
    for t in targets:
        m.blacklist.add(t, now=m.t)
    d = m.decide("start")
    assert not m.finished and d.chosen is not None and m.n_lifted == 1
    for t in targets:
        m.blacklist.add(t, now=m.t)
    d = m.decide("start")
    assert m.finished and m.reason == "blacklisted" and d.chosen is None and m.n_lifted == 1


def test_follow_rejects_bad_waypoints():
    m = Mission(dataclasses.replace(SMALL, decision_figures=0, figures=False))
    with pytest.raises(ValueError, match="waypoints"):
        m.follow(np.zeros((0, 2)))
    with pytest.raises(ValueError, match="waypoints"):
        m.follow([[np.nan, 0.0]])
    with pytest.raises(ValueError, match="kind"):
        m.follow([[0.5, 0.0]], kind="wander")


@pytest.mark.parametrize("slots", [64, 0])
def test_the_filter_takes_each_scan_with_its_returns_first_in_fewer_slots(slots):
    """``--scan-slots 64`` hands the filter each simulated scan with its real returns, all of
    them and in their order, in a multiple of 64 slots (the default, 128, works alike); ``0``
    the whole padded scan."""
    m = Mission(dataclasses.replace(SMALL, scan_slots=slots))
    seen, given = [], []
    simulate, step = m.world.simulate_scan, m._step

    def record_scan(*args, **kw):
        seen.append(simulate(*args, **kw))
        return seen[-1]

    def record_step(key, state, control, scan, params):
        given.append(scan)
        return step(key, state, control, scan, params)

    m.world.simulate_scan, m._step = record_scan, record_step
    for _ in range(3):
        m._filter_step(np.zeros(2))
    full = m.sensor.max_returns
    assert len(given) == 3
    for raw, scan in zip(seen, given):
        n = int(raw.mask.sum())
        size = scan.mask.shape[0]
        if slots == 0:
            assert size == full and scan is raw
            continue
        assert size == min(full, 64 * -(-n // 64)) < full
        np.testing.assert_array_equal(scan.ranges[:n], raw.ranges[raw.mask])
        np.testing.assert_array_equal(scan.bearings[:n], raw.bearings[raw.mask])
        assert scan.mask[:n].all() and not scan.mask[n:].any()


def test_proposal_search_stride_reaches_the_filter_spec():
    """``--proposal-search-stride 2`` is ``FilterSpec.proposal_search_stride == 2``; the
    default is 1 (the search on the fit's returns)."""
    grid = GridSpec(20, 20)
    assert MissionConfig().filter_spec(grid).proposal_search_stride == 1
    cfg = MissionConfig(proposal_search_stride=2)
    cfg.validate()
    assert cfg.filter_spec(grid).proposal_search_stride == 2


def test_proposal_starts_option_reaches_the_filter_spec_and_bad_ones_are_named():
    """``--proposal-starts=-2,0,2`` is ``FilterSpec.proposal_starts == (-2, 0, 2)``; the
    default is no extra start; a list that does not parse is refused by name."""
    from experiments.errors import UserError

    grid = GridSpec(20, 20)
    assert MissionConfig().filter_spec(grid).proposal_starts == ()
    cfg = MissionConfig(proposal_starts="-2,0,2")
    cfg.validate()
    assert cfg.filter_spec(grid).proposal_starts == (-2.0, 0.0, 2.0)
    for bad in ("abc", "1,nan", "1,,x"):
        with pytest.raises(UserError, match="proposal_starts|proposal-starts"):
            MissionConfig(proposal_starts=bad).validate()


def test_filter_sigma_r_reaches_the_filters_params_and_not_the_simulated_sensor():
    """``--filter-sigma-r`` sets eq. 3-4's ``sigma_r`` (the filter's and the reward's params)
    and leaves the simulated sensor's; 0 (default) is the sensor's; a negative one is
    refused by name."""
    from experiments.errors import UserError

    assert float(MissionConfig().params().sigma_r) == pytest.approx(0.01)
    cfg = MissionConfig(filter_sigma_r=0.0116)
    cfg.validate()
    assert float(cfg.params().sigma_r) == pytest.approx(0.0116)
    assert cfg.sensor().sigma_r == pytest.approx(0.01)
    with pytest.raises(UserError, match="filter_sigma_r|filter-sigma-r"):
        MissionConfig(filter_sigma_r=-0.01).validate()


def test_likelihood_occupancy_and_miss_band_reach_the_filter_spec_and_bad_values_are_named():
    """``--likelihood-occupancy`` and ``--update-miss-band`` set the filter's
    ``FilterSpec.likelihood_occupancy`` and ``update_miss_band`` (defaults: the note's ``map``
    and 0); bad values are refused by name, by the config and by the spec."""
    from experiments.errors import UserError

    grid = GridSpec(20, 20)
    spec = MissionConfig().filter_spec(grid)
    assert spec.likelihood_occupancy == "map" and spec.update_miss_band == 0.0
    cfg = MissionConfig(likelihood_occupancy="not-free", update_miss_band=0.02)
    cfg.validate()
    spec = cfg.filter_spec(grid)
    assert spec.likelihood_occupancy == "not-free" and spec.update_miss_band == 0.02
    with pytest.raises(UserError, match="likelihood_occupancy|likelihood-occupancy"):
        MissionConfig(likelihood_occupancy="free").validate()
    with pytest.raises(UserError, match="update_miss_band|update-miss-band"):
        MissionConfig(update_miss_band=-0.01).validate()
    with pytest.raises(ValueError, match="likelihood_occupancy must be one of map, not-free"):
        FilterSpec(grid=grid, likelihood_occupancy="free")
    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="update_miss_band must be a finite distance"):
            FilterSpec(grid=grid, update_miss_band=bad)


def test_with_islands_the_robot_acts_on_the_lead_island_and_reports_the_whole_set():
    """``--islands 2``: the map and pose a mission plans with are island 0's (its particles'
    plain mean occupancy and weighted mean pose, in NumPy from the state), not the whole set's;
    the pose moments recorded for ``pose_coverage_95`` are the whole set's. Bad counts are
    refused by name."""
    from experiments.errors import UserError

    cfg = dataclasses.replace(SMALL, islands=2, max_steps=6)
    cfg.validate()
    assert cfg.filter_spec(GridSpec(20, 20)).islands == 2
    mission = Mission(cfg)
    for u in ([0.1, 0.0], [0.1, 0.3], [0.1, -0.2], [0.1, 0.0]):  # the filter's steps alone
        mission._filter_step(np.asarray(u))
    st = mission.state
    lw = np.asarray(st.log_weights, np.float64)
    poses = np.asarray(st.poses, np.float64)
    occ = 1.0 / (1.0 + np.exp(-np.asarray(st.logodds, np.float64)))
    half = len(lw) // 2
    np.testing.assert_allclose(mission.prob, occ[:half].mean(axis=0), atol=1e-6)
    assert np.abs(mission.prob - occ.mean(axis=0)).max() > 1e-3  # the islands' maps differ
    w = np.exp(lw[:half] - lw[:half].max())
    w /= w.sum()
    np.testing.assert_allclose(mission.pose[:2], w @ poses[:half, :2], atol=1e-5)
    wall = np.exp(lw - lw.max())
    wall /= wall.sum()
    _, _, mean, _ = mission._infos[-1]  # the step's moments, of the set after it
    np.testing.assert_allclose(np.asarray(mean)[:2], wall @ poses[:, :2], atol=1e-5)
    assert np.abs(mission.pose[:2] - np.asarray(mean)[:2]).max() > 0  # two estimates
    with pytest.raises(UserError, match="--islands 3 must divide --particles 16"):
        dataclasses.replace(SMALL, islands=3).validate()
    # The default is two islands; an odd S is refused with the way out named.
    assert MissionConfig().islands == 2
    with pytest.raises(UserError, match=r"--islands 2 must divide --particles 15 \(--islands 1"):
        MissionConfig(particles=15).validate()
    MissionConfig(particles=15, islands=1).validate()


def test_with_a_lead_island_the_robot_acts_on_its_particles():
    """``--islands 4 --lead-island 7`` with 16 particles: islands of 7, 3, 3 and 3; the mission
    plans with the first 7 particles' mean map and weighted mean pose (NumPy from the state),
    the moments recorded for ``pose_coverage_95`` are the whole set's. Layouts that do not
    add up are refused by name."""
    from experiments.errors import UserError

    cfg = dataclasses.replace(SMALL, islands=4, lead_island=7, max_steps=6)
    cfg.validate()
    assert cfg.filter_spec(GridSpec(20, 20)).island_sizes == (7, 3, 3, 3)
    mission = Mission(cfg)
    for u in ([0.1, 0.0], [0.1, 0.3], [0.1, -0.2], [0.1, 0.0]):
        mission._filter_step(np.asarray(u))
    st = mission.state
    lw = np.asarray(st.log_weights, np.float64)
    poses = np.asarray(st.poses, np.float64)
    occ = 1.0 / (1.0 + np.exp(-np.asarray(st.logodds, np.float64)))
    np.testing.assert_allclose(mission.prob, occ[:7].mean(axis=0), atol=1e-6)
    w = np.exp(lw[:7] - lw[:7].max())
    w /= w.sum()
    np.testing.assert_allclose(mission.pose[:2], w @ poses[:7, :2], atol=1e-5)
    # each island keeps the share 1/4 of the whole set's weight
    shares = [np.exp(lw[a:b]).sum() for a, b in ((0, 7), (7, 10), (10, 13), (13, 16))]
    np.testing.assert_allclose(shares, 0.25, rtol=1e-5)
    wall = np.exp(lw - lw.max())
    wall /= wall.sum()
    _, _, mean, _ = mission._infos[-1]
    np.testing.assert_allclose(np.asarray(mean)[:2], wall @ poses[:, :2], atol=1e-5)
    for kw, msg in ((dict(islands=1, lead_island=7), "--lead-island 7 needs --islands >= 2"),
                    (dict(islands=3, lead_island=7), r"minus it \(9\) a positive multiple"),
                    (dict(islands=4, lead_island=16), r"minus it \(0\)"),
                    (dict(islands=4, lead_island=7, island_weights="evidence"),
                     "--lead-island needs --island-weights equal")):
        with pytest.raises(UserError, match=msg):
            dataclasses.replace(SMALL, **kw).validate()
