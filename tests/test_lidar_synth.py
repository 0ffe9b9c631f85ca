"""HDL-32E synthesis: packet bytes, reference decode, ray-cast scene, `synth --lidar` bags and extrinsics."""

from __future__ import annotations

import math
from dataclasses import replace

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


# --------------------------------------------------------------------------- ray-cast scene


@pytest.fixture(scope="module")
def short_scene():
    from toolkit.ford.scenario import generate_scenario
    from toolkit.ford.scene import Scene

    scenario = generate_scenario(4.0, seed=5)
    return Scene(scenario)


def _revolutions(scene, vehicle, color, sigma_m, n=3, seed=0):
    from toolkit.ford.lidar_synth import LidarSimulator

    sim = LidarSimulator(scene, vehicle, color, np.random.default_rng(seed), sigma_m=sigma_m)
    t = scene.scenario.truth(vehicle).t_ns
    return sim, list(sim.revolutions(int(t[0]) + 500_000_000, int(t[0]) + 500_000_000 + n * 100_000_000))


def _world_points(rev):
    """Decoded returns (reference decode, no range limits) in the world frame at their firing, with hit ids."""
    f = hdl32e.decode_packets(rev.packets)
    pts = hdl32e.packet_points(f, min_range_m=0.0, max_range_m=1e9)
    # block index of each point: packet * 12 + its block (points are in packet, block, laser order)
    keep = (f.distance_m > 0).reshape(-1)
    block = np.repeat(np.arange(f.distance_m.shape[0] * 12), 32)[keep]
    dt = hdl32e.firing_offsets_us()[0][pts.laser] * 1e-6
    origin = rev.block_origin[block] + rev.block_vel[block] * dt[:, None]
    world = origin + np.einsum("nij,nj->ni", rev.block_rot[block], pts.xyz_m)
    sub = np.searchsorted(rev.sub_start, block, side="right") - 1  # the sub-batch of each block
    t_block_s = (rev.t_first_ns[block // 12] + np.rint((block % 12) * 46080) - rev.sub_t_ref_ns[sub]) * 1e-9
    return world, rev.hit.reshape(-1)[keep], t_block_s, np.linalg.norm(pts.xyz_m, axis=1), sub


def _on_surfaces(rev, world, hit, t_s, sub) -> np.ndarray:
    """Each point's distance to the surface of the primitive it hit, as posed in its block's sub-batch."""
    out = np.empty(len(hit))
    n, p = rev.n_static, rev.primitives
    for i in np.unique(sub):  # the table the ray caster saw in sub-batch i (centres at sub_t_ref_ns[i])
        prims = replace(p, center=np.concatenate([p.center[:n], rev.moving_center[i]]),
                        axes=np.concatenate([p.axes[:n], rev.moving_axes[i]]),
                        vel=np.concatenate([p.vel[:n], rev.moving_vel[i]]))  # fmt: skip
        for k in np.unique(hit[sub == i]):
            sel = (sub == i) & (hit == k)
            out[sel] = _surface_distance(prims, k, world[sel], t_s[sel])
    return out


def _surface_distance(prims, k, p, t_s):
    """Unsigned distance of world points p to primitive k's surface (centres moved to time t_s)."""
    from toolkit.ford.raycast import KIND_BOX, KIND_CYLINDER

    c = prims.center[k] + prims.vel[k] * t_s[:, None]
    d = p - c
    if prims.kind[k] == KIND_BOX:
        local = np.abs(np.einsum("ji,nj->ni", prims.axes[k], d)) - prims.half[k]
        outside = np.linalg.norm(np.maximum(local, 0.0), axis=1)
        inside = np.minimum(local.max(axis=1), 0.0)
        return np.abs(outside + inside)
    if prims.kind[k] == KIND_CYLINDER:
        radial = np.hypot(d[:, 0], d[:, 1]) - prims.half[k, 0]
        return np.maximum(np.abs(radial), np.abs(d[:, 2]) - prims.half[k, 2])
    return np.abs(np.linalg.norm(d, axis=1) - prims.half[k, 0])


def test_returns_lie_on_the_scene_surfaces(short_scene):
    for sigma, tol in ((0.0, 2.5e-3), (hdl32e.RANGE_NOISE_SIGMA_M, None)):
        _, revs = _revolutions(short_scene, 2, "red", sigma, n=2)
        residuals = []
        for rev in revs:
            world, hit, t_s, _, sub = _world_points(rev)
            ground = hit == -1
            assert ground.sum() > 5000
            g = short_scene.ground
            dz = world[ground, 2] - g.height(world[ground, 0], world[ground, 1])
            residuals.append(dz)
            objs = np.flatnonzero(hit >= 0)
            assert len(objs) > 2000
            solid = objs[rev.primitives.extra_sigma[hit[objs]] == 0.0]
            dist = _on_surfaces(rev, world[solid], hit[solid], t_s[solid], sub[solid])
            if tol is not None:
                assert np.abs(dz).max() < tol  # 2 mm range units + the 2 mm Newton tolerance (vertical)
                assert dist.max() < tol
            else:
                assert 0.012 < np.sqrt(np.mean(dist**2)) < 0.03  # noise of ~2 cm, seen along the ray
        if tol is None:
            r = np.concatenate(residuals)
            assert np.abs(r).max() < 1.0 and np.std(r) < 0.05


def test_the_lead_vehicle_is_seen_and_the_own_roof_is_masked(short_scene):
    _, revs = _revolutions(short_scene, 2, "red", hdl32e.RANGE_NOISE_SIGMA_M, n=3)
    for rev in revs:
        hit = rev.hit.reshape(-1)
        moving = hit >= rev.n_static
        owner = rev.primitives.owner[hit[moving]]
        lead = np.asarray(rev.cars.ids)[owner] == "V1"
        assert lead.sum() > 150  # the lead, 10-20 m ahead, gets hundreds of returns per revolution
        rng_m = rev.range_m.reshape(-1)
        ego = hit == -2
        assert ego.sum() > 1000  # the own vehicle's body is in view of the low lasers...
        assert rng_m[ego].max() < hdl32e.MIN_RANGE_M  # ...and closer than the 3 m minimum range: masked
        pts = hdl32e.packet_points(hdl32e.decode_packets(rev.packets))
        assert len(pts.xyz_m) == int(((rng_m >= hdl32e.MIN_RANGE_M) & (rng_m > 0)).sum())
        assert (rng_m[hit == -3] == 0).all()


def _box_distance(center, axes, half, p):
    """Unsigned distance of points p to the surfaces of boxes (one per point: centres, axes, half sizes)."""
    local = np.abs(np.einsum("nji,nj->ni", axes, p - center)) - half
    return np.abs(np.linalg.norm(np.maximum(local, 0.0), axis=1) + np.minimum(local.max(axis=1), 0.0))


def test_a_turning_lead_is_cast_at_each_firing_s_truth_pose():
    """Seed 1 turns at ~21 deg/s at 41.8 s: every return on the lead lies on its truth box at the return's own
    firing time (noise-free: within the 2 mm range units' rounding and the lead's turn during its own ~2 ms sweep),
    where the lead posed once at the revolution's start and moved on at its velocity (heading frozen), as before
    the sub-batches, is 3 cm off at its far corners."""
    from toolkit.ford.lidar_synth import LidarSimulator
    from toolkit.ford.scenario import generate_scenario
    from toolkit.ford.scene import Scene, car_primitives

    scene = Scene(generate_scenario(44.0, seed=1))
    sim = LidarSimulator(scene, 2, "red", np.random.default_rng(1), sigma_m=0.0)
    t0 = int(scene.scenario.t0_gps_ns)
    rate = np.degrees(np.abs(scene.scenario.truth(1).w_body[:, 2]))
    t_turn = int(scene.scenario.truth(1).t_ns[np.argmax(rate)])
    assert rate.max() > 18.0 and t_turn - t0 > 40_000_000_000
    revs = list(sim.revolutions(t_turn - 100_000_000, t_turn + 200_000_000))
    assert len(revs) >= 2
    err_now, err_frozen = [], []
    for rev in revs:
        world, hit, _, _, _ = _world_points(rev)
        n_cars = len(rev.cars)
        local = hit - rev.n_static
        on = hit >= rev.n_static
        on[on] = np.asarray(rev.cars.ids)[rev.primitives.owner[hit[on]]] == "V1"
        f = hdl32e.decode_packets(rev.packets)
        laser = np.tile(np.arange(32), f.distance_m.size // 32)[(f.distance_m > 0).reshape(-1)]
        block = np.repeat(np.arange(f.distance_m.shape[0] * 12), 32)[(f.distance_m > 0).reshape(-1)]
        t_fire = (
            rev.t_first_ns[block // 12] + np.rint((block % 12) * 46080) + hdl32e.firing_offsets_us()[0][laser] * 1e3
        )
        idx = np.flatnonzero(on)
        assert len(idx) > 50  # the lead ~22 m ahead
        # the truth box of each return, at its firing time: the lower body or the cabin, as the hit says
        truth = [car_primitives(scene.vehicle_car(1, int(t_fire[i])), np.zeros(1, np.int64)) for i in idx]
        which = local[idx] // n_cars  # car_primitives lists every car's lower body, then every cabin
        c = np.array([p.center[w] for p, w in zip(truth, which, strict=True)])
        a = np.array([p.axes[w] for p, w in zip(truth, which, strict=True)])
        h = np.array([p.half[w] for p, w in zip(truth, which, strict=True)])
        err_now.append(_box_distance(c, a, h, world[idx]))
        # the revolution-start pose moved on linearly, as the ray caster cast it before the sub-batches
        p0 = rev.primitives
        k = hit[idx]
        dt_s = (t_fire[idx] - rev.t_ref_ns) * 1e-9
        err_frozen.append(_box_distance(p0.center[k] + p0.vel[k] * dt_s[:, None], p0.axes[k], p0.half[k], world[idx]))
    now, frozen = np.concatenate(err_now), np.concatenate(err_frozen)
    assert len(now) > 150
    assert now.max() < 3.5e-3  # the 2 mm range unit's rounding, the lead's turn during its own sweep (~2 ms)
    assert frozen.max() > 2.0e-2  # posed at the revolution's start, heading frozen: centimetres off the truth


# --------------------------------------------------------------------------- synth --lidar bags

PUBLISHED_MD5 = {
    "velodyne_msgs/msg/VelodyneScan": "50804fc9533a0e579e6322c04ae70566",
    "visualization_msgs/msg/MarkerArray": "d155b9ce5188fbaf89745847fd5882d7",
}


@pytest.fixture(scope="module")
def lidar_bags(tmp_path_factory):
    from toolkit.ford.synth import write_ford_bags

    out = tmp_path_factory.mktemp("lidar")
    plain = tmp_path_factory.mktemp("plain")
    return write_ford_bags(out, duration_s=2.0, seed=3, lidar=("red",)), write_ford_bags(plain, duration_s=2.0, seed=3)


def _read(path, topic):
    from rosbags.highlevel import AnyReader

    from toolkit.ros.typestores import ros1_typestore

    with AnyReader([path], default_typestore=ros1_typestore()) as r:
        conns = {c.topic: c for c in r.connections}
        msgs = [(t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages(connections=[conns[topic]])]
        return conns, msgs, [raw for _, _, raw in r.messages(connections=[conns[topic]])]


def test_synth_lidar_bag_types_md5s_and_scans(lidar_bags):
    res, plain = lidar_bags
    for v in (1, 2):
        conns, scans, _ = _read(res.bags[v], "/lidar_red_scan")
        c = conns["/lidar_red_scan"]
        assert (c.msgtype, c.digest) == ("velodyne_msgs/msg/VelodyneScan", PUBLISHED_MD5[c.msgtype])
        o = conns["/ground_truth/objects"]
        assert o.digest == PUBLISHED_MD5[o.msgtype] and o.msgcount >= 19
        assert 17 <= len(scans) <= 20 and res.lidar_scans[v]["/lidar_red_scan"] == len(scans)  # ~10 Hz
        for k, (t_rec, m) in enumerate(scans):
            assert m.header.seq == k and m.header.frame_id == "lidar_red"
            assert len(m.packets) in (180, 181)
            stamps = np.array([p.stamp.sec * 10**9 + p.stamp.nanosec for p in m.packets])
            assert np.all(np.diff(stamps) == 552_960)
            assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == stamps[-1] < t_rec
            f = hdl32e.decode_packets(np.stack([p.data for p in m.packets]))
            az = f.azimuth_cdeg[:, 0].astype(int)
            assert np.count_nonzero(np.diff(az) < 0) == 0  # one revolution: no wrap inside a scan
            # the packet timestamp is the GPS time of the first firing: host stamp - the host clock offset
            gps_us = (stamps - res.host_minus_gps_ns[v]) // 1000 % 3_600_000_000
            np.testing.assert_array_equal(f.timestamp_us, gps_us)
        # the Ford topics are exactly those of the same scenario without LiDAR
        _, _, raw_l = _read(res.bags[v], "/pose_ground_truth")
        _, _, raw_p = _read(plain.bags[v], "/pose_ground_truth")
        assert raw_l == raw_p


def test_ground_truth_objects_name_the_lead_with_its_box(lidar_bags):
    res, _ = lidar_bags
    _, msgs, _ = _read(res.bags[2], "/ground_truth/objects")
    truth = res.scenario.truth(1)
    for _, m in msgs[::5]:
        lead = [k for k in m.markers if k.text == "V1"]
        assert len(lead) == 1 and lead[0].ns == "lead" and lead[0].id == 1 and lead[0].header.frame_id == "map"
        assert (lead[0].scale.x, lead[0].scale.y, lead[0].scale.z) == (4.87, 1.85, 1.48)
        t_gps = m.markers[0].header.stamp.sec * 10**9 + m.markers[0].header.stamp.nanosec - res.host_minus_gps_ns[2]
        i = np.searchsorted(truth.t_ns, t_gps)
        # the box centre is 1.435 m ahead of the rear axle and 0.44 m above the body origin
        from toolkit.geometry import quat_rotate

        expect = truth.p_ned[i] + quat_rotate(truth.q_ned[i], np.array([1.435, 0.0, 0.30 - 0.74]))
        got = np.array([lead[0].pose.position.x, lead[0].pose.position.y, lead[0].pose.position.z])
        np.testing.assert_allclose(got, expect, atol=1e-6)
        assert all(k.ns in ("lead", "oncoming", "parked") for k in m.markers)


def test_synth_writes_calibration_and_extrinsics_files(lidar_bags):
    res, _ = lidar_bags
    names = sorted(p.name for p in res.lidar_files)
    assert names == ["calibration_hdl32e.yaml", "extrinsics_lidar_red.yaml"]
    ext = yaml.safe_load((res.bags[1].parent / "extrinsics_lidar_red.yaml").read_text())
    assert ext["header"]["frame_id"] == "body" and ext["child_frame_id"] == "lidar_red"
    q = ext["transform"]["rotation"]
    assert abs(math.sqrt(sum(q[k] ** 2 for k in "xyzw")) - 1.0) < 1e-12


def test_cli_lidar_option_errors(tmp_path):
    from typer.testing import CliRunner

    from toolkit.cli import app

    r = CliRunner().invoke(app, ["synth", str(tmp_path / "o"), "--duration", "1", "--lidar", "red,purple"])
    assert r.exit_code == 2 and "unknown sensor 'purple'" in r.output
    assert not (tmp_path / "o").exists() or not list((tmp_path / "o").iterdir())


def test_ranges_agree_with_open3d_embree_on_the_same_rays(short_scene):
    """An independent ray caster (Open3D's RaycastingScene, Embree) on the same rays and the scene as triangles."""
    try:
        import open3d as o3d  # the optional `bench` extra; its import also needs the system's libusb-1.0
    except (ImportError, OSError) as err:
        pytest.skip(f"open3d unavailable ({err}); pip install -e '.[bench]'")
    from toolkit.ford.lidar_synth import LidarSimulator
    from toolkit.ford.raycast import KIND_BOX
    from toolkit.ford.scene_mesh import revolution_mesh, revolution_rays

    sim = LidarSimulator(short_scene, 2, "red", np.random.default_rng(0))
    t0 = int(short_scene.scenario.t0_gps_ns)
    rev = sim.revolution(*sim.revolution_bounds(t0 + 500_000_000, t0 + 800_000_000)[0], ideal=True)
    v, f = revolution_mesh(rev, short_scene.ground)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
    t_peer = scene.cast_rays(o3d.core.Tensor(revolution_rays(rev)), nthreads=1)["t_hit"].numpy()
    hit, r = rev.hit.reshape(-1), rev.range_m.reshape(-1)
    exact = (hit == -1) | ((hit >= 0) & (rev.primitives.kind[np.maximum(hit, 0)] == KIND_BOX))
    diff = np.abs(t_peer[exact] - r[exact])
    assert exact.sum() > 30000
    assert np.median(diff) < 1e-4 and np.quantile(diff, 0.99) < 0.02 and (diff > 0.05).mean() < 0.002
    # where we see nothing, Embree sees nothing within range either, but for a few far grazing ground rays
    assert ((hit == -3) & (t_peer < hdl32e.MAX_RANGE_M)).sum() < 0.002 * len(hit)


def test_scan_encoder_matches_the_ros_codec():
    """The fast VelodyneScan encoder (one numpy record per packet) writes what toolkit.ros.columns.encode writes."""
    from toolkit.ford.lidar_msgs import SCAN_MSGTYPE, encode_scan
    from toolkit.ros.columns import encode

    rng = np.random.default_rng(2)
    counts = np.array([181, 180])
    packets = rng.integers(0, 256, size=(counts.sum(), 1206), dtype=np.uint8)
    stamps = 1_500_000_000 * 10**9 + np.arange(counts.sum(), dtype=np.int64) * 552_960
    last = stamps[np.cumsum(counts) - 1]
    cols = {
        "header.seq": np.array([7, 8], np.uint32),
        "header.stamp.sec": (last // 10**9).astype(np.int32),
        "header.stamp.nanosec": (last % 10**9).astype(np.uint32),
        "header.frame_id": np.array([b"lidar_blue"] * 2),
        "packets#n": counts.astype(np.int64),
        "packets[].stamp.sec": (stamps // 10**9).astype(np.int32),
        "packets[].stamp.nanosec": (stamps % 10**9).astype(np.uint32),
        "packets[].data": packets,
    }
    ref = encode(cols, SCAN_MSGTYPE, "ros1")
    assert encode_scan(7, "lidar_blue", stamps[:181], packets[:181]) == ref.message(0)
    assert encode_scan(8, "lidar_blue", stamps[181:], packets[181:]) == ref.message(1)


def test_moving_cars_re_posed_by_id_match_the_scene_at_each_time():
    """Scene.moving_cars_at (vectorized over times) poses each car as Scene.moving_cars does at that time."""
    from toolkit.ford.scenario import generate_scenario
    from toolkit.ford.scene import Scene

    scene = Scene(generate_scenario(30.0, seed=2), distractors=3.0)
    tr = scene.scenario.truth(2)
    t_ns = np.array([int(tr.t_ns[0]) + 20_000_000_000, int(tr.t_ns[0]) + 20_012_345_678], np.int64)
    xy = tr.p_ned[4000, :2]
    cars = scene.moving_cars(2, int(t_ns[0]), xy, 140.0)
    assert len(cars) >= 3 and cars.ids[0] == "V1"
    many = scene.moving_cars_at(2, t_ns, cars)
    assert len(many) == 2 * len(cars)
    for i, t in enumerate(t_ns):
        one = scene.moving_cars(2, int(t), xy, 1e9)
        j = [list(one.ids).index(c) for c in cars.ids]
        rows = i * len(cars) + np.arange(len(cars))
        np.testing.assert_allclose(many.bottom[rows], one.bottom[j], atol=1e-9)
        np.testing.assert_allclose(many.rot[rows], one.rot[j], atol=1e-12)
        np.testing.assert_allclose(many.vel[rows], one.vel[j], atol=1e-9)
    moved = np.linalg.norm(many.bottom[len(cars) :] - many.bottom[: len(cars)], axis=1)
    assert (moved > 0.05).all()  # 12 ms at 8-14 m/s
