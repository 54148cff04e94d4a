"""Figures of the decision study (``jaxslam rescore``)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

__all__ = ["plot_compare", "plot_compare_paths", "plot_coverage_curves", "plot_rescore"]


def plot_rescore(path, summary: list[dict]) -> None:
    """How often the choice changes, a re-visit wins and rewards tie, against alpha, per
    reward variant (``summary`` rows of :func:`experiments.study.rescore.summarise`)."""
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2), sharex=True)
    for v in dict.fromkeys(s["variant"] for s in summary):
        sel = [s for s in summary if s["variant"] == v]
        a = [s["alpha"] for s in sel]
        for ax, key in zip(axes, ("changed", "revisit_wins", "ties")):
            ax.plot(a, [100 * s[key] for s in sel], "o-", label=v)
    titles = (f"choice differs from {summary[0]['reference']}", "a re-visit wins",
              "best rewards tie")
    for ax, title in zip(axes, titles):
        ax.set_xscale("log")
        ax.set_xlabel("alpha")
        ax.set_ylabel("% of decisions")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(title="reward")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_compare(path, table: list[dict], baseline: str) -> None:
    """Each metric's mean paired difference to ``baseline`` with its 95 % interval, one
    panel per metric, planners along x, one colour per scenario (rows of
    :func:`experiments.study.compare.paired_table`)."""
    import numpy as np

    from experiments.study.compare import COMPARE_METRICS

    scenarios = list(dict.fromkeys(r["scenario"] for r in table))
    planners = [p for p in dict.fromkeys(r["planner"] for r in table) if p != baseline]
    fig, axes = plt.subplots(1, len(COMPARE_METRICS), figsize=(3.4 * len(COMPARE_METRICS), 3.4))
    width = 0.8 / max(len(scenarios), 1)
    for ax, k in zip(axes, COMPARE_METRICS):
        for j, sc in enumerate(scenarios):
            for i, p in enumerate(planners):
                row = next((r for r in table if r["scenario"] == sc and r["planner"] == p), None)
                if row is None or row.get(f"{k}_diff") is None:
                    continue
                d = row[f"{k}_diff"]
                lo, hi = row[f"{k}_ci_low"], row[f"{k}_ci_high"]
                err = None if lo is None else np.array([[d - lo], [hi - d]])
                ax.errorbar(i + (j - (len(scenarios) - 1) / 2) * width, d, yerr=err, fmt="o",
                            color=f"C{j}", capsize=3, label=sc if i == 0 else None)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xticks(range(len(planners)))
        ax.set_xticklabels(planners, rotation=30, ha="right", fontsize=7)
        ax.set_title(f"{k}\nminus {baseline}", fontsize=8)
        ax.grid(alpha=0.3)
    labels = {}
    for ax in axes:
        for h, label in zip(*ax.get_legend_handles_labels()):
            labels.setdefault(label, h)
    if labels:
        fig.legend(list(labels.values()), list(labels), fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_coverage_curves(path, curves: dict[str, dict]) -> None:
    """Mean coverage of the free space against the time step, one panel per scenario, one
    line per planner (``curves``: scenario -> label -> curve, from
    :func:`experiments.study.compare.coverage_curves`); dotted lines at 90 and 95 %."""
    import numpy as np

    fig, axes = plt.subplots(1, max(len(curves), 1), figsize=(4.2 * max(len(curves), 1), 3.4),
                             squeeze=False)
    for ax, (sc, by_label) in zip(axes[0], curves.items()):
        for j, (label, curve) in enumerate(by_label.items()):
            ax.plot(np.arange(len(curve)), 100 * np.asarray(curve), color=f"C{j}", label=label)
        for level in (90, 95):
            ax.axhline(level, color="k", lw=0.6, ls=":")
        ax.set_title(sc, fontsize=9)
        ax.set_xlabel("time step")
        ax.set_ylabel("free space covered, %")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("mean over the runs (a finished run holds its final coverage)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_compare_paths(path, worlds: dict, paths: dict[str, dict], title: str = "") -> None:
    """The true paths of one run per planner, one row per scenario over its ground truth
    (``worlds``: scenario -> :class:`~experiments.sim.world.World`; ``paths``: scenario ->
    label -> ``(T, 2)`` world-frame positions), coloured by time (start dark, end light)."""
    import numpy as np

    rows = [sc for sc in paths if paths[sc]]
    cols = max((len(paths[sc]) for sc in rows), default=1)
    fig, axes = plt.subplots(max(len(rows), 1), cols, figsize=(3.3 * cols, 3.1 * len(rows)),
                             squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for i, sc in enumerate(rows):
        world = worlds[sc]
        for j, (label, xy) in enumerate(paths[sc].items()):
            ax = axes[i, j]
            ax.set_axis_on()
            ax.imshow(world.occupied, origin="lower", extent=world.extent, cmap="gray_r",
                      interpolation="nearest")
            xy = np.asarray(xy)
            ax.scatter(xy[:, 0], xy[:, 1], c=np.arange(len(xy)), s=2, cmap="viridis")
            ax.set_title(f"{sc}: {label} ({len(xy) - 1} steps)", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_aspect("equal")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
