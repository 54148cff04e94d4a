"""The odometry motion model against its closed form (Probabilistic Robotics, table 5.6)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import odometry, se2

ALPHAS = np.array([0.05, 0.02, 0.1, 0.01])


def _table_5_6(pose, odom_a, odom_b, alphas, normals):
    """Table 5.6 in float64 NumPy, written from the book: odometry poses -> a sampled pose.

    ``sample(b^2)`` is ``sqrt(b^2) * normal``; the book subtracts the draw, here it is added
    (the normal is symmetric; the test passes the same normals to both).
    """
    a1, a2, a3, a4 = alphas
    xb, yb, tb = odom_a
    xb2, yb2, tb2 = odom_b
    rot1 = math.atan2(yb2 - yb, xb2 - xb) - tb
    trans = math.hypot(xb - xb2, yb - yb2)
    rot2 = tb2 - tb - rot1
    rot1 = math.remainder(rot1, 2 * math.pi)
    rot2 = math.remainder(rot2, 2 * math.pi)
    h1 = rot1 + math.sqrt(a1 * rot1**2 + a2 * trans**2) * normals[0]
    ht = trans + math.sqrt(a3 * trans**2 + a4 * rot1**2 + a4 * rot2**2) * normals[1]
    h2 = rot2 + math.sqrt(a1 * rot2**2 + a2 * trans**2) * normals[2]
    x, y, t = pose
    return np.array([x + ht * math.cos(t + h1), y + ht * math.sin(t + h1),
                     math.remainder(t + h1 + h2, 2 * math.pi)])


def _np_between(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, math.remainder(b[2] - a[2], 2 * math.pi)])


def test_hand_computed_cases():
    # A forward metre from (1, 2, 90 deg): straight up, no noise needed.
    out = odometry.sample_from_normals(jnp.array([1.0, 2.0, math.pi / 2]),
                                       jnp.array([1.0, 0.0, 0.0]), ALPHAS, jnp.zeros(3))
    np.testing.assert_allclose(out, [1.0, 3.0, math.pi / 2], atol=1e-6)
    # (0, 1, 90 deg): turn 90 deg, move 1, no second turn.
    r1, t, r2 = odometry.decompose(jnp.array([0.0, 1.0, math.pi / 2]))
    np.testing.assert_allclose([r1, t, r2], [math.pi / 2, 1.0, 0.0], atol=1e-6)
    # Noise on the first rotation only: var_rot1 = a2 * 1^2.
    a = np.array([0.1, 0.2, 0.3, 0.4])
    out = odometry.sample_from_normals(jnp.zeros(3), jnp.array([1.0, 0.0, 0.0]), a,
                                       jnp.array([1.0, 0.0, 0.0]))
    e = math.sqrt(0.2)
    np.testing.assert_allclose(out, [math.cos(e), math.sin(e), e], atol=1e-6)
    # Noise on the translation only: var_trans = a3 * 2^2 + a4 * (0 + (pi/2)^2).
    out = odometry.sample_from_normals(jnp.zeros(3), jnp.array([2.0, 0.0, math.pi / 2]), a,
                                       jnp.array([0.0, -1.0, 0.0]))
    ht = 2.0 - math.sqrt(0.3 * 4 + 0.4 * (math.pi / 2) ** 2)
    np.testing.assert_allclose(out, [ht, 0.0, math.pi / 2], atol=1e-6)
    v = odometry.variances(jnp.array([2.0, 0.0, math.pi / 2]), a)
    np.testing.assert_allclose(v, [0.2 * 4, 0.3 * 4 + 0.4 * (math.pi / 2) ** 2,
                                   0.1 * (math.pi / 2) ** 2 + 0.2 * 4], rtol=1e-6)


def test_against_table_5_6_in_float64():
    rng = np.random.default_rng(0)
    for _ in range(200):
        pose = rng.uniform([-5, -5, -math.pi], [5, 5, math.pi])
        odom_a = rng.uniform([-5, -5, -math.pi], [5, 5, math.pi])
        # Forward moves (|rot1| < 90 deg), where the model is table 5.6 exactly.
        heading = odom_a[2] + rng.uniform(-1.4, 1.4)
        dist = rng.uniform(0.01, 1.5)
        odom_b = np.array([odom_a[0] + dist * math.cos(heading),
                           odom_a[1] + dist * math.sin(heading),
                           math.remainder(odom_a[2] + rng.uniform(-2, 2), 2 * math.pi)])
        normals = rng.standard_normal(3)
        expected = _table_5_6(pose, odom_a, odom_b, ALPHAS, normals)
        inc = odometry.increment(jnp.asarray(odom_a), jnp.asarray(odom_b))
        np.testing.assert_allclose(inc, _np_between(odom_a, odom_b), atol=2e-5)
        got = np.asarray(odometry.sample_from_normals(jnp.asarray(pose), inc, ALPHAS,
                                                      jnp.asarray(normals)))
        np.testing.assert_allclose(got[:2], expected[:2], atol=2e-4)
        assert abs(math.remainder(got[2] - expected[2], 2 * math.pi)) < 2e-4


@pytest.mark.parametrize("inc", [[0.3, 0.1, 0.2], [-0.4, 0.05, -0.1], [0.0, 0.0, 0.7],
                                 [0.0, -0.2, 1.5]])
def test_zero_noise_limit_is_the_composition(inc):
    pose = jnp.array([1.0, -2.0, 2.5])
    out = odometry.sample_from_normals(pose, jnp.asarray(inc), np.zeros(4),
                                       jnp.array([1.3, -0.7, 2.0]))
    np.testing.assert_allclose(out, se2.compose(pose, jnp.asarray(inc)), atol=1e-6)
    # Vanishing alphas converge to it linearly.
    for scale in (1e-2, 1e-4):
        out = odometry.sample_from_normals(pose, jnp.asarray(inc), ALPHAS * scale**2,
                                           jnp.array([1.3, -0.7, 2.0]))
        assert float(jnp.max(jnp.abs(out - se2.compose(pose, jnp.asarray(inc))))) < 10 * scale


def test_zero_increment_is_exactly_still_and_gradients_are_finite():
    pose = jnp.array([0.5, 0.5, 0.3])
    out = odometry.sample_from_normals(pose, jnp.zeros(3), ALPHAS, jnp.array([1.0, 1.0, 1.0]))
    # No noise at all: the same as the noise-free composition, to the last bit.
    np.testing.assert_array_equal(out, se2.compose(pose, jnp.zeros(3)))
    np.testing.assert_allclose(out, pose, atol=1e-7)

    def f(alphas, inc):
        return jnp.sum(odometry.sample_from_normals(pose, inc, alphas,
                                                    jnp.array([0.5, -1.0, 0.3])))

    g = jax.grad(f)(jnp.asarray(ALPHAS), jnp.zeros(3))
    assert np.all(np.isfinite(g))


def test_reparameterised_gradient_matches_the_closed_form():
    # x' = cos(sqrt(a2) n) for a forward metre with noise on rot1: dx'/da2 =
    # -sin(sqrt(a2) n) n / (2 sqrt(a2)).
    n = 0.8

    def x_of(a2):
        a = jnp.array([0.0, 1.0, 0.0, 0.0]) * a2
        return odometry.sample_from_normals(jnp.zeros(3), jnp.array([1.0, 0.0, 0.0]), a,
                                            jnp.array([n, 0.0, 0.0]))[0]

    a2 = 0.05
    expected = -math.sin(math.sqrt(a2) * n) * n / (2 * math.sqrt(a2))
    assert float(jax.grad(x_of)(a2)) == pytest.approx(expected, rel=1e-4)


def test_reversing_is_a_negative_translation_not_a_half_turn():
    inc = jnp.array([-0.5, 0.0, 0.0])
    r1, t, r2 = odometry.decompose(inc)
    np.testing.assert_allclose([r1, t, r2], [0.0, -0.5, 0.0], atol=1e-7)
    v1, vt, v2 = odometry.variances(inc, ALPHAS)
    np.testing.assert_allclose([v1, vt, v2], [ALPHAS[1] * 0.25, ALPHAS[2] * 0.25,
                                              ALPHAS[1] * 0.25], rtol=1e-6)


def test_jitter_below_min_trans_does_not_inflate_rotation_noise():
    # 0.1 mm sideways and a 0.5 rad turn: the turn is all rot2's.
    v1, _, v2 = odometry.variances(jnp.array([0.0, 1e-4, 0.5]), ALPHAS)
    assert float(v1) == pytest.approx(ALPHAS[1] * 1e-8, rel=1e-3)
    assert float(v2) == pytest.approx(ALPHAS[0] * 0.25 + ALPHAS[1] * 1e-8, rel=1e-4)


def test_sample_moments_match_the_model():
    n = 200_000
    pose = jnp.array([2.0, 1.0, -0.4])
    inc = jnp.array([0.8, 0.3, 0.6])
    samples = odometry.sample(jax.random.PRNGKey(3), jnp.broadcast_to(pose, (n, 3)), inc,
                              ALPHAS)
    r1, t, r2 = (np.asarray(v, np.float64)
                 for v in odometry.decompose(se2.between(pose, samples)))
    m1, mt, m2 = (float(v) for v in odometry.decompose(inc))
    v1, vt, v2 = (float(v) for v in odometry.variances(inc, ALPHAS))
    for x, mean, var in ((r1, m1, v1), (t, mt, vt), (r2, m2, v2)):
        # Mean within 5 standard errors, variance within 5 standard errors of a variance.
        assert abs(x.mean() - mean) < 5 * math.sqrt(var / n)
        assert abs(x.var() - var) < 5 * var * math.sqrt(2.0 / n)
    # The three noises are independent.
    c = np.corrcoef(np.stack([r1, t, r2]))
    assert np.max(np.abs(c - np.eye(3))) < 0.02


def test_log_density_against_the_closed_form():
    rng = np.random.default_rng(1)
    pose = np.array([0.3, -0.2, 0.9])
    inc = np.array([0.6, -0.2, 0.4])
    normals = rng.standard_normal((5, 3))
    new = odometry.sample_from_normals(jnp.asarray(pose), jnp.asarray(inc), ALPHAS,
                                       jnp.asarray(normals))
    got = np.asarray(odometry.log_density(jnp.asarray(pose), new, jnp.asarray(inc), ALPHAS))
    var = np.asarray([float(v) for v in odometry.variances(jnp.asarray(inc), ALPHAS)])
    expected = np.sum(-0.5 * normals**2 - 0.5 * np.log(2 * np.pi * var), axis=1)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-3)
    # Vectorised over a batch of poses and increments.
    many = odometry.log_density(jnp.broadcast_to(jnp.asarray(pose), (5, 3)), new,
                                jnp.broadcast_to(jnp.asarray(inc), (5, 3)), ALPHAS)
    np.testing.assert_allclose(many, got, rtol=1e-6)
