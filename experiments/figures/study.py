"""Figures of the decision study (``jaxslam rescore``)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

__all__ = ["plot_rescore"]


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
