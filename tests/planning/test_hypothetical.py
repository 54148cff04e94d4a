"""Hypothetical scans (planning.hypothetical): the statistics of the draws.

Every statistical assertion is a test at a stated false-failure probability (about 1e-6 each),
against probabilities computed by hand from the model (``docs/model.md``, "Simulated world and sensor").
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from experiments.sim.world import SensorConfig, World
from jaxslam.spec import FilterSpec, GridSpec, SensorSpec, default_params
from planning import hypothetical as hy

P_FAIL = 1e-6


def _keys(seed, n):
    return jax.random.split(jax.random.key(seed), n)


def test_hash_uniform_and_independent():
    n = 200_000
    idx = jnp.arange(n, dtype=jnp.int32)
    u = np.asarray(hy.bits_to_uniform(hy.hash_bits(jnp.uint32(12345), idx)), np.float64)
    assert u.min() >= 0.0 and u.max() < 1.0
    counts = np.histogram(u, bins=64, range=(0, 1))[0]
    assert stats.chisquare(counts).pvalue > P_FAIL
    # neighbouring cells and neighbouring seeds are uncorrelated: |corr| < 5.3 / sqrt(n)
    bound = stats.norm.isf(P_FAIL / 2) / math.sqrt(n)
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < bound
    u2 = np.asarray(hy.bits_to_uniform(hy.hash_bits(jnp.uint32(12346), idx)), np.float64)
    assert abs(np.corrcoef(u, u2)[0, 1]) < bound
    # row-neighbours on a 400-wide grid
    assert abs(np.corrcoef(u[:-400], u[400:])[0, 1]) < bound


def test_thresholds_match_probabilities():
    lo = jnp.asarray([-30.0, -2.0, 0.0, 1.5, 30.0])
    t = np.asarray(hy.occupancy_thresholds(lo), np.float64) / 2.0 ** 32
    r = 1.0 / (1.0 + np.exp(-np.asarray(lo, np.float64)))
    np.testing.assert_allclose(t, r, atol=2.0 ** -23)
    assert t[2] == 0.5


def _corridor(r_cells, p_d=0.8, r_max=0.85):
    """A 3 x 12 grid (0.1 cells); the robot at cell (1, 1) = (0, 0) facing +x; cells (1, j) for
    j = 2.. on the +x beam get occupancies ``r_cells[j]``; every other cell is free."""
    grid = GridSpec(height=3, width=12, resolution=0.1, origin_x=-0.15, origin_y=-0.15)
    sensor = SensorSpec(n_beams=4, r_max=r_max, max_clutter=12)
    spec = FilterSpec(grid=grid, sensor=sensor, n_particles=1)
    lo = np.full(grid.shape, -30.0, np.float32)
    for j, r in r_cells.items():
        lo[1, j] = 30.0 if r == 1.0 else math.log(r / (1 - r))
    return spec, jnp.asarray(lo), default_params(p_d=p_d)


def _draw_many(spec, lo, params, n, seed):
    pose = jnp.zeros(3, jnp.float32)
    f = jax.jit(jax.vmap(lambda k: hy.sample_scan(k, pose, lo, params, spec)))
    sc = f(_keys(seed, n))
    return jax.tree.map(np.asarray, sc)


def test_first_return_follows_occupancy_and_detection():
    # beam 1 (bearing 0) meets cells x = 0.2, 0.4, 0.6, 0.8 (columns 3, 5, 7, 9)
    r = {3: 0.3, 5: 0.5, 7: 0.7, 9: 1.0}
    p_d = 0.8
    spec, lo, params = _corridor(r, p_d=p_d)
    assert np.isclose(spec.sensor.beam_bearings()[1], 0.0)
    n = 40_000
    sc = _draw_many(spec, lo, params, n, seed=1)
    # outcome: no return, or the column whose centre is nearest the range
    det = sc.mask[:, 1]
    col = np.rint(sc.ranges[:, 1] / 0.1).astype(int) + 1
    outcome = np.where(det, col, -1)
    probs, miss = {}, 1.0
    for j in (3, 5, 7, 9):
        probs[j] = p_d * miss * r[j]
        miss *= 1 - r[j]
    expected = np.array([1 - sum(probs.values())] + [probs[j] for j in (3, 5, 7, 9)])
    observed = np.array([np.sum(outcome == -1)] + [np.sum(outcome == j) for j in (3, 5, 7, 9)])
    assert observed.sum() == n  # nothing else was returned
    assert stats.chisquare(observed, expected * n).pvalue > P_FAIL
    # the other three beams see only free cells
    assert not sc.mask[:, [0, 2, 3]].any()


def test_return_noise_is_gaussian_around_the_cell_centre():
    spec, lo, params = _corridor({5: 1.0}, p_d=0.9)
    n = 20_000
    sc = _draw_many(spec, lo, params, n, seed=2)
    rng = sc.ranges[sc.mask[:, 1], 1].astype(np.float64)
    brg = sc.bearings[sc.mask[:, 1], 1].astype(np.float64)
    m = rng.size
    assert stats.binomtest(m, n, 0.9).pvalue > P_FAIL
    z = stats.norm.isf(P_FAIL / 2)
    sr, sb = float(params.sigma_r), float(params.sigma_b)
    assert abs(rng.mean() - 0.4) < z * sr / math.sqrt(m)
    assert abs(brg.mean()) < z * sb / math.sqrt(m)
    lo_q, hi_q = stats.chi2.ppf(P_FAIL / 2, m - 1) / (m - 1), stats.chi2.isf(P_FAIL / 2, m - 1) / (m - 1)
    assert lo_q < rng.var(ddof=1) / sr ** 2 < hi_q
    assert lo_q < brg.var(ddof=1) / sb ** 2 < hi_q


def test_clutter_is_poisson_and_uniform_on_the_disc():
    spec, lo, params = _corridor({}, p_d=0.8)
    lam = float(params.clutter_rate)
    n = 20_000
    sc = _draw_many(spec, lo, params, n, seed=3)
    b = spec.sensor.n_beams
    assert not sc.mask[:, :b].any()
    cm = sc.mask[:, b:]
    counts = cm.sum(axis=1)
    # slots filled from the front
    assert np.all(cm == (np.arange(cm.shape[1])[None, :] < counts[:, None]))
    # Poisson(8) counts (capped at 12: the cap is part of the model; compare the capped law)
    cap = spec.sensor.max_clutter
    pk = stats.poisson.pmf(np.arange(cap), lam)
    expected = np.append(pk, 1 - pk.sum()) * n
    observed = np.bincount(counts, minlength=cap + 1)
    keep = expected > 5
    exp_k, obs_k = expected[keep], observed[keep]
    if not keep.all():
        exp_k = np.append(exp_k, expected[~keep].sum())
        obs_k = np.append(obs_k, observed[~keep].sum())
    assert stats.chisquare(obs_k, exp_k).pvalue > P_FAIL
    r = sc.ranges[:, b:][cm].astype(np.float64)
    a = sc.bearings[:, b:][cm].astype(np.float64)
    assert stats.kstest((r / spec.sensor.r_max) ** 2, "uniform").pvalue > P_FAIL
    assert stats.kstest((a + np.pi) / (2 * np.pi), "uniform").pvalue > P_FAIL
    assert a.max() <= np.pi and a.min() > -np.pi
    # padding is zero
    assert np.all(sc.ranges[~sc.mask] == 0) and np.all(sc.bearings[~sc.mask] == 0)


def test_one_map_draw_per_scan_shared_by_beams():
    """A cell crossed by many beams is either occupied for all of them or for none."""
    grid = GridSpec(height=40, width=40, resolution=0.02, origin_x=-0.4, origin_y=-0.4)
    spec = FilterSpec(grid=grid, n_particles=1)
    lo = np.full(grid.shape, -30.0, np.float32)
    lo[20, 22] = 0.0  # r = 0.5, centre (0.05, 0.01)
    lo = jnp.asarray(lo)
    thr = hy.occupancy_thresholds(lo)
    pose = jnp.zeros(3, jnp.float32)
    seeds = jax.random.bits(jax.random.key(4), (4000,), jnp.uint32)
    f = jax.jit(jax.vmap(lambda s: hy.first_returns(pose, thr, s, grid, spec.sensor)[3]))
    cells = np.asarray(f(seeds))
    per_draw = np.sum(cells == 20 * 40 + 22, axis=1)
    full = per_draw.max()
    assert full >= 5  # the cell is wide seen from 0.05 away
    assert set(np.unique(per_draw)) == {0, full}
    frac = np.mean(per_draw > 0)
    assert stats.binomtest(int(np.sum(per_draw > 0)), per_draw.size, 0.5).pvalue > P_FAIL, frac


@pytest.mark.parametrize("ray_step, min_exact", [(1.0, 0.78), (0.25, 0.93)])
def test_certain_map_matches_the_simulator(ray_step, min_exact):
    """With occupancies 0/1 the hypothetical scan's cells are the simulator's first hits.

    Sampling a beam at ``ray_step`` cells can enter a wall one cell early or late where the
    beam grazes it (a corner it clips), so the exact cell agrees for most beams and every
    other beam but a few (a clipped corner of a thin obstacle, passed through) returns from
    an 8-neighbour of the simulator's cell; finer sampling agrees more.
    """
    rng = np.random.default_rng(5)
    occ = np.zeros((120, 150), bool)
    occ[:3, :] = occ[-3:, :] = occ[:, :3] = occ[:, -3:] = True
    for _ in range(12):
        i, j = rng.integers(10, 110), rng.integers(10, 140)
        occ[i:i + rng.integers(1, 6), j:j + rng.integers(1, 12)] = True
    world = World(occ, resolution=0.02, origin=(0.0, 0.0))
    grid = GridSpec(height=120, width=150, resolution=0.02)
    spec = FilterSpec(grid=grid, sensor=SensorConfig().sensor_spec(), n_particles=1)
    lo = jnp.asarray(np.where(occ, 30.0, -30.0).astype(np.float32))
    thr = hy.occupancy_thresholds(lo)
    exact = close = total = 0
    f = jax.jit(hy.first_returns, static_argnums=(3, 4, 5))
    for pose in ([1.5, 1.2, 0.3], [0.7, 0.5, -2.0], [2.4, 1.9, 1.0]):
        assert not occ[int(pose[1] / 0.02), int(pose[0] / 0.02)]
        valid, row, col, rng_c, _, _ = world.visible_cells(np.asarray(pose), SensorConfig())
        hit, r, _, cell = f(jnp.asarray(pose, jnp.float32), thr, jnp.uint32(7), grid,
                            spec.sensor, ray_step)
        hit, cell, r = np.asarray(hit), np.asarray(cell), np.asarray(r)
        both = hit & valid
        assert np.mean(hit == valid) > 0.99
        same = both & (cell == row * 150 + col)
        exact += same.sum()
        total += valid.sum()
        np.testing.assert_allclose(r[same], rng_c[same], atol=1e-5)
        near = both & (np.abs(cell // 150 - row) <= 1) & (np.abs(cell % 150 - col) <= 1)
        close += near.sum()
    # beams that pass a clipped corner of a thin obstacle and return from behind it
    assert close / total > 0.98, close / total
    assert exact / total > min_exact, exact / total


@pytest.mark.parametrize("ray_step", [1.0, 0.5])
def test_layout_and_shapes(ray_step):
    grid = GridSpec(height=50, width=60, resolution=0.05, origin_x=-1.5, origin_y=-1.25)
    spec = FilterSpec(grid=grid, n_particles=1)
    lo = jnp.asarray(np.random.default_rng(6).normal(0, 3, grid.shape).astype(np.float32))
    sc = jax.jit(hy.sample_scan, static_argnums=(4, 5))(
        jax.random.key(0), jnp.asarray([0.1, -0.2, 0.5]), lo, default_params(), spec, ray_step)
    m = spec.sensor.max_returns
    assert sc.ranges.shape == sc.bearings.shape == sc.mask.shape == (m,)
    assert sc.ranges.dtype == jnp.float32 and sc.mask.dtype == jnp.bool_
    rr = np.asarray(sc.ranges)[np.asarray(sc.mask)]
    assert rr.size > 100 and rr.max() < spec.sensor.r_max + 0.1
