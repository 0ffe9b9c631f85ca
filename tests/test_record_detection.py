"""LiDAR detection in the .rrd: a DetectionSeries of known values written with real rerun, read back with
rerun.chunk.RrdReader (boxes, the V2V-predicted box and its gate ellipse, error, NEES and count series), the
NEES and the gate recomputed independently here, and `rerun rrd verify` clean."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import test_perceive
from test_record_rrd import blueprint_views, sample_result

from toolkit.detect.params import VehicleModel
from toolkit.io.rrd_read import inspect_rrd, read_entity
from toolkit.model import DetectionSeries, FuseResult
from toolkit.record import rrd_paths as paths
from toolkit.record.rrd import write_rrd
from toolkit.record.rrd_detection import gate_ellipses, nees_band, vehicle_model_of

# the real LiDAR run of test_perceive (a 15 s synthetic drive, fuse with perception.source = lidar)
cache, lidar_mcap, lidar_run = test_perceive.cache, test_perceive.lidar_mcap, test_perceive.lidar_run
GATE_D2 = 13.82
SIGMA_PRED = np.array([3.0, 1.5])  # the V2V prediction's x, y sigma (m), turned by PRED_TILT_RAD
PRED_TILT_RAD = 0.4
SIGMA_REL = np.array([0.2, 0.1, 0.02])  # the associated relative pose's x, y, yaw sigma (diagonal)


def _rgb(packed: np.ndarray) -> np.ndarray:
    c = packed.astype(np.uint32)
    return np.column_stack([(c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255, c & 255]).astype(np.uint8)


def _yaw_of(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q.T
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def known_series(t_ns: np.ndarray) -> DetectionSeries:
    """Eight revolutions: box counts 2, 0, 3, 1, 2, 1, 0, 2; associated where the index is >= 0; a prediction
    missing in revolution 5; truth unknown in revolution 7."""
    rng = np.random.default_rng(3)
    counts = np.array([2, 0, 3, 1, 2, 1, 0, 2])
    assoc = np.array([1, -1, 0, -1, 1, 0, -1, 0])
    r = len(counts)
    truth = np.column_stack([20.0 + np.arange(r), 0.5 * np.sin(np.arange(r)), 0.05 * np.arange(r)])
    truth[7] = np.nan
    rel = np.full((r, 3), np.nan)
    a = assoc >= 0
    rel[a] = truth[a] + rng.normal(0.0, 1.0, (int(a.sum()), 3)) * SIGMA_REL
    rel[7] = [27.0, 0.3, 0.35]
    rel_cov = np.tile(np.diag(SIGMA_REL**2), (r, 1, 1))
    c, s = np.cos(PRED_TILT_RAD), np.sin(PRED_TILT_RAD)
    rot = np.array([[c, -s], [s, c]])
    pred_cov = np.zeros((r, 3, 3))
    pred_cov[:, :2, :2] = rot @ np.diag(SIGMA_PRED**2) @ rot.T
    pred_cov[:, 2, 2] = 0.05**2
    pred = np.column_stack([truth[:, 0] + 1.0, truth[:, 1] - 0.5, np.full(r, np.pi / 2)])
    pred[7] = [28.0, 0.0, np.pi / 2]
    pred[5] = np.nan
    b = int(counts.sum())
    centers = np.column_stack([10.0 + np.arange(b), -3.0 + 0.5 * np.arange(b), np.full(b, 0.7)])
    sizes = np.column_stack([4.0 + 0.1 * np.arange(b), np.full(b, 1.8), np.full(b, 1.4)])
    return DetectionSeries(
        t_ns=t_ns,
        status=np.array([0, 1, 0, 2, 0, 0, 3, 0], np.int8),
        counts=counts,
        associated_box=assoc,
        rel=rel,
        rel_cov=rel_cov,
        predicted=pred,
        predicted_cov=pred_cov,
        truth_rel=truth,
        visible=np.array([True, False, True, True, True, True, False, True]),
        box_center_m=centers,
        box_size_m=sizes,
        box_yaw_rad=np.linspace(-3.0, 3.0, b),
        gate_d2=GATE_D2,
    )


@pytest.fixture(scope="module")
def detected(tmp_path_factory: pytest.TempPathFactory) -> tuple[FuseResult, Path]:
    result = sample_result(duration_s=4.0)
    truth_t = result.streams["follower/ground_truth"].t_ns
    result.detections = known_series(truth_t[np.arange(8) * 90 + 10])
    out = tmp_path_factory.mktemp("det") / "run.rrd"
    write_rrd(out, result)
    return result, out


def test_every_box_per_revolution_rides_with_the_follower(detected) -> None:
    result, out = detected
    det = result.detections
    # the boxes' parent is placed at the follower's pose at each revolution (a pose stamp here: exactly it)
    assert paths.DETECTION_BOXES.startswith(paths.DETECTION_3D + "/")
    truth = result.streams["follower/ground_truth"]
    rows = np.searchsorted(truth.t_ns, det.t_ns)
    placed = read_entity(out, paths.DETECTION_3D)
    np.testing.assert_array_equal(placed.t, det.t_ns)
    np.testing.assert_allclose(
        placed.components["Transform3D:translation"].values, truth.p[rows] - result.origin_enu_m, atol=1e-3
    )
    boxes = read_entity(out, paths.DETECTION_BOXES)
    np.testing.assert_array_equal(boxes.t, det.t_ns)
    c = boxes.components
    np.testing.assert_array_equal(c["Boxes3D:centers"].lengths, det.counts)  # an empty row clears a revolution
    np.testing.assert_allclose(c["Boxes3D:centers"].values, det.box_center_m, rtol=1e-6)
    np.testing.assert_allclose(c["Boxes3D:half_sizes"].values, det.box_size_m / 2.0, rtol=1e-6)
    yaw = _yaw_of(c["Boxes3D:quaternions"].values.astype(np.float64))
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - det.box_yaw_rad))), 0.0, atol=1e-6)
    # revolution k's boxes start at sum(counts[:k]); associated: box 1 of rev 0, 0 of rev 2, 1 of rev 4, ...
    marked = np.zeros(int(det.counts.sum()), bool)
    marked[[1, 2, 7, 8, 9]] = True
    rgba = _rgb(c["Boxes3D:colors"].values)
    assert np.all(rgba[marked, :3] == paths.ASSOCIATED_COLOR)
    assert np.all(rgba[~marked, :3] == paths.CANDIDATE_COLOR)
    labels = c["Boxes3D:labels"].values
    assert all(labels[marked] == "lead (associated)") and all(labels[~marked] == "")


def test_predicted_box_is_the_vehicle_model_at_the_prediction(detected) -> None:
    result, out = detected
    det = result.detections
    have = np.isfinite(det.predicted).all(axis=1)
    pred = read_entity(out, paths.DETECTION_PREDICTED)
    np.testing.assert_array_equal(pred.components["Boxes3D:centers"].lengths, have.astype(int))
    # heading 90 deg left: the model's centre 1.435 m ahead of the body origin lies 1.435 m to its left (+y)
    m = VehicleModel()
    expected = np.column_stack([det.predicted[have, 0], det.predicted[have, 1] + m.box_center_m[0]])
    np.testing.assert_allclose(pred.components["Boxes3D:centers"].values[:, :2], expected, atol=1e-5)
    np.testing.assert_allclose(pred.components["Boxes3D:centers"].values[:, 2], m.box_center_m[2], atol=1e-6)
    static = read_entity(out, paths.DETECTION_PREDICTED, static=True).components
    np.testing.assert_allclose(static["Boxes3D:half_sizes"].values[0], [4.87 / 2, 1.85 / 2, 1.48 / 2], rtol=1e-6)


def test_gate_is_the_mahalanobis_ellipse_of_the_prediction(detected) -> None:
    result, out = detected
    det = result.detections
    have = np.isfinite(det.predicted).all(axis=1)
    gate = read_entity(out, paths.DETECTION_GATE).components["LineStrips3D:strips"]
    assert gate.lengths.tolist() == have.astype(int).tolist()  # one strip per predicted revolution
    pts = gate.values.astype(np.float64).reshape(int(have.sum()), -1, 3)
    assert np.all(pts[:, 0] == pts[:, -1])  # closed
    np.testing.assert_allclose(pts[..., 2], -0.30 + 0.03, atol=1e-6)  # on the road, 0.30 m under the rear axle
    for k, i in enumerate(np.flatnonzero(have)):
        d = pts[k, :, :2] - det.predicted[i, :2]
        inv = np.linalg.inv(det.predicted_cov[i, :2, :2])
        np.testing.assert_allclose(np.einsum("ni,ij,nj->n", d, inv, d), GATE_D2, rtol=1e-5)
        radius = np.hypot(d[:, 0], d[:, 1])
        # the longest and shortest radius: sqrt(d2) times the principal sigmas (3 m and 1.5 m)
        assert radius.max() == pytest.approx(np.sqrt(GATE_D2) * SIGMA_PRED[0], rel=2e-3)
        assert radius.min() == pytest.approx(np.sqrt(GATE_D2) * SIGMA_PRED[1], rel=2e-3)
        far = d[np.argmax(radius)]
        assert abs(np.sin(np.arctan2(far[1], far[0]) - PRED_TILT_RAD)) < 0.05  # the long axis turned by the tilt


def test_gate_ellipses_of_a_circle() -> None:
    ring = gate_ellipses(np.array([[1.0, 2.0]]), np.array([np.eye(2) * 4.0]), 9.0, n=16)
    np.testing.assert_allclose(np.hypot(ring[0, :, 0] - 1.0, ring[0, :, 1] - 2.0), 6.0)  # sqrt(9) * 2 m


def test_error_and_nees_series_against_the_truth(detected) -> None:
    result, out = detected
    det = result.detections
    known = np.isfinite(det.rel).all(axis=1) & np.isfinite(det.truth_rel).all(axis=1)
    err = det.rel - det.truth_rel
    xy = read_entity(out, paths.DETECTION_ERROR_XY)
    np.testing.assert_array_equal(xy.t, det.t_ns[known])
    np.testing.assert_allclose(xy.components["Scalars:scalars"].values.reshape(-1, 2), err[known, :2], rtol=1e-12)
    yaw = read_entity(out, paths.DETECTION_ERROR_YAW).components["Scalars:scalars"].values
    np.testing.assert_allclose(yaw, np.degrees(err[known, 2]), rtol=1e-12)
    # the NEES of a diagonal covariance, by hand: sum of squared normalized errors
    nees = np.sum((err[known] / SIGMA_REL) ** 2, axis=1)
    got = read_entity(out, paths.DETECTION_NEES)
    np.testing.assert_array_equal(got.t, det.t_ns[known])
    np.testing.assert_allclose(got.components["Scalars:scalars"].values, nees, rtol=1e-9)
    lo = read_entity(out, paths.DETECTION_NEES_LO)
    hi = read_entity(out, paths.DETECTION_NEES_HI)
    np.testing.assert_array_equal(lo.t, det.t_ns[[0, -1]])
    # chi-square(3) 2.5 % and 97.5 % quantiles (scipy.stats.chi2.ppf: 0.2157953, 9.3484036)
    np.testing.assert_allclose(lo.components["Scalars:scalars"].values, 0.2157953, rtol=1e-6)
    np.testing.assert_allclose(hi.components["Scalars:scalars"].values, 9.3484036, rtol=1e-6)
    assert nees_band(0.95) == pytest.approx((0.2157953, 9.3484036), rel=1e-6)


def test_counts_and_status_per_revolution(detected) -> None:
    result, out = detected
    det = result.detections
    counts = read_entity(out, paths.DETECTION_COUNTS)
    np.testing.assert_array_equal(counts.t, det.t_ns)
    rows = counts.components["Scalars:scalars"].values.reshape(-1, 3)
    np.testing.assert_array_equal(rows[:, 0], det.counts)
    np.testing.assert_array_equal(rows[:, 1], [1, 0, 1, 0, 1, 1, 0, 1])
    np.testing.assert_array_equal(rows[:, 2], det.visible.astype(float))
    status = read_entity(out, paths.DETECTION_STATUS).components["Scalars:scalars"].values
    np.testing.assert_array_equal(status, det.status)


def test_blueprint_gains_the_detection_views(detected, tmp_path: Path) -> None:
    _result, out = detected
    with_views = sorted(blueprint_views(out).values()).count("TimeSeries")
    plain = tmp_path / "plain.rrd"
    result_plain = sample_result(duration_s=4.0)
    write_rrd(plain, result_plain)
    assert with_views == sorted(blueprint_views(plain).values()).count("TimeSeries") + 3
    assert not any("/detection" in e for e in inspect_rrd(plain))  # nothing of detection without detections


def test_vehicle_model_follows_the_config() -> None:
    from toolkit.config import config_to_dict, load_config

    assert vehicle_model_of({}) == VehicleModel()
    cfg = config_to_dict(load_config(None, ["detect.vehicle_length_m=4.5", "detect.vehicle_box_center_m=[1.2,0,0.5]"]))
    m = vehicle_model_of(cfg)
    assert (m.length_m, m.box_center_m, m.width_m) == (4.5, (1.2, 0.0, 0.5), VehicleModel().width_m)


def test_rerun_rrd_verify_accepts_detections(detected) -> None:
    _result, out = detected
    rerun_bin = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    subprocess.run([rerun_bin, "analytics", "disable"], capture_output=True, check=False, timeout=60)
    proc = subprocess.run([rerun_bin, "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_fuse_mcap_carries_the_detections(detected, tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    from toolkit.record.mcap_out import DETECTION_TOPICS, write_fuse_mcap

    result, _rrd = detected
    det = result.detections
    out = write_fuse_mcap(tmp_path / "run.mcap", result)
    msgs: dict[str, list] = {}
    log_t: list[int] = []
    with AnyReader([out]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, t, raw in reader.messages():
            log_t.append(t)
            if conn.topic.startswith(("/follower/detections", "/follower/lead")):
                msgs.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    assert np.all(np.diff(log_t) >= 0)  # one time order across the pose and detection topics
    assert types[DETECTION_TOPICS.detections] == "vision_msgs/msg/Detection3DArray"
    assert types[DETECTION_TOPICS.markers] == "visualization_msgs/msg/MarkerArray"
    assert types[DETECTION_TOPICS.relative] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    arrays = msgs[DETECTION_TOPICS.detections]
    np.testing.assert_array_equal([t for t, _ in arrays], det.t_ns)  # one per revolution, at its stamp
    assert [len(m.detections) for _, m in arrays] == det.counts.tolist()
    lead = [[d.results[0].hypothesis.class_id == "lead" for d in m.detections] for _, m in arrays]
    assert [row.index(True) if True in row else -1 for row in lead] == det.associated_box.tolist()
    centres = np.array([[d.bbox.center.position.x, d.bbox.center.position.y] for _, m in arrays for d in m.detections])
    np.testing.assert_allclose(centres, det.box_center_m[:, :2])
    rel = msgs[DETECTION_TOPICS.relative]
    have = np.isfinite(det.rel).all(axis=1)
    np.testing.assert_array_equal([t for t, _ in rel], det.t_ns[have])
    xy = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for _, m in rel])
    np.testing.assert_allclose(xy, det.rel[have, :2])
    cov = np.array([np.asarray(m.pose.covariance).reshape(6, 6) for _, m in rel])
    np.testing.assert_allclose(cov[:, [0, 1, 5]][:, :, [0, 1, 5]], det.rel_cov[have])  # x, y, yaw slots
    assert len(msgs[DETECTION_TOPICS.predicted]) == int(np.isfinite(det.predicted).all(axis=1).sum())


def test_fuse_mcap_without_detections_has_no_detection_topic(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    from toolkit.record.mcap_out import write_fuse_mcap

    out = write_fuse_mcap(tmp_path / "plain.mcap", sample_result(duration_s=2.0))
    with AnyReader([out]) as reader:
        assert not [c.topic for c in reader.connections if "detection" in c.topic or "/lead/" in c.topic]


# --------------------------------------------------------------------------- a real LiDAR fuse run


def test_a_real_lidar_run_records_what_detection_made(lidar_run, tmp_path: Path) -> None:
    """fuse with perception.source = lidar on a synthetic 15 s drive (test_perceive's run): the recording holds
    every revolution's boxes, the associated ones marked, and the NEES recomputed here from the series."""
    _inp, _cfg, res = lidar_run
    det = res.detections
    out = tmp_path / "lidar.rrd"
    write_rrd(out, res)
    boxes = read_entity(out, paths.DETECTION_BOXES)
    np.testing.assert_array_equal(boxes.t, det.t_ns)
    np.testing.assert_array_equal(boxes.components["Boxes3D:centers"].lengths, det.counts)
    np.testing.assert_allclose(boxes.components["Boxes3D:centers"].values, det.box_center_m, atol=1e-5)
    lead = _rgb(boxes.components["Boxes3D:colors"].values)[:, :3] == paths.ASSOCIATED_COLOR
    assert lead.all(axis=1).sum() == (det.associated_box >= 0).sum() > 0
    assoc = np.isfinite(det.rel).all(axis=1) & np.isfinite(det.truth_rel).all(axis=1)
    err = det.rel[assoc] - det.truth_rel[assoc]
    err[:, 2] = np.angle(np.exp(1j * err[:, 2]))
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(det.rel_cov[assoc]), err)
    got = read_entity(out, paths.DETECTION_NEES).components["Scalars:scalars"].values
    np.testing.assert_allclose(got, nees, rtol=1e-9)
    # the boxes' frame is the follower's true pose at each revolution, within the truth's 5 ms sampling
    truth = res.streams["follower/ground_truth"]
    placed = read_entity(out, paths.DETECTION_3D).components["Transform3D:translation"].values
    i = np.searchsorted(truth.t_ns, det.t_ns).clip(1, len(truth) - 1)
    step = np.linalg.norm(truth.p[i] - truth.p[i - 1], axis=1)
    gap = np.linalg.norm(placed - (truth.p[i] - res.origin_enu_m), axis=1)
    assert np.all(gap <= step + 1e-3)
