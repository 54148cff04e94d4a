"""Sweeps: missions over a grid of Renyi orders alpha (and planners) x runs.

For the ``renyi`` planner every alpha gets ``n_runs`` runs (folders ``renyi/alpha_<a>/run_<i>``);
any other planner does not use alpha and gets ``n_runs`` runs once (``<planner>/run_<i>``). Run
``i`` has the same derived seed at every grid point (common seeds across alpha). The whole grid
is one batch (:func:`experiments.batch.montecarlo.run_batch`: resumable, on any cluster).
Alpha is a traced parameter of the reward, so all alpha values of a worker share one compiled
reward. Outputs (:func:`write_sweep`): ``sweep_runs.csv`` (one row per run),
``sweep_table.csv`` (one row per grid point: mean, std and median of each metric),
``sweep_summary.json`` and ``sweep.png`` (each metric against alpha). The summary's
``alpha_effect`` (:func:`alpha_effect`) counts, per run index, how many different missions the
alpha values made (issue 15's goal: different alphas make different missions on most seeds).
"""

from __future__ import annotations

import csv
import dataclasses
import os
from pathlib import Path

from experiments.batch.montecarlo import RunSpec, mc_runs, run_batch, statistics, write_rows_csv
from experiments.mission import MissionConfig, write_json_atomic

__all__ = ["RUN_KEYS", "alpha_effect", "run_sweep", "sweep_runs", "sweep_table", "write_sweep"]

RUN_KEYS = ("run", "planner", "alpha", "seed", "steps", "terminated", "termination_reason",
            "final_entropy", "coverage", "mean_position_error", "mean_heading_error_deg",
            "path_length", "collisions", "wall_time_s")
"""The columns of ``sweep_runs.csv``."""


def sweep_runs(base: MissionConfig, alphas, planners,
               n_runs: int) -> list[tuple[str, float | None, list[RunSpec]]]:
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


def sweep_table(groups, metrics_by_name: dict[str, dict]) -> tuple[list[dict], list[dict]]:
    """``(table, rows)``: the statistics of each grid point and one row per run."""
    table, rows = [], []
    for planner, alpha, rs in groups:
        ms = [metrics_by_name[r.name] for r in rs]
        table.append(dict(planner=planner, alpha=alpha, **statistics(ms)))
        for r, m in zip(rs, ms):
            row = {k: m.get(k) for k in RUN_KEYS}
            row.update(run=r.name, alpha=alpha)
            rows.append(row)
    return table, rows


def alpha_effect(groups, out_root) -> dict | None:
    """How often alpha changed the mission: per run index, the number of distinct missions the
    ``renyi`` planner's alpha values made, two missions being the same when their true
    trajectories (``trajectory_true.tum``) are identical byte for byte.

    Returns:
        ``None`` with fewer than two alpha values; else ``{"alphas", "runs",
        "distinct_missions" (one count per run index), "runs_all_distinct",
        "runs_any_different"}`` over the run indices whose every alpha has its trajectory.
    """
    renyi = [(a, rs) for planner, a, rs in groups if planner == "renyi"]
    if len(renyi) < 2:
        return None
    counts = []
    for i in range(len(renyi[0][1])):
        paths = [Path(out_root) / rs[i].name / "trajectory_true.tum" for _, rs in renyi]
        if not all(f.is_file() for f in paths):
            continue
        counts.append(len({f.read_bytes() for f in paths}))
    return dict(alphas=[a for a, _ in renyi], runs=len(counts), distinct_missions=counts,
                runs_all_distinct=sum(c == len(renyi) for c in counts),
                runs_any_different=sum(c > 1 for c in counts))


def _write_table(path: Path, table: list[dict]) -> None:
    from experiments.figures.batch import SWEEP_METRICS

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


def write_sweep(out_root, base: MissionConfig, table: list[dict], rows: list[dict],
                effect: dict | None = None) -> None:
    """``sweep_runs.csv``, ``sweep_table.csv``, ``sweep.png`` and ``sweep_summary.json``
    (with :func:`alpha_effect`'s ``effect``)."""
    from experiments.figures.batch import plot_sweep

    out = Path(out_root)
    write_rows_csv(out / "sweep_runs.csv", rows, keys=RUN_KEYS)
    _write_table(out / "sweep_table.csv", table)
    plot_sweep(out / "sweep.png", table)
    write_json_atomic(out / "sweep_summary.json", dict(base_seed=base.seed,
                                                       config=base.to_dict(), table=table,
                                                       alpha_effect=effect))


def run_sweep(base: MissionConfig, alphas, planners, n_runs: int, out_root, workers: int = 1,
              scheduler=None, progress: bool = True) -> tuple[list[dict], dict | None]:
    """Run (or resume) a sweep as one batch and write its outputs; return the table and
    :func:`alpha_effect`.

    Raises:
        experiments.batch.montecarlo.BatchFailed: some runs failed (no outputs written).
    """
    groups = sweep_runs(base, alphas, planners, n_runs)
    runs = [r for _, _, rs in groups for r in rs]
    metrics = run_batch(runs, out_root, workers=workers, scheduler=scheduler,
                        progress=progress, desc="sweep")
    table, rows = sweep_table(groups, {r.name: m for r, m in zip(runs, metrics)})
    effect = alpha_effect(groups, out_root)
    write_sweep(out_root, base, table, rows, effect)
    return table, effect
