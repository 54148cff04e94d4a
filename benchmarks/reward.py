"""Speed of the Renyi reward: K = 10 candidates x E = 10 evaluated steps x J = 10 draws x S = 40
particles on the paper-office grid (the filter's grid in the start frame, 419 x 338 cells).

The particles' map is the true paper-office map carried into the start frame (walls at the
log-odds clamp, free space at -clamp), with the half beyond y > 2 left unknown; poses are
spread by 3 cm / 0.03 rad around the start. Candidates fan out over ten headings, 10 controls
of 0.1 each.

Rows (each the median of repeats after one compiling call, all in one process, since medians
swing +-50 % between runs on these machines):

* ``default``: ``RewardSettings()`` (plain mean, eq. 7, the filter's eq. 4 with no occlusion
  test, so no depth buffers);
* ``eq6``: the printed eq. 6 estimator;
* ``occlusion``: the filter spec with ``likelihood_vis_sigmas=3`` (a depth buffer per
  (step, particle), 256 bins);
* ``joint``: the pose-and-map divergence (``RewardSettings(likelihood="joint")``), the same
  full case as ``default``; the summary gives its cost as a multiple of ``default``'s
  (``joint_over_eq7``), both medians from the same process;
* ``joint-shared``: the same with ``joint_base="shared"``;
* ``numpy``: a NumPy reference of a reduced case, one (candidate, step) = J x S likelihoods
  and J hypothetical scans (a Python loop over draws, vectorised over particles and returns),
  projected x K E to the full case in the ``numpy_median_ms`` column.

Peak memory is the process's ``resource.getrusage(RUSAGE_SELF).ru_maxrss``.

Usage: ``python benchmarks/reward.py [--repeats N] [--variants default,joint] [--json]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.filter import FilterState
from jaxslam.spec import FilterSpec, default_params
from planning.reward import make_reward
from planning.reward_settings import RewardSettings

K, L, J, S, E = 10, 10, 10, 40, 10


def office_state(rng):
    from experiments.sim.scenarios import load_scenario
    from experiments.sim.world import filter_grid_spec

    sc = load_scenario("paper-office")
    grid = filter_grid_spec(sc.world, sc.start_pose)
    xs, ys = grid.cell_centres()
    gx, gy = np.meshgrid(xs, ys)
    sx, sy, sp = sc.start_pose
    wx = sx + math.cos(sp) * gx - math.sin(sp) * gy
    wy = sy + math.sin(sp) * gx + math.cos(sp) * gy
    inside = sc.world.inside(wx, wy)
    row, col = sc.world.cell_of(wx, wy)
    occ = np.zeros(grid.shape, bool)
    occ[inside] = sc.world.occupied[np.asarray(row)[inside], np.asarray(col)[inside]]
    lo = np.where(occ, 7.0, -7.0).astype(np.float32)
    lo[gy > 2.0] = 0.0
    poses = np.zeros((S, 3), np.float32)
    poses[:, :2] = rng.normal(0, 0.03, (S, 2))
    poses[:, 2] = rng.normal(0, 0.03, S)
    state = FilterState(jnp.full((S,), -math.log(S), jnp.float32), jnp.asarray(poses),
                        jnp.asarray(np.broadcast_to(lo, (S,) + grid.shape).copy()))
    return grid, state, lo, poses


def candidates(k=K, n_len=L):
    ctrl = np.zeros((k, n_len, 2), np.float32)
    ctrl[:, 0, 1] = np.linspace(-math.pi, math.pi, k, endpoint=False)
    ctrl[:, 1:, 0] = 0.1
    ctrl[:, 0, 0] = 0.1
    return ctrl, np.ones((k, n_len), bool)


def median_ms(fn, repeats):
    jax.block_until_ready(fn(0))
    times = []
    for i in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(i + 1))
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


# ------------------------------------------------------------------ NumPy reference (reduced)

def numpy_step(rng, lo, poses, grid, sensor, params):
    """One (candidate, step): J hypothetical scans and the S x J eq. 4 table, then D_alpha."""
    p = {k: np.asarray(v, np.float64) for k, v in params._asdict().items()}
    r_map = 1.0 / (1.0 + np.exp(-lo.astype(np.float64)))
    bear = sensor.beam_bearings()
    n_samp = int(math.ceil(sensor.r_max / grid.resolution))
    t = (np.arange(n_samp) + 0.5) * grid.resolution
    w = np.full(S, 1.0 / S)
    table = np.zeros((S, J))
    for j in range(J):
        a = rng.choice(S, p=w)
        x, y, ph = poses[a]
        drawn = rng.random(grid.shape) < r_map
        px = x + np.cos(ph + bear)[:, None] * t
        py = y + np.sin(ph + bear)[:, None] * t
        col = np.floor((px - grid.origin_x) / grid.resolution).astype(int)
        row = np.floor((py - grid.origin_y) / grid.resolution).astype(int)
        ok = (col >= 0) & (col < grid.width) & (row >= 0) & (row < grid.height)
        hit = ok & drawn[np.clip(row, 0, grid.height - 1), np.clip(col, 0, grid.width - 1)]
        first = np.where(hit.any(1), hit.argmax(1), -1)
        b = np.nonzero(first >= 0)[0]
        cr, cc = row[b, first[b]], col[b, first[b]]
        cx = grid.origin_x + (cc + 0.5) * grid.resolution - x
        cy = grid.origin_y + (cr + 0.5) * grid.resolution - y
        rng_c = np.hypot(cx, cy)
        keep = (rng_c <= sensor.r_max) & (rng.random(b.size) < p["p_d"])
        z_r = rng_c[keep] + p["sigma_r"] * rng.standard_normal(keep.sum())
        z_b = np.arctan2(cy, cx)[keep] - ph + p["sigma_b"] * rng.standard_normal(keep.sum())
        n_c = min(rng.poisson(p["clutter_rate"]), sensor.max_clutter)
        z_r = np.concatenate([z_r, sensor.r_max * np.sqrt(rng.random(n_c))])
        z_b = np.concatenate([z_b, np.pi - 2 * np.pi * rng.random(n_c)])
        # eq. 4 for every particle, vectorised over (S, returns)
        ang = poses[:, 2:3] + z_b[None, :]
        ex = poses[:, 0:1] + z_r * np.cos(ang)
        ey = poses[:, 1:2] + z_r * np.sin(ang)
        ec = np.floor((ex - grid.origin_x) / grid.resolution).astype(int)
        er = np.floor((ey - grid.origin_y) / grid.resolution).astype(int)
        inside = (ec >= 0) & (ec < grid.width) & (er >= 0) & (er < grid.height)
        r = r_map[np.clip(er, 0, grid.height - 1), np.clip(ec, 0, grid.width - 1)]
        dx = grid.origin_x + (ec + 0.5) * grid.resolution - poses[:, 0:1]
        dy = grid.origin_y + (er + 0.5) * grid.resolution - poses[:, 1:2]
        rho = np.hypot(dx, dy)
        eb = np.angle(np.exp(1j * (z_b[None, :] - (np.arctan2(dy, dx) - poses[:, 2:3]))))
        lg = (-0.5 * (((z_r - rho) / p["sigma_r"]) ** 2 + (eb / p["sigma_b"]) ** 2)
              - np.log(2 * np.pi * p["sigma_r"] * p["sigma_b"]))
        lc = np.log(p["clutter_rate"] * np.maximum(z_r, 1e-6) / (np.pi * sensor.r_max ** 2))
        dr = np.where(inside & (rho <= sensor.r_max), p["p_d"], 0.0) * r
        table[:, j] = np.sum(np.log((1 - dr) * np.exp(lc) + dr * np.exp(lg)), axis=1)
    alpha = float(p["alpha"])
    lw = np.log(w)
    m = table.max(0)
    g1 = np.log(np.sum(np.exp(lw[:, None] + table - m), 0)) + m
    ga = np.log(np.sum(np.exp(lw[:, None] + alpha * (table - m)), 0)) + alpha * m
    return float(np.mean((ga - alpha * g1) / (alpha - 1)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--variants", default="default,eq6,occlusion,joint,numpy",
                    help="comma-separated rows to run (default: all)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    grid, state, lo, poses = office_state(rng)
    spec = FilterSpec(grid=grid, n_particles=S)
    params = default_params()
    ctrl, mask = candidates()
    base = RewardSettings(n_draws=J, max_eval_steps=E)
    rows = []
    results = {}

    def bench(name, sp, st, c, m, note=""):
        fn = make_reward(sp, st)
        t0 = time.perf_counter()
        rewards = np.asarray(fn(jax.random.key(100), state, c, m, params))
        compile_s = time.perf_counter() - t0
        ms = median_ms(lambda i: fn(jax.random.key(i), state, c, m, params), args.repeats)
        rows.append((name, c.shape[0], st.max_eval_steps, ms, compile_s, note))
        results[name] = dict(median_ms=ms, compile_s=compile_s,
                             rewards=[round(float(x), 4) for x in rewards])
        return ms

    want = set(args.variants.split(","))
    unknown = want - {"default", "eq6", "occlusion", "joint", "joint-shared", "numpy"}
    if unknown:
        raise SystemExit(f"unknown variant(s): {', '.join(sorted(unknown))}")
    want.add("default")  # every other row is compared with it
    default_ms = bench("default", spec, base, ctrl, mask)
    if "eq6" in want:
        bench("eq6", spec, dataclasses.replace(base, estimator="eq6"), ctrl, mask)
    if "occlusion" in want:
        bench("occlusion", dataclasses.replace(spec, likelihood_vis_sigmas=3.0), base, ctrl,
              mask, "depth buffer per (step, particle), 256 bins")
    if "joint" in want:
        bench("joint", spec, dataclasses.replace(base, likelihood="joint"), ctrl, mask,
              "pose-and-map divergence")
    if "joint-shared" in want:
        bench("joint-shared", spec, dataclasses.replace(base, likelihood="joint",
                                                        joint_base="shared"), ctrl, mask,
              "joint, one particle's free-space part")
    np_step_ms = numpy_ms = None
    if "numpy" in want:
        times = []
        for i in range(max(3, args.repeats // 2)):
            t = time.perf_counter()
            numpy_step(np.random.default_rng(i), lo, poses.astype(np.float64), grid,
                       spec.sensor, params)
            times.append(time.perf_counter() - t)
        np_step_ms = 1e3 * statistics.median(times)
        numpy_ms = np_step_ms * K * E
    maxrss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    print(f"Renyi reward on paper-office {grid.height} x {grid.width}, S={S}, J={J}, "
          f"devices={jax.devices()}")
    print(f"{'variant':<11}{'K':>4}{'E':>4}{'median ms':>12}{'compile s':>11}  note")
    for name, k, e, ms, cs, note in rows:
        print(f"{name:<11}{k:>4}{e:>4}{ms:>12.1f}{cs:>11.1f}  {note}")
    if np_step_ms is not None:
        print(f"{'numpy':<11}{1:>4}{1:>4}{np_step_ms:>12.1f}{'':>11}  reduced case: one "
              f"(candidate, step); x{K * E} = {numpy_ms:.0f} ms projected")
    for name in ("joint", "joint-shared"):
        if name in results:
            print(f"{name} / eq7 (default) per decision: "
                  f"{results[name]['median_ms'] / default_ms:.2f}x")
    print(f"peak memory (maxrss): {maxrss_mb:.0f} MB")
    summary = dict(
        median_ms=default_ms,
        numpy_median_ms=numpy_ms,
        numpy_reduced_step_ms=np_step_ms,
        numpy_note="NumPy reference of one (candidate, step), projected x K*E",
        compile_s=results["default"]["compile_s"],
        maxrss_mb=maxrss_mb,
        K=K, L=L, E=E, J=J, S=S, grid=[grid.height, grid.width],
        rewards=results["default"]["rewards"],
        **{f"{name.replace('-', '_')}_ms": r["median_ms"] for name, r in results.items()
           if name != "default"},
    )
    for name in ("joint", "joint-shared"):
        if name in results:
            summary[f"{name.replace('-', '_')}_over_eq7"] = results[name]["median_ms"] / default_ms
    if args.json:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
