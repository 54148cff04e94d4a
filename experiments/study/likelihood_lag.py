"""Where does eq. 4's mode lie along each move? Missions profiled step by step.

:mod:`experiments.study.bias` measures that a batch's estimates lag behind the truth on some
moves. This asks whether the particles' weights themselves point there: at every filter step
of a mission it evaluates, for each particle ``i``, eq. 4 (:func:`jaxslam.measurement.
log_likelihood`, untempered: the temperature scales the profile but does not move its mode) of
the new scan on the particle's prior map at the poses

    pose_i (+) true move (+) (delta, 0, 0),   delta in [-span, span],

the particle's previous pose carried by the move the robot really made, then shifted along its
heading. The map was built from ``pose_i``'s ancestry, so ``delta = 0`` is where an unbiased
likelihood would peak; the mode's offset (sub-grid, by a parabola through the best point and
its neighbours) below zero is a likelihood that puts the robot short of where it went. Steps
are grouped as in :mod:`experiments.study.bias` (straight moves by the coverage they uncovered;
the rest together), with the mean over steps of the particles' mean offset and a 95 %
Student-t interval over steps (neighbouring steps are not independent, so the interval is
optimistic).

    python -m experiments.study.likelihood_lag --scenario pillar-hall --seeds 0-4
        [--islands 7 --lead-island 16] [--planner nearest] [--likelihood bilinear] --out DIR

Each mission's profile is written to ``DIR/seed_<s>.npz`` as it finishes; a rerun skips the
seeds already there.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.errors import UserError
from experiments.study.bias import gain_bins, straight_moves
from experiments.study.compare import mean_interval
from experiments.study.filter_study import parse_seeds
from jaxslam import measurement, se2, se2_np
from jaxslam.spec import LIKELIHOOD_OCCUPANCY

__all__ = ["eq4_profile", "group_offsets", "main", "mode_offset", "profile_mission"]


def mode_offset(profile, deltas) -> np.ndarray:
    """The sub-grid argmax of ``profile`` ``(..., D)`` over the evenly spaced ``deltas``
    ``(D,)``: the vertex of the parabola through the best point and its two neighbours (the
    best point itself at either end or where the three are not concave)."""
    profile = np.asarray(profile, dtype=np.float64)
    deltas = np.asarray(deltas, dtype=np.float64)
    if deltas.ndim != 1 or deltas.size < 3 or profile.shape[-1] != deltas.size:
        raise ValueError(f"need a profile (..., D) over D >= 3 deltas, got {profile.shape} "
                         f"and {deltas.shape}")
    k = np.argmax(profile, axis=-1)
    kk = np.clip(k, 1, deltas.size - 2)
    a, b, c = (np.take_along_axis(profile, (kk + o)[..., None], -1)[..., 0] for o in (-1, 0, 1))
    den = a - 2.0 * b + c
    inner = (k == kk) & (den < 0)
    shift = np.where(inner, 0.5 * (a - c) / np.where(inner, den, -1.0), 0.0)
    return np.where(inner, deltas[kk] + shift * (deltas[1] - deltas[0]), deltas[k])


def eq4_profile(prev_poses, move, logodds, scan, params, spec, deltas):
    """``(S, D)``: eq. 4 of ``scan`` for each particle's map ``logodds`` ``(S, H, W)`` at
    ``prev_poses (+) move (+) (delta, 0, 0)``, ``prev_poses`` ``(S, 3)``, ``move`` ``(3,)``.

    Eq. 4 without its occlusion test (``spec.likelihood_vis_sigmas`` must be ``None``, the
    filter's default), so no depth buffer is needed."""
    if spec.likelihood_vis_sigmas is not None:
        raise ValueError("eq4_profile evaluates eq. 4 without its occlusion test; got "
                         f"likelihood_vis_sigmas={spec.likelihood_vis_sigmas}")
    depth = jnp.zeros(spec.sensor.n_vis_bins, jnp.float32)

    def one(prev, lo):
        moved = se2.compose(prev, move)
        return jax.vmap(lambda d: measurement.log_likelihood(
            se2.compose(moved, jnp.stack([d, 0.0, 0.0])), lo, depth, scan, params, spec))(deltas)

    return jax.vmap(one)(prev_poses, logodds)


# One compiled profile per spec, shared by every mission of a process.
_PROFILE = jax.jit(eq4_profile, static_argnums=(5,))


def profile_mission(config, span: float = 0.03, points: int = 61,
                    likelihood: str = "bilinear") -> dict:
    """Run one mission and profile eq. 4 at every filter step after the first.

    ``likelihood``: ``"bilinear"`` (default), the form the missions' GMapping proposal
    searches, fits and weighs with (:func:`jaxslam.refine.bilinear_terms`), or ``"nearest"``,
    the note's cell nearest the return (``FilterSpec.likelihood``'s default).

    Returns:
        ``dict(offsets (T, S), deltas (D,), likelihood, controls (T, 2), collided (T,),
        coverage (T+1,), true_world (T+1, 3), est_world (T+1, 3))``.
    """
    from experiments.mission import loop

    if likelihood not in ("bilinear", "nearest"):
        raise ValueError(f"likelihood must be bilinear or nearest, got {likelihood!r}")
    mission = loop.Mission(config)
    spec = dataclasses.replace(mission.spec, likelihood=likelihood)
    deltas = jnp.linspace(-span, span, points, dtype=jnp.float32)
    offsets = []
    previous = [np.asarray(mission.robot.pose, dtype=np.float64).copy()]
    filter_step = mission._step  # the mission's compiled step; wrapped, not replaced

    def step(key, state, control, scan, params):
        now = np.asarray(mission.robot.pose, dtype=np.float64).copy()
        move = jnp.asarray(se2_np.between(previous[-1], now), jnp.float32)
        previous.append(now)
        prof = _PROFILE(state.poses, move, state.logodds, scan, params, spec, deltas)
        offsets.append(mode_offset(np.asarray(prof), np.asarray(deltas)))
        return filter_step(key, state, control, scan, params)

    mission._step = step
    result = mission.run()
    return dict(offsets=np.stack(offsets), deltas=np.asarray(deltas), likelihood=likelihood,
                occupancy=spec.likelihood_occupancy,
                controls=np.asarray(result.controls), collided=np.asarray(result.collided),
                coverage=np.asarray(result.coverage), true_world=result.true_world,
                est_world=result.est_world)


def group_offsets(profiles, bins=(0.5, 0.8), step_length: float = 0.1) -> list[dict]:
    """The table of the module docstring over ``profiles`` (dicts of :func:`profile_mission`):
    straight moves by quantile bins of their coverage gain, then the other steps."""
    offset = np.concatenate([np.asarray(p["offsets"]).mean(axis=1) for p in profiles])
    gain = np.concatenate([np.diff(p["coverage"]) for p in profiles])
    st = np.concatenate([straight_moves(p["controls"], p["collided"], step_length)
                         for p in profiles])

    def row(group, lo, hi, values):
        mean, low, high = mean_interval(values)
        return dict(group=group, gain_low=lo, gain_high=hi, n=int(values.size), mean=mean,
                    ci_low=low, ci_high=high)

    out = [row("straight", lo, hi, offset[st][sel])
           for lo, hi, sel in gain_bins(gain[st], bins)]
    if (~st).any():
        out.append(row("other", None, None, offset[~st]))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="pillar-hall")
    p.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,2,3 (MissionConfig seeds)")
    p.add_argument("--planner", default="nearest")
    p.add_argument("--islands", type=int, default=None, help="as jaxslam explore's")
    p.add_argument("--lead-island", type=int, default=None, help="as jaxslam explore's")
    p.add_argument("--span", type=float, default=0.03, help="largest |delta| (a.u.)")
    p.add_argument("--max-steps", type=int, default=None, help="step cap (as jaxslam explore's)")
    p.add_argument("--likelihood", choices=("bilinear", "nearest"), default="bilinear",
                   help="eq. 4's form: bilinear (the missions' proposal and weights) or nearest")
    p.add_argument("--likelihood-occupancy", choices=LIKELIHOOD_OCCUPANCY, default="map",
                   help="eq. 4's occupancy in the missions' filter and in the profile (as "
                        "jaxslam explore's)")
    p.add_argument("--out", required=True, help="folder of the per-seed profiles")
    args = p.parse_args(argv)
    from experiments.mission import MissionConfig

    try:
        seeds = parse_seeds(args.seeds)
        if not args.span > 0:
            raise UserError(f"--span must be > 0, got {args.span}")
        extra = {k: v for k, v in (("islands", args.islands), ("lead_island", args.lead_island),
                                   ("max_steps", args.max_steps)) if v is not None}
        extra["likelihood_occupancy"] = args.likelihood_occupancy
        configs = {s: MissionConfig(seed=s, scenario=args.scenario, planner=args.planner,
                                    decision_figures=0, figures=False, **extra) for s in seeds}
        for c in configs.values():
            c.validate()
    except (UserError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    profiles = []
    for s in seeds:
        f = out / f"seed_{s}.npz"
        if not f.is_file():
            prof = profile_mission(configs[s], span=args.span, likelihood=args.likelihood)
            tmp = out / f".seed_{s}.tmp.npz"
            np.savez(tmp, **prof)
            tmp.replace(f)
            print(f"  seed {s}: {len(prof['offsets'])} steps", flush=True)
        with np.load(f) as z:
            prof = {k: z[k] for k in z.files}
        made = str(prof["likelihood"]) if "likelihood" in prof else None
        if made != args.likelihood:
            what = (f"profiles the {made} eq. 4" if made is not None
                    else "does not record which eq. 4 it profiles")
            print(f"error: {f} {what}, not --likelihood {args.likelihood}; use another --out",
                  file=sys.stderr)
            return 2
        # files from before the option was made with the note's occupancy, the only one then
        occ = str(prof["occupancy"]) if "occupancy" in prof else "map"
        if occ != args.likelihood_occupancy:
            print(f"error: {f} profiles missions with --likelihood-occupancy {occ}, not "
                  f"{args.likelihood_occupancy}; use another --out", file=sys.stderr)
            return 2
        profiles.append(prof)
    step = configs[seeds[0]].step_length
    table = group_offsets(profiles, step_length=step)
    print(f"{args.scenario}, seeds {args.seeds}: eq. 4's mode along the true move, mean over "
          "the particles, then over steps")
    print("| steps | coverage gained | n | mode offset (a.u.) [95 %] |")
    print("|---|---|---|---|")
    for r in table:
        gain = "-" if r["gain_low"] is None else f"{r['gain_low']:.4f} - {r['gain_high']:.4f}"
        ci = ("" if r["ci_low"] is None else f" [{r['ci_low']:+.5f}, {r['ci_high']:+.5f}]")
        print(f"| {r['group']} | {gain} | {r['n']} | {r['mean']:+.5f}{ci} |")
    (out / "table.json").write_text(json.dumps(table, indent=1))
    print(f"wrote {out}/table.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
