"""The refined proposal: each particle's sampled pose moved up the smooth eq. 4.

Eq. 4 with the occupancy interpolated bilinearly at each return's end point and without the
occlusion test (:func:`bilinear_terms`) is smooth in the pose; :func:`refine_pose` climbs it
with saddle-free Newton steps, :func:`refine_pose_bhhh` with the outer-product curvature.
:func:`jaxslam.filter.step` applies them with ``FilterSpec.proposal="motion"`` and
``refine_steps > 0`` (uncorrected weights), and :mod:`jaxslam.proposal`'s GMapping proposal
takes :func:`bilinear_terms` as its likelihood. Single-particle functions; the caller
``vmap``s. The measurements behind the step rules are in ``docs/decisions.md`` ("Filter").
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxslam import measurement
from jaxslam.se2 import atan2, wrap_angle
from jaxslam.spec import FilterSpec, Params, Scan

__all__ = ["bilinear_derivatives", "bilinear_terms", "refine_pose", "refine_pose_bhhh"]

_REFINE_MAX_STEP = (0.02, 0.02, 0.01)  # a.u., a.u., rad per Newton step
_REFINE_BACKTRACK = (1.0, 0.5, 0.25, 0.125)  # fractions of the Newton step tried


def bilinear_terms(logodds, scan: Scan, params: Params, spec: FilterSpec,
                    stride: int | None = None):
    """Eq. 4's per-return terms, bilinear and without the occlusion test, as ``pose -> (M',)``.

    The smooth objective both refinements climb (:func:`refine_pose`, :func:`refine_pose_bhhh`)
    and the GMapping proposal's likelihood, on every ``stride``-th return (default
    ``spec.refine_stride``; ``M' = ceil(M / stride)``).
    """
    smooth = dataclasses.replace(spec, likelihood="bilinear", likelihood_vis_sigmas=None)
    depth = jnp.zeros((spec.sensor.n_vis_bins,), jnp.float32)
    k = spec.refine_stride if stride is None else stride
    if k > 1:
        scan = Scan(scan.ranges[::k], scan.bearings[::k], scan.mask[::k])
    return lambda p: measurement.log_likelihood_terms(p, logodds, depth, scan, params, smooth)


_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # the Hessian's distinct entries


def bilinear_derivatives(logodds, scan: Scan, params: Params, spec: FilterSpec,
                         stride: int | None = None):
    """The sum of :func:`bilinear_terms` with its gradient and Hessian in the pose, by hand.

    ``pose -> (value (), gradient (3,), Hessian (3, 3))``, the same function as
    ``jnp.sum(bilinear_terms(...)(pose))`` and its first two derivatives, written out per
    return and corner instead of by automatic differentiation (forward over reverse costs
    about four evaluations of eq. 4 with 40 particles; this about two: ``docs/decisions.md``).
    Per return, with the end point's fractional cell coordinates ``(t_c, t_r)``, the corners'
    bilinear weights ``w_c``, their Gaussians ``g_c`` (range and bearing residuals of the cell
    centre ``v = c - (x, y)``: ``e_r = (rho - |v|) / sigma_r``,
    ``e_b = (beta - atan2(v) + phi) / sigma_b``) and ``A_c = 1 + d r_c (g_c / (lambda c) - 1)``:

        l = log(lambda c) + log s,   s = sum_c w_c A_c,
        grad l = grad s / s,         hess l = hess s / s - grad l grad l^T,

    with ``grad s = sum_c (A_c grad w_c + w_c grad A_c)``, ``grad A_c = d r_c (g_c / lambda c)
    grad log g_c`` and the second derivatives of ``w_c`` (bilinear in ``(t_c, t_r)``, which
    are affine in ``(x, y)`` and trigonometric in ``phi``) and of ``log g_c`` (through
    ``|v|`` and ``atan2(v)``) in closed form. The cell each corner is and its ``d r_c`` are
    piecewise constant in the pose, as for automatic differentiation. Arguments as
    :func:`bilinear_terms`; ``tests/jaxslam/test_filter_reference.py`` checks all three
    against float64 finite differences of a NumPy reference and automatic differentiation.
    """
    grid = spec.grid
    h, w = grid.shape
    res = grid.resolution
    k = spec.refine_stride if stride is None else stride
    if k > 1:
        scan = Scan(scan.ranges[::k], scan.bearings[::k], scan.mask[::k])
    rho, mask = scan.ranges, scan.mask
    sr, sb = params.sigma_r, params.sigma_b
    lc = measurement.log_clutter(rho, params, spec.sensor)[:, None]
    smooth = dataclasses.replace(spec, likelihood="bilinear", likelihood_vis_sigmas=None)
    # The factors of a corner's weight w_c = A(t_r) B(t_c) (measurement.bilinear_corners):
    # A = 1 - t_r or t_r, so A' = -1 or +1, and B likewise, corner by corner.
    a_sign = jnp.asarray([-1.0, -1.0, 1.0, 1.0], jnp.float32)
    b_sign = jnp.asarray([-1.0, 1.0, -1.0, 1.0], jnp.float32)

    def derivatives(pose):
        rows, cols, wa, wb = measurement.bilinear_corners(measurement.endpoints(pose, scan), grid)
        wts = wa * wb
        # d t_c / d pose = (1, 0, -rho sin) / res, d t_r / d pose = (0, 1, rho cos) / res.
        ang = pose[2] + scan.bearings
        rc, rs = (rho * jnp.cos(ang))[:, None] / res, (rho * jnp.sin(ang))[:, None] / res
        da_b, a_db, da_db = a_sign * wb, wa * b_sign, a_sign * b_sign
        dw = (a_db / res, da_b / res, da_b * rc - a_db * rs)
        hw = {(0, 1): da_db / res ** 2, (0, 2): da_db * rc / res, (1, 2): -da_db * rs / res,
              (2, 2): -2.0 * da_db * rc * rs - da_b * rs - a_db * rc}
        vx, vy = grid.cell_offset(rows, cols, pose[0], pose[1])
        n2 = vx * vx + vy * vy
        n = jnp.sqrt(n2)
        inv_n = 1.0 / n
        inv_n2 = inv_n * inv_n
        ux, uy = vx * inv_n, vy * inv_n
        inside = grid.contains(rows, cols) & measurement.likelihood_visibility(
            vx, vy, None, params, smooth)
        occ = measurement.likelihood_occupancy(
            logodds[jnp.clip(rows, 0, h - 1), jnp.clip(cols, 0, w - 1)], spec)
        dr = jnp.where(inside, params.p_d, 0.0) * occ
        er = (rho[:, None] - n) / sr
        eb = wrap_angle(scan.bearings[:, None] - (atan2(vy, vx) - pose[2])) / sb
        ratio = jnp.exp(measurement.log_gauss(er, eb, params) - lc)
        big_a = 1.0 + dr * (ratio - 1.0)
        # log g's derivatives through e_r and e_b, then A_c's.
        der = (ux / sr, uy / sr, 0.0)
        deb = (-vy * inv_n2 / sb, vx * inv_n2 / sb, 1.0 / sb)
        q = inv_n2 * inv_n2 / sb
        her = {(0, 0): -(1 - ux * ux) * inv_n / sr, (0, 1): ux * uy * inv_n / sr,
               (1, 1): -(1 - uy * uy) * inv_n / sr}
        heb = {(0, 0): -2.0 * vx * vy * q, (0, 1): (vx * vx - vy * vy) * q,
               (1, 1): 2.0 * vx * vy * q}
        dlg = tuple(-(er * der[i] + eb * deb[i]) for i in range(3))
        kk = dr * ratio
        da = tuple(kk * dlg[i] for i in range(3))
        s = jnp.sum(wts * big_a, axis=1)
        inv_s = 1.0 / s
        value = jnp.sum(jnp.where(mask, lc[:, 0] + jnp.log(s), 0.0))
        g = [jnp.sum(big_a * dw[i] + wts * da[i], axis=1) * inv_s for i in range(3)]
        grad = jnp.stack([jnp.sum(jnp.where(mask, gi, 0.0)) for gi in g])
        entries = {}
        for i, j in _PAIRS:
            hlg = -(der[i] * der[j] + deb[i] * deb[j])
            if (i, j) in her:
                hlg = hlg - er * her[(i, j)] - eb * heb[(i, j)]
            hs = dw[i] * da[j] + da[i] * dw[j] + wts * kk * (dlg[i] * dlg[j] + hlg)
            if (i, j) in hw:
                hs = hs + big_a * hw[(i, j)]
            hl = jnp.sum(hs, axis=1) * inv_s - g[i] * g[j]
            entries[(i, j)] = entries[(j, i)] = jnp.sum(jnp.where(mask, hl, 0.0))
        hess = jnp.stack([jnp.stack([entries[(i, j)] for j in range(3)]) for i in range(3)])
        return value, grad, hess

    return derivatives


def _best_step(f, p, val, delta, scales, cap, clip_first: bool):
    """The best of ``p + scale * delta`` over ``scales``, if it beats ``val = f(p)``; else ``p``.

    A non-finite ``delta`` is no step. ``cap`` bounds each coordinate of the step: of ``delta``
    before scaling (``clip_first``, the scales are fractions) or of each scaled step.
    """
    delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
    if clip_first:
        cand = p[None, :] + scales[:, None] * jnp.clip(delta, -cap, cap)[None, :]
    else:
        cand = p[None, :] + jnp.clip(scales[:, None] * delta[None, :], -cap, cap)
    vals = jax.vmap(f)(cand)
    k = jnp.argmax(vals)
    return jnp.where(vals[k] > val, cand[k], p)


def refine_pose(pose, logodds, scan: Scan, params: Params, spec: FilterSpec):
    """Newton ascent of the bilinear eq. 4 in the pose (``spec.refine_steps`` steps).

    Each step takes the saddle-free Newton direction ``V (|L| + mu)^-1 V^T grad`` from the
    eigen-decomposition ``-H = V L V^T`` of the 3 x 3 Hessian (``mu`` = 0.1 of the largest
    ``|L|`` plus 1e-3), clips it to :data:`_REFINE_MAX_STEP`, tries it and its halvings
    (:data:`_REFINE_BACKTRACK`) and keeps the best of them only if the likelihood rises.
    Saddle-free, because eq. 4 is not concave a few milliradians off its peak, where a plain
    damped Newton step is rejected (``docs/decisions.md``).

    Args:
        pose: ``(3,)`` the sampled pose to start from.
        logodds: ``(H, W)`` the particle's prior map.
        scan: padded scan ``(M,)``.
        params, spec: model (``spec.refine_steps``, ``spec.refine_stride``).

    Returns:
        The refined ``(3,)`` pose.
    """
    terms = bilinear_terms(logodds, scan, params, spec)
    derivatives = bilinear_derivatives(logodds, scan, params, spec)

    def f(p):
        return jnp.sum(terms(p))

    cap = jnp.asarray(_REFINE_MAX_STEP, jnp.float32)
    scales = jnp.asarray(_REFINE_BACKTRACK, jnp.float32)

    def body(_, p):
        val, g, h = derivatives(p)
        # Saddle-free Newton: the curvature's magnitude in each eigendirection of -H, so the
        # step climbs also where eq. 4 is not concave (away from the peak's basin).
        lam, vec = jnp.linalg.eigh(-0.5 * (h + h.T))
        lam = jnp.abs(lam) + 1e-3 + 0.1 * jnp.max(jnp.abs(lam))
        delta = vec @ ((vec.T @ g) / lam)
        # Backtracking: the best of the full step and its halvings, kept only if it climbs.
        return _best_step(f, p, val, delta, scales, cap, clip_first=True)

    return jax.lax.fori_loop(0, spec.refine_steps, body, pose)


# The outer product over-estimates the curvature away from the peak (every return's gradient
# counts fully), so the step is also tried at two and four times its length (measured on the
# box world of tests/jaxslam/test_refine.py: docs/decisions.md).
_BHHH_SCALES = (4.0, 2.0, 1.0)
_BHHH_DAMP = 0.01


def refine_pose_bhhh(pose, logodds, scan: Scan, params: Params, spec: FilterSpec):
    """Ascent of the bilinear eq. 4 with the outer-product (BHHH) curvature.

    Eq. 4 is a sum of per-return terms ``l_z(theta)``; the step solves
    ``(G + mu diag G + eps I) delta = sum_z grad l_z`` with ``G = sum_z grad l_z grad l_z^T``
    (the Berndt-Hall-Hall-Hausman approximation of the negative Hessian, positive
    semi-definite by construction, so no eigen-decomposition is needed), ``mu`` =
    :data:`_BHHH_DAMP`. The per-return gradients come from one forward-mode pass with three
    tangents. The step is tried at the multiples :data:`_BHHH_SCALES` of its length, each
    clipped to :data:`_REFINE_MAX_STEP`, and the best is kept only if eq. 4 rises.
    Arguments as :func:`refine_pose`; returns the refined ``(3,)`` pose.
    """
    terms = bilinear_terms(logodds, scan, params, spec)

    def terms_with_value(p):
        t = terms(p)
        return t, t

    jac_terms = jax.jacfwd(terms_with_value, has_aux=True)
    cap = jnp.asarray(_REFINE_MAX_STEP, jnp.float32)
    scales = jnp.asarray(_BHHH_SCALES, jnp.float32)

    def body(_, p):
        jac, t = jac_terms(p)  # (M, 3), (M,)
        val = jnp.sum(t)
        g = jnp.sum(jac, axis=0)
        gram = jac.T @ jac
        damped = gram + _BHHH_DAMP * jnp.diag(jnp.diag(gram)) + 1e-3 * jnp.eye(3, dtype=gram.dtype)
        delta = jnp.linalg.solve(damped, g)
        return _best_step(lambda q: jnp.sum(terms(q)), p, val, delta, scales, cap,
                          clip_first=False)

    return jax.lax.fori_loop(0, spec.refine_steps, body, pose)
