"""The Renyi reward (planning.reward): estimator math against exact enumeration and NumPy
float64, limits in alpha, invariances, the batched form against a plain loop, compile count."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st
from scipy import stats
from scipy.special import logsumexp as np_lse

from jaxslam import measurement, motion, raycast
from jaxslam.filter import FilterState
from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec, default_params
from planning import hypothetical as hy
from planning import reward as R

P_FAIL = 1e-6


# ------------------------------------------------------------------ float64 NumPy references

def np_divergence_per_draw(log_lik, log_w, alpha):
    """D_alpha(Z^j) straight from the definition (eq. 7 and docs/model.md), float64."""
    ll = np.asarray(log_lik, np.float64)
    lw = np.asarray(log_w, np.float64)
    lw = lw - np_lse(lw)
    g1 = np_lse(lw[:, None] + ll, axis=0)
    if alpha == 1.0:
        pi = np.exp(lw[:, None] + ll - g1)
        return np.sum(pi * (ll - g1), axis=0)  # KL(pi || w)
    ga = np_lse(lw[:, None] + alpha * ll, axis=0)
    return (ga - alpha * g1) / (alpha - 1.0)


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
    d = np_divergence_per_draw(np.log(f), np.log(w), alpha)
    mean = np.sum(p * d)
    var = np.sum(p * (d - mean) ** 2)
    eq6_limit = np.sum(p * p * d) / np.sum(p * p)
    return mean, var, eq6_limit


def _toy_draws(rng, n):
    """Scans drawn from the predictive: a particle by weight, then each beam's outcome."""
    w, f, beams = _toy()
    i = rng.choice(3, size=n, p=w)
    o1 = np.array([rng.choice(5, p=beams[0][k]) for k in i])
    o2 = np.array([rng.choice(5, p=beams[1][k]) for k in i])
    return np.log(f[:, o1 * 5 + o2])  # (S, J)


def test_toy_mean_estimator_converges_and_eq6_is_biased():
    alpha = 0.5
    exact, var, eq6_limit = _toy_exact(alpha)
    w, _, _ = _toy()
    rng = np.random.default_rng(0)
    z = stats.norm.isf(P_FAIL / 2)
    rows = []
    errs = []
    for n in (100, 1_000, 10_000, 100_000):
        table = _toy_draws(rng, n)
        est_mean = float(R.divergence(jnp.asarray(table, jnp.float32), jnp.log(w), alpha, "mean"))
        est_eq6 = float(R.divergence(jnp.asarray(table, jnp.float32), jnp.log(w), alpha, "eq6"))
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
    d = np.asarray(R.divergence_per_draw(jnp.asarray(np.log(f), jnp.float32), jnp.log(w), 1.0)[0])
    assert abs(np.sum(p * d) - mi) < 1e-6


# ------------------------------------------------------------------ the estimator math

tables = st.integers(min_value=0, max_value=2 ** 31 - 1)
_per_draw = jax.jit(R.divergence_per_draw)


@hsettings(max_examples=40, deadline=None)
@given(seed=tables, alpha=st.floats(0.0, 3.0))
def test_divergence_matches_float64_definition(seed, alpha):
    rng = np.random.default_rng(seed)
    s, j = 8, 5  # fixed shapes: one compilation
    ll = rng.normal(0, rng.choice([0.1, 3.0, 30.0]), (s, j)) + rng.normal(0, 1000)
    lw = rng.normal(0, 2, s)
    ref = np_divergence_per_draw(ll, lw, alpha)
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
    kl = np_divergence_per_draw(ll, lw, 1.0)
    f = jax.jit(lambda a: R.divergence_per_draw(jnp.asarray(ll, jnp.float32),
                                                jnp.asarray(lw, jnp.float32), a)[0])
    at_one = np.asarray(f(1.0))
    np.testing.assert_allclose(at_one, kl, rtol=1e-5, atol=1e-6)
    for eps in (1e-7, 1e-6, 5e-6, 2e-5, 1e-4, 1e-3, 1e-2):
        for a in (1 - eps, 1 + eps):
            ref = np_divergence_per_draw(ll, lw, a)
            got = np.asarray(f(a))
            np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-6)
            # and within O(eps) of the KL value (d D / d alpha is bounded here)
            assert np.all(np.abs(got - kl) < 10 * eps * (1 + np.abs(kl)) + 1e-5)


def test_alpha_zero_gives_zero_and_identical_particles_give_zero():
    ll = np.random.default_rng(4).normal(0, 5, (7, 3))
    d0 = np.asarray(R.divergence_per_draw(jnp.asarray(ll, jnp.float32), jnp.zeros(7), 0.0)[0])
    np.testing.assert_allclose(d0, 0.0, atol=1e-6)
    same = np.broadcast_to(ll[:1], (7, 3))
    for a in (0.3, 1.0, 2.0):
        d = np.asarray(R.divergence_per_draw(jnp.asarray(same, jnp.float32),
                                             jnp.asarray(np.arange(7.0)), a)[0])
        np.testing.assert_allclose(d, 0.0, atol=1e-6)


def test_divergence_rejects_unknown_estimator():
    with pytest.raises(ValueError, match="estimator"):
        R.divergence(jnp.zeros((2, 2)), jnp.zeros(2), 0.5, "median")
    with pytest.raises(ValueError, match="estimator"):
        R.step_reward_from_draws(jnp.zeros(2), jnp.zeros(2), "median")


def test_step_and_path_reward_hand_computed():
    """Eq. 6 from per-draw divergences (plain mean, or gamma_1-weighted) and a path's reward
    as the weighted sum of its steps', on numbers worked by hand."""
    d = jnp.asarray([1.0, 2.0, 6.0])
    lg = jnp.log(jnp.asarray([1.0, 1.0, 2.0]))  # gamma_1 up to a factor: weights 1/4, 1/4, 1/2
    assert float(R.step_reward_from_draws(d, lg, "mean")) == pytest.approx(3.0)
    assert float(R.step_reward_from_draws(d, lg + 7.0, "eq6")) == pytest.approx(
        0.25 + 0.5 + 3.0, rel=1e-6)
    assert float(R.path_reward(jnp.asarray([1.5, 2.0, 9.0]), jnp.asarray([2.0, 1.0, 0.0]))) \
        == pytest.approx(5.0)
    # divergence() is the composition of the two named pieces
    rng = np.random.default_rng(1)
    tab = jnp.asarray(rng.normal(0, 3, (5, 4)), jnp.float32)
    lw = jnp.asarray(rng.normal(0, 1, 5), jnp.float32)
    per, lam = R.divergence_per_draw(tab, lw, 0.5)
    for est in ("mean", "eq6"):
        assert float(R.divergence(tab, lw, 0.5, est)) == float(
            R.step_reward_from_draws(per, lam, est))


# ------------------------------------------------------------------ schedule and selection

def test_eval_schedule_hand_computed():
    mask = np.zeros((4, 25), bool)
    mask[0, :10] = True
    mask[1, :25] = True
    mask[2, :1] = True
    s = R.RewardSettings(max_eval_steps=10, eval_every=1)
    steps, w = map(np.asarray, R.eval_schedule(jnp.asarray(mask), s))
    np.testing.assert_array_equal(steps[0], np.arange(9, -1, -1))
    np.testing.assert_array_equal(w[0], np.ones(10))
    # 25 steps, E = 10 -> stride 3: 24, 21, ..., 0 (9 steps), the earliest stands for 1
    np.testing.assert_array_equal(steps[1, :9], np.arange(24, -1, -3))
    np.testing.assert_array_equal(w[1], [3] * 8 + [1, 0])
    assert w[1].sum() == 25
    np.testing.assert_array_equal(w[2], [1] + [0] * 9)
    assert w[3].sum() == 0
    s2 = R.RewardSettings(max_eval_steps=4, eval_every=4, step_weights="one")
    steps, w = map(np.asarray, R.eval_schedule(jnp.asarray(mask), s2))
    np.testing.assert_array_equal(steps[0, :3], [9, 5, 1])
    np.testing.assert_array_equal(w[0], [1, 1, 1, 0])
    np.testing.assert_array_equal(steps[1], [24, 17, 10, 3])  # stride ceil(25 / 4) = 7
    s3 = R.RewardSettings(max_eval_steps=4, eval_every=4, step_weights="mean")
    steps3, w3 = map(np.asarray, R.eval_schedule(jnp.asarray(mask), s3))
    np.testing.assert_array_equal(steps3, steps)  # same steps, weights averaging them
    np.testing.assert_allclose(w3[0], [1 / 3, 1 / 3, 1 / 3, 0])
    np.testing.assert_allclose(w3[1], [0.25] * 4)
    np.testing.assert_allclose(w3[2], [1, 0, 0, 0])
    assert w3[3].sum() == 0


def test_select():
    assert R.select([1.0, 5.0, 3.0, 9.0], [True, True, True, False]) == 1
    assert R.select(np.array([2.0, 2.0]), np.array([True, True])) == 0
    with pytest.raises(ValueError, match="no valid"):
        R.select([1.0], [False])
    with pytest.raises(ValueError, match="NaN"):
        R.select([np.nan, 1.0], [True, True])
    with pytest.raises(ValueError, match="same shape"):
        R.select([1.0, 2.0], [True])


def test_settings_validation():
    with pytest.raises(ValueError, match="estimator"):
        R.RewardSettings(estimator="plain")
    with pytest.raises(ValueError, match="n_draws"):
        R.RewardSettings(n_draws=0)
    with pytest.raises(ValueError, match="likelihood"):
        R.RewardSettings(likelihood="exact")


# ------------------------------------------------------------------ a small world

GRID = GridSpec(height=48, width=64, resolution=0.05, origin_x=-1.6, origin_y=-1.2)
SENSOR = SensorSpec(n_beams=90, r_max=1.0, max_clutter=12)
S = 6
SPEC = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=S)
SETTINGS = R.RewardSettings(n_draws=4, max_eval_steps=3, vis_bins=256)
K, L = 4, 5


def _world_map():
    """Well-mapped free space (log-odds at the clamp), a mapped wall segment near x = +1.2
    (right), nothing on the left."""
    lo = np.full(GRID.shape, -7.0, np.float32)
    xs, _ = GRID.cell_centres()
    j = np.argmin(np.abs(xs - 1.2))
    lo[10:38, j:j + 2] = 5.0
    return lo


def _state(pose_sd, lo=None, seed=0, weights=None):
    rng = np.random.default_rng(seed)
    lo = _world_map() if lo is None else lo
    poses = np.zeros((S, 3), np.float32)
    poses[:, :2] = rng.normal(0, pose_sd, (S, 2))
    poses[:, 2] = rng.normal(0, pose_sd, S)
    lw = np.log(np.full(S, 1.0 / S)) if weights is None else np.log(weights)
    return FilterState(jnp.asarray(lw, jnp.float32), jnp.asarray(poses),
                       jnp.asarray(np.broadcast_to(lo, (S,) + GRID.shape).copy()))


def _paths(headings, n_steps=(5, 5, 5, 5), d=0.1):
    ctrl = np.zeros((K, L, 2), np.float32)
    mask = np.zeros((K, L), bool)
    for k, (h, n) in enumerate(zip(headings, n_steps)):
        ctrl[k, 0] = [0.0, h]
        ctrl[k, 1:n, 0] = d
        mask[k, :n] = True
    return ctrl, mask


@pytest.fixture(scope="module")
def reward_fn():
    return R.make_reward(SPEC, SETTINGS)


def test_identical_particles_zero_for_eq7_positive_for_joint():
    lo = np.zeros(GRID.shape, np.float32)  # all unknown
    lo[:, :3] = 5.0
    st_ = _state(0.0, lo=lo)
    ctrl, mask = _paths([0.0, math.pi, 0.5, -0.5])
    params = default_params(motion_noise=(0.0, 0.0, 0.0, 0.0))  # the particles stay identical
    r7 = np.asarray(R.make_reward(SPEC, SETTINGS)(jax.random.key(1), st_, ctrl, mask, params))
    np.testing.assert_allclose(r7, 0.0, atol=1e-5)
    joint = R.make_reward(SPEC, dataclasses.replace(SETTINGS, likelihood="joint"))
    rj = np.asarray(joint(jax.random.key(1), st_, ctrl, mask, params))
    assert np.all(rj > 0.1), rj
    # with every cell known the map has nothing left to learn: the joint reward is near zero
    known = np.where(lo > 0, 7.0, -7.0).astype(np.float32)
    rk = np.asarray(joint(jax.random.key(1), _state(0.0, lo=known), ctrl, mask, params))
    assert np.all(rk < 0.1 * rj), (rk, rj)
    # alpha = 1 (KL) in the joint form is continuous too
    r1 = np.asarray(joint(jax.random.key(1), st_, ctrl, mask, params._replace(alpha=jnp.float32(1))))
    r1e = np.asarray(joint(jax.random.key(1), st_, ctrl, mask,
                           params._replace(alpha=jnp.float32(1.001))))
    np.testing.assert_allclose(r1, r1e, rtol=1e-2)


def test_relocalising_path_beats_featureless_path(reward_fn):
    st_ = _state(0.02)
    # towards the mapped wall (heading 0, it is 1.2 away: in range after 3 steps) vs. away
    ctrl, mask = _paths([0.0, math.pi, 0.0, math.pi])
    r = np.asarray(reward_fn(jax.random.key(2), st_, ctrl, mask, default_params()))
    assert r[0] > 0.5 and r[2] > 0.5, r
    assert r[0] > 10 * r[1] and r[2] > 10 * r[3], r
    assert R.select(r, mask.any(axis=1)) in (0, 2)


def test_common_random_numbers(reward_fn):
    st_ = _state(0.02)
    ctrl, mask = _paths([0.0, 0.0, 0.0, 0.0])
    r = np.asarray(reward_fn(jax.random.key(3), st_, ctrl, mask, default_params()))
    assert np.all(r == r[0])
    indep = R.make_reward(SPEC, dataclasses.replace(SETTINGS, common_random_numbers=False))
    ri = np.asarray(indep(jax.random.key(3), st_, ctrl, mask, default_params()))
    assert len(np.unique(ri)) > 1


def test_permutation_invariance(reward_fn):
    st_ = _state(0.01, weights=np.array([0.3, 0.1, 0.2, 0.15, 0.05, 0.2]))
    lo = np.array(st_.logodds)
    lo[2, 5:9, 5:9] = 3.0  # maps differ too
    st_ = st_._replace(logodds=jnp.asarray(lo))
    ctrl, mask = _paths([0.0, 0.4, -0.4, math.pi], n_steps=(5, 3, 4, 2))
    params = default_params()
    r = np.asarray(reward_fn(jax.random.key(4), st_, ctrl, mask, params))
    perm = np.array([3, 0, 5, 1, 4, 2])
    sp = FilterState(st_.log_weights[perm], st_.poses[perm], st_.logodds[perm])
    rp = np.asarray(reward_fn(jax.random.key(4), sp, ctrl, mask, params))
    np.testing.assert_allclose(rp, r, rtol=1e-5, atol=1e-6)
    assert np.all(r > 0)


def test_compiles_once_across_decisions_and_alpha():
    fn = R.make_reward(SPEC, SETTINGS)
    st_ = _state(0.02)
    c1, m1 = _paths([0.0, 1.0, 2.0, 3.0])
    c2, m2 = _paths([0.3, -1.0, 0.0, 0.0], n_steps=(2, 5, 1, 0))
    fn(jax.random.key(5), st_, c1, m1, default_params())
    fn(jax.random.key(6), st_, c2, m2, default_params(alpha=2.0))
    fn(jax.random.key(7), st_, c2, m2, default_params(alpha=1.0, p_d=0.7))
    assert fn.trace_count() == 1
    assert fn.jitted._cache_size() == 1


def test_alpha_sweep_is_one_vmap(reward_fn):
    st_ = _state(0.02)
    ctrl, mask = _paths([0.0, 0.5, math.pi, -0.5], n_steps=(5, 4, 3, 0))
    base = default_params()
    alphas = jnp.asarray([0.0, 0.5, 1.0, 2.0], jnp.float32)
    swept = jax.vmap(lambda a: reward_fn.jitted(jax.random.key(8), st_, jnp.asarray(ctrl),
                                                jnp.asarray(mask), base._replace(alpha=a)))(alphas)
    for i, a in enumerate(np.asarray(alphas)):
        one = reward_fn(jax.random.key(8), st_, ctrl, mask, default_params(alpha=float(a)))
        np.testing.assert_allclose(np.asarray(swept[i]), np.asarray(one), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(swept[0]), 0.0, atol=1e-5)  # D_0 = 0
    assert np.asarray(swept)[:, 3].tolist() == [0.0] * 4  # no real control


def test_bad_inputs(reward_fn):
    st_ = _state(0.02)
    ctrl, mask = _paths([0.0, 0.5, 1.0, 1.5])
    bad = default_params()._replace(alpha=jnp.float32(-0.5))
    with pytest.raises(ValueError, match="alpha"):
        reward_fn(jax.random.key(0), st_, ctrl, mask, bad)
    with pytest.raises(ValueError, match="alpha"):
        reward_fn(jax.random.key(0), st_, ctrl, mask, bad._replace(alpha=jnp.float32(np.nan)))
    m = mask.copy()
    m[0, 1] = False
    with pytest.raises(ValueError, match="real controls must come first"):
        reward_fn(jax.random.key(0), st_, ctrl, m, default_params())
    with pytest.raises(ValueError, match="mask must have shape"):
        reward_fn(jax.random.key(0), st_, ctrl, mask[:, :2], default_params())
    with pytest.raises(ValueError, match="particles"):
        reward_fn(jax.random.key(0), FilterState(st_.log_weights[:2], st_.poses[:2],
                                                 st_.logodds[:2]), ctrl, mask, default_params())


# ------------------------------------------------------------------ private fast forms

@pytest.mark.parametrize("vis_sigmas", [None, 0.0, 3.0])
def test_fast_likelihood_equals_library(vis_sigmas):
    st_ = _state(0.05, seed=9)
    st_ = st_._replace(poses=st_.poses + jnp.asarray([0.5, 0.0, 0.0]))  # the wall in range
    vspec = R.reward_spec(dataclasses.replace(SPEC, likelihood_vis_sigmas=vis_sigmas), SETTINGS)
    params = default_params()
    lo = st_.logodds
    thr = hy.occupancy_thresholds(lo)

    @jax.jit
    def both(i, key):
        pose = st_.poses[i]
        other = (i + 1) % S
        scan = hy.draw_scan(st_.poses[other], thr[other], hy.draw_noise(key, SENSOR, params),
                            params, SPEC)
        depth = raycast.depth_buffer(pose[:2], lo[i] > 0, vspec.grid, vspec.sensor)
        ref = measurement.log_likelihood(pose, lo[i], depth, scan, params, vspec)
        got = R._log_likelihood_fast(pose, lo.reshape(-1), i * GRID.n_cells, depth, scan,
                                     R._scan_terms(scan, params, SPEC), params, vspec)
        fast_depth = R._depth_buffer_fast(pose[:2], (lo > 0).astype(jnp.uint8).reshape(-1),
                                          i * GRID.n_cells, vspec)
        return ref, got, depth, fast_depth, jnp.sum(scan.mask)

    for i in range(S):
        ref, got, depth, fast_depth, n_ret = map(np.asarray, both(i, jax.random.key(i)))
        assert n_ret > 10
        assert abs(got - ref) <= 1e-5 * abs(ref) + 1e-3, (got, ref)
        same = np.isclose(fast_depth, depth, atol=1e-5)
        assert same.mean() > 0.98
        assert np.all(np.abs(fast_depth - depth)[~same] <= GRID.resolution)


@pytest.mark.parametrize("vis_sigmas", [None, 3.0])
def test_batched_equals_loop(vis_sigmas):
    """The jitted batch against a Python loop over candidates, steps, draws and particles
    using the library's single-item functions and the same random inputs (eq. 4 with and
    without its occlusion test)."""
    spec = dataclasses.replace(SPEC, likelihood_vis_sigmas=vis_sigmas)
    settings = SETTINGS
    st_ = _state(0.03, seed=11, weights=np.array([0.25, 0.1, 0.2, 0.15, 0.1, 0.2]))
    ctrl, mask = _paths([0.0, 0.6, math.pi, -1.0], n_steps=(5, 3, 4, 0))
    params = default_params(alpha=0.7)
    key = jax.random.key(12)
    rnd = R.draw_randomness(key, spec, settings, params, K, L)
    batched = np.asarray(jax.jit(R.reward_from_randomness, static_argnums=(5, 6))(
        rnd, st_, jnp.asarray(ctrl), jnp.asarray(mask), params, spec, settings))

    vspec = R.reward_spec(spec, settings)
    order = np.asarray(R.canonical_order(st_))
    rank = np.argsort(order)
    lw = np.asarray(st_.log_weights, np.float64)
    lw = lw - np_lse(lw)
    cdf = np.cumsum(np.exp(lw[order]))
    cdf /= cdf[-1]
    steps, weights = map(np.asarray, R.eval_schedule(jnp.asarray(mask), settings))
    thr = hy.occupancy_thresholds(st_.logodds)
    move = jax.jit(motion.sample_from_normals)
    depth_fn = jax.jit(raycast.depth_buffer, static_argnums=(2, 3))
    lik_fn = jax.jit(measurement.log_likelihood, static_argnums=(5,))
    scan_fn = jax.jit(hy.draw_scan, static_argnums=(4,))
    for k in range(K):
        poses = [np.asarray(st_.poses[i]) for i in range(S)]
        path = []
        for l_ in range(L):
            if mask[k, l_]:
                poses = [np.asarray(move(poses[i], ctrl[k, l_], params.motion_noise,
                                         rnd.motion_normals[k, l_, rank[i]])) for i in range(S)]
            path.append(poses)
        total = 0.0
        for e in range(settings.max_eval_steps):
            if weights[k, e] == 0:
                continue
            pe = path[steps[k, e]]
            depth = [raycast.widen_depth(depth_fn(
                jnp.asarray(pe[i][:2]), st_.logodds[i] > params.opaque_logodds, vspec.grid,
                vspec.sensor), R.footprint_bins(spec, settings)) for i in range(S)]
            table = np.zeros((S, settings.n_draws))
            for j in range(settings.n_draws):
                a = order[min(np.searchsorted(cdf, float(rnd.pick[k, e, j]), side="right"), S - 1)]
                noise = jax.tree.map(lambda x, k=k, e=e, j=j: x[k, e, j], rnd.noise)
                scan = scan_fn(jnp.asarray(pe[a]), thr[a], noise, params, spec)
                for i in range(S):
                    table[i, j] = float(lik_fn(jnp.asarray(pe[i]), st_.logodds[i], depth[i], scan,
                                               params, vspec))
            total += weights[k, e] * np.mean(np_divergence_per_draw(table, lw, 0.7))
        np.testing.assert_allclose(batched[k], total, rtol=2e-4, atol=1e-5)
    assert batched[3] == 0.0


# ------------------------------------------------------------------ the joint form, enumerated

def _np_joint_divergence(poses, log_w, logodds, scan, params, grid, r_max, alpha):
    """D_alpha(Z) of the joint (pose-and-map) posterior, float64, by enumerating every map.

    The prior is ``w_i prod_n Bernoulli(m_n; r_in)``; a map ``m`` and pose ``theta_i`` give the
    scan the likelihood ``prod_n L_in^{m_n}`` up to factors common to every (i, m), with
    ``L_in = 1 - d_in + d_in S_in`` (eq. 2-3: ``S_in = sum_{z in n} g_n(z) / (lambda c(z))``
    over the returns that land in cell ``n``, ``d_in = P_d`` within ``R_max``). Returns
    ``(D, log gamma_1 without the clutter factor)``.
    """
    p = {k: float(np.asarray(v)) for k, v in params._asdict().items() if k != "motion_noise"}
    h, w = grid.shape
    n_cells = h * w
    maps = ((np.arange(2 ** n_cells)[:, None] >> np.arange(n_cells)[None, :]) & 1).astype(float)
    lw = np.asarray(log_w, np.float64)
    lw = lw - np_lse(lw)
    terms = []  # per particle: log prior(m) + beta-free log f(Z | m) for every map
    for i, pose in enumerate(np.asarray(poses, np.float64)):
        r = 1.0 / (1.0 + np.exp(-np.asarray(logodds[i], np.float64).reshape(-1)))
        s_n = np.zeros(n_cells)
        for rho, b, m in zip(*(np.asarray(a, np.float64) for a in scan[:2]), scan.mask):
            if not m:
                continue
            ex = pose[0] + rho * math.cos(pose[2] + b)
            ey = pose[1] + rho * math.sin(pose[2] + b)
            col = math.floor((ex - grid.origin_x) / grid.resolution)
            row = math.floor((ey - grid.origin_y) / grid.resolution)
            if not (0 <= row < h and 0 <= col < w):
                continue
            cx = grid.origin_x + (col + 0.5) * grid.resolution - pose[0]
            cy = grid.origin_y + (row + 0.5) * grid.resolution - pose[1]
            er = (rho - math.hypot(cx, cy)) / p["sigma_r"]
            eb = math.remainder(b - (math.atan2(cy, cx) - pose[2]), 2 * math.pi) / p["sigma_b"]
            g = math.exp(-0.5 * (er * er + eb * eb)) / (2 * math.pi * p["sigma_r"] * p["sigma_b"])
            lam_c = p["clutter_rate"] * max(rho, 1e-6) / (math.pi * r_max ** 2)
            s_n[row * w + col] += g / lam_c
        xs, ys = grid.cell_centres()
        cx, cy = np.meshgrid(xs, ys)
        d = np.where(np.hypot(cx - pose[0], cy - pose[1]).reshape(-1) <= r_max, p["p_d"], 0.0)
        log_l = np.log(1.0 - d + d * s_n)
        log_prior = maps @ np.log(r) + (1 - maps) @ np.log1p(-r)
        terms.append((lw[i] + log_prior, maps @ log_l))
    prior = np.concatenate([t[0] for t in terms])
    loglik = np.concatenate([t[1] for t in terms])
    g1 = np_lse(prior + loglik)
    if alpha == 1.0:
        post = np.exp(prior + loglik - g1)
        return float(np.sum(post * (loglik - g1))), float(g1)
    ga = np_lse(prior + alpha * loglik)
    return float((ga - alpha * g1) / (alpha - 1.0)), float(g1)


TOY_GRID = GridSpec(height=3, width=4, resolution=0.1, origin_x=-0.2, origin_y=-0.15)
TOY_SENSOR = SensorSpec(n_beams=3, r_max=0.3, max_clutter=2, n_vis_bins=64)


def _toy_scans():
    """Every subset of five candidate returns (32 scans): two land in one cell, one beyond the
    grid, one in a cell near the edge of the range."""
    cand = [(0.12, 0.3), (0.125, 0.33), (0.07, -2.2), (0.29, 1.1), (0.2, -0.9)]
    m = TOY_SENSOR.max_returns
    scans = []
    for bits in range(2 ** len(cand)):
        rng_ = np.zeros(m, np.float32)
        brg = np.zeros(m, np.float32)
        mask = np.zeros(m, bool)
        for k, (rho, b) in enumerate(cand):
            if bits >> k & 1:
                rng_[k], brg[k], mask[k] = rho, b, True
        scans.append((rng_, brg, mask))
    return [np.stack(a) for a in zip(*scans)]


@pytest.mark.parametrize("alpha", [0.5, 1.0, 2.0])
def test_joint_divergence_matches_enumeration(alpha):
    """Two particles, 12 cells (every one of the 4096 maps enumerated), 32 scans."""
    spec = FilterSpec(grid=TOY_GRID, sensor=TOY_SENSOR, n_particles=2)
    settings = R.RewardSettings(likelihood="joint", vis_bins=64)
    vspec = R.reward_spec(spec, settings)
    params = default_params(sigma_r=0.02, sigma_b=0.05, clutter_rate=2.0, alpha=alpha)
    poses = jnp.asarray([[0.01, 0.0, 0.0], [-0.02, 0.015, 0.1]], jnp.float32)
    rng = np.random.default_rng(5)
    logodds = jnp.asarray(rng.uniform(-2.5, -0.1, (2,) + TOY_GRID.shape), jnp.float32)
    log_w = jnp.log(jnp.asarray([0.6, 0.4], jnp.float32))
    ranges, bearings, mask = _toy_scans()
    scans = Scan(jnp.asarray(ranges), jnp.asarray(bearings), jnp.asarray(mask))
    opaque = (logodds > params.opaque_logodds).astype(jnp.uint8).reshape(-1)
    depth = jax.vmap(R._depth_buffer_fast, in_axes=(0, None, 0, None))(
        poses[:, :2], opaque, jnp.arange(2, dtype=jnp.int32) * TOY_GRID.n_cells, vspec)
    assert np.all(np.asarray(depth) > 1.0)  # nothing opaque: visible = within R_max
    tables = R._joint_cell_tables(logodds, params, params.alpha - 1.0)
    d, lam = jax.jit(R.joint_divergence_per_draw, static_argnums=(7, 8))(
        poses, log_w, logodds, depth, scans, tables, params, vspec, "particle")
    d, lam = np.asarray(d, np.float64), np.asarray(lam, np.float64)
    for k in range(len(ranges)):
        scan = Scan(ranges[k], bearings[k], mask[k])
        want, g1 = _np_joint_divergence(poses, log_w, logodds, scan, params, TOY_GRID,
                                        TOY_SENSOR.r_max, alpha)
        lc = sum(math.log(float(params.clutter_rate) * max(float(r_), 1e-6)
                          / (math.pi * TOY_SENSOR.r_max ** 2))
                 for r_, m_ in zip(ranges[k], mask[k]) if m_)
        assert abs(d[k] - want) <= 2e-4 * (1 + abs(want)), (k, d[k], want)
        assert abs(lam[k] - (g1 + lc)) <= 2e-4 * (1 + abs(g1 + lc)), (k, lam[k], g1 + lc)
    assert d[0] == pytest.approx(_np_joint_divergence(
        poses, log_w, logodds, Scan(ranges[0], bearings[0], mask[0]), params, TOY_GRID,
        TOY_SENSOR.r_max, alpha)[0], abs=1e-5)  # the empty scan: the free-space part alone
    assert np.ptp(d) > 0.05  # the scans carry information: D differs between them


def test_joint_shared_base_equals_particle_base_when_particles_agree():
    spec = FilterSpec(grid=TOY_GRID, sensor=TOY_SENSOR, n_particles=2)
    vspec = R.reward_spec(spec, R.RewardSettings(likelihood="joint", vis_bins=64))
    params = default_params(sigma_r=0.02, sigma_b=0.05, clutter_rate=2.0, alpha=0.5)
    pose = jnp.asarray([[0.01, 0.0, 0.0]] * 2, jnp.float32)
    lo = jnp.asarray(np.broadcast_to(np.random.default_rng(6).uniform(-2.5, -0.1, TOY_GRID.shape),
                                     (2,) + TOY_GRID.shape), jnp.float32)
    ranges, bearings, mask = _toy_scans()
    scans = Scan(jnp.asarray(ranges), jnp.asarray(bearings), jnp.asarray(mask))
    depth = jnp.full((2, 64), 1e6, jnp.float32)
    tables = R._joint_cell_tables(lo, params, params.alpha - 1.0)
    lw = jnp.log(jnp.asarray([0.3, 0.7], jnp.float32))
    a = R.joint_divergence_per_draw(pose, lw, lo, depth, scans, tables, params, vspec, "particle")
    b = R.joint_divergence_per_draw(pose, lw, lo, depth, scans, tables, params, vspec, "shared")
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), rtol=1e-6, atol=1e-6)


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
    got, _ = R.divergence_from_terms(*args, log_space=True)
    np.testing.assert_allclose(np.asarray(got, np.float64), ref, rtol=2e-4, atol=1e-2)
    clipped, _ = R.divergence_from_terms(*args)
    assert np.max(np.abs(np.asarray(clipped) - ref)) > 10.0  # what the clipped form gives
