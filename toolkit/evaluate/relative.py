"""Relative (odometry) error over sub-trajectories of given travelled length, as rpg defines it.

For a length L, every matched ground-truth pose i starts a sub-trajectory; it ends at the pose j > i
whose travelled ground-truth distance D[j] - D[i] is closest to L, kept only when it is within
`rel_tol * L` (20 %). With T_gt = G_i^-1 G_j and T_est = E_i^-1 E_j (estimate translation scaled by
the alignment scale, the estimate otherwise unaligned: relative poses do not see a rigid
alignment), the error is T_err = T_gt^-1 T_est, rotated into the world axes of the estimate's end
pose (R_j T_err R_j^T, rpg's `T_error_in_w`). Reported per pair: translation |t_err| (m), in % of
L, rotation angle (deg), yaw |yaw(R)| and gravity sqrt(roll^2 + pitch^2) of the rotated error
(deg, rpg's 'rzyx' Euler angles), rotation per metre (deg/m, angle / L).

The end search is vectorized: np.searchsorted over the cumulative distance gives the candidate,
then the exact comparison fixes rounding, so each length costs O(n log n), not rpg's O(n^2).

Differences from rpg, on purpose:
- rpg collects the ends of the starts that have one into a list and then pairs the k-th entry with
  start k (`for idx, c in enumerate(comparisons)`); once any start has no valid end (a gap in
  sparse ground truth) every later pair uses the wrong start. Here each end stays with its start.
- the closeness test is |(D[j] - D[i]) - L| <= rel_tol * L, evo's exact expression and bound
  (rpg: |D[j] - (D[i] + L)| < rel_tol * L); they pick different ends only at exact float ties.
- rpg skips a length with fewer than 2 pairs; here any number is reported (0 gives NaN stats).

Against evo: `RPE(PoseRelation.translation_part / rotation_angle_deg, delta=L, delta_unit=Unit.meters,
rel_delta_tol=0.2, all_pairs=True, pairs_from_reference=True)` on the aligned estimate chooses the
same pairs and its error E_i = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) has the same translation norm and angle
as T_err here (the rotation into world axes changes neither). evo has no yaw, gravity, % or deg/m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo
from toolkit.evaluate.stats import Stats, compute_stats

DEFAULT_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5)


@dataclass(frozen=True, eq=False)
class RelativeErrors:
    """Relative errors of all sub-trajectories of one length (`stats` keys: trans, trans_perc, yaw, gravity, rot,
    rot_deg_per_m)."""

    length_m: float
    start_index: np.ndarray
    end_index: np.ndarray
    trans_m: np.ndarray
    trans_perc: np.ndarray
    yaw_deg: np.ndarray
    gravity_deg: np.ndarray
    rot_deg: np.ndarray
    rot_deg_per_m: np.ndarray
    stats: dict[str, Stats]

    @property
    def num_samples(self) -> int:
        return len(self.start_index)


def default_lengths(gt_path_length_m: float, fractions: tuple[float, ...] = DEFAULT_FRACTIONS) -> list[float]:
    """rpg's preset lengths: fractions of the ground-truth path length, truncated to 2 decimals."""
    return [math.trunc(f * gt_path_length_m * 100.0) / 100.0 for f in fractions]


def cumulative_distance(p: np.ndarray) -> np.ndarray:
    """(N,) travelled distance from the first position (same float ops as evo and rpg)."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(p[1:] - p[:-1], axis=1))])


def pairs_by_length(dist: np.ndarray, length: float, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """(start, end) index pairs: for each start i the first j > i minimizing |(D[j] - D[i]) - L|, if <= tol."""
    n = len(dist)
    if n < 2:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    i = np.arange(n - 1, dtype=np.int64)
    di = dist[i]

    def f(rows: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Signed miss (D[j] - D[i]) - L, evaluated exactly as evo does."""
        return (dist[np.minimum(j, n - 1)] - di[rows]) - length

    # k: first j > i with f(j) >= 0 (n when none); searchsorted finds it up to float rounding,
    # the loop fixes the few starts where rounding put it one block off (f is monotone in j).
    k = np.maximum(np.searchsorted(dist, di + length, side="left"), i + 1)
    for _ in range(64):
        rows = np.flatnonzero(k > i + 1)
        down = rows[f(rows, k[rows] - 1) >= 0]
        rows = np.flatnonzero(k < n)
        up = rows[f(rows, k[rows]) < 0]
        if len(down) == 0 and len(up) == 0:
            break
        if len(down):
            k[down] = np.maximum(np.searchsorted(dist, dist[k[down] - 1], side="left"), i[down] + 1)
        if len(up):
            k[up] = np.searchsorted(dist, dist[k[up]], side="right")
    # candidates: k itself and the first index (> i) of the distance value just below it
    hi = np.minimum(k, n - 1)
    f_hi = np.where(k < n, np.abs(f(i, hi)), np.inf)
    lo = np.maximum(np.searchsorted(dist, dist[np.maximum(k - 1, 0)], side="left"), i + 1)
    f_lo = np.where(k - 1 > i, np.abs(f(i, np.minimum(lo, n - 1))), np.inf)
    take_lo = f_lo <= f_hi  # ties go to the earlier index, as np.argmin does
    best = np.where(take_lo, lo, hi)
    err = np.where(take_lo, f_lo, f_hi)
    ok = err <= tol
    return i[ok], best[ok]


def relative_errors(
    gt_p: np.ndarray,
    gt_q: np.ndarray,
    est_p: np.ndarray,
    est_q: np.ndarray,
    lengths_m: list[float],
    *,
    scale: float = 1.0,
    rel_tol: float = 0.2,
) -> tuple[RelativeErrors, ...]:
    """Relative errors for every (positive) sub-trajectory length (see module doc; one cumulative distance shared
    by all); est unaligned, `scale` applied."""
    d = cumulative_distance(gt_p)
    out = []
    for length_m in map(float, lengths_m):
        i, j = pairs_by_length(d, length_m, rel_tol * length_m)
        pg, qg = geo.relative(gt_p[i], gt_q[i], gt_p[j], gt_q[j])
        pe, qe = geo.relative(est_p[i], est_q[i], est_p[j], est_q[j])
        pe = pe * scale
        p_err, q_err = geo.relative(pg, qg, pe, qe)
        q_end = est_q[j]
        q_w = geo.quat_multiply(geo.quat_multiply(q_end, q_err), geo.quat_conjugate(q_end))
        trans = np.linalg.norm(p_err, axis=1)
        rot = np.degrees(geo.quat_angle(q_err))
        rpy = geo.rpy_from_quat(q_w)
        yaw = np.degrees(np.abs(rpy[:, 2]))
        grav = np.degrees(np.hypot(rpy[:, 0], rpy[:, 1]))
        perc = trans / length_m * 100.0
        per_m = rot / length_m
        series = {"trans": trans, "trans_perc": perc, "yaw": yaw, "gravity": grav, "rot": rot, "rot_deg_per_m": per_m}
        stats = {k: compute_stats(v) for k, v in series.items()}
        out.append(RelativeErrors(length_m, i, j, trans, perc, yaw, grav, rot, per_m, stats))
    return tuple(out)
