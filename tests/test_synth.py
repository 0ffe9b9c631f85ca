"""`toolkit synth`: Ford-format bags read back with rosbags; values, timing and physics checked."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from toolkit.errors import ConfigError, OutputExistsError, ToolkitError
from toolkit.ford import schema
from toolkit.ford.scenario import PERIOD_NS, generate_scenario
from toolkit.ford.sensors import GRAVITY_MPS2, ar1_filter, gauss_markov, simulate_sensors, specific_force
from toolkit.ford.synth import DEFAULT_SEED, simulate, write_ford_bags
from toolkit.geometry import (
    geodetic_to_enu,
    quat_angle,
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
    wrap_angle,
)
from toolkit.io.bag1_write import RawTopic, write_bag
from toolkit.ros.typestores import ros1_typestore

DURATION_S = 20.0
SEED = 3

# The MD5s that `rosbag info` prints for the real Ford logs (noetic message definitions).
FORD_MD5 = {
    "geometry_msgs/msg/PoseStamped": "d3812c3cbc69362b77dc0b19b345f8f5",
    "geometry_msgs/msg/Vector3Stamped": "7b324c7325e683bf02a9b14b01090ec7",
    "sensor_msgs/msg/Imu": "6a62c6daae103f4ff57a132d6f95cec2",
    "sensor_msgs/msg/NavSatFix": "2d3a8cd499b9b4a0249fb98fd05cfa48",
    "sensor_msgs/msg/TimeReference": "fded64a0265108ba86c3d38fb11c0c16",
    "tf2_msgs/msg/TFMessage": "94810edda583a504dfda3829e70d7eec",
}


def _stamp_ns(t) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def _read_bag(path: Path) -> dict[str, list[tuple[int, object]]]:
    """Every message of a bag, deserialized with rosbags: topic -> [(record time, message)]."""
    from rosbags.rosbag1 import Reader

    store = ros1_typestore()
    out: dict[str, list[tuple[int, object]]] = {}
    with Reader(path) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, store.deserialize_ros1(raw, conn.msgtype)))
    return out


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    result = write_ford_bags(out, duration_s=DURATION_S, seed=SEED)
    msgs = {v: _read_bag(p) for v, p in result.bags.items()}
    return result, msgs


# --------------------------------------------------------------------------- format


def test_file_names_topics_types_md5(synth):
    from rosbags.rosbag1 import Reader

    result, _ = synth
    assert result.bags[1].name == "2017-07-24-V1-Log1.bag"
    assert result.bags[2].name == "2017-07-24-V2-Log1.bag"
    assert schema.parse_log_name(result.bags[2]).vehicle == 2
    store = ros1_typestore()
    for path in result.bags.values():
        with Reader(path) as reader:
            conns = {c.topic: c for c in reader.connections}
            assert set(conns) == {t.topic for t in schema.TOPICS}
            for spec in schema.TOPICS:
                c = conns[spec.topic]
                assert c.msgtype == spec.msgtype
                assert c.digest == FORD_MD5[spec.msgtype]
                assert c.msgdef.data == store.generate_msgdef(spec.msgtype)[0]
                # about 10 % dropped (8 % of the intervals, as on the real V2), never more than the nominal count
                nominal = spec.rate_hz * DURATION_S
                assert 0.8 * nominal <= c.msgcount <= 0.97 * nominal, (spec.topic, c.msgcount)
            counts = {t: c.msgcount for t, c in conns.items()}
            assert counts["/tf"] == counts["/pose_ground_truth"]
            assert counts["/velocity_raw"] == counts["/pose_raw"]
            assert counts["/imu"] == counts["/gps"] == counts["/gps_time"]
            assert counts["/pose_raw"] != counts["/pose_ground_truth"]  # independent drop patterns
            assert reader.chunk_infos and len(reader.chunk_infos) > 3


def test_anyreader_reads_both_bags(synth):
    from rosbags.highlevel import AnyReader

    result, msgs = synth
    with AnyReader(list(result.bags.values()), default_typestore=ros1_typestore()) as reader:
        assert reader.message_count == sum(len(v) for m in msgs.values() for v in m.values())
        seen = {}
        for conn, t, raw in reader.messages():
            if conn.topic not in seen:
                seen[conn.topic] = reader.deserialize(raw, conn.msgtype)
            assert t > 0
        assert set(seen) == {t.topic for t in schema.TOPICS}
        assert seen["/imu"].header.frame_id == "imu"


def test_frame_ids_and_fixed_fields(synth):
    _, msgs = synth
    for m in msgs.values():
        for topic in ("/pose_ground_truth", "/pose_raw", "/pose_localized"):
            assert {x.header.frame_id for _, x in m[topic]} == {"map"}
        tfs = [x for _, x in m["/tf"]]
        assert {len(x.transforms) for x in tfs} == {1}
        assert {x.transforms[0].header.frame_id for x in tfs} == {"map"}
        assert {x.transforms[0].child_frame_id for x in tfs} == {"body"}
        assert {x.header.frame_id for _, x in m["/velocity_raw"]} == {"body"}
        assert {x.header.frame_id for _, x in m["/gps"]} == {"gps"}
        assert {x.source for _, x in m["/gps_time"]} == {"gps"}
        gps = m["/gps"][0][1]
        assert gps.position_covariance_type == 2 and gps.status.status == 2
        imu = m["/imu"][0][1]
        assert imu.linear_acceleration_covariance[0] > 0 and imu.orientation_covariance[1] == 0


# --------------------------------------------------------------------------- values


def test_read_back_values_equal_truth_and_sensor_arrays(synth):
    result, msgs = synth
    sc = result.scenario
    for v in (1, 2):
        m, s, truth = msgs[v], result.sensors[v], sc.truth(v)
        gt = m["/pose_ground_truth"]
        seq = np.array([x.header.seq for _, x in gt])
        p = np.array([[x.pose.position.x, x.pose.position.y, x.pose.position.z] for _, x in gt])
        q = np.array(
            [[x.pose.orientation.x, x.pose.orientation.y, x.pose.orientation.z, x.pose.orientation.w] for _, x in gt]
        )
        np.testing.assert_array_equal(p, truth.p_ned[seq])
        np.testing.assert_array_equal(q, truth.q_ned[seq])
        stamps = np.array([_stamp_ns(x.header.stamp) for _, x in gt])
        np.testing.assert_array_equal(stamps, s.ground_truth.timing.stamp_ns)
        np.testing.assert_array_equal([t for t, _ in gt], s.ground_truth.timing.record_ns)
        tf = m["/tf"]
        t_tf = np.array(
            [[x.transforms[0].transform.translation.x, x.transforms[0].transform.translation.z] for _, x in tf]
        )
        seq_tf = np.array([x.transforms[0].header.seq for _, x in tf])
        np.testing.assert_array_equal(t_tf, truth.p_ned[seq_tf][:, [0, 2]])
        for topic, stream in (("/pose_raw", s.raw), ("/pose_localized", s.localized)):
            msgs_t = m[topic]
            np.testing.assert_array_equal(
                [[x.pose.position.x, x.pose.position.z] for _, x in msgs_t], stream.p_ned[:, [0, 2]]
            )
            np.testing.assert_array_equal(
                [[x.pose.orientation.z, x.pose.orientation.w] for _, x in msgs_t], stream.q_ned[:, 2:]
            )
            np.testing.assert_array_equal([x.header.seq for _, x in msgs_t], stream.timing.seq)
            np.testing.assert_array_equal([t for t, _ in msgs_t], stream.timing.record_ns)
        vel = m["/velocity_raw"]
        np.testing.assert_array_equal([[x.vector.x, x.vector.y, x.vector.z] for _, x in vel], s.velocity.v)
        imu = m["/imu"]
        f = np.array([[x.linear_acceleration.x, x.linear_acceleration.y, x.linear_acceleration.z] for _, x in imu])
        w = np.array([[x.angular_velocity.x, x.angular_velocity.y, x.angular_velocity.z] for _, x in imu])
        np.testing.assert_array_equal(f, s.imu.f_frd)
        np.testing.assert_array_equal(w, s.imu.w_frd)
        np.testing.assert_array_equal([x.orientation.x for _, x in imu], s.imu.q_ned[:, 0])
        np.testing.assert_array_equal(imu[0][1].angular_velocity_covariance, s.imu.w_cov)
        gps = m["/gps"]
        np.testing.assert_array_equal([x.latitude for _, x in gps], s.gps.lat_deg)
        np.testing.assert_array_equal([x.altitude for _, x in gps], s.gps.alt_m)
        np.testing.assert_array_equal([x.longitude for _, x in gps], s.gps.lon_deg)
        ref = np.array([_stamp_ns(x.time_ref) for _, x in m["/gps_time"]])
        np.testing.assert_array_equal(ref, s.gps_time.t_gps_ns)
        # ground truth values also equal a fresh evaluation of the scenario at those GPS times
        fresh = sc.sample(v, truth.t_ns[seq])
        np.testing.assert_allclose(fresh.p_ned, p, atol=1e-9)


def test_timing_jitter_drops_latency(synth):
    result, msgs = synth
    for v in (1, 2):
        off = result.host_minus_gps_ns[v]
        m = msgs[v]
        gt = m["/pose_ground_truth"]
        seq = np.array([x.header.seq for _, x in gt], dtype=np.int64)
        stamp = np.array([_stamp_ns(x.header.stamp) for _, x in gt])
        record = np.array([t for t, _ in gt])
        t_gps = result.scenario.t0_gps_ns + seq * PERIOD_NS
        jitter = stamp - off - t_gps
        assert 5_000 < jitter.std() < 100_000  # tens of microseconds
        dt = np.diff(stamp)
        assert abs(np.median(dt) - 5_000_000) < 50_000
        missing = np.diff(seq) - 1
        assert 0.04 < missing.sum() / seq[-1] < 0.18  # about a tenth of the messages dropped ...
        assert 0.05 < np.mean(dt > 7_500_000) < 0.11  # ... in gaps: 7.8 % of the real V2's intervals are > 7.5 ms
        assert 0 < (record - stamp).min() and (record - stamp).max() < 20_000_000
        loc = m["/pose_localized"]
        loc_latency = np.array([t - _stamp_ns(x.header.stamp) for t, x in loc])
        assert 30_000_000 <= loc_latency.min() and loc_latency.max() < 120_000_000  # map matching takes time
        assert np.all(np.diff(record) >= 0)  # one FIFO queue per topic
        lat_imu = np.array([t for t, _ in m["/imu"]]) - np.array([_stamp_ns(x.header.stamp) for _, x in m["/imu"]])
        assert 200_000 < np.median(lat_imu) < 2_000_000
        imu_dt = np.median(np.diff([_stamp_ns(x.header.stamp) for _, x in m["/imu"]]))
        assert abs(imu_dt - 1e9 / 180) < 50_000


def test_gps_time_gives_host_clock_offset(synth):
    result, msgs = synth
    offs = result.host_minus_gps_ns
    assert all(300_000_000 <= abs(o) <= 2_500_000_000 for o in offs.values())
    assert abs(offs[1] - offs[2]) > 250_000_000
    for v in (1, 2):
        gt = msgs[v]["/gps_time"]
        d = np.array([_stamp_ns(x.header.stamp) - _stamp_ns(x.time_ref) for _, x in gt])
        assert abs(np.median(d) - offs[v]) < 20_000
        assert (np.abs(d - offs[v]) > 1_000_000).sum() < 0.01 * len(d)  # rare outliers only


def test_follower_behind_on_gps_timeline(synth):
    """Synchronize the two bags through /gps_time alone; the follower is 10-40 m behind the lead."""
    _, msgs = synth

    def track(m):
        off = np.median([_stamp_ns(x.header.stamp) - _stamp_ns(x.time_ref) for _, x in m["/gps_time"]])
        gt = m["/pose_ground_truth"]
        t = np.array([_stamp_ns(x.header.stamp) for _, x in gt]) - off
        p = np.array([[x.pose.position.x, x.pose.position.y, x.pose.position.z] for _, x in gt])
        q = np.array(
            [[x.pose.orientation.x, x.pose.orientation.y, x.pose.orientation.z, x.pose.orientation.w] for _, x in gt]
        )
        return t, p, q

    t1, p1, _ = track(msgs[1])
    t2, p2, q2 = track(msgs[2])
    both = (t2 >= t1[0]) & (t2 <= t1[-1])  # the two recordings start and stop at slightly different times
    assert both.mean() > 0.95
    t2, p2, q2 = t2[both], p2[both], q2[both]
    lead_at_2 = np.stack([np.interp(t2, t1, p1[:, i]) for i in range(3)], axis=1)
    rel = quat_rotate(quat_conjugate(q2), lead_at_2 - p2)  # the lead in the follower's body frame
    dist = np.linalg.norm(rel, axis=1)
    assert 10.0 <= dist.min() and dist.max() <= 40.0
    assert np.all(rel[:, 0] > 0.9 * dist)  # ahead, in front


def test_gps_geodetic_maps_back_to_raw_pose(synth):
    result, msgs = synth
    for v in (1, 2):
        m, s = msgs[v], result.sensors[v]
        gps = m["/gps"]
        lat = np.array([x.latitude for _, x in gps])
        lon = np.array([x.longitude for _, x in gps])
        alt = np.array([x.altitude for _, x in gps])
        enu = geodetic_to_enu(lat, lon, alt, schema.ORIGIN_LAT_DEG, schema.ORIGIN_LON_DEG)
        ned = np.stack([enu[:, 1], enu[:, 0], -enu[:, 2]], axis=1)
        t_gps = np.array([_stamp_ns(x.time_ref) for _, x in m["/gps_time"]])
        truth = result.scenario.sample(v, t_gps)
        err = ned - truth.p_ned
        sd = np.sqrt(np.diag(np.array(gps[0][1].position_covariance).reshape(3, 3)))[[1, 0, 2]]
        assert np.all(np.abs(err) < 5 * sd)  # the raw (Applanix) error, as the covariance says
        # ... and it is the raw pose's error: the raw pose at the nearest time is within white noise
        raw_t = s.raw.timing.t_gps_ns
        k = np.clip(np.searchsorted(raw_t, t_gps), 0, len(raw_t) - 1)
        near = np.abs(raw_t[k] - t_gps) < 3_000_000
        raw_err = s.raw.p_ned[k[near]] - result.scenario.sample(v, raw_t[k[near]]).p_ned
        diff = err[near] - raw_err
        assert np.abs(diff[:, :2]).max() < 0.1


# --------------------------------------------------------------------------- physics


def test_imu_specific_force_integrates_to_velocity(synth):
    result, msgs = synth
    r = np.asarray(schema.IMU_LEVER_ARM_FRD_M)
    for v in (1, 2):
        m = msgs[v]
        t_gps = np.array([_stamp_ns(x.time_ref) for _, x in m["/gps_time"]])
        imu = m["/imu"]
        f = np.array([[x.linear_acceleration.x, x.linear_acceleration.y, x.linear_acceleration.z] for _, x in imu])
        tr = result.scenario.sample(v, t_gps)
        g = np.array([0.0, 0.0, GRAVITY_MPS2])
        v_imu = quat_rotate(tr.q_ned, tr.v_body + np.cross(tr.w_body, r))  # world velocity of the IMU point
        ts = (t_gps - t_gps[0]) * 1e-9
        # noise-free: tight; measured (white noise + a bias of ~3 mg at most): over ~10 s windows
        for f_used, tol in ((result.sensors[v].imu.f_true, 2e-3), (f, 0.15)):
            acc = quat_rotate(tr.q_ned, f_used) + g
            for a, b in ((0, len(ts) // 2), (len(ts) // 2, len(ts) - 1)):  # ~10 s windows
                sl = slice(a, b + 1)
                dv = np.trapezoid(acc[sl], ts[sl], axis=0)
                np.testing.assert_allclose(dv, v_imu[b] - v_imu[a], atol=tol)


def test_gravity_when_stopped_and_gyro_integrates_to_attitude(synth):
    result, msgs = synth
    for v in (1, 2):
        m = msgs[v]
        t_gps = np.array([_stamp_ns(x.time_ref) for _, x in m["/gps_time"]])
        tr = result.scenario.sample(v, t_gps)
        imu = m["/imu"]
        f = np.array([[x.linear_acceleration.x, x.linear_acceleration.y, x.linear_acceleration.z] for _, x in imu])
        w = np.array([[x.angular_velocity.x, x.angular_velocity.y, x.angular_velocity.z] for _, x in imu])
        stopped = tr.speed_mps < 1e-9
        assert stopped.sum() > 100  # the scenario starts with both vehicles waiting
        assert abs(np.linalg.norm(f[stopped], axis=1).mean() - GRAVITY_MPS2) < 0.01
        up = quat_rotate(quat_conjugate(tr.q_ned[stopped]), np.array([0.0, 0.0, -1.0]))
        np.testing.assert_allclose(f[stopped].mean(0), GRAVITY_MPS2 * up.mean(0), atol=0.02)
        # gyro: integrate body rates (first order per step) and compare the attitude change
        dt = np.diff(t_gps) * 1e-9
        for rates, tol in ((result.sensors[v].imu.w_true, 3e-4), (w, 5e-3)):
            rv = 0.5 * (rates[1:] + rates[:-1]) * dt[:, None]
            dq = quat_from_rotvec(rv)
            q = tr.q_ned[0]
            for k in range(len(dq)):
                q = quat_multiply(q, dq[k])
            assert quat_angle(quat_multiply(quat_conjugate(tr.q_ned[-1]), q)) < tol


def test_truth_kinematics_mutually_consistent():
    """Finite differences over 1 ms steps equal the analytic rates at mid-step, for both vehicles."""
    sc = generate_scenario(30.0, seed=5)
    step = 1_000_000
    t = sc.t0_gps_ns + np.arange(1_000_000_000, 29_000_000_000, step)
    dt = step * 1e-9
    for v in (1, 2):
        tr, mid = sc.sample(v, t), sc.sample(v, t[:-1] + step // 2)
        v_w, mid_v_w = quat_rotate(tr.q_ned, tr.v_body), quat_rotate(mid.q_ned, mid.v_body)
        np.testing.assert_allclose(np.diff(tr.p_ned, axis=0) / dt, mid_v_w, atol=1e-6)
        np.testing.assert_allclose(np.diff(v_w, axis=0) / dt, quat_rotate(mid.q_ned, mid.a_body), atol=1e-5)
        dq = quat_multiply(quat_conjugate(tr.q_ned[:-1]), tr.q_ned[1:])
        np.testing.assert_allclose(Rotation.from_quat(dq).as_rotvec() / dt, mid.w_body, atol=1e-6)
        np.testing.assert_allclose(np.diff(tr.w_body, axis=0) / dt, mid.dw_body, atol=2e-4)
        np.testing.assert_allclose(np.linalg.norm(tr.q_ned, axis=1), 1.0, atol=1e-12)
        # no side slip; the body pitches on its suspension, so the velocity is a little off body x in z only
        assert np.abs(tr.v_body[:, 1]).max() < 1e-3 and np.abs(tr.v_body[:, 2]).max() < 0.15
        np.testing.assert_allclose(np.linalg.norm(tr.v_body, axis=1), tr.speed_mps, atol=1e-9)
    # the 200 Hz truth arrays are the same functions
    np.testing.assert_allclose(sc.sample(2, sc.follower.t_ns[::50]).a_body, sc.follower.a_body[::50], atol=1e-12)
    tr = sc.smart
    f0 = specific_force(tr)[0]  # at rest on a graded road: gravity only, tilted by the pitch and roll
    assert abs(np.linalg.norm(f0) - GRAVITY_MPS2) < 1e-9
    np.testing.assert_allclose(f0, quat_rotate(quat_conjugate(tr.q_ned[0]), [0.0, 0.0, -GRAVITY_MPS2]), atol=1e-9)


def test_body_rolls_and_pitches_on_its_suspension():
    sc = generate_scenario(120.0, seed=2)
    for motion, tr in ((sc.smart_motion, sc.smart), (sc.follower_motion, sc.follower)):
        road = motion.path.angles(tr.s_m)[0]  # roll, pitch, yaw of the road frame
        rel = tr.rpy[:, :2] - road[:, :2]
        hard = np.abs(tr.a_body[:, 0]) > 0.8
        assert np.corrcoef(rel[hard, 1], tr.a_body[hard, 0])[0, 1] > 0.9  # nose dips braking, squats accelerating
        turning = np.abs(tr.a_body[:, 1]) > 1.0
        assert turning.any() and np.corrcoef(rel[turning, 0], tr.a_body[turning, 1])[0, 1] < -0.7  # rolls outward
        assert 0.1 < np.degrees(np.abs(rel).max()) < 2.0
        stopped = tr.speed_mps < 1e-9
        assert np.degrees(np.abs(rel[stopped]).max()) < 0.05  # at rest: on the road (no roughness)


@pytest.mark.parametrize("seed", [0, 7])
def test_driving_is_urban_and_comfortable(seed):
    sc = generate_scenario(300.0, seed=seed)
    dt = PERIOD_NS * 1e-9
    for tr in (sc.smart, sc.follower):
        speed = tr.speed_mps
        assert speed.max() <= 15.0
        cruising = (np.abs(tr.a_body[:, 0]) < 0.02) & (speed > 0.5)
        assert cruising.mean() > 0.3
        assert speed[cruising].min() >= 5.0
        assert (speed < 1e-6).any()  # stops and starts
        assert tr.a_body[:, 0].max() <= 1.6 and tr.a_body[:, 0].min() >= -2.0
        assert np.abs(tr.a_body[:, 1]).max() <= 2.5  # lateral
        jerk = np.gradient(tr.a_body[:, :2], dt, axis=0)[2:-2]
        assert np.abs(jerk[:, 0]).max() <= 2.0 and np.abs(jerk[:, 1]).max() <= 2.5
        yaw_change = np.abs(wrap_angle(np.diff(tr.rpy[:, 2]))).sum()
        assert yaw_change > np.radians(150)  # turns at intersections
        assert np.degrees(np.abs(tr.rpy[:, :2])).max() < 5.0  # gentle grades and bank
    gap = np.linalg.norm(sc.smart.p_ned - sc.follower.p_ned, axis=1)
    assert 10.0 <= gap.min() and gap.max() <= 40.0
    # the follower's lane-keeping wander: decimetres off the lead's path (distance to its dense spline)
    from scipy.spatial import cKDTree

    s_dense = np.arange(sc.smart.s_m.min(), sc.smart.s_m.max(), 0.02)
    tree = cKDTree(sc.smart_motion.path.pos(s_dense)[:, :2])
    moved = sc.follower.s_m > sc.smart.s_m.min() + 1.0
    off, _ = tree.query(sc.follower.p_ned[moved][::10, :2])
    assert 0.02 < np.median(off) < 0.3 and off.max() < 0.6


def test_raw_error_magnitude_and_correlation():
    sc = generate_scenario(600.0, seed=11)
    stats = {}
    for v in (1, 2):
        s = simulate_sensors(sc, v, np.random.default_rng(v), 0)
        truth = sc.truth(v)
        e = s.raw.p_ned - truth.p_ned[s.raw.timing.seq]
        rms = np.sqrt(np.mean(e**2, axis=0))
        assert np.all((rms[:2] > 0.03) & (rms[:2] < 0.25))  # about a decimetre (the paper's basic experiment)
        # slowly varying: errors 1 s apart nearly equal; white part at the centimetre level
        k = s.raw.timing.seq.astype(np.int64)
        pos = np.searchsorted(k, k + 200)
        ok = pos < len(k)
        ok[ok] &= k[pos[ok]] == k[ok] + 200
        lag = np.array([np.corrcoef(e[ok, i], e[pos[ok], i])[0, 1] for i in range(2)])
        assert np.all(lag > 0.9)
        d = np.diff(e, axis=0)[np.diff(k) == 1]
        white = d.std(axis=0) / np.sqrt(2)
        assert np.all((white[:2] > 0.005) & (white[:2] < 0.03))
        stats[v] = (rms[2], white[2])
        # attitude error: hundredths of a degree
        ang = quat_angle(quat_multiply(quat_conjugate(truth.q_ned[k]), s.raw.q_ned))
        assert 0.01 < np.degrees(np.sqrt(np.mean(ang**2))) < 0.5
        loc = s.localized
        e_loc = loc.p_ned - sc.sample(v, loc.timing.t_gps_ns).p_ned
        assert np.sqrt(np.mean(e_loc[:, :2] ** 2)) < 0.5 * np.sqrt(np.mean(e[:, :2] ** 2))
    assert stats[2][0] > 2.5 * stats[1][0] and stats[2][1] > 4 * stats[1][1]  # V2's z is visibly noisier


def test_ar1_filter_matches_scipy_lfilter():
    from scipy.signal import lfilter

    u = np.random.default_rng(1).normal(size=50_001)
    for phi in (0.0, 0.5, 0.99, np.exp(-0.005 / 60.0), np.exp(-0.05 / 3.0)):
        np.testing.assert_allclose(ar1_filter(u, phi), lfilter([1.0], [1.0, -phi], u), rtol=1e-9, atol=1e-9)


def test_gauss_markov_statistics():
    x = gauss_markov(np.random.default_rng(0), 400_000, 0.01, 0.3, 2.0)
    assert abs(x.std() - 0.3) < 0.03
    phi = np.exp(-0.01 / 2.0)
    assert abs(np.corrcoef(x[:-1], x[1:])[0, 1] - phi) < 1e-3
    assert abs(np.corrcoef(x[:-200], x[200:])[0, 1] - phi**200) < 0.05


# --------------------------------------------------------------------------- determinism, compression, writer


def _digest(paths) -> list[str]:
    return [hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths]


def test_deterministic_per_seed(tmp_path):
    a = write_ford_bags(tmp_path / "a", duration_s=5.0, seed=DEFAULT_SEED)
    b = write_ford_bags(tmp_path / "b", duration_s=5.0, seed=DEFAULT_SEED)
    c = write_ford_bags(tmp_path / "c", duration_s=5.0, seed=DEFAULT_SEED + 1)
    assert _digest(a.bags.values()) == _digest(b.bags.values())
    assert _digest(a.bags.values())[0] != _digest(c.bags.values())[0]
    assert a.host_minus_gps_ns != c.host_minus_gps_ns


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_compressed_bags_read_back_identical(tmp_path, compression):
    plain = write_ford_bags(tmp_path / "plain", duration_s=4.0, seed=1)
    comp = write_ford_bags(tmp_path / compression, duration_s=4.0, seed=1, compression=compression)
    assert comp.bags[1].stat().st_size < 0.8 * plain.bags[1].stat().st_size
    from rosbags.rosbag1 import Reader

    with Reader(plain.bags[1]) as r1, Reader(comp.bags[1]) as r2:
        assert {c.topic: c.msgcount for c in r1.connections} == {c.topic: c.msgcount for c in r2.connections}
        a = [(c.topic, t, bytes(d)) for c, t, d in r1.messages()]
        b = [(c.topic, t, bytes(d)) for c, t, d in r2.messages()]
    assert a == b


def test_bag_writer_matches_rosbags_writer(tmp_path):
    """Generic messages through our writer and rosbags' Writer read back identically."""
    from rosbags.rosbag1 import Reader, Writer

    store = ros1_typestore()
    Float64 = store.types["std_msgs/msg/Float64"]
    Vec = store.types["geometry_msgs/msg/Vector3"]
    rng = np.random.default_rng(0)
    t_a = np.sort(rng.integers(10**18, 10**18 + 10**10, 3000))
    t_b = np.sort(rng.integers(10**18, 10**18 + 10**10, 2000))
    data_a = [store.serialize_ros1(Float64(float(x)), "std_msgs/msg/Float64") for x in rng.normal(size=len(t_a))]
    data_b = [
        store.serialize_ros1(Vec(*map(float, x)), "geometry_msgs/msg/Vector3") for x in rng.normal(size=(len(t_b), 3))
    ]
    topics = []
    for name, typ, t, d in (
        ("/a", "std_msgs/msg/Float64", t_a, data_a),
        ("/b", "geometry_msgs/msg/Vector3", t_b, data_b),
    ):
        msgdef, md5 = store.generate_msgdef(typ)
        rows = np.frombuffer(b"".join(bytes(x) for x in d), np.uint8).reshape(len(d), -1)
        topics.append(RawTopic(name, typ, msgdef, md5, t, rows))
    ours = tmp_path / "ours.bag"
    write_bag(ours, topics, chunk_bytes=4096)  # many chunks
    ref = tmp_path / "ref.bag"
    with Writer(ref) as w:
        conns = {tp.topic: w.add_connection(tp.topic, tp.msgtype, typestore=store) for tp in topics}
        merged = sorted(
            [(int(t), "/a", bytes(x)) for t, x in zip(t_a, data_a, strict=True)]
            + [(int(t), "/b", bytes(x)) for t, x in zip(t_b, data_b, strict=True)]
        )
        for t, topic, x in merged:
            w.write(conns[topic], t, x)
    with Reader(ours) as r1, Reader(ref) as r2:
        assert len(r1.chunk_infos) > 10
        assert [(c.topic, c.msgtype, c.digest, c.msgdef.data) for c in r1.connections] == [
            (c.topic, c.msgtype, c.digest, c.msgdef.data) for c in r2.connections
        ]
        got = sorted((t, c.topic, bytes(d)) for c, t, d in r1.messages())
        want = sorted((t, c.topic, bytes(d)) for c, t, d in r2.messages())
        assert got == want
        assert r1.start_time == r2.start_time and r1.end_time == r2.end_time


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    sizes=st.lists(st.integers(1, 300), min_size=1, max_size=4),
    counts=st.lists(st.integers(0, 400), min_size=4, max_size=4),
    chunk_bytes=st.integers(1024, 20_000),
    compression=st.sampled_from(["none", "bz2", "lz4"]),
    seed=st.integers(0, 2**16),
)
def test_bag_writer_round_trip_property(tmp_path, sizes, counts, chunk_bytes, compression, seed):
    """Any fixed-size topics, any times (ties included), any chunking: rosbags reads back every message."""
    from rosbags.rosbag1 import Reader

    rng = np.random.default_rng(seed)
    store = ros1_typestore()
    msgdef, md5 = store.generate_msgdef("std_msgs/msg/Float64")
    topics = []
    for i, size in enumerate(sizes):
        n = counts[i]
        t = np.sort(rng.integers(10**18, 10**18 + 10**9, n))
        t[: n // 3] = t[0] if n else t[: n // 3]  # ties
        data = rng.integers(0, 256, (n, size), dtype=np.uint8)
        topics.append(RawTopic(f"/t{i}", "std_msgs/msg/Float64", msgdef, md5, t, data))
    path = tmp_path / f"p{seed}-{chunk_bytes}.bag"
    write_bag(path, topics, compression=compression, chunk_bytes=chunk_bytes)
    with Reader(path) as reader:
        got = {tp.topic: [] for tp in topics}  # (rosbags lists no connections of a bag without messages)
        for c, t, d in reader.messages():
            got[c.topic].append((t, bytes(d)))
    for tp in topics:
        want = [(int(t), row.tobytes()) for t, row in zip(tp.record_ns, tp.data, strict=True)]
        assert sorted(got[tp.topic]) == sorted(want)
        assert [t for t, _ in got[tp.topic]] == sorted(int(t) for t in tp.record_ns)


def test_bag_writer_rejects_bad_topics(tmp_path):
    store = ros1_typestore()
    msgdef, md5 = store.generate_msgdef("std_msgs/msg/Float64")
    good = RawTopic("/a", "std_msgs/msg/Float64", msgdef, md5, np.array([1, 2]), np.zeros((2, 8), np.uint8))
    with pytest.raises(ConfigError, match="duplicate"):
        write_bag(tmp_path / "x.bag", [good, good])
    bad_shape = RawTopic("/b", good.msgtype, msgdef, md5, np.array([1, 2, 3]), np.zeros((2, 8), np.uint8))
    with pytest.raises(ConfigError, match="record times"):
        write_bag(tmp_path / "x.bag", [bad_shape])
    with pytest.raises(ConfigError, match="compression"):
        write_bag(tmp_path / "x.bag", [good], compression="zstd")
    assert not (tmp_path / "x.bag").exists()


# --------------------------------------------------------------------------- bad input


def test_api_rejects_bad_arguments(tmp_path):
    with pytest.raises(ConfigError, match="positive"):
        write_ford_bags(tmp_path, duration_s=-1.0)
    with pytest.raises(ConfigError, match="positive"):
        write_ford_bags(tmp_path, duration_s=float("nan"))
    with pytest.raises(ConfigError, match="too short"):
        write_ford_bags(tmp_path, duration_s=0.2)
    with pytest.raises(ConfigError, match="too long"):
        write_ford_bags(tmp_path, duration_s=1e6)
    with pytest.raises(ConfigError, match="date"):
        write_ford_bags(tmp_path, duration_s=2.0, date="2017-02-30")
    with pytest.raises(ConfigError, match="date"):
        write_ford_bags(tmp_path, duration_s=2.0, date="24.07.2017")
    with pytest.raises(ConfigError, match="seed"):
        write_ford_bags(tmp_path, duration_s=2.0, seed=-3)
    with pytest.raises(ConfigError, match="log"):
        write_ford_bags(tmp_path, duration_s=2.0, log=-1)
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputExistsError):
        write_ford_bags(tmp_path / "file", duration_s=2.0)
    with pytest.raises(ToolkitError, match="cannot write"):
        write_ford_bags(tmp_path / "file" / "sub", duration_s=2.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_cli_errors_and_force(tmp_path):
    from toolkit.cli import app

    runner = CliRunner()
    out = tmp_path / "bags"
    ok = runner.invoke(app, ["synth", str(out), "--duration", "3", "--seed", "2", "--log", "4"])
    assert ok.exit_code == 0, ok.output
    names = sorted(p.name for p in out.iterdir())
    assert names == ["2017-07-24-V1-Log4.bag", "2017-07-24-V2-Log4.bag"]
    before = _digest(out / n for n in names)
    again = runner.invoke(app, ["synth", str(out), "--duration", "4", "--seed", "2", "--log", "4"])
    assert again.exit_code == 2
    lines = again.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "--force" in lines[0]
    assert _digest(out / n for n in names) == before
    forced = runner.invoke(app, ["synth", str(out), "--duration", "4", "--seed", "2", "--log", "4", "--force"])
    assert forced.exit_code == 0
    assert _digest(out / n for n in names) != before
    assert sorted(p.name for p in out.iterdir()) == names  # no temporary files left
    for args in (["--duration", "-5"], ["--date", "2017-7-24"], ["--compression", "zip"]):
        bad = runner.invoke(app, ["synth", str(tmp_path / "other"), *args])
        assert bad.exit_code == 2
        assert len(bad.stderr.strip().splitlines()) == 1 and bad.stderr.startswith("error:")
    assert not (tmp_path / "other").exists()


def test_simulate_matches_written_bags(synth):
    result, _ = synth
    sc, offsets, sensors = simulate(DURATION_S, SEED)
    assert offsets == result.host_minus_gps_ns
    np.testing.assert_array_equal(sensors[2].raw.p_ned, result.sensors[2].raw.p_ned)
    np.testing.assert_array_equal(sc.follower.p_ned, result.scenario.follower.p_ned)
