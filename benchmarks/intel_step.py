"""The recorded-log step's time on a real log, this checkout beside an earlier revision.

Maps a recorded log (e.g. the Intel Research Lab log; ``--scans``: only its first scans) with
the default :class:`~experiments.recorded.options.MapOptions` and times every integrated scan's
step (the windowed filter step and the host work around it, as ``jaxslam map`` runs it):
the median wall and CPU milliseconds per step after the first (compiling) one, and the 10th
percentile of the wall times (on a machine shared with other work, the steps that ran
undisturbed). CPU time counts every thread, XLA's idle workers spinning between steps too. With
``--baseline REV`` the same is measured on a ``git archive`` of ``REV``, each side in its own
process, alternating ``--repeats`` times, so that the two share the machine's load; the table
gives each side's median over the repeats and their ratio. The relations error (``--relations``)
shows whether the two compute the same.

    python benchmarks/intel_step.py --log intel.log.xz [--relations intel.relations]
        [--scans N] [--baseline REV] [--repeats 1] [--profile] [--json]

The map's size follows the odometry of the scans mapped: the first 2,500 of Intel's scans map
a smaller building than the whole log, and the step's cost on the whole map differs (docs/
decisions.md, "Recorded logs").

``--profile`` also prints, for this checkout, where the step's time goes: the compiled
program's operations (``jax.profiler``), summed over 20 steps and sorted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _measure(log_path: str, scans: int | None, relations: str | None, profile: bool) -> dict:
    """Map the first ``scans`` scans here (this process's ``experiments``); the timings."""
    from jaxslam.runtime import retain_freed_memory

    retain_freed_memory()
    from experiments.recorded import read_log
    from experiments.recorded.run import map_log

    try:
        from experiments.recorded.options import MapOptions
    except ImportError:  # revisions before the options were declared in their own module
        from experiments.recorded.run import MapOptions

    log = read_log(log_path)
    wall, cpu = [], []

    def progress(_):
        wall.append(time.perf_counter())
        cpu.append(time.process_time())

    res = map_log(log, MapOptions(max_scans=scans), progress=progress)
    dw, dc = np.diff(wall)[1:], np.diff(cpu)[1:]  # after the first (compiling) step
    out = {"steps": len(wall), "first_step_s": round(res.first_step_s, 2),
           "wall_s": round(res.wall_time_s, 1),
           "wall_ms_median": round(1000 * float(np.median(dw)), 2),
           "wall_ms_p10": round(1000 * float(np.percentile(dw, 10)), 2),
           "cpu_ms_median": round(1000 * float(np.median(dc)), 2),
           "wall_ms_mean": round(1000 * float(np.mean(dw)), 2),
           "load": round(os.getloadavg()[0], 2)}
    if relations is not None:
        from experiments.evaluation.relations import evaluate, read_relations

        s, _ = evaluate(read_relations(relations), res.log.times, res.robot_poses,
                        allow_unmatched=True)
        out["trans_mean_m"] = s["trans_mean_m"]
        out["rot_mean_deg"] = s["rot_mean_deg"]
    if profile:
        out["profile"] = _profile(log, MapOptions(max_scans=scans))
    return out


def _profile(log, opts, steps: int = 20) -> list:
    """The step's compiled operations by time: ``[(ms per step, name, op_name)]``."""
    import collections
    import glob

    import jax
    import jax.numpy as jnp

    from experiments.recorded import run as R
    from experiments.recorded.log import relative_odometry
    from jaxslam import window as W
    from jaxslam.beams import Beams
    from jaxslam.spec import Scan, default_params

    r_max = float(min(opts.r_max, log.max_range))
    params = default_params(p_d=opts.p_d, clutter_rate=opts.clutter_rate, sigma_r=opts.sigma_r,
                            sigma_b=opts.sigma_b, motion_noise=tuple(opts.alphas),
                            logodds_clamp=opts.logodds_clamp,
                            resample_threshold=opts.resample_threshold)
    spec = R._specs(log, opts, r_max)
    chosen = R.select_scans(log, opts.linear_update, opts.angular_update)[:steps + 1]
    ranges, bearings, mask, reach, blockable = R.scan_arrays(log, chosen, r_max)
    incs = np.zeros((len(chosen), 3), np.float32)
    incs[1:] = relative_odometry(log.odom[chosen[:-1]], log.odom[chosen[1:]])
    state = W.init_tiled(spec, robot_pose=log.odom[0], prior_logodds=-2.2)
    step = W.make_windowed_step(spec)
    keys = jax.random.split(jax.random.PRNGKey(0), len(chosen))

    def one(i, st):
        scan = Scan(jnp.asarray(ranges[i]), jnp.asarray(bearings[i]), jnp.asarray(mask[i]))
        st, _ = step(keys[i], st, jnp.asarray(incs[i]), scan,
                     Beams(jnp.asarray(reach[i]), jnp.asarray(blockable[i])), params)
        return jax.block_until_ready(st)

    state = one(0, state)
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        for i in range(1, len(chosen)):
            state = one(i, state)
        jax.profiler.stop_trace()
        f = max(glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True))
        data = jax.profiler.ProfileData.from_file(f)
    total = collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            if line.name == "python":
                continue
            for ev in line.events:
                if "ThunkExecutor" not in ev.name:
                    total[ev.name] += ev.duration_ns
    n = len(chosen) - 1
    return [(round(v / 1e6 / n, 2), k) for k, v in total.most_common(25)]


def _child(args) -> None:
    print(json.dumps(_measure(args.log, args.scans, args.relations, args.profile)))


def _run(tree: Path, args, profile: bool = False) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--log", args.log]
    if args.scans is not None:
        cmd += ["--scans", str(args.scans)]
    if args.relations:
        cmd += ["--relations", args.relations]
    if profile:
        cmd.append("--profile")
    env = dict(os.environ, PYTHONPATH=str(tree), JAX_ENABLE_COMPILATION_CACHE="false")
    out = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", required=True, help="a recorded log (e.g. intel.log.xz)")
    ap.add_argument("--relations", default=None, help="ground-truth relations of the log")
    ap.add_argument("--scans", type=int, default=None, help="map only the first N scans")
    ap.add_argument("--baseline", default=None, help="a git revision to measure beside")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.log = str(Path(args.log).resolve())
    if args.relations:
        args.relations = str(Path(args.relations).resolve())
    if args.child:
        _child(args)
        return 0
    sides = {"this checkout": ROOT}
    with tempfile.TemporaryDirectory() as tmp:
        if args.baseline:
            base = Path(tmp) / "baseline"
            base.mkdir()
            archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline],
                                     capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
            sides = {f"baseline {args.baseline}": base, **sides}
        runs = {name: [] for name in sides}
        for r in range(args.repeats):
            for name, tree in sides.items():
                runs[name].append(_run(tree, args, profile=args.profile and r == 0
                                       and tree == ROOT))
    rows = []
    for name, rs in runs.items():
        row = {"side": name, "steps": rs[0]["steps"],
               "wall_ms_median": float(np.median([r["wall_ms_median"] for r in rs])),
               "wall_ms_p10": float(np.median([r["wall_ms_p10"] for r in rs])),
               "cpu_ms_median": float(np.median([r["cpu_ms_median"] for r in rs])),
               "first_step_s": float(np.median([r["first_step_s"] for r in rs])),
               "wall_s": float(np.median([r["wall_s"] for r in rs])),
               "load": [r["load"] for r in rs]}
        for k in ("trans_mean_m", "rot_mean_deg"):
            if k in rs[0]:
                row[k] = rs[0][k]
        rows.append(row)
    if args.json:
        print(json.dumps({"scans": args.scans, "rows": rows}))
        return 0
    what = "every scan" if args.scans is None else f"the first {args.scans} scans"
    print(f"{what} of {Path(args.log).name}, default MapOptions; median ms per step after the "
          f"first, median of {args.repeats} run(s), each in its own process; total: the "
          f"filter's wall time (s)")
    print(f"{'':24s} {'steps':>5s} {'wall ms':>8s} {'p10 ms':>8s} {'CPU ms':>8s} {'first s':>8s} "
          f"{'total s':>8s} {'trans m':>8s} {'rot deg':>8s}  load")
    for row in rows:
        print(f"{row['side']:24s} {row['steps']:5d} {row['wall_ms_median']:8.1f} "
              f"{row['wall_ms_p10']:8.1f} "
              f"{row['cpu_ms_median']:8.1f} {row['first_step_s']:8.1f} {row['wall_s']:8.1f} "
              f"{row.get('trans_mean_m', float('nan')):8.4f} "
              f"{row.get('rot_mean_deg', float('nan')):8.3f}  {row['load']}")
    if len(rows) == 2:
        a, b = rows[0], rows[1]
        print(f"ratio (this / baseline): wall {b['wall_ms_median'] / a['wall_ms_median']:.2f}, "
              f"p10 {b['wall_ms_p10'] / a['wall_ms_p10']:.2f}, "
              f"CPU {b['cpu_ms_median'] / a['cpu_ms_median']:.2f}")
    for name, rs in runs.items():
        if "profile" in rs[0]:
            print(f"\n{name}: the step's operations, ms per step (summed over threads)")
            for ms, op in rs[0]["profile"]:
                print(f"  {ms:7.2f}  {op}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
