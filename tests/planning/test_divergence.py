"""The Renyi divergence estimate (planning.divergence): the estimator math against exact
enumeration and NumPy float64, its limits in alpha, eq. 6's two estimators, eq. 5's sum."""

import math

import jax
import jax.numpy as jnp
import npref
import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st
from scipy import stats
from scipy.special import logsumexp as np_lse

from planning import divergence as D

P_FAIL = 1e-6


# ------------------------------------------------------------------ the toy problem

def _toy():
    """3 particles, 3 cells, a sensor of 2 beams with 5 discretised outcomes each.

    Particle i has a pose shift s_i (cells) and occupancies r_i. A beam returns the first
    occupied cell (Bernoulli per cell), detected with P_d; a detected return is reported at the
    cell's index + shift, or one off with probability 0.1 each side (a discretised range
    noise); outcome 0 is "no return". Every scan (25 of them) is enumerated exactly.
    """
    w = np.array([0.5, 0.3, 0.2])
    shift = [0, 1, 0]
    occ = [np.array([0.2, 0.6, 0.9]), np.array([0.2, 0.6, 0.9]), np.array([0.7, 0.1, 0.5])]
    p_d = 0.8
    n_out = 5  # 0 = none, 1..4 = reported index + 1 (indices 0..3)
    beams = []
    for b in range(2):
        table = np.zeros((3, n_out))
        for i in range(3):
            r = occ[i] if b == 0 else occ[i][::-1]
            miss = 1.0
            table[i, 0] = 1.0
            for n in range(3):
                p_hit = p_d * miss * r[n]
                miss *= 1 - r[n]
                table[i, 0] -= p_hit
                for off, q in ((-1, 0.1), (0, 0.8), (1, 0.1)):
                    k = int(np.clip(n + shift[i] + off, 0, 3))
                    table[i, 1 + k] += p_hit * q
        beams.append(table)
    f = beams[0][:, :, None] * beams[1][:, None, :]  # (S, 5, 5)
    return w, f.reshape(3, -1), beams


def _toy_exact(alpha):
    w, f, _ = _toy()
    p = w @ f  # predictive of every scan
    d = npref.divergence_per_draw(np.log(f), np.log(w), alpha)
    mean = np.sum(p * d)
    var = np.sum(p * (d - mean) ** 2)
    eq6_limit = np.sum(p * p * d) / np.sum(p * p)
    return mean, var, eq6_limit


def _toy_draws(rng, n):
    """Scans drawn from the predictive: a particle by weight, then each beam's outcome."""
    w, f, beams = _toy()
    i = rng.choice(3, size=n, p=w)

    def outcome(table):
        # Each beam's outcome by inverting its CDF with one uniform per draw: what
        # rng.choice(5, p=table[k]) does draw by draw (the same draws), vectorised.
        cdf = np.cumsum(table[i], axis=1)
        cdf /= cdf[:, -1:]
        return (rng.random(n)[:, None] >= cdf).sum(axis=1)

    o1 = outcome(beams[0])
    o2 = outcome(beams[1])
    return np.log(f[:, o1 * 5 + o2])  # (S, J)


def test_toy_mean_estimator_converges_and_eq6_is_biased():
    alpha = 0.5
    exact, var, eq6_limit = _toy_exact(alpha)
    w, _, _ = _toy()
    rng = np.random.default_rng(0)
    z = stats.norm.isf(P_FAIL / 2)
    rows = []
    errs = []
    divergence = jax.jit(D.divergence, static_argnums=(3,))  # op by op: 10 s of compiling
    for n in (100, 1_000, 10_000, 100_000):
        table = _toy_draws(rng, n)
        est_mean = float(divergence(jnp.asarray(table, jnp.float32), jnp.log(w), alpha, "mean"))
        est_eq6 = float(divergence(jnp.asarray(table, jnp.float32), jnp.log(w), alpha, "eq6"))
        se = math.sqrt(var / n)
        rows.append((n, est_mean - exact, est_eq6 - exact, se))
        errs.append(abs(est_mean - exact))
        assert abs(est_mean - exact) < z * se, (n, est_mean, exact, se)
    print(f"\ntoy: exact E[D_0.5] = {exact:.5f}; eq6 limit = {eq6_limit:.5f} "
          f"(bias {eq6_limit - exact:+.5f} = {100 * (eq6_limit - exact) / exact:+.1f} %)")
    print("      J   mean-err    eq6-err   SE(mean)")
    for n, em, e6, se in rows:
        print(f"{n:7d} {em:+10.5f} {e6:+10.5f} {se:10.5f}")
    # the printed eq. 6 converges to a different number
    assert abs(eq6_limit - exact) > 0.05 * exact
    n, em, e6, se = rows[-1]
    assert abs(e6) > 2 * z * se and abs(e6) > 5 * abs(em)
    assert abs(e6 - (eq6_limit - exact)) < 0.3 * abs(eq6_limit - exact)


def test_toy_exact_enumeration_of_the_estimator_at_alpha_one():
    """At alpha = 1 the expected divergence is the mutual information I(Z; particle)."""
    w, f, _ = _toy()
    exact, _, _ = _toy_exact(1.0)
    p = w @ f
    mi = np.sum(w[:, None] * f * (np.log(f) - np.log(p)[None, :]))
    assert math.isclose(exact, mi, rel_tol=1e-12)
    # weighted-table form: the estimator on all 25 scans weighted by p is the same number
    d = np.asarray(D.divergence_per_draw(jnp.asarray(np.log(f), jnp.float32), jnp.log(w), 1.0)[0])
    assert abs(np.sum(p * d) - mi) < 1e-6


# ------------------------------------------------------------------ the estimator math

tables = st.integers(min_value=0, max_value=2 ** 31 - 1)
_per_draw = jax.jit(D.divergence_per_draw)


@hsettings(max_examples=40, deadline=None)
@given(seed=tables, alpha=st.floats(0.0, 3.0))
def test_divergence_matches_float64_definition(seed, alpha):
    rng = np.random.default_rng(seed)
    s, j = 8, 5  # fixed shapes: one compilation
    ll = rng.normal(0, rng.choice([0.1, 3.0, 30.0]), (s, j)) + rng.normal(0, 1000)
    lw = rng.normal(0, 2, s)
    ref = npref.divergence_per_draw(ll, lw, alpha)
    got = np.asarray(_per_draw(jnp.asarray(ll, jnp.float32), jnp.asarray(lw, jnp.float32),
                               jnp.float32(alpha))[0], np.float64)
    # float32 inputs of magnitude ~1000 carry 6e-5 rounding; near alpha = 1 the definition's
    # own cancellation (in float64) is 1e-13 / |alpha - 1|.
    tol = 2e-4 * (1 + np.abs(ref)) + 1e-11 / max(abs(alpha - 1), 1e-9)
    assert np.all(np.abs(got - ref) <= tol), (alpha, got, ref)
    assert np.all(got >= -1e-5)


@hsettings(max_examples=30, deadline=None)
@given(seed=tables, alpha=st.floats(0.01, 0.99))
def test_divergence_nonnegative_below_one(seed, alpha):
    rng = np.random.default_rng(seed)
    s, j = 40, 5
    ll = rng.normal(0, rng.choice([0.01, 1.0, 100.0]), (s, j))
    lw = rng.normal(0, 3, s)
    d = np.asarray(_per_draw(jnp.asarray(ll, jnp.float32), jnp.asarray(lw, jnp.float32),
                             jnp.float32(alpha))[0])
    assert np.all(d >= -1e-6), d


def test_continuous_through_alpha_one_and_equal_to_kl():
    rng = np.random.default_rng(3)
    ll = rng.normal(0, 2.0, (20, 6))
    lw = rng.normal(0, 1, 20)
    kl = npref.divergence_per_draw(ll, lw, 1.0)
    f = jax.jit(lambda a: D.divergence_per_draw(jnp.asarray(ll, jnp.float32),
                                                jnp.asarray(lw, jnp.float32), a)[0])
    at_one = np.asarray(f(1.0))
    np.testing.assert_allclose(at_one, kl, rtol=1e-5, atol=1e-6)
    for eps in (1e-7, 1e-6, 5e-6, 2e-5, 1e-4, 1e-3, 1e-2):
        for a in (1 - eps, 1 + eps):
            ref = npref.divergence_per_draw(ll, lw, a)
            got = np.asarray(f(a))
            np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-6)
            # and within O(eps) of the KL value (d D / d alpha is bounded here)
            assert np.all(np.abs(got - kl) < 10 * eps * (1 + np.abs(kl)) + 1e-5)


def test_alpha_zero_gives_zero_and_identical_particles_give_zero():
    ll = np.random.default_rng(4).normal(0, 5, (7, 3))
    d0 = np.asarray(D.divergence_per_draw(jnp.asarray(ll, jnp.float32), jnp.zeros(7), 0.0)[0])
    np.testing.assert_allclose(d0, 0.0, atol=1e-6)
    same = np.broadcast_to(ll[:1], (7, 3))
    for a in (0.3, 1.0, 2.0):
        d = np.asarray(D.divergence_per_draw(jnp.asarray(same, jnp.float32),
                                             jnp.asarray(np.arange(7.0)), a)[0])
        np.testing.assert_allclose(d, 0.0, atol=1e-6)


def test_divergence_rejects_unknown_estimator():
    with pytest.raises(ValueError, match="estimator"):
        D.divergence(jnp.zeros((2, 2)), jnp.zeros(2), 0.5, "median")
    with pytest.raises(ValueError, match="estimator"):
        D.step_reward_from_draws(jnp.zeros(2), jnp.zeros(2), "median")


def test_step_and_path_reward_hand_computed():
    """Eq. 6 from per-draw divergences (plain mean, or gamma_1-weighted) and a path's reward
    as the weighted sum of its steps', on numbers worked by hand."""
    d = jnp.asarray([1.0, 2.0, 6.0])
    lg = jnp.log(jnp.asarray([1.0, 1.0, 2.0]))  # gamma_1 up to a factor: weights 1/4, 1/4, 1/2
    assert float(D.step_reward_from_draws(d, lg, "mean")) == pytest.approx(3.0)
    assert float(D.step_reward_from_draws(d, lg + 7.0, "eq6")) == pytest.approx(
        0.25 + 0.5 + 3.0, rel=1e-6)
    assert float(D.path_reward(jnp.asarray([1.5, 2.0, 9.0]), jnp.asarray([2.0, 1.0, 0.0]))) \
        == pytest.approx(5.0)
    # the per-draw terms: D itself, or J v_j D_j (3 * (1/4, 1/4, 1/2) * d); their mean is eq. 6
    np.testing.assert_allclose(np.asarray(D.draw_terms(d, lg, "mean")), [1.0, 2.0, 6.0])
    np.testing.assert_allclose(np.asarray(D.draw_terms(d, lg + 7.0, "eq6")),
                               [0.75, 1.5, 9.0], rtol=1e-6)
    with pytest.raises(ValueError, match="estimator"):
        D.draw_terms(d, lg, "median")
    # divergence() is the composition of the two named pieces
    rng = np.random.default_rng(1)
    tab = jnp.asarray(rng.normal(0, 3, (5, 4)), jnp.float32)
    lw = jnp.asarray(rng.normal(0, 1, 5), jnp.float32)
    per, lam = D.divergence_per_draw(tab, lw, 0.5)
    for est in ("mean", "eq6"):
        assert float(D.divergence(tab, lw, 0.5, est)) == float(
            D.step_reward_from_draws(per, lam, est))


@pytest.mark.parametrize("alpha", [0.3, 0.5, 2.0, 3.0])
def test_log_space_divergence_does_not_saturate(alpha):
    """In the joint form ``A_i(alpha)`` is not ``alpha A_i(1)`` (each cell's Bernoulli is
    marginalised after raising to the power), and the map part differs by hundreds of nats
    between particles and draws: D must follow the float64 definition
    ``(log sum_i w_i e^{A_i(alpha)} - alpha log sum_i w_i e^{A_i(1)}) / (alpha - 1)`` there, not
    the linear-space form's floor (about 16 / |alpha - 1|) or cap (80 / (alpha - 1))."""
    rng = np.random.default_rng(2)
    s_, j = 8, 5
    a1 = rng.normal(0, 300, (s_, j))
    a_alpha = alpha * a1 + rng.normal(0, 200, (s_, j))
    lw = rng.normal(0, 1, s_)
    lwn = lw - np_lse(lw)
    ref = (np_lse(lwn[:, None] + a_alpha, axis=0)
           - alpha * np_lse(lwn[:, None] + a1, axis=0)) / (alpha - 1.0)
    assert np.max(np.abs(ref)) > 100 / abs(alpha - 1)
    lam = np_lse(lwn[:, None] + a1, axis=0)
    eps = alpha - 1.0
    eps_y = jnp.asarray(a_alpha - a1 - eps * lam[None, :], jnp.float32)
    y0 = jnp.zeros((s_, j), jnp.float32)  # the alpha -> 1 slope; unused away from 1
    args = (jnp.asarray(lw, jnp.float32), jnp.asarray(a1, jnp.float32), eps_y, y0, alpha)
    got, _ = D.divergence_from_terms(*args, log_space=True)
    np.testing.assert_allclose(np.asarray(got, np.float64), ref, rtol=2e-4, atol=1e-2)
    clipped, _ = D.divergence_from_terms(*args)
    assert np.max(np.abs(np.asarray(clipped) - ref)) > 10.0  # what the clipped form gives
