"""Median time of one RFS-OG-SLAM filter step, beside a vectorised NumPy reference.

The note's settings: S = 40 particles, 450 beams (+ clutter), the paper-office grid in the
start frame, 0.02 cells. The scans come from a simulated run of the paper-office route; the
filter is warmed up on the first scans, then each timed step processes the next scan.

    python benchmarks/filter_step.py [--particles 40] [--layout 40x1 80x4 40x7:16] [--repeats 30]
        [--map-update block dense] [--json]

The NumPy reference is an independent float64 implementation of the same step (a loop over
particles, vectorised within a particle); ``tests/jaxslam/test_benchmark_reference.py`` checks that
it computes what the filter computes (without motion noise, on a small box world).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np

from jaxslam.spec import PROPOSALS, REFINE_METHODS, FilterSpec, compact_scan


def numpy_step(rng, log_w, poses, logodds, control, ranges, bearings, mask, p, grid, n_bins,
               gate=0, footprint=3, update_slack=0.02):
    """One filter step in NumPy float64 (same model as jaxslam.filter.step, default spec:
    eq. 3 over the ``(2 gate + 1)^2`` cells around each return, the depth buffer min-widened
    over ``footprint`` bins, the update ``update_slack`` behind the depth)."""
    s, h, w = logodds.shape
    res, ox, oy, r_max = grid["res"], grid["ox"], grid["oy"], p["r_max"]
    a = p["motion_noise"]
    xs = ox + (np.arange(w) + 0.5) * res
    ys = oy + (np.arange(h) + 0.5) * res
    q = 4.0 * (np.arange(n_bins) + 0.5) / n_bins
    qi = np.floor(q)
    f = q - qi
    dirs = np.stack([np.select([qi == 0, qi == 1, qi == 2, qi == 3], [1 - f, -f, -(1 - f), f]),
                     np.select([qi == 0, qi == 1, qi == 2, qi == 3], [f, 1 - f, -f, -(1 - f)])], 1)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    samp = (np.arange(int(math.ceil(r_max / res))) + 0.5) * res
    rr, bb = ranges[mask], bearings[mask]
    lam_c = p["clutter_rate"] * np.maximum(rr, 1e-6) / (math.pi * r_max ** 2)
    offs = np.arange(-gate, gate + 1)
    n_off = len(offs)
    new_poses = np.empty_like(poses)
    new_maps = np.empty_like(logodds)
    loglik = np.empty(s)
    for i in range(s):
        d, dphi = control
        sd = a[0] * abs(d) + a[1] * abs(dphi)
        sp = a[2] * abs(d) + a[3] * abs(dphi)
        e = rng.standard_normal(2)
        d, dphi = d + sd * e[0], dphi + sp * e[1]
        x, y, phi = poses[i]
        mid = phi + dphi / 2
        x, y, phi = x + d * math.cos(mid), y + d * math.sin(mid), phi + dphi
        new_poses[i] = (x, y, (phi + np.pi) % (2 * np.pi) - np.pi)
        ex = x + rr * np.cos(phi + bb)
        ey = y + rr * np.sin(phi + bb)
        j0 = np.floor((ex - ox) / res).astype(int)
        i0 = np.floor((ey - oy) / res).astype(int)
        ii = (i0[:, None, None] + offs[None, :, None]).repeat(n_off, 2).reshape(len(rr), -1)
        jj = (j0[:, None, None] + offs[None, None, :]).repeat(n_off, 1).reshape(len(rr), -1)
        ok = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
        cx = ox + (jj + 0.5) * res - x
        cy = oy + (ii + 0.5) * res - y
        er = (rr[:, None] - np.hypot(cx, cy)) / p["sigma_r"]
        db = bb[:, None] - (np.arctan2(cy, cx) - phi)
        eb = ((db + np.pi) % (2 * np.pi) - np.pi) / p["sigma_b"]
        g = np.exp(-0.5 * (er ** 2 + eb ** 2)) / (2 * math.pi * p["sigma_r"] * p["sigma_b"])
        S = np.zeros(h * w)
        np.add.at(S, (ii * w + jj)[ok], (g / lam_c[:, None])[ok])
        S = S.reshape(h, w)
        lo = logodds[i]
        opaque = lo > 0
        ok0 = (i0 >= 0) & (i0 < h) & (j0 >= 0) & (j0 < w)
        opaque[i0[ok0], j0[ok0]] = True
        # eq. 4, nearest cell, no occlusion test (the filter's default)
        c0x = ox + (j0 + 0.5) * res - x
        c0y = oy + (i0 + 0.5) * res - y
        r0 = np.hypot(c0x, c0y)
        dn = np.where(ok0 & (r0 <= r_max), p["p_d"], 0.0)
        occ = 1 / (1 + np.exp(-lo[i0.clip(0, h - 1), j0.clip(0, w - 1)]))
        g0 = np.exp(-0.5 * (((rr - r0) / p["sigma_r"]) ** 2 + (((bb - (np.arctan2(c0y, c0x) - phi)
                    + np.pi) % (2 * np.pi) - np.pi) / p["sigma_b"]) ** 2)) / (
                        2 * math.pi * p["sigma_r"] * p["sigma_b"])
        loglik[i] = np.sum(np.log((1 - dn * occ) * lam_c + dn * occ * g0))
        # depth buffer and visibility
        px = x + dirs[:, :1] * samp[None]
        py = y + dirs[:, 1:] * samp[None]
        sj = np.floor((px - ox) / res).astype(int)
        si = np.floor((py - oy) / res).astype(int)
        ins = (si >= 0) & (si < h) & (sj >= 0) & (sj < w)
        hit = ins & opaque[si.clip(0, h - 1), sj.clip(0, w - 1)]
        rng_c = np.hypot(ox + (sj + 0.5) * res - x, oy + (si + 0.5) * res - y)
        depth = np.where(hit, rng_c, np.inf).min(axis=1)
        depth = np.min([np.roll(depth, k) for k in range(-footprint, footprint + 1)], axis=0)
        dxg = xs[None, :] - x
        dyg = ys[:, None] - y
        rg = np.hypot(dxg, dyg)
        den = np.abs(dxg) + np.abs(dyg)
        den = np.where(den > 0, den, 1.0)
        pa = np.where(dyg >= 0, np.where(dxg >= 0, dyg / den, 1 - dxg / den),
                      np.where(dxg < 0, 2 - dyg / den, 3 + dxg / den))
        b = np.clip(np.floor(np.where(pa >= 4, 0, pa) * n_bins / 4).astype(int), 0, n_bins - 1)
        vis = (rg <= r_max) & (rg <= depth[b] + 0.5 * res + update_slack)
        new = np.where(vis, lo + np.log1p(-p["p_d"] + p["p_d"] * S), lo)
        new_maps[i] = np.clip(new, -p["clamp"], p["clamp"])
    lw = log_w + loglik
    lw -= np.logaddexp.reduce(lw)
    wts = np.exp(lw)
    if 1.0 / np.sum(wts ** 2) < p["resample_threshold"] * s:
        cdf = np.cumsum(wts)
        idx = np.minimum(np.searchsorted(cdf, (np.arange(s) + rng.random()) / s, side="right"),
                         s - 1)
        new_poses, new_maps, lw = new_poses[idx], new_maps[idx], np.full(s, -math.log(s))
    return lw, new_poses, new_maps, loglik


def numpy_inputs(params, spec):
    """``(p, grid)``: the model parameters and the grid geometry as :func:`numpy_step` takes
    them (float64 values), from a ``Params`` and a ``FilterSpec``."""
    p = {k: np.asarray(v, np.float64) for k, v in params._asdict().items()}
    pd = dict(p_d=float(p["p_d"]), clutter_rate=float(p["clutter_rate"]),
              sigma_r=float(p["sigma_r"]), sigma_b=float(p["sigma_b"]),
              motion_noise=p["motion_noise"], clamp=float(p["logodds_clamp"]),
              resample_threshold=float(p["resample_threshold"]), r_max=spec.sensor.r_max)
    g = spec.grid
    return pd, dict(res=g.resolution, ox=g.origin_x, oy=g.origin_y)


def _fractions(text: str) -> tuple[float, ...]:
    return tuple(float(f) for f in text.split(","))


def _offsets(text: str) -> tuple[float, ...]:
    """``none``, ``N@H`` (N offsets evenly from -H to H) or ``F,F,...``."""
    if text == "none":
        return ()
    if "@" in text:
        n, h = text.split("@")
        return tuple(float(v) for v in np.linspace(-float(h), float(h), int(n)))
    from experiments.mission.config import parse_starts

    return parse_starts(text)


def _trials(spec) -> str:
    text = ",".join(f"{f:g}" for f in spec.proposal_backtrack)
    if spec.proposal_starts:
        text += " starts " + ",".join(f"{f:g}" for f in spec.proposal_starts)
    if spec.proposal_search_stride > 1:
        text += f", search stride {spec.proposal_search_stride}"
    return text


def _layout(text: str):
    """``"80x4"`` -> ``(80, 4, 0)``: S particles as N equal islands (N must divide S);
    ``"40x7:16"`` -> ``(40, 7, 16)``: a lead island of 16, the other 6 sharing the rest
    (``FilterSpec.lead_island_size``)."""
    try:
        sn, _, lead = text.lower().partition(":")
        n, k = (int(v) for v in sn.split("x"))
        lead = int(lead) if lead else 0
    except ValueError:
        raise argparse.ArgumentTypeError(f"a layout is SxN or SxN:L (e.g. 80x4, 40x7:16), "
                                         f"got {text!r}") from None
    return n, k, lead  # FilterSpec checks the layout (main turns its error into ap.error)


def _setup(n_particles: int):
    import tempfile

    from experiments.mapping import filter_spec_for_log, simulate_log

    with tempfile.TemporaryDirectory() as d:
        log = simulate_log(f"{d}/log.npz", "paper-office", seed=0, steps=60)
    return log, filter_spec_for_log(log, n_particles=n_particles)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--numpy-repeats", type=int, default=3)
    ap.add_argument("--refine-steps", type=int, default=0,
                    help="gradient-refined proposal steps (FilterSpec.refine_steps)")
    ap.add_argument("--refine-method", default="newton", choices=REFINE_METHODS,
                    help="FilterSpec.refine_method (jaxslam.spec.REFINE_METHODS)")
    ap.add_argument("--refine-stride", type=int, default=1,
                    help="FilterSpec.refine_stride: refine on every k-th return")
    ap.add_argument("--proposal", default="motion", choices=PROPOSALS,
                    help="FilterSpec.proposal ('gmapping': corrected weights)")
    ap.add_argument("--proposal-backtrack", nargs="+", type=_fractions,
                    default=[FilterSpec.proposal_backtrack], metavar="F,F,...",
                    help="the gmapping proposal's tried step fractions "
                         "(FilterSpec.proposal_backtrack); several: one row each, timed "
                         "alternately in this process")
    ap.add_argument("--proposal-starts", nargs="+", type=_offsets, default=None,
                    metavar="N@H",
                    help="extra starts of the gmapping proposal's search "
                         "(FilterSpec.proposal_starts, heading-noise offsets: N@H is N "
                         "offsets evenly from -H to H, or F,F,...); several: one row each "
                         "('none' for no extra start), timed alternately with the "
                         "--proposal-backtrack rows")
    ap.add_argument("--proposal-search-stride", nargs="+", type=int, default=[1], metavar="K",
                    help="the gmapping proposal's Newton search on every K-th of the fit's "
                         "returns (FilterSpec.proposal_search_stride); several: one row each, "
                         "timed alternately with the other rows")
    ap.add_argument("--scan-slots", nargs="+", type=int, default=[0], metavar="Q",
                    help="hand the step each scan with its returns first in multiples of Q "
                         "slots (jaxslam.spec.compact_scan, the missions' --scan-slots; 0: the "
                         "padded scan); several: one row each, timed alternately")
    ap.add_argument("--weight-stride", type=int, default=1,
                    help="FilterSpec.weight_stride: weights on every k-th return")
    ap.add_argument("--likelihood-temperature", type=float, default=1.0,
                    help="Params.likelihood_temperature")
    ap.add_argument("--no-retain-memory", action="store_true",
                    help="let malloc return the step's temporaries to the OS after every step "
                         "(JAXSLAM_RETAIN_MEMORY=0; see jaxslam.runtime)")
    ap.add_argument("--layout", nargs="+", type=_layout, default=None, metavar="SxN[:L]",
                    help="particles S as N islands (FilterSpec.islands), e.g. 40x1 80x4, "
                         "with :L a lead island of L particles (FilterSpec.lead_island_size), "
                         "e.g. 40x7:16: one timed row each, alternated (default: --particles "
                         "as one filter)")
    ap.add_argument("--map-update", nargs="+", choices=("block", "dense"), default=["block"],
                    help="steps 2-5 on a block round each particle (FilterSpec.update_window, "
                         "the default) or on the whole grid; several: one row each")
    ap.add_argument("--update-miss-band", nargs="+", type=float, default=[0.0], metavar="B",
                    help="FilterSpec.update_miss_band (a.u.; 0: the note's eq. 2); several: "
                         "one row each")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.no_retain_memory:
        os.environ["JAXSLAM_RETAIN_MEMORY"] = "0"

    import jax
    import jax.numpy as jnp

    from jaxslam import filter as F
    from jaxslam.runtime import retain_freed_memory
    from jaxslam.spec import Scan

    log, spec = _setup(args.particles)
    spec = dataclasses.replace(spec, refine_steps=args.refine_steps,
                               refine_method=args.refine_method,
                               refine_stride=args.refine_stride, proposal=args.proposal,
                               weight_stride=args.weight_stride)
    specs = [dataclasses.replace(spec, proposal_backtrack=bt) for bt in args.proposal_backtrack]
    if args.proposal_starts is not None:
        specs = [dataclasses.replace(sp, proposal_starts=st) for sp in specs
                 for st in args.proposal_starts]
    specs = [dataclasses.replace(sp, proposal_search_stride=k) for sp in specs
             for k in args.proposal_search_stride]
    if args.layout is not None:
        try:
            specs = [dataclasses.replace(sp, n_particles=n, islands=k, lead_island_size=lead)
                     for sp in specs for n, k, lead in args.layout]
        except ValueError as e:
            ap.error(f"--layout: {e}")
    specs = [dataclasses.replace(sp, update_window=(u == "block")) for sp in specs
             for u in args.map_update]
    try:
        specs = [dataclasses.replace(sp, update_miss_band=b) for sp in specs
                 for b in args.update_miss_band]
    except ValueError as e:
        ap.error(f"--update-miss-band: {e}")
    if any(q < 0 for q in args.scan_slots):
        ap.error("--scan-slots must be >= 0")
    variants = [(sp, q) for sp in specs for q in args.scan_slots]
    params = log.sensor.params()._replace(
        likelihood_temperature=jnp.float32(args.likelihood_temperature))
    key = jax.random.PRNGKey(0)
    n = log.n_steps
    scans = log.scans
    ctrl = np.concatenate([np.zeros((1, 2)), log.controls]).astype(np.float32)

    def scan_k(k, slots=0):
        one = Scan(*[np.asarray(a)[k] for a in scans])
        return Scan(*map(jnp.asarray, compact_scan(one, slots) if slots else one))

    # Each variant compiles and warms up on the same scans; the timed steps then alternate
    # between the variants, so they share the machine's drift.
    warm = 10
    steps, states, compile_times = [], [], []
    for sp, q in variants:
        init, step = F.make_filter(sp)
        state = init()
        t0 = time.perf_counter()
        state, info = step(key, state, jnp.asarray(ctrl[0]), scan_k(0, q), params)
        jax.block_until_ready(state)
        compile_times.append(time.perf_counter() - t0)
        for k in range(1, warm):
            state, info = step(jax.random.fold_in(key, k), state, jnp.asarray(ctrl[k]),
                               scan_k(k, q), params)
        jax.block_until_ready(state)
        steps.append(step)
        states.append(state)
    snapshot = jax.tree_util.tree_map(np.array, states[0])
    times = [[] for _ in variants]
    for r in range(args.repeats):
        k = warm + r % (n - warm)
        zs = {q: scan_k(k, q) for q in args.scan_slots}
        u = jnp.asarray(ctrl[k])
        jax.block_until_ready(zs)
        for i, step in enumerate(steps):
            z = zs[variants[i][1]]
            t = time.perf_counter()
            states[i], info = step(jax.random.fold_in(key, 1000 + r), states[i], u, z, params)
            jax.block_until_ready(states[i])
            times[i].append(time.perf_counter() - t)
    jax_ms = [1000 * float(np.median(t)) for t in times]
    compile_s = compile_times[0]

    pd, grid = numpy_inputs(params, spec)
    g = spec.grid
    lw, poses, maps = (np.asarray(snapshot.log_weights, np.float64),
                       np.asarray(snapshot.poses, np.float64),
                       np.asarray(snapshot.logodds, np.float64))
    rng = np.random.default_rng(0)
    np_times = []
    for r in range(args.numpy_repeats):
        k = warm + r % (n - warm)
        z = [np.asarray(a)[k] for a in scans]
        t = time.perf_counter()
        numpy_step(rng, lw, poses, maps, ctrl[k].astype(np.float64), z[0].astype(np.float64),
                   z[1].astype(np.float64), z[2], pd, grid, spec.sensor.n_vis_bins,
                   gate=spec.gate_cells, footprint=spec.footprint_bins,
                   update_slack=spec.update_vis_slack)
        np_times.append(time.perf_counter() - t)
    np_ms = 1000 * float(np.median(np_times))

    rows = []
    for (sp, q), ms in zip(variants, jax_ms):
        label = f"refine={args.refine_steps}" + (
            f" {args.refine_method} stride {args.refine_stride}" if args.refine_steps else "")
        if args.proposal != "motion":
            label = (f"{args.proposal}, {args.refine_steps} steps, trials {_trials(sp)}, "
                     f"weight stride {args.weight_stride}")
        if sp.proposal_search_stride > 1:
            label += f", search stride {sp.proposal_search_stride}"
        if args.layout is not None:
            label += f", S={sp.n_particles} as {sp.islands} island(s)" + (
                f" (lead {sp.lead_island_size})" if sp.lead_island_size else "")
        if len(args.map_update) > 1:
            label += ", block update" if sp.update_window else ", dense update"
        if q or len(args.scan_slots) > 1:
            label += f", scan slots {q}" if q else ", padded scans"
        if sp.update_miss_band or len(args.update_miss_band) > 1:
            label += f", miss band {sp.update_miss_band:g}"
        rows.append((f"jaxslam step (jit, {label})", ms, args.repeats))
    rows.append(("NumPy float64 reference", np_ms, args.numpy_repeats))
    print(f"filter step: S={spec.n_particles}, grid {g.height}x{g.width} = {g.n_cells} cells, "
          f"{spec.sensor.n_beams} beams, M={spec.sensor.max_returns}, "
          f"{spec.sensor.n_vis_bins} visibility bins; compile {compile_s:.2f} s; "
          f"malloc retains freed memory: {retain_freed_memory()}")
    width = max(32, max(len(r[0]) for r in rows))
    print(f"{'implementation':{width}s} {'median ms':>10s} {'repeats':>8s} {'/ first':>8s}")
    for name, ms, rep in rows:
        print(f"{name:{width}s} {ms:10.2f} {rep:8d} {ms / jax_ms[0]:8.2f}")
    print(f"speed-up over NumPy: {np_ms / jax_ms[0]:.1f}x")
    if args.json:
        print(json.dumps({"median_ms": jax_ms[0], "numpy_median_ms": np_ms,
                          "variants_median_ms": {r[0]: r[1] for r in rows[:-1]},
                          "particles": spec.n_particles, "cells": g.n_cells,
                          "retain_memory": retain_freed_memory(),
                          "compile_s": compile_s}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
