"""Filter consistency: NEES of the estimate against the ground truth, where the estimate has covariance.

Position NEES e_p^T P_pp^-1 e_p (3 DoF) and full-pose NEES (6 DoF) with e = (p_est - p_gt,
wrap(rpy_est - rpy_gt)), the parametrization of the covariance in ROS order (x, y, z, roll, pitch,
yaw; robot_localization's state). For a consistent filter the mean NEES over N samples lies within
the two-sided chi-square interval chi2.ppf([a/2, 1 - a/2], N * dof) / N (samples taken as
independent, so the band is optimistic for correlated errors). Poses whose covariance block is not
positive definite are skipped (counted in `num_skipped`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo


@dataclass(frozen=True, eq=False)
class Nees:
    """NEES series of position (3 DoF) and pose (6 DoF) and the chi-square bounds of their means."""

    t_ns: np.ndarray
    pos: np.ndarray  # (M,) NaN where the 3x3 block is unusable
    pose: np.ndarray  # (M,) NaN where the 6x6 covariance is unusable
    pos_mean: float
    pose_mean: float
    pos_bounds: tuple[float, float]
    pose_bounds: tuple[float, float]
    pos_within_95: float  # fraction of samples under the per-sample chi2(3) 95 % quantile
    pose_within_95: float
    num_samples: int
    num_skipped: int
    confidence: float

    def summary(self) -> dict:
        return {
            "pos_mean": self.pos_mean,
            "pos_bounds": list(self.pos_bounds),
            "pos_consistent": bool(self.pos_bounds[0] <= self.pos_mean <= self.pos_bounds[1]),
            "pos_within_95": self.pos_within_95,
            "pose_mean": self.pose_mean,
            "pose_bounds": list(self.pose_bounds),
            "pose_consistent": bool(self.pose_bounds[0] <= self.pose_mean <= self.pose_bounds[1]),
            "pose_within_95": self.pose_within_95,
            "num_samples": self.num_samples,
            "num_skipped": self.num_skipped,
            "confidence": self.confidence,
        }


def _quad_form(cov: np.ndarray, err: np.ndarray) -> np.ndarray:
    """err^T cov^-1 err rowwise via Cholesky; NaN where cov is not positive definite."""
    out = np.full(len(err), np.nan)
    finite = np.isfinite(cov).all(axis=(1, 2))
    if not finite.any():
        return out
    idx = np.flatnonzero(finite)
    c = cov[idx]
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    try:
        chol = np.linalg.cholesky(c)
        ok = np.ones(len(idx), bool)
    except np.linalg.LinAlgError:
        eig_min = np.linalg.eigvalsh(c)[:, 0]
        ok = eig_min > 0
        chol = np.zeros_like(c)
        if ok.any():
            try:
                chol[ok] = np.linalg.cholesky(c[ok])
            except np.linalg.LinAlgError:  # a positive eigenvalue yet no Cholesky (ill-conditioned): one by one
                for i in np.flatnonzero(ok):
                    try:
                        chol[i] = np.linalg.cholesky(c[i])
                    except np.linalg.LinAlgError:
                        ok[i] = False
    if not ok.any():
        return out
    y = np.linalg.solve(chol[ok], err[idx[ok]][..., None])[..., 0]
    out[idx[ok]] = np.sum(y * y, axis=1)
    return out


def chi2_ppf(p, dof) -> np.ndarray:
    """Quantiles of the chi-square distribution: scipy.stats.chi2.ppf's own formula, 2 * gammaincinv(dof / 2, p),
    bit for bit, without importing scipy.stats (about 0.5-1 s in a fresh process)."""
    from scipy.special import gammaincinv

    return 2.0 * gammaincinv(np.asarray(dof, dtype=np.float64) / 2.0, np.asarray(p, dtype=np.float64))


def mean_nees_band(mean_dof: int, n: int, confidence: float) -> tuple[float, float]:
    """The two-sided interval the mean of n consistent NEES samples (mean_dof each) falls in with `confidence`."""
    a = 1.0 - confidence
    if n == 0:
        return (float("nan"), float("nan"))
    lo, hi = chi2_ppf(np.array([a / 2, 1 - a / 2]), n * mean_dof) / n
    return float(lo), float(hi)


def nees(
    t_ns: np.ndarray,
    gt_p: np.ndarray,
    gt_q: np.ndarray,
    est_p: np.ndarray,
    est_q: np.ndarray,
    est_cov: np.ndarray,
    *,
    confidence: float = 0.95,
) -> Nees | None:
    """NEES series and mean bounds; None when no pose has a usable covariance."""
    e_p = est_p - gt_p
    e_r = geo.wrap_angle(geo.rpy_from_quat(est_q) - geo.rpy_from_quat(gt_q))
    pos = _quad_form(est_cov[:, :3, :3], e_p)
    pose = _quad_form(est_cov, np.concatenate([e_p, e_r], axis=1))
    ok_pos = np.isfinite(pos)
    ok_pose = np.isfinite(pose)
    if not ok_pos.any():
        return None
    n_pos, n_pose = int(ok_pos.sum()), int(ok_pose.sum())
    pos_mean = float(pos[ok_pos].mean())
    pose_mean = float(pose[ok_pose].mean()) if n_pose else float("nan")
    q3, q6 = float(chi2_ppf(0.95, 3)), float(chi2_ppf(0.95, 6))
    return Nees(
        t_ns=np.asarray(t_ns),
        pos=pos,
        pose=pose,
        pos_mean=pos_mean,
        pose_mean=pose_mean,
        pos_bounds=mean_nees_band(3, n_pos, confidence),
        pose_bounds=mean_nees_band(6, n_pose, confidence),
        pos_within_95=float(np.mean(pos[ok_pos] <= q3)),
        pose_within_95=float(np.mean(pose[ok_pose] <= q6)) if n_pose else float("nan"),
        num_samples=n_pos,
        num_skipped=int(len(pos) - n_pos),
        confidence=confidence,
    )
