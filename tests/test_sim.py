"""The simulator stages alone, against answers known by construction or from independent code."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from toolkit import geometry as geo
from toolkit.config import PerceptionConfig, RawNoiseConfig
from toolkit.sim.decimate import drop_mask, keep_every
from toolkit.sim.noise import add_raw_noise, perturb_xy_yaw
from toolkit.sim.pairing import interpolate_at, nearest_pairs
from toolkit.sim.perception import simulate_perception
from toolkit.trajectory import Trajectory

RATE_HZ = 200.0


def straight_road(
    n: int = 400, heading_rad: float = 0.0, offset_m: float = 0.0, speed_mps: float = 10.0, t0_ns: int = 0
) -> Trajectory:
    """A vehicle driving a straight road through the origin along `heading_rad`, `offset_m` ahead."""
    t = t0_ns + np.arange(n, dtype=np.int64) * int(1e9 / RATE_HZ)
    s = offset_m + speed_mps * (t - t0_ns) * 1e-9
    p = np.stack([s * np.cos(heading_rad), s * np.sin(heading_rad), np.full(n, 3.0)], axis=1)
    q = np.tile(geo.quat_from_yaw(heading_rad), (n, 1))
    return Trajectory(t, p, q)


def exact(**kw) -> PerceptionConfig:
    return replace(PerceptionConfig(), sigma_m=0.0, gamma_deg=0.0, **kw)


# --------------------------------------------------------------------------- perception


@pytest.mark.parametrize("heading_deg", [0.0, 37.0, -120.0])
def test_follower_20m_behind_on_straight_road(heading_deg):
    h = np.radians(heading_deg)
    smart = straight_road(heading_rad=h, offset_m=20.0)
    follower = straight_road(heading_rad=h, offset_m=0.0)
    res = simulate_perception(smart, follower, exact(), np.random.default_rng(0))
    assert len(res.perceived) == len(follower)
    np.testing.assert_allclose(res.relative.p, np.tile([-20.0, 0.0, 0.0], (len(follower), 1)), atol=1e-9)
    np.testing.assert_allclose(geo.quat_angle(res.relative.q), 0.0, atol=1e-9)
    # zero noise: composing back gives the follower's true world pose
    np.testing.assert_allclose(res.perceived.p, follower.p, atol=1e-9)
    np.testing.assert_allclose(
        geo.quat_angle(geo.quat_multiply(geo.quat_conjugate(follower.q), res.perceived.q)), 0, atol=1e-9
    )


def test_relative_pose_matches_matrix_algebra():
    rng = np.random.default_rng(1)
    n = 50
    ps, pc = rng.normal(size=(n, 3)) * 30, rng.normal(size=(n, 3)) * 30
    qs, qc = Rotation.random(n, random_state=2).as_quat(), Rotation.random(n, random_state=3).as_quat()
    smart = Trajectory(np.arange(n) * 5_000_000, ps, qs)
    follower = Trajectory(np.arange(n) * 5_000_000, pc, qc)
    res = simulate_perception(smart, follower, exact(), rng)
    r_s = Rotation.from_quat(qs)  # T_S^C = (T_W^S)^-1 T_W^C = (R_S^T R_C, R_S^T (p_C - p_S))
    np.testing.assert_allclose(res.relative.p, r_s.inv().apply(pc - ps), atol=1e-9)
    np.testing.assert_allclose(
        geo.quat_to_matrix(res.relative.q), (r_s.inv() * Rotation.from_quat(qc)).as_matrix(), atol=1e-9
    )


def test_perception_noise_statistics_and_yaw_about_z():
    n = 40_000
    smart = straight_road(n, heading_rad=0.7, offset_m=25.0)
    follower = straight_road(n, heading_rad=0.7)
    cfg = replace(PerceptionConfig(), sigma_m=0.6, gamma_deg=10.0)
    res = simulate_perception(smart, follower, cfg, np.random.default_rng(5))
    d = res.relative.p - np.array([-25.0, 0.0, 0.0])
    assert np.std(d[:, 0]) == pytest.approx(0.6, rel=0.03)
    assert np.std(d[:, 1]) == pytest.approx(0.6, rel=0.03)
    np.testing.assert_array_equal(d[:, 2], 0.0)  # z untouched
    rpy = res.relative.rpy()
    np.testing.assert_allclose(rpy[:, :2], 0.0, atol=1e-12)  # a rotation about z only
    assert np.degrees(np.std(rpy[:, 2])) == pytest.approx(10.0, rel=0.03)
    # in the world, the position error is the relative one rotated by the smart heading: same spread
    e = res.perceived.p - follower.p
    assert np.std(e[:, 0]) == pytest.approx(0.6, rel=0.03) and np.std(e[:, 1]) == pytest.approx(0.6, rel=0.03)
    # yaw noise does not move the perceived position (rotation of the relative pose about its own origin)
    cfg_yaw = replace(cfg, sigma_m=0.0)
    res2 = simulate_perception(smart, follower, cfg_yaw, np.random.default_rng(5))
    np.testing.assert_allclose(res2.perceived.p, follower.p, atol=1e-9)
    # covariance from the known noise (plus the floor)
    assert res.perceived.cov[0, 0, 0] == pytest.approx(0.6**2 + cfg.floor_sigma_m**2)
    assert res.perceived.cov[0, 5, 5] == pytest.approx(np.radians(np.hypot(10.0, cfg.floor_sigma_deg)) ** 2)


def test_perception_seeded():
    smart, follower = straight_road(300, offset_m=15.0), straight_road(300)
    cfg = replace(PerceptionConfig(), sigma_m=0.5, gamma_deg=5.0)
    a = simulate_perception(smart, follower, cfg, np.random.default_rng(11))
    b = simulate_perception(smart, follower, cfg, np.random.default_rng(11))
    c = simulate_perception(smart, follower, cfg, np.random.default_rng(12))
    np.testing.assert_array_equal(a.perceived.p, b.perceived.p)
    assert not np.allclose(a.perceived.p, c.perceived.p)


def test_perception_only_within_max_dt():
    # the smart vehicle's poses stop for 1 s in the middle: no perceived pose where the gap is >= 0.1 s away
    smart = straight_road(600, offset_m=20.0)
    gap = (smart.t_ns >= 1_000_000_000) & (smart.t_ns < 2_000_000_000)
    smart = smart.select(~gap)
    follower = straight_road(600)
    res = simulate_perception(smart, follower, exact(max_dt_s=0.1), np.random.default_rng(0))
    t = follower.t_ns
    near = np.min(np.abs(t[:, None] - smart.t_ns[None, :]), axis=1) < 100_000_000
    np.testing.assert_array_equal(res.perceived.t_ns, t[near])
    assert res.n_unpaired == int((~near).sum()) > 0
    np.testing.assert_allclose(res.perceived.p, follower.p[near], atol=1e-9)


def test_perception_interpolates_a_slow_smart_stream():
    smart = keep_every(straight_road(800, offset_m=20.0), 40)  # 5 Hz
    follower = straight_road(800)
    near = simulate_perception(smart, follower, exact(max_dt_s=0.1), np.random.default_rng(0))
    interp = simulate_perception(smart, follower, exact(max_dt_s=0.11, interpolate=True), np.random.default_rng(0))
    # nearest neighbour with the ground truth composes back exactly; interpolation too (the motion is linear)
    np.testing.assert_allclose(
        near.perceived.p, follower.select(np.isin(follower.t_ns, near.perceived.t_ns)).p, atol=1e-9
    )
    # the midpoints between 5 Hz samples are exactly 0.1 s from both: not < max_dt, so not paired
    assert len(near.perceived) == 800 - near.n_unpaired and np.all(np.diff(near.smart_t_ns) >= 0)
    inside = (follower.t_ns >= smart.t_ns[0]) & (follower.t_ns <= smart.t_ns[-1])
    assert len(interp.perceived) == int(inside.sum())
    np.testing.assert_allclose(interp.relative.p[:, 0], -20.0, atol=1e-9)


def test_range_and_field_of_view():
    smart = straight_road(200, offset_m=20.0)
    follower = straight_road(200)
    r = np.random.default_rng(0)
    assert len(simulate_perception(smart, follower, exact(max_range_m=25.0), r).perceived) == 200
    far = simulate_perception(smart, follower, exact(max_range_m=15.0), r)
    assert len(far.perceived) == 0 and far.n_out_of_range == 200
    # the leader straight ahead: seen by a narrow camera
    assert len(simulate_perception(smart, follower, exact(fov_deg=10.0), r).perceived) == 200
    # a follower looking 90 degrees to the left of the road: the leader at -90 deg bearing
    side = replace(follower, q=np.tile(geo.quat_from_yaw(np.pi / 2), (200, 1)))
    blind = simulate_perception(smart, side, exact(fov_deg=120.0), r)
    assert len(blind.perceived) == 0 and blind.n_out_of_fov == 200
    assert len(simulate_perception(smart, side, exact(fov_deg=200.0), r).perceived) == 200


def test_gross_outliers():
    smart, follower = straight_road(5000, offset_m=20.0), straight_road(5000)
    res = simulate_perception(
        smart, follower, exact(outlier_fraction=0.3, outlier_offset_m=8.0), np.random.default_rng(3)
    )
    frac = res.outlier.mean()
    assert 0.27 < frac < 0.33
    err = np.linalg.norm(res.perceived.p - follower.p, axis=1)
    np.testing.assert_allclose(err[res.outlier], 8.0, atol=1e-9)
    np.testing.assert_allclose(err[~res.outlier], 0.0, atol=1e-9)


def test_compose_with_the_smart_vehicles_raw_pose():
    smart, follower = straight_road(300, offset_m=20.0), straight_road(300)
    raw = replace(smart, p=smart.p + np.array([0.7, -0.4, 0.0]))  # the smart vehicle's own estimate, biased
    res = simulate_perception(smart, follower, exact(smart_pose="raw"), np.random.default_rng(0), smart_world=raw)
    np.testing.assert_allclose(res.perceived.p - follower.p, np.tile([0.7, -0.4, 0.0], (300, 1)), atol=1e-9)


# --------------------------------------------------------------------------- raw-pose noise


def test_raw_noise_zero_gives_truth():
    tr = straight_road(100, heading_rad=0.3)
    cfg = replace(RawNoiseConfig(), sigma_m=0.0, gamma_deg=0.0)
    out = add_raw_noise(tr, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(out.p, tr.p)
    np.testing.assert_array_equal(out.q, tr.q)


def test_raw_noise_statistics_covariance_and_rotation_about_body_z():
    n = 50_000
    rng = np.random.default_rng(7)
    q = Rotation.random(n, random_state=8).as_quat()
    tr = Trajectory(np.arange(n) * 5_000_000, rng.normal(size=(n, 3)), q)
    cfg = replace(RawNoiseConfig(), sigma_m=2.5, gamma_deg=1.0)
    out = add_raw_noise(tr, cfg, np.random.default_rng(9))
    d = out.p - tr.p
    assert np.std(d[:, 0]) == pytest.approx(2.5, rel=0.02) and np.std(d[:, 1]) == pytest.approx(2.5, rel=0.02)
    np.testing.assert_array_equal(d[:, 2], 0.0)
    # the rotation added is about the body z axis: R' = R Rz(theta) (independent check with scipy)
    delta = Rotation.from_quat(tr.q).inv() * Rotation.from_quat(out.q)
    rv = delta.as_rotvec()
    np.testing.assert_allclose(rv[:, :2], 0.0, atol=1e-9)
    assert np.degrees(np.std(rv[:, 2])) == pytest.approx(1.0, rel=0.02)
    assert out.cov.shape == (n, 6, 6)
    assert out.cov[0, 0, 0] == pytest.approx(2.5**2 + cfg.floor_sigma_m**2)
    assert out.cov[0, 5, 5] == pytest.approx(np.radians(np.hypot(1.0, cfg.floor_sigma_deg)) ** 2)
    fixed = add_raw_noise(tr.select(slice(0, 10)), replace(cfg, covariance="fixed", fixed_sigma_m=3.0), rng)
    assert fixed.cov[0, 0, 0] == pytest.approx(9.0)


def test_paper_quaternion_is_a_rotation_about_z():
    # The paper prints q_noise = (0, 0, cos(theta/2), sin(theta/2)) (x, y, z, w): read literally it is a
    # rotation by pi - theta about z, a half turn for theta ~ 0. The intent is (0, 0, sin, cos).
    theta = np.radians(3.0)
    literal = np.array([0.0, 0.0, np.cos(theta / 2), np.sin(theta / 2)])
    assert np.degrees(geo.quat_angle(literal)) == pytest.approx(177.0)
    _p, q = perturb_xy_yaw(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 1.0]]), 0.0, theta)
    assert np.degrees(geo.yaw_from_quat(q)[0]) == pytest.approx(3.0)


# --------------------------------------------------------------------------- pairing and decimation


def test_nearest_pairs_known_answer():
    ref = np.array([0, 100, 250, 1000], dtype=np.int64)
    query = np.array([-60, 40, 50, 170, 175, 600, 1059, 1060], dtype=np.int64)
    pr = nearest_pairs(query, ref, max_dt_ns=60)
    # -60: |dt| = 60 is not < 60; 50: tie between 0 and 100 -> the earlier; 175: 75 from both 100 and 250 -> none
    np.testing.assert_array_equal(pr.query_idx, [1, 2, 6])
    np.testing.assert_array_equal(pr.ref_idx, [0, 0, 3])
    np.testing.assert_array_equal(pr.dt_ns, [40, 50, 59])


def test_nearest_pairs_against_brute_force():
    rng = np.random.default_rng(4)
    for _ in range(20):
        ref = np.sort(rng.integers(0, 10_000, rng.integers(1, 60)))
        query = np.sort(rng.integers(-500, 10_500, rng.integers(1, 80)))
        max_dt = int(rng.integers(1, 400))
        pr = nearest_pairs(query, ref, max_dt)
        d = np.abs(query[:, None] - ref[None, :])
        best = d.min(axis=1)
        expect = np.flatnonzero(best < max_dt)
        np.testing.assert_array_equal(pr.query_idx, expect)
        np.testing.assert_array_equal(np.abs(pr.dt_ns), best[expect])
        assert np.all(np.abs(pr.dt_ns) < max_dt)


def test_interpolation_halfway():
    t = np.array([0, 100, 200], dtype=np.int64)
    p = np.array([[0.0, 0, 0], [10.0, 0, 0], [10.0, 10.0, 0]])
    q = geo.quat_from_yaw(np.array([0.0, 0.4, 0.8]))
    res = interpolate_at(Trajectory(t, p, q), np.array([-10, 50, 150, 200, 260]), max_dt_ns=60)
    np.testing.assert_array_equal(res.query_idx, [1, 2, 3])
    np.testing.assert_allclose(res.p, [[5.0, 0, 0], [10.0, 5.0, 0], [10.0, 10.0, 0]])
    np.testing.assert_allclose(geo.yaw_from_quat(res.q), [0.2, 0.6, 0.8])


def test_decimation_like_topic_tools_drop():
    tr = straight_road(10)
    kept = keep_every(tr, 3)  # `drop IN 2 3`: forwards the 3rd, 6th, 9th message
    np.testing.assert_array_equal(kept.t_ns, tr.t_ns[[2, 5, 8]])
    assert keep_every(tr, 1) is tr
    np.testing.assert_array_equal(np.flatnonzero(drop_mask(10, 1, 4)), [1, 2, 3, 5, 6, 7, 9])
    # 200 Hz -> 5 Hz over 10 s: 2000 -> 50 messages
    assert len(keep_every(straight_road(2000), 40)) == 50
