"""``experiments.study.likelihood_lag``: eq. 4's profile along a move, against NumPy."""

from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import npref
import numpy as np
import pytest

from experiments.study import likelihood_lag as lag
from jaxslam import se2_np
from jaxslam.spec import FilterSpec, GridSpec, Scan, SensorSpec, default_params

GRID = GridSpec(height=36, width=44, resolution=0.02, origin_x=-0.44, origin_y=-0.36)
SENSOR = SensorSpec(n_beams=90, r_max=0.6, max_clutter=6, n_vis_bins=256)
SPEC = FilterSpec(grid=GRID, sensor=SENSOR, n_particles=2)


def test_mode_offset_is_the_parabolas_vertex():
    deltas = np.linspace(-0.03, 0.03, 7)
    # An exact parabola: the three points round its best sample give its vertex exactly.
    prof = -((deltas - 0.0037) ** 2)
    assert lag.mode_offset(prof, deltas) == pytest.approx(0.0037, abs=1e-12)
    # A batch, a best point at an end (no vertex inside) and a flat profile.
    batch = np.stack([prof, deltas, np.zeros(7)])
    np.testing.assert_allclose(lag.mode_offset(batch, deltas), [0.0037, 0.03, -0.03])
    with pytest.raises(ValueError, match="D >= 3"):
        lag.mode_offset(prof[:2], deltas[:2])


def _ref_params(params):
    p = {k: np.asarray(v, np.float64) for k, v in params._asdict().items()}
    return dict(p_d=float(p["p_d"]), clutter_rate=float(p["clutter_rate"]),
                sigma_r=float(p["sigma_r"]), sigma_b=float(p["sigma_b"]),
                motion_noise=p["motion_noise"], clamp=float(p["logodds_clamp"]),
                r_max=SENSOR.r_max)


def test_the_profile_is_eq4_at_each_shifted_pose_against_float64_numpy():
    rng = np.random.default_rng(0)
    params = default_params()
    m = SENSOR.max_returns
    ranges = rng.uniform(0.05, 0.55, m).astype(np.float32)
    bearings = rng.uniform(-np.pi, np.pi, m).astype(np.float32)
    mask = rng.random(m) < 0.7
    logodds = rng.normal(0.0, 2.0, (2, *GRID.shape))
    prev = np.array([[0.01, -0.02, 0.3], [-0.03, 0.02, -2.0]])
    move = np.array([0.05, 0.01, 0.1])
    deltas = np.array([-0.02, -0.005, 0.0, 0.01, 0.025])
    got = np.asarray(lag.eq4_profile(
        jnp.asarray(prev, jnp.float32), jnp.asarray(move, jnp.float32),
        jnp.asarray(logodds, jnp.float32), Scan(jnp.asarray(ranges), jnp.asarray(bearings),
                                                jnp.asarray(mask)),
        params, SPEC, jnp.asarray(deltas, jnp.float32)))
    assert got.shape == (2, 5)
    bil = np.asarray(lag.eq4_profile(
        jnp.asarray(prev, jnp.float32), jnp.asarray(move, jnp.float32),
        jnp.asarray(logodds, jnp.float32), Scan(jnp.asarray(ranges), jnp.asarray(bearings),
                                                jnp.asarray(mask)),
        params, dataclasses.replace(SPEC, likelihood="bilinear"),
        jnp.asarray(deltas, jnp.float32)))
    depth = np.full(SENSOR.n_vis_bins, np.inf)
    grid = (GRID.resolution, GRID.origin_x, GRID.origin_y)
    for i in range(2):
        for k, d in enumerate(deltas):
            pose = se2_np.compose(se2_np.compose(prev[i], move), np.array([d, 0.0, 0.0]))
            want = npref.log_likelihood(pose, logodds[i], depth, ranges, bearings, mask, *grid,
                                        _ref_params(params))
            assert abs(got[i, k] - want) <= 1e-4 * abs(want) + 1e-3
            want_b = npref.bilinear_log_likelihood(pose, logodds[i], ranges, bearings, mask,
                                                   *grid, _ref_params(params))
            assert abs(bil[i, k] - want_b) <= 1e-4 * abs(want_b) + 1e-3
    with pytest.raises(ValueError, match="without its occlusion test"):
        lag.eq4_profile(jnp.asarray(prev, jnp.float32), jnp.asarray(move, jnp.float32),
                        jnp.asarray(logodds, jnp.float32),
                        Scan(jnp.asarray(ranges), jnp.asarray(bearings), jnp.asarray(mask)),
                        params, FilterSpec(grid=GRID, sensor=SENSOR, n_particles=2,
                                           likelihood_vis_sigmas=3.0),
                        jnp.asarray(deltas, jnp.float32))


def test_groups_are_straight_moves_by_coverage_gain_then_the_rest():
    # Two missions of four steps: a turn, two straight moves, one collided straight move.
    controls = np.array([[0.0, 0.5], [0.1, 0.0], [0.1, 0.01], [0.1, 0.0]])
    collided = np.array([False, False, False, True])
    profiles = [dict(offsets=np.array([[1.0, 3.0], [-1.0, -3.0], [0.5, 0.5], [9.0, 9.0]]),
                     controls=controls, collided=collided,
                     coverage=np.array([0.0, 0.1, 0.11, 0.2, 0.3])),
                dict(offsets=np.array([[0.0, 0.0], [-4.0, -4.0], [1.5, 0.5], [9.0, 9.0]]),
                     controls=controls, collided=collided,
                     coverage=np.array([0.0, 0.1, 0.12, 0.32, 0.33]))]
    rows = lag.group_offsets(profiles, bins=(0.5,), step_length=0.1)
    # Straight, not collided: gains 0.01, 0.09 (first) and 0.02, 0.2 (second); median 0.055.
    low, high, other = rows
    assert (low["n"], high["n"], other["n"]) == (2, 2, 4)
    assert low["mean"] == pytest.approx((-2.0 - 4.0) / 2)
    assert high["mean"] == pytest.approx((0.5 + 1.0) / 2)
    assert other["mean"] == pytest.approx((2.0 + 9.0 + 0.0 + 9.0) / 4)
    assert other["gain_low"] is None and low["gain_high"] == pytest.approx(0.055)


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    assert lag.main(["--seeds", "a-b", "--out", str(tmp_path)]) == 2
    assert "--seeds must look like" in capsys.readouterr().err
    assert lag.main(["--span", "0", "--out", str(tmp_path)]) == 2
    assert "--span must be > 0" in capsys.readouterr().err
    assert lag.main(["--islands", "3", "--out", str(tmp_path)]) == 2
    assert "--islands 3 must divide --particles 40" in capsys.readouterr().err
    # A profile file that does not say which eq. 4 it holds is refused, not guessed.
    np.savez(tmp_path / "seed_0.npz", offsets=np.zeros((1, 40)))
    assert lag.main(["--seeds", "0", "--out", str(tmp_path)]) == 2
    assert "does not record which eq. 4 it profiles" in capsys.readouterr().err
    # One made before --likelihood-occupancy existed holds the note's occupancy only.
    np.savez(tmp_path / "seed_0.npz", offsets=np.zeros((1, 40)), likelihood="bilinear")
    assert lag.main(["--seeds", "0", "--likelihood-occupancy", "not-free",
                     "--out", str(tmp_path)]) == 2
    assert "with --likelihood-occupancy map, not not-free" in capsys.readouterr().err


@pytest.mark.slow
def test_a_short_mission_is_profiled_written_and_resumed(tmp_path, capsys):
    out = tmp_path / "lag"
    args = ["--scenario", "paper-office", "--seeds", "0", "--max-steps", "3", "--out", str(out)]
    assert lag.main(args) == 0
    assert "seed 0: 3 steps" in capsys.readouterr().out
    with np.load(out / "seed_0.npz") as z:
        assert z["offsets"].shape == (3, 40) and z["coverage"].shape == (4,)
        assert np.all(np.abs(z["offsets"]) <= 0.03)
    table = json.loads((out / "table.json").read_text())
    assert sum(r["n"] for r in table) == 3
    assert lag.main(args) == 0  # the seed's file is there: nothing is run again
    assert "seed 0:" not in capsys.readouterr().out
    assert lag.main(args + ["--likelihood", "nearest"]) == 2  # not mixed with other profiles
    assert "profiles the bilinear eq. 4, not --likelihood nearest" in capsys.readouterr().err
