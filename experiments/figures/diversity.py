"""Is the filter's uncertainty honest? ESS, surviving ancestors, and the particles' spread
against the true error, over a run."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_diversity"]


def plot_diversity(path, diversity: dict, pos_err, title: str = "") -> None:
    """Three panels over the steps: ESS before resampling; distinct ancestors after it; the
    true position error beside the particles' position spread (their standard deviation), with
    the steps whose true pose fell outside the particles' 95 % region marked.

    Args:
        path: PNG file.
        diversity: ``ess``, ``unique_ancestors``, ``pose_spread``, ``pose_in_95``, ``(T,)``.
        pos_err: ``(T,)`` true position error (a.u.).
        title: figure title.
    """
    ess = np.asarray(diversity["ess"])
    t = np.arange(len(ess))
    fig, ax = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
    ax[0].plot(t, ess, lw=0.8)
    ax[0].set_ylabel("ESS before\nresampling")
    ax[1].plot(t, np.asarray(diversity["unique_ancestors"]), lw=0.8, color="tab:green")
    ax[1].set_ylabel("distinct\nancestors")
    err = np.asarray(pos_err)[: len(t)]
    ax[2].plot(t, err, lw=0.8, color="tab:red", label="true position error")
    ax[2].plot(t, np.asarray(diversity["pose_spread"]), lw=0.8, color="tab:blue",
               label="particles' position spread (1 sd)")
    out = ~np.asarray(diversity["pose_in_95"], dtype=bool)
    ax[2].plot(t[out], err[out], "k.", ms=2,
               label=f"outside the 95 % region ({100 * out.mean():.0f} % of steps)")
    ax[2].set_ylabel("a.u.")
    ax[2].set_xlabel("filter step")
    ax[2].legend(fontsize=7, loc="upper left")
    for a in ax:
        a.grid(alpha=0.3)
    if title:
        ax[0].set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
