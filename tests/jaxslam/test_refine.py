"""The gradient-refined proposal (``FilterSpec.refine_steps``, ``_method`` and ``_stride``).

Checked against the truth of a hand-made world: from a displaced pose, the steps on the
bilinear eq. 4 (saddle-free Newton, ``filter.refine_pose``; outer-product curvature,
``filter.refine_pose_bhhh``) move the pose towards the one the scan was taken at, never lower
the likelihood they climb, and zero steps leave the pose alone.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from worlds import box_world

from experiments.sim.world import SensorConfig, known_map_logodds
from jaxslam import filter as F
from jaxslam import measurement
from jaxslam.spec import FilterSpec, Scan, default_params


@pytest.mark.parametrize("method, stride", [("newton", 1), ("bhhh", 1), ("newton", 2)])
def test_refinement_climbs_eq4_towards_the_true_pose(method, stride):
    world = box_world()
    sensor = SensorConfig(n_beams=180, r_max=1.5, max_clutter=30)
    grid = world.grid_spec  # map frame = world frame
    logodds = jnp.asarray(known_map_logodds(world, (0.0, 0.0, 0.0), grid))
    spec = FilterSpec(grid=grid, sensor=sensor.sensor_spec(), n_particles=1, refine_steps=3,
                      refine_stride=stride)
    smooth = dataclasses.replace(spec, likelihood="bilinear")
    params = default_params()
    rng = np.random.default_rng(4)
    fn = F.refine_pose if method == "newton" else F.refine_pose_bhhh
    refine = jax.jit(lambda p, z: fn(p, logodds, z, params, spec))
    unrefined = jax.jit(lambda p, z: fn(
        p, logodds, z, params, dataclasses.replace(spec, refine_steps=0)))
    # what the steps climb: eq. 4 on every ``stride``-th return
    loglik = jax.jit(lambda p, z: measurement.log_likelihood(
        p, logodds, None, Scan(*[a[::stride] for a in z]), params, smooth))
    before, after = [], []
    for _ in range(12):
        true = np.array([rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.9), rng.uniform(-3, 3)])
        z = Scan(*[jnp.asarray(a) for a in world.simulate_scan(rng, true, sensor)])
        # one step's motion noise at d = 0.1: sigma_d 0.005 a.u., sigma_dphi 0.005 rad
        off = np.array([rng.normal(0, 0.004), rng.normal(0, 0.004), rng.normal(0, 0.003)])
        start = jnp.asarray(true + off, jnp.float32)
        got = np.asarray(refine(start, z))
        np.testing.assert_array_equal(np.asarray(unrefined(start, z)), np.asarray(start))
        assert float(loglik(jnp.asarray(got), z)) >= float(loglik(start, z))
        before.append(np.hypot(*off[:2]))
        after.append(np.hypot(*(got[:2] - true[:2])))
    # the displacement shrinks on average by more than half
    assert np.mean(after) < 0.5 * np.mean(before)


@pytest.mark.parametrize("stride", [0, -1, 1.5, True])
def test_refine_stride_must_be_a_positive_integer(stride):
    with pytest.raises(ValueError, match="refine_stride"):
        FilterSpec(grid=box_world().grid_spec, refine_stride=stride)
