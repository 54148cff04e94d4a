"""One autonomous exploration mission: world -> scan -> filter -> map -> frontiers -> plan -> move.

The loop (:class:`Mission`), one time step per control:

1. At the start the robot takes a scan and the filter processes it with a zero control.
2. **Decision** (when a re-planning trigger holds, below): the map estimate and the pose
   estimate come to the host; :func:`planning.candidates.plan_candidates` builds the padded
   candidates on them; if its termination test holds the mission ends (the note: no frontier
   cluster with more than 14 cells; also when every remaining cluster is unreachable or
   blacklisted); else the planner (:mod:`planning.planners`) scores the candidates and the
   chosen path's waypoints become the plan.
3. **Execution**, closed loop on the *estimated* pose: each step the next control is
   :func:`planning.paths.controls_toward` from the current pose estimate to the next plan
   waypoint (waypoints within ``waypoint_tolerance`` count as reached), the true robot
   executes it with motion noise (:class:`experiments.sim.world.TrueRobot`, which stops at walls
   and counts collisions), the world simulates a scan at the true pose and the filter steps
   with the commanded control and that scan. After a collision the filter gets the commanded
   control with its distance scaled by the fraction the robot covered before it stopped
   (``bumper``, default on: a bump switch and the wheel encoders tell a real robot that much;
   without it the filter believes the robot drove the whole step into the wall, its estimate
   jumps by up to a step length each time, and the next plan, made from that estimate,
   drives into the wall again: measured on paper-office, seed 2, 20 collisions in a row).

Re-planning triggers, in the order they are checked. Before a control is executed:

* ``obstacle``: the control, tested on the latest scan (``safety_check``,
  :func:`planning.paths.scan_threats`), would bring the robot's centre closer than
  ``robot_radius + safety_margin`` to at least ``safety_returns`` returns, and so would its
  half and its quarter (when one of those is safe, it is executed instead). The robot does
  not make the move; it backs off as after a collision (when the scan shows the way back
  clear) and re-plans. This is the sensor's view, so neither a map error nor a pose error
  can hide the wall: with the path check alone, 7 of 30 missions still grazed walls, at pose
  errors up to 0.14. When a stop comes at the same step as the one before (no control
  executed in between), the control is executed regardless, so the loop cannot stall.

After every step:

* ``collision``: the true robot hit a wall on this step; it first backs off ``backoff`` a.u.
  (one time step, a reversing control), then re-plans;
* ``path_done``: every waypoint of the plan is reached;
* ``blocked``: the next ``path_check`` a.u. of the plan (0.5 by default, five steps; from
  the robot's place along the segment it drives, through the waypoints after it) come
  closer than the robot's own radius to a cell the current map marks occupied (outside the
  decision's escape zone). Paths are planned on free space thinned by the wider planning
  radius, so a plan is blocked only when an obstacle was mapped under it: unknown specks,
  which planning crosses as free, that turn out to be a wall corner. Without this test the
  robot followed a 28-step plan into a pillar corner mapped 20 steps before (paper-office,
  seed 1998536827, the one collision of the 30-run batch). Only the stretch ahead is
  tested: the far part of a path crosses space seen by few beams, and testing all of it
  re-planned about 20 times a mission (seed 0) for walls the robot would have re-planned
  around anyway when it got there;
* ``frontier_gone``: (exploration paths) no frontier cell of a kept cluster is left within
  ``frontier_gone_radius`` of the plan's target frontier cell: what it was going to see has
  been seen (checked on the map estimate after every step);
* ``periodic``: ``replan_every`` steps since the last decision (the note's reward is costly, so
  this bounds how stale a plan gets without re-planning at every step);
* ``stalled``: the plan has run ``2 n + 20`` steps for a path of ``n`` controls.

When a plan ends with ``path_done`` or ``stalled`` while its target is still a frontier, the
target is blacklisted (:class:`planning.candidates.Blacklist`): it could not be cleared from
there, and choosing it again would loop. A target that ends with ``frontier_gone`` again
after the robot went elsewhere in between (an earlier plan's target within the blacklist
radius also ended so, and the previous plan's target did not) is blacklisted too: frontier
cells that flicker around the free threshold at the edge of an unobservable patch would
otherwise draw the robot back forever.

The mission ends when the termination test holds at a decision or at the step cap
``max_steps``. ``termination_reason`` is

* ``"frontier"``: the note's criterion on the space the robot can reach: no frontier cluster
  with more than 14 cells is left that a path on the thinned free space leads to. Clusters
  with no path are not counted: they lie outside the building, where a beam that missed a
  not-yet-mapped wall (``P_d < 1``) marks a streak of cells free, and no robot could go;
* ``"blacklisted"``: the only reachable clusters left are blacklisted (the robot went there
  and could not clear them). Before ending so, the decision lifts every ban that was never
  lifted (:meth:`planning.candidates.Blacklist.lift`; counted in ``bans_lifted``) and plans
  again: a ban added at step 49 would otherwise still hold at step 231, though the robot had
  mapped most of the building since (paper-office, seed 1513215994). A ban added again
  where one was lifted is final, so this cannot loop;
* ``"step_cap"``.

When no cluster is reachable on the free space thinned by the planning radius (the robot's
plus ``plan_margin``), the decision plans once more on space thinned by the robot's own
radius (:func:`planning.candidates.plan_with_fallback`; counted in ``tight_plans``) before
the mission may end: doors that the map draws a little narrower than they are close on the
wider disc first.

``terminated`` in the metrics is True only for ``"frontier"``; ``clusters_left`` counts the
clusters with more than 14 cells in the final map, reachable or not.

Randomness: one seed drives everything. ``numpy.random.default_rng(seed)`` drives the world
(motion noise, sensor); ``jax.random.key(seed)`` is split into a filter key (folded with the
step number) and a planner key (folded with the decision number). The same seed gives the same
mission.

Compiled functions (the filter step, the map summary, the reward, the Shannon gain) are cached
per spec in the process, so a worker that runs several missions compiles once; the persistent
compilation cache (:func:`enable_compilation_cache`) carries compilations across processes.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import metrics as mx
from experiments.errors import UserError
from experiments.sim.scenarios import DEFAULT_SCENARIO, SCENARIOS, load_scenario
from experiments.sim.world import (
    ROBOT_RADIUS_DEFAULT,
    SensorConfig,
    TrueRobot,
    World,
    filter_grid_spec,
)
from jaxslam.filter import FilterState, make_filter, map_estimate, pose_estimate
from jaxslam.grid import entropy_bits
from jaxslam.spec import REFINE_METHODS, FilterSpec
from planning.candidates import Blacklist, Candidates, plan_with_fallback
from planning.cells import OCCUPIED, erode_disc
from planning.frontiers import find_frontiers
from planning.paths import controls_toward, path_clear, scan_threats
from planning.planners import PLANNERS, BaselineSettings, make_planner
from planning.reward import STEP_WEIGHTS, RewardSettings, make_reward
from planning.settings import PlannerSettings

__all__ = [
    "ESTIMATORS",
    "METRIC_KEYS",
    "REWARD_VARIANTS",
    "TIMING_KEYS",
    "Decision",
    "Mission",
    "MissionConfig",
    "MissionResult",
    "enable_compilation_cache",
    "load_metrics",
    "resolve_world",
    "run_mission",
    "write_json_atomic",
    "write_outputs",
]

METRIC_KEYS = (
    "steps", "terminated", "termination_reason", "termination_detail", "final_entropy",
    "final_entropy_observable", "coverage", "map_accuracy", "mean_position_error",
    "mean_heading_error_deg", "final_position_error", "max_position_error", "path_length",
    "collisions", "decisions", "replans", "blacklisted", "bans_lifted", "shortened_controls",
    "tight_plans", "clusters_left", "wall_time_s", "decision_time_s", "filter_time_s", "seed",
    "alpha", "planner", "world", "start_pose", "config", "settings",
)
"""Every key of ``metrics.json``."""

TIMING_KEYS = ("wall_time_s", "decision_time_s", "filter_time_s")
"""The metrics that measure time: the only ones that differ between two runs of one seed."""

REWARD_VARIANTS = ("eq7", "joint")
ESTIMATORS = ("mean", "eq6")


def enable_compilation_cache(path=None) -> str:
    """Turn on JAX's persistent compilation cache (default ``~/.cache/jaxslam/jax``).

    ``JAXSLAM_CACHE_DIR`` overrides the default. Returns the folder.
    """
    folder = path or os.environ.get("JAXSLAM_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "jaxslam", "jax")
    os.makedirs(folder, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return folder


@dataclasses.dataclass(frozen=True)
class MissionConfig:
    """Everything that defines a mission (its seed included); JSON round-trips exactly.

    Attributes:
        scenario: built-in scenario name (used when ``world`` is None).
        world: a ROS map YAML file as the world (needs ``start``), or None.
        start: ``(x, y, phi)`` start pose in the world frame, phi in radians; None = the
            scenario's.
        seed: the one seed of the mission.
        alpha: Renyi order (>= 0); used by the ``renyi`` planner.
        particles: S.
        planner: one of :data:`planning.planners.PLANNERS`.
        reward_variant: ``"eq7"`` (the note) or ``"joint"`` (MODEL.md's pose-and-map option).
        estimator: ``"mean"`` (MODEL.md default) or ``"eq6"`` (as printed).
        draws: J, hypothetical scans per evaluated step of the reward.
        eval_steps: the most evaluated steps of a path in the reward.
        max_steps: step cap.
        replan_every: N, re-plan at least every N steps. Default 100: re-planning often
            makes the robot dither between frontiers that tie (measured on paper-office, seed
            0: with N = 20 it oscillated at a door until the step cap, with a large N it
            ended by the frontier criterion in 373 steps).
        robot_radius: the true robot's radius (collisions).
        plan_margin: extra clearance of the planner's thinning beyond ``robot_radius``
            (the robot drives on its estimated pose, a few cm off).
        step_length: the longest move of one control (a.u.).
        max_turn_deg: the largest rotation of one turn-in-place control (degrees;
            ``PlannerSettings.max_turn``).
        waypoint_tolerance: a waypoint within this distance of the estimate is reached.
        frontier_gone_radius: see the module docstring (a.u.).
        decision_figures: how many decision pictures to save (Figure 1).
        figures: whether to save the final map figure (Figure 3).
        return_model: the simulated sensor's return model.
        refine_steps: the filter's gradient-refined proposal (``FilterSpec.refine_steps``);
            0 is the note's plain motion-model proposal. Default 3: on the loop route (five
            seeds) it brings the mean position error from 0.027 to 0.018 a.u.; in missions
            the plain proposal did much worse (0.128, 0.116 and 0.458 against 0.021, 0.025
            and 0.044 in three paper-office runs, before the bumper).
        refine_method: ``FilterSpec.refine_method`` (``"newton"`` or the cheaper ``"bhhh"``,
            which did worse in missions).
        refine_stride: ``FilterSpec.refine_stride``: the refinement climbs eq. 4 on every
            second return by default, which makes the filter step 1.6 times faster (88 ->
            55 ms on one core, 45 -> 30 ms on two) at some cost on the loop route (five
            seeds: 0.018 -> 0.023 a.u.).
        gate_cells: the cells around each return that eq. 3 credits
            (``FilterSpec.gate_cells``).
        tight_fallback: plan again on space thinned by ``robot_radius`` alone when no
            cluster is reachable (:func:`planning.candidates.plan_with_fallback`).
        bumper: after a collision, scale the control the filter gets by the fraction of the
            move carried out (module docstring); False: the commanded control as always.
        backoff: after a collision the robot reverses this far (a.u., one time step) before
            it re-plans, so the new path does not start against the wall (0: off).
        path_check: after every step, test the next ``path_check`` a.u. of the plan on the
            current map (trigger ``blocked``, module docstring); 0: off.
        safety_check: before each control, the robot tests it on its latest scan
            (:func:`planning.paths.scan_threats`): a move that would bring the robot's centre
            closer than ``robot_radius + safety_margin`` to ``safety_returns`` returns is
            shortened to a half or a quarter, or not made (trigger ``obstacle``, module
            docstring); False: off.
        safety_margin: a.u.; default 0.025: a return comes from the centre of the wall cell,
            up to 0.014 behind its face, with range noise 0.01.
        safety_returns: how many threatening returns make a move unsafe (a wall gives many;
            one or two may be clutter).
        step_weights: how the reward sums a path's evaluated steps
            (``RewardSettings.step_weights``). With the note's sensor one scan resolves the
            particles' pose spread, so eq. 7 saturates at ``log S`` on every step that sees a
            mapped wall, and ``"stride"`` (the note's sum over all steps) then just prefers
            the longest path; ``"one"`` scores every path on the same number of evaluated
            steps. Default ``"mean"``: a path's information per step; with ties counted
            generously (``tie_tolerance`` 0.01) the choice then falls on the shortest
            exploration path that keeps a mapped wall in view. In 30-run paper-office
            batches ``"one"`` (tie 1e-4) ended 1 mission by the frontier criterion (the rest
            at the 400-step cap), ``"mean"`` 25.
        tie_tolerance: candidates within this fraction of the best reward count as tied
            (``RewardSettings.tie_tolerance``); default 0.01.
        candidate_batch: candidates the reward evaluates together
            (``RewardSettings.candidate_batch``). Default 1: one at a time, the padding slots
            of the candidate batch are skipped. 2 is faster on two cores when every slot is a
            candidate (229 ms against 315 for ``benchmarks/reward.py``'s ten), but computes
            the padding too; on one core they take the same time.
    """

    scenario: str = DEFAULT_SCENARIO
    world: str | None = None
    start: tuple | None = None
    seed: int = 0
    alpha: float = 0.5
    particles: int = 40
    planner: str = "renyi"
    reward_variant: str = "eq7"
    estimator: str = "mean"
    draws: int = 10
    eval_steps: int = 10
    max_steps: int = 400
    replan_every: int = 100
    robot_radius: float = ROBOT_RADIUS_DEFAULT
    plan_margin: float = 0.05
    step_length: float = 0.1
    max_turn_deg: float = 30.0
    waypoint_tolerance: float = 0.05
    frontier_gone_radius: float = 0.2
    decision_figures: int = 3
    figures: bool = True
    return_model: str = "cell_centre"
    refine_steps: int = 3
    refine_method: str = "newton"
    refine_stride: int = 2
    gate_cells: int = FilterSpec.gate_cells
    tight_fallback: bool = True
    bumper: bool = True
    backoff: float = 0.05
    path_check: float = 0.5
    safety_check: bool = True
    safety_margin: float = 0.025
    safety_returns: int = 3
    step_weights: str = "mean"
    tie_tolerance: float = 0.01
    candidate_batch: int = 1

    def __post_init__(self):
        if self.start is not None:
            object.__setattr__(self, "start", tuple(float(v) for v in self.start))

    def validate(self) -> None:
        """Raise :class:`UserError` naming the first bad field."""
        def bad(name, what):
            raise UserError(f"--{name.replace('_', '-')} must be {what}, "
                            f"got {getattr(self, name)!r}")

        if self.world is None and self.scenario not in SCENARIOS:
            raise UserError(f"unknown scenario {self.scenario!r}; known: {', '.join(SCENARIOS)}")
        if self.world is not None and self.start is None:
            raise UserError(f"{self.world}: --world needs --start x,y,heading_deg")
        if self.start is not None and (len(self.start) != 3
                                       or not all(math.isfinite(v) for v in self.start)):
            bad("start", "three finite numbers")
        if not (isinstance(self.alpha, (int, float)) and math.isfinite(self.alpha)
                and self.alpha >= 0):
            bad("alpha", "a finite number >= 0")
        if self.planner not in PLANNERS:
            raise UserError(f"--planner: unknown planner {self.planner!r}; known: "
                            f"{', '.join(PLANNERS)}")
        if self.reward_variant not in REWARD_VARIANTS:
            bad("reward_variant", f"one of {', '.join(REWARD_VARIANTS)}")
        if self.estimator not in ESTIMATORS:
            bad("estimator", f"one of {', '.join(ESTIMATORS)}")
        for name in ("particles", "draws", "eval_steps", "max_steps", "replan_every",
                     "candidate_batch", "safety_returns", "refine_stride"):
            if int(getattr(self, name)) < 1:
                bad(name, "an integer >= 1")
        if int(self.refine_steps) < 0:
            bad("refine_steps", "an integer >= 0")
        if self.refine_method not in REFINE_METHODS:
            bad("refine_method", f"one of {', '.join(REFINE_METHODS)}")
        if int(self.gate_cells) < 0:
            bad("gate_cells", "an integer >= 0")
        if self.step_weights not in STEP_WEIGHTS:
            bad("step_weights", f"one of {', '.join(STEP_WEIGHTS)}")
        if not (math.isfinite(self.tie_tolerance) and 0.0 <= self.tie_tolerance < 1.0):
            bad("tie_tolerance", "a number in [0, 1)")
        for name in ("robot_radius", "plan_margin", "waypoint_tolerance",
                     "frontier_gone_radius", "backoff", "path_check", "safety_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                bad(name, "a finite number >= 0")
        if not (math.isfinite(self.step_length) and self.step_length > 0):
            bad("step_length", "a finite number > 0")
        if not (math.isfinite(self.max_turn_deg) and 0 < self.max_turn_deg <= 180):
            bad("max_turn_deg", "a number in (0, 180]")
        if self.decision_figures < 0:
            bad("decision_figures", "an integer >= 0")
        if self.return_model not in ("cell_centre", "exact"):
            bad("return_model", "'cell_centre' or 'exact'")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["start"] = None if self.start is None else list(self.start)
        return d

    @staticmethod
    def from_dict(d: dict) -> MissionConfig:
        names = {f.name for f in dataclasses.fields(MissionConfig)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown mission config field(s): {sorted(unknown)}")
        kw = dict(d)
        if kw.get("start") is not None:
            kw["start"] = tuple(kw["start"])
        return MissionConfig(**kw)

    # derived settings ------------------------------------------------------------------------
    def planner_settings(self) -> PlannerSettings:
        return PlannerSettings(robot_radius=self.robot_radius + self.plan_margin,
                               step_length=self.step_length, occupied_clearance=3,
                               max_turn=math.radians(self.max_turn_deg))

    def reward_settings(self) -> RewardSettings:
        return RewardSettings(n_draws=int(self.draws), max_eval_steps=int(self.eval_steps),
                              estimator=self.estimator, likelihood=self.reward_variant,
                              step_weights=self.step_weights,
                              tie_tolerance=float(self.tie_tolerance),
                              candidate_batch=int(self.candidate_batch))

    def sensor(self) -> SensorConfig:
        return SensorConfig(return_model=self.return_model)


def resolve_world(config: MissionConfig) -> tuple[World, np.ndarray, str]:
    """The world, the true start pose and a label for messages.

    Raises:
        UserError: a missing or broken map file, an unknown scenario, a start that is off the
            map, in a wall or closer than the robot radius to one.
    """
    from experiments.sim.simulate import check_start

    if config.world is not None:
        path = Path(config.world)
        if not path.is_file():
            raise UserError(f"{config.world}: world file not found")
        world = World.from_yaml(path, name=path.stem)
        source = str(config.world)
        start = np.asarray(config.start, dtype=np.float64)
    else:
        sc = load_scenario(config.scenario)
        world, source = sc.world, sc.name
        start = (np.asarray(config.start, dtype=np.float64) if config.start is not None
                 else sc.start_pose)
    check_start(world, start, config.robot_radius, source)
    return world, start, source


@dataclasses.dataclass(eq=False)
class Decision:
    """One planning decision.

    Attributes:
        step: the mission step at which it was taken.
        index: its number (0-based).
        trigger: why it was taken (``start`` or a re-planning trigger).
        pose: ``(3,)`` the estimated pose (map frame).
        candidates: the candidates (None when the mission terminated here).
        scores: ``(K,)`` the planner's scores (None when terminated).
        chosen: the chosen slot (None when terminated).
        termination: the termination test's outcome.
        seconds: time spent planning and scoring.
        prob: ``(H, W)`` the map estimate it was taken on (kept only with the candidates).
    """

    step: int
    index: int
    trigger: str
    pose: np.ndarray
    candidates: Candidates | None
    scores: np.ndarray | None
    chosen: int | None
    termination: object
    seconds: float
    prob: np.ndarray | None = None


@dataclasses.dataclass(eq=False)
class MissionResult:
    """What a finished mission produced (in memory; :func:`write_outputs` writes it).

    Attributes:
        config: the :class:`MissionConfig`.
        metrics: the ``metrics.json`` dict (keys :data:`METRIC_KEYS`).
        world: the ground truth.
        start_pose: ``(3,)`` true start (world frame).
        grid: the filter's grid (map frame).
        prob: ``(H, W)`` final map estimate, map frame.
        prob_world: ``(Hw, Ww)`` final map estimate, world frame.
        est_map: ``(T+1, 3)`` estimated poses, map frame.
        est_world: ``(T+1, 3)`` estimated poses, world frame.
        true_world: ``(T+1, 3)`` true poses, world frame.
        controls: ``(T, 2)`` commanded controls.
        collided: ``(T,)`` bool.
        entropy: ``(T+1,)`` whole-grid entropy (bits per cell) after each step.
        n_clusters: ``(T+1,)`` frontier clusters with more than 14 cells after each step.
        pos_err, head_err_deg: ``(T+1,)`` pose errors.
        decisions: the :class:`Decision` list.
        figure_decisions: the decisions kept for pictures.
    """

    config: MissionConfig
    metrics: dict
    world: World
    start_pose: np.ndarray
    grid: object
    prob: np.ndarray
    prob_world: np.ndarray
    est_map: np.ndarray
    est_world: np.ndarray
    true_world: np.ndarray
    controls: np.ndarray
    collided: np.ndarray
    entropy: np.ndarray
    n_clusters: np.ndarray
    pos_err: np.ndarray
    head_err_deg: np.ndarray
    decisions: list
    figure_decisions: list


@functools.lru_cache(maxsize=4)
def _filter_engine(spec: FilterSpec):
    """``(init, step, summary)`` compiled once per spec in this process."""
    init, step = make_filter(spec)

    def summary(state: FilterState):
        prob = map_estimate(state, spec)
        return prob, pose_estimate(state), entropy_bits(prob)

    return init, step, jax.jit(summary)


@functools.lru_cache(maxsize=4)
def _reward_engine(spec: FilterSpec, settings: RewardSettings):
    return make_reward(spec, settings)


def _figure_slots(n: int) -> set[int]:
    """Decision numbers kept for pictures: 0, 1, 3, 7, 15, ... (spread over the mission)."""
    return {2 ** i - 1 for i in range(n)}


class Mission:
    """A mission in progress (the loop of the module docstring), for stepping by hand.

    ``Mission(config).run()`` runs it to the end; a notebook can instead call
    :meth:`decide` and :meth:`advance` and look at the state in between.

    Args:
        config: the mission's configuration (validated here).
        progress: show a tqdm bar (step, frontier clusters, entropy).
        keep_decisions: keep every :class:`Decision` with its candidates (memory: a few MB
            each); by default only the ones kept for pictures keep their candidates.
    """

    def __init__(self, config: MissionConfig, progress: bool = False,
                 keep_decisions: bool = False):
        config.validate()
        self.config = config
        self.keep_decisions = keep_decisions
        self.t_start = time.perf_counter()
        self.world, self.start_pose, self.source = resolve_world(config)
        self.sensor = config.sensor()
        self.grid = filter_grid_spec(self.world, self.start_pose)
        self.spec = FilterSpec(grid=self.grid, sensor=self.sensor.sensor_spec(),
                               n_particles=int(config.particles),
                               refine_steps=int(config.refine_steps),
                               refine_method=config.refine_method,
                               refine_stride=int(config.refine_stride),
                               gate_cells=int(config.gate_cells))
        self.params = self.sensor.params(alpha=float(config.alpha))
        self.settings = config.planner_settings()
        self.baseline = BaselineSettings()
        init, self._step, self._summary = _filter_engine(self.spec)
        reward_fn = (_reward_engine(self.spec, config.reward_settings())
                     if config.planner == "renyi" else None)
        self.planner = make_planner(config.planner, self.spec, config.reward_settings(),
                                    self.baseline, reward_fn=reward_fn)
        self.rng = np.random.default_rng(config.seed)
        key = jax.random.key(config.seed)
        self._key_filter, self._key_plan = jax.random.split(key)
        self.robot = TrueRobot(self.world, self.start_pose, motion_noise=self.params.motion_noise,
                               radius=config.robot_radius)
        self.blacklist = Blacklist.from_settings(self.settings)
        self.state = init()
        self.t = 0  # controls executed
        self.decisions: list[Decision] = []
        self.figure_decisions: list[Decision] = []
        self._figure_slots = _figure_slots(config.decision_figures)
        self.replans: dict[str, int] = {}
        self.n_blacklisted = 0
        self.n_tight = 0  # decisions planned on the tight fallback (plan_with_fallback)
        self.n_lifted = 0  # decisions at which the blacklist's bans were lifted
        self.n_shortened = 0  # controls shortened by the scan test (safety_check)
        self._stopped_at = -1  # the step of the last 'obstacle' stop
        self._explore_ends: list[tuple[np.ndarray, str]] = []  # (target, trigger) per plan
        self.plan = None  # dict: waypoints, target, kind, n_controls, steps, decision
        self.finished = False
        self.reason = ""
        self.detail = ""
        self._filter_seconds = 0.0  # scans, filter steps, estimates and frontiers per step
        self._controls: list[np.ndarray] = []
        self._collided: list[bool] = []
        self._true = [self.robot.pose.copy()]
        self._bar = None
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(total=config.max_steps, desc=f"{self.source} {config.planner}",
                             unit="step", disable=None, leave=False)
        # The first scan, processed with a zero control.
        self._filter_step(np.zeros(2))
        self._est = [self.pose.copy()]
        self._entropy = [self.entropy]
        self._clusters = [len(self.frontiers.kept)]

    # -- state on the host --------------------------------------------------------------------
    def _execute(self, u) -> bool:
        """One time step: the true robot moves, the filter steps, the history grows."""
        collided = self.robot.move(self.rng, u)
        self.t += 1
        self._filter_step(self._odometry(u, collided))
        self._controls.append(np.asarray(u, dtype=np.float64))
        self._collided.append(bool(collided))
        self._true.append(self.robot.pose.copy())
        self._est.append(self.pose.copy())
        self._entropy.append(self.entropy)
        self._clusters.append(len(self.frontiers.kept))
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(frontiers=len(self.frontiers.kept),
                                  entropy=f"{self.entropy:.3f}", refresh=False)
        return collided

    def back_off(self) -> None:
        """After a collision or a stop: reverse ``backoff`` a.u. (one time step), unless the
        latest scan shows something behind the robot (``safety_check``)."""
        if self.config.backoff > 0 and self.t < self.config.max_steps:
            u = np.array([-self.config.backoff, 0.0])
            if self._threats(u) < self.config.safety_returns:
                self._execute(u)

    def _threats(self, u) -> int:
        """Returns of the latest scan that control ``u`` threatens (0 with the test off)."""
        if not self.config.safety_check:
            return 0
        z = self.scan
        return scan_threats(z.ranges, z.bearings, z.mask, u,
                            self.config.robot_radius + self.config.safety_margin)

    def _safe_control(self, u):
        """``u``, or its half or quarter, whichever is first safe on the scan; else None."""
        if u[0] == 0.0 or self._threats(u) < self.config.safety_returns:
            return u
        for f in (0.5, 0.25):
            v = np.array([u[0] * f, u[1]])
            if self._threats(v) < self.config.safety_returns:
                self.n_shortened += 1
                return v
        return None

    def _odometry(self, u, collided: bool):
        """The control the filter is given for commanded ``u`` (see ``bumper``)."""
        if not (collided and self.config.bumper):
            return u
        return np.array([u[0] * self.robot.fraction, u[1]], dtype=np.float64)

    def _filter_step(self, control) -> None:
        t0 = time.perf_counter()
        scan = self.world.simulate_scan(self.rng, self.robot.pose, self.sensor)
        key = jax.random.fold_in(self._key_filter, self.t)
        self.state, _ = self._step(key, self.state, jnp.asarray(control, jnp.float32), scan,
                                   self.params)
        prob, pose, ent = self._summary(self.state)
        self.prob = np.asarray(prob)
        self.pose = np.asarray(pose, dtype=np.float64)
        self.entropy = float(ent)
        self.frontiers = find_frontiers(self.prob, self.settings)
        self.scan = scan
        self._filter_seconds += time.perf_counter() - t0

    # -- the loop -----------------------------------------------------------------------------
    def decide(self, trigger: str = "start") -> Decision:
        """Plan candidates, test termination, score and choose; sets the plan.

        Returns:
            The :class:`Decision`; ``chosen`` is None when the mission terminated.
        """
        t0 = time.perf_counter()
        traj = np.asarray(self._est, dtype=np.float64)
        tight_radius = self.config.robot_radius if self.config.tight_fallback else None
        cands, tight = plan_with_fallback(self.prob, self.grid, self.pose, traj, self.settings,
                                          tight_radius, self.blacklist, now=self.t)
        self.n_tight += int(tight)
        if cands.termination.done and _n_banned(cands) and self.blacklist.lift(self.t):
            # Only banned clusters stop the mission: the bans are older than the map, so
            # each is lifted once and the decision planned again (a second failure is final).
            self.n_lifted += 1
            cands, tight = plan_with_fallback(self.prob, self.grid, self.pose, traj,
                                              self.settings, tight_radius, self.blacklist,
                                              now=self.t)
            self.n_tight += int(tight)
        index = len(self.decisions)
        self.replans[trigger] = self.replans.get(trigger, 0) + 1
        if cands.termination.done:
            self.finished = True
            banned = _n_banned(cands)
            self.reason = "blacklisted" if banned else "frontier"
            self.detail = cands.termination.reason + (
                f" ({banned} blacklisted)" if banned else "")
            d = Decision(self.t, index, trigger, self.pose.copy(), cands, None, None,
                         cands.termination, time.perf_counter() - t0)
        else:
            key = jax.random.fold_in(self._key_plan, index)
            choice = self.planner(key, self.state, cands, self.prob, self.params)
            k = choice.index
            self.plan = dict(waypoints=np.asarray(cands.waypoints[k][1:], dtype=np.float64),
                             last=np.asarray(cands.waypoints[k][0], dtype=np.float64),
                             escape=cands.escape if cands.escape.any() else None,
                             target=np.asarray(cands.targets[k], dtype=np.float64),
                             kind=cands.kinds[k], n_controls=int(cands.n_controls[k]), steps=0,
                             decision=index)
            d = Decision(self.t, index, trigger, self.pose.copy(), cands, choice.scores, k,
                         cands.termination, time.perf_counter() - t0)
        keep_fig = index in self._figure_slots and d.chosen is not None
        if self.keep_decisions or keep_fig:
            d.prob = self.prob.copy()
        else:
            d = dataclasses.replace(d, candidates=None)
        if keep_fig:
            self.figure_decisions.append(d)
        self.decisions.append(d)
        return d

    def _target_is_frontier(self) -> bool:
        fr = self.frontiers
        if fr.kept.size == 0:
            return False
        res = self.grid.resolution
        col, row = self.grid.world_to_cell(*self.plan["target"])
        n = int(math.ceil(self.config.frontier_gone_radius / res)) + 1
        r0, r1 = max(int(round(row)) - n, 0), min(int(round(row)) + n + 1, self.grid.height)
        c0, c1 = max(int(round(col)) - n, 0), min(int(round(col)) + n + 1, self.grid.width)
        if r0 >= r1 or c0 >= c1:
            return False
        lab = fr.labels[r0:r1, c0:c1]
        kept = np.isin(lab, fr.kept)
        if not kept.any():
            return False
        rr, cc = np.nonzero(kept)
        dist = np.hypot(rr + r0 - row, cc + c0 - col) * res
        return bool(dist.min() <= self.config.frontier_gone_radius)

    def follow(self, waypoints, kind: str = "revisit", target=None) -> None:
        """Replace the plan with waypoints ``(n, 2)`` (map frame) to drive to from the estimate.

        For stepping a mission by hand (notebooks, tests): :meth:`advance` then drives them,
        with every trigger of the loop; ``target`` (default the last waypoint) is what
        ``frontier_gone`` watches for an ``"explore"`` plan.
        """
        wps = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        if len(wps) == 0 or not np.all(np.isfinite(wps)):
            raise ValueError(f"waypoints must be a finite, non-empty (n, 2) array, "
                             f"got {waypoints!r}")
        if kind not in ("explore", "revisit"):
            raise ValueError(f"kind must be 'explore' or 'revisit', got {kind!r}")
        length = float(np.sum(np.hypot(*np.diff(np.vstack([self.pose[:2], wps]), axis=0).T)))
        self.plan = dict(waypoints=wps, last=self.pose[:2].copy(), escape=None,
                         target=wps[-1].copy() if target is None else
                         np.asarray(target, dtype=np.float64).reshape(2),
                         kind=kind, n_controls=math.ceil(length / self.config.step_length),
                         steps=0, decision=len(self.decisions) - 1)

    def _path_blocked(self) -> bool:
        """Whether the rest of the plan comes within the robot's radius of a mapped obstacle."""
        plan = self.plan
        g = self.grid
        space = erode_disc(self.frontiers.classes != OCCUPIED, self.config.robot_radius,
                           g.resolution)
        if plan["escape"] is not None:
            space |= plan["escape"]
        pts = _stretch_ahead(np.vstack([plan["last"][None, :], plan["waypoints"]]),
                             self.pose[:2], self.config.path_check)
        col, row = g.world_to_cell(pts[:, 0], pts[:, 1])
        return not path_clear(space, np.stack([row, col], axis=1))

    def _pop_reached(self) -> None:
        """Drop the plan's leading waypoints within ``waypoint_tolerance`` of the estimate."""
        plan = self.plan
        wps = plan["waypoints"]
        tol = self.config.waypoint_tolerance
        while len(wps) and math.hypot(*(wps[0] - self.pose[:2])) <= tol:
            plan["last"], wps = wps[0], wps[1:]
        plan["waypoints"] = wps

    def advance(self) -> str | None:
        """Execute one control of the plan; return the re-planning trigger that now holds.

        Returns:
            ``None`` to go on with the plan, or one of ``collision``, ``obstacle`` (no control
            was executed), ``path_done``, ``blocked``, ``frontier_gone``, ``periodic``,
            ``stalled``.
        """
        plan = self.plan
        self._pop_reached()
        if len(plan["waypoints"]) == 0:
            return "path_done"
        u = controls_toward(self.pose, plan["waypoints"][:1], self.config.step_length,
                            turn_in_place_above=self.settings.turn_in_place_above,
                            max_turn=self.settings.max_turn,
                            tolerance=self.config.waypoint_tolerance)[0]
        safe = self._safe_control(u)
        if safe is None and self._stopped_at != self.t:
            self._stopped_at = self.t
            return "obstacle"
        collided = self._execute(u if safe is None else safe)
        plan["steps"] += 1
        self._pop_reached()
        if collided:
            return "collision"
        if len(plan["waypoints"]) == 0:
            return "path_done"
        if self.config.path_check > 0 and self._path_blocked():
            return "blocked"
        if plan["kind"] == "explore" and not self._target_is_frontier():
            return "frontier_gone"
        if self.t - self.decisions[-1].step >= self.config.replan_every:
            return "periodic"
        if plan["steps"] >= 2 * plan["n_controls"] + 20:
            return "stalled"
        return None

    def _end_plan(self, trigger: str) -> None:
        plan = self.plan
        if plan["kind"] == "explore":
            target = plan["target"]
            radius = self.settings.blacklist_radius
            ban = trigger in ("path_done", "stalled") and self._target_is_frontier()
            hist = self._explore_ends
            if trigger == "frontier_gone" and hist:
                near = [math.hypot(*(target - t)) <= radius for t, _ in hist]
                # the robot went elsewhere in between, then came back to a frontier that
                # had gone away: not a frontier receding as the robot advances
                ban = (not near[-1]) and any(n and tr == "frontier_gone"
                                             for n, (_, tr) in zip(near[:-1], hist[:-1]))
            hist.append((np.asarray(target, dtype=np.float64), trigger))
            if ban:
                self.blacklist.add(target, now=self.t)
                self.n_blacklisted += 1
        self.plan = None
        if trigger in ("collision", "obstacle"):
            self.back_off()

    def run(self) -> MissionResult:
        """Run to the end (termination or the step cap) and compute the metrics."""
        trigger = "start"
        try:
            while not self.finished:
                if self.plan is None:
                    self.decide(trigger)
                    if self.finished:
                        break
                if self.t >= self.config.max_steps:
                    self.finished, self.reason = True, "step_cap"
                    self.detail = f"stopped at the step cap of {self.config.max_steps} steps"
                    break
                trig = self.advance()
                if trig is not None:
                    self._end_plan(trig)
                    trigger = trig
        finally:
            if self._bar is not None:
                self._bar.close()
        return self.result()

    # -- results ------------------------------------------------------------------------------
    def result(self) -> MissionResult:
        """The :class:`MissionResult` of the mission so far."""
        est_map = np.asarray(self._est, dtype=np.float64)
        true_world = np.asarray(self._true, dtype=np.float64)
        est_world = mx.trajectory_to_world(est_map, self.start_pose)
        pos_err, head_err = mx.pose_errors(est_world, true_world)
        prob_world = mx.map_to_world(self.prob, self.grid, self.start_pose, self.world)
        travelled = float(np.sum(np.hypot(*np.diff(true_world[:, :2], axis=0).T)))
        cfg = self.config
        m = dict(
            steps=int(self.t),
            terminated=self.reason == "frontier",
            termination_reason=self.reason or "running",
            termination_detail=self.detail,
            final_entropy=float(self.entropy),
            final_entropy_observable=mx.entropy_observable(prob_world, self.world,
                                                           self.start_pose),
            coverage=mx.coverage(prob_world, self.world, self.start_pose),
            map_accuracy=mx.map_accuracy(prob_world, self.world, self.start_pose),
            mean_position_error=float(np.mean(pos_err)),
            mean_heading_error_deg=float(np.mean(head_err)),
            final_position_error=float(pos_err[-1]),
            max_position_error=float(np.max(pos_err)),
            path_length=travelled,
            collisions=int(self.robot.collisions),
            decisions=len(self.decisions),
            replans=dict(self.replans),
            blacklisted=int(self.n_blacklisted),
            tight_plans=int(self.n_tight),
            bans_lifted=int(self.n_lifted),
            shortened_controls=int(self.n_shortened),
            clusters_left=len(self.frontiers.kept),
            wall_time_s=float(time.perf_counter() - self.t_start),
            decision_time_s=float(sum(d.seconds for d in self.decisions)),
            filter_time_s=float(self._filter_seconds),
            seed=int(cfg.seed),
            alpha=float(cfg.alpha),
            planner=cfg.planner,
            world=self.source,
            start_pose=[float(v) for v in self.start_pose],
            config=cfg.to_dict(),
            settings=dict(
                planner=dataclasses.asdict(self.settings),
                reward=dataclasses.asdict(cfg.reward_settings()),
                baseline=dataclasses.asdict(self.baseline),
                sensor=self.sensor.to_dict(),
                motion_noise=[float(v) for v in np.asarray(self.params.motion_noise)],
                grid=dict(height=self.grid.height, width=self.grid.width,
                          resolution=self.grid.resolution, origin_x=self.grid.origin_x,
                          origin_y=self.grid.origin_y),
            ),
        )
        return MissionResult(
            config=cfg, metrics=m, world=self.world, start_pose=self.start_pose,
            grid=self.grid, prob=self.prob, prob_world=prob_world, est_map=est_map,
            est_world=est_world, true_world=true_world,
            controls=np.asarray(self._controls, dtype=np.float64).reshape(-1, 2),
            collided=np.asarray(self._collided, dtype=bool),
            entropy=np.asarray(self._entropy), n_clusters=np.asarray(self._clusters),
            pos_err=pos_err, head_err_deg=head_err, decisions=self.decisions,
            figure_decisions=self.figure_decisions)


def _stretch_ahead(polyline: np.ndarray, position: np.ndarray, length: float) -> np.ndarray:
    """The next ``length`` of a polyline ``(n >= 2, 2)``, from the projection of ``position``
    onto its first segment on, as a polyline ``(m, 2)``."""
    a, ab = polyline[0], polyline[1] - polyline[0]
    t = float(np.clip(np.dot(position - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    pts = np.vstack([a + t * ab, polyline[1:]])
    seg = np.hypot(*np.diff(pts, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.searchsorted(cum, length))  # the first vertex at least ``length`` along
    if k >= len(pts):
        return pts
    if k == 0:
        return pts[:1]
    frac = (length - cum[k - 1]) / max(float(seg[k - 1]), 1e-12)
    return np.vstack([pts[:k], pts[k - 1] + frac * (pts[k] - pts[k - 1])])


def _n_banned(cands: Candidates) -> int:
    """How many exploration clusters a decision skipped as blacklisted."""
    return sum(1 for s in cands.skipped if s.kind == "explore" and s.reason == "blacklisted")


def run_mission(config: MissionConfig, out_dir=None, progress: bool = False) -> MissionResult:
    """Run one mission and, when ``out_dir`` is given, write its files (:func:`write_outputs`)."""
    result = Mission(config, progress=progress).run()
    if out_dir is not None:
        write_outputs(result, out_dir)
    return result


def _json_safe(x):
    """Non-finite floats become None (strict JSON); containers recursively."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json_atomic(path, data) -> None:
    """Write JSON to ``path`` via a temp file in the same folder and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(_json_safe(data), f, indent=1, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_metrics(path) -> dict | None:
    """A run's ``metrics.json`` if it is complete and parseable (every key), else None."""
    try:
        with open(path) as f:
            m = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or any(k not in m for k in METRIC_KEYS):
        return None
    return m


def write_outputs(result: MissionResult, out_dir) -> Path:
    """Write a mission's files into ``out_dir``; ``metrics.json`` last, atomically.

    Files: ``map.pgm`` + ``map.yaml`` (world-frame estimate, ROS trinary with thresholds
    0.3 / 0.7), ``map_prob.npz`` (world-frame probabilities, float32), ``history.npz``
    (per-step entropy, clusters, pose errors, controls), ``trajectory_est.tum`` and
    ``trajectory_true.tum`` (world frame, timestamp = step), ``map.png`` (Figure 3),
    ``decision_<n>.png`` (Figure 1) and ``metrics.json``.

    Returns:
        The path of ``metrics.json``.
    """
    from experiments.io.mapio import save_map
    from experiments.io.tum import write_tum

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    final = out / "metrics.json"
    if final.exists():
        final.unlink()  # the folder is being redone: never leave an old, matching metrics.json
    w = result.world
    save_map(out / "map", result.prob_world, w.resolution, (w.origin_x, w.origin_y, 0.0),
             mode="trinary", occupied_thresh=mx.OCCUPIED_ABOVE, free_thresh=mx.FREE_BELOW)
    np.savez_compressed(out / "map_prob.npz", prob_world=result.prob_world.astype(np.float32))
    np.savez_compressed(out / "history.npz", entropy=result.entropy,
                        n_clusters=result.n_clusters, pos_err=result.pos_err,
                        head_err_deg=result.head_err_deg, controls=result.controls,
                        collided=result.collided)
    steps = np.arange(len(result.est_world), dtype=np.float64)
    label = f"{result.metrics['world']} planner {result.config.planner} seed {result.config.seed}"
    write_tum(out / "trajectory_est.tum", steps, result.est_world,
              header=f"estimated trajectory (world frame), {label}")
    write_tum(out / "trajectory_true.tum", steps, result.true_world,
              header=f"true trajectory (world frame), {label}")
    if result.config.figures:
        from experiments.figures.batch import plot_final_map

        plot_final_map(out / "map.png", result)
    if result.figure_decisions:
        from experiments.figures.decision import plot_decision

        for d in result.figure_decisions:
            plot_decision(out / f"decision_{d.index:03d}.png", d.prob,
                          result.grid, d.pose, d.candidates, chosen=d.chosen,
                          robot_radius=result.config.robot_radius,
                          title=f"decision {d.index} at step {d.step} ({d.trigger}): "
                                f"{d.candidates.n} candidates, {result.config.planner}")
    write_json_atomic(final, result.metrics)
    return final

