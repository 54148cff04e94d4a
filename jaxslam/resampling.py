"""Resampling and effective sample size, on log weights (blackjax's conventions)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["systematic", "effective_sample_size", "normalise", "take_particles", "distinct"]


def normalise(log_weights):
    """Log weights shifted so that ``logsumexp == 0``; returns ``(normalised, log_total)``."""
    total = jax.scipy.special.logsumexp(log_weights)
    return log_weights - total, total


def effective_sample_size(log_weights):
    """``1 / sum w_i^2`` of the normalised weights. ``(S,) -> ()``."""
    lw, _ = normalise(log_weights)
    return jnp.exp(-jax.scipy.special.logsumexp(2.0 * lw))


def systematic(key, weights, num_samples: int):
    """Systematic resampling: one uniform offset, ``num_samples`` evenly spaced pointers.

    Args:
        key: PRNG key.
        weights: ``(S,)`` non-negative weights summing to 1.
        num_samples: number of indices to draw.

    Returns:
        ``(num_samples,)`` int32 indices into the weights; each index ``i`` appears
        ``floor(n w_i)`` or ``ceil(n w_i)`` times, and ``n w_i`` times in expectation.
    """
    n = num_samples
    u = jax.random.uniform(key, (), dtype=jnp.float32)
    pointers = (jnp.arange(n, dtype=jnp.float32) + u) / n
    cdf = jnp.cumsum(weights)
    cdf = cdf / cdf[-1]
    idx = jnp.searchsorted(cdf, pointers, side="right")
    return jnp.clip(idx, 0, weights.shape[0] - 1).astype(jnp.int32)


def take_particles(stack, idx):
    """``stack[idx]`` for a stack of per-particle arrays (the maps: ``(S, H, W)``), as a loop of
    dynamic slices: the same copy, which as one XLA gather took 3x as long on the CPU (5.0
    against 1.5 ms for the ``(40, 419, 338)`` stack; ``docs/decisions.md``). Small arrays
    (weights, poses) index directly.

    Args:
        stack: ``(S, ...)``.
        idx: ``(N,)`` int indices into the leading axis (from :func:`systematic`).

    Returns:
        ``(N, ...)``.
    """
    return jax.lax.map(lambda i: jax.lax.dynamic_index_in_dim(stack, i, keepdims=False), idx)


def distinct(idx):
    """How many distinct particles ``idx`` (``(S,)`` int32 ancestor indices into ``S``
    particles) names, ``()`` int32: the step's ``unique_ancestors``."""
    return jnp.sum(jnp.zeros(idx.shape, jnp.int32).at[idx].set(1), dtype=jnp.int32)
