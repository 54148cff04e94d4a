"""Does the particle cloud hold the error the missions accumulate? A random-walk fit.

A mission's position error grows along the route; an honest particle cloud grows with it. This
reads the histories of a batch (``run_*/history.npz`` of ``jaxslam mc``: ``pos_err``,
``diversity_pose_spread``, ``diversity_pose_in_95``), fits the mean squared position error over
the runs, step by step, to a random walk ``E|e_t|^2 = a t`` (least squares through the origin
over steps ``t0 .. steps``), and sets beside it the particles' position spread (the square root
of the trace of their position covariance) and how often the true pose lies in their 95 %
region. An error that follows ``sqrt(a t)`` while the spread stays near ``sqrt(a)``, one step's
increment, is a cloud that forgets the drift its ancestry carried.

    python -m experiments.study.drift RUNS [--steps 200] [--t0 10] [--out drift.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

__all__ = ["drift_table", "fit_random_walk", "load_histories", "main"]


def fit_random_walk(errors: np.ndarray, t0: int = 10) -> float:
    """The ``a`` of ``E|e_t|^2 = a t`` fitted to ``errors`` ``(R, T)`` (runs by steps) over
    steps ``t0 .. T-1``: ``sum_t m_t t / sum_t t^2`` with ``m_t`` the mean square over runs."""
    errors = np.asarray(errors, dtype=np.float64)
    if errors.ndim != 2 or errors.shape[1] <= t0 or t0 < 1:
        raise ValueError(f"errors must be (runs, steps) with more than t0 = {t0} >= 1 steps, "
                         f"got shape {errors.shape}")
    t = np.arange(errors.shape[1], dtype=np.float64)[t0:]
    m = np.mean(errors[:, t0:] ** 2, axis=0)
    return float(np.sum(m * t) / np.sum(t * t))


def load_histories(folder, steps: int) -> dict:
    """``pos_err``, ``spread`` and ``inside`` ``(R, steps + 1)`` of the runs in ``folder`` that
    lasted at least ``steps`` steps (shorter runs are left out, and counted in ``short``)."""
    folder = Path(folder)
    files = sorted(folder.glob("run_*/history.npz"))
    if not files:
        raise ValueError(f"no run_*/history.npz under {folder}")
    out = {"pos_err": [], "spread": [], "inside": [], "short": 0}
    for f in files:
        with np.load(f) as z:
            if z["pos_err"].shape[0] <= steps:
                out["short"] += 1
                continue
            out["pos_err"].append(z["pos_err"][: steps + 1])
            out["spread"].append(z["diversity_pose_spread"][: steps + 1])
            out["inside"].append(z["diversity_pose_in_95"][: steps + 1])
    if not out["pos_err"]:
        raise ValueError(f"none of the {len(files)} runs under {folder} lasted {steps} steps")
    for k in ("pos_err", "spread", "inside"):
        out[k] = np.stack(out[k]).astype(np.float64)
    return out


def drift_table(hist: dict, t0: int = 10, at=(10, 30, 60, 100, 150, 200)) -> dict:
    """The fit and its table for :func:`load_histories`'s arrays: ``a``, ``step_sd``
    (``sqrt(a)``), ``runs``, ``short`` and ``rows``, per step in ``at``: the rms error,
    ``sqrt(a t)``, the median spread and the fraction of runs with the true pose inside."""
    a = fit_random_walk(hist["pos_err"], t0)
    n = hist["pos_err"].shape[1]
    rows = []
    for t in (t for t in at if t < n):
        rms = float(np.sqrt(np.mean(hist["pos_err"][:, t] ** 2)))
        rows.append(dict(step=int(t), rms_error=rms, random_walk=float(np.sqrt(a * t)),
                         spread=float(np.median(hist["spread"][:, t])),
                         inside=float(np.mean(hist["inside"][:, t]))))
    return dict(a=a, step_sd=float(np.sqrt(a)), runs=int(hist["pos_err"].shape[0]),
                short=int(hist["short"]), rows=rows)


def _figure(hist: dict, table: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(hist["pos_err"].shape[1])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, np.sqrt(np.mean(hist["pos_err"] ** 2, axis=0)), label="rms position error")
    ax.plot(t, np.sqrt(table["a"] * t), "--",
            label=f"random walk, {table['step_sd']:.4f} a.u. a step")
    ax.plot(t, np.median(hist["spread"], axis=0), label="particles' position spread (median)")
    ax.set_xlabel("step")
    ax.set_ylabel("a.u.")
    ax.set_title(f"{table['runs']} runs")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", help="a batch folder of jaxslam mc (run_*/history.npz)")
    p.add_argument("--steps", type=int, default=200, help="steps fitted (runs this long)")
    p.add_argument("--t0", type=int, default=10, help="first step fitted")
    p.add_argument("--out", default=None, help="figure (PNG); default RUNS/drift.png")
    args = p.parse_args(argv)
    if args.steps <= args.t0 or args.t0 < 1:
        print(f"error: --steps {args.steps} must exceed --t0 {args.t0} >= 1", file=sys.stderr)
        return 2
    try:
        hist = load_histories(args.runs, args.steps)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = drift_table(hist, args.t0)
    print(f"{table['runs']} runs of at least {args.steps} steps ({table['short']} shorter left "
          f"out); random walk fitted on steps {args.t0}-{args.steps}: "
          f"{table['step_sd']:.4f} a.u. a step")
    print("| step | rms position error | sqrt(a t) | particles' spread (median) | "
          "true pose in the 95 % region |")
    print("|---|---|---|---|---|")
    for r in table["rows"]:
        print(f"| {r['step']} | {r['rms_error']:.4f} | {r['random_walk']:.4f} | "
              f"{r['spread']:.4f} | {r['inside']:.2f} |")
    out = Path(args.out) if args.out else Path(args.runs) / "drift.png"
    _figure(hist, table, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
