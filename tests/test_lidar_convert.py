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
        assert cloud.header.frame_id == "lidar_red"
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
        assert [(x.header.frame_id, x.child_frame_id) for x in tf] == [("body", "lidar_red")]
        tr, q = tf[0].transform.translation, tf[0].transform.rotation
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
