"""Time per calibration iteration (value and gradient of the log marginal likelihood).

One iteration of ``jaxslam calibrate`` is one ``jax.value_and_grad`` of the filter replay
(:func:`jaxslam.calibration.make_loss`). Beside it: the forward replay alone (jitted) and a
NumPy float64 reference of the forward quantity it differentiates at its simplest, the
log-likelihood of every scan for every particle at fixed poses and maps (a Python loop over
particles, as a plain implementation would write it). Median of repeats after compile;
``--json`` prints one JSON object on the last line.

``--likelihood rfs`` (default, what ``jaxslam calibrate`` runs): the particles localise in the
known world map with the normalised RFS likelihood, the NumPy reference evaluating the same
Poisson formula on the simulator's own beam traversal. ``--likelihood bilinear``: the SLAM
filter with eq. 4, the NumPy reference eq. 4 with the nearest cell.

    python benchmarks/calibration.py [--likelihood rfs] [--steps 10] [--particles 8]
        [--beams 180] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.sim.simulate import simulate
from experiments.sim.world import SensorConfig, World, filter_grid_spec, known_map_logodds
from jaxslam import calibration
from jaxslam.spec import FilterSpec, Scan


def _world():
    occ = np.zeros((100, 120), bool)
    occ[:2] = occ[-2:] = True
    occ[:, :2] = occ[:, -2:] = True
    occ[40:55, 60:70] = True
    occ[70:90, 20:24] = True
    return World(occ, 0.02, (0.0, 0.0), "box")


def _median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _numpy_eq4(poses, prob, ranges, bearings, mask, grid, p_d, lam, sr, sb, r_max):
    """float64 NumPy eq. 4 (nearest cell, all cells visible), loop over particles."""
    out = []
    for (x, y, phi), r in zip(poses, prob):
        a = phi + bearings
        ex, ey = x + ranges * np.cos(a), y + ranges * np.sin(a)
        col = np.floor((ex - grid.origin_x) / grid.resolution).astype(int)
        row = np.floor((ey - grid.origin_y) / grid.resolution).astype(int)
        ok = mask & (row >= 0) & (row < grid.height) & (col >= 0) & (col < grid.width)
        row, col = np.clip(row, 0, grid.height - 1), np.clip(col, 0, grid.width - 1)
        cx = grid.origin_x + (col + 0.5) * grid.resolution
        cy = grid.origin_y + (row + 0.5) * grid.resolution
        rho = np.hypot(cx - x, cy - y)
        b = np.arctan2(cy - y, cx - x) - phi
        eb = (bearings - b + np.pi) % (2 * np.pi) - np.pi
        g = np.exp(-0.5 * (((ranges - rho) / sr) ** 2 + (eb / sb) ** 2)) / (2 * np.pi * sr * sb)
        c = lam * np.maximum(ranges, 1e-6) / (math.pi * r_max ** 2)
        dr = p_d * r[row, col]
        out.append(np.sum(np.where(ok, np.log((1 - dr) * c + dr * g), 0.0)))
    return np.array(out)


def _numpy_rfs(world, poses_w, ranges, bearings, mask, sensor, p_d, lam, sr, sb):
    """float64 NumPy RFS log-likelihood on the simulator's beam hits, loop over particles."""
    out = []
    for pose in poses_w:
        valid, _, _, rho_b, brg_b, _ = world.visible_cells(pose, sensor)
        rho_b, brg_b = rho_b[valid], brg_b[valid]
        r, b = ranges[mask][:, None], bearings[mask][:, None]
        eb = (b - brg_b[None] + np.pi) % (2 * np.pi) - np.pi
        g = np.exp(-0.5 * (((r - rho_b[None]) / sr) ** 2 + (eb / sb) ** 2)) / (2 * np.pi * sr * sb)
        c = lam * np.maximum(ranges[mask], 1e-6) / (math.pi * sensor.r_max ** 2)
        out.append(-lam - p_d * valid.sum() + np.sum(np.log(c + p_d * g.sum(axis=1))))
    return np.array(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--likelihood", choices=["rfs", "bilinear"], default="rfs")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--particles", type=int, default=8)
    ap.add_argument("--beams", type=int, default=180)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    world = _world()
    sensor = SensorConfig(n_beams=a.beams, r_max=1.5, max_clutter=20)
    start = np.array([0.5, 0.5, 0.3])
    res = simulate(world, start, np.array([[1.8, 0.5], [1.8, 1.5], [0.6, 1.5]]),
                   np.random.default_rng(1), sensor=sensor, max_steps=a.steps, max_step=0.2)
    grid = filter_grid_spec(world, start)
    rfs = a.likelihood == "rfs"
    spec = FilterSpec(grid=grid, sensor=sensor.sensor_spec(), n_particles=a.particles,
                      likelihood=a.likelihood, update_map=not rfs)
    known = known_map_logodds(world, start, grid) if rfs else None
    controls = jnp.asarray(np.concatenate([np.zeros((1, 2)), res.controls]), jnp.float32)
    scans = Scan(*[jnp.asarray(x) for x in res.scans])
    params = sensor.params()
    names = ["p_d", "clutter_rate", "sigma_r", "sigma_b", "motion_noise"]
    theta = calibration.to_unconstrained(params, names)
    key = jax.random.PRNGKey(0)
    vg = calibration.make_loss(controls, scans, spec, params, init_logodds=known)
    fwd = jax.jit(lambda p: calibration.log_marginal_likelihood(key, p, controls, scans, spec,
                                                                init_logodds=known))

    t0 = time.perf_counter()
    jax.block_until_ready(vg(theta, key))
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(fwd(params))
    t_iter = _median_time(lambda: vg(theta, key), a.repeats)
    t_fwd = _median_time(lambda: fwd(params), a.repeats)

    rng = np.random.default_rng(0)
    poses = rng.normal(0, 0.05, (a.particles, 3))
    prob = rng.uniform(0.2, 0.8, (a.particles,) + grid.shape)
    sc = res.scans
    t_np = []
    for _ in range(a.repeats):
        t = time.perf_counter()
        for k in range(controls.shape[0]):
            zr, zb = sc.ranges[k].astype(np.float64), sc.bearings[k].astype(np.float64)
            if rfs:
                _numpy_rfs(world, res.true_poses[k] + poses, zr, zb, sc.mask[k], sensor, 0.8,
                           8.0, 0.01, math.radians(0.3))
            else:
                _numpy_eq4(poses, prob, zr, zb, sc.mask[k], grid, 0.8, 8.0, 0.01,
                           math.radians(0.3), 1.5)
        t_np.append(time.perf_counter() - t)
    t_np = float(np.median(t_np))

    rows = [("value_and_grad (one calibration iteration)", t_iter),
            ("forward replay (jit)", t_fwd),
            (f"NumPy float64 {'RFS' if rfs else 'eq. 4'} likelihood only, loop over particles",
             t_np)]
    print(f"likelihood {a.likelihood}, T = {controls.shape[0]} scans, S = {a.particles}, "
          f"{a.beams} beams, grid "
          f"{grid.height} x {grid.width}; compile {compile_s:.1f} s")
    print(f"{'what':<58}{'median s':>10}")
    for name, t in rows:
        print(f"{name:<58}{t:>10.4f}")
    if a.json:
        print(json.dumps({"likelihood": a.likelihood, "steps": int(controls.shape[0]),
                          "particles": a.particles,
                          "beams": a.beams, "grid": list(grid.shape),
                          "compile_s": compile_s, "iteration_s": t_iter, "forward_s": t_fwd,
                          "numpy_likelihood_only_s": t_np, "grad_over_forward": t_iter / t_fwd}))


if __name__ == "__main__":
    main()
