"""``jaxslam sweep``: missions over a grid of Renyi orders alpha (and planners) x runs.

The grid and its outputs are :mod:`experiments.batch.sweep`'s: for the ``renyi`` planner every
``--alpha`` value gets ``--runs`` runs (folders ``renyi/alpha_<a>/run_<i>``); any other planner
in ``--planner`` does not use alpha and gets ``--runs`` runs once (``<planner>/run_<i>``), drawn
in the figure as a horizontal line. Run ``i`` has the same derived seed at every grid point.
Resumable, and on a local cluster, a running Dask scheduler or Slurm, like ``jaxslam mc``.
Writes ``sweep_runs.csv``, ``sweep_table.csv``, ``sweep_summary.json`` and ``sweep.png``.
"""

from __future__ import annotations

import math
from pathlib import Path

from experiments.batch.clusters import add_cluster_options, batch_scheduler
from experiments.batch.montecarlo import BatchFailed, report_failures
from experiments.batch.sweep import run_sweep, sweep_runs
from experiments.cli.explore import add_batch_options, add_mission_options, config_from_args
from experiments.errors import UserError
from planning.planners import PLANNERS

__all__ = ["register", "run", "sweep_runs"]

DEFAULT_ALPHAS = (0.25, 0.5, 1.0, 2.0)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep", help="missions over a grid of alpha (and planner) values (resumable)",
        description="Run --runs missions at every --alpha value (renyi) and for every other "
                    "--planner; write a summary table and a figure of each metric against "
                    "alpha. Rerunning skips finished runs.")
    add_mission_options(p, sweep=True)
    p.add_argument("--alpha", type=float, nargs="+", default=list(DEFAULT_ALPHAS),
                   help=f"Renyi orders, each >= 0 (default {' '.join(map(str, DEFAULT_ALPHAS))})")
    p.add_argument("--planner", nargs="+", default=["renyi"],
                   help=f"planners, from {', '.join(PLANNERS)} (default renyi)")
    add_batch_options(p, 10, "runs per grid point", "runs/sweep")
    add_cluster_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    for a in args.alpha:
        if not (math.isfinite(a) and a >= 0):
            raise UserError(f"--alpha values must be finite and >= 0, got {a:g}")
    if len(set(args.alpha)) != len(args.alpha):
        raise UserError("--alpha values must be distinct")
    for p in args.planner:
        if p not in PLANNERS:
            raise UserError(f"--planner: unknown planner {p!r}; known: {', '.join(PLANNERS)}")
    if len(set(args.planner)) != len(args.planner):
        raise UserError("--planner values must be distinct")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0 for a batch, got {args.seed}")
    base = config_from_args(args, alpha=float(args.alpha[0]), planner=args.planner[0])
    out = Path(args.out)
    with batch_scheduler(args) as scheduler:
        try:
            table, effect = run_sweep(base, args.alpha, args.planner, args.runs, out,
                                      workers=args.workers, scheduler=scheduler)
        except BatchFailed as exc:
            return report_failures(exc, out, "jaxslam sweep")
    print(f"{'planner':>12} {'alpha':>6} {'ended':>6} {'steps':>8} {'entropy':>8} "
          f"{'coverage':>9} {'pos err':>8} {'head err':>8}")
    for g in table:
        a = "-" if g["alpha"] is None else f"{g['alpha']:g}"
        print(f"{g['planner']:>12} {a:>6} {g['terminated']:>3}/{g['runs']:<2} "
              f"{g['steps']['mean']:8.1f} {g['final_entropy']['mean']:8.4f} "
              f"{100 * g['coverage']['mean']:8.1f}% {g['mean_position_error']['mean']:8.3f} "
              f"{g['mean_heading_error_deg']['mean']:8.2f}")
    if effect is not None and effect["runs"]:
        print(f"alpha changed the mission in {effect['runs_any_different']} of {effect['runs']} "
              f"runs; all {len(effect['alphas'])} alphas made different missions in "
              f"{effect['runs_all_distinct']} (distinct missions per run: "
              f"{' '.join(map(str, effect['distinct_missions']))})")
    print(f"wrote {out}/sweep_table.csv, sweep_runs.csv, sweep_summary.json and sweep.png")
    return 0
