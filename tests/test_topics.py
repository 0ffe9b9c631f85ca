"""The one topic reader (toolkit.io.topics): bags and MCAPs (indexed, unindexed; cdr and ros1) decoded to
whole-topic arrays equal to what rosbags deserializes, message by message."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from toolkit.errors import InputError, MissingTopicError
from toolkit.io.mcap_writer import McapWriter
from toolkit.io.topics import open_topics
from toolkit.ros.typestores import ros1_typestore, ros2_typestore

ROS1 = ros1_typestore()
ROS2 = ros2_typestore()
T0 = 1_700_000_000_000_000_000
N = 40
TYPES = {
    "/odom": "nav_msgs/msg/Odometry",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/gps": "sensor_msgs/msg/NavSatFix",
    "/transform": "geometry_msgs/msg/TransformStamped",
}


def _header(T, k: int, frame: str, ros1: bool):
    t = T0 + k * 10_000_019 + 7
    stamp = T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
    kw = {"seq": k} if ros1 else {}
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **kw)


def _transform(T, k: int, j: int, ros1: bool):
    v = T["geometry_msgs/msg/Vector3"](x=k + 0.5 * j, y=-1.0 * k, z=0.25 * j)
    q = np.array([0.1 * k, 0.2, -0.3 * j, 1.0])
    q /= np.linalg.norm(q)
    r = T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
    return T["geometry_msgs/msg/TransformStamped"](
        header=_header(T, k, "map" if j == 0 else f"frame{j}" * (k % 3), ros1),
        child_frame_id=f"c{j}_" + "x" * (k % 5),
        transform=T["geometry_msgs/msg/Transform"](translation=v, rotation=r),
    )


def _message(T, topic: str, k: int, ros1: bool):
    """Message k of `topic`: strings of changing lengths, tf messages with 0 to 3 transforms."""
    if topic == "/tf":
        return T["tf2_msgs/msg/TFMessage"](transforms=[_transform(T, k, j, ros1) for j in range(k % 4)])
    if topic == "/transform":
        return _transform(T, k, 1, ros1)
    if topic == "/gps":
        st = T["sensor_msgs/msg/NavSatStatus"](status=np.int8(k % 3 - 1), service=np.uint16(1 + k % 4))
        return T["sensor_msgs/msg/NavSatFix"](
            header=_header(T, k, "gps", ros1),
            status=st,
            latitude=42.0 + k * 1e-5,
            longitude=-83.0 - k * 1e-5,
            altitude=180.0 + k,
            position_covariance=np.arange(9.0) * k,
            position_covariance_type=np.uint8(k % 4),
        )
    p = T["geometry_msgs/msg/Point"](x=1.0 * k, y=2.0, z=-0.5 * k)
    o = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=np.sin(0.01 * k), w=np.cos(0.01 * k))
    V = T["geometry_msgs/msg/Vector3"]
    return T["nav_msgs/msg/Odometry"](
        header=_header(T, k, "odom" + "/" * (k % 2), ros1),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=p, orientation=o), covariance=np.arange(36.0) + k
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V(x=k, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=-k)),
            covariance=np.arange(36.0) - k,
        ),
    )


def _log_time(k: int) -> int:
    return T0 + k * 10_000_000


def _write(path: Path, fmt: str) -> None:
    if fmt == "bag":
        from rosbags.rosbag1 import Writer

        with Writer(path) as w:
            conns = {t: w.add_connection(t, mt, typestore=ROS1) for t, mt in TYPES.items()}
            for k in range(N):
                for t, mt in TYPES.items():
                    w.write(conns[t], _log_time(k), ROS1.serialize_ros1(_message(ROS1.types, t, k, True), mt))
        return
    ros1 = fmt == "mcap_ros1"
    store = ROS1 if ros1 else ROS2
    with McapWriter(path, profile="ros1" if ros1 else "ros2", typestore=store, chunk_size=3000) as w:
        for k in range(N):
            for t, mt in TYPES.items():
                w.write(t, mt, _log_time(k), _message(store.types, t, k, ros1))


def _pose(p, q) -> tuple[float, ...]:
    return (p.x, p.y, p.z, q.x, q.y, q.z, q.w)


def _stamp(h) -> int:
    return int(h.stamp.sec) * 10**9 + int(getattr(h.stamp, "nanosec", getattr(h.stamp, "nsec", 0)))


@pytest.mark.parametrize("fmt", ["bag", "mcap_cdr", "mcap_ros1"])
def test_every_field_as_rosbags_reads_it(tmp_path, fmt):
    path = tmp_path / ("in.bag" if fmt == "bag" else "in.mcap")
    _write(path, fmt)
    ros1 = fmt != "mcap_cdr"
    T = (ROS1 if ros1 else ROS2).types
    with open_topics(path) as src:
        assert src.topics == TYPES
        assert (src.start_ns, src.end_ns) == (_log_time(0), _log_time(N - 1))
        data = src.read(list(TYPES))
    assert {d.encoding for d in data.values()} == {"ros1" if ros1 else "cdr"}
    want = {t: [_message(T, t, k, ros1) for k in range(N)] for t in TYPES}
    odom = data["/odom"]
    np.testing.assert_array_equal(odom.log_t_ns, [_log_time(k) for k in range(N)])
    np.testing.assert_array_equal(odom.stamp_ns, [_stamp(m.header) for m in want["/odom"]])
    assert odom.values("frame") == [m.header.frame_id for m in want["/odom"]]
    assert odom.one_string("child", "child_frame_id") == "base_link"
    np.testing.assert_array_equal(odom.fields["pose_cov"], [m.pose.covariance for m in want["/odom"]])
    np.testing.assert_array_equal(odom.fields["twist_cov"], [m.twist.covariance for m in want["/odom"]])
    np.testing.assert_array_equal(
        odom.fields["pose"], [_pose(m.pose.pose.position, m.pose.pose.orientation) for m in want["/odom"]]
    )
    gps = data["/gps"]
    np.testing.assert_array_equal(gps.fields["lla"], [(m.latitude, m.longitude, m.altitude) for m in want["/gps"]])
    np.testing.assert_array_equal(gps.fields["status"][:, 0], [m.status.status for m in want["/gps"]])
    np.testing.assert_array_equal(gps.fields["service"][:, 0], [m.status.service for m in want["/gps"]])
    np.testing.assert_array_equal(gps.fields["position_cov"], [m.position_covariance for m in want["/gps"]])
    np.testing.assert_array_equal(
        gps.fields["position_cov_type"][:, 0], [m.position_covariance_type for m in want["/gps"]]
    )
    rows = [(k, tr) for k, m in enumerate(want["/tf"]) for tr in m.transforms]  # messages without transforms too
    rows += [(k, m) for k, m in enumerate(want["/transform"])]
    tf = data["/tf"]
    for td, expect in ((tf, rows[: len(rows) - N]), (data["/transform"], rows[len(rows) - N :])):
        assert len(td) == len(expect)
        np.testing.assert_array_equal(td.stamp_ns, [_stamp(tr.header) for _k, tr in expect])
        assert td.values("frame") == [tr.header.frame_id for _k, tr in expect]
        assert td.values("child") == [tr.child_frame_id for _k, tr in expect]
        got = [_pose(tr.transform.translation, tr.transform.rotation) for _k, tr in expect]
        np.testing.assert_array_equal(td.fields["pose"], got)
    np.testing.assert_array_equal(tf.message, [k for k, _tr in rows[: len(rows) - N]])
    assert set(tf.fields) == {"pose"} and set(tf.strings) == {"frame", "child"}
    assert set(odom.fields) == {"pose", "pose_cov", "twist", "twist_cov"} and tf.encoding == odom.encoding
    np.testing.assert_array_equal(tf.log_t_ns, [_log_time(k) for k, _tr in rows[: len(rows) - N]])


def test_a_missing_topic_is_typed_and_carries_the_topics_present(tmp_path):
    path = tmp_path / "in.mcap"
    _write(path, "mcap_cdr")
    with open_topics(path) as src:
        with pytest.raises(MissingTopicError) as info:
            src.require(["/odom", "/nope", "also_not"])
    err = info.value
    assert isinstance(err, InputError) and err.missing == ("/nope", "also_not")
    assert err.present == TYPES
    assert "present: /gps (NavSatFix), /odom (Odometry)" in str(err)
    with open_topics(path) as src:
        src.require(["odom", "/tf"])  # topics match with or without their leading slash
        assert set(src.read(["odom"])) == {"/odom"}


def test_mcap_order_and_the_unindexed_fallback(tmp_path):
    """Messages written out of log-time order come back in log-time order (ties in file order), as mcap's
    reader yields them; an MCAP without chunk indexes reads the same."""
    from mcap.writer import CompressionType, Writer

    order = [3, 0, 1, 2, 2, 5, 4]  # log time index per written message (two ties)
    got = {}
    for chunked in (True, False):
        path = tmp_path / f"{chunked}.mcap"
        with open(path, "wb") as fh:
            w = Writer(fh, chunk_size=200, compression=CompressionType.NONE, use_chunking=chunked)
            w.start(profile="ros2", library="test")
            sid = w.register_schema(
                "nav_msgs/msg/Odometry", "ros2msg", ROS2.generate_msgdef("nav_msgs/msg/Odometry")[0].encode()
            )
            cid = w.register_channel("/odom", "cdr", sid)
            for k, lt in enumerate(order):
                data = bytes(ROS2.serialize_cdr(_message(ROS2.types, "/odom", k, False), "nav_msgs/msg/Odometry"))
                w.add_message(cid, log_time=_log_time(lt), data=data, publish_time=0)
            w.finish()
        with open_topics(path) as src:
            got[chunked] = src.read(["/odom"])["/odom"]
        from mcap.reader import make_reader

        with open(path, "rb") as fh:
            expect = [m.log_time for _s, _c, m in make_reader(fh).iter_messages()]
        np.testing.assert_array_equal(got[chunked].log_t_ns, expect)
    np.testing.assert_array_equal(got[True].log_t_ns, sorted(_log_time(i) for i in order))
    written = np.argsort(order, kind="stable")  # the message k each row holds
    np.testing.assert_array_equal(got[True].fields["pose"][:, 0], written.astype(float))
    for key in ("pose", "pose_cov", "twist"):
        np.testing.assert_array_equal(got[True].fields[key], got[False].fields[key])


def test_truncated_messages_and_files_are_input_errors(tmp_path):
    path = tmp_path / "in.mcap"
    _write(path, "mcap_cdr")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(InputError, match=r"cut\.mcap"):
        with open_topics(cut) as src:
            src.read(["/odom"])
    with pytest.raises(InputError, match="no such file"):
        with open_topics(tmp_path / "none.bag"):
            pass


def test_fuse_and_evaluate_readers_raise_the_typed_error(tmp_path):
    from toolkit.io.mcap_poses import read_topics
    from toolkit.io.trajectory_io import read_trajectory

    path = tmp_path / "in.mcap"
    _write(path, "mcap_cdr")
    with pytest.raises(
        MissingTopicError, match=r"missing the topic\(s\) fuse needs: /v1/pose_raw; present: /gps"
    ) as info:
        read_topics(path, ["/odom", "/v1/pose_raw"])
    assert info.value.missing == ("/v1/pose_raw",) and info.value.present == TYPES
    with pytest.raises(MissingTopicError, match=r"no topic /nope \(pose topics: /odom \(Odometry\), /tf") as info:
        read_trajectory(f"{path}:/nope")
    assert info.value.present == TYPES
    data = read_topics(path, ["/odom"], optional=["/gps", "/v9/gps"])
    assert set(data.streams) == {"/odom"} and set(data.gps) == {"/gps"}
    t, lla = data.gps["/gps"]
    np.testing.assert_array_equal(lla[:, 0], [42.0 + k * 1e-5 for k in range(N)])
    assert len(t) == N and np.all(np.diff(t) > 0)
    assert data.streams["/odom"].frame == "odom" and data.streams["/odom"].child_frame == "base_link"
