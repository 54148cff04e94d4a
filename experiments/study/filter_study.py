"""The filter's diversity study: settings x seeds on a scenario's route, one table.

Each seed's route is simulated once (the simulator's seed is the seed, as ``jaxslam map
--seed``), then the filter runs on it once per setting with ``PRNGKey(seed)``, so the settings
see the same scans and the same filter keys. A setting is a comma-separated list of
``name=value`` (any of :data:`FIELDS`); the rest keep the values of :data:`BASE`.

    python -m experiments.study.filter_study --scenario loop --seeds 0-4 \
        --setting proposal=gmapping,temperature=15 --setting ...

It prints per setting the means over the seeds of the mean position error (a.u., world frame),
the ESS median, the median number of distinct ancestors, the fraction of steps whose true pose
lies in the particles' 95 % region (``pose_coverage_95``, chi-square(3) over ``(x, y, phi)``;
``pose_coverage_95_xy`` the same over the position, chi-square(2)), the map accuracy and the
milliseconds per filter step (the chunks after the first, i.e. without compilation), then
each later setting's mean difference to the first, paired by seed, with its 95 % Student-t
interval; with ``--json`` it writes every run's metrics, and ``--tables FILE ...`` prints the
tables of such files together (runs made by several processes, or by two commits, one in a
worktree) without running anything. ``--save DIR`` writes each run's estimates and the
filter's per-step diagnostics (``DIR/<setting>-seed<k>.npz``), which is how a refactor is
checked bit for bit. ``--keys N`` filters each seed's route with N filter keys (the same scans)
and adds a table of how far each seed's error moves with the key alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from jaxslam.spec import FilterSpec

__all__ = ["BASE", "FIELDS", "KEY_STRIDE", "Setting", "TABLE_KEYS", "key_spread", "main",
           "paired_rows", "parse_seeds", "parse_setting", "print_key_spread", "print_tables",
           "run_one"]


@dataclasses.dataclass(frozen=True)
class Setting:
    """One filter setting of the study (defaults: the missions' setting before issue 15).

    Attributes:
        proposal: ``FilterSpec.proposal``.
        refine_steps, refine_stride, weight_stride: the ``FilterSpec`` fields.
        particles: S.
        temperature: ``Params.likelihood_temperature``.
        threshold: ``Params.resample_threshold`` (resample when ESS < threshold * S).
        motion_scale: the filter's motion-noise coefficients are the simulator's times this
            (the simulator keeps the true ones).
        backtrack: ``FilterSpec.proposal_backtrack`` as ``"1:0.25"`` (the GMapping
            proposal's tried step fractions; default the spec's; ``"1:0.5:0.25:0.125"`` the
            default until 2026-12-23).
        starts: ``FilterSpec.proposal_starts`` as ``"-2:-1:0:1:2"`` (extra starts of the
            GMapping proposal's search, in standard deviations of the heading noise; empty:
            none).
        search_stride: ``FilterSpec.proposal_search_stride`` (the GMapping proposal's Newton
            search on every k-th of the fit's returns).
        scan_slots: :func:`experiments.mapping.map_log`'s ``scan_slots`` (the scans' returns
            first, in multiples of this many slots; 0: padded, as before 2026-12-24 evening).
        islands: ``FilterSpec.islands`` (filters of ``particles / islands`` particles side
            by side).
        island_weights: ``FilterSpec.island_weights`` (``equal`` or ``evidence``).
        lead: ``FilterSpec.lead_island_size`` (0: equal islands; else island 0's particles,
            the others sharing the rest).
    """

    proposal: str = "motion"
    refine_steps: int = 3
    refine_stride: int = 2
    weight_stride: int = 1
    particles: int = 40
    temperature: float = 1.0
    threshold: float = 0.5
    motion_scale: float = 1.0
    backtrack: str = ":".join(f"{f:g}" for f in FilterSpec.proposal_backtrack)
    starts: str = ""
    search_stride: int = 1
    scan_slots: int = 128
    islands: int = 1
    island_weights: str = "equal"
    lead: int = 0

    def name(self) -> str:
        base = Setting()
        parts = [f"{f.name}={getattr(self, f.name)}" for f in dataclasses.fields(self)
                 if getattr(self, f.name) != getattr(base, f.name)]
        return ",".join(parts) or "base"


BASE = Setting()
FIELDS = tuple(f.name for f in dataclasses.fields(Setting))


def parse_setting(text: str) -> Setting:
    """``"proposal=gmapping,temperature=15"`` -> :class:`Setting`; ``"base"`` is :data:`BASE`."""
    if text.strip() in ("", "base"):
        return BASE
    values = {}
    types = {f.name: f.type for f in dataclasses.fields(Setting)}
    for item in text.split(","):
        if "=" not in item:
            raise ValueError(f"setting item {item!r} is not name=value")
        k, v = (s.strip() for s in item.split("=", 1))
        if k not in types:
            raise ValueError(f"unknown setting {k!r}; known: {', '.join(FIELDS)}")
        t = types[k]
        values[k] = v if t == "str" else (int(v) if t == "int" else float(v))
    return Setting(**values)


def ideal_coverage(n: int, level: float = 0.95, dims: int = 3) -> float:
    """The coverage an honest cloud of ``n`` particles would score.

    With ``n`` independent draws from the true Gaussian posterior, equally weighted, and the
    truth one more draw from it, the Mahalanobis distance of the truth from the draws' mean
    under their weighted (``1/n``) covariance, ``m2``, is Hotelling-distributed:
    ``m2 (n - dims) / ((n + 1) dims) ~ F(dims, n - dims)``. So the chi-square
    rule :func:`jaxslam.filter.pose_in_region` uses holds the truth with probability below
    ``level`` (0.83 for 15 draws in ``(x, y, phi)``, 0.91 for 40).

    Args:
        n: particles (``n > dims``).
        level: the region's probability.
        dims: 3 (pose) or 2 (position).
    """
    from scipy import stats

    if n <= dims:
        raise ValueError(f"need more than {dims} particles, got {n}")
    q = stats.chi2.ppf(level, dims)
    return float(stats.f.cdf(q * (n - dims) / ((n + 1) * dims), dims, n - dims))


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` or ``"0,2,3"`` (or both, ``"0-2,5"``) -> the seeds; ``ValueError`` naming
    ``--seeds`` otherwise."""
    out = []
    try:
        for part in text.split(","):
            a, sep, b = part.partition("-")
            out.extend(range(int(a), int(b) + 1) if sep else [int(a)])
    except ValueError:
        raise ValueError(f"--seeds must look like 0-4 or 0,2,3, got {text!r}") from None
    if not out:
        raise ValueError(f"--seeds names no seed: {text!r}")
    return out


def run_one(log, setting: Setting, seed: int, steps: int | None = None):
    """Run the filter over ``log`` with one setting; ``(metrics dict, MappingResult)``."""
    from experiments.mapping import filter_spec_for_log, map_log, score
    from experiments.mission.config import parse_starts
    from jaxslam import filter as F

    spec = filter_spec_for_log(log, n_particles=setting.particles,
                               refine_steps=setting.refine_steps,
                               refine_stride=setting.refine_stride,
                               weight_stride=setting.weight_stride, proposal=setting.proposal,
                               proposal_backtrack=tuple(
                                   float(f) for f in setting.backtrack.split(":")),
                               proposal_starts=parse_starts(setting.starts),
                               proposal_search_stride=setting.search_stride,
                               islands=setting.islands,
                               island_weights=setting.island_weights,
                               lead_island_size=setting.lead)
    base = log.sensor.params()
    params = base._replace(
        likelihood_temperature=base.likelihood_temperature * 0 + setting.temperature,
        resample_threshold=base.resample_threshold * 0 + setting.threshold,
        motion_noise=base.motion_noise * setting.motion_scale)
    times = []
    last = [time.perf_counter()]

    def progress(n):
        now = time.perf_counter()
        times.append((n, now - last[0]))
        last[0] = now

    result = map_log(jax.random.PRNGKey(seed), log, params, spec, steps=steps, progress=progress,
                     scan_slots=setting.scan_slots)
    m = score(result, log)
    # Chunks of full length after the first (compiled): milliseconds per step.
    full = [t / n for n, t in times[1:] if n == times[0][0]]
    m["ms_per_step"] = 1000.0 * float(np.median(full)) if full else float("nan")
    m["pose_coverage_95_xy"] = float(np.mean(np.asarray(F.pose_in_region(
        result.pose_mean, result.pose_cov, result.true_map, dims=2))))
    # The particles' spread against the true error, per step: the median over the steps of
    # |true - mean| in position over the root of the covariance's trace in position.
    err = np.linalg.norm(result.true_map[:, :2] - result.pose_mean[:, :2], axis=1)
    spread = np.sqrt(np.trace(result.pose_cov[:, :2, :2], axis1=1, axis2=2))
    m["error_over_spread_median"] = float(np.median(err[1:] / np.maximum(spread[1:], 1e-9)))
    m["spread_median"] = float(np.median(spread[1:]))
    return m, result


TABLE_KEYS = ("mean_position_error", "ess_median", "unique_ancestors_median",
              "pose_coverage_95", "pose_coverage_95_xy", "error_over_spread_median",
              "map_accuracy", "ms_per_step")
"""The study's columns, in the order of its tables."""


def paired_rows(runs: list[dict], keys=TABLE_KEYS) -> list[dict]:
    """Per setting after the first (the reference), each key's mean difference to the
    reference over the seeds both ran, with its 95 % Student-t interval.

    Args:
        runs: run metrics with ``setting`` and ``seed`` (as ``--json`` writes them).

    Returns:
        ``[{"setting", "pairs", key: (mean, low, high), ...}]``, the settings in the order
        they first appear.
    """
    from experiments.study.compare import mean_interval

    names = list(dict.fromkeys(r["setting"] for r in runs))
    by = {(r["setting"], (r["seed"], r.get("key", 0))): r for r in runs}
    rows = []
    for name in names[1:]:
        seeds = [s for (n, s) in by if n == name and (names[0], s) in by]
        row = {"setting": name, "pairs": len(seeds)}
        for k in keys:
            row[k] = mean_interval([by[name, s][k] - by[names[0], s][k] for s in seeds])
        rows.append(row)
    return rows


def print_tables(runs: list[dict], title: str) -> None:
    """The means per setting, then the paired differences to the first setting."""
    names = list(dict.fromkeys(r["setting"] for r in runs))
    print(f"\n{title}: means over the runs (seeds, or seeds x keys)")
    print("| setting | runs | mean position error | acting island's error | ESS median "
          "| unique ancestors | coverage 95 % | coverage 95 % (x, y) | error / spread "
          "| map accuracy | ms per step |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        per = [r for r in runs if r["setting"] == name]
        m = {k: float(np.mean([r[k] for r in per])) for k in TABLE_KEYS}
        # Runs written before the acting island's error was recorded have none ("-").
        acting = [r["acting_position_error"] for r in per if "acting_position_error" in r]
        acting = f"{np.mean(acting):.4f}" if len(acting) == len(per) else "-"
        print(f"| {name} | {len(per)} | {m['mean_position_error']:.4f} | {acting} | "
              f"{m['ess_median']:.1f} | "
              f"{m['unique_ancestors_median']:.1f} | {m['pose_coverage_95']:.3f} | "
              f"{m['pose_coverage_95_xy']:.3f} | {m['error_over_spread_median']:.2f} | "
              f"{m['map_accuracy']:.3f} | {m['ms_per_step']:.0f} |")
    if len(names) < 2:
        return

    def cell(v, digits):
        mean, lo, hi = v
        if mean is None:
            return "-"
        if lo is None:
            return f"{mean:+.{digits}f}"
        return f"{mean:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"

    print(f"\nminus {names[0]}, paired by seed (mean and 95 % t interval)")
    print("| setting | pairs | mean position error | ESS median | pose coverage 95 % "
          "| map accuracy | ms per step |")
    print("|---|---|---|---|---|---|---|")
    for row in paired_rows(runs):
        print(f"| {row['setting']} | {row['pairs']} | {cell(row['mean_position_error'], 4)} | "
              f"{cell(row['ess_median'], 2)} | {cell(row['pose_coverage_95'], 3)} | "
              f"{cell(row['map_accuracy'], 3)} | {cell(row['ms_per_step'], 1)} |")


def _write_runs(path: Path, runs: list[dict]) -> None:
    """``--json``'s file, replaced whole (a temporary file and ``os.replace``), so an
    interrupted study leaves the runs written before, never half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(runs, indent=1))
    os.replace(tmp, path)


def _read_runs(path: Path) -> list[dict]:
    """The runs of a ``--json`` file; ValueError naming the file when it is not one."""
    try:
        runs = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a study's --json file ({e})") from None
    need = {"setting", "seed", *TABLE_KEYS}
    if not isinstance(runs, list) or not all(isinstance(r, dict) and need <= r.keys()
                                             for r in runs):
        raise ValueError(f"{path}: not a study's --json file (a list of runs with "
                         f"{', '.join(sorted(need))})")
    return runs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="loop")
    p.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,2,3")
    p.add_argument("--steps", type=int, default=None, help="only the first N moves")
    p.add_argument("--setting", action="append", default=None,
                   help=f"name=value,... of {', '.join(FIELDS)} (repeatable; default: base)")
    p.add_argument("--json", metavar="FILE", help="write every run's metrics here")
    p.add_argument("--tables", metavar="FILE", nargs="+",
                   help="print the tables of earlier --json files (runs of several processes "
                        "or commits together) and run nothing")
    p.add_argument("--save", metavar="DIR", help="write each run's estimates and diagnostics")
    p.add_argument("--keys", type=int, default=1,
                   help="filter each seed's route with this many filter keys (key k of seed s "
                        "is PRNGKey(s + 100000 k)); a table then gives each seed's spread of "
                        "the error over its keys (default 1)")
    args = p.parse_args(argv)
    if args.tables:
        try:
            runs = [r for f in args.tables for r in _read_runs(Path(f))]
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print_tables(runs, ", ".join(args.tables))
        if any(r.get("key", 0) for r in runs):
            print_key_spread(runs)
        return 0
    try:
        settings = [parse_setting(s) for s in (args.setting or ["base"])]
        seeds = parse_seeds(args.seeds)
        if args.keys < 1:
            raise ValueError(f"--keys must be >= 1, got {args.keys}")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from experiments.mapping import simulate_log

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        logs = {s: simulate_log(Path(tmp) / f"log{s}.npz", args.scenario, seed=s,
                                steps=args.steps) for s in seeds}
        for st in settings:
            for s, k in ((s, k) for s in seeds for k in range(args.keys)):
                m, result = run_one(logs[s], st, s + KEY_STRIDE * k, steps=args.steps)
                m.update(setting=st.name(), seed=s, key=k)
                tag = f" key {k}" if args.keys > 1 else ""
                runs.append(m)
                if args.json:  # as it goes: an interrupted study keeps its finished runs
                    _write_runs(Path(args.json), runs)
                print(f"  {st.name()} seed {s}{tag}: err {m['mean_position_error']:.4f} ess "
                      f"{m['ess_median']:.1f} anc {m['unique_ancestors_median']:.1f} cov "
                      f"{m['pose_coverage_95']:.3f} (xy {m['pose_coverage_95_xy']:.3f}) err/spread "
                      f"{m['error_over_spread_median']:.2f} {m['ms_per_step']:.0f} ms/step",
                      flush=True)
                if args.save:
                    out = Path(args.save)
                    out.mkdir(parents=True, exist_ok=True)
                    stem = st.name().replace("=", "").replace(",", "_")
                    key_part = f"-key{k}" if args.keys > 1 else ""
                    np.savez(out / f"{stem}-seed{s}{key_part}.npz",
                             est_world=result.est_world, prob=result.prob, ess=result.ess,
                             log_marginal=result.log_marginal,
                             unique_ancestors=result.unique_ancestors,
                             pose_covered=result.pose_covered, pose_mean=result.pose_mean,
                             pose_cov=result.pose_cov, true_map=result.true_map)
    print_tables(runs, f"{args.scenario}, seeds {args.seeds}")
    if args.keys > 1:
        print_key_spread(runs)
    return 0


KEY_STRIDE = 100_000
"""Filter key ``k`` of seed ``s`` is ``PRNGKey(s + KEY_STRIDE * k)`` (``--keys``; key 0 is the
study's usual ``PRNGKey(s)``)."""


def key_spread(runs: list[dict]) -> list[dict]:
    """Per setting and seed with several filter keys: how far the mean position error moves
    with the key alone (the route and its scans are the same), ``[{"setting", "seed", "keys",
    "min", "median", "max"}]``."""
    groups: dict = {}
    for r in runs:
        groups.setdefault((r["setting"], r["seed"]), []).append(r["mean_position_error"])
    return [{"setting": n, "seed": s, "keys": len(v), "min": float(np.min(v)),
             "median": float(np.median(v)), "max": float(np.max(v))}
            for (n, s), v in groups.items() if len(v) > 1]


def print_key_spread(runs: list[dict]) -> None:
    """The :func:`key_spread` table, markdown."""
    print("\nmean position error over the filter keys of each seed (same route, same scans)")
    print("| setting | seed | keys | min | median | max |")
    print("|---|---|---|---|---|---|")
    for r in key_spread(runs):
        print(f"| {r['setting']} | {r['seed']} | {r['keys']} | {r['min']:.4f} | "
              f"{r['median']:.4f} | {r['max']:.4f} |")


if __name__ == "__main__":
    sys.exit(main())
