"""``jaxslam mc``: Monte Carlo runs of one mission configuration (the note's section 4).

``--runs N`` missions with seeds derived from ``--seed`` (:func:`experiments.batch.montecarlo.derive_seed`),
``--workers W`` local processes; each run writes ``run_<i>/`` (the files of ``jaxslam explore``)
as it finishes, and rerunning the same command skips the finished runs. The batch folder gets
``summary.json`` and ``summary.csv`` (one row per run; mean, standard deviation and median of
the metrics) and the note's Figures 4a (pose errors over time, averaged over runs), 4b (final
entropy against duration), 5a and 5b (mean and variance of the estimated map, world frame).
"""

from __future__ import annotations

from pathlib import Path

from experiments.batch.montecarlo import (
    RunSpec,
    derive_seed,
    fmt_stat,
    mc_figures,
    run_batch,
    write_batch_summary,
)
from experiments.cli.explore import add_batch_options, add_mission_options, config_from_args
from experiments.errors import UserError
from experiments.mission import resolve_world

__all__ = ["mc_runs", "register", "run"]


def mc_runs(base, n_runs: int) -> list[RunSpec]:
    """The runs of a Monte Carlo batch of configuration ``base`` (its seed is the base seed)."""
    import dataclasses

    width = max(3, len(str(n_runs - 1)))
    return [RunSpec(f"run_{i:0{width}d}",
                    dataclasses.replace(base, seed=derive_seed(base.seed, i)))
            for i in range(n_runs)]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "mc", help="Monte Carlo runs of a mission (resumable)",
        description="Run --runs missions with seeds derived from --seed on --workers processes; "
                    "each run writes its own folder; rerunning skips finished runs. Writes "
                    "summary.json, summary.csv and the note's Figures 4a, 4b, 5a, 5b.")
    add_mission_options(p)
    add_batch_options(p, 30, "number of runs", "runs/mc")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.runs < 1:
        raise UserError(f"--runs must be >= 1, got {args.runs}")
    if args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0 for a batch, got {args.seed}")
    base = config_from_args(args)
    world, _, source = resolve_world(base)
    runs = mc_runs(base, args.runs)
    out = Path(args.out)
    metrics = run_batch(runs, out, workers=args.workers, desc=f"mc {source} {base.planner}")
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
