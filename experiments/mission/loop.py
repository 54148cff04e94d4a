"""One autonomous exploration mission: world -> scan -> filter -> map -> frontiers -> plan -> move.

One file, over 400 lines, because it is one class: the :class:`Mission` loop's steps share its
state (filter, planner, robot, history), and cutting them apart would pass that state around;
its policy rules are already pure functions in :mod:`planning.policy` and its outputs in
:mod:`experiments.mission.outputs`.

The loop (:class:`Mission`), one time step per control:

1. At the start the robot takes a scan and the filter processes it with a zero control.
2. **Decision** (at the start and when a re-planning trigger holds): the map estimate and the
   pose estimate come to the host; :func:`planning.candidates.plan_with_fallback` builds the
   padded candidates on them; if the termination test holds the mission ends (the note: no
   frontier cluster with more than 14 cells); else the planner (:mod:`planning.planners`)
   scores the candidates and the chosen path's waypoints become the plan.
3. **Execution**, closed loop on the *estimated* pose: each step the next control is
   :func:`planning.paths.controls_toward` the next waypoint, tested on the latest scan
   (:func:`planning.policy.safe_control`); the true robot executes it with motion noise
   (:class:`experiments.sim.robot.TrueRobot`, which stops at walls and counts collisions), the
   world simulates a scan at the true pose and the filter steps with the control (after a
   collision, with its distance scaled by the part carried out: ``bumper``) and that scan.
   Then the re-planning triggers of :mod:`planning.policy` are tested, in order.

The mission ends when the termination test holds at a decision or at the step cap.
``termination_reason`` is ``"frontier"`` (the note's criterion, on the clusters a path on the
thinned free space leads to), ``"blacklisted"`` (only blacklisted clusters are left, after
every ban was lifted once and the decision planned again) or ``"step_cap"``. ``terminated``
in the metrics is True only for ``"frontier"``.

Randomness: one seed drives everything. ``numpy.random.default_rng(seed)`` drives the world
(motion noise, sensor); ``jax.random.key(seed)`` is split into a filter key (folded with the
step number) and a planner key (folded with the decision number).

Compiled functions (the filter step, the map summary, the reward) are cached per spec in the
process, so a worker that runs several missions compiles once; the persistent compilation
cache (:func:`experiments.compilation.enable_compilation_cache`) carries them across processes.

Why one file of over 400 lines: :class:`Mission` is the loop and its state; every rule it
applies is a pure function elsewhere (:mod:`planning.policy`, :mod:`planning.candidates`), and
what remains is the bookkeeping of one mission.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import metrics as mx
from experiments.mission.config import MissionConfig, resolve_world
from experiments.mission.outputs import MissionResult, installation, write_outputs
from experiments.sim.robot import TrueRobot
from experiments.sim.world import filter_grid_spec
from jaxslam import se2_np
from jaxslam.filter import (
    FilterState,
    island_view,
    lead_island,
    make_filter,
    map_estimate,
    pose_estimate,
    pose_in_region,
)
from jaxslam.grid import entropy_bits
from jaxslam.spec import FilterSpec, compact_scan
from planning import policy
from planning.candidates import Blacklist, Candidates, plan_with_fallback
from planning.frontiers import find_frontiers
from planning.paths import controls_toward
from planning.planners import BaselineSettings, make_planner, tied_slots
from planning.reward import make_reward
from planning.reward_settings import RewardSettings

__all__ = ["Decision", "Mission", "run_mission"]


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
        record: the decision's summary for ``metrics.json`` (:func:`decision_record`).
        saved: the filter state and candidate controls kept for re-scoring
            (``MissionConfig.save_decisions``), or None.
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
    record: dict | None = None
    saved: dict | None = None


def decision_record(step: int, trigger: str, cands: Candidates, scores, chosen: int,
                    tie_tolerance: float, tied=None) -> dict:
    """What ``metrics.json`` keeps of a decision: each candidate's kind and score, the chosen
    one, and the planner's tie set (``tied``, the Renyi planner's own, ``Choice.tied``; when
    None, the candidates within ``tie_tolerance`` of the best).

    Non-finite scores (ineligible slots) become None.
    """
    n = cands.n
    s = np.asarray(scores, dtype=np.float64)[:n]
    tied = (tied_slots(scores, cands.valid, tie_tolerance) if tied is None
            else np.asarray(tied, dtype=bool))[:n]
    return dict(step=int(step), trigger=trigger, kinds=list(cands.kinds[:n]),
                scores=[float(v) if np.isfinite(v) else None for v in s], chosen=int(chosen),
                chosen_kind=cands.kinds[chosen], n_tied=int(tied.sum()),
                tie=bool(tied.sum() > 1))


@functools.lru_cache(maxsize=4)
def _filter_engine(spec: FilterSpec):
    """``(init, step, summary)`` compiled once per spec in this process."""
    init, step = make_filter(spec)

    def summary(state: FilterState):
        # With islands the robot acts on one island's estimate (FilterSpec.islands); the
        # reward and the reported uncertainty take the whole set.
        view = island_view(state, spec, lead_island(state, spec))
        prob = map_estimate(view, spec)
        return prob, pose_estimate(view), entropy_bits(prob)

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
        self._remap = mx.world_remap(self.grid, self.start_pose, self.world)
        self._free = mx.reachable_free(self.world, self.start_pose)
        self.spec = config.filter_spec(self.grid)
        self.params = config.params()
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
        self._infos = []  # (ess, unique ancestors, pose mean, pose cov) of every filter step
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
        self._coverage = [self.coverage]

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
        self._coverage.append(self.coverage)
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
            cfg = self.config
            if not cfg.safety_check or policy.backoff_is_clear(
                    self.scan, cfg.backoff, cfg.robot_radius + cfg.safety_margin,
                    cfg.safety_returns):
                self._execute(np.array([-cfg.backoff, 0.0]))

    def _safe_control(self, u):
        """``u``, or its first safe shortening on the latest scan; None to stop."""
        cfg = self.config
        if not cfg.safety_check:
            return u
        safe, shortened = policy.safe_control(u, self.scan, cfg.robot_radius + cfg.safety_margin,
                                              cfg.safety_returns)
        self.n_shortened += int(shortened)
        return safe

    def _odometry(self, u, collided: bool):
        """The control the filter is given for commanded ``u`` (see ``bumper``)."""
        if not (collided and self.config.bumper):
            return u
        return np.array([u[0] * self.robot.fraction, u[1]], dtype=np.float64)

    def _filter_step(self, control) -> None:
        t0 = time.perf_counter()
        scan = self.world.simulate_scan(self.rng, self.robot.pose, self.sensor)
        key = jax.random.fold_in(self._key_filter, self.t)
        slots = self.config.scan_slots
        self.state, info = self._step(key, self.state, jnp.asarray(control, jnp.float32),
                                      compact_scan(scan, slots) if slots else scan, self.params)
        self._infos.append((info.ess, info.unique_ancestors, info.pose_mean, info.pose_cov))
        prob, pose, ent = self._summary(self.state)
        self.prob = np.asarray(prob)
        self.pose = np.asarray(pose, dtype=np.float64)
        self.entropy = float(ent)
        self.frontiers = find_frontiers(self.prob, self.settings)
        self.scan = scan
        self._filter_seconds += time.perf_counter() - t0
        # bookkeeping for the metrics (not the filter's time): coverage of the true free space
        prob_world = mx.map_to_world(self.prob, self.grid, self.start_pose, self.world,
                                     self._remap)
        self.coverage = float(np.mean(prob_world[self._free] < mx.FREE_BELOW))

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
                                          tight_radius, self.blacklist, now=self.t,
                                          frontiers=self.frontiers)
        self.n_tight += int(tight)
        if cands.termination.done and policy.n_banned(cands) and self.blacklist.lift(self.t):
            # Only banned clusters stop the mission: the bans are older than the map, so
            # each is lifted once and the decision planned again (a second failure is final).
            self.n_lifted += 1
            cands, tight = plan_with_fallback(self.prob, self.grid, self.pose, traj,
                                              self.settings, tight_radius, self.blacklist,
                                              now=self.t, frontiers=self.frontiers)
            self.n_tight += int(tight)
        index = len(self.decisions)
        self.replans[trigger] = self.replans.get(trigger, 0) + 1
        if cands.termination.done:
            self.finished = True
            banned = policy.n_banned(cands)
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
            tol = self.config.tie_tolerance if self.config.planner == "renyi" else 0.0
            d = Decision(self.t, index, trigger, self.pose.copy(), cands, choice.scores, k,
                         cands.termination, time.perf_counter() - t0,
                         record=decision_record(self.t, trigger, cands, choice.scores, k, tol,
                                                choice.tied))
            if index < self.config.save_decisions:
                d.saved = dict(
                    poses=np.asarray(self.state.poses), log_weights=np.asarray(
                        self.state.log_weights), logodds=np.asarray(self.state.logodds),
                    controls=np.asarray(cands.controls), mask=np.asarray(cands.mask),
                    valid=np.asarray(cands.valid), kinds=np.asarray(cands.kinds[:cands.n]),
                    path_lengths=np.asarray(cands.path_lengths), step=self.t,
                    key=np.asarray(jax.random.key_data(key)), chosen=k)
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
        return policy.target_is_frontier(self.frontiers, self.grid, self.plan["target"],
                                         self.config.frontier_gone_radius)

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
        plan = self.plan
        return policy.path_blocked(self.frontiers.classes, self.grid, plan["last"],
                                   plan["waypoints"], self.pose[:2], self.config.robot_radius,
                                   self.config.path_check, plan["escape"])

    def _pop_reached(self) -> None:
        """Drop the plan's leading waypoints within ``waypoint_tolerance`` of the estimate."""
        plan = self.plan
        plan["last"], plan["waypoints"] = policy.pop_reached(
            plan["last"], plan["waypoints"], self.pose[:2], self.config.waypoint_tolerance)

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
        if policy.stalled(plan["steps"], plan["n_controls"]):
            return "stalled"
        return None

    def end_plan(self, trigger: str) -> None:
        """End the plan on ``trigger`` (from :meth:`advance`): blacklist its target when the
        policy says so (:func:`planning.policy.ban_on_plan_end`), back off after a collision
        or a stop; the next :meth:`decide` makes a new plan."""
        plan = self.plan
        if plan["kind"] == "explore":
            target = plan["target"]
            still = trigger in ("path_done", "stalled") and self._target_is_frontier()
            ban = policy.ban_on_plan_end(trigger, target, still, self._explore_ends,
                                         self.settings.blacklist_radius)
            self._explore_ends.append((np.asarray(target, dtype=np.float64), trigger))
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
                    self.end_plan(trig)
                    trigger = trig
        finally:
            if self._bar is not None:
                self._bar.close()
        return self.result()

    # -- results ------------------------------------------------------------------------------
    def _diversity(self, true_world) -> dict:
        """Is the filter's uncertainty honest: ESS before resampling, distinct ancestors, and
        how often the true pose lies in the particles' 95 % region (:func:`pose_in_region`)."""
        ess, anc, mean, cov = (np.stack([np.asarray(x[i]) for x in self._infos])
                               for i in range(4))
        true_map = se2_np.between(np.asarray(self.start_pose)[None, :],
                                  true_world).astype(np.float32)
        inside = np.asarray(pose_in_region(mean, cov, true_map))
        # The position alone (chi-square 2): a region that holds the heading but misses the
        # position is a bias the particles share, not a spread too narrow in every direction.
        inside_xy = np.asarray(pose_in_region(mean, cov, true_map, dims=2))
        # The whole set's weighted mean, the centre of that region; with islands the robot
        # acts on one island's estimate instead (mean_position_error), with one they agree.
        mixture_err, _ = mx.pose_errors(mx.trajectory_to_world(mean, self.start_pose), true_world)
        self.history_diversity = dict(
            ess=ess, unique_ancestors=anc, pose_in_95=inside, pose_in_95_xy=inside_xy,
            pose_spread=np.sqrt(np.maximum(cov[:, 0, 0] + cov[:, 1, 1], 0.0)),
            mixture_position_error=mixture_err)
        return dict(ess_median=float(np.median(ess)), ess_mean=float(np.mean(ess)),
                    unique_ancestors_median=float(np.median(anc)),
                    pose_coverage_95=float(np.mean(inside)),
                    pose_coverage_95_xy=float(np.mean(inside_xy)),
                    mixture_position_error=float(np.mean(mixture_err)))


    def result(self) -> MissionResult:
        """The :class:`MissionResult` of the mission so far."""
        est_map = np.asarray(self._est, dtype=np.float64)
        true_world = np.asarray(self._true, dtype=np.float64)
        est_world = mx.trajectory_to_world(est_map, self.start_pose)
        pos_err, head_err = mx.pose_errors(est_world, true_world)
        prob_world = mx.map_to_world(self.prob, self.grid, self.start_pose, self.world,
                                     self._remap)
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
            **self._diversity(true_world),
            steps_to_coverage_90=mx.steps_to_fraction(self._coverage, 0.90),
            steps_to_coverage_95=mx.steps_to_fraction(self._coverage, 0.95),
            decision_log=[d.record for d in self.decisions if d.record is not None],
            ties=sum(bool(d.record["tie"]) for d in self.decisions if d.record is not None),
            revisits_chosen=sum(d.record["chosen_kind"] == "revisit"
                                for d in self.decisions if d.record is not None),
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
                installation=installation(),
            ),
        )
        return MissionResult(
            config=cfg, metrics=m, world=self.world, start_pose=self.start_pose,
            grid=self.grid, prob=self.prob, prob_world=prob_world, est_map=est_map,
            est_world=est_world, true_world=true_world,
            controls=np.asarray(self._controls, dtype=np.float64).reshape(-1, 2),
            collided=np.asarray(self._collided, dtype=bool),
            entropy=np.asarray(self._entropy), n_clusters=np.asarray(self._clusters),
            coverage=np.asarray(self._coverage), diversity=self.history_diversity,
            pos_err=pos_err, head_err_deg=head_err, decisions=self.decisions,
            figure_decisions=self.figure_decisions)


def run_mission(config: MissionConfig, out_dir=None, progress: bool = False) -> MissionResult:
    """Run one mission and, when ``out_dir`` is given, write its files (:func:`write_outputs`)."""
    result = Mission(config, progress=progress).run()
    if out_dir is not None:
        write_outputs(result, out_dir)
    return result


