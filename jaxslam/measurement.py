"""The RFS measurement model of a ranging sensor (note eq. 3-4; ``docs/model.md``).

Single-particle, single-scan functions; callers ``vmap`` them across particles and draws
(:func:`ratio_sums` is the one batched form: the filter's eq. 3 for all particles at once).

* ``g_n(z | theta)``: the normalised 2-D Gaussian density in (range, bearing) of a return
  from the centre of cell ``n``, bearing difference wrapped to (-pi, pi].
* ``c(z) = rho / (pi R_max^2)``: clutter uniform over the disc, in (range, bearing).
* ``S_n = sum_z g_n(z | theta) / (lambda c(z))`` (eq. 3), gated to the cell each return lands
  in (``FilterSpec.gate_cells = 0``, the default) or to a stencil of cells around it:
  :func:`ratio_stencil` gives each return's summands, :func:`scatter_ratio` is the one
  scatter-add that sums them (the filter, :func:`ratio_sum`, :func:`ratio_sums` and the
  planner's joint reward all use it).
* eq. 4: ``log f(Z | r, theta) = sum_z log([1 - d r_nz] lambda c(z) + d r_nz g_nz(z | theta))``,
  :func:`log_likelihood` (per return: :func:`log_likelihood_terms`). Eq. 2, the map update it
  feeds, is :func:`jaxslam.grid.update_logodds`.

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
    "bilinear_corners",
    "endpoints",
    "log_clutter",
    "log_g",
    "likelihood_visibility",
    "log_gauss",
    "ratio_stencil",
    "ratio_sum",
    "ratio_sums",
    "scatter_ratio",
    "stack_ratio",
    "log_likelihood",
    "log_likelihood_terms",
    "likelihood_occupancy",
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
    return log_gauss(er, eb, params)


def log_gauss(er, eb, params: Params):
    """``log g`` from the standardised residuals: the normalised 2-D Gaussian in (range,
    bearing), ``-(er^2 + eb^2) / 2 - log(2 pi sigma_r sigma_b)``. Any shape."""
    return (-0.5 * (er * er + eb * eb) - _LOG_2PI - jnp.log(params.sigma_r)
            - jnp.log(params.sigma_b))


def likelihood_visibility(dx, dy, depth, params: Params, spec: FilterSpec):
    """Where eq. 4's ``d_n`` is ``P_d``: cell centres at offsets ``(dx, dy)`` from the pose.

    Within ``R_max`` when ``spec.likelihood_vis_sigmas`` is None (the default: no occlusion
    test, ``depth`` unused); else also visible in the depth buffer ``depth`` up to that many
    ``sigma_r`` behind the first opaque cell (:func:`jaxslam.raycast.points_visible`).
    Any shape; bool.
    """
    if spec.likelihood_vis_sigmas is None:
        return dx * dx + dy * dy <= spec.sensor.r_max ** 2
    return raycast.points_visible(dx, dy, depth, spec.grid, spec.sensor,
                                  slack=spec.likelihood_vis_sigmas * params.sigma_r)


def likelihood_occupancy(logodds, spec: FilterSpec):
    """The occupancy ``r`` that eq. 4 scores a return on, from the cells' log-odds (any shape).

    ``spec.likelihood_occupancy == "map"`` (the note): ``r = sigmoid(l)``. ``"not-free"``:
    ``min(1, r / 0.5)``, 1 for every cell not believed free (``l >= 0``), so that only
    evidence of free space lowers a return's term.
    """
    r = jax.nn.sigmoid(logodds)
    if spec.likelihood_occupancy == "not-free":
        return jnp.minimum(1.0, 2.0 * r)
    return r


def _centre(row, col, grid: GridSpec):
    """Cell centres ``(..., 2)`` of cells ``(row, col)``."""
    return jnp.stack(grid.cell_centre(row, col), -1)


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
    row0, col0 = grid.cell_of(xy[..., 0], xy[..., 1])
    off = jnp.arange(-g, g + 1, dtype=jnp.int32)
    drow = jnp.repeat(off, 2 * g + 1)
    dcol = jnp.tile(off, 2 * g + 1)
    rows = row0[:, None] + drow[None, :]
    cols = col0[:, None] + dcol[None, :]
    inside = grid.contains(rows, cols)
    lg = log_g(pose, _centre(rows, cols, grid), scan.ranges[:, None], scan.bearings[:, None],
               params)
    lc = log_clutter(scan.ranges, params, spec.sensor)[:, None]
    ok = inside & scan.mask[:, None]
    value = jnp.where(ok, jnp.exp(lg - lc), 0.0)
    flat = jnp.where(inside, grid.flat_index(rows, cols), 0)
    in0 = grid.contains(row0, col0)
    nearest = jnp.where(in0 & scan.mask, grid.flat_index(row0, col0), -1)
    return flat, value, nearest


def scatter_ratio(flat, value, n_cells: int, buffer=None):
    """Eq. 3's sum: scatter-add ``value`` into a flat buffer of ``n_cells`` cells.

    The one scatter of eq. 3 (the filter's over all particles at once, :func:`ratio_sum`'s
    for one particle, the joint reward's per (particle, draw)). Indices must lie in
    ``[0, n_cells)`` (:func:`ratio_stencil` clips them and gives a 0 value where it did).

    Args:
        flat: int32 flat cell indices, any shape.
        value: the contributions ``g_n(z) / (lambda c(z))``, ``flat``'s shape, or with
            trailing components matching ``buffer``'s (the joint reward adds ``(value, 1)``
            to count the returns too).
        n_cells: size of the buffer (``H * W``, or ``S * H * W`` for a stack of grids).
        buffer: ``None`` (a fresh zeroed buffer) or a ``(n_cells, ...)`` buffer to reuse: the
            cells in ``flat`` are zeroed first, the others keep whatever they held, so a loop
            that carries it pays for the touched cells only (``docs/jax-cpu-notes.md``).

    Returns:
        The buffer holding the sums ``S_n`` at the cells in ``flat``: ``(n_cells,)`` in
        ``value``'s dtype, or ``buffer``'s shape.
    """
    idx = flat.reshape(-1)
    if buffer is None:
        out = jnp.zeros((n_cells,), value.dtype)
        return out.at[idx].add(value.reshape(-1), mode="promise_in_bounds")
    vals = value.reshape((idx.shape[0],) + buffer.shape[1:])
    buffer = buffer.at[idx].set(0.0, mode="promise_in_bounds")
    return buffer.at[idx].add(vals, mode="promise_in_bounds")


def ratio_sum(pose, scan: Scan, params: Params, spec: FilterSpec):
    """``S_n`` of eq. 3 for every cell of one particle's grid, ``(H, W)``.

    Args:
        pose: ``(3,)``.
        scan: padded scan ``(M,)``.
        params: model parameters.
        spec: filter spec (grid, sensor, ``gate_cells``).
    """
    flat, value, _ = ratio_stencil(pose, scan, params, spec)
    return scatter_ratio(flat, value, spec.grid.n_cells).reshape(spec.grid.shape)


def ratio_sums(poses, scan: Scan, params: Params, spec: FilterSpec):
    """Eq. 3 for all particles at once: one flat scatter over the ``(S, H, W)`` stack.

    Faster than a ``vmap`` of :func:`ratio_sum` (a vmapped scatter) on the CPU.

    Args:
        poses: ``(S, 3)``.
        scan: padded scan ``(M,)``.
        params: model parameters.
        spec: filter spec.

    Returns:
        ``(ratio (S, H, W), nearest (S, M))``: the sums ``S_n`` and, per return, the flat index
        of its own cell in its particle's grid (-1 outside the grid or for padding).
    """
    flat, value, nearest = jax.vmap(ratio_stencil, in_axes=(0, None, None, None))(
        poses, scan, params, spec)
    return stack_ratio(flat, value, spec.grid.shape), nearest


def stack_ratio(flat, value, shape: tuple[int, int]):
    """Eq. 3's sums of a stack of grids: ``ratio_stencil``'s ``(S, M, G*G)`` indices into
    each particle's ``shape`` grid (or block) and their values, one flat scatter.
    Returns ``(S,) + shape``."""
    s = flat.shape[0]
    hw = shape[0] * shape[1]
    offset = (jnp.arange(s, dtype=jnp.int32) * hw)[:, None, None]
    # The barrier stops XLA from fusing the stencil's arithmetic into the (serial) scatter
    # loop, which made the scatter about 5x slower on the CPU.
    index, value = jax.lax.optimization_barrier(((flat + offset).reshape(-1), value.reshape(-1)))
    return scatter_ratio(index, value, s * hw).reshape((s,) + tuple(shape))


def bilinear_corners(xy, grid: GridSpec):
    """The four cells around each end point and their bilinear weights' two factors.

    Returns ``(rows, cols, w_row, w_col)``, each ``(M, 4)``, corners in the order ``(r0, c0),
    (r0, c0 + 1), (r0 + 1, c0), (r0 + 1, c0 + 1)``; a corner's weight is ``w_row * w_col``,
    ``w_row`` being ``1 - t_r`` or ``t_r`` and ``w_col`` ``1 - t_c`` or ``t_c`` with ``(t_c,
    t_r)`` the end point's fractional cell coordinates (eq. 4's bilinear form, and
    :func:`jaxslam.refine.bilinear_derivatives`, which differentiates the factors).
    """
    fc, fr = grid.world_to_cell(xy[..., 0], xy[..., 1])
    c0 = jnp.floor(fc)
    r0 = jnp.floor(fr)
    tc = (fc - c0)[:, None]
    tr = (fr - r0)[:, None]
    c0 = c0.astype(jnp.int32)[:, None]
    r0 = r0.astype(jnp.int32)[:, None]
    rows = jnp.concatenate([r0, r0, r0 + 1, r0 + 1], axis=1)
    cols = jnp.concatenate([c0, c0 + 1, c0, c0 + 1], axis=1)
    w_row = jnp.concatenate([1 - tr, 1 - tr, tr, tr], axis=1)
    w_col = jnp.concatenate([1 - tc, tc, 1 - tc, tc], axis=1)
    return rows, cols, w_row, w_col


def _corners(xy, grid: GridSpec, how: str):
    """Cells that carry a return's likelihood and their weights.

    ``nearest``: the cell nearest the end point, weight 1 (the note). ``bilinear``: the four
    cells around it with bilinear weights (:func:`bilinear_corners`), which makes eq. 4
    continuous in the pose.

    Returns ``(rows, cols, weights)``, each ``(M, C)`` with C = 1 or 4.
    """
    if how == "nearest":
        row, col = grid.cell_of(xy[..., 0], xy[..., 1])
        return row[:, None], col[:, None], jnp.ones(row.shape + (1,), jnp.float32)
    rows, cols, w_row, w_col = bilinear_corners(xy, grid)
    return rows, cols, w_row * w_col


def log_likelihood_terms(pose, logodds, depth, scan: Scan, params: Params, spec: FilterSpec):
    """Per-return log-likelihood of eq. 4, ``(M,)`` (0 for padding).

    ``d_n = P_d`` when cell ``n`` lies in the grid and within ``R_max`` (and, when
    ``spec.likelihood_vis_sigmas`` is set, is visible by the depth buffer ``depth`` up to that
    many ``sigma_r`` behind the first opaque cell; :func:`likelihood_visibility`), else 0: the
    return can then only be clutter. With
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
    inside = grid.contains(rows, cols)
    dx, dy = centre[..., 0] - pose[0], centre[..., 1] - pose[1]
    vis = likelihood_visibility(dx, dy, depth, params, spec)
    r = likelihood_occupancy(logodds[jnp.clip(rows, 0, h - 1), jnp.clip(cols, 0, w - 1)], spec)
    d = jnp.where(vis & inside, params.p_d, 0.0)
    lg = log_g(pose, centre, scan.ranges[:, None], scan.bearings[:, None], params)
    lc = log_clutter(scan.ranges, params, spec.sensor)[:, None]
    dr = d * r
    # log sum_c w_c ([1 - d r_c] lambda c + d r_c g_c), with lambda c taken out of the sum:
    # lambda c + log sum_c w_c (1 + d r_c (g_c / (lambda c) - 1)). The sum is at least
    # 1 - P_d > 0 (the weights sum to 1), so no term needs the log space.
    ratio = jnp.exp(lg - lc)
    total = lc[:, 0] + jnp.log(jnp.sum(wts * (1.0 + dr * (ratio - 1.0)), axis=1))
    return jnp.where(scan.mask, total, 0.0)


def tempered(log_lik, params: Params):
    """Eq. 4 tempered against correlated beams: ``log f / T``, ``T = params.likelihood_temperature``
    (1: the note's likelihood). The one place the filter's weights, the ``"gmapping"``
    proposal's target and the Renyi reward's eq. 7 temper it."""
    return log_lik / params.likelihood_temperature


def log_likelihood(pose, logodds, depth, scan: Scan, params: Params, spec: FilterSpec):
    """The particle weight's log-likelihood ``log f(Z | r, theta)`` (eq. 4), a scalar.

    Eq. 4 summed over the returns (:func:`log_likelihood_terms`), or the normalised ``"rfs"``
    form (:func:`rfs_log_likelihood`) when ``spec.likelihood == "rfs"``.

    Args:
        pose: ``(3,)``.
        logodds: ``(H, W)`` the particle's prior map.
        depth: ``(n_vis_bins,)`` its depth buffer (used only with an occlusion test).
        scan: padded scan ``(M,)``.
        params: model parameters.
        spec: filter spec.
    """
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
