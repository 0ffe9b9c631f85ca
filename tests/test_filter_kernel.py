"""Unit tests of the compiled EKF kernel: model and Jacobian, correction algebra, gating, clamping, wrap, init."""

from __future__ import annotations

import numpy as np
import pytest
from kernelcalls import correct, fill_transfer, predict, run_ops

from toolkit.filter import kernel as K


def _state(rng: np.random.Generator) -> np.ndarray:
    x = rng.normal(size=15)
    x[3:6] = rng.uniform(-1.2, 1.2, size=3)  # angles away from the pitch singularity and the wrap
    return x


def _f(x: np.ndarray, dt: float) -> np.ndarray:
    a = np.eye(15)
    fill_transfer(x, dt, a)
    return a @ x


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = _state(rng)
        dt = rng.uniform(0.005, 0.5)
        a = np.eye(15)
        j = np.zeros((15, 15))
        fill_transfer(x, dt, a, j)
        num = np.zeros((15, 15))
        h = 1e-6
        for k in range(15):
            e = np.zeros(15)
            e[k] = h
            num[:, k] = (_f(x + e, dt) - _f(x - e, dt)) / (2 * h)
        np.testing.assert_allclose(j, num, rtol=1e-6, atol=1e-7)


def test_ros_jacobian_differs_only_in_its_known_sign_defect():
    rng = np.random.default_rng(7)
    x = _state(rng)
    dt = 0.1
    a = np.eye(15)
    j, jr = np.zeros((15, 15)), np.zeros((15, 15))
    fill_transfer(x, dt, a, j, False)
    fill_transfer(x, dt, a, jr, True)
    diff = np.argwhere(j != jr)
    assert diff.tolist() == [[K.YAW, K.PITCH]]
    tp, cpi, cr = np.tan(x[4]), 1 / np.cos(x[4]), np.cos(x[3])
    assert j[K.YAW, K.PITCH] - jr[K.YAW, K.PITCH] == pytest.approx(2 * cr * tp * cpi * x[K.VYAW] * dt)


def test_transfer_function_is_the_omnidirectional_model():
    # position += R(rpy) (v dt + a dt^2 / 2), Euler-rate kinematics, v += a dt
    from toolkit import geometry as geo

    rng = np.random.default_rng(2)
    x = _state(rng)
    dt = 0.1
    y = _f(x, dt)
    r = geo.quat_to_matrix(geo.quat_from_rpy(*x[3:6]))
    np.testing.assert_allclose(y[0:3], x[0:3] + r @ (x[6:9] * dt + 0.5 * x[12:15] * dt * dt), atol=1e-12)
    ro, pi = x[3], x[4]
    e = np.array(
        [
            [1, np.sin(ro) * np.tan(pi), np.cos(ro) * np.tan(pi)],
            [0, np.cos(ro), -np.sin(ro)],
            [0, np.sin(ro) / np.cos(pi), np.cos(ro) / np.cos(pi)],
        ]
    )
    np.testing.assert_allclose(y[3:6], x[3:6] + e @ x[9:12] * dt, atol=1e-12)
    np.testing.assert_allclose(y[6:9], x[6:9] + x[12:15] * dt, atol=1e-12)
    np.testing.assert_allclose(y[9:15], x[9:15], atol=0)


def test_predict_propagates_covariance_and_wraps():
    rng = np.random.default_rng(3)
    x = _state(rng)
    x[5] = 3.1
    x[11] = 2.0  # yaw rate pushes yaw past pi
    m = rng.normal(size=(15, 15))
    P = m @ m.T + np.eye(15)
    Q = np.diag(K.DEFAULT_PROCESS_NOISE_DIAG)
    dt = 0.05
    a = np.eye(15)
    j = np.zeros((15, 15))
    fill_transfer(x, dt, a, j)
    want_x = a @ x
    want_x[3:6] = (want_x[3:6] + np.pi) % (2 * np.pi) - np.pi
    want_P = j @ P @ j.T + dt * Q
    xx, PP = x.copy(), P.copy()
    predict(xx, PP, dt, Q, False)
    np.testing.assert_allclose(xx, want_x, atol=1e-12)
    assert -np.pi <= xx[5] <= np.pi and xx[5] < 0  # wrapped
    np.testing.assert_allclose(PP, want_P, rtol=1e-12, atol=1e-12)


def test_dynamic_process_noise_scales_the_pose_block_by_speed_squared():
    x = np.zeros(15)
    x[6:12] = [1.0, 2.0, 0.0, 0.0, 0.0, 2.0]  # |v| = 3 over the six velocities
    P = np.eye(15) * 0.1
    Q = np.diag(K.DEFAULT_PROCESS_NOISE_DIAG)
    dt = 0.01
    a = np.eye(15)
    j = np.zeros((15, 15))
    fill_transfer(x, dt, a, j)
    qd = Q.copy()
    qd[:6, :6] *= 9.0
    want = j @ P @ j.T + dt * qd
    PP = P.copy()
    predict(x.copy(), PP, dt, Q, True)
    np.testing.assert_allclose(PP, want, rtol=1e-12, atol=1e-14)


def _reference_correct(x, P, z, idx, R):
    """Textbook Kalman update with the Joseph form, written out with numpy."""
    H = np.zeros((len(idx), 15))
    H[np.arange(len(idx)), idx] = 1
    S = H @ P @ H.T + R
    Kg = P @ H.T @ np.linalg.inv(S)
    y = z[idx] - x[idx]
    for k, i in enumerate(idx):
        if i in (3, 4, 5):
            y[k] = (y[k] + np.pi) % (2 * np.pi) - np.pi
    G = np.eye(15) - Kg @ H
    return x + Kg @ y, G @ P @ G.T + Kg @ R @ Kg.T, y @ np.linalg.inv(S) @ y


def _meas(z, mask, cov6, off=0):
    return z, np.asarray(mask, bool), cov6, off, np.zeros(15)


def test_correct_equals_reference_and_filterpy():
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(4)
    x = _state(rng) * 0.1
    m = rng.normal(size=(15, 15))
    P = m @ m.T * 0.1 + np.eye(15) * 0.01
    z = x + rng.normal(size=15) * 0.2
    mask = np.zeros(15, bool)
    mask[[0, 1, 5]] = True
    c = rng.normal(size=(6, 6)) * 0.05
    cov6 = c @ c.T + np.eye(6) * 0.01
    idx = np.array([0, 1, 5])
    R = cov6[np.ix_(idx, idx)]
    want_x, want_P, want_d2 = _reference_correct(x, P, z, idx, R)
    xx, PP = x.copy(), P.copy()
    innov = np.zeros(15)
    st, d2 = correct(xx, PP, *_meas(z, mask, cov6), np.inf, innov)
    assert st == K.ST_FUSED
    np.testing.assert_allclose(xx, want_x, atol=1e-12)
    np.testing.assert_allclose(PP, want_P, atol=1e-12)
    assert d2 == pytest.approx(want_d2, rel=1e-10)
    assert np.isnan(innov[2]) and innov[0] == pytest.approx(z[0] - x[0])
    # filterpy on the identical linear problem
    kf = KalmanFilter(dim_x=15, dim_z=3)
    kf.x = x.copy().reshape(15, 1)
    kf.P = P.copy()
    kf.H = np.zeros((3, 15))
    kf.H[np.arange(3), idx] = 1
    kf.R = R
    kf.update(z[idx].reshape(3, 1))
    np.testing.assert_allclose(xx, kf.x.ravel(), atol=1e-12)
    np.testing.assert_allclose(PP, kf.P, atol=1e-12)


def test_predict_matches_filterpy_on_a_linear_step():
    # at rest with level attitude the model is linear: J == A, filterpy's predict is F P F^T + Q
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(5)
    x = np.zeros(15)
    x[0:3] = rng.normal(size=3)
    m = rng.normal(size=(15, 15))
    P = m @ m.T * 0.1
    Q = np.diag(K.DEFAULT_PROCESS_NOISE_DIAG)
    dt = 0.02
    a = np.eye(15)
    fill_transfer(x, dt, a)
    kf = KalmanFilter(dim_x=15, dim_z=1)
    kf.x = x.reshape(15, 1).copy()
    kf.P = P.copy()
    kf.F = a
    kf.Q = dt * Q
    kf.predict()
    xx, PP = x.copy(), P.copy()
    predict(xx, PP, dt, Q, False)
    np.testing.assert_allclose(xx, kf.x.ravel(), atol=1e-12)
    np.testing.assert_allclose(PP, kf.P, rtol=1e-12, atol=1e-13)


def test_mahalanobis_gate_rejects_whole_measurement():
    x = np.zeros(15)
    P = np.eye(15)
    z = np.zeros(15)
    z[0] = 10.0  # innovation 10, S = 1 + 1 = 2 -> d2 = 50
    mask = np.zeros(15, bool)
    mask[[0, 1]] = True
    cov6 = np.eye(6)
    for thr, status in ((7.0, K.ST_GATED), (7.1, K.ST_FUSED)):  # 7^2 = 49 < 50 <= 7.1^2
        xx, PP = x.copy(), P.copy()
        st, d2 = correct(xx, PP, *_meas(z, mask, cov6), thr, np.zeros(15))
        assert st == status
        assert d2 == pytest.approx(50.0)
        if status == K.ST_GATED:
            assert np.array_equal(xx, x) and np.array_equal(PP, P)
        else:
            assert xx[0] == pytest.approx(5.0)


def test_measurement_variance_is_made_positive_and_clamped():
    x = np.zeros(15)
    P = np.eye(15) * 1e-12
    z = np.zeros(15)
    z[[0, 1]] = 1.0
    mask = np.zeros(15, bool)
    mask[[0, 1]] = True
    cov6 = np.zeros((6, 6))
    cov6[0, 0] = -0.5  # negative: absolute value used
    cov6[1, 1] = 0.0  # zero: clamped to 1e-9
    xx, PP = x.copy(), P.copy()
    correct(xx, PP, *_meas(z, mask, cov6), np.inf, np.zeros(15))
    want_x, want_P, _ = _reference_correct(x, P, z, np.array([0, 1]), np.diag([0.5, 1e-9]))
    np.testing.assert_allclose(xx, want_x, rtol=1e-9)
    np.testing.assert_allclose(PP, want_P, rtol=1e-9, atol=1e-24)
    assert xx[1] == pytest.approx(1e-12 / (1e-12 + 1e-9))


def test_nonfinite_entries_are_left_out_of_the_update():
    x = np.zeros(15)
    P = np.eye(15)
    z = np.zeros(15)
    z[0] = np.nan
    z[1] = 2.0
    mask = np.zeros(15, bool)
    mask[[0, 1]] = True
    cov6 = np.eye(6)
    xx, PP = x.copy(), P.copy()
    st, _ = correct(xx, PP, *_meas(z, mask, cov6), np.inf, np.zeros(15))
    assert st == K.ST_FUSED and xx[0] == 0.0 and xx[1] == pytest.approx(1.0)
    z[1] = np.inf
    st, _ = correct(xx, PP, *_meas(z, mask, cov6), np.inf, np.zeros(15))
    assert st == K.ST_EMPTY


def test_angle_innovation_and_state_wrap():
    x = np.zeros(15)
    x[5] = 3.1
    P = np.eye(15)
    z = np.zeros(15)
    z[5] = -3.1
    mask = np.zeros(15, bool)
    mask[5] = True
    innov = np.zeros(15)
    correct(x, P, *_meas(z, mask, np.eye(6)), np.inf, innov)
    assert innov[5] == pytest.approx(2 * np.pi - 6.2)  # +0.083, not -6.2
    # halfway between 3.1 and -3.1 across pi: the state is wrapped into [-pi, pi]
    assert abs(abs(x[5]) - np.pi) < 1e-9 and -np.pi <= x[5] <= np.pi
    assert K.clamp_rotation(3 * np.pi + 0.5) == pytest.approx(-np.pi + 0.5)
    assert K.clamp_rotation(-7.0) == pytest.approx(-7.0 + 2 * np.pi)


def _run(ops, t, z, mask, cov6, x0=None, P0=None, dex=None, n_pub=10):
    n = len(t)
    code = np.array([o[0] for o in ops], np.int8)
    arg = np.array([o[1] for o in ops], np.int64)
    tt = np.array([o[2] if len(o) > 2 else 0 for o in ops], np.int64)
    out = (np.zeros(n_pub, np.int64), np.zeros((n_pub, 15)), np.zeros((n_pub, 6, 6)), np.zeros((n_pub, 6, 6)))
    d = (np.zeros((n, 15)), np.zeros(n), np.zeros(n, np.int8))
    npub = run_ops(
        code,
        arg,
        tt,
        np.asarray(t, np.int64),
        [z],
        [mask],
        [cov6],
        [np.zeros(n, np.int64)],  # one stream; flags 0
        np.zeros(n, np.int64),  # stream
        np.arange(n, dtype=np.int64),  # row
        np.zeros(1, np.int64),  # block offset
        np.zeros((1, 15)) if dex is None else dex,
        np.zeros((1, 3)),
        np.full(1, np.inf),
        np.zeros(15) if x0 is None else x0,
        np.eye(15) * 1e-9 if P0 is None else P0,
        np.diag(K.DEFAULT_PROCESS_NOISE_DIAG),
        False,
        False,
        9.80665,
        4,
        False,
        *out,
        *d,
    )
    return npub, out, d


def test_first_measurement_initializes_measured_entries_only():
    z = np.zeros((2, 15))
    z[0, [0, 1, 5]] = [3.0, 4.0, 0.5]
    z[1, [0, 1, 5]] = [3.0, 4.0, 0.5]
    mask = np.zeros((2, 15), bool)
    mask[:, [0, 1, 5]] = True
    c = np.diag([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    c[0, 1] = c[1, 0] = 0.05
    cov6 = np.stack([c, c])
    x0 = np.full(15, 7.0)
    npub, out, d = _run([(K.OP_PROCESS, 0), (K.OP_PUBLISH, 0)], [100, 200], z, mask, cov6, x0=x0)
    assert npub == 1 and d[2][0] == K.ST_INIT
    x = out[1][0]
    assert x[0] == 3.0 and x[1] == 4.0 and x[5] == 0.5
    assert x[2] == 7.0 and x[6] == 7.0  # untouched entries keep the initial state
    pc = out[2][0]
    assert pc[0, 0] == 0.1 and pc[0, 1] == 0.05 and pc[5, 5] == 0.6
    assert pc[2, 2] == 1e-9 and pc[0, 5] == 0.0  # unmeasured and cross terms keep initial_estimate_covariance
    assert out[0][0] == 100


def test_older_measurement_is_corrected_without_prediction():
    z = np.zeros((3, 15))
    z[:, 0] = [0.0, 1.0, 2.0]
    mask = np.zeros((3, 15), bool)
    mask[:, 0] = True
    cov6 = np.tile(np.eye(6), (3, 1, 1))
    P0 = np.eye(15)
    ops = [(K.OP_PROCESS, 0), (K.OP_PROCESS, 2), (K.OP_PUBLISH, 0), (K.OP_PROCESS, 1), (K.OP_PUBLISH, 1)]
    npub, out, _ = _run(ops, [0, 10**9, 2 * 10**9], z, mask, cov6, P0=P0)
    assert npub == 2
    assert out[0][0] == 2 * 10**9 and out[0][1] == 2 * 10**9  # last time does not go back
    # the late one changed the covariance only through the correction (no predict): P shrinks
    assert out[2][1][0, 0] < out[2][0][0, 0]


def test_save_restore_round_trip():
    z = np.zeros((2, 15))
    z[:, 0] = [1.0, 5.0]
    mask = np.zeros((2, 15), bool)
    mask[:, 0] = True
    cov6 = np.tile(np.eye(6), (2, 1, 1))
    ops = [
        (K.OP_PROCESS, 0),
        (K.OP_SAVE, 0),
        (K.OP_PUBLISH, 0),
        (K.OP_PROCESS, 1),
        (K.OP_RESTORE, 0),
        (K.OP_PUBLISH, 1),
    ]
    npub, out, _ = _run(ops, [0, 10**9], z, mask, cov6)
    assert npub == 2
    np.testing.assert_array_equal(out[1][0], out[1][1])
    np.testing.assert_array_equal(out[2][0], out[2][1])
    assert out[0][1] == 0
