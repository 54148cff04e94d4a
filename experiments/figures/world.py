"""The simulated world, a route, the true path and a few scans."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from experiments.sim.simulate import SimResult
    from experiments.sim.world import World

__all__ = ["plot_run"]


def plot_run(path, world: World, start_pose, waypoints, result: SimResult, n_beams: int,
             n_scans: int = 4, title: str = "") -> None:
    """Save a picture: the world, the route, the true path and ``n_scans`` scans.

    ``n_beams`` separates beam slots from clutter slots (drawn as crosses) in the scans.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x0, x1, y0, y1 = world.extent
    fig, ax = plt.subplots(figsize=(9, 9 * (y1 - y0) / (x1 - x0) + 0.6))
    ax.imshow(world.occupied, origin="lower", extent=world.extent, cmap="gray_r",
              interpolation="nearest")
    route = np.vstack([np.asarray(start_pose)[None, :2], waypoints])
    ax.plot(route[:, 0], route[:, 1], "--", color="tab:blue", lw=1, label="route")
    p = result.true_poses
    ax.plot(p[:, 0], p[:, 1], color="tab:red", lw=1.2, label="true path")
    idx = np.unique(np.linspace(0, len(p) - 1, n_scans).round().astype(int))
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(idx)))
    for c, k in zip(colours, idx):
        pose = p[k]
        r = np.asarray(result.scans.ranges[k], dtype=np.float64)
        b = np.asarray(result.scans.bearings[k], dtype=np.float64)
        m = np.asarray(result.scans.mask[k], dtype=bool)
        xs = pose[0] + r * np.cos(pose[2] + b)
        ys = pose[1] + r * np.sin(pose[2] + b)
        beam = m.copy()
        beam[n_beams:] = False
        clutter = m & ~beam
        ax.scatter(xs[beam], ys[beam], s=2, color=c, label=f"scan {k}")
        ax.scatter(xs[clutter], ys[clutter], s=8, marker="x", color=c)
        ax.plot(pose[0], pose[1], "o", color=c, ms=4)
    ax.plot(start_pose[0], start_pose[1], "^", color="tab:green", ms=9, label="start")
    hits = p[1:][result.collided]
    if len(hits):
        ax.plot(hits[:, 0], hits[:, 1], "kx", ms=7, label="collision")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (a.u.)")
    ax.set_ylabel("y (a.u.)")
    ax.set_title(title + "  (x: clutter returns)")
    ax.legend(loc="upper right", fontsize=7, markerscale=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
