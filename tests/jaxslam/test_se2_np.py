"""The host SE(2) twins (jaxslam.se2_np) against the JAX ones and hand-computed cases."""

import math

import jax.numpy as jnp
import numpy as np

from jaxslam import se2, se2_np


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n),
                            rng.uniform(-math.pi, math.pi, n)])


def test_hand_cases():
    np.testing.assert_allclose(se2_np.compose([1.0, 2.0, math.pi / 2], [1.0, 0.0, math.pi / 2]),
                               [1.0, 3.0, math.pi], atol=1e-12)
    np.testing.assert_allclose(se2_np.apply_control([0.0, 0.0, 0.0], [1.0, math.pi]),
                               [0.0, 1.0, math.pi], atol=1e-12)
    assert se2_np.wrap_angle(-math.pi) == math.pi  # (-pi, pi]
    assert se2_np.wrap_angle(3 * math.pi) == math.pi


def test_inverse_and_between_are_consistent():
    a, b = _poses(50, 1), _poses(50, 2)
    np.testing.assert_allclose(se2_np.compose(a, se2_np.inverse(a)), np.zeros_like(a), atol=1e-12)
    np.testing.assert_allclose(se2_np.compose(a, se2_np.between(a, b)), b, atol=1e-9)


def test_twins_match_jax():
    a, b = _poses(100, 3), _poses(100, 4)
    u = np.column_stack([b[:, 0] / 10, b[:, 2]])
    for f_np, f_jax, args in [(se2_np.compose, se2.compose, (a, b)),
                              (se2_np.inverse, se2.inverse, (a,)),
                              (se2_np.between, se2.between, (a, b)),
                              (se2_np.apply_control, se2.apply_control, (a, u))]:
        want = np.asarray(f_jax(*(jnp.asarray(x, jnp.float32) for x in args)), np.float64)
        got = f_np(*args)
        d = got - want
        d[:, 2] = se2_np.wrap_angle(d[:, 2])
        np.testing.assert_allclose(d, 0.0, atol=2e-5)
