"""Reading trajectories: TUM text, rpg folders, MCAP (McapWriter) and ROS 1 bags (rosbags Writer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_evaluate_core import drive

from toolkit.errors import InputError
from toolkit.io.mcap_writer import McapWriter
from toolkit.io.trajectory_io import read_trajectory, read_tum, write_tum
from toolkit.ros.typestores import ros1_typestore, ros2_typestore
from toolkit.trajectory import Trajectory

# --------------------------------------------------------------------------- TUM


def test_tum_roundtrip_exact_stamps(tmp_path):
    tr = drive(50)
    tr = Trajectory(tr.t_ns + 123_456_789, tr.p, tr.q)
    f = write_tum(tr, tmp_path / "a.txt")
    back = read_trajectory(str(f))
    np.testing.assert_array_equal(back.t_ns, tr.t_ns)  # to the nanosecond
    np.testing.assert_allclose(back.p, tr.p, atol=1e-9)
    np.testing.assert_allclose(back.q, tr.q, atol=1e-9)
    assert back.meta["warnings"] == []


def test_tum_comments_commas_tabs_and_exponents(tmp_path):
    f = tmp_path / "b.txt"
    f.write_text(
        "# timestamp tx ty tz qx qy qz qw\n\n"
        "1.5,1,2,3,0,0,0,1\n"
        "2.000000001\t4 5 6 0 0 0 1\n"
        "2.5e0 7 8 9 0 0 0 2\n"  # non-unit quaternion is normalized
    )
    tr = read_tum(f)
    np.testing.assert_array_equal(tr.t_ns, [1_500_000_000, 2_000_000_001, 2_500_000_000])
    back = read_trajectory(f)
    np.testing.assert_allclose(back.q[2], [0, 0, 0, 1])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty"),
        ("# only a comment\n", "empty"),
        ("1 2 3 4 0 0 0 1\n2 3 4\n", r"b\.txt:2: expected 8 values"),
        ("1 2 3 4 0 0 0 1\n# c\n2 3 x 5 0 0 0 1\n", r"b\.txt:3: not a number: 'x'"),
        ("1 2 3 4 0 0 0 1\n2 nan 4 5 0 0 0 1\n", r"b\.txt:2: non-finite"),
        ("1 2 3 4 0 0 0 1\nabc 2 4 5 0 0 0 1\n", r"b\.txt:2: bad timestamp"),
        ("1 2 3 4 0 0 0 0\n", r"zero quaternion at line 1"),
    ],
)
def test_tum_bad_input(tmp_path, text, match):
    f = tmp_path / "b.txt"
    f.write_text(text)
    with pytest.raises(InputError, match=match):
        read_trajectory(f)


def test_tum_unsorted_is_sorted_with_warning(tmp_path):
    f = tmp_path / "u.txt"
    f.write_text("2 2 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n3 3 0 0 0 0 0 1\n")
    tr = read_trajectory(f)
    np.testing.assert_array_equal(tr.t_ns, [1e9, 2e9, 3e9])
    np.testing.assert_array_equal(tr.p[:, 0], [1, 2, 3])
    assert any("not in order" in w for w in tr.meta["warnings"])


def test_missing_file_and_rpg_folder(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_trajectory(tmp_path / "nope.txt")
    d = tmp_path / "rpg"
    d.mkdir()
    gt, est = drive(20), drive(20, seed=1)
    write_tum(gt, d / "stamped_groundtruth.txt")
    with pytest.raises(InputError, match="stamped_traj_estimate"):
        read_trajectory(d, role="est")
    write_tum(Trajectory(est.t_ns, est.p + 1.0, est.q), d / "stamped_traj_estimate.txt")
    assert np.allclose(read_trajectory(d, role="gt").p, gt.p)
    assert np.allclose(read_trajectory(d, role="est").p, est.p + 1.0)
    with pytest.raises(InputError, match="name the file"):
        read_trajectory(d)


# --------------------------------------------------------------------------- MCAP and bags


def _header(types, t_ns: int, frame: str):
    Header = types["std_msgs/msg/Header"]
    Time = types["builtin_interfaces/msg/Time"]
    stamp = Time(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))
    if "seq" in Header.__dataclass_fields__:  # ROS 1
        return Header(seq=0, stamp=stamp, frame_id=frame)
    return Header(stamp=stamp, frame_id=frame)


def _pose(types, p, q):
    Pose = types["geometry_msgs/msg/Pose"]
    Point = types["geometry_msgs/msg/Point"]
    Quat = types["geometry_msgs/msg/Quaternion"]
    return Pose(position=Point(x=p[0], y=p[1], z=p[2]), orientation=Quat(x=q[0], y=q[1], z=q[2], w=q[3]))


def _transform(types, t_ns, parent, child, p, q):
    TS = types["geometry_msgs/msg/TransformStamped"]
    Tr = types["geometry_msgs/msg/Transform"]
    V = types["geometry_msgs/msg/Vector3"]
    Quat = types["geometry_msgs/msg/Quaternion"]
    return TS(
        header=_header(types, t_ns, parent),
        child_frame_id=child,
        transform=Tr(translation=V(x=p[0], y=p[1], z=p[2]), rotation=Quat(x=q[0], y=q[1], z=q[2], w=q[3])),
    )


def messages(types, tr: Trajectory, kind: str, k: int):
    t, p, q = int(tr.t_ns[k]), tr.p[k].tolist(), tr.q[k].tolist()
    cov = np.diag([0.1, 0.2, 0.3, 0.01, 0.02, 0.03]).ravel() * (1 + k)
    if kind == "geometry_msgs/msg/PoseStamped":
        return types[kind](header=_header(types, t, "map"), pose=_pose(types, p, q))
    if kind == "geometry_msgs/msg/PoseWithCovarianceStamped":
        PwC = types["geometry_msgs/msg/PoseWithCovariance"]
        return types[kind](header=_header(types, t, "map"), pose=PwC(pose=_pose(types, p, q), covariance=cov))
    if kind == "nav_msgs/msg/Odometry":
        PwC = types["geometry_msgs/msg/PoseWithCovariance"]
        TwC = types["geometry_msgs/msg/TwistWithCovariance"]
        Tw = types["geometry_msgs/msg/Twist"]
        V = types["geometry_msgs/msg/Vector3"]
        return types[kind](
            header=_header(types, t, "odom"),
            child_frame_id="base_link",
            pose=PwC(pose=_pose(types, p, q), covariance=cov),
            twist=TwC(twist=Tw(linear=V(x=0.0, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0)), covariance=np.zeros(36)),
        )
    if kind == "geometry_msgs/msg/TransformStamped":
        return _transform(types, t, "map", "body", p, q)
    if kind == "tf2_msgs/msg/TFMessage":
        other = _transform(types, t, "map", "other", [9.0, 9.0, 9.0], [0, 0, 0, 1.0])
        return types[kind](transforms=[other, _transform(types, t, "/map", "body", p, q)])
    raise AssertionError(kind)


KINDS = {
    "/pose": "geometry_msgs/msg/PoseStamped",
    "/pose_cov": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "/odom": "nav_msgs/msg/Odometry",
    "/transform": "geometry_msgs/msg/TransformStamped",
    "/tf": "tf2_msgs/msg/TFMessage",
}


@pytest.fixture(scope="module")
def mcap_file(tmp_path_factory) -> tuple[Path, Trajectory]:
    tr = drive(40)
    path = tmp_path_factory.mktemp("mcap") / "poses.mcap"
    store = ros2_typestore()
    with McapWriter(path, profile="ros2") as w:
        for k in range(len(tr)):
            for topic, kind in KINDS.items():
                w.write(topic, kind, int(tr.t_ns[k]) + 7, messages(store.types, tr, kind, k))
        w.write("/chatter", "std_msgs/msg/String", int(tr.t_ns[0]), store.types["std_msgs/msg/String"](data="hi"))
    return path, tr


@pytest.mark.parametrize("topic", ["/pose", "/pose_cov", "/odom", "/transform", "/tf:map->body"])
def test_read_mcap_topics(mcap_file, topic):
    path, tr = mcap_file
    got = read_trajectory(f"{path}:{topic}")
    np.testing.assert_array_equal(got.t_ns, tr.t_ns)  # header stamps, not log times
    np.testing.assert_allclose(got.p, tr.p, atol=1e-12)
    np.testing.assert_allclose(got.q, tr.q, atol=1e-12)
    if topic in ("/pose_cov", "/odom"):
        assert got.cov is not None and got.cov[3, 2, 2] == pytest.approx(0.3 * 4)
    else:
        assert got.cov is None
    if topic == "/odom":
        assert (got.frame, got.child_frame) == ("odom", "base_link")
    if topic.startswith("/tf"):
        assert (got.frame, got.child_frame) == ("map", "body")


def test_read_mcap_errors(mcap_file):
    path, _ = mcap_file
    with pytest.raises(InputError, match=r"name the topic.*pose topics: /odom"):
        read_trajectory(str(path))
    with pytest.raises(InputError, match=r"no topic /nope \(pose topics: /odom \(Odometry\)"):
        read_trajectory(f"{path}:/nope")
    with pytest.raises(InputError, match="not a pose type"):
        read_trajectory(f"{path}:/chatter")
    with pytest.raises(InputError, match="parent->child"):
        read_trajectory(f"{path}:/tf")
    with pytest.raises(InputError, match="no transform map->nowhere"):
        read_trajectory(f"{path}:/tf:map->nowhere")
    bad = path.with_name("broken.mcap")
    bad.write_bytes(path.read_bytes()[:300])
    with pytest.raises(InputError, match=r"broken\.mcap"):
        read_trajectory(f"{bad}:/pose")


def test_read_ros1_bag(tmp_path):
    from rosbags.rosbag1 import Writer

    tr = drive(30)
    store = ros1_typestore()
    path = tmp_path / "poses.bag"
    with Writer(path) as w:
        conns = {t: w.add_connection(t, k, typestore=store) for t, k in KINDS.items() if t in ("/pose", "/tf", "/odom")}
        for k in range(len(tr)):
            for topic, conn in conns.items():
                msg = messages(store.types, tr, KINDS[topic], k)
                w.write(conn, int(tr.t_ns[k]), store.serialize_ros1(msg, KINDS[topic]))
    for src in (f"{path}:/pose", f"{path}:/tf:map->body", f"{path}:/odom"):
        got = read_trajectory(src)
        np.testing.assert_array_equal(got.t_ns, tr.t_ns)
        np.testing.assert_allclose(got.p, tr.p, atol=1e-12)
    assert read_trajectory(f"{path}:/odom").cov is not None


def test_rrd_reader_finds_poses_where_the_recorder_puts_them():
    from toolkit.io.rrd_read import POSE_ROOT
    from toolkit.record.rrd_paths import pose_entity

    assert pose_entity("follower/node2") == f"{POSE_ROOT}/follower/node2"
