"""SE(2) helpers and the motion model against hand-computed cases and float64 references.

Statistical checks use bounds with a stated false-failure probability (each below 1e-6).
"""

import math

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from experiments.sim.robot import sample_executed_control
from jaxslam import motion, se2
from jaxslam.se2_np import apply_control as apply_control_np
from jaxslam.se2_np import wrap_angle as wrap_angle_np
from jaxslam.spec import MOTION_NOISE_DEFAULT

finite = st.floats(-10, 10, allow_nan=False)
angle = st.floats(-3 * math.pi, 3 * math.pi, allow_nan=False)
pose_st = st.tuples(finite, finite, angle).map(lambda t: np.array(t))

Z = 5.33  # two-sided normal quantile for 1e-7


def _compose64(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1],
                     float(wrap_angle_np(a[2] + b[2]))])


def _angle_close(a, b, tol):
    return np.all(np.abs(wrap_angle_np(np.asarray(a, float) - np.asarray(b, float))) < tol)


def test_wrap_angle_range_and_values():
    a = np.array([-math.pi, math.pi, 3 * math.pi, -3 * math.pi + 1e-3, 0.5, 7.0])
    w = np.asarray(se2.wrap_angle(a), dtype=np.float64)
    assert np.all((w > -math.pi - 1e-6) & (w <= math.pi + 1e-6))
    assert w[0] == pytest.approx(math.pi, abs=1e-6)  # -pi maps to +pi
    assert w[4] == pytest.approx(0.5, abs=1e-6)
    assert w[5] == pytest.approx(7.0 - 2 * math.pi, abs=1e-5)


@settings(max_examples=40, deadline=None)
@given(pose_st, pose_st)
def test_compose_matches_float64_reference(a, b):
    got = np.asarray(se2.compose(a, b), dtype=np.float64)
    ref = _compose64(a, b)
    assert np.allclose(got[:2], ref[:2], atol=1e-4)
    assert _angle_close(got[2], ref[2], 1e-5)


@settings(max_examples=40, deadline=None)
@given(pose_st, pose_st)
def test_inverse_and_between(a, b):
    ident = np.asarray(se2.compose(a, se2.inverse(a)), dtype=np.float64)
    assert np.allclose(ident[:2], 0, atol=1e-4) and _angle_close(ident[2], 0, 1e-5)
    rel = np.asarray(se2.between(a, b), dtype=np.float64)
    back = _compose64(a, rel)
    assert np.allclose(back[:2], b[:2], atol=2e-4) and _angle_close(back[2], b[2], 1e-5)


def test_batch_shapes_and_transform_points():
    poses = np.zeros((4, 5, 3))
    assert se2.compose(poses, poses).shape == (4, 5, 3)
    pose = np.array([1.0, 2.0, math.pi / 2])
    pts = np.array([[1.0, 0.0], [0.0, 1.0]])
    got = np.asarray(se2.transform_points(pose, pts))
    assert np.allclose(got, [[1.0, 3.0], [0.0, 2.0]], atol=1e-6)


def test_apply_control_hand_computed():
    # turn 45 deg, move 1, turn 45 deg: from the origin facing +x.
    got = np.asarray(se2.apply_control([0.0, 0.0, 0.0], [1.0, math.pi / 2]))
    h = math.sqrt(0.5)
    assert np.allclose(got, [h, h, math.pi / 2], atol=1e-6)
    assert np.allclose(apply_control_np([0.0, 0.0, 0.0], [1.0, math.pi / 2]), [h, h, math.pi / 2])
    # Pure turn does not move.
    assert np.allclose(np.asarray(se2.apply_control([1.0, 2.0, 0.3], [0.0, -0.5])),
                       [1.0, 2.0, -0.2], atol=1e-6)


def test_noise_std_and_log_density_against_scipy():
    a = np.array(MOTION_NOISE_DEFAULT)
    u = np.array([0.1, -0.3])
    sd = 0.05 * 0.1 + 0.01 * 0.3
    sphi = 0.05 * 0.1 + 0.05 * 0.3
    assert np.allclose(np.asarray(motion.noise_std(u, a)), [sd, sphi], rtol=1e-6)
    x = np.array([0.107, -0.31])
    ref = stats.norm.logpdf(x[0], 0.1, sd) + stats.norm.logpdf(x[1], -0.3, sphi)
    assert float(motion.log_density(x, u, a)) == pytest.approx(ref, rel=1e-5)
    # A zero control is exact (zero variance terms are dropped).
    assert float(motion.log_density(np.zeros(2), np.zeros(2), a)) == 0.0


def _check_executed_samples(d_exec, phi_exec, u):
    a = MOTION_NOISE_DEFAULT
    sd = a[0] * abs(u[0]) + a[1] * abs(u[1])
    sphi = a[2] * abs(u[0]) + a[3] * abs(u[1])
    n = d_exec.size
    for x, mu, s in ((d_exec, u[0], sd), (phi_exec, u[1], sphi)):
        assert abs(x.mean() - mu) < Z * s / math.sqrt(n)
        var = x.var(ddof=1)
        lo, hi = stats.chi2.ppf([5e-8, 1 - 5e-8], n - 1) / (n - 1)
        assert lo * s**2 < var < hi * s**2


@pytest.mark.parametrize("u", [(0.1, 0.3), (0.08, -0.05), (0.0, 1.2)])
def test_numpy_simulator_draws_match_the_density(u):
    rng = np.random.default_rng(1)
    ex = sample_executed_control(rng, np.tile(u, (20000, 1)))
    _check_executed_samples(ex[:, 0], ex[:, 1], u)


@pytest.mark.parametrize("u", [(0.1, 0.3), (0.08, -0.05)])
def test_jax_sampler_poses_match_the_density(u):
    n = 20000
    key = jax.random.key(3)
    poses = np.asarray(motion.sample(key, np.zeros((n, 3)), np.tile(u, (n, 1)),
                                     np.array(MOTION_NOISE_DEFAULT)), dtype=np.float64)
    phi_exec = poses[:, 2]
    d_exec = np.hypot(poses[:, 0], poses[:, 1]) * np.sign(np.cos(phi_exec / 2) * poses[:, 0] +
                                                          np.sin(phi_exec / 2) * poses[:, 1])
    _check_executed_samples(d_exec, phi_exec, u)


def test_zero_control_is_noise_free():
    rng = np.random.default_rng(0)
    assert np.all(sample_executed_control(rng, np.zeros((10, 2))) == 0.0)
    p = np.asarray(motion.sample(jax.random.key(0), np.ones((3, 3)), np.zeros((3, 2)),
                                 np.array(MOTION_NOISE_DEFAULT)))
    assert np.allclose(p, 1.0)
