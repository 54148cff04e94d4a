"""The particle set as several filters side by side (``FilterSpec.islands``).

Particles ``[i m, (i + 1) m)`` are island ``i`` (``m = S / islands``), or, with a lead island
(``FilterSpec.lead_island_size``), the static slices ``spec.island_sizes``. This module holds
their step 6 (:func:`reweigh_and_resample`, which :func:`jaxslam.filter.step` calls when
``spec.islands > 1``) and the views a robot acts on (:func:`lead_island`,
:func:`island_view`, re-exported by :mod:`jaxslam.filter`). The states are
:class:`jaxslam.filter.FilterState` ``(log_weights, poses, logodds)``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from jaxslam import resampling
from jaxslam.spec import FilterSpec, Params

__all__ = ["island_view", "lead_island", "reweigh_and_resample"]


def reweigh_and_resample(key_resample, log_weights, poses, logodds, increment, params: Params,
                         spec: FilterSpec):
    """Step 6 for ``spec.islands`` filters side by side (``FilterSpec.islands``).

    Returns ``(log_w, poses, logodds, distinct ancestors, ess, resampled, log_marginal)``,
    from which :func:`jaxslam.filter.step` builds its state and :class:`StepInfo`.

    Particles ``[i m, (i + 1) m)`` are island ``i`` (``m = S / islands``). The log weights of
    the whole set stay normalised: a particle's weight is its island's share times its weight
    within the island. The share is ``1 / islands`` for ``island_weights="equal"``; for
    ``"evidence"`` it is multiplied by the island's marginal likelihood increment (the sum of
    its particles' weighted increments), and when the ESS of the shares is below
    ``threshold * islands`` the islands are resampled whole (systematically; the copies part
    again through their own motion noise) and the shares reset to ``1 / islands``. An island
    is then resampled within itself when its own ESS is below ``threshold * m``. The reported
    ESS is the whole set's, ``resampled`` whether anything was, and ``log_marginal`` the
    mixture's increment.
    """
    if not spec.equal_islands:
        return _reweigh_and_resample_unequal(key_resample, log_weights, poses, logodds,
                                             increment, params, spec)
    s, n = spec.n_particles, spec.islands
    m = s // n
    evidence = spec.island_weights == "evidence"
    lw = log_weights + increment
    log_marginal = jax.scipy.special.logsumexp(lw)
    lw_isl, log_share = jax.vmap(resampling.normalise)(lw.reshape(n, m))
    if evidence:
        log_share = log_share - jax.scipy.special.logsumexp(log_share)
    else:
        log_share = jnp.full((n,), -math.log(n), lw.dtype)
    log_w = (lw_isl + log_share[:, None]).reshape(s)
    ess = resampling.effective_sample_size(log_w)
    threshold = params.resample_threshold
    ess_isl = jax.vmap(resampling.effective_sample_size)(lw_isl)
    do_isl = (ess_isl < threshold * m) | (threshold >= 1.0)  # (n,)
    do_islands = ((resampling.effective_sample_size(log_share) < threshold * n)
                  | (threshold >= 1.0)) if evidence else jnp.bool_(False)

    def resample(args):
        lw_, p, mp, _ = args
        k_islands, k_local = jax.random.split(key_resample)
        own_islands = jnp.arange(n, dtype=jnp.int32)
        anc = (jnp.where(do_islands, resampling.systematic(k_islands, jnp.exp(log_share), n),
                         own_islands) if evidence else own_islands)  # island i copies anc[i]
        within, redo = lw_isl[anc], do_isl[anc]
        local = jax.vmap(resampling.systematic, in_axes=(0, 0, None))(
            jax.random.split(k_local, n), jnp.exp(within), m)  # (n, m) within each island
        own = jnp.arange(m, dtype=jnp.int32)[None, :]
        idx = (jnp.where(redo[:, None], local, own) + m * anc[:, None]).reshape(s)
        share = jnp.where(do_islands, -math.log(n), log_share[anc])
        target = (jnp.where(redo[:, None], -math.log(m), within) + share[:, None]).reshape(s)
        moved = jnp.repeat(redo | do_islands, m)
        return _take_within_islands(lw_, p, mp, idx, target, moved)

    any_resampled = jnp.any(do_isl) | do_islands
    log_w, poses, logodds, n_unique = jax.lax.cond(
        any_resampled, resample, lambda args: args, (log_w, poses, logodds, jnp.int32(s)))
    return log_w, poses, logodds, n_unique, ess, any_resampled, log_marginal


def _take_within_islands(log_w, poses, logodds, idx, target, moved):
    """The islands' resampling applied: particle ``k`` becomes a copy of ``idx[k]``; a moved
    (resampled) particle takes the log weight ``target[k]`` with the gradient of its
    ancestor's weight (the stop-gradient construction of the one-filter step), the others
    keep theirs. Returns ``(log_w, poses, logodds, distinct ancestors)``."""
    a = log_w[idx]
    new_lw = jnp.where(moved, a - jax.lax.stop_gradient(a) + jax.lax.stop_gradient(target), a)
    n_unique = resampling.distinct(idx)
    return new_lw, poses[idx], resampling.take_particles(logodds, idx), n_unique


def _reweigh_and_resample_unequal(key_resample, log_weights, poses, logodds, increment,
                                  params: Params, spec: FilterSpec):
    """Step 6 for islands of unequal sizes (``FilterSpec.lead_island_size``), equal shares.

    As :func:`reweigh_and_resample` with ``island_weights="equal"``: each island
    (its particles one static slice, ``spec.island_sizes``) normalises its own weights, keeps
    the share ``1 / islands`` and is resampled systematically within itself when its ESS is
    below ``threshold`` times its size, with its own key from ``split(k_local, islands)``.
    """
    s, n = spec.n_particles, spec.islands
    sizes, starts = spec.island_sizes, spec.island_starts
    lw = log_weights + increment
    log_marginal = jax.scipy.special.logsumexp(lw)
    lw_isl = [resampling.normalise(lw[a:a + m])[0] for a, m in zip(starts, sizes)]
    log_w = jnp.concatenate(lw_isl) - math.log(n)
    ess = resampling.effective_sample_size(log_w)
    threshold = params.resample_threshold
    do_isl = [(resampling.effective_sample_size(li) < threshold * m) | (threshold >= 1.0)
              for li, m in zip(lw_isl, sizes)]

    def resample(args):
        lw_, p, mp, _ = args
        _, k_local = jax.random.split(key_resample)
        keys = jax.random.split(k_local, n)
        idx, target, moved = [], [], []
        for i, (a, m) in enumerate(zip(starts, sizes)):
            local = resampling.systematic(keys[i], jnp.exp(lw_isl[i]), m)
            own = jnp.arange(m, dtype=jnp.int32)
            idx.append(a + jnp.where(do_isl[i], local, own))
            target.append(jnp.where(do_isl[i], -math.log(m), lw_isl[i]) - math.log(n))
            moved.append(jnp.broadcast_to(do_isl[i], (m,)))
        idx, target, moved = (jnp.concatenate(x) for x in (idx, target, moved))
        return _take_within_islands(lw_, p, mp, idx, target, moved)

    any_resampled = functools.reduce(jnp.logical_or, do_isl)
    log_w, poses, logodds, n_unique = jax.lax.cond(
        any_resampled, resample, lambda args: args, (log_w, poses, logodds, jnp.int32(s)))
    return log_w, poses, logodds, n_unique, ess, any_resampled, log_marginal


def lead_island(state, spec: FilterSpec):
    """The island whose estimate a robot acts on (``FilterSpec.islands``), ``()`` int32: the
    island with the largest share for ``island_weights="evidence"``, island 0 for
    ``"equal"`` (the islands are exchangeable; their equal shares differ only by rounding),
    the Python int 0 for islands of unequal sizes (island 0 is the large one). 0 with one
    island."""
    if not spec.equal_islands:
        return 0  # island 0 is the large one (FilterSpec.lead_island_size)
    if spec.islands == 1 or spec.island_weights == "equal":
        return jnp.int32(0)
    m = spec.n_particles // spec.islands
    shares = jax.scipy.special.logsumexp(state.log_weights.reshape(spec.islands, m), axis=1)
    return jnp.argmax(shares).astype(jnp.int32)


def island_view(state, spec: FilterSpec, island):
    """The particles of one island as a filter state of its particles (``S / islands`` for
    equal islands), weights normalised within it (``island`` may be traced for equal
    islands; a Python int for unequal ones, ``FilterSpec.lead_island_size``). The whole
    state with one island."""
    if spec.islands == 1:
        return state
    if not spec.equal_islands:  # static sizes: the island must be a Python int
        if not isinstance(island, int):
            raise TypeError(f"with islands of unequal sizes the island must be a Python int, "
                            f"got {type(island).__name__}")
        start, m = spec.island_starts[island], spec.island_sizes[island]
        lw = state.log_weights[start:start + m]
        return type(state)(lw - jax.scipy.special.logsumexp(lw),
                           state.poses[start:start + m], state.logodds[start:start + m])
    m = spec.n_particles // spec.islands
    start = island * m
    lw = jax.lax.dynamic_slice_in_dim(state.log_weights, start, m)
    return type(state)(lw - jax.scipy.special.logsumexp(lw),
                       jax.lax.dynamic_slice_in_dim(state.poses, start, m),
                       jax.lax.dynamic_slice_in_dim(state.logodds, start, m))
