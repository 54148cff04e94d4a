"""A mission's outputs: the result in memory, ``metrics.json`` and the files beside it."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np

from experiments import metrics as mx
from experiments.mission.config import MissionConfig
from experiments.sim.world import World

__all__ = ["METRIC_KEYS", "TIMING_KEYS", "MissionResult", "installation", "load_metrics",
           "write_json_atomic", "write_outputs"]

METRIC_KEYS = (
    "steps", "terminated", "termination_reason", "termination_detail", "final_entropy",
    "final_entropy_observable", "coverage", "map_accuracy", "mean_position_error",
    "mean_heading_error_deg", "final_position_error", "max_position_error", "path_length",
    "collisions", "decisions", "replans", "blacklisted", "bans_lifted", "shortened_controls",
    "tight_plans", "clusters_left", "ess_median", "ess_mean", "unique_ancestors_median",
    "pose_coverage_95", "mixture_position_error", "steps_to_coverage_90",
    "steps_to_coverage_95", "decision_log", "ties", "revisits_chosen", "wall_time_s",
    "decision_time_s", "filter_time_s", "seed", "alpha", "planner", "world", "start_pose",
    "config", "settings",
)
"""The keys every ``metrics.json`` has; a run that lacks one is unfinished. Runs made since
2026-12-25 also record ``pose_coverage_95_xy`` (how often the true position lies in the
particles' 95 % position region, chi-square with 2 degrees of freedom), which is not required,
so that older batch folders still resume."""

TIMING_KEYS = ("wall_time_s", "decision_time_s", "filter_time_s")
"""The metrics that measure time: the only ones that differ between two runs of one seed."""


def installation() -> dict:
    """What a mission's numbers depend on beyond its config: the Python, the machine's
    architecture, JAX's backend and the versions of the numerical libraries
    (``metrics.json`` ``settings.installation``). A mission is reproducible bit for bit on
    one installation; another build of XLA may round a float differently and the mission
    then takes another branch at some decision (README, top)."""
    import platform
    from importlib import metadata

    import cv2
    import jax
    import scipy

    def version(dist):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    return dict(python=platform.python_version(), machine=platform.machine(),
                jax=jax.__version__, jaxlib=version("jaxlib"), jax_backend=jax.default_backend(),
                numpy=np.__version__, scipy=scipy.__version__, opencv=cv2.__version__,
                matplotlib=version("matplotlib"))


@dataclasses.dataclass(eq=False)
class MissionResult:
    """What a finished mission produced (in memory; :func:`write_outputs` writes it).

    Attributes:
        config: the :class:`MissionConfig`.
        metrics: the ``metrics.json`` dict (keys :data:`METRIC_KEYS`).
        world: the ground truth.
        start_pose: ``(3,)`` true start (world frame).
        grid: the filter's grid (map frame).
        prob: ``(H, W)`` final map estimate, map frame.
        prob_world: ``(Hw, Ww)`` final map estimate, world frame.
        est_map: ``(T+1, 3)`` estimated poses, map frame.
        est_world: ``(T+1, 3)`` estimated poses, world frame.
        true_world: ``(T+1, 3)`` true poses, world frame.
        controls: ``(T, 2)`` commanded controls.
        collided: ``(T,)`` bool.
        entropy: ``(T+1,)`` whole-grid entropy (bits per cell) after each step.
        n_clusters: ``(T+1,)`` frontier clusters with more than 14 cells after each step.
        coverage: ``(T+1,)`` fraction of the true reachable free space mapped free.
        diversity: ``(T+1,)`` arrays per filter step: ``ess`` (before resampling),
            ``unique_ancestors``, ``pose_in_95`` (the true pose in the particles' 95 % region),
            ``pose_spread`` (a.u., the particles' position standard deviation),
            ``mixture_position_error`` (a.u., of the whole set's weighted mean: with islands
            not the pose the robot acts on, whose error is ``pos_err``).
        pos_err, head_err_deg: ``(T+1,)`` pose errors.
        decisions: the :class:`Decision` list.
        figure_decisions: the decisions kept for pictures.
    """

    config: MissionConfig
    metrics: dict
    world: World
    start_pose: np.ndarray
    grid: object
    prob: np.ndarray
    prob_world: np.ndarray
    est_map: np.ndarray
    est_world: np.ndarray
    true_world: np.ndarray
    controls: np.ndarray
    collided: np.ndarray
    entropy: np.ndarray
    n_clusters: np.ndarray
    coverage: np.ndarray
    diversity: dict
    pos_err: np.ndarray
    head_err_deg: np.ndarray
    decisions: list
    figure_decisions: list


def _json_safe(x):
    """Non-finite floats become None (strict JSON); containers recursively."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json_atomic(path, data) -> None:
    """Write JSON to ``path`` via a temp file in the same folder and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(_json_safe(data), f, indent=1, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_metrics(path) -> dict | None:
    """A run's ``metrics.json`` if it is complete and parseable (every key), else None."""
    try:
        with open(path) as f:
            m = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or any(k not in m for k in METRIC_KEYS):
        return None
    return m


def write_outputs(result: MissionResult, out_dir) -> Path:
    """Write a mission's files into ``out_dir``; ``metrics.json`` last, atomically.

    Files: ``map.pgm`` + ``map.yaml`` (world-frame estimate, ROS trinary with thresholds
    0.3 / 0.7), ``map_prob.npz`` (world-frame probabilities, float32), ``history.npz``
    (per-step entropy, clusters, pose errors, controls), ``trajectory_est.tum`` and
    ``trajectory_true.tum`` (world frame, timestamp = step), ``map.png`` (Figure 3),
    ``decision_<n>.png`` (Figure 1) and ``metrics.json``.

    Returns:
        The path of ``metrics.json``.
    """
    from experiments.io.mapio import save_map
    from experiments.io.tum import write_tum

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    final = out / "metrics.json"
    if final.exists():
        final.unlink()  # the folder is being redone: never leave an old, matching metrics.json
    w = result.world
    save_map(out / "map", result.prob_world, w.resolution, (w.origin_x, w.origin_y, 0.0),
             mode="trinary", occupied_thresh=mx.OCCUPIED_ABOVE, free_thresh=mx.FREE_BELOW)
    np.savez_compressed(out / "map_prob.npz", prob_world=result.prob_world.astype(np.float32))
    np.savez_compressed(out / "history.npz", entropy=result.entropy,
                        n_clusters=result.n_clusters, coverage=result.coverage,
                        **{f"diversity_{k}": v for k, v in result.diversity.items()},
                        pos_err=result.pos_err,
                        head_err_deg=result.head_err_deg, controls=result.controls,
                        collided=result.collided)
    steps = np.arange(len(result.est_world), dtype=np.float64)
    label = f"{result.metrics['world']} planner {result.config.planner} seed {result.config.seed}"
    write_tum(out / "trajectory_est.tum", steps, result.est_world,
              header=f"estimated trajectory (world frame), {label}")
    write_tum(out / "trajectory_true.tum", steps, result.true_world,
              header=f"true trajectory (world frame), {label}")
    if result.config.figures:
        from experiments.figures.batch import plot_final_map
        from experiments.figures.diversity import plot_diversity

        plot_final_map(out / "map.png", result)
        plot_diversity(out / "diversity.png", result.diversity, result.pos_err,
                       title=f"{label}: is the uncertainty honest?")
    if result.figure_decisions:
        from experiments.figures.decision import plot_decision

        for d in result.figure_decisions:
            plot_decision(out / f"decision_{d.index:03d}.png", d.prob,
                          result.grid, d.pose, d.candidates, chosen=d.chosen,
                          scores=d.scores, robot_radius=result.config.robot_radius,
                          title=f"decision {d.index} at step {d.step} ({d.trigger}): "
                                f"{d.candidates.n} candidates, {result.config.planner}")
    saved = [d for d in result.decisions if d.saved is not None]
    if saved:
        folder = out / "decisions"
        folder.mkdir(exist_ok=True)
        for d in saved:
            np.savez_compressed(folder / f"decision_{d.index:03d}.npz", **d.saved)
    write_json_atomic(final, result.metrics)
    return final

