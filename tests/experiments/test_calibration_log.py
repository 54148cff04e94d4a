"""``jaxslam calibrate`` on recorded logs: a simulated CARMEN log, and Intel when it is there.

The simulated log: a 6 x 5 m room at 0.05 m cells with two obstacles, a 181-beam 180 deg
laser along an arc, ranges the exact distance to the first wall plus Gaussian noise of
``SIGMA_R``, each beam dropped (a no-return, written at 81.83 m) with probability
``1 - P_D``, no clutter, the odometry the true increments scaled by ``1 + 0.02 N(0, 1)``.
Written as FLASER/ODOM lines and read back by the CARMEN reader, then calibrated with the maps
built as it goes. What the fit must find, and why:

* ``P_d`` within 0.1 of ``P_D``: a beam whose first known cell is a mapped wall returns with
  probability ``P_D``; a return the model scores as clutter instead (away from every mapped
  cell centre in range and bearing) lowers the fitted ``P_d`` by its share, a few per cent;
* ``sigma_r`` between the true noise and the noise plus the cell-centre offset: the model's
  return lies at the hit cell's centre, the true one on the wall where the beam enters that
  cell, and the two differ along the beam by at most half the cell's diagonal (``0.035`` m;
  mostly one way, the centre lying behind the face), so the fitted spread is at most
  ``sqrt(0.01^2 + 0.05^2 / 2) = 0.037`` m. (A first bound of ``0.023`` m treated the offset
  as a symmetric spread over the cell; the fit gave 0.028.)
* the segment options pick the scans independently computed here, and bad segments are
  one-line errors (exit 2).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from worlds import walled_room

from experiments.cli import main
from experiments.sim.world import World

P_D = 0.9
SIGMA_R = 0.01
INTEL = Path(__file__).resolve().parents[3] / "shared" / "data" / "intel" / "intel.log.xz"


def _room() -> World:
    return walled_room((100, 120), 0.05, [(40, 60, 50, 58), (75, 78, 20, 60)])


def write_simulated_carmen(path, n_scans=24, seed=0) -> np.ndarray:
    """Write the module docstring's log; return the true poses ``(n_scans, 3)``."""
    rng = np.random.default_rng(seed)
    world = _room()
    bearings = np.radians(np.arange(-90, 91, 1.0))
    t = np.linspace(0, 1.0 * math.pi, n_scans)
    x, y = 3.0 + 1.6 * np.cos(t), 2.5 + 1.2 * np.sin(t)
    true = np.stack([x, y, np.arctan2(np.gradient(y), np.gradient(x))], 1)
    odom = [true[0].copy()]
    for k in range(1, n_scans):
        c, s = math.cos(true[k - 1, 2]), math.sin(true[k - 1, 2])
        d = true[k, :2] - true[k - 1, :2]
        dth = (true[k, 2] - true[k - 1, 2] + math.pi) % (2 * math.pi) - math.pi
        inc = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], dth])
        inc = inc * (1 + 0.02 * rng.standard_normal(3))
        o = odom[-1]
        co, so = math.cos(o[2]), math.sin(o[2])
        odom.append(np.array([o[0] + co * inc[0] - so * inc[1], o[1] + so * inc[0] + co * inc[1],
                              o[2] + inc[2]]))
    lines = ["PARAM robot_frontlaser_offset 0 nohost 0"]
    for k in range(n_scans):
        hit, _, _, t_enter = world.first_hits(true[k], bearings, 8.0)
        r = np.where(hit, t_enter + SIGMA_R * rng.standard_normal(len(bearings)), 81.83)
        r = np.where(rng.random(len(bearings)) < P_D, r, 81.83)
        ts = 100.0 + 0.5 * k
        p = " ".join(f"{v:.6f}" for v in odom[k])
        lines.append(f"ODOM {p} 0 0 0 {ts - 0.01:.6f} host 0")
        lines.append(f"FLASER {len(r)} {' '.join(f'{v:.4f}' for v in r)} {p} {p} {ts:.6f} host 0")
    Path(path).write_text("\n".join(lines) + "\n")
    return true


@pytest.fixture(scope="module")
def carmen(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "room.log"
    write_simulated_carmen(path)
    return path


def test_simulated_carmen_log_calibrates_pd_and_sigma_r(carmen, tmp_path, capsys):
    out = tmp_path / "cal"
    rc = main(["calibrate", "--log", str(carmen), "--particles", "2", "--iterations", "30",
               "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "motion_noise[3]" in text
    data = json.loads((out / "params.json").read_text())
    meta = data["_calibration"]
    assert meta["map"] == "build" and meta["segment"] == [0, 23]
    assert data["p_d"] == pytest.approx(P_D, abs=0.1)
    assert SIGMA_R < data["sigma_r"] < math.sqrt(SIGMA_R ** 2 + 0.05 ** 2 / 2)
    assert meta["final_loss"] < meta["initial_loss"]
    assert all(np.isfinite(data["motion_noise"]))


def test_segment_selection_and_bad_segments(carmen, tmp_path, capsys):
    from experiments.calibration_log import log_problem
    from experiments.recorded.formats import read_log
    from experiments.recorded.run import select_scans

    log = read_log(carmen)
    prob = log_problem(log, 2, max_scans=10)
    assert prob.segment == (0, 9)
    sub = log_problem(log, 2, time_range=(2.0, 6.0))
    # times 100.0 + 0.5 k: 2 s to 6 s after the first are scans 4 to 12
    assert sub.segment == (4, 12)
    assert int(prob.controls.shape[0]) == len(prob.scan_indices)
    np.testing.assert_array_equal(prob.controls[0], np.zeros(3))
    import dataclasses

    chosen = select_scans(dataclasses.replace(log, times=log.times[:10], ranges=log.ranges[:10],
                                              no_return=log.no_return[:10], odom=log.odom[:10]),
                          0.2, 0.1)
    np.testing.assert_array_equal(prob.scan_indices, chosen)
    for opts, words in [(["--max-scans", "99"], "--max-scans 99: the log (segment) has only 24"),
                        (["--time-range", "50:60"], "no scan of"),
                        (["--time-range", "6:2"], "expected 0 <= T0 < T1"),
                        (["--max-scans", "4", "--steps", "30"], "--steps 30: the segment gives"),
                        (["--map", "known"], "has no known map"),
                        (["--init", "p_d=1.5"], "p_d must be in (0, 1)"),
                        (["--method", "filter"], "--method laplace only")]:
        rc = main(["calibrate", "--log", str(carmen), "--out", str(tmp_path / "o"),
                   "--iterations", "1", *opts])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and words in err, (opts, err)


@pytest.mark.skipif(not INTEL.is_file(),
                    reason=f"the Intel log is not at {INTEL} (../shared/data/intel beside the "
                           f"checkout)")
def test_intel_segment_calibrates(tmp_path):
    out = tmp_path / "intel"
    rc = main(["calibrate", "--log", str(INTEL), "--max-scans", "200", "--steps", "6",
               "--particles", "2",
               "--iterations", "3", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "params.json").read_text())
    meta = data["_calibration"]
    assert meta["segment"] == [0, 199] and meta["steps"] == 6
    assert 0 < data["p_d"] < 1 and data["sigma_r"] > 0 and data["clutter_rate"] > 0
    assert len(data["motion_noise"]) == 4
    # three Adam steps at lr 0.1 move each fitted value by at most about 0.3 on the log scale
    assert abs(math.log(data["sigma_r"] / 0.05)) < 0.35
