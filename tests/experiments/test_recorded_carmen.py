"""CARMEN reader: each line type, each malformation, compression, format detection, writing."""

from __future__ import annotations

import gzip
import lzma
import math

import numpy as np
import pytest

from experiments.errors import UserError
from experiments.recorded import detect_format, read_log
from experiments.recorded.carmen import flaser_bearings, read_carmen, write_carmen
from experiments.recorded.log import laser_to_robot, relative_odometry, robot_to_laser


def _flaser(ranges, pose, odom, t, tag="FLASER"):
    rs = " ".join(f"{r:g}" for r in ranges)
    p = " ".join(f"{v:.12g}" for v in pose)
    o = " ".join(f"{v:.12g}" for v in odom)
    return f"{tag} {len(ranges)} {rs} {p} {o} {t:.6f} host {t - 100.0:.6f}"


def _robotlaser(ranges, laser, robot, t, start=-1.0, res=0.5, max_range=8.0, rem=()):
    rs = " ".join(f"{r:g}" for r in ranges)
    rm = " ".join(f"{v:g}" for v in rem)
    lz = " ".join(f"{v:.12g}" for v in laser)
    rb = " ".join(f"{v:.12g}" for v in robot)
    fov = res * (len(ranges) - 1)
    return (f"ROBOTLASER1 0 {start:g} {fov:g} {res:g} {max_range:g} 0.01 0 {len(ranges)} {rs} "
            f"{len(rem)} {rm} {lz} {rb} 0.1 0.0 0.5 0.3 1000 {t:.6f} host {t - 100:.6f}"
            .replace("  ", " "))


def _odom(pose, t):
    return f"ODOM {pose[0]:g} {pose[1]:g} {pose[2]:g} 0 0 0 {t:.6f} host {t - 100:.6f}"


def _write(tmp_path, lines, name="log.txt"):
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def _basic(tmp_path, name="log.txt"):
    lines = [
        "# message_name [message contents] ipc_timestamp ipc_hostname logger_timestamp",
        "PARAM robot_frontlaser_offset 0.25 nohost 0",
        _odom((0, 0, 0), 100.0),
        _flaser([1.0, 2.0, 81.83, 3.5], (9, 9, 9), (0.0, 0.0, 0.0), 100.05),
        _odom((0.1, 0, 0.01), 100.10),
        "TRUEPOS 1 2 3 4 5 6 100.12 host 0.12",
        _flaser([1.1, 2.1, 3.1, 80.0], (9, 9, 9), (0.2, 0.01, 0.02), 100.15),
    ]
    return _write(tmp_path, lines, name)


def test_flaser_odom_and_param(tmp_path):
    log = read_carmen(_basic(tmp_path))
    assert log.n_scans == 2 and log.n_beams == 4 and log.scan_kind == "FLASER"
    np.testing.assert_array_equal(log.times, [100.05, 100.15])
    # Even count: -90 + i * 45 deg.
    np.testing.assert_allclose(log.bearings, np.radians([-90, -45, 0, 45]), atol=1e-12)
    # >= 80 m (the default for FLASER) is a no return.
    np.testing.assert_array_equal(log.no_return, [[0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(log.ranges[0, :2], [1.0, 2.0])
    np.testing.assert_allclose(log.odom, [[0, 0, 0], [0.2, 0.01, 0.02]])
    np.testing.assert_allclose(log.odom_times, [100.0, 100.10])
    np.testing.assert_allclose(log.odom_poses[1], [0.1, 0, 0.01])
    np.testing.assert_allclose(log.laser_pose, [0.25, 0, 0])
    assert log.warnings == ()
    assert log.fov == pytest.approx(math.pi)


def test_flaser_bearing_conventions():
    b180 = flaser_bearings(180)
    assert b180[0] == pytest.approx(-math.pi / 2) and b180[-1] == pytest.approx(math.radians(89))
    b181 = flaser_bearings(181)
    assert b181[-1] == pytest.approx(math.pi / 2) and b181[1] - b181[0] == pytest.approx(
        math.radians(1))
    b361 = flaser_bearings(361)
    assert b361[1] - b361[0] == pytest.approx(math.radians(0.5))


def test_max_range_and_min_range_options(tmp_path):
    log = read_carmen(_basic(tmp_path), max_range=3.0, min_range=1.05)
    # 1.0 <= 1.05: no return; 3.5 >= 3: no return; 1.1 > 1.05: a return.
    np.testing.assert_array_equal(log.no_return, [[1, 0, 1, 1], [0, 0, 1, 1]])
    assert log.max_range == 3.0


def test_rear_laser(tmp_path):
    lines = ["PARAM robot_rearlaser_offset 0.3 nohost 0",
             _flaser([1.0, 2.0], (0, 0, 0), (0, 0, 0), 1.0, tag="RLASER"),
             _flaser([5.0, 6.0, 7.0], (0, 0, 0), (0, 0, 0), 1.0)]
    log = read_carmen(_write(tmp_path, lines), laser="rear")
    assert log.scan_kind == "RLASER" and log.n_beams == 2
    np.testing.assert_allclose(log.laser_pose, [-0.3, 0.0, math.pi], atol=1e-12)


def test_robotlaser1_own_angles_and_laser_pose(tmp_path):
    robot = (1.0, 2.0, math.pi / 2)
    # The laser 0.2 m ahead and 0.1 m left of the robot, turned by 0.1 rad.
    laser = (1.0 - 0.1, 2.0 + 0.2, math.pi / 2 + 0.1)
    lines = [
        _flaser([9.0, 9.0], (0, 0, 0), (0, 0, 0), 0.5),  # ignored: ROBOTLASER1 preferred
        _robotlaser([1.0, 2.0, 9.0, 3.0, 0.0], laser, robot, 1.0, rem=(5, 6)),
        _robotlaser([1.5, 2.5, 3.5, 8.5, 4.5], laser, robot, 1.1),
    ]
    log = read_carmen(_write(tmp_path, lines))
    assert log.scan_kind == "ROBOTLASER1" and log.n_scans == 2
    np.testing.assert_allclose(log.bearings, [-1.0, -0.5, 0.0, 0.5, 1.0])
    np.testing.assert_allclose(log.laser_pose, [0.2, 0.1, 0.1], atol=1e-9)
    assert log.max_range == 8.0
    # 9 >= 8 and 8.5 >= 8: no returns; 0.0 <= min_range 0: no return.
    np.testing.assert_array_equal(log.no_return, [[0, 0, 1, 0, 1], [0, 0, 0, 1, 0]])
    np.testing.assert_allclose(log.odom[0], robot)
    assert any("FLASER lines ignored" in w for w in log.warnings)


@pytest.mark.parametrize("compress", ["gz", "xz"])
def test_compressed_logs_read_the_same(tmp_path, compress):
    plain = _basic(tmp_path)
    data = plain.read_bytes()
    packed = tmp_path / f"log.{compress}"
    packed.write_bytes(gzip.compress(data) if compress == "gz" else lzma.compress(data))
    a, b = read_carmen(plain), read_log(packed)
    assert detect_format(packed) == "carmen"
    np.testing.assert_array_equal(a.ranges, b.ranges)
    np.testing.assert_array_equal(a.odom, b.odom)
    np.testing.assert_array_equal(a.times, b.times)


@pytest.mark.parametrize("line, message", [
    (_flaser([1.0, 2.0], (0, 0, 0), (0, 0, 0), 1.0).rsplit(" ", 6)[0], "truncated"),
    (_flaser([1.0, 2.0], (0, 0, 0), (0, 0, 0), 1.0).replace(" 2 1 ", " 2 x ", 1), "not a number"),
    (_flaser([1.0, float("nan")], (0, 0, 0), (0, 0, 0), 1.0), "range 2 is NaN"),
    (_flaser([1.0, -2.0], (0, 0, 0), (0, 0, 0), 1.0), "negative"),
    ("FLASER two 1 2 0 0 0 0 0 0 1.0 host 1.0", "must be an integer"),
    ("ODOM 1 2 3 0 0", "truncated"),
])
def test_malformed_line_is_an_error_naming_the_line(tmp_path, line, message):
    lines = [_flaser([1.0, 2.0], (0, 0, 0), (0, 0, 0), 0.5), line,
             _flaser([1.0, 2.0], (0, 0, 0), (0, 0, 0), 1.5)]
    path = _write(tmp_path, lines)
    with pytest.raises(UserError, match=rf"line 2: .*{message}") as err:
        read_carmen(path)
    assert "\n" not in str(err.value)
    log = read_carmen(path, skip_malformed=True)
    assert log.n_scans == 2
    assert log.warnings and log.warnings[0].startswith("skipped 1 malformed line(s), first: line 2")


def test_empty_log_and_log_without_scans(tmp_path):
    empty = tmp_path / "empty.log"
    empty.write_text("")
    with pytest.raises(UserError, match="empty log"):
        read_carmen(empty)
    only_odom = _write(tmp_path, [_odom((0, 0, 0), 1.0)], "odom.log")
    with pytest.raises(UserError, match="no laser scans"):
        read_carmen(only_odom)
    with pytest.raises(UserError, match="not found"):
        read_log(tmp_path / "missing.log")


def test_non_monotonic_times(tmp_path):
    jitter = [_flaser([1.0], (0, 0, 0), (0, 0, 0), t) for t in (1.0, 1.5, 1.2, 2.0)]
    log = read_carmen(_write(tmp_path, jitter, "jitter.log"))
    np.testing.assert_array_equal(log.times, [1.0, 1.5, 1.2, 2.0])  # file order kept
    assert "1 scan time(s) earlier than the scan before" in log.warnings[0]
    jump = [_flaser([1.0], (0, 0, 0), (0, 0, 0), t) for t in (1.0, 5.0, 2.0)]
    with pytest.raises(UserError, match="line 3: scan times are not monotonic"):
        read_carmen(_write(tmp_path, jump, "jump.log"))
    with pytest.raises(UserError, match="not monotonic"):
        read_carmen(_write(tmp_path, jitter, "jitter2.log"), max_backstep=0.1)


def test_geometry_change_is_an_error(tmp_path):
    lines = [_flaser([1.0, 2.0], (0, 0, 0), (0, 0, 0), 1.0),
             _flaser([1.0, 2.0, 3.0], (0, 0, 0), (0, 0, 0), 2.0)]
    with pytest.raises(UserError, match="line 2: FLASER has 3 readings"):
        read_carmen(_write(tmp_path, lines))


def test_binary_file_is_a_clear_error(tmp_path):
    p = tmp_path / "noise.log"
    p.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(UserError, match="not a text log"):
        read_log(p)


def test_write_and_read_back(tmp_path):
    log = read_carmen(_basic(tmp_path))
    poses = np.array([[1.0, 2.0, 0.3], [1.5, 2.1, -0.2]])
    out = write_carmen(tmp_path / "corrected.log", log, poses, comment="test")
    back = read_carmen(out)
    np.testing.assert_array_equal(back.times, log.times)
    np.testing.assert_array_equal(back.no_return, log.no_return)
    np.testing.assert_allclose(back.ranges[~log.no_return], log.ranges[~log.no_return])
    np.testing.assert_allclose(back.odom, log.odom)
    np.testing.assert_allclose(back.laser_pose, log.laser_pose)
    # The FLASER x y theta triple is the corrected pose.
    first = next(ln for ln in out.read_text().splitlines() if ln.startswith("FLASER")).split()
    np.testing.assert_allclose([float(v) for v in first[6:9]], poses[0])


def test_write_robotlaser_and_read_back(tmp_path):
    robot = (0.0, 0.0, 0.0)
    laser = (0.2, 0.1, 0.1)
    lines = [_robotlaser([1.0, 2.0, 9.0], laser, robot, 1.0),
             _robotlaser([1.5, 2.5, 3.5], laser, robot, 1.1)]
    log = read_carmen(_write(tmp_path, lines))
    poses = np.array([[1.0, 2.0, 0.3], [1.5, 2.1, -0.2]])
    back = read_carmen(write_carmen(tmp_path / "out.log", log, poses))
    np.testing.assert_allclose(back.bearings, log.bearings, atol=1e-9)
    np.testing.assert_allclose(back.laser_pose, log.laser_pose, atol=1e-6)
    np.testing.assert_allclose(back.odom, poses, atol=1e-6)  # the robot triple
    np.testing.assert_array_equal(back.no_return, log.no_return)


def test_pose_helpers_against_hand_computed_values():
    a = np.array([1.0, 2.0, math.pi / 2])
    b = np.array([1.0, 3.0, math.pi])
    np.testing.assert_allclose(relative_odometry(a, b), [1.0, 0.0, math.pi / 2], atol=1e-12)
    mount = np.array([0.5, 0.0, 0.0])
    np.testing.assert_allclose(robot_to_laser(a, mount), [1.0, 2.5, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(laser_to_robot(robot_to_laser(b, mount), mount), b, atol=1e-12)
