"""Known answers for association, alignment, ATE, relative errors and NEES on constructed trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit import geometry as geo
from toolkit.errors import ConfigError, InputError
from toolkit.evaluate import evaluate
from toolkit.evaluate.align import align
from toolkit.evaluate.associate import associate, greedy_match
from toolkit.evaluate.relative import cumulative_distance, default_lengths, pairs_by_length
from toolkit.evaluate.stats import compute_stats
from toolkit.trajectory import Trajectory

T0 = 1_600_000_000_000_000_000


def drive(n: int = 1500, dt_ns: int = 10_000_000, seed: int = 0) -> Trajectory:
    """A smooth 3-D drive with turns, slopes and some roll/pitch (not collinear, not planar)."""
    s = np.arange(n) * dt_ns * 1e-9
    yaw = 0.5 * np.sin(s / 3.0) + s / 6.0
    v = np.stack([np.cos(yaw), np.sin(yaw), 0.1 * np.sin(s)], axis=1) * 3.0 * dt_ns * 1e-9
    p = np.cumsum(v, axis=0) + np.array([100.0, -50.0, 3.0])
    q = geo.quat_from_rpy(0.03 * np.sin(s), 0.02 * np.cos(s / 2), yaw)
    return Trajectory(T0 + np.arange(n, dtype=np.int64) * dt_ns, p, q)


def transform(tr: Trajectory, p_t, q_t, scale: float = 1.0) -> Trajectory:
    """scale * R * p + t, R * q for every pose."""
    n = len(tr)
    q_b = np.broadcast_to(np.asarray(q_t, float), (n, 4))
    return Trajectory(tr.t_ns, scale * geo.quat_rotate(q_b, tr.p) + p_t, geo.quat_multiply(q_b, tr.q), tr.cov)


def noisy(gt: Trajectory, seed: int, *, every: int = 2, jitter_ns: int = 2_000_000, sigma_m=0.05, drift=0.005):
    """A noisy, drifting, jittered estimate at 1/every of the ground-truth rate."""
    rng = np.random.default_rng(seed)
    idx = np.arange(0, len(gt), every)
    t = gt.t_ns[idx] + rng.integers(-jitter_ns, jitter_ns + 1, len(idx))
    p = gt.p[idx] + np.cumsum(rng.normal(0, drift, (len(idx), 3)), axis=0) + rng.normal(0, sigma_m, (len(idx), 3))
    q = geo.quat_multiply(gt.q[idx], geo.quat_from_rotvec(rng.normal(0, 0.01, (len(idx), 3))))
    return Trajectory(t, p, q)


# --------------------------------------------------------------------------- alignment known answers


def test_se3_removes_pure_offset():
    gt = drive()
    est = Trajectory(gt.t_ns, gt.p + np.array([3.0, -7.0, 0.5]), gt.q)
    ev = evaluate(gt, est, align="se3", relative=False)
    np.testing.assert_allclose(ev.alignment.translation, [-3.0, 7.0, -0.5], atol=1e-9)
    np.testing.assert_allclose(ev.alignment.rotation, np.eye(3), atol=1e-12)
    assert ev.alignment.scale == 1.0
    assert ev.ate.stats["trans"].max < 1e-9 and ev.ate.stats["rot"].max < 1e-6
    # without alignment the offset is the error
    raw = evaluate(gt, est, align="none", relative=False)
    np.testing.assert_allclose(raw.ate.trans_m, np.linalg.norm([3.0, -7.0, 0.5]), rtol=1e-12)


def test_sim3_recovers_scale_and_transform():
    gt = drive()
    q_t = geo.quat_from_rpy(0.2, -0.1, 1.1)
    est = transform(gt, np.array([4.0, 5.0, -6.0]), q_t, scale=0.4)
    ev = evaluate(gt, est, align="sim3", distances_m=[2.0, 5.0])
    assert ev.alignment.scale == pytest.approx(2.5, rel=1e-10)
    np.testing.assert_allclose(ev.alignment.rotation, geo.quat_to_matrix(geo.quat_conjugate(q_t)), atol=1e-10)
    assert ev.ate.stats["trans"].max < 1e-8 and ev.ate.stats["rot"].max < 1e-6
    for r in ev.relative:  # relative errors use the alignment scale: a scaled copy has none
        assert r.num_samples > 100
        assert r.stats["trans"].max < 1e-8 and r.stats["rot"].max < 1e-6
    se3 = evaluate(gt, est, align="se3", distances_m=[5.0])
    r = se3.relative[0]  # without the scale, the estimate's relative motion is 0.4x the truth's
    chord = np.linalg.norm(gt.p[r.end_index] - gt.p[r.start_index], axis=1)
    np.testing.assert_allclose(r.trans_m, 0.6 * chord, rtol=1e-9)


def test_posyaw_recovers_rotation_about_z():
    gt = drive()
    yaw = np.radians(30.0)
    est = transform(gt, np.array([1.0, 2.0, 0.0]), geo.quat_from_yaw(yaw))
    for frames in (-1, 1, 10):
        ev = evaluate(gt, est, align="posyaw", align_frames=frames, relative=False)
        assert ev.alignment.yaw_deg == pytest.approx(-30.0, abs=1e-9)
        assert ev.alignment.rotation[2, 2] == 1.0
        assert ev.ate.stats["trans"].max < 1e-9
        assert ev.ate.stats["yaw"].max < 1e-6


def test_posyaw_keeps_tilt_se3_removes_it():
    gt = drive()
    est = transform(gt, np.zeros(3), geo.quat_from_rpy(0.05, 0.0, 0.4))
    assert evaluate(gt, est, align="se3", relative=False).ate.stats["rot"].max < 1e-6
    ev = evaluate(gt, est, align="posyaw", relative=False)
    assert ev.ate.stats["rot"].mean > 1.0  # 4 DoF cannot undo a roll of 2.9 deg


def test_single_pose_alignment_uses_first_pose_exactly():
    gt = drive()
    q_t = geo.quat_from_rpy(0.1, 0.2, -0.7)
    est = transform(gt, np.array([9.0, 1.0, -2.0]), q_t)
    rng = np.random.default_rng(3)
    est = Trajectory(est.t_ns, est.p + np.r_[[np.zeros(3)], rng.normal(0, 0.3, (len(gt) - 1, 3))], est.q)
    ev = evaluate(gt, est, align="se3", align_frames=1, relative=False)
    assert ev.alignment.num_frames == 1
    assert ev.ate.trans_m[0] < 1e-9 and ev.ate.rot_deg[0] < 1e-6
    assert ev.ate.stats["trans"].mean > 0.2  # the later noise is not aligned away
    np.testing.assert_allclose(ev.alignment.rotation, geo.quat_to_matrix(geo.quat_conjugate(q_t)), atol=1e-12)
    with pytest.raises(ConfigError, match="sim3"):
        evaluate(gt, est, align="sim3", align_frames=1)


def test_first_n_frames_only():
    gt = drive()
    est = Trajectory(gt.t_ns, gt.p.copy(), gt.q)
    est.p[200:] += np.array([0.0, 5.0, 0.0])  # a jump after the first 200 poses
    ev = evaluate(gt, est, align="se3", align_frames=200, relative=False)
    assert ev.ate.trans_m[:200].max() < 1e-9
    np.testing.assert_allclose(ev.ate.trans_m[200:], 5.0, atol=1e-9)
    full = evaluate(gt, est, align="se3", relative=False)
    assert full.ate.trans_m[:200].min() > 1.0


def test_align_degenerate_inputs():
    p = np.zeros((5, 3))
    q = np.tile([0, 0, 0, 1.0], (5, 1))
    with pytest.raises(InputError, match="do not spread"):
        align(p, q, p, q, "se3")
    with pytest.raises(ConfigError, match="unknown alignment"):
        align(p, q, p, q, "affine")
    line = np.c_[np.arange(5.0), np.zeros(5), np.zeros(5)]
    assert align(line, q, line, q, "se3").degenerate


# --------------------------------------------------------------------------- ATE definitions


def test_ate_rotation_and_yaw_known():
    gt = drive(300)
    yaw_err = np.radians(2.0)
    est = Trajectory(gt.t_ns, gt.p, geo.quat_multiply(gt.q, geo.quat_from_yaw(np.full(300, yaw_err))))
    ev = evaluate(gt, est, align="none", relative=False)
    np.testing.assert_allclose(ev.ate.rot_deg, 2.0, atol=1e-9)
    # yaw of R_est R_gt^T is 2 deg only up to the small roll/pitch of gt; rpy stays consistent
    assert ev.ate.stats["yaw"].mean == pytest.approx(2.0, abs=0.01)
    assert ev.ate.stats["trans"].max == 0.0
    assert ev.ate.stats["scale"].max < 1e-9  # identical step lengths


def test_stats_definitions():
    s = compute_stats(np.array([1.0, 2.0, 3.0, 4.0]))
    assert s.rmse == pytest.approx(np.sqrt(7.5))
    assert (s.mean, s.median, s.min, s.max, s.num_samples) == (2.5, 2.5, 1.0, 4.0, 4)
    assert s.std == pytest.approx(np.sqrt(1.25))  # population std, as rpg and evo
    assert np.isnan(compute_stats(np.array([])).rmse)


# --------------------------------------------------------------------------- association


def rpg_associate(first, second, offset, max_diff):
    """rpg's algorithm as written (all pairs, sort, greedy), for cross-checking; first = est."""
    cand = sorted(
        (abs(a - (b + offset)), ia, ib)
        for ia, a in enumerate(first)
        for ib, b in enumerate(second)
        if abs(a - (b + offset)) < max_diff
    )
    used_a, used_b, out = set(), set(), []
    for _d, ia, ib in cand:
        if ia not in used_a and ib not in used_b:
            used_a.add(ia)
            used_b.add(ib)
            out.append((ia, ib))
    return sorted(out)


@pytest.mark.parametrize("seed", range(6))
def test_greedy_matches_rpg_bruteforce(seed):
    rng = np.random.default_rng(seed)
    # dense, conflicting stamps in integer microseconds (exact in float too, so rpg's ties are well defined)
    te = np.sort(rng.choice(200_000, size=150, replace=False)).astype(np.int64) * 1000
    tg = np.sort(rng.choice(200_000, size=220, replace=False)).astype(np.int64) * 1000
    md = 3_000_000
    e, g = greedy_match(te, tg, md)
    ref = rpg_associate(te.tolist(), tg.tolist(), 0, md)
    assert list(zip(e.tolist(), g.tolist(), strict=True)) == ref
    assert len(set(g.tolist())) == len(g)  # one-to-one


def test_offset_and_no_match_message():
    gt = drive(500)
    est = Trajectory(gt.t_ns + 2_500_000_000, gt.p, gt.q)
    ev = evaluate(gt, est, offset_s=-2.5, align="none", relative=False)
    assert ev.association.n_matched == 500 and ev.ate.stats["trans"].max == 0.0
    with pytest.raises(InputError) as ei:
        associate(gt, Trajectory(gt.t_ns + 100_000_000_000, gt.p, gt.q))
    msg = str(ei.value)
    assert "ground truth spans" in msg and "estimate spans" in msg and "1600000000.000" in msg


def test_fewer_than_two_matches():
    gt = drive(100)
    est = gt.select(slice(0, 1))
    with pytest.raises(InputError, match="need at least 2"):
        evaluate(gt, est)


def test_interpolation_exact_on_linear_motion():
    n = 50
    t = T0 + np.arange(n, dtype=np.int64) * 100_000_000
    p = np.c_[np.arange(n) * 1.0, np.arange(n) * 0.5, np.zeros(n)]
    yaw = np.arange(n) * 0.02
    gt = Trajectory(t, p, geo.quat_from_yaw(yaw))
    te = t[:-1] + 25_000_000  # a quarter between gt stamps
    est = Trajectory(te, p[:-1] + np.array([0.25, 0.125, 0.0]), geo.quat_from_yaw(yaw[:-1] + 0.005))
    ev = evaluate(gt, est, interpolate=True, max_diff_s=0.05, align="none", relative=False)
    assert ev.association.n_matched == n - 1 and ev.association.interpolated
    assert ev.ate.stats["trans"].max < 1e-12
    assert ev.ate.stats["rot"].max < 1e-6
    # nearest matching cannot find them within 20 ms
    with pytest.raises(InputError, match="no estimate stamp"):
        evaluate(gt, est, max_diff_s=0.02)


# --------------------------------------------------------------------------- relative errors


def test_relative_known_translation_and_rotation_drift():
    n = 101
    t = T0 + np.arange(n, dtype=np.int64) * 100_000_000
    gt = Trajectory(t, np.c_[np.arange(n) * 1.0, np.zeros(n), np.zeros(n)], np.tile([0, 0, 0, 1.0], (n, 1)))
    est = Trajectory(t, gt.p * 1.1, geo.quat_from_yaw(np.arange(n) * 0.01))
    ev = evaluate(gt, est, align="none", distances_m=[10.0])
    r = ev.relative[0]
    assert r.num_samples == 93  # starts 91..92 end early at the last pose (8..9 m, within 20 %)
    np.testing.assert_array_equal(r.end_index, np.minimum(r.start_index + 10, 100))
    k = r.end_index - r.start_index
    np.testing.assert_allclose(r.rot_deg, np.degrees(0.01 * k), rtol=1e-9)
    np.testing.assert_allclose(r.yaw_deg, np.degrees(0.01 * k), rtol=1e-9)
    np.testing.assert_allclose(r.gravity_deg, 0.0, atol=1e-9)
    np.testing.assert_allclose(r.rot_deg_per_m, np.degrees(0.01 * k) / 10.0, rtol=1e-9)
    # est travels 11 m in its own rotating frame; error norm |R_gt_rel^T t_est - t_gt|
    i, j = r.start_index, r.end_index
    rel_est = geo.relative(est.p[i], est.q[i], est.p[j], est.q[j])[0]
    np.testing.assert_allclose(r.trans_m, np.linalg.norm(rel_est - (gt.p[j] - gt.p[i]), axis=1), rtol=1e-12)
    np.testing.assert_allclose(r.trans_perc, r.trans_m / 10.0 * 100.0, rtol=1e-12)


def test_relative_gravity_component():
    n = 60
    t = T0 + np.arange(n, dtype=np.int64) * 100_000_000
    gt = Trajectory(t, np.c_[np.arange(n) * 1.0, np.zeros(n), np.zeros(n)], np.tile([0, 0, 0, 1.0], (n, 1)))
    est = Trajectory(t, gt.p, geo.quat_from_rpy(np.arange(n) * 0.002, np.zeros(n), np.zeros(n)))
    r = evaluate(gt, est, align="none", distances_m=[20.0]).relative[0]
    np.testing.assert_allclose(r.gravity_deg, np.degrees(0.002 * (r.end_index - r.start_index)), rtol=1e-9)
    assert r.end_index[0] == 20
    np.testing.assert_allclose(r.yaw_deg, 0.0, atol=1e-9)


def rpg_comparisons(distances, dist, max_dist_diff):
    """rpg's compute_comparison_indices_length: a list of ends, starts without an end dropped."""
    out = []
    for idx, d in enumerate(distances):
        best, err = -1, max_dist_diff
        for i in range(idx, len(distances)):
            if abs(distances[i] - (d + dist)) < err:
                best, err = i, abs(distances[i] - (d + dist))
        if best != -1:
            out.append(best)
    return out


def test_rpg_start_index_defect_is_fixed():
    # sparse ground truth: a 6 m jump in the middle leaves some starts without a 5 m (+-1 m) end
    steps = np.r_[np.full(20, 0.5), 6.3, np.full(20, 0.5)]
    d = np.r_[0.0, np.cumsum(steps)]
    i, j = pairs_by_length(d, 5.1, 1.02)
    assert (np.abs((d[j] - d[i]) - 5.1) <= 1.02).all()
    assert len(i) < len(d) - 1 and i[-1] > np.flatnonzero(np.diff(i) > 1)[0]  # a start in the middle has no end
    ends = rpg_comparisons(d.tolist(), 5.1, 1.02)
    assert sorted(ends) == sorted(j.tolist())  # the same set of ends...
    rpg_pairs = list(enumerate(ends))  # ...but rpg pairs the k-th end with start k
    assert rpg_pairs != list(zip(i.tolist(), j.tolist(), strict=True))
    wrong = [(s, e) for s, e in rpg_pairs if abs((d[e] - d[s]) - 5.1) > 1.02]
    assert wrong, "rpg's pairing should contain sub-trajectories of the wrong length here"


@pytest.mark.parametrize("seed", range(5))
def test_pairs_match_bruteforce_with_stationary_segments(seed):
    rng = np.random.default_rng(seed)
    n = 300
    steps = rng.exponential(0.3, n - 1) * (rng.random(n - 1) > 0.3)  # 30 % zero steps
    d = np.r_[0.0, np.cumsum(steps)]
    for L in (0.5, 3.0, 10.0, d[-1] * 0.6):
        i, j = pairs_by_length(d, L, 0.2 * L)
        ref = []
        for s in range(n - 1):
            miss = np.abs((d[s + 1 :] - d[s]) - L)
            k = int(np.argmin(miss))
            if miss[k] <= 0.2 * L:
                ref.append((s, s + 1 + k))
        assert list(zip(i.tolist(), j.tolist(), strict=True)) == ref


def test_default_lengths_are_rpgs():
    assert default_lengths(123.456) == [12.34, 24.69, 37.03, 49.38, 61.72]
    gt = drive()
    ev = evaluate(gt, noisy(gt, 1))
    assert [r.length_m for r in ev.relative] == default_lengths(gt.path_length())
    assert "re_" + f"{ev.relative[0].length_m:g}" + "m_trans_mean" in ev.flat()


def test_zero_length_ground_truth_for_relative_errors():
    n = 50
    t = T0 + np.arange(n, dtype=np.int64) * 10_000_000
    gt = Trajectory(t, np.zeros((n, 3)), np.tile([0, 0, 0, 1.0], (n, 1)))
    est = Trajectory(t, np.zeros((n, 3)) + 0.01, gt.q)
    with pytest.raises(InputError, match="does not move"):
        evaluate(gt, est, align="none")
    ev = evaluate(gt, est, align="none", relative=False)
    assert ev.ate.stats["trans"].mean == pytest.approx(np.sqrt(3) * 0.01)
    with pytest.raises(InputError, match="positive"):
        evaluate(drive(), drive(), distances_m=[0.0])


def test_unmatched_length_gives_nan_and_warning():
    gt = drive(300)
    ev = evaluate(gt, noisy(gt, 2), distances_m=[1e6])
    assert ev.relative[0].num_samples == 0 and np.isnan(ev.flat()["re_1000000m_trans_mean"])
    assert any("no sub-trajectory" in w for w in ev.warnings)


def test_cumulative_distance_matches_trajectory():
    gt = drive(200)
    np.testing.assert_allclose(cumulative_distance(gt.p), gt.distances(), rtol=1e-12)


# --------------------------------------------------------------------------- NEES


def _with_cov(gt: Trajectory, sigma_true: np.ndarray, sigma_claimed: np.ndarray, seed: int) -> Trajectory:
    rng = np.random.default_rng(seed)
    n = len(gt)
    ep = rng.normal(0, 1, (n, 3)) * sigma_true[:3]
    er = rng.normal(0, 1, (n, 3)) * sigma_true[3:]
    rpy = geo.rpy_from_quat(gt.q) + er
    cov = np.tile(np.diag(sigma_claimed**2), (n, 1, 1))
    return Trajectory(gt.t_ns, gt.p + ep, geo.quat_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2]), cov)


def test_nees_consistent_and_overconfident():
    gt = drive(2000)
    sig = np.array([0.3, 0.2, 0.1, 0.01, 0.01, 0.02])
    ok = evaluate(gt, _with_cov(gt, sig, sig, 4), align="none", relative=False)
    n = ok.nees
    assert n is not None and n.num_samples == 2000
    assert n.pos_bounds[0] < n.pos_mean < n.pos_bounds[1]
    assert n.pose_bounds[0] < n.pose_mean < n.pose_bounds[1]
    assert n.pos_mean == pytest.approx(3.0, rel=0.1) and n.pose_mean == pytest.approx(6.0, rel=0.1)
    assert 0.93 < n.pos_within_95 < 0.97
    bad = evaluate(gt, _with_cov(gt, 3 * sig, sig, 4), align="none", relative=False).nees
    assert bad.pos_mean == pytest.approx(27.0, rel=0.1) and bad.pos_mean > bad.pos_bounds[1]
    flat = bad.summary()
    assert flat["pos_consistent"] is False
    assert evaluate(gt, noisy(gt, 1), relative=False).nees is None


def test_nees_uses_rotated_covariance_after_alignment():
    gt = drive(1500)
    sig = np.array([0.5, 0.05, 0.05, 0.01, 0.01, 0.01])  # elongated along the estimate's x
    est = _with_cov(gt, sig, sig, 5)
    q_t = geo.quat_from_yaw(np.pi / 2)
    moved = est.transformed(np.array([3.0, 1.0, 0.0]), q_t)  # covariance rotated into the new axes
    assert moved.cov[0, 1, 1] == pytest.approx(0.25)
    a = evaluate(gt, est, align="none", relative=False).nees
    b = evaluate(gt, moved, align="se3", relative=False).nees
    assert b.pos_mean == pytest.approx(a.pos_mean, rel=0.05)


def test_posyaw_umeyama_is_the_least_squares_yaw():
    gt = drive(400)
    rng = np.random.default_rng(9)
    est = transform(gt, np.array([2.0, -1.0, 0.3]), geo.quat_from_yaw(0.8))
    est = Trajectory(est.t_ns, est.p + rng.normal(0, 0.2, est.p.shape), est.q)
    al = align(gt.p, gt.q, est.p, est.q, "posyaw")

    def cost(theta: float) -> float:
        r = geo.quat_to_matrix(geo.quat_from_yaw(theta))
        x = est.p @ r.T
        t = gt.p.mean(axis=0) - x.mean(axis=0)
        return float(np.sum((x + t - gt.p) ** 2))

    coarse = np.linspace(-np.pi, np.pi, 3601)
    c0 = coarse[np.argmin([cost(g) for g in coarse])]
    fine = np.linspace(c0 - 0.002, c0 + 0.002, 2001)
    best = fine[np.argmin([cost(g) for g in fine])]
    assert np.radians(al.yaw_deg) == pytest.approx(best, abs=4e-6)
    assert cost(np.radians(al.yaw_deg)) <= cost(best) + 1e-9


def test_greedy_offset_convention_matches_rpg():
    rng = np.random.default_rng(42)
    te = np.sort(rng.choice(100_000, size=80, replace=False)).astype(np.int64) * 1000
    tg = np.sort(rng.choice(100_000, size=90, replace=False)).astype(np.int64) * 1000 + 7_000_000
    est = Trajectory(te, np.zeros((80, 3)), np.tile([0, 0, 0, 1.0], (80, 1)))
    gt = Trajectory(tg, np.zeros((90, 3)), np.tile([0, 0, 0, 1.0], (90, 1)))
    a = associate(gt, est, max_diff_s=0.002, offset_s=0.007)
    ref = rpg_associate(te.tolist(), tg.tolist(), -7_000_000, 2_000_000)  # rpg adds its offset to the truth
    assert list(zip(a.est_index.tolist(), a.gt_index.tolist(), strict=True)) == ref
    assert len(ref) > 20
    np.testing.assert_array_less(np.abs(a.dt_ns), 2_000_000)


def test_greedy_random_small_cases_both_paths():
    """Many small cases: sparse ones take the vectorized path, colliding ones the compiled loop."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        ne, ng = rng.integers(1, 40, size=2)
        te = np.sort(rng.choice(3000, ne, replace=False)).astype(np.int64) * 1000
        tg = np.sort(rng.choice(3000, ng, replace=False)).astype(np.int64) * 1000
        md = int(rng.integers(1, 300)) * 1000
        e, g = greedy_match(te, tg, md)
        assert list(zip(e.tolist(), g.tolist(), strict=True)) == rpg_associate(te.tolist(), tg.tolist(), 0, md)
