"""The batched Renyi reward (planning.reward) and its settings (planning.reward_settings): the
schedule of evaluated steps by hand, selection, invariances, the batched form against a plain
loop, the private fast likelihood against the library's, compile count."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import npref
import numpy as np
import pytest
from scipy.special import logsumexp as np_lse

from jaxslam import measurement, motion, raycast
from jaxslam.filter import FilterState
from jaxslam.spec import FilterSpec, GridSpec, SensorSpec, default_params
from planning import hypothetical as hy
from planning import reward as R
from planning import reward_settings as RS

# ------------------------------------------------------------------ schedule and selection

def test_eval_schedule_hand_computed():
    mask = np.zeros((4, 25), bool)
    mask[0, :10] = True
    mask[1, :25] = True
    mask[2, :1] = True
    s = RS.RewardSettings(max_eval_steps=10, eval_every=1)
    steps, w = map(np.asarray, RS.eval_schedule(jnp.asarray(mask), s))
    np.testing.assert_array_equal(steps[0], np.arange(9, -1, -1))
    np.testing.assert_array_equal(w[0], np.ones(10))
    # 25 steps, E = 10 -> stride 3: 24, 21, ..., 0 (9 steps), the earliest stands for 1
    np.testing.assert_array_equal(steps[1, :9], np.arange(24, -1, -3))
    np.testing.assert_array_equal(w[1], [3] * 8 + [1, 0])
    assert w[1].sum() == 25
    np.testing.assert_array_equal(w[2], [1] + [0] * 9)
    assert w[3].sum() == 0
    s2 = RS.RewardSettings(max_eval_steps=4, eval_every=4, step_weights="one")
    steps, w = map(np.asarray, RS.eval_schedule(jnp.asarray(mask), s2))
    np.testing.assert_array_equal(steps[0, :3], [9, 5, 1])
    np.testing.assert_array_equal(w[0], [1, 1, 1, 0])
    np.testing.assert_array_equal(steps[1], [24, 17, 10, 3])  # stride ceil(25 / 4) = 7
    s3 = RS.RewardSettings(max_eval_steps=4, eval_every=4, step_weights="mean")
    steps3, w3 = map(np.asarray, RS.eval_schedule(jnp.asarray(mask), s3))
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
        RS.RewardSettings(estimator="plain")
    with pytest.raises(ValueError, match="n_draws"):
        RS.RewardSettings(n_draws=0)
    with pytest.raises(ValueError, match="likelihood"):
        RS.RewardSettings(likelihood="exact")


# ------------------------------------------------------------------ a small world

GRID = GridSpec(height=48, width=64, resolution=0.05, origin_x=-1.6, origin_y=-1.2)
SENSOR = SensorSpec(n_beams=90, r_max=1.0, max_clutter=12)
S = 6
SPEC = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=S)
SETTINGS = RS.RewardSettings(n_draws=4, max_eval_steps=3, vis_bins=256)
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
    vspec = RS.reward_spec(dataclasses.replace(SPEC, likelihood_vis_sigmas=vis_sigmas), SETTINGS)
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
        trig = (jnp.cos(pose[2]), jnp.sin(pose[2]))
        got = R._log_likelihood_fast(pose, trig, jax.nn.sigmoid(lo).reshape(-1),
                                     i * GRID.n_cells, depth, scan,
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


_move = jax.jit(motion.sample_from_normals)


def _loop_path(st_, ctrl, mask, normals, rank, params, prediction):
    """The particles' poses after each control of one candidate, one particle and step at a
    time (the loop references below): ``path[l][i]``. ``normals (L, S, 2)`` in canonical
    order (``rank`` maps a particle to its slot); ``"one_step"`` draws only that step's noise
    and moves on noise-free."""
    poses = [np.asarray(st_.poses[i]) for i in range(S)]
    path = []
    for l_ in range(ctrl.shape[0]):
        if mask[l_]:
            moved = [np.asarray(_move(poses[i], ctrl[l_], params.motion_noise,
                                      normals[l_, rank[i]])) for i in range(S)]
            if prediction == "one_step":  # this step's noise only; noise-free onwards
                path.append(moved)
                poses = [np.asarray(_move(poses[i], ctrl[l_], params.motion_noise,
                                          np.zeros(2, np.float32))) for i in range(S)]
                continue
            poses = moved
        path.append(poses)
    return path


@pytest.mark.parametrize(("vis_sigmas", "temperature", "prediction", "occupancy"),
                         [(None, 1.0, "open_loop", "map"), (3.0, 1.0, "open_loop", "map"),
                          (None, 15.0, "open_loop", "map"), (None, 15.0, "one_step", "map"),
                          (None, 1.0, "open_loop", "not-free")])
def test_batched_equals_loop(vis_sigmas, temperature, prediction, occupancy):
    """The jitted batch against a Python loop over candidates, steps, draws and particles
    using the library's single-item functions and the same random inputs (eq. 4 with and
    without its occlusion test; tempered by T as the filter's weights are: the posterior is
    ``w_i f_ij^(1/T)``; the particles predicted open loop, or noise-free up to the step and
    one step's noise there; eq. 4 on the filter's ``likelihood_occupancy``)."""
    spec = dataclasses.replace(SPEC, likelihood_vis_sigmas=vis_sigmas,
                               likelihood_occupancy=occupancy)
    settings = dataclasses.replace(SETTINGS, prediction=prediction)
    st_ = _state(0.03, seed=11, weights=np.array([0.25, 0.1, 0.2, 0.15, 0.1, 0.2]))
    ctrl, mask = _paths([0.0, 0.6, math.pi, -1.0], n_steps=(5, 3, 4, 0))
    params = default_params(alpha=0.7, likelihood_temperature=temperature)
    key = jax.random.key(12)
    rnd = R.draw_randomness(key, spec, settings, params, K, L)
    batched = np.asarray(jax.jit(R.reward_from_randomness, static_argnums=(5, 6))(
        rnd, st_, jnp.asarray(ctrl), jnp.asarray(mask), params, spec, settings))
    with_draws, draws = map(np.asarray, jax.jit(
        R.reward_from_randomness, static_argnums=(5, 6, 7))(
        rnd, st_, jnp.asarray(ctrl), jnp.asarray(mask), params, spec, settings, True))

    vspec = RS.reward_spec(spec, settings)
    order = np.asarray(R.canonical_order(st_))
    rank = np.argsort(order)
    lw = np.asarray(st_.log_weights, np.float64)
    lw = lw - np_lse(lw)
    cdf = np.cumsum(np.exp(lw[order]))
    cdf /= cdf[-1]
    steps, weights = map(np.asarray, RS.eval_schedule(jnp.asarray(mask), settings))
    thr = hy.occupancy_thresholds(st_.logodds)
    depth_fn = jax.jit(raycast.depth_buffer, static_argnums=(2, 3))
    lik_fn = jax.jit(measurement.log_likelihood, static_argnums=(5,))
    scan_fn = jax.jit(hy.draw_scan, static_argnums=(4,))
    for k in range(K):
        path = _loop_path(st_, ctrl[k], mask[k], rnd.motion_normals[k], rank, params, prediction)
        total = 0.0
        per_draw = np.zeros(settings.n_draws)
        for e in range(settings.max_eval_steps):
            if weights[k, e] == 0:
                continue
            pe = path[steps[k, e]]
            depth = [raycast.widen_depth(depth_fn(
                jnp.asarray(pe[i][:2]), st_.logodds[i] > params.opaque_logodds, vspec.grid,
                vspec.sensor), RS.footprint_bins(spec, settings)) for i in range(S)]
            table = np.zeros((S, settings.n_draws))
            for j in range(settings.n_draws):
                a = order[min(np.searchsorted(cdf, float(rnd.pick[k, e, j]), side="right"), S - 1)]
                noise = jax.tree.map(lambda x, k=k, e=e, j=j: x[k, e, j], rnd.noise)
                scan = scan_fn(jnp.asarray(pe[a]), thr[a], noise, params, spec)
                for i in range(S):
                    table[i, j] = float(lik_fn(jnp.asarray(pe[i]), st_.logodds[i], depth[i], scan,
                                               params, vspec))
            d = npref.divergence_per_draw(table / temperature, lw, 0.7)
            total += weights[k, e] * np.mean(d)
            per_draw += weights[k, e] * d
        np.testing.assert_allclose(batched[k], total, rtol=2e-4, atol=1e-5)
        # each draw's path reward alone (the planner's Monte Carlo tie test)
        np.testing.assert_allclose(draws[k], per_draw, rtol=2e-4, atol=1e-5)
    assert batched[3] == 0.0 and np.all(draws[3] == 0.0)
    np.testing.assert_array_equal(with_draws, batched)
    if occupancy != "map":  # the option reaches the reward: the note's eq. 4 scores otherwise
        note = np.asarray(jax.jit(R.reward_from_randomness, static_argnums=(5, 6))(
            rnd, st_, jnp.asarray(ctrl), jnp.asarray(mask), params,
            dataclasses.replace(spec, likelihood_occupancy="map"), settings))
        assert np.max(np.abs(note - batched)) > 1e-3


def test_joint_batched_equals_loop():
    """The joint form through the jitted batch (evaluated steps one at a time, the particles'
    windows and stencils in loops) against a Python loop over candidates and evaluated steps:
    the same random inputs, the scans drawn one at a time, each particle's depth buffer cast
    alone, and the per-draw divergences of :func:`planning.joint_reward.joint_divergence_per_draw`
    (itself checked against an enumeration of every map in ``test_joint_reward.py``)."""
    from planning import joint_reward as JR

    settings = dataclasses.replace(SETTINGS, likelihood="joint")
    lo = _world_map().copy()
    lo[:, GRID.width // 2:] = 0.0  # half the map unknown: the map part has something to learn
    st_ = _state(0.03, lo=lo, seed=13, weights=np.array([0.25, 0.1, 0.2, 0.15, 0.1, 0.2]))
    ctrl, mask = _paths([0.0, 0.6, math.pi, -1.0], n_steps=(5, 3, 4, 0))
    params = default_params(alpha=0.7)
    rnd = R.draw_randomness(jax.random.key(14), SPEC, settings, params, K, L)
    batched = np.asarray(jax.jit(R.reward_from_randomness, static_argnums=(5, 6))(
        rnd, st_, jnp.asarray(ctrl), jnp.asarray(mask), params, SPEC, settings))
    with_draws, draws = map(np.asarray, jax.jit(
        R.reward_from_randomness, static_argnums=(5, 6, 7))(
        rnd, st_, jnp.asarray(ctrl), jnp.asarray(mask), params, SPEC, settings, True))

    vspec = RS.reward_spec(SPEC, settings)
    order = np.asarray(R.canonical_order(st_))
    rank = np.argsort(order)
    lw = np.asarray(st_.log_weights - jax.scipy.special.logsumexp(st_.log_weights))
    cdf = np.cumsum(np.exp(lw[order].astype(np.float64)))
    cdf /= cdf[-1]
    steps, weights = map(np.asarray, RS.eval_schedule(jnp.asarray(mask), settings))
    thr = hy.occupancy_thresholds(st_.logodds)
    opaque = (st_.logodds > params.opaque_logodds).astype(jnp.uint8).reshape(-1)
    tables = JR.joint_cell_tables(st_.logodds, params, params.alpha - 1.0)
    depth_fn = jax.jit(R._depth_buffer_fast, static_argnums=(3,))
    scan_fn = jax.jit(hy.draw_scan, static_argnums=(4,))
    joint_fn = jax.jit(JR.joint_divergence_per_draw, static_argnums=(7,))
    for k in range(K):
        path = _loop_path(st_, ctrl[k], mask[k], rnd.motion_normals[k], rank, params,
                          "open_loop")
        total = 0.0
        per_draw = np.zeros(settings.n_draws)
        for e in range(settings.max_eval_steps):
            if weights[k, e] == 0:
                continue
            pe = np.stack(path[steps[k, e]])
            depth = jnp.stack([raycast.widen_depth(
                depth_fn(jnp.asarray(pe[i, :2]), opaque, i * GRID.n_cells, vspec),
                RS.footprint_bins(SPEC, settings)) for i in range(S)])
            scans = []
            for j in range(settings.n_draws):
                a = order[min(np.searchsorted(cdf, float(rnd.pick[k, e, j]), side="right"), S - 1)]
                noise = jax.tree.map(lambda x, k=k, e=e, j=j: x[k, e, j], rnd.noise)
                scans.append(scan_fn(jnp.asarray(pe[a]), thr[a], noise, params, SPEC))
            scans = jax.tree.map(lambda *x: jnp.stack(x), *scans)
            d, _ = joint_fn(jnp.asarray(pe), jnp.asarray(lw), st_.logodds, depth, scans,
                            tables, params, vspec)
            total += weights[k, e] * float(np.mean(np.asarray(d, np.float64)))
            per_draw += weights[k, e] * np.asarray(d, np.float64)
        if mask[k].any():  # half the map unknown: far from the all-known limit of 0
            assert total > 1.0
        np.testing.assert_allclose(batched[k], total, rtol=2e-4, atol=1e-5)
        np.testing.assert_allclose(draws[k], per_draw, rtol=2e-4, atol=1e-4)
    assert batched[3] == 0.0 and np.all(draws[3] == 0.0)
    np.testing.assert_allclose(with_draws, batched, rtol=1e-6)
