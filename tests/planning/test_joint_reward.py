"""The joint (pose-and-map) reward (planning.joint_reward) against a float64 NumPy reference
that enumerates every map of a small grid, and its shared-base and log-space forms."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp as np_lse

from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec, default_params
from planning import joint_reward as JR
from planning import reward as R
from planning import reward_settings as RS


def _np_joint_divergence(poses, log_w, logodds, scan, params, grid, r_max, alpha):
    """D_alpha(Z) of the joint (pose-and-map) posterior, float64, by enumerating every map.

    The prior is ``w_i prod_n Bernoulli(m_n; r_in)``; a map ``m`` and pose ``theta_i`` give the
    scan the likelihood ``prod_n L_in^{m_n}`` up to factors common to every (i, m), with
    ``L_in = 1 - d_in + d_in S_in`` (eq. 2-3: ``S_in = sum_{z in n} g_n(z) / (lambda c(z))``
    over the returns that land in cell ``n``, ``d_in = P_d`` within ``R_max``). Returns
    ``(D, log gamma_1 without the clutter factor)``.
    """
    p = {k: float(np.asarray(v)) for k, v in params._asdict().items() if k != "motion_noise"}
    h, w = grid.shape
    n_cells = h * w
    maps = ((np.arange(2 ** n_cells)[:, None] >> np.arange(n_cells)[None, :]) & 1).astype(float)
    lw = np.asarray(log_w, np.float64)
    lw = lw - np_lse(lw)
    terms = []  # per particle: log prior(m) + beta-free log f(Z | m) for every map
    for i, pose in enumerate(np.asarray(poses, np.float64)):
        r = 1.0 / (1.0 + np.exp(-np.asarray(logodds[i], np.float64).reshape(-1)))
        s_n = np.zeros(n_cells)
        for rho, b, m in zip(*(np.asarray(a, np.float64) for a in scan[:2]), scan.mask):
            if not m:
                continue
            ex = pose[0] + rho * math.cos(pose[2] + b)
            ey = pose[1] + rho * math.sin(pose[2] + b)
            col = math.floor((ex - grid.origin_x) / grid.resolution)
            row = math.floor((ey - grid.origin_y) / grid.resolution)
            if not (0 <= row < h and 0 <= col < w):
                continue
            cx = grid.origin_x + (col + 0.5) * grid.resolution - pose[0]
            cy = grid.origin_y + (row + 0.5) * grid.resolution - pose[1]
            er = (rho - math.hypot(cx, cy)) / p["sigma_r"]
            eb = math.remainder(b - (math.atan2(cy, cx) - pose[2]), 2 * math.pi) / p["sigma_b"]
            g = math.exp(-0.5 * (er * er + eb * eb)) / (2 * math.pi * p["sigma_r"] * p["sigma_b"])
            lam_c = p["clutter_rate"] * max(rho, 1e-6) / (math.pi * r_max ** 2)
            s_n[row * w + col] += g / lam_c
        xs, ys = grid.cell_centres()
        cx, cy = np.meshgrid(xs, ys)
        d = np.where(np.hypot(cx - pose[0], cy - pose[1]).reshape(-1) <= r_max, p["p_d"], 0.0)
        log_l = np.log(1.0 - d + d * s_n)
        log_prior = maps @ np.log(r) + (1 - maps) @ np.log1p(-r)
        terms.append((lw[i] + log_prior, maps @ log_l))
    prior = np.concatenate([t[0] for t in terms])
    loglik = np.concatenate([t[1] for t in terms])
    g1 = np_lse(prior + loglik)
    if alpha == 1.0:
        post = np.exp(prior + loglik - g1)
        return float(np.sum(post * (loglik - g1))), float(g1)
    ga = np_lse(prior + alpha * loglik)
    return float((ga - alpha * g1) / (alpha - 1.0)), float(g1)


TOY_GRID = GridSpec(height=3, width=4, resolution=0.1, origin_x=-0.2, origin_y=-0.15)
TOY_SENSOR = SensorSpec(n_beams=3, r_max=0.3, max_clutter=2, n_vis_bins=64)


def _toy_scans():
    """Every subset of five candidate returns (32 scans): two land in one cell, one beyond the
    grid, one in a cell near the edge of the range."""
    cand = [(0.12, 0.3), (0.125, 0.33), (0.07, -2.2), (0.29, 1.1), (0.2, -0.9)]
    m = TOY_SENSOR.max_returns
    scans = []
    for bits in range(2 ** len(cand)):
        rng_ = np.zeros(m, np.float32)
        brg = np.zeros(m, np.float32)
        mask = np.zeros(m, bool)
        for k, (rho, b) in enumerate(cand):
            if bits >> k & 1:
                rng_[k], brg[k], mask[k] = rho, b, True
        scans.append((rng_, brg, mask))
    return [np.stack(a) for a in zip(*scans)]


@pytest.mark.parametrize("alpha", [0.5, 1.0, 2.0])
def test_joint_divergence_matches_enumeration(alpha):
    """Two particles, 12 cells (every one of the 4096 maps enumerated), 32 scans."""
    spec = FilterSpec(grid=TOY_GRID, sensor=TOY_SENSOR, n_particles=2)
    settings = RS.RewardSettings(likelihood="joint", vis_bins=64)
    vspec = RS.reward_spec(spec, settings)
    params = default_params(sigma_r=0.02, sigma_b=0.05, clutter_rate=2.0, alpha=alpha)
    poses = jnp.asarray([[0.01, 0.0, 0.0], [-0.02, 0.015, 0.1]], jnp.float32)
    rng = np.random.default_rng(5)
    logodds = jnp.asarray(rng.uniform(-2.5, -0.1, (2,) + TOY_GRID.shape), jnp.float32)
    log_w = jnp.log(jnp.asarray([0.6, 0.4], jnp.float32))
    ranges, bearings, mask = _toy_scans()
    scans = Scan(jnp.asarray(ranges), jnp.asarray(bearings), jnp.asarray(mask))
    opaque = (logodds > params.opaque_logodds).astype(jnp.uint8).reshape(-1)
    # Jitted, as the reward runs them (op by op they took 5 s).
    depth = jax.jit(jax.vmap(R._depth_buffer_fast, in_axes=(0, None, 0, None)),
                    static_argnums=(3,))(
        poses[:, :2], opaque, jnp.arange(2, dtype=jnp.int32) * TOY_GRID.n_cells, vspec)
    assert np.all(np.asarray(depth) > 1.0)  # nothing opaque: visible = within R_max
    tables = jax.jit(JR.joint_cell_tables)(logodds, params, params.alpha - 1.0)
    d, lam = jax.jit(JR.joint_divergence_per_draw, static_argnums=(7, 8))(
        poses, log_w, logodds, depth, scans, tables, params, vspec, "particle")
    d, lam = np.asarray(d, np.float64), np.asarray(lam, np.float64)
    for k in range(len(ranges)):
        scan = Scan(ranges[k], bearings[k], mask[k])
        want, g1 = _np_joint_divergence(poses, log_w, logodds, scan, params, TOY_GRID,
                                        TOY_SENSOR.r_max, alpha)
        lc = sum(math.log(float(params.clutter_rate) * max(float(r_), 1e-6)
                          / (math.pi * TOY_SENSOR.r_max ** 2))
                 for r_, m_ in zip(ranges[k], mask[k]) if m_)
        assert abs(d[k] - want) <= 2e-4 * (1 + abs(want)), (k, d[k], want)
        assert abs(lam[k] - (g1 + lc)) <= 2e-4 * (1 + abs(g1 + lc)), (k, lam[k], g1 + lc)
    assert d[0] == pytest.approx(_np_joint_divergence(
        poses, log_w, logodds, Scan(ranges[0], bearings[0], mask[0]), params, TOY_GRID,
        TOY_SENSOR.r_max, alpha)[0], abs=1e-5)  # the empty scan: the free-space part alone
    assert np.ptp(d) > 0.05  # the scans carry information: D differs between them


def test_joint_shared_base_equals_particle_base_when_particles_agree():
    spec = FilterSpec(grid=TOY_GRID, sensor=TOY_SENSOR, n_particles=2)
    vspec = RS.reward_spec(spec, RS.RewardSettings(likelihood="joint", vis_bins=64))
    params = default_params(sigma_r=0.02, sigma_b=0.05, clutter_rate=2.0, alpha=0.5)
    pose = jnp.asarray([[0.01, 0.0, 0.0]] * 2, jnp.float32)
    lo = jnp.asarray(np.broadcast_to(np.random.default_rng(6).uniform(-2.5, -0.1, TOY_GRID.shape),
                                     (2,) + TOY_GRID.shape), jnp.float32)
    ranges, bearings, mask = _toy_scans()
    scans = Scan(jnp.asarray(ranges), jnp.asarray(bearings), jnp.asarray(mask))
    depth = jnp.full((2, 64), 1e6, jnp.float32)
    tables = jax.jit(JR.joint_cell_tables)(lo, params, params.alpha - 1.0)
    lw = jnp.log(jnp.asarray([0.3, 0.7], jnp.float32))
    # Jitted, as the reward runs it: op by op, the two calls took 35 s.
    per_draw = jax.jit(JR.joint_divergence_per_draw, static_argnums=(7, 8))
    a = per_draw(pose, lw, lo, depth, scans, tables, params, vspec, "particle")
    b = per_draw(pose, lw, lo, depth, scans, tables, params, vspec, "shared")
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), rtol=1e-6, atol=1e-6)
