"""``jaxslam simulate``: drive a route through a world and write a log and a picture.

The robot follows the route closed-loop (:class:`experiments.routes.RouteFollower`) from its
true pose; it executes each commanded control with motion noise (:class:`TrueRobot`) and
takes a scan at the start and after every move. Output in ``--out``: ``log.npz`` (arrays in
:mod:`experiments.simlog`) and ``world.png`` (the world, the route, the true path and a few
scans).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from experiments.errors import UserError
from experiments.routes import (
    MAX_STEP_DEFAULT,
    RouteFollower,
    read_route,
    route_length,
    validate_route,
)
from experiments.scenarios import DEFAULT_SCENARIO, SCENARIOS, load_scenario
from experiments.simlog import save_log
from experiments.world import ROBOT_RADIUS_DEFAULT, SensorConfig, TrueRobot, World
from jaxslam.spec import MOTION_NOISE_DEFAULT, Scan

__all__ = [
    "SimResult",
    "check_start",
    "parse_start",
    "plot_run",
    "register",
    "run",
    "simulate",
]


@dataclasses.dataclass(frozen=True, eq=False)
class SimResult:
    """The arrays of one simulated run (see :mod:`experiments.simlog`)."""

    true_poses: np.ndarray  # (T+1, 3)
    controls: np.ndarray    # (T, 2)
    executed: np.ndarray    # (T, 2)
    collided: np.ndarray    # (T,)
    scans: Scan             # (T+1, M) arrays
    finished: bool          # the route was completed within the step cap


def parse_start(text: str) -> np.ndarray:
    """``"x,y,heading_deg"`` -> ``(3,)`` pose with the heading in radians."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise UserError(f"--start: expected 'x,y,heading_deg' (three numbers), got {text!r}")
    return np.array([values[0], values[1], math.radians(values[2])])


def check_start(world: World, pose, radius: float, source: str) -> None:
    """Raise ``UserError("<source>: ...")`` if the start is off the map or not free."""
    x, y = float(pose[0]), float(pose[1])
    x0, x1, y0, y1 = world.extent
    if not (x0 <= x <= x1 and y0 <= y <= y1):
        raise UserError(f"{source}: start pose ({x:g}, {y:g}) is outside the map "
                        f"(x in [{x0:g}, {x1:g}], y in [{y0:g}, {y1:g}])")
    if not world.is_free(x, y, 0.0):
        raise UserError(f"{source}: start pose ({x:g}, {y:g}) is inside a wall")
    if not world.is_free(x, y, radius):
        raise UserError(f"{source}: start pose ({x:g}, {y:g}) is closer than the robot radius "
                        f"{radius:g} to a wall")


def simulate(world: World, start_pose, waypoints, rng: np.random.Generator,
             sensor: SensorConfig | None = None, motion_noise=MOTION_NOISE_DEFAULT,
             radius: float = ROBOT_RADIUS_DEFAULT, max_steps: int | None = None,
             max_step: float = MAX_STEP_DEFAULT, progress: bool = False) -> SimResult:
    """Drive the waypoints from ``start_pose`` with noise, scanning at every pose.

    Args:
        world: the ground truth.
        start_pose: ``(3,)`` world frame (free for ``radius``).
        waypoints: ``(N, 2)``.
        rng: NumPy generator (all randomness: motion and sensor).
        sensor, motion_noise, radius: the models (sensor default ``SensorConfig()``).
        max_steps: cap on the number of moves (default: 10 x the route length / max_step + 200).
        max_step: longest straight move per control.
        progress: show a tqdm bar.

    Returns:
        :class:`SimResult` with ``T`` moves.
    """
    sensor = SensorConfig() if sensor is None else sensor
    if max_steps is None:
        max_steps = int(10 * route_length(start_pose, waypoints) / max_step) + 200
    robot = TrueRobot(world, start_pose, motion_noise=motion_noise, radius=radius)
    follower = RouteFollower(waypoints, max_step=max_step)
    poses, controls, executed, collided = [robot.pose.copy()], [], [], []
    scans = [world.simulate_scan(rng, robot.pose, sensor)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(follower.waypoints), desc="waypoints", unit="wp", disable=None)
    done_before = 0
    while len(controls) < max_steps:
        u = follower.next_control(robot.pose)
        if bar is not None and follower.index > done_before:
            bar.update(follower.index - done_before)
            done_before = follower.index
        if u is None:
            break
        collided.append(robot.move(rng, u))
        controls.append(u)
        executed.append(robot.executed.copy())
        poses.append(robot.pose.copy())
        scans.append(world.simulate_scan(rng, robot.pose, sensor))
    finished = follower.next_control(robot.pose) is None
    if bar is not None:
        bar.update(follower.index - done_before)
        bar.close()
    stack = Scan(*(np.stack([getattr(s, f) for s in scans]) for f in Scan._fields))
    return SimResult(true_poses=np.asarray(poses), controls=np.asarray(controls).reshape(-1, 2),
                     executed=np.asarray(executed).reshape(-1, 2),
                     collided=np.asarray(collided, dtype=bool), scans=stack, finished=finished)


def plot_run(path, world: World, start_pose, waypoints, result: SimResult, n_beams: int,
             n_scans: int = 4, title: str = "") -> None:
    """Save a picture: the world, the route, the true path and ``n_scans`` scans.

    ``n_beams`` separates beam slots from clutter slots (drawn as crosses) in the scans.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x0, x1, y0, y1 = world.extent
    fig, ax = plt.subplots(figsize=(9, 9 * (y1 - y0) / (x1 - x0) + 0.6))
    ax.imshow(world.occupied, origin="lower", extent=world.extent, cmap="gray_r",
              interpolation="nearest")
    route = np.vstack([np.asarray(start_pose)[None, :2], waypoints])
    ax.plot(route[:, 0], route[:, 1], "--", color="tab:blue", lw=1, label="route")
    p = result.true_poses
    ax.plot(p[:, 0], p[:, 1], color="tab:red", lw=1.2, label="true path")
    idx = np.unique(np.linspace(0, len(p) - 1, n_scans).round().astype(int))
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(idx)))
    for c, k in zip(colours, idx):
        pose = p[k]
        r = np.asarray(result.scans.ranges[k], dtype=np.float64)
        b = np.asarray(result.scans.bearings[k], dtype=np.float64)
        m = np.asarray(result.scans.mask[k], dtype=bool)
        xs = pose[0] + r * np.cos(pose[2] + b)
        ys = pose[1] + r * np.sin(pose[2] + b)
        beam = m.copy()
        beam[n_beams:] = False
        clutter = m & ~beam
        ax.scatter(xs[beam], ys[beam], s=2, color=c, label=f"scan {k}")
        ax.scatter(xs[clutter], ys[clutter], s=8, marker="x", color=c)
        ax.plot(pose[0], pose[1], "o", color=c, ms=4)
    ax.plot(start_pose[0], start_pose[1], "^", color="tab:green", ms=9, label="start")
    hits = p[1:][result.collided]
    if len(hits):
        ax.plot(hits[:, 0], hits[:, 1], "kx", ms=7, label="collision")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (a.u.)")
    ax.set_ylabel("y (a.u.)")
    ax.set_title(title + "  (x: clutter returns)")
    ax.legend(loc="upper right", fontsize=7, markerscale=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
    radius = ROBOT_RADIUS_DEFAULT
    if args.steps is not None and args.steps < 0:
        raise UserError(f"--steps must be >= 0, got {args.steps}")
    if args.world is not None:
        if args.scenario is not None:
            raise UserError("give either --scenario or --world, not both")
        if args.start is None:
            raise UserError(f"{args.world}: --world needs --start x,y,heading_deg")
        if args.route is None:
            raise UserError(f"{args.world}: --world needs --route FILE")
        world = World.from_yaml(args.world, name=Path(args.world).stem)
        world_yaml, source = str(args.world), str(args.world)
        start = parse_start(args.start)
        waypoints = read_route(args.route)
    else:
        sc = load_scenario(args.scenario or DEFAULT_SCENARIO)
        world, world_yaml, source = sc.world, str(sc.yaml_path), sc.name
        start = parse_start(args.start) if args.start is not None else sc.start_pose
        waypoints = read_route(args.route) if args.route is not None else sc.route
    check_start(world, start, radius, source)
    route_source = args.route if args.route is not None else str(sc.route_path)
    validate_route(world, start, waypoints, radius, source=route_source)
    sensor = SensorConfig(return_model=args.return_model)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    result = simulate(world, start, waypoints, rng, sensor=sensor, radius=radius,
                      max_steps=args.steps, progress=True)
    elapsed = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = save_log(out / "log.npz", true_poses=result.true_poses, controls=result.controls,
                        executed=result.executed, collided=result.collided, scans=result.scans,
                        start_pose=start, motion_noise=MOTION_NOISE_DEFAULT, robot_radius=radius,
                        sensor=sensor, world=world, world_yaml=world_yaml, seed=args.seed)
    plot_run(out / "world.png", world, start, waypoints, result, n_beams=sensor.n_beams,
             title=f"{world.name}: {len(result.controls)} steps, seed {args.seed}")
    travelled = float(np.sum(np.hypot(*np.diff(result.true_poses[:, :2], axis=0).T)))
    status = "route completed" if result.finished else "stopped at the step cap"
    print(f"{world.name}: {len(result.controls)} steps, {travelled:.2f} a.u. travelled, "
          f"{int(result.collided.sum())} collisions, {status}, {elapsed:.1f} s")
    print(f"wrote {log_path} and {out / 'world.png'}")
    return 0
