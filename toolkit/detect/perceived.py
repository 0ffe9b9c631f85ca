"""The follower's perceived world pose T_W^C = T_W^S (T_C^S)^-1 from the smart vehicle's pose and the detected
relative pose T_C^S, with the covariance propagated (the smart pose's too when it has one: its raw pose)."""

from __future__ import annotations

import numpy as np

from toolkit import geometry as geo
from toolkit.detect.se2 import follower_from_relative, pose2_of, xy_yaw_block
from toolkit.trajectory import Trajectory


def perceived_poses(
    t_ns: np.ndarray,
    smart_p: np.ndarray,
    smart_q: np.ndarray,
    smart_cov: np.ndarray | None,
    rel: np.ndarray,
    rel_z_m: np.ndarray,
    rel_cov: np.ndarray,
    z_sigma_m: float = 1.0,
    rp_sigma_rad: float = np.radians(5.0),
    frame: str = "map",
    child_frame: str = "base_link",
) -> Trajectory:
    """T_W^C rows (a Trajectory with (N, 6, 6) covariance) from the smart poses (p, q, optional (N, 6, 6)
    covariance, e.g. None for ground truth) and the smart vehicle's (x, y, yaw) `rel` and height `rel_z_m` in
    the follower's frame with (N, 3, 3) covariance `rel_cov`. x, y, yaw: propagated; z, roll, pitch (which a
    box fit barely sees): their std z_sigma_m, rp_sigma_rad, plus the smart pose's."""
    n = len(t_ns)
    p_cs = np.column_stack([rel[:, 0], rel[:, 1], rel_z_m])
    q_cs = geo.quat_from_yaw(rel[:, 2])
    p_sc, q_sc = geo.invert(p_cs, q_cs)
    p_wc, q_wc = geo.compose(smart_p, smart_q, p_sc, q_sc)
    cov_s3 = np.zeros((n, 3, 3)) if smart_cov is None else xy_yaw_block(smart_cov)
    _, cov3 = follower_from_relative(pose2_of(smart_p, smart_q), cov_s3, rel, rel_cov)
    cov = np.zeros((n, 6, 6))
    idx = np.array([0, 1, 5])
    cov[:, idx[:, None], idx[None, :]] = cov3
    extra = np.array([z_sigma_m, rp_sigma_rad, rp_sigma_rad]) ** 2
    for j, e in zip((2, 3, 4), extra, strict=True):
        cov[:, j, j] = e + (0.0 if smart_cov is None else smart_cov[:, j, j])
    return Trajectory(t_ns, p_wc, q_wc, cov, frame=frame, child_frame=child_frame)
