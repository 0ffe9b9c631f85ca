"""Scientific fidelity (issue 16): the calibrated default scenario against the paper, and honest covariances."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.config import load_config, set_dotted
from toolkit.fuse.nodes import anchored_track_covariance
from toolkit.sim.noise import correlated_floor_inflation, raw_covariance
from toolkit.trajectory import Trajectory

PAPER_BASIC_MEAN_M = 0.127  # paper, Results: no added raw noise, perception sigma = 5 m, gamma = 5 deg


def _track(p: np.ndarray, cov: np.ndarray) -> Trajectory:
    n = len(p)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return Trajectory(np.arange(n, dtype=np.int64) * 5_000_000, p, q, cov=cov, frame="map", child_frame="base_link")


def test_anchored_track_covariance_hand_computed_and_monte_carlo() -> None:
    anchor_p = np.array([10.0, -5.0, 1.0])
    c_anchor = np.diag([4.0, 4.0, 1.0, 1e-6, 1e-6, 1e-4])
    p = anchor_p + np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [30.0, -40.0, 2.0]])
    own = np.tile(np.eye(6) * 0.01, (3, 1, 1))
    out = anchored_track_covariance(_track(p, own), anchor_p, c_anchor).cov
    # at the anchor: its covariance added as it is
    np.testing.assert_allclose(out[0], own[0] + c_anchor, atol=1e-15)
    # 100 m ahead along x: a yaw error dth_z moves y by 100 dth_z, a pitch error moves z by -100 dth_y
    c1 = out[1] - own[1]
    assert c1[0, 0] == pytest.approx(4.0) and c1[1, 1] == pytest.approx(4.0 + 1e4 * 1e-4)
    assert c1[2, 2] == pytest.approx(1.0 + 1e4 * 1e-6)
    assert c1[1, 5] == pytest.approx(100 * 1e-4) and c1[2, 4] == pytest.approx(-100 * 1e-6)
    # an independent check: the covariance of p + dp + dth x r over sampled anchor errors
    rng = np.random.default_rng(0)
    e = rng.multivariate_normal(np.zeros(6), c_anchor, size=400_000)
    r = p[2] - anchor_p
    moved = np.concatenate([e[:, :3] + np.cross(e[:, 3:], r), e[:, 3:]], axis=1)
    emp = np.cov(moved.T)
    np.testing.assert_allclose(out[2] - own[2], emp, atol=0.05 * np.sqrt(np.outer(np.diag(emp), np.diag(emp))).max())
    np.testing.assert_allclose(np.diag(out[2] - own[2]), np.diag(emp), rtol=0.02)


def test_correlated_floor_inflation_is_the_variance_of_a_gauss_markov_mean() -> None:
    """1 + 2 tau f: the variance of the mean of N samples of a Gauss-Markov error, times N / sigma^2."""
    from toolkit.ford.sensors import gauss_markov

    tau_s, rate_hz, n, reps = 0.5, 20.0, 2000, 300
    rng = np.random.default_rng(1)
    means = np.array([gauss_markov(rng, n, 1.0 / rate_hz, 1.0, tau_s).mean() for _ in range(reps)])
    assert means.var() * n == pytest.approx(correlated_floor_inflation(tau_s, rate_hz), rel=0.2)
    assert correlated_floor_inflation(0.0, 200.0) == 1.0  # white: nothing inflated


def test_raw_covariance_inflates_the_floors_at_the_raw_rate() -> None:
    cfg = load_config(None, ["raw_noise.correlation_time_s=2", "raw_noise.floor_sigma_m=0.1"]).raw_noise
    n = 50
    tr = _track(np.zeros((n, 3)), np.zeros((n, 6, 6)))
    sd_200 = np.sqrt(raw_covariance(tr, cfg)[0, 0, 0])
    assert sd_200 == pytest.approx(np.hypot(2.5, 0.1 * np.sqrt(1 + 2 * 2 * 200)))
    slow = Trajectory(tr.t_ns[::2], tr.p[::2], tr.q[::2], cov=tr.cov[::2], frame="map")  # 100 Hz
    assert np.sqrt(raw_covariance(slow, cfg)[0, 0, 0]) == pytest.approx(np.hypot(2.5, 0.1 * np.sqrt(1 + 400)))


def test_yaw_noise_about_the_start_moves_the_position_with_it() -> None:
    from toolkit import geometry as geo
    from toolkit.sim.noise import add_raw_noise

    n = 400
    p = np.zeros((n, 3))
    p[:, 0] = np.linspace(0.0, 1000.0, n)  # a straight 1 km drive along x
    tr = _track(p, np.zeros((n, 6, 6)))
    body = load_config(None, ["raw_noise.sigma_m=0", "raw_noise.gamma_deg=1"]).raw_noise
    start = load_config(None, ["raw_noise.sigma_m=0", "raw_noise.gamma_deg=1", "raw_noise.yaw_pivot=start"]).raw_noise
    a = add_raw_noise(tr, body, np.random.default_rng(4))
    b = add_raw_noise(tr, start, np.random.default_rng(4))
    np.testing.assert_array_equal(a.p, p)  # the paper's R' = R q(theta): orientation only
    np.testing.assert_allclose(a.q, b.q)  # the same yaw draws
    yaw = geo.yaw_from_quat(b.q)
    np.testing.assert_allclose(b.p[:, 0], p[:, 0] * np.cos(yaw), atol=1e-9)
    np.testing.assert_allclose(b.p[:, 1], p[:, 0] * np.sin(yaw), atol=1e-9)  # 1 km x 1 deg: ~17 m
    assert np.std(b.p[-50:, 1]) > 10.0


# ------------------------------------------------------------------- the calibrated default scenario


@pytest.fixture(scope="module")
def default_input(tmp_path_factory: pytest.TempPathFactory):
    """The embedded default scenario (300 s, seed 0: what the README's tables run on), in a private cache."""
    from toolkit.fuse import prepare_input

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOOLKIT_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        yield prepare_input(None, load_config(None, []))


def _metrics(inp, overrides: list[str], seed: int = 0) -> dict[str, float]:
    from toolkit.fuse import run_fuse

    return run_fuse(inp, set_dotted(load_config(None, overrides), "seed", seed), metrics_only=True).metrics


def test_paper_basic_is_within_30_percent_of_the_paper(default_input) -> None:
    m = _metrics(default_input, ["raw_noise.sigma_m=0.0", "perception.sigma_m=5.0", "perception.gamma_deg=5.0"])
    assert abs(m["fused_ate_trans_mean"] / PAPER_BASIC_MEAN_M - 1.0) < 0.3, m["fused_ate_trans_mean"]
    # the orientation error is the raw attitude's (hundredths to tenths of a degree), not the paper's 1.08 deg
    assert m["fused_ate_rot_mean_deg"] < 0.5


def test_table1_baseline_varies_with_the_seed(default_input) -> None:
    base = [_metrics(default_input, [], seed)["baseline_ate_trans_rmse"] for seed in (0, 1, 2)]
    assert len(set(base)) == 3 and np.ptp(base) > 0.003, base  # the injected noise, not only the scenario
    assert 0.5 < np.mean(base) < 1.0  # the paper: 0.846 m


def test_honest_covariances_and_why_not_everywhere(default_input) -> None:
    honest = _metrics(default_input, [])
    paper = _metrics(default_input, ["node2.baseline_covariance=filter"])
    # the baseline (no absolute input) carries the anchor's error in the map frame: honest there ...
    assert 1.5 < honest["baseline_map_nees_pos_mean"] < 6.0, honest["baseline_map_nees_pos_mean"]
    assert paper["baseline_map_nees_pos_mean"] > 30.0  # the filter's own: metres off, sure of centimetres
    # ... while alignment removes the very offset its covariance holds, so aligned it is (honestly) cautious
    assert honest["baseline_nees_pos_mean"] < 1.0 < paper["baseline_nees_pos_mean"]
    # the estimates are the same: only the covariance changed
    assert honest["baseline_ate_trans_rmse"] == paper["baseline_ate_trans_rmse"]
    assert honest["fused_ate_trans_rmse"] == paper["fused_ate_trans_rmse"]
    # node 2 (perception makes it absolute): honest in the map frame
    assert 1.5 < honest["fused_map_nees_pos_mean"] < 6.0, honest["fused_map_nees_pos_mean"]
