"""Missions per hour of a batch, and where one mission's time goes.

Batch mode: the same missions (``--runs`` seeds of ``--scenario``, ``--max-steps``) through the
batch engine (:func:`experiments.batch.engine.run_tasks`, the mission task of ``jaxslam mc``)
in each ``--modes`` configuration, one after the other, ``--repeats`` times in turn (the
machine's speed drifts, so modes are compared within a round):

* ``pin``: a local cluster of ``--workers`` processes, each pinned to a core of its own
  (the engine's default);
* ``nopin``: the same cluster without the pinning (each worker's XLA sizes its thread pool
  to every core of the machine);
* ``inproc``: one worker thread in this process (``workers=1``'s path; ``--workers`` unused).

Each mode's wall time includes starting and stopping its cluster. Per mode it reports the wall
time, missions per hour, and the missions' mean ``wall_time_s`` / ``filter_time_s`` /
``decision_time_s`` (from their metrics) with the threads each worker process had.

    python benchmarks/batch_throughput.py --scenario paper-office --runs 4 --max-steps 100 \\
        --workers 2 --modes pin nopin [--repeats 2] [--json]

Profile mode (``--profile``): one mission in this process under ``cProfile`` after a first,
compiling, mission of the same configuration; the time of the mission's parts (the filter
step and its map summary, the simulated scan, frontier extraction, the coverage bookkeeping,
the decisions and within them candidate planning and the planner's scoring, the safety test)
as cumulative seconds of the functions that do them, and the project's ``--top`` functions by
cumulative time (cProfile's overhead inflates Python-heavy host code, not the compiled calls):

    python benchmarks/batch_throughput.py --profile --scenario paper-office --max-steps 150
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

# (label, function name, a part of the file it lives in): looked up in the profile.
PARTS = (
    ("mission total", "run", "mission"),
    ("filter step + summary + frontiers (filter_time_s)", "_filter_step", "mission"),
    ("  simulated scan", "simulate_scan", "world"),
    ("  frontier extraction", "find_frontiers", "frontiers"),
    ("coverage bookkeeping (metrics only)", "map_to_world", "metrics"),
    ("decisions (decision_time_s)", "decide", "mission"),
    ("  candidate planning", "plan_with_fallback", "candidates"),
    ("  planner scoring: renyi (the reward)", "renyi", "planners"),
    ("safety test of each control on the scan", "scan_threats", "paths"),
)
PROJECT = ("/jaxslam/", "/planning/", "/experiments/")


def _mission_task(config_dict: dict) -> dict:
    """Worker side: run one mission (files discarded); its metrics and the process's threads."""
    from experiments.batch.montecarlo import run_mission_files

    files = run_mission_files(config_dict)
    m = json.loads(files["metrics.json"])
    n_threads = len(os.listdir("/proc/self/task")) if os.path.isdir("/proc/self/task") else 0
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    return dict(wall_time_s=m["wall_time_s"], filter_time_s=m["filter_time_s"],
                decision_time_s=m["decision_time_s"], steps=m["steps"], pid=os.getpid(),
                threads=n_threads, cores=cores)


def _configs(args):
    from experiments.batch.montecarlo import mc_runs
    from experiments.mission import MissionConfig

    base = MissionConfig(scenario=args.scenario, seed=args.seed, max_steps=args.max_steps,
                         figures=False)
    return [r.config for r in mc_runs(base, args.runs)]


def run_mode(mode: str, configs, workers: int) -> dict:
    from experiments.batch.engine import Task, run_tasks

    tasks = [Task(f"run_{i:03d}", (c.to_dict(),), f"seed {c.seed}")
             for i, c in enumerate(configs)]
    kw = dict(workers=1) if mode == "inproc" else dict(workers=workers,
                                                       pin_cores=(mode == "pin"))
    t0 = time.perf_counter()
    out = run_tasks(_mission_task, tasks, progress=False, **kw)
    wall = time.perf_counter() - t0
    if out.failures:
        raise RuntimeError("; ".join(f.line() for f in out.failures))
    rs = list(out.results.values())
    per_worker = {}
    for r in rs:
        per_worker[r["pid"]] = dict(threads=r["threads"], cores=r["cores"])
    return dict(mode=mode, wall_s=wall, missions_per_hour=3600.0 * len(rs) / wall,
                mission_wall_s=statistics.mean(r["wall_time_s"] for r in rs),
                filter_s=statistics.mean(r["filter_time_s"] for r in rs),
                decision_s=statistics.mean(r["decision_time_s"] for r in rs),
                steps=statistics.mean(r["steps"] for r in rs),
                workers=list(per_worker.values()))


def profile(args) -> dict:
    import cProfile
    import pstats

    from experiments.mission import MissionConfig, enable_compilation_cache, run_mission

    enable_compilation_cache()
    cfg = MissionConfig(scenario=args.scenario, seed=args.seed, max_steps=args.max_steps,
                        figures=False)
    t0 = time.perf_counter()
    run_mission(cfg)  # compiles (or loads the compilation cache)
    cold = time.perf_counter() - t0
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    res = run_mission(cfg)
    prof.disable()
    warm = time.perf_counter() - t0
    st = pstats.Stats(prof)
    found = {}
    for label, func, where in PARTS:
        best = None
        for (filename, _, name), row in st.stats.items():
            if name == func and where in filename.replace("\\", "/"):
                cum = row[3]
                if best is None or cum > best:
                    best = cum
        found[label] = best
    total = found["mission total"]
    if total is not None:
        found["rest (loop, control, true robot, bookkeeping)"] = total - sum(
            found[k] or 0.0 for k in ("filter step + summary + frontiers (filter_time_s)",
                                      "decisions (decision_time_s)"))
    top = sorted(((row[3], f"{os.path.basename(fn)}:{line} {name}")
                  for (fn, line, name), row in st.stats.items()
                  if any(p in fn.replace("\\", "/") for p in PROJECT)), reverse=True)
    m = res.metrics
    return dict(cold_s=cold, warm_s=warm, steps=m["steps"], decisions=m["decisions"],
                filter_time_s=m["filter_time_s"], decision_time_s=m["decision_time_s"],
                parts=found, top=[(name, cum) for cum, name in top[:args.top]])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-office")
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--modes", nargs="+", choices=("pin", "nopin", "inproc"),
                    default=["pin", "nopin"])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--profile", action="store_true", help="profile one mission instead")
    ap.add_argument("--top", type=int, default=20, help="functions listed by --profile")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.profile:
        r = profile(args)
        if args.json:
            print(json.dumps(r))
            return 0
        print(f"one mission ({args.scenario}, seed {args.seed}, {r['steps']} steps, "
              f"{r['decisions']} decisions): {r['cold_s']:.1f} s with compilation, "
              f"{r['warm_s']:.1f} s profiled after it")
        for label, s in r["parts"].items():
            txt = "not found" if s is None else (f"{s:7.2f} s  {1000 * s / r['steps']:6.1f} "
                                                f"ms/step")
            print(f"  {label:<52} {txt}")
        print(f"the project's {len(r['top'])} functions of largest cumulative time:")
        for name, cum in r["top"]:
            print(f"  {cum:7.2f} s  {name}")
        return 0
    configs = _configs(args)
    rounds = []
    for rep in range(args.repeats):
        for mode in args.modes:
            r = run_mode(mode, configs, args.workers)
            r["round"] = rep
            rounds.append(r)
            if not args.json:
                threads = ", ".join(f"{w['threads']} threads on cores {w['cores']}"
                                    for w in r["workers"])
                print(f"round {rep} {mode:>6}: {r['wall_s']:6.1f} s for {len(configs)} "
                      f"missions = {r['missions_per_hour']:5.0f} /h; per mission "
                      f"{r['mission_wall_s']:.1f} s (filter {r['filter_s']:.1f}, decisions "
                      f"{r['decision_s']:.1f}), {r['steps']:.0f} steps; workers: {threads}",
                      flush=True)
    if args.json:
        print(json.dumps(rounds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
