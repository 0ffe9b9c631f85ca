"""Geometry against scipy's Rotation (an independent implementation) and hand-computed frame cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from toolkit import geometry as geo
from toolkit.trajectory import Trajectory


@pytest.fixture
def quats() -> np.ndarray:
    return Rotation.random(500, random_state=np.random.default_rng(1)).as_quat()


def test_quat_to_matrix_and_back_match_scipy(quats: np.ndarray) -> None:
    m = geo.quat_to_matrix(quats)
    np.testing.assert_allclose(m, Rotation.from_quat(quats).as_matrix(), atol=1e-12)
    q = geo.matrix_to_quat(m)
    sign = np.sign(np.sum(q * quats, axis=1, keepdims=True))
    np.testing.assert_allclose(q, quats * sign, atol=1e-12)


def test_multiply_rotate_match_scipy(quats: np.ndarray) -> None:
    a, b = quats[:250], quats[250:]
    ab = geo.quat_multiply(a, b)
    ref = (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(ab * ref, axis=1)), 1.0, atol=1e-12)
    v = np.random.default_rng(2).normal(size=(250, 3))
    np.testing.assert_allclose(geo.quat_rotate(a, v), Rotation.from_quat(a).apply(v), atol=1e-12)


def test_rpy_round_trip_matches_scipy_zyx() -> None:
    rng = np.random.default_rng(3)
    rpy = np.column_stack([rng.uniform(-3, 3, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(-3, 3, 200)])
    q = geo.quat_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    ref = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(q * ref, axis=1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(geo.rpy_from_quat(q), rpy, atol=1e-9)


def test_rotvec_and_angle(quats: np.ndarray) -> None:
    rv = Rotation.from_quat(quats).as_rotvec()
    back = geo.quat_from_rotvec(rv)
    np.testing.assert_allclose(np.abs(np.sum(back * quats, axis=1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(geo.quat_angle(quats), np.linalg.norm(rv, axis=1), atol=1e-9)


def test_slerp_midpoint_and_ends() -> None:
    q0 = geo.quat_from_yaw(np.array([0.0]))
    q1 = geo.quat_from_yaw(np.array([1.0]))
    np.testing.assert_allclose(geo.yaw_from_quat(geo.slerp(q0, q1, np.array([0.5]))), [0.5], atol=1e-12)
    np.testing.assert_allclose(geo.slerp(q0, q1, np.array([0.0])), q0, atol=1e-12)
    np.testing.assert_allclose(geo.slerp(q0, q1, np.array([1.0])), q1, atol=1e-12)


def test_interpolate_pose_matches_scipy_slerp_and_linear_position(quats: np.ndarray) -> None:
    """Against scipy's Slerp (orientation) and numpy's interp (position), on uneven stamps."""
    rng = np.random.default_rng(7)
    n = 60
    t = np.cumsum(rng.integers(1_000_000, 50_000_000, n)).astype(np.int64)
    p = rng.normal(scale=20.0, size=(n, 3))
    q = quats[:n]
    tq = np.sort(rng.integers(t[0], t[-1], 400)).astype(np.int64)
    i1 = np.searchsorted(t, tq, side="right").clip(1, n - 1)
    p_i, q_i = geo.interpolate_pose(t, p, q, i1 - 1, i1, tq)
    ref_q = Slerp(t.astype(np.float64), Rotation.from_quat(q))(tq.astype(np.float64)).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(q_i * ref_q, axis=1)), 1.0, atol=1e-12)  # same rotation
    ref_p = np.stack([np.interp(tq, t, p[:, k]) for k in range(3)], axis=1)
    np.testing.assert_allclose(p_i, ref_p, rtol=0, atol=1e-9)


def test_interpolate_pose_ends_and_shared_stamps() -> None:
    """alpha 0 gives sample i0, alpha 1 sample i1 (same rotation), and a zero span gives i0 (no division)."""
    t = np.array([0, 100, 100, 300], np.int64)
    p = np.array([[0.0, 0, 0], [10.0, 0, 0], [99.0, 0, 0], [30.0, 0, 0]])
    q = geo.quat_from_yaw(np.array([0.0, 0.4, 2.0, 1.0]))
    i0, i1 = np.array([0, 0, 1, 2, 2]), np.array([1, 1, 2, 3, 3])
    p_i, q_i = geo.interpolate_pose(t, p, q, i0, i1, np.array([0, 25, 100, 200, 300], np.int64))
    np.testing.assert_allclose(p_i[:, 0], [0.0, 2.5, 10.0, 64.5, 30.0])
    np.testing.assert_allclose(geo.yaw_from_quat(q_i), [0.0, 0.1, 0.4, 1.5, 1.0], atol=1e-12)


def test_wrap_angle_range() -> None:
    a = np.array([np.pi, -np.pi, 3 * np.pi, 0.1, -0.1 - 2 * np.pi])
    np.testing.assert_allclose(geo.wrap_angle(a), [np.pi, np.pi, np.pi, 0.1, -0.1], atol=1e-12)


def test_compose_invert_relative() -> None:
    rng = np.random.default_rng(4)
    p = rng.normal(size=(50, 3))
    q = Rotation.random(50, random_state=rng).as_quat()
    pi, qi = geo.invert(p, q)
    pe, qe = geo.compose(p, q, pi, qi)
    np.testing.assert_allclose(pe, 0.0, atol=1e-12)
    np.testing.assert_allclose(geo.quat_angle(qe), 0.0, atol=1e-7)
    pr, qr = geo.relative(p[:-1], q[:-1], p[1:], q[1:])
    r_a = Rotation.from_quat(q[:-1])  # T_a^-1 T_b = (R_a^T R_b, R_a^T (p_b - p_a))
    np.testing.assert_allclose(pr, r_a.inv().apply(p[1:] - p[:-1]), atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_matrix(qr), (r_a.inv() * Rotation.from_quat(q[1:])).as_matrix(), atol=1e-12)


def test_ned_to_enu_hand_cases() -> None:
    # North 1, east 2, down 3 -> east 2, north 1, up -3.
    np.testing.assert_allclose(geo.ned_to_enu_vector(np.array([1.0, 2.0, 3.0])), [2.0, 1.0, -3.0])
    # A level vehicle heading north (NED yaw 0) heads north in ENU: yaw pi/2.
    for yaw_ned in (0.0, 0.3, np.pi / 2, -2.0):
        q = geo.ned_frd_to_enu_flu_quat(geo.quat_from_rpy(0.0, 0.0, yaw_ned))
        rpy = geo.rpy_from_quat(q)
        np.testing.assert_allclose(rpy[:2], 0.0, atol=1e-12)
        np.testing.assert_allclose(geo.wrap_angle(rpy[2] - (np.pi / 2 - yaw_ned)), 0.0, atol=1e-12)
    # Pitch up in FRD/NED (nose up, positive pitch) is nose up in FLU/ENU: negative pitch about FLU y (left).
    q = geo.ned_frd_to_enu_flu_quat(geo.quat_from_rpy(0.0, 0.2, 0.0))
    fwd = geo.quat_rotate(q, np.array([1.0, 0.0, 0.0]))
    assert fwd[2] > 0  # nose points up
    np.testing.assert_allclose(geo.rpy_from_quat(q)[1], -0.2, atol=1e-12)
    # Full rotation, not only yaw: the body forward/left/up axes map as vectors do.
    r = Rotation.random(20, random_state=np.random.default_rng(5)).as_quat()
    q_enu = geo.ned_frd_to_enu_flu_quat(r)
    v_flu = np.array([0.3, -1.2, 0.7])
    world_ned = geo.quat_rotate(r, geo.frd_to_flu_vector(v_flu))
    np.testing.assert_allclose(geo.quat_rotate(q_enu, v_flu), geo.ned_to_enu_vector(world_ned), atol=1e-12)
    # Self-inverse.
    np.testing.assert_allclose(np.abs(np.sum(geo.ned_frd_to_enu_flu_quat(q_enu) * r, axis=1)), 1.0, atol=1e-12)


def test_geodetic_round_trip_and_scale() -> None:
    lat0, lon0 = 42.294319, -83.223275
    enu = np.array([[0.0, 0.0, 0.0], [1000.0, 0.0, 0.0], [0.0, 1000.0, 0.0], [-350.0, 820.0, 12.0]])
    lla = geo.enu_to_geodetic(enu, lat0, lon0)
    np.testing.assert_allclose(geo.geodetic_to_enu(lla[:, 0], lla[:, 1], lla[:, 2], lat0, lon0), enu, atol=1e-6)
    # 1 km north is about 1/111.1 degrees of latitude at this latitude.
    assert abs((lla[2, 0] - lat0) - 1000.0 / 111_080.0) < 2e-5


def test_trajectory_transformed_and_select() -> None:
    t = np.arange(5, dtype=np.int64) * 10**8
    p = np.column_stack([np.arange(5.0), np.zeros(5), np.zeros(5)])
    q = np.tile([0.0, 0.0, 0.0, 1.0], (5, 1))
    cov = np.tile(np.diag([1.0, 4.0, 9.0, 0.1, 0.2, 0.3]), (5, 1, 1))
    tr = Trajectory(t, p, q, cov)
    rot = geo.quat_from_yaw(np.pi / 2)
    out = tr.transformed(np.array([10.0, 0.0, 0.0]), rot)
    np.testing.assert_allclose(out.p[:, 0], 10.0, atol=1e-12)
    np.testing.assert_allclose(out.p[:, 1], np.arange(5.0), atol=1e-12)
    np.testing.assert_allclose(np.diagonal(out.cov[0])[:3], [4.0, 1.0, 9.0], atol=1e-12)
    assert len(tr.window(10**8, 3 * 10**8)) == 3
    assert tr.path_length() == pytest.approx(4.0)
