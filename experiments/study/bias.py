"""Do a batch's estimates share a bias? The signed error of its missions and the lag of its moves.

Islands and particles can only hold an error that differs from run to run; an error that every
run makes the same way (a bias of the filter's model, shared by all particles because they see
the same scans) lies outside any region fitted to them. This reads a batch folder of
``jaxslam mc`` or ``jaxslam compare`` (``run_*/trajectory_true.tum``, ``trajectory_est.tum``,
``metrics.json``'s ``start_pose`` and ``config.step_length``, ``history.npz``'s ``controls``,
``collided`` and ``coverage``) and reports:

* the truth minus the estimate in the **start frame** (``x`` along the start heading, ``y`` to
  its left), step by step: the mean over the runs with its 95 % Student-t interval and the
  fraction of runs above zero. Errors that scatter about the truth give intervals about zero;
  a shared bias gives an interval away from it;
* each straight move's error (the commanded move at full length, ``|dphi| < 0.05`` rad, no
  collision): the true relative motion minus the estimated one in the frame of the pose
  before it (:func:`jaxslam.se2_np.between`), so ``along > 0`` is an estimate that moved less
  far than the robot (a lag), grouped by how much of the map the step uncovered (the coverage
  gain, in quantile bins), with the mean, its interval and its share of the move.

    python -m experiments.study.bias RUNS [--at 1,10,20,40,60,100] [--bins 0.5,0.8]
        [--out RUNS/bias.png] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments.errors import UserError
from experiments.io.tum import read_tum
from experiments.study.compare import mean_interval
from jaxslam import se2_np

__all__ = ["bias_tables", "gain_bins", "load_runs", "main", "move_errors",
           "start_frame_errors", "straight_moves"]

STRAIGHT_TURN = 0.05
"""The largest ``|dphi|`` (rad) of a move counted as straight."""


def start_frame_errors(true_world, est_world, start_pose) -> np.ndarray:
    """``(T, 2)``: the truth minus the estimate, rotated into the start pose's frame."""
    true_world = np.asarray(true_world, dtype=np.float64)
    est_world = np.asarray(est_world, dtype=np.float64)
    phi = float(np.asarray(start_pose, dtype=np.float64)[2])
    d = true_world[:, :2] - est_world[:, :2]
    c, s = np.cos(phi), np.sin(phi)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def move_errors(true_world, est_world) -> np.ndarray:
    """``(T - 1, 3)``: each step's true relative motion minus the estimated one, each in the
    frame of its own pose before the step (``along``, ``left``, heading wrapped)."""
    true_world = np.asarray(true_world, dtype=np.float64)
    est_world = np.asarray(est_world, dtype=np.float64)
    dt = se2_np.between(true_world[:-1], true_world[1:])
    de = se2_np.between(est_world[:-1], est_world[1:])
    out = dt - de
    out[:, 2] = se2_np.wrap_angle(out[:, 2])
    return out


def straight_moves(controls, collided, step_length: float) -> np.ndarray:
    """``(T,)`` bool: the steps whose command was a full-length move turning less than
    :data:`STRAIGHT_TURN`, and that did not collide."""
    c = np.asarray(controls, dtype=np.float64)
    return ((np.abs(c[:, 0] - step_length) < 1e-9) & (np.abs(c[:, 1]) < STRAIGHT_TURN)
            & ~np.asarray(collided, dtype=bool))


def gain_bins(gains, bins=(0.5, 0.8)) -> list[tuple[float, float, np.ndarray]]:
    """``gains`` split at their ``bins`` quantiles: ``(low edge, high edge, mask)`` per bin.

    Bin k holds the gains in (edge k, edge k + 1], the first also its lower edge; a gain tied
    with an inner quantile falls in the lower bin, and a bin that ties leave empty is left out.
    """
    gains = np.asarray(gains, dtype=np.float64)
    if gains.size == 0:
        return []
    edges = [float(v) for v in np.quantile(gains, [0.0, *bins, 1.0])]
    which = np.searchsorted(np.asarray(edges[1:-1]), gains, side="left")
    return [(lo, hi, which == k) for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:]))
            if np.any(which == k)]


def load_runs(folder) -> list[dict]:
    """The finished runs under ``folder`` (any depth: a comparison's ``SCENARIO/PLANNER/run_*``
    or a batch's ``run_*``), each ``dict(name, start, true, est, controls, collided, gain,
    step_length)``."""
    folder = Path(folder)
    runs = []
    for m_path in sorted(folder.glob("**/run_*/metrics.json")):
        d = m_path.parent
        try:
            m = json.loads(m_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise UserError(f"{m_path}: not a readable metrics.json ({e})") from None
        if not all((d / f).is_file() for f in ("trajectory_true.tum", "trajectory_est.tum",
                                                "history.npz")):
            continue
        true = read_tum(d / "trajectory_true.tum")[1]
        est = read_tum(d / "trajectory_est.tum")[1]
        if true.shape != est.shape:
            raise UserError(f"{d}: the true and estimated trajectories have {len(true)} and "
                            f"{len(est)} poses")
        with np.load(d / "history.npz") as h:
            controls = np.asarray(h["controls"], dtype=np.float64)
            collided = np.asarray(h["collided"], dtype=bool)
            coverage = np.asarray(h["coverage"], dtype=np.float64)
        n = len(true) - 1
        if len(controls) != n or len(collided) != n or len(coverage) != n + 1:
            raise UserError(f"{d}: history.npz has {len(controls)} controls and "
                            f"{len(coverage)} coverages for {n + 1} poses")
        step = (m.get("config") or {}).get("step_length")
        runs.append(dict(name=str(d.relative_to(folder)), start=np.asarray(m["start_pose"]),
                         true=true, est=est, controls=controls, collided=collided,
                         gain=np.diff(coverage),
                         step_length=float(step) if step is not None
                         else float(np.max(np.abs(controls[:, 0]), initial=0.0))))
    if not runs:
        raise UserError(f"no finished run (run_*/metrics.json with its trajectories and "
                        f"history.npz) under {folder}")
    return runs


def _interval_row(values) -> dict:
    mean, lo, hi = mean_interval(values)
    return dict(n=int(np.size(values)), mean=mean, ci_low=lo, ci_high=hi)


def bias_tables(runs: list[dict], at=(1, 10, 20, 40, 60, 100), bins=(0.5, 0.8)) -> dict:
    """The two tables of the module docstring for :func:`load_runs`'s runs.

    Returns:
        ``dict(runs, start_frame=[{step, x: {n, mean, ci_low, ci_high, above}, y: ...}],
        moves=[{gain_low, gain_high, n, mean, ci_low, ci_high, share, left_mean}],
        moves_all={...})``; ``share`` is the mean along-track error over the mean true move.
    """
    errs = [start_frame_errors(r["true"], r["est"], r["start"]) for r in runs]
    start_rows = []
    for t in at:
        e = np.array([x[t] for x in errs if len(x) > t])
        if e.size == 0:
            continue
        row = dict(step=int(t))
        for i, axis in enumerate(("x", "y")):
            row[axis] = dict(_interval_row(e[:, i]), above=float(np.mean(e[:, i] > 0)))
        start_rows.append(row)
    picked = []
    for r in runs:
        straight = straight_moves(r["controls"], r["collided"], r["step_length"])
        err = move_errors(r["true"], r["est"])
        moved = se2_np.between(r["true"][:-1], r["true"][1:])[:, 0]
        picked.append(np.c_[err[straight, :2], r["gain"][straight], moved[straight]])
    moves = np.concatenate(picked) if picked else np.zeros((0, 4))

    def summary(sel, lo, hi):
        s = moves[sel]
        row = dict(gain_low=lo, gain_high=hi, **_interval_row(s[:, 0]))
        row["share"] = (float(s[:, 0].mean() / s[:, 3].mean()) if len(s) and s[:, 3].mean()
                        else None)
        row["left_mean"] = float(s[:, 1].mean()) if len(s) else None
        return row

    move_rows = [summary(sel, lo, hi) for lo, hi, sel in gain_bins(moves[:, 2], bins)]
    return dict(runs=len(runs), start_frame=start_rows, moves=move_rows,
                moves_all=summary(np.ones(len(moves), bool), None, None) if len(moves)
                else None)


def _fmt(row: dict, digits: int = 4) -> str:
    if row["mean"] is None:
        return "-"
    if row["ci_low"] is None:
        return f"{row['mean']:+.{digits}f}"
    return f"{row['mean']:+.{digits}f} [{row['ci_low']:+.{digits}f}, {row['ci_high']:+.{digits}f}]"


def _figure(runs: list[dict], tables: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    errs = [start_frame_errors(r["true"], r["est"], r["start"]) for r in runs]
    n = max(len(e) for e in errs)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4))
    for i, (axis, colour) in enumerate((("x (along the start heading)", "C0"),
                                        ("y (to its left)", "C1"))):
        mean, lo, hi = [], [], []
        steps = []
        for t in range(n):
            e = np.array([x[t, i] for x in errs if len(x) > t])
            if e.size < 3:
                break
            m, low, high = mean_interval(e)
            steps.append(t)
            mean.append(m)
            lo.append(low)
            hi.append(high)
        a0.plot(steps, mean, color=colour, label=axis)
        a0.fill_between(steps, lo, hi, color=colour, alpha=0.25)
    a0.axhline(0.0, color="k", lw=0.8)
    a0.set_xlabel("step")
    a0.set_ylabel("truth - estimate (a.u.), mean and 95 % interval")
    a0.set_title(f"start-frame error, {tables['runs']} runs")
    a0.legend()
    rows = tables["moves"]
    if rows:
        labels = [f"{r['gain_low']:.4f}-{r['gain_high']:.4f}\n(n={r['n']})" for r in rows]
        y = [r["mean"] for r in rows]
        err = [[r["mean"] - (r["ci_low"] if r["ci_low"] is not None else r["mean"]) for r in rows],
               [(r["ci_high"] if r["ci_high"] is not None else r["mean"]) - r["mean"]
                for r in rows]]
        a1.bar(range(len(rows)), y, yerr=err, capsize=4, color="C2")
        a1.set_xticks(range(len(rows)), labels, fontsize=8)
    a1.axhline(0.0, color="k", lw=0.8)
    a1.set_xlabel("coverage gained by the step")
    a1.set_ylabel("true minus estimated move along (a.u.)")
    a1.set_title("straight moves: the estimate's lag")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _floats(text: str, what: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UserError(f"{what} must be numbers separated by commas, got {text!r}") from None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", help="a batch or comparison folder (run_*/ with trajectories)")
    p.add_argument("--at", default="1,10,20,40,60,100", help="steps of the start-frame table")
    p.add_argument("--bins", default="0.5,0.8",
                   help="inner quantiles of the coverage gain that split the straight moves")
    p.add_argument("--out", default=None, help="figure (PNG); default RUNS/bias.png")
    p.add_argument("--json", default=None, metavar="FILE", help="write the tables here")
    args = p.parse_args(argv)
    try:
        at = tuple(int(v) for v in _floats(args.at, "--at"))
        bins = _floats(args.bins, "--bins")
        if any(t < 0 for t in at):
            raise UserError(f"--at steps must be >= 0, got {args.at!r}")
        if any(not 0.0 < q < 1.0 for q in bins) or list(bins) != sorted(set(bins)):
            raise UserError(f"--bins must be increasing quantiles in (0, 1), got {args.bins!r}")
        runs = load_runs(args.runs)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    tables = bias_tables(runs, at, bins)
    print(f"{tables['runs']} runs under {args.runs}")
    print("| step | runs | start-frame x: truth - estimate [95 %] | above 0 | "
          "y [95 %] | above 0 |")
    print("|---|---|---|---|---|---|")
    for r in tables["start_frame"]:
        print(f"| {r['step']} | {r['x']['n']} | {_fmt(r['x'])} | {r['x']['above']:.2f} | "
              f"{_fmt(r['y'])} | {r['y']['above']:.2f} |")
    print()
    print("| coverage gained by the step | straight moves | along: true - estimated move "
          "[95 %] | share of the move | left (mean) |")
    print("|---|---|---|---|---|")
    for r in tables["moves"] + ([dict(tables["moves_all"], all=True)]
                                if tables["moves_all"] else []):
        label = ("all" if r.get("all") else f"{r['gain_low']:.4f} - {r['gain_high']:.4f}")
        share = f"{100 * r['share']:+.2f} %" if r["share"] is not None else "-"
        print(f"| {label} | {r['n']} | {_fmt(r, 5)} | {share} | {r['left_mean']:+.5f} |")
    out = Path(args.out) if args.out else Path(args.runs) / "bias.png"
    _figure(runs, tables, out)
    print(f"wrote {out}")
    if args.json:
        Path(args.json).write_text(json.dumps(tables, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
