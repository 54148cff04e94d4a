"""The comparison the note implies: planners on common seeds, paired differences to a baseline.

For each scenario, every planner (a ``renyi`` entry carries its alpha) runs the same ``n``
seeds (``derive_seed(base_seed, i)``). Per planner and scenario the table gives, over runs,
the mean of steps to 90 % and 95 % coverage, mean position error, map accuracy and the
collisions; and for each metric the mean paired difference to the baseline planner (default
``nearest``) with its two-sided 95 % confidence interval (Student's t on the per-seed
differences). A run that never reaches a coverage level leaves its seed out of that metric's
pairs; the count of pairs is reported.

"At equal coverage": a planner that ends later averages its position error over more steps,
so the table also compares ``position_error_to_coverage_90``, the mean position error over
the steps up to the one where the run first covers 90 % of the free space
(:func:`history_metrics`, from each run's ``history.npz``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy import stats

from experiments.batch.montecarlo import RunSpec, mc_runs
from experiments.errors import UserError
from experiments.metrics import steps_to_fraction
from experiments.mission.config import MissionConfig
from planning.planners import PLANNERS

__all__ = ["COMPARE_METRICS", "PlannerEntry", "compare_runs", "coverage_by_scenario",
           "coverage_curves", "first_run_paths", "history_metrics", "paired_table",
           "parse_planners", "read_histories", "run_parts"]

COMPARE_METRICS = ("steps_to_coverage_90", "steps_to_coverage_95", "mean_position_error",
                   "position_error_to_coverage_90", "map_accuracy", "collisions")
"""The metrics compared; lower is better for all but ``map_accuracy``."""


def history_metrics(history) -> dict:
    """The metrics a run's per-step history gives beyond its ``metrics.json``.

    Args:
        history: a mapping with ``coverage`` and ``pos_err``, one value per time step
            (``history.npz`` of a mission, index 0 the start).

    Returns:
        ``{"position_error_to_coverage_90": mean of pos_err[0..k]}``, ``k`` the first step
        with coverage >= 0.9 (None when the run never gets there).
    """
    cov = np.asarray(history["coverage"], np.float64)
    err = np.asarray(history["pos_err"], np.float64)
    if cov.shape != err.shape:
        raise ValueError(f"history: coverage {cov.shape} and pos_err {err.shape} differ in "
                         "length")
    k = steps_to_fraction(cov, 0.90)  # the same first step as steps_to_coverage_90
    return dict(position_error_to_coverage_90=None if k is None else float(err[:k + 1].mean()))


def coverage_curves(histories: dict[str, list], n_steps: int | None = None) -> dict:
    """Mean coverage against the time step, per planner label.

    A run that ended holds its final coverage for the rest of the curve (the robot stopped,
    the map stays), so every run counts at every step.

    Args:
        histories: label -> list of coverage series (each ``(T_i + 1,)``).
        n_steps: the curves' length (default: the longest run).

    Returns:
        label -> ``(n_steps + 1,)`` mean coverage.
    """
    longest = max((len(c) for cs in histories.values() for c in cs), default=1)
    n = longest if n_steps is None else n_steps + 1
    out = {}
    for label, series in histories.items():
        padded = [np.concatenate([np.asarray(c, np.float64)[:n],
                                  np.full(max(0, n - len(c)), float(c[-1]))]) for c in series]
        out[label] = np.mean(padded, axis=0)
    return out


def read_histories(out: Path, runs: Sequence[RunSpec]) -> dict[str, dict]:
    """Each run's ``history.npz`` in a batch folder (name -> arrays); runs without one are
    left out."""
    hist = {}
    for r in runs:
        f = Path(out) / r.name / "history.npz"
        if f.is_file():
            with np.load(f) as h:
                hist[r.name] = {k: h[k] for k in ("coverage", "pos_err") if k in h.files}
    return hist


@dataclasses.dataclass(frozen=True)
class PlannerEntry:
    """A planner of the comparison (``alpha`` for ``renyi`` only)."""

    planner: str
    alpha: float | None = None

    @property
    def label(self) -> str:
        return self.planner if self.alpha is None else f"{self.planner}_a{self.alpha:g}"


def parse_planners(text: str) -> list[PlannerEntry]:
    """``"renyi:0.5,renyi:2,nearest,explore_lite"`` -> entries.

    Raises:
        UserError: an unknown planner, a bad or negative alpha, an alpha on a baseline.
    """
    out = []
    for item in (s.strip() for s in text.split(",") if s.strip()):
        name, _, alpha = item.partition(":")
        if name not in PLANNERS:
            raise UserError(f"--planners: unknown planner {name!r}; known: {', '.join(PLANNERS)}")
        if alpha and name != "renyi":
            raise UserError(f"--planners: only renyi takes an alpha, got {item!r}")
        if name == "renyi":
            try:
                a = float(alpha) if alpha else 0.5
            except ValueError:
                raise UserError(f"--planners: bad alpha in {item!r}") from None
            if not (math.isfinite(a) and a >= 0):
                raise UserError(f"--planners: alpha must be finite and >= 0, got {item!r}")
            out.append(PlannerEntry("renyi", a))
        else:
            out.append(PlannerEntry(name))
    if len({e.label for e in out}) != len(out):
        raise UserError(f"--planners: an entry is given twice in {text!r}")
    return out


def compare_runs(base: MissionConfig, scenarios: Sequence[str],
                 planners: Sequence[PlannerEntry], n_runs: int) -> list[RunSpec]:
    """The batch: ``<scenario>/<planner label>/run_<i>``, run ``i`` on the same seed in every
    scenario and planner."""
    runs = []
    for sc in scenarios:
        for e in planners:
            cfg = dataclasses.replace(base, scenario=sc, world=None, start=None,
                                      planner=e.planner,
                                      alpha=base.alpha if e.alpha is None else e.alpha)
            runs += [RunSpec(f"{sc}/{e.label}/{r.name}", r.config) for r in mc_runs(cfg, n_runs)]
    return runs


def run_parts(name: str) -> tuple[str, str, str]:
    """``"<scenario>/<planner label>/run_<i>"`` (:func:`compare_runs`) -> its three parts."""
    sc, label, run = name.split("/")
    return sc, label, run


def coverage_by_scenario(runs: Sequence[RunSpec], histories: dict) -> dict:
    """scenario -> :func:`coverage_curves` of its planners, from :func:`read_histories`."""
    series = {}
    for r in runs:
        sc, label, _ = run_parts(r.name)
        series.setdefault(sc, {})
        if r.name in histories:
            series[sc].setdefault(label, []).append(histories[r.name]["coverage"])
    return {sc: coverage_curves(by_label) for sc, by_label in series.items()}


def first_run_paths(out: Path, runs: Sequence[RunSpec]) -> dict:
    """scenario -> planner label -> ``(T, 2)`` true positions of the first run (by index)."""
    from experiments.io.tum import read_tum

    first = run_parts(runs[0].name)[2]
    paths = {}
    for r in runs:
        sc, label, name = run_parts(r.name)
        f = Path(out) / r.name / "trajectory_true.tum"
        if name == first and f.is_file():
            paths.setdefault(sc, {})[label] = read_tum(f)[1][:, :2]
    return paths


def mean_interval(diff) -> tuple[float | None, float | None, float | None]:
    """``(mean, low, high)``: the mean of ``diff`` and its 95 % Student-t interval (``None``
    where there are too few values)."""
    diff = np.asarray(diff, dtype=np.float64)
    if diff.size == 0:
        return None, None, None
    mean = float(diff.mean())
    if diff.size < 2:
        return mean, None, None
    half = float(stats.t.ppf(0.975, diff.size - 1) * diff.std(ddof=1) / math.sqrt(diff.size))
    return mean, mean - half, mean + half


def paired_table(runs: Sequence[RunSpec], metrics: Sequence[dict],
                 baseline: str = "nearest") -> list[dict]:
    """One row per scenario and planner: each metric's mean over runs, and its mean paired
    difference to ``baseline`` (a planner label) with the 95 % interval and the pair count."""
    by = {}
    for r, m in zip(runs, metrics):
        sc, label, _ = run_parts(r.name)
        by.setdefault((sc, label), {})[m["seed"]] = m
    rows = []
    for (sc, label), ms in by.items():
        base = by.get((sc, baseline))
        row = dict(scenario=sc, planner=label, runs=len(ms))
        for k in COMPARE_METRICS:
            vals = np.array([float(m[k]) for m in ms.values() if m.get(k) is not None])
            row[k] = float(vals.mean()) if vals.size else None
            row[f"{k}_reached"] = int(vals.size)
            if base is None or label == baseline:
                continue
            pairs = [(float(m[k]), float(base[s][k])) for s, m in ms.items()
                     if s in base and m.get(k) is not None and base[s].get(k) is not None]
            d = np.array([a - b for a, b in pairs])
            mean, lo, hi = mean_interval(d)
            row[f"{k}_diff"], row[f"{k}_ci_low"], row[f"{k}_ci_high"] = mean, lo, hi
            row[f"{k}_pairs"] = len(pairs)
        rows.append(row)
    return rows
