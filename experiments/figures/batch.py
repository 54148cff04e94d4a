"""The note's result figures: 3 (final map and path), 4a, 4b, 5a, 5b (Monte Carlo) and a sweep.

All pictures are in the world frame (the estimate carried through the known start pose), in
grey scale with black for occupancy 1, as the note's. Matplotlib with the Agg backend; each
function writes one PNG and closes its figure.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

__all__ = [
    "SWEEP_METRICS",
    "mean_over_runs",
    "plot_entropy_vs_duration",
    "plot_errors_over_time",
    "plot_final_map",
    "plot_map_mean",
    "plot_map_variance",
    "plot_sweep",
]


def _world_axes(world, width_in: float = 7.0):
    x0, x1, y0, y1 = world.extent
    fig, ax = plt.subplots(figsize=(width_in, width_in * (y1 - y0) / (x1 - x0) + 0.7))
    return fig, ax, (x0, x1, y0, y1)


def _finish(fig, ax, extent, path, dpi):
    ax.set_xlim(extent[:2])
    ax.set_ylim(extent[2:])
    ax.set_aspect("equal")
    ax.set_xlabel("x (a.u.)")
    ax.set_ylabel("y (a.u.)")
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_final_map(path, result, dpi: int = 100) -> None:
    """Figure 3: the final map estimate with the estimated path (blue) and the true path.

    Args:
        path: output PNG.
        result: a :class:`experiments.mission.MissionResult`.
        dpi: resolution.
    """
    fig, ax, ext = _world_axes(result.world)
    ax.imshow(1.0 - result.prob_world, cmap="gray", vmin=0, vmax=1, origin="lower", extent=ext,
              interpolation="nearest")
    t = result.true_world
    e = result.est_world
    ax.plot(t[:, 0], t[:, 1], "--", color="tab:red", lw=0.9, label="true path")
    ax.plot(e[:, 0], e[:, 1], color="tab:blue", lw=1.6, label="estimated path")
    ax.plot(t[0, 0], t[0, 1], "o", color="tab:green", ms=7, label="start")
    hits = t[1:][result.collided] if len(result.collided) else np.zeros((0, 3))
    if len(hits):
        ax.plot(hits[:, 0], hits[:, 1], "kx", ms=8, label="collision")
    m = result.metrics
    ax.set_title(f"{m['world']}, {m['planner']}, seed {m['seed']}: {m['steps']} steps, "
                 f"entropy {m['final_entropy']:.3f}, coverage {100 * m['coverage']:.1f} %",
                 fontsize=9)
    ax.legend(loc="upper right", fontsize=7)
    _finish(fig, ax, ext, path, dpi)


def mean_over_runs(series: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and standard deviation over runs at each step, over the runs still going.

    Args:
        series: one ``(T_r,)`` array per run (runs differ in length).

    Returns:
        ``(mean (T,), std (T,), count (T,))`` with ``T = max T_r``; at step ``k`` only the
        runs with ``T_r > k`` count.
    """
    if not series:
        raise ValueError("need at least one run")
    n = max(len(s) for s in series)
    a = np.full((len(series), n), np.nan)
    for i, s in enumerate(series):
        a[i, : len(s)] = s
    count = np.sum(np.isfinite(a), axis=0)
    mean = np.nanmean(a, axis=0)
    dev = a - mean[None, :]
    std = np.sqrt(np.nansum(dev**2, axis=0) / np.maximum(count - 1, 1))
    return mean, np.where(count > 1, std, 0.0), count


def plot_errors_over_time(path, pos_errs: list, head_errs: list, title: str = "",
                          dpi: int = 100) -> None:
    """Figure 4a: position (a.u.) and heading (deg) errors over time, averaged over runs.

    Args:
        path: output PNG.
        pos_errs, head_errs: one ``(T_r + 1,)`` array per run.
        title: figure title.
    """
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for ax, series, label in ((axes[0], pos_errs, "position error (a.u.)"),
                              (axes[1], head_errs, "heading error (deg)")):
        mean, std, _ = mean_over_runs(series)
        k = np.arange(len(mean))
        for s in series:
            ax.plot(np.arange(len(s)), s, color="0.8", lw=0.5)
        ax.plot(k, mean, color="tab:blue", lw=1.6, label=f"mean over runs ({len(series)})")
        ax.fill_between(k, np.maximum(mean - std, 0), mean + std, color="tab:blue", alpha=0.2,
                        label="+- 1 std")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[1].set_xlabel("time step (mean over the runs still going)")
    if title:
        axes[0].set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_entropy_vs_duration(path, steps, entropy, terminated=None, title: str = "",
                             dpi: int = 100) -> None:
    """Figure 4b: final map entropy against mission duration, one point per run.

    Args:
        steps: ``(R,)`` durations in steps.
        entropy: ``(R,)`` final whole-grid entropies (bits per cell).
        terminated: ``(R,)`` bool, runs ended by the frontier criterion (others drawn as x).
    """
    steps = np.asarray(steps, dtype=np.float64)
    entropy = np.asarray(entropy, dtype=np.float64)
    term = np.ones(len(steps), bool) if terminated is None else np.asarray(terminated, bool)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.scatter(steps[term], entropy[term], s=22, color="tab:blue", label="frontier criterion")
    if (~term).any():
        ax.scatter(steps[~term], entropy[~term], s=30, marker="x", color="tab:red",
                   label="other end (step cap / unreachable)")
    ax.set_xlabel("duration (time steps)")
    ax.set_ylabel("final map entropy (bits per cell)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_map_mean(path, mean, world, n_runs: int, dpi: int = 100) -> None:
    """Figure 5a: the average estimated map over runs (world frame)."""
    fig, ax, ext = _world_axes(world)
    im = ax.imshow(1.0 - np.asarray(mean), cmap="gray", vmin=0, vmax=1, origin="lower",
                   extent=ext, interpolation="nearest")
    cb = fig.colorbar(im, ax=ax, fraction=0.03)
    cb.set_label("1 - mean occupancy")
    ax.set_title(f"average estimated map over {n_runs} runs", fontsize=10)
    _finish(fig, ax, ext, path, dpi)


def plot_map_variance(path, var, world, n_runs: int, dpi: int = 100) -> None:
    """Figure 5b: the variance over runs of the estimated map (world frame)."""
    fig, ax, ext = _world_axes(world)
    im = ax.imshow(np.asarray(var), cmap="magma", vmin=0, origin="lower", extent=ext,
                   interpolation="nearest")
    cb = fig.colorbar(im, ax=ax, fraction=0.03)
    cb.set_label("variance of occupancy")
    ax.set_title(f"variance of the estimated map over {n_runs} runs", fontsize=10)
    _finish(fig, ax, ext, path, dpi)


SWEEP_METRICS = (
    ("steps", "duration (steps)"),
    ("final_entropy", "final entropy (bits/cell)"),
    ("coverage", "coverage"),
    ("mean_position_error", "mean position error (a.u.)"),
    ("mean_heading_error_deg", "mean heading error (deg)"),
    ("path_length", "path length (a.u.)"),
)


def plot_sweep(path, groups: list, dpi: int = 100) -> None:
    """Each metric against alpha: the Renyi planner as a line with +- 1 std bars, every
    other planner (alpha does not enter it) as a horizontal line with a band.

    Args:
        path: output PNG.
        groups: dicts with ``planner``, ``alpha`` (None for a baseline), and for each metric
            of :data:`SWEEP_METRICS` a ``{"mean", "std", "median"}`` dict.
    """
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.5))
    renyi = sorted((g for g in groups if g["alpha"] is not None), key=lambda g: g["alpha"])
    others = [g for g in groups if g["alpha"] is None]
    alphas = np.array([g["alpha"] for g in renyi], dtype=np.float64)
    colours = plt.cm.tab10(np.arange(10))
    for ax, (key, label) in zip(axes.ravel(), SWEEP_METRICS):
        if len(renyi):
            m = np.array([g[key]["mean"] for g in renyi], dtype=np.float64)
            s = np.array([g[key]["std"] for g in renyi], dtype=np.float64)
            ax.errorbar(alphas, m, yerr=s, marker="o", color="tab:blue", capsize=3,
                        label="renyi")
        for c, g in zip(colours[1:], others):
            mu, sd = g[key]["mean"], g[key]["std"]
            ax.axhline(mu, color=c, lw=1.2, label=g["planner"])
            if len(alphas):
                ax.fill_between([alphas.min(), alphas.max()], mu - sd, mu + sd, color=c,
                                alpha=0.12)
        ax.set_xlabel("alpha")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes.ravel()[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
