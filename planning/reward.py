"""The Renyi-divergence reward of candidate paths (note eq. 5-7; ``docs/model.md``, "Reward").

For one step with control ``u``, every particle ``i`` is moved through the motion model to
``theta_i``; ``J`` hypothetical scans ``Z^j`` are drawn from the predictive density (a particle
picked by weight, its map ray-cast, :mod:`planning.hypothetical`); eq. 4 gives
``l_ij = log f(Z^j | theta_i, r_i)`` for every particle and draw, and

    log gamma_beta(Z^j) = logsumexp_i(log w_i + beta l_ij)                         (eq. 7)
    D_alpha(Z^j) = (log gamma_alpha(Z^j) - alpha log gamma_1(Z^j)) / (alpha - 1).

The step's reward (eq. 6, :func:`step_reward_from_draws`) is the plain mean
``(1/J) sum_j D_alpha(Z^j)`` (default, ``estimator="mean"``: the draws come from the predictive
density, so this is the consistent estimate), or eq. 6 as printed, ``sum_j v_j D_alpha(Z^j)``
with ``v_j = gamma_1(Z^j) / sum_j' gamma_1(Z^j')`` (``estimator="eq6"``: it counts the
predictive density twice and is biased, see the tests); from a likelihood table both are
:func:`divergence`. A path's reward approximates eq. 5 for the whole path by a weighted sum
of its single-step rewards (the note, end of section 3.2; :func:`path_reward`).

Where each equation is: eq. 4 (the likelihood of a draw under a particle) is
:func:`jaxslam.measurement.log_likelihood` (a private fast form of the nearest-cell case,
:func:`_log_likelihood_fast`, built from the same pieces, serves the inner loop); eq. 7 and
``D_alpha`` per draw, :func:`divergence_per_draw`; eq. 6, :func:`step_reward_from_draws` and
:func:`divergence`; eq. 5 over a path, :func:`path_reward`; eq. 3 inside the joint form,
:func:`jaxslam.measurement.ratio_stencil` and :func:`jaxslam.measurement.scatter_ratio`.

Stable form of ``D_alpha``. With ``pi_i = w_i f_i / gamma_1`` (the posterior weights) and
``x_i = l_i - log gamma_1``, ``gamma_alpha / gamma_1^alpha = sum_i pi_i exp((alpha - 1) x_i)``, so

    D_alpha = log1p(sum_i pi_i expm1(eps x_i)) / eps,     eps = alpha - 1,

which has no cancellation near ``alpha = 1`` and tends to the Kullback-Leibler divergence
``sum_i pi_i x_i = KL(pi || w)`` (the expected information gain) there; for ``|eps| < 1e-5`` the
two-term series ``m1 + eps (m2 - m1^2) / 2`` (moments of ``x`` under ``pi``) is used. Terms whose
``|eps x_i|`` is large are summed as ``exp(log pi_i + eps x_i) - pi_i`` instead, which cannot
overflow. ``D_alpha >= 0`` for every ``alpha >= 0``; ``D_0 = 0``.

Likelihood inside gamma (``likelihood=``):

* ``"eq7"`` (default): as printed; if all particles agree the reward is 0.
* ``"joint"``: the exact divergence over pose *and* map, in which each visible cell's
  Bernoulli is marginalised after raising to ``beta``:
  ``log gamma_beta(Z) = logsumexp_i(log w_i + A_i(beta))``,
  ``A_i(beta) = sum_{n visible} log(1 - r_in + r_in L_in(Z)^beta)``, ``L_in = 1 - d + d S_in``
  (the clutter factor cancels in ``D_alpha``). The same stable form is used with
  ``eps x_i = A_i(alpha) - A_i(1) - eps log gamma_1``, each cell's
  ``log(1 - r + r L^alpha) - log(1 - r + r L)`` written as
  ``log1p(r L expm1(eps log L) / (1 - r + r L))``, and the sum over particles formed as a
  logsumexp where it is far from 1 (:func:`joint_divergence_per_draw`; checked against a
  float64 enumeration of every map of a small grid in the tests). It costs about 7x the
  default per decision (``benchmarks/reward.py``, ``docs/decisions.md``).

Visibility inside the reward follows the filter's eq. 4 (:func:`jaxslam.measurement.log_likelihood`):
by default (``FilterSpec.likelihood_vis_sigmas = None``) eq. 4 has no occlusion test, ``d_n = P_d``
within ``R_max``, and no depth buffer is cast at all. With an occlusion test, and for the
``joint`` form's visible cells (with the update's slack ``update_vis_slack``), a polar depth
buffer of each particle's *prior* map at its predicted pose (opaque: log-odds above
``params.opaque_logodds``, widened by the beam footprint) is cast once per (step, particle)
and shared by all draws, with its own, coarser resolution (:class:`RewardSettings`
``vis_bins``, ``vis_ray_step``). The scan-dependent opacity of the filter
(``FilterSpec.opaque_from_scan``) is not applied to hypothetical scans.

Which steps are evaluated (``eval_every``, ``max_eval_steps``): a path of ``n`` real controls is
evaluated at steps ``n-1, n-1-s, n-1-2s, ...`` (0-based, counted back from the last real step,
which is always evaluated) while they are ``>= 0``, with stride
``s = max(eval_every, ceil(n / max_eval_steps))``, so at most ``E = max_eval_steps`` steps.
With ``step_weights="stride"`` (default) each evaluated step stands for the ``s`` steps before
it (the earliest for the rest), so the path reward estimates the sum over *all* its steps and
paths evaluated with different strides stay comparable; ``"one"`` sums the evaluated steps;
``"mean"`` averages them (the information per step, so a short path is not out-scored by a
long one merely for having more steps to evaluate).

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

import dataclasses
import math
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

__all__ = [
    "STEP_WEIGHTS",
    "Randomness",
    "Reward",
    "RewardSettings",
    "canonical_order",
    "divergence",
    "divergence_from_terms",
    "divergence_per_draw",
    "draw_randomness",
    "eval_schedule",
    "footprint_bins",
    "make_reward",
    "path_reward",
    "reward_from_randomness",
    "reward_spec",
    "select",
    "step_reward_from_draws",
]

_TINY_EPS = 1e-5
_BIG_EXPONENT = 1.0


STEP_WEIGHTS = ("stride", "one", "mean")
"""How a path's evaluated steps make its reward (:class:`RewardSettings` ``step_weights``)."""


@dataclasses.dataclass(frozen=True)
class RewardSettings:
    """Static settings of the reward (shapes and structural options).

    Attributes:
        n_draws: J, hypothetical scans per evaluated step.
        max_eval_steps: E, the most evaluated steps of one path.
        eval_every: the smallest stride between evaluated steps (1 = every step).
        step_weights: ``"stride"`` (each evaluated step counts for the steps it stands for,
            default), ``"one"`` (each evaluated step once) or ``"mean"`` (their average).
        tie_tolerance: the Renyi planner (:func:`planning.planners.make_planner`) counts
            candidates within this fraction of the best reward (of at least 1) as tied and
            takes the shortest exploration path among them.
        estimator: ``"mean"`` (default, the plain mean over draws) or ``"eq6"`` (the note's
            printed eq. 6 with ``gamma_1`` normalised over the draws).
        likelihood: ``"eq7"`` (default, as printed) or ``"joint"`` (pose-and-map divergence).
        joint_base: the joint form's scan-independent part (the visible cells without a
            return, summed over the window within ``R_max``): ``"particle"`` (default) for each
            particle at its own pose in its own map, as the model has it; ``"shared"`` that of
            the highest-weight particle for all of them (one window per step instead of S:
            faster, and exact when the particles agree; it drops the part of the pose
            information that the cells *without* returns carry).
        vis_bins: bearing bins of the reward's depth buffers (the filter uses 1024).
        vis_ray_step: sample spacing of the reward's visibility rays, in cells.
        scan_ray_step: sample spacing of the hypothetical scans' beams, in cells.
        common_random_numbers: the same draws for every candidate (default True).
        candidate_batch: candidates evaluated together inside the ``lax.map`` over candidates
            (more is faster until memory runs out).
    """

    n_draws: int = 10
    max_eval_steps: int = 10
    eval_every: int = 1
    step_weights: str = "stride"  # one of STEP_WEIGHTS
    tie_tolerance: float = 1e-4
    estimator: str = "mean"
    likelihood: str = "eq7"
    joint_base: str = "particle"
    vis_bins: int = 256
    vis_ray_step: float = 1.0
    scan_ray_step: float = 1.0
    common_random_numbers: bool = True
    candidate_batch: int = 1

    def __post_init__(self):
        def bad(name, what):
            raise ValueError(f"RewardSettings.{name} must be {what}, got {getattr(self, name)!r}")

        for name in ("n_draws", "max_eval_steps", "eval_every", "vis_bins", "candidate_batch"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                bad(name, "an integer >= 1")
        if self.step_weights not in STEP_WEIGHTS:
            bad("step_weights", f"one of {', '.join(STEP_WEIGHTS)}")
        if not (math.isfinite(self.tie_tolerance) and 0.0 <= self.tie_tolerance < 1.0):
            bad("tie_tolerance", "in [0, 1)")
        if self.estimator not in ("mean", "eq6"):
            bad("estimator", "'mean' or 'eq6'")
        if self.likelihood not in ("eq7", "joint"):
            bad("likelihood", "'eq7' or 'joint'")
        if self.joint_base not in ("particle", "shared"):
            bad("joint_base", "'particle' or 'shared'")
        for name in ("vis_ray_step", "scan_ray_step"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, "a finite number > 0")


# --------------------------------------------------------------------------------------------
# The estimator math (pure, testable on enumerated likelihood tables)
# --------------------------------------------------------------------------------------------

def divergence_from_terms(log_w, a_one, eps_y, y0, alpha, log_space: bool = False):
    """``D_alpha(Z^j)`` per draw from generic terms (the stable form of the module docstring).

    With ``Lambda_j = logsumexp_i(log w_i + a_one[i, j])`` (``log gamma_1``) and
    ``pi_ij = exp(log w_i + a_one[i, j] - Lambda_j)``:
    ``D_j = log(sum_i pi_ij exp(eps_y[i, j])) / eps`` with ``eps = alpha - 1``, where
    ``eps_y[i, j] = log f_ij^alpha-part - log f_ij - eps Lambda_j`` (eq. 7: ``eps (l_ij - Lambda_j)``),
    and ``y0 = lim eps_y / eps`` at ``alpha = 1`` (used when ``|alpha - 1| < 1e-5``).

    Args:
        log_w: ``(S,)`` log weights (normalised here).
        a_one: ``(S, J)`` ``log f_ij`` (the exponent of ``gamma_1``).
        eps_y: ``(S, J)`` as above.
        y0: ``(S, J)`` as above.
        alpha: scalar, ``>= 0``.
        log_space: also form ``log sum_i pi_ij exp(eps_y[i, j])`` as a logsumexp and use it
            wherever it is not small (``|.| >= 0.5``, no cancellation there). Without it the
            sum is formed in linear space and clipped (``log1p`` floored at ``log 1e-7``, each
            term capped at ``e^80``), which caps ``D`` near ``16 / |eps|`` and ``80 / eps``:
            harmless for eq. 7, whose ``D`` is at most ``log(1 / w_min)``, but the joint form's
            map terms reach hundreds of nats, so it passes ``True``.

    Returns:
        ``(D (J,), log_gamma_1 (J,))``.
    """
    log_w = log_w - logsumexp(log_w)
    lw = log_w[:, None] + a_one
    lam = logsumexp(lw, axis=0)  # (J,)
    log_pi = lw - lam[None, :]
    pi = jnp.exp(log_pi)
    eps = jnp.asarray(alpha, a_one.dtype) - 1.0
    tiny = jnp.abs(eps) < _TINY_EPS
    # sum_i pi_i expm1(eps y_i) without overflow: where |eps y| is large use exp(log pi + eps y) - pi.
    small = jnp.abs(eps_y) < _BIG_EXPONENT
    t_small = pi * jnp.expm1(jnp.clip(eps_y, -_BIG_EXPONENT, _BIG_EXPONENT))
    t_big = jnp.exp(jnp.minimum(log_pi + eps_y, 80.0)) - pi
    t = jnp.sum(jnp.where(small, t_small, t_big), axis=0)
    eps_safe = jnp.where(tiny, 1.0, eps)
    generic = jnp.log1p(jnp.maximum(t, -1.0 + 1e-7))
    if log_space:
        lse = logsumexp(log_pi + eps_y, axis=0)
        generic = jnp.where(jnp.abs(lse) < 0.5, generic, lse)
    generic = generic / eps_safe
    # With |eps| tiny, T / eps is the pi-mean of y to first order; use the series.
    m1 = jnp.sum(pi * y0, axis=0)
    m2 = jnp.sum(pi * y0 * y0, axis=0)
    series = m1 + 0.5 * eps * (m2 - m1 * m1)
    return jnp.where(tiny, series, generic), lam


def divergence_per_draw(log_lik, log_w, alpha):
    """Eq. 7 ``D_alpha(Z^j)`` for every draw from a likelihood table.

    Args:
        log_lik: ``(S, J)`` ``log f(Z^j | theta_i, r_i)`` (eq. 4).
        log_w: ``(S,)`` log weights (need not be normalised).
        alpha: scalar Renyi order, ``>= 0`` (``alpha = 1`` gives the KL divergence).

    Returns:
        ``(D (J,), log_gamma_1 (J,))``.
    """
    log_lik = jnp.asarray(log_lik)
    log_w = jnp.asarray(log_w, log_lik.dtype)
    # D is unchanged by a per-draw shift of log_lik; shifting by the max keeps x_i small.
    shift = jnp.max(log_lik, axis=0, keepdims=True)
    rel = log_lik - shift
    lam_rel = logsumexp((log_w - logsumexp(log_w))[:, None] + rel, axis=0)
    y = rel - lam_rel[None, :]
    eps = jnp.asarray(alpha, log_lik.dtype) - 1.0
    d, lam = divergence_from_terms(log_w, rel, eps * y, y, alpha)
    return d, lam + shift[0]


def step_reward_from_draws(d, log_gamma1, estimator: str = "mean"):
    """Eq. 6: a step's reward from the divergences of its draws.

    Args:
        d: ``(J,)`` ``D_alpha(Z^j)`` (:func:`divergence_per_draw`).
        log_gamma1: ``(J,)`` ``log gamma_1(Z^j)``, the predictive density of each draw (up to
            a common factor).
        estimator: ``"mean"`` (``(1/J) sum_j D_alpha(Z^j)``, consistent for draws from the
            predictive density) or ``"eq6"`` (eq. 6 as printed, weights ``gamma_1``
            normalised over the draws).

    Returns:
        scalar.
    """
    if estimator not in ("mean", "eq6"):
        raise ValueError(f"estimator must be 'mean' or 'eq6', got {estimator!r}")
    if estimator == "mean":
        return jnp.mean(d)
    v = jnp.exp(log_gamma1 - logsumexp(log_gamma1))
    return jnp.sum(v * d)


def path_reward(step_rewards, weights):
    """A path's reward: the weighted sum of its evaluated steps' rewards (the note's
    approximation of eq. 5 over the path by single-step rewards, end of its section 3.2).

    Args:
        step_rewards: ``(E,)`` eq. 6 rewards of the evaluated steps.
        weights: ``(E,)`` how many steps each stands for (:func:`eval_schedule`; 0 in unused
            slots).

    Returns:
        scalar.
    """
    return jnp.sum(weights * step_rewards)


def divergence(log_lik, log_w, alpha, estimator: str = "mean"):
    """The single-step reward from a likelihood table (note eq. 6-7; ``docs/model.md``).

    Args:
        log_lik: ``(S, J)`` eq. 4 log-likelihood of draw ``j`` under particle ``i``.
        log_w: ``(S,)`` log weights.
        alpha: scalar Renyi order ``>= 0``.
        estimator: ``"mean"`` (``(1/J) sum_j D_alpha(Z^j)``) or ``"eq6"`` (weights ``gamma_1``
            normalised over the draws).

    Returns:
        scalar.
    """
    if estimator not in ("mean", "eq6"):
        raise ValueError(f"estimator must be 'mean' or 'eq6', got {estimator!r}")
    d, lam = divergence_per_draw(log_lik, log_w, alpha)
    return step_reward_from_draws(d, lam, estimator)


# --------------------------------------------------------------------------------------------
# Schedules and randomness
# --------------------------------------------------------------------------------------------

def eval_schedule(mask, settings: RewardSettings):
    """The evaluated steps of every candidate and their weights (module docstring).

    Args:
        mask: ``(K, L)`` bool, real controls first.
        settings: ``max_eval_steps``, ``eval_every``, ``step_weights``.

    Returns:
        ``(steps (K, E) int32, weights (K, E) float32)``; unused slots have step 0, weight 0.
    """
    e_max = settings.max_eval_steps
    n = jnp.sum(mask.astype(jnp.int32), axis=-1)  # (K,)
    stride = jnp.maximum(settings.eval_every, (n + e_max - 1) // e_max)
    e = jnp.arange(e_max, dtype=jnp.int32)
    steps = n[:, None] - 1 - stride[:, None] * e[None, :]
    valid = steps >= 0
    if settings.step_weights == "one":
        weights = valid.astype(jnp.float32)
    elif settings.step_weights == "mean":
        n_eval = jnp.sum(valid.astype(jnp.float32), axis=-1, keepdims=True)
        weights = valid.astype(jnp.float32) / jnp.maximum(n_eval, 1.0)
    else:
        n_eval = jnp.sum(valid.astype(jnp.int32), axis=-1)
        last = n - stride * (n_eval - 1)  # steps the earliest evaluated one stands for
        w = jnp.where(e[None, :] == (n_eval - 1)[:, None], last[:, None], stride[:, None])
        weights = jnp.where(valid, w, 0).astype(jnp.float32)
    return jnp.where(valid, steps, 0).astype(jnp.int32), weights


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


def footprint_bins(spec: FilterSpec, settings: RewardSettings) -> int:
    """The filter's depth-buffer widening (``FilterSpec.beam_footprint_bins``, in bins of the
    filter's ``n_vis_bins``) at the reward's ``vis_bins``: one beam spacing when unset, else
    the same angle rescaled."""
    bins = getattr(spec, "beam_footprint_bins", None)
    if bins is None:
        vspec = reward_spec(spec, settings)
        if hasattr(vspec, "footprint_bins"):
            return int(vspec.footprint_bins)
        spacing = vspec.sensor.fov / vspec.sensor.n_beams
        return int(math.ceil(spacing / (2.0 * math.pi / settings.vis_bins) - 1e-9))
    return int(round(bins * settings.vis_bins / spec.sensor.n_vis_bins))


def reward_spec(spec: FilterSpec, settings: RewardSettings) -> FilterSpec:
    """The filter spec with the reward's own visibility resolution."""
    sensor = dataclasses.replace(spec.sensor, n_vis_bins=settings.vis_bins,
                                 ray_step=settings.vis_ray_step)
    return dataclasses.replace(spec, sensor=sensor)


# --------------------------------------------------------------------------------------------
# The batched reward
# --------------------------------------------------------------------------------------------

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


def _log_likelihood_fast(pose, logodds_flat, base, depth, scan, pre, params: Params,
                         vspec: FilterSpec):
    """Eq. 4 (nearest cell): :func:`jaxslam.measurement.log_likelihood` up to float32 rounding.

    A private form for the reward's inner loop (S x J x E x K evaluations). It shares the
    library's pieces (the cell of a return and its centre, :class:`~jaxslam.spec.GridSpec`;
    ``d_n``, :func:`jaxslam.measurement.likelihood_visibility`; ``log g`` from the residuals,
    :func:`jaxslam.measurement.log_gauss`; ``log lambda c``) and differs in three cheaper
    arrangements of the same arithmetic: the heading's sine and cosine are combined with the
    returns' (``pre``, shared by all particles) instead of a ``cos``/``sin`` per (particle,
    return); the bearing difference is the ``atan2`` of the cross and dot products of the
    return's and the cell's directions (no wrap); eq. 4's bracket is
    ``lambda c (1 + d r expm1(log g - log lambda c))``. It stays separate because replacing
    it by the library's function changes the rewards in their last float32 digits (relative
    1e-5, ``tests/planning/test_reward.py``) and with them the missions' tie-breaks, and costs
    more per evaluation.

    Args:
        pose: ``(3,)``; logodds_flat: ``(S*H*W,)`` stacked maps, this one at ``base``;
        depth: ``(N,)``; scan: ``(M,)``; pre: :func:`_scan_terms` of the scan.
    """
    grid = vspec.grid
    cb, sb, lc = pre
    cp, sp = jnp.cos(pose[2]), jnp.sin(pose[2])
    ux = cp * cb - sp * sb
    uy = sp * cb + cp * sb
    ex = pose[0] + scan.ranges * ux
    ey = pose[1] + scan.ranges * uy
    row, col = grid.cell_of(ex, ey)
    inside = grid.contains(row, col)
    flat = grid.flat_index(jnp.clip(row, 0, grid.height - 1), jnp.clip(col, 0, grid.width - 1))
    r = jax.nn.sigmoid(logodds_flat[base + flat])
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


def _joint_cell_tables(logodds, params: Params, eps):
    """The scan-independent cell terms of the joint form, per particle, ``3 x (S, H, W)``.

    For a visible cell without a return (``S_n = 0``, ``d = P_d``): ``log P(1)``,
    ``log P(alpha) - log P(1)`` and its ``eps -> 0`` slope (:func:`_cell_terms`). Computed once
    per reward call; the visible cells of each predicted pose are summed from them.
    """
    r = jax.nn.sigmoid(logodds)
    return _cell_terms(r, params.p_d, jnp.zeros_like(r), eps)


def _window_shape(vspec: FilterSpec) -> tuple[int, int]:
    """Rows and columns of the window that holds every cell within ``R_max`` of a pose."""
    n = 2 * int(math.ceil(vspec.sensor.r_max / vspec.grid.resolution)) + 1
    return min(vspec.grid.height, n), min(vspec.grid.width, n)


def _joint_base(pose, depth, tables, params: Params, vspec: FilterSpec):
    """The joint terms' scan-independent part for one particle and pose, ``(3,)``: the sums of
    ``tables`` (``(3, H, W)``, :func:`_joint_cell_tables`) over the cells visible from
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


def _joint_draw_terms(poses, logodds_flat, depth, scans, tables, params: Params,
                      vspec: FilterSpec, eps):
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
    stencil = jax.vmap(jax.vmap(measurement.ratio_stencil, in_axes=(None, 0, None, None)),
                       in_axes=(0, None, None, None))
    flat, value, _ = stencil(poses, scans, params, vspec)  # (S, J, M, G*G)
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
        tables: :func:`_joint_cell_tables` of ``logodds`` at this ``alpha``.
        params: ``p_d``, ``clutter_rate``, ``sigma_r``, ``sigma_b``, ``alpha``.
        vspec: the reward's filter spec (grid, sensor, ``gate_cells``, ``update_vis_slack``).
        base: ``"particle"`` or ``"shared"`` (:class:`RewardSettings` ``joint_base``).

    Returns:
        ``(D (J,), log_gamma_1 (J,))``.
    """
    alpha = params.alpha
    eps = alpha - 1.0
    stacked = jnp.stack(tables)  # (3, S, H, W)
    if base == "shared":
        k = jnp.argmax(log_w)
        base = jnp.broadcast_to(_joint_base(poses[k], depth[k], stacked[:, k], params, vspec),
                                (poses.shape[0], 3))
    else:
        base = jax.vmap(_joint_base, in_axes=(0, 0, 1, None, None))(
            poses, depth, stacked, params, vspec)  # (S, 3)
    a1, da, da0 = _joint_draw_terms(poses, logodds.reshape(-1), depth, scans, tables, params,
                                    vspec, eps)  # 3 x (S, J)
    a1 = a1 + base[:, 0:1]
    da = da + base[:, 1:2]
    da0 = da0 + base[:, 2:3]
    lam_ = logsumexp((log_w - logsumexp(log_w))[:, None] + a1, axis=0)
    d, lam = divergence_from_terms(log_w, a1, da - eps * lam_[None, :], da0 - lam_[None, :],
                                   alpha, log_space=True)
    lc = jax.vmap(lambda sc: jnp.sum(jnp.where(
        sc.mask, measurement.log_clutter(sc.ranges, params, vspec.sensor), 0.0)))(scans)
    return d, lam + lc


def _step_reward(poses, log_w, logodds, thr_flat, opaque_flat, chosen, noise, params: Params,
                 spec: FilterSpec, settings: RewardSettings, tables=None):
    """The eq. 6 reward of one evaluated step (a scalar): draw the ``J`` scans, score them.

    Args:
        poses: ``(S, 3)`` predicted poses; log_w ``(S,)``; logodds ``(S, H, W)``;
        thr_flat: ``(S*H*W,)`` occupancy thresholds; opaque_flat: ``(S*H*W,)`` uint8;
        chosen: ``(J,)`` particle of each draw; noise: ScanNoise with leading ``(J,)``;
        tables: for the joint form, :func:`_joint_cell_tables` of ``logodds``.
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
        return step_reward_from_draws(d, lam1, settings.estimator)  # eq. 6
    pre = jax.vmap(_scan_terms, in_axes=(0, None, None))(scans, params, spec)
    # Eq. 4 of every draw under every particle, (S, J).
    lo_flat = logodds.reshape(-1)
    if spec.likelihood == "nearest":
        per_draw = jax.vmap(_log_likelihood_fast,
                            in_axes=(None, None, None, None, 0, 0, None, None))
        log_lik = jax.vmap(per_draw, in_axes=(0, None, 0, 0, None, None, None, None))(
            poses, lo_flat, bases, depth, scans, pre, params, vspec)  # (S, J)
    else:  # the library's eq. 4 (bilinear), vmapped
        depth_l = depth if depth.shape[-1] == vspec.sensor.n_vis_bins else jnp.full(
            (spec.n_particles, vspec.sensor.n_vis_bins), 1e6, jnp.float32)
        per_draw = jax.vmap(measurement.log_likelihood, in_axes=(None, None, None, 0, None, None))
        log_lik = jax.vmap(per_draw, in_axes=(0, 0, 0, None, None, None))(
            poses, logodds, depth_l, scans, params, vspec)
    return divergence(log_lik, log_w, params.alpha, settings.estimator)  # eq. 6-7


def reward_from_randomness(rnd: Randomness, state: FilterState, controls, mask, params: Params,
                           spec: FilterSpec, settings: RewardSettings):
    """Rewards ``(K,)`` of the candidates for given random inputs (the traced core).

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
    thr_flat = hypothetical.occupancy_thresholds(state.logodds).reshape(-1)
    opaque_flat = (state.logodds > params.opaque_logodds).astype(jnp.uint8).reshape(-1)
    steps, weights = eval_schedule(mask, settings)
    s = spec.n_particles
    tables = (_joint_cell_tables(state.logodds, params, params.alpha - 1.0)
              if settings.likelihood == "joint" else None)

    def one_candidate(xs):
        u, m, st, wt, normals, pick, noise = xs

        def evaluate(_):
            poses_path = _predict_path(state.poses, u, m, normals[:, rank], params.motion_noise)
            poses_eval = poses_path[st]  # (E, S, 3)
            chosen = order[jnp.minimum(jnp.searchsorted(cdf, pick, side="right"), s - 1)]
            if settings.likelihood == "eq7":
                per_step = jax.vmap(_step_reward, in_axes=(0, None, None, None, None, 0, 0, None,
                                                           None, None))(
                    poses_eval, log_w, state.logodds, thr_flat, opaque_flat, chosen, noise,
                    params, spec, settings)  # (E,)
            else:
                # One evaluated step at a time (the joint form's loop carries a grid-sized
                # buffer, which a vmap over steps would multiply), skipping unused slots.
                def one_step(xs):
                    pe, ch, nz, w = xs
                    return jax.lax.cond(
                        w > 0,
                        lambda _: _step_reward(pe, log_w, state.logodds, thr_flat, opaque_flat,
                                               ch, nz, params, spec, settings, tables),
                        lambda _: jnp.zeros((), jnp.float32), None)

                per_step = jax.lax.map(one_step, (poses_eval, chosen, noise, wt))  # (E,)
            return path_reward(per_step, wt)

        # A padding slot (no control) has no evaluated step and reward 0; with candidates
        # evaluated one at a time the cond skips its work (batched, it becomes a select).
        return jax.lax.cond(jnp.any(m), evaluate, lambda _: jnp.zeros((), jnp.float32), None)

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
    """

    evaluate: Callable
    jitted: Callable
    trace_count: Callable
    spec: FilterSpec
    settings: RewardSettings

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

    def core(key, state, controls, mask, params):
        traces[0] += 1
        k, l = controls.shape[0], controls.shape[1]
        rnd = draw_randomness(runtime.as_raw_key(key), spec, settings, params, k, l)
        return reward_from_randomness(rnd, state, controls.astype(jnp.float32),
                                      mask.astype(bool), params, spec, settings)

    jitted = jax.jit(core)

    def evaluate(key, state, controls, mask, params):
        state = FilterState(*state)
        controls = jnp.asarray(controls, jnp.float32) if not isinstance(
            controls, jax.core.Tracer) else controls
        mask = jnp.asarray(mask, bool) if not isinstance(mask, jax.core.Tracer) else mask
        _check_inputs(state, controls, mask, params, spec)
        return jitted(key, state, controls, mask, params)

    return Reward(evaluate=evaluate, jitted=jitted, trace_count=lambda: traces[0], spec=spec,
                  settings=settings)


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
