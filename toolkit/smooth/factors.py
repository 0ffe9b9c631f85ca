"""The smoother's factors as arrays: motion prior, prior, measurement rows, robust weights (no gtsam here).

Every factor's residual is whitened here (so gtsam sees unit noise): r = W (h(s) - z) with W the inverse
Cholesky factor of the covariance. Measurement j at time t_j is attached to its nearest keyframe k:
h(s_k) = pose_k + (t_j - t_k) rate_k (+ bias_k for the raw poses), linear in s_k.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo
from toolkit.smooth.model import ANGLES, BIAS, POSE, POSE_DIM, RATE, STATE_DIM, PoseMeasurements, SmootherSettings


def inverse_sqrt(cov: np.ndarray) -> np.ndarray:
    """W with W^T W = cov^-1 (W = L^-1, cov = L L^T), for one (n, n) or a stack (M, n, n) of covariances."""
    chol = np.linalg.cholesky(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    eye = np.broadcast_to(np.eye(cov.shape[-1]), cov.shape)
    return np.linalg.solve(chol, eye)


def motion_model(settings: SmootherSettings, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of one keyframe step: constant velocity with white acceleration per pose coordinate
    (PSD q: Q_pp = q dt^3/3, Q_pr = q dt^2/2, Q_rr = q dt), and the raw-pose error as a first-order
    Gauss-Markov process (phi = exp(-dt/tau), variance sigma^2 (1 - phi^2))."""
    q = np.asarray(settings.accel_psd, np.float64)
    sigma = np.asarray(settings.raw_bias_sigma, np.float64)
    tau = np.asarray(settings.raw_bias_tau_s, np.float64)
    phi = np.exp(-dt_s / tau)
    f = np.eye(STATE_DIM)
    f[POSE, RATE] = np.eye(POSE_DIM) * dt_s
    f[BIAS, BIAS] = np.diag(phi)
    qm = np.zeros((STATE_DIM, STATE_DIM))
    qm[POSE, POSE] = np.diag(q * dt_s**3 / 3)
    qm[POSE, RATE] = qm[RATE, POSE] = np.diag(q * dt_s**2 / 2)
    qm[RATE, RATE] = np.diag(q * dt_s)
    # a constant offset (tau = inf) still gets a tiny variance so that the step stays invertible
    qm[BIAS, BIAS] = np.diag(np.maximum(sigma**2 * (1.0 - phi**2), (1e-9 * sigma) ** 2))
    return f, qm


@dataclass(frozen=True, eq=False)
class MeasurementRows:
    """All measurements of all streams, sorted by keyframe: what the measurement factors read.

    start[k]:start[k+1] are the rows of keyframe k."""

    key: np.ndarray  # (M,) keyframe index
    dt_s: np.ndarray  # (M,) t_j - t_k
    z: np.ndarray  # (M, 6), yaw on the branch of the state
    whiten: np.ndarray  # (M, 6, 6): W, zero rows for unmeasured coordinates
    biased: np.ndarray  # (M,) float 0/1
    jacobian: np.ndarray  # (M, 6, 18): W [I, dt I, biased I]
    start: np.ndarray  # (K + 1,)
    stream: np.ndarray  # (M,) index of the stream the row came from

    def rows(self, k: int) -> slice:
        return slice(int(self.start[k]), int(self.start[k + 1]))


def masked_whitening(cov: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(M, 6, 6) W of the measured coordinates' covariance block, embedded (zero rows and columns elsewhere)."""
    idx = np.flatnonzero(mask)
    out = np.zeros((len(cov), POSE_DIM, POSE_DIM))
    if len(idx) == 0 or len(cov) == 0:
        return out
    block = cov[:, idx[:, None], idx[None, :]]
    out[:, idx[:, None], idx[None, :]] = inverse_sqrt(block)
    return out


def unwrap_yaw(t_ns: np.ndarray, yaw: np.ndarray, ref_t_ns: np.ndarray, ref_yaw: np.ndarray) -> np.ndarray:
    """yaw moved by multiples of 2 pi onto the branch of the continuous reference (interpolated at t_ns)."""
    ref = np.interp(t_ns.astype(np.float64), ref_t_ns.astype(np.float64), ref_yaw)
    return yaw + 2 * np.pi * np.round((ref - yaw) / (2 * np.pi))


def yaw_reference(measurements: tuple[PoseMeasurements, ...], start_yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """A continuous yaw over time from the stream with the smallest yaw noise (np.unwrap of it), on the branch
    of the prior's start yaw: every stream's yaw is put on its branch."""
    usable = [m for m in measurements if len(m) and m.mask[5]]
    if not usable:
        return np.array([0, 1], np.int64), np.array([start_yaw, start_yaw])
    best = min(usable, key=lambda m: float(np.median(m.cov[:, 5, 5])))
    order = np.argsort(best.t_ns, kind="stable")
    t, yaw = best.t_ns[order], np.unwrap(best.z[order, 5])
    yaw = yaw + 2 * np.pi * np.round((start_yaw - yaw[0]) / (2 * np.pi))
    return t, yaw


def measurement_rows(
    keyframe_t_ns: np.ndarray, measurements: tuple[PoseMeasurements, ...], start_yaw: float
) -> MeasurementRows:
    """Every measurement attached to its nearest keyframe, whitened, sorted by keyframe (vectorized)."""
    ref_t, ref_yaw = yaw_reference(measurements, start_yaw)
    # a measurement belongs to its nearest keyframe: up to half a step beyond the first and the last one
    t0 = int(keyframe_t_ns[0]) - int(keyframe_t_ns[1] - keyframe_t_ns[0]) // 2
    t1 = int(keyframe_t_ns[-1]) + int(keyframe_t_ns[-1] - keyframe_t_ns[-2]) // 2
    parts = []
    for i, m in enumerate(measurements):
        inside = (m.t_ns >= t0) & (m.t_ns <= t1)
        if not inside.any():
            continue
        t = m.t_ns[inside]
        z = m.z[inside].copy()
        z[:, 5] = unwrap_yaw(t, z[:, 5], ref_t, ref_yaw)
        parts.append((t, z, masked_whitening(m.cov[inside], m.mask), np.full(len(t), float(m.biased)), i))
    num_k = len(keyframe_t_ns)
    if not parts:
        e = np.zeros(0)
        return MeasurementRows(
            e.astype(int), e, np.zeros((0, 6)), np.zeros((0, 6, 6)), e, np.zeros((0, 6, 18)),
            np.zeros(num_k + 1, int), e.astype(int),
        )  # fmt: skip
    t = np.concatenate([p[0] for p in parts])
    z = np.concatenate([p[1] for p in parts])
    w = np.concatenate([p[2] for p in parts])
    biased = np.concatenate([p[3] for p in parts])
    stream = np.concatenate([np.full(len(p[0]), p[4]) for p in parts])
    # nearest keyframe
    right = np.clip(np.searchsorted(keyframe_t_ns, t), 1, num_k - 1)
    left = right - 1
    key = np.where(t - keyframe_t_ns[left] <= keyframe_t_ns[right] - t, left, right)
    order = np.argsort(key, kind="stable")
    key, t, z, w, biased, stream = key[order], t[order], z[order], w[order], biased[order], stream[order]
    dt = (t - keyframe_t_ns[key]).astype(np.float64) * 1e-9
    jac = np.concatenate([w, w * dt[:, None, None], w * biased[:, None, None]], axis=2)
    start = np.searchsorted(key, np.arange(num_k + 1))
    return MeasurementRows(key, dt, z, w, biased, jac, start, stream)


def whitened_residuals(state: np.ndarray, rows: MeasurementRows, sl: slice = slice(None)) -> np.ndarray:
    """(m, 6) W (h(s) - z) of the rows `sl`, angle differences wrapped: h(s) = pose + dt rate + biased bias of one
    keyframe's state (18,), or of each row's own keyframe when `state` holds every keyframe's (K, 18)."""
    s = state[rows.key[sl]] if state.ndim == 2 else state
    d = s[..., POSE] + rows.dt_s[sl, None] * s[..., RATE] + rows.biased[sl, None] * s[..., BIAS] - rows.z[sl]
    d[:, ANGLES] = geo.wrap_angle(d[:, ANGLES])
    return np.einsum("jab,jb->ja", rows.whiten[sl], d)


def robust_weights(norm: np.ndarray, loss: str, k: float) -> np.ndarray:
    """IRLS weights of whitened residual norms, as gtsam's mEstimators define them: Huber 1 | k/|e|,
    Cauchy k^2 / (k^2 + e^2); 'none' all ones."""
    if loss == "huber":
        return np.where(norm <= k, 1.0, k / np.maximum(norm, 1e-300))
    if loss == "cauchy":
        return k * k / (k * k + norm * norm)
    return np.ones_like(norm)


def robust_cost(norm: np.ndarray, loss: str, k: float) -> np.ndarray:
    """The loss rho(|e|) of each whitened residual norm (0.5 e^2 without a robust loss), as gtsam's."""
    if loss == "huber":
        return np.where(norm <= k, 0.5 * norm * norm, k * norm - 0.5 * k * k)
    if loss == "cauchy":
        return 0.5 * k * k * np.log1p(norm * norm / (k * k))
    return 0.5 * norm * norm


def keyframe_information(
    rows: MeasurementRows, num_keyframes: int, weights: np.ndarray | None = None, chunk: int = 32768
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per keyframe the measurements' information form (G, g, f) of sum_j w_j |W_j (H_j s - z_j)|^2 =
    s^T G s - 2 s^T g + f, summed over its rows in one vectorized pass (chunks of rows bound the memory).

    H_j = [I, dt_j I, biased_j I], so H_j^T L_j H_j = (c_j c_j^T) kron L_j with c_j = (1, dt_j, biased_j) and
    L_j = W_j^T W_j: each of the 3 x 3 blocks of G is a per-keyframe sum of c_a c_b L_j (no (M, 18, 18) array)."""
    big_g = np.zeros((num_keyframes, 3, 6, 3, 6))
    small_g = np.zeros((num_keyframes, 3, 6))
    f = np.zeros(num_keyframes)
    for a in range(0, len(rows.key), chunk):
        sl = slice(a, a + chunk)
        w = rows.whiten[sl]
        m = len(w)
        lw = np.matmul(np.swapaxes(w, 1, 2), w)
        if weights is not None:
            lw = lw * weights[sl, None, None]
        z = rows.z[sl]
        lz = np.matmul(lw, z[:, :, None])[:, :, 0]
        c = (np.ones(m), rows.dt_s[sl], rows.biased[sl])
        key = rows.key[sl]
        uniq, first = np.unique(key, return_index=True)
        flat = lw.reshape(m, 36)
        for i in range(3):
            small_g[uniq, i] += np.add.reduceat(lz * c[i][:, None], first, axis=0)
            for j in range(i, 3):
                block = np.add.reduceat(flat * (c[i] * c[j])[:, None], first, axis=0).reshape(-1, 6, 6)
                big_g[uniq, i, :, j, :] += block
                if j != i:
                    big_g[uniq, j, :, i, :] += np.swapaxes(block, 1, 2)
        f[uniq] += np.add.reduceat(np.sum(z * lz, axis=1), first, axis=0)
    return big_g.reshape(num_keyframes, STATE_DIM, STATE_DIM), small_g.reshape(num_keyframes, STATE_DIM), f
