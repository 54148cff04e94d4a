"""Run the filter over a simulation log (offline, one ``lax.scan``) and score the result.

Used by ``jaxslam map``, the tests and the benchmarks. The log's scan 0 (taken at the start
pose) is incorporated with a zero control, so the filter sees the same data as the robot.
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from experiments import metrics
from experiments.sim.world import filter_grid_spec
from jaxslam import filter as F
from jaxslam import se2_np
from jaxslam.grid import entropy_bits
from jaxslam.spec import FilterSpec, Params, Scan, compact_scan

__all__ = ["MappingResult", "filter_spec_for_log", "map_log", "score", "simulate_log"]

_RUN = jax.jit(F.run, static_argnums=(5, 6))  # one compiled replay per spec and chunk shape


@dataclasses.dataclass
class MappingResult:
    """What a filter run over a log produced (host NumPy arrays).

    Attributes:
        spec: the filter spec used.
        prob: ``(H, W)`` final map estimate, start frame.
        prob_world: ``(Hw, Ww)`` the estimate on the world grid.
        est_world: ``(T+1, 3)`` pose estimates of the whole set, world frame (row 0: the
            start).
        acting_world: ``(T+1, 3)`` those of the island a robot acts on
            (:func:`jaxslam.filter.acting_pose_estimate`; ``est_world`` with one island).
        true_world: ``(T+1, 3)`` true poses.
        ess: ``(T+1,)`` effective sample sizes.
        resampled: ``(T+1,)`` bool.
        log_marginal: ``(T+1,)`` log marginal likelihood increments.
        unique_ancestors: ``(T+1,)`` distinct particles surviving each step's resampling.
        pose_covered: ``(T+1,)`` bool, the true pose inside the particles' 95 % region
            (:func:`jaxslam.filter.pose_in_region`, pose ``(x, y, phi)``, chi-square(3)).
        pose_mean: ``(T+1, 3)`` the particles' weighted mean pose after each step, map frame.
        pose_cov: ``(T+1, 3, 3)`` their weighted covariance (:func:`jaxslam.filter.pose_moments`).
        true_map: ``(T+1, 3)`` the true poses in the map (start) frame.
        wall_time_s: filter time, compilation included.
    """

    spec: FilterSpec
    prob: np.ndarray
    prob_world: np.ndarray
    est_world: np.ndarray
    true_world: np.ndarray
    ess: np.ndarray
    resampled: np.ndarray
    log_marginal: np.ndarray
    wall_time_s: float
    unique_ancestors: np.ndarray | None = None
    acting_world: np.ndarray | None = None
    pose_covered: np.ndarray | None = None
    pose_mean: np.ndarray | None = None
    pose_cov: np.ndarray | None = None
    true_map: np.ndarray | None = None


def simulate_log(path, scenario: str = "paper-office", seed: int = 0, steps: int | None = None,
                 sensor=None):
    """Simulate a scenario's built-in route, save the log at ``path`` and load it back.

    Args:
        path: the ``.npz`` file to write.
        scenario: built-in scenario name.
        seed: simulator seed.
        steps: cap on the number of moves.
        sensor: a :class:`~experiments.sim.world.SensorConfig` (default: the note's).

    Returns:
        The :class:`~experiments.sim.simlog.SimLog` as read from the file.
    """
    from experiments.sim.scenarios import load_scenario
    from experiments.sim.simlog import load_log, save_log
    from experiments.sim.simulate import simulate
    from experiments.sim.world import ROBOT_RADIUS_DEFAULT, SensorConfig
    from jaxslam.spec import MOTION_NOISE_DEFAULT

    sc = load_scenario(scenario)
    sensor = SensorConfig() if sensor is None else sensor
    result = simulate(sc.world, sc.start_pose, sc.route, np.random.default_rng(seed),
                      sensor=sensor, max_steps=steps)
    if result.stuck_at is not None:
        warnings.warn(f"{scenario} route, seed {seed}: the simulated robot stuck against a wall "
                      f"from step {result.stuck_at}; the log stops there, "
                      f"{len(result.controls)} moves into the route", stacklevel=2)
    saved = save_log(path, true_poses=result.true_poses, controls=result.controls,
                     executed=result.executed, collided=result.collided, scans=result.scans,
                     start_pose=sc.start_pose, motion_noise=MOTION_NOISE_DEFAULT,
                     robot_radius=ROBOT_RADIUS_DEFAULT, sensor=sensor, world=sc.world,
                     world_yaml=str(sc.yaml_path),
                     seed=seed)
    return load_log(saved)


def filter_spec_for_log(log, n_particles: int = 40, **options) -> FilterSpec:
    """A filter spec whose grid covers the log's world as seen from its start pose."""
    grid = filter_grid_spec(log.world(), log.start_pose)
    return FilterSpec(grid=grid, sensor=log.sensor.sensor_spec(), n_particles=n_particles,
                      **options)


def map_log(key, log, params: Params, spec: FilterSpec, *, true_pose_controls: bool = False,
            steps: int | None = None, chunk: int = 25, progress=None,
            scan_slots: int = 128) -> MappingResult:
    """Run the filter over a log.

    Args:
        key: PRNG key.
        log: an :class:`experiments.sim.simlog.SimLog`.
        params: model parameters.
        spec: the filter spec (see :func:`filter_spec_for_log`).
        true_pose_controls: feed the *executed* controls instead of the commanded ones
            (with zero motion noise this is mapping with known poses).
        steps: use only the first ``steps`` moves.
        chunk: steps per compiled ``lax.scan`` call; progress is reported between chunks,
            and a last, shorter remainder runs as scans of length one (a second compile).
        progress: optional callable ``progress(n_done)`` (e.g. a tqdm ``update``).
        scan_slots: each compiled call takes its scans with their returns first, in the
            fewest multiple of this many slots that holds the fullest of them
            (:func:`jaxslam.spec.compact_scan`: the same steps up to rounding, at less work);
            0: the log's padded scans.

    Returns:
        A :class:`MappingResult`.
    """
    t0 = time.perf_counter()
    n = log.n_steps if steps is None else min(int(steps), log.n_steps)
    controls = np.asarray(log.executed if true_pose_controls else log.controls, np.float32)[:n]
    controls = np.concatenate([np.zeros((1, 2), np.float32), controls])  # scan 0: no move
    if scan_slots < 0:
        raise ValueError(f"scan_slots must be >= 0, got {scan_slots}")
    scans = Scan(*[np.asarray(a)[: n + 1] for a in log.scans])

    def scans_of(sl):
        part = Scan(*(a[sl] for a in scans))
        return Scan(*map(jnp.asarray, compact_scan(part, scan_slots) if scan_slots else part))
    run = _RUN
    state = F.init_state(spec)
    keys = jax.random.split(key, n + 1)
    infos, ests = [], []
    acting = spec.islands > 1  # the acting island's estimate too (FilterSpec.islands)
    total = n + 1
    start = 0
    while start < total:
        stop = min(start + chunk, total)
        if stop - start == chunk:
            sl = slice(start, stop)
            state, info, est = run(keys[start], state, jnp.asarray(controls[sl]),
                                   scans_of(sl), params, spec, acting)
            infos.append(jax.tree_util.tree_map(np.asarray, info))
            ests.append(jax.tree_util.tree_map(np.asarray, est))
        else:
            for k in range(start, stop):
                state, info, est = run(keys[k], state, jnp.asarray(controls[k:k + 1]),
                                       scans_of(slice(k, k + 1)), params, spec, acting)
                infos.append(jax.tree_util.tree_map(np.asarray, info))
                ests.append(jax.tree_util.tree_map(np.asarray, est))
        if progress is not None:
            progress(stop - start)
        start = stop
    info = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *infos)
    est = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *ests)
    est, acting_est = est if acting else (est, est)
    prob = np.asarray(F.map_estimate(state, spec))
    wall = time.perf_counter() - t0
    world = log.world()
    true_map = se2_np.between(np.asarray(log.start_pose, np.float64),
                              np.asarray(log.true_poses[: n + 1], np.float64))
    covered = np.asarray(F.pose_in_region(info.pose_mean, info.pose_cov, true_map))
    return MappingResult(
        spec=spec, prob=prob,
        prob_world=metrics.map_to_world(prob, spec.grid, log.start_pose, world),
        est_world=metrics.trajectory_to_world(est, log.start_pose),
        acting_world=metrics.trajectory_to_world(acting_est, log.start_pose),
        true_world=np.asarray(log.true_poses[: n + 1], np.float64),
        ess=info.ess, resampled=info.resampled, log_marginal=info.log_marginal,
        wall_time_s=wall, unique_ancestors=info.unique_ancestors, pose_covered=covered,
        pose_mean=info.pose_mean, pose_cov=info.pose_cov, true_map=true_map)


def score(result: MappingResult, log) -> dict:
    """The ``metrics.json`` numbers of a mapping run."""
    pos, head = metrics.pose_errors(result.est_world, result.true_world)
    acting = result.est_world if result.acting_world is None else result.acting_world
    world = log.world()
    return {
        "steps": int(result.est_world.shape[0] - 1),
        "mean_position_error": float(np.mean(pos)),
        "acting_position_error": float(np.mean(metrics.pose_errors(acting,
                                                                   result.true_world)[0])),
        "final_position_error": float(pos[-1]),
        "mean_heading_error_deg": float(np.mean(head)),
        "final_entropy": float(entropy_bits(jnp.asarray(result.prob))),
        "final_entropy_observable": metrics.entropy_observable(result.prob_world, world,
                                                               log.start_pose),
        "map_accuracy": metrics.map_accuracy(result.prob_world, world, log.start_pose),
        "coverage": metrics.coverage(result.prob_world, world, log.start_pose),
        "resample_fraction": float(np.mean(result.resampled)),
        "mean_ess": float(np.mean(result.ess)),
        "ess_median": float(np.median(result.ess)),
        "unique_ancestors_median": float(np.median(result.unique_ancestors)),
        "pose_coverage_95": float(np.mean(result.pose_covered)),
        "log_marginal_likelihood": float(np.sum(result.log_marginal)),
        "wall_time_s": float(result.wall_time_s),
    }
