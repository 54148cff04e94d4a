"""The filter's diversity and calibration diagnostics: StepInfo's unique ancestors, the pose
moments and the chi-square region test, against hand-computed cases and float64 NumPy."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxslam import filter as F
from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec, default_params


def test_pose_in_region_hand_computed():
    mean = jnp.asarray([0.0, 0.0, math.pi - 0.01])
    cov = jnp.diag(jnp.asarray([1.0, 4.0, 0.01]))
    # chi-square(3) 95 %: 7.8147; chi-square(2): 5.9915
    cases = [([2.0, 0.0, math.pi - 0.01], 3, True),    # m2 = 4
             ([3.0, 0.0, math.pi - 0.01], 3, False),   # 9
             ([0.0, 5.5, math.pi - 0.01], 3, True),    # 7.5625
             ([0.0, 5.7, math.pi - 0.01], 3, False),   # 8.1225
             ([0.0, 0.0, -math.pi + 0.01], 3, True),   # heading 0.02 off across the wrap: 0.04
             ([0.0, 0.0, -math.pi + 0.27], 3, False),  # 0.28 off: 7.84
             ([2.3, 0.0, 0.0], 2, True),               # position only: 5.29
             ([2.5, 0.0, 0.0], 2, False)]              # 6.25
    for true, dims, want in cases:
        got = bool(F.pose_in_region(mean, cov, jnp.asarray(true), dims=dims))
        assert got == want, (true, dims)
    # a collapsed cloud holds its mean only
    assert bool(F.pose_in_region(mean, jnp.zeros((3, 3)), mean))
    assert not bool(F.pose_in_region(mean, jnp.zeros((3, 3)), mean + jnp.asarray([1e-4, 0, 0])))
    with pytest.raises(ValueError, match="dims"):
        F.pose_in_region(mean, cov, mean, dims=1)
    with pytest.raises(ValueError, match="level"):
        F.pose_in_region(mean, cov, mean, level=1.0)


def test_pose_in_region_covers_95_percent_of_gaussian_draws():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 3)) * np.array([0.02, 0.01, 0.003])[:, None]
    cov = a @ a.T + np.diag([1e-5, 1e-5, 1e-6])
    mean = np.array([1.0, -2.0, 0.4])
    n = 20000
    draws = rng.multivariate_normal(mean, cov, n)
    inside = np.asarray(F.pose_in_region(jnp.asarray(mean, jnp.float32),
                                         jnp.asarray(cov, jnp.float32),
                                         jnp.asarray(draws, jnp.float32)))
    # binomial(20000, 0.95): standard deviation 0.0015; 5 of them
    assert abs(inside.mean() - 0.95) < 5 * math.sqrt(0.95 * 0.05 / n)
    # and at another level through SciPy's quantile
    inside80 = np.asarray(F.pose_in_region(jnp.asarray(mean, jnp.float32),
                                           jnp.asarray(cov, jnp.float32),
                                           jnp.asarray(draws, jnp.float32), level=0.8))
    assert abs(inside80.mean() - 0.8) < 5 * math.sqrt(0.8 * 0.2 / n)
    assert stats.chi2.ppf(0.95, 3) == pytest.approx(7.814727903251178)


def test_pose_moments_against_float64():
    rng = np.random.default_rng(1)
    poses = np.column_stack([rng.normal(0.5, 0.1, 7), rng.normal(-1, 0.2, 7),
                             math.pi + rng.normal(0, 0.05, 7)])
    poses[:, 2] = (poses[:, 2] + math.pi) % (2 * math.pi) - math.pi  # straddles the wrap
    lw = rng.normal(0, 1, 7)
    mean, cov = F.pose_moments(jnp.asarray(poses, jnp.float32), jnp.asarray(lw, jnp.float32))
    w = np.exp(lw - lw.max())
    w /= w.sum()
    phi = math.atan2(np.sum(w * np.sin(poses[:, 2])), np.sum(w * np.cos(poses[:, 2])))
    want_mean = np.array([w @ poses[:, 0], w @ poses[:, 1], phi])
    dev = np.column_stack([poses[:, 0] - want_mean[0], poses[:, 1] - want_mean[1],
                           (poses[:, 2] - phi + math.pi) % (2 * math.pi) - math.pi])
    want_cov = (w[:, None] * dev).T @ dev
    np.testing.assert_allclose(np.asarray(mean), want_mean, atol=1e-5)
    np.testing.assert_allclose(np.asarray(cov), want_cov, rtol=1e-3, atol=1e-8)


def test_unique_ancestors_counts_the_survivors():
    grid = GridSpec(height=20, width=20, resolution=0.05, origin_x=-0.5, origin_y=-0.5)
    sensor = SensorSpec(n_beams=8, max_clutter=2)
    spec = FilterSpec(grid=grid, sensor=sensor, n_particles=12, update_map=False)
    m = sensor.max_returns
    scan = Scan(jnp.full((m,), 0.1), jnp.zeros((m,)), jnp.zeros((m,), bool))
    state = F.init_state(spec)
    # uneven prior weights: particle 0 holds 0.9 of the mass
    lw = np.full(12, math.log(0.1 / 11))
    lw[0] = math.log(0.9)
    state = state._replace(log_weights=jnp.asarray(lw, jnp.float32))
    u = jnp.asarray([0.1, 0.2], jnp.float32)
    keep = default_params(resample_threshold=0.0)
    step = jax.jit(F.step, static_argnums=(5,))  # as the filter runs it (op by op: 15 s)
    _, info = step(jax.random.key(0), state, u, scan, keep, spec)
    assert not bool(info.resampled) and int(info.unique_ancestors) == 12
    new, info = step(jax.random.key(0), state, u, scan, default_params(), spec)
    assert bool(info.resampled)
    # the moved poses are distinct, so the distinct poses after resampling are the ancestors
    n_unique = len(np.unique(np.round(np.asarray(new.poses), 7), axis=0))
    assert int(info.unique_ancestors) == n_unique
    # systematic resampling gives particle 0 floor or ceil of 0.9 * 12 copies
    assert n_unique in (12 - 10 + 1, 12 - 11 + 1)
    assert float(info.ess) == pytest.approx(1.0 / (0.81 + 11 * (0.1 / 11) ** 2), rel=1e-5)


def test_pose_coverage_of_a_run_against_numpy_from_the_particles(tmp_path):
    """``map_log``'s ``pose_covered`` (the series behind ``pose_coverage_95``) against float64
    NumPy from the particle set itself: the weighted mean and covariance of the particles after
    each step, the true pose carried into the map frame by hand (rotation by minus the start
    heading), the chi-square(3) 95 % quantile of SciPy."""
    from experiments.mapping import filter_spec_for_log, map_log, simulate_log

    steps = 8
    log = simulate_log(tmp_path / "log.npz", "loop", seed=0, steps=steps)
    spec = filter_spec_for_log(log, n_particles=16, proposal="gmapping", refine_steps=2)
    params = log.sensor.params()._replace(likelihood_temperature=jnp.float32(15.0))
    key = jax.random.PRNGKey(3)
    result = map_log(key, log, params, spec, steps=steps)
    # The same steps one by one (map_log runs a log shorter than its chunk as scans of one),
    # keeping the particles.
    controls = np.concatenate([np.zeros((1, 2), np.float32),
                               np.asarray(log.controls, np.float32)[:steps]])
    run = jax.jit(F.run, static_argnums=(5,))
    state = F.init_state(spec)
    keys = jax.random.split(key, steps + 1)
    x0, y0, h0 = np.asarray(log.start_pose, np.float64)
    q = stats.chi2.ppf(0.95, 3)
    want = []
    for k in range(steps + 1):
        scan = Scan(*[jnp.asarray(np.asarray(a)[k:k + 1]) for a in log.scans])
        state, _, _ = run(keys[k], state, jnp.asarray(controls[k:k + 1]), scan, params, spec)
        poses = np.asarray(state.poses, np.float64)
        lw = np.asarray(state.log_weights, np.float64)
        w = np.exp(lw - lw.max())
        w /= w.sum()
        tx, ty, th = np.asarray(log.true_poses[k], np.float64)
        c, s = math.cos(h0), math.sin(h0)
        true = np.array([c * (tx - x0) + s * (ty - y0), -s * (tx - x0) + c * (ty - y0),
                         (th - h0 + math.pi) % (2 * math.pi) - math.pi])
        phi = math.atan2(w @ np.sin(poses[:, 2]), w @ np.cos(poses[:, 2]))
        mean = np.array([w @ poses[:, 0], w @ poses[:, 1], phi])
        dev = np.column_stack([poses[:, :2] - mean[:2],
                               (poses[:, 2] - phi + math.pi) % (2 * math.pi) - math.pi])
        cov = (w[:, None] * dev).T @ dev + 1e-12 * np.eye(3)
        e = true - mean
        e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi
        m2 = e @ np.linalg.solve(cov, e)
        want.append((m2 <= q, abs(m2 - q) > 1e-2 * q))
    got = np.asarray(result.pose_covered)
    decided = np.array([d for _, d in want])
    assert decided.sum() >= steps  # at most one step is too close to the boundary to call
    np.testing.assert_array_equal(got[decided], np.array([v for v, _ in want])[decided])
    # both outcomes occur, so the comparison can fail either way
    assert 0 < got.sum() < steps + 1


def test_ideal_coverage_of_a_finite_cloud_against_monte_carlo():
    """``ideal_coverage`` (the Hotelling bound the decision record quotes: 0.83 for 15
    particles, 0.91 for 40) against Monte Carlo through ``pose_moments`` and ``pose_in_region``:
    n draws from a Gaussian, equal weights, the truth one more draw."""
    from experiments.study.filter_study import ideal_coverage

    rng = np.random.default_rng(5)
    chol = np.array([[0.01, 0.0, 0.0], [0.004, 0.02, 0.0], [0.001, -0.002, 0.005]])
    moments = jax.jit(jax.vmap(F.pose_moments))
    for n, quoted in ((15, 0.83), (40, 0.91)):
        trials = 20000
        draws = rng.standard_normal((trials, n + 1, 3)) @ chol.T + np.array([1.0, 2.0, 0.3])
        mean, cov = moments(jnp.asarray(draws[:, :n], jnp.float32),
                            jnp.zeros((trials, n), jnp.float32))
        inside = np.asarray(F.pose_in_region(mean, cov, jnp.asarray(draws[:, n], jnp.float32)))
        want = ideal_coverage(n)
        assert round(want, 2) == quoted
        assert abs(inside.mean() - want) < 5 * math.sqrt(want * (1 - want) / trials)
        assert want < 0.95 - 10 * math.sqrt(0.95 * 0.05 / trials)  # the bound is below 0.95
    assert ideal_coverage(40, dims=2) > ideal_coverage(40)
    with pytest.raises(ValueError, match="more than 3"):
        ideal_coverage(3)


def _study_run(setting, seed, err, ess):
    from experiments.study.filter_study import TABLE_KEYS

    run = {k: 0.5 for k in TABLE_KEYS}
    run.update(setting=setting, seed=seed, mean_position_error=err, ess_median=ess)
    return run


def test_study_pairs_settings_by_seed_with_a_t_interval_by_hand(tmp_path, capsys):
    """The study's paired table: differences to the first setting over the seeds both ran
    (seed 3 of the second setting has no partner and is left out), mean 2 and sd 1 over three
    pairs, so the interval is 2 -+ t(0.975, 2) / sqrt(3) (t = 4.3027, by hand). ``--tables``
    prints the same from the runs of two files."""
    from experiments.study.filter_study import main, paired_rows

    ref = [_study_run("base", s, 0.01 * s, 10.0) for s in range(3)]
    other = [_study_run("temperature=15.0", s, 0.01 * s + d, 10.0 + d)
             for s, d in ((0, 1.0), (1, 2.0), (2, 3.0), (3, 50.0))]
    (row,) = paired_rows(ref + other)
    assert row["setting"] == "temperature=15.0" and row["pairs"] == 3
    half = 4.302652729911275 / math.sqrt(3)
    for key in ("mean_position_error", "ess_median"):
        mean, lo, hi = row[key]
        assert mean == pytest.approx(2.0)
        assert (lo, hi) == (pytest.approx(2.0 - half), pytest.approx(2.0 + half))
    assert row["map_accuracy"] == (0.0, 0.0, 0.0)

    import json
    (tmp_path / "a.json").write_text(json.dumps(ref))
    (tmp_path / "b.json").write_text(json.dumps(other))
    assert main(["--tables", str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 0
    out = capsys.readouterr().out
    assert f"| temperature=15.0 | 3 | +2.0000 [{2 - half:+.4f}, {2 + half:+.4f}]" in out
    assert "| temperature=15.0 | 4 | 14.0150 |" in out  # the means keep all four: 56.06 / 4
    # A file that is not a study's runs is named in a clear error, not a traceback.
    (tmp_path / "bad.json").write_text('{"runs": 3}')
    (tmp_path / "cut.json").write_text(json.dumps(ref)[:40])
    for bad in ("bad.json", "cut.json", "missing.json"):
        assert main(["--tables", str(tmp_path / bad)]) == 2
        assert f"{tmp_path / bad}: not a study's --json file" in capsys.readouterr().err


def test_study_command_writes_its_runs_and_tables(tmp_path, capsys):
    """The study end to end on 4 moves of the loop, one seed and two settings: ``--json``
    holds both runs (written whole after each), the tables pair them (1 pair: no interval),
    and ``--tables`` on that file prints the same paired row."""
    import json

    from experiments.study.filter_study import main

    out = tmp_path / "runs.json"
    argv = ["--scenario", "loop", "--seeds", "0", "--steps", "4", "--setting", "base",
            "--setting", "temperature=15", "--json", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    runs = json.loads(out.read_text())
    assert [(r["setting"], r["seed"]) for r in runs] == [("base", 0), ("temperature=15.0", 0)]
    assert not list(tmp_path.glob(".*.tmp"))
    paired = [line for line in printed.splitlines() if line.startswith("| temperature=15.0 | 1 |")]
    assert len(paired) == 2  # the means row (1 seed) and the paired row (1 pair)
    assert main(["--tables", str(out)]) == 0
    assert paired[1] in capsys.readouterr().out


def _systematic_np(u, w, n):
    """Systematic resampling in float64: pointers ``(k + u) / n`` into the weights' CDF."""
    cdf = np.cumsum(w) / np.sum(w)
    return np.minimum(np.searchsorted(cdf, (np.arange(n) + u) / n, side="right"), len(w) - 1)


def _tagged_island_step(spec, inc, key_seed):
    """Step 6 of ``spec``'s islands from equal prior weights and the log increments ``inc``,
    each particle's pose x and map cells set to its index so that ancestors can be read off;
    ``(prior log weights, key, state, info)``."""
    s = spec.n_particles
    prior = np.full(s, -math.log(s))
    poses = np.column_stack([np.arange(s, dtype=np.float64), np.zeros(s), np.zeros(s)])
    maps = np.broadcast_to(np.arange(s, dtype=np.float32)[:, None, None],
                           (s,) + spec.grid.shape)
    key = jax.random.key_data(jax.random.key(key_seed))
    state, info = jax.jit(F._reweigh_and_resample, static_argnums=(7,))(
        key, jnp.asarray(prior, jnp.float32), jnp.asarray(poses, jnp.float32),
        jnp.asarray(maps), jnp.asarray(inc, jnp.float32), jnp.asarray(inc, jnp.float32),
        default_params(), spec)
    return prior, key, state, info


def test_islands_resample_within_themselves_against_numpy():
    """``FilterSpec.islands``: step 6 on three islands of four particles against float64 NumPy.
    Island 0 is degenerate (one particle holds 0.97 of its mass) and is resampled, island 1 is
    even and is not, island 2 is uneven enough to be resampled; every particle's ancestor lies
    in its own island, each island keeps the share 1/3, and the systematic draws are NumPy's
    with the same uniforms."""
    n, m = 3, 4
    s = n * m
    grid = GridSpec(height=6, width=5, resolution=0.1, origin_x=0.0, origin_y=0.0)
    spec = FilterSpec(grid=grid, sensor=SensorSpec(n_beams=8, max_clutter=2), n_particles=s,
                      islands=n)
    rng = np.random.default_rng(7)
    inc = np.zeros(s)
    inc[0:4] = [math.log(0.97), math.log(0.01), math.log(0.01), math.log(0.01)]
    inc[4:8] = rng.normal(0.0, 0.05, 4)
    inc[8:12] = [0.0, 0.0, 2.5, -1.0]
    prior, key, state, info = _tagged_island_step(spec, inc, 11)
    # NumPy: weights within each island, its ESS, resampled when below 0.5 * m
    lw = (prior + inc).reshape(n, m)
    w = np.exp(lw - lw.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    ess_isl = 1.0 / np.sum(w ** 2, axis=1)
    redo = ess_isl < 0.5 * m
    assert redo.tolist() == [True, False, True]  # the case is as described
    keys = jax.random.split(jax.random.split(key)[1], n)  # the within-island draws' keys
    anc = np.arange(s).reshape(n, m).copy()
    for i in np.nonzero(redo)[0]:
        u = float(jax.random.uniform(keys[i], (), dtype=jnp.float32))
        anc[i] = i * m + _systematic_np(u, w[i], m)
    want_lw = np.where(redo[:, None], -math.log(s), np.log(w) - math.log(n)).reshape(s)
    got_anc = np.asarray(state.poses[:, 0]).round().astype(int)
    np.testing.assert_array_equal(got_anc, anc.reshape(s))
    np.testing.assert_array_equal(np.asarray(state.logodds[:, 0, 0]).astype(int), anc.reshape(s))
    assert np.all(got_anc // m == np.repeat(np.arange(n), m))  # within their own islands
    np.testing.assert_allclose(np.asarray(state.log_weights), want_lw, atol=1e-5)
    # the ESS before resampling is the whole set's: weights w / n
    assert float(info.ess) == pytest.approx(1.0 / np.sum((w / n) ** 2), rel=1e-5)
    assert bool(info.resampled)
    assert int(info.unique_ancestors) == len(np.unique(anc))
    # the mixture's increment: log sum_i w_i exp(inc_i) with the prior weights
    assert float(info.log_marginal) == pytest.approx(
        math.log(np.sum(np.exp(prior + inc))), abs=1e-5)


def test_islands_must_divide_the_particles():
    grid = GridSpec(height=6, width=5, resolution=0.1, origin_x=0.0, origin_y=0.0)
    for bad in (0, 3, 2.5, True):
        with pytest.raises(ValueError, match="islands must be a positive integer that divides"):
            FilterSpec(grid=grid, n_particles=8, islands=bad)
    assert FilterSpec(grid=grid, n_particles=8, islands=4).islands == 4


def test_unequal_islands_resample_within_themselves_against_numpy():
    """``FilterSpec.lead_island_size``: step 6 on a lead island of six particles and three of
    three, against float64 NumPy. Island 0 is degenerate and is resampled, island 1 is even and
    is not, island 2 is uneven and is, island 3 is even; every ancestor lies in its own
    island, each island keeps the share 1/4, the draws are NumPy's with the same uniforms,
    and the lead island's view is its six particles with their weights renormalised."""
    sizes, n, s = (6, 3, 3, 3), 4, 15
    starts = np.cumsum((0,) + sizes[:-1])
    grid = GridSpec(height=6, width=5, resolution=0.1, origin_x=0.0, origin_y=0.0)
    spec = FilterSpec(grid=grid, sensor=SensorSpec(n_beams=8, max_clutter=2), n_particles=s,
                      islands=n, lead_island_size=6)
    assert spec.island_sizes == sizes and not spec.equal_islands
    inc = np.zeros(s)
    inc[0:6] = [math.log(0.9)] + [math.log(0.02)] * 5
    inc[6:9] = [0.01, -0.02, 0.0]
    inc[9:12] = [3.0, -1.0, -1.0]
    inc[12:15] = [0.0, 0.05, -0.03]
    prior, key, state, info = _tagged_island_step(spec, inc, 5)
    lw = prior + inc
    w = [np.exp(lw[a:a + m] - lw[a:a + m].max()) for a, m in zip(starts, sizes)]
    w = [x / x.sum() for x in w]
    redo = [1.0 / np.sum(x ** 2) < 0.5 * m for x, m in zip(w, sizes)]
    assert redo == [True, False, True, False]  # the case is as described
    keys = jax.random.split(jax.random.split(key)[1], n)
    anc, want_lw = [], []
    for i, (a, m) in enumerate(zip(starts, sizes)):
        if redo[i]:
            u = float(jax.random.uniform(keys[i], (), dtype=jnp.float32))
            anc.append(a + _systematic_np(u, w[i], m))
            want_lw.append(np.full(m, -math.log(m) - math.log(n)))
        else:
            anc.append(a + np.arange(m))
            want_lw.append(np.log(w[i]) - math.log(n))
    anc, want_lw = np.concatenate(anc), np.concatenate(want_lw)
    got_anc = np.asarray(state.poses[:, 0]).round().astype(int)
    np.testing.assert_array_equal(got_anc, anc)
    np.testing.assert_array_equal(np.asarray(state.logodds[:, 0, 0]).astype(int), anc)
    island_of = np.repeat(np.arange(n), sizes)
    assert np.all(island_of[got_anc] == island_of)  # within their own islands
    np.testing.assert_allclose(np.asarray(state.log_weights), want_lw, atol=1e-5)
    w_all = np.concatenate([x / n for x in w])
    assert float(info.ess) == pytest.approx(1.0 / np.sum(w_all ** 2), rel=1e-5)
    assert bool(info.resampled) and int(info.unique_ancestors) == len(np.unique(anc))
    assert float(info.log_marginal) == pytest.approx(
        math.log(np.sum(np.exp(prior + inc))), abs=1e-5)
    assert F.lead_island(state, spec) == 0
    view = F.island_view(state, spec, F.lead_island(state, spec))
    assert view.poses.shape == (6, 3) and view.logodds.shape == (6,) + grid.shape
    np.testing.assert_allclose(np.exp(np.asarray(view.log_weights)).sum(), 1.0, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(view.poses), np.asarray(state.poses[:6]))


def test_lead_island_size_is_checked_and_equal_sizes_take_the_equal_path():
    grid = GridSpec(height=6, width=5, resolution=0.1, origin_x=0.0, origin_y=0.0)
    for kw in (dict(islands=1, lead_island_size=4), dict(islands=3, lead_island_size=5),
               dict(islands=2, lead_island_size=8), dict(islands=2, lead_island_size=-1)):
        with pytest.raises(ValueError, match="lead_island_size"):
            FilterSpec(grid=grid, n_particles=8, **kw)
    with pytest.raises(ValueError, match="needs island_weights 'equal'"):
        FilterSpec(grid=grid, n_particles=8, islands=3, lead_island_size=4,
                   island_weights="evidence")
    assert FilterSpec(grid=grid, n_particles=10, islands=3, lead_island_size=4
                      ).island_sizes == (4, 3, 3)
    # A lead island of S / islands is the equal layout: the same step, bit for bit.
    spec_eq = FilterSpec(grid=grid, sensor=SensorSpec(n_beams=8, max_clutter=2), n_particles=8,
                         islands=2)
    spec_lead = dataclasses.replace(spec_eq, lead_island_size=4)
    assert spec_lead.equal_islands
    rng = np.random.default_rng(3)
    args = (jax.random.key_data(jax.random.key(2)), jnp.full((8,), -math.log(8), jnp.float32),
            jnp.asarray(rng.normal(size=(8, 3)), jnp.float32),
            jnp.asarray(rng.normal(size=(8,) + grid.shape), jnp.float32),
            jnp.asarray(rng.normal(0.0, 1.0, 8), jnp.float32))
    out = [F._reweigh_and_resample(*args, args[-1], default_params(), sp)
           for sp in (spec_eq, spec_lead)]
    for a, b in zip(jax.tree_util.tree_leaves(out[0]), jax.tree_util.tree_leaves(out[1])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_evidence_weighted_islands_against_numpy():
    """``island_weights="evidence"``: the islands' shares take their marginal likelihoods
    (float64 NumPy), and when the shares' ESS falls below ``threshold * islands`` the islands
    are resampled whole with NumPy's systematic draws from the same uniform, the shares reset
    to equal, and each copied island resampled within itself by its own ESS."""
    n, m = 4, 3
    s = n * m
    grid = GridSpec(height=6, width=5, resolution=0.1, origin_x=0.0, origin_y=0.0)
    sensor = SensorSpec(n_beams=8, max_clutter=2)
    spec = FilterSpec(grid=grid, sensor=sensor, n_particles=s, islands=n,
                      island_weights="evidence")
    poses = np.column_stack([np.arange(s, dtype=np.float64), np.zeros(s), np.zeros(s)])
    maps = np.broadcast_to(np.arange(s, dtype=np.float32)[:, None, None], (s,) + grid.shape)
    key = jax.random.key_data(jax.random.key(5))
    params = default_params()
    step = jax.jit(F._reweigh_and_resample, static_argnums=(7,))
    prior = np.full(s, -math.log(s))
    # islands 0 and 3 fit much better than 1 and 2; within island 0 one particle dominates
    inc = np.array([5.0, 0.0, 0.0, 0.1, 0.0, -0.1, -0.2, 0.0, 0.1, 3.0, 3.1, 2.9])
    state, info = step(key, jnp.asarray(prior, jnp.float32), jnp.asarray(poses, jnp.float32),
                       jnp.asarray(maps), jnp.asarray(inc, jnp.float32),
                       jnp.asarray(inc, jnp.float32), params, spec)
    lw = (prior + inc).reshape(n, m)
    tot = np.log(np.exp(lw).sum(axis=1))
    share = np.exp(tot - tot.max())
    share /= share.sum()
    w = np.exp(lw - tot[:, None])
    assert 1.0 / np.sum(share ** 2) < 0.5 * n  # the islands are resampled
    k_islands, k_local = jax.random.split(key)
    u = float(jax.random.uniform(k_islands, (), dtype=jnp.float32))
    anc_isl = _systematic_np(u, share, n)
    assert 1 not in anc_isl and 2 not in anc_isl  # the poor islands are replaced
    keys = jax.random.split(k_local, n)
    anc = np.empty((n, m), int)
    want_lw = np.empty((n, m))
    for i, a in enumerate(anc_isl):
        wi = w[a]
        if 1.0 / np.sum(wi ** 2) < 0.5 * m:
            uu = float(jax.random.uniform(keys[i], (), dtype=jnp.float32))
            anc[i] = a * m + _systematic_np(uu, wi, m)
            want_lw[i] = -math.log(s)
        else:
            anc[i] = a * m + np.arange(m)
            want_lw[i] = np.log(wi) - math.log(n)
    np.testing.assert_array_equal(np.asarray(state.poses[:, 0]).round().astype(int),
                                  anc.reshape(s))
    np.testing.assert_allclose(np.asarray(state.log_weights), want_lw.reshape(s), atol=1e-5)
    assert float(info.ess) == pytest.approx(1.0 / np.sum((share[:, None] * w) ** 2), rel=1e-4)
    assert int(F.lead_island(state, spec)) in range(n)
    # Without island resampling (a threshold of 0) the shares are the evidence itself, and the
    # lead island is the one with the largest share.
    keep = default_params(resample_threshold=0.0)
    state, info = step(key, jnp.asarray(prior, jnp.float32), jnp.asarray(poses, jnp.float32),
                       jnp.asarray(maps), jnp.asarray(inc, jnp.float32),
                       jnp.asarray(inc, jnp.float32), keep, spec)
    assert not bool(info.resampled)
    np.testing.assert_allclose(np.asarray(state.log_weights),
                               (np.log(w) + np.log(share)[:, None]).reshape(s), atol=1e-5)
    assert int(F.lead_island(state, spec)) == int(np.argmax(share)) == 0
    for i in (0, 3):
        view = F.island_view(state, spec, i)
        np.testing.assert_array_equal(np.asarray(view.poses[:, 0]), m * i + np.arange(m))
        np.testing.assert_allclose(np.asarray(view.log_weights), np.log(w[i]), atol=1e-5)
    # with island 0's evidence lowered, island 3 leads
    inc2 = inc.copy()
    inc2[0] = 0.0
    state, _ = step(key, jnp.asarray(prior, jnp.float32), jnp.asarray(poses, jnp.float32),
                    jnp.asarray(maps), jnp.asarray(inc2, jnp.float32),
                    jnp.asarray(inc2, jnp.float32), keep, spec)
    assert int(F.lead_island(state, spec)) == 3
    equal = FilterSpec(grid=grid, sensor=sensor, n_particles=s, islands=n)
    assert int(F.lead_island(state, equal)) == 0


def test_study_keys_pair_by_seed_and_key_and_spread_by_hand(capsys):
    """``--keys``: runs pair by (seed, key), and the spread table gives each seed's min, median
    and max error over its keys (by hand: 0.01, 0.02, 0.06 for seed 0)."""
    from experiments.study.filter_study import key_spread, paired_rows, print_key_spread

    ref = []
    for k, err in enumerate((0.02, 0.01, 0.06)):
        run = _study_run("base", 0, err, 10.0)
        run["key"] = k
        ref.append(run)
    other = []
    for k, err in enumerate((0.03, 0.03, 0.07)):
        run = _study_run("islands=4", 0, err, 12.0)
        run["key"] = k
        other.append(run)
    (row,) = paired_rows(ref + other)
    assert row["pairs"] == 3  # one seed, three keys
    mean, _, _ = row["mean_position_error"]
    assert mean == pytest.approx((0.01 + 0.02 + 0.01) / 3)
    spread = key_spread(ref + other)
    assert [(r["setting"], r["seed"], r["keys"]) for r in spread] == [
        ("base", 0, 3), ("islands=4", 0, 3)]
    assert (spread[0]["min"], spread[0]["median"], spread[0]["max"]) == pytest.approx(
        (0.01, 0.02, 0.06))
    print_key_spread(ref)
    assert "| base | 0 | 3 | 0.0100 | 0.0200 | 0.0600 |" in capsys.readouterr().out
    # runs written before --keys (no "key") pair as key 0
    old = [dict(r) for r in ref[:1]]
    del old[0]["key"]
    (row,) = paired_rows(old + other[:1])
    assert row["pairs"] == 1


@pytest.mark.parametrize("islands, lead", [(2, 0), (3, 6)])
def test_acting_pose_estimate_is_island_zeros_weighted_mean_by_hand(islands, lead):
    """The acting island's estimate against float64 NumPy: island 0's weighted mean position
    and circular mean heading (its weights renormalised), for two equal islands of 6 and for a
    lead island of 6 beside two of 3; the whole set's mean differs from it."""
    grid = GridSpec(height=20, width=20, resolution=0.1, origin_x=-1.0, origin_y=-1.0)
    spec = FilterSpec(grid=grid, sensor=SensorSpec(), n_particles=12, islands=islands,
                      lead_island_size=lead)
    rng = np.random.default_rng(3)
    poses = rng.normal(0.0, 0.3, (12, 3))
    poses[:, 2] = rng.uniform(-3.1, 3.1, 12)
    lw = np.log(rng.uniform(0.1, 1.0, 12))
    lw -= np.log(np.sum(np.exp(lw)))
    state = F.FilterState(jnp.asarray(lw, jnp.float32), jnp.asarray(poses, jnp.float32),
                          jnp.zeros((12, 20, 20), jnp.float32))
    w = np.exp(lw[:6]) / np.sum(np.exp(lw[:6]))  # island 0: the first 6 particles either way
    want = np.array([w @ poses[:6, 0], w @ poses[:6, 1],
                     math.atan2(w @ np.sin(poses[:6, 2]), w @ np.cos(poses[:6, 2]))])
    got = np.asarray(F.acting_pose_estimate(state, spec), np.float64)
    np.testing.assert_allclose(got, want, atol=2e-6)
    assert np.abs(np.asarray(F.pose_estimate(state)) - want).max() > 1e-3
    one = dataclasses.replace(spec, islands=1, lead_island_size=0)
    np.testing.assert_array_equal(np.asarray(F.acting_pose_estimate(state, one)),
                                  np.asarray(F.pose_estimate(state)))
