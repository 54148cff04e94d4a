"""The calibration replay (jaxslam.laplace_replay): its likelihood, map update, proposal, fit.

What is checked:

* on a map known everywhere, :func:`scan_log_likelihood` equals
  :func:`jaxslam.measurement.rfs_log_likelihood` (itself checked against float64 NumPy in
  ``test_rfs_calibration.py``), with every beam scored and with the beam window;
* on a map with unknown cells, it equals a float64 NumPy evaluation of the restricted Poisson
  formula built on the simulator's own grid traversal (``World.first_hits``);
* the built map's update on a hand-computed case;
* the Laplace weight of one move against a brute-force integral over the move's noise;
* the replay tracks the true poses of a simulated log in its known map to a millimetre;
* a fit on a short simulated log lands within 20 % of the simulator's ``P_d``, ``lambda`` and
  ``sigma_r`` in 30 Adam steps (50 in the slow version; the bound: the realised clutter count
  of 25 scans has a standard deviation of ``sqrt(8 / 25) / 8 = 7 %`` of ``lambda``; 20 % is
  nearly three of them, and the known-pose fit lands within 5 % of the realised values);
* slow: the README's command on ``paper-office`` seeds 0-4 within 20 % on every seed.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fits import assert_recovers_pd_lambda_sigma_r
from worlds import box_world

from experiments.sim.simulate import simulate
from experiments.sim.world import SensorConfig, World, filter_grid_spec, known_map_logodds
from jaxslam import calibration, measurement
from jaxslam import laplace_replay as L
from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec, default_params

SENSOR = SensorConfig(n_beams=180, r_max=1.5, max_clutter=30)  # P_d 0.8, lambda 8
START = np.array([0.3, 0.3, 0.0])  # on a world cell corner: filter cells = world cells


@pytest.fixture(scope="module")
def case():
    world = box_world()
    res = simulate(world, START, np.array([[1.1, 0.3], [1.1, 0.9], [0.3, 0.9]]),
                   np.random.default_rng(3), sensor=SENSOR, max_steps=30, max_step=0.1)
    grid = world.grid_spec
    known = known_map_logodds(world, (0.0, 0.0, 0.0), grid)
    scans = Scan(*[jnp.asarray(a) for a in res.scans])
    controls = jnp.asarray(np.concatenate([np.zeros((1, 2)), res.controls]), jnp.float32)
    return world, res, grid, known, scans, controls


def _spec(grid, s=4, **kw):
    return L.ReplaySpec(grid=grid, sensor=SENSOR.sensor_spec(), n_particles=s, **kw)


def test_known_map_likelihood_is_the_rfs_likelihood(case):
    _, res, grid, known, scans, _ = case
    fspec = FilterSpec(grid=grid, sensor=SENSOR.sensor_spec(), n_particles=1, likelihood="rfs",
                       update_map=False)
    occ, blk = jnp.asarray(known > 0), jnp.asarray(~(known < 0))
    # Jitted (the spec static), as the filter and the replay run them; op by op this took 30 s.
    rfs = jax.jit(measurement.rfs_log_likelihood, static_argnums=(4,))
    replay = jax.jit(L.scan_log_likelihood, static_argnums=(5,))
    for k in (2, 9, 17):
        z = Scan(*[a[k] for a in scans])
        pose = jnp.asarray(res.true_poses[k], jnp.float32)
        for prm in (default_params(), default_params(p_d=0.5, clutter_rate=2.0, sigma_r=0.03)):
            ref = float(rfs(pose, jnp.asarray(known), z, prm, fspec))
            every = float(replay(pose, occ, blk, z, prm, _spec(grid, beam_window=None)))
            window = float(replay(pose, occ, blk, z, prm, _spec(grid)))
            assert every == pytest.approx(ref, rel=1e-6, abs=1e-3)
            assert window == pytest.approx(ref, rel=1e-5, abs=1e-2)


def _reference_restricted(occupied, unknown, res, pose, scan, prm, sensor: SensorSpec):
    """float64 NumPy: trace each beam through the not-free cells with the simulator's
    traversal; occupied first cell within R_max: a target; unknown: the beam's known range
    ends at the cell's near side."""
    blocking = World(occupied | unknown, res, (0.0, 0.0), "blocking")
    bearings = sensor.beam_bearings()
    hit, row, col, _ = blocking.first_hits(pose, bearings, sensor.r_max)
    cx, cy = (col + 0.5) * res, (row + 0.5) * res
    dist = np.hypot(cx - pose[0], cy - pose[1])
    is_occ = hit & occupied[np.clip(row, 0, None), np.clip(col, 0, None)]
    target = is_occ & (dist <= sensor.r_max)
    r_end = np.where(hit & ~is_occ, np.minimum(np.maximum(dist - res / 2, 0), sensor.r_max),
                     sensor.r_max)
    p_d, lam = float(prm.p_d), float(prm.clutter_rate)
    sr, sb = float(prm.sigma_r), float(prm.sigma_b)
    total = -lam * np.sum((r_end / sensor.r_max) ** 2) / len(bearings) - p_d * target.sum()
    rho_t = np.hypot(cx - pose[0], cy - pose[1])
    brg_t = np.arctan2(cy - pose[1], cx - pose[0]) - pose[2]
    for r, b, m in zip(np.asarray(scan.ranges, np.float64), np.asarray(scan.bearings, np.float64),
                       np.asarray(scan.mask), strict=True):
        if not m:
            continue
        beam = int(np.argmin(np.abs((bearings - b + np.pi) % (2 * np.pi) - np.pi)))
        if r > r_end[beam]:
            continue
        eb = (b - brg_t + np.pi) % (2 * np.pi) - np.pi
        g = np.exp(-0.5 * (((r - rho_t) / sr) ** 2 + (eb / sb) ** 2)) / (2 * np.pi * sr * sb)
        clutter = lam * max(r, 1e-6) / (0.5 * sensor.fov * sensor.r_max ** 2)
        total += math.log(clutter + p_d * np.sum(np.where(target, g, 0.0)))
    return total


def test_restricted_likelihood_matches_float64_reference(case):
    world, res, grid, known, scans, _ = case
    # The right half of the box unknown: beams into it end early; returns beyond are left out.
    occupied = world.occupied.copy()
    unknown = np.zeros_like(occupied)
    unknown[:, 45:] = True
    occupied[:, 45:] = False
    lo = np.where(occupied, 7.0, np.where(unknown, 0.0, -7.0)).astype(np.float32)
    occ, blk = jnp.asarray(lo > 0.3), jnp.asarray(~(lo < -0.3))
    replay = jax.jit(L.scan_log_likelihood, static_argnums=(5,))  # as the replay runs it
    # A pose off the cell corners (the two traversals agree on ties away from grid lines).
    for k in (4, 13, 21):
        pose = res.true_poses[k] + np.array([0.0031, -0.0027, 0.0])
        z = Scan(*[a[k] for a in scans])
        prm = default_params(sigma_r=0.02)
        ref = _reference_restricted(occupied, unknown, world.resolution, pose, z, prm,
                                    SENSOR.sensor_spec())
        got = float(replay(jnp.asarray(pose, jnp.float32), occ, blk, z, prm,
                           _spec(grid, beam_window=None)))
        assert got == pytest.approx(ref, rel=2e-5, abs=0.05)
        full = float(replay(jnp.asarray(pose, jnp.float32), jnp.asarray(known > 0),
                            jnp.asarray(~(known < 0)), z, prm, _spec(grid)))
        assert got < full  # fewer returns scored


def test_update_map_hand_computed():
    grid = GridSpec(5, 8, 0.1, 0.0, 0.0)
    sensor = SensorSpec(n_beams=4, r_max=1.0, fov=math.pi / 2, max_clutter=0)
    spec = L.ReplaySpec(grid=grid, sensor=sensor, n_particles=1, build_map=True)
    pose = jnp.asarray([0.05, 0.25, 0.0], jnp.float32)  # centre of cell (2, 0), facing +x
    scan = Scan(jnp.asarray([0.5, 0.3, 0.0, 0.0], jnp.float32),
                jnp.asarray([0.0, math.pi / 2, 0.0, 0.0], jnp.float32),
                jnp.asarray([True, True, False, False]))
    out = np.asarray(L.update_map(jnp.zeros(grid.shape, jnp.float32), pose, scan, spec))
    want = np.zeros(grid.shape, np.float32)
    want[2, 0:5] = -0.7  # along +x: cells 0..4 before the end point at x = 0.55 (cell 5)
    want[2, 5] = 2.0
    want[3, 0] = want[4, 0] = -0.7  # along +y: end point y = 0.55 (row 5) leaves the grid
    np.testing.assert_allclose(out, want, atol=1e-6)
    again = np.asarray(L.update_map(jnp.asarray(out), pose, scan, spec))
    np.testing.assert_allclose(again, np.clip(2 * want, -7, 7), atol=1e-6)


def test_laplace_weight_matches_brute_force_integral(case):
    """log eta of one move against log int f(Z | x(e)) N(e; 0, I) de on a dense grid, at two
    parameter values: their difference (what the fit follows) to 0.3 nats,
    each value to 1.5 nats (the change is 17 nats). The Laplace form holds the beams' target cells fixed at the mode;
    the true integrand drops where a small move switches a target, which the brute force
    counts (1.07 nats here), so the absolute bound is wider than the difference's."""
    _, res, grid, known, scans, controls = case
    spec = _spec(grid, s=1)
    occ, blk = jnp.asarray(known > 0.3), jnp.asarray(~(known < -0.3))
    k = 6
    prev = jnp.asarray(res.true_poses[k - 1], jnp.float32)
    z = Scan(*[a[k] for a in scans])
    e0 = jnp.zeros(2, jnp.float32)
    from jaxslam import motion

    def loglik(e, prm):
        x = motion.move(prev, controls[k], prm.motion_noise, e, "note")
        return (L.scan_log_likelihood(x, occ, blk, z, prm, spec) - 0.5 * e @ e
                - math.log(2 * math.pi))

    # Jitted once for both parameter values (they are traced), as is the proposal: op by op,
    # the proposal alone took 20 s.
    f_all = jax.jit(jax.vmap(loglik, in_axes=(0, None)))
    propose = jax.jit(L._propose, static_argnums=(8,))

    def brute(prm):
        def f(ee):
            return f_all(ee, prm)

        coarse = np.linspace(-4, 4, 41)
        ee = jnp.asarray(np.stack(np.meshgrid(coarse, coarse), -1).reshape(-1, 2), jnp.float32)
        mode = np.asarray(ee[np.argmax(np.asarray(f(ee)))])
        # The posterior's spread in e is about 0.2 (a millimetre of a 5 mm motion noise).
        fine = [mode[i] + np.linspace(-1.2, 1.2, 61) for i in range(2)]
        ee = jnp.asarray(np.stack(np.meshgrid(*fine), -1).reshape(-1, 2), jnp.float32)
        vals = np.asarray(f(ee), np.float64)
        da = (fine[0][1] - fine[0][0]) * (fine[1][1] - fine[1][0])
        return vals.max() + math.log(np.sum(np.exp(vals - vals.max())) * da)

    got, want = [], []
    for prm in (default_params(), default_params(p_d=0.6, sigma_r=0.015)):
        new, log_eta = propose(prev, controls[k], e0, e0, occ, blk, z, prm, spec)
        assert np.all(np.isfinite(np.asarray(new)))
        got.append(float(log_eta))
        want.append(brute(prm))
    assert abs(want[0] - want[1]) > 10
    assert got[0] - got[1] == pytest.approx(want[0] - want[1], abs=0.3)
    for g, w in zip(got, want, strict=True):
        assert g == pytest.approx(w, abs=1.5)


def test_replay_tracks_the_true_poses(case):
    _, res, grid, known, scans, controls = case
    lm, ess, poses = jax.jit(lambda p: L.replay(jax.random.key(0), p, controls, scans,
                                                _spec(grid), jnp.asarray(START, jnp.float32),
                                                known))(default_params())
    err = np.asarray(poses, np.float64).mean(axis=1) - res.true_poses
    err[:, 2] = (err[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(err[:, :2]).max() < 2e-3 and np.abs(err[:, 2]).max() < 2e-3
    assert np.all(np.isfinite(np.asarray(lm))) and np.all(np.asarray(ess) >= 1.0 - 1e-4)


WRONG = {"clutter_rate": 2.0, "p_d": 0.5, "sigma_r": 0.03}


def _fit(case, iterations):
    _, _, grid, known, scans, controls = case
    spec = _spec(grid)
    p0 = jnp.asarray(START, jnp.float32)

    def objective(key, prm):
        return L.log_marginal_likelihood(key, prm, controls, scans, spec, p0, known)

    return calibration.fit(jax.random.key(0), objective, controls.shape[0],
                           default_params(**WRONG), ("p_d", "clutter_rate", "sigma_r", "sigma_b"),
                           iterations=iterations, lr=0.1)


@pytest.mark.slow
def test_fit_recovers_pd_lambda_sigma_r_within_20_percent(case):
    """50 Adam steps (about 35 s, so ``slow``; the 30-step version below runs by default)."""
    out = _fit(case, 50)
    assert_recovers_pd_lambda_sigma_r(out, SENSOR)


def test_fit_in_30_steps_recovers_pd_lambda_sigma_r_within_20_percent(case):
    """Default-run version of the test above: the same log and bound (the module docstring's),
    30 Adam steps instead of 50.

    30 steps are about the fewest that can reach the bound from ``lambda = 2``: Adam moves
    the log of ``lambda`` by at most about ``lr`` a step, and the cosine schedule sums to 1.62
    over 30 steps against the ``log 4 = 1.39`` to 8 (1.16 to 20 % below). Measured with keys
    0-4: lambda 0 to +7 %, ``P_d`` -3 %, ``sigma_r`` -11 % (at 50 steps, key 0: +19 %, +2 %,
    +4 %); after 20 steps (a sum of 1.10) lambda stops 28 % short and the test fails.
    """
    out = _fit(case, 30)
    assert_recovers_pd_lambda_sigma_r(out, SENSOR)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_readme_command_within_20_percent_on_five_seeds(seed, tmp_path):
    import json

    from experiments.cli import main

    sim = tmp_path / "sim"
    assert main(["simulate", "--scenario", "paper-office", "--seed", str(seed), "--steps", "30",
                 "--out", str(sim)]) == 0
    out = tmp_path / "cal"
    assert main(["calibrate", "--log", str(sim / "log.npz"), "--steps", "30", "--init",
                 "p_d=0.5,clutter_rate=2,sigma_r=0.03", "--out", str(out)]) == 0
    fitted = json.loads((out / "params.json").read_text())
    assert fitted["p_d"] == pytest.approx(0.8, rel=0.2)
    assert fitted["clutter_rate"] == pytest.approx(8.0, rel=0.2)
    assert fitted["sigma_r"] == pytest.approx(0.01, rel=0.2)


def test_grid_is_not_needed_beyond_the_world(case):
    """The box world's own raster as the grid: filter_grid_spec's margin changes nothing."""
    world, res, _, _, scans, _ = case
    g2 = filter_grid_spec(world, (0.0, 0.0, 0.0), margin=0.1)
    known2 = known_map_logodds(world, (0.0, 0.0, 0.0), g2)
    z = Scan(*[a[5] for a in scans])
    pose = jnp.asarray(res.true_poses[5], jnp.float32)
    replay = jax.jit(L.scan_log_likelihood, static_argnums=(5,))  # as the replay runs it
    a = replay(pose, jnp.asarray(known2 > 0.3), jnp.asarray(~(known2 < -0.3)), z,
               default_params(), _spec(g2))
    known = known_map_logodds(world, (0.0, 0.0, 0.0), world.grid_spec)
    b = replay(pose, jnp.asarray(known > 0.3), jnp.asarray(~(known < -0.3)), z,
               default_params(), _spec(world.grid_spec))
    assert float(a) == pytest.approx(float(b), rel=1e-6)
