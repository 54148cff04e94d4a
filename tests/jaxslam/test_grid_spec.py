"""GridSpec's cell arithmetic (the one place a world point becomes a cell and back) and the
filter's motion-model dispatch, against hand-computed cases."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import filter as F
from jaxslam import motion, odometry, se2
from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec, default_params

GRID = GridSpec(height=4, width=5, resolution=0.5, origin_x=-1.0, origin_y=2.0)


def test_cell_of_hand_computed_numpy_and_jax():
    x = np.array([-1.0, -0.51, -0.5, 1.49, 1.5, -1.01])
    y = np.array([2.0, 2.49, 2.5, 3.99, 4.0, 1.99])
    want_col = [0, 0, 1, 4, 5, -1]
    want_row = [0, 0, 1, 3, 4, -1]
    row, col = GRID.cell_of(x, y)
    assert isinstance(row, np.ndarray) and row.dtype == np.int32
    np.testing.assert_array_equal(col, want_col)
    np.testing.assert_array_equal(row, want_row)
    jrow, jcol = jax.jit(GRID.cell_of)(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32))
    assert isinstance(jrow, jax.Array) and jrow.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(jcol), want_col)
    np.testing.assert_array_equal(np.asarray(jrow), want_row)
    np.testing.assert_array_equal(np.asarray(GRID.contains(jrow, jcol)),
                                  [True, True, True, True, False, False])


def test_cell_centre_offset_flat_index_round_trip():
    rows, cols = np.meshgrid(np.arange(4), np.arange(5), indexing="ij")
    cx, cy = GRID.cell_centre(rows, cols)
    assert cx.dtype == np.float64
    np.testing.assert_allclose(cx[0], [-0.75, -0.25, 0.25, 0.75, 1.25])
    np.testing.assert_allclose(cy[:, 0], [2.25, 2.75, 3.25, 3.75])
    # the centre lies in its own cell
    r2, c2 = GRID.cell_of(cx, cy)
    np.testing.assert_array_equal(r2, rows)
    np.testing.assert_array_equal(c2, cols)
    # the same as the documented convention, and as world_to_cell's integer centres
    fc, fr = GRID.world_to_cell(cx, cy)
    np.testing.assert_allclose(fc, cols, atol=1e-12)
    np.testing.assert_allclose(fr, rows, atol=1e-12)
    dx, dy = GRID.cell_offset(rows, cols, 0.1, 3.0)
    np.testing.assert_allclose(dx, cx - 0.1, atol=1e-12)
    np.testing.assert_allclose(dy, cy - 3.0, atol=1e-12)
    jx, _ = GRID.cell_centre(jnp.asarray(rows), jnp.asarray(cols))
    assert jx.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(jx), cx, atol=1e-6)
    flat = GRID.flat_index(rows, cols)
    np.testing.assert_array_equal(flat.ravel(), np.arange(20))
    ur, uc = GRID.unflatten(flat)
    np.testing.assert_array_equal(ur, rows)
    np.testing.assert_array_equal(uc, cols)


# ------------------------------------------------------------------ motion-model dispatch

SMALL = GridSpec(height=20, width=20, resolution=0.05, origin_x=-0.5, origin_y=-0.5)
SENSOR = SensorSpec(n_beams=8, max_clutter=2)


def _empty_scan():
    m = SENSOR.max_returns
    return Scan(jnp.full((m,), 0.1), jnp.zeros((m,)), jnp.zeros((m,), bool))


def test_motion_model_options_are_checked():
    with pytest.raises(ValueError, match="motion_model"):
        FilterSpec(grid=SMALL, motion_model="ackermann")
    with pytest.raises(ValueError, match="motion_model"):
        motion.noise_dim("ackermann")
    spec = FilterSpec(grid=SMALL, sensor=SENSOR, n_particles=3, motion_model="odometry")
    with pytest.raises(ValueError, match="length 3"):
        F.step(jax.random.key(0), F.init_state(spec), jnp.zeros(2), _empty_scan(),
               default_params(), spec)
    note = dataclasses.replace(spec, motion_model="note")
    with pytest.raises(ValueError, match="length 2"):
        F.step(jax.random.key(0), F.init_state(note), jnp.zeros(3), _empty_scan(),
               default_params(), note)


def test_odometry_model_moves_particles_by_the_increment():
    """Without noise, every particle moves by the odometry increment composed on its pose
    (the increment is in the earlier robot frame); with noise, the filter's particles are the
    odometry model's samples for the same normals."""
    spec = FilterSpec(grid=SMALL, sensor=SENSOR, n_particles=5, motion_model="odometry",
                      update_map=False)
    start = jnp.asarray([0.1, -0.2, 0.7], jnp.float32)
    state = F.init_state(spec, start)
    inc = jnp.asarray([0.08, 0.02, -0.3], jnp.float32)
    quiet = default_params(motion_noise=(0.0, 0.0, 0.0, 0.0))
    step = jax.jit(F.step, static_argnums=5)  # as the filter runs it (op by op: 35 s)
    moved, _ = step(jax.random.key(1), state, inc, _empty_scan(), quiet, spec)
    want = np.asarray(se2.compose(start, inc))
    np.testing.assert_allclose(np.asarray(moved.poses), np.broadcast_to(want, (5, 3)),
                               atol=1e-6)
    # hand check of the composition: forward 0.08, left 0.02 in a frame turned by 0.7 rad
    c, s = math.cos(0.7), math.sin(0.7)
    np.testing.assert_allclose(want, [0.1 + c * 0.08 - s * 0.02, -0.2 + s * 0.08 + c * 0.02,
                                      0.4], atol=1e-6)
    noisy = default_params(motion_noise=(0.05, 0.02, 0.1, 0.01))
    key = jax.random.key(2)
    got, _ = step(key, state, inc, _empty_scan(), noisy, spec)
    key_motion, _ = jax.random.split(key)
    normals = jax.random.normal(key_motion, (5, 3), jnp.float32)
    ref = jax.jit(odometry.sample_from_normals)(state.poses, inc, noisy.motion_noise, normals)
    np.testing.assert_array_equal(np.asarray(got.poses), np.asarray(ref))
    assert float(np.ptp(np.asarray(got.poses)[:, 0])) > 0


def test_note_model_dispatch_is_the_note_motion():
    pose = jnp.asarray([[0.0, 0.0, 0.3], [1.0, -1.0, -2.0]], jnp.float32)
    u = jnp.asarray([0.1, 0.2], jnp.float32)
    n = jnp.asarray([[0.5, -1.0], [2.0, 0.1]], jnp.float32)
    a = motion.move(pose, u, jnp.asarray((0.05, 0.01, 0.05, 0.05)), n, "note")
    b = motion.sample_from_normals(pose, u, jnp.asarray((0.05, 0.01, 0.05, 0.05)), n)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert motion.noise_dim("note") == 2 and motion.noise_dim("odometry") == 3
