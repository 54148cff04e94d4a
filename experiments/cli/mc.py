"""``jaxslam mc``: Monte Carlo runs of one mission configuration (the note's section 4).

``--runs N`` missions with seeds derived from ``--seed``
(:func:`experiments.batch.montecarlo.derive_seed`) on the batch engine
(:mod:`experiments.batch.engine`): a local cluster of ``--workers`` processes, a running Dask
scheduler (``--scheduler``) or Slurm jobs (``--cluster slurm``,
:mod:`experiments.batch.clusters`). Each run's folder ``run_<i>/`` (the files of
``jaxslam explore``) is written here, whole, as the run finishes; rerunning the same command
skips the finished runs. The batch folder gets ``summary.json`` and ``summary.csv`` (one row
per run; mean, standard deviation and median of the metrics) and the note's Figures 4a (pose
errors over time, averaged over runs), 4b (final entropy against duration), 5a and 5b (mean
and variance of the estimated map, world frame). Runs that fail are listed with their seeds
(and in ``failures.json``), the others finish, and the command exits with status 1.
"""

from __future__ import annotations

from pathlib import Path

from experiments.batch.clusters import add_cluster_options, batch_scheduler
from experiments.batch.montecarlo import (
    BatchFailed,
    fmt_stat,
    mc_figures,
    mc_runs,
    report_failures,
    run_batch,
    write_batch_summary,
)
from experiments.cli.explore import add_batch_options, add_mission_options, config_from_args
from experiments.errors import UserError
from experiments.mission import resolve_world

__all__ = ["mc_runs", "register", "run"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "mc", help="Monte Carlo runs of a mission (resumable, local or on a Dask cluster)",
        description="Run --runs missions with seeds derived from --seed on a local cluster of "
                    "--workers processes, a running Dask scheduler or Slurm; each run's folder "
                    "is written as it finishes; rerunning skips finished runs. Writes "
                    "summary.json, summary.csv and the note's Figures 4a, 4b, 5a, 5b.")
    add_mission_options(p)
    add_batch_options(p, 30, "number of runs", "runs/mc")
    add_cluster_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0 for a batch, got {args.seed}")
    base = config_from_args(args)
    world, _, source = resolve_world(base)
    runs = mc_runs(base, args.runs)
    out = Path(args.out)
    with batch_scheduler(args) as scheduler:
        try:
            metrics = run_batch(runs, out, workers=args.workers, scheduler=scheduler,
                                desc=f"mc {source} {base.planner}")
        except BatchFailed as exc:
            return report_failures(exc, out, "jaxslam mc")
    figs = mc_figures(out, runs, metrics, world,
                      title=f"{source}, {base.planner}, {len(runs)} runs")
    summary = write_batch_summary(out, runs, metrics, dict(base_seed=base.seed,
                                                          config=base.to_dict(), figures=figs))
    st = summary["statistics"]
    print(f"{source} ({base.planner}): {st['terminated']}/{st['runs']} ended by the frontier "
          f"criterion, {st['collisions_total']} collisions")
    print(f"  duration {fmt_stat(st['steps'], digits=1)} steps; final entropy "
          f"{fmt_stat(st['final_entropy'], digits=4)}; coverage "
          f"{fmt_stat(st['coverage'], 100, 1)} %")
    print(f"  position error {fmt_stat(st['mean_position_error'])} a.u.; heading error "
          f"{fmt_stat(st['mean_heading_error_deg'], digits=2)} deg")
    print(f"wrote {out}/summary.json, summary.csv and fig4a/4b/5a/5b PNGs")
    return 0
