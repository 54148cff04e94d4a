"""Gradients of the filter's log marginal likelihood (jaxslam.calibration) against finite
differences.

* Resampling off, fixed key, float64 (in a subprocess, so x64 does not leak into other
  tests): ``jax.grad`` equals central differences to 2e-3 relative for every parameter.
* Resampling on at every step: over 32 keys, the mean gradient agrees with the finite
  difference of the mean log-likelihood within 4 standard errors of their paired difference
  (false-failure probability about 4e-4 per parameter, t with 31 degrees of freedom).

Both use ``opaque_logodds = 100``: no cell of the prior map is opaque, visibility comes from
the scan's own end points only. With the default threshold (0), a cell whose log-odds
crosses 0 switches visibility behind it, a jump of the log-likelihood that the pathwise
gradient does not see (it is zero almost everywhere). Measured on this case with resampling
on: mean dlogp/dP_d -240 +- 8 from the gradient against +8 +- 45 from differences; the bias
is documented in :mod:`jaxslam.calibration`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.calibration import log_marginal_likelihood

HERE = os.path.dirname(os.path.abspath(__file__))

# A 1.4 x 1.2 box with a block, 90 beams of 1.0 range, 5 moves; built identically in the
# subprocess and here.
SETUP = textwrap.dedent("""
    import numpy as np, jax, jax.numpy as jnp
    from experiments.sim.world import World, SensorConfig, filter_grid_spec
    from experiments.sim.simulate import simulate
    from jaxslam.spec import FilterSpec, Scan

    def small_case(n_particles, moves=5):
        occ = np.zeros((60, 70), bool)
        occ[:2] = occ[-2:] = True
        occ[:, :2] = occ[:, -2:] = True
        occ[25:32, 35:42] = True
        world = World(occ, 0.02, (0.0, 0.0), "box")
        sensor = SensorConfig(n_beams=90, r_max=1.0, max_clutter=10, clutter_rate=3.0)
        start = np.array([0.3, 0.3, 0.2])
        res = simulate(world, start, np.array([[1.1, 0.3], [1.1, 0.9]]),
                       np.random.default_rng(3), sensor=sensor, max_steps=moves,
                       max_step=0.15)
        grid = filter_grid_spec(world, start, margin=0.1)
        spec = FilterSpec(grid=grid, sensor=sensor.sensor_spec(), n_particles=n_particles,
                          likelihood="bilinear")
        controls = np.concatenate([np.zeros((1, 2)), res.controls])
        scans = Scan(*[jnp.asarray(a) for a in res.scans])
        return sensor, spec, controls, scans
""")
exec(SETUP)  # defines small_case here too

FD64 = SETUP + textwrap.dedent("""
    import json, warnings
    # filter.step accumulates S_n in a float32 buffer; under x64 JAX warns about the cast.
    warnings.filterwarnings("ignore", message="scatter inputs have incompatible types")
    jax.config.update("jax_enable_x64", True)
    from jaxslam.calibration import log_marginal_likelihood
    sensor, spec, controls, scans = small_case(4)
    p = sensor.params(resample_threshold=0.0, opaque_logodds=100.0)
    p = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), p)
    key = jax.random.PRNGKey(1)
    lml = lambda prm: log_marginal_likelihood(key, prm, controls, scans, spec)
    # One compiled program for the value and the gradient (compiling f apart took 5 s more).
    vg = jax.jit(jax.value_and_grad(lml))
    f = lambda prm: vg(prm)[0]
    g = vg(p)[1]
    out = {"value": float(f(p)), "dtype": str(f(p).dtype), "rows": []}
    for name in ["p_d", "clutter_rate", "sigma_r", "sigma_b"]:
        v = float(getattr(p, name)); e = 1e-3 * v
        fd = (f(p._replace(**{name: jnp.float64(v + e)}))
              - f(p._replace(**{name: jnp.float64(v - e)}))) / (2 * e)
        out["rows"].append([name, float(getattr(g, name)), float(fd)])
    mn = p.motion_noise
    for i in range(4):
        e = 1e-4 * float(mn[i])
        fd = (f(p._replace(motion_noise=mn.at[i].add(e)))
              - f(p._replace(motion_noise=mn.at[i].add(-e)))) / (2 * e)
        out["rows"].append([f"motion_noise[{i}]", float(g.motion_noise[i]), float(fd)])
    print(json.dumps(out))
""")


def test_gradient_equals_finite_differences_float64():
    """Resampling off, fixed key: grad == central differences (float64), 2e-3 relative.

    Steps are 1e-3 of the value for the sensor parameters and 1e-4 for the motion noise
    (poses move, so the step must stay well inside a cell); measured agreement is 1e-6 to
    2.5e-4. Smaller steps are limited by the filter's float32 S_n buffer (rounding 6e-8).
    """
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", FD64], capture_output=True, text=True,
                          cwd=os.path.dirname(os.path.dirname(HERE)), env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["dtype"] == "float64"
    assert np.isfinite(out["value"])
    for name, grad, fd in out["rows"]:
        assert np.isfinite(grad), name
        assert abs(grad - fd) <= 2e-3 * abs(fd), (name, grad, fd)
        assert abs(fd) > 1.0, (name, fd)  # a real dependence, not 0 == 0


@pytest.fixture(scope="module")
def resampling_case():
    sensor, spec, controls, scans = small_case(8)
    p = sensor.params(resample_threshold=1.0, opaque_logodds=100.0)
    keys = jax.random.split(jax.random.PRNGKey(5), 32)

    def lml(prm, key):
        return log_marginal_likelihood(key, prm, controls, scans, spec)

    f = jax.jit(jax.vmap(lml, in_axes=(None, 0)))
    grads = jax.jit(jax.vmap(jax.grad(lml), in_axes=(None, 0)))(p, keys)
    return p, keys, f, grads


@pytest.mark.parametrize("name", ["p_d", "sigma_b", "sigma_r", "clutter_rate"])
def test_gradient_with_resampling_matches_averaged_finite_differences(resampling_case, name):
    """Resampling every step (Scibior & Wood): mean grad vs FD of the mean, 32 keys.

    Per key, the same key on both sides of the difference (common random numbers); step 2 %
    of the value (large enough to average over the resampling jumps). Passes if the paired
    mean difference is within 4 standard errors; for sigma_b, whose gradient is far from 0
    in this case, the signs must also agree (P_d's mean gradient, -19 +- 8 here since the
    map update sees the blurred wall band, is too close to 0 for a sign test).
    """
    p, keys, f, grads = resampling_case
    v = float(getattr(p, name))
    e = 0.02 * v
    fd = np.asarray((f(p._replace(**{name: jnp.float32(v + e)}), keys)
                     - f(p._replace(**{name: jnp.float32(v - e)}), keys)) / (2 * e))
    g = np.asarray(getattr(grads, name))
    assert np.all(np.isfinite(g))
    diff = g - fd
    se = np.std(diff, ddof=1) / np.sqrt(len(diff))
    assert abs(diff.mean()) <= 4 * se, (name, g.mean(), fd.mean(), se)
    if name == "sigma_b":
        assert np.sign(g.mean()) == np.sign(fd.mean())
        assert abs(g.mean()) > 4 * np.std(g, ddof=1) / np.sqrt(len(g))


def test_gradients_finite_with_defaults_and_nearest():
    """Default options (opacity threshold 0, ESS/2 resampling) and the nearest-cell eq. 4:
    every gradient is finite (no NaN from log(0), where/clip, sqrt at 0)."""
    sensor, spec, controls, scans = small_case(6)
    for lik in ("nearest", "bilinear"):
        sp = type(spec)(grid=spec.grid, sensor=spec.sensor, n_particles=6, likelihood=lik)
        g = jax.grad(lambda prm, sp=sp: log_marginal_likelihood(jax.random.PRNGKey(2), prm,
                                                                controls, scans, sp))(
            sensor.params())
        for k, v in g._asdict().items():
            assert np.all(np.isfinite(np.asarray(v))), (lik, k, v)
        assert float(g.sigma_b) != 0.0 and float(g.p_d) != 0.0
