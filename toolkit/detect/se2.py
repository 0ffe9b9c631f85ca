"""Planar poses (x, y, yaw) with covariance: the relative pose of one vehicle in another's frame, and back.

Batched over rows. The first-order propagation is exact for the linear parts and the usual EKF-style
linearization in yaw; tests compare it with Monte Carlo."""

from __future__ import annotations

import numpy as np

from toolkit import geometry as geo


def _rot(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _drot(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([-s, -c], -1), np.stack([c, -s], -1)], -2)


def relative(a: np.ndarray, cov_a: np.ndarray, b: np.ndarray, cov_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose b (N, 3) in the frame of pose a (N, 3), both (x, y, yaw) in a common frame with covariances (N, 3, 3),
    taken independent: (rel (N, 3), cov (N, 3, 3)). rel = (R(-yaw_a) (p_b - p_a), yaw_b - yaw_a)."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    d = b[:, :2] - a[:, :2]
    rt = np.swapaxes(_rot(a[:, 2]), -1, -2)
    rel = np.empty_like(b, dtype=np.float64)
    rel[:, :2] = np.einsum("nij,nj->ni", rt, d)
    rel[:, 2] = geo.wrap_angle(b[:, 2] - a[:, 2])
    n = len(a)
    ja = np.zeros((n, 3, 3))
    jb = np.zeros((n, 3, 3))
    ja[:, :2, :2] = -rt
    ja[:, :2, 2] = np.einsum("nji,nj->ni", _drot(a[:, 2]), d)  # d/dyaw_a of R(yaw_a)^T d = R'(yaw_a)^T d
    ja[:, 2, 2] = -1.0
    jb[:, :2, :2] = rt
    jb[:, 2, 2] = 1.0
    cov = ja @ cov_a @ np.swapaxes(ja, -1, -2) + jb @ cov_b @ np.swapaxes(jb, -1, -2)
    return rel, cov


def follower_from_relative(
    smart: np.ndarray, cov_smart: np.ndarray, rel: np.ndarray, cov_rel: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The follower's pose (N, 3) from the smart vehicle's pose and the smart vehicle's pose `rel` in the
    follower's frame (what detection measures): p_C = p_S - R(yaw_S - yaw_rel) p_rel, yaw_C = yaw_S - yaw_rel;
    its covariance from both (independent)."""
    smart, rel = np.atleast_2d(smart), np.atleast_2d(rel)
    phi = smart[:, 2] - rel[:, 2]
    r, dr = _rot(phi), _drot(phi)
    p = rel[:, :2]
    out = np.empty_like(rel, dtype=np.float64)
    out[:, :2] = smart[:, :2] - np.einsum("nij,nj->ni", r, p)
    out[:, 2] = geo.wrap_angle(phi)
    n = len(rel)
    js = np.zeros((n, 3, 3))
    jr = np.zeros((n, 3, 3))
    drp = np.einsum("nij,nj->ni", dr, p)
    js[:, :2, :2] = np.eye(2)
    js[:, :2, 2] = -drp
    js[:, 2, 2] = 1.0
    jr[:, :2, :2] = -r
    jr[:, :2, 2] = drp
    jr[:, 2, 2] = -1.0
    cov = js @ cov_smart @ np.swapaxes(js, -1, -2) + jr @ cov_rel @ np.swapaxes(jr, -1, -2)
    return out, cov


def xy_yaw_block(cov6: np.ndarray) -> np.ndarray:
    """The (x, y, yaw) block (N, 3, 3) of ROS-order pose covariances (N, 6, 6)."""
    idx = np.array([0, 1, 5])
    return cov6[:, idx[:, None], idx[None, :]]


def pose2_of(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(x, y, yaw) rows (N, 3) of 3-D poses."""
    return np.column_stack([p[:, 0], p[:, 1], geo.yaw_from_quat(q)])
