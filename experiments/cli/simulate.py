"""``jaxslam simulate``: drive a route through a world and write a log and a picture.

The robot follows the route closed-loop (:class:`experiments.sim.routes.RouteFollower`) from its
true pose; it executes each commanded control with motion noise (:class:`TrueRobot`) and
takes a scan at the start and after every move. Output in ``--out``: ``log.npz`` (arrays in
:mod:`experiments.sim.simlog`) and ``world.png`` (the world, the route, the true path and a few
scans).
"""

from __future__ import annotations

import numpy as np

from experiments.sim.scenarios import DEFAULT_SCENARIO, SCENARIOS
from experiments.sim.simulate import simulate_to_folder


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="drive a route through a world and write a log",
        description="Drive a route through a built-in scenario or a ROS map file with the "
                    "simulated robot and sensor; write log.npz and world.png.")
    p.add_argument("--scenario", choices=list(SCENARIOS), default=None,
                   help=f"built-in scenario (default {DEFAULT_SCENARIO})")
    p.add_argument("--world", metavar="MAP.yaml", help="a ROS map_server YAML file as the world "
                   "(needs --start and --route)")
    p.add_argument("--start", metavar="X,Y,HEADING_DEG", help="start pose (world frame)")
    p.add_argument("--route", metavar="FILE", help="waypoint file, one 'x y' per line "
                   "(default: the scenario's route)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--steps", type=int, default=None, help="cap on the number of moves")
    p.add_argument("--return-model", choices=["cell_centre", "exact"], default="cell_centre",
                   help="sensor return: cell centre (the filter's model) or exact intersection")
    p.add_argument("--out", default="runs/simulate", help="output folder (default runs/simulate)")
    p.set_defaults(func=run)


def run(args) -> int:
    out = simulate_to_folder(args.out, scenario=args.scenario, world_yaml=args.world,
                             start=args.start, route=args.route, seed=args.seed,
                             steps=args.steps, return_model=args.return_model)
    result, world = out["result"], out["world"]
    travelled = float(np.sum(np.hypot(*np.diff(result.true_poses[:, :2], axis=0).T)))
    status = ("route completed" if result.finished else
              f"stopped: the robot stuck against a wall from step {result.stuck_at}"
              if result.stuck_at is not None else "stopped at the step cap")
    print(f"{world.name}: {len(result.controls)} steps, {travelled:.2f} a.u. travelled, "
          f"{int(result.collided.sum())} collisions, {status}, {out['elapsed_s']:.1f} s")
    print(f"wrote {out['log']} and {out['figure']}")
    return 0
