"""``experiments.study.bias``: a batch's shared signed error and the lag of its moves."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.io.tum import write_tum
from experiments.study import bias


def test_move_and_start_frame_errors_against_hand_computed_poses():
    # The robot drives north (heading 90 deg) 0.1 a step; the estimate covers 0.099 of each.
    true = np.array([[1.0, 2.0 + 0.1 * k, np.pi / 2] for k in range(4)])
    est = np.array([[1.0, 2.0 + 0.099 * k, np.pi / 2] for k in range(4)])
    e = bias.move_errors(true, est)
    np.testing.assert_allclose(e, [[0.001, 0.0, 0.0]] * 3, atol=1e-12)
    # In the start frame (heading 90 deg) the world's +y is +x: truth ahead by 0.001 k.
    s = bias.start_frame_errors(true, est, true[0])
    np.testing.assert_allclose(s, [[0.001 * k, 0.0] for k in range(4)], atol=1e-12)
    # A heading error wraps: 179 deg against -179 deg is -2 deg, not 358.
    t2 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.radians(179.0)]])
    e2 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.radians(-179.0)]])
    assert bias.move_errors(t2, e2)[0, 2] == pytest.approx(np.radians(-2.0))


def _write_run(folder, true, est, controls, collided, coverage, step_length=0.1):
    folder.mkdir(parents=True)
    write_tum(folder / "trajectory_true.tum", np.arange(len(true)), true)
    write_tum(folder / "trajectory_est.tum", np.arange(len(est)), est)
    np.savez(folder / "history.npz", controls=controls, collided=collided, coverage=coverage)
    (folder / "metrics.json").write_text(json.dumps(
        dict(start_pose=true[0].tolist(), config=dict(step_length=step_length))))


def _batch(tmp_path, runs=4, steps=30, lag=0.002):
    """Runs that drive east 0.1 a step, with a turn in place every 5th step and one collided
    move; the estimate lags by ``lag`` on the steps that uncover much of the map only."""
    for i in range(runs):
        controls = np.tile([0.1, 0.0], (steps, 1))
        controls[::5] = [0.0, 0.3]  # turns in place: not straight moves
        collided = np.zeros(steps, bool)
        collided[7] = True
        gains = np.where(np.arange(steps) % 2 == 0, 0.001, 0.02)  # even steps: little new map
        true = [np.array([0.5, 0.5 + 0.01 * i, 0.0])]
        est = [true[0].copy()]
        for k in range(steps):
            d = controls[k, 0]
            true.append(true[-1] + [d, 0.0, 0.0])
            est.append(est[-1] + [d - (lag if gains[k] > 0.01 and d > 0 else 0.0), 0.0, 0.0])
        coverage = np.concatenate([[0.1], 0.1 + np.cumsum(gains)])
        _write_run(tmp_path / "sc" / "nearest" / f"run_{i:03d}", np.array(true), np.array(est),
                   controls, collided, coverage)


def test_the_tables_find_a_lag_on_exploring_moves_only(tmp_path):
    _batch(tmp_path)
    runs = bias.load_runs(tmp_path)
    assert len(runs) == 4 and runs[0]["name"] == "sc/nearest/run_000"
    t = bias.bias_tables(runs, at=(1, 10, 29), bins=(0.5,))
    low, high = t["moves"]
    # Per run: 30 steps, 6 turns, one collision (step 7, odd: a high-gain step).
    assert low["n"] == 4 * 12 and high["n"] == 4 * 11
    assert low["mean"] == pytest.approx(0.0, abs=1e-9)
    assert high["mean"] == pytest.approx(0.002, abs=1e-7)
    assert high["share"] == pytest.approx(0.02, rel=1e-5)
    assert high["ci_low"] == pytest.approx(0.002, abs=1e-6)  # every run the same: no spread
    # Start frame: every run lags by 0.002 for each odd (high-gain) move before step t that
    # moved; at step 10 those are steps 1, 3, 7, 9 (5 is a turn): 0.008.
    row10 = next(r for r in t["start_frame"] if r["step"] == 10)
    assert row10["x"]["mean"] == pytest.approx(0.008, abs=1e-7)
    assert row10["x"]["above"] == 1.0 and row10["y"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert [r["step"] for r in t["start_frame"]] == [1, 10, 29]


def test_the_command_prints_writes_and_refuses_bad_input(tmp_path, capsys):
    _batch(tmp_path, runs=3, steps=12)
    js = tmp_path / "bias.json"
    assert bias.main([str(tmp_path), "--at", "1,5,500", "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "3 runs under" in out and "| 5 | 3 |" in out and "| 500 |" not in out
    assert (tmp_path / "bias.png").stat().st_size > 0
    assert json.loads(js.read_text())["runs"] == 3
    assert bias.main([str(tmp_path / "nothing")]) == 2
    assert "no finished run" in capsys.readouterr().err
    assert bias.main([str(tmp_path), "--bins", "0.8,0.5"]) == 2
    assert "--bins must be increasing quantiles" in capsys.readouterr().err
    assert bias.main([str(tmp_path), "--at", "1,x"]) == 2
    assert "--at must be numbers" in capsys.readouterr().err
    bad = tmp_path / "sc" / "nearest" / "run_000" / "trajectory_est.tum"
    bad.write_text("0 1 2\n")
    assert bias.main([str(tmp_path)]) == 2
    assert "expected 8 numbers" in capsys.readouterr().err
