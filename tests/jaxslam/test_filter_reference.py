"""The filter's pieces against the float64 NumPy references of tests/npref.py."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import npref
import numpy as np
import pytest

from jaxslam import filter as F
from jaxslam import grid as G
from jaxslam import measurement, raycast, resampling
from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec, default_params

GRID = GridSpec(height=36, width=44, resolution=0.02, origin_x=-0.44, origin_y=-0.36)
SENSOR = SensorSpec(n_beams=90, r_max=0.6, max_clutter=6, n_vis_bins=256)
SPEC = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=4)


def ref_params(params, sensor=SENSOR):
    p = {k: np.asarray(v, np.float64) for k, v in params._asdict().items()}
    return dict(p_d=float(p["p_d"]), clutter_rate=float(p["clutter_rate"]),
                sigma_r=float(p["sigma_r"]), sigma_b=float(p["sigma_b"]),
                motion_noise=p["motion_noise"], clamp=float(p["logodds_clamp"]),
                r_max=sensor.r_max)


def box_scan(rng, pose, half=0.3, sensor=SENSOR, n_clutter=4):
    """Returns of a square room of half-side ``half`` centred at the origin, seen from pose."""
    m = sensor.max_returns
    b = sensor.beam_bearings()
    a = pose[2] + b
    c, s = np.cos(a), np.sin(a)
    tx = np.where(c > 0, (half - pose[0]) / np.maximum(c, 1e-12),
                  (-half - pose[0]) / np.minimum(c, -1e-12))
    ty = np.where(s > 0, (half - pose[1]) / np.maximum(s, 1e-12),
                  (-half - pose[1]) / np.minimum(s, -1e-12))
    r = np.minimum(tx, ty) + 1e-6
    # As the simulator does: the return comes from the centre of the wall cell the beam enters.
    res = GRID.resolution
    cx = GRID.origin_x + (np.floor((pose[0] + r * c - GRID.origin_x) / res) + 0.5) * res
    cy = GRID.origin_y + (np.floor((pose[1] + r * s - GRID.origin_y) / res) + 0.5) * res
    r = np.hypot(cx - pose[0], cy - pose[1])
    b = npref.wrap(np.arctan2(cy - pose[1], cx - pose[0]) - pose[2])
    ranges = np.zeros(m, np.float32)
    bearings = np.zeros(m, np.float32)
    mask = np.zeros(m, bool)
    nb = sensor.n_beams
    ranges[:nb] = r + 0.01 * rng.standard_normal(nb)
    bearings[:nb] = b + math.radians(0.3) * rng.standard_normal(nb)
    mask[:nb] = (rng.random(nb) < 0.8) & (r < sensor.r_max)
    ranges[nb:nb + n_clutter] = sensor.r_max * np.sqrt(rng.random(n_clutter))
    bearings[nb:nb + n_clutter] = rng.uniform(-np.pi, np.pi, n_clutter)
    mask[nb:nb + n_clutter] = True
    bearings = np.asarray(npref.wrap(bearings), np.float32)
    return ranges, bearings, mask


def as_scan(ranges, bearings, mask):
    return Scan(jnp.asarray(ranges), jnp.asarray(bearings), jnp.asarray(mask))


@pytest.mark.parametrize("gate", [0, 1, 2])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ratio_sum_matches_reference(seed, gate):
    rng = np.random.default_rng(seed)
    params = default_params()
    pose = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(-3, 3)])
    z = box_scan(rng, pose)
    spec = dataclasses.replace(SPEC, gate_cells=gate)
    got = np.asarray(measurement.ratio_sum(jnp.asarray(pose, jnp.float32), as_scan(*z), params,
                                           spec))
    want = npref.ratio_sum(pose, *z, GRID.shape, GRID.resolution, GRID.origin_x,
                           GRID.origin_y, ref_params(params), gate=gate)
    assert want.max() > 100  # the walls were hit
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=1e-6 * want.max())


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_depth_buffer_and_visibility_match_reference(seed):
    rng = np.random.default_rng(seed)
    opaque = rng.random(GRID.shape) < 0.08
    x, y = rng.uniform(-0.1, 0.1, 2)
    got_d = np.asarray(raycast.depth_buffer(jnp.array([x, y], jnp.float32), jnp.asarray(opaque),
                                            GRID, SENSOR))
    want_d = npref.depth_buffer(x, y, opaque, GRID.resolution, GRID.origin_x, GRID.origin_y,
                                SENSOR.r_max, SENSOR.n_vis_bins)
    hit = np.isfinite(want_d)
    assert hit.sum() > SENSOR.n_vis_bins // 3
    np.testing.assert_allclose(got_d[hit], want_d[hit], rtol=1e-5)
    assert np.all(got_d[~hit] > 1e5)
    got_v = np.asarray(raycast.cell_visibility(jnp.array([x, y], jnp.float32), jnp.asarray(got_d),
                                               GRID, SENSOR))
    want_v = npref.visibility(x, y, want_d, GRID.shape, GRID.resolution, GRID.origin_x,
                              GRID.origin_y, SENSOR.r_max)
    # float32 against float64 can only differ for cells sitting on a bin edge or exactly at
    # the depth tolerance; on random continuous inputs that is at most a handful of cells.
    assert (got_v != want_v).sum() <= 3
    assert 50 < want_v.sum() < GRID.n_cells


def test_visibility_hides_cells_behind_a_wall():
    # A wall at x = 0.2 (one cell thick) seen from the origin: the wall is visible, behind not.
    opaque = np.zeros(GRID.shape, bool)
    j_wall = int((0.2 - GRID.origin_x) / GRID.resolution)
    opaque[:, j_wall] = True
    d = raycast.depth_buffer(jnp.zeros(2), jnp.asarray(opaque), GRID, SENSOR)
    vis = np.asarray(raycast.cell_visibility(jnp.zeros(2), d, GRID, SENSOR))
    i0 = int((0.0 - GRID.origin_y) / GRID.resolution)
    assert vis[i0, j_wall]
    assert not vis[i0, j_wall + 1:].any()
    assert vis[i0, j_wall - 5:j_wall].all()


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("vis_sigmas, occupancy", [(None, "map"), (0.0, "map"), (3.0, "map"),
                                                   (None, "not-free"), (3.0, "not-free")])
def test_log_likelihood_matches_reference(seed, vis_sigmas, occupancy):
    rng = np.random.default_rng(seed)
    params = default_params()
    pose = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(-3, 3)])
    z = box_scan(rng, pose)
    logodds = rng.normal(0, 2, GRID.shape)
    opaque = logodds > 1.5
    depth = npref.depth_buffer(pose[0], pose[1], opaque, GRID.resolution, GRID.origin_x,
                               GRID.origin_y, SENSOR.r_max, SENSOR.n_vis_bins)
    slack = None if vis_sigmas is None else vis_sigmas * 0.01
    want = npref.log_likelihood(pose, logodds, depth, *z, GRID.resolution, GRID.origin_x,
                                GRID.origin_y, ref_params(params), slack=slack,
                                occupancy=occupancy)
    if occupancy != "map":  # a case the two forms score apart
        assert abs(want - npref.log_likelihood(pose, logodds, depth, *z, GRID.resolution,
                                               GRID.origin_x, GRID.origin_y, ref_params(params),
                                               slack=slack)) > 10 * (1e-4 * abs(want) + 1e-3)
    d32 = jnp.asarray(np.where(np.isfinite(depth), depth, 1e6), jnp.float32)
    spec = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=4, likelihood_vis_sigmas=vis_sigmas,
                      likelihood_occupancy=occupancy)
    got = float(measurement.log_likelihood(jnp.asarray(pose, jnp.float32),
                                           jnp.asarray(logodds, jnp.float32), d32, as_scan(*z),
                                           params, spec))
    assert abs(got - want) <= 1e-4 * abs(want) + 1e-3


def test_bilinear_likelihood_equals_nearest_at_cell_centres():
    """At a return that lands exactly on a cell centre both forms weigh the same cell only."""
    params = default_params()
    spec_b = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=1, likelihood="bilinear")
    rng = np.random.default_rng(3)
    logodds = jnp.asarray(rng.normal(0, 2, GRID.shape), jnp.float32)
    pose = jnp.array([GRID.origin_x + 22.5 * 0.02, GRID.origin_y + 18.5 * 0.02, 0.0])
    # one return straight ahead at a distance of 7 cells: end point on a cell centre
    m = SENSOR.max_returns
    ranges = np.zeros(m, np.float32)
    ranges[0] = 0.14
    scan = as_scan(ranges, np.zeros(m, np.float32), np.arange(m) == 0)
    depth = jnp.full((SENSOR.n_vis_bins,), 1e6)
    a = measurement.log_likelihood(pose, logodds, depth, scan, params, SPEC)
    b = measurement.log_likelihood(pose, logodds, depth, scan, params, spec_b)
    assert abs(float(a) - float(b)) < 1e-4


def test_map_update_matches_eq2_in_probability_form():
    rng = np.random.default_rng(4)
    params = default_params()
    lo = rng.normal(0, 3, (20, 30))
    vis = rng.random((20, 30)) < 0.7
    S = np.where(rng.random((20, 30)) < 0.3, rng.exponential(50, (20, 30)), 0.0)
    got = np.asarray(G.update_logodds(jnp.asarray(lo, jnp.float32), jnp.asarray(vis),
                                      jnp.asarray(S, jnp.float32), params))
    want = npref.map_update(lo, vis, S, ref_params(params))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-5)


@pytest.mark.parametrize("seed, band", [(0, 0.0), (1, 0.0), (0, 0.02), (1, 0.03)])
def test_particle_step_matches_reference(seed, band):
    """One particle's step against the float64 reference; with ``update_miss_band`` the cells
    round the scan's returns are not lowered, and the case has such cells (the note's update
    lowers them); its prior map is mostly free, so that the beams reach the walls."""
    rng = np.random.default_rng(seed)
    params = default_params()
    pose = np.array([0.01, -0.02, 0.3])
    logodds = np.where(rng.random(GRID.shape) < 0.05, 3.0, 0.0) + rng.normal(0, 0.3, GRID.shape)
    if band > 0:
        logodds = -np.abs(logodds)
    control = np.array([0.04, 0.1])
    normals = rng.standard_normal(2)
    z = box_scan(rng, npref.move(pose, control, normals, ref_params(params)["motion_noise"]))
    p_ref, m_ref, ll_ref = npref.particle_step(pose, logodds, normals, control, *z,
                                               GRID.resolution, GRID.origin_x, GRID.origin_y,
                                               ref_params(params), SENSOR.n_vis_bins,
                                               gate=SPEC.gate_cells, miss_band=band)
    if band > 0:
        _, m_note, _ = npref.particle_step(pose, logodds, normals, control, *z,
                                           GRID.resolution, GRID.origin_x, GRID.origin_y,
                                           ref_params(params), SENSOR.n_vis_bins,
                                           gate=SPEC.gate_cells)
        assert (m_ref > m_note + 1.0).sum() >= 10  # cells the band keeps from falling
    spec = dataclasses.replace(SPEC, update_miss_band=band)
    p, m, ll = jax.jit(F.particle_step, static_argnums=(6,))(
        jnp.asarray(pose, jnp.float32), jnp.asarray(logodds, jnp.float32),
        jnp.asarray(normals, jnp.float32), jnp.asarray(control, jnp.float32), as_scan(*z),
        params, spec)
    np.testing.assert_allclose(np.asarray(p), p_ref, atol=2e-6)
    assert abs(float(ll) - ll_ref) <= 1e-4 * abs(ll_ref) + 1e-3
    m = np.asarray(m)
    # Cells whose visibility flips on a float32 bin-edge tie may differ; all others agree.
    diff = np.abs(m - m_ref) > 1e-3
    assert diff.sum() <= 3
    np.testing.assert_allclose(m[~diff], m_ref[~diff], atol=1e-3)


def test_vmapped_step_equals_single_particle_steps():
    rng = np.random.default_rng(7)
    params = default_params(resample_threshold=0.0)
    state = F.init_state(SPEC)
    state = state._replace(poses=jnp.asarray(rng.normal(0, 0.02, (4, 3)), jnp.float32),
                           logodds=jnp.asarray(rng.normal(0, 1, (4,) + GRID.shape), jnp.float32))
    control = jnp.array([0.03, 0.05])
    scan = as_scan(*box_scan(rng, np.zeros(3)))
    key = jax.random.PRNGKey(3)
    new, info = jax.jit(F.step, static_argnums=(5,))(key, state, control, scan, params, SPEC)
    normals = jax.random.normal(jax.random.split(key)[0], (4, 2), jnp.float32)
    one = jax.jit(F.particle_step, static_argnums=(6,))
    for i in range(4):
        p, m, ll = one(state.poses[i], state.logodds[i], normals[i], control, scan, params, SPEC)
        np.testing.assert_allclose(np.asarray(new.poses[i]), np.asarray(p), atol=1e-6)
        np.testing.assert_allclose(np.asarray(new.logodds[i]), np.asarray(m), atol=1e-5)
        np.testing.assert_allclose(float(info.log_likelihoods[i]), float(ll), rtol=1e-5)


def test_take_particles_is_numpy_indexing_and_its_gradient_a_scatter_add():
    """``resampling.take_particles`` (the maps' resampling copy) against NumPy fancy indexing,
    with repeated and missing indices, and its gradient against ``np.add.at`` of the
    cotangent (what the calibration's gradients through resampling rely on)."""
    rng = np.random.default_rng(3)
    stack = rng.standard_normal((5, 4, 3)).astype(np.float32)
    idx = np.array([4, 0, 0, 2, 4, 4], np.int32)
    got = np.asarray(resampling.take_particles(jnp.asarray(stack), jnp.asarray(idx)))
    np.testing.assert_array_equal(got, stack[idx])
    cot = rng.standard_normal((6, 4, 3)).astype(np.float32)
    _, vjp = jax.vjp(lambda m: resampling.take_particles(m, jnp.asarray(idx)),
                     jnp.asarray(stack))
    want = np.zeros_like(stack)
    np.add.at(want, idx, cot)
    np.testing.assert_allclose(np.asarray(vjp(jnp.asarray(cot))[0]), want, rtol=1e-6,
                               atol=1e-6)


def test_systematic_matches_reference_and_is_unbiased():
    rng = np.random.default_rng(0)
    w = rng.dirichlet(np.ones(10))
    key = jax.random.PRNGKey(0)
    u = float(jax.random.uniform(key, (), dtype=jnp.float32))
    got = np.asarray(resampling.systematic(key, jnp.asarray(w, jnp.float32), 10))
    np.testing.assert_array_equal(got, npref.systematic(u, w, 10))

    # Over many keys, counts average n w_i; each count is floor or ceil of n w_i.
    n, trials = 10, 4000
    keys = jax.random.split(jax.random.PRNGKey(1), trials)
    idx = np.asarray(jax.vmap(lambda k: resampling.systematic(k, jnp.asarray(w, jnp.float32),
                                                              n))(keys))
    counts = np.stack([np.bincount(r, minlength=10) for r in idx])
    assert np.all((counts >= np.floor(n * w - 1e-5)[None]) & (counts <= np.ceil(n * w + 1e-5)))
    # Count_i is Bernoulli(frac(n w_i)) + floor: sd <= 0.5; mean over 4000 within 5 sd/sqrt(4000).
    assert np.all(np.abs(counts.mean(0) - n * w) < 5 * 0.5 / math.sqrt(trials))


def test_distinct_ancestors_hand_counted():
    assert int(resampling.distinct(jnp.asarray([0, 0, 2, 3, 3, 3], jnp.int32))) == 3
    assert int(resampling.distinct(jnp.arange(5, dtype=jnp.int32))) == 5
    assert int(resampling.distinct(jnp.full((4,), 2, jnp.int32))) == 1


def test_effective_sample_size_limits():
    s = 40
    assert abs(float(resampling.effective_sample_size(jnp.zeros(s))) - s) < 1e-3
    lw = jnp.full((s,), -jnp.inf).at[7].set(-3.0)
    assert abs(float(resampling.effective_sample_size(lw)) - 1.0) < 1e-6


def test_one_particle_without_noise_is_dead_reckoning():
    spec = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=1)
    params = default_params(motion_noise=(0.0, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(5)
    controls = np.stack([rng.uniform(0, 0.05, 12), rng.uniform(-0.5, 0.5, 12)], 1)
    scans = [box_scan(rng, np.zeros(3)) for _ in range(12)]
    scan = Scan(*[jnp.asarray(np.stack(a)) for a in zip(*scans)])
    _, infos, est = F.run(jax.random.PRNGKey(0), F.init_state(spec),
                          jnp.asarray(controls, jnp.float32), scan, params, spec)
    pose = np.zeros(3)
    for k, u in enumerate(controls):
        pose = npref.move(pose, u, np.zeros(2), np.zeros(4))
        np.testing.assert_allclose(np.asarray(est[k]), pose, atol=1e-5)


def test_static_robot_map_converges_at_the_eq2_rate():
    """Free cells fall by log(1 - P_d) per scan until the clamp; hit cells rise."""
    spec = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=1)
    params = default_params(motion_noise=(0.0, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(6)
    init, step = F.make_filter(spec)
    state = init()
    free_cell = (int((0.0 - GRID.origin_y) / 0.02), int((0.1 - GRID.origin_x) / 0.02))
    wall_cell = (free_cell[0], int((0.31 - GRID.origin_x) / 0.02))
    rate = math.log(1 - 0.8)
    for k in range(1, 6):
        z = box_scan(rng, np.zeros(3), n_clutter=0)
        state, _ = step(jax.random.PRNGKey(k), state, jnp.zeros(2), as_scan(*z), params)
        l_free = float(state.logodds[0][free_cell])
        assert abs(l_free - max(k * rate, -7.0)) < 1e-4
    assert float(jax.nn.sigmoid(state.logodds[0][wall_cell])) > 0.99


def _static_map(mode, n_scans=5, gate=2):
    if mode == "ratio":  # the model page's literal rule (docs/model.md, decisions.md)
        spec = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=1, opaque_from_scan="ratio",
                          beam_footprint_bins=0, update_vis_slack=0.0, gate_cells=gate)
    else:
        spec = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=1, opaque_from_scan=mode,
                          gate_cells=gate)
    params = default_params(motion_noise=(0.0, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(6)
    init, step = F.make_filter(spec)
    state = init()
    for k in range(n_scans):
        z = box_scan(rng, np.zeros(3), n_clutter=0)
        state, _ = step(jax.random.PRNGKey(k), state, jnp.zeros(2), as_scan(*z), params)
    return np.asarray(state.logodds[0])


def test_literal_ratio_opacity_hides_the_true_wall():
    """The literal visibility rule ('opaque when S_n > 1', per-bin depth, strict range test;
    ``docs/decisions.md``, "Opacity from return end points") hides true wall cells behind the
    cell in front; the default options do not.

    The box wall occupies the column of cells with centre x = 0.31, seen from the origin. The
    endpoint rule marks most of that column occupied after five scans. The literal rule leaves
    a third of those same cells exactly unknown (never updated: hidden behind the free cell in
    front, whose S_n > 1 made it opaque) and marks far fewer of the column occupied.
    """
    j_wall = int((0.31 - GRID.origin_x) / GRID.resolution)
    endpoint = _static_map("endpoint")[:, j_wall]
    literal = _static_map("ratio")[:, j_wall]
    hit = endpoint > 3.0
    assert hit.sum() >= 15
    assert (literal > 3.0).sum() <= 0.7 * hit.sum()
    assert (np.abs(literal[hit]) < 1e-6).sum() >= 4


def test_nearest_cell_gate_keeps_the_cell_in_front_of_a_wall_free():
    """Eq. 3 over a 5 x 5 stencil credits the free cell in front of a wall with S_n >> 1 (it
    is 2 sigma_r from a return off the wall cell's centre), so 20 scans from one pose turn a
    third of that column occupied. With ``gate_cells=0`` each return counts only for the cell
    it lands in, as in eq. 4; the cell in front then rises only when range noise puts a
    return in it (16 % of them), and falls on every other scan.
    """
    j_wall = int((0.31 - GRID.origin_x) / GRID.resolution)
    stencil = _static_map("endpoint", n_scans=20, gate=2)
    nearest = _static_map("endpoint", n_scans=20, gate=0)
    rows = (stencil[:, j_wall] > 3.0) | (nearest[:, j_wall] > 3.0)
    n = rows.sum()
    assert n >= 15
    assert (nearest[rows, j_wall] > 3.0).sum() >= 0.8 * n  # the wall is still mapped
    assert (stencil[rows, j_wall - 1] > 0.0).sum() >= 0.25 * n
    assert (nearest[rows, j_wall - 1] > 0.0).sum() <= 0.1 * n


def test_gate_cells_must_be_a_non_negative_integer():
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="gate_cells"):
            FilterSpec(grid=GRID, sensor=SENSOR, gate_cells=bad)


def test_no_recompile_for_new_params_or_new_log():
    spec = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=3)
    init, step = F.make_filter(spec)
    rng = np.random.default_rng(8)
    for p in (default_params(), default_params(clutter_rate=3.0, p_d=0.6, sigma_r=0.02)):
        state = init()
        for k in range(2):
            state, _ = step(jax.random.PRNGKey(k), state, jnp.array([0.01, 0.0]),
                            as_scan(*box_scan(rng, np.zeros(3))), p)
    assert step._cache_size() == 1

    # jax.jit's cache belongs to the function (F.run), shared with other tests' jit wrappers
    # of it: count what this test's second log adds, not the cache's absolute size
    run = jax.jit(F.run, static_argnums=(5,))
    sizes = []
    for seed in (0, 1):
        scans = [box_scan(np.random.default_rng(seed + k), np.zeros(3)) for k in range(3)]
        scan = Scan(*[jnp.asarray(np.stack(a)) for a in zip(*scans)])
        run(jax.random.PRNGKey(seed), init(), jnp.zeros((3, 2)), scan, default_params(), spec)
        sizes.append(run._cache_size())
    assert sizes[1] == sizes[0]


def _bilinear_case(seed, n_returns=None):
    """A pose in the box room whose returns all end at least 1 % of a cell from a cell edge
    (so float64 finite differences of the reference do not straddle a kink) and a map;
    ``n_returns``: keep only that many of the returns."""
    rng = np.random.default_rng(seed)
    logodds = rng.normal(0, 2, GRID.shape)
    for _ in range(500):
        pose = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05),
                         rng.uniform(-3, 3)])
        ranges, bearings, mask = box_scan(rng, pose)
        if n_returns is not None:
            mask = mask & (np.cumsum(mask) <= n_returns)
        a = pose[2] + bearings.astype(np.float64)
        fc = (pose[0] + ranges * np.cos(a) - GRID.origin_x) / GRID.resolution - 0.5
        fr = (pose[1] + ranges * np.sin(a) - GRID.origin_y) / GRID.resolution - 0.5
        frac = np.concatenate([fc - np.floor(fc), fr - np.floor(fr)])[np.tile(mask, 2)]
        if np.all((frac > 0.01) & (frac < 0.99)):
            # float64 copies for the reference (NumPy 2 keeps float32 scalars in float32)
            return pose, logodds, (ranges.astype(np.float64), bearings.astype(np.float64), mask)
    raise AssertionError("no pose clear of the cell edges")


def _scan32(ranges, bearings, mask):
    return Scan(jnp.asarray(ranges, jnp.float32), jnp.asarray(bearings, jnp.float32),
                jnp.asarray(mask))


@pytest.mark.parametrize("seed, occupancy", [(0, "map"), (1, "map"), (0, "not-free")])
def test_bilinear_likelihood_matches_reference(seed, occupancy):
    """Eq. 4 with the bilinear bracket (the smooth objective of the refined and GMapping
    proposals) against the float64 loop of npref.bilinear_log_likelihood."""
    params = default_params()
    pose, logodds, z = _bilinear_case(seed)
    want = npref.bilinear_log_likelihood(pose, logodds, *z, GRID.resolution, GRID.origin_x,
                                         GRID.origin_y, ref_params(params), occupancy=occupancy)
    spec = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=1, likelihood="bilinear",
                      likelihood_occupancy=occupancy)
    got = float(measurement.log_likelihood(jnp.asarray(pose, jnp.float32),
                                           jnp.asarray(logodds, jnp.float32), None,
                                           _scan32(*z), params, spec))
    assert abs(got - want) <= 1e-5 * abs(want) + 1e-3


@pytest.mark.parametrize("seed, n_returns, occupancy",
                         [(0, None, "map"), (1, None, "map"), (2, None, "map"), (3, 1, "map"),
                          (4, 1, "map"), (5, 3, "map"), (0, None, "not-free"),
                          (5, 3, "not-free")])
def test_bilinear_derivatives_match_float64_finite_differences(seed, n_returns, occupancy):
    """refine.bilinear_derivatives (the hand-written gradient and Hessian the proposals' Newton
    steps use) against central finite differences of the float64 reference, and against
    automatic differentiation of the JAX likelihood."""
    from jaxslam import refine

    params = default_params()
    pose, logodds, z = _bilinear_case(seed, n_returns)
    rp = ref_params(params)

    def f(q):
        return npref.bilinear_log_likelihood(q, logodds, *z, GRID.resolution, GRID.origin_x,
                                             GRID.origin_y, rp, occupancy=occupancy)

    eye = np.eye(3)
    h1, h2 = 1e-6, 1e-5
    grad_fd = np.array([(f(pose + h1 * eye[i]) - f(pose - h1 * eye[i])) / (2 * h1)
                        for i in range(3)])
    hess_fd = np.array([[(f(pose + h2 * (eye[i] + eye[j])) - f(pose + h2 * (eye[i] - eye[j]))
                          - f(pose - h2 * (eye[i] - eye[j])) + f(pose - h2 * (eye[i] + eye[j])))
                         / (4 * h2 * h2) for j in range(3)] for i in range(3)])
    spec = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=1, refine_stride=1,
                      likelihood_occupancy=occupancy)
    lo32 = jnp.asarray(logodds, jnp.float32)
    scan = _scan32(*z)
    p32 = jnp.asarray(pose, jnp.float32)
    val, grad, hess = jax.jit(refine.bilinear_derivatives(lo32, scan, params, spec))(p32)
    assert abs(float(val) - f(pose)) <= 1e-5 * abs(f(pose)) + 1e-3
    assert np.abs(hess_fd).max() > 1e3  # a case with curvature to get wrong
    # each entry to 2e-4 of its own scale (float32 sums of ~100 returns: ~1e-5 measured)
    curv = np.sqrt(np.abs(np.diag(hess_fd)))
    scale = np.outer(curv, curv)
    assert np.all(np.abs(np.asarray(grad) - grad_fd) <= 2e-4 * curv), (grad, grad_fd)
    assert np.all(np.abs(np.asarray(hess) - hess_fd) <= 2e-4 * scale), (hess, hess_fd)
    # the same function differentiated automatically
    terms = refine.bilinear_terms(lo32, scan, params, spec)
    auto = np.asarray(jax.jit(jax.hessian(lambda q: jnp.sum(terms(q))))(p32))
    assert np.all(np.abs(np.asarray(hess) - auto) <= 2e-4 * scale), (hess, auto)
