"""Coverage over a mission's steps, and the steps it takes to reach a fraction of it."""

import dataclasses

import numpy as np
from worlds import SMALL_ROOM

from experiments import metrics as mx
from experiments.mission import Mission, MissionConfig
from experiments.sim.scenarios import load_scenario
from experiments.sim.world import filter_grid_spec
from jaxslam import se2_np

ROOM = SMALL_ROOM


def test_steps_to_fraction_hand_cases():
    s = [0.1, 0.5, 0.89, 0.9, 0.97, 0.95]
    assert mx.steps_to_fraction(s, 0.9) == 3
    assert mx.steps_to_fraction(s, 0.95) == 4
    assert mx.steps_to_fraction(s, 0.99) is None
    assert mx.steps_to_fraction(s, 0.0) == 0


def test_map_to_world_with_a_precomputed_remap_is_the_same():
    sc = load_scenario("loop")
    grid = filter_grid_spec(sc.world, sc.start_pose)
    prob = np.random.default_rng(0).uniform(size=grid.shape).astype(np.float32)
    remap = mx.world_remap(grid, sc.start_pose, sc.world)
    np.testing.assert_array_equal(mx.map_to_world(prob, grid, sc.start_pose, sc.world, remap),
                                  mx.map_to_world(prob, grid, sc.start_pose, sc.world))


def test_the_missions_coverage_series_ends_at_its_coverage():
    cfg = MissionConfig(world=ROOM, start=(0.6, 0.6, 0.0), particles=16, draws=2, eval_steps=2,
                        max_steps=40, decision_figures=0, figures=False)
    result = Mission(cfg).run()
    m = result.metrics
    assert len(result.coverage) == m["steps"] + 1
    assert result.coverage[-1] == m["coverage"]
    assert result.coverage[0] < 0.9 * result.coverage[-1]  # one scan does not map the room
    for f, key in ((0.90, "steps_to_coverage_90"), (0.95, "steps_to_coverage_95")):
        assert m[key] == mx.steps_to_fraction(result.coverage, f)


def test_the_missions_diversity_metrics_are_those_of_its_series():
    cfg = MissionConfig(world=ROOM, start=(0.6, 0.6, 0.0), particles=12, draws=2, eval_steps=2,
                        max_steps=30, decision_figures=0, figures=False, refine_steps=0)
    mission = Mission(cfg)
    result = mission.run()
    m, d = result.metrics, result.diversity
    assert len(d["ess"]) == m["steps"] + 1  # the first scan's step too
    assert np.all((d["ess"] >= 1.0 - 1e-4) & (d["ess"] <= cfg.particles + 1e-3))
    assert np.all((d["unique_ancestors"] >= 1) & (d["unique_ancestors"] <= cfg.particles))
    assert m["ess_median"] == float(np.median(d["ess"]))
    assert m["unique_ancestors_median"] == float(np.median(d["unique_ancestors"]))
    assert m["pose_coverage_95"] == float(np.mean(d["pose_in_95"]))
    assert d["pose_in_95_xy"].shape == d["pose_in_95"].shape
    assert m["pose_coverage_95_xy"] == float(np.mean(d["pose_in_95_xy"]))
    # The position part against float64 NumPy: the true position's Mahalanobis distance under
    # each step's recorded 2 x 2 position covariance, against chi-square(2)'s 95 % point.
    from scipy.stats import chi2

    mean = np.stack([np.asarray(x[2], np.float64) for x in mission._infos])
    cov = np.stack([np.asarray(x[3], np.float64) for x in mission._infos])[:, :2, :2]
    true_map = se2_np.between(np.asarray(mission.start_pose)[None, :], result.true_world)
    dev = true_map[:, :2] - mean[:, :2]
    m2 = np.einsum("ti,ti->t", dev, np.linalg.solve(cov + 1e-12 * np.eye(2), dev[..., None])[..., 0])
    want = m2 <= chi2.ppf(0.95, 2)
    assert 0 < want.sum() < len(want)  # both outcomes occur, so the comparison means something
    assert np.sum(want != d["pose_in_95_xy"]) <= 1  # float32 against float64 at the boundary
    assert np.all(d["pose_spread"] >= 0.0)
    assert m["mixture_position_error"] == float(np.mean(d["mixture_position_error"]))
    # Two islands (the default): the robot acts on island 0's pose, the region is centred on
    # the whole set's mean; two estimates.
    assert cfg.islands == 2
    assert np.abs(d["mixture_position_error"] - result.pos_err).max() > 1e-5
    # One island: the whole set's mean is the pose the robot acts on, computed apart (the
    # step's moments in the map frame against the mission's estimate carried to the world).
    one = Mission(dataclasses.replace(cfg, islands=1)).run()
    np.testing.assert_allclose(one.diversity["mixture_position_error"], one.pos_err,
                               atol=2e-6)
    assert one.pos_err.max() > 1e-3  # not trivially zero
