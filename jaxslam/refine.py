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
from jaxslam.spec import FilterSpec, Params, Scan

__all__ = ["bilinear_terms", "refine_pose", "refine_pose_bhhh"]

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

    def f(p):
        return jnp.sum(terms(p))

    def grad_with_value(p):
        val, g = jax.value_and_grad(f)(p)
        return g, (val, g)

    # Forward-over-reverse: one pass gives the Hessian, the gradient and the value.
    hess_grad_value = jax.jacfwd(grad_with_value, has_aux=True)
    cap = jnp.asarray(_REFINE_MAX_STEP, jnp.float32)

    scales = jnp.asarray(_REFINE_BACKTRACK, jnp.float32)

    def body(_, p):
        h, (val, g) = hess_grad_value(p)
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
