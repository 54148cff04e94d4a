"""``jaxslam compare``: planners on common seeds in several scenarios, paired to a baseline.

Runs ``<scenario>/<planner>/run_<i>`` (the batch engine of ``jaxslam mc``: resumable, local
or on a Dask cluster) and writes ``compare.json`` (the table and every run's row),
``compare.csv``, ``compare.png`` (each metric's mean paired difference to the baseline with
its 95 % interval, per scenario), ``compare_coverage.png`` (mean coverage against the time
step, per planner and scenario) and ``compare_paths.png`` (the first run's true path per
planner and scenario) into ``--out``.
"""

from __future__ import annotations

from pathlib import Path

from experiments.batch.clusters import add_cluster_options, batch_scheduler
from experiments.batch.montecarlo import BatchFailed, report_failures, run_batch, write_rows_csv
from experiments.cli.explore import add_batch_options
from experiments.errors import UserError
from experiments.mission.config import add_mission_options, config_from_args
from experiments.mission.outputs import write_json_atomic
from experiments.sim.scenarios import SCENARIOS
from experiments.study.compare import (
    COMPARE_METRICS,
    compare_runs,
    coverage_by_scenario,
    first_run_paths,
    history_metrics,
    paired_table,
    parse_planners,
    read_histories,
    run_parts,
)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "compare", help="planners on common seeds in several scenarios, paired differences",
        description="Run every planner on the same seeds in each scenario and report, per "
                    "planner, steps to 90/95 %% coverage, position error, map accuracy and "
                    "collisions, with the mean paired difference to the baseline and its 95 %% "
                    "confidence interval.")
    p.add_argument("--scenarios", default="paper-office,loop,pillar-hall",
                   help="comma-separated built-in scenarios (default all three)")
    p.add_argument("--planners", default="renyi:0.5,renyi:2,nearest,explore_lite",
                   help="comma-separated planners, renyi:ALPHA for a Renyi order (default "
                        "renyi:0.5,renyi:2,nearest,explore_lite)")
    p.add_argument("--baseline", default="nearest", help="the planner differences are taken "
                   "to (default nearest)")
    add_mission_options(p, exclude=("scenario", "planner", "alpha"), defaults={"figures": False})
    add_batch_options(p, 30, "paired runs per scenario and planner", "runs/compare")
    add_cluster_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    scenarios = [s for s in args.scenarios.split(",") if s]
    for s in scenarios:
        if s not in SCENARIOS:
            raise UserError(f"--scenarios: unknown scenario {s!r}; known: {', '.join(SCENARIOS)}")
    planners = parse_planners(args.planners)
    if args.baseline not in [e.label for e in planners]:
        raise UserError(f"--baseline {args.baseline!r} is not one of --planners "
                        f"({', '.join(e.label for e in planners)})")
    base = config_from_args(args)
    runs = compare_runs(base, scenarios, planners, args.runs)
    out = Path(args.out)
    with batch_scheduler(args) as scheduler:
        try:
            metrics = run_batch(runs, out, workers=args.workers, scheduler=scheduler,
                                desc="compare")
        except BatchFailed as exc:
            return report_failures(exc, out, "jaxslam compare")
    hist = read_histories(out, runs)
    metrics = [{**m, **(history_metrics(hist[r.name]) if r.name in hist else {})}
               for r, m in zip(runs, metrics)]
    table = paired_table(runs, metrics, baseline=args.baseline)
    write_json_atomic(out / "compare.json", dict(
        baseline=args.baseline, base_seed=base.seed, config=base.to_dict(), table=table,
        runs=[dict(run=r.name, **{k: m.get(k) for k in ("seed",) + COMPARE_METRICS})
              for r, m in zip(runs, metrics)]))
    write_rows_csv(out / "compare.csv", table, list(table[0].keys()))
    from experiments.figures.study import plot_compare, plot_compare_paths, plot_coverage_curves
    from experiments.sim.scenarios import load_scenario

    plot_compare(out / "compare.png", table, args.baseline)
    plot_coverage_curves(out / "compare_coverage.png", coverage_by_scenario(runs, hist))
    paths = first_run_paths(out, runs)
    plot_compare_paths(out / "compare_paths.png",
                       {sc: load_scenario(sc).world for sc in paths}, paths,
                       title=f"the true path of {run_parts(runs[0].name)[2]} (seed "
                             f"{runs[0].config.seed}) per planner")
    print(f"{len(runs)} runs; mean paired difference to {args.baseline} [95 % interval]:")
    for row in table:
        parts = []
        for k in COMPARE_METRICS:
            d = row.get(f"{k}_diff")
            if d is None:
                parts.append(f"{k} {row[k] if row[k] is None else round(row[k], 4)}")
            else:
                lo, hi = row[f"{k}_ci_low"], row[f"{k}_ci_high"]
                ci = "" if lo is None else f" [{lo:+.4g}, {hi:+.4g}]"
                parts.append(f"{k} {d:+.4g}{ci}")
        print(f"  {row['scenario']:12s} {row['planner']:14s} " + "; ".join(parts))
    print(f"wrote {out}/compare.json, compare.csv, compare.png, compare_coverage.png and "
          "compare_paths.png")
    return 0
