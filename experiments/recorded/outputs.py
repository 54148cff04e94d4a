"""The files of a mapped recorded log: the map, the trajectory, the corrected log, a figure, metrics.

:func:`write_outputs` writes, for a :class:`~experiments.recorded.run.LogMapResult`,
``map.pgm``/``map.yaml`` (ROS ``map_server``, the odometry frame of the first scan),
``trajectory_est.tum`` (one robot pose per scan, TUM time stamps = the scans' times),
``corrected.log`` (CARMEN, the scans with the corrected poses), ``map.png`` and
``metrics.json`` (last, atomically).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from experiments.recorded.run import LogMapResult

__all__ = ["write_outputs"]


def write_outputs(out, result: LogMapResult, extra_metrics: dict | None = None) -> Path:
    """Write the map, the trajectory, the corrected log, the figure and ``metrics.json``.

    Args:
        out: output folder (created).
        result: from :func:`map_log`.
        extra_metrics: more numbers for ``metrics.json`` (e.g. the relations error).

    Returns:
        The folder.
    """
    from experiments.io.mapio import save_map
    from experiments.io.tum import write_tum
    from experiments.recorded.carmen import write_carmen

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = result.options.resolution
    save_map(out / "map", np.clip(result.prob, 0.0, 1.0), res,
             (result.origin[0], result.origin[1], 0.0), mode="trinary")
    write_tum(out / "trajectory_est.tum", result.log.times, result.robot_poses,
              header=f"robot poses at every scan of {result.log.source}, map frame "
                     f"(odometry frame of the first scan); time stamps: the scans'")
    write_carmen(out / "corrected.log", result.log, result.robot_poses,
                 comment=f"scans of {result.log.source} with the poses corrected by jaxslam")
    metrics = result.metrics()
    if extra_metrics:
        metrics.update(extra_metrics)
    _plot(out / "map.png", result, metrics)
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps(metrics, indent=2))
    os.replace(tmp, out / "metrics.json")
    return out


def _plot(path, result: LogMapResult, metrics: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = result.prob
    h, w = p.shape
    res = result.options.resolution
    x0, y0 = result.origin
    extent = (x0, x0 + w * res, y0, y0 + h * res)
    fig, ax = plt.subplots(figsize=(8, 8 * h / max(w, 1) + 0.5))
    img = np.where(np.isnan(p), 0.5, p)
    ax.imshow(1.0 - img, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent,
              interpolation="nearest")
    sp = result.step_poses
    ax.plot(sp[:, 0], sp[:, 1], color="tab:blue", lw=0.8, label="estimated path")
    ax.plot(sp[0, 0], sp[0, 1], "o", color="tab:green", ms=5, label="start")
    title = (f"{metrics['scans_integrated']} of {metrics['scans_read']} scans, "
             f"S = {metrics['particles']}, {metrics['wall_time_s']:.0f} s")
    if "trans_mean_m" in metrics:
        title += (f"\nrelations: {metrics['trans_mean_m']:.4f} m, "
                  f"{metrics['rot_mean_deg']:.2f} deg")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
