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
from bagfactory import rewrite_mcap, shared_lidar_mcap
from scipy.stats import chi2
from typer.testing import CliRunner

from toolkit import geometry as geo
from toolkit.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
DURATION_S = 15.0  # both vehicles wait ~5 s at the start; acquisition needs the lead to move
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
    mcap = shared_lidar_mcap(tmp_path_factory, DURATION_S, 0, ("red", "blue"))
    return mcap.parent, sorted((mcap.parent / "bags").glob("*.bag")), mcap


@pytest.fixture(scope="module")
def detected(scene, tmp_path_factory: pytest.TempPathFactory):
    _d, _bags, mcap = scene
    out = tmp_path_factory.mktemp("detect_out") / "new" / "folder"  # made by detect, as fuse and convert make theirs
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(out / "det.mcap"), "--json", str(out / "report.json")])
    assert res.exit_code == 0, (res.stdout, res.stderr)
    assert sorted(p.name for p in out.iterdir()) == ["det.mcap", "report.json"]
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


def _pose_rows(msgs: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns, (N, 3) x, y, z, (N,) yaw, (N, 4) quaternion) of PoseStamped / PoseWithCovarianceStamped messages."""
    t = np.array([_stamp(m.header) for _t, m in msgs], np.int64)
    poses = [m.pose.pose if hasattr(m.pose, "pose") else m.pose for _t, m in msgs]
    p = np.array([[x.position.x, x.position.y, x.position.z] for x in poses])
    q = np.array([[x.orientation.x, x.orientation.y, x.orientation.z, x.orientation.w] for x in poses])
    yaw = np.arctan2(2 * (q[:, 3] * q[:, 2] + q[:, 0] * q[:, 1]), 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2))
    order = np.argsort(t)
    return t[order], p[order], yaw[order], q[order]


def _truth_at(truth: tuple, t_ns: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a ground-truth track at `t_ns`: linear in x, y and in the unwrapped yaw."""
    t, p, yaw, _q = truth
    tq = (t_ns - t[0]) * 1e-9
    ts = (t - t[0]) * 1e-9
    return np.column_stack([np.interp(tq, ts, p[:, 0]), np.interp(tq, ts, p[:, 1]), np.interp(tq, ts, np.unwrap(yaw))])


def _true_relative(follower: tuple, lead: tuple, t_ns: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of the lead's body origin in the follower's body frame (3-D: R_f^T (p_s - p_f), the yaw of
    R_f^T R_s) from the two ground truths at `t_ns`: positions linear, orientations by scipy's Slerp."""
    from scipy.spatial.transform import Rotation, Slerp

    def at(track):
        t, p, _yaw, q = track
        tq, ts = (t_ns - t[0]) * 1e-9, (t - t[0]) * 1e-9
        pos = np.column_stack([np.interp(tq, ts, p[:, k]) for k in range(3)])
        return pos, Slerp(ts, Rotation.from_quat(q))(tq)

    pf, rf = at(follower)
    ps, rs = at(lead)
    d = rf.inv().apply(ps - pf)
    return np.column_stack([d[:, :2], (rf.inv() * rs).as_euler("ZYX")[:, 0]])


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
    assert report["associated"] == len(leads) == len(msgs["/v2/lead/relative_pose"]) >= 30  # from ~11 s on
    assert report["perceived"] == len(msgs["/v2/perceived_pose"])
    assert report["scored"]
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


def _relative_poses(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns, (N, 3) x, y, yaw, (N, 3, 3) covariance) of the detections MCAP's /v2/lead/relative_pose."""
    rel = _messages(path, ("/v2/lead/relative_pose",))["/v2/lead/relative_pose"]
    t = np.array([_stamp(m.header) for _t, m in rel], np.int64)
    est = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, _yaw(m.pose.pose.orientation)] for _t, m in rel])
    cov = np.array([np.asarray(m.pose.covariance).reshape(6, 6)[np.ix_([0, 1, 5], [0, 1, 5])] for _t, m in rel])
    return t, est, cov


def _inside(truth, t_ns: np.ndarray) -> np.ndarray:
    """Stamps within both ground truths' spans (np.interp would hold the last value past them)."""
    (lt, *_), (ft, *_) = truth
    return (t_ns >= max(lt[0], ft[0])) & (t_ns <= min(lt[-1], ft[-1]))


def _errors(path: Path, truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns, errors (N, 3), covariances (N, 3, 3)) of the relative poses against the truth computed here (the
    stamps the truth covers)."""
    lead, follower = truth
    t, est, cov = _relative_poses(path)
    keep = _inside(truth, t)
    t, est, cov = t[keep], est[keep], cov[keep]
    err = est - _true_relative(follower, lead, t)
    err[:, 2] = geo.wrap_angle(err[:, 2])
    return t, err, cov


def test_associated_relative_poses_against_the_truth_computed_here(detected, truth) -> None:
    """Every one within five sigma of the truth in x, y and yaw, none wrong; the report's wrong associations,
    RMSE, NEES and its band are the ones computed here from the MCAP and the input's ground truth."""
    path, report, _stdout = detected
    _t, err, cov = _errors(path, truth)
    sigma = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    assert np.abs(err / sigma).max() < 5.0, np.abs(err / sigma).max(axis=0)
    dist = np.hypot(err[:, 0], err[:, 1])
    wrong = dist > 2.0  # detect.wrong_m
    assert report["wrong"] == int(wrong.sum()) == 0
    right = ~wrong
    nees = np.einsum("ni,ni->n", err[right], np.linalg.solve(cov[right], err[right][..., None])[..., 0])
    o = report["overall"]
    assert o["rmse_xy_m"] == pytest.approx(np.sqrt(np.mean(dist[right] ** 2)), rel=0.02)
    assert o["rmse_xy_m"] < 0.5  # far better than the follower's 2.5 m GNSS-grade raw poses
    assert o["nees_mean"] == pytest.approx(nees.mean(), rel=0.02)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * len(nees)) / len(nees)
    assert (o["nees_lo"], o["nees_hi"]) == pytest.approx((lo, hi), rel=1e-6)
    assert o["consistent"] == bool(lo <= o["nees_mean"] <= hi)


def test_the_lead_box_of_each_revolution_is_its_relative_pose(detected) -> None:
    path, _report, _stdout = detected
    _t, est, _cov = _relative_poses(path)
    det = _messages(path, ("/v2/detections",))["/v2/detections"]
    lead = [
        [d.results[0].pose.pose.position.x, d.results[0].pose.pose.position.y]
        for _t, m in det
        for d in m.detections
        if d.results[0].hypothesis.class_id == "lead"
    ]
    np.testing.assert_array_equal(np.array(lead), est[:, :2])


def _yaw(q) -> float:
    return float(geo.yaw_from_quat(np.array([[q.x, q.y, q.z, q.w]]))[0])


def test_perceived_poses_compose_the_broadcast_with_the_relative_pose(detected, truth) -> None:
    """T_W^C = T_W^S (T_C^S)^-1 at each stamp, with T_W^S the smart vehicle's ground truth (its broadcast,
    extrapolated over the 50 ms V2V latency) and T_C^S the relative-pose message of that stamp."""
    path, _report, _stdout = detected
    lead, _follower = truth
    per = _messages(path, ("/v2/perceived_pose",))["/v2/perceived_pose"]
    t, p, yaw, _q = _pose_rows(per)
    t_rel, est, _cov = _relative_poses(path)
    np.testing.assert_array_equal(t, t_rel)
    # where the broadcast (the lead's truth) covers the stamp less its 50 ms latency: not extrapolated past its end
    keep = t <= lead[0][-1] - 50_000_000
    assert keep.mean() > 0.9
    t, p, yaw, est = t[keep], p[keep], yaw[keep], est[keep]
    s = _truth_at(lead, t)
    c = np.cos(s[:, 2] - est[:, 2])
    n = np.sin(s[:, 2] - est[:, 2])
    expect_xy = s[:, :2] - np.column_stack([c * est[:, 0] - n * est[:, 1], n * est[:, 0] + c * est[:, 1]])
    # the broadcast is extrapolated at constant velocity over the latency and the message's age (V2V): up to a few
    # cm off the truth at the scenario's accelerations; a wrong composition would be metres off
    assert np.abs(p[:, :2] - expect_xy).max() < 0.05
    assert np.abs(geo.wrap_angle(yaw - (s[:, 2] - est[:, 2]))).max() < 0.005
    cov = np.array([np.asarray(m.pose.covariance).reshape(6, 6) for _t, m in per])
    assert np.all(np.linalg.eigvalsh(cov[:, :2, :2]) > 0)


def test_perceived_poses_within_five_sigma_of_the_followers_truth(detected, truth) -> None:
    path, _report, _stdout = detected
    _lead, follower = truth
    per = _messages(path, ("/v2/perceived_pose",))["/v2/perceived_pose"]
    t, p, yaw, _q = _pose_rows(per)
    cov = np.array([np.asarray(m.pose.covariance).reshape(6, 6) for _t, m in per])
    keep = _inside(truth, t)
    t, p, yaw, cov = t[keep], p[keep], yaw[keep], cov[keep]
    true = _truth_at(follower, t)
    err = np.column_stack([p[:, :2] - true[:, :2], geo.wrap_angle(yaw - true[:, 2])])
    assert np.abs(err / np.sqrt(cov[:, [0, 1, 5], [0, 1, 5]])).max() < 5.0


# --------------------------------------------------------------------------- bad input


def _nothing_written(folder: Path, *names: str) -> None:
    assert [p.name for p in folder.iterdir() if p.name in names or ".partial-" in p.name] == []


def test_an_mcap_without_lidar_names_its_topics(scene, tmp_path: Path) -> None:
    _d, _bags, mcap = scene
    bare = rewrite_mcap(mcap, tmp_path / "bare.mcap", keep=lambda t: "lidar" not in t, until_s=CUT_S)
    res = runner.invoke(app, ["detect", str(bare), "-o", str(tmp_path / "out.mcap")])
    _one_line_error(res.exit_code, res.stderr, "no LiDAR of the follower V2", "/v2/pose_raw")
    _nothing_written(tmp_path, "out.mcap")


def test_missing_extrinsics_name_the_sensor_frame(scene, tmp_path: Path) -> None:
    _d, _bags, mcap = scene
    bare = rewrite_mcap(mcap, tmp_path / "no_tf.mcap", keep=lambda t: not t.endswith("/tf_static"), until_s=CUT_S)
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
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(out / "sub" / "det.mcap")])  # a file where a folder goes
    _one_line_error(res.exit_code, res.stderr, "is a file, not a folder")
    assert out.read_bytes() == b"keep"
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(tmp_path / "no" / "such" / "out.mcap"), "--lidar", "x"])
    _one_line_error(res.exit_code, res.stderr, "sensor")  # failed before writing: no folder made
    assert not (tmp_path / "no").exists()
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(tmp_path / "out.txt")])
    _one_line_error(res.exit_code, res.stderr, ".mcap")
    res = runner.invoke(app, ["detect", str(mcap), "-o", str(mcap), "--force"])
    _one_line_error(res.exit_code, res.stderr, "is the input")
    assert mcap.stat().st_size > 1_000_000


def _empty_clouds(k_empty: tuple[int, ...]):
    """An edit emptying the messages k_empty of every follower cloud topic (width 0, no data)."""
    from toolkit.ros.typestores import ros2_typestore

    store = ros2_typestore()

    def edit(topic: str, k: int, data: bytes) -> bytes:
        if not (topic.startswith("/v2/") and topic.endswith("_pointcloud")) or k not in k_empty:
            return data
        msg = store.deserialize_cdr(data, "sensor_msgs/msg/PointCloud2")
        msg = replace(msg, width=0, row_step=0, data=np.zeros(0, np.uint8))
        return bytes(store.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))

    return edit


def test_a_revolution_without_points_is_a_counted_miss(scene, tmp_path: Path) -> None:
    _d, _bags, mcap = scene
    # two messages in a row of both sensors: the revolution re-cut from the second's tail and the third's head
    # (perceive.revolutions puts the seam behind the vehicle) has no point
    holed = rewrite_mcap(mcap, tmp_path / "holed.mcap", edit=_empty_clouds((12, 13)), until_s=CUT_S)
    out = tmp_path / "out.mcap"
    res = runner.invoke(
        app, ["detect", str(holed), "-o", str(out), "--lidar", "red,blue", "--json", str(tmp_path / "r.json")]
    )
    assert res.exit_code == 0, res.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    det = _messages(out, ("/v2/detections",))["/v2/detections"]
    assert report["revolutions"] == len(det) >= CUT_S * 10 - 2
    assert [len(m.detections) for _t, m in det].count(0) >= 1  # the empty revolution: no box
    assert report["empty_scans"] == 4  # two messages of each sensor, counted
    assert "4 sensor revolution(s) without a point" in res.stdout
    assert report["with_boxes"] == report["revolutions"] - [len(m.detections) for _t, m in det].count(0)


def test_a_write_past_the_file_size_limit_leaves_nothing(scene, detected, tmp_path: Path) -> None:
    """`detected` ran first: numba's on-disk cache of the detector is written before writes are limited."""
    _d, _bags, mcap = scene
    cut = rewrite_mcap(mcap, tmp_path / "cut.mcap", until_s=2.0)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TOOLKIT_CACHE_DIR": str(tmp_path / "cache")}
    limit = 8192  # reads are not limited; the detections file (schemas alone: ~10 kB) is larger than this

    def fsize() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    out = tmp_path / "out" / "det.mcap"  # a folder detect makes, and removes again when the write fails
    r = subprocess.run(
        [sys.executable, "-m", "toolkit", "detect", str(cut), "-o", str(out), "--json", str(out.parent / "r.json")],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        preexec_fn=fsize,
    )
    _one_line_error(r.returncode, r.stderr, "cannot write")
    assert not (tmp_path / "out").exists()  # neither the MCAP nor the JSON (committed together), nor their folder


def test_scene_objects_name_what_a_box_was(scene, truth) -> None:
    """/v2/ground_truth/objects (ROS 1 bytes in the converted MCAP, NED): the lead's true relative pose names V1,
    a body origin placed at a parked car's box (computed here) names that car."""
    from toolkit.perceive.objects import nearest_objects, read_scene_objects
    from toolkit.trajectory import Trajectory

    _d, _bags, mcap = scene
    lead, follower = truth
    objects = read_scene_objects(mcap, 2)
    assert objects is not None and len(objects.t_ns) >= DURATION_S * 10 - 1
    t, p, _yaw, q = follower
    f_truth = Trajectory(t, p, q)
    m = 30
    t_obj = objects.t_ns[m : m + 1] - 2_000_000  # recorded 1-3 ms after its GPS tick
    first = int(objects.counts[:m].sum())
    names = objects.name[first : first + objects.counts[m]]
    centers = objects.center_m[first : first + objects.counts[m]]
    dx, dy, _dz = (1.435, 0.0, 0.44)  # detect.vehicle_box_center_m
    rel_lead = _true_relative(follower, lead, t_obj)
    ((name, role, d),) = nearest_objects(objects, f_truth, t_obj, rel_lead, (dx, dy, 0.44))
    assert (name, role) == ("V1", "lead") and d < 0.3
    k = next(i for i, n in enumerate(names) if n.startswith("parked"))
    f = _truth_at(follower, t_obj)[0]
    c, s = np.cos(f[2]), np.sin(f[2])
    off = centers[k, :2] - f[:2]
    rel_center = np.array([c * off[0] + s * off[1], -s * off[0] + c * off[1]])
    rel = np.array([[rel_center[0] - dx, rel_center[1] - dy, 0.0]])  # heading along the follower's
    ((name, role, d),) = nearest_objects(objects, f_truth, t_obj, rel, (dx, dy, 0.44))
    assert (name, role) == (names[k], "parked") and d < 0.05


def test_the_follower_topic_and_the_raw_broadcast_are_used(scene, truth, tmp_path: Path) -> None:
    """--follower-topic: its poses are the /tf of the output (the estimate the V2V prediction starts from);
    perception.smart_pose = "raw": the run reads the smart vehicle's /pose_raw."""
    from mcap.reader import make_reader

    _d, _bags, mcap = scene
    cut = rewrite_mcap(mcap, tmp_path / "cut.mcap", until_s=CUT_S)
    out = tmp_path / "out.mcap"
    args = ["--follower-topic", "/v2/pose_ground_truth", "--set", 'perception.smart_pose="raw"']
    res = runner.invoke(app, ["detect", str(cut), "-o", str(out), *args])
    assert res.exit_code == 0, res.stderr
    with open(out, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert meta["detect_run"]["follower_topic"] == "/v2/pose_ground_truth"
    assert meta["detect_config"]["perception.smart_pose"] == "raw"
    tf = _messages(out, ("/tf",))["/tf"]
    t = np.array([_stamp(m.transforms[0].header) for _t, m in tf], np.int64)
    p = np.array([[m.transforms[0].transform.translation.x, m.transforms[0].transform.translation.y] for _t, m in tf])
    assert len(t) >= CUT_S * 10 - 3
    np.testing.assert_allclose(p, _truth_at(truth[1], t)[:, :2], atol=1e-3)


def test_without_ground_truth_the_run_is_unscored(scene, tmp_path: Path) -> None:
    """No /pose_ground_truth: the default broadcast (the smart vehicle's ground truth) is missing, a one-line
    error says how to use its raw pose; with it, the run completes and says it is unscored."""
    _d, _bags, mcap = scene
    bare = rewrite_mcap(
        mcap, tmp_path / "no_truth.mcap", keep=lambda t: not t.endswith("/pose_ground_truth"), until_s=CUT_S
    )
    out = tmp_path / "out.mcap"
    res = runner.invoke(app, ["detect", str(bare), "-o", str(out)])
    _one_line_error(res.exit_code, res.stderr, "/v1/pose_ground_truth", "perception.smart_pose")
    _nothing_written(tmp_path, "out.mcap")
    res = runner.invoke(app, ["detect", str(bare), "-o", str(out), "--set", 'perception.smart_pose="raw"'])
    assert res.exit_code == 0, res.stderr
    assert "no scoring" in res.stdout and "note: no scoring" in res.stderr
    assert "/v2/detections" in _messages(out, ("/v2/detections",))
