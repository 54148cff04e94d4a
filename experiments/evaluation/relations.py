"""The relations metric of Kümmerle et al. (2009) and relative pose error over pose pairs.

One file, over 400 lines, because the relations metric and RPE share the pose arithmetic, the
time matching and the error statistics; a third of it is documentation of the metric's
conventions.

*On measuring the accuracy of SLAM algorithms* (Autonomous Robots 27(4), 2009) scores a
trajectory by relative poses between pairs of times: for each relation ``(t1, t2, D*)`` (the
true pose at ``t2`` seen from the pose at ``t1``) and the estimated robot poses ``X(t1)``,
``X(t2)``:

* ``D = X(t1)^-1 (+) X(t2)``, the estimated relative pose;
* translational error ``||trans(D) - trans(D*)||`` (m), rotational error
  ``|wrap(yaw(D) - yaw(D*))|`` (deg);
* reported as mean and sample standard deviation (``N - 1``) of the absolute and of the
  squared errors, with the count.

A relation file has one relation a line, ``t1 t2 x y z roll pitch yaw`` (metres, radians;
``z``, roll and pitch must be 0 for a planar trajectory; ``#`` lines are comments). Every
relation time must match a pose time of the trajectory (within ``time_tolerance``); a
trajectory with poses only at some scans is completed at every scan of its log by carrying
the last pose forward by the odometry (:func:`complete_trajectory`).

With a full reference trajectory instead (TUM), :func:`reference_relations` turns pairs of
its poses into relations as ``evo``'s RPE does: the estimate is associated to the reference
by time stamps (nearest within ``max_diff``), and pairs are ``delta`` apart, in frames or in
metres travelled along the reference (every pair from each start with ``all_pairs``, else
consecutive non-overlapping ones). The same errors then are ``evo``'s RPE translation and
rotation-angle errors for planar poses.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from experiments.errors import UserError
from experiments.io.text import finite_numbers, read_text

__all__ = [
    "JSON_KEYS",
    "Relations",
    "complete_trajectory",
    "evaluate",
    "match_times",
    "plot_errors",
    "read_relations",
    "read_trajectory",
    "reference_relations",
    "relation_errors",
    "summarize",
]

JSON_KEYS = ("relations", "trans_mean_m", "trans_std_m", "trans_sq_mean", "rot_mean_deg",
             "rot_std_deg", "rot_sq_mean")
"""The keys of the one-line ``--json`` output, in order."""


@dataclasses.dataclass(frozen=True)
class Relations:
    """Relative poses between pairs of times.

    Attributes:
        t1: ``(R,)`` times of the first poses.
        t2: ``(R,)`` times of the second poses.
        delta: ``(R, 3)`` the true pose at ``t2`` in the frame of the pose at ``t1``,
            ``(x, y, yaw)``.
        where: ``(R,)`` the source of each relation, for messages (e.g. ``"file: line 3"``).
    """

    t1: np.ndarray
    t2: np.ndarray
    delta: np.ndarray
    where: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.t1.shape[0])


def _wrap(a):
    w = (np.asarray(a, np.float64) + np.pi) % (2.0 * np.pi) - np.pi
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


def _between(a, b):
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(b[..., 2] - a[..., 2])], axis=-1)


def read_relations(path) -> Relations:
    """Read a relations file (module docstring).

    Raises:
        UserError: a missing file, a line without 8 numbers, a non-zero ``z``/roll/pitch, no
            relations.
    """
    path = Path(path)
    text = read_text(path, "relations file")
    rows, where = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        v = finite_numbers(s.split(), 8)
        if v is None:
            raise UserError(f"{path}: line {lineno}: expected 8 numbers "
                            f"'t1 t2 x y z roll pitch yaw', got {s[:80]!r}")
        if max(abs(v[4]), abs(v[5]), abs(v[6])) > 1e-9:
            raise UserError(f"{path}: line {lineno}: z, roll and pitch must be 0 (a planar "
                            f"relation), got {v[4]}, {v[5]}, {v[6]}")
        rows.append(v)
        where.append(f"{path}: line {lineno}")
    if not rows:
        raise UserError(f"{path}: no relations")
    a = np.asarray(rows, np.float64)
    return Relations(t1=a[:, 0], t2=a[:, 1], delta=a[:, [2, 3, 7]], where=tuple(where))


def read_trajectory(path):
    """Read a trajectory: TUM (8 columns), ``t x y theta`` (4 columns) or a CARMEN log.

    A CARMEN log's pose of a scan is its ``FLASER``/``RLASER`` ``x y theta`` or its
    ``ROBOTLASER1`` robot pose (what a corrected log carries).

    Returns:
        ``(times (T,), poses (T, 3))`` float64, in file order.

    Raises:
        UserError: a file that is none of these, a line of the wrong width.
    """
    from experiments.recorded.carmen import open_text

    path = Path(path)
    with open_text(path) as f:
        try:
            lines = f.read().splitlines()
        except UnicodeDecodeError:
            raise UserError(f"{path}: not a text trajectory file") from None
    body = [(i, ln.split()) for i, ln in enumerate(lines, start=1)
            if ln.strip() and not ln.lstrip().startswith("#")]
    if not body:
        raise UserError(f"{path}: no poses")
    if body[0][1][0].isalpha():
        return _carmen_poses(path, body)
    width = len(body[0][1])
    if width not in (4, 8):
        raise UserError(f"{path}: line {body[0][0]}: expected a TUM line (8 numbers) or "
                        f"'t x y theta' (4), got {len(body[0][1])} fields")
    if width == 8:
        from experiments.io.tum import read_tum

        return read_tum(path)
    rows = []
    for lineno, tok in body:
        v = finite_numbers(tok, 4)
        if v is None:
            raise UserError(f"{path}: line {lineno}: expected 4 numbers 't x y theta'")
        rows.append(v)
    a = np.asarray(rows, np.float64)
    return a[:, 0], np.stack([a[:, 1], a[:, 2], _wrap(a[:, 3])], axis=1)


def _carmen_poses(path, body):
    times, poses = [], []
    for lineno, tok in body:
        kind = tok[0]
        try:
            if kind in ("FLASER", "RLASER"):
                n = int(tok[1])
                poses.append([float(v) for v in tok[2 + n:2 + n + 3]])
                times.append(float(tok[2 + n + 6]))
            elif kind in ("ROBOTLASER1", "ROBOTLASER2"):
                n = int(tok[8])
                m = int(tok[9 + n])
                lo = 10 + n + m
                poses.append([float(v) for v in tok[lo + 3:lo + 6]])
                times.append(float(tok[lo + 11]))
        except (ValueError, IndexError):
            raise UserError(f"{path}: line {lineno}: a malformed {kind} line") from None
    if not times:
        raise UserError(f"{path}: no FLASER or ROBOTLASER1 poses in this CARMEN log")
    return np.asarray(times), np.asarray(poses, np.float64)


def match_times(query, times, tolerance: float):
    """Index of the nearest of ``times`` for each of ``query``, and whether it is close enough.

    Args:
        query: ``(R,)`` times to find.
        times: ``(T,)`` candidate times (any order).
        tolerance: the largest accepted difference (s).

    Returns:
        ``(index (R,) int, ok (R,) bool, gap (R,))``.
    """
    times = np.asarray(times, np.float64)
    order = np.argsort(times, kind="stable")
    st = times[order]
    q = np.asarray(query, np.float64)
    pos = np.clip(np.searchsorted(st, q), 1, max(len(st) - 1, 1))
    lo = np.clip(pos - 1, 0, len(st) - 1)
    hi = np.clip(pos, 0, len(st) - 1)
    pick = np.where(np.abs(st[lo] - q) <= np.abs(st[hi] - q), lo, hi)
    gap = np.abs(st[pick] - q)
    return order[pick], gap <= tolerance, gap


def complete_trajectory(times, poses, log):
    """A pose at every scan of ``log``: the trajectory's own where it has one (by time), else
    its last pose carried forward by the odometry increment since that scan.

    Args:
        times: ``(T,)`` the trajectory's times (each a scan time of the log).
        poses: ``(T, 3)`` its poses.
        log: a :class:`~experiments.recorded.log.RecordedLog`.

    Returns:
        ``(scan_times (N,), poses (N, 3))``.

    Raises:
        UserError: a trajectory time that is no scan time, no pose at the first scan's time or
            before it.
    """
    from experiments.recorded.run import carry_forward

    idx, ok, gap = match_times(times, log.times, 1e-4)
    if not np.all(ok):
        i = int(np.argmin(ok))
        raise UserError(f"trajectory pose {i + 1} (time {times[i]:.6f}) is no scan time of "
                        f"{log.source} (nearest {gap[i]:.4f} s away)")
    order = np.argsort(idx, kind="stable")
    chosen = idx[order]
    if chosen[0] != 0:
        # Scans before the first pose have none: start the carry at the first pose.
        first = int(chosen[0])
        cf = carry_forward(log.odom[first:], chosen - first, np.asarray(poses)[order])
        out = np.full((log.n_scans, 3), np.nan)
        out[first:] = cf
        return log.times, out
    return log.times, carry_forward(log.odom, chosen, np.asarray(poses)[order])


def relation_errors(x1, x2, delta):
    """Per-relation errors: ``(trans (R,) m, rot (R,) deg)`` for poses at ``t1``, ``t2``.

    Args:
        x1: ``(R, 3)`` estimated poses at ``t1``.
        x2: ``(R, 3)`` at ``t2``.
        delta: ``(R, 3)`` the true relative poses.
    """
    d = _between(np.asarray(x1, np.float64), np.asarray(x2, np.float64))
    delta = np.asarray(delta, np.float64)
    trans = np.hypot(d[:, 0] - delta[:, 0], d[:, 1] - delta[:, 1])
    rot = np.degrees(np.abs(_wrap(d[:, 2] - delta[:, 2])))
    return trans, rot


def _std(x):
    return float(np.std(x, ddof=1)) if x.shape[0] > 1 else float("nan")


def summarize(trans, rot) -> dict:
    """Means and sample standard deviations of the absolute and squared errors, and the count.

    Returns:
        ``{"relations", "trans_mean_m", "trans_std_m", "trans_sq_mean", "trans_sq_std",
        "rot_mean_deg", "rot_std_deg", "rot_sq_mean", "rot_sq_std"}`` (squared errors in m^2
        and deg^2).
    """
    t = np.asarray(trans, np.float64)
    r = np.asarray(rot, np.float64)
    return {
        "relations": int(t.shape[0]),
        "trans_mean_m": float(np.mean(t)), "trans_std_m": _std(t),
        "trans_sq_mean": float(np.mean(t * t)), "trans_sq_std": _std(t * t),
        "rot_mean_deg": float(np.mean(r)), "rot_std_deg": _std(r),
        "rot_sq_mean": float(np.mean(r * r)), "rot_sq_std": _std(r * r),
    }


def evaluate(relations: Relations, times, poses, time_tolerance: float = 1e-4,
             allow_unmatched: bool = False):
    """Score a trajectory on relations.

    Args:
        relations: from :func:`read_relations` or :func:`reference_relations`.
        times: ``(T,)`` the trajectory's times.
        poses: ``(T, 3)`` its robot poses.
        time_tolerance: how far a relation time may be from a pose time (s).
        allow_unmatched: skip (and count) relations whose times match no pose instead of
            failing.

    Returns:
        ``(summary, details)``: :func:`summarize`'s dict plus ``"relations_unmatched"``, and a
        dict of per-relation arrays ``t1``, ``t2``, ``trans``, ``rot``.

    Raises:
        UserError: a relation time that matches no pose (unless ``allow_unmatched``), or none
            matching at all, or a matched pose that is not finite.
    """
    poses = np.asarray(poses, np.float64)
    i1, ok1, g1 = match_times(relations.t1, times, time_tolerance)
    i2, ok2, g2 = match_times(relations.t2, times, time_tolerance)
    ok = ok1 & ok2
    if not np.any(ok):
        raise UserError(f"no relation time matches a pose of the trajectory (the first, "
                        f"{relations.t1[0]:.6f}, is {g1[0]:.3f} s from the nearest pose): "
                        f"relations and trajectory are of different logs")
    if not np.all(ok) and not allow_unmatched:
        j = int(np.argmin(ok))
        t, g = (relations.t1[j], g1[j]) if not ok1[j] else (relations.t2[j], g2[j])
        raise UserError(f"{relations.where[j]}: time {t:.6f} matches no pose of the trajectory "
                        f"(nearest {g:.4f} s away; {int(np.sum(~ok))} of {len(relations)} "
                        f"relations unmatched)")
    x1, x2 = poses[i1[ok]], poses[i2[ok]]
    bad = ~(np.all(np.isfinite(x1), axis=1) & np.all(np.isfinite(x2), axis=1))
    if np.any(bad):
        j = int(np.nonzero(ok)[0][np.argmax(bad)])
        raise UserError(f"{relations.where[j]}: the trajectory has no finite pose at "
                        f"{relations.t1[j]:.6f} or {relations.t2[j]:.6f}")
    trans, rot = relation_errors(x1, x2, relations.delta[ok])
    summary = summarize(trans, rot)
    summary["relations_unmatched"] = int(np.sum(~ok))
    details = {"t1": relations.t1[ok], "t2": relations.t2[ok], "trans": trans, "rot": rot}
    return summary, details


def reference_relations(ref_times, ref_poses, est_times, delta: float = 1.0,
                        unit: str = "f", all_pairs: bool = False,
                        max_diff: float = 0.01) -> Relations:
    """Relations between pairs of reference poses, as ``evo``'s RPE pairs them.

    Only reference poses with an estimate within ``max_diff`` seconds take part (evo's time
    association); the relation times are the *estimate's* times of the associated poses.

    Args:
        ref_times: ``(T,)`` reference times.
        ref_poses: ``(T, 3)`` reference poses.
        est_times: ``(T',)`` the estimate's times.
        delta: the pair distance: frames (``unit="f"``, an integer) or metres travelled along
            the reference (``unit="m"``).
        unit: ``"f"`` or ``"m"``.
        all_pairs: pairs from every associated pose (else from every ``delta``-th one, evo's
            default).
        max_diff: the association tolerance (s).

    Returns:
        The :class:`Relations` (each ``where`` names the reference pose pair).
    """
    if unit not in ("f", "m"):
        raise UserError(f"delta unit must be 'f' (frames) or 'm' (metres), got {unit!r}")
    if not delta > 0 or (unit == "f" and delta != int(delta)):
        raise UserError(f"delta must be a positive {'integer' if unit == 'f' else 'number'}, "
                        f"got {delta}")
    rt = np.asarray(ref_times, np.float64)
    rp = np.asarray(ref_poses, np.float64)
    order = np.argsort(rt, kind="stable")
    rt, rp = rt[order], rp[order]
    idx, ok, _ = match_times(rt, est_times, max_diff)
    if not np.any(ok):
        raise UserError(f"no reference time is within {max_diff:g} s of an estimated pose: "
                        f"reference and estimate are of different runs")
    et = np.asarray(est_times, np.float64)[idx[ok]]
    rt, rp = rt[ok], rp[ok]
    n = rt.shape[0]
    if unit == "f":
        d = int(delta)
        starts = np.arange(0, n - d) if all_pairs else np.arange(0, n - d, d)
        ends = starts + d
    else:
        step = np.hypot(*np.diff(rp[:, :2], axis=0).T)
        dist = np.concatenate([[0.0], np.cumsum(step)])
        pairs = []
        i = 0
        while i < n:
            j = int(np.searchsorted(dist, dist[i] + delta, side="left"))
            if j >= n:
                break
            pairs.append((i, j))
            i = i + 1 if all_pairs else j
        starts = np.array([p[0] for p in pairs], np.int64)
        ends = np.array([p[1] for p in pairs], np.int64)
    if starts.size == 0:
        raise UserError(f"the reference has {n} associated poses: too few for pairs "
                        f"{delta:g} {unit} apart")
    rel = _between(rp[starts], rp[ends])
    where = tuple(f"reference poses {a + 1} and {b + 1}" for a, b in zip(starts, ends))
    return Relations(t1=et[starts], t2=et[ends], delta=rel, where=where)


def plot_errors(path, details: dict, summary: dict, title: str = "") -> None:
    """The translational and rotational error of each relation over time (by ``t2``).

    Args:
        path: output PNG.
        details: from :func:`evaluate`.
        summary: from :func:`evaluate`.
        title: the figure title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = float(min(np.min(details["t1"]), np.min(details["t2"])))
    t = np.asarray(details["t2"]) - t0
    span = np.abs(np.asarray(details["t2"]) - np.asarray(details["t1"]))
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for ax, key, unit, mean in ((axes[0], "trans", "m", summary["trans_mean_m"]),
                                (axes[1], "rot", "deg", summary["rot_mean_deg"])):
        sc = ax.scatter(t, details[key], c=span, s=4, cmap="viridis", norm=_lognorm(span))
        ax.axhline(mean, color="tab:red", lw=1, label=f"mean {mean:.4g} {unit}")
        ax.set_ylabel(f"{'translational' if key == 'trans' else 'rotational'} error ({unit})")
        ax.legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time of the relation's second pose (s from the first)")
    fig.colorbar(sc, ax=axes, label="relation span (s)")
    fig.suptitle(title or f"{summary['relations']} relations", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _lognorm(span):
    from matplotlib.colors import LogNorm

    lo = max(float(np.min(span)), 1e-3)
    hi = max(float(np.max(span)), lo * 10)
    return LogNorm(lo, hi)
