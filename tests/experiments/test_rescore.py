"""The decision study: saved decisions re-scored with the mission's own settings give the
mission's own rewards and choices; the command reads folders, writes its files, and rejects
bad input."""

import dataclasses
import json

import numpy as np
import pytest
from worlds import SMALL_ROOM

from experiments import cli
from experiments.mission import MissionConfig, run_mission
from experiments.study.rescore import load_decisions, rescore, summarise

ROOM = SMALL_ROOM
CFG = MissionConfig(world=ROOM, start=(0.6, 0.6, 0.0), particles=16, draws=2, eval_steps=2,
                    max_steps=60, decision_figures=0, figures=False, save_decisions=3, seed=2)


@pytest.fixture(scope="module")
def mission_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("rescore") / "run_000"
    run_mission(CFG, out)
    return out


def test_the_mission_records_each_decision(mission_dir):
    m = json.loads((mission_dir / "metrics.json").read_text())
    log = m["decision_log"]
    assert len(log) == m["decisions"] - (1 if m["terminated"] else 0)
    for rec in log:
        assert 0 <= rec["chosen"] < len(rec["kinds"]) == len(rec["scores"])
        assert rec["chosen_kind"] == rec["kinds"][rec["chosen"]]
        assert rec["tie"] == (rec["n_tied"] > 1)
    assert m["ties"] == sum(r["tie"] for r in log)
    assert m["revisits_chosen"] == sum(r["chosen_kind"] == "revisit" for r in log)
    assert len(list((mission_dir / "decisions").glob("*.npz"))) == min(3, len(log))


def test_rescoring_at_the_missions_settings_reproduces_its_choices(mission_dir):
    decisions = load_decisions([mission_dir])
    log = json.loads((mission_dir / "metrics.json").read_text())["decision_log"]
    rows = rescore(decisions, [CFG.alpha, 2.0], ["eq7"], progress=False)
    mine = [r for r in rows if r["alpha"] == CFG.alpha]
    assert len(mine) == len(decisions)
    for r in mine:
        rec = log[r["decision"]]
        assert r["chosen"] == rec["chosen"]
        np.testing.assert_allclose(r["rewards"], rec["scores"], rtol=1e-6)
    summary = summarise(rows, reference=("eq7", CFG.alpha))
    assert [s["alpha"] for s in summary] == [CFG.alpha, 2.0]
    assert summary[0]["changed"] == 0.0
    assert all(0.0 <= s["changed"] <= 1.0 and s["decisions"] == len(decisions) for s in summary)


def test_a_mission_with_the_monte_carlo_tie_test_is_reproduced_by_rescore(tmp_path):
    """``tie_se``: the mission's choices and tie flags come back when its saved decisions are
    re-scored (the per-draw rewards of the same key), and its tie sets hold every candidate
    the tolerance alone would tie. Pillar-hall's first decisions offer five to seven
    candidates, so the tie sets are real; the test on hand-computed standard errors is
    ``tests/planning/test_candidates.py::test_renyi_ties_within_the_monte_carlo_error``."""
    cfg = MissionConfig(scenario="pillar-hall", particles=8, draws=3, eval_steps=2,
                        max_steps=20, replan_every=5, decision_figures=0, figures=False,
                        save_decisions=4, seed=2, tie_se=3.0)
    run_mission(cfg, tmp_path / "run_000")
    log = json.loads((tmp_path / "run_000" / "metrics.json").read_text())["decision_log"]
    rows = rescore(load_decisions([tmp_path / "run_000"]), [cfg.alpha], ["eq7"],
                   progress=False)
    assert len(rows) == 4
    assert max(len(log[r["decision"]]["kinds"]) for r in rows) >= 3
    for r in rows:
        rec = log[r["decision"]]
        assert (r["chosen"], r["tie"], r["n_tied"]) == (rec["chosen"], rec["tie"],
                                                        rec["n_tied"])
        scores = np.asarray(rec["scores"], dtype=np.float64)
        by_tolerance = scores >= scores.max() - cfg.tie_tolerance * max(abs(scores.max()), 1.0)
        assert rec["n_tied"] >= by_tolerance.sum()


def test_rescore_command_writes_its_files(mission_dir, tmp_path, capsys):
    out = tmp_path / "r"
    assert cli.main(["rescore", str(mission_dir.parent), "--alphas", "0.5,1", "--variants",
                     "eq7", "--out", str(out)]) == 0
    for f in ("rescore.json", "rescore.csv", "rescore.png"):
        assert (out / f).stat().st_size > 0
    data = json.loads((out / "rescore.json").read_text())
    assert [s["alpha"] for s in data["summary"]] == [0.5, 1.0]


@pytest.mark.parametrize("argv, message", [
    (["rescore", "{tmp}"], "no saved decisions"),
    (["rescore", "{run}", "--alphas", "x"], "--alphas: expected comma-separated numbers"),
    (["rescore", "{run}", "--alphas", "-1"], "--alphas must be finite and >= 0"),
    (["rescore", "{run}", "--variants", "greedy"], "unknown variant 'greedy'"),
])
def test_bad_input_is_one_line(argv, message, mission_dir, tmp_path, capsys):
    argv = [a.format(tmp=tmp_path, run=mission_dir) for a in argv]
    assert cli.main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_config_round_trips_with_save_decisions():
    c = dataclasses.replace(CFG, save_decisions=5)
    assert MissionConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
