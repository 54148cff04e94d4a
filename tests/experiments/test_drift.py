"""``experiments.study.drift``: the random-walk fit of a batch's position errors."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.study import drift


def _walks(rng, runs, steps, sd):
    """Planar random walks from the origin: |e_t| with E|e_t|^2 = 2 sd^2 t."""
    steps_xy = rng.normal(0.0, sd, size=(runs, steps, 2))
    pos = np.concatenate([np.zeros((runs, 1, 2)), np.cumsum(steps_xy, axis=1)], axis=1)
    return np.hypot(pos[..., 0], pos[..., 1])


def test_the_fit_recovers_a_random_walks_step():
    rng = np.random.default_rng(0)
    err = _walks(rng, 2000, 200, 0.002)
    a = drift.fit_random_walk(err, t0=10)
    # E|e_t|^2 = 2 sd^2 t exactly; 2000 runs put the estimate within a few per cent.
    assert a == pytest.approx(2 * 0.002 ** 2, rel=0.05)
    # A cloud-sized constant error is no random walk: its fitted step shrinks with the span.
    flat = np.full((10, 401), 0.003)
    assert drift.fit_random_walk(flat, 10) < drift.fit_random_walk(flat[:, :101], 10)
    with pytest.raises(ValueError, match="more than t0"):
        drift.fit_random_walk(err[:, :5], t0=10)


def test_the_command_reads_a_batch_and_writes_its_table_and_figure(tmp_path, capsys):
    rng = np.random.default_rng(1)
    err = _walks(rng, 6, 120, 0.003)
    for i in range(6):
        n = 121 if i < 5 else 40  # the last run is too short and is left out
        d = tmp_path / f"run_{i:03d}"
        d.mkdir()
        np.savez(d / "history.npz", pos_err=err[i, :n],
                 diversity_pose_spread=np.full(n, 0.002),
                 diversity_pose_in_95=(np.arange(n) < 10).astype(float))
    assert drift.main([str(tmp_path), "--steps", "100"]) == 0
    out = capsys.readouterr().out
    assert "5 runs of at least 100 steps (1 shorter left out)" in out
    assert "| 60 |" in out and "| 150 |" not in out
    assert (tmp_path / "drift.png").stat().st_size > 0
    hist = drift.load_histories(tmp_path, 100)
    table = drift.drift_table(hist)
    row = next(r for r in table["rows"] if r["step"] == 30)
    assert row["rms_error"] == pytest.approx(np.sqrt(np.mean(err[:5, 30] ** 2)))
    assert row["spread"] == 0.002 and row["inside"] == 0.0
    assert table["step_sd"] == pytest.approx(np.sqrt(drift.fit_random_walk(err[:5, :101])))


def test_bad_folders_and_spans_are_one_line_errors(tmp_path, capsys):
    assert drift.main([str(tmp_path / "none")]) == 2
    assert "no run_*/history.npz under" in capsys.readouterr().err
    assert drift.main([str(tmp_path), "--steps", "5", "--t0", "10"]) == 2
    assert "--steps 5 must exceed --t0 10" in capsys.readouterr().err
