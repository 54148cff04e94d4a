"""Figure of an estimated map in the world frame with the true and estimated paths."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

__all__ = ["plot_map"]


def plot_map(path, prob_world, world, true_poses=None, est_poses=None, title: str = "") -> None:
    """Save the map estimate (grey: black = occupied) with paths as a PNG.

    Args:
        path: output PNG.
        prob_world: ``(Hw, Ww)`` occupancy probabilities on the world grid.
        world: the :class:`~experiments.sim.world.World` (for the extent).
        true_poses: optional ``(T, 3)`` true path (red).
        est_poses: optional ``(T, 3)`` estimated path (blue, as in the note's Figure 3).
        title: the axes title.
    """
    x0, x1, y0, y1 = world.extent
    fig, ax = plt.subplots(figsize=(7.5, 7.5 * (y1 - y0) / max(x1 - x0, 1e-9) + 0.6))
    ax.imshow(1.0 - np.asarray(prob_world), cmap="gray", vmin=0, vmax=1, origin="lower",
              extent=(x0, x1, y0, y1), interpolation="nearest")
    if true_poses is not None:
        tp = np.asarray(true_poses)
        ax.plot(tp[:, 0], tp[:, 1], color="tab:red", lw=1.0, label="true path")
    if est_poses is not None:
        ep = np.asarray(est_poses)
        ax.plot(ep[:, 0], ep[:, 1], color="tab:blue", lw=1.2, label="estimated path")
        ax.plot(ep[0, 0], ep[0, 1], "o", color="tab:green", ms=6, label="start")
    ax.set_xlabel("x (a.u.)")
    ax.set_ylabel("y (a.u.)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
