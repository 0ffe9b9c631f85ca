"""`toolkit convert`: real Ford-format bags (synth) and generic bags -> MCAP, read back by independent readers."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from bagfactory import quat_from_rpy, write_ford_like_bag, write_generic_bag
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from toolkit.cli import app
from toolkit.errors import ConfigError, InputError, OutputExistsError
from toolkit.ford.convert import ConvertOptions, convert

C = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
D = np.diag([1.0, -1.0, -1.0])
runner = CliRunner()


# --------------------------------------------------------------------------------------------- fixtures / helpers


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from toolkit.ford.synth import write_ford_bags

    out = tmp_path_factory.mktemp("synth")
    return write_ford_bags(out, duration_s=20.0, seed=3)


@pytest.fixture(scope="module")
def converted(synth, tmp_path_factory):
    out = tmp_path_factory.mktemp("conv") / "both.mcap"
    result = convert([synth.bags[1], synth.bags[2]], out)
    return result


def read_bag(path: Path) -> dict[str, list[tuple[int, bytes, str]]]:
    """topic -> [(record time, ROS 1 bytes, msgtype)] with rosbags' own reader."""
    from rosbags.rosbag1 import Reader

    out: dict[str, list] = {}
    with Reader(path) as r:
        for c, t, d in r.messages():
            out.setdefault(c.topic, []).append((t, bytes(d), c.msgtype))
    return out


def read_mcap(path: Path) -> tuple[dict[str, list], dict[str, dict[str, str]], dict[str, tuple[str, str, str]]]:
    """topic -> [(log_time, bytes)], metadata, topic -> (schema name, schema encoding, message encoding)."""
    from mcap.reader import make_reader

    msgs: dict[str, list] = {}
    kinds = {}
    with open(path, "rb") as f:
        r = make_reader(f)
        for schema, ch, m in r.iter_messages():
            msgs.setdefault(ch.topic, []).append((m.log_time, m.data))
            kinds[ch.topic] = (schema.name, schema.encoding, ch.message_encoding)
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return msgs, meta, kinds


def ros1_store():
    from toolkit.ros.typestores import ros1_typestore

    return ros1_typestore()


def ros2_store():
    from toolkit.ros.typestores import ros2_typestore

    return ros2_typestore()


def same_rotation(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """|<q1, q2>| ~ 1 per row: same rotation whatever the quaternion sign."""
    return np.abs(np.sum(q1 * q2, axis=-1))


def only_inputs_left(folder: Path, names: set[str]) -> bool:
    return {p.name for p in folder.iterdir()} <= names


# --------------------------------------------------------------------------------------------- Ford path (synth)


def test_counts_per_topic_and_both_readers(synth, converted):
    from rosbags.highlevel import AnyReader

    msgs, _, kinds = read_mcap(converted.output)
    for v, bag in synth.bags.items():
        src = read_bag(bag)
        for topic, items in src.items():
            assert len(msgs[f"/v{v}{topic}"]) == len(items), topic
            assert converted.topic_counts[f"/v{v}{topic}"] == len(items)
    assert kinds["/v1/pose_raw"] == ("geometry_msgs/msg/PoseStamped", "ros2msg", "cdr")
    with AnyReader([converted.output]) as r:
        assert r.message_count == converted.messages == sum(len(x) for x in msgs.values())
        conns = [c for c in r.connections if c.topic in ("/v2/imu", "/v1/tf", "/v2/gps")]
        n = 0
        for c, _, raw in r.messages(connections=conns):
            r.deserialize(raw, c.msgtype)
            n += 1
        assert n == sum(len(msgs[c.topic]) for c in conns)


def test_log_times_are_ordered_and_synced(synth, converted):
    from mcap.reader import make_reader

    with open(converted.output, "rb") as f:
        times = np.array([m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)])
    assert np.all(np.diff(times) >= 0), "chunks are written in log-time order"
    msgs, _, _ = read_mcap(converted.output)
    for v, bag in synth.bags.items():
        src = read_bag(bag)
        t_in = np.array([t for t, _, _ in src["/pose_raw"]])
        t_out = np.array([t for t, _ in msgs[f"/v{v}/pose_raw"]])
        est = next(b.clock.host_minus_gps_ns for b in converted.bags if b.vehicle == v)
        np.testing.assert_array_equal(t_out, t_in - est)


def test_recovered_clock_offsets(synth, converted):
    for b in converted.bags:
        true = synth.host_minus_gps_ns[b.vehicle]
        assert b.clock is not None
        # the stamps jitter by tens of microseconds; the robust estimate is far better than one pair
        assert 1_000 < b.clock.spread_ns < 200_000
        assert abs(b.clock.host_minus_gps_ns - true) < 5_000, (b.clock, true)
    # the two host clocks differ by more than a second: both vehicles now share the GPS timeline
    assert abs(synth.host_minus_gps_ns[1] - synth.host_minus_gps_ns[2]) > 100_000_000


def test_gps_time_header_matches_time_ref_after_sync(converted):
    store = ros2_store()
    msgs, _, _ = read_mcap(converted.output)
    for v in (1, 2):
        d = []
        for _, raw in msgs[f"/v{v}/gps_time"]:
            m = store.deserialize_cdr(raw, "sensor_msgs/msg/TimeReference")
            d.append((m.header.stamp.sec - m.time_ref.sec) * 10**9 + m.header.stamp.nanosec - m.time_ref.nanosec)
        assert abs(np.median(d)) < 5_000
        assert np.percentile(np.abs(d), 90) < 200_000


def test_ground_truth_matches_scenario_truth_in_enu(synth, converted):
    """End to end: GPS-time header stamps and ENU poses agree with the generator's truth (NED) at those times."""
    store = ros2_store()
    msgs, _, _ = read_mcap(converted.output)
    for v in (1, 2):
        truth = synth.scenario.truth(v)
        ts, ps = [], []
        for _, raw in msgs[f"/v{v}/pose_ground_truth"][::50]:
            m = store.deserialize_cdr(raw, "geometry_msgs/msg/PoseStamped")
            ts.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            ps.append([m.pose.position.x, m.pose.position.y, m.pose.position.z])
        ts, ps = np.array(ts), np.array(ps)
        t_truth = (truth.t_ns - truth.t_ns[0]).astype(np.float64)
        expect_ned = np.stack([np.interp(ts - truth.t_ns[0], t_truth, truth.p_ned[:, k]) for k in range(3)], axis=1)
        # a wrong clock offset (seconds) would put this tens of metres off; stamp jitter is ~1 mm at 15 m/s
        np.testing.assert_allclose(ps, expect_ned @ C.T, atol=0.02)


def test_ned_to_enu_exact_against_rotation_matrices(synth, converted):
    s1, s2 = ros1_store(), ros2_store()
    msgs, _, _ = read_mcap(converted.output)
    src = read_bag(synth.bags[2])
    for topic in ("/pose_raw", "/pose_localized"):
        qi, pi_, qo, po = [], [], [], []
        for (_, raw1, _), (_, raw2) in zip(src[topic][::7], msgs[f"/v2{topic}"][::7], strict=True):
            a = s1.deserialize_ros1(raw1, "geometry_msgs/msg/PoseStamped").pose
            b = s2.deserialize_cdr(raw2, "geometry_msgs/msg/PoseStamped").pose
            pi_.append([a.position.x, a.position.y, a.position.z])
            po.append([b.position.x, b.position.y, b.position.z])
            qi.append([a.orientation.x, a.orientation.y, a.orientation.z, a.orientation.w])
            qo.append([b.orientation.x, b.orientation.y, b.orientation.z, b.orientation.w])
        pi_, po, qi, qo = map(np.array, (pi_, po, qi, qo))
        np.testing.assert_array_equal(po, pi_[:, [1, 0, 2]] * [1, 1, -1])  # exact: a permutation and a sign
        r_expect = C @ Rotation.from_quat(qi).as_matrix() @ D
        np.testing.assert_allclose(Rotation.from_quat(qo).as_matrix(), r_expect, atol=1e-12)
        # and the Euler form: roll stays, pitch flips, yaw -> pi/2 - yaw
        ypr = Rotation.from_quat(qi).as_euler("ZYX")
        q_hand = np.array([quat_from_rpy(r, -p, np.pi / 2 - y) for y, p, r in ypr])
        np.testing.assert_allclose(same_rotation(qo, q_hand), 1.0, atol=1e-12)


def test_imu_velocity_tf_converted_navsat_untouched(synth, converted):
    s1, s2 = ros1_store(), ros2_store()
    msgs, _, _ = read_mcap(converted.output)
    src = read_bag(synth.bags[1])
    for (_, r1, _), (_, r2) in zip(src["/imu"][:200:9], msgs["/v1/imu"][:200:9], strict=True):
        a = s1.deserialize_ros1(r1, "sensor_msgs/msg/Imu")
        b = s2.deserialize_cdr(r2, "sensor_msgs/msg/Imu")
        for f in ("angular_velocity", "linear_acceleration"):
            va, vb = getattr(a, f), getattr(b, f)
            assert (vb.x, vb.y, vb.z) == (va.x, -va.y, -va.z)
        for f in ("orientation_covariance", "angular_velocity_covariance", "linear_acceleration_covariance"):
            np.testing.assert_array_equal(getattr(b, f).reshape(3, 3), D @ getattr(a, f).reshape(3, 3) @ D)
    for (_, r1, _), (_, r2) in zip(src["/velocity_raw"][:100:7], msgs["/v1/velocity_raw"][:100:7], strict=True):
        a = s1.deserialize_ros1(r1, "geometry_msgs/msg/Vector3Stamped")
        b = s2.deserialize_cdr(r2, "geometry_msgs/msg/Vector3Stamped")
        assert a.header.frame_id == "body"
        assert (b.vector.x, b.vector.y, b.vector.z) == (a.vector.x, -a.vector.y, -a.vector.z)
    for (_, r1, _), (_, r2) in zip(src["/tf"][:100:7], msgs["/v1/tf"][:100:7], strict=True):
        a = s1.deserialize_ros1(r1, "tf2_msgs/msg/TFMessage").transforms[0]
        b = s2.deserialize_cdr(r2, "tf2_msgs/msg/TFMessage").transforms[0]
        ta, tb = a.transform.translation, b.transform.translation
        assert (tb.x, tb.y, tb.z) == (ta.y, ta.x, -ta.z)
        off = next(x.clock.host_minus_gps_ns for x in converted.bags if x.vehicle == 1)
        stamp_a = a.header.stamp.sec * 10**9 + a.header.stamp.nanosec
        assert b.header.stamp.sec * 10**9 + b.header.stamp.nanosec == stamp_a - off  # nested headers synced too
        # the vehicle's frames under its tf prefix (its namespace), the shared map as it is
        assert (a.header.frame_id, a.child_frame_id) == ("map", "body")
        assert (b.header.frame_id, b.child_frame_id) == ("map", "v1/body")
    for (_, r1, _), (_, r2) in zip(src["/gps"][:50], msgs["/v1/gps"][:50], strict=True):
        a = s1.deserialize_ros1(r1, "sensor_msgs/msg/NavSatFix")
        b = s2.deserialize_cdr(r2, "sensor_msgs/msg/NavSatFix")
        assert (a.latitude, a.longitude, a.altitude) == (b.latitude, b.longitude, b.altitude)
        np.testing.assert_array_equal(a.position_covariance, b.position_covariance)


def test_metadata_present(converted):
    _, meta, _ = read_mcap(converted.output)
    assert meta["toolkit.convert"]["frame"] == "enu"
    assert meta["toolkit.convert"]["timeline"] == "gps"
    for b in converted.bags:
        m = meta[f"clock_sync/v{b.vehicle}"]
        assert int(m["host_minus_gps_ns"]) == b.clock.host_minus_gps_ns
        assert float(m["spread_ns"]) == pytest.approx(b.clock.spread_ns, abs=0.1)
    assert "ENU" in meta["frames"]["world_frame"]


def test_ros1_mode_is_byte_identical(synth, tmp_path):
    out = tmp_path / "r1.mcap"
    res = convert([synth.bags[1], synth.bags[2]], out, ConvertOptions(encoding="ros1"))
    msgs, meta, kinds = read_mcap(out)
    for v, bag in synth.bags.items():
        for topic, items in read_bag(bag).items():
            got = msgs[f"/v{v}{topic}"]
            assert [d for _, d in got] == [d for _, d, _ in items], topic
            off = next(b.clock.host_minus_gps_ns for b in res.bags if b.vehicle == v)
            assert [t for t, _ in got] == [t - off for t, _, _ in items]
    assert kinds["/v1/imu"] == ("sensor_msgs/Imu", "ros1msg", "ros1")
    assert meta["toolkit.convert"]["header_stamps"] == "as-recorded"
    assert meta["toolkit.convert"]["frame"] == "as-recorded"


def test_frame_ned_keeps_payload_values(synth, tmp_path):
    out = tmp_path / "ned.mcap"
    convert([synth.bags[1]], out, ConvertOptions(frame="ned", topics=("/pose_raw",)))
    s1, s2 = ros1_store(), ros2_store()
    msgs, meta, _ = read_mcap(out)
    assert list(msgs) == ["/v1/pose_raw"]
    src = read_bag(synth.bags[1])["/pose_raw"]
    a = s1.deserialize_ros1(src[10][1], "geometry_msgs/msg/PoseStamped").pose
    b = s2.deserialize_cdr(msgs["/v1/pose_raw"][10][1], "geometry_msgs/msg/PoseStamped").pose
    assert (a.position.x, a.position.y, a.position.z) == (b.position.x, b.position.y, b.position.z)
    qa, qb = a.orientation, b.orientation
    assert (qa.x, qa.y, qa.z, qa.w) == (qb.x, qb.y, qb.z, qb.w)
    assert "NED" in meta["frames"]["world_frame"]


def test_topic_filters_and_vehicle_option(synth, tmp_path):
    bag = tmp_path / "anything.bag"
    shutil.copy(synth.bags[2], bag)
    out = tmp_path / "f.mcap"
    res = convert([bag], out, ConvertOptions(topics=("/pose_*", "/gps*"), exclude=("/gps",), vehicles={bag.name: 7}))
    msgs, _, _ = read_mcap(out)
    assert sorted(msgs) == ["/v7/gps_time", "/v7/pose_ground_truth", "/v7/pose_localized", "/v7/pose_raw"]
    assert res.bags[0].vehicle == 7
    convert([bag], tmp_path / "ns.mcap", ConvertOptions(topics=("/imu",), namespaces={bag.name: "/follower"}))
    assert list(read_mcap(tmp_path / "ns.mcap")[0]) == ["/follower/imu"]


# --------------------------------------------------------------------------------------------- hand-made Ford bag


def test_hand_computed_frames_and_unknown_topic_copied(tmp_path):
    bag = tmp_path / "2017-07-24-V3-Log1.bag"
    write_ford_like_bag(bag, host_minus_gps_ns=750_000_000, n=30, compression="lz4", extra_generic=True)
    out = tmp_path / "h.mcap"
    res = convert([bag], out)
    assert res.bags[0].clock.host_minus_gps_ns == 750_000_000  # exact pairs: exact offset
    assert res.bags[0].clock.spread_ns == 0.0
    s2 = ros2_store()
    msgs, _, _ = read_mcap(out)
    assert len(msgs["/v3/chatter"]) == 30  # not a Ford topic: copied through, namespaced
    assert s2.deserialize_cdr(msgs["/v3/chatter"][4][1], "std_msgs/msg/String").data == "m4"
    assert len(msgs["/v3/image_front_left"]) == 3
    img = s2.deserialize_cdr(msgs["/v3/image_front_left"][1][1], "sensor_msgs/msg/Image")
    assert (img.header.stamp.sec, img.header.stamp.nanosec) == (1_500_900_000, 100_000_000)  # on GPS time
    assert img.width == 640 and img.data.size == 384_000 and np.all(img.data == 10)
    assert img.header.frame_id == "v3/camera"  # a big message (one by one): its header renamed in the ROS 1 bytes
    p0 = s2.deserialize_cdr(msgs["/v3/pose_raw"][0][1], "geometry_msgs/msg/PoseStamped")
    # pose 0: NED (0, 0, -3), facing north, level -> ENU (0, 0, 3), yaw +90 deg
    assert (p0.pose.position.x, p0.pose.position.y, p0.pose.position.z) == (0.0, 0.0, 3.0)
    q = p0.pose.orientation
    np.testing.assert_allclose(
        same_rotation(np.array([q.x, q.y, q.z, q.w]), np.array([0, 0, np.sqrt(0.5), np.sqrt(0.5)])), 1.0, atol=1e-15
    )
    # pose 5: NED (5, 10, -3) -> ENU (10, 5, 3)
    p5 = s2.deserialize_cdr(msgs["/v3/pose_raw"][5][1], "geometry_msgs/msg/PoseStamped")
    assert (p5.pose.position.x, p5.pose.position.y, p5.pose.position.z) == (10.0, 5.0, 3.0)
    # stamps: host 1_500_900_000 s + 5 * 10 ms + 0.75 s -> GPS 1_500_900_000.05 s
    assert (p5.header.stamp.sec, p5.header.stamp.nanosec) == (1_500_900_000, 50_000_000)
    assert msgs["/v3/pose_raw"][5][0] == 1_500_900_000 * 10**9 + 50_000_000 + 100
    imu = s2.deserialize_cdr(msgs["/v3/imu"][0][1], "sensor_msgs/msg/Imu")
    assert (imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z) == (0.1, -0.2, -0.3)
    assert (imu.linear_acceleration.x, imu.linear_acceleration.y, imu.linear_acceleration.z) == (1.0, -2.0, 9.8)
    np.testing.assert_array_equal(imu.angular_velocity_covariance.reshape(3, 3), [[0, -1, -2], [-3, 4, 5], [-6, 7, 8]])
    vel = s2.deserialize_cdr(msgs["/v3/velocity_raw"][0][1], "geometry_msgs/msg/Vector3Stamped")
    assert (vel.vector.x, vel.vector.y, vel.vector.z) == (10.0, -0.5, 0.1)
    fix = s2.deserialize_cdr(msgs["/v3/gps"][3][1], "sensor_msgs/msg/NavSatFix")
    assert fix.latitude == 42.29 + 3e-6 and fix.altitude == 200.0


# --------------------------------------------------------------------------------------------- generic bags


@pytest.mark.parametrize("compression", ["none", "bz2", "lz4"])
def test_generic_bag_copied_as_is(tmp_path, compression):
    from rosbags.highlevel import AnyReader

    bag = tmp_path / f"generic_{compression}.bag"
    counts = write_generic_bag(bag, compression)
    out = tmp_path / "g.mcap"
    res = convert([bag], out)
    assert res.bags[0].kind == "generic" and res.bags[0].clock is None
    assert any("not a Ford bag" in w and "no clock sync" in w for w in res.warnings)
    msgs, meta, _ = read_mcap(out)
    assert {k: len(v) for k, v in msgs.items()} == counts
    # payloads equal rosbags' own ROS 1 -> CDR conversion, log times untouched
    from rosbags.rosbag1 import Reader

    from toolkit.io.bag1 import Bag1
    from toolkit.io.convert import _register_connection_types, new_stores

    s1, s2 = new_stores()
    with Bag1(bag) as b:
        for c in b.connections:
            _register_connection_types(s1, s2, c, bag)
    with Reader(bag) as r:
        expect = {}
        for c, t, raw in r.messages():
            expect.setdefault(c.topic, []).append((t, bytes(s2.ros1_to_cdr(raw, c.msgtype))))
    assert expect == msgs
    assert meta["clock_sync/generic_" + compression]["clock_sync"] == "no"
    with AnyReader([out]) as r:
        c = next(c for c in r.connections if c.topic == "/reading")
        vals = [r.deserialize(raw, c.msgtype) for _, _, raw in r.messages(connections=[c])]
        assert [m.label for m in vals][:8] == ["x" * (i % 7) for i in range(8)]


def test_ford_only_steps_on_generic_bag_are_errors(tmp_path):
    bag = tmp_path / "plain.bag"
    write_generic_bag(bag, "none", n=5)
    with pytest.raises(ConfigError, match="not a Ford bag"):
        convert([bag], tmp_path / "a.mcap", ConvertOptions(frame="enu"))
    with pytest.raises(ConfigError, match="not a Ford bag"):
        convert([bag], tmp_path / "b.mcap", ConvertOptions(clock_sync=True))
    assert only_inputs_left(tmp_path, {"plain.bag"})
    r = runner.invoke(app, ["convert", str(bag), "-o", str(tmp_path / "c.mcap"), "--frame", "enu"])
    assert r.exit_code == 2 and r.stderr.startswith("error: ") and r.stderr.count("\n") == 1


# --------------------------------------------------------------------------------------------- bad input


def _cli_fails(args: list[str], folder: Path, inputs: set[str], match: str) -> None:
    r = runner.invoke(app, ["convert", *args])
    assert r.exit_code == 2, r.output
    assert r.stderr.startswith("error: ") and r.stderr.count("\n") == 1, r.stderr
    assert match in r.stderr, r.stderr
    assert only_inputs_left(folder, inputs), list(folder.iterdir())


def test_truncated_and_corrupted_bags(synth, tmp_path):
    from toolkit.io.bag1 import Bag1

    src = synth.bags[1]
    data = src.read_bytes()
    trunc = tmp_path / "2017-07-24-V1-Log1.bag"
    trunc.write_bytes(data[: len(data) * 2 // 3])
    _cli_fails([str(trunc), "-o", str(tmp_path / "o.mcap")], tmp_path, {trunc.name}, "truncated")
    # a broken message record length in the middle of the bag: detected while converting, nothing left behind
    bad = tmp_path / "2017-07-24-V2-Log1.bag"
    with Bag1(src) as b:
        info = b.chunks[len(b.chunks) // 2]
        cm = b.read_chunk(info)
        # chunk data starts after the chunk record header; find it from the uncompressed layout
        b._f.seek(info.pos)
        hlen = int.from_bytes(b._f.read(4), "little")
        data_start = info.pos + 4 + hlen + 4
        pos = data_start + int(cm.data_off[10]) - 4
    raw = bytearray(data)
    raw[pos : pos + 4] = b"\xff\xff\xff\x7f"
    bad.write_bytes(bytes(raw))
    _cli_fails([str(bad), "-o", str(tmp_path / "o.mcap")], tmp_path, {trunc.name, bad.name}, "unreadable")
    # a damaged index (connection records overwritten)
    raw = bytearray(data)
    with Bag1(src) as b:
        b._f.seek(13)
        h, _ = b._read_record()
        index_pos = int.from_bytes(h["index_pos"], "little")
    raw[index_pos : index_pos + 40] = b"\x07" * 40
    bad.write_bytes(bytes(raw))
    _cli_fails([str(bad), "-o", str(tmp_path / "o.mcap")], tmp_path, {trunc.name, bad.name}, "index")


def test_corrupted_compressed_chunks(tmp_path):
    for comp in ("bz2", "lz4"):
        bag = tmp_path / f"2017-07-24-V1-Log{comp}.bag"
        write_ford_like_bag(bag, 0, n=20, compression=comp)
        raw = bytearray(bag.read_bytes())
        raw[4200:4260] = b"\x00" * 60  # inside the first chunk's compressed data (after the 4 KiB bag header)
        bag.write_bytes(bytes(raw))
        with pytest.raises(InputError, match=str(bag.name)):
            convert([bag], tmp_path / "o.mcap")
        bag.unlink()
    assert list(tmp_path.iterdir()) == []


def test_bag_without_gps_time(tmp_path):
    bag = tmp_path / "2017-07-24-V1-Log1.bag"
    write_ford_like_bag(bag, 0, n=10, with_gps_time=False)
    _cli_fails([str(bag), "-o", str(tmp_path / "o.mcap")], tmp_path, {bag.name}, "/gps_time")
    res = convert([bag], tmp_path / "o.mcap", ConvertOptions(clock_sync=False))  # the explicit way out
    assert res.bags[0].clock is None and res.messages == 60 + 1  # and /v1/tf_static (body -> imu, gps)
    # a later bag's error: the bags opened before it are closed at once, not when the error (which a caller
    # may keep, with its traceback's frames) is collected
    good = tmp_path / "2017-07-24-V2-Log1.bag"
    write_ford_like_bag(good, 0, n=10)
    with pytest.raises(InputError, match="/gps_time") as kept:
        convert([good, bag], tmp_path / "p.mcap", ConvertOptions())
    fds = Path("/proc/self/fd")
    assert not [f for f in fds.iterdir() if f.resolve(strict=False).parent == tmp_path.resolve()], kept


def test_two_bags_of_one_vehicle(synth, tmp_path):
    other = tmp_path / "2017-07-24-V1-Log2.bag"
    shutil.copy(synth.bags[1], other)
    _cli_fails(
        [str(synth.bags[1]), str(other), "-o", str(tmp_path / "o.mcap")], tmp_path, {other.name}, "both vehicle V1"
    )


def test_logs_that_do_not_overlap_in_gps_time(tmp_path):
    a = tmp_path / "2017-07-24-V1-Log1.bag"
    b = tmp_path / "2017-07-24-V2-Log1.bag"
    write_ford_like_bag(a, 10**9, gps_t0_ns=1_500_000_000 * 10**9, n=10)
    write_ford_like_bag(b, 10**9, gps_t0_ns=1_500_003_600 * 10**9, n=10)
    _cli_fails([str(a), str(b), "-o", str(tmp_path / "o.mcap")], tmp_path, {a.name, b.name}, "do not overlap")


def test_existing_output_refused_unless_force(synth, tmp_path):
    out = tmp_path / "exists.mcap"
    out.write_bytes(b"keep me")
    with pytest.raises(OutputExistsError):
        convert([synth.bags[1]], out)
    _cli_fails([str(synth.bags[1]), "-o", str(out)], tmp_path, {out.name}, "--force")
    assert out.read_bytes() == b"keep me"
    r = runner.invoke(app, ["convert", str(synth.bags[1]), "-o", str(out), "--force", "--topics", "/gps_time"])
    assert r.exit_code == 0, r.output
    assert "wrote" in r.stdout and list(read_mcap(out)[0]) == ["/v1/gps_time"]


def test_bad_options(synth, tmp_path):
    with pytest.raises(ConfigError):
        convert([synth.bags[1]], tmp_path / "o.mcap", ConvertOptions(encoding="ros3"))
    with pytest.raises(ConfigError, match="losslessly"):
        convert([synth.bags[1]], tmp_path / "o.mcap", ConvertOptions(encoding="ros1", frame="enu"))
    with pytest.raises(InputError, match="no such file"):
        convert([tmp_path / "missing.bag"], tmp_path / "o.mcap")
    _cli_fails([str(synth.bags[1]), "-o", str(tmp_path / "o.mcap"), "--vehicle", "x"], tmp_path, set(), "BAG=")


def test_type_that_cannot_be_converted_is_copied_through(tmp_path):
    from rosbags.rosbag1 import Writer

    bag = tmp_path / "odd.bag"
    payloads = [b"\x03\x00\x00\x00abc\x07\x00\x00\x00", b"\x00\x00\x00\x00\x01\x00\x00\x00"]
    with Writer(bag) as w:
        # a std_msgs/String whose definition differs from the standard one (another md5)
        c = w.add_connection("/odd", "std_msgs/msg/String", msgdef="string data\nint32 extra\n", md5sum="0" * 32)
        for i, p in enumerate(payloads):
            w.write(c, 1_000 + i, p)
    out = tmp_path / "odd.mcap"
    res = convert([bag], out)
    assert any("copied through as ROS 1 bytes" in w for w in res.warnings)
    msgs, _, kinds = read_mcap(out)
    assert [d for _, d in msgs["/odd"]] == payloads
    assert kinds["/odd"] == ("std_msgs/String", "ros1msg", "ros1")


def test_evo_reads_the_output(converted):
    from evo.tools import file_interface
    from rosbags.rosbag2 import Reader

    msgs, _, _ = read_mcap(converted.output)
    with Reader(converted.output) as r:
        traj = file_interface.read_bag_trajectory(r, "/v2/pose_raw")
    assert traj.num_poses == len(msgs["/v2/pose_raw"])
    s2 = ros2_store()
    last = s2.deserialize_cdr(msgs["/v2/pose_raw"][-1][1], "geometry_msgs/msg/PoseStamped")
    np.testing.assert_allclose(
        traj.positions_xyz[-1], [last.pose.position.x, last.pose.position.y, last.pose.position.z]
    )


def test_clock_offset_estimate_is_robust():
    from toolkit.io.clock import estimate_offset

    rng = np.random.default_rng(4)
    n = 5000
    gps = 1_500_000_000 * 10**9 + np.arange(n) * 5_000_000
    host = gps + 1_234_567_890 + rng.normal(0, 25_000, n).astype(np.int64)
    bad = rng.choice(n, 400, replace=False)
    host[bad] += rng.integers(5_000_000, 2_000_000_000, 400)  # late or glitched pairs, all one side
    est = estimate_offset(host, gps)
    assert abs(est.host_minus_gps_ns - 1_234_567_890) < 3_000  # the mean would be ~80 ms off
    assert est.n_outliers >= 400 and est.n_samples == n
    assert 20_000 < est.spread_ns < 30_000
    with pytest.raises(InputError, match="no /gps_time"):
        estimate_offset(np.zeros(0, np.int64), np.zeros(0, np.int64))


def test_frame_rules_hand_cases():
    from toolkit.io import frames as fr

    s = np.sqrt(0.5)
    q = np.array(
        [
            [0.0, 0.0, 0.0, 1.0],  # level, facing north -> ENU yaw +90 deg
            [0.0, 0.0, s, s],  # level, facing east (NED yaw +90) -> ENU identity
            [0.0, 0.0, 1.0, 0.0],  # facing south -> ENU yaw -90 deg
        ]
    )
    out = fr.convert_field(fr.QUAT, q)
    expect = np.array([[0, 0, s, s], [0, 0, 0, 1.0], [0, 0, -s, s]])
    np.testing.assert_allclose(same_rotation(out, expect), 1.0, atol=1e-15)
    np.testing.assert_array_equal(fr.convert_field(fr.POSITION, np.array([[1.0, 2.0, 3.0]])), [[2.0, 1.0, -3.0]])
    np.testing.assert_array_equal(fr.convert_field(fr.BODY_VEC, np.array([[1.0, 2.0, 3.0]])), [[1.0, -2.0, -3.0]])
    world = np.array([True, False])
    v = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(fr.convert_field(fr.VECTOR_BY_FRAME, v, world), [[2, 1, -3], [1, -2, -3]])
    assert fr.is_world_frame("map") and fr.is_world_frame("/odom") and not fr.is_world_frame("body")
    cov = np.arange(9.0)[None]
    np.testing.assert_array_equal(fr.convert_field(fr.BODY_COV3, cov), [[0, -1, -2, -3, 4, 5, -6, 7, 8]])


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_read_chunks_is_read_chunk_back_to_back(tmp_path, compression):
    """Several chunks read into one buffer give each chunk's messages as read_chunk does (same payloads, record
    times, connections, order), the chunk of every message and each chunk's size; the index records are
    parsed by the compiled pass, checked here against rosbags' reader."""
    from rosbags.rosbag1 import Reader

    from toolkit.ford.synth import write_ford_bags
    from toolkit.io.bag1 import Bag1

    res = write_ford_bags(tmp_path, duration_s=20.0, seed=1, compression=compression)
    path = res.bags[1]
    with Bag1(path) as b:
        infos = b.chunks[1:]
        assert len(infos) >= 3
        wanted = {c.id for c in b.connections if c.topic != "/imu"}
        many = b.read_chunks(infos, wanted)
        got = [(int(c), int(t), many.buf[o : o + n].tobytes()) for c, t, o, n in
               zip(many.conn, many.t_ns, many.data_off, many.data_len, strict=True)]  # fmt: skip
        want, chunk = [], []
        for j, info in enumerate(infos):
            cm = b.read_chunk(info, wanted)
            want += [(int(cm.conn[i]), int(cm.t_ns[i]), cm.payload(i)) for i in range(len(cm))]
            chunk += [j] * len(cm)
            assert many.chunk_bytes[j] == len(cm.buf)
        assert got == want and many.chunk.tolist() == chunk and len(got) > 100
        every = b.read_chunks(b.chunks)
        assert len(every.t_ns) == b.message_count
    with Reader(path) as r:
        theirs = sorted((m[1], m[2]) for m in r.messages())
    ours = sorted(zip(every.t_ns.tolist(), [every.buf[o : o + n].tobytes() for o, n in
                                           zip(every.data_off, every.data_len, strict=True)], strict=True))  # fmt: skip
    assert ours == theirs


def test_frame_prefix_plan_matches_rosbags_and_frame_contents():
    """The transcoder's renamed frame ids: the byte plan's output is what rosbags serializes for the renamed
    message, and messages whose frame ids differ only in content (map / imu, both 3 bytes) get their own plans:
    map is shared and stays, the vehicle's frames get the prefix, empty ids stay empty."""
    from toolkit.io.frames import prefixed_frame
    from toolkit.ros.transcode import ros1_to_cdr_plan

    s1, s2 = ros1_store(), ros2_store()
    T1, T2 = s1.types, s2.types

    def tf(T, child, parent="map", ros1=True):
        head = (T["std_msgs/msg/Header"](3, T["builtin_interfaces/msg/Time"](5, 6), parent) if ros1 else
                T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](5, 6), parent))  # fmt: skip
        tr = T["geometry_msgs/msg/Transform"](T["geometry_msgs/msg/Vector3"](1.0, 2.0, 3.0),
                                              T["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.6, 0.8))  # fmt: skip
        return T["tf2_msgs/msg/TFMessage"]([T["geometry_msgs/msg/TransformStamped"](head, child, tr)])

    rename = lambda f: prefixed_frame(f, "v1")  # noqa: E731
    cases = {"body": "v1/body", "imu": "v1/imu", "map": "map", "/gps": "v1/gps", "": "", "v1/body": "v1/body"}
    raws = {c: bytes(s1.serialize_ros1(tf(T1, c), "tf2_msgs/msg/TFMessage")) for c in cases}
    for child, want in cases.items():
        plan = ros1_to_cdr_plan(s1, "tf2_msgs/msg/TFMessage", raws[child], rename)
        out = plan.encode(np.frombuffer(raws[child], np.uint8)[None])[0].tobytes()
        assert out == bytes(s2.serialize_cdr(tf(T2, want, ros1=False), "tf2_msgs/msg/TFMessage")), child
        for other, raw in raws.items():  # a plan takes only messages with its frame ids
            buf = np.frombuffer(raw, np.uint8)
            same = plan.matches_at(buf, np.zeros(1, np.int64))[0] if len(raw) == len(raws[child]) else False
            assert same == (other == child), (child, other)
    # a body-frame parent is renamed too
    raw = bytes(s1.serialize_ros1(tf(T1, "lidar_red", "body"), "tf2_msgs/msg/TFMessage"))
    out = ros1_to_cdr_plan(s1, "tf2_msgs/msg/TFMessage", raw, rename).encode(np.frombuffer(raw, np.uint8)[None])
    msg = s2.deserialize_cdr(out[0].tobytes(), "tf2_msgs/msg/TFMessage").transforms[0]
    assert (msg.header.frame_id, msg.child_frame_id) == ("v1/body", "v1/lidar_red")


def test_big_message_is_still_renamed_and_converted(tmp_path):
    """A /tf message over BIG_MESSAGE_BYTES still gets the frame prefix on every nested frame id and NED -> ENU:
    the one-at-a-time fallback renames a leading header alone, so messages that need more stay on the layouts."""
    from toolkit.io.convert import BIG_MESSAGE_BYTES

    bag = tmp_path / "2017-07-24-V1-Log1.bag"
    write_ford_like_bag(bag, 0, n=10, big_tf=4000)
    convert([bag], tmp_path / "o.mcap", ConvertOptions())
    msgs, _, _ = read_mcap(tmp_path / "o.mcap")
    big = [raw for _t, raw in msgs["/v1/tf"] if len(raw) > BIG_MESSAGE_BYTES]
    assert len(big) == 1
    m = ros2_store().deserialize_cdr(big[0], "tf2_msgs/msg/TFMessage")
    assert [(t.header.frame_id, t.child_frame_id) for t in m.transforms] == [
        ("v1/body", f"v1/part_{k}") for k in range(4000)
    ]
    # NED (k, 0, 0) -> ENU (0, k, 0)
    xyz = np.array(
        [[t.transform.translation.x, t.transform.translation.y, t.transform.translation.z] for t in m.transforms]
    )
    np.testing.assert_array_equal(xyz, np.c_[np.zeros(4000), np.arange(4000.0), np.zeros(4000)])


def test_frame_prefix_options(tmp_path):
    """--frame-prefix: '' keeps the bare Ford names (two vehicles alike: a warning), BAG=PREFIX renames one bag,
    a prefix that is no ROS name or one with --encoding ros1 is refused; the CLI takes both forms."""
    b1, b2 = tmp_path / "2017-07-24-V1-Log1.bag", tmp_path / "2017-07-24-V2-Log1.bag"
    write_ford_like_bag(b1, 500_000_000, n=10)
    write_ford_like_bag(b2, -300_000_000, n=10)

    def frames(path, topic):
        msgs, _, _ = read_mcap(path)
        m = ros2_store().deserialize_cdr(msgs[topic][0][1], "tf2_msgs/msg/TFMessage")
        return [(t.header.frame_id, t.child_frame_id) for t in m.transforms]

    res = convert([b1, b2], tmp_path / "bare.mcap", ConvertOptions(frame_prefix=""))
    assert frames(tmp_path / "bare.mcap", "/v1/tf") == [("map", "body")]
    assert frames(tmp_path / "bare.mcap", "/v2/tf_static") == [("body", "imu"), ("body", "gps")]
    assert any("both name their frames with no frame prefix" in w for w in res.warnings)
    res = convert([b1, b2], tmp_path / "own.mcap", ConvertOptions(frame_prefixes={b2.name: "fleet/car_b"}))
    assert frames(tmp_path / "own.mcap", "/v1/tf") == [("map", "v1/body")]
    assert frames(tmp_path / "own.mcap", "/v2/tf") == [("map", "fleet/car_b/body")]
    assert not any("frame prefix" in w for w in res.warnings)
    with pytest.raises(ConfigError, match="not a ROS name"):
        convert([b1], tmp_path / "x.mcap", ConvertOptions(frame_prefix="v 1"))
    with pytest.raises(ConfigError, match="needs --encoding ros2"):
        convert([b1], tmp_path / "x.mcap", ConvertOptions(encoding="ros1", frame_prefix="v1"))
    runner = CliRunner()
    r = runner.invoke(app, ["convert", str(b1), "-o", str(tmp_path / "c.mcap"), "--frame-prefix", f"{b1.name}=car"])
    assert r.exit_code == 0, r.output
    assert frames(tmp_path / "c.mcap", "/v1/tf") == [("map", "car/body")]
    r = runner.invoke(app, ["convert", str(b1), "-o", str(tmp_path / "d.mcap"), "--frame-prefix", ""])
    assert r.exit_code == 0, r.output
    assert frames(tmp_path / "d.mcap", "/v1/tf") == [("map", "body")]
    assert not (tmp_path / "x.mcap").exists()
    # --frame ned: the IMU's lever arm stays FRD; --encoding ros1: bare names, no prefix warning (none to give)
    convert([b1], tmp_path / "ned.mcap", ConvertOptions(frame="ned"))
    msgs, _, _ = read_mcap(tmp_path / "ned.mcap")
    imu = ros2_store().deserialize_cdr(msgs["/v1/tf_static"][0][1], "tf2_msgs/msg/TFMessage").transforms[0]
    tr = imu.transform.translation
    assert (imu.child_frame_id, tr.x, tr.y, tr.z) == ("v1/imu", -0.10, 0.02, -0.40)
    res = convert([b1, b2], tmp_path / "r1.mcap", ConvertOptions(encoding="ros1"))
    assert not any("frame prefix" in w for w in res.warnings)
