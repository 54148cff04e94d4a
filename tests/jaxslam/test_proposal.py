"""GMapping's improved proposal (``FilterSpec(proposal="gmapping")``, :mod:`jaxslam.proposal`).

The weights are checked where the exact posterior can be enumerated:

* a Gaussian target, where the fitted Gaussian and the normaliser are exact;
* one step of the filter's proposal (:func:`jaxslam.filter.gmapping_proposal`, the note's
  motion model) from particles at four different prior poses, with a known likelihood of the
  new pose (a position-and-heading fix, Gaussian in the pose): the exact posterior of the new
  pose is a mixture of four components, each the motion prior in its noise coordinates times
  the likelihood, enumerated on a fine grid in float64 NumPy. The weighted mean and variance
  of the GMapping proposal's particles converge to it (within a few standard errors at two
  sample sizes); the uncorrected scheme (each pose moved to the likelihood's peak and weighted
  by the likelihood there, what ``refine_steps`` does with eq. 4) does not.

Where eq. 4 itself is the likelihood its landscape in the pose is rugged at the scale of a cell
(the bilinear occupancy between a wall cell and a free one), the posterior of one step is not
Gaussian there, and GMapping's Gaussian fit is an approximation (``docs/decisions.md``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import filter as F
from jaxslam import motion, proposal, refine
from jaxslam.spec import FilterSpec, GridSpec, Scan, default_params

Z = 4.9  # two-sided normal quantile for 1e-6


def test_gaussian_target_is_fitted_exactly():
    """t(e) = log c + log N(e; m, C): eta = c, and the fit is N(m, C), from any start."""
    m = jnp.asarray([0.7, -1.2], jnp.float32)
    a = np.array([[0.3, 0.1], [0.1, 0.05]])
    cov = jnp.asarray(a @ a.T + 0.01 * np.eye(2), jnp.float32)
    prec = jnp.linalg.inv(cov)
    log_c = 12.5
    log_det = float(np.log(np.linalg.det(np.asarray(cov, np.float64))))

    def target(e):
        d = e - m
        return log_c - 0.5 * d @ prec @ d - math.log(2 * math.pi) - 0.5 * log_det

    # One compiled program for both starts and one for the draws (op by op: 4 s more).
    fitted = jax.jit(lambda s, n: proposal.gaussian_proposal(target, s, 3, n))
    for start in ([0.0, 0.0], [2.0, 1.0]):
        fit = fitted(jnp.asarray(start, jnp.float32), jnp.zeros(2))
        # The Newton steps stop where t no longer changes in float32 (t ~ 12, one ulp 1e-6:
        # |e - m| up to sqrt(2e-6 / 0.12) ~ 4e-3 along the widest direction); the fit from
        # the points around it is exact for a Gaussian target whatever the centre.
        np.testing.assert_allclose(np.asarray(fit.mode), np.asarray(m), atol=4e-3)
        np.testing.assert_allclose(float(fit.log_eta), log_c, atol=1e-4)
        np.testing.assert_allclose(np.asarray(fit.mean), np.asarray(m), atol=1e-5)
        np.testing.assert_allclose(np.asarray(fit.cov), np.asarray(cov), rtol=1e-4, atol=2e-6)
    # the draws follow the fitted Gaussian
    normals = jax.random.normal(jax.random.key(0), (20000, 2))
    draws = jax.jit(jax.vmap(
        lambda n: proposal.gaussian_proposal(target, jnp.zeros(2), 3, n).noise))(normals)
    draws = np.asarray(draws, np.float64)
    se = np.sqrt(np.diag(np.asarray(cov)) / len(draws))
    assert np.all(np.abs(draws.mean(0) - np.asarray(m)) < Z * se)
    np.testing.assert_allclose(np.cov(draws.T), np.asarray(cov), rtol=0.05)


def test_backtracking_tries_the_given_step_fractions():
    """Hand-computed: ``t(e) = -sqrt(1 + |e|^2)`` from ``e = (1, 0)``. The gradient is
    ``(-1 / sqrt 2, 0)`` and the curvature along e1 ``-(1 + 1)^(-3/2) = -1 / (2 sqrt 2)``, so
    the (damped, ``+1e-3``) Newton step is ``(-d, 0)``, ``d = 1.9944``. Of the tried points
    ``1 - f d`` the best is kept: the full step alone lands on -0.994 (``t`` -1.410, a
    climb from -1.414); with a quarter, 0.501 (-1.119) is better; with the halvings, half
    the step lands next to the mode (0.003)."""
    def target(e):
        return -jnp.sqrt(1.0 + e @ e)

    d = (1 / math.sqrt(2)) / (1 / (2 * math.sqrt(2)) + 1e-3)
    start = jnp.asarray([1.0, 0.0], jnp.float32)
    for backtrack, f in (((1.0,), 1.0), ((1.0, 0.25), 0.25), ((1.0, 0.5, 0.25, 0.125), 0.5)):
        mode, _, _ = proposal._newton_mode(target, start, 1, backtrack)
        np.testing.assert_allclose(np.asarray(mode), [1.0 - f * d, 0.0], atol=1e-5)
    assert proposal.BACKTRACK == FilterSpec.proposal_backtrack == (1.0, 0.25)


@pytest.mark.parametrize("bad", [(), (0.0,), (1.0, -0.5), [1.0, 0.25], (1.0, 5.0)])
def test_bad_backtrack_is_refused(bad):
    with pytest.raises(ValueError, match="proposal_backtrack"):
        FilterSpec(grid=GridSpec(10, 10), proposal_backtrack=bad)


# ------------------------------------------------------------------ one step, enumerated

U = np.array([0.1, 0.2])
NOISE = (0.3, 0.05, 0.3, 0.3)  # sigma_d = 0.04, sigma_dphi = 0.09 at U
X0 = np.array([0.45, 0.6, 0.3])
OFFSETS = np.array([[-0.03, 0.0, 0.0], [0.0, 0.02, 0.05], [0.02, -0.01, -0.05],
                    [0.05, 0.03, 0.1]])
FIX = np.array([0.57, 0.64, 0.42])  # the likelihood's centre (x, y, phi)
FIX_SD = np.array([0.015, 0.015, 0.04])
SPEC = FilterSpec(grid=GridSpec(10, 10), n_particles=1, proposal="gmapping", refine_steps=6)
PARAMS = default_params(motion_noise=NOISE)


def _move64(prior, e):
    """The note's motion model in float64 NumPy (turn dphi/2, move d, turn dphi/2)."""
    sd = NOISE[0] * abs(U[0]) + NOISE[1] * abs(U[1])
    sp = NOISE[2] * abs(U[0]) + NOISE[3] * abs(U[1])
    d = U[0] + sd * e[..., 0]
    dphi = U[1] + sp * e[..., 1]
    mid = prior[2] + 0.5 * dphi
    return np.stack([prior[0] + d * np.cos(mid), prior[1] + d * np.sin(mid),
                     prior[2] + dphi], axis=-1)


def _loglik64(x):
    z = (x - FIX) / FIX_SD
    return -0.5 * np.sum(z * z, axis=-1)


def _loglik(x):
    z = (x - jnp.asarray(FIX, jnp.float32)) / jnp.asarray(FIX_SD, jnp.float32)
    return -0.5 * jnp.sum(z * z)


def _exact():
    h = 0.02
    axis = np.arange(-375, 376) * h  # the noise's prior out to 7.5 sigma
    e = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    comps = []
    for off in OFFSETS:
        x = _move64(X0 + off, e)
        t = _loglik64(x) - 0.5 * np.sum(e * e, 1)
        w = np.exp(t - t.max())
        comps.append((math.log(w.sum()) + t.max(), x, w / w.sum()))
    lm = np.array([c[0] for c in comps])
    mix = np.exp(lm - lm.max())
    mix /= mix.sum()
    mean = sum(m * (w[:, None] * x).sum(0) for m, (_, x, w) in zip(mix, comps))
    var = sum(m * (w[:, None] * (x - mean) ** 2).sum(0) for m, (_, x, w) in zip(mix, comps))
    return mean, var, mix


def _weighted(poses, log_w):
    w = np.exp(np.asarray(log_w, np.float64) - np.max(log_w))
    w /= w.sum()
    p = np.asarray(poses, np.float64)
    mean = (w[:, None] * p).sum(0)
    return mean, (w[:, None] * (p - mean) ** 2).sum(0), 1.0 / np.sum(w * w)


def _gmapping(key, replicas, spec, search_loglik=None):
    priors = jnp.asarray(np.repeat(X0 + OFFSETS, replicas, axis=0), jnp.float32)
    k1, k2 = jax.random.split(key)
    starts = jax.random.normal(k1, priors.shape[:1] + (2,))
    draws = jax.random.normal(k2, priors.shape[:1] + (2,))
    fn = jax.jit(jax.vmap(lambda p, s, n: F.gmapping_proposal(
        p, s, n, jnp.asarray(U, jnp.float32), _loglik, PARAMS, spec,
        search_loglik=search_loglik)))
    return fn(priors, starts, draws)


def _shifted_loglik(x):
    """The fix moved by 0.8 of its standard deviation in every coordinate and 30 % narrower:
    a stand-in for eq. 4 on a subset of the returns, whose peak is near, not at, the full
    likelihood's."""
    z = (x - jnp.asarray(FIX + 0.8 * FIX_SD, jnp.float32)) / jnp.asarray(0.7 * FIX_SD,
                                                                          jnp.float32)
    return -0.5 * jnp.sum(z * z)


def _uncorrected(key, replicas):
    """Motion draws moved to the likelihood's peak by Newton steps in the pose, weighted by
    the likelihood at the moved pose (the refined proposal without a correction)."""
    priors = jnp.asarray(np.repeat(X0 + OFFSETS, replicas, axis=0), jnp.float32)
    normals = jax.random.normal(key, priors.shape[:1] + (2,))
    moved = motion.sample_from_normals(priors, jnp.asarray(U, jnp.float32),
                                       PARAMS.motion_noise, normals)

    def refine(x):
        for _ in range(3):
            x = x - jnp.linalg.solve(jax.hessian(_loglik)(x), jax.grad(_loglik)(x))
        return x

    refined = jax.jit(jax.vmap(refine))(moved)
    return refined, jax.vmap(_loglik)(refined)


@pytest.mark.parametrize("variant", ["gmapping", "gmapping-is"])
def test_gmapping_weights_converge_to_the_enumerated_posterior(variant):
    mean, var, mix = _exact()
    assert mix.max() > 3 * mix.min()  # the components' masses differ: the weights matter
    spec = dataclasses.replace(SPEC, proposal=variant)
    for replicas, seed in ((250, 1), (2500, 2)):
        poses, log_w = _gmapping(jax.random.key(seed), replicas, spec)
        m, v, ess = _weighted(poses, log_w)
        assert ess > 0.3 * len(OFFSETS) * replicas
        z_mean = np.abs(m - mean) / np.sqrt(var / ess)
        z_var = np.abs(v - var) / (var * np.sqrt(2.0 / ess))  # SE of a variance, Gaussian
        print(f"\n{variant} S={len(OFFSETS) * replicas} ESS {ess:.0f} z(mean) {np.round(z_mean, 2)}"
              f" z(var) {np.round(z_var, 2)}")
        assert np.all(z_mean < Z) and np.all(z_var < Z), (z_mean, z_var)


def test_a_search_on_an_approximate_likelihood_keeps_the_weights_exact():
    """``FilterSpec.proposal_search_stride``'s principle: the Newton search climbs an
    approximation of the likelihood (here a fix moved by 0.8 standard deviations and narrower,
    :func:`_shifted_loglik`), the fit and ``eta`` use the likelihood itself. The weighted
    mean and variance still converge to the enumerated posterior; fitting to the
    approximation as well (the search's likelihood used throughout) does not."""
    mean, var, _ = _exact()
    poses, log_w = _gmapping(jax.random.key(5), 2500, SPEC, search_loglik=_shifted_loglik)
    m, v, ess = _weighted(poses, log_w)
    assert ess > 0.3 * len(OFFSETS) * 2500
    z_mean = np.abs(m - mean) / np.sqrt(var / ess)
    z_var = np.abs(v - var) / (var * np.sqrt(2.0 / ess))
    print(f"\nsearch on the shifted fix: ESS {ess:.0f} z(mean) {np.round(z_mean, 2)} "
          f"z(var) {np.round(z_var, 2)}")
    assert np.all(z_mean < Z) and np.all(z_var < Z), (z_mean, z_var)
    # the same draws with the approximation as the whole likelihood: far off
    priors = jnp.asarray(np.repeat(X0 + OFFSETS, 2500, axis=0), jnp.float32)
    k1, k2 = jax.random.split(jax.random.key(5))
    starts = jax.random.normal(k1, priors.shape[:1] + (2,))
    draws = jax.random.normal(k2, priors.shape[:1] + (2,))
    wrong = jax.jit(jax.vmap(lambda p, s, n: F.gmapping_proposal(
        p, s, n, jnp.asarray(U, jnp.float32), _shifted_loglik, PARAMS, SPEC)))
    m_bad, _, ess_bad = _weighted(*wrong(priors, starts, draws))
    assert np.max(np.abs(m_bad - mean) / np.sqrt(var / ess_bad)) > 2 * Z


def test_bad_search_stride_is_refused():
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="proposal_search_stride"):
            FilterSpec(grid=GridSpec(10, 10), proposal="gmapping", refine_steps=3,
                       proposal_search_stride=bad)
    # a stride where there is no Newton search to thin is refused, not ignored
    for kind, steps in (("motion", 3), ("gmapping", 0)):
        with pytest.raises(ValueError, match="applies to the Newton search"):
            FilterSpec(grid=GridSpec(10, 10), proposal=kind, refine_steps=steps,
                       proposal_search_stride=2)
    FilterSpec(grid=GridSpec(10, 10), proposal="gmapping-is", refine_steps=1,
               proposal_search_stride=2)


def test_uncorrected_refinement_does_not_converge():
    mean, var, _ = _exact()
    poses, log_w = _uncorrected(jax.random.key(3), 2500)
    m, v, ess = _weighted(poses, log_w)
    z_mean = np.abs(m - mean) / np.sqrt(var / ess)
    rel_var = v / var
    print(f"\nuncorrected: ESS {ess:.0f} z(mean) {np.round(z_mean, 1)} var/exact "
          f"{np.round(rel_var, 4)}")
    # every particle ends on the likelihood's peak: the mean is off by many standard errors
    # and the spread has collapsed
    assert np.max(z_mean) > 2 * Z
    assert np.all(rel_var < 0.01)


@pytest.mark.parametrize("search_stride", [1, 2])
def test_filter_step_uses_the_proposal_and_its_weights(search_stride):
    """F.step with proposal="gmapping" moves each particle by gmapping_proposal (with eq. 4's
    bilinear form as the likelihood) and adds log eta to its log weight; with
    ``proposal_search_stride`` k the Newton search climbs k times eq. 4 on every k-th return
    (built here from the per-return terms), the fit the whole scan."""
    from worlds import box_world

    from experiments.sim.world import SensorConfig, known_map_logodds

    world = box_world()
    sensor = SensorConfig(n_beams=60, r_max=1.5, max_clutter=6)
    spec = FilterSpec(grid=world.grid_spec, sensor=sensor.sensor_spec(), n_particles=3,
                      proposal="gmapping", refine_steps=3, update_map=False,
                      proposal_search_stride=search_stride)
    params = default_params(resample_threshold=0.0, likelihood_temperature=3.0)
    lo = jnp.asarray(known_map_logodds(world, (0.0, 0.0, 0.0), world.grid_spec))
    prior = np.array([[0.4, 0.5, 0.2], [0.41, 0.49, 0.25], [0.6, 0.7, -0.3]], np.float32)
    lw0 = np.log(np.array([0.2, 0.3, 0.5], np.float32))
    state = F.FilterState(jnp.asarray(lw0), jnp.asarray(prior),
                          jnp.broadcast_to(lo, (3,) + lo.shape))
    u = jnp.asarray([0.1, 0.1], jnp.float32)
    scan = Scan(*[jnp.asarray(a) for a in world.simulate_scan(
        np.random.default_rng(0), np.array([0.5, 0.52, 0.25]), sensor)])
    key = jax.random.key(4)
    # jitted, as the filter runs: op by op, the three refinement steps took minutes
    new, info = jax.jit(F.step, static_argnums=5)(key, state, u, scan, params, spec)
    key_motion, _ = jax.random.split(key)
    starts = jax.random.normal(key_motion, (3, 2))
    draws = jax.random.normal(jax.random.fold_in(key_motion, 1), (3, 2))
    terms = refine.bilinear_terms(lo, scan, params, spec, stride=1)

    def loglik(p):
        return jnp.sum(terms(p))

    def search(p):  # every k-th return of the scan, times k
        return search_stride * jnp.sum(terms(p)[::search_stride])

    proposal = jax.jit(lambda p, s0, d: F.gmapping_proposal(
        p, s0, d, u, loglik, params, spec, search_loglik=search if search_stride > 1 else None))
    for i in range(3):
        pose, lw = proposal(state.poses[i], starts[i], draws[i])
        np.testing.assert_allclose(np.asarray(new.poses[i]), np.asarray(pose), atol=1e-6)
        np.testing.assert_allclose(float(info.log_likelihoods[i]), float(lw), rtol=1e-5)
    want = lw0 + np.asarray(info.log_likelihoods)
    want = want - np.log(np.sum(np.exp(want - want.max()))) - want.max()
    np.testing.assert_allclose(np.asarray(new.log_weights), want, atol=1e-5)
    # the log eta of a particle is finite and the weights moved
    assert np.all(np.isfinite(np.asarray(info.log_likelihoods)))


def test_gmapping_with_the_odometry_model_uses_three_noise_coordinates():
    """With ``motion_model="odometry"`` the proposal works in the three normals of the
    rotation-translation-rotation model; on a Gaussian fix it still recovers the exact
    normaliser of a (near-)Gaussian target."""
    spec = FilterSpec(grid=GridSpec(10, 10), n_particles=1, proposal="gmapping",
                      refine_steps=6, motion_model="odometry")
    params = default_params(motion_noise=(0.05, 0.02, 0.1, 0.01))
    inc = jnp.asarray([0.1, 0.01, 0.2], jnp.float32)
    prior = jnp.asarray([0.45, 0.6, 0.3], jnp.float32)

    def loglik(x):
        z = (x - jnp.asarray([0.545, 0.635, 0.49])) / jnp.asarray([0.02, 0.02, 0.05])
        return -0.5 * jnp.sum(z * z)

    pose, log_eta = jax.jit(lambda s, n: F.gmapping_proposal(prior, s, n, inc, loglik, params,
                                                             spec))(jnp.zeros(3), jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(pose))) and np.isfinite(float(log_eta))
    # the normaliser by brute force over the three noise coordinates (float64 grid)
    from jaxslam import odometry

    ax = np.linspace(-6, 6, 121)
    e = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    x = np.asarray(odometry.sample_from_normals(jnp.broadcast_to(prior, (len(e), 3)), inc,
                                                params.motion_noise, jnp.asarray(e, jnp.float32)),
                   np.float64)
    z = (x - np.array([0.545, 0.635, 0.49])) / np.array([0.02, 0.02, 0.05])
    t = -0.5 * np.sum(z * z, 1) - 0.5 * np.sum(e * e, 1) - 1.5 * math.log(2 * math.pi)
    h = ax[1] - ax[0]
    exact = np.log(np.sum(np.exp(t - t.max())) * h ** 3) + t.max()
    assert abs(float(log_eta) - exact) < 0.05, (float(log_eta), exact)


@pytest.mark.parametrize("model, control, noise", [
    ("note", (0.1, 0.3), (0.05, 0.01, 0.02, 0.05)),
    ("odometry", (0.1, 0.01, 0.2), (0.05, 0.02, 0.1, 0.01)),
])
def test_noise_derivatives_chain_rule_matches_autodiff(model, control, noise):
    """proposal.noise_derivatives (the pose-space derivatives carried to the motion noise by
    hand, as the filter's GMapping proposal uses them) against automatic differentiation of
    the target t(e) = l(move(e)) / T + log N(e; 0, I) written out directly."""
    spec = FilterSpec(grid=GridSpec(10, 10), n_particles=1, proposal="gmapping",
                      motion_model=model)
    params = default_params(motion_noise=noise, likelihood_temperature=15.0)
    prior = jnp.asarray([0.45, 0.6, 0.3], jnp.float32)
    u = jnp.asarray(control, jnp.float32)

    def loglik(x):  # smooth, with cross terms and curvature in every coordinate
        return (-((x[0] - 0.5) / 0.002) ** 2 - 300.0 * jnp.sin(4.0 * x[2]) * x[1]
                + 4000.0 * x[0] * x[1] - (x[2] / 0.01) ** 2)

    def pose_derivatives(x):
        return loglik(x), jax.grad(loglik)(x), jax.hessian(loglik)(x)

    d = motion.noise_dim(model)

    def target(e):
        moved = motion.move(prior, u, params.motion_noise, e, model)
        return (loglik(moved) / params.likelihood_temperature - 0.5 * (e @ e)
                - 0.5 * d * math.log(2 * math.pi))

    e = jnp.asarray([0.7, -1.2, 0.4][:d], jnp.float32)
    got = jax.jit(proposal.noise_derivatives(prior, u, pose_derivatives, params, spec))(e)
    want = (target(e), jax.grad(target)(e), jax.hessian(target)(e))
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-4, atol=1e-4)
    assert np.abs(np.asarray(want[2]) + np.eye(d)).max() > 0.1  # the likelihood's part counts


# ------------------------------------------------------------------ extra starts of the search

def _rugged(e):
    """A target with a narrow mode at e_phi = 0 next to a broad prior basin: the bowl of a
    standard normal plus a well of depth 6 and width 0.25 around e_phi = 1.6 (in standard
    deviations): eq. 4's rugged heading in miniature."""
    well = 6.0 * jnp.exp(-0.5 * ((e[1] - 1.6) / 0.25) ** 2)
    return -0.5 * (e @ e) + well


def test_extra_starts_find_the_mode_a_local_search_misses():
    """From the prior mean the Newton steps stay in the bowl (the well is invisible there);
    with starts every 0.5 from -2.5 to 2.5 the search starts at 1.5, inside the well, and
    ends at its mode, which enumeration on a fine grid (float64) puts at the global maximum."""
    start = jnp.zeros(2, jnp.float32)
    grid = np.linspace(-4.0, 4.0, 80001)
    vals = -0.5 * grid ** 2 + 6.0 * np.exp(-0.5 * ((grid - 1.6) / 0.25) ** 2)
    best = grid[np.argmax(vals)]
    assert 1.5 < best < 1.6
    offsets = tuple(float(v) for v in np.arange(-2.5, 2.51, 0.5))
    chosen = proposal.best_start(_rugged, start, offsets, heading=1)
    np.testing.assert_allclose(np.asarray(chosen), [0.0, 1.5], atol=1e-6)
    mode_plain, _, _ = proposal._newton_mode(_rugged, start, 6)
    mode_multi, _, _ = proposal._newton_mode(_rugged, chosen, 6)
    assert abs(float(mode_plain[1])) < 0.05
    np.testing.assert_allclose(float(mode_multi[1]), best, atol=2e-3)
    assert float(_rugged(mode_multi)) > float(_rugged(mode_plain)) + 3.0


def test_extra_starts_keep_the_draw_when_it_is_best():
    """The draw itself is a candidate: where it scores above every grid point it is kept."""
    draw = jnp.asarray([0.2, 1.58], jnp.float32)
    chosen = proposal.best_start(_rugged, draw, (-1.0, 0.0, 1.0), heading=1)
    np.testing.assert_array_equal(np.asarray(chosen), np.asarray(draw))
    assert motion.heading_noise_index("note") == 1
    assert motion.heading_noise_index("odometry") == 2


def test_filter_step_searches_from_the_extra_starts():
    """The filter step takes ``FilterSpec.proposal_starts`` into its search: on a ring of equal
    ranges turned in place, the prior's mean (offset 0, the position at the ring's centre)
    scores above the particles' draws, so the same keys give other poses than without
    starts; both runs give finite poses and weights."""
    grid = GridSpec(40, 40, resolution=0.05, origin_x=-1.0, origin_y=-1.0)
    base = FilterSpec(grid=grid, n_particles=8, proposal="gmapping", refine_steps=2)
    assert base.proposal_starts == ()
    multi = dataclasses.replace(base, proposal_starts=(-1.0, 0.0, 1.0))
    params = default_params()
    m = 16
    ranges = jnp.full((m,), 0.6, jnp.float32)
    bearings = jnp.linspace(-math.pi, math.pi, m, endpoint=False).astype(jnp.float32)
    scan = Scan(ranges=ranges, bearings=bearings, mask=jnp.ones((m,), bool))
    poses = []
    for spec in (base, multi):
        init, step = F.make_filter(spec, donate=False)
        state = init()
        state, _ = step(jax.random.key(1), state, jnp.zeros(2), scan, params)
        state, info = step(jax.random.key(2), state, jnp.asarray([0.0, 0.5]), scan, params)
        assert np.all(np.isfinite(np.asarray(state.poses)))
        assert np.all(np.isfinite(np.asarray(info.log_likelihoods)))
        poses.append(np.asarray(state.poses))
    assert not np.array_equal(poses[0], poses[1])


@pytest.mark.parametrize("bad", [[1.0], (float("nan"),), (1.0, float("inf")), ("a",)])
def test_bad_starts_are_refused(bad):
    with pytest.raises(ValueError, match="proposal_starts"):
        FilterSpec(grid=GridSpec(10, 10), proposal_starts=bad)
