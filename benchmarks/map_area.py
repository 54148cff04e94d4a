"""Step time against map area: the windowed step on tiled maps beside the filter's own step.

A real log's scan (Intel's laser geometry: 180 beams over 180 deg, 0.05 m cells, R_max 8 m)
is stepped on maps of growing area. The windowed step (:mod:`jaxslam.window`) works on a fixed
window round the robot, so its time stays flat; the filter's own step
(:func:`jaxslam.filter.step`) on the whole map grows with the number of cells. Each number is
the median of ``--repeats`` steps after the first (compiling) one; the map is the same random
occupancy for both.

    python benchmarks/map_area.py [--particles 30] [--repeats 7] [--sides 20,40,80,160]
                                  [--no-full] [--json]

``--sides`` are map sides in metres (square maps); the full-grid step is skipped above
``--full-max-side`` (default 40 m: at 80 m it needs S x 2.6 M cells).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import filter as F
from jaxslam import window as W
from jaxslam.beams import beams_of
from jaxslam.laser_step import StepSpec
from jaxslam.runtime import retain_freed_memory
from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec, default_params

RES = 0.05
R_MAX = 8.0
N_BEAMS = 180
TILE = 32
INC = jnp.array([0.02, 0.0, 0.01], jnp.float32)  # a small odometry increment per step
ZERO = jnp.zeros((2,), jnp.float32)  # the filter's own (note) control: no move


def _scan(rng):
    """A scan of a room: 180 beams, ranges 1-7 m, 3 % no returns."""
    bearings = -math.pi / 2 + np.arange(N_BEAMS) * math.pi / N_BEAMS
    ranges = 4.0 + 3.0 * np.sin(np.arange(N_BEAMS) / 9.0) + rng.normal(0, 0.01, N_BEAMS)
    returned = rng.uniform(size=N_BEAMS) > 0.03
    scan = Scan(jnp.asarray(np.where(returned, ranges, 0.0), jnp.float32),
                jnp.asarray(bearings, jnp.float32), jnp.asarray(returned))
    return scan, beams_of(ranges, returned, R_MAX)


def _median_ms(fn, state, repeats):
    state = fn(jax.random.PRNGKey(0), state)
    jax.block_until_ready(state)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state = fn(jax.random.PRNGKey(i + 1), state)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--sides", default="20,40,80,160", help="map sides (m), comma-separated")
    ap.add_argument("--full-max-side", type=float, default=40.0)
    ap.add_argument("--no-full", action="store_true", help="skip the full-grid step")
    ap.add_argument("--refine-steps", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    retain_freed_memory()
    s = args.particles
    rng = np.random.default_rng(0)
    scan, beams = _scan(rng)
    params = default_params(sigma_r=0.05, sigma_b=0.01, clutter_rate=1.0, p_d=0.8,
                            motion_noise=(0.01, 0.005, 0.01, 0.001))
    sensor = SensorSpec(n_beams=N_BEAMS, r_max=R_MAX, fov=math.pi, max_clutter=0)
    ts = TILE * RES
    k = W.window_tiles(R_MAX, 1.0, ts)
    wspec = FilterSpec(grid=GridSpec(k * TILE, k * TILE, RES), sensor=sensor, n_particles=s,
                       refine_steps=args.refine_steps)
    rows = []
    for side in [float(v) for v in args.sides.split(",")]:
        n = max(math.ceil(side / ts), k)
        tiled = W.TiledSpec(step=StepSpec(wspec, search=(0.06, 0.01, 0.06, 0.03)), tile=TILE,
                            rows=n, cols=n, origin_x=-n * ts / 2, origin_y=-n * ts / 2)
        state = W.init_tiled(tiled, robot_pose=(0.3, -0.2, 0.4), prior_logodds=-2.2)
        # A random map in the window's neighbourhood, shared between particles (slot 1).
        occ = np.where(rng.uniform(size=(TILE, TILE)) < 0.05, 3.0, -2.0).astype(np.float32)
        pool = state.pool.at[1].set(jnp.asarray(occ))
        table = state.table.at[:, n // 2 - k:n // 2 + k, n // 2 - k:n // 2 + k].set(1)
        state = state._replace(pool=pool, table=table)
        step = W.make_windowed_step(tiled)

        def win(key, st, step=step):
            return step(key, st, INC, scan, beams, params)[0]

        row = {"side_m": side, "cells_per_particle": (n * TILE) ** 2,
               "window_cells": (k * TILE) ** 2,
               "windowed_ms": round(_median_ms(win, state, args.repeats), 2)}
        del state
        if not args.no_full and side <= args.full_max_side:
            full = FilterSpec(grid=tiled.map_grid, sensor=sensor, n_particles=s,
                              refine_steps=args.refine_steps)
            fstate = F.init_state(full, pose=(0.3, -0.2, 0.4))
            big = np.tile(occ, (n, n))
            fstate = fstate._replace(logodds=jnp.broadcast_to(jnp.asarray(big), (s,) + big.shape)
                                     + 0.0)
            filt = F.make_filter(full)

            def fullstep(key, st, filt=filt):
                return filt.step(key, st, ZERO, scan, params)[0]

            row["filter_step_ms"] = round(_median_ms(fullstep, fstate, args.repeats), 2)
            del fstate
        rows.append(row)
    if args.json:
        print(json.dumps({"particles": s, "refine_steps": args.refine_steps, "rows": rows}))
        return 0
    print(f"S = {s}, window {k * TILE} x {k * TILE} cells ({k * ts:.1f} m), 0.05 m cells, "
          f"R_max {R_MAX} m, median of {args.repeats} steps after the first")
    print(f"{'map side (m)':>12} {'cells/particle':>15} {'windowed (ms)':>14} "
          f"{'filter.step (ms)':>17}")
    for r in rows:
        full = f"{r['filter_step_ms']:.1f}" if "filter_step_ms" in r else "-"
        print(f"{r['side_m']:>12.0f} {r['cells_per_particle']:>15,} {r['windowed_ms']:>14.1f} "
              f"{full:>17}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
