"""The Intel Research Lab log, mapped and scored, when the data lies beside the checkout.

The data (``../shared/data/intel``: the raw CARMEN log, the same log as a ROS 1 bag and the
ground-truth relations) is not part of the repository; without it these tests are skipped.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

INTEL = Path(__file__).resolve().parents[3] / "shared" / "data" / "intel"
LOG = INTEL / "intel.log.xz"
BAG = INTEL / "intel-odom-original.bag.xz"
RELATIONS = INTEL / "intel.relations"

pytestmark = pytest.mark.skipif(
    not (LOG.is_file() and RELATIONS.is_file()),
    reason=f"the Intel data is not at {INTEL} (../shared/data/intel beside the checkout)")


@pytest.fixture(scope="module")
def log():
    from experiments.recorded import read_log

    return read_log(LOG)


def test_intel_log_reads_as_documented(log):
    assert log.n_scans == 13631 and log.n_beams == 180 and log.scan_kind == "FLASER"
    assert log.odom_times.shape == (26915,)
    # About 3 % of the readings are "no return" (81.83 m); the longest return is 26.4 m.
    assert 0.02 < log.no_return.mean() < 0.04
    assert float(log.ranges[~log.no_return].max()) == pytest.approx(26.37, abs=0.01)
    assert log.warnings and "kept in file order" in log.warnings[0]


@pytest.mark.skipif(not BAG.is_file(), reason=f"no {BAG.name}")
def test_intel_bag_reads_into_the_carmen_log(log):
    # The bag was written in the CARMEN log's order with its record times set to the header
    # stamps (the ipc_timestamps, 631 scans and 602 odometry messages stamped later than the
    # ones logged after them). Read in its write order, with each scan taking the odometry
    # written last before it, it is the CARMEN log: the same scans in the same order and the
    # odometry of the FLASER lines (the logger's last ODOM), not the stamp-interpolated one
    # (odometry path 593 m against 508 m).
    from experiments.recorded import read_log

    bag = read_log(BAG)
    assert bag.format == "ros1" and bag.n_scans == log.n_scans
    np.testing.assert_allclose(bag.times, log.times, atol=1e-6)
    both = ~log.no_return & ~bag.no_return
    np.testing.assert_allclose(bag.ranges[both], log.ranges[both], atol=1e-5)
    np.testing.assert_allclose(bag.odom, log.odom, atol=1e-6)
    assert "631 scan and 602 odometry stamp(s) out of the bag's write order" in bag.warnings[1]
    path = np.sum(np.hypot(*np.diff(bag.odom[:, :2], axis=0).T))
    assert path == pytest.approx(508.4, abs=0.1)


def test_first_2500_scans_map_and_score(tmp_path, log, capsys):
    # 276 integrated scans; raw odometry is 2.65 m off on these relations, GMapping 0.034 m.
    from experiments.recorded import cli_map_log

    parser = argparse.ArgumentParser()
    cli_map_log.add_arguments(parser)
    out = tmp_path / "intel"
    args = parser.parse_args(["--log", str(LOG), "--max-scans", "2500", "--particles", "20",
                              "--relations", str(RELATIONS), "--out", str(out),
                              "--no-compilation-cache"])
    assert cli_map_log.run(args) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans_read"] == 2500 and m["scans_integrated"] == 276
    assert m["relations"] == 401
    assert m["trans_mean_m"] < 0.1 and m["rot_mean_deg"] < 3.0
    for name in ("map.pgm", "map.yaml", "map.png", "corrected.log", "trajectory_est.tum"):
        assert (out / name).stat().st_size > 0
    from experiments.io.tum import read_tum
    from experiments.recorded.carmen import read_carmen

    t, _ = read_tum(out / "trajectory_est.tum")
    np.testing.assert_array_equal(t, log.times[:2500])
    corrected = read_carmen(out / "corrected.log")
    np.testing.assert_allclose(corrected.times, log.times[:2500])
    # The evaluate command scores the written trajectory to the same numbers.
    from experiments.evaluation import cli_evaluate

    ep = argparse.ArgumentParser()
    cli_evaluate.add_arguments(ep)
    capsys.readouterr()
    assert cli_evaluate.run(ep.parse_args(["--relations", str(RELATIONS), "--trajectory",
                                           str(out / "trajectory_est.tum"), "--json",
                                           "--allow-unmatched"])) == 0
    e = json.loads(capsys.readouterr().out)
    assert e["relations"] == 401
    assert e["trans_mean_m"] == pytest.approx(m["trans_mean_m"], rel=1e-6, abs=1e-7)


@pytest.mark.slow
def test_whole_log():
    """The whole log at the command's defaults (about two minutes on two cores)."""
    from experiments.evaluation.relations import evaluate, read_relations
    from experiments.recorded import read_log
    from experiments.recorded.options import MapOptions
    from experiments.recorded.run import map_log

    log = read_log(LOG)
    res = map_log(log, MapOptions())
    s, _ = evaluate(read_relations(RELATIONS), log.times, res.robot_poses)
    assert s["relations"] == 2984
    # Raw odometry: 7.37 m; GMapping 0.0465 m.
    assert s["trans_mean_m"] < 0.1
