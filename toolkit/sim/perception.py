"""Paper, "Perception Simulator": the follower's pose as the smart vehicle's perception would give it.

From ground truth, the follower C in the smart vehicle S's frame: T_S^C = (T_W^S)^-1 T_W^C. Its x, y
get N(0, sigma) and its orientation is rotated about z by N(0, gamma) (R' = R q_z(theta); the
paper prints the quaternion with w and z swapped). Composed back with the smart vehicle's world
pose: T_W^C' = T_W^S T_S^C', using the smart vehicle's ground truth (default) or its own /pose_raw
(what a real smart vehicle knows). A perceived pose exists only where both vehicles have poses less
than max_dt apart (nearest neighbour, or interpolation of the smart vehicle's pose), where the
vehicles are within max_range and the leader is inside the follower camera's field of view.
Optionally a fraction of the perceived poses are gross outliers (for example a detection of the
wrong vehicle), metres off in a random direction.

Everything is vectorized over the paired rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo
from toolkit.sim.noise import covariance_sigmas, perturb_xy_yaw, pose_covariance, standard_draws
from toolkit.sim.pairing import interpolate_at, nearest_pairs
from toolkit.trajectory import Trajectory


@dataclass(frozen=True)
class PerceptionResult:
    """The perceived poses and what became of every follower pose that could have been one."""

    perceived: Trajectory  # T_W^C' at the follower's stamps, with covariance, frame = world
    relative: Trajectory  # noisy T_S^C' of the same rows, frame = "smart"
    smart_t_ns: np.ndarray  # stamp of the smart vehicle pose each row was paired with
    outlier: np.ndarray  # (M,) bool: rows replaced by gross outliers
    n_candidates: int  # follower poses considered
    n_unpaired: int  # no smart vehicle pose within max_dt
    n_out_of_range: int  # paired but farther than max_range
    n_out_of_fov: int  # paired, in range, but the leader outside the field of view


def visible(p_sc: np.ndarray, q_sc: np.ndarray, max_range_m: float, fov_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(in_range, in_fov) masks of relative poses T_S^C: distance <= max_range_m, and the leader's
    bearing in the follower's frame within +-fov/2 of the follower's heading (x axis)."""
    dist = np.linalg.norm(p_sc, axis=1)
    in_range = dist <= max_range_m
    if fov_deg >= 360.0:
        return in_range, np.ones(len(p_sc), dtype=bool)
    p_cs, _ = geo.invert(p_sc, q_sc)  # the leader in the follower's frame
    bearing = np.arctan2(p_cs[:, 1], p_cs[:, 0])
    return in_range, np.abs(bearing) <= np.radians(fov_deg) / 2.0


def simulate_perception(
    smart_truth: Trajectory,
    follower_truth: Trajectory,
    cfg,
    rng: np.random.Generator,
    smart_world: Trajectory | None = None,
) -> PerceptionResult:
    """Perceived poses of the follower (see the module docstring). `cfg` is a PerceptionConfig.

    `smart_world`: the smart vehicle's world pose to compose back with (its /pose_raw when
    cfg.smart_pose == "raw"); None uses its ground truth. Pairing is against its stamps; the true
    relative pose is taken from the smart ground truth at those stamps (interpolated if needed)."""
    ref = smart_truth if smart_world is None else smart_world
    max_dt_ns = round(cfg.max_dt_s * 1e9)
    tc = follower_truth.t_ns
    if cfg.interpolate:
        it = interpolate_at(ref, tc, max_dt_ns)
        rows, p_w, q_w, t_s = it.query_idx, it.p, it.q, tc[it.query_idx]
    else:
        pr = nearest_pairs(tc, ref.t_ns, max_dt_ns)
        rows, p_w, q_w, t_s = pr.query_idx, ref.p[pr.ref_idx], ref.q[pr.ref_idx], ref.t_ns[pr.ref_idx]
    n_unpaired = len(tc) - len(rows)
    # Smart ground truth at the pairing stamps (exact rows when the reference is the ground truth).
    if ref is smart_truth:
        p_st, q_st = p_w, q_w
        okt = np.ones(len(rows), dtype=bool)
    else:
        gt = interpolate_at(smart_truth, t_s, max_dt_ns)
        okt = np.zeros(len(rows), dtype=bool)
        okt[gt.query_idx] = True
        p_st = np.zeros((len(rows), 3))
        q_st = np.tile([0.0, 0.0, 0.0, 1.0], (len(rows), 1))
        p_st[gt.query_idx], q_st[gt.query_idx] = gt.p, gt.q
        n_unpaired += int((~okt).sum())
    p_c, q_c = follower_truth.p[rows], follower_truth.q[rows]
    p_sc, q_sc = geo.relative(p_st, q_st, p_c, q_c)  # T_S^C = (T_W^S)^-1 T_W^C
    in_range, in_fov = visible(p_sc, q_sc, cfg.max_range_m, cfg.fov_deg)
    n_out_of_range = int((okt & ~in_range).sum())
    n_out_of_fov = int((okt & in_range & ~in_fov).sum())
    keep = okt & in_range & in_fov
    rows, p_w, q_w, t_s, p_sc, q_sc = rows[keep], p_w[keep], q_w[keep], t_s[keep], p_sc[keep], q_sc[keep]
    # Noise on the relative pose, then back into the world through the smart vehicle's pose.
    draws = standard_draws(rng, len(rows))
    p_sc2, q_sc2 = perturb_xy_yaw(p_sc, q_sc, draws, cfg.sigma_m, np.radians(cfg.gamma_deg))
    p_wc, q_wc = geo.compose(p_w, q_w, p_sc2, q_sc2)
    outlier = rng.random(len(rows)) < cfg.outlier_fraction
    if outlier.any():
        ang = rng.uniform(-np.pi, np.pi, int(outlier.sum()))
        p_wc[outlier, 0] += cfg.outlier_offset_m * np.cos(ang)
        p_wc[outlier, 1] += cfg.outlier_offset_m * np.sin(ang)
    sig = covariance_sigmas(
        cfg.sigma_m, cfg.gamma_deg, "known", cfg.floor_sigma_m, cfg.floor_sigma_deg, cfg.floor_sigma_m
    )
    cov = pose_covariance(len(rows), *sig)
    t_c = tc[rows]
    frame = follower_truth.frame
    perceived = Trajectory(t_c, p_wc, q_wc, cov, frame=frame, child_frame=follower_truth.child_frame)
    relative = Trajectory(t_c, p_sc2, q_sc2, None, frame="smart", child_frame=follower_truth.child_frame)
    return PerceptionResult(
        perceived=perceived,
        relative=relative,
        smart_t_ns=t_s,
        outlier=outlier,
        n_candidates=len(tc),
        n_unpaired=n_unpaired,
        n_out_of_range=n_out_of_range,
        n_out_of_fov=n_out_of_fov,
    )
