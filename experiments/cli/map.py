"""``jaxslam map``: run RFS-OG-SLAM over a route (simulated first) or a log.

Two sources, one command:

* a simulated route or a ``log.npz`` of ``jaxslam simulate``: writes into ``--out``
  ``map.pgm`` + ``map.yaml`` (the estimate in the world frame, ROS ``map_server`` format,
  scale mode), ``trajectory_est.tum``, ``trajectory_true.tum``, ``map.png`` and
  ``metrics.json``;
* a recorded log (``--log`` a CARMEN log or a ROS 1/2 bag, detected): the options and outputs
  of :mod:`experiments.recorded.cli_map_log` (no ground truth; ``--relations`` scores it).

The filter options the two share (``--particles``, ``--refine-steps``, ...) have a default per
source: :data:`SIM_DEFAULTS` (the filter's own, :class:`jaxslam.spec.FilterSpec`'s) for
simulated sources, the declarations of :mod:`experiments.recorded.options` for recorded logs (a
real laser and odometry need other settings than the note's simulated sensor). Each default is
written once: the parser keeps the recorded one it was declared with, and an option left unset
takes its source's.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np

from experiments.errors import UserError
from jaxslam.spec import FilterSpec

__all__ = ["register", "run", "write_outputs"]


SIM_DEFAULTS = {"particles": FilterSpec.n_particles, "likelihood": FilterSpec.likelihood,
                "gate_cells": FilterSpec.gate_cells, "refine_steps": 3,
                "refine_method": FilterSpec.refine_method,
                "refine_stride": FilterSpec.refine_stride, "temperature": 15.0,
                "out": "runs/map"}
"""The shared options' defaults for a simulated source: the filter's own (the note's S), except
GMapping's proposal (``--proposal``, :data:`SIM_PROPOSAL`) with 3 Newton steps and eq. 4
tempered by 15 against correlated beams (``--temperature``), the setting whose uncertainty was
measured most honest at the note's S (``docs/decisions.md``, "Filter")."""

SIM_PROPOSAL = "gmapping"
"""A simulated source's default proposal (``FilterSpec.proposal``)."""


def _is_recorded(path) -> bool:
    return path is not None and not str(path).endswith(".npz")


def register(subparsers) -> None:
    from experiments.recorded import cli_map_log
    from experiments.sim.scenarios import SCENARIOS
    from jaxslam.spec import ISLAND_WEIGHTS, PROPOSALS

    p = subparsers.add_parser(
        "map", help="run the SLAM filter on a route, a simulated log or a recorded log",
        description="Run RFS-OG-SLAM on a scenario's route, simulated first (--scenario / "
                    "--world --start --route), on a log from 'jaxslam simulate' (--log "
                    "LOG.npz) or on a recorded log (--log: a CARMEN log, .gz/.xz, or a ROS 1/2 "
                    "bag). Shared filter options default per source: for simulated sources "
                    + ", ".join(f"{k} {v}" for k, v in SIM_DEFAULTS.items()) + ".")
    p.add_argument("--log", metavar="FILE", help="a log.npz of 'jaxslam simulate', or a recorded "
                   "log (CARMEN, ROS bag)")
    cli_map_log.add_arguments(p, log_option=False)
    recorded = {}  # shared options: the default depends on the source (_fill_defaults)
    for action in p._actions:
        if action.dest in SIM_DEFAULTS:
            recorded[action.dest] = action.default
            action.default = None
    s = p.add_argument_group("simulated sources")
    s.add_argument("--scenario", choices=list(SCENARIOS), default=None)
    s.add_argument("--world", metavar="MAP.yaml")
    s.add_argument("--start", metavar="X,Y,HEADING_DEG")
    s.add_argument("--route", metavar="FILE")
    s.add_argument("--steps", type=int, default=None, help="use only the first N moves")
    s.add_argument("--map-estimate", choices=["mean", "weighted"], default="mean")
    s.add_argument("--known-poses", action="store_true",
                   help="map with the true poses (one particle, no motion noise, the plain "
                        "proposal untempered)")
    s.add_argument("--proposal", choices=list(PROPOSALS), default=SIM_PROPOSAL,
                   help=f"how the filter draws and weights the poses (default {SIM_PROPOSAL})")
    s.add_argument("--weight-stride", type=int, default=1,
                   help="the weights use every k-th return (default 1)")
    s.add_argument("--scan-slots", type=int, default=128,
                   help="the filter takes the scans with their returns first, in the fewest "
                        "multiple of this many slots (the same steps up to rounding, at less "
                        "work); 0: the padded scans (default 128)")
    s.add_argument("--islands", type=int, default=1,
                   help="the particles form this many independent filters of S / islands "
                        "particles; it must divide --particles (default 1)")
    s.add_argument("--island-weights", choices=list(ISLAND_WEIGHTS), default="equal",
                   help="equal (independent filters) or evidence (weighted by their marginal "
                        "likelihoods, resampled whole when their shares' ESS is low); "
                        "default equal")
    s.add_argument("--return-model", choices=["cell_centre", "exact"], default="cell_centre")
    # The simulated sources' own options, refused with a recorded log (_check_recorded).
    sim_only = {a.dest: (a.option_strings[0], a.default) for a in s._group_actions}
    p.set_defaults(func=run, recorded_defaults=recorded, sim_only=sim_only)


def _check_recorded(args) -> None:
    """A recorded log takes none of the simulated sources' options: name those given."""
    if args.scenario or args.world:
        raise UserError("give either --log or --scenario/--world, not both")
    given = [opt for dest, (opt, default) in args.sim_only.items()
             if getattr(args, dest) != default]
    if given:
        raise UserError(f"{', '.join(given)}: options of simulated sources; a recorded log "
                        f"(--log {args.log}) does not take them")


def _fill_defaults(args) -> None:
    """Give the shared options left unset the default of the log's source."""
    defaults = args.recorded_defaults if _is_recorded(args.log) else SIM_DEFAULTS
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)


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
    _fill_defaults(args)
    if _is_recorded(args.log):
        _check_recorded(args)
        from experiments.recorded import cli_map_log

        return cli_map_log.run(args)
    return _run_simulated(args)


def _run_simulated(args) -> int:
    from tqdm import tqdm

    from experiments.mapping import filter_spec_for_log, map_log, score
    from experiments.recorded.options import MapOptions

    # The shared options' checks are their declarations' (the values, not the defaults).
    MapOptions(**{k: getattr(args, k) for k in SIM_DEFAULTS if k != "out"}).check()
    if args.steps is not None and args.steps < 0:
        raise UserError(f"--steps must be >= 0, got {args.steps}")
    if args.weight_stride < 1:
        raise UserError(f"--weight-stride must be >= 1, got {args.weight_stride}")
    if args.scan_slots < 0:
        raise UserError(f"--scan-slots must be >= 0, got {args.scan_slots}")
    if args.known_poses and args.islands != 1:
        raise UserError(f"--known-poses maps with one particle; it takes no --islands "
                        f"(got {args.islands})")
    if args.islands < 1 or args.particles % args.islands:
        raise UserError(f"--islands must be a positive divisor of --particles "
                        f"{args.particles}, got {args.islands}")
    log = _load_or_simulate(args)
    params = _params(args, log)
    n_particles = 1 if args.known_poses else args.particles
    # Known poses: the one particle follows the executed controls, unrefined and untempered.
    proposal = "motion" if args.known_poses else args.proposal
    refine_steps = 0 if args.known_poses else args.refine_steps
    temperature = 1.0 if args.known_poses else float(args.temperature)
    params = params._replace(likelihood_temperature=jax.numpy.asarray(
        temperature, params.likelihood_temperature.dtype))
    spec = filter_spec_for_log(log, n_particles=n_particles, likelihood=args.likelihood,
                               map_estimate=args.map_estimate, gate_cells=args.gate_cells,
                               refine_steps=refine_steps,
                               refine_method=args.refine_method,
                               refine_stride=args.refine_stride, proposal=proposal,
                               weight_stride=args.weight_stride, islands=args.islands,
                               island_weights=args.island_weights)
    steps = log.n_steps if args.steps is None else min(args.steps, log.n_steps)
    with tqdm(total=steps + 1, desc="filter", unit="step", disable=None) as bar:
        result = map_log(jax.random.PRNGKey(args.seed), log, params, spec,
                         true_pose_controls=args.known_poses, steps=steps, progress=bar.update,
                         scan_slots=args.scan_slots)
    metrics = score(result, log)
    metrics.update(particles=n_particles, known_poses=bool(args.known_poses),
                   likelihood=args.likelihood, map_estimate=args.map_estimate,
                   gate_cells=args.gate_cells, refine_steps=refine_steps,
                   proposal=proposal, weight_stride=args.weight_stride,
                   scan_slots=args.scan_slots, islands=args.islands,
                   island_weights=args.island_weights,
                   likelihood_temperature=temperature,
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
