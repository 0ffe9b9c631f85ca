"""Paper, "Raw Poses": perturb poses as a noisy sensor would, seeded.

x, y += N(0, sigma_m); the orientation is rotated about its own z axis by N(0, gamma): the paper's
R' = R * q_z(theta) (printed with w and z swapped; the intent is a rotation about z). z, roll and
pitch are untouched. The message covariance is set from the known noise (configurable).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from toolkit import geometry as geo
from toolkit.trajectory import Trajectory


def standard_draws(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) standard normal draws (dx, dy, dtheta), one row per pose, drawn in one call.

    Scaling the same draws by different sigmas keeps experiments with different noise levels on
    common random numbers (a sweep's cells then differ only by the noise level, not the luck)."""
    return rng.standard_normal((n, 3))


def perturb_xy_yaw(
    p: np.ndarray, q: np.ndarray, draws: np.ndarray, sigma_m: float, gamma_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """p with x, y += sigma_m * draws[:, :2]; q right-multiplied by a z rotation of gamma_rad * draws[:, 2]."""
    p2 = np.array(p, dtype=np.float64, copy=True)
    p2[:, :2] += sigma_m * draws[:, :2]
    if gamma_rad == 0.0:
        return p2, np.array(q, dtype=np.float64, copy=True)
    q2 = geo.quat_multiply(q, geo.quat_from_yaw(gamma_rad * draws[:, 2]))
    return p2, q2


def turn_about(p: np.ndarray, pivot: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Positions turned about a vertical axis through `pivot` by per-row yaw angles."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    d = p - pivot
    out = np.array(p, dtype=np.float64, copy=True)
    out[:, 0] = pivot[0] + c * d[:, 0] - s * d[:, 1]
    out[:, 1] = pivot[1] + s * d[:, 0] + c * d[:, 1]
    return out


def pose_covariance(
    n: int, sigma_xy_m: float, sigma_z_m: float, sigma_rp_rad: float, sigma_yaw_rad: float
) -> np.ndarray:
    """(n, 6, 6) diagonal pose covariances in ROS order (x, y, z, roll, pitch, yaw)."""
    d = np.array([sigma_xy_m, sigma_xy_m, sigma_z_m, sigma_rp_rad, sigma_rp_rad, sigma_yaw_rad]) ** 2
    return np.broadcast_to(np.diag(d), (n, 6, 6)).copy()


def covariance_sigmas(
    sigma_m: float,
    gamma_deg: float,
    covariance: str = "known",
    floor_sigma_m: float = 0.0,
    floor_sigma_deg: float = 0.0,
    z_sigma_m: float = 1.0,
    fixed_sigma_m: float = 1.0,
    fixed_sigma_deg: float = 1.0,
) -> tuple[float, float, float, float]:
    """(sigma_xy_m, sigma_z_m, sigma_rp_rad, sigma_yaw_rad) of noisy poses' covariance (raw and perceived).

    'known': the added noise and the floor (the sensor's own error) in quadrature; 'fixed': the
    fixed values whatever the noise (a mis-tuned filter, for experiments)."""
    if covariance == "fixed":
        r = np.radians(fixed_sigma_deg)
        return fixed_sigma_m, max(z_sigma_m, fixed_sigma_m), r, r
    xy = float(np.hypot(sigma_m, floor_sigma_m))
    rp = float(np.radians(floor_sigma_deg))
    yaw = float(np.radians(np.hypot(gamma_deg, floor_sigma_deg)))
    return xy, z_sigma_m, rp, yaw


def correlated_floor_inflation(correlation_time_s: float, rate_hz: float) -> float:
    """Variance factor that makes a first-order Gauss-Markov error of correlation time tau, sampled at rate f,
    as informative to a filter that takes it for white noise as it really is: 1 + 2 tau f (the number of
    samples one correlation time spans, counted both ways; 1 for white noise, tau = 0)."""
    return 1.0 + 2.0 * max(correlation_time_s, 0.0) * max(rate_hz, 0.0)


def raw_covariance(traj: Trajectory, cfg) -> np.ndarray:
    """(n, 6, 6) message covariance of noisy raw poses at their own rate (`cfg` a RawNoiseConfig): the added
    noise and the floors, the floors inflated for their correlation (correlated_floor_inflation)."""
    rate_hz = 1e9 / float(np.median(np.diff(traj.t_ns))) if len(traj) > 1 else 0.0
    k = np.sqrt(correlated_floor_inflation(cfg.correlation_time_s, rate_hz))
    floor_m, floor_deg = k * cfg.floor_sigma_m, k * cfg.floor_sigma_deg
    fixed = (cfg.z_sigma_m, cfg.fixed_sigma_m, cfg.fixed_sigma_deg)
    sig = covariance_sigmas(cfg.sigma_m, cfg.gamma_deg, cfg.covariance, floor_m, floor_deg, *fixed)
    return pose_covariance(len(traj), *sig)


def add_raw_noise(traj: Trajectory, cfg, rng: np.random.Generator) -> Trajectory:
    """The follower's noisy raw poses (paper, "Raw Poses") with their message covariance.

    `cfg` is a RawNoiseConfig (sigma_m, gamma_deg and the covariance settings)."""
    draws = standard_draws(rng, len(traj))
    p, q = perturb_xy_yaw(traj.p, traj.q, draws, cfg.sigma_m, np.radians(cfg.gamma_deg))
    if cfg.yaw_pivot == "start" and cfg.gamma_deg > 0 and len(traj):
        p = turn_about(p, p[0], np.radians(cfg.gamma_deg) * draws[:, 2])
    cov = raw_covariance(traj, cfg)
    meta = {**traj.meta, "noise_sigma_m": cfg.sigma_m, "noise_gamma_deg": cfg.gamma_deg}
    return replace(traj, p=p, q=q, cov=cov, meta=meta)
