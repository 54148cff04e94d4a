"""Where one mission's time goes: its parts timed inside a real mission (issue 17, item 5).

Runs ``experiments.mission.loop.Mission`` on a built-in scenario and wraps its parts with
timers (JAX results waited for with ``block_until_ready``, so each part's time is its own):
the filter step, the map estimate and entropy, the frontiers after each step, the simulated
scan, and per decision the candidates (frontiers, A*, re-visits) and the planner (for the
Rényi planner, its reward). The first scan is processed, and the filter step compiled, while
the mission is built, so it falls in "the rest"; the first decision compiles the reward and
is counted in the planner's part. The table says how many calls each part had and the
minor page faults each part took (``getrusage``; memory faulted in afresh, which
``jaxslam.runtime.retain_freed_memory`` exists to avoid).
There is no NumPy reference of a whole mission; ``benchmarks/filter_step.py`` has the
filter step's.

    python benchmarks/mission_time.py [--scenario paper-office] [--seed 0] [--max-steps 400]
        [--planner renyi] [--json]
"""

from __future__ import annotations

import argparse
import collections
import json
import resource
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-office")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--planner", default="renyi")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import jax

    from experiments.compilation import enable_compilation_cache
    from experiments.mission import MissionConfig
    from experiments.mission import loop as mission_loop

    enable_compilation_cache()
    total = collections.defaultdict(float)
    calls = collections.Counter()
    faults = collections.Counter()

    def minor_faults():
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt

    def timed(name, fn, block=False):
        def wrapper(*a, **k):
            f, t = minor_faults(), time.perf_counter()
            out = fn(*a, **k)
            if block:
                jax.block_until_ready(out)
            total[name] += time.perf_counter() - t
            faults[name] += minor_faults() - f
            calls[name] += 1
            return out
        return wrapper

    # Module-level names the mission calls, wrapped for this process only.
    mission_loop.find_frontiers = timed("frontiers after each step", mission_loop.find_frontiers)
    mission_loop.plan_with_fallback = timed("decision: candidates",
                                            mission_loop.plan_with_fallback)
    cfg = MissionConfig(scenario=args.scenario, seed=args.seed, max_steps=args.max_steps,
                        planner=args.planner, decision_figures=0)
    f0, t0 = minor_faults(), time.perf_counter()
    mission = mission_loop.Mission(cfg)
    mission.world.simulate_scan = timed("simulated scan", mission.world.simulate_scan)
    mission._step = timed("filter step", mission._step, block=True)
    mission._summary = timed("map estimate and entropy", mission._summary, block=True)
    mission.planner = timed("decision: planner (reward)", mission.planner)
    mission.run()
    wall = time.perf_counter() - t0
    all_faults = minor_faults() - f0
    rows = [dict(part=k, seconds=total[k], calls=calls[k], ms_per_call=1e3 * total[k] / calls[k],
                 share=total[k] / wall, faults_per_call=faults[k] / calls[k])
            for k in sorted(total, key=total.get, reverse=True)]
    rest = wall - sum(total.values())
    print(f"{args.scenario} seed {args.seed}, {args.planner}: {mission.t} steps, "
          f"{len(mission.decisions)} decisions, {wall:.1f} s (building the mission, with the "
          f"first scan and its compilation, included); {all_faults} minor page faults")
    print(f"{'part':30s} {'seconds':>8s} {'calls':>6s} {'ms per call':>12s} {'share':>6s} "
          f"{'faults per call':>16s}")
    for r in rows:
        print(f"{r['part']:30s} {r['seconds']:8.2f} {r['calls']:6d} {r['ms_per_call']:12.2f} "
              f"{100 * r['share']:5.1f}% {r['faults_per_call']:16.0f}")
    print(f"{'the rest (bookkeeping, set-up)':30s} {rest:8.2f} {'':6s} {'':12s} "
          f"{100 * rest / wall:5.1f}%")
    if args.json:
        print(json.dumps(dict(scenario=args.scenario, seed=args.seed, steps=mission.t,
                              decisions=len(mission.decisions), wall_s=wall,
                              minor_faults=all_faults, rows=rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
