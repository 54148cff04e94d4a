"""The planner comparison: common seeds, paired differences with Student-t intervals."""

import json
import math

import numpy as np
import pytest

from experiments import cli
from experiments.errors import UserError
from experiments.mission import MissionConfig
from experiments.study.compare import (
    COMPARE_METRICS,
    PlannerEntry,
    compare_runs,
    coverage_curves,
    history_metrics,
    paired_table,
    parse_planners,
)


def test_parse_planners():
    assert parse_planners("renyi:0.5, renyi:2,nearest") == [
        PlannerEntry("renyi", 0.5), PlannerEntry("renyi", 2.0), PlannerEntry("nearest")]
    assert parse_planners("renyi")[0].label == "renyi_a0.5"
    for bad, msg in [("greedy", "unknown planner"), ("nearest:2", "only renyi takes"),
                     ("renyi:-1", "alpha must be finite"), ("renyi:x", "bad alpha"),
                     ("nearest,nearest", "given twice")]:
        with pytest.raises(UserError, match=msg):
            parse_planners(bad)


def test_runs_share_seeds_across_planners_and_scenarios():
    runs = compare_runs(MissionConfig(seed=7), ["loop", "pillar-hall"],
                        parse_planners("renyi:2,nearest"), 3)
    assert len(runs) == 12
    seeds = {}
    for r in runs:
        sc, label, name = r.name.split("/")
        seeds.setdefault(name, set()).add(r.config.seed)
        assert r.config.scenario == sc
        assert r.config.planner == label.split("_")[0]
    assert all(len(s) == 1 for s in seeds.values()) and len(seeds) == 3
    assert {r.config.alpha for r in runs if r.config.planner == "renyi"} == {2.0}


def _metrics(seed, **kw):
    m = {k: 0.0 for k in COMPARE_METRICS}
    m.update(seed=seed, **kw)
    return m


def test_paired_differences_and_their_interval_by_hand():
    runs = compare_runs(MissionConfig(), ["loop"], parse_planners("renyi:1,nearest"), 3)
    seeds = [r.config.seed for r in runs[:3]]
    # renyi minus nearest: 1, 2, 3 in position error; nearest never reaches 95 % on seed 0
    metrics = [_metrics(s, mean_position_error=0.1 + d, steps_to_coverage_95=100 + d)
               for s, d in zip(seeds, (1.0, 2.0, 3.0))]
    metrics += [_metrics(s, mean_position_error=0.1, steps_to_coverage_95=None if i == 0
                         else 100.0) for i, s in enumerate(seeds)]
    table = {r["planner"]: r for r in paired_table(runs, metrics, "nearest")}
    r = table["renyi_a1"]
    assert r["mean_position_error_diff"] == pytest.approx(2.0)
    half = 4.302652729911275 * 1.0 / math.sqrt(3)  # t(0.975, 2) * sd / sqrt(n)
    assert r["mean_position_error_ci_low"] == pytest.approx(2.0 - half)
    assert r["mean_position_error_ci_high"] == pytest.approx(2.0 + half)
    assert r["mean_position_error_pairs"] == 3
    assert r["steps_to_coverage_95_pairs"] == 2  # the seed nearest never reached is left out
    assert r["steps_to_coverage_95_diff"] == pytest.approx(2.5)
    assert table["nearest"]["steps_to_coverage_95_reached"] == 2
    assert "mean_position_error_diff" not in table["nearest"]


def test_compare_command_end_to_end(tmp_path, capsys):
    out = tmp_path / "c"
    rc = cli.main(["compare", "--scenarios", "loop", "--planners", "renyi:2,nearest",
                   "--runs", "2", "--max-steps", "8", "--particles", "8", "--draws", "2",
                   "--eval-steps", "2", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "compare.json").read_text())
    assert {r["planner"] for r in data["table"]} == {"renyi_a2", "nearest"}
    assert len(data["runs"]) == 4
    assert (out / "compare.png").stat().st_size > 0 and (out / "compare.csv").exists()
    assert (out / "compare_coverage.png").stat().st_size > 0
    assert (out / "compare_paths.png").stat().st_size > 0
    # 8 steps never cover 90 % of the loop: the error at that coverage is absent, not 0
    assert all(r["position_error_to_coverage_90"] is None for r in data["runs"])
    assert "mean paired difference to nearest" in capsys.readouterr().out


def test_position_error_up_to_ninety_percent_coverage_by_hand():
    # coverage first reaches 0.9 at index 2: the mean of the errors at indices 0, 1 and 2
    h = dict(coverage=np.array([0.1, 0.5, 0.9, 0.95, 0.97]),
             pos_err=np.array([0.0, 0.03, 0.06, 5.0, 5.0]))
    assert history_metrics(h)["position_error_to_coverage_90"] == pytest.approx(0.03)
    h["coverage"] = np.array([0.1, 0.5, 0.89, 0.89, 0.89])
    assert history_metrics(h)["position_error_to_coverage_90"] is None
    with pytest.raises(ValueError, match="differ in length"):
        history_metrics(dict(coverage=np.zeros(3), pos_err=np.zeros(4)))


def test_coverage_curves_hold_a_finished_run_at_its_final_value():
    curves = coverage_curves({"a": [np.array([0.0, 0.4, 0.8]), np.array([0.2, 1.0])],
                              "b": [np.array([0.5])]})
    np.testing.assert_allclose(curves["a"], [0.1, 0.7, 0.9])  # (0.8 + 1.0) / 2 at step 2
    np.testing.assert_allclose(curves["b"], [0.5, 0.5, 0.5])
    assert len(coverage_curves({"a": [np.array([0.0, 1.0, 1.0])]}, n_steps=5)["a"]) == 6


@pytest.mark.parametrize("argv, message", [
    (["compare", "--scenarios", "moon"], "unknown scenario 'moon'"),
    (["compare", "--planners", "renyi:2", "--baseline", "nearest"], "--baseline 'nearest'"),
    (["compare", "--runs", "0"], "--runs must be >= 1"),
])
def test_bad_input_is_one_line(argv, message, tmp_path, capsys):
    assert cli.main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
