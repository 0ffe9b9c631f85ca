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
    follower_tilt: tuple[np.ndarray, np.ndarray] | None = None,
) -> Trajectory:
    """T_W^C rows (a Trajectory with (N, 6, 6) covariance) from the smart poses (p, q, optional (N, 6, 6)
    covariance, e.g. None for ground truth) and the smart vehicle's (x, y, yaw) `rel` and height `rel_z_m` in
    the follower's frame with (N, 3, 3) covariance `rel_cov`. x, y, yaw: propagated; z, roll, pitch (which a
    box fit barely sees): their std z_sigma_m, rp_sigma_rad, plus the smart pose's.

    `follower_tilt` ((N, 2) roll, pitch of the follower's own estimate, (N, 2) their variances): the relative
    position is measured in the follower's tilted body frame, so its world height difference needs the
    follower's tilt (range x pitch: 0.18 m at 30 m for 0.34 deg); with it, the perceived attitude takes that
    roll and pitch (still claimed at rp_sigma_rad: perception adds no tilt information of its own) and z's
    variance gains the tilt's lever arm. None: both vehicles level (the smart pose's attitude as given)."""
    n = len(t_ns)
    p_cs = np.column_stack([rel[:, 0], rel[:, 1], rel_z_m])
    q_cs = geo.quat_from_yaw(rel[:, 2])
    p_sc, q_sc = geo.invert(p_cs, q_cs)
    p_wc, q_wc = geo.compose(smart_p, smart_q, p_sc, q_sc)
    if follower_tilt is not None:
        tilt, tilt_var = follower_tilt
        q_wc = geo.quat_from_rpy(tilt[:, 0], tilt[:, 1], geo.yaw_from_quat(q_wc))
        p_wc = smart_p - geo.quat_rotate(q_wc, p_cs)
    cov_s3 = np.zeros((n, 3, 3)) if smart_cov is None else xy_yaw_block(smart_cov)
    _, cov3 = follower_from_relative(pose2_of(smart_p, smart_q), cov_s3, rel, rel_cov)
    cov = np.zeros((n, 6, 6))
    idx = np.array([0, 1, 5])
    cov[:, idx[:, None], idx[None, :]] = cov3
    extra = np.array([z_sigma_m, rp_sigma_rad, rp_sigma_rad]) ** 2
    for j, e in zip((2, 3, 4), extra, strict=True):
        cov[:, j, j] = e + (0.0 if smart_cov is None else smart_cov[:, j, j])
    if follower_tilt is not None:  # z = z_s - (R p_cs).z: d/d(roll) ~ y, d/d(pitch) ~ x (small tilt)
        cov[:, 2, 2] += p_cs[:, 1] ** 2 * tilt_var[:, 0] + p_cs[:, 0] ** 2 * tilt_var[:, 1]
    return Trajectory(t_ns, p_wc, q_wc, cov, frame=frame, child_frame=child_frame)
