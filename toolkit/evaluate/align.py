"""Align an estimate to the ground truth: gt ~ s R est + t, as rpg_trajectory_evaluation does.

Methods: "none"; "se3" and "sim3" by Umeyama's closed form (scale fixed to 1 for se3);
"posyaw" the 4-DoF alignment (rotation about z and translation) with rpg's closed-form yaw.
`num_frames` = -1 uses all matched poses, N uses the first N. With N = 1, se3 and posyaw use the
first poses' orientations (se3: R = R_gt0 R_est0^T; posyaw: the yaw closest to it), as rpg intends
(rpg's own single-frame se3 path crashes: it passes too few arguments); sim3 needs N >= 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo
from toolkit.errors import AlignmentError, ConfigError

METHODS = ("none", "se3", "sim3", "posyaw")


@dataclass(frozen=True, eq=False)
class Alignment:
    """gt ~ scale * rotation @ est + translation."""

    method: str
    num_frames: int  # poses used (after clipping -1 / N to the matched count)
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)
    scale: float
    degenerate: bool = False  # positions (nearly) collinear: rotation about the line is arbitrary
    requested_frames: int = -1  # what was asked for (-1 = all), for rpg's file names

    @property
    def quat(self) -> np.ndarray:
        return geo.matrix_to_quat(self.rotation)

    @property
    def yaw_deg(self) -> float:
        return float(np.degrees(geo.yaw_from_quat(self.quat)))

    def apply(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Aligned positions and orientations."""
        p2 = self.scale * (np.asarray(p) @ self.rotation.T) + self.translation
        q2 = geo.quat_multiply(np.broadcast_to(self.quat, np.shape(q)), q)
        return p2, q2

    def summary(self) -> dict:
        return {
            "method": self.method,
            "num_frames": self.num_frames,
            "requested_frames": self.requested_frames,
            "scale": self.scale,
            "translation": [float(v) for v in self.translation],
            "rotation_quat_xyzw": [float(v) for v in self.quat],
            "rotation_matrix": [[float(v) for v in row] for row in self.rotation],
            "yaw_deg": self.yaw_deg,
            "degenerate": self.degenerate,
        }


def best_yaw(c: np.ndarray) -> float:
    """theta maximizing trace(Rz(theta) @ c) (closed form: tan theta = (c01 - c10) / (c00 + c11))."""
    return float(np.arctan2(c[0, 1] - c[1, 0], c[0, 0] + c[1, 1]))


def rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def umeyama(gt_p: np.ndarray, est_p: np.ndarray, *, with_scale: bool, yaw_only: bool = False):
    """(R, t, s, degenerate) minimizing sum |gt - (s R est + t)|^2 (Umeyama 1991)."""
    n = len(gt_p)
    mu_g = gt_p.mean(axis=0)
    mu_e = est_p.mean(axis=0)
    g0 = gt_p - mu_g
    e0 = est_p - mu_e
    cov = g0.T @ e0 / n
    sigma2 = float(np.sum(e0 * e0) / n)
    u, d, vt = np.linalg.svd(cov)
    tol = max(d[0], 1e-300) * 1e-10
    if d[0] <= 1e-24 or sigma2 <= 1e-24:
        raise AlignmentError(
            "cannot align: the matched estimate positions do not spread (all at one point); "
            "use --align none, or --align-frames 1 with se3/posyaw"
        )
    degenerate = bool(np.count_nonzero(d > tol) < 2)
    s_mat = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_mat[2, 2] = -1.0
    if yaw_only:
        c = e0.T @ g0
        r = rot_z(best_yaw(c))
        degenerate = bool(abs(c[0, 1] - c[1, 0]) + abs(c[0, 0] + c[1, 1]) <= 1e-12 * max(d[0], 1e-300))
    else:
        r = u @ s_mat @ vt
    scale = float(np.trace(np.diag(d) @ s_mat) / sigma2) if with_scale else 1.0
    t = mu_g - scale * (r @ mu_e)
    return r, t, scale, degenerate


def align(
    gt_p: np.ndarray, gt_q: np.ndarray, est_p: np.ndarray, est_q: np.ndarray, method: str = "se3", num_frames: int = -1
) -> Alignment:
    """The transform taking the estimate onto the ground truth (see module doc)."""
    if method not in METHODS:
        raise ConfigError(f"unknown alignment {method!r}; use one of {', '.join(METHODS)}")
    n_all = len(gt_p)
    if num_frames == 0 or num_frames < -1:
        raise ConfigError(f"align frames must be -1 (all) or a positive count, got {num_frames}")
    n = n_all if num_frames == -1 else min(int(num_frames), n_all)
    if method == "none":
        return Alignment("none", n, np.eye(3), np.zeros(3), 1.0, requested_frames=num_frames)
    if method == "sim3" and n < 2:
        raise ConfigError("sim3 alignment needs at least 2 frames; use --align-frames -1 or >= 2")
    if n == 1:
        r_g = geo.quat_to_matrix(gt_q[0])
        r_e = geo.quat_to_matrix(est_q[0])
        r = r_g @ r_e.T
        if method == "posyaw":
            r = rot_z(best_yaw(r.T))
        t = gt_p[0] - r @ est_p[0]
        return Alignment(method, 1, r, t, 1.0, requested_frames=num_frames)
    r, t, s, deg = umeyama(
        np.asarray(gt_p[:n], np.float64),
        np.asarray(est_p[:n], np.float64),
        with_scale=method == "sim3",
        yaw_only=method == "posyaw",
    )
    return Alignment(method, n, r, t, s, deg, requested_frames=num_frames)
