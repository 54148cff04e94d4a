"""The filter on simulated scenarios: known-pose mapping, clutter, and SLAM on the loop."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import metrics
from experiments.mapping import filter_spec_for_log, map_log, score, simulate_log
from experiments.sim.world import SensorConfig, World
from jaxslam import filter as F
from jaxslam.se2_np import apply_control as apply_control_np
from jaxslam.spec import FilterSpec, GridSpec, Scan


@pytest.fixture(scope="module")
def office_log(tmp_path_factory):
    return simulate_log(tmp_path_factory.mktemp("office") / "log.npz", "paper-office", seed=3)


def wall_band(world, cells: int) -> np.ndarray:
    """Cells within ``cells`` cells of an occupied cell (occupied ones included)."""
    k = np.ones((2 * cells + 1, 2 * cells + 1), np.uint8)
    return cv2.dilate(world.occupied.astype(np.uint8), k) > 0


def test_known_pose_mapping_of_paper_office(office_log):
    """S = 1, no motion noise, executed controls: the map is the sensor model's alone.

    With the default gate (each return credits only the cell it lands in) at least 98 % of
    the observed cells are classified correctly (measured 0.996). Over a 5 x 5 stencil the
    free cell in front of every wall is credited too (a return at the wall cell's centre is
    only 2 sigma_r from it) and turns occupied: 0.954, the wall band's inflation.
    """
    log = office_log
    spec = filter_spec_for_log(log, n_particles=1)
    params = log.sensor.params(motion_noise=(0.0, 0.0, 0.0, 0.0))
    result = map_log(jax.random.PRNGKey(0), log, params, spec, true_pose_controls=True)
    m = score(result, log)
    assert m["mean_position_error"] < 1e-4
    assert m["map_accuracy"] >= 0.98
    world = log.world()
    p = result.prob_world
    cells = metrics.observable_cells(world, log.start_pose) & ~wall_band(world, 2)
    decided = cells & ((p < metrics.FREE_BELOW) | (p > metrics.OCCUPIED_ABOVE))
    assert decided.sum() > 0.9 * cells.sum()
    assert np.mean((p[decided] > 0.5) == world.occupied[decided]) >= 0.995
    # the walls themselves are mapped, not only the space in front of them
    occ_obs = metrics.observable_cells(world, log.start_pose) & world.occupied
    assert np.mean(p[occ_obs] > metrics.OCCUPIED_ABOVE) > 0.65
    # and the free layer in front of the walls is free, which the 5 x 5 stencil misses
    front = metrics.observable_cells(world, log.start_pose) & wall_band(world, 1) & ~world.occupied
    stencil = map_log(jax.random.PRNGKey(0), log, params,
                      filter_spec_for_log(log, n_particles=1, gate_cells=2),
                      true_pose_controls=True)
    assert np.mean(p[front] < metrics.FREE_BELOW) > np.mean(stencil.prob_world[front]
                                                            < metrics.FREE_BELOW) + 0.3


def _room(size=2.0, res=0.02):
    n = int(round(size / res))
    occ = np.zeros((n, n), bool)
    occ[:3, :] = occ[-3:, :] = occ[:, :3] = occ[:, -3:] = True
    return World(occ, res, (0.0, 0.0), name="room")


def _clutter_cells(z, cfg, start, g):
    """Cells within the +-2 stencil of the clutter returns of a scan (map frame)."""
    out = np.zeros(g.shape, bool)
    sel = np.asarray(z.mask)[cfg.n_beams:]
    r = np.asarray(z.ranges)[cfg.n_beams:][sel]
    b = np.asarray(z.bearings)[cfg.n_beams:][sel]
    col = np.floor((r * np.cos(b) - g.origin_x) / g.resolution).astype(int)
    row = np.floor((r * np.sin(b) - g.origin_y) / g.resolution).astype(int)
    for i, j in zip(row, col):
        out[max(i - 2, 0):i + 3, max(j - 2, 0):j + 3] = True
    return out


def test_clutter_phantoms_do_not_survive():
    """lambda = 8: one clutter return lifts its cell to the clamp (+7), then each scan that
    sees the cell without a return takes log(1 - P_d) = -1.6 off. After ten scans from a
    standing robot, no phantom made by the clutter of the first five scans survives in the
    free space (unless later clutter fell on the same spot), although such phantoms existed.

    With eq. 3 on the return's own cell a clutter return makes one phantom cell (over the
    5 x 5 stencil it made several): about 8 x 5 x 15 % = 6 expected in the room's interior
    after five scans (15 %: the interior's share of the sensor disc), 4 here."""
    world = _room()
    cfg = SensorConfig()
    start = np.array([1.0, 1.0, 0.3])
    spec = FilterSpec(grid=GridSpec.centred((-1.1, 1.1), (-1.1, 1.1)),
                      sensor=cfg.sensor_spec(), n_particles=1)
    g = spec.grid
    params = cfg.params(motion_noise=(0.0, 0.0, 0.0, 0.0))
    init, step = F.make_filter(spec)
    state = init()
    rng = np.random.default_rng(0)
    early = np.zeros(g.shape, bool)
    late = np.zeros(g.shape, bool)
    # map-frame cell centres in the world: the start frame is rotated by start[2]
    xs, ys = g.cell_centres()
    lx, ly = np.meshgrid(xs, ys)
    c, s = np.cos(start[2]), np.sin(start[2])
    wx, wy = start[0] + c * lx - s * ly, start[1] + s * lx + c * ly
    inside = (wx > 0.15) & (wx < 1.85) & (wy > 0.15) & (wy < 1.85) & (np.hypot(lx, ly) < 2.3)
    for k in range(10):
        z = world.simulate_scan(rng, start, cfg)
        state, _ = step(jax.random.PRNGKey(k), state, jnp.zeros(2),
                        Scan(*[jnp.asarray(a) for a in z]), params)
        if k < 5:
            early |= _clutter_cells(z, cfg, start, g)
        else:
            late |= _clutter_cells(z, cfg, start, g)
        if k == 4:
            assert (np.asarray(F.map_estimate(state, spec)) > 0.5)[inside & early].sum() >= 3
    prob = np.asarray(F.map_estimate(state, spec))
    assert not (inside & early & ~late & (prob > 0.5)).any()
    assert np.mean(prob[inside & ~early & ~late] < 0.2) > 0.999


@pytest.fixture(scope="module")
def loop_logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("loop")
    return [simulate_log(d / f"loop{s}.npz", "loop", seed=s) for s in range(1, 6)]


def dead_reckoning(log):
    poses = [log.true_poses[0]]
    for u in log.controls:
        poses.append(apply_control_np(poses[-1], u))
    return np.array(poses)


def test_dead_reckoning_drifts_on_the_loop(loop_logs):
    """The default motion noise is realistic: dead reckoning ends the loop >= 0.2 a.u. off."""
    ends = [np.hypot(*(dead_reckoning(log)[-1, :2] - log.true_poses[-1, :2]))
            for log in loop_logs]
    assert np.mean(ends) >= 0.2


def _slam_errors(log, seed, steps=None, refine_steps=0):
    spec = filter_spec_for_log(log, n_particles=40, refine_steps=refine_steps)
    r = map_log(jax.random.PRNGKey(seed), log, log.sensor.params(), spec, steps=steps)
    pos, _ = metrics.pose_errors(r.est_world, r.true_world)
    dr, _ = metrics.pose_errors(dead_reckoning(log)[: len(pos)], r.true_world)
    return float(np.mean(pos)), float(np.mean(dr))


@pytest.fixture(scope="module")
def short_errors(loop_logs):
    """Mean position errors of SLAM and of dead reckoning on one seed (log and key 1), the
    first 150 of the loop route's 212 steps: the default run's version of the five seeds."""
    return _slam_errors(loop_logs[0], 1, steps=150)


def test_slam_beats_dead_reckoning_short(short_errors):
    """Default-run version of the five seeds' test: one seed, the first 150 steps."""
    slam, dr = short_errors
    assert slam <= 0.5 * dr


def test_slam_within_0_05_short(short_errors):
    """Default-run version of the five seeds' 0.05 bound, on the one seed of the test above.

    The bound is the five seeds' mean and holds here seed by seed: each seed's error over the
    whole loop was 0.011-0.038 (keys 1-5; mean 0.027), over the first 150 steps 0.014-0.035
    (seed 1: 0.015), while dead reckoning's over those 150 steps is 0.064-0.40 (seed 1:
    0.086), so a filter that tracked no better than its odometry would fail it.
    """
    assert short_errors[0] <= 0.05


@pytest.fixture(scope="module")
def loop_errors(loop_logs):
    return np.array([_slam_errors(log, s) for s, log in enumerate(loop_logs, 1)])


@pytest.fixture(scope="module")
def refined_loop_errors(loop_logs):
    return np.array([_slam_errors(log, s, refine_steps=3) for s, log in enumerate(loop_logs, 1)])


@pytest.mark.slow
def test_slam_on_the_loop_five_seeds_halves_dead_reckoning(loop_errors):
    """Five seeds over the whole loop (about 45 s with the next test, which shares them, so
    both ``slow``; ``test_slam_beats_dead_reckoning_short`` runs by default)."""
    slam, dr = loop_errors.mean(axis=0)
    assert slam <= 0.5 * dr


@pytest.mark.slow
def test_slam_on_the_loop_five_seeds_within_0_05(loop_errors):
    """The note's plain proposal: measured 0.027 (S = 40, keys 1-5); with eq. 3 over a
    5 x 5 stencil it was 0.086, the walls mapped a cell thick towards the robot.
    (``slow``: ``test_slam_within_0_05_short`` runs by default.)"""
    assert loop_errors.mean(axis=0)[0] <= 0.05


def test_refined_slam_beats_dead_reckoning_short(loop_logs):
    """Default-run version of the next test: the refined proposal on one seed, the first 150
    steps of the loop route, at most half of dead reckoning's error (one seed's error swings
    too much to test the five seeds' 0.05 bound fairly)."""
    slam, dr = _slam_errors(loop_logs[0], 1, steps=150, refine_steps=3)
    assert slam <= 0.5 * dr


@pytest.mark.slow
def test_refined_slam_on_the_loop_five_seeds_within_0_05(refined_loop_errors):
    """The gradient-refined motion proposal (3 saddle-free Newton steps), S = 40, 5 seeds
    (about 150 s, so ``slow``; the short version above runs by default).

    Measured 0.018 (keys 1-5); with eq. 3 over a 5 x 5 stencil it was 0.034 (keys 1-5) and
    0.032 (keys 101-105), and the outer-product curvature (``refine_method="bhhh"``) 0.035
    and 0.034; dead reckoning 0.298.
    """
    slam, dr = refined_loop_errors.mean(axis=0)
    assert slam <= 0.05 and slam <= 0.5 * dr


@pytest.mark.slow
def test_the_kept_gmapping_default_on_the_loop_five_seeds(tmp_path):
    """The missions' filter since issue 15 (GMapping's proposal, 3 Newton steps, eq. 4 tempered
    by 15, S = 40) on the loop route, seeds 0-4 with key = seed, through the study command's
    path (``python -m experiments.study.filter_study --setting
    proposal=gmapping,temperature=15``). ``docs/decisions.md`` ("Filter") quotes the means
    0.0081 (error), 15.3 (ESS median), 0.508 (coverage) against 0.0327, 1.2 and 0.001 for the
    missions' previous filter (0.0084, 15.2, 0.480 with two trial points per Newton step, the
    default since 2026-12-23); this checks the goals they meet (error <= 0.025, ESS median >=
    S / 3) and that the coverage, short of its goal (0.85), stays at 0.4 or more (about 7
    minutes)."""
    from experiments.study.filter_study import Setting, run_one

    setting = Setting(proposal="gmapping", temperature=15.0)
    runs = [run_one(simulate_log(tmp_path / f"loop{s}.npz", "loop", seed=s), setting, s)[0]
            for s in range(5)]
    err = np.mean([m["mean_position_error"] for m in runs])
    ess = np.mean([m["ess_median"] for m in runs])
    cover = np.mean([m["pose_coverage_95"] for m in runs])
    assert err <= 0.025
    assert ess >= 40 / 3
    assert cover >= 0.4
