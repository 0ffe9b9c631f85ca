"""The smoother as a fuse stage on a short generated scenario: consistency (NEES) with the true noise models,
no worse than node 2, its stream in the .rrd and the MCAP read back, `toolkit evaluate` on it, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("gtsam")

from toolkit.cli import app
from toolkit.config import load_config
from toolkit.evaluate.api import evaluate
from toolkit.evaluate.metric_names import fuse_metric_names
from toolkit.fuse import prepare_input, run_fuse, write_outputs

DURATION_S = 40.0
ON = ["smoother.enabled=true"]
# "True" noise models of the synthetic scenario (toolkit/ford/sensors.py, follower V2; toolkit/sim). The raw pose
# = truth + a Gauss-Markov error (x, y 0.1 m / 40 s; z 0.25 m / 5 s; roll, pitch 0.02 deg, yaw 0.12 deg / 60 s:
# the smoother's raw_bias_* defaults, derived from the same model) + white noise (x, y 0.012 m, z 0.30 m,
# attitude 0.005 deg) + the added raw_noise (sigma_m on x, y): the raw message covariance is set to exactly that
# white part. The perceived pose = truth + white noise on the relative x, y (perception.sigma_m) and a rotation
# about the body z axis (gamma_deg): in the world frame that is x, y and yaw noise as the message covariance
# says, but it also leaks into z, roll and pitch through the vehicles' tilt (not in the simulator's diagonal
# covariance), so the perceived poses are fused for x, y and yaw only (node2.pose1_config) and the floor is
# near zero. The motion has no "true" noise model: the scenario's path is smooth (jerk-limited plans, splines),
# see PRIOR_SHARE.
TRUE_NOISE = [
    "raw_noise.floor_sigma_m=0.012",
    "raw_noise.floor_sigma_deg=0.005",
    "raw_noise.z_sigma_m=0.30",
    "perception.floor_sigma_m=0.001",
    "perception.floor_sigma_deg=0.001",
    "node2.pose1_config=[true, true, false, false, false, true, false, false, false, false, false, false, false, "
    "false, false]",
]


def _prior_share() -> float:
    """The share of a constant-velocity smoother's position variance that its white-acceleration prior (PSD q)
    contributes, in steady state with dense position measurements (noise density r): the smoother is the Wiener
    filter H = q / (q + r w^4) and its variance density r H, of which the measurement noise passed through is
    r H^2; the ratio of the integrals does not depend on q or r (u = w (r/q)^(1/4)):
    1 - int (1 + u^4)^-2 du / int (1 + u^4)^-1 du = 1 - 3/4 = 1/4. A truth that is smooth at the smoother's
    bandwidth realizes none of it: e^2 / P = 3/4 per axis, whatever q."""
    from scipy.integrate import quad

    noise = quad(lambda u: (1 + u**4) ** -2, 0, np.inf)[0]
    total = quad(lambda u: 1 / (1 + u**4), 0, np.inf)[0]
    return 1.0 - noise / total


PRIOR_SHARE = _prior_share()


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    from bagfactory import synth_mcap

    return synth_mcap(tmp_path_factory.mktemp("scenario"), DURATION_S, seed=3)[1]


@pytest.fixture(scope="module")
def inp(scenario):
    return prepare_input(scenario, load_config(None, []))


@pytest.fixture(scope="module")
def result(inp):
    return run_fuse(inp, load_config(None, ON))


def test_consistent_with_the_true_noise_models(inp):
    """Map-frame NEES (no alignment) of the batch smoother, Monte-Carlo over 3 seeds of the fuse noise.

    x and y are perception-driven (fresh noise per seed). The scenario's path is smooth at the smoother's
    bandwidth (~1 Hz here), so of the claimed variance only the measurement noise's part is realized: e^2 / P
    = 1 - PRIOR_SHARE = 3/4 per axis, for any accel_psd (tests below: two values a decade apart). So the
    horizontal NEES divided by 3/4 must be inside the evaluator's chi-square 95 % band of 2 DoF over its
    samples (2 Hz: the smoother's error autocorrelation is 0.05 at 0.5 s, so the samples are nearly independent).
    z, roll and pitch are set by the raw poses' slow Gauss-Markov error, of which one scenario holds one
    realization (the same for every fuse seed: one draw, not a mean), so the 3-DoF position and 6-DoF pose NEES
    are asserted within a factor 2 of their DoF only.
    """
    from toolkit.evaluate.consistency import mean_nees_band
    from toolkit.sim.pairing import interpolate_poses

    assert PRIOR_SHARE == pytest.approx(0.25, abs=1e-9)
    for psd in (1.0, 0.1):
        pos, pose, xy = [], [], []
        for seed in range(3):
            cfg = load_config(
                None,
                [
                    *ON,
                    *TRUE_NOISE,
                    f"smoother.accel_psd=[{psd}, {psd}, 0.1, 0.01, 0.01, 0.1]",
                    "record.covariance_rate_hz=2",
                    f"seed={seed}",
                ],
            )
            res = run_fuse(inp, cfg, metrics_only=True)
            truth = res.streams["follower/ground_truth"]
            est = res.streams["follower/smoother"]
            ev = evaluate(truth, est, align="none", interpolate=True, relative=False)
            pos.append(ev.nees.pos[np.isfinite(ev.nees.pos)])
            pose.append(ev.nees.pose[np.isfinite(ev.nees.pose)])
            rows = np.flatnonzero(np.isfinite(est.cov[:, 0, 0]))
            _ok, p, _q = interpolate_poses(truth, est.t_ns[rows])
            e = est.p[rows, :2] - p[:, :2]
            xy.append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(est.cov[rows, :2, :2]), e))
        pos, pose, xy = np.concatenate(pos), np.concatenate(pose), np.concatenate(xy)
        assert len(xy) >= 3 * (2 * DURATION_S - 1)
        lo, hi = mean_nees_band(2, len(xy), 0.95)
        assert lo <= xy.mean() / (1.0 - PRIOR_SHARE) <= hi, (psd, xy.mean(), lo, hi)
        assert 1.5 <= pos.mean() <= 6.0 and 3.0 <= pose.mean() <= 12.0, (psd, pos.mean(), pose.mean())


def test_no_worse_than_node2_and_its_metrics_declared(result):
    m = result.metrics
    assert m["smoother_converged"] == 1.0
    assert m["smoother_ate_trans_rmse"] <= m["fused_ate_trans_rmse"]
    assert m["fused_over_smoother_ate_trans_rmse"] == pytest.approx(
        m["fused_ate_trans_rmse"] / m["smoother_ate_trans_rmse"]
    )
    cfg = load_config(None, ON)
    assert list(m) == list(fuse_metric_names(cfg.evaluate.distances_m, smoother=True))
    st = result.streams["follower/smoother"]
    assert st.frame == "map" and len(st) == pytest.approx(DURATION_S * cfg.node2.frequency, abs=2)
    finite = np.isfinite(st.cov[:, 0, 0])
    assert 1 <= finite.sum() <= DURATION_S + 2  # marginals at the ellipsoid rate (1 Hz), NaN between
    assert "smoother" in result.errors and len(result.errors["smoother"].t_ns) == len(st)


def test_recordings_hold_the_smoother_and_evaluate_reads_it(result, tmp_path):
    from rerun.chunk import RrdReader  # noqa: F401  (the real reader; rrd_inspect uses it)

    from toolkit.io.rrd_read import inspect_rrd

    cfg = load_config(None, ON)
    rrd, mcap = tmp_path / "run.rrd", tmp_path / "run.mcap"
    write_outputs(result, cfg, rrd=rrd, mcap=mcap)
    entities = set(inspect_rrd(rrd))
    assert any("smoother" in p for p in entities), sorted(entities)
    assert any("smoother" in p and "cov" in p for p in entities)
    from rosbags.highlevel import AnyReader

    st = result.streams["follower/smoother"]
    with AnyReader([mcap]) as reader:
        conns = [c for c in reader.connections if c.topic == "/follower/smoother"]
        assert conns and conns[0].msgtype == "nav_msgs/msg/Odometry"
        msgs = [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages(connections=conns)]
    pos = np.array([(m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z) for m in msgs])
    np.testing.assert_array_equal(pos, st.p)
    gt = f"{mcap}:/follower/ground_truth"
    est = f"{mcap}:/follower/smoother"
    out = CliRunner().invoke(
        app,
        ["evaluate", "--gt", gt, "--est", est, "--align", "posyaw", "--interpolate", "--max-diff", "0.01", "--json"],
    )
    assert out.exit_code == 0, out.output
    import json

    ev = json.loads(out.output)
    # NEES on the rows with a marginal (the ellipsoid rate), as the run's own evaluation counts them
    assert 0 < ev["nees"]["num_samples"] == result.metrics["smoother_nees_num_samples"]
    assert ev["nees"]["num_samples"] <= int(np.isfinite(st.cov[:, 0, 0]).sum())
    assert ev["metrics"]["ate_trans_rmse"] == pytest.approx(result.metrics["smoother_ate_trans_rmse"], rel=1e-6)


@pytest.mark.parametrize(
    "overrides, pattern",
    [
        (["smoother.lag_s=0"], "lag must be > 0"),
        (["smoother.lag_s=-1", "smoother.solver=fixed_lag"], "lag must be > 0"),
        (["smoother.solver=ukf"], "smoother.solver"),
    ],
)
def test_bad_config_is_a_one_line_error(scenario, tmp_path, overrides, pattern):
    args = ["fuse", str(scenario), "--mcap", str(tmp_path / "o.mcap")]
    for o in [*ON, *overrides]:
        args += ["--set", o]
    out = CliRunner().invoke(app, args)
    assert out.exit_code == 2 and pattern in out.output and out.output.count("\n") == 1, out.output
    assert not (tmp_path / "o.mcap").exists()


def test_gtsam_missing_is_a_one_line_error(scenario, tmp_path, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "gtsam", None)
    out = CliRunner().invoke(app, ["fuse", str(scenario), "--set", ON[0], "--mcap", str(tmp_path / "o.mcap")])
    assert out.exit_code == 2 and "pip install 'gtsam>=4.3'" in out.output and out.output.count("\n") == 1
    assert not (tmp_path / "o.mcap").exists()


def test_not_converged_is_reported_and_outputs_are_written(inp, tmp_path):
    cfg = load_config(None, [*ON, "smoother.robust=cauchy", "smoother.robust_k=0.5", "smoother.max_iterations=1"])
    res = run_fuse(inp, cfg)
    assert res.metrics["smoother_converged"] == 0.0
    assert res.notes and "did NOT converge" in res.notes[0] and "error" in res.notes[0]
    written = write_outputs(res, cfg, mcap=tmp_path / "o.mcap")
    assert (tmp_path / "o.mcap").is_file() and written


def test_fixed_lag_sits_between_the_batch_smoother_and_the_filter(inp, result):
    """What lag buys: iSAM2 with a 2 s lag uses less future data than the batch smoother and more than node 2."""
    fl = run_fuse(inp, load_config(None, [*ON, "smoother.solver=fixed_lag", "smoother.lag_s=2.0"]), metrics_only=True)
    m, b = fl.metrics, result.metrics
    assert m["smoother_converged"] == 1.0
    assert 0.98 * b["smoother_ate_trans_rmse"] <= m["smoother_ate_trans_rmse"] <= b["fused_ate_trans_rmse"]


def test_raw_error_defaults_are_the_generators():
    """An empty [smoother] raw_bias_sigma / raw_bias_tau_s is the synthetic follower's /pose_raw Gauss-Markov
    error as toolkit/ford/sensors.py defines it (one definition); six values override it (degrees for angles)."""
    from toolkit.ford.sensors import noise_model
    from toolkit.fuse.smoother import settings_of

    v2 = noise_model(2)
    s = settings_of(load_config(None, []))
    np.testing.assert_allclose(s.raw_bias_sigma[:3], v2.raw_pos_gm_sigma_m, rtol=0, atol=0)
    np.testing.assert_allclose(s.raw_bias_sigma[:3], (0.1, 0.1, 0.25), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.degrees(s.raw_bias_sigma[3:]), (0.02, 0.02, 0.12), rtol=1e-12)
    assert s.raw_bias_tau_s == (40.0, 40.0, 5.0, 60.0, 60.0, 60.0)
    mine = settings_of(load_config(None, ["smoother.raw_bias_sigma=[0.3, 0.3, 0.6, 0.05, 0.05, 0.1]"]))
    np.testing.assert_allclose(mine.raw_bias_sigma, (0.3, 0.3, 0.6, *np.radians([0.05, 0.05, 0.1])), rtol=1e-12)
    from toolkit.errors import ConfigError

    with pytest.raises(ConfigError, match=r"smoother\.raw_bias_sigma"):
        settings_of(load_config(None, ["smoother.raw_bias_sigma=[0.3, 0.3]"]))
