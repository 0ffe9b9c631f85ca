"""perception.source = "lidar" and "topic" inside `toolkit fuse` on real files: a short `synth --lidar red` drive
converted by `toolkit convert` (PointCloud2 + /tf_static), and an MCAP written with rosbags carrying both
vehicles' poses and the simulator's perceived poses as PoseWithCovarianceStamped. The lead vehicle's relative pose
is checked against the two ground truths computed here (not the module's truth helper), and the bad inputs through
the real command (exit 2, one line, nothing written)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from bagfactory import rewrite_mcap, synth_lidar_mcap
from scipy.stats import chi2
from test_bad_input import assert_one_line_error

from toolkit import geometry as geo
from toolkit.config import load_config
from toolkit.detect.associate import ASSOCIATED
from toolkit.errors import InputError
from toolkit.perceive.revolutions import (
    SensorRevolution,
    iter_sensor_revolutions,
    merge_revolutions,
    recut_revolutions,
)
from toolkit.sim.pairing import interpolate_poses
from toolkit.trajectory import Trajectory

PERCEIVED_TOPIC = "/v2/perceived_pose"
LIDAR = ["--set", "perception.source=lidar", "--set", "evaluate.align=none"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def lidar_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """15 s of the synthetic drive with the front-left roof LiDAR (both vehicles wait ~5 s at the start)."""
    return synth_lidar_mcap(tmp_path_factory.mktemp("lidar"), 15.0, 0, ("red",))


@pytest.fixture(scope="module")
def lidar_run(lidar_mcap: Path, cache: Path):
    from toolkit.fuse import prepare_input, run_fuse

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOOLKIT_CACHE_DIR", str(cache))
        cfg = load_config(None, ["perception.source=lidar", "evaluate.align=none"])
        inp = prepare_input([lidar_mcap], cfg)
        return inp, cfg, run_fuse(inp, cfg)


def _xy_rmse(est: Trajectory, truth: Trajectory, after_ns: int) -> float:
    sel = est.t_ns > after_ns
    ok, p, _q = interpolate_poses(truth, est.t_ns[sel])
    d = est.p[sel][ok, :2] - p[ok, :2]
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def test_lidar_perception_associates_the_lead_never_a_wrong_box_and_beats_the_baseline(lidar_run) -> None:
    _inp, _cfg, res = lidar_run
    m, det = res.metrics, res.detections
    assert det is not None and len(det.t_ns) == m["detection_revolutions"] >= 140  # 15 s at 10 Hz
    assoc = det.status == ASSOCIATED
    assert m["detection_associated"] == assoc.sum() >= 30
    assert m["detection_wrong"] == 0 and m["detection_ambiguous"] == 0
    # both vehicles stand still at the start next to parked cars; the follower's own localization (its raw poses
    # fused absolutely, ~0.3 m) makes a V2V gate that holds the lead's box alone, so the track starts after the
    # confirmation revolutions, standing still (the parked cars stay out of the gate: no wrong association)
    truth = res.streams["follower/ground_truth"]
    first = int(det.t_ns[np.flatnonzero(assoc)[0]])
    moved = np.hypot(*(truth.p[np.searchsorted(truth.t_ns, first)] - truth.p[0])[:2])
    assert moved < 0.1 and (first - int(det.t_ns[0])) * 1e-9 < 1.0
    # the relative pose against the two ground truths, computed here: T_C^S = (T_W^C)^-1 T_W^S at the stamps
    # the perceived poses carry (when the lead's points were seen)
    smart = res.streams["smart/ground_truth"]
    perceived = res.streams["follower/perceived"]
    ok_s, p_s, q_s = interpolate_poses(smart, perceived.t_ns)
    ok_c, p_c, q_c = interpolate_poses(truth, perceived.t_ns)
    assert ok_s.all() and ok_c.all()
    p_rel, q_rel = geo.relative(p_c, q_c, p_s, q_s)
    rel = det.rel[assoc]
    err = np.column_stack([rel[:, :2] - p_rel[:, :2], geo.wrap_angle(rel[:, 2] - geo.yaw_from_quat(q_rel))])
    assert np.abs(err[:, :2]).max() < 0.15 and np.degrees(np.abs(err[:, 2])).max() < 1.5
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(det.rel_cov[assoc]), err)
    # not overconfident (upper end of the 99.9 % band of 3 DoF). The lower end is not asserted: on this short
    # one-sensor drive the box fit's covariance (toolkit.detect.boxfit, tuned elsewhere) is ~3x conservative
    hi = chi2.ppf(0.9995, 3 * len(nees)) / len(nees)
    assert 0.1 < nees.mean() < hi, nees.mean()
    assert abs(m["detection_rel_nees_mean"] - nees.mean()) < 0.05 * nees.mean()
    # the perceived height: the road under the lead's box (the ground estimate) and the follower's own tilt (its
    # estimate's roll and pitch) carry it; as level vehicles, a 0.3 deg pitch would put it 0.15 m off at 30 m
    dz = perceived.p[:, 2] - p_c[:, 2]
    assert np.sqrt(np.mean(dz**2)) < 0.03 and np.all(dz**2 < 9.0 * perceived.cov[:, 2, 2]), np.abs(dz).max()
    # fused: the baseline keeps its first raw pose's metres of map error; with the detections node 2 loses it
    after = int(perceived.t_ns[0]) + 500_000_000
    fused = _xy_rmse(res.streams["follower/node2"], truth, after)
    base = _xy_rmse(res.streams["follower/baseline"], truth, after)
    assert fused < 0.4 and fused < 0.15 * base, (fused, base)
    assert m["fused_ate_trans_rmse"] < m["baseline_ate_trans_rmse"]
    assert m["perceived_count"] == len(perceived) == assoc.sum()


def test_lidar_and_topic_runs_give_the_declared_metric_names(lidar_run, topic_input, cache: Path) -> None:
    from toolkit.evaluate.metric_names import fuse_metric_names
    from toolkit.fuse import prepare_input, run_fuse

    _inp, cfg, res = lidar_run
    assert list(res.metrics) == list(fuse_metric_names(cfg.evaluate.distances_m, source="lidar"))
    _cfg, _sim, mcap = topic_input
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOOLKIT_CACHE_DIR", str(cache))
        cfg_t = load_config(None, ["perception.source=topic", f"perception.topic={PERCEIVED_TOPIC}"])
        m = run_fuse(prepare_input([mcap], cfg_t), cfg_t, metrics_only=True).metrics
    assert list(m) == list(fuse_metric_names(cfg_t.evaluate.distances_m, source="topic"))


def test_the_summary_has_a_detection_line(lidar_run) -> None:
    from toolkit.cli.fuse import summary_text

    inp, _cfg, res = lidar_run
    text = summary_text(res, inp.source, 1.0, [])
    line = next(ln for ln in text.splitlines() if "LiDAR detection" in ln)
    assert f"{int(res.metrics['detection_associated'])} associated, 0 wrong" in line


def test_merged_revolutions_group_each_sensor_once_per_period() -> None:
    def rev(frame: str, t_ms: float, n: int = 3) -> SensorRevolution:
        xyz = np.zeros((n, 3), np.float32)
        return SensorRevolution(frame, "/t", int(t_ms * 1e6), xyz, np.zeros(n, np.float32), np.zeros(n, np.float32))

    # a's revolution at 200 ms is missing: b's at 250 opens the next group, which a's at 300 joins; b twice never
    revs = [rev("a", 0), rev("b", 55), rev("a", 100), rev("b", 155), rev("b", 250, 0), rev("a", 300), rev("b", 345)]
    out = list(merge_revolutions(revs))
    assert [r.frames for r in out] == [("a", "b"), ("a", "b"), ("b", "a"), ("b",)]
    assert [r.counts for r in out] == [(3, 3), (3, 3), (0, 3), (3,)]
    assert [r.t_ns for r in out] == [0, 100_000_000, 250_000_000, 345_000_000]
    np.testing.assert_allclose(out[0].t_rel_s, [0, 0, 0, 0.055, 0.055, 0.055], atol=1e-7)


def test_recut_revolutions_put_the_seam_behind_the_vehicle(lidar_mcap: Path) -> None:
    """A recut revolution sweeps ahead in one go: the points straight ahead (+-30 deg) span far less time than
    a revolution, and it holds about as many points as the message revolutions."""
    revs = []
    for r in iter_sensor_revolutions(lidar_mcap, 2, 0, 2**62, ("red",)):
        revs.append(r)
        if len(revs) == 20:
            break
    cut = list(recut_revolutions(revs))
    assert len(cut) == len(revs) - 1
    assert [c.t_ns for c in cut] == sorted(c.t_ns for c in cut)
    for r in cut[5:15]:
        az = np.arctan2(r.xyz_m[:, 1], r.xyz_m[:, 0])
        ahead = np.abs(az) < np.radians(30)
        assert np.ptp(r.t_rel_s[ahead]) < 0.03  # a sixth of a revolution at most
        assert 0.0 <= r.t_rel_s.min() and r.t_rel_s.max() < 0.101
        assert abs(len(r.xyz_m) - len(revs[10].xyz_m)) < 0.05 * len(revs[10].xyz_m)


# --------------------------------------------------------------------------- perception.source = "topic"


@pytest.fixture(scope="module")
def topic_input(tmp_path_factory: pytest.TempPathFactory, cache: Path):
    """The embedded scenario (20 s) run with the simulator, and an MCAP written with rosbags holding both
    vehicles' poses and the simulator's perceived poses (PoseWithCovarianceStamped)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from toolkit.fuse import prepare_input, run_fuse
    from toolkit.ros.typestores import ros2_typestore

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOOLKIT_CACHE_DIR", str(cache))
        cfg = load_config(None, ["input.scenario_duration_s=20"])
        inp = prepare_input(None, cfg)
        sim = run_fuse(inp, cfg)
    store = ros2_typestore()
    T = store.types
    folder = tmp_path_factory.mktemp("topic") / "bag"

    def header(t: int, frame: str):
        return T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](t // 10**9, t % 10**9), frame)

    def pose(p, q):
        return T["geometry_msgs/msg/Pose"](T["geometry_msgs/msg/Point"](*p), T["geometry_msgs/msg/Quaternion"](*q))

    streams = {
        "/v1/pose_ground_truth": inp.smart_truth,
        "/v1/pose_raw": inp.smart_raw,
        "/v2/pose_ground_truth": inp.follower_truth,
        "/v2/pose_raw": inp.follower_raw,
    }
    perceived = sim.streams["follower/perceived"]
    with Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for topic, tr in streams.items():
            c = w.add_connection(topic, "geometry_msgs/msg/PoseStamped", typestore=store)
            for t, p, q in zip(tr.t_ns, tr.p, tr.q, strict=True):
                msg = T["geometry_msgs/msg/PoseStamped"](header(int(t), tr.frame), pose(p, q))
                w.write(c, int(t), store.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
        c = w.add_connection(PERCEIVED_TOPIC, "geometry_msgs/msg/PoseWithCovarianceStamped", typestore=store)
        for t, p, q, cov in zip(perceived.t_ns, perceived.p, perceived.q, perceived.cov, strict=True):
            pwc = T["geometry_msgs/msg/PoseWithCovariance"](pose(p, q), cov.reshape(36).copy())
            msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](header(int(t), perceived.frame), pwc)
            w.write(c, int(t), store.serialize_cdr(msg, "geometry_msgs/msg/PoseWithCovarianceStamped"))
    (mcap,) = folder.glob("*.mcap")
    return cfg, sim, mcap


def test_topic_source_reproduces_the_simulators_node2(topic_input, cache: Path) -> None:
    from toolkit.fuse import prepare_input, run_fuse

    _cfg, sim, mcap = topic_input
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOOLKIT_CACHE_DIR", str(cache))
        cfg_t = load_config(None, ["perception.source=topic", f"perception.topic={PERCEIVED_TOPIC}"])
        res = run_fuse(prepare_input([mcap], cfg_t), cfg_t)
    a, b = sim.streams["follower/node2"], res.streams["follower/node2"]
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    np.testing.assert_allclose(b.p, a.p, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.q, a.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.cov, a.cov, rtol=1e-9, atol=1e-15)
    for k in ("fused_ate_trans_rmse", "baseline_ate_trans_rmse", "perceived_fused", "perceived_gated"):
        assert res.metrics[k] == pytest.approx(sim.metrics[k], rel=1e-9, abs=1e-12), k
    assert "perception_unpaired" not in res.metrics and res.detections is None
    # and the perceived poses matter: node 2 is far from the baseline
    assert sim.metrics["fused_ate_trans_rmse"] < 0.5 * sim.metrics["baseline_ate_trans_rmse"]


# --------------------------------------------------------------------------- bad input through the command


def _cli(args: list[str], cache: Path):
    """The real command in this process (typer's runner: the CLI's error mapping and exit code), private cache."""
    from typer.testing import CliRunner

    from toolkit.cli import app

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOOLKIT_CACHE_DIR", str(cache))
        return CliRunner().invoke(app, args)


def _outputs(tmp: Path) -> list[str]:
    return ["--record", str(tmp / "out.rrd"), "--mcap", str(tmp / "out.mcap")]


def _nothing_written(tmp: Path) -> None:
    assert not (tmp / "out.rrd").exists() and not (tmp / "out.mcap").exists()
    assert not list(tmp.glob("out*")), list(tmp.iterdir())


@pytest.mark.parametrize(
    ("sets", "match"),
    [
        (["perception.source=lidar"], "no LiDAR of the follower V2"),
        (["perception.source=topic", "perception.topic=/v2/detections"], "no topic /v2/detections"),
        (["perception.source=topic", "perception.topic=/v2/pose_raw"], "carries geometry_msgs/msg/PoseStamped"),
    ],
)
def test_bad_perception_inputs_are_one_line_errors(topic_input, cache, tmp_path, sets, match) -> None:
    _cfg, _sim, mcap = topic_input
    args = ["fuse", str(mcap), *(a for s in sets for a in ("--set", s)), *_outputs(tmp_path)]
    res = _cli(args, cache)
    assert_one_line_error(res.exit_code, res.stderr, match)
    _nothing_written(tmp_path)
    if "no LiDAR" in match:  # names the topics it has
        assert "/v2/pose_raw" in res.stderr and PERCEIVED_TOPIC in res.stderr
    if "no topic" in match:  # names the PoseWithCovarianceStamped topics there are
        assert PERCEIVED_TOPIC in res.stderr


def test_lidar_without_extrinsics_is_a_one_line_error(lidar_mcap: Path, cache: Path, tmp_path: Path) -> None:
    bare = tmp_path / "bare.mcap"  # no /tf_static and no extrinsics files beside it (the poses and 5 clouds kept)
    clouds = [0]

    def keep(topic: str) -> bool:
        if topic == "/v2/lidar_red_pointcloud":
            clouds[0] += 1
            return clouds[0] <= 5
        return topic.endswith(("/pose_ground_truth", "/pose_raw"))

    rewrite_mcap(lidar_mcap, bare, keep)
    res = _cli(["fuse", str(bare), *LIDAR, *_outputs(tmp_path)], cache)
    assert_one_line_error(res.exit_code, res.stderr, "no /tf_static transform to the LiDAR frame 'v2/lidar_red'")
    assert "extrinsics_lidar_red.yaml" in res.stderr
    _nothing_written(tmp_path)


def test_revolutions_without_points_are_counted_misses(lidar_mcap: Path, lidar_run, tmp_path: Path) -> None:
    """Every third cloud of the follower emptied (width 0, no data): those revolutions are counted, have no boxes,
    and the run goes on (the track bridges them)."""
    from toolkit.fuse import prepare_input, run_fuse
    from toolkit.ros.typestores import ros2_typestore

    store = ros2_typestore()
    seen = [0]

    def empty_some(topic: str, data: bytes) -> bytes:
        if topic != "/v2/lidar_red_pointcloud":
            return data
        seen[0] += 1
        if seen[0] % 3:
            return data
        msg = store.deserialize_cdr(data, "sensor_msgs/msg/PointCloud2")
        msg.width, msg.row_step, msg.data = 0, 0, np.zeros(0, np.uint8)
        return bytes(store.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))

    holes = tmp_path / "holes.mcap"
    rewrite_mcap(lidar_mcap, holes, lambda t: "/v1/lidar" not in t, lambda t, _k, d: empty_some(t, d))
    _inp, cfg, full = lidar_run
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOOLKIT_CACHE_DIR", str(tmp_path / "cache"))
        res = run_fuse(prepare_input([holes], cfg), cfg)
    m = res.metrics
    n = full.metrics["detection_revolutions"]
    assert 0.25 * n < m["detection_empty"] < 0.4 * n  # the emptied messages inside the window
    assert abs(m["detection_revolutions"] - n) <= 1
    assert m["detection_wrong"] == 0 and m["detection_associated"] > 0.3 * full.metrics["detection_associated"]
    assert m["detection_missed"] > full.metrics["detection_missed"]


def test_lidar_source_on_an_unknown_sensor_names_the_ones_there_are(lidar_mcap: Path) -> None:
    from toolkit.perceive.revolutions import lidar_topics, mcap_channels, select_sensors

    topics = lidar_topics(mcap_channels(lidar_mcap), 2)
    assert topics == ["/v2/lidar_red_pointcloud"]
    with pytest.raises(InputError, match=r"sensor\(s\) blue .*/v2/lidar_red_pointcloud"):
        select_sensors(topics, ("blue",))


@pytest.mark.parametrize(
    ("setting", "match"),
    [
        ("perception.lidar=purple", "perception.lidar: 'purple' names an unknown sensor"),
        ("perception.source=topic", "perception.source = 'topic' needs perception.topic"),
        ("perception.source=camera", "perception.source: 'camera' is not one of"),
        ("detect.vehicle_box_center_m=[1.0, 0.0]", "detect.vehicle_box_center_m: expected 3 numbers"),
        ("detect.range_bins_m=[10.0, 5.0]", "detect.range_bins_m"),
        ("perception.v2v_loss_fraction=1.5", "perception.v2v_loss_fraction: 1.5 is out of range"),
    ],
)
def test_bad_perception_keys_are_config_errors(setting: str, match: str) -> None:
    from toolkit.errors import ConfigError

    with pytest.raises(ConfigError, match=match.replace("(", r"\(").replace("[", r"\[")):
        load_config(None, [setting])


def test_the_config_maps_onto_the_detectors_defaults_and_keys() -> None:
    from toolkit.perceive.lidar import LidarPerceptionSettings
    from toolkit.perceive.settings import lidar_settings

    assert lidar_settings(load_config(None, [])) == LidarPerceptionSettings()
    s = lidar_settings(
        load_config(None, ["perception.lidar=yellow,red", "detect.gate_d2=9.21", "detect.vehicle_length_m=4.5"])
    )
    assert s.sensors == ("red", "yellow") and s.associate.gate_d2 == 9.21 and s.detect.vehicle.length_m == 4.5


def test_v2v_velocity_over_a_baseline_is_not_thrown_off_by_pose_noise() -> None:
    """The smart vehicle's raw pose at 200 Hz with 1 cm of noise: the prediction 0.1 s ahead stays within a few
    cm of the truth (from consecutive messages the velocity noise alone would be ~3 m/s, 0.3 m ahead)."""
    from toolkit.detect.v2v import V2VParams, predict, receive

    rng = np.random.default_rng(5)
    t_s = np.arange(0, 4, 0.005)
    x = 10.0 * t_s
    noisy = Trajectory(
        (t_s * 1e9).astype(np.int64),
        np.column_stack([x + rng.normal(0, 0.01, len(t_s)), rng.normal(0, 0.01, len(t_s)), 0 * t_s]),
        geo.quat_from_yaw(np.zeros(len(t_s))),
    )
    link = V2VParams(latency_s=0.05)
    stream = receive(noisy, link, np.random.default_rng(0))
    tq = (np.arange(1.0, 3.9, 0.1) * 1e9).astype(np.int64)
    ok, pose, _cov = predict(stream, tq, link)
    assert ok.all()
    err = pose[:, 0] - 10.0 * tq * 1e-9
    assert np.sqrt(np.mean(err**2)) < 0.05
    _ok1, pose1, _ = predict(stream, tq, V2VParams(latency_s=0.05, velocity_baseline_s=0.0))
    assert np.sqrt(np.mean((pose1[:, 0] - 10.0 * tq * 1e-9) ** 2)) > 0.1  # the consecutive-message velocity


def test_lidar_with_the_smart_vehicles_raw_pose_broadcast(lidar_run, cache: Path) -> None:
    from toolkit.fuse import prepare_input, run_fuse

    inp, _cfg, full = lidar_run
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOOLKIT_CACHE_DIR", str(cache))
        cfg = load_config(None, ["perception.source=lidar", "evaluate.align=none", "perception.smart_pose=raw"])
        m = run_fuse(prepare_input([Path(inp.mcap)], cfg), cfg, metrics_only=True).metrics
    assert m["detection_wrong"] == 0 and m["detection_associated"] >= 0.8 * full.metrics["detection_associated"]
    assert m["fused_ate_trans_rmse"] < m["baseline_ate_trans_rmse"]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
