"""The windowed step on tiled maps against the full-grid step; the field-of-view mask."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import beams as B
from jaxslam import filter as F
from jaxslam import laser_step as L
from jaxslam import scan_match as SM
from jaxslam import se2
from jaxslam import window as W
from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec, default_params

RES = 0.125
TILE = 4
N_BEAMS = 45
BEARINGS = np.linspace(-math.pi / 2, math.pi / 2, N_BEAMS)
R_MAX = 3.0
S = 6
BOX = (-2.46, -1.93, 3.04, 2.47)  # a room round the start (walls off the cell edges)
SPACING = BEARINGS[1] - BEARINGS[0]
FOV = (BEARINGS[0] - 0.5 * SPACING, BEARINGS[-1] + 0.5 * SPACING)
MOUNT = (0.1, 0.05, 0.02)


def _box_ranges(laser, bearings=BEARINGS, box=BOX):
    """Exact ranges from a laser pose to the walls of an axis-aligned room (NumPy)."""
    x0, y0, x1, y1 = box
    a = laser[2] + bearings
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (x1 - laser[0]) / c, np.where(c < 0, (x0 - laser[0]) / c, np.inf))
        ty = np.where(s > 0, (y1 - laser[1]) / s, np.where(s < 0, (y0 - laser[1]) / s, np.inf))
    return np.minimum(tx, ty)


def _route(n, start=(0.0, 0.0, 0.0), box=BOX):
    """Robot poses from ``start`` along a gentle arc, the laser's scans of the room ``box``
    (returns below R_MAX) and the odometry increments."""
    poses = [np.asarray(start, np.float64)]
    for _ in range(n - 1):
        p = poses[-1]
        poses.append(np.array([p[0] + 0.3 * math.cos(p[2]), p[1] + 0.3 * math.sin(p[2]),
                               p[2] + 0.15]))
    scans = []
    for p in poses:
        c, s = math.cos(p[2]), math.sin(p[2])
        laser = np.array([p[0] + c * MOUNT[0] - s * MOUNT[1], p[1] + s * MOUNT[0] + c * MOUNT[1],
                          p[2] + MOUNT[2]])
        r = _box_ranges(laser, box=box)
        ok = r < R_MAX
        scans.append((Scan(jnp.asarray(np.where(ok, r, 0.0), jnp.float32),
                           jnp.asarray(BEARINGS, jnp.float32), jnp.asarray(ok)),
                      B.beams_of(r, np.isfinite(r), R_MAX)))
    incs = [np.zeros(3)] + [np.array([0.3, 0.0, 0.15])] * (n - 1)
    return poses, scans, [jnp.asarray(i, jnp.float32) for i in incs]


def _specs(rows, cols, win, origin, refine=0, visibility="beams", search=None, n=S,
           method="newton"):
    sensor = SensorSpec(n_beams=N_BEAMS, r_max=R_MAX, fov=math.pi, max_clutter=0)
    fwin = FilterSpec(grid=GridSpec(win * TILE, win * TILE, RES, 0.0, 0.0), sensor=sensor,
                      n_particles=n, refine_steps=refine, refine_method=method)
    wstep = L.StepSpec(fwin, mount=MOUNT, fov=FOV, visibility=visibility, search=search,
                       search_sigma=RES)
    tiled = W.TiledSpec(step=wstep, tile=TILE, rows=rows, cols=cols, origin_x=origin[0],
                        origin_y=origin[1])
    ffull = FilterSpec(grid=tiled.map_grid, sensor=sensor, n_particles=n, refine_steps=refine,
                       refine_method=method)
    return tiled, L.StepSpec(ffull, mount=MOUNT, fov=FOV, visibility=visibility,
                             search=search, search_sigma=RES)


PARAMS = default_params(motion_noise=(0.02, 0.002, 0.02, 0.002), sigma_r=0.06, sigma_b=0.03,
                        clutter_rate=1.0)


PRIOR = -1.5  # the log-odds of an unseen cell


def _run_both(tiled, full, n, params, start=(0.0, 0.0, 0.0), box=BOX):
    """The windowed step and the full-grid step side by side with the same keys."""
    _, scans, incs = _route(n, start, box)
    st = W.init_tiled(tiled, robot_pose=start, prior_logodds=PRIOR)
    particles = tiled.filter.n_particles
    fs = F.FilterState(jnp.array(st.log_weights), jnp.array(st.poses),
                       jnp.full((particles,) + full.filter.grid.shape, PRIOR, jnp.float32))
    step = W.make_windowed_step(tiled, donate=False)
    full_step = jax.jit(L.full_step, static_argnums=(6,))
    key = jax.random.PRNGKey(7)
    infos = []
    for i in range(n):
        key, sub = jax.random.split(key)
        scan, beams = scans[i]
        st, info = step(sub, st, incs[i], scan, beams, params)
        fs, finfo, idx, before = full_step(sub, fs, incs[i], scan, beams, params, full)
        infos.append((info, finfo, idx, before))
    return st, fs, infos, step


def test_window_covering_the_grid_equals_the_full_grid_step_exactly():
    # The map is one window (origin 0, the window's own): the windowed step must equal the
    # full-grid step bit for bit, over steps that resample every time (the tile tables
    # permute, the pool is copy-on-write).
    k = W.window_tiles(R_MAX, 0.5, TILE * RES)
    tiled, full = _specs(k, k, k, (0.0, 0.0))
    half = k * TILE * RES / 2
    box = (half - 1.96, half - 1.43, half + 2.54, half + 1.79)
    params = PARAMS._replace(resample_threshold=jnp.asarray(1.0, jnp.float32))
    st, fs, infos, _ = _run_both(tiled, full, 5, params, start=(half, half, 0.0), box=box)
    np.testing.assert_array_equal(st.poses, fs.poses)
    np.testing.assert_array_equal(st.log_weights, fs.log_weights)
    for p in range(S):
        np.testing.assert_array_equal(W.assemble(st, tiled, particle=p), fs.logodds[p])
    for info, finfo, idx, before in infos:
        assert bool(info.step.resampled) and bool(finfo.resampled)
        np.testing.assert_array_equal(info.ancestors, idx)
        np.testing.assert_array_equal(info.poses, before)
        for a, b in zip(info.step, finfo):  # the window's origin is the map's: no shift
            np.testing.assert_array_equal(a, b)
        assert int(info.step.unique_ancestors) == len(set(np.asarray(idx).tolist()))
    assert len({tuple(np.asarray(i[2])) for i in infos}) > 1  # not the identity every time
    # The maps are not trivial: walls and free space were written.
    assert np.sum(np.asarray(fs.logodds[0]) > 1.0) > 20
    assert np.sum(np.asarray(fs.logodds[0]) < PRIOR - 0.1) > 200
    # Slot 0 (the unknown tile) is never written.
    assert float(jnp.max(jnp.abs(st.pool[0] - PRIOR))) == 0.0


def test_window_inside_a_larger_map_equals_the_full_grid_step():
    # A map three windows wide; the window follows the robot (its corner changes) and the
    # poses are shifted into it by traced offsets. No motion noise and no resampling, so
    # that float rounding of the shifted coordinates (the only difference from the
    # full-grid step) cannot be amplified by a different resampling draw.
    k = W.window_tiles(R_MAX, 0.5, TILE * RES)
    rows = cols = 3 * k
    origin = (-rows * TILE * RES / 2, -cols * TILE * RES / 2)
    tiled, full = _specs(rows, cols, k, origin)
    params = PARAMS._replace(motion_noise=jnp.zeros(4, jnp.float32),
                             resample_threshold=jnp.zeros((), jnp.float32))
    st, fs, infos, step = _run_both(tiled, full, 6, params)
    corners = {tuple(np.asarray(i[0].window)) for i in infos}
    assert len(corners) > 1  # the window moved ...
    assert step.jitted._cache_size() == 1  # ... without recompiling
    assert not any(bool(i[0].clamped) for i in infos)
    np.testing.assert_allclose(st.poses, fs.poses, atol=2e-6)
    np.testing.assert_allclose(st.log_weights, fs.log_weights, atol=1e-5)
    for info, finfo, _, _ in infos:
        np.testing.assert_allclose(info.step.log_likelihoods, finfo.log_likelihoods, rtol=1e-5)
        # The pose mean comes back to the map frame (the window's is shifted).
        np.testing.assert_allclose(info.step.pose_mean, finfo.pose_mean, atol=2e-6)
    for p in range(S):  # float32: a few ulps of the positions shifted by metres
        np.testing.assert_allclose(W.assemble(st, tiled, particle=p), fs.logodds[p],
                                   rtol=1e-5, atol=1e-5)
    assert np.sum(np.asarray(fs.logodds[0]) > 1.0) > 20


def test_refined_proposal_and_search_in_the_window():
    k = W.window_tiles(R_MAX, 0.5, TILE * RES)
    rows = cols = 2 * k
    origin = (-rows * TILE * RES / 2, -cols * TILE * RES / 2)
    search = (math.radians(3), math.radians(1), 0.05, 0.025)
    tiled, full = _specs(rows, cols, k, origin, refine=1, search=search, n=3, method="bhhh")
    params = PARAMS._replace(resample_threshold=jnp.zeros((), jnp.float32))
    st, fs, _, _ = _run_both(tiled, full, 4, params)
    np.testing.assert_allclose(st.poses, fs.poses, atol=2e-5)
    np.testing.assert_allclose(W.assemble(st, tiled, particle=0), fs.logodds[0], atol=1e-3)
    # The particles drew different motion noise, yet the search and the refinement pulled
    # them together onto the room.
    spread = np.ptp(np.asarray(st.poses[:, :2]), axis=0)
    assert np.all(spread < 0.05)


def test_fov_mask_against_atan2():
    grid = GridSpec(40, 50, 0.1, -2.0, -2.5)
    poses = jnp.array([[0.03, 0.01, 0.3], [1.01, -0.97, -2.9], [-1.52, 1.23, 1.7]])
    xs, ys = grid.cell_centres()
    for fov in [(-math.pi / 2, math.pi / 2), (-0.4, 1.1), (-2.3, 2.3)]:
        got = np.asarray(B.fov_mask(poses, grid, fov))
        for s, p in enumerate(np.asarray(poses, np.float64)):
            b = np.arctan2(ys[:, None] - p[1], xs[None, :] - p[0]) - p[2]
            b = (b - fov[0]) % (2 * np.pi)  # bearing measured from lo, in [0, 2 pi)
            inside = b <= fov[1] - fov[0]
            here = (np.abs(xs[None, :] - p[0]) <= 0.05) & (np.abs(ys[:, None] - p[1]) <= 0.05)
            want = inside | here
            # Cells within float rounding of a boundary ray may go either way.
            edge = np.minimum(np.abs(b), np.abs(b - (fov[1] - fov[0])))
            dist = np.hypot(xs[None, :] - p[0], ys[:, None] - p[1])
            near = edge * dist < 1e-5
            assert np.array_equal(got[s][~near], want[~near])
            assert got[s].any() and not got[s].all()  # both sides of the boundary tested


@pytest.mark.parametrize("visibility", ["beams", "filter"])
def test_cells_behind_a_half_circle_sensor_keep_their_prior(visibility):
    k = W.window_tiles(R_MAX, 0.5, TILE * RES)
    rows = cols = 2 * k
    origin = (-rows * TILE * RES / 2, -cols * TILE * RES / 2)
    tiled, _ = _specs(rows, cols, k, origin, visibility=visibility)
    _, scans, incs = _route(1)
    st = W.init_tiled(tiled)
    step = W.make_windowed_step(tiled, donate=False)
    st, _ = step(jax.random.PRNGKey(0), st, incs[0], *scans[0], PARAMS)
    m = W.assemble(st, tiled, particle=0)
    xs, ys = tiled.map_grid.cell_centres()
    behind = (xs[None, :] < -0.3) & (np.abs(ys[:, None]) < 1.0)
    ahead = (xs[None, :] > 0.3) & (xs[None, :] < 2.0) & (np.abs(ys[:, None]) < 1.0)
    assert np.all(m[behind] == 0.0)
    # Beams are 4 deg apart: within 2 m ahead most cells are crossed by one (every cell by
    # the filter's depth buffer, which covers all directions).
    assert np.mean(m[ahead] < 0.0) > (0.6 if visibility == "beams" else 0.999)


def _one_beam_grid():
    grid = GridSpec(8, 20, 0.1, 0.0, 0.0)
    spec = FilterSpec(grid=grid, sensor=SensorSpec(n_beams=1, r_max=1.5, fov=0.1,
                                                   max_clutter=0), n_particles=1)
    pose = jnp.array([0.02, 0.45, 0.0])  # in cell (row 4, col 0), facing +x
    return grid, spec, pose


def test_beam_visibility_hand_computed():
    grid, spec, pose = _one_beam_grid()
    prior = jnp.full(grid.shape, -1.0).at[4, 6].set(3.0)  # an occupied cell at x 0.6-0.7
    params = default_params()
    beam_visibility = jax.jit(B.beam_visibility, static_argnums=(5,))  # as the step runs it

    def seen(rng, returned):
        scan = Scan(jnp.array([rng if returned and rng < 1.5 else 0.0], jnp.float32),
                    jnp.zeros(1), jnp.array([returned and rng < 1.5]))
        beams = B.beams_of(jnp.array([rng]), jnp.array([returned]), 1.5)
        v = np.asarray(beam_visibility(pose, prior, scan, beams, params, spec))
        v = v.reshape(grid.shape)
        assert not np.any(v[np.arange(8) != 4])  # one row only
        return np.nonzero(v[4])[0].tolist()

    # A return at 0.92 m (x 0.94, cell 9): the samples at 0.05, 0.15, ... 0.85 m (below
    # 0.92 - 0.05; x 0.07 ... 0.87) crossed cells 0-8, its own cell 9 is seen, nothing
    # behind it; the occupied prior cell 6 does not stop a beam that returned from behind it.
    assert seen(0.92, True) == list(range(10))
    # No return: the beam stops at the first occupied prior cell (its missed detection).
    assert seen(0.0, False) == list(range(7))
    # A return beyond R_MAX: free up to R_MAX (1.5 m: cells 0-14), not blocked.
    assert seen(3.0, True) == list(range(15))


def test_field_score_hand_computed():
    grid, _, pose = _one_beam_grid()
    occupied = jnp.full(grid.shape, -1.0).at[4, 9].set(2.0)
    scan = Scan(jnp.array([0.93, 0.96, 0.5], jnp.float32), jnp.zeros(3),
                jnp.array([True, True, False]))
    field_score = jax.jit(SM.field_score, static_argnums=(3, 4))  # as the search runs it
    # End points at x = 0.95 (cell 9's centre: 1) and 0.98 (0.03 m off: exp(-0.5 * 0.09)).
    got = float(field_score(pose, occupied, scan, grid, 0.1))
    assert got == pytest.approx(1.0 + math.exp(-0.5 * 0.09), rel=1e-5)
    # No occupied cell within the 3 x 3 neighbourhood: nothing.
    far = Scan(jnp.array([0.33], jnp.float32), jnp.zeros(1), jnp.array([True]))
    assert float(field_score(pose, occupied, far, grid, 0.1)) == 0.0


def test_search_recovers_an_offset_pose():
    # Map the room from the true pose, then search from a pose 3 deg and 5 cm off.
    k = W.window_tiles(R_MAX, 0.5, TILE * RES)
    search = (math.radians(6), math.radians(1), 0.1, 0.025)
    _, full = _specs(k, k, k, (0.0, 0.0), search=search, n=1)
    half = k * TILE * RES / 2
    box = (half - 1.96, half - 1.43, half + 2.54, half + 1.79)
    truth = (half, half, 0.2)
    _, scans, _ = _route(1, truth, box)
    params = PARAMS._replace(motion_noise=jnp.zeros(4, jnp.float32))
    laser = np.asarray(se2.compose(jnp.asarray(truth, jnp.float32), jnp.asarray(MOUNT)))
    fs = F.FilterState(jnp.zeros(1), jnp.broadcast_to(jnp.asarray(laser), (1, 3)),
                       jnp.full((1,) + full.filter.grid.shape, PRIOR, jnp.float32))
    # Jitted (as the filter runs them): op by op, the search's vmaps take far longer.
    fs, _, _, _ = jax.jit(L.full_step, static_argnums=(6,))(
        jax.random.PRNGKey(0), fs, jnp.zeros(3), *scans[0], params, full)
    off = laser + np.array([0.04, -0.03, math.radians(3)])
    sc = scans[0][0]
    found = np.asarray(jax.jit(SM.search_pose, static_argnums=(3,))(
        jnp.asarray(off, jnp.float32), fs.logodds[0], sc, full))
    # 3 deg -> within the fine stage's half degree; the position, on 12.5 cm cells seen by
    # 45 beams, closer than it started (5 cm off).
    assert abs(found[2] - laser[2]) <= math.radians(0.51)
    assert np.hypot(*(found[:2] - laser[:2])) < 0.7 * np.hypot(0.04, 0.03)

    field_score = jax.jit(SM.field_score, static_argnums=(3, 4))

    def score(p):
        return float(field_score(jnp.asarray(p, jnp.float32), fs.logodds[0], sc,
                                 full.filter.grid, full.search_sigma))

    assert score(found) > score(off)
    assert score(laser) > score(off)


def test_growing_the_map_keeps_the_particles_maps():
    k = W.window_tiles(R_MAX, 0.5, TILE * RES)
    tiled, _ = _specs(k + 2, k + 2, k, (-(k + 2) * TILE * RES / 2,) * 2)
    _, scans, incs = _route(2)
    st = W.init_tiled(tiled)
    step = W.make_windowed_step(tiled, donate=False)
    for i in range(2):
        st, _ = step(jax.random.PRNGKey(i), st, incs[i], *scans[i], PARAMS)
    before = W.assemble(st, tiled, particle=1)
    grown, spec2 = W.grow(st, tiled, 1, 2, 3, 0)
    after = W.assemble(grown, spec2, particle=1)
    t = TILE
    np.testing.assert_array_equal(after[t:t + before.shape[0], 3 * t:3 * t + before.shape[1]],
                                  before)
    assert spec2.origin_x == pytest.approx(tiled.origin_x - 3 * t * RES)
    assert float(np.abs(after).sum()) == pytest.approx(float(np.abs(before).sum()))
    assert grown.pool.shape[0] > st.pool.shape[0]


def test_specs_are_checked():
    sensor = SensorSpec(n_beams=N_BEAMS, r_max=R_MAX, fov=math.pi, max_clutter=0)
    bad = FilterSpec(grid=GridSpec(10, 12, RES), sensor=sensor, n_particles=2)
    with pytest.raises(ValueError, match="whole tiles"):
        W.TiledSpec(step=L.StepSpec(bad), tile=4, rows=5, cols=5)
    ok = FilterSpec(grid=GridSpec(8, 8, RES), sensor=sensor, n_particles=2)
    with pytest.raises(ValueError, match="smaller than the window"):
        W.TiledSpec(step=L.StepSpec(ok), tile=4, rows=1, cols=5)
    with pytest.raises(ValueError, match="fov"):
        L.StepSpec(ok, fov=(1.0, 0.5))
    with pytest.raises(ValueError, match="visibility"):
        L.StepSpec(ok, visibility="xray")
    banded = dataclasses.replace(ok, update_miss_band=0.02)
    with pytest.raises(ValueError, match="update_miss_band .* beams update"):
        L.StepSpec(banded)
    L.StepSpec(banded, visibility="filter")  # the filter's own update has the band


@pytest.mark.parametrize("gate", [0, 1])
def test_seen_values_equal_the_dense_update(gate):
    # Eq. 2 at the seen cells (a loop over the particles sharing one buffer for eq. 3's sums)
    # against the dense form: eq. 3's sums on every particle's whole grid
    # (measurement.ratio_sums) and grid.update_logodds on the mask of the seen cells. Four
    # particles at different poses on different maps, a 3 x 3 stencil where the returns'
    # stencils overlap and some returns share a cell.
    from jaxslam import grid as grid_ops
    from jaxslam import measurement

    grid = GridSpec(48, 56, 0.1, -2.8, -2.4)
    sensor = SensorSpec(n_beams=N_BEAMS, r_max=R_MAX, fov=math.pi, max_clutter=0)
    spec = FilterSpec(grid=grid, sensor=sensor, n_particles=4, gate_cells=gate)
    rng = np.random.default_rng(3)
    poses = jnp.asarray(np.c_[rng.uniform(-0.5, 0.5, (4, 2)), rng.uniform(-3, 3, 4)],
                        jnp.float32)
    # Within the clamp (the dense update clamps every cell, the sparse one the seen cells).
    logodds = jnp.asarray(np.clip(rng.normal(0, 2, (4,) + grid.shape), -6.5, 6.5), jnp.float32)
    r = np.where(np.arange(N_BEAMS) % 7 == 0, 5.0, 0.6 + 1.8 * rng.uniform(size=N_BEAMS))
    r[10:14] = r[10]  # neighbouring beams returning from nearly the same cell
    ok = r < R_MAX
    scan = Scan(jnp.asarray(np.where(ok, r, 0.0), jnp.float32),
                jnp.asarray(BEARINGS, jnp.float32), jnp.asarray(ok))
    beams = B.beams_of(r, ok | (np.arange(N_BEAMS) % 11 != 0), R_MAX)
    params = PARAMS
    # Each function jitted, as the filter's step runs them (op by op, this test took 20 s).
    seen_cells = jax.jit(jax.vmap(B.seen_cells, in_axes=(0, 0, None, None, None, None)),
                         static_argnums=(5,))
    seen_cells_and_prior = jax.jit(
        jax.vmap(B.seen_cells_and_prior, in_axes=(0, 0, None, None, None, None)),
        static_argnums=(5,))
    seen_values = jax.jit(B.seen_values, static_argnums=(5,))
    seen = seen_cells(poses, logodds, scan, beams, params, spec)
    got = jax.jit(B.apply_update)(logodds, B.MapUpdate(seen, seen_values(
        logodds.reshape(4, -1), seen, poses, scan, params, spec)))
    # The prior read by the visibility test gives the same values as reading it again.
    seen2, prior = seen_cells_and_prior(poses, logodds, scan, beams, params, spec)
    np.testing.assert_array_equal(seen2, seen)
    valid = np.asarray(seen) < grid.n_cells  # the values of the others are never written
    np.testing.assert_array_equal(
        np.asarray(seen_values(logodds.reshape(4, -1), seen, poses, scan, params, spec,
                               prior=prior))[valid],
        np.asarray(seen_values(logodds.reshape(4, -1), seen, poses, scan, params,
                               spec))[valid])
    ratio, _ = jax.jit(measurement.ratio_sums, static_argnums=(3,))(poses, scan, params, spec)
    beam_visibility = jax.jit(B.beam_visibility, static_argnums=(5,))
    update_logodds = jax.jit(grid_ops.update_logodds)
    for p in range(4):
        visible = beam_visibility(poses[p], logodds[p], scan, beams, params, spec)
        want = update_logodds(logodds[p], visible.reshape(grid.shape), ratio[p], params)
        # The same cells change; their values agree to float32 rounding (two XLA programs:
        # eq. 2's multiply-add may be fused into one rounding in one and not the other).
        changed = np.asarray(got[p]) != np.asarray(logodds[p])
        np.testing.assert_array_equal(changed, np.asarray(want) != np.asarray(logodds[p]))
        np.testing.assert_allclose(got[p], want, rtol=0, atol=1e-6)
        assert int(np.sum(np.asarray(ratio[p]) > 0)) > 20  # returns were credited ...
        assert int(np.sum(np.asarray(got[p]) != np.asarray(logodds[p]))) > 200  # ... and mapped

