"""`toolkit localize` end to end: real bags and MCAPs written here, outputs read back with rosbags."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from toolkit import geometry as geo
from toolkit.cli import app

DT_NS = 5_000_000
T0 = 1_000_000_000


def _stores():
    from toolkit.ros.typestores import ros1_typestore, ros2_typestore

    return ros1_typestore(), ros2_typestore()


def _hdr(T, t: int, frame: str, ros1: bool):
    stamp = T["builtin_interfaces/msg/Time"](sec=int(t) // 10**9, nanosec=int(t) % 10**9)
    if ros1:
        return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def _odom(T, t, p, q, v, w, ros1, frame="odom", child="base_link"):
    V = T["geometry_msgs/msg/Vector3"]
    return T["nav_msgs/msg/Odometry"](
        header=_hdr(T, t, frame, ros1),
        child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=T["geometry_msgs/msg/Quaternion"](
                    x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
                ),
            ),
            covariance=np.diag([0.05, 0.05, 0.05, 0.01, 0.01, 0.01]).reshape(-1),
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V(x=float(v), y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=float(w))),
            covariance=np.diag([0.01] * 6).reshape(-1),
        ),
    )


def _imu(T, t, q, w, acc, ros1, frame="imu_link", ocov0=1e-3):
    V = T["geometry_msgs/msg/Vector3"]
    oc = np.diag([1e-3] * 3).reshape(-1)
    oc[0] = ocov0
    return T["sensor_msgs/msg/Imu"](
        header=_hdr(T, t, frame, ros1),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        orientation_covariance=oc,
        angular_velocity=V(x=float(w[0]), y=float(w[1]), z=float(w[2])),
        angular_velocity_covariance=np.diag([1e-4] * 3).reshape(-1),
        linear_acceleration=V(x=float(acc[0]), y=float(acc[1]), z=float(acc[2])),
        linear_acceleration_covariance=np.diag([1e-2] * 3).reshape(-1),
    )


def _tf_static(T, parent, child, p, q, ros1):
    V = T["geometry_msgs/msg/Vector3"]
    tr = T["geometry_msgs/msg/TransformStamped"](
        header=_hdr(T, T0, parent, ros1),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=V(x=p[0], y=p[1], z=p[2]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )
    return T["tf2_msgs/msg/TFMessage"](transforms=[tr])


MOUNT = geo.quat_from_yaw(np.pi / 2)  # the IMU is yawed 90 deg on the vehicle


def _motion(n: int):
    t = T0 + np.arange(n, dtype=np.int64) * DT_NS
    s = (t - T0) * 1e-9
    v, w = 2.0, 0.1
    yaw = w * s
    p = np.stack([v / w * np.sin(yaw), v / w * (1 - np.cos(yaw)), np.zeros(n)], 1)
    q = geo.quat_from_yaw(yaw)
    q_imu = geo.quat_multiply(q, np.broadcast_to(MOUNT, q.shape))
    w_imu = np.tile(geo.quat_rotate(geo.quat_conjugate(MOUNT), np.array([0.0, 0.0, w])), (n, 1))
    a_body = np.array([0.0, v * w, 0.0])  # centripetal
    f_imu = geo.quat_rotate(
        geo.quat_conjugate(q_imu), geo.quat_rotate(q, np.tile(a_body, (n, 1))) + np.array([0, 0, 9.80665])
    )
    return t, p, q, v, w, q_imu, w_imu, f_imu


def write_bag(path: Path, n: int = 400, nan_at: int | None = None, swap_at: int | None = None, tf_static=True):
    """A ROS 1 bag: /odom (Odometry) and /imu (Imu, frame imu_link) at 200 Hz, and /tf_static."""
    from rosbags.rosbag1 import Writer

    store, _ = _stores()
    T = store.types
    t, p, q, v, w, q_imu, w_imu, f_imu = _motion(n)
    if swap_at is not None:
        t = t.copy()
        t[swap_at], t[swap_at + 1] = t[swap_at + 1], t[swap_at]  # stamps out of order in record order
    with Writer(path) as wr:
        co = wr.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
        ci = wr.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        if tf_static:
            cs = wr.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=store)
            msg = _tf_static(T, "base_link", "imu_link", (0.0, 0.0, 0.0), tuple(MOUNT), True)
            wr.write(cs, T0, store.serialize_ros1(msg, "tf2_msgs/msg/TFMessage"))
        for i in range(n):
            rec = T0 + i * DT_NS
            vi = math.nan if i == nan_at else v
            wr.write(co, rec, store.serialize_ros1(_odom(T, t[i], p[i], q[i], vi, w, True), "nav_msgs/msg/Odometry"))
            im = _imu(T, t[i] + 1_000_000, q_imu[i], w_imu[i], f_imu[i], True)
            wr.write(ci, rec + 1_000_000, store.serialize_ros1(im, "sensor_msgs/msg/Imu"))
    return t, p, q


def write_pose_mcap(path: Path, n: int = 300, profile: str = "ros2"):
    """An MCAP with /raw (PoseWithCovarianceStamped in a local 'start' frame) and /odom (Odometry)."""
    from toolkit.io.mcap_writer import McapWriter

    r1, r2 = _stores()
    store = r2 if profile == "ros2" else r1
    T = store.types
    t, p, q, v, w, *_ = _motion(n)
    with McapWriter(path, profile=profile) as wr:
        for i in range(n):
            msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                header=_hdr(T, t[i], "start", profile == "ros1"),
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=p[i, 0], y=p[i, 1], z=p[i, 2]),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=q[i, 0], y=q[i, 1], z=q[i, 2], w=q[i, 3]),
                    ),
                    covariance=np.diag([1e-4] * 6).reshape(-1),
                ),
            )
            wr.write("/raw", "geometry_msgs/msg/PoseWithCovarianceStamped", int(t[i]), msg)
            wr.write("/odom", "nav_msgs/msg/Odometry", int(t[i]), _odom(T, t[i], p[i], q[i], v, w, profile == "ros1"))
    return t, p, q


TWIST_CONFIG = "[false, false, false, false, false, false, true, true, false, false, false, true, false, false, false]"
POSE_CONFIG = "[true, true, false, false, false, true, false, false, false, false, false, false, false, false, false]"
ODOM_IMU_PARAMS = """ekf_filter_node:
  ros__parameters:
    frequency: 30.0
    sensor_timeout: 0.1
    world_frame: odom
    odom0: /odom
    odom0_config: [false, false, false, false, false, false, true, true, false, false, false, true, false, false, false]
    imu0: /imu
    imu0_config: [false, false, false, true, true, true, false, false, false, false, false, true, true, true, false]
    imu0_remove_gravitational_acceleration: true
    imu0_queue_size: 10
    print_diagnostics: true
"""


def read_out(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    msgs: dict[str, list] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        for c, _t, raw in r.messages():
            msgs.setdefault(c.topic, []).append(r.deserialize(raw, c.msgtype))
    return msgs


def invoke(*args: str):
    return CliRunner().invoke(app, ["localize", *args])


def test_localize_bag_end_to_end_matches_the_library(tmp_path):
    bag = tmp_path / "in.bag"
    write_bag(bag)
    params = tmp_path / "ekf.yaml"
    params.write_text(ODOM_IMU_PARAMS)
    out = tmp_path / "out.mcap"
    res = invoke(str(bag), "--params", str(params), "-o", str(out))
    assert res.exit_code == 0, res.output
    assert "odom0_twist" in res.output and "imu0_acceleration" in res.output and "x real time" in res.output
    msgs = read_out(out)
    odo = msgs["/odometry/filtered"]
    tf = msgs["/tf"]
    assert len(odo) == len(tf) > 50
    m = odo[-1]
    assert m.header.frame_id == "odom" and m.child_frame_id == "base_link"
    stamps = np.array([o.header.stamp.sec * 10**9 + o.header.stamp.nanosec for o in odo])
    assert np.all(np.diff(stamps) > 0)
    # the estimate follows the true circle: IMU yaw (mount removed) + odometry speed
    s = (stamps[-1] - T0) * 1e-9
    want = np.array([2.0 / 0.1 * np.sin(0.1 * s), 2.0 / 0.1 * (1 - np.cos(0.1 * s))])
    assert abs(m.pose.pose.position.x - want[0]) < 0.05 and abs(m.pose.pose.position.y - want[1]) < 0.05
    yaw = geo.yaw_from_quat(np.array([m.pose.pose.orientation.x, m.pose.pose.orientation.y,
                                      m.pose.pose.orientation.z, m.pose.pose.orientation.w]))  # fmt: skip
    assert abs(geo.wrap_angle(yaw - 0.1 * s)) < 0.01
    assert m.twist.twist.linear.x == pytest.approx(2.0, abs=0.01)
    # exactly what the library computes on the same data
    from toolkit.filter.params import load_params, parse_params
    from toolkit.filter.sensors import StaticTransform
    from toolkit.localize.run import read_inputs

    cfg, _ = parse_params(load_params(params))
    inputs = read_inputs(bag, cfg)[0]
    from dataclasses import replace

    from toolkit.filter.api import run_ekf

    st = StaticTransform("base_link", "imu_link", (0.0, 0.0, 0.0), tuple(MOUNT))
    cfg = replace(cfg, static_transforms=(st,))
    r = run_ekf(cfg, inputs)
    np.testing.assert_array_equal(stamps, r.trajectory.t_ns)
    got = np.array([[o.pose.pose.position.x, o.pose.pose.position.y, o.twist.twist.linear.x] for o in odo])
    np.testing.assert_array_equal(got, np.column_stack([r.state[:, 0], r.state[:, 1], r.state[:, 6]]))
    np.testing.assert_array_equal(np.array(m.pose.covariance).reshape(6, 6), r.trajectory.cov[-1])
    np.testing.assert_array_equal(np.array(m.twist.covariance).reshape(6, 6), r.twist_cov[-1])
    last_tf = tf[-1].transforms[0]
    assert last_tf.header.frame_id == "odom" and last_tf.child_frame_id == "base_link"
    assert last_tf.transform.translation.x == m.pose.pose.position.x


def test_cdr_encoding_matches_rosbags_serialization():
    from toolkit.localize.output import encode_odometry_cdr, encode_tf_cdr

    _, store = _stores()
    T = store.types
    rng = np.random.default_rng(1)
    st = rng.normal(size=(2, 15))
    q = geo.quat_from_rpy(*st[:, 3:6].T)
    pc = rng.normal(size=(2, 6, 6))
    tc = rng.normal(size=(2, 6, 6))
    t = np.array([1_700_000_000_123_456_789, 5])
    for frame, child in (("odom", "base_link"), ("map", "b"), ("world_frame_x", "base_link_frame_outp")):
        got = encode_odometry_cdr(t, st, q, pc, tc, frame, child)
        got_tf = encode_tf_cdr(t, st[:, :3], q, frame, child)
        for i in range(2):
            V = T["geometry_msgs/msg/Vector3"]
            msg = T["nav_msgs/msg/Odometry"](
                header=_hdr(T, t[i], frame, False),
                child_frame_id=child,
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=st[i, 0], y=st[i, 1], z=st[i, 2]),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=q[i, 0], y=q[i, 1], z=q[i, 2], w=q[i, 3]),
                    ),
                    covariance=pc[i].reshape(-1),
                ),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](
                        linear=V(x=st[i, 6], y=st[i, 7], z=st[i, 8]), angular=V(x=st[i, 9], y=st[i, 10], z=st[i, 11])
                    ),
                    covariance=tc[i].reshape(-1),
                ),
            )
            assert got[i].tobytes() == bytes(store.serialize_cdr(msg, "nav_msgs/msg/Odometry"))
            tfm = _tf_static(T, frame, child, tuple(st[i, :3]), tuple(q[i]), False)
            tfm.transforms[0].header.stamp = T["builtin_interfaces/msg/Time"](
                sec=int(t[i]) // 10**9, nanosec=int(t[i]) % 10**9
            )
            assert got_tf[i].tobytes() == bytes(store.serialize_cdr(tfm, "tf2_msgs/msg/TFMessage"))


@pytest.mark.parametrize("profile", ["ros2", "ros1"])
def test_localize_mcap_relative_pose_in_local_frame_with_tf(tmp_path, profile):
    """Node 2 of the paper: raw poses in a local 'start' frame fused relatively, mapped to 'map' by --tf."""
    mcap = tmp_path / "in.mcap"
    t, p, q = write_pose_mcap(mcap, profile=profile)
    params = tmp_path / "ekf.yaml"
    params.write_text(
        """node1:
  ros__parameters:
    frequency: 50.0
    odom0: /odom
    odom0_config: [true, true, false, false, false, true, false, false, false, false, false, false, false, false, false]
node2:
  ros__parameters:
    frequency: 50.0
    world_frame: map
    map_frame: map
    pose0: /raw
    pose0_config: [true, true, true, true, true, true, false, false, false, false, false, false, false, false, false]
    pose0_relative: true
"""
    )
    out = tmp_path / "out.mcap"
    res = invoke(str(mcap), "--params", str(params), "-o", str(out))
    assert res.exit_code == 2 and "several nodes" in res.output and "node1, node2" in res.output
    assert not out.exists()
    res = invoke(
        str(mcap), "--params", str(params), "--node", "node2", "-o", str(out), "--tf", "10 -5 0 0.5 0 0 map start"
    )
    assert res.exit_code == 0, res.output
    last = read_out(out)["/odometry/filtered"][-1]
    assert last.header.frame_id == "map"
    k = np.searchsorted(t, last.header.stamp.sec * 10**9 + last.header.stamp.nanosec)
    rp, rq = geo.relative(p[0], q[0], p[k], q[k])
    wp, _ = geo.compose(np.array([10.0, -5.0, 0.0]), geo.quat_from_yaw(0.5), rp, rq)
    got = np.array([last.pose.pose.position.x, last.pose.pose.position.y, last.pose.pose.position.z])
    np.testing.assert_allclose(got, wp, atol=5e-3)  # within the poses sigma of 1 cm


def test_flat_ros1_params_per_message_mode(tmp_path):
    bag = tmp_path / "in.bag"
    write_bag(bag, n=100)
    params = tmp_path / "ekf.yaml"
    params.write_text(f"frequency: 30\nodom0: odom\nodom0_config: {TWIST_CONFIG}\nmystery_key: 1\n")
    out = tmp_path / "out.mcap"
    res = invoke(str(bag), "--params", str(params), "-o", str(out), "--mode", "per_message", "--topic", "/ekf/odom")
    assert res.exit_code == 0, res.output
    assert "unknown parameter(s) ignored: mystery_key" in res.output
    odo = read_out(out)["/ekf/odom"]
    assert len(odo) == 100  # one state per stamp


def test_nan_and_out_of_order_stamps_are_counted(tmp_path):
    bag = tmp_path / "in.bag"
    write_bag(bag, n=200, nan_at=50, swap_at=120)
    params = tmp_path / "ekf.yaml"
    params.write_text(ODOM_IMU_PARAMS)
    out = tmp_path / "out.mcap"
    res = invoke(str(bag), "--params", str(params), "-o", str(out))
    assert res.exit_code == 0, res.output
    line = next(ln for ln in res.output.splitlines() if ln.startswith("odom0_twist"))
    fused, rejected, nonfinite, old = (int(v) for v in line.split()[1:5])
    assert nonfinite == 1 and old == 1 and rejected == 0
    assert fused == 199  # the older of the swapped pair is ignored; the NaN one still fuses its finite vx, vyaw
    odo = read_out(out)["/odometry/filtered"]
    assert all(np.isfinite(o.pose.pose.position.x) for o in odo)


def _fails(res, *needles: str) -> None:
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res.output
    for n in needles:
        assert n in lines[0], lines[0]


def test_bad_inputs_fail_with_one_line_and_no_output(tmp_path):
    bag = tmp_path / "in.bag"
    write_bag(bag, n=50)
    params = tmp_path / "ekf.yaml"
    params.write_text(ODOM_IMU_PARAMS.replace("odom0: /odom", "odom0: /wheel_odom"))
    out = tmp_path / "out.mcap"
    _fails(invoke(str(bag), "--params", str(params), "-o", str(out)), "/wheel_odom (odom0)", "topics present", "/imu")
    # a wrong type names the key
    params.write_text(ODOM_IMU_PARAMS.replace("frequency: 30.0", "frequency: fast"))
    _fails(invoke(str(bag), "--params", str(params), "-o", str(out)), "frequency")
    params.write_text(ODOM_IMU_PARAMS.replace("odom0_config: [false, false,", "odom0_config: [false,"))
    _fails(invoke(str(bag), "--params", str(params), "-o", str(out)), "odom0_config", "15")
    params.write_text(ODOM_IMU_PARAMS.replace("sensor_timeout: 0.1", "process_noise_covariance: [1, 2, 3]"))
    _fails(invoke(str(bag), "--params", str(params), "-o", str(out)), "process_noise_covariance", "225")
    # a sensor frame without a transform
    params.write_text(ODOM_IMU_PARAMS)
    bare = tmp_path / "bare.bag"
    write_bag(bare, n=50, tf_static=False)
    _fails(invoke(str(bare), "--params", str(params), "-o", str(out)), "imu_link", "base_link", "--tf")
    # unreadable inputs
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 100)
    _fails(invoke(str(junk), "--params", str(params), "-o", str(out)), "junk.bag")
    trunc = tmp_path / "trunc.mcap"
    write_pose_mcap(trunc, n=20)
    trunc.write_bytes(trunc.read_bytes()[:200])
    _fails(invoke(str(trunc), "--params", str(params), "-o", str(out)), "trunc.mcap")
    _fails(invoke(str(tmp_path / "nope.bag"), "--params", str(params), "-o", str(out)), "no such file")
    assert not out.exists()
    assert not [f for f in tmp_path.iterdir() if "partial" in f.name]
    # existing output without --force
    out.write_bytes(b"keep")
    _fails(invoke(str(bag), "--params", str(params), "-o", str(out)), "--force")
    assert out.read_bytes() == b"keep"


def test_empty_overlap_is_an_error(tmp_path):
    from toolkit.io.mcap_writer import McapWriter

    _, store = _stores()
    T = store.types
    mcap = tmp_path / "in.mcap"
    with McapWriter(mcap) as wr:
        for i in range(20):  # odometry during the first 0.1 s, poses 10 s later
            t = T0 + i * DT_NS
            wr.write("/odom", "nav_msgs/msg/Odometry", t, _odom(T, t, (0, 0, 0), (0, 0, 0, 1), 1.0, 0.0, False))
            t2 = t + 10 * 10**9
            od = _odom(T, t2, (0, 0, 0), (0, 0, 0, 1), 1.0, 0.0, False)
            msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](header=od.header, pose=od.pose)
            wr.write("/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", t2, msg)
    params = tmp_path / "ekf.yaml"
    params.write_text(
        f"frequency: 30\nodom0: /odom\nodom0_config: {TWIST_CONFIG}\npose0: /pose\npose0_config: {POSE_CONFIG}\n"
    )
    out = tmp_path / "out.mcap"
    _fails(invoke(str(mcap), "--params", str(params), "-o", str(out)), "do not overlap", "odom0", "pose0")
    assert not out.exists()


def test_params_defaults_are_robot_localizations(tmp_path):
    from toolkit.errors import ConfigError
    from toolkit.filter import kernel as K
    from toolkit.filter.params import load_params, parse_params

    f = tmp_path / "p.yaml"
    f.write_text(f"/**:\n  ros__parameters:\n    odom0: /odom\n    odom0_config: {TWIST_CONFIG}\n")
    cfg, warnings = parse_params(load_params(f))
    assert warnings == []
    assert cfg.frequency == 30.0 and cfg.timeout_s == pytest.approx(1 / 30)
    assert cfg.world == "odom" and cfg.base_link_frame == "base_link" and cfg.map_frame == "map"
    np.testing.assert_array_equal(np.diag(cfg.process_noise), K.DEFAULT_PROCESS_NOISE_DIAG)
    assert cfg.process_noise[0, 0] == 0.05 and cfg.process_noise[14, 14] == 0.015
    np.testing.assert_array_equal(cfg.initial_estimate_covariance, np.eye(15) * 1e-9)
    assert not cfg.two_d_mode and not cfg.smooth_lagged_data and cfg.mode == "timer"
    (s,) = cfg.sensors
    assert s.kind == "odom" and s.topic == "/odom" and s.rejection_threshold == math.inf
    assert s.update_vector[6] and s.update_vector[11] and not s.update_vector[0]
    # 225 values are a full matrix, 15 a diagonal; robot_localization's gap rule and warnings
    full = np.arange(225.0).reshape(15, 15)
    full = full + full.T
    text = (
        f"frequency: 50\nprocess_noise_covariance: {full.reshape(-1).tolist()}\n"
        f"initial_estimate_covariance: {[0.5] * 15}\nodom0: /a\nodom0_config: {TWIST_CONFIG}\n"
        f"odom2: /c\nodom2_config: {TWIST_CONFIG}\nodom0_differential: true\nodom0_relative: true\n"
        f"history_length: 2.0\n"
    )
    f.write_text(text)
    cfg, warnings = parse_params(load_params(f))
    np.testing.assert_array_equal(cfg.process_noise, full)
    np.testing.assert_array_equal(cfg.initial_estimate_covariance, np.eye(15) * 0.5)
    assert [s.name for s in cfg.sensors] == ["odom0"]
    assert cfg.sensors[0].differential and not cfg.sensors[0].relative
    joined = " | ".join(warnings)
    assert "odom2" in joined and "Using differential mode" in joined and "smooth_lagged_data" in joined
    f.write_text("frequency: 30\nodom0: /a\nodom0_config: [true, false]\n")
    with pytest.raises(ConfigError, match="odom0_config"):
        parse_params(load_params(f))
    f.write_text("frequency: 30\nodom0: 5\n")
    with pytest.raises(ConfigError, match="odom0"):
        parse_params(load_params(f))
    f.write_text("two_d_mode: yes please\nodom0: /a\n")
    with pytest.raises(ConfigError, match="two_d_mode"):
        parse_params(load_params(f))
    f.write_text("a: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_params(f)


@pytest.mark.parametrize("ros1", [True, False])
def test_decode_reads_fields_and_checks_every_message_length(ros1):
    from toolkit.errors import InputError
    from toolkit.io.topic_fields import decode

    store = _stores()[0 if ros1 else 1]
    T = store.types
    typ = "nav_msgs/msg/Odometry"
    msgs = [_odom(T, T0 + i * DT_NS, (i, 2.0, 0.0), (0, 0, 0, 1), 1.5 * i, 0.1, ros1, child="c" * i) for i in range(5)]
    ser = store.serialize_ros1 if ros1 else store.serialize_cdr
    blobs = [bytes(ser(m, typ)) for m in msgs]
    buf = np.frombuffer(b"".join(blobs), np.uint8)
    off = np.cumsum([0] + [len(b) for b in blobs[:-1]])
    lens = np.array([len(b) for b in blobs])
    enc = "ros1" if ros1 else "cdr"
    out = decode(buf, off, lens, typ, enc, "/odom", frozenset({"pose_cov"}))
    np.testing.assert_array_equal(out["stamp_ns"], T0 + np.arange(5) * DT_NS)
    np.testing.assert_array_equal(out["pose"][:, 0], np.arange(5.0))
    np.testing.assert_array_equal(out["twist"][:, 0], 1.5 * np.arange(5))
    names, inv = out["child"]
    assert [names[i] for i in inv] == ["c" * i for i in range(5)] and "pose_cov" not in out
    assert out["frame"][0] == ["odom"]
    short = lens.copy()
    short[3] -= 8  # the last covariance value is missing
    with pytest.raises(InputError, match="/odom: a nav_msgs/msg/Odometry message is shorter than its definition"):
        decode(buf, off, short, typ, enc, "/odom", frozenset({"pose_cov", "twist_cov"}))  # skipped: still checked
    short = lens.copy()
    short[2] = 25 if ros1 else 29  # cut inside the child frame id ("cc")
    with pytest.raises(InputError, match="/odom: a nav_msgs/msg/Odometry message is shorter than its definition"):
        decode(buf, off, short, typ, enc, "/odom")
    long = lens.copy()
    long[0] += 8  # message 0 takes message 1's first 8 bytes: longer than its definition
    with pytest.raises(InputError, match="/odom: a nav_msgs/msg/Odometry message is longer than its definition"):
        decode(buf, off, long, typ, enc, "/odom")


def test_fixed_records_write_the_same_file_as_write_batch(tmp_path):
    from toolkit.io.mcap_writer import McapWriter, fixed_records

    rng = np.random.default_rng(4)
    n, widths = 700, (48, 13)
    t = np.sort(rng.integers(0, 10**12, n)).astype(np.int64)
    pay = [rng.integers(0, 256, (n, w)).astype(np.uint8) for w in widths]
    files = []
    for how in ("batch", "records"):
        path = tmp_path / f"{how}.mcap"
        with McapWriter(path, batched=True, chunk_size=20_000, checksum_in_caller=how == "records") as w:
            ch = [w.channel_id("/a", "std_msgs/msg/String"), w.channel_id("/b", "std_msgs/msg/String")]
            for lo, hi in ((0, 400), (400, n)):  # two batches: the first fills more than one chunk
                k = hi - lo
                if how == "batch":
                    buf = np.concatenate([pay[0][lo:hi], pay[1][lo:hi]], axis=1).reshape(-1)
                    offs = (np.arange(k)[:, None] * sum(widths) + np.array([0, widths[0]])).reshape(-1)
                    w.write_batch(np.tile(ch, k), np.repeat(t[lo:hi], 2), buf, offs, np.tile(widths, k))
                else:
                    recs, views, starts = fixed_records(ch, t[lo:hi], widths)
                    views[0][:] = pay[0][lo:hi]
                    views[1][:] = pay[1][lo:hi]
                    w.write_records(np.tile(ch, k), np.repeat(t[lo:hi], 2), recs, starts)
        files.append(path.read_bytes())
    assert files[0] == files[1]
    from mcap.reader import make_reader

    with open(tmp_path / "records.mcap", "rb") as f:
        got = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    assert len(got) == 2 * n and got[1] == ("/b", int(t[0]), pay[1][0].tobytes())


def _numpy_locate(buf, rec, conn):
    """Bag1._locate by numpy indexing (the reference for its compiled pass): records whose header has the first one's
    length, op and connection read in place, the others by Bag1's record-by-record path."""
    from toolkit.errors import InputError
    from toolkit.io.bag1 import Bag1, _parse_header
    from toolkit.ros.transcode import u32_at

    n = len(buf)
    if rec.size and (rec.min() < 0 or rec.max() + 4 > n):
        raise InputError("index offset outside the chunk")
    hlen = u32_at(buf, rec)
    if int(rec[0]) + 4 + int(hlen[0]) > n:
        raise InputError("record header runs past the chunk")
    blob = buf[int(rec[0]) + 4 : int(rec[0]) + 4 + int(hlen[0])].tobytes()
    ok = np.zeros(len(rec), bool)
    if _parse_header(blob).get("op") == b"\x02":
        same = (hlen == hlen[0]) & (rec + 8 + hlen <= n)
        base = np.where(same, rec + 4, 0)
        ok = same & (buf[base + blob.find(b"op=") + 3] == 2)
        ok &= u32_at(buf, base + blob.find(b"conn=") + 5) == conn.astype(np.int64)
    data_off, data_len = rec + 8 + hlen, np.zeros(len(rec), np.int64)
    data_len[ok] = u32_at(buf, (rec + 4 + hlen)[ok])
    for i in np.flatnonzero(~ok):
        data_off[i], data_len[i] = Bag1._locate_one(buf, int(rec[i]))
    if len(data_len) and int((data_off + data_len).max()) > n:
        raise InputError("message data runs past the chunk")
    return data_off, data_len


def test_compiled_record_location_matches_numpy(tmp_path):
    """Bag1._locate: the compiled pass gives what numpy indexing gives (_numpy_locate), errors included."""
    from toolkit.errors import InputError
    from toolkit.io import bag1
    from toolkit.io.opcodes import BAG_INDEX_ENTRY
    from toolkit.ros.transcode import u32_at

    bag = tmp_path / "in.bag"
    write_bag(bag, n=300)
    with bag1.Bag1(bag) as b:
        info = b.chunks[0]
        b._f.seek(info.pos)
        _h, raw = b._read_record()
        index = []
        for _ in range(len(info.counts)):
            ih, idata = b._read_record()
            index.append((int.from_bytes(ih["conn"], "little"), np.frombuffer(idata, dtype=BAG_INDEX_ENTRY)))
    rec0 = np.concatenate([p["offset"] for _, p in index]).astype(np.int64)
    conn0 = np.concatenate([np.full(len(p), c, np.uint32) for c, p in index])
    assert len(rec0) > 100

    def run(locate, buf, rec, conn):
        try:
            o, n = locate(buf, rec, conn)
            return o.tolist(), n.tolist()
        except Exception as err:  # compared, not hidden
            return type(err).__name__, str(err)

    rng = np.random.default_rng(9)
    kinds = set()
    for trial in range(120):
        buf = np.frombuffer(raw, np.uint8).copy()
        rec, conn = rec0.copy(), conn0.copy()
        k = trial % 4
        if k == 1:
            for j in rng.choice(len(rec), 4):
                buf[rec[j] + rng.integers(0, 40)] = rng.integers(0, 256)
        elif k == 2:
            buf = buf[: rng.integers(len(buf) // 2, len(buf))]
        elif k == 3:
            conn[rng.integers(0, len(conn))] += 1
        fast = run(bag1.Bag1.__new__(bag1.Bag1)._locate, buf, rec, conn)
        assert fast == run(_numpy_locate, buf, rec, conn)
        kinds.add(fast[0] if isinstance(fast[0], str) else "ok")
    assert "ok" in kinds and len(kinds) > 1  # both clean and failing chunks were compared
    with pytest.raises(InputError, match="runs past its buffer"):
        u32_at(np.zeros(8, np.uint8), np.array([5], np.int64))


def test_threaded_preparation_and_output_hook_change_nothing(tmp_path, monkeypatch):
    from dataclasses import replace

    from toolkit.errors import InputError
    from toolkit.filter import api
    from toolkit.filter.params import load_params, parse_params
    from toolkit.localize.run import read_inputs

    bag = tmp_path / "in.bag"
    write_bag(bag, n=500)
    params = tmp_path / "ekf.yaml"
    params.write_text(ODOM_IMU_PARAMS)
    cfg, _ = parse_params(load_params(params))
    cfg = replace(cfg, static_transforms=(api.StaticTransform("base_link", "imu_link", (0.0, 0.0, 0.0), tuple(MOUNT)),))
    inputs = read_inputs(bag, cfg)[0]
    monkeypatch.setattr(api, "_OVERLAP_MIN", 0)
    runs = []
    for threads in ("1", "2"):
        monkeypatch.setenv("TOOLKIT_FILTER_THREADS", threads)
        seen = []
        r = api.run_ekf(cfg, inputs, on_output=seen.append)
        assert len(seen) == 1 and np.array_equal(seen[0].state, r.state)
        runs.append(r)
    a, b = runs
    assert (
        a.fused == b.fused and np.array_equal(a.state, b.state) and np.array_equal(a.trajectory.cov, b.trajectory.cov)
    )
    for k in a.diagnostics:
        np.testing.assert_array_equal(a.diagnostics[k].innovation, b.diagnostics[k].innovation)
    # with both sensors failing, the error is the first sensor's, as when built one after the other
    bad = dict(inputs)
    del bad["odom0"]
    bad_cfg = replace(cfg, sensors=(*cfg.sensors, replace(cfg.sensors[0], name="odom9")))
    with pytest.raises(InputError, match="'odom0'"):
        api.run_ekf(bad_cfg, bad)


def test_tf_prefixed_frames_resolve_against_the_params_names():
    """convert names a vehicle's frames `v2/imu` on /v2/imu: params written for the bare names (base_link_frame
    body, --tf '... body imu') resolve them relative to the topic's namespace; params naming the prefixed
    frames, unknown frames and frames of another namespace are taken as recorded."""
    from toolkit.filter.config import EkfConfig
    from toolkit.filter.sensors import StaticTransform
    from toolkit.localize.inputs import known_frames, resolve_frame

    cfg = EkfConfig(base_link_frame="body", world_frame="map")
    bare = known_frames(cfg, (StaticTransform("body", "imu", (-0.1, 0.02, -0.4), (0.0, 0.0, 0.0, 1.0)),))
    assert {"map", "odom", "body", "imu"} <= bare
    assert resolve_frame("v2/imu", "/v2/imu", bare) == "imu"
    assert resolve_frame("v2/body", "v2/velocity_raw", bare) == "body"
    assert resolve_frame("map", "/v2/pose_raw", bare) == "map"
    assert resolve_frame("v1/imu", "/v2/imu", bare) == "v1/imu"  # another vehicle's frame: not this namespace's
    assert resolve_frame("v2/gps", "/v2/gps", bare) == "v2/gps"  # no bare `gps` known either
    prefixed = known_frames(EkfConfig(base_link_frame="v2/body"), (StaticTransform("v2/body", "v2/imu"),))
    assert resolve_frame("v2/imu", "/v2/imu", prefixed) == "v2/imu"
