"""Scenario tests of the EKF where the truth is known analytically (run through toolkit.filter.api.run_ekf)."""

from __future__ import annotations

import numpy as np
import pytest
from kernelcalls import run_ops

from toolkit import geometry as geo
from toolkit.filter import kernel as K
from toolkit.filter.api import EkfConfig, SensorConfig, run_ekf
from toolkit.filter.sensors import ImuSeries, OdometrySeries, StaticTransform, TwistSeries
from toolkit.trajectory import Trajectory

DT_NS = 5_000_000  # 200 Hz


def uv(*names: str) -> tuple[bool, ...]:
    return tuple(n in names for n in K.STATE_NAMES)


def _t(n: int, t0: int = 10**9) -> np.ndarray:
    return t0 + np.arange(n, dtype=np.int64) * DT_NS


@pytest.mark.parametrize("kind", ["odom", "twist"])
def test_constant_velocity_twist_reaches_the_integrated_position(kind):
    n = 2001  # 10 s
    t = _t(n)
    v, w = 2.0, 0.2
    lin = np.tile([v, 0.0, 0.0], (n, 1))
    ang = np.tile([0.0, 0.0, w], (n, 1))
    cov = np.tile(np.diag([1e-4] * 6), (n, 1, 1))
    tw = TwistSeries(t, lin, ang, cov, frame="base_link")
    name = f"{kind}0"
    s = SensorConfig(name, kind, uv("vx", "vy", "vz", "vroll", "vpitch", "vyaw"))
    if kind == "odom":  # the odometry's pose is garbage and not fused: only its twist is
        junk = Trajectory(t, np.full((n, 3), 1e3), geo.quat_from_yaw(np.ones(n)), cov, frame="odom")
        data = OdometrySeries(junk, tw)
    else:
        data = tw
    r = run_ekf(EkfConfig(sensors=(s,), mode="per_message"), {name: data})
    name = f"{name}_twist" if kind == "odom" else name
    T = (t[-1] - t[0]) * 1e-9
    want = np.array([v / w * np.sin(w * T), v / w * (1 - np.cos(w * T)), 0.0])
    got = r.trajectory.p[-1]
    assert np.linalg.norm(got - want) < 0.02  # first-order integration at 200 Hz over 20 m
    assert r.state[-1, 5] == pytest.approx(w * T, abs=1e-3)
    assert r.state[-1, 6] == pytest.approx(v, abs=1e-6)
    assert r.fused == {name: n}


def test_twist_from_a_rotated_sensor_with_lever_arm():
    # sensor yawed 90 deg, 1 m ahead: it reports the body's forward speed on its -y axis plus w x r
    n = 1001
    t = _t(n)
    v, w = 1.5, 0.3
    r_s = np.array([1.0, 0.0, 0.0])
    v_sensor_body = np.array([v, 0.0, 0.0]) + np.cross([0.0, 0.0, w], r_s)
    rot = geo.quat_to_matrix(geo.quat_from_yaw(np.pi / 2))
    lin = np.tile(rot.T @ v_sensor_body, (n, 1))
    ang = np.tile(rot.T @ np.array([0.0, 0.0, w]), (n, 1))
    tw = TwistSeries(t, lin, ang, np.tile(np.eye(6) * 1e-4, (n, 1, 1)), frame="wheel")
    s = SensorConfig("twist0", "twist", uv("vx", "vy", "vyaw"))
    tf = StaticTransform.from_xyz_ypr(1.0, 0.0, 0.0, np.pi / 2, 0.0, 0.0, "base_link", "wheel")
    r = run_ekf(EkfConfig(sensors=(s,), mode="per_message", static_transforms=(tf,)), {"twist0": tw})
    np.testing.assert_allclose(r.state[-1, 6:8], [v, 0.0], atol=1e-3)
    assert r.state[-1, 11] == pytest.approx(w, abs=1e-6)


def _poses(n: int, rng: np.random.Generator):
    yaw = np.cumsum(rng.normal(0.002, 0.001, n))
    step = np.stack([np.full(n, 0.01), np.zeros(n), np.zeros(n)], 1)
    p = np.cumsum(geo.quat_rotate(geo.quat_from_yaw(yaw), step), axis=0) + np.array([100.0, 50.0, 0.0])
    return p, geo.quat_from_yaw(yaw + 0.3)


@pytest.mark.parametrize("mode", ["correct", "ros"])
def test_differential_pose_increments_reach_the_summed_displacement(mode):
    rng = np.random.default_rng(11)
    n = 1201
    p, q = _poses(n, rng)
    cov = np.tile(np.eye(6) * 1e-4, (n, 1, 1))
    traj = Trajectory(_t(n), p, q, cov, frame="odom")
    s = SensorConfig("pose0", "pose", uv("x", "y", "z", "roll", "pitch", "yaw"), differential=True)
    cfg = EkfConfig(sensors=(s,), mode="per_message", differential_covariance=mode)
    r = run_ekf(cfg, {"pose0": traj})
    # the first velocity initializes the filter at the origin with yaw 0, at the second pose: from there
    # it integrates the motion in that pose's frame
    dp, dq = geo.relative(p[1], q[1], p[-1], q[-1])
    np.testing.assert_allclose(r.trajectory.p[-1, :2], dp[:2], atol=0.002 * traj.path_length())
    assert r.state[-1, 5] == pytest.approx(geo.yaw_from_quat(dq), abs=5e-3)
    assert r.fused["pose0"] == n - 1  # the first message only seeds the differences


def test_differential_covariance_correct_vs_ros_formula():
    from toolkit.filter.sensors import Frames, TransformTree, pose_streams

    n = 3
    t = _t(n)
    p = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]])
    q = geo.quat_from_yaw(np.full(n, np.pi / 2))
    c = np.diag([1.0, 4.0, 9.0, 1.0, 1.0, 1.0]) * 1e-4
    traj = Trajectory(t, p, q, np.tile(c, (n, 1, 1)), frame="odom")
    s = SensorConfig("pose0", "pose", uv("x", "y", "yaw"), differential=True)
    dt = DT_NS * 1e-9
    for mode in ("correct", "ros"):
        frames = Frames("odom", "base_link", TransformTree(), differential_covariance=mode)
        (st,) = pose_streams(s, traj, frames)
        assert st.off == 6 and len(st) == 2
        np.testing.assert_allclose(st.z[0, 6:9], [0.0, -2.0, 0.0], atol=1e-9)  # body frame (yaw 90 deg)
        got = np.diagonal(st.cov6[0])
        if mode == "ros":
            np.testing.assert_allclose(got, 2 * np.diagonal(c) * dt)
        else:  # rotated into the body frame (x <-> y swapped) and divided by dt^2
            want = 2 * np.array([4.0, 1.0, 9.0, 1.0, 1.0, 1.0]) * 1e-4 / dt**2
            np.testing.assert_allclose(got, want)


def test_relative_pose_and_world_transform():
    rng = np.random.default_rng(12)
    n = 400
    p, q = _poses(n, rng)
    traj = Trajectory(_t(n), p, q, np.tile(np.eye(6) * 1e-6, (n, 1, 1)), frame="start")
    # node 2 of the paper: poses in a local 'start' frame, fused relatively, mapped to 'map' by a static transform
    tf = StaticTransform("map", "start", (10.0, -5.0, 0.0), tuple(geo.quat_from_yaw(0.5)))
    s = SensorConfig("pose0", "pose", uv("x", "y", "z", "roll", "pitch", "yaw"), relative=True)
    cfg = EkfConfig(sensors=(s,), mode="per_message", world_frame="map", static_transforms=(tf,))
    r = run_ekf(cfg, {"pose0": traj})
    rp, rq = geo.relative(p[0], q[0], p[-1], q[-1])
    wp, wq = geo.compose(np.array(tf.p), np.array(tf.q), rp, rq)
    np.testing.assert_allclose(r.trajectory.p[-1], wp, atol=1e-3)
    assert geo.quat_angle(geo.quat_multiply(geo.quat_conjugate(wq), r.trajectory.q[-1])) < 1e-3
    assert r.trajectory.frame == "map"


def _imu(t, q_imu, w=None, acc=None, frame="imu", no_orientation=False):
    n = len(t)
    oc = np.tile(np.eye(3) * 1e-4, (n, 1, 1))
    if no_orientation:
        oc[:, 0, 0] = -1.0
    return ImuSeries(
        t,
        q_imu,
        oc,
        np.zeros((n, 3)) if w is None else w,
        np.tile(np.eye(3) * 1e-4, (n, 1, 1)),
        np.zeros((n, 3)) if acc is None else acc,
        np.tile(np.eye(3) * 1e-3, (n, 1, 1)),
        frame,
    )


@pytest.mark.parametrize(
    "mount_rpy", [(0.0, 0.0, np.pi / 2), (np.pi, 0.0, 0.0), (0.3, -0.2, 2.0)], ids=["yaw90", "upside-down", "general"]
)
def test_imu_orientation_with_rotated_mounting_recovers_body_attitude(mount_rpy):
    n = 200
    t = _t(n)
    body = geo.quat_from_rpy(0.1, -0.2, 0.7)
    mount = geo.quat_from_rpy(*mount_rpy)
    q_imu = np.tile(geo.quat_multiply(body, mount), (n, 1))  # R_world_imu = R_world_body R_body_imu
    tf = StaticTransform("base_link", "imu", (0.1, 0.0, 0.3), tuple(mount))
    s = SensorConfig("imu0", "imu", uv("roll", "pitch", "yaw"))
    cfg = EkfConfig(sensors=(s,), mode="per_message", static_transforms=(tf,))
    r = run_ekf(cfg, {"imu0": _imu(t, q_imu)})
    np.testing.assert_allclose(r.state[-1, 3:6], [0.1, -0.2, 0.7], atol=1e-6)


@pytest.mark.parametrize("no_orientation", [False, True])
def test_acceleration_integrates_to_velocity(no_orientation):
    # level body yawed 0.4, mount yawed 90 deg and pitched; specific force = R_imu^T (a_world + g)
    n = 1001
    t = _t(n)
    a_body = np.array([0.5, -0.2, 0.0])
    body = geo.quat_from_rpy(0.0, 0.0, 0.4)
    mount = geo.quat_from_rpy(0.0, 0.1, np.pi / 2)
    q_imu = geo.quat_multiply(body, mount)
    g = np.array([0.0, 0.0, 9.80665])
    f_imu = geo.quat_rotate(geo.quat_conjugate(q_imu), geo.quat_rotate(body, a_body) + g)
    tf = StaticTransform("base_link", "imu", (0.0, 0.0, 0.0), tuple(mount))
    s = SensorConfig(
        "imu0", "imu", uv("roll", "pitch", "yaw", "ax", "ay", "az"), remove_gravitational_acceleration=True
    )
    imu = _imu(t, np.tile(q_imu, (n, 1)), acc=np.tile(f_imu, (n, 1)), no_orientation=no_orientation)
    extra = ()
    inputs = {"imu0": imu}
    if no_orientation:  # attitude from a second, orientation-only input so the state knows it
        extra = (SensorConfig("imu1", "imu", uv("roll", "pitch", "yaw")),)
        inputs["imu1"] = _imu(t, np.tile(q_imu, (n, 1)))
    cfg = EkfConfig(sensors=(s, *extra), mode="per_message", static_transforms=(tf,))
    r = run_ekf(cfg, inputs)
    T = (t[-1] - t[0]) * 1e-9
    np.testing.assert_allclose(r.state[-1, 12:15], a_body, atol=1e-4)
    np.testing.assert_allclose(r.state[-1, 6:9], a_body * T, atol=0.01 * np.linalg.norm(a_body) * T)


def test_two_d_mode_forces_planar_state():
    n = 300
    t = _t(n)
    p = np.stack([np.arange(n) * 0.01, np.zeros(n), np.full(n, 3.0)], 1)
    q = geo.quat_from_rpy(np.full(n, 0.2), np.full(n, 0.1), np.full(n, 0.5))
    traj = Trajectory(t, p, q, np.tile(np.eye(6) * 1e-3, (n, 1, 1)), frame="odom")
    s = SensorConfig("pose0", "pose", uv("x", "y", "z", "roll", "pitch", "yaw"))
    r = run_ekf(EkfConfig(sensors=(s,), mode="per_message", two_d_mode=True), {"pose0": traj})
    assert abs(r.state[-1, 2]) < 1e-6 and np.all(np.abs(r.state[-1, 3:5]) < 1e-6)
    assert r.state[-1, 5] == pytest.approx(0.5, abs=1e-6)


def test_gating_counts_rejected_outliers():
    n = 400
    t = _t(n)
    p = np.zeros((n, 3))
    p[25::50, 0] = 50.0  # 8 outliers
    traj = Trajectory(t, p, geo.quat_from_yaw(np.zeros(n)), np.tile(np.eye(6) * 0.01, (n, 1, 1)), frame="odom")
    s = SensorConfig("pose0", "pose", uv("x", "y", "yaw"), rejection_threshold=5.0)
    r = run_ekf(EkfConfig(sensors=(s,), mode="per_message"), {"pose0": traj})
    assert r.rejected["pose0"] == 8
    assert r.fused["pose0"] == n - 8
    d = r.diagnostics["pose0"]
    assert d.gated.sum() == 8 and d.labels == ("x", "y", "yaw")
    assert np.flatnonzero(d.gated).tolist() == list(range(25, n, 50))
    assert np.all(np.abs(r.state[:, 0]) < 1e-6)
    assert np.all(d.nis[d.gated] >= 25.0)


def test_nan_and_old_stamps_are_dropped_and_counted():
    n = 100
    log_t = _t(n)
    p = np.zeros((n, 3))
    p[10, 0] = np.nan
    t = log_t.copy()
    t[20] = t[5]  # a stamp before the previous message's: ignored like robot_localization
    q = geo.quat_from_yaw(np.zeros(n))
    traj = Trajectory(t, p, q, np.tile(np.eye(6) * 0.01, (n, 1, 1)), frame="odom", log_t_ns=log_t)
    s = SensorConfig("pose0", "pose", uv("x", "y", "yaw"))
    r = run_ekf(EkfConfig(sensors=(s,), mode="per_message"), {"pose0": traj})
    assert r.dropped_nonfinite["pose0"] == 1
    assert r.old_stamp["pose0"] == 1
    assert np.all(np.isfinite(r.state))


def _late_pose_inputs(late: bool):
    rng = np.random.default_rng(13)
    n = 600
    t = _t(n)
    p, q = _poses(n, rng)
    p = p + rng.normal(0, 0.05, p.shape)
    cov = np.tile(np.eye(6) * 0.05**2, (n, 1, 1))
    raw = Trajectory(t, p, q, cov, frame="odom", log_t_ns=t.copy())
    # a second, slow sensor whose messages arrive 0.3 s after their stamps when `late`
    ts = t[:440:40]  # the last one is processed well before the end, even when late
    log = ts + (300_000_000 if late else 0)
    slow = Trajectory(ts, p[:440:40], q[:440:40], cov[:440:40] * 0.1, frame="odom", log_t_ns=log)
    s0 = SensorConfig("pose0", "pose", uv("x", "y", "yaw"))
    s1 = SensorConfig("pose1", "pose", uv("x", "y", "yaw"))
    return (s0, s1), {"pose0": raw, "pose1": slow}


def test_smooth_lagged_data_refilters_late_measurements():
    sensors, on_time = _late_pose_inputs(False)
    _, late = _late_pose_inputs(True)
    base = EkfConfig(sensors=sensors, frequency=30.0)
    ref = run_ekf(base, on_time)
    pm = run_ekf(EkfConfig(sensors=sensors, mode="per_message"), on_time)
    # timer mode with every message on time processes them in stamp order, like per-message mode
    np.testing.assert_allclose(ref.state[-1], pm.state[-1], rtol=0, atol=1e-12)
    from dataclasses import replace

    smooth = run_ekf(replace(base, smooth_lagged_data=True, history_length=1.0), late)
    assert smooth.n_reverts > 0
    t_last = ref.trajectory.t_ns[-1]

    def at_last(r):
        (row,) = np.flatnonzero(r.trajectory.t_ns == t_last)
        return r.state[row]

    np.testing.assert_allclose(at_last(smooth), ref.state[-1], rtol=0, atol=1e-9)
    rough = run_ekf(base, late)
    assert rough.n_reverts == 0
    assert np.max(np.abs(at_last(rough) - ref.state[-1])) > 1e-6
    # published stamps never go backwards
    assert np.all(np.diff(smooth.trajectory.t_ns) > 0)


def test_timer_mode_ticks_and_sensor_timeout():
    n = 200
    t = _t(n)
    t = np.concatenate([t[:100], t[100:] + 2 * 10**9])  # a 2 s gap
    p = np.stack([np.arange(n) * 0.01, np.zeros(n), np.zeros(n)], 1)
    traj = Trajectory(
        t, p, geo.quat_from_yaw(np.zeros(n)), np.tile(np.eye(6) * 0.01, (n, 1, 1)), frame="odom", log_t_ns=t
    )
    s = SensorConfig("pose0", "pose", uv("x", "y", "yaw"))
    r = run_ekf(EkfConfig(sensors=(s,), frequency=10.0), {"pose0": traj})
    st = r.trajectory.t_ns
    # during the gap the node predicts to each tick (sensor_timeout = 1/frequency) and publishes it
    in_gap = st[(st > t[99]) & (st < t[100])]
    assert len(in_gap) >= 18
    assert np.all(np.diff(in_gap) == 100_000_000)
    assert np.all(np.diff(st) > 0)


def test_odometry_pose_and_twist_are_separate_streams():
    n = 200
    t = _t(n)
    p = np.stack([np.arange(n) * 0.01, np.zeros(n), np.zeros(n)], 1)
    pose = Trajectory(t, p, geo.quat_from_yaw(np.zeros(n)), np.tile(np.eye(6) * 0.01, (n, 1, 1)), frame="odom")
    tw = TwistSeries(
        t, np.tile([2.0, 0, 0], (n, 1)), np.zeros((n, 3)), np.tile(np.eye(6) * 0.01, (n, 1, 1)), "base_link"
    )
    s = SensorConfig("odom0", "odom", uv("x", "y", "vx"))
    r = run_ekf(EkfConfig(sensors=(s,), mode="per_message"), {"odom0": OdometrySeries(pose, tw)})
    assert set(r.fused) == {"odom0_pose", "odom0_twist"}
    assert r.fused["odom0_pose"] == n and r.fused["odom0_twist"] == n


def test_covariance_stays_symmetric_positive_definite_over_a_million_steps():
    # 10^6 predict + correct cycles in one compiled call: pose, twist and acceleration measurements in turn
    # (one array of measurements, seen as rows of three streams with their blocks at 0, 6 and 12)
    rng = np.random.default_rng(14)
    m = 300
    z = rng.normal(0, 0.1, (m, 15))
    mask = np.zeros((m, 15), bool)
    cov6 = np.zeros((m, 6, 6))
    for i in range(m):
        kind = i % 3
        a = rng.normal(size=(6, 6)) * 0.05
        cov6[i] = a @ a.T + np.eye(6) * 1e-3
        if kind == 0:
            mask[i, 0:6] = True
        elif kind == 1:  # stream i % 3 == 1 has its block at 6, == 2 at 12
            mask[i, 6:12] = rng.random(6) < 0.7
            mask[i, 6 + i % 6] = True
        else:
            mask[i, 12:15] = True
    steps = 1_000_000
    code = np.empty(2 * steps + steps // 1000, np.int8)
    arg = np.zeros(len(code), np.int64)
    tt = np.zeros(len(code), np.int64)
    k = 0
    n_pub = 0
    for blk in range(steps // 1000):  # op arrays built with numpy, 1000 steps per block
        s0 = blk * 1000
        idx = np.arange(1000)
        code[k : k + 2000 : 2] = K.OP_PREDICT_TO
        tt[k : k + 2000 : 2] = (s0 + idx + 1) * DT_NS
        code[k + 1 : k + 2000 : 2] = K.OP_PROCESS
        arg[k + 1 : k + 2000 : 2] = (s0 + idx) % m
        k += 2000
        code[k] = K.OP_PUBLISH
        arg[k] = n_pub
        n_pub += 1
        k += 1
    t_meas = np.zeros(m, np.int64)  # older than every prediction target: corrected after each predict
    out = (np.zeros(n_pub, np.int64), np.zeros((n_pub, 15)), np.zeros((n_pub, 6, 6)), np.zeros((n_pub, 6, 6)))
    d = (np.zeros((m, 15)), np.zeros(m), np.zeros(m, np.int8))
    npub = run_ops(
        code, arg, tt, t_meas, [z] * 3, [mask] * 3, [cov6] * 3, [np.zeros(m, np.int64)] * 3,
        np.arange(m) % 3, np.arange(m), np.array([0, 6, 12]), np.zeros((3, 15)), np.zeros((3, 3)),
        np.full(3, np.inf), np.zeros(15), np.eye(15), np.diag(K.DEFAULT_PROCESS_NOISE_DIAG), False, False,
        9.80665, 1, False, *out, *d,
    )  # fmt: skip
    assert npub == n_pub
    for blocks in (out[2], out[3]):
        assert np.all(np.isfinite(blocks))
        np.testing.assert_array_equal(blocks, np.swapaxes(blocks, 1, 2))
        assert np.all(np.linalg.eigvalsh(blocks) > 0)
    assert np.all(d[2] == K.ST_FUSED)


def _reference_timer_ops(t, log_t, seq, period, timeout, predict_now, permit):
    """robot_localization's timer loop without smoothing, written plainly with heapq (independent of node.py)."""
    import heapq

    n = len(t)
    arrival = np.lexsort((seq, log_t))
    tick0 = int(log_t.min())
    end = max(int(log_t.max()), min(int(t.max()), int(log_t.max()) + 10 * 10**9))
    heap: list = []
    ops = []
    a, initialized, last_t, last_pub, n_pub = 0, False, 0, -(2**62), 0
    for k in range((end - tick0) // period + 2):
        now = tick0 + k * period
        while a < n and log_t[arrival[a]] <= now:
            i = int(arrival[a])
            heapq.heappush(heap, (int(t[i]), int(seq[i]), i))
            a += 1
        flag = predict_now
        if heap:
            while heap and heap[0][0] <= now:
                ti, _s, i = heapq.heappop(heap)
                ops.append((K.OP_PROCESS, i, ti))
                if not initialized or ti >= last_t:
                    last_t = ti
                initialized = True
        elif initialized and now - last_t >= timeout:
            flag = True
        if initialized and flag:
            if now != last_t:
                ops.append((K.OP_PREDICT_TO, 0, now))
            last_t = now
        if initialized and (last_t > last_pub or permit):
            ops.append((K.OP_PUBLISH, n_pub, last_t))
            n_pub += 1
            last_pub = last_t
    return ops


@pytest.mark.parametrize("case", range(8))
def test_timer_schedule_matches_a_plain_priority_queue(case):
    """node.timer_schedule (with its fast path for in-order arrivals) against a heapq re-statement."""
    from toolkit.filter import node

    rng = np.random.default_rng(case)
    n = 3000
    t = np.sort(rng.integers(0, 40, n)).cumsum().astype(np.int64) * 1_000_000 + 10**9
    if case % 2:
        t[rng.choice(n, n // 10)] += rng.integers(-30, 30, n // 10) * 1_000_000  # late and early stamps
    t[rng.choice(n, n // 20)] = t[rng.choice(n, n // 20)]  # ties
    delay = rng.integers(0, 3, n) * 7_000_000 if case % 4 >= 2 else np.zeros(n, np.int64)
    log_t = t + delay + (rng.integers(0, 2, n) * 50_000_000 if case >= 6 else 0)
    seq = np.empty(n, np.int64)
    seq[np.lexsort((np.arange(n), log_t))] = np.arange(n)
    if case == 7:  # a caller's own tie order, not that of arrival
        seq = rng.permutation(n).astype(np.int64)
    freq, timeout = (30.0, 1 / 30.0) if case % 3 else (50.0, 0.2)
    predict_now, permit = case == 5, case == 3
    cfg = EkfConfig(
        frequency=freq, sensor_timeout=timeout, predict_to_current_time=predict_now, permit_corrected_publication=permit
    )
    sch = node.timer_schedule(t, log_t, seq, cfg)
    want = _reference_timer_ops(t, log_t, seq, round(1e9 / freq), round(timeout * 1e9), predict_now, permit)
    got = list(zip(sch.code.tolist(), sch.arg.tolist(), sch.t.tolist(), strict=True))
    assert got == want
    assert sch.n_publish == sum(1 for o in want if o[0] == K.OP_PUBLISH)
