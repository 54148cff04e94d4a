"""RFS-OG-SLAM: the Rao-Blackwellised particle filter of the note's section 2.

Each particle carries a pose and its own occupancy grid (log-odds). One step:

1. sample every particle's pose through the motion model ``pi(theta_k | theta_{k-1}, u_k)``
   (:func:`jaxslam.motion.move`; optionally refined up eq. 4, ``FilterSpec.refine_steps``);
2. eq. 3: gate each return to its own cell (or a stencil of cells around it) and scatter
   ``S_n = sum_z g_n / (lambda c)`` (:func:`jaxslam.measurement.ratio_sums`);
3. cast a polar depth buffer in the particle's own map (opaque: prior occupancy above the
   threshold, or a return of this scan, ``docs/model.md``) and find the visible cells;
4. eq. 4: weight the particle against its *prior* map (:func:`jaxslam.measurement.log_likelihood`);
5. eq. 2: update its map in log-odds form in the visible cells within ``R_max``, clamped
   (:func:`jaxslam.grid.update_logodds`);
6. resample systematically when the effective sample size drops below ``threshold * S``.

Steps 2-5 run on a block of each particle's grid round it that holds every cell within the
sensor's reach (:mod:`jaxslam.update_window`, ``FilterSpec.update_window``), with the same
values as on the whole grid.

Resampling uses the stop-gradient construction of Scibior and Wood (2021): after resampling,
the log weights are ``lw[a] - stop_gradient(lw[a]) - log S``, equal to ``-log S`` in value,
whose gradient carries the score of the ancestor weights. The forward pass is unchanged.

``make_filter(spec)`` returns a :class:`Filter` ``(init, step)`` in the manner of optax and
blackjax; ``run`` replays a whole log as one ``lax.scan``. The proposals live beside it: the
refinement up eq. 4 in :mod:`jaxslam.refine` (:func:`refine_pose`, :func:`refine_pose_bhhh`),
GMapping's proposal in :mod:`jaxslam.proposal` (:func:`gmapping_proposal`); both are
re-exported here, as are the islands' views (:mod:`jaxslam.islands`, whose step 6 the step
calls when ``FilterSpec.islands > 1``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam import grid as grid_ops
from jaxslam import (
    islands,
    measurement,
    moments,
    motion,
    raycast,
    refine,
    resampling,
    runtime,
    update_window,
)
from jaxslam.islands import island_view, lead_island
from jaxslam.moments import pose_in_region, pose_moments
from jaxslam.proposal import gmapping_proposal
from jaxslam.refine import refine_pose, refine_pose_bhhh
from jaxslam.spec import FilterSpec, Params, Scan

__all__ = [
    "Filter",
    "FilterState",
    "StepInfo",
    "acting_pose_estimate",
    "gmapping_proposal",
    "init_state",
    "island_view",
    "lead_island",
    "make_filter",
    "map_estimate",
    "particle_step",
    "pose_estimate",
    "pose_in_region",
    "pose_moments",
    "refine_pose",
    "refine_pose_bhhh",
    "run",
    "step",
]


class FilterState(NamedTuple):
    """The particle set (leading axis S).

    Attributes:
        log_weights: normalised log weights.        shape=(S,), dtype=float32
        poses: particle poses in the map frame.     shape=(S, 3), dtype=float32
        logodds: per-particle occupancy log-odds.   shape=(S, H, W), dtype=float32
    """

    log_weights: jax.Array
    poses: jax.Array
    logodds: jax.Array


class StepInfo(NamedTuple):
    """Diagnostics of one step.

    Attributes:
        ess: effective sample size before resampling.               shape=(), float32
        resampled: whether the particles were resampled.            shape=(), bool
        log_marginal: ``log sum_i w_{k-1,i} f(Z_k | r_i, theta_i)``,
            the log marginal likelihood increment.                  shape=(), float32
        log_likelihoods: eq. 4 per particle (with ``proposal="gmapping"``: the proposal's
            log normaliser ``log eta_i``).                          shape=(S,), float32
        unique_ancestors: how many distinct particles of the step's
            (moved) set survive resampling (S when it did not
            resample).                                              shape=(), int32
        pose_mean: the weighted mean pose after the step
            (:func:`pose_moments`).                                 shape=(3,), float32
        pose_cov: the weighted covariance of the poses about it
            (heading differences wrapped).                          shape=(3, 3), float32
    """

    ess: jax.Array
    resampled: jax.Array
    log_marginal: jax.Array
    log_likelihoods: jax.Array
    unique_ancestors: jax.Array
    pose_mean: jax.Array
    pose_cov: jax.Array


def init_state(spec: FilterSpec, pose=None) -> FilterState:
    """Equal weights, every particle at ``pose`` (default the zero pose), all cells at 0.5."""
    s = spec.n_particles
    p = jnp.zeros((3,), jnp.float32) if pose is None else jnp.asarray(pose, jnp.float32)
    return FilterState(
        log_weights=jnp.full((s,), -math.log(s), jnp.float32),
        poses=jnp.broadcast_to(p, (s, 3)).astype(jnp.float32),
        logodds=jnp.zeros((s,) + spec.grid.shape, jnp.float32),
    )


def _opaque(logodds, ratio, nearest, params: Params, spec: FilterSpec):
    """Cells that stop a visibility ray for one particle, ``logodds``'s shape, bool.

    ``logodds`` is the particle's grid or a block of it, and ``nearest`` flat indices into it.
    """
    opaque = logodds > params.opaque_logodds
    if spec.opaque_from_scan == "ratio":
        opaque = opaque | (ratio > 1.0)
    elif spec.opaque_from_scan == "endpoint":
        # Scattering into the thresholded map (not OR-ing a separate hit grid) leaves one
        # materialised bool grid, so the depth buffer's samples make one gather each.
        hits = jnp.where(nearest >= 0, nearest, logodds.size)
        opaque = opaque.reshape(-1).at[hits].set(True, mode="drop").reshape(logodds.shape)
    return opaque


def _weigh_and_update(pose, logodds, ratio, nearest, scan: Scan, params: Params,
                      spec: FilterSpec, block: update_window.Block | None = None,
                      weigh: bool = True):
    """Steps 3-5 for one particle: visibility, eq. 4 weight, eq. 2 map update.

    ``(new map, weight)``; the weight is ``None`` unless ``weigh``. With a ``block``
    (:mod:`jaxslam.update_window`), ``ratio``, ``nearest`` and the new cells returned are the
    block's, the same values as on the whole grid; eq. 4 reads the whole prior map.
    """
    cells = logodds if block is None else update_window.slice_map(logodds, block)
    opaque = _opaque(cells, ratio, nearest, params, spec)
    depth = raycast.widen_depth(
        raycast.depth_buffer(pose[:2], opaque, spec.grid, spec.sensor, block=block),
        spec.footprint_bins)
    loglik = measurement.log_likelihood(pose, logodds, depth, scan, params, spec) if weigh \
        else None
    visible = raycast.cell_visibility(pose[:2], depth, spec.grid, spec.sensor,
                                      slack=spec.update_vis_slack, block=block)
    if spec.update_miss_band <= 0.0:
        return grid_ops.update_logodds(cells, visible, ratio, params), loglik
    # Within the band round the scan's own returns, eq. 2 only raises cells: a miss there is
    # the return having fallen in a neighbouring cell, not evidence that the cell is free.
    ret = raycast.widen_depth(raycast.return_depth(scan.ranges, scan.bearings, scan.mask,
                                                   pose[2], spec.sensor),
                              spec.footprint_bins)
    near = raycast.near_returns(pose[:2], ret, spec.update_miss_band, spec.grid, spec.sensor,
                                block=block)
    increment = grid_ops.logodds_increment(ratio, params)
    increment = jnp.where(near, jnp.maximum(increment, 0.0), increment)
    return grid_ops.add_increment(cells, visible, increment, params), loglik


def _update_maps(poses, logodds, scan: Scan, params: Params, spec: FilterSpec, weigh: bool):
    """Steps 2-5 for all particles: ``(new maps (S, H, W), eq. 4 weights (S,) or None)``.

    On a block of each particle's grid round it where the grid is much larger than the
    sensor's reach (:mod:`jaxslam.update_window`; the same maps bit for bit), else on the
    whole grid.
    """
    shape = update_window.block_shape(spec)
    if shape is None:
        ratio, nearest = measurement.ratio_sums(poses, scan, params, spec)  # eq. 3
        return jax.vmap(_weigh_and_update,
                        in_axes=(0, 0, 0, 0, None, None, None, None, None))(
            poses, logodds, ratio, nearest, scan, params, spec, None, weigh)
    flat, value, nearest = jax.vmap(measurement.ratio_stencil, in_axes=(0, None, None, None))(
        poses, scan, params, spec)
    block = update_window.place(poses, spec, shape)
    to_block = jax.vmap(update_window.to_block, in_axes=(0, update_window.BLOCK_AXES, None))
    block_flat, flat_in = to_block(flat, block, spec.grid)
    block_nearest, nearest_in = to_block(nearest, block, spec.grid)
    # Terms and marks outside a particle's block are beyond its reach: dropped.
    ratio = measurement.stack_ratio(block_flat, jnp.where(flat_in, value, 0.0), shape)  # eq. 3
    new, loglik = jax.vmap(_weigh_and_update,
                           in_axes=(0, 0, 0, 0, None, None, None, update_window.BLOCK_AXES,
                                    None))(
        poses, logodds, ratio, jnp.where(nearest_in, block_nearest, -1), scan, params, spec,
        block, weigh)
    return update_window.write_maps(logodds, new, block), loglik


def _weigh_only(pose, logodds, scan: Scan, params: Params, spec: FilterSpec):
    """The weight of one particle against its fixed map (``spec.update_map`` False)."""
    depth = jnp.zeros((spec.sensor.n_vis_bins,), jnp.float32)
    if spec.likelihood != "rfs" and spec.likelihood_vis_sigmas is not None:
        opaque = logodds > params.opaque_logodds
        depth = raycast.widen_depth(
            raycast.depth_buffer(pose[:2], opaque, spec.grid, spec.sensor), spec.footprint_bins)
    return measurement.log_likelihood(pose, logodds, depth, scan, params, spec)


def _bilinear_loglik(logodds, scan: Scan, params: Params, spec: FilterSpec, stride: int,
                     scale: float):
    """The GMapping proposal's eq. 4 on every ``stride``-th return, times ``scale``:
    ``(pose -> value, pose -> (value, gradient, Hessian))``."""
    terms = refine.bilinear_terms(logodds, scan, params, spec, stride=stride)
    derivatives = refine.bilinear_derivatives(logodds, scan, params, spec, stride=stride)
    return (lambda p: scale * jnp.sum(terms(p))), (lambda p: tuple(scale * x
                                                                   for x in derivatives(p)))


def particle_step(pose, logodds, normals, control, scan: Scan, params: Params,
                  spec: FilterSpec):
    """One particle's move, weight and map update (the single-item form; tests use it).

    Args:
        pose: ``(3,)`` previous pose.
        logodds: ``(H, W)`` prior map.
        normals: ``(D,)`` standard normals driving the motion noise
            (``D = motion.noise_dim(spec.motion_model)``).
        control: ``(2,)`` (``(3,)`` for the odometry model).
        scan: ``(M,)`` padded scan.
        params, spec: model.

    Returns:
        ``(pose (3,), logodds (H, W), loglik ())``.
    """
    new_pose = motion.move(pose, control, params.motion_noise, normals, spec.motion_model)
    flat, value, nearest = measurement.ratio_stencil(new_pose, scan, params, spec)
    ratio = measurement.scatter_ratio(flat, value, spec.grid.n_cells).reshape(spec.grid.shape)
    new_map, loglik = _weigh_and_update(new_pose, logodds, ratio, nearest, scan, params, spec)
    return new_pose, new_map, loglik


def step(key, state: FilterState, control, scan: Scan, params: Params, spec: FilterSpec):
    """One filter step over all particles.

    Args:
        key: PRNG key (split into motion and resampling subkeys).
        state: the particle set.
        control: the control ``u_k``: ``(2,)`` commanded ``(d, dphi)``, or ``(3,)`` an
            odometry increment with ``spec.motion_model == "odometry"``.
        scan: ``(M,)`` padded scan ``Z_k``.
        params: traced model parameters.
        spec: static filter spec.

    Returns:
        ``(state, info)``.
    """
    motion.check_control(control, spec.motion_model)
    key_motion, key_resample = jax.random.split(key)
    s = spec.n_particles
    normals = jax.random.normal(key_motion, (s, motion.noise_dim(spec.motion_model)),
                                jnp.float32)
    if spec.proposal in ("gmapping", "gmapping-is"):
        draw = jax.random.normal(jax.random.fold_in(key_motion, 1), normals.shape, jnp.float32)

        def one(pose, logodds, start, n):
            loglik, derivatives = _bilinear_loglik(logodds, scan, params, spec,
                                                   spec.weight_stride, 1.0)
            search = search_derivatives = None
            k = spec.proposal_search_stride
            if k > 1:  # the Newton search on every k-th of the fit's returns
                search, search_derivatives = _bilinear_loglik(
                    logodds, scan, params, spec, k * spec.weight_stride, float(k))
            return gmapping_proposal(pose, start, n, control, loglik, params, spec,
                                     loglik_derivatives=derivatives, search_loglik=search,
                                     search_loglik_derivatives=search_derivatives)

        poses, log_eta = jax.vmap(one)(state.poses, state.logodds, normals, draw)
        poses, log_eta = jax.lax.stop_gradient((poses, log_eta))
        logodds = state.logodds
        if spec.update_map:
            logodds, _ = _update_maps(poses, state.logodds, scan, params, spec, weigh=False)
        return _reweigh_and_resample(key_resample, state.log_weights, poses, logodds, log_eta,
                                     log_eta, params, spec)
    poses = jax.vmap(motion.move, in_axes=(0, None, None, 0, None))(
        state.poses, control, params.motion_noise, normals, spec.motion_model)
    if spec.refine_steps > 0:
        climb = refine_pose_bhhh if spec.refine_method == "bhhh" else refine_pose
        refined = jax.vmap(climb, in_axes=(0, 0, None, None, None))(
            poses, state.logodds, scan, params, spec)
        # Straight-through: the forward pass takes the refined poses, the gradient sees the
        # refinement as a fixed shift of the sampled ones (differentiating the Newton steps
        # themselves, eigen-decomposition and step choice included, gave non-finite values).
        # (``poses - stop_gradient(poses)`` is exactly 0, so the values are the refined ones.)
        poses = jax.lax.stop_gradient(refined) + (poses - jax.lax.stop_gradient(poses))
    if not spec.update_map:
        loglik = jax.vmap(_weigh_only, in_axes=(0, 0, None, None, None))(
            poses, state.logodds, scan, params, spec)
        return _reweigh_and_resample(key_resample, state.log_weights, poses, state.logodds,
                                     loglik, measurement.tempered(loglik, params), params, spec)
    logodds, loglik = _update_maps(poses, state.logodds, scan, params, spec, weigh=True)
    return _reweigh_and_resample(key_resample, state.log_weights, poses, logodds, loglik,
                                 measurement.tempered(loglik, params), params, spec)


def _reweigh_and_resample(key_resample, log_weights, poses, logodds, loglik, increment,
                          params: Params, spec: FilterSpec):
    """Step 6: new normalised weights, and systematic resampling when the ESS is low.

    ``loglik`` is reported in :class:`StepInfo`; ``increment`` is added to the log weights.
    """
    s = spec.n_particles
    if spec.islands > 1:
        log_w, poses, logodds, n_unique, ess, resampled, log_marginal = (
            islands.reweigh_and_resample(key_resample, log_weights, poses, logodds, increment,
                                         params, spec))
        return _finish(log_w, poses, logodds, loglik, ess, resampled, log_marginal, n_unique)
    log_w, log_marginal = resampling.normalise(log_weights + increment)
    ess = resampling.effective_sample_size(log_w)
    threshold = params.resample_threshold
    do_resample = (ess < threshold * s) | (threshold >= 1.0)

    def resample(args):
        lw, p, m, _ = args
        idx = resampling.systematic(key_resample, jnp.exp(lw), s)
        a = lw[idx]
        n_unique = resampling.distinct(idx)
        return (a - jax.lax.stop_gradient(a) - math.log(s), p[idx],
                resampling.take_particles(m, idx), n_unique)

    log_w, poses, logodds, n_unique = jax.lax.cond(
        do_resample, resample, lambda args: args, (log_w, poses, logodds, jnp.int32(s)))
    return _finish(log_w, poses, logodds, loglik, ess, do_resample, log_marginal, n_unique)


def _finish(log_w, poses, logodds, loglik, ess, resampled, log_marginal, n_unique):
    """The new state and the step's :class:`StepInfo` (the pose moments of the new set)."""
    mean, cov = pose_moments(jax.lax.stop_gradient(poses), jax.lax.stop_gradient(log_w))
    info = StepInfo(ess=ess, resampled=resampled, log_marginal=log_marginal,
                    log_likelihoods=loglik, unique_ancestors=n_unique, pose_mean=mean,
                    pose_cov=cov)
    return FilterState(log_w, poses, logodds), info


class Filter(NamedTuple):
    """A filter for one spec, as :func:`make_filter` builds it (optax's ``init``/``update`` pair).

    Attributes:
        init: ``init(pose=None) -> FilterState``, :func:`init_state` for the spec.
        step: ``step(key, state, control, scan, params) -> (FilterState, StepInfo)``, the
            compiled :func:`step` for the spec (a ``jax.jit`` function: ``step._cache_size()``
            counts its compilations). ``key`` typed or raw: a typed key is unwrapped inside the
            compiled function (:func:`jaxslam.runtime.as_raw_key`), which runs as fast as raw
            key data and gives the same random numbers (the two kinds are two argument types:
            one compilation each).
    """

    init: Callable
    step: Callable


def make_filter(spec: FilterSpec, donate: bool = True, retain_memory: bool = True) -> Filter:
    """Build the :class:`Filter` ``(init, step)`` of a spec, with ``step`` jitted once.

    Args:
        spec: static filter spec.
        donate: donate the state's buffers to the step (the grids are reused in place).
        retain_memory: apply :func:`jaxslam.runtime.retain_freed_memory` (process-wide), so
            that the step's large temporaries are not page-faulted in afresh on every call.

    Returns:
        ``Filter(init, step)``; ``init, step = make_filter(spec)`` unpacks it.
    """

    if retain_memory:
        runtime.retain_freed_memory()

    def _init(pose=None):
        return init_state(spec, pose)

    def _step(key, state, control, scan, params):
        return step(runtime.as_raw_key(key), state, control, scan, params, spec)

    return Filter(init=_init, step=jax.jit(_step, donate_argnums=(1,) if donate else ()))


def pose_estimate(state: FilterState):
    """Weighted mean position and circular mean heading, ``(3,)``."""
    return moments.mean_pose(state.poses, state.log_weights)


def acting_pose_estimate(state: FilterState, spec: FilterSpec):
    """The pose estimate of the island a robot acts on (:func:`lead_island`), ``(3,)``; the
    whole set's :func:`pose_estimate` with one island."""
    return pose_estimate(island_view(state, spec, lead_island(state, spec)))


def map_estimate(state: FilterState, spec: FilterSpec, weighted: bool | None = None):
    """The map estimate ``r_hat``: the particles' average occupancy (the note), ``(H, W)``.

    Args:
        state: particles.
        spec: provides the default (``spec.map_estimate``).
        weighted: override: weight the average by the particle weights.
    """
    use_w = (spec.map_estimate == "weighted") if weighted is None else weighted
    s = state.logodds.shape[0]
    if use_w:
        w = jnp.exp(state.log_weights - jax.scipy.special.logsumexp(state.log_weights))
    else:
        w = jnp.full((s,), 1.0 / s, state.logodds.dtype)

    # A loop over the particles accumulating one grid: XLA's reduction over the leading
    # (particle) axis of the (S, H, W) stack ran 12x slower on the CPU (18 ms against 1.5 ms
    # at the note's settings), and a dot materialises every particle's occupancy first.
    def add(i, acc):
        return acc + w[i] * grid_ops.occupancy(state.logodds[i])

    return jax.lax.fori_loop(0, s, add, jnp.zeros(state.logodds.shape[1:], w.dtype))


def run(key, state: FilterState, controls, scans: Scan, params: Params, spec: FilterSpec,
        acting: bool = False):
    """Replay a whole log offline as one ``lax.scan``.

    Args:
        key: PRNG key (one subkey per step).
        state: initial particles.
        controls: ``(T, 2)``.
        scans: :class:`Scan` of ``(T, M)`` arrays.
        params, spec: model.
        acting: also the estimate of the island a robot would act on (static).

    Returns:
        ``(final_state, infos, pose_estimates)``: a :class:`StepInfo` of ``(T, ...)``
        arrays and the ``(T, 3)`` pose estimate of the whole set after each step; with
        ``acting``, ``pose_estimates`` is the pair ``(whole set's, acting island's)``
        (:func:`acting_pose_estimate`).
    """
    keys = jax.random.split(key, controls.shape[0])

    def _step(st, xs):
        k, u, z = xs
        st, info = step(k, st, u, z, params, spec)
        est = pose_estimate(st)
        return st, (info, (est, acting_pose_estimate(st, spec)) if acting else est)

    final, (infos, est) = jax.lax.scan(_step, state, (keys, controls, scans))
    return final, infos, est
