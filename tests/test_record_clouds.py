"""The follower's LiDAR point clouds in the .rrd: read from a real MCAP (PointCloud2 + /tf_static written with the
toolkit's MCAP writer and rosbags' serializer), moved into the body frame as ROS tf would (a hand-computed point),
every n-th revolution of the window, logged columnar and read back with rerun.chunk.RrdReader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bagfactory import rewrite_mcap
from test_record_rrd import sample_result

from toolkit import geometry as geo
from toolkit.errors import InputError
from toolkit.fuse.clouds import load_follower_clouds
from toolkit.io.mcap_writer import McapWriter
from toolkit.io.rrd_read import read_entity, summarize_rrd
from toolkit.model import PointCloudSeries
from toolkit.perceive.revolutions import POINTCLOUD2, TFMESSAGE, cloud_points
from toolkit.record import rrd_paths as paths
from toolkit.record.rrd import RAMP, RrdOptions, cloud_colors, ramp_colors, write_rrd
from toolkit.ros.typestores import ros2_typestore

T0_NS = 1_500_000_000_000_000_000
REV_NS = 100_000_000  # 600 rpm
# body <- lidar_red: 1.2 m forward, 1.9 m up, turned 90 deg left about z (tf: p_body = R p_lidar + t)
T_BS = np.array([1.2, 0.0, 1.9])
Q_BS = geo.quat_from_yaw(np.array([np.pi / 2]))[0]


def _types():
    store = ros2_typestore()
    return store, store.types


def _cloud_msg(t_ns: int, xyz: np.ndarray, intensity: np.ndarray, frame: str = "lidar_red", dense: bool = True):
    """A PointCloud2 laid out as velodyne_pointcloud's (x, y, z, intensity float32, ring uint16, time float32)."""
    _store, T = _types()
    pf = T["sensor_msgs/msg/PointField"]
    fields = [pf("x", 0, 7, 1), pf("y", 4, 7, 1), pf("z", 8, 7, 1), pf("intensity", 12, 7, 1)]
    fields += [pf("ring", 16, 4, 1), pf("time", 18, 7, 1)]
    dt = np.dtype(
        {"names": ["x", "y", "z", "intensity", "ring", "time"], "formats": ["<f4"] * 4 + ["<u2", "<f4"],
         "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22}
    )  # fmt: skip
    rec = np.zeros(len(xyz), dt)
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["intensity"] = intensity
    rec["ring"] = np.arange(len(xyz)) % 32
    header = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](t_ns // 10**9, t_ns % 10**9), frame)
    return T[POINTCLOUD2](header, 1, len(xyz), fields, False, 22, 22 * len(xyz), rec.view(np.uint8).copy(), dense)


def _tf_static():
    _store, T = _types()
    tr = T["geometry_msgs/msg/Transform"](
        T["geometry_msgs/msg/Vector3"](*T_BS), T["geometry_msgs/msg/Quaternion"](*Q_BS)
    )
    header = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](0, 0), "base_link")
    return T[TFMESSAGE]([T["geometry_msgs/msg/TransformStamped"](header, "lidar_red", tr)])


def _revolution(k: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(k)
    n = 50 + 10 * k
    return rng.uniform(-20.0, 20.0, (n, 3)).astype(np.float32), rng.uniform(0, 100, n).astype(np.float32)


@pytest.fixture(scope="module")
def lidar_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("clouds") / "lidar.mcap"
    with McapWriter(path) as w:
        w.write("/tf_static", TFMESSAGE, T0_NS, _tf_static())
        for k in range(10):
            xyz, inten = _revolution(k)
            t = T0_NS + k * REV_NS
            w.write("/v2/lidar_red_points", POINTCLOUD2, t, _cloud_msg(t, xyz, inten))
            w.write("/v1/lidar_red_points", POINTCLOUD2, t, _cloud_msg(t, xyz[:5], inten[:5]))  # the leader's
    return path


def test_extrinsics_are_applied_as_tf_would(lidar_mcap: Path) -> None:
    clouds = load_follower_clouds(lidar_mcap, 2, T0_NS, T0_NS + 10 * REV_NS, every_n=1)
    assert list(clouds) == ["lidar_red"]
    c = clouds["lidar_red"]
    xyz0, _ = _revolution(0)
    # hand-computed: a 90 deg left turn maps lidar (x, y, z) to body (-y, x, z), then + (1.2, 0, 1.9)
    expected = np.column_stack([-xyz0[:, 1] + 1.2, xyz0[:, 0], xyz0[:, 2] + 1.9])
    np.testing.assert_allclose(c.xyz_m[: c.counts[0]], expected, atol=2e-5)
    assert c.xyz_m.dtype == np.float32


def test_every_nth_revolution_of_the_window(lidar_mcap: Path) -> None:
    c = load_follower_clouds(lidar_mcap, 2, T0_NS + 1, T0_NS + 8 * REV_NS, every_n=3)["lidar_red"]
    np.testing.assert_array_equal(c.t_ns, T0_NS + np.array([3, 6]) * REV_NS)  # 0 is before the window, 9 after
    np.testing.assert_array_equal(c.counts, [80, 110])
    inten = np.concatenate([_revolution(3)[1], _revolution(6)[1]])
    np.testing.assert_array_equal(c.intensity, inten)
    assert load_follower_clouds(lidar_mcap, 3, T0_NS, T0_NS + 10 * REV_NS, 1) == {}  # no such vehicle's clouds


def test_a_cloud_without_its_extrinsics_names_the_frame(tmp_path: Path) -> None:
    path = tmp_path / "no_tf.mcap"
    xyz, inten = _revolution(0)
    with McapWriter(path) as w:
        w.write("/v2/lidar_blue_points", POINTCLOUD2, T0_NS, _cloud_msg(T0_NS, xyz, inten, frame="lidar_blue"))
    with pytest.raises(InputError, match="no /tf_static transform to the LiDAR frame 'lidar_blue'"):
        load_follower_clouds(path, 2, T0_NS, T0_NS + REV_NS, 1)


def test_holes_of_a_non_dense_cloud_are_dropped() -> None:
    xyz = np.array([[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan], [4.0, 5.0, 6.0]], np.float32)
    got, inten, _t = cloud_points(_cloud_msg(T0_NS, xyz, np.array([7.0, 8.0, 9.0], np.float32), dense=False))
    np.testing.assert_array_equal(got, xyz[[0, 2]])
    np.testing.assert_array_equal(inten, [7.0, 9.0])


def test_ramp_colours_span_the_range() -> None:
    c = ramp_colors(np.array([-5.0, 0.0, 0.5, 1.0, 9.0]), 0.0, 1.0)
    np.testing.assert_array_equal(c[0], RAMP[0]) and np.testing.assert_array_equal(c[1], RAMP[0])
    np.testing.assert_array_equal(c[3], RAMP[-1]) and np.testing.assert_array_equal(c[4], RAMP[-1])
    np.testing.assert_array_equal(c[2], np.round((RAMP[2] + RAMP[3]) / 2))  # halfway: between knots 2 and 3


def test_clouds_are_placed_where_the_follower_saw_them(tmp_path: Path) -> None:
    result = sample_result(duration_s=4.0)
    truth = result.streams["follower/ground_truth"]
    rng = np.random.default_rng(1)
    counts = np.array([300, 0, 520, 410])
    xyz = rng.normal(0.0, 10.0, (counts.sum(), 3)).astype(np.float32)
    cloud = PointCloudSeries(
        "lidar_red", truth.t_ns[[0, 200, 400, 600]], counts, xyz, rng.uniform(0, 100, counts.sum()).astype(np.float32)
    )
    result.clouds = {"lidar_red": cloud}
    out = tmp_path / "run.rrd"
    write_rrd(out, result, options=RrdOptions(cloud_color="intensity"))
    entity = paths.cloud_entity("lidar_red")
    assert entity.startswith(paths.cloud_frame_entity("lidar_red") + "/")
    data = read_entity(out, entity)
    # each revolution placed at the follower's pose at its stamp (these stamps are pose stamps: exact poses)
    frame = read_entity(out, paths.cloud_frame_entity("lidar_red"))
    np.testing.assert_array_equal(frame.t, cloud.t_ns)
    placed = frame.components["Transform3D:translation"].values.astype(np.float64)
    np.testing.assert_allclose(placed, truth.p[[0, 200, 400, 600]] - result.origin_enu_m, atol=1e-3)
    q = frame.components["Transform3D:quaternion"].values.astype(np.float64)
    np.testing.assert_allclose(np.abs(np.sum(q * truth.q[[0, 200, 400, 600]], axis=1)), 1.0, atol=1e-6)
    np.testing.assert_array_equal(data.t, cloud.t_ns)
    np.testing.assert_array_equal(data.components["Points3D:positions"].lengths, counts)
    np.testing.assert_array_equal(data.components["Points3D:positions"].values, xyz)
    colors = data.components["Points3D:colors"].values.astype(np.uint32)  # packed RGBA
    rgb = np.column_stack([(colors >> 24) & 255, (colors >> 16) & 255, (colors >> 8) & 255]).astype(np.uint8)
    np.testing.assert_array_equal(rgb, cloud_colors(cloud, "intensity"))
    assert summarize_rrd(out)[f"/{entity}"] == 4


# --------------------------------------------------------------------------- raw packets of a synthetic Ford bag


@pytest.fixture(scope="module")
def lidar_input(tmp_path_factory: pytest.TempPathFactory):
    """A 3 s two-vehicle scenario with the red roof LiDAR, prepared as `toolkit fuse BAGS` prepares it."""
    import os
    from dataclasses import replace

    from toolkit.config import FuseConfig
    from toolkit.ford.synth import write_ford_bags
    from toolkit.fuse import prepare_input, run_fuse

    d = tmp_path_factory.mktemp("lidar_bags")
    res = write_ford_bags(d / "bags", duration_s=3.0, seed=4, lidar=("red",))
    old = os.environ.get("TOOLKIT_CACHE_DIR")
    os.environ["TOOLKIT_CACHE_DIR"] = str(d / "cache")
    try:
        cfg = FuseConfig()  # the vehicles start from standing: nothing to align in 3 s
        cfg = replace(cfg, evaluate=replace(cfg.evaluate, align="none", relative=False))
        inp = prepare_input(sorted(res.bags.values()), cfg)
        return res, inp, run_fuse(inp, cfg), cfg
    finally:
        if old is None:
            os.environ.pop("TOOLKIT_CACHE_DIR")
        else:
            os.environ["TOOLKIT_CACHE_DIR"] = old


def test_raw_scans_decode_into_the_body_frame(lidar_input) -> None:
    from dataclasses import replace

    from toolkit.fuse import add_follower_clouds
    from toolkit.lidar import hdl32e

    res, inp, result, cfg = lidar_input
    add_follower_clouds(result, inp, cfg)
    c = result.clouds["lidar_red"]
    every = cfg.record.lidar_every_n
    scans = res.lidar_scans[2]["/lidar_red_scan"]
    assert len(c.t_ns) in (scans // every, scans // every + 1)  # every n-th revolution of the window
    assert np.all(np.diff(c.t_ns) > (every - 1) * 95_000_000)  # ~n revolutions apart at 600 rpm
    assert np.all(c.counts > 20_000)  # an HDL-32E revolution in a street: tens of thousands of returns
    # the road: in FLU body coordinates (origin at the rear axle, 0.30 m above the road) it lies at z = -0.30; a
    # wrong FRD -> FLU turn of the extrinsics would put it above the car
    near = np.hypot(c.xyz_m[:, 0], c.xyz_m[:, 1])
    ground = c.xyz_m[(near > 5.0) & (near < 9.0), 2]
    assert abs(np.median(ground) + 0.30) < 0.08
    dist = np.linalg.norm(c.xyz_m - np.array([1.45, 0.55, 1.55]), axis=1)  # from the red sensor (FLU)
    assert dist.min() >= hdl32e.MIN_RANGE_M - 0.05  # the driver's range limits hold
    off = replace(cfg, record=replace(cfg.record, lidar=False))
    result.clouds = {}
    add_follower_clouds(result, inp, off)
    assert result.clouds == {}


def test_clouds_without_extrinsics_name_the_sensor(lidar_input, tmp_path: Path) -> None:
    """convert writes /tf_static from the extrinsics files; an MCAP without it, and no extrinsics file beside
    it, is refused with the sensor and the file it would need named."""
    _res, inp, result, _cfg = lidar_input
    truth = result.streams["follower/ground_truth"]
    bare = tmp_path / "no_tf_static.mcap"
    rewrite_mcap(Path(inp.mcap), bare, keep=lambda t: not t.endswith("/tf_static"))
    with pytest.raises(
        InputError, match=r"no /tf_static transform to the LiDAR frame 'v2/lidar_red'.*extrinsics_lidar_red"
    ):
        load_follower_clouds(bare, 2, int(truth.t_ns[0]), int(truth.t_ns[-1]), 10, calibration_dir=tmp_path)
