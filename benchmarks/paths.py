"""Speed of the shortest-path search and of a whole planning decision on 500 x 500 grids.

Measures, as the median of repeats after one warm-up call:

* ``full``: :func:`planning.paths.shortest_paths` (edge weights + SciPy Dijkstra) from one
  start to every reachable cell;
* ``goals``: the goal-bounded search the planner runs, from the same start to the destinations
  of the decision on that map (connected components, then Dijkstra up to the farthest
  destination's cost), with a check that its costs equal the full search's at every
  destination;
* ``decision``: :func:`planning.candidates.plan_candidates` (classes, frontiers, thinning,
  search, destinations, string pulling, controls, padding);
* beside them, once, a plain ``heapq`` Dijkstra in Python/NumPy over the same grid (the
  reference the tests compare costs against), and a check that its costs agree.

Maps: ``open`` (every cell traversable, the worst case for a full search) and ``rooms`` (a
10 x 10 a.u. house at 0.02 a.u. per cell, half explored, robot radius 0.15).

Usage: ``python benchmarks/paths.py [--repeats N] [--json]``; ``--json`` prints one JSON object
on the last line.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import statistics
import time

import numpy as np

from jaxslam.spec import GridSpec
from planning.candidates import plan_candidates
from planning.cells import classify
from planning.paths import shortest_paths, traversable_space
from planning.settings import PlannerSettings


def rooms_map(n=500):
    """A house of 3 x 3 rooms with doors, the right third unexplored."""
    p = np.full((n, n), 0.12)
    wall = 0.99
    p[:4, :] = p[-4:, :] = p[:, :4] = p[:, -4:] = wall
    for k in (n // 3, 2 * n // 3):
        p[k - 2 : k + 2, :] = wall
        p[:, k - 2 : k + 2] = wall
    for a in (n // 6, n // 2, 5 * n // 6):  # doors 40 cells wide
        for k in (n // 3, 2 * n // 3):
            p[k - 2 : k + 2, a - 20 : a + 20] = 0.12
            p[a - 20 : a + 20, k - 2 : k + 2] = 0.12
    p[:, 2 * n // 3 + 2 :] = 0.5
    return p


def heapq_costs(trav, start):
    h, w = trav.shape
    dist = np.full(h * w, np.inf)
    flat = trav.reshape(-1)
    s = start[0] * w + start[1]
    dist[s] = 0.0
    heap = [(0.0, s)]
    sq2 = math.sqrt(2.0)
    nbrs = [
        (-1, -1, sq2),
        (-1, 0, 1.0),
        (-1, 1, sq2),
        (0, -1, 1.0),
        (0, 1, 1.0),
        (1, -1, sq2),
        (1, 0, 1.0),
        (1, 1, sq2),
    ]
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        i, j = divmod(u, w)
        for a, b, c in nbrs:
            x, y = i + a, j + b
            if 0 <= x < h and 0 <= y < w:
                v = x * w + y
                if flat[v] and d + c < dist[v]:
                    dist[v] = d + c
                    heapq.heappush(heap, (d + c, v))
    return dist.reshape(h, w)


def median_ms(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    settings = PlannerSettings()
    spec = GridSpec(height=500, width=500, resolution=0.02, origin_x=0.0, origin_y=0.0)
    start = (250, 250)
    pose = np.array([(start[1] + 0.5) * 0.02, (start[0] + 0.5) * 0.02, 0.0])
    results = {}
    rows = []
    for name in ("open", "rooms"):
        if name == "open":
            prob = np.full(spec.shape, 0.12)
            prob[:, -150:] = 0.5
            trav = np.ones(spec.shape, bool)
        else:
            prob = rooms_map()
            trav, _ = traversable_space(
                classify(prob, settings), start, settings.robot_radius, spec.resolution
            )
        search = median_ms(lambda t=trav: shortest_paths(t, start), args.repeats)
        cand = plan_candidates(prob, spec, pose, None, settings)
        col, row = spec.world_to_cell(*cand.destinations.T)
        dests = np.rint(np.stack([row, col], axis=1)).astype(np.int64)
        bounded = median_ms(lambda t=trav, g=dests: shortest_paths(t, start, goals=g),
                            args.repeats)
        decision = median_ms(
            lambda p=prob: plan_candidates(p, spec, pose, None, settings), max(3, args.repeats // 3)
        )
        t = time.perf_counter()
        ref = heapq_costs(trav, start)
        ref_ms = 1e3 * (time.perf_counter() - t)
        got = shortest_paths(trav, start).cost
        agree = bool(np.allclose(got, ref, rtol=1e-12, atol=1e-9))
        part = shortest_paths(trav, start, goals=dests).cost[dests[:, 0], dests[:, 1]]
        agree &= bool(np.allclose(part, ref[dests[:, 0], dests[:, 1]], rtol=1e-12, atol=1e-9))
        searched = int(np.isfinite(shortest_paths(trav, start, goals=dests).cost).sum())
        reached = int(np.isfinite(got).sum())
        results[name] = {
            "search_ms": search,
            "goal_search_ms": bounded,
            "destinations": len(dests),
            "goal_search_cells": searched,
            "decision_ms": decision,
            "heapq_ms": ref_ms,
            "reached_cells": reached,
            "costs_agree": agree,
        }
        rows.append((name, reached, search, len(dests), searched, bounded, decision, ref_ms,
                     agree))
    print(
        f"{'map':6s} {'reached':>8s} {'full ms':>8s} {'dests':>6s} {'searched':>9s} "
        f"{'goals ms':>9s} {'decision ms':>12s} {'heapq ms':>9s} {'agree':>6s}"
    )
    for name, reached, search, nd, searched, bounded, decision, ref_ms, agree in rows:
        print(f"{name:6s} {reached:8d} {search:8.1f} {nd:6d} {searched:9d} {bounded:9.1f} "
              f"{decision:12.1f} {ref_ms:9.0f} {agree!s:>6s}")
    if args.json:
        print(json.dumps({"grid": [500, 500], "repeats": args.repeats, **results}))


if __name__ == "__main__":
    main()
