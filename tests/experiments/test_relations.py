"""The relations metric (Kümmerle et al. 2009): hand-computed cases, invariance, RPE, the CLI."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from experiments.errors import UserError
from experiments.evaluation import cli_evaluate
from experiments.evaluation import relations as R
from experiments.io.tum import write_tum

POSES = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2], [1.0, 1.0, math.pi]])
TIMES = np.array([10.0, 11.0, 12.5])


def _relations_file(tmp_path, rows, name="rel.txt"):
    p = tmp_path / name
    p.write_text("\n".join(" ".join(f"{v:.12g}" for v in r) for r in rows) + "\n")
    return p


def _hand_rows():
    # Pose 2 seen from pose 1 is (1, 0, 90 deg); the "truth" says (1.1, 0, 90 deg - 0.1 rad):
    # 0.1 m and 0.1 rad off. Pose 3 from pose 2 is (1, 0, 90 deg); the truth (1, 0.2, 90 deg +
    # 0.3 rad): 0.2 m and 0.3 rad off.
    return [[10.0, 11.0, 1.1, 0.0, 0.0, 0.0, 0.0, math.pi / 2 - 0.1],
            [11.0, 12.5, 1.0, 0.2, 0.0, 0.0, 0.0, math.pi / 2 + 0.3]]


def test_hand_computed_three_poses_two_relations(tmp_path):
    rel = R.read_relations(_relations_file(tmp_path, _hand_rows()))
    s, d = R.evaluate(rel, TIMES, POSES)
    np.testing.assert_allclose(d["trans"], [0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(d["rot"], np.degrees([0.1, 0.3]), atol=1e-10)
    assert s["relations"] == 2 and s["relations_unmatched"] == 0
    assert s["trans_mean_m"] == pytest.approx(0.15)
    assert s["trans_std_m"] == pytest.approx(math.sqrt(2 * 0.05**2))  # sample std, N - 1
    assert s["trans_sq_mean"] == pytest.approx((0.01 + 0.04) / 2)
    assert s["trans_sq_std"] == pytest.approx(math.sqrt(2 * 0.015**2))
    r = np.degrees([0.1, 0.3])
    assert s["rot_mean_deg"] == pytest.approx(r.mean())
    assert s["rot_std_deg"] == pytest.approx(abs(r[1] - r[0]) / math.sqrt(2))
    assert s["rot_sq_mean"] == pytest.approx(np.mean(r**2))


def test_rotation_error_wraps():
    # 179 deg against -179 deg is 2 deg, not 358.
    t, r = R.relation_errors(np.zeros((1, 3)), np.array([[0.0, 0.0, math.radians(179)]]),
                             np.array([[0.0, 0.0, math.radians(-179)]]))
    assert float(r[0]) == pytest.approx(2.0) and float(t[0]) == 0.0


def test_invariant_to_a_global_rigid_motion(tmp_path):
    rng = np.random.default_rng(0)
    n = 40
    poses = np.cumsum(rng.normal(0, [0.3, 0.3, 0.2], (n, 3)), axis=0)
    times = np.arange(n) * 0.5
    i1 = rng.integers(0, n, 30)
    i2 = rng.integers(0, n, 30)
    truth = R._between(poses[i1], poses[i2]) + rng.normal(0, [0.05, 0.05, 0.02], (30, 3))
    rel = R.Relations(times[i1], times[i2], truth, tuple(str(i) for i in range(30)))
    base, _ = R.evaluate(rel, times, poses)
    g = np.array([3.0, -7.0, 2.1])
    c, s = math.cos(g[2]), math.sin(g[2])
    moved = np.stack([g[0] + c * poses[:, 0] - s * poses[:, 1],
                      g[1] + s * poses[:, 0] + c * poses[:, 1], poses[:, 2] + g[2]], axis=1)
    other, _ = R.evaluate(rel, times, moved)
    for k in R.JSON_KEYS:
        assert other[k] == pytest.approx(base[k], rel=1e-9, abs=1e-12)
    assert base["trans_mean_m"] > 0.01  # not a vacuous comparison


def test_unmatched_relation_times(tmp_path):
    rows = _hand_rows() + [[11.0, 13.7, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
    rel = R.read_relations(_relations_file(tmp_path, rows))
    with pytest.raises(UserError, match=r"line 3: time 13.700000 matches no pose .*1 of 3"):
        R.evaluate(rel, TIMES, POSES)
    s, _ = R.evaluate(rel, TIMES, POSES, allow_unmatched=True)
    assert s["relations"] == 2 and s["relations_unmatched"] == 1
    elsewhere = R.read_relations(_relations_file(tmp_path, [[500.0, 501.0, 0, 0, 0, 0, 0, 0]],
                                                 "other.txt"))
    with pytest.raises(UserError, match="no relation time matches a pose"):
        R.evaluate(elsewhere, TIMES, POSES, allow_unmatched=True)


@pytest.mark.parametrize("text, message", [
    ("1 2 3 4 5 6 7", "expected 8 numbers"),
    ("1 2 3 4 0.5 0 0 0", "z, roll and pitch must be 0"),
    ("# only a comment", "no relations"),
])
def test_bad_relations_files(tmp_path, text, message):
    p = tmp_path / "bad.txt"
    p.write_text(text + "\n")
    with pytest.raises(UserError, match=message):
        R.read_relations(p)


def test_sparse_trajectory_is_carried_forward_by_odometry():
    from experiments.recorded.log import RecordedLog

    odom = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2],
                     [1.0, 2.0, math.pi / 2]])
    log = RecordedLog(source="t", format="carmen", times=np.array([1.0, 2.0, 3.0, 4.0]),
                      ranges=np.ones((4, 1), np.float32), no_return=np.zeros((4, 1), bool),
                      bearings=np.zeros(1), max_range=10.0, min_range=0.0, odom=odom,
                      odom_times=np.zeros(0), odom_poses=np.zeros((0, 3)),
                      laser_pose=np.zeros(3))
    # Poses at scans 1 and 3 only; the corrected pose of scan 3 is turned by 90 deg.
    t, p = R.complete_trajectory(np.array([1.0, 3.0]),
                                 np.array([[5.0, 5.0, 0.0], [7.0, 5.0, math.pi]]), log)
    np.testing.assert_array_equal(t, log.times)
    np.testing.assert_allclose(p[1], [6.0, 5.0, 0.0], atol=1e-12)   # 1 m ahead of scan 1
    np.testing.assert_allclose(p[3], [5.0, 5.0, math.pi], atol=1e-12)  # 2 m ahead, facing -x
    with pytest.raises(UserError, match="is no scan time"):
        R.complete_trajectory(np.array([1.5]), np.zeros((1, 3)), log)


def test_reference_trajectory_rpe():
    rng = np.random.default_rng(2)
    n = 30
    ref = np.cumsum(np.column_stack([np.full(n, 0.2), rng.normal(0, 0.05, n),
                                     rng.normal(0, 0.1, n)]), axis=0)
    t = np.arange(n) * 0.1
    rel = R.reference_relations(t, ref, t + 0.001, delta=1, unit="f")
    assert len(rel) == n - 1
    s, _ = R.evaluate(rel, t + 0.001, ref, time_tolerance=1e-9)
    assert s["trans_mean_m"] < 1e-12 and s["rot_mean_deg"] < 1e-10
    # Every second pose of the estimate shifted by 0.1 m along its own heading: every pair
    # (frames 1 apart) is off by exactly 0.1 m, and no rotation.
    est = ref.copy()
    est[1::2, 0] += 0.1 * np.cos(ref[1::2, 2])
    est[1::2, 1] += 0.1 * np.sin(ref[1::2, 2])
    s, d = R.evaluate(R.reference_relations(t, ref, t, all_pairs=True), t, est)
    np.testing.assert_allclose(d["trans"], 0.1, atol=1e-12)
    assert s["relations"] == n - 1 and s["rot_mean_deg"] < 1e-10
    # Non-overlapping pairs (evo's default) of 2 frames: half as many.
    assert len(R.reference_relations(t, ref, t, delta=2)) == len(range(0, n - 2, 2))
    # Metres: pairs at least 1 m of travel apart along the reference.
    rel_m = R.reference_relations(t, ref, t, delta=1.0, unit="m")
    step = np.hypot(*np.diff(ref[:, :2], axis=0).T)
    dist = np.concatenate([[0], np.cumsum(step)])
    i1 = np.searchsorted(t, rel_m.t1)
    i2 = np.searchsorted(t, rel_m.t2)
    assert np.all(dist[i2] - dist[i1] >= 1.0) and np.all(dist[i2 - 1] - dist[i1] < 1.0)
    with pytest.raises(UserError, match="no reference time is within"):
        R.reference_relations(t, ref, t + 5.0)


def _cli(argv):
    p = argparse.ArgumentParser()
    cli_evaluate.add_arguments(p)
    return cli_evaluate.run(p.parse_args(argv))


def test_cli_json_line_and_figure(tmp_path, capsys):
    traj = tmp_path / "est.tum"
    write_tum(traj, TIMES, POSES)
    rel = _relations_file(tmp_path, _hand_rows())
    fig = tmp_path / "err.png"
    assert _cli(["--relations", str(rel), "--trajectory", str(traj), "--json",
                 "--figure", str(fig)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    data = json.loads(out[0])
    assert tuple(data) == R.JSON_KEYS
    assert data["relations"] == 2 and data["trans_mean_m"] == pytest.approx(0.15)
    assert fig.stat().st_size > 1000
    # The 't x y theta' form (GMapping's) reads the same.
    txt = tmp_path / "poses.txt"
    txt.write_text("\n".join(f"{t:.6f} {x} {y} {th}" for t, (x, y, th) in zip(TIMES, POSES)))
    assert _cli(["--relations", str(rel), "--trajectory", str(txt), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["trans_mean_m"] == pytest.approx(0.15)
    # A TUM reference: the trajectory against itself has zero error.
    assert _cli(["--reference", str(traj), "--trajectory", str(traj), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["trans_mean_m"] == 0.0
