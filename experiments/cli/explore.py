"""``jaxslam explore``: one autonomous exploration mission (:mod:`experiments.mission`).

Writes into ``--out``: ``metrics.json``, ``map.pgm`` + ``map.yaml`` (the estimate in the world
frame), ``map_prob.npz``, ``history.npz``, ``trajectory_est.tum``, ``trajectory_true.tum``,
``map.png`` (the note's Figure 3) and ``decision_<n>.png`` (Figure 1).
"""

from __future__ import annotations

import argparse

from experiments.mission import (
    add_mission_options,
    config_from_args,
    enable_compilation_cache,
    run_mission,
)

__all__ = ["add_batch_options", "add_mission_options", "config_from_args", "register", "run"]


def _runs(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"--runs must be >= 1, got {n}")
    return n


def add_batch_options(p, runs: int, runs_help: str, out: str) -> None:
    """The options shared by the batch commands ``mc`` and ``sweep`` (after
    :func:`add_mission_options`): runs, workers, the output folder; no decision pictures."""
    p.add_argument("--runs", type=_runs, default=runs, help=f"{runs_help} (default {runs})")
    p.add_argument("--workers", type=int, default=1,
                   help="processes of the local Dask cluster (default 1: in this process); "
                        "not used with --scheduler or --cluster slurm")
    p.add_argument("--out", default=out, help=f"output folder (default {out})")
    p.set_defaults(decision_figures=0)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "explore", help="one autonomous exploration mission",
        description="Explore a built-in scenario or a ROS map with the autonomous RFS-OG-SLAM "
                    "loop until no frontier cluster is left (or the step cap); write the map, "
                    "trajectories, figures and metrics.json into --out.")
    add_mission_options(p)
    p.add_argument("--out", default="runs/explore", help="output folder (default runs/explore)")
    p.set_defaults(func=run)


def run(args) -> int:
    cfg = config_from_args(args)
    enable_compilation_cache()
    result = run_mission(cfg, args.out, progress=True)
    m = result.metrics
    end = "frontier criterion" if m["terminated"] else m["termination_reason"]
    print(f"{m['world']} ({m['planner']}, seed {m['seed']}): {m['steps']} steps, ended by {end}; "
          f"entropy {m['final_entropy']:.4f} (observable {m['final_entropy_observable']:.4f}), "
          f"coverage {100 * m['coverage']:.1f} %, mean position error "
          f"{m['mean_position_error']:.3f}, heading {m['mean_heading_error_deg']:.2f} deg, "
          f"{m['collisions']} collisions, {m['decisions']} decisions, {m['wall_time_s']:.1f} s")
    print(f"wrote {args.out}/metrics.json and the maps, trajectories and figures beside it")
    return 0
