"""Occupancy grids in log-odds, the map update of eq. 2-3, and map summaries."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

__all__ = ["add_increment", "entropy_bits", "logodds_increment", "occupancy", "update_logodds"]


def logodds_increment(ratio, params):
    """Eq. 2's log-odds increment of a visible cell, ``log(1 - d_n + d_n S_n)``, any shape.

    Args:
        ratio: ``S_n = sum_z g_n(z) / (lambda c(z))`` (eq. 3).
        params: provides ``p_d``.
    """
    d = params.p_d
    return jnp.log1p(-d + d * ratio)


def update_logodds(logodds, visible, ratio, params):
    """Eq. 2 in log-odds form for one particle's map.

    With ``alpha_n = d_n (1 - S_n)`` (eq. 3), eq. 2 ``r <- (1 - alpha) r / (1 - alpha r)`` is
    exactly ``l <- l + log(1 - alpha_n) = l + log(1 - d_n + d_n S_n)``. Cells not visible
    (``d_n = 0``) are untouched; the result is clamped to ``|l| <= logodds_clamp``.

    Args:
        logodds: ``(H, W)`` prior log-odds.
        visible: ``(H, W)`` bool, ``d_n > 0`` (visible and within R_max).
        ratio: ``(H, W)`` ``S_n = sum_z g_n(z) / (lambda c(z))``.
        params: provides ``p_d`` and ``logodds_clamp``.

    Returns:
        ``(H, W)`` posterior log-odds.
    """
    return add_increment(logodds, visible, logodds_increment(ratio, params), params)


def add_increment(logodds, visible, increment, params):
    """Eq. 2's last step: ``l + increment`` where visible, clamped to ``|l| <= logodds_clamp``.

    Args:
        logodds: prior log-odds, any shape.
        visible: bool, ``logodds``'s shape (or broadcastable).
        increment: :func:`logodds_increment` of the cells.
        params: provides ``logodds_clamp``.
    """
    new = jnp.where(visible, logodds + increment, logodds)
    return jnp.clip(new, -params.logodds_clamp, params.logodds_clamp)


def occupancy(logodds):
    """Occupancy probability ``r = sigmoid(l)``, any shape."""
    return jax.nn.sigmoid(logodds)


def entropy_bits(prob, where=None):
    """The note's normalised map entropy ``H / N`` in bits (``H_0 = 1`` for r = 0.5).

    Args:
        prob: ``(..., H, W)`` occupancy probabilities.
        where: optional ``(H, W)`` bool, the cells to average over (default all).

    Returns:
        ``(...)`` entropy per cell in bits.
    """
    p = jnp.clip(prob, 1e-7, 1 - 1e-7)
    h = -(p * jnp.log(p) + (1 - p) * jnp.log1p(-p)) / math.log(2.0)
    if where is None:
        return jnp.mean(h, axis=(-2, -1))
    w = jnp.asarray(where, dtype=h.dtype)
    return jnp.sum(h * w, axis=(-2, -1)) / jnp.maximum(jnp.sum(w), 1.0)
