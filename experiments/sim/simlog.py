"""Simulation logs: one ``.npz`` file per simulated run.

Arrays of a log with ``T`` moves and ``M = n_beams + max_clutter`` scan slots:

=====================  ============  =======  ==================================================
name                   shape         dtype    meaning
=====================  ============  =======  ==================================================
``true_poses``         (T+1, 3)      float64  true poses ``[x, y, phi]``, world frame; row 0 is
                                              the start pose
``controls``           (T, 2)        float64  commanded controls ``u_k = [d, dphi]`` (what the
                                              filter receives)
``executed``           (T, 2)        float64  controls the true robot carried out (noisy draw,
                                              shortened on a collision):
                                              ``true_poses[k+1] = apply(true_poses[k],
                                              executed[k])``
``collided``           (T,)          bool     move ``k`` hit a wall
``ranges``             (T+1, M)      float32  scan ``k`` taken at ``true_poses[k]``: row 0 at
                                              the start (before any move), row ``k`` after
                                              move ``k``; padding 0
``bearings``           (T+1, M)      float32  bearings relative to heading, (-pi, pi]
``mask``               (T+1, M)      bool     True for a real return
``start_pose``         (3,)          float64  the true start pose (the filter's map frame)
``motion_noise``       (4,)          float64  motion-noise coefficients used
``robot_radius``       ()            float64  robot radius (a.u.)
``sensor_<field>``     ()            various  every :class:`experiments.sim.world.SensorConfig`
                                              field (``p_d``, ``clutter_rate``, ``sigma_r``,
                                              ``sigma_b``, ``n_beams``, ``r_max``,
                                              ``max_clutter``, ``return_model``)
``world_name``         ()            str      scenario name or map file
``world_yaml``         ()            str      path of the map's YAML file ("" if none)
``world_occupied``     (H, W)        bool     the ground truth (row 0 = lowest y)
``world_resolution``   ()            float64  its cell side
``world_origin``       (2,)          float64  its lower-left corner
``seed``               ()            int64    the simulator's seed
``format_version``     ()            int64    1
=====================  ============  =======  ==================================================

:func:`load_log` checks all of it and raises :class:`experiments.errors.UserError` naming the
file and the array for anything missing, mis-shaped or not finite.
"""

from __future__ import annotations

import dataclasses
import zipfile
from pathlib import Path

import numpy as np

from experiments.errors import UserError
from experiments.sim.world import SensorConfig, World
from jaxslam.spec import Scan

__all__ = ["FORMAT_VERSION", "SimLog", "load_log", "save_log"]

FORMAT_VERSION = 1
_SENSOR_FIELDS = [f.name for f in dataclasses.fields(SensorConfig)]


@dataclasses.dataclass(frozen=True, eq=False)
class SimLog:
    """A simulated run (array meanings in the module docstring)."""

    true_poses: np.ndarray
    controls: np.ndarray
    executed: np.ndarray
    collided: np.ndarray
    ranges: np.ndarray
    bearings: np.ndarray
    mask: np.ndarray
    start_pose: np.ndarray
    motion_noise: np.ndarray
    robot_radius: float
    sensor: SensorConfig
    world_name: str
    world_yaml: str
    world_occupied: np.ndarray
    world_resolution: float
    world_origin: np.ndarray
    seed: int
    source: str | None = None

    @property
    def n_steps(self) -> int:
        """T, the number of moves."""
        return self.controls.shape[0]

    @property
    def scans(self) -> Scan:
        """All ``T + 1`` scans as one :class:`jaxslam.spec.Scan` of ``(T+1, M)`` arrays."""
        return Scan(self.ranges, self.bearings, self.mask)

    def scan(self, k: int) -> Scan:
        """Scan ``k`` (taken at ``true_poses[k]``), ``(M,)`` arrays."""
        return Scan(self.ranges[k], self.bearings[k], self.mask[k])

    def world(self) -> World:
        """The ground truth stored in the log."""
        return World(self.world_occupied, self.world_resolution, self.world_origin,
                     name=self.world_name)


def save_log(path, *, true_poses, controls, executed, collided, scans: Scan, start_pose,
             motion_noise, robot_radius, sensor: SensorConfig, world: World, world_yaml="",
             seed=0) -> Path:
    """Write a log (compressed ``.npz``); shapes are checked by reading it back's rules.

    Args:
        path: output file (``.npz`` appended if missing).
        true_poses: ``(T+1, 3)``.
        controls, executed: ``(T, 2)``.
        collided: ``(T,)``.
        scans: a :class:`jaxslam.spec.Scan` of ``(T+1, M)`` arrays.
        start_pose: ``(3,)``.
        motion_noise: ``(4,)``.
        robot_radius: a.u.
        sensor: the sensor config used.
        world: the ground truth.
        world_yaml: the map file it came from.
        seed: the simulator's seed.

    Returns:
        The written path.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    arrays = dict(
        true_poses=np.asarray(true_poses, dtype=np.float64),
        controls=np.asarray(controls, dtype=np.float64).reshape(-1, 2),
        executed=np.asarray(executed, dtype=np.float64).reshape(-1, 2),
        collided=np.asarray(collided, dtype=bool).reshape(-1),
        ranges=np.asarray(scans.ranges, dtype=np.float32),
        bearings=np.asarray(scans.bearings, dtype=np.float32),
        mask=np.asarray(scans.mask, dtype=bool),
        start_pose=np.asarray(start_pose, dtype=np.float64),
        motion_noise=np.asarray(motion_noise, dtype=np.float64),
        robot_radius=np.float64(robot_radius),
        world_name=np.str_(world.name),
        world_yaml=np.str_(str(world_yaml)),
        world_occupied=world.occupied,
        world_resolution=np.float64(world.resolution),
        world_origin=np.array([world.origin_x, world.origin_y]),
        seed=np.int64(seed),
        format_version=np.int64(FORMAT_VERSION),
    )
    for k, v in sensor.to_dict().items():
        arrays[f"sensor_{k}"] = np.str_(v) if isinstance(v, str) else np.asarray(v)
    _validate(arrays, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def load_log(path) -> SimLog:
    """Read and validate a log written by :func:`save_log`.

    Raises:
        UserError: ``"<file>: ..."`` for a missing/unreadable file, a missing array, a wrong
            shape or dtype, a NaN/inf in poses, controls or scans, or an invalid sensor config.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: log file not found")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise UserError(f"{path}: not a readable .npz log ({exc})") from None
    sensor = _validate(arrays, str(path))
    return SimLog(
        true_poses=arrays["true_poses"].astype(np.float64),
        controls=arrays["controls"].astype(np.float64),
        executed=arrays["executed"].astype(np.float64),
        collided=arrays["collided"].astype(bool),
        ranges=arrays["ranges"].astype(np.float32),
        bearings=arrays["bearings"].astype(np.float32),
        mask=arrays["mask"].astype(bool),
        start_pose=arrays["start_pose"].astype(np.float64),
        motion_noise=arrays["motion_noise"].astype(np.float64),
        robot_radius=float(arrays["robot_radius"]),
        sensor=sensor,
        world_name=str(arrays["world_name"]),
        world_yaml=str(arrays["world_yaml"]),
        world_occupied=arrays["world_occupied"].astype(bool),
        world_resolution=float(arrays["world_resolution"]),
        world_origin=arrays["world_origin"].astype(np.float64),
        seed=int(arrays["seed"]),
        source=str(path),
    )


def _validate(a: dict, name: str) -> SensorConfig:
    required = ["true_poses", "controls", "executed", "collided", "ranges", "bearings", "mask",
                "start_pose", "motion_noise", "robot_radius", "world_name", "world_yaml",
                "world_occupied", "world_resolution", "world_origin", "seed", "format_version"]
    required += [f"sensor_{f}" for f in _SENSOR_FIELDS]
    missing = [k for k in required if k not in a]
    if missing:
        raise UserError(f"{name}: missing array(s) {', '.join(missing)}")
    if int(a["format_version"]) != FORMAT_VERSION:
        raise UserError(f"{name}: format_version {int(a['format_version'])} is not supported "
                        f"(expected {FORMAT_VERSION})")

    def numeric(key):
        v = np.asarray(a[key])
        if not (np.issubdtype(v.dtype, np.number) or v.dtype == bool):
            raise UserError(f"{name}: array {key} must be numeric, got dtype {v.dtype}")
        return v

    try:
        sensor = SensorConfig.from_dict({f: a[f"sensor_{f}"].item() for f in _SENSOR_FIELDS})
    except (ValueError, TypeError) as exc:
        raise UserError(f"{name}: bad sensor config ({exc})") from None
    poses = numeric("true_poses")
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] < 1:
        raise UserError(f"{name}: array true_poses must have shape (T+1, 3), got {poses.shape}")
    t = poses.shape[0] - 1
    m = sensor.max_returns
    shapes = {
        "controls": (t, 2), "executed": (t, 2), "collided": (t,),
        "ranges": (t + 1, m), "bearings": (t + 1, m), "mask": (t + 1, m),
        "start_pose": (3,), "motion_noise": (4,), "robot_radius": (),
        "world_resolution": (), "world_origin": (2,),
    }
    for key, shape in shapes.items():
        v = numeric(key)
        if v.shape != shape:
            raise UserError(f"{name}: array {key} must have shape {shape} (T = {t}, M = {m}), "
                            f"got {v.shape}")
        if v.dtype != bool and not np.all(np.isfinite(v)):
            raise UserError(f"{name}: array {key} contains NaN or inf")
    for key in ("mask", "collided"):
        if a[key].dtype != bool:
            raise UserError(f"{name}: array {key} must be bool, got dtype {a[key].dtype}")
    occ = np.asarray(a["world_occupied"])
    if occ.ndim != 2 or occ.size == 0 or occ.dtype != bool:
        raise UserError(f"{name}: array world_occupied must be a non-empty (H, W) bool array, "
                        f"got shape {occ.shape} dtype {occ.dtype}")
    if not float(a["world_resolution"]) > 0:
        raise UserError(f"{name}: array world_resolution must be > 0")
    if not np.allclose(poses[0], a["start_pose"], rtol=0, atol=1e-12):
        raise UserError(f"{name}: true_poses[0] differs from start_pose")
    return sensor
