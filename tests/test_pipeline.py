"""The whole fuse pipeline on a short generated scenario: real bags (synth) -> real MCAP (convert) ->
simulator -> two EKF nodes -> metrics, the MCAP recording read back with rosbags and mcap, the CLI
end to end, and every bad input of issue 4 (one-line error, exit 2, nothing written)."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from toolkit import geometry as geo
from toolkit.cli import app
from toolkit.config import config_to_dict, load_config
from toolkit.errors import ConfigError, InputError, ToolkitError
from toolkit.fuse import prepare_input, run_fuse
from toolkit.record.flatten import text_config
from toolkit.record.mcap_out import write_fuse_mcap
from toolkit.sim.pairing import interpolate_poses

DURATION_S = 40.0


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    """Synth bags (40 s) and their converted MCAP, made once for the module."""
    from bagfactory import synth_mcap

    bags, mcap = synth_mcap(tmp_path_factory.mktemp("scenario"), DURATION_S, seed=3)
    return {"bags": bags, "mcap": mcap}


@pytest.fixture(scope="module")
def inp(scenario):
    return prepare_input(scenario["mcap"], load_config(None, []))


@pytest.fixture(scope="module")
def result(inp):
    return run_fuse(inp, load_config(None, []))


# --------------------------------------------------------------------------- the pipeline


def _near(t_ns: np.ndarray, ref_ns: np.ndarray, max_ns: int) -> np.ndarray:
    """Which stamps have a reference stamp within max_ns (where an associating evaluator has a pair)."""
    i = np.clip(np.searchsorted(ref_ns, t_ns), 1, len(ref_ns) - 1)
    return np.minimum(np.abs(ref_ns[i] - t_ns), np.abs(ref_ns[i - 1] - t_ns)) <= max_ns


def test_fused_with_perception_beats_the_baseline_under_high_raw_noise(inp, result):
    m = result.metrics
    assert m["fused_ate_trans_rmse"] < 0.3, m["fused_ate_trans_rmse"]
    assert m["fused_ate_trans_rmse"] < m["baseline_ate_trans_rmse"] / 4
    # still with even noisier odometry and a noisier perception
    hi = run_fuse(inp, load_config(None, ["raw_noise.sigma_m=5", "perception.sigma_m=0.9", "perception.gamma_deg=15"]))
    assert hi.metrics["fused_ate_trans_rmse"] < hi.metrics["baseline_ate_trans_rmse"] / 3
    # without alignment, the evaluator agrees with the pipeline's own error series where both have the pose (the
    # evaluator associates within max_diff_s; the series interpolates across ground-truth outages too)
    plain = run_fuse(inp, load_config(None, ["evaluate.align=none"]))
    e = plain.errors["node2"]
    near = _near(e.t_ns, plain.streams["follower/ground_truth"].t_ns, 10_000_000)
    assert np.sqrt(np.mean(e.trans_err_m[near] ** 2)) == pytest.approx(plain.metrics["fused_ate_trans_rmse"], rel=0.02)
    # the map-frame metrics of every run are exactly the unaligned evaluation's
    for stream in ("fused", "baseline"):
        for name in ("ate_trans_rmse", "ate_yaw_rmse_deg", "nees_pos_mean"):
            assert m[f"{stream}_map_{name}"] == pytest.approx(plain.metrics[f"{stream}_{name}"], rel=1e-12)
    assert m["baseline_map_ate_trans_rmse"] > 2 * m["baseline_ate_trans_rmse"]  # the anchor's offset
    # unaligned, the relative-mode baseline keeps the first raw pose's error as an offset
    assert plain.metrics["baseline_ate_trans_rmse"] > m["baseline_ate_trans_rmse"]


def test_streams_frames_and_diagnostics(inp, result):
    s = result.streams
    assert set(s) == {
        "smart/ground_truth",
        "smart/raw",
        "follower/ground_truth",
        "follower/raw",
        "follower/noisy_raw",
        "follower/perceived",
        "follower/node1",
        "follower/node2",
        "follower/baseline",
    }
    assert all(t.frame == "map" for t in s.values())
    gt = s["follower/ground_truth"]
    # noisy raw: the raw poses plus noise of the configured size, at the same stamps
    np.testing.assert_array_equal(s["follower/noisy_raw"].t_ns, s["follower/raw"].t_ns)
    d = s["follower/noisy_raw"].p - s["follower/raw"].p
    assert np.std(d[:, :2]) == pytest.approx(2.5, rel=0.05) and np.all(d[:, 2] == 0)
    # perceived: at the follower's ground-truth stamps, within max_dt of a smart pose; error ~ sigma
    per = s["follower/perceived"]
    assert set(per.t_ns) <= set(gt.t_ns) and len(per) > 0.95 * len(gt)
    _, p, _ = interpolate_poses(gt, per.t_ns)
    assert np.std(per.p[:, :2] - p[:, :2]) == pytest.approx(0.3, rel=0.1)
    # map -> odom is the follower's true start; node 1 lives in odom, reported in map
    n1 = s["follower/node1"]
    tf = {(tr.frame, tr.child_frame): tr for tr in result.transforms}
    assert list(tf) == [("map", "odom"), ("odom", "base_link")]
    ob = tf[("odom", "base_link")]
    start_p, start_q = np.broadcast_to(gt.p[0], ob.p.shape), np.broadcast_to(gt.q[0], ob.q.shape)
    np.testing.assert_allclose(geo.compose(start_p, start_q, ob.p, ob.q)[0], n1.p, rtol=0, atol=1e-6)
    # relative mode: the baseline's first pose is exactly the start pose mapped through map -> odom
    base = s["follower/baseline"]
    assert np.linalg.norm(base.p[0] - gt.p[0]) < 1e-6
    for name in ("follower/node1", "follower/node2", "follower/baseline"):
        tr = s[name]
        assert tr.cov.shape == (len(tr), 6, 6) and tr.twist.shape == (len(tr), 6)
    assert set(result.diagnostics) == {"node1/raw", "node2/raw", "node2/perception", "baseline/raw"}
    dp = result.diagnostics["node2/perception"]
    assert len(dp.t_ns) == len(per) and dp.labels == ("x", "y", "z", "roll", "pitch", "yaw")
    assert result.metrics["perceived_fused"] == len(per) and result.metrics["perceived_gated"] == 0
    assert set(result.errors) == {"noisy_raw", "perceived", "node1", "node2", "baseline"}
    assert set(result.gps) == {"smart", "follower"}
    g = result.gps["follower"]
    t0 = max(getattr(inp, k).t_ns[0] for k in ("smart_truth", "smart_raw", "follower_truth", "follower_raw"))
    assert g.t_ns[0] >= t0 and np.all(np.abs(g.lat_deg - 42.29) < 0.1) and len(g.t_ns) > 100
    assert result.config == config_to_dict(load_config(None, []))
    for k in ("fused_ate_trans_rmse", "baseline_ate_trans_rmse", "fused_ate_rot_rmse_deg", "fused_ate_yaw_rmse_deg"):
        assert np.isfinite(result.metrics[k])
    assert {"load", "raw_noise", "perception", "node1", "node2", "baseline", "filter"} <= set(result.timings_s)


def _se3(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N, 4, 4) homogeneous transforms from positions and x-y-z-w quaternions, built with scipy."""
    from scipy.spatial.transform import Rotation

    m = np.tile(np.eye(4), (len(p), 1, 1))
    m[:, :3, :3] = Rotation.from_quat(q).as_matrix()
    m[:, :3, 3] = p
    return m


def test_map_to_odom_chains_node1_into_node2(result):
    """The /tf series against an independent construction: 4x4 matrices from scipy, node 1 interpolated
    with np.interp and scipy's Slerp (not the toolkit's geometry or interpolation)."""
    from scipy.spatial.transform import Rotation, Slerp

    tfs = {(tf.frame, tf.child_frame): (tf.t_ns, tf.p, tf.q) for tf in result.transforms}
    t_mo, p_mo, q_mo = tfs[("map", "odom")]
    t_ob, p_ob, q_ob = tfs[("odom", "base_link")]
    n1 = result.streams["follower/node1"]
    n2 = result.streams["follower/node2"]
    # odom -> base_link: node 1's world-frame estimate taken back through the static map -> odom transform,
    # which is the follower's true start pose (the paper: the map and the start are known)
    gt = result.streams["follower/ground_truth"]
    m_wl = _se3(gt.p[:1], gt.q[:1])[0]
    m_ob = np.linalg.inv(m_wl) @ _se3(n1.p, n1.q)
    np.testing.assert_array_equal(t_ob, n1.t_ns)
    np.testing.assert_allclose(_se3(p_ob, q_ob), m_ob, atol=1e-9)
    # map -> odom at node 2's stamps inside node 1's span: map_T_base (node 2) * odom_T_base (node 1)^-1
    inside = (n2.t_ns >= n1.t_ns[0]) & (n2.t_ns <= n1.t_ns[-1])
    assert inside.sum() > 0.9 * len(n2)
    np.testing.assert_array_equal(t_mo, n2.t_ns[inside])
    t = n2.t_ns[inside]
    tf_, ts = t.astype(np.float64), n1.t_ns.astype(np.float64)
    m1 = np.tile(np.eye(4), (len(t), 1, 1))
    m1[:, :3, :3] = Slerp(ts, Rotation.from_matrix(m_ob[:, :3, :3]))(tf_).as_matrix()
    m1[:, :3, 3] = np.stack([np.interp(tf_, ts, m_ob[:, k, 3]) for k in range(3)], axis=1)
    expected = _se3(n2.p[inside], n2.q[inside]) @ np.linalg.inv(m1)
    got = _se3(p_mo, q_mo)
    np.testing.assert_allclose(got[:, :3, 3], expected[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(got[:, :3, :3], expected[:, :3, :3], atol=1e-7)  # slerp variants: ~1e-8 apart
    # and the chain closes: map_T_odom * odom_T_base = node 2's map_T_base
    np.testing.assert_allclose((got @ m1)[:, :3, 3], n2.p[inside], atol=1e-6)
    # a moving map -> odom (not a constant): node 2 corrects node 1's drift
    assert np.ptp(p_mo, axis=0).max() > 0.01


def test_decimation_determinism_and_modes(inp, result):
    cfg = load_config(None, ["decimate.raw_keep_every=2", "decimate.perception_keep_every=40"])
    dec = run_fuse(inp, cfg)
    raw = result.streams["follower/noisy_raw"]
    assert len(dec.streams["follower/noisy_raw"]) == len(raw) // 2
    assert len(dec.streams["follower/perceived"]) == len(result.streams["follower/perceived"]) // 40
    assert dec.metrics["fused_ate_trans_rmse"] < dec.metrics["baseline_ate_trans_rmse"]
    again = run_fuse(inp, load_config(None, []))
    assert again.metrics["fused_ate_trans_rmse"] == result.metrics["fused_ate_trans_rmse"]
    other = run_fuse(inp, load_config(None, ["seed=1"]))
    assert other.metrics["fused_ate_trans_rmse"] != result.metrics["fused_ate_trans_rmse"]
    off = run_fuse(inp, load_config(None, ["perception.enabled=false"]))
    np.testing.assert_array_equal(off.streams["follower/node2"].p, off.streams["follower/baseline"].p)
    assert "follower/perceived" not in off.streams
    for mode in ("absolute", "differential"):
        r = run_fuse(inp, load_config(None, [f"node2.raw_fusion={mode}"]))
        assert r.metrics["fused_ate_trans_rmse"] < 0.5
    # a gate on perception with gross outliers rejects them
    gated = run_fuse(
        inp,
        load_config(
            None,
            ["perception.outlier_fraction=0.05", "perception.outlier_offset_m=15", "node2.pose1_rejection_threshold=5"],
        ),
    )
    assert gated.metrics["perceived_gated"] >= 0.8 * gated.metrics["perception_outliers"] > 0


def test_metrics_only_gives_the_same_metrics_without_the_recording_streams(inp, result):
    lean = run_fuse(inp, load_config(None, []), metrics_only=True)
    assert lean.metrics == result.metrics  # bit for bit: node 1 and the error series never feed a metric
    assert "follower/node1" not in lean.streams and not lean.errors and not lean.gps
    assert "node1" not in lean.timings_s and lean.timings_s["node2"] > 0
    np.testing.assert_array_equal(lean.streams["follower/node2"].p, result.streams["follower/node2"].p)
    gated = ["perception.outlier_fraction=0.05", "perception.outlier_offset_m=15", "node2.pose1_rejection_threshold=5"]
    full, part = (run_fuse(inp, load_config(None, gated), metrics_only=m).metrics for m in (False, True))
    assert full == part and full["perceived_gated"] > 0


def test_window_and_vehicle_checks(inp):
    r = run_fuse(inp, load_config(None, ["input.start_s=5", "input.duration_s=10"]))
    assert r.metrics["duration_s"] == pytest.approx(10.0, abs=0.01)
    with pytest.raises(ConfigError, match=r"input\.start_s"):
        run_fuse(inp, load_config(None, ["input.start_s=1000"]))
    with pytest.raises(ConfigError, match="prepared for V1 / V2"):
        run_fuse(inp, load_config(None, ["input.smart_vehicle=2", "input.follower_vehicle=1"]))


def test_bags_are_converted_on_the_fly(scenario, inp, tmp_path, monkeypatch):
    monkeypatch.setenv("TOOLKIT_CACHE_DIR", str(tmp_path / "cache"))
    from_bags = prepare_input(scenario["bags"], load_config(None, []))
    for k in ("smart_truth", "smart_raw", "follower_truth", "follower_raw"):
        a, b = getattr(from_bags, k), getattr(inp, k)
        np.testing.assert_array_equal(a.t_ns, b.t_ns)
        np.testing.assert_array_equal(a.p, b.p)
    assert len(list((tmp_path / "cache").glob("bags-*.mcap"))) == 1


def test_default_scenario_is_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("TOOLKIT_CACHE_DIR", str(tmp_path / "cache"))
    cfg = load_config(None, ["input.scenario_duration_s=15"])
    first = prepare_input(None, cfg)
    cached = list((tmp_path / "cache").glob("default-*.mcap"))
    assert len(cached) == 1 and "s0" in cached[0].name
    mtime = cached[0].stat().st_mtime_ns
    second = prepare_input(None, cfg)
    assert cached[0].stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(first.follower_truth.p, second.follower_truth.p)
    assert "default scenario" in first.source


def test_decoded_input_is_kept_beside_the_toolkits_own_mcaps_only(scenario, tmp_path, monkeypatch):
    import shutil

    from toolkit.fuse.cache import load_cached
    from toolkit.fuse.load import load_fuse_input

    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setenv("TOOLKIT_CACHE_DIR", str(cache))
    mcap = Path(shutil.copy(scenario["mcap"], cache / "bags-x.mcap"))
    direct = load_fuse_input(mcap, 1, 2)

    def same(a, b) -> None:
        for name in ("smart_truth", "smart_raw", "follower_truth", "follower_raw"):
            ta, tb = getattr(a, name), getattr(b, name)
            np.testing.assert_array_equal(ta.t_ns, tb.t_ns)
            np.testing.assert_array_equal(ta.p, tb.p)
            np.testing.assert_array_equal(ta.q, tb.q)
            np.testing.assert_array_equal(ta.cov, tb.cov)
        assert a.gps.keys() == b.gps.keys() and a.metadata == b.metadata

    same(load_cached(mcap, 1, 2), direct)
    (kept,) = cache.glob("bags-x.input-*.pickle")
    same(load_cached(mcap, 1, 2), direct)  # from the kept copy
    kept.write_bytes(kept.read_bytes()[:1000])  # a truncated copy is not trusted: decoded and kept again
    same(load_cached(mcap, 1, 2), direct)
    assert [p.stat().st_size > 1000 for p in cache.glob("bags-x.input-*.pickle")] == [True]
    same(load_cached(mcap, 2, 1), load_fuse_input(mcap, 2, 1))  # other vehicles: another key, one copy kept
    assert len(list(cache.glob("bags-x.input-*.pickle"))) == 1
    user = Path(shutil.copy(scenario["mcap"], tmp_path / "mine.mcap"))
    same(load_cached(user, 1, 2), direct)
    assert not list(tmp_path.glob("*.pickle"))  # a user's MCAP is read as is, nothing written beside it


# --------------------------------------------------------------------------- the MCAP recording


def test_mcap_recording_read_back_with_rosbags(result, tmp_path):
    from rosbags.highlevel import AnyReader

    out = write_fuse_mcap(tmp_path / "run.mcap", result)
    counts: dict[str, int] = {}
    odo: dict[str, list] = {}
    tf_pairs = set()
    with AnyReader([out]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, t_log, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic in ("/follower/node2", "/follower/perceived") or (conn.topic == "/tf" and len(tf_pairs) < 2):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.topic == "/tf":
                    tr = msg.transforms[0]
                    tf_pairs.add((tr.header.frame_id, tr.child_frame_id))
                else:
                    odo.setdefault(conn.topic, []).append((t_log, msg))
    assert types["/follower/node2"] == "nav_msgs/msg/Odometry"
    assert types["/follower/perceived"] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert types["/follower/ground_truth"] == "geometry_msgs/msg/PoseStamped"
    assert types["/tf"] == "tf2_msgs/msg/TFMessage"
    for name, tr in result.streams.items():
        assert counts["/" + name] == len(tr), name
    n2 = result.streams["follower/node2"]
    msgs = odo["/follower/node2"]
    t = np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for _, m in msgs])
    np.testing.assert_array_equal(t, n2.t_ns)
    assert all(t_log == s for (t_log, _), s in zip(msgs, n2.t_ns, strict=True))
    cov = np.stack([np.asarray(m.pose.covariance).reshape(6, 6) for _, m in msgs])
    np.testing.assert_array_equal(cov, n2.cov)  # the filter's covariance, bit for bit
    tw = np.stack([np.asarray(m.twist.covariance).reshape(6, 6) for _, m in msgs])
    np.testing.assert_array_equal(tw, n2.twist_cov)
    pos = np.array([(m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z) for _, m in msgs])
    np.testing.assert_array_equal(pos, n2.p)
    assert msgs[0][1].header.frame_id == "map" and msgs[0][1].child_frame_id == "base_link"
    assert np.array_equal(np.asarray(msgs[0][1].twist.twist.linear.x), n2.twist[0, 0])
    per = result.streams["follower/perceived"]
    pcov = np.stack([np.asarray(m.pose.covariance).reshape(6, 6) for _, m in odo["/follower/perceived"]])
    np.testing.assert_array_equal(pcov, per.cov)
    assert tf_pairs == {("map", "odom"), ("odom", "base_link")}


def test_mcap_recording_metadata_and_independent_reader(result, tmp_path):
    from mcap.reader import make_reader

    out = write_fuse_mcap(tmp_path / "run.mcap", result)
    with open(out, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        n = sum(1 for _ in reader.iter_messages(topics=["/follower/baseline"]))
        times = [m.log_time for _s, _c, m in reader.iter_messages(log_time_order=False)]
    assert meta["fuse_config"] == text_config(result.config)
    assert meta["fuse_config"]["perception.sigma_m"] == "0.3"
    assert float(meta["fuse_metrics"]["fused_ate_trans_rmse"]) == result.metrics["fused_ate_trans_rmse"]
    assert n == len(result.streams["follower/baseline"])
    assert times == sorted(times)  # written in log-time order
    # our own columnar reader gives back the streams exactly
    from toolkit.io.mcap_poses import read_topics

    back = read_topics(out, ["/follower/node2", "/follower/perceived", "/smart/ground_truth"])
    np.testing.assert_array_equal(back.streams["/follower/node2"].cov, result.streams["follower/node2"].cov)
    np.testing.assert_allclose(
        back.streams["/smart/ground_truth"].q, result.streams["smart/ground_truth"].q, atol=1e-15
    )


# --------------------------------------------------------------------------- the command and bad inputs


def _run(*args: str):
    return CliRunner().invoke(app, ["fuse", *args])


def test_cli_end_to_end(scenario, tmp_path):
    out = tmp_path / "o"
    r = _run(str(scenario["mcap"]), "--mcap", str(out / "run.mcap"), "--set", "input.duration_s=15", "--seed", "4")
    assert r.exit_code == 0, r.output
    assert "with perception (node 2)" in r.stdout and "without perception (baseline)" in r.stdout
    assert "x real time" in r.stdout and str(out / "run.mcap") in r.stdout
    cfg_file = out / "run.config.toml"
    written = load_config(cfg_file, [])
    assert written.seed == 4 and written.input.duration_s == 15.0
    # an existing output is refused without --force, before any work
    r2 = _run(str(scenario["mcap"]), "--mcap", str(out / "run.mcap"))
    assert r2.exit_code == 2 and "exists; pass --force" in r2.stderr


def _write_mcap(path: Path, topics: dict[str, tuple[float, float]], rate_hz: float = 50.0) -> Path:
    """A small ROS 2 MCAP of PoseStamped topics, each over its (t0_s, t1_s), written with rosbags' types."""
    from toolkit.io.mcap_writer import McapWriter
    from toolkit.ros.typestores import ros2_typestore

    T = ros2_typestore().types
    with McapWriter(path) as w:
        for topic, (t0, t1) in topics.items():
            for k, ts in enumerate(np.arange(t0, t1, 1.0 / rate_hz)):
                t_ns = round(ts * 1e9)
                hdr = T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="map"
                )
                pose = T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=10.0 * k / rate_hz, y=0.0, z=0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                )
                w.write(
                    topic,
                    "geometry_msgs/msg/PoseStamped",
                    t_ns,
                    T["geometry_msgs/msg/PoseStamped"](header=hdr, pose=pose),
                )
    return path


def _assert_clean_failure(r, out_dir: Path, pattern: str) -> None:
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert pattern in lines[0], lines[0]
    assert not out_dir.exists() or not any(out_dir.iterdir()), list(out_dir.iterdir())


def test_bad_input_no_overlap(tmp_path):
    topics = {f"/v1/{t}": (0.0, 10.0) for t in ("pose_ground_truth", "pose_raw")}
    topics |= {f"/v2/{t}": (20.0, 30.0) for t in ("pose_ground_truth", "pose_raw")}
    src = _write_mcap(tmp_path / "apart.mcap", topics)
    out = tmp_path / "out"
    _assert_clean_failure(_run(str(src), "--mcap", str(out / "r.mcap")), out, "no overlap in time between")


def test_bad_input_missing_topics(tmp_path):
    src = _write_mcap(tmp_path / "few.mcap", {"/v1/pose_raw": (0.0, 2.0), "/v2/pose_raw": (0.0, 2.0)})
    scenario_like = _write_mcap(tmp_path / "v2.mcap", {"/v2/pose_ground_truth": (0.0, 2.0), "/v2/pose_raw": (0.0, 2.0)})
    out = tmp_path / "out"
    r = _run(str(src), "--mcap", str(out / "r.mcap"))
    _assert_clean_failure(r, out, "missing the topic(s) fuse needs: /v1/pose_ground_truth, /v2/pose_ground_truth")
    assert "present: /v1/pose_raw (PoseStamped), /v2/pose_raw (PoseStamped)" in r.stderr
    with pytest.raises(InputError, match="missing the topic"):
        prepare_input(src, load_config(None, []))
    # a recording of other vehicles: the error says which are there and how to pick them
    with pytest.raises(InputError, match=r"vehicles with ground truth here: V2 \(choose them with --set input\.smart"):
        prepare_input(scenario_like, load_config(None, ["input.smart_vehicle=3"]))


def test_bad_input_follower_never_in_range(scenario, tmp_path):
    out = tmp_path / "out"
    r = _run(str(scenario["mcap"]), "--mcap", str(out / "r.mcap"), "--set", "perception.max_range_m=2")
    _assert_clean_failure(r, out, "never within perception")
    assert "farther than perception.max_range_m = 2 m" in r.stderr


@pytest.mark.parametrize(
    ("override", "pattern"),
    [
        ("perception.sigmaa=0.3", "unknown configuration key perception.sigmaa"),
        ("perception.sigma_m=high", "perception.sigma_m: expected a number, got 'high'"),
        ("decimate.raw_keep_every=0.5", "decimate.raw_keep_every: expected an integer"),
    ],
)
def test_bad_config_values(scenario, tmp_path, override, pattern):
    out = tmp_path / "out"
    _assert_clean_failure(_run(str(scenario["mcap"]), "--mcap", str(out / "r.mcap"), "--set", override), out, pattern)


def test_bad_input_files(tmp_path):
    out = tmp_path / "out"
    _assert_clean_failure(_run(str(tmp_path / "nope.mcap"), "--mcap", str(out / "r.mcap")), out, "no such file")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 100)
    _assert_clean_failure(_run(str(junk), "--mcap", str(out / "r.mcap")), out, "junk.mcap")
    txt = tmp_path / "poses.txt"
    txt.write_text("0 0 0 0 0 0 0 1\n")
    _assert_clean_failure(_run(str(txt)), out, "converted .mcap or the Ford .bag files")


def test_result_with_replaced_streams_is_still_recordable(result, tmp_path):
    # a result without node 1 (e.g. from another tool) records without tf, not a crash
    streams = {k: v for k, v in result.streams.items() if k != "follower/node1"}
    out = write_fuse_mcap(tmp_path / "partial.mcap", replace(result, streams=streams))
    assert out.stat().st_size > 0


def test_bad_input_ros1_encoded_mcap(scenario, tmp_path):
    # `convert --encoding ros1` keeps NED poses and host-clock header stamps: not what fuse can use
    from toolkit.ford.convert import ConvertOptions, convert

    src = tmp_path / "ros1.mcap"
    convert(scenario["bags"], src, ConvertOptions(encoding="ros1"))
    out = tmp_path / "out"
    _assert_clean_failure(_run(str(src), "--mcap", str(out / "r.mcap")), out, "fuse needs ENU poses")


def test_cli_records_every_stream_to_rrd(scenario, tmp_path):
    """The real pipeline's result through the .rrd writer: every stream, error series and sensor present."""
    from toolkit.io.rrd_read import summarize_rrd
    from toolkit.record import rrd_paths as paths

    rrd = tmp_path / "o" / "run.rrd"
    r = _run(str(scenario["mcap"]), "--record", str(rrd), "--set", "input.duration_s=10")
    assert r.exit_code == 0, r.output
    counts = summarize_rrd(rrd)
    inp = prepare_input(scenario["mcap"], load_config(None, []))
    res = run_fuse(inp, load_config(rrd.with_name("run.config.toml"), []))
    for name, traj in res.streams.items():
        assert counts["/" + paths.pose_entity(name)] == len(traj), name
    for name, err in res.errors.items():
        assert counts["/" + paths.translation_error_entity(name)] == len(err.t_ns), name
    for sensor, d in res.diagnostics.items():
        assert counts["/" + paths.nis_entity(sensor)] == len(d.t_ns), sensor


def test_evo_reads_the_recording_and_agrees_on_the_error(result, tmp_path):
    """An independent implementation: evo's APE on the recorded MCAP equals the pipeline's error."""
    pytest.importorskip("evo")
    from evo.core import metrics, sync
    from evo.tools import file_interface
    from rosbags.rosbag2 import Reader

    out = write_fuse_mcap(tmp_path / "run.mcap", result)
    reader = Reader(out)
    reader.open()
    try:
        est = file_interface.read_bag_trajectory(reader, "/follower/node2")
        gt = file_interface.read_bag_trajectory(reader, "/follower/ground_truth")
    finally:
        reader.close()
    g, e = sync.associate_trajectories(gt, est, max_diff=0.003)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((g, e))
    err = result.errors["node2"]
    ours = err.trans_err_m[_near(err.t_ns, result.streams["follower/ground_truth"].t_ns, 3_000_000)]
    assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(np.sqrt(np.mean(ours**2)), rel=0.01)


def test_a_failed_recording_leaves_no_output(scenario, tmp_path):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a file where a folder is needed")
    out = tmp_path / "out"
    r = _run(
        str(scenario["mcap"]),
        "--record",
        str(blocker / "r.rrd"),
        "--mcap",
        str(out / "r.mcap"),
        "--set",
        "input.duration_s=5",
    )
    _assert_clean_failure(r, out, "not_a_dir is a file, not a folder")  # refused before any work
    # the library call (no CLI pre-check): the recording that failed takes its sibling with it
    from toolkit.fuse import write_outputs

    inp = prepare_input(scenario["mcap"], load_config(None, []))
    with pytest.raises(ConfigError, match=r"evaluate\.align = posyaw: cannot align"):
        run_fuse(inp, load_config(None, ["input.duration_s=5"]))  # still standing: nothing to align on
    cfg = load_config(None, ["input.duration_s=5", "evaluate.align=none"])
    res = run_fuse(inp, cfg)
    with pytest.raises(ToolkitError, match=r"cannot write .*not_a_dir/r\.rrd: "):  # write_rrd wraps the OS error
        write_outputs(res, cfg, rrd=blocker / "r.rrd", mcap=out / "r.mcap")
    assert not out.exists() or not any(out.iterdir())


def test_warm_up_loads_the_compiled_kernels_in_a_fresh_process():
    code = (
        "import sys\n"
        "from toolkit.filter import kernel as K\n"
        "assert not K.run_ops_flat.signatures and 'toolkit.evaluate.api' not in sys.modules\n"
        "from toolkit.fuse import warm_up\n"
        "warm_up()\n"
        "print(len(K.run_ops_flat.signatures), 'toolkit.evaluate.api' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["1", "True"]  # the kernel loaded (one signature, as a fuse run uses it)
