"""The factor-graph smoother (toolkit.smooth) against independent references."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gtsam")

from toolkit.smooth.factors import motion_model  # noqa: E402
from toolkit.smooth.model import STATE_DIM, PoseMeasurements, Problem, SmootherSettings  # noqa: E402
from toolkit.smooth.solve import smooth  # noqa: E402


def _cv_truth(rng, n, dt, q):
    """A planar constant-velocity track with white acceleration of PSD q (the exact discretization)."""
    f = np.array([[1, dt], [0, 1]])
    qm = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    lq = np.linalg.cholesky(qm)
    x = np.zeros((n, 2, 2))  # step, axis, (pos, vel)
    x[0] = [[0.0, 8.0], [0.0, 1.0]]
    for k in range(1, n):
        for a in range(2):
            x[k, a] = f @ x[k - 1, a] + lq @ rng.standard_normal(2)
    return x


def _rts(zs, r, f, qm, m0, p0):
    """A Rauch-Tung-Striebel smoother written from the textbook (Kalman forward pass, backward pass)."""
    n = len(zs)
    d = len(m0)
    h = np.zeros((2, d))
    h[0, 0] = h[1, 2] = 1.0  # measured: x, y (state x, vx, y, vy)
    mf = np.zeros((n, d))
    pf = np.zeros((n, d, d))
    mp = np.zeros((n, d))
    pp = np.zeros((n, d, d))
    m, p = m0, p0
    for k in range(n):
        if k:
            m, p = f @ m, f @ p @ f.T + qm
        mp[k], pp[k] = m, p
        s = h @ p @ h.T + r
        gain = p @ h.T @ np.linalg.inv(s)
        m = m + gain @ (zs[k] - h @ m)
        p = (np.eye(d) - gain @ h) @ p
        mf[k], pf[k] = m, p
    ms, ps = mf.copy(), pf.copy()
    for k in range(n - 2, -1, -1):
        c = pf[k] @ f.T @ np.linalg.inv(pp[k + 1])
        ms[k] = mf[k] + c @ (ms[k + 1] - mp[k + 1])
        ps[k] = pf[k] + c @ (ps[k + 1] - pp[k + 1]) @ c.T
    return ms, ps


def test_linear_gaussian_batch_equals_rts():
    rng = np.random.default_rng(3)
    n, dt, q, sigma = 120, 0.1, 0.5, 0.4
    truth = _cv_truth(rng, n, dt, q)
    t_ns = np.arange(n, dtype=np.int64) * 100_000_000
    zxy = truth[:, :, 0] + sigma * rng.standard_normal((n, 2))
    settings = SmootherSettings(accel_psd=(q,) * 6, keyframe_hz=10.0, covariance_rate_hz=10.0)
    # z, roll, pitch, yaw are measured too (each its own decoupled problem), so that nothing is unobserved
    z = 0.05 * rng.standard_normal((n, 6))
    z[:, :2] = zxy
    cov = np.broadcast_to(np.diag([sigma**2, sigma**2, 0.01, 0.01, 0.01, 0.01]), (n, 6, 6)).copy()
    meas = PoseMeasurements("pos", t_ns, z, cov, np.ones(6, bool))
    m0_xy = np.array([0.0, 8.0, 0.0, 1.0])
    p0_xy = np.diag([1.0, 4.0, 1.0, 4.0])
    prior_mean = np.zeros(STATE_DIM)
    prior_mean[[0, 6, 1, 7]] = m0_xy
    prior_cov = np.diag(np.r_[np.ones(12), np.square(settings.raw_bias_sigma)])
    idx = [0, 6, 1, 7]
    prior_cov[np.ix_(idx, idx)] = p0_xy
    sol = smooth(Problem(t_ns, (meas,), prior_mean, prior_cov), settings)
    assert sol.converged
    # the independent reference, state (x, vx, y, vy)
    f2, q2 = np.array([[1, dt], [0, 1]]), q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    f = np.kron(np.eye(2), f2)
    qm = np.kron(np.eye(2), q2)
    ms, ps = _rts(zxy, np.eye(2) * sigma**2, f, qm, m0_xy, p0_xy)
    np.testing.assert_allclose(sol.state[:, idx], ms, rtol=0, atol=1e-9)
    assert len(sol.covariance_rows) == n
    np.testing.assert_allclose(sol.covariance[:, idx][:, :, idx], ps, rtol=0, atol=1e-9)
    # and the smoother's own discretization is the reference's
    fm, qmm = motion_model(settings, dt)
    np.testing.assert_allclose(fm[np.ix_(idx, idx)], f, atol=1e-15)
    np.testing.assert_allclose(qmm[np.ix_(idx, idx)], qm, atol=1e-15)
