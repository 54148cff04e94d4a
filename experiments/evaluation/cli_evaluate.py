"""``jaxslam evaluate``: score a trajectory by relations (Kümmerle et al. 2009) or by RPE.

Register with ``add_arguments(parser)`` and ``run(args) -> int``::

    jaxslam evaluate --relations intel.relations --trajectory runs/intel/trajectory_est.tum
    jaxslam evaluate --relations R --trajectory poses.txt --log intel.log.xz   # sparse poses
    jaxslam evaluate --reference truth.tum --trajectory est.tum --delta 1 --delta-unit m

``--json`` prints one line ``{"relations": N, "trans_mean_m": ..., "trans_std_m": ...,
"trans_sq_mean": ..., "rot_mean_deg": ..., "rot_std_deg": ..., "rot_sq_mean": ...}``;
``--figure`` writes the error of each relation over time.
"""

from __future__ import annotations

import json

from experiments.errors import UserError

__all__ = ["add_arguments", "run"]


def add_arguments(parser) -> None:
    """Add the evaluation options to ``parser``."""
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--relations", metavar="FILE",
                     help="ground-truth relations, one 't1 t2 x y z roll pitch yaw' a line")
    src.add_argument("--reference", metavar="REF.tum",
                     help="a full reference trajectory (TUM): RPE over pose pairs, as evo")
    parser.add_argument("--trajectory", required=True, metavar="FILE",
                        help="the estimate: TUM, 't x y theta' lines, or a CARMEN log")
    parser.add_argument("--log", metavar="LOG", default=None,
                        help="complete a trajectory with poses at only some scans: every scan "
                             "of this log gets the last pose carried forward by its odometry")
    parser.add_argument("--time-tolerance", type=float, default=1e-4,
                        help="a relation time matches a pose within this (s; default 1e-4)")
    parser.add_argument("--allow-unmatched", action="store_true",
                        help="skip (and count) relations whose times match no pose")
    parser.add_argument("--delta", type=float, default=1.0,
                        help="--reference: pose pairs this far apart (default 1)")
    parser.add_argument("--delta-unit", choices=["f", "m"], default="f",
                        help="--reference: delta in frames (f) or metres travelled (m)")
    parser.add_argument("--all-pairs", action="store_true",
                        help="--reference: a pair from every pose (default: every delta-th)")
    parser.add_argument("--max-diff", type=float, default=0.01,
                        help="--reference: time association tolerance (s; default 0.01)")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--figure", metavar="PNG", default=None,
                        help="write the error over time")


def run(args) -> int:
    """Score and print. Returns the exit status."""
    from experiments.evaluation import relations as R

    if not args.time_tolerance >= 0 or not args.max_diff >= 0:
        raise UserError("--time-tolerance and --max-diff must be >= 0")
    times, poses = R.read_trajectory(args.trajectory)
    if args.log is not None:
        from experiments.recorded.formats import read_log

        log = read_log(args.log)
        times, poses = R.complete_trajectory(times, poses, log)
    if args.relations is not None:
        rel = R.read_relations(args.relations)
        tol = args.time_tolerance
    else:
        ref_t, ref_p = R.read_trajectory(args.reference)
        rel = R.reference_relations(ref_t, ref_p, times, delta=args.delta,
                                    unit=args.delta_unit, all_pairs=args.all_pairs,
                                    max_diff=args.max_diff)
        tol = 1e-9
    summary, details = R.evaluate(rel, times, poses, time_tolerance=tol,
                                  allow_unmatched=args.allow_unmatched)
    if args.figure:
        R.plot_errors(args.figure, details, summary, title=f"{args.trajectory}")
    if args.json:
        print(json.dumps({k: summary[k] for k in R.JSON_KEYS}))
    else:
        print(f"{summary['relations']} relations"
              + (f" ({summary['relations_unmatched']} unmatched, skipped)"
                 if summary["relations_unmatched"] else ""))
        print(f"translational: {summary['trans_mean_m']:.4f} +- {summary['trans_std_m']:.4f} m "
              f"(squared {summary['trans_sq_mean']:.5f} +- {summary['trans_sq_std']:.5f} m^2)")
        print(f"rotational:    {summary['rot_mean_deg']:.3f} +- {summary['rot_std_deg']:.3f} deg "
              f"(squared {summary['rot_sq_mean']:.3f} +- {summary['rot_sq_std']:.3f} deg^2)")
    return 0
