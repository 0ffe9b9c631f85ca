"""Absolute trajectory error (ATE) of an aligned estimate, per pose and as statistics.

Definitions follow rpg_trajectory_evaluation: translation error |p_est_aligned - p_gt|; rotation
error = angle of R_est_aligned R_gt^T in degrees; its roll, pitch, yaw (R = Rz Ry Rx, rpg's
'rzyx') per pose. Per-axis and roll/pitch/yaw statistics are over absolute values (so `mean` is
the mean absolute error); the signed series are kept for plots. The signed translation vector is
est - gt (evo's sign; rpg stores gt - est).

Scale error: rpg's `compute_absolute_error` takes np.diff(p, 0), which is p itself, so its
"scale error" compares distances from the world origin. Here it is the error of each step
length, |(|dp_est| / |dp_gt|) - 1| * 100, over steps where the ground truth moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo
from toolkit.evaluate.stats import Stats, compute_stats


@dataclass(frozen=True, eq=False)
class AbsoluteErrors:
    """Per-pose ATE series and their statistics (`stats` keys: trans, rot, yaw, roll, pitch, x, y, z, scale)."""

    t_ns: np.ndarray
    distance_m: np.ndarray  # ground-truth travelled distance at each matched pose
    trans_vec_m: np.ndarray  # (N, 3) est_aligned - gt
    trans_m: np.ndarray
    rot_deg: np.ndarray
    rpy_deg: np.ndarray  # (N, 3) signed roll, pitch, yaw of R_est_aligned R_gt^T
    scale_perc: np.ndarray
    stats: dict[str, Stats]


def absolute_errors(
    t_ns: np.ndarray, gt_p: np.ndarray, gt_q: np.ndarray, est_p: np.ndarray, est_q: np.ndarray
) -> AbsoluteErrors:
    """ATE of already-aligned estimate poses against their matched ground truth."""
    vec = est_p - gt_p
    trans = np.linalg.norm(vec, axis=1)
    q_err = geo.quat_multiply(est_q, geo.quat_conjugate(gt_q))
    rot = np.degrees(geo.quat_angle(q_err))
    rpy = np.degrees(geo.rpy_from_quat(q_err))
    d_gt = np.linalg.norm(np.diff(gt_p, axis=0), axis=1)
    d_est = np.linalg.norm(np.diff(est_p, axis=0), axis=1)
    moving = d_gt > 0
    scale = np.abs(d_est[moving] / d_gt[moving] - 1.0) * 100.0
    dist = np.concatenate([[0.0], np.cumsum(d_gt)])
    signed = {"yaw": rpy[:, 2], "roll": rpy[:, 0], "pitch": rpy[:, 1], "x": vec[:, 0], "y": vec[:, 1], "z": vec[:, 2]}
    series = {"trans": trans, "rot": rot, **{k: np.abs(v) for k, v in signed.items()}, "scale": scale}
    stats = {k: compute_stats(v) for k, v in series.items()}
    return AbsoluteErrors(np.asarray(t_ns), dist, vec, trans, rot, rpy, scale, stats)
