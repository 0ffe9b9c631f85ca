"""The compiled HDL-32E decoder against velodyne-decoder (C++), the reference decode and the ray caster's hits."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.errors import InputError
from toolkit.lidar import hdl32e
from toolkit.lidar.decode import POINT_DTYPE, Decoder, read_calibration

vd = pytest.importorskip("velodyne_decoder")


@pytest.fixture(scope="module")
def revs():
    """Two noise-free and two noisy revolutions of the follower's red LiDAR on a short scenario."""
    from toolkit.ford.lidar_synth import LidarSimulator
    from toolkit.ford.scenario import generate_scenario
    from toolkit.ford.scene import Scene

    scene = Scene(generate_scenario(4.0, seed=5))
    t0 = int(scene.scenario.truth(2).t_ns[0]) + 500_000_000
    out = {}
    for sigma in (0.0, hdl32e.RANGE_NOISE_SIGMA_M):
        sim = LidarSimulator(scene, 2, "red", np.random.default_rng(1), sigma_m=sigma)
        out[sigma] = list(sim.revolutions(t0, t0 + 200_000_000))
    return out


def _oracle(packets, stamps_ns, cal_path):
    cfg = vd.Config(model=vd.Model.HDL32E, min_range=3.0, max_range=130.0, calibration=vd.Calibration.read(cal_path))
    pkts = [vd.VelodynePacket(float(t) * 1e-9, p) for t, p in zip(stamps_ns, packets, strict=True)]
    return vd.ScanDecoder(cfg).decode(pkts)[1]  # x y z intensity time column ring return_type


def test_point_layout_is_the_drivers_xyzirt():
    assert POINT_DTYPE.itemsize == 22
    assert [POINT_DTYPE.fields[n][1] for n in ("x", "y", "z", "intensity", "ring", "time")] == [0, 4, 8, 12, 16, 18]


def test_same_points_as_velodyne_decoder(revs, tmp_path):
    cal = tmp_path / "calibration_hdl32e.yaml"
    hdl32e.write_calibration(cal)
    dec = Decoder(read_calibration(cal))
    for rev in revs[hdl32e.RANGE_NOISE_SIGMA_M]:
        stamps = rev.t_first_ns
        ours = dec.decode(rev.packets, stamps)
        theirs = _oracle(rev.packets, stamps, str(cal))
        assert len(ours) == len(theirs) > 10_000  # same point count per revolution
        xyz = np.stack([ours["x"], ours["y"], ours["z"]], 1).astype(np.float64)
        r_ours, r_theirs = np.linalg.norm(xyz, axis=1), np.linalg.norm(theirs[:, :3], axis=1)
        np.testing.assert_allclose(r_ours, r_theirs, rtol=2e-7, atol=2e-6)  # ranges to float32 rounding
        np.testing.assert_allclose(xyz[:, 2], theirs[:, 2], rtol=2e-7, atol=2e-6)
        np.testing.assert_array_equal(ours["intensity"], theirs[:, 3])
        np.testing.assert_array_equal(ours["ring"], theirs[:, 6])
        # velodyne-decoder interpolates each laser's azimuth towards the next block (velodyne_pointcloud's 32E
        # path uses the block azimuth): its azimuth leads ours by 0 .. one block step (0.166 deg at 600 rpm)
        a_ours = np.degrees(np.arctan2(-xyz[:, 1], xyz[:, 0]))
        a_theirs = np.degrees(np.arctan2(-theirs[:, 1], theirs[:, 0]))
        da = (a_theirs - a_ours + 180.0) % 360.0 - 180.0
        assert da.min() > -1e-4 and da.max() < 0.17
        # its time is relative to the last packet and per laser (not per laser pair): same up to that
        dt = ours["time"] - theirs[:, 4] - (stamps[-1] - stamps[0]) * 1e-9
        assert np.abs(dt).max() < 20e-6


def test_matches_reference_decode_and_driver_timing(revs):
    rev = revs[hdl32e.RANGE_NOISE_SIGMA_M][0]
    pts = Decoder().decode(rev.packets, rev.t_first_ns)
    ref = hdl32e.packet_points(hdl32e.decode_packets(rev.packets))
    assert len(pts) == len(ref.xyz_m)
    # float32 as the driver: the 0.01 deg angle in float32 is off by <= 2.4e-7 rad (x 130 m = 3.1e-5 m)
    np.testing.assert_allclose(np.stack([pts["x"], pts["y"], pts["z"]], 1), ref.xyz_m, atol=5e-5, rtol=0)
    np.testing.assert_array_equal(pts["ring"], ref.ring)
    t_pkt = (rev.t_first_ns - rev.t_first_ns[0]) * 1e-9
    np.testing.assert_allclose(pts["time"], t_pkt[ref.packet] + ref.time_offset_us * 1e-6, atol=1e-7)
    d = np.linalg.norm(ref.xyz_m, axis=1)
    assert d.min() >= 3.0 and d.max() <= 130.0


def test_points_lie_on_the_ray_cast_surfaces(revs):
    """Noise-free returns decode to the ray caster's hit points within the 2 mm quantization (+ float32)."""
    for sigma, tol in ((0.0, 1.0e-3 + 3e-5), (hdl32e.RANGE_NOISE_SIGMA_M, None)):
        rev = revs[sigma][0]
        pts = Decoder(min_range_m=0.0, max_range_m=1e9).decode(rev.packets, rev.t_first_ns)
        r = rev.range_m.astype(np.float64)
        keep = hdl32e.distance_units(r) > 0
        hits = (r[..., None] * hdl32e.laser_directions(np.asarray(
            hdl32e.decode_packets(rev.packets).azimuth_cdeg)))[keep]  # fmt: skip
        err = np.linalg.norm(np.stack([pts["x"], pts["y"], pts["z"]], 1) - hits, axis=1)
        assert len(pts) == keep.sum()
        if tol is not None:
            assert err.max() < tol
        else:  # the encoded range is the noisy one: the decode adds no more than the quantization
            assert err.max() < 1.0e-3 + 3e-5


def test_bad_packets_are_refused(revs):
    rev = revs[0.0][0]
    dec = Decoder()
    other = rev.packets.copy()
    other[3, hdl32e.PRODUCT_ID_OFFSET] = 0x22  # a VLP-16
    with pytest.raises(InputError, match=r"packet 3 is not from an HDL-32E.*0x22"):
        dec.decode(other, rev.t_first_ns, "/lidar_red_scan")
    with pytest.raises(InputError, match="1206 bytes"):
        dec.decode(rev.packets[:, :1205], rev.t_first_ns)
    with pytest.raises(InputError, match="zero packets"):
        dec.decode(np.zeros((0, 1206), np.uint8), np.zeros(0, np.int64))
    flag = rev.packets.copy()
    flag[1, 100] = 0
    with pytest.raises(InputError, match="block flag"):
        dec.decode(flag, rev.t_first_ns)


def test_calibration_file_errors(tmp_path):
    with pytest.raises(InputError, match=r"missing\.yaml: LiDAR calibration file not found"):
        read_calibration(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("lasers: 3\n")
    with pytest.raises(InputError, match=r"bad\.yaml: not a velodyne_pointcloud calibration"):
        read_calibration(bad)
