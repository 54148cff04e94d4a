"""A picture of one planning decision, like the note's Figure 1.

The map estimate in grey scale (black = occupancy 1, white = 0), the frontier cells as magenta
dots, the robot as a green circle of its radius, every proposed path by its kind (exploration
orange, re-visit cyan) with its score written at its end, the chosen one thick and blue, and a
legend. Matplotlib with the Agg backend; writes a PNG.

Run ``python -m experiments.figures.decision OUT.png`` for a demonstration on a synthetic
partially explored map.
"""

from __future__ import annotations

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxslam.spec import GridSpec
from planning.candidates import Candidates
from planning.cells import check_map

__all__ = ["demo_decision", "plot_decision"]


def plot_decision(
    path,
    prob,
    spec: GridSpec,
    pose,
    candidates: Candidates,
    chosen: int | None = None,
    scores=None,
    robot_radius: float = 0.15,
    title: str | None = None,
    dpi: int = 120,
) -> None:
    """Save a PNG of a decision.

    Args:
        path: output file (PNG).
        prob: ``(H, W)`` map estimate (occupancy probability) in the map frame.
        spec: its grid.
        pose: ``(3,)`` estimated robot pose.
        candidates: the decision's :class:`planning.candidates.Candidates`.
        chosen: index of the chosen candidate (drawn in blue), or None.
        scores: ``(K,)`` the planner's score of each slot (written beside each path), or None.
        robot_radius: radius of the green robot circle (a.u.).
        title: optional title.
        dpi: resolution of the PNG.

    Raises:
        ValueError: on a malformed map or a chosen index that is not a candidate.
    """
    p = check_map(prob, spec)
    if chosen is not None and not 0 <= chosen < candidates.n:
        raise ValueError(f"chosen candidate {chosen} is not one of the {candidates.n} candidates")
    extent = spec.extent
    fig, ax = plt.subplots(figsize=(6, 6 * spec.height / spec.width + 0.4))
    ax.imshow(
        1.0 - p,
        cmap="gray",
        vmin=0.0,
        vmax=1.0,
        origin="lower",
        extent=extent,
        interpolation="nearest",
    )
    rows, cols = np.nonzero(candidates.frontiers.frontier)
    fx, fy = spec.cell_centre(rows, cols)
    ax.scatter(fx, fy, s=2, c="magenta", marker="s", linewidths=0, label="frontier cells")
    colours = {"explore": "orange", "revisit": "cyan"}
    labelled = set()
    for k, pts in enumerate(candidates.waypoints):
        kind = candidates.kinds[k]
        if k != chosen:
            label = None if kind in labelled else f"{kind} path"
            labelled.add(kind)
            ax.plot(pts[:, 0], pts[:, 1], color=colours.get(kind, "orange"), lw=1.0,
                    alpha=0.9, label=label)
        if scores is not None:
            ax.annotate(f"{k}: {float(scores[k]):.3g}", pts[-1], fontsize=6,
                        color="blue" if k == chosen else "black", xytext=(2, 2),
                        textcoords="offset points")
    if chosen is not None:
        pts = candidates.waypoints[chosen]
        ax.plot(pts[:, 0], pts[:, 1], color="blue", lw=2.0,
                label=f"chosen: {chosen} ({candidates.kinds[chosen]})")
        ax.plot(*pts[-1], marker="*", color="blue", ms=10)
    ax.add_patch(plt.Circle((pose[0], pose[1]), robot_radius, fill=False, color="lime", lw=2))
    ax.plot(
        [pose[0], pose[0] + 1.5 * robot_radius * np.cos(pose[2])],
        [pose[1], pose[1] + 1.5 * robot_radius * np.sin(pose[2])],
        color="lime",
        lw=2,
    )
    ax.set_xlim(extent[:2])
    ax.set_ylim(extent[2:])
    ax.set_aspect("equal")
    ax.set_xlabel("x (a.u.)")
    ax.set_ylabel("y (a.u.)")
    ax.plot([], [], color="lime", lw=2, label="robot")
    ax.legend(loc="upper right", fontsize=6, markerscale=2, framealpha=0.8)
    if title:
        ax.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def demo_decision():
    """A synthetic partly explored map with rooms, and its decision (map, spec, pose, cands)."""
    from planning.candidates import plan_candidates

    spec = GridSpec(height=200, width=250, resolution=0.02, origin_x=-1.0, origin_y=-1.0)
    p = np.full(spec.shape, 0.5)
    p[20:180, 20:230] = 0.12  # explored part
    p[20:180, 160:230] = 0.5  # not yet seen
    p[18:21, 18:232] = 0.99
    p[179:182, 18:232] = 0.99
    p[18:182, 18:21] = 0.99
    p[18:110, 100:103] = 0.99  # an inner wall with a door above
    p[140:182, 100:103] = 0.99
    pose = np.array([0.0, 0.0, 0.5])
    traj = np.stack([np.linspace(-0.4, 0.0, 60), np.linspace(1.9, 0.0, 60), np.zeros(60)], 1)
    return p, spec, pose, plan_candidates(p, spec, pose, traj)


if __name__ == "__main__":
    out = sys.argv[1] if len(sys.argv) > 1 else "decision.png"
    p, spec, pose, cands = demo_decision()
    plot_decision(
        out,
        p,
        spec,
        pose,
        cands,
        chosen=0 if cands.n else None,
        title=f"{cands.n} candidates: {', '.join(cands.kinds)}",
    )
    print(out)
