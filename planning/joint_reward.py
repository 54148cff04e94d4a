"""The joint (pose-and-map) form of the Renyi reward (:class:`planning.reward_settings.RewardSettings`
``likelihood="joint"``; ``docs/model.md``, "Reward"): the exact divergence over pose *and*
map, in which each visible cell's Bernoulli is marginalised after raising to ``beta``:

    log gamma_beta(Z) = logsumexp_i(log w_i + A_i(beta)),
    A_i(beta) = sum_{n visible} log(1 - r_in + r_in L_in(Z)^beta),   L_in = 1 - d + d S_in

with ``S_in`` eq. 3's sums under particle ``i`` (the clutter factor cancels in ``D_alpha``).
The stable form of :func:`planning.divergence.divergence_from_terms` is used with
``eps x_i = A_i(alpha) - A_i(1) - eps log gamma_1``, each cell's
``log(1 - r + r L^alpha) - log(1 - r + r L)`` written as
``log1p(r L expm1(eps log L) / (1 - r + r L))``, and the sum over particles formed as a
logsumexp where it is far from 1 (:func:`joint_divergence_per_draw`; checked against a
float64 enumeration of every map of a small grid in ``tests/planning/test_joint_reward.py``).
It costs about 4x the eq. 7 reward per decision (``benchmarks/reward.py``,
``docs/decisions.md``).

The cells counted are those visible from each particle's predicted pose in its prior map, with
the map update's slack (``FilterSpec.update_vis_slack``), through the depth buffer the reward
casts (:mod:`planning.reward`). Eq. 3's summands and their one scatter are
:func:`jaxslam.measurement.ratio_stencil` and :func:`jaxslam.measurement.scatter_ratio`, the
filter's own.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

from jaxslam import measurement, raycast
from jaxslam.spec import FilterSpec, Params
from planning.divergence import divergence_from_terms

__all__ = ["joint_cell_tables", "joint_divergence_per_draw"]


def _update_slack(vspec: FilterSpec, params: Params):
    """The map update's visibility slack behind the depth (``FilterSpec.update_vis_slack``)."""
    return vspec.update_vis_slack


def _cell_terms(r, d, s_n, eps):
    """Per cell: ``log P(1)``, ``log P(alpha) - log P(1)`` and ``d/d alpha`` of it at 1, with
    ``P(beta) = 1 - r + r L^beta``, ``L = 1 - d + d S``."""
    big_l = jnp.maximum(1.0 - d + d * s_n, 1e-30)  # L, eq. 2's factor
    lg = jnp.log(big_l)
    p1 = jnp.maximum(1.0 - r + r * big_l, 1e-30)
    logp1 = jnp.log(p1)
    rl = r * big_l / p1  # r L / P(1)
    # L^eps - 1; beyond |eps log L| = 50 it is -1 or huge either way (exp(80) is finite).
    expm = jnp.expm1(jnp.clip(eps * lg, -50.0, 80.0))
    diff = jnp.log1p(jnp.maximum(rl * expm, -1.0 + 1e-7))
    return logp1, diff, rl * lg


def joint_cell_tables(logodds, params: Params, eps):
    """The scan-independent cell terms of the joint form, per particle, ``(3, S, H, W)``.

    For a visible cell without a return (``S_n = 0``, ``d = P_d``): ``log P(1)``,
    ``log P(alpha) - log P(1)`` and its ``eps -> 0`` slope (:func:`_cell_terms`). Computed and
    stacked once per reward call (stacked per evaluated step, the copy of the three grids cost
    as much as the free-space sums); the visible cells of each predicted pose are summed from
    them.
    """
    r = jax.nn.sigmoid(logodds)
    return jnp.stack(_cell_terms(r, params.p_d, jnp.zeros_like(r), eps))


def _window_shape(vspec: FilterSpec) -> tuple[int, int]:
    """Rows and columns of the window that holds every cell within ``R_max`` of a pose."""
    n = 2 * int(math.ceil(vspec.sensor.r_max / vspec.grid.resolution)) + 1
    return min(vspec.grid.height, n), min(vspec.grid.width, n)


def _joint_base(pose, depth, tables, params: Params, vspec: FilterSpec):
    """The joint terms' scan-independent part for one particle and pose, ``(3,)``: the sums of
    ``tables`` (``(3, H, W)``, :func:`joint_cell_tables`) over the cells visible from
    ``pose`` with the map update's slack (``FilterSpec.update_vis_slack``).

    Only the window of cells within ``R_max`` is tested (:func:`_window_shape`, clamped into the
    grid), and the visibility mask and the window are materialised before the masked sum: fused,
    XLA recomputed the visibility per table (5x slower, ``docs/decisions.md``).
    """
    grid = vspec.grid
    wh, ww = _window_shape(vspec)
    row0, col0 = grid.cell_of(pose[0], pose[1])
    r0 = jnp.clip(row0 - wh // 2, 0, grid.height - wh)
    c0 = jnp.clip(col0 - ww // 2, 0, grid.width - ww)
    win = jax.lax.dynamic_slice(tables, (0, r0, c0), (3, wh, ww))
    rows = r0 + jnp.arange(wh, dtype=jnp.int32)[:, None]
    cols = c0 + jnp.arange(ww, dtype=jnp.int32)[None, :]
    dx, dy = grid.cell_offset(rows, cols, pose[0], pose[1])
    vis = raycast.points_visible(dx, dy, depth, grid, vspec.sensor,
                                 slack=_update_slack(vspec, params)).astype(jnp.float32)
    win, vis = jax.lax.optimization_barrier((win, vis))
    return jnp.sum(win * vis[None], axis=(1, 2))


def _joint_draw_terms(poses, logodds_flat, depth, scans, params: Params, vspec: FilterSpec,
                      eps):
    """The joint terms' scan-dependent part, ``3 x (S, J)``: over the cells with returns,
    ``log P(1)``, ``log P(alpha) - log P(1)`` and its slope less the same at ``S_n = 0``.

    Eq. 3's summands for every (particle, draw) come from one vectorised
    :func:`jaxslam.measurement.ratio_stencil`; their sums per cell, ``S_n``, need the returns
    grouped by cell, which the one scatter-add of eq. 3 does in a grid-sized buffer carried
    through a loop over the ``S J`` pairs: each pair zeroes the cells it touches, adds its
    returns' ``(g / (lambda c), 1)`` there and reads back ``(S_n, count)``, so no pair pays for
    a fresh ``H x W`` buffer (a new zeroed grid per pair, the earlier form, cost 20x the eq. 7
    reward; ``docs/decisions.md``). A cell with ``k`` returns adds ``1 / k`` of its term from
    each of them.
    """
    grid = vspec.grid
    hw = grid.n_cells
    s, j = poses.shape[0], scans.ranges.shape[0]
    # A loop over the particles, not a vmap: vmapped, XLA fused the stencil's arithmetic (the
    # end points' sines and cosines) into each of its consumers below and computed it there
    # again, barrier or not (2x slower; docs/jax-cpu-notes.md). A loop's outputs stay computed.
    per_draw = jax.vmap(measurement.ratio_stencil, in_axes=(None, 0, None, None))
    flat, value, _ = jax.lax.map(lambda p: per_draw(p, scans, params, vspec),
                                 poses)  # (S, J, M, G*G)
    flat = flat.reshape(s * j, -1)
    value = value.reshape(s * j, -1)
    ok = value > 0
    flat, payload = jax.lax.optimization_barrier(
        (flat, jnp.stack([value, ok.astype(jnp.float32)], -1)))

    def body(buf, xs):
        f, v = xs
        buf = measurement.scatter_ratio(f, v, hw, buffer=buf)  # eq. 3, in place
        return buf, buf[f]

    _, got = jax.lax.scan(body, jnp.zeros((hw, 2), jnp.float32), (flat, payload))
    s_n = got[..., 0].reshape(s, j, -1)
    cnt = jnp.maximum(got[..., 1], 1.0).reshape(s, j, -1)
    flat = flat.reshape(s, j, -1)
    ok = (payload[..., 1] > 0).reshape(s, j, -1)  # from the barrier: no recomputed stencil

    def terms(pose, dep, f, sn, c, k, base):
        dx, dy = grid.cell_offset(*grid.unflatten(f), pose[0], pose[1])
        vis = raycast.points_visible(dx, dy, dep, grid, vspec.sensor,
                                     slack=_update_slack(vspec, params))
        r = jax.nn.sigmoid(logodds_flat[base + f])
        seen = vis & k
        d = jnp.where(seen, params.p_d, 0.0)
        a1, da, da0 = _cell_terms(r, d, sn, eps)
        b1, db, db0 = _cell_terms(r, d, jnp.zeros_like(sn), eps)  # the cell without returns
        wgt = jnp.where(seen, 1.0 / c, 0.0)
        # One materialised (..., 3) array and one reduction: three reductions of the fused
        # chain made XLA compute the chain three times (3x slower).
        parts = jax.lax.optimization_barrier(
            wgt[..., None] * jnp.stack([a1 - b1, da - db, da0 - db0], -1))
        return jnp.sum(parts, axis=-2)

    bases = jnp.arange(s, dtype=jnp.int32) * hw
    out = jax.vmap(terms)(poses, depth, flat, s_n, cnt, ok, bases)  # (S, J, 3)
    return out[..., 0], out[..., 1], out[..., 2]


def joint_divergence_per_draw(poses, log_w, logodds, depth, scans, tables, params: Params,
                              vspec: FilterSpec, base: str = "particle"):
    """``D_alpha(Z^j)`` of the joint (pose-and-map) form for every draw, and ``log gamma_1``.

    ``log gamma_beta(Z) = logsumexp_i(log w_i + A_i(beta))`` with
    ``A_i(beta) = sum_{n visible} log(1 - r_in + r_in L_in(Z)^beta)``, ``L_in = 1 - d + d S_in``
    (eq. 3's sums under particle ``i``; the clutter factor, common to all particles, is left out
    of ``A`` and added to ``log gamma_1`` for eq. 6's weights), in the stable form of
    :func:`divergence_from_terms`.

    Args:
        poses: ``(S, 3)`` predicted poses.
        log_w: ``(S,)`` log weights.
        logodds: ``(S, H, W)`` the particles' maps.
        depth: ``(S, N)`` their depth buffers at ``poses`` (``N = vspec.sensor.n_vis_bins``).
        scans: :class:`~jaxslam.spec.Scan` of ``(J, M)`` arrays.
        tables: :func:`joint_cell_tables` of ``logodds`` at this ``alpha``, ``(3, S, H, W)``.
        params: ``p_d``, ``clutter_rate``, ``sigma_r``, ``sigma_b``, ``alpha``.
        vspec: the reward's filter spec (grid, sensor, ``gate_cells``, ``update_vis_slack``).
        base: ``"particle"`` or ``"shared"`` (:class:`RewardSettings` ``joint_base``).

    Returns:
        ``(D (J,), log_gamma_1 (J,))``.
    """
    alpha = params.alpha
    eps = alpha - 1.0
    if base == "shared":
        k = jnp.argmax(log_w)
        base = jnp.broadcast_to(_joint_base(poses[k], depth[k], tables[:, k], params, vspec),
                                (poses.shape[0], 3))
    else:
        # A loop over the particles: vmapped, each particle's window slice became a gather
        # (2.5x slower, same sums bit for bit; docs/jax-cpu-notes.md).
        base = jax.lax.map(
            lambda xs: _joint_base(xs[0], xs[1], jax.lax.dynamic_index_in_dim(
                tables, xs[2], 1, keepdims=False), params, vspec),
            (poses, depth, jnp.arange(poses.shape[0])))  # (S, 3)
    a1, da, da0 = _joint_draw_terms(poses, logodds.reshape(-1), depth, scans, params, vspec,
                                    eps)  # 3 x (S, J)
    a1 = a1 + base[:, 0:1]
    da = da + base[:, 1:2]
    da0 = da0 + base[:, 2:3]
    lam_ = logsumexp((log_w - logsumexp(log_w))[:, None] + a1, axis=0)
    d, lam = divergence_from_terms(log_w, a1, da - eps * lam_[None, :], da0 - lam_[None, :],
                                   alpha, log_space=True)
    lc = jax.vmap(lambda sc: jnp.sum(jnp.where(
        sc.mask, measurement.log_clutter(sc.ranges, params, vspec.sensor), 0.0)))(scans)
    return d, lam + lc
