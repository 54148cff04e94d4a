"""Batches of missions (Monte Carlo runs, sweeps): resumable, on a Dask cluster, summarised.

A batch is a list of :class:`RunSpec` (a folder name under the batch's output folder and a
:class:`experiments.mission.MissionConfig`). :func:`run_batch` runs those that are not
finished on the batch engine (:mod:`experiments.batch.engine`: a local cluster of ``workers``
processes, one worker thread in this process for ``workers=1``, or the cluster of
``scheduler``). A run is **finished** when its folder holds a complete, parseable
``metrics.json`` (every key of :data:`experiments.mission.METRIC_KEYS`) whose ``config``
equals the run's configuration. Any folder without one (partial, corrupt, or from another
configuration) is deleted before the batch and redone, never trusted; rerunning the same
command therefore skips the finished runs and redoes only the rest.

No shared file system: a worker runs its mission into a scratch folder of its own
(:func:`run_mission_files`) and returns the folder's files as bytes; this process writes them
(:func:`write_run_folder`) into ``.<name>.partial-<id>/`` beside the run's folder and renames
that to the run's folder (``os.replace``) as each run finishes, so a run folder is complete
or absent, never half-written, whatever is killed when.

Faults (the engine's): a worker that dies mid-run has its run redone elsewhere, each run's
folder is written once; a run that raises, or whose workers keep dying, is a failure: the
others go on, the failures (with their seeds and tracebacks) go to ``failures.json`` in the
batch folder and :func:`run_batch` raises :class:`BatchFailed` at the end. Rerunning the
command retries them.

Seeds of the runs of one batch: ``derive_seed(base_seed, i)`` (NumPy ``SeedSequence``), so
run ``i`` has the same seed in every batch with the same base seed (a sweep compares alphas on
common seeds), on whichever cluster it runs.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from experiments.batch.engine import Failure, Rejected, Task, run_tasks, scratch_dir
from experiments.errors import UserError
from experiments.mission import (
    METRIC_KEYS,
    TIMING_KEYS,
    MissionConfig,
    enable_compilation_cache,
    load_metrics,
    run_mission,
    write_json_atomic,
)

__all__ = [
    "ROW_KEYS",
    "STAT_KEYS",
    "BatchFailed",
    "RunSpec",
    "derive_seed",
    "finished_metrics",
    "fmt_stat",
    "mc_figures",
    "mc_runs",
    "report_failures",
    "run_batch",
    "run_mission_files",
    "statistics",
    "write_batch_summary",
    "write_rows_csv",
    "write_run_folder",
]

STAT_KEYS = ("steps", "final_entropy", "final_entropy_observable", "coverage", "map_accuracy",
             "mean_position_error", "mean_heading_error_deg", "final_position_error",
             "path_length", "collisions", "decisions", "wall_time_s", "decision_time_s",
             "filter_time_s")
"""The metrics summarised by mean, standard deviation and median."""

ROW_KEYS = ("run", "planner", "alpha", "seed", "steps", "terminated", "termination_reason",
            "final_entropy", "final_entropy_observable", "coverage", "map_accuracy",
            "mean_position_error", "mean_heading_error_deg", "final_position_error",
            "max_position_error", "path_length", "collisions", "decisions", "clusters_left",
            "steps_to_coverage_90", "steps_to_coverage_95", "ties", "revisits_chosen")
"""The columns of a batch's per-run CSV: what the seed determines, so the same batch gives the
same CSV on any cluster. Times are in ``summary.json`` (``timings``) and each ``metrics.json``."""

FAILURES_FILE = "failures.json"


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a batch: its folder (relative to the batch folder) and configuration."""

    name: str
    config: MissionConfig


class BatchFailed(RuntimeError):
    """Some runs of a batch failed; the others finished and were written.

    Attributes:
        failures: the :class:`experiments.batch.engine.Failure` of each failed run.
        metrics: ``{run name: metrics}`` of the runs that finished.
    """

    def __init__(self, failures: list[Failure], metrics: dict[str, dict], total: int):
        self.failures = failures
        self.metrics = metrics
        super().__init__(f"{len(failures)} of {total} runs failed: "
                         + "; ".join(f.line() for f in failures))


def derive_seed(base_seed: int, index: int) -> int:
    """The seed of run ``index`` of a batch with ``base_seed`` (a 31-bit integer)."""
    if base_seed < 0 or index < 0:
        raise ValueError(f"seeds and indices must be >= 0, got {base_seed}, {index}")
    return int(np.random.SeedSequence([base_seed, index]).generate_state(1)[0] >> 1)


def mc_runs(base: MissionConfig, n_runs: int) -> list[RunSpec]:
    """The runs of a Monte Carlo batch of ``base`` (its seed is the base seed): ``run_<i>``."""
    width = max(3, len(str(n_runs - 1)))
    return [RunSpec(f"run_{i:0{width}d}",
                    dataclasses.replace(base, seed=derive_seed(base.seed, i)))
            for i in range(n_runs)]


def _normalised(config: MissionConfig) -> dict:
    """The config dict as it reads back from JSON (tuples become lists)."""
    return json.loads(json.dumps(config.to_dict()))


def _saved_config(saved) -> dict | None:
    """A run's saved config with the fields it predates at their defaults (a field added to
    :class:`MissionConfig` later defaults to what the code did before it), or None where it
    does not read as a config (not a dict, or a field the code does not know). Values are not
    checked here: one that differs from the current config's makes the run foreign anyway."""
    if not isinstance(saved, dict):
        return None
    try:
        return _normalised(MissionConfig.from_dict(saved))
    except (TypeError, ValueError):
        return None


def _valid(m, config: MissionConfig) -> bool:
    return (isinstance(m, dict) and all(k in m for k in METRIC_KEYS)
            and _saved_config(m.get("config")) == _normalised(config))


def finished_metrics(folder, config: MissionConfig) -> dict | None:
    """The run's metrics if ``folder`` holds a finished run of ``config``, else None."""
    m = load_metrics(Path(folder) / "metrics.json")
    return m if m is not None and _valid(m, config) else None


def run_mission_files(config_dict: dict) -> dict[str, bytes]:
    """Worker side: run one mission in a scratch folder; return ``{relative path: bytes}``.

    Every file :func:`experiments.mission.write_outputs` writes (metrics, map, trajectories,
    figures) comes back; the scratch folder is removed.
    """
    enable_compilation_cache()
    config = MissionConfig.from_dict(config_dict)
    with scratch_dir("jaxslam-run-") as d:
        run_mission(config, d)
        return {p.relative_to(d).as_posix(): p.read_bytes()
                for p in sorted(d.rglob("*")) if p.is_file()}


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_run_folder(folder, files: dict[str, bytes], config: MissionConfig) -> dict:
    """Write a run's files as ``folder``, atomically (temp folder + ``os.replace``).

    Returns:
        The run's metrics (as :func:`finished_metrics` reads them back).

    Raises:
        ValueError: the files hold no finished run of ``config`` (nothing is written), or a
            path leaves the folder.
    """
    try:
        metrics = json.loads(files["metrics.json"])
    except (KeyError, ValueError):
        raise ValueError("the run returned no readable metrics.json") from None
    if not _valid(metrics, config):
        raise ValueError("the run's metrics.json does not match its configuration "
                         "(does the worker run the same jaxslam?)")
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.with_name(f".{folder.name}.partial-{uuid.uuid4().hex[:12]}")
    tmp.mkdir()
    try:
        for rel, data in files.items():
            parts = Path(rel).parts
            if Path(rel).is_absolute() or not parts or ".." in parts:
                raise ValueError(f"the run returned a file outside its folder: {rel!r}")
            path = tmp.joinpath(*parts)
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(folder.parent)
    return metrics


def _remove_partials(root: Path, runs: list[RunSpec]) -> None:
    """Temp folders left by a client killed while writing a run folder."""
    for r in runs:
        folder = root / r.name
        if folder.parent.is_dir():
            for p in folder.parent.glob(f".{folder.name}.partial-*"):
                shutil.rmtree(p, ignore_errors=True)


def run_batch(runs: list[RunSpec], out_root, workers: int = 1, progress: bool = True,
              desc: str = "runs", scheduler=None) -> list[dict]:
    """Run every unfinished run of a batch; return all runs' metrics in order.

    Args:
        runs: the batch (distinct names).
        out_root: the batch folder.
        workers: processes of the local cluster (1 = one worker thread in this process);
            not used with ``scheduler``.
        progress: report runs done, failed and the time left on stderr.
        desc: the report's label.
        scheduler: None (a local cluster), ``tcp://HOST:PORT`` of a running Dask scheduler
            or its scheduler file, a ``distributed`` cluster object or a ``Client``.

    Returns:
        ``[metrics dict]`` in the order of ``runs``.

    Raises:
        ValueError: (:class:`~experiments.errors.UserError`) ``workers < 1``, duplicate run
            names, an unreachable scheduler.
        BatchFailed: some runs failed (after all the others finished).
    """
    if scheduler is None and (isinstance(workers, bool) or not isinstance(workers, int)
                              or workers < 1):
        raise UserError(f"workers must be an integer >= 1, got {workers!r}")
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        raise UserError("run names must be distinct")
    root = Path(out_root)
    root.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    todo: list[RunSpec] = []
    for r in runs:
        m = finished_metrics(root / r.name, r.config)
        if m is not None:
            results[r.name] = m
        else:
            todo.append(r)
    _remove_partials(root, runs)
    for r in todo:  # a folder without a valid metrics.json is not trusted: start it afresh
        folder = root / r.name
        if folder.exists():
            shutil.rmtree(folder)
    by_name = {r.name: r for r in todo}

    def keep(task: Task, files: dict[str, bytes]) -> dict:
        try:
            return write_run_folder(root / task.name, files, by_name[task.name].config)
        except ValueError as exc:  # nothing was written; an OSError stops the batch
            raise Rejected(str(exc)) from None

    tasks = [Task(r.name, (r.config.to_dict(),), f"seed {r.config.seed}") for r in todo]
    outcome = run_tasks(run_mission_files, tasks, keep, workers=workers, scheduler=scheduler,
                        progress=progress, desc=desc, initial=len(results))
    results.update(outcome.results)
    failures_path = root / FAILURES_FILE
    if outcome.failures:
        write_json_atomic(failures_path, dict(failed=[dataclasses.asdict(f)
                                                      for f in outcome.failures]))
        raise BatchFailed(outcome.failures, results, len(runs))
    if failures_path.exists():
        failures_path.unlink()
    return [results[n] for n in names]


def statistics(metrics: list[dict], keys=STAT_KEYS) -> dict:
    """Mean, standard deviation (ddof 1; 0 for one run) and median of each key over runs.

    Missing or null values (e.g. an undefined map accuracy) are left out of that key.
    """
    out = {}
    for k in keys:
        v = np.array([m[k] for m in metrics if m.get(k) is not None], dtype=np.float64)
        v = v[np.isfinite(v)]
        if v.size == 0:
            out[k] = dict(mean=None, std=None, median=None, n=0)
            continue
        out[k] = dict(mean=float(v.mean()), std=float(v.std(ddof=1)) if v.size > 1 else 0.0,
                      median=float(np.median(v)), n=int(v.size))
    out["runs"] = len(metrics)
    out["terminated"] = int(sum(bool(m["terminated"]) for m in metrics))
    out["collisions_total"] = int(sum(int(m["collisions"]) for m in metrics))
    return out


def write_rows_csv(path, rows: list[dict], keys=ROW_KEYS) -> None:
    """One row per run, columns ``keys`` (written atomically)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in rows:
            w.writerow(["" if r.get(k) is None else r.get(k) for k in keys])
    os.replace(tmp, path)


def _row(name: str, m: dict) -> dict:
    r = {k: m.get(k) for k in ROW_KEYS}
    r["run"] = name
    return r


def mc_figures(out_root, runs: list[RunSpec], metrics: list[dict], world, prefix: str = "fig",
               title: str = "") -> dict:
    """The note's Figures 4a, 4b, 5a and 5b of a batch, from the runs' folders.

    Returns:
        ``{figure: path}`` and the mean / variance maps' statistics.
    """
    from experiments.figures import batch as fg

    root = Path(out_root)
    pos, head, maps = [], [], []
    for r in runs:
        folder = root / r.name
        with np.load(folder / "history.npz") as h:
            pos.append(np.asarray(h["pos_err"]))
            head.append(np.asarray(h["head_err_deg"]))
        with np.load(folder / "map_prob.npz") as mp_:
            maps.append(np.asarray(mp_["prob_world"], dtype=np.float64))
    stack = np.stack(maps)
    mean = stack.mean(axis=0)
    var = stack.var(axis=0)
    paths = {
        "4a": root / f"{prefix}4a_pose_errors.png",
        "4b": root / f"{prefix}4b_entropy_vs_duration.png",
        "5a": root / f"{prefix}5a_mean_map.png",
        "5b": root / f"{prefix}5b_map_variance.png",
    }
    fg.plot_errors_over_time(paths["4a"], pos, head, title=title)
    fg.plot_entropy_vs_duration(paths["4b"], [m["steps"] for m in metrics],
                                [m["final_entropy"] for m in metrics],
                                [m["terminated"] for m in metrics], title=title)
    fg.plot_map_mean(paths["5a"], mean, world, len(runs))
    fg.plot_map_variance(paths["5b"], var, world, len(runs))
    np.savez_compressed(root / "map_stats.npz", mean=mean.astype(np.float32),
                        variance=var.astype(np.float32))
    return {k: str(v) for k, v in paths.items()}


def write_batch_summary(out_root, runs: list[RunSpec], metrics: list[dict], extra: dict,
                        name: str = "summary") -> dict:
    """``<name>.json`` (statistics, per-run rows, ``extra``) and ``<name>.csv`` (rows)."""
    root = Path(out_root)
    rows = [_row(r.name, m) for r, m in zip(runs, metrics)]
    summary = dict(extra)
    summary["statistics"] = statistics(metrics)
    summary["runs"] = rows
    summary["timings"] = [dict(run=r.name, **{k: m.get(k) for k in TIMING_KEYS})
                          for r, m in zip(runs, metrics)]
    write_rows_csv(root / f"{name}.csv", rows)
    write_json_atomic(root / f"{name}.json", summary)
    return summary


def fmt_stat(s: dict, scale: float = 1.0, digits: int = 3) -> str:
    """``mean +- std (median m)`` of a statistics entry."""
    if s.get("mean") is None:
        return "n/a"
    return (f"{s['mean'] * scale:.{digits}f} +- {s['std'] * scale:.{digits}f} "
            f"(median {s['median'] * scale:.{digits}f})")



def report_failures(exc: BatchFailed, out_root, command: str) -> int:
    """Print a batch's failed runs on stderr (one line each); the exit status, 1."""
    import sys

    print(f"{command}: {len(exc.failures)} run(s) failed ({len(exc.metrics)} finished); "
          f"tracebacks in {Path(out_root) / FAILURES_FILE}; rerunning the command retries "
          f"them:", file=sys.stderr)
    for f in exc.failures:
        print(f"  {f.line()}", file=sys.stderr)
    return 1
