"""Calibration (jaxslam.calibration, jaxslam calibrate) and parameter files.

What is checked: the constrained transforms round-trip; Adam on the filter's log-likelihood
reaches the maximiser of that same objective found independently by a dense grid search
(same key: common random numbers); the CLI writes a parameter file the loader accepts and a
loss figure; bad logs, options and parameter files give one-line errors (exit 2).

Recovery of the simulator's lambda, P_d and sigma_r is checked in
``tests/jaxslam/test_rfs_calibration.py``, with the normalised RFS likelihood against a known map. It
does not hold for the note's eq. 4 (the SLAM filter's weights): its normalisers omit the
Poisson and missed-detection factors, so their maximiser lies away from the truth (see
:mod:`jaxslam.calibration`).
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from npz_edit import rewrite_npz
from worlds import box_world

from experiments.cli import main
from experiments.errors import UserError
from experiments.io.params import load_params_json, save_params_json
from experiments.sim.simlog import save_log
from experiments.sim.simulate import simulate
from experiments.sim.world import SensorConfig, filter_grid_spec
from jaxslam import calibration
from jaxslam.spec import FilterSpec, Scan, default_params

SENSOR = SensorConfig(n_beams=90, r_max=1.0, max_clutter=10, clutter_rate=3.0)
START = np.array([0.3, 0.3, 0.2])


@pytest.fixture(scope="module")
def sim():
    world = box_world()
    res = simulate(world, START, np.array([[1.1, 0.3], [1.1, 0.9]]), np.random.default_rng(3),
                   sensor=SENSOR, max_steps=6, max_step=0.15)
    return world, res


@pytest.fixture(scope="module")
def case(sim):
    world, res = sim
    grid = filter_grid_spec(world, START, margin=0.1)
    spec = FilterSpec(grid=grid, sensor=SENSOR.sensor_spec(), n_particles=6,
                      likelihood="bilinear")
    controls = jnp.asarray(np.concatenate([np.zeros((1, 2)), res.controls]), jnp.float32)
    scans = Scan(*[jnp.asarray(a) for a in res.scans])
    return spec, controls, scans


@pytest.fixture(scope="module")
def log_file(sim, tmp_path_factory):
    world, res = sim
    path = tmp_path_factory.mktemp("cal") / "log.npz"
    save_log(path, true_poses=res.true_poses, controls=res.controls, executed=res.executed,
             collided=res.collided, scans=res.scans, start_pose=START,
             motion_noise=(0.05, 0.01, 0.05, 0.05), robot_radius=0.15, sensor=SENSOR,
             world=world, seed=3)
    return path


def test_transforms_round_trip_and_respect_constraints():
    p = default_params(p_d=0.7, clutter_rate=3.0, sigma_r=0.02,
                       motion_noise=(0.05, 0.0, 0.05, 0.05))
    names = list(calibration.FITTABLE)
    theta = calibration.to_unconstrained(p, names)
    np.testing.assert_allclose(float(theta["p_d"]), np.log(0.7 / 0.3), rtol=1e-6)
    back = calibration.from_unconstrained(theta, p)
    for n in ("p_d", "clutter_rate", "sigma_r", "sigma_b"):
        np.testing.assert_allclose(float(getattr(back, n)), float(getattr(p, n)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(back.motion_noise), [0.05, 1e-6, 0.05, 0.05],
                               rtol=1e-5)
    wild = {"p_d": jnp.float32(40.0), "sigma_r": jnp.float32(-30.0)}
    q = calibration.from_unconstrained(wild, p)
    assert 0.0 < float(q.p_d) <= 1.0 and float(q.sigma_r) > 0.0
    with pytest.raises(ValueError, match="cannot fit"):
        calibration.to_unconstrained(p, ["alpha"])


def test_adam_reaches_the_grid_maximum_of_its_objective(case):
    """Fit sigma_b alone from half its value; compare with a 5 %-spaced grid (0.5 to 8.6 times
    the simulator value) of the same
    objective (same key), without prior-map opacity and resampling, whose jumps the gradient
    does not see (with them, Adam stops 40 % past the grid's best here). Adam must land within one grid spacing of the grid's argmax, and
    its final loss must not exceed the grid's best by more than the grid's own resolution.
    100 iterations: Adam still swings around the optimum at 60 (0.0173, 0.0157 at 80) and has
    settled by 100 (0.01615; 0.01607 at 150; grid's best 0.01608)."""
    spec, controls, scans = case
    key = jax.random.PRNGKey(7)
    # No prior-map opacity and no resampling: the objective is then a smooth function of
    # sigma_b (test_gradients.py), whose maximiser a grid can locate.
    base = SENSOR.params(opaque_logodds=100.0, resample_threshold=0.0)
    res = calibration.calibrate(key, controls, scans, spec,
                                base._replace(sigma_b=jnp.float32(float(base.sigma_b) / 2)),
                                ["sigma_b"], iterations=100, lr=0.2)
    grid = float(base.sigma_b) * np.exp(np.log(1.05) * np.arange(-15, 45))
    lml = jax.jit(jax.vmap(lambda s: calibration.log_marginal_likelihood(
        key, base._replace(sigma_b=s), controls, scans, spec)))
    vals = np.asarray(lml(jnp.asarray(grid, jnp.float32)))
    best = grid[np.argmax(vals)]
    assert 0 < np.argmax(vals) < len(grid) - 1  # an interior maximum
    fitted = float(res.params.sigma_b)
    assert abs(np.log(fitted / best)) <= np.log(1.05) + 1e-6, (fitted, best)
    t = controls.shape[0]
    assert res.losses[-1] <= -vals.max() / t + (vals.max() - np.sort(vals)[-2]) / t + 1e-3
    assert res.losses[-1] < res.losses[0]
    assert res.history["sigma_b"].shape == (100,)


def test_params_json_round_trip_and_errors(tmp_path):
    p = default_params(p_d=0.7, motion_noise=(0.1, 0.02, 0.1, 0.1))
    path = save_params_json(tmp_path / "p.json", p, extra={"calibration": {"steps": 3}})
    q = load_params_json(path)
    for a, b in zip(p, q):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert json.loads(path.read_text())["_calibration"] == {"steps": 3}
    bad = {
        "notjson.json": "{p_d: 1",
        "list.json": "[1, 2]",
        "unknown.json": '{"p_dd": 0.5}',
        "text.json": '{"p_d": "high"}',
        "range.json": '{"p_d": 1.5}',
        "nan.json": '{"sigma_r": NaN}',
        "motion.json": '{"motion_noise": [0.1, 0.2]}',
    }
    expect = {"notjson.json": "not a readable JSON", "list.json": "expected a JSON object",
              "unknown.json": "unknown parameter", "text.json": "must be a number",
              "range.json": "p_d must be in", "nan.json": "must be a number",
              "motion.json": "list of 4 numbers"}
    for name, text in bad.items():
        f = tmp_path / name
        f.write_text(text)
        with pytest.raises(UserError, match=expect[name]):
            load_params_json(f)
    with pytest.raises(UserError, match="not found"):
        load_params_json(tmp_path / "missing.json")


def test_cli_writes_params_and_figure(log_file, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["calibrate", "--log", str(log_file), "--out", str(out), "--iterations", "4",
               "--particles", "4", "--steps", "3", "--fit", "sigma_b,motion_noise",
               "--init", "sigma_b=0.004,motion_noise=0.1", "--seed", "1"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "motion_noise[3]" in text and "s per iteration" in text
    fitted = load_params_json(out / "params.json")
    meta = json.loads((out / "params.json").read_text())["_calibration"]
    assert meta["steps"] == 3 and meta["fit"] == ["sigma_b", "motion_noise"]
    assert meta["initial"]["sigma_b"] == pytest.approx(0.004, rel=1e-6)
    # Adam's first step moves every fitted value by about lr (5 %) on the log scale.
    assert float(fitted.sigma_b) != pytest.approx(0.004, rel=1e-3)
    assert float(fitted.p_d) == pytest.approx(SENSOR.p_d, rel=1e-6)  # not fitted
    png = (out / "loss.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


_corrupt = rewrite_npz


def test_cli_bad_logs_and_options_exit_2_with_one_line(log_file, tmp_path, capsys):
    with np.load(log_file) as npz:
        ranges = npz["ranges"].copy()
        controls = npz["controls"]
    nan_ranges = ranges.copy()
    nan_ranges[1, 0] = np.nan
    cases = {
        "missing": (_corrupt(log_file, tmp_path / "a.npz", mask=None), "missing array"),
        "shape": (_corrupt(log_file, tmp_path / "b.npz", ranges=ranges[:, :5]), "shape"),
        "nan": (_corrupt(log_file, tmp_path / "c.npz", ranges=nan_ranges), "NaN"),
        "notfound": (tmp_path / "none.npz", "not found"),
    }
    garbage = tmp_path / "g.npz"
    garbage.write_bytes(b"not a zip")
    cases["garbage"] = (garbage, "not a readable")
    assert controls.shape[0] >= 3
    for label, (path, words) in cases.items():
        rc = main(["calibrate", "--log", str(path), "--out", str(tmp_path / "o"),
                   "--iterations", "1"])
        err = capsys.readouterr().err.strip()
        assert rc == 2, label
        assert len(err.splitlines()) == 1 and words in err, (label, err)
    for opts, words in [(["--fit", "alpha"], "cannot fit"),
                        (["--init", "p_d=2"], "p_d must be in"),
                        (["--init", "p_d"], "NAME=VALUE"),
                        (["--init", "motion_noise=1:2"], "1 or 4 numbers"),
                        (["--iterations", "0"], "--iterations"),
                        (["--init", "alpha_x=1"], "unknown parameter 'alpha_x'"),
                        (["--init", "p_d=0"], "p_d must be in (0, 1)"),
                        (["--init", "p_d=1"], "p_d must be in (0, 1)"),
                        (["--init", "clutter_rate=-1"], "clutter_rate must be > 0"),
                        (["--init", "sigma_r=-0.01"], "sigma_r must be > 0"),
                        (["--init", "sigma_r=nan"], "sigma_r must be finite"),
                        (["--init", "motion_noise=0.1:0.1:-1:0.1"], "motion_noise"),
                        (["--steps", "99"], "--steps 99: the log has only 6 moves"),
                        (["--time-range", "5"], "--time-range"),
                        (["--method", "laplace", "--likelihood", "nearest"], "--method filter"),
                        (["--params", str(tmp_path / "nope.json")], "not found")]:
        rc = main(["calibrate", "--log", str(log_file), "--out", str(tmp_path / "o"), *opts])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and words in err, (opts, err)
