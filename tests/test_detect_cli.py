"""`toolkit detect` on real files: a 10 s `synth --lidar red,blue` drive, converted, detected; the detections MCAP
read back with rosbags; the associated relative poses and the perceived poses against the ground truth computed
here independently (rosbags, numpy interpolation); the report's counts against the MCAP; and the bad inputs
(one-line error, exit 2, nothing written), a revolution without points (a counted miss) and a write past
RLIMIT_FSIZE (nothing half-written)."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from bagfactory import synth_mcap
from scipy.stats import chi2
from typer.testing import CliRunner

from toolkit import geometry as geo
from toolkit.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
DURATION_S = 10.0
CUT_S = 3.0  # the short copies of the bad-input cases


def _one_line_error(code: int, stderr: str, *needles: str) -> None:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert code == 2, (code, stderr)
    assert "Traceback" not in stderr, stderr
    assert lines and lines[-1].startswith("error: ") and sum(ln.startswith("error: ") for ln in lines) == 1, stderr
    for n in needles:
        assert n in lines[-1], (n, lines[-1])


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("detect_scene")
    bags, mcap = synth_mcap(d, DURATION_S, seed=5, lidar=("red", "blue"))
    return d, bags, mcap


@pytest.fixture(scope="module")
def detected(scene, tmp_path_factory: pytest.TempPathFactory):
    _d, _bags, mcap = scene
    out = tmp_path_factory.mktemp("detect_out")
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(out / "det.mcap"), "--json", str(out / "report.json")])
    assert res.exit_code == 0, (res.stdout, res.stderr)
    return out / "det.mcap", json.loads((out / "report.json").read_text()), res.stdout


def _messages(path: Path, topics: tuple[str, ...] | None = None) -> dict[str, list]:
    from rosbags.highlevel import AnyReader

    from toolkit.ros.typestores import ros2_typestore

    out: dict[str, list] = {}
    with AnyReader([path], default_typestore=ros2_typestore()) as r:
        conns = [c for c in r.connections if topics is None or c.topic in topics]
        for c, t, raw in r.messages(connections=conns):
            out.setdefault(c.topic, []).append((t, r.deserialize(raw, c.msgtype)))
    return out


def _stamp(h) -> int:
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


def _pose_rows(msgs: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns, (N, 3) x, y, z, (N,) yaw) of PoseStamped / PoseWithCovarianceStamped messages."""
    t = np.array([_stamp(m.header) for _t, m in msgs], np.int64)
    poses = [m.pose.pose if hasattr(m.pose, "pose") else m.pose for _t, m in msgs]
    p = np.array([[x.position.x, x.position.y, x.position.z] for x in poses])
    q = np.array([[x.orientation.x, x.orientation.y, x.orientation.z, x.orientation.w] for x in poses])
    yaw = np.arctan2(2 * (q[:, 3] * q[:, 2] + q[:, 0] * q[:, 1]), 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2))
    order = np.argsort(t)
    return t[order], p[order], yaw[order]


def _truth_at(truth: tuple, t_ns: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a ground-truth track at `t_ns`: linear in x, y and in the unwrapped yaw."""
    t, p, yaw = truth
    tq = (t_ns - t[0]) * 1e-9
    ts = (t - t[0]) * 1e-9
    return np.column_stack([np.interp(tq, ts, p[:, 0]), np.interp(tq, ts, p[:, 1]), np.interp(tq, ts, np.unwrap(yaw))])


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose b in the frame of pose a, (x, y, yaw) rows."""
    d = b[:, :2] - a[:, :2]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], geo.wrap_angle(b[:, 2] - a[:, 2])])


def _input_messages(path: Path, topics: tuple[str, ...]) -> dict[str, list]:
    """Messages of CDR topics of a converted MCAP through mcap's reader (rosbags' AnyReader refuses the
    ros1msg channels convert copies through)."""
    from mcap.reader import make_reader

    from toolkit.ros.typestores import ros2_typestore

    store = ros2_typestore()
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(topics=list(topics)):
            out.setdefault(channel.topic, []).append(
                (message.log_time, store.deserialize_cdr(message.data, schema.name))
            )
    return out


@pytest.fixture(scope="module")
def truth(scene):
    _d, _bags, mcap = scene
    msgs = _input_messages(mcap, ("/v1/pose_ground_truth", "/v2/pose_ground_truth"))
    return _pose_rows(msgs["/v1/pose_ground_truth"]), _pose_rows(msgs["/v2/pose_ground_truth"])


def test_the_reports_counts_are_the_mcaps(detected) -> None:
    path, report, stdout = detected
    msgs = _messages(path)
    det = msgs["/v2/detections"]
    assert report["revolutions"] == len(det) == len(msgs["/v2/detections/markers"])
    assert report["revolutions"] > 0.9 * DURATION_S * 10  # ~10 Hz rig revolutions
    assert report["boxes"] == sum(len(m.detections) for _t, m in det)
    assert report["with_boxes"] == sum(len(m.detections) > 0 for _t, m in det)
    leads = [d for _t, m in det for d in m.detections if d.results[0].hypothesis.class_id == "lead"]
    assert report["associated"] == len(leads) == len(msgs["/v2/lead/relative_pose"]) > 0.5 * len(det)
    assert report["perceived"] == len(msgs["/v2/perceived_pose"])
    assert report["scored"] and report["wrong"] == 0
    assert (
        report["associated"]
        + report["ambiguous"]
        + report["no_candidate"]
        + report["acquiring"]
        + report["no_prediction"]
        == report["revolutions"]
    )
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert json.loads(meta["detect_report"]["json"]) == report
    assert meta["detect_run"]["lidar_topics"] == "/v2/lidar_blue_pointcloud,/v2/lidar_red_pointcloud"
    assert f"wrong associations {report['wrong']}" in stdout and "NEES" in stdout


def test_associated_relative_poses_lie_within_a_few_sigma_of_the_truth(detected, truth) -> None:
    path, report, _stdout = detected
    lead, follower = truth
    msgs = _messages(path, ("/v2/lead/relative_pose", "/v2/detections"))
    rel = msgs["/v2/lead/relative_pose"]
    t = np.array([_stamp(m.header) for _t, m in rel], np.int64)
    est = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, _yaw(m.pose.pose.orientation)] for _t, m in rel])
    cov = np.array([np.asarray(m.pose.covariance).reshape(6, 6)[np.ix_([0, 1, 5], [0, 1, 5])] for _t, m in rel])
    true_rel = _relative(_truth_at(follower, t), _truth_at(lead, t))
    err = est - true_rel
    err[:, 2] = geo.wrap_angle(err[:, 2])
    z = err / np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    assert np.abs(z).max() < 5.0, np.abs(z).max(axis=0)
    assert np.hypot(err[:, 0], err[:, 1]).max() < 0.5  # and metres better than the 2.5 m GNSS-grade raw poses
    nees = np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[..., None])[..., 0])
    # the report's NEES (toolkit.evaluate.detection on toolkit's interpolation) is this one
    assert report["overall"]["nees_mean"] == pytest.approx(nees.mean(), rel=0.02)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * len(nees)) / len(nees)
    assert report["overall"]["nees_lo"] == pytest.approx(lo, rel=1e-6)
    assert report["overall"]["nees_hi"] == pytest.approx(hi, rel=1e-6)
    # the associated box of each Detection3DArray is the relative pose
    lead_boxes = {
        _stamp(m.header): d.results[0].pose.pose.position
        for _t, m in msgs["/v2/detections"]
        for d in m.detections
        if d.results[0].hypothesis.class_id == "lead"
    }
    for ti, e in zip(t, est, strict=True):
        assert (lead_boxes[int(ti)].x, lead_boxes[int(ti)].y) == (e[0], e[1])


def _yaw(q) -> float:
    return float(geo.yaw_from_quat(np.array([[q.x, q.y, q.z, q.w]]))[0])


def test_perceived_poses_are_the_followers_world_pose(detected, truth) -> None:
    path, _report, _stdout = detected
    _lead, follower = truth
    per = _messages(path, ("/v2/perceived_pose",))["/v2/perceived_pose"]
    t, p, yaw = _pose_rows(per)
    cov = np.array([np.asarray(m.pose.covariance).reshape(6, 6) for _t, m in per])
    true = _truth_at(follower, t)
    err = np.column_stack([p[:, :2] - true[:, :2], geo.wrap_angle(yaw - true[:, 2])])
    sig = np.sqrt(cov[:, [0, 1, 5], [0, 1, 5]])
    assert np.abs(err / sig).max() < 5.0
    assert np.hypot(err[:, 0], err[:, 1]).max() < 0.5


# --------------------------------------------------------------------------- bad input


def _rewrite(src: Path, dst: Path, keep=lambda topic: True, edit=None, until_s: float = CUT_S) -> Path:
    """The first `until_s` seconds of the MCAP `src` in `dst`: topics `keep` keeps, messages through
    `edit(topic, index, data) -> data` when given; schemas, channels and metadata as they are."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as fin, open(dst, "wb") as fout:
        reader = make_reader(fin)
        start = reader.get_summary().statistics.message_start_time
        w = Writer(fout)
        w.start("ros2", "test")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        seen: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages(end_time=start + int(until_s * 1e9)):
            if not keep(channel.topic):
                continue
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            k = seen.get(channel.topic, 0)
            seen[channel.topic] = k + 1
            data = message.data if edit is None else edit(channel.topic, k, message.data)
            w.add_message(channels[channel.id], message.log_time, data, message.publish_time)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        w.finish()
    return dst


def _nothing_written(folder: Path, *names: str) -> None:
    assert [p.name for p in folder.iterdir() if p.name in names or ".partial-" in p.name] == []


def test_an_mcap_without_lidar_names_its_topics(scene, tmp_path: Path) -> None:
    _d, _bags, mcap = scene
    bare = _rewrite(mcap, tmp_path / "bare.mcap", keep=lambda t: "lidar" not in t)
    res = runner.invoke(app, ["detect", str(bare), "-o", str(tmp_path / "out.mcap")])
    _one_line_error(res.exit_code, res.stderr, "no LiDAR of the follower V2", "/v2/pose_raw")
    _nothing_written(tmp_path, "out.mcap")


def test_missing_extrinsics_name_the_sensor_frame(scene, tmp_path: Path) -> None:
    _d, _bags, mcap = scene
    bare = _rewrite(mcap, tmp_path / "no_tf.mcap", keep=lambda t: not t.endswith("/tf_static"))
    res = runner.invoke(app, ["detect", str(bare), "-o", str(tmp_path / "out.mcap")])
    _one_line_error(res.exit_code, res.stderr, "lidar_", "extrinsics")
    _nothing_written(tmp_path, "out.mcap")


def test_a_bag_is_refused_with_the_convert_command(scene, tmp_path: Path) -> None:
    _d, bags, _mcap = scene
    res = runner.invoke(app, ["detect", str(bags[0]), "-o", str(tmp_path / "out.mcap")])
    _one_line_error(res.exit_code, res.stderr, "ROS 1 bag", "toolkit convert")
    disguised = tmp_path / "bag.mcap"  # a bag under an .mcap name: found by its first bytes
    disguised.write_bytes(bags[0].read_bytes()[:4096])
    res = runner.invoke(app, ["detect", str(disguised), "-o", str(tmp_path / "out.mcap")])
    _one_line_error(res.exit_code, res.stderr, "ROS 1 bag")
    _nothing_written(tmp_path, "out.mcap")


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--lidar", "green"], ("sensor(s) green", "/v2/lidar_red_pointcloud")),
        (["--lidar", "purple"], ("unknown sensor 'purple'",)),
        (["--follower-topic", "/v2/gps"], ("/v2/gps", "NavSatFix")),
        (["--follower-topic", "/v2/nothing"], ("/v2/nothing", "--follower-topic")),
        (["--set", "input.follower_vehicle=3"], ("follower V3", "none of V3")),
        (["--json", "report.txt"], (".json",)),
    ],
)
def test_bad_options_are_one_line_errors(scene, tmp_path: Path, args: list[str], needles: tuple[str, ...]) -> None:
    _d, _bags, mcap = scene
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(tmp_path / "out.mcap"), *args])
    _one_line_error(res.exit_code, res.stderr, *needles)
    _nothing_written(tmp_path, "out.mcap")


def test_outputs_in_the_way_or_nowhere(scene, tmp_path: Path) -> None:
    _d, _bags, mcap = scene
    out = tmp_path / "out.mcap"
    out.write_bytes(b"keep")
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(out)])
    _one_line_error(res.exit_code, res.stderr, "exists", "--force")
    assert out.read_bytes() == b"keep"
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(tmp_path / "no" / "such" / "out.mcap")])
    _one_line_error(res.exit_code, res.stderr, "does not exist")
    assert not (tmp_path / "no").exists()
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(tmp_path / "out.txt")])
    _one_line_error(res.exit_code, res.stderr, ".mcap")
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(mcap), "--force"])
    _one_line_error(res.exit_code, res.stderr, "is the input")
    assert mcap.stat().st_size > 1_000_000


def _empty_cloud(k_empty: int):
    """An edit emptying revolution k_empty of every follower cloud topic (width 0, no data)."""
    from toolkit.ros.typestores import ros2_typestore

    store = ros2_typestore()

    def edit(topic: str, k: int, data: bytes) -> bytes:
        if not (topic.startswith("/v2/") and topic.endswith("_pointcloud")) or k != k_empty:
            return data
        msg = store.deserialize_cdr(data, "sensor_msgs/msg/PointCloud2")
        msg = replace(msg, width=0, row_step=0, data=np.zeros(0, np.uint8))
        return bytes(store.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))

    return edit


def test_a_revolution_without_points_is_a_counted_miss(scene, tmp_path: Path) -> None:
    _d, _bags, mcap = scene
    holed = _rewrite(mcap, tmp_path / "holed.mcap", edit=_empty_cloud(12))
    out = tmp_path / "out.mcap"
    res = runner.invoke(
        app, ["detect", str(holed), "-o", str(out), "--lidar", "red,blue", "--json", str(tmp_path / "r.json")]
    )
    assert res.exit_code == 0, res.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    det = _messages(out, ("/v2/detections",))["/v2/detections"]
    assert report["revolutions"] == len(det) >= CUT_S * 10 - 2
    assert [len(m.detections) for _t, m in det].count(0) >= 1  # the empty revolution: no box
    assert report["with_boxes"] == report["revolutions"] - [len(m.detections) for _t, m in det].count(0)


def test_a_write_past_the_file_size_limit_leaves_nothing(scene, tmp_path: Path) -> None:
    _d, _bags, mcap = scene
    cut = _rewrite(mcap, tmp_path / "cut.mcap", until_s=2.0)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TOOLKIT_CACHE_DIR": str(tmp_path / "cache")}
    limit = 20_000  # the input is read (reads are not limited); the detections file is larger than this

    def fsize() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    out = tmp_path / "out" / "det.mcap"
    out.parent.mkdir()
    r = subprocess.run(
        [sys.executable, "-m", "toolkit", "detect", str(cut), "-o", str(out), "--json", str(out.parent / "r.json")],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        preexec_fn=fsize,
    )
    _one_line_error(r.returncode, r.stderr, "cannot write")
    assert list(out.parent.iterdir()) == []  # neither the MCAP, nor the JSON, nor a temporary
