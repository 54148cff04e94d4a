"""``jaxslam calibrate``: fit the sensor and motion model to a log by maximum likelihood.

Replays the log through the particle filter (one ``lax.scan``), differentiates the log
marginal likelihood with respect to the chosen parameters (:mod:`jaxslam.calibration`) and
follows it with Adam, the same key at every iteration (common random numbers). By default the
particles localise in the log's true world map with the normalised RFS likelihood
(``FilterSpec(likelihood="rfs", update_map=False)``), the set-up in which the sensor's
``lambda``, ``P_d`` and ``sigma_r`` are identifiable; ``--map build --likelihood bilinear`` is
the note's SLAM filter with eq. 4, whose maximum lies elsewhere. Writes
``params.json`` (readable by :func:`experiments.io.params.load_params_json`, the other
commands' ``--params``) and ``loss.png`` (loss curve and parameter traces) to ``--out``.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.errors import UserError
from experiments.io.params import load_params_json, params_to_dict, save_params_json
from experiments.sim.simlog import load_log
from experiments.sim.world import filter_grid_spec, known_map_logodds
from jaxslam import calibration
from jaxslam import laplace_replay as LR
from jaxslam.spec import FilterSpec, Params, Scan, default_params, validate_params

__all__ = ["log_arrays", "parse_fit", "parse_init", "plot_losses", "register", "run"]

DEFAULT_FIT = "p_d,clutter_rate,sigma_r,sigma_b"


def parse_fit(text: str) -> tuple[str, ...]:
    """``"p_d,sigma_r"`` -> ``("p_d", "sigma_r")``; UserError for an unknown name."""
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise UserError("--fit: give at least one parameter name")
    unknown = [n for n in names if n not in calibration.FITTABLE]
    if unknown:
        raise UserError(f"--fit: cannot fit {', '.join(unknown)}; fittable: "
                        f"{', '.join(calibration.FITTABLE)}")
    if len(set(names)) != len(names):
        raise UserError(f"--fit: a parameter is named twice in {text!r}")
    return names


def parse_init(text: str | None) -> dict:
    """``"p_d=0.5,motion_noise=0.1:0.02:0.1:0.1"`` -> field values; UserError if malformed.

    ``motion_noise`` takes four numbers separated by ``:`` (or one number for all four).
    """
    out = {}
    if not text:
        return out
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise UserError(f"--init: expected NAME=VALUE, got {item!r}")
        name, value = (s.strip() for s in item.split("=", 1))
        if name not in Params._fields:
            raise UserError(f"--init: unknown parameter {name!r}; known: "
                            f"{', '.join(Params._fields)}")
        try:
            nums = [float(v) for v in value.split(":")]
        except ValueError:
            raise UserError(f"--init: {name} must be a number, got {value!r}") from None
        if not all(math.isfinite(v) for v in nums):
            raise UserError(f"--init: {name} must be finite, got {value!r}")
        if name == "motion_noise":
            if len(nums) == 1:
                nums = nums * 4
            if len(nums) != 4:
                raise UserError(f"--init: motion_noise takes 1 or 4 numbers (a:b:c:d), "
                                f"got {value!r}")
            out[name] = tuple(nums)
        else:
            if len(nums) != 1:
                raise UserError(f"--init: {name} takes one number, got {value!r}")
            out[name] = nums[0]
    return out


def log_arrays(log, steps: int | None):
    """The filter's input from a log: scan 0 with a zero control, then the first moves.

    Returns:
        ``(controls (n+1, 2) float32, scans Scan of (n+1, M))`` with ``n = steps`` (all the
        log's moves when ``None``).

    Raises:
        UserError: if the log has fewer than ``steps`` moves.
    """
    if steps is not None and steps > log.n_steps:
        raise UserError(f"--steps {steps}: the log has only {log.n_steps} moves")
    n = log.n_steps if steps is None else int(steps)
    controls = np.concatenate([np.zeros((1, 2)), log.controls[:n]]).astype(np.float32)
    scans = Scan(*(jnp.asarray(np.asarray(a)[: n + 1]) for a in log.scans))
    return jnp.asarray(controls), scans


def plot_losses(path, result: calibration.CalibrationResult, truth: dict | None = None,
                title: str = "") -> None:
    """Loss curve and each fitted parameter's trace (dashed: the log's simulator value)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result.history)
    fig, axes = plt.subplots(1, 1 + len(names), figsize=(3.6 * (1 + len(names)), 3.2))
    it = np.arange(len(result.losses))
    axes[0].plot(it, result.losses, color="tab:blue")
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("-log p(Z | u) / step")
    axes[0].set_title("loss")
    for ax, n in zip(axes[1:], names):
        h = result.history[n].reshape(len(it), -1)
        for j in range(h.shape[1]):
            lbl = f"{n}[{j}]" if h.shape[1] > 1 else n
            ax.plot(it, h[:, j], label=lbl)
            if truth is not None and n in truth:
                t = np.asarray(truth[n], dtype=np.float64).reshape(-1)
                ax.axhline(t[j], ls="--", lw=0.8, color=ax.lines[-1].get_color())
        ax.set_xlabel("iteration")
        ax.set_title(n)
        if h.shape[1] > 1:
            ax.legend(fontsize=6)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate", help="fit the sensor and motion model to a log (maximum likelihood)",
        description="Fit model parameters to a log (a simulated log.npz from 'jaxslam "
                    "simulate', or a recorded CARMEN log or ROS bag) by gradient ascent (Adam) "
                    "on a particle estimate of the log marginal likelihood. Writes params.json "
                    "and loss.png.")
    p.add_argument("--log", required=True, metavar="FILE",
                   help="the log: a simulated .npz, or a CARMEN log (.gz/.xz too) or ROS bag")
    p.add_argument("--out", default="runs/calibrate", help="output folder "
                   "(default runs/calibrate)")
    p.add_argument("--iterations", type=int, default=60, help="Adam steps (default 60)")
    p.add_argument("--lr", type=float, default=0.1,
                   help="initial Adam learning rate on the log/logit scale, cosine-decayed to "
                        "1/20 (default 0.1)")
    p.add_argument("--method", choices=["laplace", "filter"], default="laplace",
                   help="laplace (default): particles drawn from a Gaussian fitted to each "
                        "move's posterior and weighed by its Laplace marginal "
                        "(jaxslam.laplace_replay); filter: the mapping filter's own replay, "
                        "particles from the motion model (biased when the scan is much sharper "
                        "than the motion noise)")
    p.add_argument("--particles", type=int, default=None,
                   help="particles S (default 8 with --method laplace, 16 with filter)")
    p.add_argument("--steps", type=int, default=None,
                   help="use only the first N moves (default all); an error if there are fewer")
    p.add_argument("--fit", default=None,
                   help=f"parameters to fit, comma-separated (default {DEFAULT_FIT} on a "
                        f"simulated log, {DEFAULT_FIT_RECORDED} on a recorded one; fittable: "
                        f"{', '.join(calibration.FITTABLE)})")
    p.add_argument("--init", default=None, metavar="NAME=VALUE,...",
                   help="starting values, e.g. p_d=0.5,clutter_rate=2,sigma_r=0.03 "
                        "(motion_noise=a:b:c:d)")
    p.add_argument("--params", default=None, metavar="FILE.json",
                   help="starting parameters file (--init overrides its fields)")
    p.add_argument("--map", choices=["known", "build"], default=None, dest="map_source",
                   help="simulated logs: known (default): the particles localise in the log's "
                        "true world map; build: every particle builds its own map as the log "
                        "goes (recorded logs always build)")
    p.add_argument("--likelihood", choices=["rfs", "bilinear", "nearest"], default="rfs",
                   help="--method filter only: rfs (default), the normalised RFS likelihood; "
                        "bilinear/nearest: the note's eq. 4, which is only proportional and "
                        "cannot identify lambda, P_d, sigma_r")
    p.add_argument("--eq4-only", action="store_true",
                   help="with an eq. 4 likelihood, maximise the bare sum of its normalisers, "
                        "without the Poisson clutter factor exp(-lambda) per scan")
    g = p.add_argument_group("recorded logs (CARMEN, ROS bags)")
    g.add_argument("--max-scans", type=int, default=None,
                   help="the segment: the first N scans of the log")
    g.add_argument("--time-range", default=None, metavar="T0:T1",
                   help="the segment: the scans T0 to T1 seconds after the first")
    g.add_argument("--linear-update", type=float, default=0.2,
                   help="integrate a scan after this much travel (m, default 0.2)")
    g.add_argument("--angular-update", type=float, default=0.1,
                   help="... or this much turning (rad, default 0.1)")
    g.add_argument("--r-max", type=float, default=8.0, help="range used (m, default 8)")
    g.add_argument("--resolution", type=float, default=0.05, help="cell side (m, default 0.05)")
    g.add_argument("--beam-stride", type=int, default=1, help="use every k-th beam (default 1)")
    p.add_argument("--seed", type=int, default=0, help="filter random seed (default 0)")
    p.set_defaults(func=run)


DEFAULT_FIT_RECORDED = "p_d,clutter_rate,sigma_r,sigma_b,motion_noise"


def _check_args(args) -> None:
    if args.iterations < 1:
        raise UserError(f"--iterations must be >= 1, got {args.iterations}")
    if not (args.lr > 0 and math.isfinite(args.lr)):
        raise UserError(f"--lr must be a positive number, got {args.lr}")
    if args.particles is not None and args.particles < 1:
        raise UserError(f"--particles must be >= 1, got {args.particles}")
    if args.steps is not None and args.steps < 1:
        raise UserError(f"--steps must be >= 1, got {args.steps}")
    if args.eq4_only and args.likelihood == "rfs":
        raise UserError("--eq4-only applies to --likelihood bilinear or nearest, not rfs")
    if args.method == "laplace" and args.likelihood != "rfs":
        raise UserError("--likelihood bilinear/nearest needs --method filter (the Laplace "
                        "replay scores scans with the RFS likelihood)")
    if args.max_scans is not None and args.max_scans < 2:
        raise UserError(f"--max-scans must be >= 2, got {args.max_scans}")
    for name in ("linear_update", "angular_update", "r_max", "resolution"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"--{name.replace('_', '-')} must be a positive number, got {v}")
    if args.beam_stride < 1:
        raise UserError(f"--beam-stride must be >= 1, got {args.beam_stride}")


def _time_range(text):
    if text is None:
        return None
    try:
        t0, t1 = (float(v) for v in text.split(":"))
    except ValueError:
        raise UserError(f"--time-range: expected T0:T1 in seconds, got {text!r}") from None
    return t0, t1


def _initial(base: Params, init_values: dict) -> Params:
    try:
        init = base._replace(**{k: jnp.asarray(v, jnp.float32) for k, v in init_values.items()})
        validate_params(init)
    except ValueError as exc:
        raise UserError(f"--init: {exc}") from None
    return init


def _simulated(args, names, init_values):
    """Objective, initial params and truth of a simulated log."""
    for opt, v in (("--max-scans", args.max_scans), ("--time-range", args.time_range)):
        if v is not None:
            raise UserError(f"{opt} selects a segment of a recorded log; {args.log} is a "
                            f"simulated log (use --steps)")
    log = load_log(args.log)
    base = load_params_json(args.params) if args.params else log.sensor.params(
        motion_noise=tuple(log.motion_noise))
    init = _initial(base, init_values)
    if "motion_noise" in names and not np.any(np.asarray(log.controls) != 0):
        raise UserError(f"{args.log}: the log has no motion, motion_noise cannot be fitted")
    controls, scans = log_arrays(log, args.steps)
    world = log.world()
    map_source = args.map_source or "known"
    s = args.particles or (8 if args.method == "laplace" else 16)
    truth = {"p_d": log.sensor.p_d, "clutter_rate": log.sensor.clutter_rate,
             "sigma_r": log.sensor.sigma_r, "sigma_b": log.sensor.sigma_b,
             "motion_noise": np.asarray(log.motion_noise)}
    meta = {"map": map_source, "particles": s}
    if map_source == "known":
        # Localise in the world frame on the world's own raster from the true start pose: the
        # map is then the world cell for cell. A rotated start frame would resample the walls,
        # and the hit cells' centres would move by up to 0.7 of a cell from the simulator's,
        # which inflated the fitted sigma_r by 25 % on paper-office.
        grid = world.grid_spec
        known = known_map_logodds(world, (0.0, 0.0, 0.0), grid, value=float(init.logodds_clamp))
        pose0 = jnp.asarray(log.start_pose, jnp.float32)
    else:
        grid = filter_grid_spec(world, log.start_pose)
        known, pose0 = None, None
    if args.method == "laplace":
        spec = LR.ReplaySpec(grid=grid, sensor=log.sensor.sensor_spec(), n_particles=s,
                             build_map=map_source == "build")

        def objective(key, params):
            return LR.log_marginal_likelihood(key, params, controls, scans, spec, pose0, known)

        meta["poisson_clutter"] = False
    else:
        spec = FilterSpec(grid=grid, sensor=log.sensor.sensor_spec(), n_particles=s,
                          likelihood=args.likelihood, update_map=map_source == "build")
        poisson = args.likelihood != "rfs" and not args.eq4_only

        def objective(key, params):
            return calibration.log_marginal_likelihood(key, params, controls, scans, spec,
                                                       pose0, poisson, known)

        meta.update(likelihood=args.likelihood, poisson_clutter=poisson)
    meta["steps"] = int(controls.shape[0] - 1)
    return objective, int(controls.shape[0]), init, truth, meta


def _recorded(args, names, init_values):
    """Objective and initial params of a recorded log's segment (built maps)."""
    from experiments.calibration_log import log_problem
    from experiments.recorded.formats import read_log
    from experiments.recorded.options import MapOptions

    if args.method != "laplace":
        raise UserError("a recorded log is calibrated with --method laplace only (the "
                        "mapping filter's replay on a building-sized grid is not affordable)")
    if args.map_source == "known":
        raise UserError("a recorded log has no known map: its calibration builds the maps "
                        "(--map build)")
    time_range = _time_range(args.time_range)
    log = read_log(args.log)
    d = MapOptions()
    base = load_params_json(args.params) if args.params else default_params(
        p_d=d.p_d, clutter_rate=d.clutter_rate, sigma_r=d.sigma_r, sigma_b=d.sigma_b,
        motion_noise=tuple(d.alphas), logodds_clamp=d.logodds_clamp,
        resample_threshold=d.resample_threshold)
    init = _initial(base, init_values)
    s = args.particles or 8
    prob = log_problem(log, s, max_scans=args.max_scans, time_range=time_range,
                       steps=args.steps, linear_update=args.linear_update,
                       angular_update=args.angular_update, r_max=args.r_max,
                       resolution=args.resolution, beam_stride=args.beam_stride)

    def objective(key, params):
        return LR.log_marginal_likelihood(key, params, prob.controls, prob.scans, prob.spec,
                                          prob.init_pose)

    meta = {"map": "build", "particles": s, "steps": int(prob.controls.shape[0] - 1),
            "segment": list(prob.segment), "scans_integrated": len(prob.scan_indices),
            "grid": list(prob.spec.grid.shape), "linear_update": args.linear_update,
            "angular_update": args.angular_update, "r_max": prob.spec.sensor.r_max,
            "resolution": args.resolution, "beam_stride": args.beam_stride}
    return objective, int(prob.controls.shape[0]), init, None, meta


def _is_simulated(path: str) -> bool:
    return Path(path).suffix == ".npz"


def run(args) -> int:
    _check_args(args)
    recorded = not _is_simulated(args.log)
    names = parse_fit(args.fit or (DEFAULT_FIT_RECORDED if recorded else DEFAULT_FIT))
    init_values = parse_init(args.init)
    build = _recorded if recorded else _simulated
    objective, n_scans, init, truth, meta = build(args, names, init_values)
    fields = params_to_dict(init)

    from tqdm import tqdm

    bar = tqdm(total=args.iterations, desc="calibrate", unit="it", disable=None)
    times = []
    t_last = [time.perf_counter()]

    def callback(i, loss, params):
        now = time.perf_counter()
        times.append(now - t_last[0])
        t_last[0] = now
        bar.set_postfix(loss=f"{loss:.3f}")
        bar.update(1)

    key = jax.random.PRNGKey(args.seed)
    try:
        result = calibration.fit(key, objective, n_scans, init, names,
                                 iterations=args.iterations, lr=args.lr, callback=callback)
    except FloatingPointError as exc:
        raise UserError(f"{args.log}: {exc}") from None
    finally:
        bar.close()

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    per_it = float(np.median(times[1:])) if len(times) > 1 else float(times[0])
    meta = {"log": str(args.log), "method": args.method, "iterations": args.iterations,
            "lr": args.lr, "fit": list(names), "seed": args.seed, **meta,
            "initial": params_to_dict(init), "initial_loss": float(result.losses[0]),
            "final_loss": float(result.losses[-1]), "seconds_per_iteration": per_it}
    save_params_json(out / "params.json", result.params, extra={"calibration": meta})
    plot_losses(out / "loss.png", result, truth=truth,
                title=f"calibration on {Path(args.log).name}, {meta['steps']} moves, "
                      f"S = {meta['particles']}")
    fitted = params_to_dict(result.params)
    print(f"{'parameter':<18}{'initial':>12}{'fitted':>12}{'log value':>12}")
    for n in names:
        a = np.atleast_1d(fields[n])
        b = np.atleast_1d(fitted[n])
        t = np.atleast_1d(truth[n]) if truth is not None else None
        for j in range(len(b)):
            lbl = f"{n}[{j}]" if len(b) > 1 else n
            tv = f"{t[j]:>12.5g}" if t is not None else f"{'-':>12}"
            print(f"{lbl:<18}{a[j]:>12.5g}{b[j]:>12.5g}{tv}")
    print(f"loss {result.losses[0]:.4f} -> {result.losses[-1]:.4f}; "
          f"{per_it:.3f} s per iteration (median after the first)")
    print(f"wrote {out / 'params.json'} and {out / 'loss.png'}")
    return 0
