"""The RFS measurement model of a ranging sensor (note eq. 2-4, MODEL.md).

Single-particle, single-scan functions; callers ``vmap`` them across particles and draws.

* ``g_n(z | theta)``: the normalised 2-D Gaussian density in (range, bearing) of a return
  from the centre of cell ``n``, bearing difference wrapped to (-pi, pi].
* ``c(z) = rho / (pi R_max^2)``: clutter uniform over the disc, in (range, bearing).
* ``S_n = sum_z g_n(z | theta) / (lambda c(z))`` (eq. 3), gated to the cell each return lands
  in (``FilterSpec.gate_cells = 0``, the default) or to a stencil of cells around it.
* eq. 4: ``log f(Z | r, theta) = sum_z log([1 - d r_nz] lambda c(z) + d r_nz g_nz(z | theta))``.

Eq. 4 is the note's weight "up to proportionality"; :func:`rfs_log_likelihood` is the
normalised alternative (``FilterSpec(likelihood="rfs")``) that calibration needs.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxslam import raycast
from jaxslam.se2 import atan2, wrap_angle
from jaxslam.spec import FilterSpec, GridSpec, Params, Scan, SensorSpec

__all__ = [
    "endpoints",
    "log_clutter",
    "log_g",
    "ratio_stencil",
    "ratio_sum",
    "scatter_ratio",
    "log_likelihood",
    "log_likelihood_terms",
    "rfs_log_likelihood",
]

_LOG_2PI = math.log(2.0 * math.pi)


def endpoints(pose, scan: Scan):
    """Map-frame end points of the returns, ``(M, 2)``."""
    a = pose[2] + scan.bearings
    return jnp.stack([pose[0] + scan.ranges * jnp.cos(a), pose[1] + scan.ranges * jnp.sin(a)],
                     axis=-1)


def log_clutter(ranges, params: Params, sensor: SensorSpec):
    """``log(lambda c(z))`` with ``c(rho, b) = rho / (pi R_max^2)``. ``(M,) -> (M,)``."""
    rho = jnp.maximum(ranges, 1e-6)
    return jnp.log(params.clutter_rate) + jnp.log(rho) - math.log(math.pi * sensor.r_max ** 2)


def log_g(pose, cell_xy, ranges, bearings, params: Params):
    """``log g_n(z | theta)`` for cell centres ``cell_xy (..., 2)`` and returns ``(...)``."""
    dx = cell_xy[..., 0] - pose[0]
    dy = cell_xy[..., 1] - pose[1]
    rho_n = jnp.sqrt(dx * dx + dy * dy)
    b_n = atan2(dy, dx) - pose[2]
    er = (ranges - rho_n) / params.sigma_r
    eb = wrap_angle(bearings - b_n) / params.sigma_b
    return (-0.5 * (er * er + eb * eb) - _LOG_2PI - jnp.log(params.sigma_r)
            - jnp.log(params.sigma_b))


def _nearest_cell(xy, grid: GridSpec):
    col = jnp.floor((xy[..., 0] - grid.origin_x) / grid.resolution).astype(jnp.int32)
    row = jnp.floor((xy[..., 1] - grid.origin_y) / grid.resolution).astype(jnp.int32)
    return row, col


def _centre(row, col, grid: GridSpec):
    return jnp.stack([grid.origin_x + (col.astype(jnp.float32) + 0.5) * grid.resolution,
                      grid.origin_y + (row.astype(jnp.float32) + 0.5) * grid.resolution], -1)


def ratio_stencil(pose, scan: Scan, params: Params, spec: FilterSpec):
    """Per-return contributions ``g_n(z) / (lambda c(z))`` to the cells around each return.

    Args:
        pose: ``(3,)``.
        scan: a padded :class:`Scan` with ``(M,)`` arrays.
        params: model parameters.
        spec: filter spec (grid, sensor, ``gate_cells``).

    Returns:
        ``(flat_index, value, nearest)``: ``(M, G*G)`` int32 flat cell indices (clipped into
        the grid), ``(M, G*G)`` float32 ratios (0 for padding and cells outside the grid), and
        ``(M,)`` the flat index of the cell nearest each return (-1 outside the grid), with
        ``G = 2 * gate_cells + 1``.
    """
    grid = spec.grid
    g = spec.gate_cells
    xy = endpoints(pose, scan)
    row0, col0 = _nearest_cell(xy, grid)
    off = jnp.arange(-g, g + 1, dtype=jnp.int32)
    drow = jnp.repeat(off, 2 * g + 1)
    dcol = jnp.tile(off, 2 * g + 1)
    rows = row0[:, None] + drow[None, :]
    cols = col0[:, None] + dcol[None, :]
    inside = (rows >= 0) & (rows < grid.height) & (cols >= 0) & (cols < grid.width)
    lg = log_g(pose, _centre(rows, cols, grid), scan.ranges[:, None], scan.bearings[:, None],
               params)
    lc = log_clutter(scan.ranges, params, spec.sensor)[:, None]
    ok = inside & scan.mask[:, None]
    value = jnp.where(ok, jnp.exp(lg - lc), 0.0)
    flat = jnp.where(inside, rows * grid.width + cols, 0)
    in0 = (row0 >= 0) & (row0 < grid.height) & (col0 >= 0) & (col0 < grid.width)
    nearest = jnp.where(in0 & scan.mask, row0 * grid.width + col0, -1)
    return flat, value, nearest


def scatter_ratio(flat, value, grid: GridSpec):
    """Sum the stencil values of :func:`ratio_stencil` into ``S_n``, ``(H, W)``."""
    out = jnp.zeros((grid.n_cells,), value.dtype)
    out = out.at[flat.reshape(-1)].add(value.reshape(-1), mode="promise_in_bounds")
    return out.reshape(grid.shape)


def ratio_sum(pose, scan: Scan, params: Params, spec: FilterSpec):
    """``S_n`` of eq. 3 for every cell, ``(H, W)`` (scatter-add of the stencils)."""
    flat, value, _ = ratio_stencil(pose, scan, params, spec)
    return scatter_ratio(flat, value, spec.grid)


def _corners(xy, grid: GridSpec, how: str):
    """Cells that carry a return's likelihood and their weights.

    ``nearest``: the cell nearest the end point, weight 1 (the note). ``bilinear``: the four
    cells around it with bilinear weights, which makes eq. 4 continuous in the pose.

    Returns ``(rows, cols, weights)``, each ``(M, C)`` with C = 1 or 4.
    """
    if how == "nearest":
        row, col = _nearest_cell(xy, grid)
        return row[:, None], col[:, None], jnp.ones(row.shape + (1,), jnp.float32)
    fc, fr = grid.world_to_cell(xy[..., 0], xy[..., 1])
    c0 = jnp.floor(fc)
    r0 = jnp.floor(fr)
    tc = (fc - c0)[:, None]
    tr = (fr - r0)[:, None]
    c0 = c0.astype(jnp.int32)[:, None]
    r0 = r0.astype(jnp.int32)[:, None]
    rows = jnp.concatenate([r0, r0, r0 + 1, r0 + 1], axis=1)
    cols = jnp.concatenate([c0, c0 + 1, c0, c0 + 1], axis=1)
    w = jnp.concatenate([(1 - tr) * (1 - tc), (1 - tr) * tc, tr * (1 - tc), tr * tc], axis=1)
    return rows, cols, w


def log_likelihood_terms(pose, logodds, depth, scan: Scan, params: Params, spec: FilterSpec):
    """Per-return log-likelihood of eq. 4, ``(M,)`` (0 for padding).

    ``d_n = P_d`` when cell ``n`` lies in the grid and within ``R_max`` (and, when
    ``spec.likelihood_vis_sigmas`` is set, is visible by the depth buffer ``depth`` up to that
    many ``sigma_r`` behind the first opaque cell), else 0: the return can then only be
    clutter. :class:`~jaxslam.spec.FilterSpec` explains why the occlusion test is off by
    default (eq. 3 blurs mapped walls towards the viewer and a strict test hides the true
    wall cell behind the blur). With
    ``spec.likelihood == "bilinear"`` the bracket of eq. 4 is interpolated bilinearly over the
    four cells around the end point (each with its own ``r``, ``d`` and ``g``).

    Args:
        pose: ``(3,)``.
        logodds: ``(H, W)`` the particle's prior map in log-odds.
        depth: ``(n_vis_bins,)`` depth buffer from this pose (:func:`raycast.depth_buffer`).
        scan: padded scan ``(M,)``.
        params: model parameters.
        spec: filter spec.
    """
    if spec.likelihood == "rfs":
        raise ValueError("log_likelihood_terms is eq. 4's per-return form; the 'rfs' likelihood "
                         "is not a sum over returns (use log_likelihood)")
    grid = spec.grid
    h, w = grid.shape
    xy = endpoints(pose, scan)
    rows, cols, wts = _corners(xy, grid, spec.likelihood)  # (M, C)
    centre = _centre(rows, cols, grid)  # (M, C, 2)
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    dx, dy = centre[..., 0] - pose[0], centre[..., 1] - pose[1]
    if spec.likelihood_vis_sigmas is None:
        vis = dx * dx + dy * dy <= spec.sensor.r_max ** 2
    else:
        vis = raycast.points_visible(dx, dy, depth, grid, spec.sensor,
                                     slack=spec.likelihood_vis_sigmas * params.sigma_r)
    r = jax.nn.sigmoid(logodds[jnp.clip(rows, 0, h - 1), jnp.clip(cols, 0, w - 1)])
    d = jnp.where(vis & inside, params.p_d, 0.0)
    lg = log_g(pose, centre, scan.ranges[:, None], scan.bearings[:, None], params)
    lc = log_clutter(scan.ranges, params, spec.sensor)[:, None]
    dr = d * r
    # log of w * ([1 - d r] lambda c + d r g), summed over the corners in log space.
    term = jnp.logaddexp(jnp.log1p(-dr) + lc, jnp.log(jnp.maximum(dr, 1e-30)) + lg)
    term = jnp.where(dr > 0, term, lc) + jnp.log(jnp.maximum(wts, 1e-30))
    term = jnp.where(wts > 0, term, -jnp.inf)
    total = jax.scipy.special.logsumexp(term, axis=1)
    return jnp.where(scan.mask, total, 0.0)


def log_likelihood(pose, logodds, depth, scan: Scan, params: Params, spec: FilterSpec):
    """``log f(Z | r, theta)``: eq. 4 summed over the returns, or the ``"rfs"`` form. Scalar."""
    if spec.likelihood == "rfs":
        return rfs_log_likelihood(pose, logodds, scan, params, spec)
    return jnp.sum(log_likelihood_terms(pose, logodds, depth, scan, params, spec))


def rfs_log_likelihood(pose, logodds, scan: Scan, params: Params, spec: FilterSpec):
    """The normalised RFS likelihood of a scan given a pose and a map (Poisson form).

    The scan is modelled as a Poisson point process in (range, bearing) whose intensity is
    the clutter ``lambda c(z)`` plus, for every beam ``b`` whose first opaque cell ``n_b`` in
    the map lies within ``R_max`` (:func:`jaxslam.raycast.beam_hits`), the detection density
    ``P_d g_{n_b}(z | theta)``. Its log density is

        ``-lambda - P_d N + sum_z log(lambda c(z) + P_d sum_b g_{n_b}(z | theta))``,

    ``N`` the number of such beams. It differs from eq. 4 in the two factors eq. 4 drops as
    "proportional": ``exp(-lambda)`` and the expected detections ``exp(-P_d N)`` (the
    missed-detection term; a Bernoulli detection per beam has the same maximiser in ``P_d``,
    ``n_detected / N``); and a return is scored against the cells the beams actually meet,
    not the cell it lands in, so a clutter return in free space counts as clutter. It is
    therefore maximised near the sensor's true ``lambda``, ``P_d``, ``sigma_r`` and
    ``sigma_b`` when the map is right, which eq. 4 is not. Cost: ``M x B`` Gaussian terms per
    particle, meant for calibration (few particles) rather than missions.

    Args:
        pose: ``(3,)``.
        logodds: ``(H, W)`` the particle's prior map; a cell is opaque above
            ``params.opaque_logodds``.
        scan: padded scan ``(M,)``.
        params: model parameters.
        spec: filter spec.
    """
    centres, valid = raycast.beam_hits(pose, logodds > params.opaque_logodds, spec.grid,
                                       spec.sensor)
    lg = log_g(pose, centres[None, :, :], scan.ranges[:, None], scan.bearings[:, None], params)
    # A finite floor, not -inf, for beams that meet nothing: keeps logsumexp's gradient finite.
    lg = jnp.where(valid[None, :], lg, -1e30)
    log_det = jnp.log(params.p_d) + jax.scipy.special.logsumexp(lg, axis=1)  # (M,)
    terms = jnp.logaddexp(log_clutter(scan.ranges, params, spec.sensor), log_det)
    n_targets = jnp.sum(valid.astype(lg.dtype))
    return (jnp.sum(jnp.where(scan.mask, terms, 0.0)) - params.clutter_rate
            - params.p_d * n_targets)
