"""ROS 1 and ROS 2 bags written with rosbags inside the test, read back as a recorded log."""

from __future__ import annotations

import lzma
import math

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from experiments.errors import UserError
from experiments.recorded import detect_format, read_log
from experiments.recorded.bag import read_bag

T0 = 1_600_000_000


def _types(ros1: bool):
    if not ros1:
        return get_typestore(Stores.ROS2_HUMBLE)
    ts = get_typestore(Stores.ROS1_NOETIC)  # has no tf2_msgs: register TFMessage
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                   "tf2_msgs/msg/TFMessage"))
    return ts


def _header(ts, t, frame):
    sec = math.floor(t)
    return ts.types["std_msgs/msg/Header"](
        seq=0, stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((t - sec) * 1e9)),
        frame_id=frame) if "seq" in ts.types["std_msgs/msg/Header"].__dataclass_fields__ else \
        ts.types["std_msgs/msg/Header"](
            stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((t - sec) * 1e9)),
            frame_id=frame)


def _quat(ts, yaw):
    return ts.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                     w=math.cos(yaw / 2))


def _scan(ts, t, ranges, frame="laser"):
    return ts.types["sensor_msgs/msg/LaserScan"](
        header=_header(ts, t, frame), angle_min=-0.5, angle_max=0.5, angle_increment=0.5,
        time_increment=0.0, scan_time=0.1, range_min=0.1, range_max=10.0,
        ranges=np.asarray(ranges, np.float32), intensities=np.zeros(0, np.float32))


def _odom(ts, t, pose):
    T = ts.types
    p = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=pose[0], y=pose[1], z=0.0),
        orientation=_quat(ts, pose[2]))
    tw = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                      angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0))
    return T["nav_msgs/msg/Odometry"](
        header=_header(ts, t, "odom"), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=np.zeros(36)))


def _tf(ts, t, parent, child, pose):
    T = ts.types
    tr = T["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, t, parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=pose[0], y=pose[1], z=0.0),
            rotation=_quat(ts, pose[2])))
    return T["tf2_msgs/msg/TFMessage"](transforms=[tr])


ODOM = [(T0 + 0.0, (0.0, 0.0, 0.0)), (T0 + 1.0, (1.0, 0.0, 0.2)), (T0 + 2.0, (1.0, 1.0, 1.0))]
SCANS = [(T0 + 0.5, [1.0, math.inf, 3.0]), (T0 + 1.5, [2.0, 12.0, 0.05]),
         (T0 + 2.0, [4.0, 5.0, 6.0])]
MOUNT = (0.2, -0.1, 0.05)


def _writer(path, ros1: bool):
    """``(writer, typestore, serialize)`` for a ROS 1 bag file or a ROS 2 bag folder."""
    ts = _types(ros1)
    if ros1:
        from rosbags.rosbag1 import Writer
        writer = Writer(path)
    else:
        from rosbags.rosbag2 import Writer
        writer = Writer(path, version=8)
    return writer, ts, ts.serialize_ros1 if ros1 else ts.serialize_cdr


def _write_bag(path, ros1: bool, scans=SCANS, with_odom=True, with_tf=True, extra_scan=False):
    writer, ts, ser = _writer(path, ros1)
    with writer:
        kw = {"typestore": ts}
        c_scan = writer.add_connection("/scan", "sensor_msgs/msg/LaserScan", **kw)
        c_scan2 = writer.add_connection("/scan2", "sensor_msgs/msg/LaserScan", **kw) \
            if extra_scan else None
        c_odom = writer.add_connection("/odom", "nav_msgs/msg/Odometry", **kw) if with_odom \
            else None
        c_tf = writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", **kw) if with_tf else None
        c_static = writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", **kw)
        events = []
        events.append((T0 - 1.0, c_static, _tf(ts, T0 - 1.0, "base_link", "laser", MOUNT)))
        for t, pose in ODOM:
            if c_odom is not None:
                events.append((t, c_odom, _odom(ts, t, pose)))
            if c_tf is not None:
                events.append((t, c_tf, _tf(ts, t, "odom", "base_link", pose)))
        for t, r in scans:
            events.append((t + 1e-4, c_scan, _scan(ts, t, r)))
            if c_scan2 is not None:
                events.append((t + 2e-4, c_scan2, _scan(ts, t, r)))
        events.sort(key=lambda e: e[0])
        for t, con, msg in events:
            writer.write(con, round(t * 1e9), ser(msg, con.msgtype))
    return path


@pytest.fixture(params=["ros1", "ros2"])
def bag(request, tmp_path):
    ros1 = request.param == "ros1"
    path = tmp_path / ("test.bag" if ros1 else "test_bag")
    return request.param, _write_bag(path, ros1)


def _expected_odom():
    # Linear interpolation in x, y and heading between the odometry messages.
    return np.array([[0.5, 0.0, 0.1], [1.0, 0.5, 0.6], [1.0, 1.0, 1.0]])


def test_bag_reads_scans_odometry_and_mount(bag):
    fmt, path = bag
    assert detect_format(path) == fmt
    log = read_log(path)
    assert log.format == fmt and log.n_scans == 3 and log.n_beams == 3
    np.testing.assert_allclose(log.times - T0, [0.5, 1.5, 2.0], atol=1e-6)
    np.testing.assert_allclose(log.bearings, [-0.5, 0.0, 0.5])
    # inf: no return; 12 >= range_max 10: no return; 0.05 < range_min 0.1: no return.
    np.testing.assert_array_equal(log.no_return, [[0, 1, 0], [0, 1, 1], [0, 0, 0]])
    np.testing.assert_allclose(log.ranges[0, [0, 2]], [1.0, 3.0])
    np.testing.assert_allclose(log.odom, _expected_odom(), atol=1e-6)
    np.testing.assert_allclose(log.laser_pose, MOUNT, atol=1e-6)
    assert log.max_range == 10.0


def test_bag_odometry_from_tf(bag):
    _, path = bag
    log = read_bag(path, odom_topic="/tf")
    np.testing.assert_allclose(log.odom, _expected_odom(), atol=1e-6)


def test_bag_tf_only(tmp_path):
    path = _write_bag(tmp_path / "tf_only.bag", ros1=True, with_odom=False)
    log = read_log(path)
    np.testing.assert_allclose(log.odom, _expected_odom(), atol=1e-6)


def test_compressed_ros1_bag(tmp_path):
    path = _write_bag(tmp_path / "a.bag", ros1=True)
    packed = tmp_path / "a.bag.xz"
    packed.write_bytes(lzma.compress(path.read_bytes()))
    assert detect_format(packed) == "ros1"
    np.testing.assert_allclose(read_log(packed).odom, _expected_odom(), atol=1e-6)


def test_topic_errors(bag, tmp_path):
    _, path = bag
    with pytest.raises(UserError, match=r"no topic /front_scan \(topics: "):
        read_bag(path, scan_topic="/front_scan")
    with pytest.raises(UserError, match="no topic /wheel_odom"):
        read_bag(path, odom_topic="/wheel_odom")
    with pytest.raises(UserError, match="is nav_msgs/msg/Odometry, not sensor_msgs/LaserScan"):
        read_bag(path, scan_topic="/odom")
    two = _write_bag(tmp_path / "two.bag", ros1=True, extra_scan=True)
    with pytest.raises(UserError, match="several LaserScan topics"):
        read_bag(two)
    assert read_bag(two, scan_topic="/scan2").n_scans == 3
    none = _write_bag(tmp_path / "none.bag", ros1=True, with_odom=False, with_tf=False)
    with pytest.raises(UserError, match="no odometry"):
        read_bag(none)


def test_nan_reading_and_time_errors(tmp_path):
    nan = [(T0 + 0.5, [1.0, math.nan, 3.0])]
    path = _write_bag(tmp_path / "nan.bag", ros1=True, scans=nan)
    with pytest.raises(UserError, match="message 1: reading 2 is NaN"):
        read_bag(path)
    log = read_bag(path, nan_as_no_return=True)
    assert log.no_return[0, 1] and "1 NaN reading(s)" in log.warnings[0]
    late = [(T0 + 5.0, [1.0, 2.0, 3.0])]
    with pytest.raises(UserError, match="outside the odometry's time span"):
        read_bag(_write_bag(tmp_path / "late.bag", ros1=True, scans=late))


def test_not_a_bag(tmp_path):
    p = tmp_path / "fake.bag"
    p.write_bytes(b"#ROSBAG V2.0\nthis is not a bag")
    with pytest.raises(UserError, match="cannot open as a ROS bag"):
        read_log(p)
    d = tmp_path / "folder"
    d.mkdir()
    with pytest.raises(UserError, match="not a ROS 2 bag"):
        read_log(d)


def _write_in_order(path, ros1: bool, events):
    """Write ``(record_time, topic, stamp, payload)`` events in the order given."""
    writer, ts, ser = _writer(path, ros1)
    with writer:
        kw = {"typestore": ts}
        con = {"/scan": writer.add_connection("/scan", "sensor_msgs/msg/LaserScan", **kw),
               "/odom": writer.add_connection("/odom", "nav_msgs/msg/Odometry", **kw)}
        for rec, topic, stamp, payload in events:
            msg = _scan(ts, stamp, payload, frame="base_link") if topic == "/scan" else \
                _odom(ts, stamp, payload)
            writer.write(con[topic], round(rec * 1e9), ser(msg, con[topic].msgtype))
    return path


def test_bag_written_out_of_stamp_order_keeps_its_write_order(tmp_path):
    # As the Intel bag: messages written in the order they were logged, their record times
    # set to their header stamps, one scan stamped late (2.4, written before the odometry
    # stamped 2 and the scan stamped 2.2). Sorted by record time it would come after them
    # and take the odometry interpolated at 2.4; in write order it follows the odometry
    # written before it, as a CARMEN logger would have recorded it.
    odom = [(T0 + 0.0, (0.0, 0.0, 0.0)), (T0 + 1.0, (1.0, 0.0, 0.2)),
            (T0 + 2.0, (2.0, 0.5, 0.4)), (T0 + 3.0, (3.0, 1.5, 0.6))]
    r = [1.0, 2.0, 3.0]
    events = [(odom[0][0], "/odom", odom[0][0], odom[0][1]),
              (T0 + 0.5, "/scan", T0 + 0.5, r),
              (odom[1][0], "/odom", odom[1][0], odom[1][1]),
              (T0 + 2.4, "/scan", T0 + 2.4, [4.0, 5.0, 6.0]),  # stamped late
              (odom[2][0], "/odom", odom[2][0], odom[2][1]),
              (T0 + 2.2, "/scan", T0 + 2.2, r),
              (odom[3][0], "/odom", odom[3][0], odom[3][1])]
    log = read_bag(_write_in_order(tmp_path / "late.bag", True, events))
    np.testing.assert_allclose(log.times - T0, [0.5, 2.4, 2.2], atol=1e-6)
    np.testing.assert_allclose(log.ranges[1], [4.0, 5.0, 6.0])
    np.testing.assert_allclose(log.odom, [odom[0][1], odom[1][1], odom[2][1]], atol=1e-9)
    assert len(log.warnings) == 2 and "1 scan stamp(s) earlier" in log.warnings[0]
    assert "1 scan and 0 odometry stamp(s) out of the bag's write order" in log.warnings[1]


@pytest.mark.parametrize("ros1", [True, False])
def test_bag_in_stamp_order_interpolates_the_odometry(tmp_path, ros1):
    # The same messages written in stamp order: no warning, the odometry interpolated at the
    # scan stamps (the late scan now between the odometry at 2 and 3).
    odom = [(T0 + 0.0, (0.0, 0.0, 0.0)), (T0 + 1.0, (1.0, 0.0, 0.2)),
            (T0 + 2.0, (2.0, 0.5, 0.4)), (T0 + 3.0, (3.0, 1.5, 0.6))]
    events = sorted([(t, "/odom", t, p) for t, p in odom]
                    + [(T0 + s, "/scan", T0 + s, [1.0, 2.0, 3.0]) for s in (0.5, 2.2, 2.4)])
    log = read_bag(_write_in_order(tmp_path / ("ok.bag" if ros1 else "ok"), ros1, events))
    assert log.warnings == ()
    np.testing.assert_allclose(log.times - T0, [0.5, 2.2, 2.4], atol=1e-6)
    np.testing.assert_allclose(log.odom, [[0.5, 0.0, 0.1], [2.2, 0.7, 0.44], [2.4, 0.9, 0.48]],
                               atol=1e-6)


def test_ros2_bag_stamps_out_of_record_order(tmp_path):
    # A ROS 2 bag's record times are its write order: a scan whose header stamp steps back
    # stays where it was recorded and takes the odometry recorded before it.
    odom = [(T0 + 0.0, (0.0, 0.0, 0.0)), (T0 + 1.0, (1.0, 0.0, 0.2)),
            (T0 + 2.0, (2.0, 0.5, 0.4))]
    events = [(odom[0][0], "/odom", odom[0][0], odom[0][1]),
              (T0 + 0.5, "/scan", T0 + 0.5, [1.0, 2.0, 3.0]),
              (odom[1][0], "/odom", odom[1][0], odom[1][1]),
              (T0 + 1.5, "/scan", T0 + 1.6, [1.0, 2.0, 3.0]),  # recorded at 1.5, stamped 1.6
              (T0 + 1.7, "/scan", T0 + 1.55, [1.0, 2.0, 3.0]),
              (odom[2][0], "/odom", odom[2][0], odom[2][1])]
    log = read_bag(_write_in_order(tmp_path / "r2", False, events))
    np.testing.assert_allclose(log.times - T0, [0.5, 1.6, 1.55], atol=1e-6)
    np.testing.assert_allclose(log.odom, [odom[0][1], odom[1][1], odom[1][1]], atol=1e-9)
    assert "1 scan and 0 odometry stamp(s)" in log.warnings[1]
