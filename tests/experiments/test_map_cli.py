"""``jaxslam map``: outputs, their consistency, and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.cli import main
from experiments.io.mapio import load_map
from experiments.io.tum import read_tum

KEYS = ["steps", "mean_position_error", "mean_heading_error_deg", "final_entropy",
        "map_accuracy", "wall_time_s", "coverage", "final_entropy_observable"]


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    out = tmp_path_factory.mktemp("map")
    rc = main(["map", "--scenario", "paper-office", "--steps", "12", "--particles", "4",
               "--seed", "2", "--out", str(out)])
    assert rc == 0
    return out


def test_map_writes_every_file(mapped):
    for name in ("map.pgm", "map.yaml", "trajectory_est.tum", "trajectory_true.tum", "map.png",
                 "metrics.json", "log.npz"):
        assert (mapped / name).is_file(), name
    m = json.loads((mapped / "metrics.json").read_text())
    for k in KEYS:
        assert k in m, k
    assert m["steps"] == 12


def test_map_outputs_agree_with_each_other(mapped):
    m = json.loads((mapped / "metrics.json").read_text())
    _, est = read_tum(mapped / "trajectory_est.tum")
    _, true = read_tum(mapped / "trajectory_true.tum")
    assert est.shape == true.shape == (13, 3)
    # the mean position error of metrics.json, recomputed from the two TUM files
    err = np.hypot(est[:, 0] - true[:, 0], est[:, 1] - true[:, 1])
    assert abs(err.mean() - m["mean_position_error"]) < 1e-5
    # the start of the estimate is the true start (the map frame is the start frame)
    np.testing.assert_allclose(est[0, :2], true[0, :2], atol=1e-5)
    # the ROS map is the world's size and frame and holds the mapped surroundings
    occ = load_map(mapped / "map.yaml")
    assert occ.occupancy.shape == (250, 350)
    assert occ.resolution == pytest.approx(0.02)
    assert np.mean(occ.occupancy < 0.3) > 0.05


def test_map_bad_input_exits_2(tmp_path, capsys):
    assert main(["map", "--log", str(tmp_path / "missing.npz"), "--out", str(tmp_path)]) == 2
    assert main(["map", "--scenario", "loop", "--particles", "0", "--out", str(tmp_path)]) == 2
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    assert main(["map", "--log", str(bad), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("jaxslam map: error:") for line in err)


@pytest.mark.parametrize("option, value", [
    ("--particles", "0"), ("--alphas", "1,2"), ("--search", "foo"), ("--search", "0,1,1,1"),
    ("--prior-occupancy", "1.5"), ("--likelihood", "bogus"), ("--max-scans", "0"),
    ("--laser-pose", "1,2"), ("--temporal-update", "-1"), ("--format", "xyz"),
    ("--r-max", "nan"), ("--seed", "-1"), ("--refine-method", "adam"), ("--islands", "2"),
    ("--island-weights", "evidence"), ("--weight-stride", "2"), ("--scan-slots", "0"),
    ("--proposal", "motion"), ("--steps", "5"), ("--map-estimate", "weighted"),
    ("--return-model", "exact")])
def test_map_bad_recorded_option_is_one_line(tmp_path, capsys, option, value):
    # The options are checked before the log is read: the one line names the option, not
    # the (missing) log.
    rc = main(["map", "--log", str(tmp_path / "missing.log"), option, value,
               "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0].startswith("jaxslam map: error:") and option in err[0]


def test_map_shared_options_default_per_source():
    # A shared option left unset takes its source's default: the filter's own for a simulated
    # source, the recorded-log declaration's for a recorded one.
    from experiments.cli import build_parser
    from experiments.cli.map import _fill_defaults
    from experiments.recorded.options import MapOptions
    from jaxslam.spec import FilterSpec

    parser = build_parser()
    sim = parser.parse_args(["map", "--scenario", "loop"])
    rec = parser.parse_args(["map", "--log", "intel.log"])
    given = parser.parse_args(["map", "--log", "intel.log", "--particles", "7"])
    for args in (sim, rec, given):
        _fill_defaults(args)
    assert (sim.particles, sim.refine_method, sim.out) == (
        FilterSpec.n_particles, FilterSpec.refine_method, "runs/map")
    d = MapOptions()
    assert (rec.particles, rec.refine_method, rec.out) == (d.particles, d.refine_method,
                                                           "runs/map-log")
    assert given.particles == 7 and d.particles != 7
    assert sim.particles != rec.particles  # the test is not vacuous


def test_map_takes_the_missions_name_for_the_temperature():
    # ``explore`` calls eq. 4's tempering --likelihood-temperature; ``map`` accepts that name
    # beside its own --temperature, for the same setting.
    from experiments.cli import build_parser

    parser = build_parser()
    for flag in ("--temperature", "--likelihood-temperature"):
        args = parser.parse_args(["map", "--scenario", "loop", flag, "7.5"])
        assert args.temperature == 7.5
    args = parser.parse_args(["explore", "--likelihood-temperature", "7.5"])
    assert args.likelihood_temperature == 7.5


@pytest.mark.parametrize("argv, message", [
    (["--islands", "3"], "--islands must be a positive divisor of --particles 40, got 3"),
    (["--islands", "0"], "--islands must be a positive divisor"),
    (["--known-poses", "--islands", "2"], "--known-poses maps with one particle"),
])
def test_map_bad_islands_on_a_simulated_source_are_one_line(tmp_path, capsys, argv, message):
    rc = main(["map", "--scenario", "loop", "--steps", "2", *argv, "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0]


def test_map_recorded_log_names_every_simulated_option_given(tmp_path, capsys):
    """Options of simulated sources given with a recorded log are all named in one line (they
    used to be ignored without a word); the options' defaults pass."""
    rc = main(["map", "--log", str(tmp_path / "missing.log"), "--known-poses", "--islands", "4",
               "--scan-slots", "0", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert all(o in err[0] for o in ("--known-poses", "--scan-slots", "--islands"))
    assert "options of simulated sources" in err[0]
    rc = main(["map", "--log", str(tmp_path / "missing.log"), "--scan-slots", "128",
               "--islands", "1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "options of simulated sources" not in err and "missing.log" in err
