"""``jaxslam map --log FILE`` for a recorded log (CARMEN or ROS bag, detected).

Register with ``add_arguments(parser)`` and ``run(args) -> int``. Writes into ``--out``:
``map.pgm`` + ``map.yaml``, ``trajectory_est.tum`` (one robot pose per scan, the scans'
times), ``corrected.log`` (CARMEN, the corrected poses), ``map.png`` and ``metrics.json``;
with ``--relations`` the relations error is scored and added to ``metrics.json``.
"""

from __future__ import annotations

import math
from pathlib import Path

from experiments.errors import UserError

__all__ = ["add_arguments", "options_from_args", "read_options_from_args", "run"]


def _floats(text: str, n: int, name: str) -> tuple[float, ...]:
    try:
        v = tuple(float(x) for x in text.replace(" ", "").split(","))
    except ValueError:
        v = ()
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise UserError(f"{name} must be {n} comma-separated numbers, got {text!r}")
    return v


def add_arguments(parser, log_option: bool = True) -> None:
    """Add the recorded-log options to ``parser``.

    Args:
        parser: an ``argparse`` parser.
        log_option: add ``--log`` itself (leave it out where the parser has its own).
    """
    from experiments.recorded.run import MapOptions
    from jaxslam.spec import REFINE_METHODS

    d = MapOptions()
    if log_option:
        parser.add_argument("--log", required=True, metavar="FILE",
                            help="a CARMEN log (plain, .gz, .xz), a ROS 1 bag or a ROS 2 bag "
                                 "folder (detected)")
    g = parser.add_argument_group("reading the log")
    g.add_argument("--format", choices=["carmen", "ros1", "ros2"], default=None,
                   help="force the log format (default: detected from the content)")
    g.add_argument("--scan-topic", default=None, help="bag: the LaserScan topic (default: the "
                                                      "only one)")
    g.add_argument("--odom-topic", default=None,
                   help="bag: a nav_msgs/Odometry topic or /tf (default: the only Odometry "
                        "topic, else /tf)")
    g.add_argument("--odom-frame", default=None, help="bag, /tf odometry: the odometry frame")
    g.add_argument("--base-frame", default=None, help="bag: the robot frame (default "
                                                      "base_footprint or base_link)")
    g.add_argument("--laser-pose", default=None, metavar="X,Y,THETA_DEG",
                   help="bag: the laser's pose on the robot (default from /tf_static)")
    g.add_argument("--laser", choices=["front", "rear"], default=None,
                   help="CARMEN: which laser (default front)")
    g.add_argument("--max-range", type=float, default=None,
                   help="readings at or beyond it are no returns (m; default: the log's, 80 "
                        "for CARMEN FLASER lines)")
    g.add_argument("--min-range", type=float, default=None,
                   help="readings at or below it are no returns (m; default 0)")
    g.add_argument("--flaser-fov-deg", type=float, default=None,
                   help="CARMEN FLASER field of view (default 180)")
    g.add_argument("--skip-malformed", action="store_true",
                   help="CARMEN: skip (and count) malformed lines instead of failing")
    g.add_argument("--max-backstep", type=float, default=None,
                   help="the largest step back in scan time tolerated and counted (s; default 1)")
    g.add_argument("--nan-as-no-return", action="store_true",
                   help="bag: NaN readings are no returns (REP 117) instead of an error")
    g.add_argument("--max-scans", type=int, default=None, help="use only the first N scans")

    f = parser.add_argument_group("the filter")
    f.add_argument("--particles", type=int, default=d.particles, help=f"S (default {d.particles})")
    f.add_argument("--resolution", type=float, default=d.resolution,
                   help=f"cell side in m (default {d.resolution})")
    f.add_argument("--r-max", type=float, default=d.r_max,
                   help=f"range the filter uses (m; default {d.r_max}): returns beyond it "
                        f"count as no returns")
    f.add_argument("--linear-update", type=float, default=d.linear_update,
                   help=f"integrate a scan after this much travel (m; default {d.linear_update})")
    f.add_argument("--angular-update", type=float, default=d.angular_update,
                   help=f"... or this much turning (rad; default {d.angular_update})")
    f.add_argument("--temporal-update", type=float, default=d.temporal_update,
                   help="... or this much time (s; default never)")
    f.add_argument("--beam-stride", type=int, default=d.beam_stride,
                   help=f"use every k-th beam (default {d.beam_stride})")
    f.add_argument("--likelihood", choices=["nearest", "bilinear"], default=d.likelihood,
                   help=f"eq. 4 on the nearest cell or bilinear (default {d.likelihood})")
    f.add_argument("--refine-steps", type=int, default=d.refine_steps,
                   help=f"refined-proposal steps (default {d.refine_steps}; 0: plain proposal)")
    f.add_argument("--refine-method", choices=REFINE_METHODS, default=d.refine_method)
    f.add_argument("--refine-stride", type=int, default=d.refine_stride,
                   help=f"the refinement climbs eq. 4 on every k-th return (default "
                        f"{d.refine_stride})")
    f.add_argument("--gate-cells", type=int, default=d.gate_cells)
    f.add_argument("--alphas", default=",".join(f"{a:g}" for a in d.alphas), metavar="A1,A2,A3,A4",
                   help="odometry noise (Probabilistic Robotics table 5.6; default %(default)s)")
    f.add_argument("--search", default=",".join(f"{v:g}" for v in d.search),
                   metavar="H_HALF,H_STEP,XY_HALF,XY_STEP",
                   help="the scan-matching search before the refinement: heading half-width "
                        "and step (rad), position half-width and step (m); 'none' to skip "
                        "(default %(default)s)")
    f.add_argument("--visibility", choices=["beams", "filter"], default=d.visibility,
                   help="cells a scan updates: those the beams cross (default) or the "
                        "filter's own depth buffer")
    for name, help_ in (("p_d", "detection probability"), ("clutter_rate", "clutter per scan"),
                        ("prior_occupancy", "occupancy of a cell never seen"),
                        ("search_sigma", "the search score's kernel width (m)"),
                        ("sigma_r", "range noise (m)"), ("sigma_b", "bearing noise (rad)"),
                        ("logodds_clamp", "log-odds bound"),
                        ("resample_threshold", "resample when ESS < this * S"),
                        ("temperature", "weights f(Z)^(1/temperature)")):
        f.add_argument(f"--{name.replace('_', '-')}", type=float, default=getattr(d, name),
                       help=f"{help_} (default {getattr(d, name)})")
    f.add_argument("--params", metavar="PARAMS.json", default=None,
                   help="model parameters from a file (jaxslam calibrate); motion_noise = the "
                        "odometry alphas; overrides the numbers above")
    f.add_argument("--tile", type=int, default=d.tile, help=f"map tile side in cells (default "
                                                            f"{d.tile})")
    f.add_argument("--window-margin", type=float, default=d.window_margin,
                   help=f"the window covers r_max plus this (m; default {d.window_margin})")
    f.add_argument("--trajectory", choices=["best", "mean"], default=d.trajectory,
                   help="the best particle's path (default) or the filtered means")
    f.add_argument("--seed", type=int, default=d.seed)
    o = parser.add_argument_group("output")
    o.add_argument("--relations", default=None, metavar="FILE",
                   help="score the trajectory against these relations (metrics.json)")
    o.add_argument("--out", default="runs/map-log", help="output folder (default runs/map-log)")
    o.add_argument("--no-compilation-cache", action="store_true",
                   help="do not use JAX's persistent compilation cache")


def read_options_from_args(args) -> dict:
    """The reader options of the parsed arguments (``None`` where not given)."""
    lp = None
    if args.laser_pose is not None:
        x, y, th = _floats(args.laser_pose, 3, "--laser-pose")
        lp = (x, y, math.radians(th))
    return {
        "scan_topic": args.scan_topic, "odom_topic": args.odom_topic,
        "odom_frame": args.odom_frame, "base_frame": args.base_frame, "laser_pose": lp,
        "laser": args.laser, "max_range": args.max_range, "min_range": args.min_range,
        "flaser_fov": None if args.flaser_fov_deg is None else math.radians(args.flaser_fov_deg),
        "skip_malformed": True if args.skip_malformed else None,
        "max_backstep": args.max_backstep,
        "nan_as_no_return": True if args.nan_as_no_return else None,
    }


def options_from_args(args):
    """The :class:`~experiments.recorded.run.MapOptions` of the parsed arguments."""
    from experiments.recorded.run import MapOptions

    opts = MapOptions(
        particles=args.particles, resolution=args.resolution, r_max=args.r_max,
        linear_update=args.linear_update, angular_update=args.angular_update,
        temporal_update=args.temporal_update, beam_stride=args.beam_stride,
        likelihood=args.likelihood, refine_steps=args.refine_steps,
        refine_method=args.refine_method, refine_stride=args.refine_stride,
        gate_cells=args.gate_cells, alphas=_floats(args.alphas, 4, "--alphas"),
        p_d=args.p_d, clutter_rate=args.clutter_rate, sigma_r=args.sigma_r,
        sigma_b=args.sigma_b, logodds_clamp=args.logodds_clamp,
        resample_threshold=args.resample_threshold, temperature=args.temperature,
        tile=args.tile, window_margin=args.window_margin, trajectory=args.trajectory,
        seed=args.seed, max_scans=args.max_scans, prior_occupancy=args.prior_occupancy,
        search_sigma=args.search_sigma, visibility=args.visibility,
        search=None if args.search.strip().lower() == "none" else _floats(args.search, 4,
                                                                            "--search"))
    opts.check()
    return opts


def run(args) -> int:
    """Map the log and write the outputs; print a summary. Returns the exit status."""
    from tqdm import tqdm

    from experiments.recorded.formats import read_log
    from experiments.recorded.run import map_log, write_outputs

    opts = options_from_args(args)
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
    log = read_log(args.log, fmt=args.format, **read_options_from_args(args))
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
