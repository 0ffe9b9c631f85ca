"""The factor-graph smoother (toolkit.smooth) against independent references."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gtsam")

from toolkit.smooth.factors import motion_model
from toolkit.smooth.model import STATE_DIM, PoseMeasurements, Problem, SmootherSettings
from toolkit.smooth.solve import smooth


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


def _small_problem(rng, n_k=40, hz=10.0, outliers=0):
    """Keyframes at `hz`; raw poses (biased, 6-DoF, 25 Hz) and perceived poses (x, y, yaw only, 17 Hz) between
    them, off the keyframe stamps; a few gross outliers in the perceived x, y."""
    step = round(1e9 / hz)
    t_k = np.arange(n_k, dtype=np.int64) * step
    span = t_k[-1]

    def stream(rate_hz, sigma):
        t = np.arange(0, span, round(1e9 / rate_hz), dtype=np.int64) + 3_000_000
        ts = t * 1e-9
        truth = np.stack([8 * ts, 1.5 * ts, 0.1 * ts, 0 * ts, 0 * ts, 0.2 * ts], axis=1)
        return t, truth + sigma * rng.standard_normal((len(t), 6))

    t_r, z_r = stream(25.0, 0.5)
    t_p, z_p = stream(17.0, 0.2)
    z_p[rng.choice(len(t_p), outliers, replace=False), :2] += 8.0
    cov_r = np.broadcast_to(np.diag([0.25, 0.25, 0.25, 0.01, 0.01, 0.01]), (len(t_r), 6, 6)).copy()
    cov_p = np.broadcast_to(np.diag([0.04, 0.05, 1.0, 1.0, 1.0, 0.02]), (len(t_p), 6, 6)).copy()
    cov_p[:, 0, 1] = cov_p[:, 1, 0] = 0.01  # a correlated x-y block
    raw = PoseMeasurements("raw", t_r, z_r, cov_r, np.ones(6, bool), biased=True)
    perc = PoseMeasurements("perception", t_p, z_p, cov_p, np.array([1, 1, 0, 0, 0, 1], bool))
    settings = SmootherSettings(keyframe_hz=hz, covariance_rate_hz=hz, raw_bias_tau_s=(5.0,) * 6)
    prior_mean = np.zeros(STATE_DIM)
    prior_cov = np.diag(np.r_[np.full(6, 0.01), np.full(6, 100.0), np.square(settings.raw_bias_sigma)])
    return Problem(t_k, (raw, perc), prior_mean, prior_cov), settings


def _dense_reference(problem, settings):
    """The same model as one dense weighted least-squares problem, solved with numpy (no gtsam)."""
    t_k = problem.keyframe_t_ns
    n = len(t_k)
    rows_a, rows_b = [], []

    def add(block_rows, rhs):
        rows_a.append(block_rows)
        rows_b.append(rhs)

    w0 = np.linalg.inv(np.linalg.cholesky(problem.prior_cov))
    a = np.zeros((STATE_DIM, n * STATE_DIM))
    a[:, :STATE_DIM] = w0
    add(a, w0 @ problem.prior_mean)
    for k in range(1, n):
        f, q = motion_model(settings, (t_k[k] - t_k[k - 1]) * 1e-9)
        wq = np.linalg.inv(np.linalg.cholesky(q))
        a = np.zeros((STATE_DIM, n * STATE_DIM))
        a[:, (k - 1) * STATE_DIM : k * STATE_DIM] = -wq @ f
        a[:, k * STATE_DIM : (k + 1) * STATE_DIM] = wq
        add(a, np.zeros(STATE_DIM))
    for m in problem.measurements:
        idx = np.flatnonzero(m.mask)
        for t, z, c in zip(m.t_ns, m.z, m.cov, strict=True):
            k = int(np.argmin(np.abs(t_k - t)))
            dt = (t - t_k[k]) * 1e-9
            h = np.hstack([np.eye(6), dt * np.eye(6), (1.0 if m.biased else 0.0) * np.eye(6)])[idx]
            w = np.linalg.inv(np.linalg.cholesky(c[np.ix_(idx, idx)]))
            a = np.zeros((len(idx), n * STATE_DIM))
            a[:, k * STATE_DIM : (k + 1) * STATE_DIM] = w @ h
            add(a, w @ z[idx])
    a, b = np.vstack(rows_a), np.concatenate(rows_b)
    x = np.linalg.lstsq(a, b, rcond=None)[0].reshape(n, STATE_DIM)
    cov = np.linalg.inv(a.T @ a)
    return x, np.stack(
        [cov[k * STATE_DIM : (k + 1) * STATE_DIM, k * STATE_DIM : (k + 1) * STATE_DIM] for k in range(n)]
    )


@pytest.mark.parametrize("path", ["linear", "custom", "per_measurement"])
def test_off_keyframe_biased_masked_measurements_equal_dense_least_squares(path):
    problem, settings = _small_problem(np.random.default_rng(5))
    x, cov = _dense_reference(problem, settings)
    sol = smooth(problem, settings, path=path)
    assert sol.converged and sol.num_measurements == sum(len(m) for m in problem.measurements)
    np.testing.assert_allclose(sol.state, x, rtol=0, atol=1e-7)
    np.testing.assert_allclose(sol.covariance, cov[sol.covariance_rows], rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_reweighting_reaches_gtsams_own_robust_optimum(loss):
    """The linear path's IRLS and the custom path's in-factor weights against gtsam's noiseModel.Robust
    (one factor per measurement): the same optimum; and the outliers move it far less than without a loss."""
    import dataclasses

    problem, settings = _small_problem(np.random.default_rng(8), outliers=6)
    settings = dataclasses.replace(settings, robust=loss, robust_k=2.0)
    ref = smooth(problem, settings, path="per_measurement")
    for path in ("linear", "custom"):
        sol = smooth(problem, settings, path=path)
        assert sol.converged or path == "custom"  # the custom path's LM creeps (linear rate) to its step test
        np.testing.assert_allclose(sol.state[:, :6], ref.state[:, :6], rtol=0, atol=2e-6)
        assert sol.final_error == pytest.approx(ref.final_error, rel=1e-8)
    clean, _ = _small_problem(np.random.default_rng(8), outliers=0)
    plain = smooth(problem, dataclasses.replace(settings, robust="none"))
    truthish = smooth(clean, dataclasses.replace(settings, robust="none"))
    off_plain = np.abs(plain.state[:, :2] - truthish.state[:, :2]).max()
    off_robust = np.abs(ref.state[:, :2] - truthish.state[:, :2]).max()
    assert off_robust < 0.3 * off_plain


def test_fixed_lag_estimate_is_the_batch_solution_of_the_data_up_to_the_lag():
    """Linear-Gaussian: iSAM2's fixed-lag estimate of keyframe k (read as it leaves the window) is the batch
    smoother of the keyframes up to k + lag, at k; with a lag longer than the run it is the batch solution."""
    import dataclasses

    problem, settings = _small_problem(np.random.default_rng(11))
    lag_s = 0.8
    fl = smooth(problem, dataclasses.replace(settings, solver="fixed_lag", lag_s=lag_s))
    t_k = problem.keyframe_t_ns
    for k in (5, 17, 30):
        # the keyframes present when k was read: those up to the first stamp >= t_k + lag
        last = int(np.searchsorted(t_k, t_k[k] + round(lag_s * 1e9)))
        cut = t_k[: last + 1]
        meas = tuple(
            PoseMeasurements(m.name, m.t_ns[keep], m.z[keep], m.cov[keep], m.mask, m.biased)
            for m in problem.measurements
            for keep in [m.t_ns <= cut[-1] + (cut[-1] - cut[-2]) // 2]
        )
        part = smooth(Problem(cut, meas, problem.prior_mean, problem.prior_cov), settings)
        np.testing.assert_allclose(fl.state[k], part.state[k], rtol=0, atol=1e-6)
    whole = smooth(problem, dataclasses.replace(settings, solver="fixed_lag", lag_s=100.0))
    batch = smooth(problem, settings)
    np.testing.assert_allclose(whole.state, batch.state, rtol=0, atol=1e-6)
    np.testing.assert_allclose(whole.covariance, batch.covariance, rtol=1e-5, atol=1e-9)


def test_bad_input_is_a_one_line_error(monkeypatch):
    from toolkit.errors import ConfigError, DependencyError, InputError

    problem, settings = _small_problem(np.random.default_rng(1))
    empty = tuple(
        PoseMeasurements(m.name, m.t_ns[:0], m.z[:0], m.cov[:0], m.mask, m.biased) for m in problem.measurements
    )
    with pytest.raises(InputError, match="no perceived poses and no raw poses"):
        Problem(problem.keyframe_t_ns, empty, problem.prior_mean, problem.prior_cov)
    for lag in (0.0, -1.0):
        with pytest.raises(ConfigError, match="lag must be > 0"):
            SmootherSettings(solver="fixed_lag", lag_s=lag)
    with pytest.raises(ConfigError, match=r"smoother\.solver"):
        SmootherSettings(solver="ukf")
    monkeypatch.setitem(__import__("sys").modules, "gtsam", None)  # import gtsam -> ImportError
    with pytest.raises(DependencyError) as err:
        smooth(problem, settings)
    assert "pip install 'gtsam>=4.3'" in str(err.value) and "\n" not in str(err.value)


def test_not_converged_is_reported_with_its_final_error():
    import dataclasses

    problem, settings = _small_problem(np.random.default_rng(8), outliers=6)
    sol = smooth(problem, dataclasses.replace(settings, robust="cauchy", robust_k=1.0, max_iterations=1))
    assert not sol.converged and sol.iterations == 4
    assert "did NOT converge" in sol.message() and f"{sol.final_error:.6g}" in sol.message()
    assert np.isfinite(sol.state).all() and sol.final_error < sol.initial_error
