"""The Renyi divergence between the prior and the posterior of the particle weights, from
tables of eq. 4 likelihoods (note eq. 5-7; ``docs/model.md``, "Reward"). Pure functions,
testable on enumerated likelihood tables; :mod:`planning.reward` builds the tables from
hypothetical scans and :mod:`planning.joint_reward` feeds :func:`divergence_from_terms` its
pose-and-map terms.

For one step, ``l_ij = log f(Z^j | theta_i, r_i)`` (eq. 4) for every particle ``i`` and
hypothetical scan ``Z^j``, and

    log gamma_beta(Z^j) = logsumexp_i(log w_i + beta l_ij)                         (eq. 7)
    D_alpha(Z^j) = (log gamma_alpha(Z^j) - alpha log gamma_1(Z^j)) / (alpha - 1).

The step's reward (eq. 6, :func:`step_reward_from_draws`) is the plain mean
``(1/J) sum_j D_alpha(Z^j)`` (``estimator="mean"``, the consistent estimate for draws from the
predictive density) or eq. 6 as printed, ``sum_j v_j D_alpha(Z^j)`` with
``v_j = gamma_1(Z^j) / sum_j' gamma_1(Z^j')`` (``estimator="eq6"``: it counts the predictive
density twice and is biased, see the tests); from a likelihood table both are
:func:`divergence`. A path's reward approximates eq. 5 for the whole path by a weighted sum
of its single-step rewards (the note, end of section 3.2; :func:`path_reward`).

Stable form of ``D_alpha``. With ``pi_i = w_i f_i / gamma_1`` (the posterior weights) and
``x_i = l_i - log gamma_1``, ``gamma_alpha / gamma_1^alpha = sum_i pi_i exp((alpha - 1) x_i)``, so

    D_alpha = log1p(sum_i pi_i expm1(eps x_i)) / eps,     eps = alpha - 1,

which has no cancellation near ``alpha = 1`` and tends to the Kullback-Leibler divergence
``sum_i pi_i x_i = KL(pi || w)`` (the expected information gain) there; for ``|eps| < 1e-5`` the
two-term series ``m1 + eps (m2 - m1^2) / 2`` (moments of ``x`` under ``pi``) is used. Terms whose
``|eps x_i|`` is large are summed as ``exp(log pi_i + eps x_i) - pi_i`` instead, which cannot
overflow. ``D_alpha >= 0`` for every ``alpha >= 0``; ``D_0 = 0``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.scipy.special import logsumexp

__all__ = [
    "divergence",
    "divergence_from_terms",
    "divergence_per_draw",
    "draw_terms",
    "path_reward",
    "step_reward_from_draws",
]

_TINY_EPS = 1e-5
_BIG_EXPONENT = 1.0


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
    v = _eq6_weights(log_gamma1, estimator)
    return jnp.mean(d) if v is None else jnp.sum(v * d)


def _eq6_weights(log_gamma1, estimator: str):
    """Eq. 6's weights ``gamma_1`` normalised over the draws, or None for ``"mean"``."""
    if estimator not in ("mean", "eq6"):
        raise ValueError(f"estimator must be 'mean' or 'eq6', got {estimator!r}")
    return None if estimator == "mean" else jnp.exp(log_gamma1 - logsumexp(log_gamma1))


def draw_terms(d, log_gamma1, estimator: str = "mean"):
    """Eq. 6's terms, one per draw, whose mean over the draws is :func:`step_reward_from_draws`.

    ``"mean"``: ``D_alpha(Z^j)`` itself; ``"eq6"``: ``J v_j D_alpha(Z^j)``. With common random
    numbers, draw ``j`` of two candidates shares its random inputs, so the spread over ``j`` of
    the difference of two candidates' terms is the Monte Carlo error of their reward
    difference (the Renyi planner's tie test, ``RewardSettings.tie_se``).

    Args:
        d, log_gamma1: ``(J,)``, as for :func:`step_reward_from_draws`.
        estimator: ``"mean"`` or ``"eq6"``.

    Returns:
        ``(J,)``.
    """
    v = _eq6_weights(log_gamma1, estimator)
    return d if v is None else d.shape[-1] * v * d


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
