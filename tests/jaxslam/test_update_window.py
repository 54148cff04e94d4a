"""The map update on a block of each particle's grid (jaxslam.update_window) against the dense
update on the whole grid: the same steps bit for bit, and blocks that hold every cell the dense
update changes."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.mapping import filter_spec_for_log, simulate_log
from jaxslam import filter as F
from jaxslam import update_window as U
from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec


@pytest.fixture(scope="module")
def office_log(tmp_path_factory):
    return simulate_log(tmp_path_factory.mktemp("office") / "log.npz", "paper-office", seed=3)


def _scan(log, k):
    return Scan(*(jnp.asarray(np.asarray(a)[k]) for a in log.scans))


def _spread_state(spec, log, offsets):
    """Every particle at the start pose plus its offset (so the particles' blocks differ),
    on the empty prior map."""
    state = F.init_state(spec, log.start_pose)
    poses = state.poses + jnp.asarray(offsets, jnp.float32)
    return state._replace(poses=poses)


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
               for x, y in zip(la, lb))


SETTINGS = {
    "motion, refined (eq. 4 weights from the block's depth buffer)":
        dict(refine_steps=2, refine_stride=2),
    "gmapping proposal, two islands": dict(proposal="gmapping", islands=2),
    "ratio opacity, 3 x 3 stencil": dict(opaque_from_scan="ratio", gate_cells=1),
    "eq. 2 only raising cells round the returns": dict(update_miss_band=0.02),
}


@pytest.mark.parametrize("options", SETTINGS.values(), ids=SETTINGS.keys())
def test_block_update_is_the_dense_update_bit_for_bit(office_log, options):
    """Six steps of a log with particles up to 0.6 apart (their blocks differ), one near the
    grid's corner (its block is moved into the grid) and a return three times R_max away:
    weights, poses, every map cell and the step's info are identical to the dense update's."""
    log = office_log
    spec = filter_spec_for_log(log, n_particles=8, **options)
    dense = dataclasses.replace(spec, update_window=False)
    assert U.block_shape(spec) is not None and U.block_shape(dense) is None
    g = spec.grid
    corner = (g.origin_x + 0.05 - log.start_pose[0], g.origin_y + 0.05 - log.start_pose[1], 0.0)
    offsets = np.zeros((8, 3), np.float32)
    offsets[1:4, 0] = (0.3, -0.3, 0.6)
    offsets[4:6, 1] = (0.4, -0.2)
    offsets[7] = corner
    params = log.sensor.params()
    step_w = jax.jit(lambda *a: F.step(*a, spec))
    step_d = jax.jit(lambda *a: F.step(*a, dense))
    sw = sd = _spread_state(spec, log, offsets)
    controls = np.concatenate([np.zeros((1, 2), np.float32), np.asarray(log.controls)])
    for k in range(6):
        key = jax.random.PRNGKey(k)
        u = jnp.asarray(controls[k], jnp.float32)
        scan = _scan(log, k)
        if k == 3:  # a return far beyond R_max: its terms fall outside every block
            scan = scan._replace(ranges=scan.ranges.at[0].set(3.0 * spec.sensor.r_max),
                                 mask=scan.mask.at[0].set(True))
        sw, iw = step_w(key, sw, u, scan, params)
        sd, id_ = step_d(key, sd, u, scan, params)
        assert _leaves_equal((sw, iw), (sd, id_)), f"step {k}"
    # the maps did change, in every particle (so the equality is not of untouched grids)
    assert bool(jnp.all(jnp.any(sw.logodds != 0, axis=(1, 2))))


def test_block_placement_by_hand():
    """Blocks start ``reach`` rows and columns before the particle's cell, moved into the grid
    at its edges; the grid of 300 x 400 cells of 0.02 with R_max 1 and one-cell ray steps has
    a reach of 50 + 1 + 2 = 53 cells, blocks of 107 x 107."""
    grid = GridSpec(height=300, width=400, resolution=0.02, origin_x=-1.0, origin_y=-2.0)
    spec = FilterSpec(grid=grid, sensor=SensorSpec(r_max=1.0, ray_step=1.0))
    assert U._reach(spec) == 53
    assert U.block_shape(spec) == (107, 107)
    # cells (row, col): (100, 200) -> start (47, 147); (10, 5) -> (0, 0); (299, 399) ->
    # (193, 293), the last rows and columns; outside the grid (-5, 450) -> (0, 293).
    cells = np.array([[100, 200], [10, 5], [299, 399], [-5, 450]])
    x = grid.origin_x + (cells[:, 1] + 0.5) * grid.resolution
    y = grid.origin_y + (cells[:, 0] + 0.5) * grid.resolution
    poses = jnp.asarray(np.stack([x, y, np.zeros(4)], axis=1), jnp.float32)
    block = U.place(poses, spec, (107, 107))
    assert np.asarray(block.row).tolist() == [47, 0, 193, 0]
    assert np.asarray(block.col).tolist() == [147, 0, 293, 293]
    # a grid hardly larger than a block takes the dense update
    small = dataclasses.replace(spec, grid=dataclasses.replace(grid, height=110, width=110))
    assert U.block_shape(small) is None
    assert U.block_shape(dataclasses.replace(spec, update_window=False)) is None


def test_blocks_hold_every_cell_the_dense_update_changes(office_log):
    """The reach is wide enough: over a step of the dense update, every changed cell of each
    particle's grid lies inside that particle's block, and the cells changed reach to within
    a few cells of R_max (so the block is not much wider than it must be)."""
    log = office_log
    spec = filter_spec_for_log(log, n_particles=4, update_window=False)
    shape = U.block_shape(dataclasses.replace(spec, update_window=True))
    params = log.sensor.params()
    offsets = np.array([[0, 0, 0], [0.2, 0, 0.3], [0, -0.3, -0.5], [0.5, 0.5, 1.0]], np.float32)
    state = _spread_state(spec, log, offsets)
    new, _ = jax.jit(lambda *a: F.step(*a, spec))(
        jax.random.PRNGKey(1), state, jnp.zeros((2,), jnp.float32), _scan(log, 0), params)
    block = U.place(new.poses, spec, shape)
    res = spec.grid.resolution
    for i in range(4):
        rows, cols = np.nonzero(np.asarray(new.logodds[i]) != np.asarray(state.logodds[i]))
        r0, c0 = int(block.row[i]), int(block.col[i])
        assert rows.min() >= r0 and rows.max() < r0 + shape[0]
        assert cols.min() >= c0 and cols.max() < c0 + shape[1]
        pr, pc = spec.grid.cell_of(np.asarray(new.poses[i, 0]), np.asarray(new.poses[i, 1]))
        farthest = max(np.abs(rows - pr).max(), np.abs(cols - pc).max())
        assert farthest * res > spec.sensor.r_max - 5 * res
