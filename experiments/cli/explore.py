"""``jaxslam explore``: one autonomous exploration mission (:mod:`experiments.mission`).

Writes into ``--out``: ``metrics.json``, ``map.pgm`` + ``map.yaml`` (the estimate in the world
frame), ``map_prob.npz``, ``history.npz``, ``trajectory_est.tum``, ``trajectory_true.tum``,
``map.png`` (the note's Figure 3) and ``decision_<n>.png`` (Figure 1).
"""

from __future__ import annotations

from experiments.errors import UserError
from experiments.mission import (
    ESTIMATORS,
    REWARD_VARIANTS,
    MissionConfig,
    enable_compilation_cache,
    run_mission,
)
from experiments.sim.scenarios import DEFAULT_SCENARIO, SCENARIOS
from experiments.sim.simulate import parse_start
from jaxslam.spec import REFINE_METHODS
from planning.planners import PLANNERS
from planning.reward import STEP_WEIGHTS

__all__ = ["add_batch_options", "add_mission_options", "config_from_args", "register", "run"]

_DEFAULTS = MissionConfig()


def add_mission_options(p, sweep: bool = False) -> None:
    """The options shared by ``explore``, ``mc`` and ``sweep`` (``sweep`` takes lists)."""
    p.add_argument("--scenario", choices=list(SCENARIOS), default=None,
                   help=f"built-in scenario (default {DEFAULT_SCENARIO})")
    p.add_argument("--world", metavar="MAP.yaml",
                   help="a ROS map_server YAML file as the world (needs --start)")
    p.add_argument("--start", metavar="X,Y,HEADING_DEG", help="start pose (world frame)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    if not sweep:
        p.add_argument("--alpha", type=float, default=_DEFAULTS.alpha,
                       help=f"Renyi divergence order, >= 0 (default {_DEFAULTS.alpha})")
        p.add_argument("--planner", choices=PLANNERS, default=_DEFAULTS.planner,
                       help=f"how to choose among the candidates (default {_DEFAULTS.planner})")
    p.add_argument("--particles", type=int, default=_DEFAULTS.particles,
                   help=f"S, number of particles (default {_DEFAULTS.particles})")
    p.add_argument("--reward-variant", choices=REWARD_VARIANTS, default=_DEFAULTS.reward_variant,
                   help="likelihood inside gamma: eq7 (the note) or joint (pose and map)")
    p.add_argument("--estimator", choices=ESTIMATORS, default=_DEFAULTS.estimator,
                   help="reward estimator over the draws: mean (default) or eq6 (as printed)")
    p.add_argument("--draws", type=int, default=_DEFAULTS.draws,
                   help=f"J, hypothetical scans per evaluated step (default {_DEFAULTS.draws})")
    p.add_argument("--eval-steps", type=int, default=_DEFAULTS.eval_steps,
                   help=f"most evaluated steps per path (default {_DEFAULTS.eval_steps})")
    p.add_argument("--max-steps", type=int, default=_DEFAULTS.max_steps,
                   help=f"step cap (default {_DEFAULTS.max_steps})")
    p.add_argument("--replan-every", type=int, default=_DEFAULTS.replan_every,
                   help=f"re-plan at least every N steps (default {_DEFAULTS.replan_every})")
    p.add_argument("--return-model", choices=["cell_centre", "exact"],
                   default=_DEFAULTS.return_model, help="simulated sensor return model")
    p.add_argument("--refine-steps", type=int, default=_DEFAULTS.refine_steps,
                   help="gradient-refined proposal steps per filter step; 0 = the note's "
                        f"plain proposal (default {_DEFAULTS.refine_steps})")
    p.add_argument("--refine-method", choices=REFINE_METHODS,
                   default=_DEFAULTS.refine_method,
                   help="curvature of the refined proposal's steps on eq. 4: newton "
                        "(saddle-free, exact Hessian) or bhhh (outer product of per-return "
                        "gradients: half the cost, worse in missions) "
                        f"(default {_DEFAULTS.refine_method})")
    p.add_argument("--refine-stride", type=int, default=_DEFAULTS.refine_stride,
                   help="the refined proposal climbs eq. 4 on every k-th return; the weights "
                        f"use all (default {_DEFAULTS.refine_stride})")
    p.add_argument("--max-turn-deg", type=float, default=_DEFAULTS.max_turn_deg,
                   help="largest rotation of one turn-in-place control; longer turns are "
                        f"split, a scan after each part (default {_DEFAULTS.max_turn_deg:g})")
    p.add_argument("--gate-cells", type=int, default=_DEFAULTS.gate_cells,
                   help="eq. 3 credits each return to the (2 G + 1)^2 cells around it; 0 = "
                        "only the cell it lands in, the cell eq. 4 scores it on "
                        f"(default {_DEFAULTS.gate_cells})")
    p.add_argument("--step-weights", choices=STEP_WEIGHTS,
                   default=_DEFAULTS.step_weights,
                   help="how a path's evaluated steps make its reward: one (each once), "
                        "stride (each for the steps it stands for: the note's sum over the "
                        "path) or mean (their average, the information per step) "
                        f"(default {_DEFAULTS.step_weights})")
    p.add_argument("--tie-tolerance", type=float, default=_DEFAULTS.tie_tolerance,
                   help="Renyi rewards within this fraction of the best tie, and the shortest "
                        f"exploration path among them wins (default {_DEFAULTS.tie_tolerance:g})")
    p.add_argument("--no-bumper", dest="bumper", action="store_false",
                   help="after a collision, give the filter the commanded control, not the "
                        "part of it the robot carried out before the wall stopped it")
    p.add_argument("--backoff", type=float, default=_DEFAULTS.backoff,
                   help="after a collision, reverse this far (a.u.) before re-planning "
                        f"(default {_DEFAULTS.backoff:g}; 0: off)")
    p.add_argument("--path-check", type=float, default=_DEFAULTS.path_check,
                   help="after every step, re-plan ('blocked') when the next this many a.u. "
                        "of the plan come closer than the robot's radius to a mapped obstacle "
                        f"(default {_DEFAULTS.path_check:g}; 0: off)")
    p.add_argument("--safety-margin", type=float, default=_DEFAULTS.safety_margin,
                   help="test each control on the latest scan: shorten or skip (re-plan "
                        "'obstacle') a move that brings the robot closer than its radius plus "
                        f"this to a wall (default {_DEFAULTS.safety_margin:g})")
    p.add_argument("--no-safety-check", dest="safety_check", action="store_false",
                   help="execute every control without testing it on the scan")
    p.add_argument("--no-tight-fallback", dest="tight_fallback", action="store_false",
                   help="when no cluster is reachable, do not plan again on space thinned by "
                        "the robot's own radius (without the planning margin) before ending")


def add_batch_options(p, runs: int, runs_help: str, out: str) -> None:
    """The options shared by the batch commands ``mc`` and ``sweep``."""
    p.add_argument("--runs", type=int, default=runs, help=f"{runs_help} (default {runs})")
    p.add_argument("--workers", type=int, default=1, help="local processes (default 1)")
    p.add_argument("--decision-figures", type=int, default=0,
                   help="decision pictures per run (default 0)")
    p.add_argument("--no-figures", action="store_true", help="skip each run's map figure")
    p.add_argument("--out", default=out, help=f"output folder (default {out})")


def config_from_args(args, **overrides) -> MissionConfig:
    """A validated :class:`MissionConfig` from parsed options (raises :class:`UserError`)."""
    if args.world is not None and args.scenario is not None:
        raise UserError("give either --scenario or --world, not both")
    if args.world is not None and args.start is None:
        raise UserError(f"{args.world}: --world needs --start x,y,heading_deg")
    start = parse_start(args.start) if args.start is not None else None
    kw = dict(
        scenario=args.scenario or DEFAULT_SCENARIO,
        world=args.world,
        start=None if start is None else tuple(float(v) for v in start),
        seed=args.seed,
        particles=args.particles,
        reward_variant=args.reward_variant,
        estimator=args.estimator,
        draws=args.draws,
        eval_steps=args.eval_steps,
        max_steps=args.max_steps,
        replan_every=args.replan_every,
        return_model=args.return_model,
        refine_steps=args.refine_steps,
        refine_method=args.refine_method,
        refine_stride=args.refine_stride,
        gate_cells=args.gate_cells,
        max_turn_deg=args.max_turn_deg,
        tight_fallback=args.tight_fallback,
        bumper=args.bumper,
        backoff=args.backoff,
        path_check=args.path_check,
        safety_check=args.safety_check,
        safety_margin=args.safety_margin,
        step_weights=args.step_weights,
        tie_tolerance=args.tie_tolerance,
    )
    for name in ("alpha", "planner", "decision_figures"):
        if hasattr(args, name):
            kw[name] = getattr(args, name)
    if hasattr(args, "no_figures"):
        kw["figures"] = not args.no_figures
    kw.update(overrides)
    cfg = MissionConfig(**kw)
    cfg.validate()
    return cfg


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "explore", help="one autonomous exploration mission",
        description="Explore a built-in scenario or a ROS map with the autonomous RFS-OG-SLAM "
                    "loop until no frontier cluster is left (or the step cap); write the map, "
                    "trajectories, figures and metrics.json into --out.")
    add_mission_options(p)
    p.add_argument("--decision-figures", type=int, default=_DEFAULTS.decision_figures,
                   help=f"decision pictures to save (default {_DEFAULTS.decision_figures})")
    p.add_argument("--no-figures", action="store_true", help="skip the final map figure")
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
