"""The NumPy reference of ``benchmarks/filter_step.py`` computes the filter's step.

Without motion noise and without resampling, on the small box world of
``tests/jaxslam/test_filter_reference.py``: the same poses, eq. 4 log-likelihoods and maps.
"""

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import npref
import numpy as np
import pytest
from test_filter_reference import GRID, SENSOR, box_scan, ref_params

from jaxslam import filter as F
from jaxslam.spec import FilterSpec, Scan, default_params

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "filter_step.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_filter_step", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("gate", [0, 2])
def test_numpy_reference_equals_the_filter_step(gate):
    bench = _bench()
    spec = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=3, gate_cells=gate)
    params = default_params(motion_noise=(0.0, 0.0, 0.0, 0.0), resample_threshold=0.0)
    rng = np.random.default_rng(4)
    s = spec.n_particles
    # particles a few millimetres and a fraction of a degree apart, so that every one sees
    # the walls where its returns land (S_n >> 1 there) and the stencil matters
    poses = rng.normal(0, 0.002, (s, 3))
    # mostly free prior maps with a few opaque specks, so that the walls are in view
    logodds = np.where(rng.random((s,) + GRID.shape) < 0.01, 3.0, -1.0) + rng.normal(
        0, 0.3, (s,) + GRID.shape)
    lw = np.full(s, -np.log(s))
    control = np.array([0.03, 0.1])
    z = box_scan(rng, npref.move(np.zeros(3), control, np.zeros(2), np.zeros(4)))
    state = F.FilterState(jnp.asarray(lw, jnp.float32), jnp.asarray(poses, jnp.float32),
                          jnp.asarray(logodds, jnp.float32))
    new, info = jax.jit(F.step, static_argnums=(5,))(
        jax.random.PRNGKey(0), state, jnp.asarray(control, jnp.float32),
        Scan(*[jnp.asarray(a) for a in z]), params, spec)
    p = ref_params(params)
    p.update(resample_threshold=0.0)
    grid = dict(res=GRID.resolution, ox=GRID.origin_x, oy=GRID.origin_y)
    _, ref_poses, ref_maps, ref_ll = bench.numpy_step(
        rng, lw, poses, logodds, control, *(np.asarray(a, np.float64) for a in z[:2]), z[2], p,
        grid, SENSOR.n_vis_bins, gate=gate, footprint=spec.footprint_bins,
        update_slack=spec.update_vis_slack)
    np.testing.assert_allclose(np.asarray(new.poses), ref_poses, atol=2e-6)
    np.testing.assert_allclose(np.asarray(info.log_likelihoods), ref_ll, rtol=1e-4, atol=1e-2)
    m = np.asarray(new.logodds)
    diff = np.abs(m - ref_maps) > 1e-3  # visibility ties on float32 bin edges
    assert diff.sum() <= 3 * s
    np.testing.assert_allclose(m[~diff], ref_maps[~diff], atol=1e-3)
    assert np.sum(np.asarray(new.logodds) - logodds > 1.0) > 20  # walls were hit
