"""HDL-32E synthesis: packet bytes, reference decode, ray-cast scene, `synth --lidar` bags and extrinsics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from toolkit.errors import InputError
from toolkit.lidar import hdl32e


def _one_packet() -> np.ndarray:
    az = np.zeros((1, 12), dtype=np.int64)
    az[0, :] = 12345 + 17 * np.arange(12)
    az[0, 11] = 36005  # wraps to 5
    d = np.zeros((1, 12, 32))
    d[0, 0, 0] = 10.0  # 5000 units = 0x1388
    d[0, 3, 5] = 3.0011  # rounds to 1501 units = 0x05DD
    d[0, 11, 31] = 131.07  # 65535 units = 0xFFFF
    d[0, 2, 2] = np.nan  # no return
    inten = np.zeros((1, 12, 32), dtype=np.uint8)
    inten[0, 0, 0] = 200
    inten[0, 3, 5] = 7
    return hdl32e.encode_packets(az, d, inten, timestamp_us=np.array([3_599_999_999 + 2]))


def test_packet_bytes_at_hand_computed_offsets():
    p = _one_packet()[0]
    assert p.shape == (1206,)
    for b in range(12):
        assert p[100 * b] == 0xFF and p[100 * b + 1] == 0xEE
    assert (p[2], p[3]) == (0x39, 0x30)  # 12345 = 0x3039, little endian
    assert (p[102], p[103]) == (0x4A, 0x30)  # 12362
    assert (p[1102], p[1103]) == (5, 0)  # 36005 mod 36000
    assert (p[4], p[5], p[6]) == (0x88, 0x13, 200)
    off = 300 + 4 + 3 * 5
    assert (p[off], p[off + 1], p[off + 2]) == (0xDD, 0x05, 7)
    off = 1100 + 4 + 3 * 31
    assert (p[off], p[off + 1]) == (0xFF, 0xFF)
    off = 200 + 4 + 3 * 2
    assert (p[off], p[off + 1]) == (0, 0)
    assert bytes(p[1200:1204]) == (1).to_bytes(4, "little")  # 3_600_000_001 us wraps past the hour
    assert (p[1204], p[1205]) == (0x37, 0x21)


def test_reference_decode_inverts_encode():
    rng = np.random.default_rng(3)
    n = 5
    az = rng.integers(0, 36000, size=(n, 12))
    d = rng.uniform(0.5, 130.0, size=(n, 12, 32))
    d[rng.random(d.shape) < 0.2] = 0.0
    inten = rng.integers(0, 256, size=(n, 12, 32)).astype(np.uint8)
    ts = rng.integers(0, 3_600_000_000, size=n)
    f = hdl32e.decode_packets(hdl32e.encode_packets(az, d, inten, ts))
    np.testing.assert_array_equal(f.azimuth_cdeg, az)
    assert np.abs(f.distance_m - d).max() <= 0.001 + 1e-12
    np.testing.assert_array_equal(f.distance_m == 0, d == 0)
    np.testing.assert_array_equal(f.intensity, inten)
    np.testing.assert_array_equal(f.timestamp_us, ts)
    assert set(f.return_mode) == {0x37} and set(f.product_id) == {0x21}


def test_decode_rejects_other_models_and_sizes():
    p = _one_packet()
    q = p.copy()
    q[0, 1205] = 0x22  # VLP-16
    with pytest.raises(InputError, match="not from an HDL-32E"):
        hdl32e.decode_packets(q)
    with pytest.raises(InputError, match="1205 bytes"):
        hdl32e.decode_packets([bytes(p[0, :-1])])


def test_points_follow_velodyne_pointcloud_geometry():
    # laser 0 (-30.67 deg) at azimuth 90.00 deg, 10 m: x = 0, y = -10 cos w, z = 10 sin w
    az = np.full((1, 12), 9000)
    d = np.zeros((1, 12, 32))
    d[0, 0, 0] = 10.0
    d[0, 1, 31] = 2.0  # inside the 3 m minimum range: dropped
    pts = hdl32e.packet_points(hdl32e.decode_packets(hdl32e.encode_packets(az, d, np.zeros_like(d, np.uint8), [0])))
    w = math.radians(-30.67)
    np.testing.assert_allclose(pts.xyz_m, [[0.0, -10 * math.cos(w), 10 * math.sin(w)]], atol=1e-12)
    assert pts.ring.tolist() == [0] and pts.time_offset_us.tolist() == [0.0]


def test_laser_table_and_timing():
    assert hdl32e.VERTICAL_ANGLE_DEG.min() == -30.67 and hdl32e.VERTICAL_ANGLE_DEG.max() == 10.67
    assert sorted(hdl32e.RING.tolist()) == list(range(32))
    assert hdl32e.RING[31] == 31 and hdl32e.RING[1] == 16 and hdl32e.RING[30] == 15
    off = hdl32e.firing_offsets_us()
    assert (
        off[0, 1] == 0.0 and off[0, 2] == pytest.approx(1.152) and off[11, 31] == pytest.approx(11 * 46.08 + 15 * 1.152)
    )
    assert hdl32e.PACKETS_PER_S == pytest.approx(1808.4, abs=0.05)
    s = hdl32e.firing_schedule(1_000, 0.0, 0, 200)
    assert s.t_first_ns[1] - s.t_first_ns[0] == 552_960
    assert s.azimuth_cdeg[0, 1] == 17  # 0.16589 deg per 46.08 us at 600 rpm
    assert s.azimuth_cdeg[181, 0] < s.azimuth_cdeg[180, 0]  # wrapped after one revolution (180.84 packets)


def test_calibration_yaml_is_the_velodyne_driver_layout(tmp_path):
    path = tmp_path / "hdl32e.yaml"
    hdl32e.write_calibration(path)
    cal = yaml.safe_load(path.read_text())
    assert cal["num_lasers"] == 32 and cal["distance_resolution"] == 0.002
    lasers = cal["lasers"]
    assert [l["laser_id"] for l in lasers] == list(range(32))
    assert lasers[0]["vert_correction"] == pytest.approx(-0.5352924815866609, abs=1e-9)  # 32db.yaml's value
    assert lasers[31]["vert_correction"] == pytest.approx(0.18622663118779495, abs=1e-9)
    assert {"rot_correction", "dist_correction", "vert_offset_correction", "horiz_offset_correction"} <= set(lasers[5])


def test_extrinsics_yaml_round_trip_and_errors(tmp_path):
    from toolkit.ford.lidar_rig import MOUNTS
    from toolkit.lidar.extrinsics import read_extrinsics, write_extrinsics

    m = MOUNTS["red"]
    path = tmp_path / m.extrinsics_file
    write_extrinsics(path, m.extrinsics())
    doc = yaml.safe_load(path.read_text())
    assert doc["header"]["frame_id"] == "body" and doc["child_frame_id"] == "lidar_red"
    assert set(doc["transform"]["translation"]) == {"x", "y", "z"}
    assert set(doc["transform"]["rotation"]) == {"x", "y", "z", "w"}
    assert doc["transform"]["translation"]["z"] == pytest.approx(-1.55)  # FRD: above the body origin
    e = read_extrinsics(path, "red")
    np.testing.assert_allclose(e.rotation_xyzw, m.extrinsics().rotation_xyzw)
    del doc["transform"]["rotation"]["w"]
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError, match=r"of red .*extrinsics_lidar_red.yaml is malformed"):
        read_extrinsics(path, "red")
    with pytest.raises(InputError, match="not found"):
        read_extrinsics(tmp_path / "nope.yaml", "blue")
