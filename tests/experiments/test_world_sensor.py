"""The simulated sensor, the free-space tests and the true robot.

The grid traversal is checked against an independent exact reference (a slab test of every
beam against every occupied cell square, float64). Sensor statistics are checked with bounds
whose false-failure probability is stated (each at most 1e-6).
"""

import math

import numpy as np
import pytest
from scipy import stats

from experiments.sim.robot import TrueRobot
from experiments.sim.scenarios import load_scenario
from experiments.sim.world import (
    ROBOT_RADIUS_DEFAULT,
    SensorConfig,
    World,
    filter_grid_spec,
    sample_clutter,
)
from jaxslam.se2_np import apply_control as apply_control_np
from jaxslam.se2_np import wrap_angle as wrap_angle_np
from jaxslam.spec import Params, SensorSpec

Z = 5.33  # two-sided normal quantile, false-failure probability 1e-7
CHI_LO, CHI_HI = 5e-8, 1 - 5e-8


@pytest.fixture(scope="module")
def office():
    return load_scenario("paper-office").world


def _free_poses(world, n, rng, radius=0.2):
    x0, x1, y0, y1 = world.extent
    out = []
    while len(out) < n:
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        if world.is_free(x, y, radius):
            out.append((x, y, rng.uniform(-math.pi, math.pi)))
    return np.array(out)


def _slab_first_hits(world, pose, bearings, r_max):
    """Reference: first occupied square along each ray by the slab method (float64)."""
    res = world.resolution
    rows, cols = np.nonzero(world.occupied)
    x0 = world.origin_x + cols * res
    y0 = world.origin_y + rows * res
    near = np.hypot(x0 + res / 2 - pose[0], y0 + res / 2 - pose[1]) < r_max + 2 * res
    rows, cols, x0, y0 = rows[near], cols[near], x0[near], y0[near]
    ang = pose[2] + bearings
    dx, dy = np.cos(ang)[:, None], np.sin(ang)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx0, tx1 = (x0 - pose[0]) / dx, (x0 + res - pose[0]) / dx
        ty0, ty1 = (y0 - pose[1]) / dy, (y0 + res - pose[1]) / dy
    t_near = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
    t_far = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
    hit = (t_near <= t_far) & (t_far >= 0)
    entry = np.where(hit, np.maximum(t_near, 0.0), np.inf)
    k = np.argmin(entry, axis=1)
    b = np.arange(len(bearings))
    found = np.isfinite(entry[b, k])
    cx = world.origin_x + (cols[k] + 0.5) * res
    cy = world.origin_y + (rows[k] + 0.5) * res
    centre_range = np.hypot(cx - pose[0], cy - pose[1])
    valid = found & (centre_range <= r_max)
    return valid, rows[k], cols[k], entry[b, k]


def test_grid_traversal_matches_slab_reference(office):
    cfg = SensorConfig()
    beams = cfg.sensor_spec().beam_bearings()
    rng = np.random.default_rng(0)
    for pose in _free_poses(office, 12, rng):
        valid, row, col, _, _, t_enter = office.visible_cells(pose, cfg)
        rv, rr, rc, rt = _slab_first_hits(office, pose, beams, cfg.r_max)
        assert np.array_equal(valid, rv)
        assert np.array_equal(row[valid], rr[rv]) and np.array_equal(col[valid], rc[rv])
        assert np.allclose(t_enter[valid], rt[rv], atol=1e-9)


def test_beam_leaving_the_map_returns_nothing():
    w = World(np.zeros((20, 20), dtype=bool), 0.1)
    cfg = SensorConfig(clutter_rate=0.0)
    scan = w.simulate_scan(np.random.default_rng(0), [1.0, 1.0, 0.0], cfg)
    assert not scan.mask.any()


def test_noise_free_returns_are_first_hit_centres_within_r_max(office):
    cfg = SensorConfig(p_d=1.0, sigma_r=0.0, sigma_b=0.0, clutter_rate=0.0)
    beams = cfg.sensor_spec().beam_bearings()
    rng = np.random.default_rng(1)
    for pose in _free_poses(office, 6, rng):
        scan = office.simulate_scan(rng, pose, cfg)
        rv, rr, rc, _ = _slab_first_hits(office, pose, beams, cfg.r_max)
        n_b = cfg.n_beams
        assert np.array_equal(scan.mask[:n_b], rv) and not scan.mask[n_b:].any()
        r = scan.ranges[:n_b][rv].astype(np.float64)
        b = scan.bearings[:n_b][rv].astype(np.float64)
        assert np.all(r <= cfg.r_max + 1e-6)
        # The end point of each return is the centre of the first occupied cell on its beam:
        # nothing behind a wall.
        ex = pose[0] + r * np.cos(pose[2] + b)
        ey = pose[1] + r * np.sin(pose[2] + b)
        cx, cy = office.cell_centre(rr[rv], rc[rv])
        assert np.allclose(ex, cx, atol=2e-5) and np.allclose(ey, cy, atol=2e-5)


@pytest.fixture(scope="module")
def many_scans(office):
    cfg = SensorConfig()
    rng = np.random.default_rng(2)
    poses = _free_poses(office, 60, rng)
    truth = [office.visible_cells(p, cfg) for p in poses]
    scans = [office.simulate_scan(rng, p, cfg) for p in poses]
    return cfg, poses, truth, scans


def test_detection_rate_is_p_d(many_scans):
    cfg, _, truth, scans = many_scans
    n_b = cfg.n_beams
    n = sum(int(t[0].sum()) for t in truth)
    k = sum(int(s.mask[:n_b][t[0]].sum()) for t, s in zip(truth, scans))
    # Beams without a visible cell never return.
    assert all(not s.mask[:n_b][~t[0]].any() for t, s in zip(truth, scans))
    lo, hi = stats.binom.ppf([CHI_LO, CHI_HI], n, cfg.p_d)
    assert n > 10000 and lo <= k <= hi


def test_range_and_bearing_noise_have_the_set_spread(many_scans):
    cfg, _, truth, scans = many_scans
    n_b = cfg.n_beams
    dr, db = [], []
    for (valid, _, _, rng_c, brg_c, _), s in zip(truth, scans):
        det = s.mask[:n_b]
        dr.append(s.ranges[:n_b][det].astype(np.float64) - rng_c[det])
        db.append(wrap_angle_np(s.bearings[:n_b][det].astype(np.float64) - brg_c[det]))
    for x, sigma in ((np.concatenate(dr), cfg.sigma_r), (np.concatenate(db), cfg.sigma_b)):
        n = x.size
        # float32 storage adds at most ~2e-7 rad / 1.5e-7 a.u. rounding: negligible here.
        assert abs(x.mean()) < Z * sigma / math.sqrt(n)
        lo, hi = stats.chi2.ppf([CHI_LO, CHI_HI], n) / n
        assert lo * sigma**2 < np.mean(x**2) < hi * sigma**2


def test_exact_return_model_ranges_are_entry_distances(office):
    cfg = SensorConfig(return_model="exact", sigma_r=0.0, sigma_b=0.0, p_d=1.0, clutter_rate=0.0)
    beams = cfg.sensor_spec().beam_bearings()
    pose = np.array([2.2, 0.65, math.radians(80)])
    scan = office.simulate_scan(np.random.default_rng(0), pose, cfg)
    rv, _, _, rt = _slab_first_hits(office, pose, beams, cfg.r_max)
    m = scan.mask[:cfg.n_beams]
    assert np.array_equal(m, rv)
    assert np.allclose(scan.ranges[:cfg.n_beams][m], rt[rv], atol=1e-5)
    assert np.allclose(scan.bearings[:cfg.n_beams][m], beams[m], atol=1e-6)


def test_clutter_count_is_poisson():
    cfg = SensorConfig()
    rng = np.random.default_rng(3)
    n = 20000
    counts = np.array([sample_clutter(rng, cfg)[0] for _ in range(n)], dtype=np.float64)
    lam = cfg.clutter_rate
    assert abs(counts.mean() - lam) < Z * math.sqrt(lam / n)
    # Var of the sample variance of a Poisson: (mu4 - sigma^4) / n = (lam + 2 lam^2) / n.
    assert abs(counts.var(ddof=1) - lam) < Z * math.sqrt((lam + 2 * lam**2) / n)
    # The cap only bites beyond max_clutter.
    capped = SensorConfig(clutter_rate=50.0, max_clutter=3)
    assert max(sample_clutter(rng, capped)[0] for _ in range(50)) == 3


def test_clutter_is_uniform_on_the_disc():
    cfg = SensorConfig()
    rng = np.random.default_rng(4)
    r, b = [], []
    while sum(map(len, r)) < 20000:
        _, cr, cb = sample_clutter(rng, cfg)
        r.append(cr)
        b.append(cb)
    r, b = np.concatenate(r), np.concatenate(b)
    # Range density rho / (pi R^2) * 2 pi = 2 rho / R^2: CDF (rho / R)^2.
    assert stats.kstest(r, lambda x: np.clip(x / cfg.r_max, 0, 1) ** 2).pvalue > 1e-6
    assert stats.kstest(b, stats.uniform(-math.pi, 2 * math.pi).cdf).pvalue > 1e-6
    assert np.all((b > -math.pi) & (b <= math.pi)) and np.all(r <= cfg.r_max)


def test_scan_layout_and_clutter_slots(office):
    cfg = SensorConfig(p_d=0.0)
    rng = np.random.default_rng(5)
    counts = []
    for _ in range(200):
        s = office.simulate_scan(rng, [2.2, 0.65, 1.0], cfg)
        assert s.ranges.shape == s.bearings.shape == s.mask.shape == (cfg.max_returns,)
        assert s.ranges.dtype == np.float32 and s.mask.dtype == bool
        k = int(s.mask.sum())
        assert not s.mask[:cfg.n_beams].any()
        assert s.mask[cfg.n_beams:cfg.n_beams + k].all()  # clutter first, then padding
        assert np.all(s.ranges[~s.mask] == 0)
        counts.append(k)
    assert abs(np.mean(counts) - 8.0) < Z * math.sqrt(8.0 / 200)


def test_config_helpers():
    cfg = SensorConfig(p_d=0.7, clutter_rate=3.0, max_clutter=20, n_beams=100)
    spec = cfg.sensor_spec()
    assert isinstance(spec, SensorSpec) and spec.max_returns == 120 == cfg.max_returns
    p = cfg.params()
    assert isinstance(p, Params)
    assert float(p.p_d) == pytest.approx(0.7) and float(p.clutter_rate) == 3.0
    assert SensorConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="p_d"):
        SensorConfig(p_d=1.5)
    with pytest.raises(ValueError, match="return_model"):
        SensorConfig(return_model="nope")


def _brute_is_free(world, x, y, radius):
    res = world.resolution
    rows, cols = np.nonzero(world.occupied)
    qx0 = world.origin_x + cols * res
    qy0 = world.origin_y + rows * res
    dx = np.maximum(np.maximum(qx0[None] - x[:, None], x[:, None] - qx0[None] - res), 0)
    dy = np.maximum(np.maximum(qy0[None] - y[:, None], y[:, None] - qy0[None] - res), 0)
    clear = np.all(dx**2 + dy**2 >= radius**2, axis=1)
    ex0, ex1, ey0, ey1 = world.extent
    on = (x - radius >= ex0) & (x + radius <= ex1) & (y - radius >= ey0) & (y + radius <= ey1)
    return clear & on


def test_is_free_and_config_free_against_brute_force():
    rng = np.random.default_rng(6)
    occ = rng.random((30, 40)) < 0.03
    w = World(occ, 0.05, (-1.0, 0.5))
    x = rng.uniform(-1.2, 1.2, 3000)
    y = rng.uniform(0.3, 2.2, 3000)
    for radius in (0.0, 0.07, 0.15):
        if radius > 0:
            assert np.array_equal(w.is_free(x, y, radius), _brute_is_free(w, x, y, radius))
        xs, ys = w.grid_spec.cell_centres()
        gx, gy = np.meshgrid(xs, ys)
        assert np.array_equal(w.config_free(radius), w.is_free(gx, gy, radius))
    # Radius 0: the point's own cell decides.
    r, c = np.nonzero(occ)
    cx, cy = w.cell_centre(r, c)
    assert not w.is_free(cx, cy, 0.0).any()


def test_true_robot_never_ends_inside_a_wall(office):
    rng = np.random.default_rng(7)
    robot = TrueRobot(office, [2.2, 0.65, math.radians(80)])
    hits = 0
    for _ in range(400):
        before = robot.pose.copy()
        u = np.array([rng.uniform(0.0, 0.6), rng.uniform(-math.pi, math.pi)])
        hit = robot.move(rng, u)
        hits += hit
        assert office.is_free(robot.pose[0], robot.pose[1], ROBOT_RADIUS_DEFAULT)
        assert np.allclose(robot.pose, apply_control_np(before, robot.executed), atol=1e-12)
        if hit:
            assert abs(robot.executed[0]) < abs(u[0]) + 10 * 0.05 * abs(u[0]) + 1e-9
            assert 0.0 <= robot.fraction < 1.0
        else:
            assert robot.fraction == 1.0
    assert hits == robot.collisions and hits > 0


def test_collision_stops_at_the_wall():
    occ = np.zeros((50, 50), dtype=bool)
    occ[:, 40:] = True  # a wall from x = 0.8
    w = World(occ, 0.02)
    robot = TrueRobot(w, [0.3, 0.5, 0.0], motion_noise=(0, 0, 0, 0))
    assert robot.move(np.random.default_rng(0), [1.0, 0.0])
    # Stops where the disc touches the wall, within one check spacing (res / 4).
    assert 0.8 - 0.15 - 0.005 - 1e-9 <= robot.pose[0] < 0.8 - 0.15
    assert robot.collisions == 1
    # the bumper's reading: it covered (0.35 - up to one check spacing) of the 1.0 asked
    assert 0.345 - 1e-9 <= robot.fraction <= 0.35 + 1e-12
    assert robot.fraction == pytest.approx(robot.executed[0] / 1.0)
    assert not robot.move(np.random.default_rng(0), [-0.2, 0.0])
    assert robot.fraction == 1.0
    with pytest.raises(ValueError, match="not free"):
        TrueRobot(w, [0.9, 0.5, 0.0])


def test_filter_grid_spec_covers_the_world_in_the_start_frame(office):
    start = np.array([2.2, 0.65, math.radians(80)])
    spec = filter_grid_spec(office, start, resolution=0.02, margin=0.3)
    x0, x1, y0, y1 = office.extent
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    c, s = math.cos(start[2]), math.sin(start[2])
    d = corners - start[:2]
    local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    gx0, gy0 = spec.origin_x, spec.origin_y
    gx1, gy1 = gx0 + spec.width * 0.02, gy0 + spec.height * 0.02
    assert np.all(local[:, 0] >= gx0 + 0.3 - 1e-9) and np.all(local[:, 0] <= gx1 - 0.3 + 1e-9)
    assert np.all(local[:, 1] >= gy0 + 0.3 - 1e-9) and np.all(local[:, 1] <= gy1 - 0.3 + 1e-9)
    # Tight: no more than one cell of slack beyond the margin on each side.
    assert spec.width * 0.02 <= np.ptp(local[:, 0]) + 0.6 + 0.04 + 1e-9
    assert spec.height * 0.02 <= np.ptp(local[:, 1]) + 0.6 + 0.04 + 1e-9
