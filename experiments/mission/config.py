"""A mission's configuration: one declaration per option.

Each field of :class:`MissionConfig` is declared once, with :func:`option`: its default, its
help text and its check. :meth:`MissionConfig.validate` runs the checks, and
:func:`add_mission_options` builds the command line's options from the same declarations
(``--name-with-dashes``; a boolean that defaults to True becomes ``--no-name``), so adding an
option is one line here. Why each default is what it is: ``docs/decisions.md``, "Missions".
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from experiments.errors import UserError
from experiments.options import (
    add_field_options,
    check_fields,
    int_at_least,
    number,
    option,
)
from experiments.sim.scenarios import DEFAULT_SCENARIO, SCENARIOS, load_scenario
from experiments.sim.world import ROBOT_RADIUS_DEFAULT, SensorConfig, World
from jaxslam.spec import ISLAND_WEIGHTS, LIKELIHOOD_OCCUPANCY, PROPOSALS, REFINE_METHODS, FilterSpec
from planning.planners import PLANNERS
from planning.reward_settings import PREDICTIONS, STEP_WEIGHTS, RewardSettings
from planning.settings import PlannerSettings

__all__ = [
    "ESTIMATORS",
    "RETURN_MODELS",
    "REWARD_VARIANTS",
    "MissionConfig",
    "add_mission_options",
    "config_from_args",
    "resolve_world",
]

REWARD_VARIANTS = ("eq7", "joint")
ESTIMATORS = ("mean", "eq6")
RETURN_MODELS = ("cell_centre", "exact")


def parse_starts(text: str) -> tuple[float, ...]:
    """``"-2,-1,0,1,2"`` -> ``(-2.0, -1.0, 0.0, 1.0, 2.0)`` (``FilterSpec.proposal_starts``)."""
    return tuple(float(f) for f in str(text).replace(":", ",").split(",") if f.strip())


def _check_starts(text) -> str | None:
    if not isinstance(text, str):
        return "a comma-separated list of numbers"
    try:
        values = parse_starts(text)
    except ValueError:
        return "a comma-separated list of numbers"
    return None if all(math.isfinite(v) for v in values) else "finite numbers"


@dataclasses.dataclass(frozen=True)
class MissionConfig:
    """Everything that defines a mission (its seed included); JSON round-trips exactly.

    Every field's meaning is its ``help`` (``jaxslam explore --help`` prints them all);
    ``docs/decisions.md`` gives the measurements behind the defaults.
    """

    scenario: str = option(DEFAULT_SCENARIO, "built-in scenario", choices=tuple(SCENARIOS),
                           cli=False)
    world: str | None = option(None, "a ROS map_server YAML file as the world (needs --start)",
                               check=lambda v: None if v is None or isinstance(v, str)
                               else "a file name", cli=False)
    start: tuple | None = option(None, "start pose (world frame): x, y, heading in radians",
                                 check=lambda v: None if v is None or (
                                     len(v) == 3 and all(math.isfinite(x) for x in v))
                                 else "three finite numbers", cli=False)
    seed: int = option(0, "the one random seed of the mission", int_at_least(0))
    alpha: float = option(0.5, "Renyi divergence order, >= 0", number(0.0))
    particles: int = option(40, "S, number of particles", int_at_least(1))
    islands: int = option(2, "the particles form this many independent filters of "
                          "S / islands particles (it must divide S; 1: one filter, the "
                          "default until 2026-12-24); the robot acts on one island's "
                          "estimate, the reward and the reported uncertainty take all",
                          int_at_least(1))
    lead_island: int = option(0, "0: equal islands; N > 0: island 0, the one the robot acts "
                              "on, has N particles and the other islands share the rest "
                              "equally (S - N must be a multiple of islands - 1; needs "
                              "--island-weights equal)", int_at_least(0))
    island_weights: str = option("equal", "how the islands are weighted: equal (independent "
                                 "filters) or evidence (by their marginal likelihoods, "
                                 "resampled whole when their shares' ESS is low)",
                                 choices=ISLAND_WEIGHTS)
    planner: str = option("renyi", "how to choose among the candidates", choices=PLANNERS)
    reward_variant: str = option("eq7", "likelihood inside gamma: eq7 (the note) or joint "
                                 "(pose and map)", choices=REWARD_VARIANTS)
    reward_prediction: str = option("open_loop", "how the reward predicts the particles to a "
                                    "path's step: open_loop (every control's motion noise, "
                                    "no scan in between) or one_step (noise-free to the step "
                                    "before, then one step's noise: the spread the filter "
                                    "will hold)", choices=PREDICTIONS)
    estimator: str = option("mean", "reward estimator over the draws: mean or eq6 (as printed)",
                            choices=ESTIMATORS)
    draws: int = option(10, "J, hypothetical scans per evaluated step", int_at_least(1))
    eval_steps: int = option(10, "most evaluated steps per path", int_at_least(1))
    max_steps: int = option(500, "step cap", int_at_least(1))
    replan_every: int = option(100, "re-plan at least every N steps", int_at_least(1))
    robot_radius: float = option(ROBOT_RADIUS_DEFAULT, "the true robot's radius (a.u.; "
                                 "collisions)", number(0.0))
    plan_margin: float = option(0.05, "extra clearance of the planner's thinning beyond the "
                                "robot's radius (a.u.)", number(0.0))
    step_length: float = option(0.1, "longest move of one control (a.u.)",
                                number(0.0, lo_open=True))
    max_turn_deg: float = option(30.0, "largest rotation of one turn-in-place control; longer "
                                 "turns are split, a scan after each part",
                                 number(0.0, 180.0, lo_open=True))
    waypoint_tolerance: float = option(0.05, "a waypoint this close to the estimate is reached "
                                       "(a.u.)", number(0.0))
    frontier_gone_radius: float = option(0.2, "an exploration plan ends ('frontier_gone') when "
                                         "no kept frontier cell is this close to its target "
                                         "(a.u.)", number(0.0))
    frontier_clearance: int = option(3, "a frontier cell lies more than this many cells from "
                                     "every occupied cell (PlannerSettings.occupied_clearance)",
                                     int_at_least(0))
    decision_figures: int = option(3, "decision pictures to save (Figure 1)", int_at_least(0))
    figures: bool = option(True, "save the final map figure (Figure 3)")
    return_model: str = option("cell_centre", "simulated sensor return: cell centre (the "
                               "filter's model) or exact intersection", choices=RETURN_MODELS)
    refine_steps: int = option(3, "gradient-refined proposal steps per filter step; 0 = the "
                               "note's plain proposal", int_at_least(0))
    refine_method: str = option("newton", "curvature of the refined proposal's steps: newton "
                                "(saddle-free, exact Hessian) or bhhh (outer product of "
                                "per-return gradients)", choices=REFINE_METHODS)
    refine_stride: int = option(2, "the refined proposal climbs eq. 4 on every k-th return; "
                                "the weights use all", int_at_least(1))
    proposal: str = option("gmapping", "the filter's proposal: motion (the note's, refined when "
                           "refine_steps > 0, weights uncorrected) or gmapping / gmapping-is "
                           "(GMapping's improved proposal with its importance weights)",
                           choices=PROPOSALS)
    proposal_starts: str = option("", "extra starts of the gmapping proposal's search, as "
                                  "heading-noise offsets in standard deviations, comma "
                                  "separated (e.g. -2,-1,0,1,2); empty: from the motion "
                                  "draw only", check=_check_starts)
    proposal_search_stride: int = option(1, "the gmapping proposal's Newton search climbs "
                                         "eq. 4 on every k-th of the weights' returns (then "
                                         "one Newton step on all of them); its fit and "
                                         "weights use all", int_at_least(1))
    weight_stride: int = option(1, "the weights use every k-th return (beam skipping against "
                                "correlated beams); the map update uses all", int_at_least(1))
    likelihood_temperature: float = option(15.0, "eq. 4 in the weights is divided by this "
                                           "(>= 1, against correlated beams)",
                                           number(1.0))
    filter_sigma_r: float = option(0.0, "sigma_r of eq. 3-4 in the filter and the reward "
                                   "(a.u.); 0: the simulated sensor's. A larger one allows "
                                   "for a return's spread about the centre of the filter's "
                                   "cell", number(0.0))
    likelihood_occupancy: str = option("map", "the occupancy eq. 4 scores a return on in the "
                                       "filter: map (the note: the cell's r) or not-free "
                                       "(min(1, 2 r): an unknown cell scores a return as an "
                                       "occupied one does; measured worse, docs/decisions.md)",
                                       choices=LIKELIHOOD_OCCUPANCY)
    update_miss_band: float = option(0.0, "eq. 2 only raises the cells within this far "
                                     "(a.u.) of a return's range in their bearing bin; 0: "
                                     "the note's update everywhere", number(0.0))
    scan_slots: int = option(128, "the filter takes each scan with its real returns first, in "
                             "the fewest multiple of this many slots that holds them (the "
                             "same steps up to rounding, at less work; one compilation per "
                             "slot count); "
                             "0: all the sensor's slots", int_at_least(0))
    gate_cells: int = option(FilterSpec.gate_cells, "eq. 3 credits each return to the "
                             "(2 G + 1)^2 cells around it; 0 = only the cell it lands in",
                             int_at_least(0))
    tight_fallback: bool = option(True, "when no cluster is reachable, plan again on space "
                                  "thinned by the robot's own radius, then, if the robot "
                                  "cannot reach its own earlier path, along that path, "
                                  "before ending")
    bumper: bool = option(True, "after a collision, give the filter the part of the control "
                          "the robot carried out before the wall stopped it")
    backoff: float = option(0.05, "after a collision, reverse this far (a.u.) before "
                            "re-planning; 0: off", number(0.0))
    path_check: float = option(0.5, "after every step, re-plan ('blocked') when the next this "
                               "many a.u. of the plan come closer than the robot's radius to a "
                               "mapped obstacle; 0: off", number(0.0))
    safety_check: bool = option(True, "test each control on the latest scan and shorten or "
                                "skip ('obstacle') an unsafe move")
    safety_margin: float = option(0.025, "a move is unsafe when it brings the robot closer "
                                  "than its radius plus this to a wall's returns (a.u.)",
                                  number(0.0))
    safety_returns: int = option(3, "how many threatening returns make a move unsafe",
                                 int_at_least(1))
    step_weights: str = option("mean", "how a path's evaluated steps make its reward: one, "
                               "stride (the note's sum) or mean (information per step)",
                               choices=STEP_WEIGHTS)
    tie_tolerance: float = option(0.01, "Renyi rewards within this fraction of the best tie; "
                                  "the shortest exploration path among them wins",
                                  number(0.0, 1.0, hi_open=True))
    tie_se: float = option(0.0, "Renyi rewards below the best by at most this many Monte "
                           "Carlo standard errors (over the draws) also tie; 0 = off",
                           number(0.0))
    candidate_batch: int = option(1, "candidates the reward evaluates together",
                                  int_at_least(1))
    save_decisions: int = option(0, "save the filter state and candidates of the first N "
                                 "decisions (decisions/*.npz) for jaxslam rescore",
                                 int_at_least(0))

    def __post_init__(self):
        if self.start is not None:
            object.__setattr__(self, "start", tuple(float(v) for v in self.start))

    def validate(self) -> None:
        """Raise :class:`UserError` naming the first bad field."""
        check_fields(self)
        if self.world is not None and self.start is None:
            raise UserError(f"{self.world}: --world needs --start x,y,heading_deg")
        if self.proposal_search_stride > 1 and (self.proposal == "motion"
                                                 or self.refine_steps < 1):
            raise UserError(f"--proposal-search-stride {self.proposal_search_stride} needs "
                            f"--proposal gmapping or gmapping-is and --refine-steps >= 1, got "
                            f"--proposal {self.proposal} --refine-steps {self.refine_steps}")
        if self.lead_island == 0 and self.particles % self.islands:
            raise UserError(f"--islands {self.islands} must divide --particles "
                            f"{self.particles} (--islands 1 runs them as one filter)")
        rest = self.particles - self.lead_island
        if self.lead_island > 0 and (self.islands < 2 or rest <= 0
                                     or rest % (self.islands - 1)):
            raise UserError(f"--lead-island {self.lead_island} needs --islands >= 2 and "
                            f"--particles minus it ({rest}) a positive multiple of --islands "
                            f"minus 1, got --particles {self.particles} --islands "
                            f"{self.islands}")
        if self.lead_island > 0 and self.island_weights != "equal":
            raise UserError(f"--lead-island needs --island-weights equal, got "
                            f"{self.island_weights}")
        if self.tie_se > 0 and self.draws < 2:
            raise UserError(f"--tie-se {self.tie_se:g} needs --draws >= 2 (a standard error "
                            f"from the draws), got --draws {self.draws}")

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

    # -- derived settings ---------------------------------------------------------------------
    def planner_settings(self) -> PlannerSettings:
        return PlannerSettings(robot_radius=self.robot_radius + self.plan_margin,
                               step_length=self.step_length,
                               occupied_clearance=int(self.frontier_clearance),
                               max_turn=math.radians(self.max_turn_deg))

    def reward_settings(self) -> RewardSettings:
        return RewardSettings(n_draws=int(self.draws), max_eval_steps=int(self.eval_steps),
                              estimator=self.estimator, likelihood=self.reward_variant,
                              prediction=self.reward_prediction,
                              step_weights=self.step_weights,
                              tie_tolerance=float(self.tie_tolerance),
                              tie_se=float(self.tie_se),
                              candidate_batch=int(self.candidate_batch))

    def sensor(self) -> SensorConfig:
        return SensorConfig(return_model=self.return_model)

    def filter_spec(self, grid) -> FilterSpec:
        """The filter's static spec on ``grid``."""
        return FilterSpec(grid=grid, sensor=self.sensor().sensor_spec(),
                          n_particles=int(self.particles), refine_steps=int(self.refine_steps),
                          refine_method=self.refine_method,
                          refine_stride=int(self.refine_stride),
                          gate_cells=int(self.gate_cells), proposal=self.proposal,
                          weight_stride=int(self.weight_stride),
                          proposal_starts=parse_starts(self.proposal_starts),
                          proposal_search_stride=int(self.proposal_search_stride),
                          islands=int(self.islands), island_weights=self.island_weights,
                          lead_island_size=int(self.lead_island),
                          likelihood_occupancy=self.likelihood_occupancy,
                          update_miss_band=float(self.update_miss_band))

    def params(self):
        """The traced parameters: the simulated sensor's, alpha, the weights' temperature."""
        extra = {"sigma_r": float(self.filter_sigma_r)} if self.filter_sigma_r > 0 else {}
        return self.sensor().params(alpha=float(self.alpha),
                                    likelihood_temperature=float(self.likelihood_temperature),
                                    **extra)


_DEFAULTS = MissionConfig()


def _parse_start_option(text: str) -> tuple:
    from experiments.sim.simulate import parse_start

    try:
        return tuple(float(v) for v in parse_start(text))
    except UserError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--start: ")) from None


def add_mission_options(p: argparse.ArgumentParser, sweep: bool = False,
                        exclude: Sequence[str] = (), defaults: dict | None = None) -> None:
    """Add the options of every :class:`MissionConfig` field to parser ``p``.

    Args:
        p: the parser (of ``explore``, ``mc`` or ``sweep``).
        sweep: leave out ``alpha`` and ``planner``, which a sweep takes as lists.
        exclude: other fields to leave out.
        defaults: per-command defaults, e.g. ``{"decision_figures": 0}`` for batches.
    """
    defaults = dict(defaults or {})
    exclude = tuple(exclude) + (("alpha", "planner") if sweep else ())
    if "scenario" not in exclude:  # the world: a scenario, or a map file and a start pose
        p.add_argument("--scenario", choices=list(SCENARIOS), default=None,
                       help=f"built-in scenario (default {DEFAULT_SCENARIO})")
        p.add_argument("--world", metavar="MAP.yaml",
                       help="a ROS map_server YAML file as the world (needs --start)")
        p.add_argument("--start", metavar="X,Y,HEADING_DEG", type=_parse_start_option,
                       help="start pose (world frame)")
    add_field_options(p, MissionConfig, exclude=exclude, defaults=defaults)


def config_from_args(args: argparse.Namespace, **overrides) -> MissionConfig:
    """A validated :class:`MissionConfig` from options parsed by :func:`add_mission_options`.

    Fields that ``args`` lacks (excluded options) take ``overrides`` or their defaults.

    Raises:
        UserError: the first bad option.
    """
    world, scenario = getattr(args, "world", None), getattr(args, "scenario", None)
    if world is not None and scenario is not None:
        raise UserError("give either --scenario or --world, not both")
    if world is not None and getattr(args, "start", None) is None:
        raise UserError(f"{world}: --world needs --start x,y,heading_deg")
    kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(MissionConfig)
          if hasattr(args, f.name)}
    kw["scenario"] = scenario or DEFAULT_SCENARIO
    kw.update(overrides)
    cfg = MissionConfig(**kw)
    cfg.validate()
    return cfg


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
