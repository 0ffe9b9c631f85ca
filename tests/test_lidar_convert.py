"""`toolkit convert` with LiDAR: PointCloud2 per revolution, /tf_static from the extrinsics, --lidar modes, errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from toolkit.errors import InputError
from toolkit.ford.convert import ConvertOptions, convert
from toolkit.lidar.decode import POINT_DTYPE, Decoder, read_calibration
from toolkit.ros.typestores import ros1_typestore, ros2_typestore

SCAN = "velodyne_msgs/msg/VelodyneScan"


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    from toolkit.ford.synth import write_ford_bags

    out = tmp_path_factory.mktemp("lidar_bags")
    res = write_ford_bags(out, duration_s=3.0, lidar=("red",))
    return out, res


def _mcap_messages(path: Path) -> dict[str, list]:
    from mcap.reader import make_reader

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((channel, msg))
    return out


def _bag_scans(bag: Path) -> list:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag], default_typestore=ros1_typestore()) as r:
        cons = [c for c in r.connections if c.msgtype == SCAN]
        return [r.deserialize(raw, c.msgtype) for c, _t, raw in r.messages(connections=cons)]


def _convert(bags_dir: Path, out: Path, **kw):
    paths = sorted(bags_dir.glob("*.bag"))
    return convert(paths, out, ConvertOptions(**kw))


@pytest.fixture(scope="module")
def converted(bags, tmp_path_factory):
    out = tmp_path_factory.mktemp("lidar_out") / "points.mcap"
    res = _convert(bags[0], out)
    return out, res, _mcap_messages(out)


def test_clouds_are_the_decoded_scans(bags, converted):
    import velodyne_decoder as vd

    _out, res, msgs = converted
    bag = bags[0] / "2017-07-24-V2-Log1.bag"
    scans = _bag_scans(bag)
    assert "/v2/lidar_red_scan" not in msgs  # --lidar points: the packets are replaced
    clouds = msgs["/v2/lidar_red_pointcloud"]
    assert len(clouds) == len(scans) >= 20
    offset = next(b.clock.host_minus_gps_ns for b in res.bags if b.vehicle == 2)
    dec = Decoder(read_calibration(bags[0] / "calibration_hdl32e.yaml"))
    cfg = vd.Config(model=vd.Model.HDL32E, min_range=3.0, max_range=130.0,
                    calibration=vd.Calibration.read(str(bags[0] / "calibration_hdl32e.yaml")))  # fmt: skip
    store = ros2_typestore()
    for k in (0, len(scans) // 2, len(scans) - 1):
        ch, m = clouds[k]
        assert ch.message_encoding == "cdr"
        cloud = store.deserialize_cdr(m.data, "sensor_msgs/msg/PointCloud2")
        scan = scans[k]
        pk = np.stack([p.data for p in scan.packets])
        t = np.array([p.stamp.sec * 10**9 + p.stamp.nanosec for p in scan.packets])
        want = dec.decode(pk, t)
        got = np.frombuffer(cloud.data.tobytes(), dtype=POINT_DTYPE)
        np.testing.assert_array_equal(got, want)
        theirs = vd.ScanDecoder(cfg).decode([vd.VelodynePacket(x * 1e-9, p) for x, p in zip(t, pk, strict=True)])[1]
        assert cloud.width == len(theirs) and cloud.height == 1  # velodyne-decoder's point count
        assert cloud.header.frame_id == "v2/lidar_red"  # the scan's frame under the vehicle's tf prefix
        stamp = scan.header.stamp.sec * 10**9 + scan.header.stamp.nanosec
        assert cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec == stamp - offset  # GPS timeline
        assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
            ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1), ("ring", 16, 4, 1),
            ("time", 18, 7, 1)]  # fmt: skip
        assert cloud.point_step == 22 and cloud.row_step == 22 * cloud.width and not cloud.is_bigendian
        d = np.linalg.norm(np.stack([got["x"], got["y"], got["z"]], 1), axis=1)
        assert d.min() >= 3.0 - 1e-5 and d.max() <= 130.0 + 1e-4


def _quat_matrix(x, y, z, w):
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def test_tf_static_is_the_extrinsics_in_flu(bags, converted):
    _out, _res, msgs = converted
    doc = yaml.safe_load((bags[0] / "extrinsics_lidar_red.yaml").read_text())
    t_frd = np.array([doc["transform"]["translation"][c] for c in "xyz"])
    r_frd = _quat_matrix(*[doc["transform"]["rotation"][c] for c in "xyzw"])
    store = ros2_typestore()
    for v in (1, 2):
        (_ch, m), *rest = msgs[f"/v{v}/tf_static"]
        assert not rest
        tf = store.deserialize_cdr(m.data, "tf2_msgs/msg/TFMessage").transforms
        # every frame of the vehicle in one tree under its tf prefix: body -> imu, gps, lidar_red
        body = f"v{v}/body"
        assert [(x.header.frame_id, x.child_frame_id) for x in tf] == [
            (body, f"v{v}/imu"), (body, f"v{v}/gps"), (body, f"v{v}/lidar_red")]  # fmt: skip
        # the IMU's lever arm (-0.10, 0.02, -0.40) m FRD, axes aligned: (-0.10, -0.02, 0.40) in FLU; GPS at the body
        for x, t_flu in ((tf[0], (-0.10, -0.02, 0.40)), (tf[1], (0.0, 0.0, 0.0))):
            tr, q = x.transform.translation, x.transform.rotation
            assert (tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w) == (*t_flu, 0.0, 0.0, 0.0, 1.0)
        tr, q = tf[2].transform.translation, tf[2].transform.rotation
        # a point 10 m ahead of the sensor on its horizontal laser (azimuth 0): in the sensor frame (10, 0, 0)
        p_lidar = np.array([10.0, 0.0, 0.0])
        p_frd = r_frd @ p_lidar + t_frd  # what tf gives in Ford's FRD body
        p_flu_expected = np.array([p_frd[0], -p_frd[1], -p_frd[2]])
        p_flu = _quat_matrix(q.x, q.y, q.z, q.w) @ p_lidar + np.array([tr.x, tr.y, tr.z])
        np.testing.assert_allclose(p_flu, p_flu_expected, atol=1e-9)
        assert m.log_time <= min(mm.log_time for _c, mm in msgs[f"/v{v}/lidar_red_pointcloud"])


def test_packets_and_both_modes(bags, tmp_path):
    scans = _bag_scans(bags[0] / "2017-07-24-V1-Log1.bag")
    res = _convert(bags[0], tmp_path / "packets.mcap", lidar="packets")
    msgs = _mcap_messages(tmp_path / "packets.mcap")
    assert "/v1/lidar_red_pointcloud" not in msgs and len(msgs["/v1/tf_static"]) == 1
    got = ros2_typestore().deserialize_cdr(msgs["/v1/lidar_red_scan"][3][1].data, SCAN)
    assert len(msgs["/v1/lidar_red_scan"]) == len(scans)
    np.testing.assert_array_equal(np.stack([p.data for p in got.packets]), np.stack([p.data for p in scans[3].packets]))
    # one clock: every packet's stamp moved onto the GPS timeline with the header's (host - GPS offset)
    offset = next(b.clock.host_minus_gps_ns for b in res.bags if b.vehicle == 1)
    ns = lambda st: st.sec * 10**9 + st.nanosec  # noqa: E731
    assert [ns(p.stamp) for p in got.packets] == [ns(p.stamp) - offset for p in scans[3].packets]
    assert ns(got.header.stamp) == ns(scans[3].header.stamp) - offset == ns(got.packets[-1].stamp)
    _convert(bags[0], tmp_path / "both.mcap", lidar="both")
    both = _mcap_messages(tmp_path / "both.mcap")
    assert len(both["/v1/lidar_red_scan"]) == len(both["/v1/lidar_red_pointcloud"]) == len(scans)
    assert res.topic_counts["/v1/lidar_red_scan"] == len(scans)


def test_ros1_encoding_clouds(bags, tmp_path):
    _convert(bags[0], tmp_path / "r1.mcap", encoding="ros1")
    msgs = _mcap_messages(tmp_path / "r1.mcap")
    ch, m = msgs["/v2/lidar_red_pointcloud"][0]
    cloud = ros1_typestore().deserialize_ros1(m.data, "sensor_msgs/msg/PointCloud2")
    assert ch.message_encoding == "ros1" and cloud.width > 10_000 and cloud.header.frame_id == "lidar_red"


@pytest.mark.parametrize("damage", ["missing", "malformed"])
def test_extrinsics_errors_name_file_and_sensor(bags, tmp_path, damage):
    d = tmp_path / "cal"
    shutil.copytree(bags[0], d)
    f = d / "extrinsics_lidar_red.yaml"
    if damage == "missing":
        f.unlink()
    else:
        f.write_text("header: {frame_id: body}\ntransform: 3\n")
    out = tmp_path / "out.mcap"
    with pytest.raises(InputError) as e:
        _convert(d, out)
    msg = str(e.value)
    assert "extrinsics_lidar_red.yaml" in msg and "lidar_red" in msg and "\n" not in msg
    assert not out.exists() and not list(tmp_path.glob("*.mcap*"))


def test_calibration_dir_option_and_missing_calibration(bags, tmp_path):
    d = tmp_path / "bags"
    d.mkdir()
    for b in bags[0].glob("*.bag"):
        (d / b.name).symlink_to(b)
    out = tmp_path / "o.mcap"
    with pytest.raises(InputError, match="calibration"):
        _convert(d, out)
    assert not out.exists()
    _convert(d, out, calibration=bags[0])
    assert "/v1/lidar_red_pointcloud" in _mcap_messages(out)


def _rewrite_with_bad_scan(src: Path, dst: Path, damage) -> None:
    """Copy a bag message by message (rosbags), damaging the third VelodyneScan's packets."""
    from rosbags.rosbag1 import Reader, Writer

    from toolkit.ford.lidar_msgs import encode_scan

    with Reader(src) as r, Writer(dst) as w:
        conns = {}
        for c in r.connections:
            conns[c.id] = w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest,
                                           callerid=c.ext.callerid)  # fmt: skip
        k = 0
        for c, t, raw in r.messages():
            if c.msgtype == SCAN:
                k += 1
                if k == 3:
                    scan = ros1_typestore().deserialize_ros1(raw, SCAN)
                    pk = np.stack([p.data for p in scan.packets])
                    st = np.array([p.stamp.sec * 10**9 + p.stamp.nanosec for p in scan.packets])
                    pk, st = damage(pk, st)
                    raw = encode_scan(scan.header.seq, scan.header.frame_id, st, pk) if len(st) else _empty(scan)
            w.write(conns[c.id], t, raw)


def _empty(scan) -> bytes:
    import struct

    name = scan.header.frame_id.encode()
    h = scan.header
    return struct.pack("<IIII", h.seq, h.stamp.sec, h.stamp.nanosec, len(name)) + name + struct.pack("<I", 0)


def _other_model(pk, st):
    pk = pk.copy()
    pk[5, 1205] = 0x22
    return pk, st


@pytest.mark.parametrize(
    ("damage", "match"),
    [(_other_model, "not from an HDL-32E"), (lambda pk, st: (pk[:0], st[:0]), "zero packets")],
)
def test_bad_scans_fail_cleanly(bags, tmp_path, damage, match):
    d = tmp_path / "bad"
    d.mkdir()
    for name in ("calibration_hdl32e.yaml", "extrinsics_lidar_red.yaml"):
        shutil.copy(bags[0] / name, d / name)
    _rewrite_with_bad_scan(bags[0] / "2017-07-24-V1-Log1.bag", d / "2017-07-24-V1-Log1.bag", damage)
    out = tmp_path / "bad.mcap"
    with pytest.raises(InputError, match=match) as e:
        convert([d / "2017-07-24-V1-Log1.bag"], out, ConvertOptions())
    assert "lidar_red_scan" in str(e.value) and "\n" not in str(e.value)
    assert not out.exists() and not list(tmp_path.glob("*.mcap*"))


def test_info_reports_lidar_topics(bags, converted):
    from toolkit.ford.lidar_info import format_lidar, lidar_topics

    out, _res, msgs = converted
    bag = bags[0] / "2017-07-24-V2-Log1.bag"
    scans = _bag_scans(bag)
    (t,) = lidar_topics(bag)
    pk = np.array([len(s.packets) for s in scans])
    assert (t.topic, t.revolutions) == ("/lidar_red_scan", len(scans))
    assert t.packets_per_rev == (pytest.approx(pk.mean()), pk.min(), pk.max())
    assert 180 <= pk.min() and pk.max() <= 181
    store = ros2_typestore()
    widths = np.array(
        [
            store.deserialize_cdr(m.data, "sensor_msgs/msg/PointCloud2").width
            for _c, m in msgs["/v2/lidar_red_pointcloud"]
        ]
    )
    mc = {x.topic: x for x in lidar_topics(out)}
    cloud = mc["/v2/lidar_red_pointcloud"]
    assert cloud.revolutions == len(widths) and cloud.points_per_rev == (
        pytest.approx(widths.mean()),
        widths.min(),
        widths.max(),
    )
    assert widths.min() <= t.points_per_rev[1] <= t.points_per_rev[2] <= widths.max()  # sampled scans, same decode
    assert "/v2/lidar_red_pointcloud" in format_lidar(list(mc.values()))


def _one_marker_array(stamp_ns: int, center_ned, yaw_ned_rad: float, frame: str = "map") -> bytes:
    from toolkit.ford import lidar_msgs

    half = 0.5 * yaw_ned_rad
    q = np.array([[0.0, 0.0, np.sin(half), np.cos(half)]])  # FRD car axes turned by yaw about NED down
    raw = lidar_msgs.encode_objects(7, stamp_ns, ["V1"], ["lead"], np.array([1]), np.array([center_ned], float), q,
                                    np.array([[4.87, 1.85, 1.48]]))  # fmt: skip
    if frame != "map":  # the same marker in another frame (the frame_id string is the marker's last header field)
        raw = raw.replace(b"\x03\x00\x00\x00map", len(frame).to_bytes(4, "little") + frame.encode())
    return raw


def test_objects_marker_by_hand():
    """A lead car 10 m north, 20 m east, 1 m up (NED z = -1), heading 30 deg east of north: in ENU it is at
    (20, 10, 1) with yaw 90 - 30 = 60 deg about up; the stamp moves to the GPS timeline; the ROS 2 fields that
    ROS 1 lacks are empty; the bytes are what rosbags serializes for the message built by hand."""
    from toolkit.ford.objects_convert import MARKERS_MSGTYPE, MarkersToCdr

    raw = _one_marker_array(1_500_000_010_250_000_000, (10.0, 20.0, -1.0), np.radians(30.0))
    fn = MarkersToCdr("test", offset_ns=10_000_000_000, to_enu=True)
    pool, sizes = fn(np.frombuffer(raw, np.uint8), np.array([0]), np.array([len(raw)]))
    store = ros2_typestore()
    msg = store.deserialize_cdr(pool[: sizes[0]].tobytes(), MARKERS_MSGTYPE)
    (mk,) = msg.markers
    assert (mk.header.frame_id, mk.ns, mk.id, mk.type, mk.text) == ("map", "lead", 1, 1, "V1")
    assert (mk.header.stamp.sec, mk.header.stamp.nanosec) == (1_500_000_000, 250_000_000)
    p = mk.pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], [20.0, 10.0, 1.0], atol=1e-12)
    o = mk.pose.orientation
    want = np.array([0.0, 0.0, np.sin(np.radians(30.0)), np.cos(np.radians(30.0))])
    got = np.array([o.x, o.y, o.z, o.w])
    np.testing.assert_allclose(got * np.sign(got[3]), want, atol=1e-12)
    # the FLU car's forward axis points 60 deg from east towards north; its left axis has no up component
    r = _quat_matrix(*got)
    np.testing.assert_allclose(r[:, 0], [np.cos(np.radians(60)), np.sin(np.radians(60)), 0.0], atol=1e-12)
    np.testing.assert_allclose(r[:, 2], [0.0, 0.0, 1.0], atol=1e-12)
    assert (mk.scale.x, mk.scale.y, mk.scale.z) == (4.87, 1.85, 1.48)
    assert mk.texture_resource == "" and len(mk.texture.data) == 0 and mk.mesh_file.filename == ""
    assert len(mk.uv_coordinates) == 0 and len(mk.points) == 0 and fn.markers == 1
    assert pool[: sizes[0]].tobytes() == bytes(store.serialize_cdr(msg, MARKERS_MSGTYPE))


def test_objects_body_frame_marker_and_ned_kept():
    """A marker in a body frame turns FRD -> FLU (p' = D p, R' = D R D); with --frame ned nothing turns."""
    from toolkit.ford.objects_convert import MARKERS_MSGTYPE, MarkersToCdr

    store = ros2_typestore()
    raw = _one_marker_array(2_000_000_000, (5.0, 2.0, 0.5), np.radians(30.0), frame="base_link")
    pool, sizes = MarkersToCdr("t")(np.frombuffer(raw, np.uint8), np.array([0]), np.array([len(raw)]))
    (mk,) = store.deserialize_cdr(pool[: sizes[0]].tobytes(), MARKERS_MSGTYPE).markers
    assert mk.header.frame_id == "base_link"
    np.testing.assert_allclose([mk.pose.position.x, mk.pose.position.y, mk.pose.position.z], [5.0, -2.0, -0.5])
    o = mk.pose.orientation  # yaw 30 deg about FRD down = -30 deg about FLU up
    np.testing.assert_allclose([o.x, o.y, o.z, o.w], [0, 0, -np.sin(np.radians(15)), np.cos(np.radians(15))])
    raw = _one_marker_array(2_000_000_000, (5.0, 2.0, 0.5), np.radians(30.0))
    pool, sizes = MarkersToCdr("t", to_enu=False)(np.frombuffer(raw, np.uint8), np.array([0]), np.array([len(raw)]))
    (mk,) = store.deserialize_cdr(pool[: sizes[0]].tobytes(), MARKERS_MSGTYPE).markers
    assert (mk.pose.position.x, mk.pose.position.y, mk.pose.position.z) == (5.0, 2.0, 0.5)
    assert (mk.header.stamp.sec, mk.header.stamp.nanosec) == (2, 0)


def test_objects_topic_converted_to_enu(bags, converted):
    """Every marker of the bag's /ground_truth/objects is in the MCAP as CDR, at C p_ned, stamps on GPS time."""
    from rosbags.highlevel import AnyReader

    _out, res, msgs = converted
    bag = bags[0] / "2017-07-24-V2-Log1.bag"
    with AnyReader([bag], default_typestore=ros1_typestore()) as r:
        cons = [c for c in r.connections if c.topic == "/ground_truth/objects"]
        theirs = [r.deserialize(raw, c.msgtype).markers for c, _t, raw in r.messages(connections=cons)]
    ours = msgs["/v2/ground_truth/objects"]
    assert len(ours) == len(theirs) >= 20
    assert not any("ground_truth/objects" in w for w in res.warnings)  # converted, not copied as ROS 1 bytes
    offset = next(b.clock.host_minus_gps_ns for b in res.bags if b.vehicle == 2)
    store = ros2_typestore()
    for (ch, m), want in zip(ours, theirs, strict=True):
        assert ch.message_encoding == "cdr"
        got = store.deserialize_cdr(m.data, "visualization_msgs/msg/MarkerArray").markers
        assert [g.text for g in got] == [w.text for w in want] and len(got) >= 1
        for g, w in zip(got, want, strict=True):
            assert (g.pose.position.x, g.pose.position.y, g.pose.position.z) == (
                w.pose.position.y, w.pose.position.x, -w.pose.position.z)  # fmt: skip
            t = g.header.stamp.sec * 10**9 + g.header.stamp.nanosec
            assert t == w.header.stamp.sec * 10**9 + w.header.stamp.nanosec - offset
            assert g.header.frame_id == "map"


def _rosbags_markers_cdr(raw: bytes, prefix: str) -> bytes:
    """The reference: the ROS 1 MarkerArray deserialized by rosbags, rebuilt as the ROS 2 message (the fields
    ROS 1 lacks empty, frame ids under the prefix) and serialized by rosbags (--frame ned: no value turned)."""
    from toolkit.io.frames import prefixed_frame

    msg = ros1_typestore().deserialize_ros1(raw, "visualization_msgs/msg/MarkerArray")
    T = ros2_typestore().types
    t0 = T["builtin_interfaces/msg/Time"](0, 0)
    out = []
    for m in msg.markers:
        color = lambda c: T["std_msgs/msg/ColorRGBA"](c.r, c.g, c.b, c.a)  # noqa: E731
        stamp = lambda t: T["builtin_interfaces/msg/Time"](t.sec, t.nanosec)  # noqa: E731
        out.append(T["visualization_msgs/msg/Marker"](
            header=T["std_msgs/msg/Header"](stamp(m.header.stamp), prefixed_frame(m.header.frame_id, prefix)),
            ns=m.ns, id=m.id, type=m.type, action=m.action,
            pose=T["geometry_msgs/msg/Pose"](T["geometry_msgs/msg/Point"](m.pose.position.x, m.pose.position.y,
                                                                          m.pose.position.z),
                                             T["geometry_msgs/msg/Quaternion"](m.pose.orientation.x,
                                                                               m.pose.orientation.y,
                                                                               m.pose.orientation.z,
                                                                               m.pose.orientation.w)),
            scale=T["geometry_msgs/msg/Vector3"](m.scale.x, m.scale.y, m.scale.z), color=color(m.color),
            lifetime=T["builtin_interfaces/msg/Duration"](m.lifetime.sec, m.lifetime.nanosec),
            frame_locked=m.frame_locked, points=[T["geometry_msgs/msg/Point"](p.x, p.y, p.z) for p in m.points],
            colors=[color(c) for c in m.colors], texture_resource="",
            texture=T["sensor_msgs/msg/CompressedImage"](T["std_msgs/msg/Header"](t0, ""), "", np.zeros(0, np.uint8)),
            uv_coordinates=[], text=m.text, mesh_resource=m.mesh_resource,
            mesh_file=T["visualization_msgs/msg/MeshFile"]("", np.zeros(0, np.uint8)),
            mesh_use_embedded_materials=m.mesh_use_embedded_materials))  # fmt: skip
    return bytes(ros2_typestore().serialize_cdr(T["visualization_msgs/msg/MarkerArray"](out),
                                                "visualization_msgs/msg/MarkerArray"))  # fmt: skip


def test_objects_columnar_bytes_equal_rosbags_for_every_shape():
    """Arrays of 0-4 markers with strings of every length modulo 8 (so markers start at both CDR phases),
    points, colors, body and world frames: the columnar conversion (markers cut out of the ROS 1 bytes, encoded
    at both phases, assembled) gives rosbags' bytes for each, in one call; a corrupt array is refused."""
    from toolkit.ford.objects_convert import MARKERS_MSGTYPE, MarkersToCdr

    rng = np.random.default_rng(3)
    T = ros1_typestore().types
    raws = []
    for i in range(40):
        markers = []
        for k in range(int(rng.integers(0, 5))):
            frame = ["map", "body", "", "lidar_red"][int(rng.integers(0, 4))]
            pts = [T["geometry_msgs/msg/Point"](*rng.normal(size=3)) for _ in range(int(rng.integers(0, 3)))]
            n_col = int(rng.integers(0, 2))
            cols = [T["std_msgs/msg/ColorRGBA"](*rng.random(4).astype(np.float32)) for _ in range(n_col)]
            markers.append(T["visualization_msgs/msg/Marker"](
                header=T["std_msgs/msg/Header"](i, T["builtin_interfaces/msg/Time"](100 + i, 7 * k), frame),
                ns="n" * int(rng.integers(0, 9)), id=k, type=1, action=0,
                pose=T["geometry_msgs/msg/Pose"](T["geometry_msgs/msg/Point"](*rng.normal(size=3)),
                                                 T["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.6, 0.8)),
                scale=T["geometry_msgs/msg/Vector3"](4.87, 1.85, 1.48),
                color=T["std_msgs/msg/ColorRGBA"](1.0, 0.2, 0.2, 0.8),
                lifetime=T["builtin_interfaces/msg/Duration"](0, 200_000_000), frame_locked=bool(k % 2),
                points=pts, colors=cols, text="t" * int(rng.integers(0, 9)), mesh_resource="m" * (i % 3),
                mesh_use_embedded_materials=False))  # fmt: skip
        raws.append(bytes(ros1_typestore().serialize_ros1(T[MARKERS_MSGTYPE](markers), MARKERS_MSGTYPE)))
    buf = np.frombuffer(b"".join(raws), np.uint8)
    lens = np.array([len(r) for r in raws], np.int64)
    off = np.concatenate([[0], np.cumsum(lens)[:-1]])
    fn = MarkersToCdr("t", to_enu=False, frame_prefix="v2")
    pool, sizes = fn(buf, off, lens)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    for raw, a, n in zip(raws, starts, sizes, strict=True):
        assert pool[a : a + n].tobytes() == _rosbags_markers_cdr(raw, "v2")
    assert fn.markers == sum(len(ros1_typestore().deserialize_ros1(r, MARKERS_MSGTYPE).markers) for r in raws)
    cut = raws[5][:-3] if len(raws[5]) > 8 else raws[6][:-3]
    for bad in (cut, raws[7] + b"\0", b"\xff\xff\xff\x0f" + raws[8][4:]):
        with pytest.raises(InputError, match="MarkerArray"):
            fn(np.frombuffer(bad, np.uint8), np.array([0]), np.array([len(bad)]))
