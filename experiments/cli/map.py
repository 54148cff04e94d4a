"""``jaxslam map``: run RFS-OG-SLAM over a route (simulated first) or a recorded log.

Writes into ``--out``: ``map.pgm`` + ``map.yaml`` (the estimate in the world frame, ROS
``map_server`` format, scale mode), ``trajectory_est.tum``, ``trajectory_true.tum``,
``map.png`` (estimated map with the true and estimated paths) and ``metrics.json``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np

from experiments.errors import UserError

__all__ = ["register", "run", "write_outputs"]


def register(subparsers) -> None:
    from experiments.sim.scenarios import SCENARIOS
    from jaxslam.spec import REFINE_METHODS, FilterSpec

    p = subparsers.add_parser(
        "map", help="run the SLAM filter on a route or a log and write the map",
        description="Run RFS-OG-SLAM on a log from 'jaxslam simulate' (--log) or on a "
                    "scenario's route, simulated first (--scenario / --world --start --route).")
    p.add_argument("--log", metavar="LOG.npz", help="a log written by 'jaxslam simulate'")
    p.add_argument("--scenario", choices=list(SCENARIOS), default=None)
    p.add_argument("--world", metavar="MAP.yaml")
    p.add_argument("--start", metavar="X,Y,HEADING_DEG")
    p.add_argument("--route", metavar="FILE")
    p.add_argument("--steps", type=int, default=None, help="use only the first N moves")
    p.add_argument("--seed", type=int, default=0, help="simulator and filter seed")
    p.add_argument("--particles", type=int, default=40, help="S (default 40, the note's)")
    p.add_argument("--likelihood", choices=["nearest", "bilinear"], default="nearest")
    p.add_argument("--map-estimate", choices=["mean", "weighted"], default="mean")
    p.add_argument("--gate-cells", type=int, default=FilterSpec.gate_cells,
                   help="eq. 3 credits each return to the (2 G + 1)^2 cells around it; 0 = only "
                        f"the cell it lands in (default {FilterSpec.gate_cells})")
    p.add_argument("--refine-steps", type=int, default=0,
                   help="gradient-refined proposal steps per filter step (default 0, the "
                        "note's plain proposal)")
    p.add_argument("--refine-method", choices=REFINE_METHODS, default="newton",
                   help="curvature of the refined proposal (default newton)")
    p.add_argument("--refine-stride", type=int, default=1,
                   help="the refined proposal climbs eq. 4 on every k-th return (default 1)")
    p.add_argument("--params", metavar="PARAMS.json",
                   help="model parameters (e.g. from 'jaxslam calibrate'); default the note's")
    p.add_argument("--known-poses", action="store_true",
                   help="map with the true poses (one particle, no motion noise)")
    p.add_argument("--return-model", choices=["cell_centre", "exact"], default="cell_centre")
    p.add_argument("--out", default="runs/map", help="output folder (default runs/map)")
    p.set_defaults(func=run)


def _load_or_simulate(args):
    from experiments.sim.simlog import load_log

    if args.log is not None:
        if args.scenario or args.world:
            raise UserError("give either --log or --scenario/--world, not both")
        return load_log(args.log)
    from experiments.sim.simulate import simulate_to_folder

    simulate_to_folder(args.out, scenario=args.scenario, world_yaml=args.world, start=args.start,
                       route=args.route, seed=args.seed, steps=args.steps,
                       return_model=args.return_model)
    return load_log(Path(args.out) / "log.npz")


def _params(args, log):
    if args.params is None:
        overrides = {"motion_noise": (0.0, 0.0, 0.0, 0.0)} if args.known_poses else {}
        return log.sensor.params(**overrides)
    from experiments.io.params import load_params_json

    params = load_params_json(args.params)
    if args.known_poses:
        params = params._replace(motion_noise=params.motion_noise * 0.0)
    return params


def run(args) -> int:
    from tqdm import tqdm

    from experiments.mapping import filter_spec_for_log, map_log, score

    if args.particles < 1:
        raise UserError(f"--particles must be >= 1, got {args.particles}")
    if args.gate_cells < 0:
        raise UserError(f"--gate-cells must be >= 0, got {args.gate_cells}")
    if args.refine_steps < 0:
        raise UserError(f"--refine-steps must be >= 0, got {args.refine_steps}")
    if args.refine_stride < 1:
        raise UserError(f"--refine-stride must be >= 1, got {args.refine_stride}")
    if args.steps is not None and args.steps < 0:
        raise UserError(f"--steps must be >= 0, got {args.steps}")
    log = _load_or_simulate(args)
    params = _params(args, log)
    n_particles = 1 if args.known_poses else args.particles
    spec = filter_spec_for_log(log, n_particles=n_particles, likelihood=args.likelihood,
                               map_estimate=args.map_estimate, gate_cells=args.gate_cells,
                               refine_steps=args.refine_steps,
                               refine_method=args.refine_method,
                               refine_stride=args.refine_stride)
    steps = log.n_steps if args.steps is None else min(args.steps, log.n_steps)
    with tqdm(total=steps + 1, desc="filter", unit="step", disable=None) as bar:
        result = map_log(jax.random.PRNGKey(args.seed), log, params, spec,
                         true_pose_controls=args.known_poses, steps=steps, progress=bar.update)
    metrics = score(result, log)
    metrics.update(particles=n_particles, known_poses=bool(args.known_poses),
                   likelihood=args.likelihood, map_estimate=args.map_estimate,
                   gate_cells=args.gate_cells, refine_steps=args.refine_steps,
                   refine_method=args.refine_method, refine_stride=args.refine_stride,
                   source=str(args.log or args.world or args.scenario or "paper-office"),
                   seed=args.seed)
    out = write_outputs(Path(args.out), result, log, metrics)
    print(f"{metrics['steps']} steps: mean position error {metrics['mean_position_error']:.3f} "
          f"a.u., heading {metrics['mean_heading_error_deg']:.2f} deg, map accuracy "
          f"{metrics['map_accuracy']:.3f}, entropy {metrics['final_entropy']:.3f}, "
          f"{metrics['wall_time_s']:.1f} s")
    print(f"wrote {out}")
    return 0


def write_outputs(out: Path, result, log, metrics: dict) -> Path:
    """Write map, trajectories, figure and metrics (``metrics.json`` last, atomically)."""
    from experiments.figures.map import plot_map
    from experiments.io.mapio import save_map
    from experiments.io.tum import write_tum

    out.mkdir(parents=True, exist_ok=True)
    world = log.world()
    save_map(out / "map", np.clip(result.prob_world, 0.0, 1.0), world.resolution,
             (world.origin_x, world.origin_y, 0.0), mode="scale")
    t = np.arange(result.est_world.shape[0], dtype=np.float64)
    write_tum(out / "trajectory_est.tum", t, result.est_world,
              header="estimated poses, world frame (step index as timestamp)")
    write_tum(out / "trajectory_true.tum", t, result.true_world,
              header="true poses, world frame (step index as timestamp)")
    plot_map(out / "map.png", result.prob_world, world, result.true_world, result.est_world,
             title=f"{metrics['steps']} steps, mean position error "
                   f"{metrics['mean_position_error']:.3f} a.u.")
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps(metrics, indent=2))
    os.replace(tmp, out / "metrics.json")
    return out
