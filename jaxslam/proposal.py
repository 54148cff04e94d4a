"""GMapping's improved proposal, in the motion model's noise coordinates.

Grisetti, Stachniss and Burgard (IEEE T-RO 23(1), 2007) draw each particle's new pose from an
approximation of the *optimal* proposal ``p(x | Z, m_i, x_i, u) ∝ p(Z | m_i, x) p(x | x_i, u)``
and multiply its weight by that proposal's normaliser

    eta_i = ∫ p(Z | m_i, x) p(x | x_i, u) dx ≈ sum_j p(Z | m_i, x_j) p(x_j | x_i, u) Δ_j,

evaluated at a few points ``x_j`` around the scan-matched mode, from which a Gaussian is also
fitted. Here the same is done in the coordinates of the motion model's standard normals
``e`` (:func:`jaxslam.motion.move`: ``x = move(x_i, u, e)``, ``e ~ N(0, I)``). The note's
motion model moves a pose on a two-dimensional surface of the three-dimensional pose space
(``(d', dphi')`` determine ``x, y, phi``), so it has no density in the pose; in ``e`` the
prior is a plain standard normal, the change of variables needs no Jacobian, and

    eta_i = ∫ exp(t(e)) de,   t(e) = log p(Z | m_i, move(x_i, u, e)) + log N(e; 0, I).

Per particle (:func:`gaussian_proposal`):

1. the mode ``e*`` of ``t``: Newton steps from a start ``e_0`` (the filter passes a draw from
   the motion model, so different particles search different basins when eq. 4 has several
   modes; measured on the loop route, Newton from ``e = 0`` alone stopped in a wrong basin
   75 nats below the best at the third step, ``docs/decisions.md``), each the
   saddle-free direction ``V |L|^-1 V^T grad`` of the Hessian ``-H = V L V^T``, clipped to
   :data:`MAX_STEP` per coordinate, tried at the fractions :data:`BACKTRACK` of its length
   (the full step and a quarter; the best is kept only if ``t`` rises). With a search
   target (``FilterSpec.proposal_search_stride``: eq. 4 on a subset of the returns, scaled)
   the steps climb that cheaper approximation, and one saddle-free Newton step on ``t``
   itself, from its gradient and Hessian at the search's end, gives ``e*``;
2. the Laplace Gaussian ``N(e*, S)``, ``S = V diag(1 / max(|L|, 1)) V^T`` (no wider than the
   prior in any direction; with a search target, ``H`` is that Hessian at the search's end);
3. ``t`` at the ``2 D + 1`` unscented points ``e* ± sqrt(D + 1) columns of chol(S)`` and
   ``e*`` itself (weights ``1 / (2 (D + 1))`` and ``1 / (D + 1)``); with
   ``rho_j = exp(t(e_j)) / N(e_j; e*, S)`` the normaliser is ``eta = sum_j w_j rho_j`` and the
   fitted Gaussian has the ``w rho``-weighted mean and covariance of the points (GMapping's
   fit). Both are exact when ``t`` is quadratic (the optimal proposal Gaussian);
4. the new noise ``e = mu + chol(C) n`` from fresh standard normals ``n``.

The weight update ``log w_i += log eta_i`` is GMapping's: it is the correct importance
weight when the fitted Gaussian is the optimal proposal, and an approximation otherwise (its
error is that of the Gaussian fit, small where the posterior of one step is close to
Gaussian). ``tests/jaxslam/test_proposal.py`` checks it against enumerated posteriors.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam import measurement, motion
from jaxslam.spec import FilterSpec, Params

__all__ = ["BACKTRACK", "IS_INFLATE", "MAX_STEP", "ProposalFit", "best_start",
           "gaussian_proposal", "gmapping_proposal", "noise_derivatives"]

MAX_STEP = 3.0
"""The largest Newton step per coordinate, in standard deviations of the motion noise."""

BACKTRACK = FilterSpec.proposal_backtrack
"""The fractions of a Newton step that :func:`gaussian_proposal` tries by default:
``FilterSpec.proposal_backtrack``'s default, the full step and a quarter of it."""
_KAPPA = 1.0  # the unscented points' spread sqrt(D + kappa); kappa > 0 keeps all weights > 0
_JITTER = 1e-6  # added to the fitted covariance's diagonal (noise units) before the Cholesky


class ProposalFit(NamedTuple):
    """What :func:`gaussian_proposal` found for one particle.

    Attributes:
        noise: the drawn noise ``e``.                                   shape=(D,)
        log_eta: ``log eta``, the proposal's log normaliser.            shape=()
        log_ratio: ``t(e) - log q(e)`` at the drawn noise, the exact
            importance weight of the draw under the proposal ``q``
            it was drawn from.                                          shape=()
        mode: ``e*``, the mode of ``t``.                                shape=(D,)
        mean: the fitted Gaussian's mean.                               shape=(D,)
        cov: its covariance (``q`` is ``N(mean, inflate * cov)``).      shape=(D, D)
    """

    noise: jax.Array
    log_eta: jax.Array
    log_ratio: jax.Array
    mode: jax.Array
    mean: jax.Array
    cov: jax.Array


def _autodiff_derivatives(log_target):
    """``e -> (t(e), grad t, hess t)`` by forward-over-reverse automatic differentiation."""
    def grad_with_value(e):
        val, g = jax.value_and_grad(log_target)(e)
        return g, (val, g)

    hess_grad_value = jax.jacfwd(grad_with_value, has_aux=True)

    def derivatives(e):
        h, (val, g) = hess_grad_value(e)
        return val, g, h

    return derivatives


def _newton_direction(g, h):
    """The saddle-free Newton step ``V |L|^-1 V^T g`` for the Hessian ``h`` (``-h = V L V^T``),
    clipped to :data:`MAX_STEP` per coordinate; zero where it is not finite."""
    lam, vec = jnp.linalg.eigh(-0.5 * (h + h.T))
    delta = vec @ ((vec.T @ g) / (jnp.abs(lam) + 1e-3))
    delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
    return jnp.clip(delta, -MAX_STEP, MAX_STEP)


def _newton_mode(log_target, start, n_steps: int, backtrack=BACKTRACK, derivatives=None):
    """The mode of ``log_target`` by saddle-free Newton steps from ``start`` (module docstring,
    step 1); ``derivatives`` as :func:`gaussian_proposal`'s."""
    if derivatives is None:
        derivatives = _autodiff_derivatives(log_target)
    scales = jnp.asarray(backtrack, jnp.float32)

    def body(_, e):
        val, g, h = derivatives(e)
        delta = _newton_direction(g, h)
        cand = e[None, :] + scales[:, None] * delta[None, :]
        vals = jax.vmap(log_target)(cand)
        k = jnp.argmax(vals)
        return jnp.where(vals[k] > val, cand[k], e)

    mode = jax.lax.fori_loop(0, n_steps, body, jnp.asarray(start, jnp.float32))
    val, _, h = derivatives(mode)
    return mode, val, h


def gaussian_proposal(log_target, start, n_steps: int, normals,
                      inflate: float = 1.0, backtrack=BACKTRACK,
                      derivatives=None, search_target=None,
                      search_derivatives=None) -> ProposalFit:
    """Fit GMapping's Gaussian proposal to ``exp(log_target)`` and draw from it.

    Args:
        log_target: ``e (D,) -> t(e)``, the log of likelihood times the standard normal prior
            density of the motion noise (module docstring); smooth, JAX-traceable.
        start: ``(D,)`` where the Newton steps start (D: 2 for the note's motion model, 3 for
            odometry).
        n_steps: Newton steps towards the mode (0: the Gaussian is fitted around ``start``).
        normals: ``(D,)`` standard normals for the draw.
        backtrack: the fractions of each Newton step tried (the best kept if it climbs).
        inflate: the draw is from ``N(mean, inflate * cov)`` (1: the fitted Gaussian, as
            GMapping; above 1 a wider proposal, whose exact importance weights
            ``log_ratio`` have lighter tails when ``t`` is not Gaussian).
        derivatives: ``e -> (t(e), gradient (D,), Hessian (D, D))`` for the Newton steps and
            the Laplace Gaussian; ``None``: automatic differentiation of ``log_target``.
        search_target, search_derivatives: an approximation of ``log_target`` (and its
            derivatives) that only the Newton steps climb (``None``: ``log_target`` itself);
            the Laplace Gaussian at the mode found, the fitting points and ``eta`` use
            ``log_target`` (``FilterSpec.proposal_search_stride``: the search on a subset of
            the returns).

    Returns:
        A :class:`ProposalFit` (the drawn noise, ``log eta`` and the fit).
    """
    d = start.shape[-1]
    if search_target is None:
        mode, _, h = _newton_mode(log_target, start, n_steps, backtrack, derivatives)
    else:
        # The search's mode is near the target's, not at it (by about one standard deviation
        # of the target's Gaussian for a subset of half the returns), and an unscented fit
        # off-centre is biased (tests/jaxslam/test_proposal.py). One Newton step on the
        # target itself, with the gradient and Hessian the fit needs anyway, moves it to the
        # target's mode where the target is near quadratic; the fit then uses that Hessian.
        searched, _, _ = _newton_mode(search_target, start, n_steps, backtrack,
                                      search_derivatives)
        _, g, h = (derivatives or _autodiff_derivatives(log_target))(searched)
        mode = searched + _newton_direction(g, h)
    lam, vec = jnp.linalg.eigh(-0.5 * (h + h.T))
    lam = jnp.where(jnp.isfinite(lam), jnp.maximum(jnp.abs(lam), 1.0), 1.0)
    vec = jnp.where(jnp.all(jnp.isfinite(vec)), vec, jnp.eye(d, dtype=vec.dtype))
    chol = vec * (1.0 / jnp.sqrt(lam))[None, :]  # S = chol chol^T (not triangular: any root)
    spread = math.sqrt(d + _KAPPA)
    offsets = jnp.concatenate([jnp.zeros((1, d), jnp.float32), spread * chol.T,
                               -spread * chol.T], axis=0)  # (2D + 1, D)
    points = mode[None, :] + offsets
    t = jax.vmap(log_target)(points)
    t = jnp.where(jnp.isfinite(t), t, -jnp.inf)
    # log N(e_j; e*, S): the standardised offsets are 0 and +-sqrt(D + kappa) unit vectors.
    log_det_half = -0.5 * jnp.sum(jnp.log(lam))  # log |chol|
    sq = jnp.concatenate([jnp.zeros((1,)), jnp.full((2 * d,), d + _KAPPA)])
    log_q = -0.5 * sq - 0.5 * d * math.log(2.0 * math.pi) - log_det_half
    log_wq = jnp.log(jnp.concatenate([jnp.full((1,), _KAPPA / (d + _KAPPA)),
                                      jnp.full((2 * d,), 0.5 / (d + _KAPPA))]))
    log_r = log_wq + t - log_q
    log_eta = jax.scipy.special.logsumexp(log_r)
    pi = jnp.exp(log_r - log_eta)
    mean = pi @ points
    dev = points - mean[None, :]
    cov = (pi[:, None] * dev).T @ dev + _JITTER * jnp.eye(d, dtype=jnp.float32)
    root = jnp.linalg.cholesky(inflate * cov)
    ok = jnp.all(jnp.isfinite(root)) & jnp.isfinite(log_eta)
    root = jnp.where(ok, root, math.sqrt(inflate) * chol)
    centre = jnp.where(ok, mean, mode)
    noise = centre + root @ normals
    # log q(noise) for q = N(centre, root root^T): the draw's own standardised normals.
    log_q = (-0.5 * (normals @ normals) - 0.5 * d * math.log(2.0 * math.pi)
             - jnp.sum(jnp.log(jnp.abs(jnp.diag(root)))))
    log_ratio = log_target(noise) - log_q
    return ProposalFit(noise=noise, log_eta=log_eta, log_ratio=log_ratio, mode=mode, mean=mean,
                       cov=cov)


def noise_derivatives(pose, control, loglik_derivatives, params: Params, spec: FilterSpec):
    """The proposal's target ``t(e)`` with its gradient and Hessian in the motion noise ``e``.

    ``t(e) = l(move(pose, u, e)) / T + log N(e; 0, I)`` (:func:`gmapping_proposal`), from
    ``loglik_derivatives: pose -> (l, grad l (3,), hess l (3, 3))`` by the chain rule:
    ``grad t = J^T grad l / T - e``, ``hess t = (J^T (hess l) J + sum_k (grad l)_k hess
    move_k) / T - I``, with ``J`` the motion's ``(3, D)`` Jacobian in ``e`` (it and the
    motion's Hessian by automatic differentiation: a handful of operations per particle).

    Returns:
        ``e (D,) -> (t, gradient (D,), Hessian (D, D))``.
    """
    d = motion.noise_dim(spec.motion_model)
    log_norm = -0.5 * d * math.log(2.0 * math.pi)

    def move_e(e):
        return motion.move(pose, control, params.motion_noise, e, spec.motion_model)

    def derivatives(e):
        val, g, h = loglik_derivatives(move_e(e))
        jac = jax.jacfwd(move_e)(e)
        curv = jax.hessian(move_e)(e)  # (3, D, D)
        hess = jac.T @ h @ jac + jnp.einsum("k,kij->ij", g, curv)
        return (measurement.tempered(val, params) - 0.5 * (e @ e) + log_norm,
                measurement.tempered(jac.T @ g, params) - e,
                measurement.tempered(hess, params) - jnp.eye(d, dtype=hess.dtype))

    return derivatives


def best_start(log_target, start, offsets, heading: int):
    """The best of ``start`` and the points ``offsets`` (in the heading noise's standard
    deviations, the other coordinates at the motion's mean 0) by ``log_target``
    (``FilterSpec.proposal_starts``). ``(D,) -> (D,)``."""
    d = start.shape[-1]
    grid = jnp.zeros((len(offsets), d), jnp.float32).at[:, heading].set(
        jnp.asarray(offsets, jnp.float32))
    cands = jnp.concatenate([jnp.asarray(start, jnp.float32)[None, :], grid], axis=0)
    vals = jax.vmap(log_target)(cands)
    vals = jnp.where(jnp.isfinite(vals), vals, -jnp.inf)
    return cands[jnp.argmax(vals)]


IS_INFLATE = 2.0
"""``proposal="gmapping-is"`` draws from the fitted Gaussian with this many times its variance."""

def gmapping_proposal(pose, start, normals, control, loglik, params: Params, spec: FilterSpec,
                      loglik_derivatives=None, search_loglik=None,
                      search_loglik_derivatives=None):
    """GMapping's improved proposal for one particle (:func:`gaussian_proposal`).

    The target in the motion noise's coordinates ``e`` is
    ``t(e) = loglik(move(pose, u, e)) / T + log N(e; 0, I)``, ``T`` the likelihood temperature.
    The filter's ``loglik`` is the bilinear eq. 4 (no occlusion test) of the particle's prior
    map on every ``spec.weight_stride``-th return (:func:`step`).

    Args:
        pose: ``(3,)`` the particle's previous pose.
        start: ``(D,)`` where the search for the mode starts (a motion-model draw).
        normals: ``(D,)`` standard normals for the draw from the fitted Gaussian.
        control: the step's control.
        loglik: ``pose (3,) -> ()``, the log-likelihood of the scan at a pose.
        loglik_derivatives: ``pose (3,) -> (value, gradient (3,), Hessian (3, 3))`` of
            ``loglik`` (:func:`jaxslam.refine.bilinear_derivatives`), carried to ``e`` by the
            chain rule through the motion model; ``None``: automatic differentiation of the
            target.
        search_loglik, search_loglik_derivatives: an approximation of ``loglik`` (and its
            derivatives) for the Newton search alone (:func:`gaussian_proposal`'s
            ``search_target``; the filter's eq. 4 on every ``spec.proposal_search_stride``-th
            return); ``None``: the search climbs ``loglik``.
        params, spec: model (``spec.refine_steps`` Newton steps, ``spec.motion_model``,
            ``spec.proposal``: ``"gmapping"`` weights by ``eta``, ``"gmapping-is"`` draws from
            the Gaussian with :data:`IS_INFLATE` times its variance and weights by the exact
            importance ratio ``exp(t(e)) / q(e)``).

    Returns:
        ``(new_pose (3,), log_weight ())``: the drawn pose and the weight's log factor.
    """
    d = start.shape[-1]
    log_norm = -0.5 * d * math.log(2.0 * math.pi)

    def target_of(lik):
        def target(e):
            moved = motion.move(pose, control, params.motion_noise, e, spec.motion_model)
            return measurement.tempered(lik(moved), params) - 0.5 * (e @ e) + log_norm
        return target

    def derivatives_of(lik_derivatives):
        return (None if lik_derivatives is None else
                noise_derivatives(pose, control, lik_derivatives, params, spec))

    target, derivatives = target_of(loglik), derivatives_of(loglik_derivatives)
    search_target = search_derivatives = None
    if search_loglik is not None:
        search_target = target_of(search_loglik)
        search_derivatives = derivatives_of(search_loglik_derivatives)
    if spec.proposal_starts:
        start = best_start(search_target or target, start, spec.proposal_starts,
                           motion.heading_noise_index(spec.motion_model))
    inflate = IS_INFLATE if spec.proposal == "gmapping-is" else 1.0
    fit = gaussian_proposal(target, start, spec.refine_steps, normals, inflate=inflate,
                            backtrack=spec.proposal_backtrack, derivatives=derivatives,
                            search_target=search_target,
                            search_derivatives=search_derivatives)
    log_w = fit.log_ratio if spec.proposal == "gmapping-is" else fit.log_eta
    new_pose = motion.move(pose, control, params.motion_noise, fit.noise, spec.motion_model)
    return new_pose, log_w
