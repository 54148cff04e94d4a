"""Missions in lockstep: is one process stepping M missions' filters as one vmapped call faster
than M processes stepping one each (issue 17, item 5)?

The missions' filter (``MissionConfig``'s defaults: GMapping's proposal, 3 Newton steps, eq. 4
tempered by 15, S = 40) on the paper-office route of ``benchmarks/filter_step.py``. Each configuration runs in its own
child process(es), warms up and compiles, then times ``--repeats`` steps (median):

* ``separate, 1 core``: one process, one mission, pinned to one core;
* ``separate, N cores``: N such processes at once, one pinned to each core (a batch's layout:
  ``jaxslam mc --workers N``);
* ``lockstep M, N cores``: one process, M missions stacked on a leading axis and the step
  ``vmap``-ped over it, free to use N cores (XLA's own threads);
* ``lockstep M, 1 core``: the same pinned to one core;
* ``one filter of M S particles, N cores``: the bound a hand-batched lockstep step could reach
  (all missions' particles in one filter's arrays, no ``vmap`` over missions), counted as M
  mission-steps per call.

Throughput is mission-steps per second (missions stepped per call over the median call
time); the last column is its ratio to ``separate, N cores``. The NumPy float64 reference
(``benchmarks/filter_step.py``'s plain step, one mission, one core) is the first row.

    python benchmarks/lockstep.py [--missions 2] [--cores 2] [--repeats 20] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def child(missions: int, repeats: int, particles: int = 40) -> dict:
    """Time the (vmapped when ``missions > 1``) missions' filter step; median ms per call."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    sys.path.insert(0, HERE)
    from filter_step import _setup

    from experiments.mission import MissionConfig
    from jaxslam import filter as F
    from jaxslam.runtime import retain_freed_memory
    from jaxslam.spec import Scan

    retain_freed_memory()
    log, spec = _setup(particles)
    # The missions' filter, from their configuration (the mission defaults, on the route's grid).
    cfg = dataclasses.replace(MissionConfig(), particles=particles)
    spec, params = cfg.filter_spec(spec.grid), cfg.params()
    ctrl = np.concatenate([np.zeros((1, 2)), log.controls]).astype(np.float32)
    scans = [np.asarray(a) for a in log.scans]

    def one(key, state, u, z):
        return F.step(key, state, u, z, params, spec)

    if missions == 1:
        stepper = jax.jit(one, donate_argnums=(1,))
    else:
        stepper = jax.jit(jax.vmap(one, in_axes=(0, 0, None, None)), donate_argnums=(1,))
    state = F.init_state(spec)
    if missions > 1:
        state = jax.tree.map(lambda a: jnp.broadcast_to(a, (missions,) + a.shape).copy(), state)

    def keys(k):
        base = jax.random.PRNGKey(k)
        return base if missions == 1 else jax.random.split(base, missions)

    warm, n = 10, log.n_steps
    t0 = time.perf_counter()
    for k in range(warm):
        z = Scan(*[jnp.asarray(a[k]) for a in scans])
        state, _ = stepper(keys(k), state, jnp.asarray(ctrl[k]), z)
        jax.block_until_ready(state)
        if k == 0:
            compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        k = warm + r % (n - warm)
        z = Scan(*[jnp.asarray(a[k]) for a in scans])
        u = jnp.asarray(ctrl[k])
        jax.block_until_ready(z)
        t = time.perf_counter()
        state, _ = stepper(keys(1000 + r), state, u, z)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t)
    return dict(missions=missions, median_ms=1000 * float(np.median(times)),
                compile_s=compile_s, repeats=repeats)


def numpy_child(repeats: int) -> dict:
    """The NumPy reference step of ``benchmarks/filter_step.py`` (one mission), median ms."""
    sys.path.insert(0, HERE)
    from filter_step import _setup, numpy_inputs, numpy_step

    log, spec = _setup(40)
    pd, grid = numpy_inputs(log.sensor.params(), spec)
    g = spec.grid
    s = spec.n_particles
    lw = np.full(s, -np.log(s))
    poses = np.zeros((s, 3))
    maps = np.zeros((s,) + g.shape)
    ctrl = np.concatenate([np.zeros((1, 2)), log.controls])
    scans = [np.asarray(a) for a in log.scans]
    rng = np.random.default_rng(0)
    times = []
    for k in range(repeats):
        t = time.perf_counter()
        lw, poses, maps, _ = numpy_step(rng, lw, poses, maps, ctrl[k], scans[0][k].astype(
            np.float64), scans[1][k].astype(np.float64), scans[2][k], pd, grid,
            spec.sensor.n_vis_bins, gate=spec.gate_cells, footprint=spec.footprint_bins,
            update_slack=spec.update_vis_slack)
        times.append(time.perf_counter() - t)
    return dict(missions=1, median_ms=1000 * float(np.median(times)), compile_s=0.0,
                repeats=repeats)


def _launch(args: list[str], cores: list[int] | None) -> subprocess.Popen:
    def pin():
        if cores is not None:
            os.sched_setaffinity(0, cores)

    return subprocess.Popen([sys.executable, os.path.abspath(__file__)] + args,
                            stdout=subprocess.PIPE, text=True, preexec_fn=pin)


def _result(proc: subprocess.Popen) -> dict:
    out, _ = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"a child failed (exit {proc.returncode})")
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--missions", type=int, default=2, help="M, missions in lockstep")
    ap.add_argument("--cores", type=int, default=2, help="N, cores used (0 .. N-1)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--numpy-repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-particles", type=int, default=40, help=argparse.SUPPRESS)
    ap.add_argument("--numpy-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.numpy_child:
        print(json.dumps(numpy_child(args.numpy_repeats)))
        return 0
    if args.child is not None:
        print(json.dumps(child(args.child, args.repeats, args.child_particles)))
        return 0
    if args.missions < 2 or args.cores < 1:
        ap.error("--missions must be >= 2 and --cores >= 1")
    available = sorted(os.sched_getaffinity(0))
    if len(available) < args.cores:
        ap.error(f"--cores {args.cores}: only {len(available)} cores available")
    cores = available[:args.cores]
    rep = ["--repeats", str(args.repeats)]
    rows = []
    r = _result(_launch(["--numpy-child", "--numpy-repeats", str(args.numpy_repeats)],
                        cores[:1]))
    rows.append(("NumPy float64 plain step, 1 core", r))
    rows.append(("separate, 1 core", _result(_launch(["--child", "1"] + rep, cores[:1]))))
    procs = [_launch(["--child", "1"] + rep, [c]) for c in cores]
    res = [_result(p) for p in procs]
    # N processes at once: N mission-steps per (the slowest one's) median call.
    rows.append((f"separate, {len(cores)} cores",
                 dict(missions=len(cores), median_ms=max(x["median_ms"] for x in res),
                      compile_s=max(x["compile_s"] for x in res), repeats=args.repeats)))
    m = str(args.missions)
    rows.append((f"lockstep {m}, {len(cores)} cores",
                 _result(_launch(["--child", m] + rep, cores))))
    rows.append((f"lockstep {m}, 1 core", _result(_launch(["--child", m] + rep, cores[:1]))))
    big = _result(_launch(["--child", "1", "--child-particles", str(40 * args.missions)] + rep,
                          cores))
    rows.append((f"one filter of {m} x 40 particles, {len(cores)} cores",
                 dict(big, missions=args.missions)))
    ref = rows[2][1]["missions"] / rows[2][1]["median_ms"]
    table = []
    print(f"missions' filter step (gmapping, 3 Newton steps, T = 15, S = 40), paper-office; "
          f"median of {args.repeats} after compile; throughput = mission-steps per second")
    print(f"{'configuration':36s} {'ms per call':>11s} {'missions':>8s} {'compile s':>9s} "
          f"{'steps/s':>8s} {'vs separate':>11s}")
    for name, r in rows:
        thr = 1000.0 * r["missions"] / r["median_ms"]
        table.append(dict(name=name, **r, throughput=thr, ratio=thr / (1000.0 * ref)))
        print(f"{name:36s} {r['median_ms']:11.1f} {r['missions']:8d} {r['compile_s']:9.1f} "
              f"{thr:8.2f} {thr / (1000.0 * ref):10.2f}x")
    if args.json:
        print(json.dumps(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
