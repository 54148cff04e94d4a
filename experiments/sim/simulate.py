"""Drive a route through a world with the simulated robot and sensor (the note's section 4).

The robot follows the route closed-loop (:class:`experiments.sim.routes.RouteFollower`) from its
true pose; it executes each commanded control with motion noise (:class:`TrueRobot`) and takes
a scan at the start and after every move. :func:`simulate_to_folder` writes ``log.npz`` (arrays
in :mod:`experiments.sim.simlog`) and ``world.png``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from experiments.errors import UserError
from experiments.sim.robot import TrueRobot
from experiments.sim.routes import (
    MAX_STEP_DEFAULT,
    RouteFollower,
    read_route,
    route_length,
    validate_route,
)
from experiments.sim.scenarios import DEFAULT_SCENARIO, load_scenario
from experiments.sim.simlog import save_log
from experiments.sim.world import ROBOT_RADIUS_DEFAULT, SensorConfig, World
from jaxslam.spec import MOTION_NOISE_DEFAULT, Scan

__all__ = ["STUCK_MOVES", "SimResult", "check_start", "parse_start", "simulate",
           "simulate_to_folder"]


@dataclasses.dataclass(frozen=True, eq=False)
class SimResult:
    """The arrays of one simulated run (see :mod:`experiments.sim.simlog`)."""

    true_poses: np.ndarray  # (T+1, 3)
    controls: np.ndarray    # (T, 2)
    executed: np.ndarray    # (T, 2)
    collided: np.ndarray    # (T,)
    scans: Scan             # (T+1, M) arrays
    finished: bool          # the route was completed within the step cap
    stuck_at: int | None = None  # the first of STUCK_MOVES moves blocked by a wall, if any


STUCK_MOVES = 10
""":func:`simulate` stops when this many moves in a row are blocked by a wall before they
translate at all: the route follower steers at its waypoint without avoiding walls, and a
robot whose noise put a wall between it and the waypoint would otherwise push against the
wall until the step cap (the paper-office route before 2026-12-24, seed 1, did from step 64
to 2,668, while the commanded controls carried a filter's estimate out of the map)."""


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
        :class:`SimResult` with ``T`` moves; it ends early, with ``stuck_at`` set, when
        :data:`STUCK_MOVES` moves in a row are blocked by a wall before they translate.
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
    blocked = 0  # moves in a row that a wall stopped before they translated
    stuck_at = None
    while len(controls) < max_steps:
        u = follower.next_control(robot.pose)
        if bar is not None and follower.index > done_before:
            bar.update(follower.index - done_before)
            done_before = follower.index
        if u is None:
            break
        hit = robot.move(rng, u)
        collided.append(hit)
        controls.append(u)
        executed.append(robot.executed.copy())
        poses.append(robot.pose.copy())
        scans.append(world.simulate_scan(rng, robot.pose, sensor))
        blocked = blocked + 1 if hit and robot.executed[0] == 0.0 else 0
        if blocked >= STUCK_MOVES:
            stuck_at = len(controls) - STUCK_MOVES
            break
    finished = stuck_at is None and follower.next_control(robot.pose) is None
    if bar is not None:
        bar.update(follower.index - done_before)
        bar.close()
    stack = Scan(*(np.stack([getattr(s, f) for s in scans]) for f in Scan._fields))
    return SimResult(true_poses=np.asarray(poses), controls=np.asarray(controls).reshape(-1, 2),
                     executed=np.asarray(executed).reshape(-1, 2),
                     collided=np.asarray(collided, dtype=bool), scans=stack, finished=finished,
                     stuck_at=stuck_at)



def simulate_to_folder(out, *, scenario=None, world_yaml=None, start=None, route=None, seed=0,
                       steps=None, return_model: str = "cell_centre",
                       radius: float = ROBOT_RADIUS_DEFAULT, progress: bool = True) -> dict:
    """Simulate a scenario's (or a user map's) route and write ``log.npz`` and ``world.png``.

    Args:
        out: output folder.
        scenario: a built-in scenario name (default :data:`DEFAULT_SCENARIO`), or None.
        world_yaml: a ROS ``map_server`` YAML file as the world (then ``start`` and ``route``
            are required); exclusive with ``scenario``.
        start: start pose text ``"x,y,heading_deg"`` (default: the scenario's).
        route: waypoint file, one ``x y`` per line (default: the scenario's).
        seed: NumPy seed of all randomness.
        steps: cap on the number of moves (None: the default cap).
        return_model: ``"cell_centre"`` (the filter's model) or ``"exact"``.
        radius: the robot's radius (for the start and route checks and collisions).
        progress: show a progress bar.

    Returns:
        ``{"log": path, "figure": path, "world": World, "result": SimResult, "elapsed_s": s}``.

    Raises:
        UserError: bad options, a start pose inside a wall, a route through one.
    """

    from experiments.figures.world import plot_run

    if steps is not None and steps < 0:
        raise UserError(f"--steps must be >= 0, got {steps}")
    if world_yaml is not None:
        if scenario is not None:
            raise UserError("give either --scenario or --world, not both")
        if start is None:
            raise UserError(f"{world_yaml}: --world needs --start x,y,heading_deg")
        if route is None:
            raise UserError(f"{world_yaml}: --world needs --route FILE")
        world = World.from_yaml(world_yaml, name=Path(world_yaml).stem)
        yaml_text, source = str(world_yaml), str(world_yaml)
        start_pose = parse_start(start)
        waypoints = read_route(route)
        route_source = str(route)
    else:
        sc = load_scenario(scenario or DEFAULT_SCENARIO)
        world, yaml_text, source = sc.world, str(sc.yaml_path), sc.name
        start_pose = parse_start(start) if start is not None else sc.start_pose
        waypoints = read_route(route) if route is not None else sc.route
        route_source = str(route) if route is not None else str(sc.route_path)
    check_start(world, start_pose, radius, source)
    validate_route(world, start_pose, waypoints, radius, source=route_source)
    sensor = SensorConfig(return_model=return_model)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    result = simulate(world, start_pose, waypoints, rng, sensor=sensor, radius=radius,
                      max_steps=steps, progress=progress)
    elapsed = time.perf_counter() - t0
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = save_log(out / "log.npz", true_poses=result.true_poses, controls=result.controls,
                        executed=result.executed, collided=result.collided, scans=result.scans,
                        start_pose=start_pose, motion_noise=MOTION_NOISE_DEFAULT,
                        robot_radius=radius, sensor=sensor, world=world, world_yaml=yaml_text,
                        seed=seed)
    plot_run(out / "world.png", world, start_pose, waypoints, result, n_beams=sensor.n_beams,
             title=f"{world.name}: {len(result.controls)} steps, seed {seed}")
    return {"log": log_path, "figure": out / "world.png", "world": world, "result": result,
            "elapsed_s": elapsed}
