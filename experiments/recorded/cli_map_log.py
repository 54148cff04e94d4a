"""``jaxslam map --log FILE`` for a recorded log (CARMEN or ROS bag, detected).

Register with ``add_arguments(parser)`` and ``run(args) -> int``. Writes into ``--out``:
``map.pgm`` + ``map.yaml``, ``trajectory_est.tum`` (one robot pose per scan, the scans'
times), ``corrected.log`` (CARMEN, the corrected poses), ``map.png`` and ``metrics.json``;
with ``--relations`` the relations error is scored and added to ``metrics.json``.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser, log_option: bool = True) -> None:
    """Add the recorded-log options to ``parser``: those of
    :class:`~experiments.recorded.options.ReadOptions` and
    :class:`~experiments.recorded.options.MapOptions`, and the command's own.

    Args:
        parser: an ``argparse`` parser.
        log_option: add ``--log`` itself (leave it out where the parser has its own).
    """
    from experiments.recorded.options import add_options

    if log_option:
        parser.add_argument("--log", required=True, metavar="FILE",
                            help="a CARMEN log (plain, .gz, .xz), a ROS 1 bag or a ROS 2 bag "
                                 "folder (detected)")
    add_options(parser)
    parser.add_argument("--params", metavar="PARAMS.json", default=None,
                        help="model parameters from a file (jaxslam calibrate); motion_noise = "
                             "the odometry alphas; overrides the model numbers above")
    o = parser.add_argument_group("output")
    o.add_argument("--relations", default=None, metavar="FILE",
                   help="score the trajectory against these relations (metrics.json)")
    o.add_argument("--out", default="runs/map-log", help="output folder (default runs/map-log)")
    o.add_argument("--no-compilation-cache", action="store_true",
                   help="do not use JAX's persistent compilation cache")


def run(args) -> int:
    """Map the log and write the outputs; print a summary. Returns the exit status."""
    from tqdm import tqdm

    from experiments.recorded.formats import read_log
    from experiments.recorded.options import options_from_args
    from experiments.recorded.outputs import write_outputs
    from experiments.recorded.run import map_log

    read_opts, opts = options_from_args(args)
    params = None
    if args.params is not None:
        from experiments.io.params import load_params_json

        params = load_params_json(args.params)
    relations = None
    if args.relations is not None:
        from experiments.evaluation.relations import read_relations

        relations = read_relations(args.relations)
    if not args.no_compilation_cache:
        from experiments.compilation import enable_compilation_cache

        enable_compilation_cache()
    log = read_log(args.log, **read_opts.reader_kwargs())
    print(f"{args.log}: {log.summary()}")
    for w in log.warnings:
        print(f"warning: {w}")
    n = log.n_scans if opts.max_scans is None else min(opts.max_scans, log.n_scans)
    with tqdm(total=n, desc="scans", unit="scan", disable=None) as bar:
        result = map_log(log, opts, progress=bar.update, params=params)
    extra = {}
    if relations is not None:
        from experiments.evaluation.relations import evaluate

        summary, _ = evaluate(relations, result.log.times, result.robot_poses,
                              allow_unmatched=opts.max_scans is not None)
        extra = {k: v for k, v in summary.items()}
        extra["relations_file"] = str(args.relations)
    out = write_outputs(Path(args.out), result, extra)
    m = result.metrics()
    line = (f"{m['scans_integrated']} of {m['scans_read']} scans integrated, S = "
            f"{m['particles']}: {m['wall_time_s']:.1f} s ({m['ms_per_integrated_scan']:.1f} ms "
            f"per integrated scan, {m['first_step_s']:.1f} s the first), median ESS "
            f"{m['ess_median']:.1f}, peak memory {m['peak_rss_mib']:.0f} MiB")
    print(line)
    if relations is not None:
        print(f"relations ({extra['relations']}): translational {extra['trans_mean_m']:.4f} "
              f"+- {extra['trans_std_m']:.4f} m, rotational {extra['rot_mean_deg']:.3f} +- "
              f"{extra['rot_std_deg']:.3f} deg")
    print(f"wrote {out}")
    return 0
