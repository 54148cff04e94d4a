"""``jaxslam sweep``: missions over a grid of Renyi orders alpha (and planners) x runs.

For the ``renyi`` planner every ``--alpha`` value gets ``--runs`` runs (folders
``renyi/alpha_<a>/run_<i>``); any other planner in ``--planner`` does not use alpha and gets
``--runs`` runs once (``<planner>/run_<i>``), drawn in the figure as a horizontal line. Run ``i``
has the same derived seed at every grid point (common seeds across alpha). Resumable like
``jaxslam mc``. Alpha is a traced parameter of the reward, so all alpha values of a worker share
one compiled reward. Writes ``sweep_runs.csv`` (one row per run), ``sweep_table.csv`` (one row
per grid point: mean, std and median of each metric), ``sweep_summary.json`` and
``sweep.png`` (each metric against alpha).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
from pathlib import Path

from experiments.batch.montecarlo import (
    RunSpec,
    run_batch,
    statistics,
    write_rows_csv,
)
from experiments.cli.explore import add_batch_options, add_mission_options, config_from_args
from experiments.cli.mc import mc_runs
from experiments.errors import UserError
from experiments.figures.batch import SWEEP_METRICS, plot_sweep
from experiments.mission import write_json_atomic
from planning.planners import PLANNERS

__all__ = ["register", "run", "sweep_runs"]

DEFAULT_ALPHAS = (0.25, 0.5, 1.0, 2.0)


def sweep_runs(base, alphas, planners, n_runs: int) -> list[tuple[str, float | None, list]]:
    """The grid: ``[(planner, alpha or None, [RunSpec])]`` with folders relative to the sweep."""
    groups = []
    for planner in planners:
        if planner == "renyi":
            for a in alphas:
                cfg = dataclasses.replace(base, planner=planner, alpha=float(a))
                prefix = f"renyi/alpha_{a:g}"
                groups.append((planner, float(a), [RunSpec(f"{prefix}/{r.name}", r.config)
                                                   for r in mc_runs(cfg, n_runs)]))
        else:
            cfg = dataclasses.replace(base, planner=planner)
            groups.append((planner, None, [RunSpec(f"{planner}/{r.name}", r.config)
                                           for r in mc_runs(cfg, n_runs)]))
    return groups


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
    if args.runs < 1:
        raise UserError(f"--runs must be >= 1, got {args.runs}")
    if args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0 for a batch, got {args.seed}")
    base = config_from_args(args, alpha=float(args.alpha[0]), planner=args.planner[0])
    groups = sweep_runs(base, args.alpha, args.planner, args.runs)
    runs = [r for _, _, rs in groups for r in rs]
    out = Path(args.out)
    metrics = run_batch(runs, out, workers=args.workers, desc="sweep")
    by_name = {r.name: m for r, m in zip(runs, metrics)}
    table, rows = [], []
    for planner, alpha, rs in groups:
        ms = [by_name[r.name] for r in rs]
        st = statistics(ms)
        table.append(dict(planner=planner, alpha=alpha, **st))
        for r, m in zip(rs, ms):
            row = {k: m.get(k) for k in ("planner", "seed", "steps", "terminated",
                                         "termination_reason", "final_entropy", "coverage",
                                         "mean_position_error", "mean_heading_error_deg",
                                         "path_length", "collisions", "wall_time_s")}
            row.update(run=r.name, alpha=alpha)
            rows.append(row)
    write_rows_csv(out / "sweep_runs.csv", rows, keys=(
        "run", "planner", "alpha", "seed", "steps", "terminated", "termination_reason",
        "final_entropy", "coverage", "mean_position_error", "mean_heading_error_deg",
        "path_length", "collisions", "wall_time_s"))
    _write_table(out / "sweep_table.csv", table)
    plot_sweep(out / "sweep.png", table)
    write_json_atomic(out / "sweep_summary.json", dict(base_seed=base.seed,
                                                       config=base.to_dict(), table=table))
    print(f"{'planner':>12} {'alpha':>6} {'ended':>6} {'steps':>8} {'entropy':>8} "
          f"{'coverage':>9} {'pos err':>8} {'head err':>8}")
    for g in table:
        a = "-" if g["alpha"] is None else f"{g['alpha']:g}"
        print(f"{g['planner']:>12} {a:>6} {g['terminated']:>3}/{g['runs']:<2} "
              f"{g['steps']['mean']:8.1f} {g['final_entropy']['mean']:8.4f} "
              f"{100 * g['coverage']['mean']:8.1f}% {g['mean_position_error']['mean']:8.3f} "
              f"{g['mean_heading_error_deg']['mean']:8.2f}")
    print(f"wrote {out}/sweep_table.csv, sweep_runs.csv, sweep_summary.json and sweep.png")
    return 0


def _write_table(path, table: list[dict]) -> None:
    cols = ["planner", "alpha", "runs", "terminated", "collisions_total"]
    keys = [k for k, _ in SWEEP_METRICS]
    header = cols + [f"{k}_{s}" for k in keys for s in ("mean", "std", "median")]
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for g in table:
            w.writerow([("" if g[c] is None else g[c]) for c in cols]
                       + [("" if g[k][s] is None else g[k][s]) for k in keys
                          for s in ("mean", "std", "median")])
    os.replace(tmp, path)
