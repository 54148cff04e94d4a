"""How long one simulated scan takes: the vectorised grid traversal against a per-beam loop.

    python benchmarks/sensor_scan.py [--scenario paper-office] [--repeats 50] [--json]

Times :meth:`experiments.sim.world.World.simulate_scan` (450 beams, DDA vectorised across beams,
plus noise and clutter) at several free poses of a scenario, and beside it a plain NumPy/Python
reference that walks each beam on its own (the same traversal, one beam at a time). Prints a
table of medians (ms per scan) and, with ``--json``, one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np

from experiments.sim.scenarios import load_scenario
from experiments.sim.world import SensorConfig


def per_beam_reference(world, pose, bearings, r_max):
    """First occupied cell of each beam, one beam at a time (scalar Amanatides-Woo)."""
    res = world.resolution
    h, w = world.shape
    out = []
    gx = (pose[0] - world.origin_x) / res
    gy = (pose[1] - world.origin_y) / res
    for b in bearings:
        dx, dy = math.cos(pose[2] + b), math.sin(pose[2] + b)
        col, row = math.floor(gx), math.floor(gy)
        sc, sr = (1 if dx > 0 else -1), (1 if dy > 0 else -1)
        ix = 1 / abs(dx) if dx else math.inf
        iy = 1 / abs(dy) if dy else math.inf
        tx = ((1 - (gx - col)) if dx > 0 else (gx - col)) * ix if dx else math.inf
        ty = ((1 - (gy - row)) if dy > 0 else (gy - row)) * iy if dy else math.inf
        t, hit = 0.0, None
        while 0 <= row < h and 0 <= col < w:
            if world.occupied[row, col]:
                hit = (row, col, t * res)
                break
            if t > r_max / res + math.sqrt(2.0):
                break
            if tx < ty:
                t, col, tx = tx, col + sc, tx + ix
            else:
                t, row, ty = ty, row + sr, ty + iy
        out.append(hit)
    return out


def _median_ms(fn, repeats):
    fn()  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-office")
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    sc = load_scenario(args.scenario)
    world = sc.world
    cfg = SensorConfig()
    beams = cfg.sensor_spec().beam_bearings()
    rng = np.random.default_rng(0)
    poses = [sc.start_pose]
    x0, x1, y0, y1 = world.extent
    while len(poses) < 5:
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        if world.is_free(x, y, 0.2):
            poses.append(np.array([x, y, rng.uniform(-math.pi, math.pi)]))
    rows = []
    for pose in poses:
        vec = _median_ms(lambda pose=pose: world.simulate_scan(rng, pose, cfg), args.repeats)
        trav = _median_ms(lambda pose=pose: world.first_hits(pose, beams, cfg.r_max), args.repeats)
        ref = _median_ms(lambda pose=pose: per_beam_reference(world, pose, beams, cfg.r_max),
                         max(3, args.repeats // 10))
        # Same cells from both traversals.
        hit, r, c, _ = world.first_hits(pose, beams, cfg.r_max)
        ref_hits = per_beam_reference(world, pose, beams, cfg.r_max)
        same = all((h and (rr, cc) == q[:2]) or (not h and q is None)
                   for h, rr, cc, q in zip(hit, r, c, ref_hits))
        rows.append(dict(pose=[round(float(v), 3) for v in pose], scan_ms=vec, traversal_ms=trav,
                         per_beam_loop_ms=ref, same_cells=bool(same)))
    print(f"scenario {args.scenario}: {world.shape[1]} x {world.shape[0]} cells, "
          f"{cfg.n_beams} beams, R_max {cfg.r_max}, median of {args.repeats} after warm-up")
    print(f"{'pose [x, y, phi]':<26} {'scan (ms)':>10} {'traversal':>10} {'per-beam loop':>14} "
          f"{'speed-up':>9} {'same':>5}")
    for row in rows:
        print(f"{row['pose']!s:<26} {row['scan_ms']:>10.2f} {row['traversal_ms']:>10.2f} "
              f"{row['per_beam_loop_ms']:>14.2f} "
              f"{row['per_beam_loop_ms'] / row['traversal_ms']:>8.1f}x {row['same_cells']!s:>5}")
    summary = dict(
        benchmark="sensor_scan", scenario=args.scenario, n_beams=cfg.n_beams,
        median_scan_ms=statistics.median(r["scan_ms"] for r in rows),
        median_traversal_ms=statistics.median(r["traversal_ms"] for r in rows),
        median_per_beam_loop_ms=statistics.median(r["per_beam_loop_ms"] for r in rows),
        all_same_cells=all(r["same_cells"] for r in rows), rows=rows)
    print(f"median scan {summary['median_scan_ms']:.2f} ms, per-beam loop "
          f"{summary['median_per_beam_loop_ms']:.2f} ms")
    if args.json:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
