"""Batches of missions (Monte Carlo runs, sweeps): resumable, in parallel, summarised.

A batch is a list of :class:`RunSpec` (a folder name under the batch's output folder and a
:class:`experiments.mission.MissionConfig`). :func:`run_batch` runs those that are not
finished, each writing its own folder as it finishes; a run is **finished** when its folder
holds a complete, parseable ``metrics.json`` (every key of
:data:`experiments.mission.METRIC_KEYS`) whose ``config`` equals the run's configuration.
``metrics.json`` is written last and atomically (temp file + ``os.replace``), so a run killed
half-way leaves no ``metrics.json``; any folder without a valid one (partial, corrupt, or from
another configuration) is deleted and redone, never trusted. Rerunning the same command
therefore skips the finished runs and redoes only the rest.

Parallelism: ``workers > 1`` runs missions in a ``concurrent.futures.ProcessPoolExecutor``
with the ``spawn`` start method (JAX is not fork-safe). Each worker is pinned to one core
(``os.sched_setaffinity``, where the platform has it and there are enough cores), so XLA in
each worker sizes its thread pool to one core instead of all workers fighting over all cores;
the compiled filter and reward are cached per worker process and in the persistent
compilation cache. ``workers == 1`` runs in this process. Workers do not outlive the batch:
on Linux each asks the kernel for SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``,
which covers a parent killed by any signal, even SIGKILL), and an interrupted parent
(Ctrl-C, an exception) cancels the queued runs and terminates the running ones before it
re-raises. Their half-written folders are redone on the next run of the command.

Seeds of the runs of one batch: ``derive_seed(base_seed, i)`` (NumPy ``SeedSequence``), so
run ``i`` has the same seed in every batch with the same base seed (a sweep compares alphas on
common seeds).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from experiments.mission import (
    MissionConfig,
    enable_compilation_cache,
    load_metrics,
    run_mission,
    write_json_atomic,
)

__all__ = [
    "ROW_KEYS",
    "STAT_KEYS",
    "RunSpec",
    "derive_seed",
    "finished_metrics",
    "fmt_stat",
    "mc_figures",
    "run_batch",
    "statistics",
    "write_batch_summary",
    "write_rows_csv",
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
            "wall_time_s", "decision_time_s", "filter_time_s")
"""The columns of a batch's per-run CSV."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a batch: its folder (relative to the batch folder) and configuration."""

    name: str
    config: MissionConfig


def derive_seed(base_seed: int, index: int) -> int:
    """The seed of run ``index`` of a batch with ``base_seed`` (a 31-bit integer)."""
    if base_seed < 0 or index < 0:
        raise ValueError(f"seeds and indices must be >= 0, got {base_seed}, {index}")
    return int(np.random.SeedSequence([base_seed, index]).generate_state(1)[0] >> 1)


def _normalised(config: MissionConfig) -> dict:
    """The config dict as it reads back from JSON (tuples become lists)."""
    return json.loads(json.dumps(config.to_dict()))


def finished_metrics(folder, config: MissionConfig) -> dict | None:
    """The run's metrics if ``folder`` holds a finished run of ``config``, else None."""
    m = load_metrics(Path(folder) / "metrics.json")
    if m is None or m.get("config") != _normalised(config):
        return None
    return m


def _die_with_parent(parent_pid: int) -> None:
    """Linux: have the kernel send this process SIGTERM when its parent exits."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):  # no prctl: fall back on the parent's own clean-up
        return
    if os.getppid() != parent_pid:  # the parent died before the request was made
        os._exit(1)


def _worker_init(cores, parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    if cores is not None and hasattr(os, "sched_setaffinity"):
        import queue

        try:
            os.sched_setaffinity(0, {cores.get_nowait()})
        except (queue.Empty, OSError):  # no core left or a refused affinity: run unpinned
            cores = None
    enable_compilation_cache()


def _run_one(config_dict: dict, folder: str) -> dict:
    """Worker entry point: run one mission into ``folder``; return its metrics."""
    enable_compilation_cache()
    return run_mission(MissionConfig.from_dict(config_dict), folder).metrics


def run_batch(runs: list[RunSpec], out_root, workers: int = 1, progress: bool = True,
              desc: str = "runs") -> list[dict]:
    """Run every unfinished run of a batch; return all runs' metrics in order.

    Args:
        runs: the batch (distinct names).
        out_root: the batch folder.
        workers: local processes (1 = in this process).
        progress: show a tqdm bar over the runs.
        desc: the bar's label.

    Returns:
        ``[metrics dict]`` in the order of ``runs``.

    Raises:
        ValueError: ``workers < 1`` or duplicate run names.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        raise ValueError("run names must be distinct")
    root = Path(out_root)
    root.mkdir(parents=True, exist_ok=True)
    results: dict[int, dict] = {}
    todo = []
    for i, r in enumerate(runs):
        m = finished_metrics(root / r.name, r.config)
        if m is not None:
            results[i] = m
        else:
            todo.append(i)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(runs), initial=len(results), desc=desc, unit="run", disable=None)
        if todo:
            bar.set_postfix(skipped=len(results), refresh=True)
    for i in todo:  # a folder without a valid metrics.json is not trusted: start it afresh
        folder = root / runs[i].name
        if folder.exists():
            shutil.rmtree(folder)
    try:
        if workers == 1 or len(todo) <= 1:
            enable_compilation_cache()
            for i in todo:
                results[i] = run_mission(runs[i].config, root / runs[i].name).metrics
                if bar is not None:
                    bar.update(1)
        else:
            import concurrent.futures as cf
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            n = min(workers, len(todo))
            cores = None
            avail = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
            if len(avail) >= n:
                cores = ctx.Queue()
                for c in avail[:n]:
                    cores.put(c)
            with cf.ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_worker_init,
                                        initargs=(cores, os.getpid())) as pool:
                futures = {pool.submit(_run_one, runs[i].config.to_dict(),
                                       str(root / runs[i].name)): i for i in todo}
                try:
                    for fut in cf.as_completed(futures):
                        results[futures[fut]] = fut.result()
                        if bar is not None:
                            bar.update(1)
                except BaseException:
                    # Without this the pool's exit waits for every running mission to end.
                    pool.shutdown(wait=False, cancel_futures=True)
                    for proc in ctx.active_children():
                        proc.terminate()
                    raise
    finally:
        if bar is not None:
            bar.close()
    return [results[i] for i in range(len(runs))]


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
    write_rows_csv(root / f"{name}.csv", rows)
    write_json_atomic(root / f"{name}.json", summary)
    return summary


def fmt_stat(s: dict, scale: float = 1.0, digits: int = 3) -> str:
    """``mean +- std (median m)`` of a statistics entry."""
    if s.get("mean") is None:
        return "n/a"
    return (f"{s['mean'] * scale:.{digits}f} +- {s['std'] * scale:.{digits}f} "
            f"(median {s['median'] * scale:.{digits}f})")

