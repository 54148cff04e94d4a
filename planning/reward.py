"""The Renyi-divergence reward of candidate paths (note eq. 5-7; ``docs/model.md``, "Reward"):
one jitted, batched function (:func:`make_reward`) that the planner feeds every candidate's
controls.

One file, over 400 lines, because it is the one jitted reward function and the pieces it traces;
the equations' mathematics is in :mod:`planning.divergence` and :mod:`planning.joint_reward`,
and a third of this file is documentation.

For one step with control ``u``, every particle ``i`` is moved through the motion model to
``theta_i``; ``J`` hypothetical scans ``Z^j`` are drawn from the predictive density (a particle
picked by weight, its map ray-cast, :mod:`planning.hypothetical`); eq. 4 gives
``l_ij = log f(Z^j | theta_i, r_i)`` for every particle and draw, and the divergence between
the weights before and after (eq. 6-7) is :mod:`planning.divergence`'s.

Where each equation is: eq. 4 (the likelihood of a draw under a particle) is
:func:`jaxslam.measurement.log_likelihood` (a private fast form of the nearest-cell case,
:func:`_log_likelihood_fast`, built from the same pieces, serves the inner loop); eq. 7 and
``D_alpha`` per draw, :func:`planning.divergence.divergence_per_draw`; eq. 6,
:func:`planning.divergence.step_reward_from_draws` and :func:`planning.divergence.divergence`;
eq. 5 over a path, :func:`planning.divergence.path_reward`; the joint (pose-and-map) form,
with eq. 3 inside it, :mod:`planning.joint_reward`. The settings and the schedule of evaluated
steps are :mod:`planning.reward_settings`.

Likelihood inside gamma (:class:`~planning.reward_settings.RewardSettings` ``likelihood=``):
``"eq7"`` (default), as printed, so that if all particles agree the reward is 0; ``"joint"``,
the exact divergence over pose and map (:mod:`planning.joint_reward`). Under ``"eq7"`` the
likelihood is eq. 4 tempered as the filter's weights are, ``l_ij / T`` with
``T = params.likelihood_temperature`` (1: the note's): the posterior the reward predicts is the
one the filter will hold. Untempered while the filter tempers by 15, eq. 7 saturated at
``log S`` on every decision and alpha changed no mission (``docs/decisions.md``). The joint form
is not tempered (its cells' Bernoulli marginals have no tempered counterpart in the filter).

Prediction to a path's steps (:class:`~planning.reward_settings.RewardSettings`
``prediction=``): the note approximates a path's reward by single-step rewards (end of its
section 3.2). Read literally (``"open_loop"``, default), the particles reach step ``k`` through
every control's motion noise with no scan in between, so at a long path's later steps they
are spread as dead reckoning would spread them, and a scan that sees mapped walls tells them
apart completely: ``D_alpha = -log w`` of the drawing particle, ``log S`` after a resampling,
whatever alpha is. ``"one_step"`` moves each particle noise-free through the controls before
``k`` and draws only control ``k``'s noise: the present spread carried along the path plus
one step's noise, which is what the filter will hold at step ``k`` once every step before it
has had its scan. Its measured effect is in ``docs/decisions.md`` ("Reward and planner").

Visibility inside the reward follows the filter's eq. 4 (:func:`jaxslam.measurement.log_likelihood`):
by default (``FilterSpec.likelihood_vis_sigmas = None``) eq. 4 has no occlusion test, ``d_n = P_d``
within ``R_max``, and no depth buffer is cast at all. With an occlusion test, and for the
``joint`` form's visible cells (with the update's slack ``update_vis_slack``), a polar depth
buffer of each particle's *prior* map at its predicted pose (opaque: log-odds above
``params.opaque_logodds``, widened by the beam footprint) is cast once per (step, particle)
and shared by all draws, with its own, coarser resolution (:class:`RewardSettings`
``vis_bins``, ``vis_ray_step``). The scan-dependent opacity of the filter
(``FilterSpec.opaque_from_scan``) is not applied to hypothetical scans.

Randomness (common random numbers): the motion normals ``(L, S, 2)``, the particle picked for
each draw, and the scans' noise ``(E, J)`` (indexed by evaluated-step slot) are drawn once per
call and shared by every candidate, so differences between candidates are not sampling noise
(``common_random_numbers=False`` draws them per candidate, for comparison). The particles are
first put in a canonical order (by weight, pose and a fingerprint of the map) before the
random numbers are attached to them, so the reward is a function of the particle *set*: it
does not change when the particles are permuted.

Compilation. ``make_reward(spec, settings)`` returns a :class:`Reward` and jits once; ``controls (K, L, 2)``/``mask (K, L)`` of
fixed padded shapes and traced :class:`jaxslam.spec.Params` (``alpha`` included) never recompile:
a sweep over ``alpha`` is one ``vmap`` of the returned function.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from jaxslam import measurement, motion, raycast, runtime
from jaxslam.filter import FilterState
from jaxslam.se2 import atan2
from jaxslam.spec import FilterSpec, Params, validate_params
from planning import hypothetical
from planning.divergence import (
    divergence_per_draw,
    draw_terms,
    path_reward,
    step_reward_from_draws,
)
from planning.joint_reward import joint_cell_tables, joint_divergence_per_draw
from planning.reward_settings import RewardSettings, eval_schedule, footprint_bins, reward_spec

__all__ = [
    "Randomness",
    "Reward",
    "canonical_order",
    "draw_randomness",
    "make_reward",
    "reward_from_randomness",
    "select",
]


class Randomness(NamedTuple):
    """Every random input of one reward call (leading ``K`` axis: per candidate; under common
    random numbers all ``K`` slices are equal).

    Attributes:
        motion_normals: standard normals of the motion noise.   shape=(K, L, S, 2)
        pick: uniforms choosing the particle of each draw.        shape=(K, E, J)
        noise: :class:`planning.hypothetical.ScanNoise` with leading ``(K, E, J)``.
    """

    motion_normals: jax.Array
    pick: jax.Array
    noise: hypothetical.ScanNoise


def draw_randomness(key, spec: FilterSpec, settings: RewardSettings, params: Params,
                    n_candidates: int, n_steps: int) -> Randomness:
    """Draw the random inputs for ``K = n_candidates`` candidates of ``L = n_steps`` controls."""
    k_motion, k_pick, k_noise = jax.random.split(key, 3)
    s = spec.n_particles
    e, j = settings.max_eval_steps, settings.n_draws
    kk = 1 if settings.common_random_numbers else n_candidates
    normals = jax.random.normal(k_motion, (kk, n_steps, s, 2), jnp.float32)
    pick = jax.random.uniform(k_pick, (kk, e, j), jnp.float32)
    keys = jax.random.split(k_noise, kk * e * j)
    noise = jax.vmap(lambda k: hypothetical.draw_noise(k, spec.sensor, params))(keys)
    noise = jax.tree.map(lambda a: a.reshape((kk, e, j) + a.shape[1:]), noise)
    rnd = Randomness(normals, pick, noise)
    if kk != n_candidates:
        rnd = jax.tree.map(lambda a: jnp.broadcast_to(a, (n_candidates,) + a.shape[1:]), rnd)
    return rnd


def canonical_order(state: FilterState):
    """A permutation that sorts the particles by (log weight, pose, map fingerprint), ``(S,)``.

    The fingerprint is the map's log-odds summed against fixed pseudo-random cell weights, so
    particles with equal weights and poses but different maps are told apart.
    """
    s, h, w = state.logodds.shape
    cw = hypothetical.bits_to_uniform(
        hypothetical.hash_bits(jnp.uint32(0x5EED), jnp.arange(h * w, dtype=jnp.int32)))
    fp = state.logodds.reshape(s, -1) @ (cw - 0.5)
    keys = (fp, state.poses[:, 2], state.poses[:, 1], state.poses[:, 0], state.log_weights)
    return jnp.lexsort(keys)


def _depth_buffer_fast(position, opaque_flat, base, vspec: FilterSpec):
    """Depth buffer of one particle's map in a flattened ``(S*H*W,)`` stack (map at ``base``).

    The quantity of :func:`jaxslam.raycast.depth_buffer` (the range of the centre of the first
    opaque cell met by each bin's ray), found as the first opaque *sample* along the ray and
    one range computation for it instead of a range per sample. It can differ from the
    library's (which takes the least centre range over all opaque samples) when a later sample
    meets a cell whose centre is nearer, at most by a fraction of a cell.
    """
    grid, sensor = vspec.grid, vspec.sensor
    dirs = jnp.asarray(raycast.bin_directions(sensor.n_vis_bins), dtype=jnp.float32)
    n_samp = raycast.n_ray_samples(grid, sensor)
    first, cell = hypothetical.first_hit_samples(
        position, dirs[:, 0], dirs[:, 1], n_samp, sensor.ray_step * grid.resolution, grid,
        lambda flat, row, col, inside: inside & (opaque_flat[base + flat] > 0))
    dx, dy = grid.cell_offset(*grid.unflatten(cell), position[0], position[1])
    return jnp.where(first < n_samp, jnp.sqrt(dx * dx + dy * dy), 1e6)


def _scan_terms(scan, params: Params, spec: FilterSpec):
    """Per-return quantities of a scan shared by all particles: ``(cos b, sin b, log lambda c)``."""
    return (jnp.cos(scan.bearings), jnp.sin(scan.bearings),
            measurement.log_clutter(scan.ranges, params, spec.sensor))


def _log_likelihood_fast(pose, trig, occupancy_flat, base, depth, scan, pre, params: Params,
                         vspec: FilterSpec):
    """Eq. 4 (nearest cell): :func:`jaxslam.measurement.log_likelihood` up to float32 rounding.

    A private form for the reward's inner loop (S x J x E x K evaluations). It shares the
    library's pieces (the cell of a return and its centre, :class:`~jaxslam.spec.GridSpec`;
    ``d_n``, :func:`jaxslam.measurement.likelihood_visibility`; ``log g`` from the residuals,
    :func:`jaxslam.measurement.log_gauss`; ``log lambda c``) and differs in three cheaper
    arrangements of the same arithmetic: the maps' occupancy probabilities ``sigmoid(l)`` come
    computed once per reward call (``occupancy_flat``), not once per (particle, draw, return)
    (the same float32 values: 0.16 M cells per map against 1.96 M terms per candidate); the
    heading's sine and cosine are combined with the
    returns' (``pre``, shared by all particles) instead of a ``cos``/``sin`` per (particle,
    return); the bearing difference is the ``atan2`` of the cross and dot products of the
    return's and the cell's directions (no wrap); eq. 4's bracket is
    ``lambda c (1 + d r expm1(log g - log lambda c))``. It stays separate because replacing
    it by the library's function changes the rewards in their last float32 digits (relative
    1e-5, ``tests/planning/test_reward.py``) and with them the missions' tie-breaks, and costs
    more per evaluation.

    Args:
        pose: ``(3,)``; trig: ``(cos, sin)`` of its heading; occupancy_flat: ``(S*H*W,)``
        the stacked maps' ``sigmoid(log-odds)``, this one at ``base``;
        depth: ``(N,)``; scan: ``(M,)``; pre: :func:`_scan_terms` of the scan.
    """
    grid = vspec.grid
    cb, sb, lc = pre
    cp, sp = trig
    ux = cp * cb - sp * sb
    uy = sp * cb + cp * sb
    ex = pose[0] + scan.ranges * ux
    ey = pose[1] + scan.ranges * uy
    row, col = grid.cell_of(ex, ey)
    inside = grid.contains(row, col)
    flat = grid.flat_index(jnp.clip(row, 0, grid.height - 1), jnp.clip(col, 0, grid.width - 1))
    r = occupancy_flat[base + flat]
    dx, dy = grid.cell_offset(row, col, pose[0], pose[1])
    rho = jnp.sqrt(dx * dx + dy * dy)
    vis = measurement.likelihood_visibility(dx, dy, depth, params, vspec)
    eb = atan2(dx * uy - dy * ux, dx * ux + dy * uy) / params.sigma_b
    er = (scan.ranges - rho) / params.sigma_r
    lg = measurement.log_gauss(er, eb, params)
    dr = jnp.where(vis & inside, params.p_d, 0.0) * r
    term = lc + jnp.log1p(dr * jnp.expm1(jnp.minimum(lg - lc, 80.0)))
    return jnp.sum(jnp.where(scan.mask, term, 0.0))


def _predict_path(poses0, controls, mask, normals, motion_noise):
    """Particle poses after each control of one path, ``(L, S, 3)`` (masked steps stay put)."""

    def body(poses, xs):
        u, m, nrm = xs
        moved = jax.vmap(motion.sample_from_normals, in_axes=(0, None, None, 0))(
            poses, u, motion_noise, nrm)
        poses = jnp.where(m, moved, poses)
        return poses, poses

    _, out = jax.lax.scan(body, poses0, (controls, mask, normals))
    return out


def _predict_eval_steps(poses0, controls, mask, steps, normals, motion_noise, prediction):
    """Particle poses at the evaluated steps ``steps (E,)`` of one path, ``(E, S, 3)``
    (:class:`RewardSettings` ``prediction``).

    ``"open_loop"``: every control's motion noise is drawn (``normals (L, S, 2)``), as dead
    reckoning from the decision would spread the particles. ``"one_step"``: the controls before
    step ``k`` are applied noise-free and only control ``k`` draws its noise (``normals[k]``),
    the spread the filter holds at step ``k`` when each step before it has had its scan.
    """
    if prediction == "open_loop":
        return _predict_path(poses0, controls, mask, normals, motion_noise)[steps]
    mean_path = _predict_path(poses0, controls, mask, jnp.zeros_like(normals), motion_noise)
    before = jnp.concatenate([poses0[None], mean_path], axis=0)[steps]  # pose before step k
    move = jax.vmap(motion.sample_from_normals, in_axes=(0, None, None, 0))
    return jax.vmap(move, in_axes=(0, 0, None, 0))(before, controls[steps], motion_noise,
                                                   normals[steps])


def _step_reward(poses, log_w, logodds, occupancy_flat, thr_flat, opaque_flat, chosen, noise,
                 params: Params, spec: FilterSpec, settings: RewardSettings, tables=None,
                 with_draws=False):
    """The eq. 6 reward of one evaluated step (a scalar): draw the ``J`` scans, score them.
    With ``with_draws`` (static), ``(reward, terms (J,))``: eq. 6's per-draw terms
    (:func:`planning.divergence.draw_terms`), whose mean is the reward.

    Args:
        poses: ``(S, 3)`` predicted poses; log_w ``(S,)``; logodds ``(S, H, W)``;
        occupancy_flat: ``(S*H*W,)`` eq. 4's occupancy (``sigmoid(logodds)``, or
            :func:`jaxslam.measurement.likelihood_occupancy`), computed once per reward call;
        thr_flat: ``(S*H*W,)`` occupancy thresholds; opaque_flat: ``(S*H*W,)`` uint8;
        chosen: ``(J,)`` particle of each draw; noise: ScanNoise with leading ``(J,)``;
        tables: for the joint form, :func:`joint_cell_tables` of ``logodds``.
    """
    vspec = reward_spec(spec, settings)
    bases = jnp.arange(spec.n_particles, dtype=jnp.int32) * spec.grid.n_cells
    if vspec.likelihood_vis_sigmas is None and settings.likelihood == "eq7":
        depth = jnp.zeros((spec.n_particles, 1), jnp.float32)  # eq. 4 without occlusion
    else:
        depth = jax.vmap(_depth_buffer_fast, in_axes=(0, None, 0, None))(
            poses[:, :2], opaque_flat, bases, vspec)  # (S, N)
        depth = jax.vmap(raycast.widen_depth, in_axes=(0, None))(
            depth, footprint_bins(spec, settings))
    scans = jax.vmap(hypothetical.draw_scan_in_stack,
                     in_axes=(0, None, 0, 0, None, None, None))(
        poses[chosen], thr_flat, chosen, noise, params, spec, settings.scan_ray_step)
    if settings.likelihood == "joint":
        d, lam1 = joint_divergence_per_draw(poses, log_w, logodds, depth, scans, tables, params,
                                            vspec, settings.joint_base)
        return _step_output(d, lam1, settings.estimator, with_draws)  # eq. 6
    # Eq. 4 of every draw under every particle, (S, J).
    if spec.likelihood == "nearest":
        # Loops, so that their outputs are materialised: fused into eq. 4's per-return loop,
        # XLA computed these sines and cosines again for every (particle, draw, return)
        # (docs/jax-cpu-notes.md).
        trig = jax.lax.map(lambda h: (jnp.cos(h), jnp.sin(h)), poses[:, 2])
        pre = jax.lax.map(lambda sc: _scan_terms(sc, params, spec), scans)
        per_draw = jax.vmap(_log_likelihood_fast,
                            in_axes=(None, None, None, None, None, 0, 0, None, None))
        log_lik = jax.vmap(per_draw, in_axes=(0, 0, None, 0, 0, None, None, None, None))(
            poses, trig, occupancy_flat, bases, depth, scans, pre, params, vspec)  # (S, J)
    else:  # the library's eq. 4 (bilinear), vmapped
        depth_l = depth if depth.shape[-1] == vspec.sensor.n_vis_bins else jnp.full(
            (spec.n_particles, vspec.sensor.n_vis_bins), 1e6, jnp.float32)
        per_draw = jax.vmap(measurement.log_likelihood, in_axes=(None, None, None, 0, None, None))
        log_lik = jax.vmap(per_draw, in_axes=(0, 0, 0, None, None, None))(
            poses, logodds, depth_l, scans, params, vspec)
    # The posterior of eq. 7 is the filter's: its weights take eq. 4 tempered, so these do too.
    log_lik = measurement.tempered(log_lik, params)
    d, lam = divergence_per_draw(log_lik, log_w, params.alpha)  # eq. 7
    return _step_output(d, lam, settings.estimator, with_draws)  # eq. 6


def _step_output(d, log_gamma1, estimator: str, with_draws: bool):
    """Eq. 6 from the draws' divergences: the step reward, and with ``with_draws`` its
    per-draw terms too."""
    reward = step_reward_from_draws(d, log_gamma1, estimator)
    return (reward, draw_terms(d, log_gamma1, estimator)) if with_draws else reward


def reward_from_randomness(rnd: Randomness, state: FilterState, controls, mask, params: Params,
                           spec: FilterSpec, settings: RewardSettings, with_draws: bool = False):
    """Rewards ``(K,)`` of the candidates for given random inputs (the traced core); with
    ``with_draws`` (static), ``(rewards (K,), draws (K, J))``, ``draws[k, j]`` candidate
    ``k``'s path reward from draw ``j``'s terms alone (their mean over ``j`` is the reward).

    Args:
        rnd: from :func:`draw_randomness` (leading K).
        state: the particles (any order; they are put in canonical order first).
        controls: ``(K, L, 2)`` float32.
        mask: ``(K, L)`` bool, real controls first.
        params: traced parameters (``alpha`` included).
        spec, settings: static.
    """
    order = canonical_order(state)
    rank = jnp.argsort(order)
    log_w = state.log_weights - logsumexp(state.log_weights)
    w_sorted = jnp.exp(log_w[order])
    cdf = jnp.cumsum(w_sorted)
    cdf = cdf / cdf[-1]
    # eq. 4's occupancy per cell, once per call (not per particle, draw and return), and the
    # hypothetical scans' thresholds from it
    occupancy_flat = jax.nn.sigmoid(state.logodds).reshape(-1)
    thr_flat = hypothetical.thresholds_from_occupancy(occupancy_flat)
    if spec.likelihood_occupancy != "map":  # eq. 4 scores on another occupancy than r
        occupancy_flat = measurement.likelihood_occupancy(state.logodds, spec).reshape(-1)
    opaque_flat = (state.logodds > params.opaque_logodds).astype(jnp.uint8).reshape(-1)
    steps, weights = eval_schedule(mask, settings)
    s = spec.n_particles
    tables = (joint_cell_tables(state.logodds, params, params.alpha - 1.0)
              if settings.likelihood == "joint" else None)

    def zeros(_=None):  # the output of a skipped step or candidate
        z = jnp.zeros((), jnp.float32)
        return (z, jnp.zeros((settings.n_draws,), jnp.float32)) if with_draws else z

    def one_candidate(xs):
        u, m, st, wt, normals, pick, noise = xs

        def evaluate(_):
            poses_eval = _predict_eval_steps(state.poses, u, m, st, normals[:, rank],
                                             params.motion_noise, settings.prediction)
            chosen = order[jnp.minimum(jnp.searchsorted(cdf, pick, side="right"), s - 1)]
            if settings.likelihood == "eq7":
                def step(pe, ch, nz):
                    return _step_reward(pe, log_w, state.logodds, occupancy_flat, thr_flat,
                                        opaque_flat, ch, nz, params, spec, settings,
                                        with_draws=with_draws)

                per_step = jax.vmap(step)(poses_eval, chosen, noise)  # (E,)
            else:
                # One evaluated step at a time (the joint form's loop carries a grid-sized
                # buffer, which a vmap over steps would multiply), skipping unused slots.
                def one_step(xs):
                    pe, ch, nz, w = xs
                    return jax.lax.cond(
                        w > 0,
                        lambda _: _step_reward(pe, log_w, state.logodds, occupancy_flat,
                                               thr_flat, opaque_flat, ch, nz, params, spec,
                                               settings, tables, with_draws),
                        zeros, None)

                per_step = jax.lax.map(one_step, (poses_eval, chosen, noise, wt))  # (E,)
            if not with_draws:
                return path_reward(per_step, wt)
            rewards, terms = per_step  # (E,), (E, J)
            return path_reward(rewards, wt), jnp.sum(wt[:, None] * terms, axis=0)

        # A padding slot (no control) has no evaluated step and reward 0; with candidates
        # evaluated one at a time the cond skips its work (batched, it becomes a select).
        return jax.lax.cond(jnp.any(m), evaluate, zeros, None)

    return jax.lax.map(one_candidate,
                       (controls, mask, steps, weights, rnd.motion_normals, rnd.pick, rnd.noise),
                       batch_size=settings.candidate_batch if settings.candidate_batch > 1 else None)


def _check_inputs(state: FilterState, controls, mask, params: Params, spec: FilterSpec):
    """Host-side checks of concrete inputs; traced ones are skipped."""
    concrete = not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(
        (state, controls, mask, params)))
    s = spec.n_particles
    h, w = spec.grid.shape
    if tuple(state.poses.shape) != (s, 3) or tuple(state.log_weights.shape) != (s,) or \
            tuple(state.logodds.shape) != (s, h, w):
        raise ValueError(f"state must hold {s} particles on a {h} x {w} grid, got poses "
                         f"{tuple(state.poses.shape)}, log_weights {tuple(state.log_weights.shape)},"
                         f" logodds {tuple(state.logodds.shape)}")
    if len(controls.shape) != 3 or controls.shape[-1] != 2:
        raise ValueError(f"controls must have shape (K, L, 2), got {tuple(controls.shape)}")
    if tuple(mask.shape) != tuple(controls.shape[:2]):
        raise ValueError(f"mask must have shape {tuple(controls.shape[:2])} (K, L), "
                         f"got {tuple(mask.shape)}")
    if not concrete:
        return
    a = np.asarray(params.alpha, dtype=np.float64)
    if a.shape != () or not np.isfinite(a) or a < 0:
        raise ValueError(f"parameter alpha must be a finite scalar >= 0, got {a}")
    validate_params(params)
    m = np.asarray(mask, dtype=bool)
    if np.any(m[:, 1:] & ~m[:, :-1]):
        bad = int(np.nonzero(np.any(m[:, 1:] & ~m[:, :-1], axis=1))[0][0])
        raise ValueError(f"mask row {bad} has a real control after padding; real controls "
                         f"must come first")
    if not np.all(np.isfinite(np.asarray(controls))):
        raise ValueError("controls must be finite")


class Reward(NamedTuple):
    """The reward of candidate paths for one (spec, settings), as :func:`make_reward` builds it.

    Calling it calls ``evaluate``: ``reward(key, state, controls, mask, params)``.

    Attributes:
        evaluate: ``(key, state, controls, mask, params) -> rewards (K,)`` float32: ``key`` a
            PRNG key, ``state`` a :class:`jaxslam.filter.FilterState`, ``controls (K, L, 2)``,
            ``mask (K, L)`` bool (real controls first), ``params`` with ``alpha >= 0``.
            Concrete inputs are checked on the host (a clear ``ValueError``). Candidates
            without a real control get 0.
        jitted: the compiled core, same arguments, no checks (``vmap`` it, e.g. over
            ``params.alpha``; ``jitted._cache_size()`` counts its compilations).
        trace_count: ``() -> int``, how many times the core was traced.
        spec: the filter spec it was built for.
        settings: its :class:`RewardSettings`.
        evaluate_draws: the same arguments and checks ``-> (rewards (K,), draws (K, J))``:
            also each candidate's path reward from each draw's terms alone (their mean over
            the draws is the reward; :func:`reward_from_randomness`), for the planner's
            Monte Carlo tie test (``RewardSettings.tie_se``). Its own compiled core; its
            rewards equal ``evaluate``'s up to float32 rounding.
    """

    evaluate: Callable
    jitted: Callable
    trace_count: Callable
    spec: FilterSpec
    settings: RewardSettings
    evaluate_draws: Callable | None = None

    def __call__(self, key, state, controls, mask, params):
        return self.evaluate(key, state, controls, mask, params)


def make_reward(spec: FilterSpec, settings: RewardSettings = RewardSettings()) -> Reward:
    """Build the jitted reward of candidate paths (eq. 5-7 over a batch of candidates).

    Args:
        spec: the filter's static spec (grid, sensor, S).
        settings: :class:`RewardSettings`.

    Returns:
        A :class:`Reward`; ``reward(key, state, controls, mask, params) -> (K,)``.
    """
    if not isinstance(spec, FilterSpec):
        raise TypeError(f"spec must be a FilterSpec, got {type(spec).__name__}")
    if not isinstance(settings, RewardSettings):
        raise TypeError(f"settings must be RewardSettings, got {type(settings).__name__}")
    traces = [0]

    def core(key, state, controls, mask, params, with_draws=False):
        traces[0] += 1
        k, n_len = controls.shape[0], controls.shape[1]
        rnd = draw_randomness(runtime.as_raw_key(key), spec, settings, params, k, n_len)
        return reward_from_randomness(rnd, state, controls.astype(jnp.float32),
                                      mask.astype(bool), params, spec, settings, with_draws)

    jitted = jax.jit(core)
    jitted_draws = jax.jit(lambda *a: core(*a, with_draws=True))

    def checked(fn):
        def evaluate(key, state, controls, mask, params):
            state = FilterState(*state)
            controls = jnp.asarray(controls, jnp.float32) if not isinstance(
                controls, jax.core.Tracer) else controls
            mask = jnp.asarray(mask, bool) if not isinstance(mask, jax.core.Tracer) else mask
            _check_inputs(state, controls, mask, params, spec)
            return fn(key, state, controls, mask, params)

        return evaluate

    return Reward(evaluate=checked(jitted), jitted=jitted, trace_count=lambda: traces[0],
                  spec=spec, settings=settings, evaluate_draws=checked(jitted_draws))


def select(rewards, valid) -> int:
    """The index of the highest-reward valid candidate (host side).

    Args:
        rewards: ``(K,)`` from the reward function.
        valid: ``(K,)`` bool, the real candidates.

    Returns:
        int, the first index of the maximum among valid candidates.

    Raises:
        ValueError: no valid candidate, mismatched shapes, or a NaN reward of a valid one.
    """
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    v = np.asarray(valid, dtype=bool).reshape(-1)
    if r.shape != v.shape:
        raise ValueError(f"rewards {r.shape} and valid {v.shape} must have the same shape")
    if not v.any():
        raise ValueError("no valid candidate to select")
    if np.any(np.isnan(r[v])):
        raise ValueError(f"NaN reward for valid candidate(s) {np.nonzero(v & np.isnan(r))[0].tolist()}")
    return int(np.argmax(np.where(v, r, -np.inf)))
