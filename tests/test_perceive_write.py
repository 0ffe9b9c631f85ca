"""The detections MCAP (toolkit.perceive.write, toolkit.record.detection_msgs) read back with rosbags' AnyReader
and with mcap's reader (messages decoded with a typestore built from the file's own schema texts): every value
equals what was written, and rosbags' serializer re-encodes each message to the same bytes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from toolkit import geometry as geo
from toolkit.errors import OutputExistsError
from toolkit.model import DetectionSeries
from toolkit.perceive.write import encode_detections, write_detections_mcap
from toolkit.record.detection_msgs import LEAD_CLASS, OTHER_CLASS, topics_for
from toolkit.trajectory import Trajectory

T0_NS = 1_500_904_800_123_456_789


def _spd(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    a = rng.normal(size=(n, k, k))
    return a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(k)


def _series(rng: np.random.Generator) -> tuple[DetectionSeries, np.ndarray, np.ndarray, Trajectory, Trajectory]:
    """Six revolutions: boxes 3, 0, 2, 1, 4, 1; associated in revolutions 0, 2, 4 (boxes 1, 0, 3); no V2V
    prediction in revolution 1."""
    counts = np.array([3, 0, 2, 1, 4, 1])
    assoc = np.array([1, -1, 0, -1, 3, -1])
    r, b = len(counts), int(counts.sum())
    t = T0_NS + np.arange(r) * 100_000_000 + rng.integers(0, 1000, r)
    rel = np.full((r, 3), np.nan)
    rel_cov = np.full((r, 3, 3), np.nan)
    m = assoc >= 0
    rel[m] = rng.normal(size=(m.sum(), 3)) * [10, 3, 1]
    rel_cov[m] = _spd(rng, int(m.sum()), 3) * 0.01
    pred = rng.normal(size=(r, 3)) * [10, 3, 1]
    pred_cov = _spd(rng, r, 3)
    pred[1] = np.nan
    pred_cov[1] = np.nan
    series = DetectionSeries(
        t_ns=t,
        status=np.where(m, 0, 1).astype(np.int8),
        counts=counts,
        associated_box=assoc,
        rel=rel,
        rel_cov=rel_cov,
        predicted=pred,
        predicted_cov=pred_cov,
        truth_rel=np.full((r, 3), np.nan),
        visible=np.ones(r, bool),
        box_center_m=rng.normal(size=(b, 3)) * [15, 5, 0.3],
        box_size_m=rng.uniform(1, 5, (b, 3)),
        box_yaw_rad=rng.uniform(-np.pi, np.pi, b),
        gate_d2=13.82,
    )
    origin = series.box_center_m + rng.normal(size=(b, 3))
    box_cov = _spd(rng, b, 3) * 0.01
    k = int(m.sum())
    perceived = Trajectory(
        t[m], rng.normal(size=(k, 3)) * 100, geo.quat_from_yaw(rng.uniform(-3, 3, k)), _spd(rng, k, 6)
    )
    est = Trajectory(t, rng.normal(size=(r, 3)) * 100, geo.quat_from_yaw(rng.uniform(-3, 3, r)))
    return series, origin, box_cov, perceived, est


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory):
    rng = np.random.default_rng(11)
    series, origin, box_cov, perceived, est = _series(rng)
    path = tmp_path_factory.mktemp("detections") / "detections.mcap"
    enc = encode_detections(series, perceived, topics_for(2), origin, box_cov, est)
    write_detections_mcap(path, enc, {"detect_run": {"input": "x.mcap"}})
    return path, series, origin, box_cov, perceived, est


def _anyreader(path: Path) -> dict[str, list]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list] = {}
    with AnyReader([path]) as r:  # rosbags reads the types from the file's own schemas
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, r.deserialize(raw, conn.msgtype), raw, conn.msgtype))
    return out


def _stamp(h) -> int:
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


def _yaw(q) -> float:
    return float(geo.yaw_from_quat(np.array([[q.x, q.y, q.z, q.w]]))[0])


def test_every_box_reads_back_as_written(written) -> None:
    path, s, origin, box_cov, _perceived, _est = written
    msgs = _anyreader(path)
    det = msgs["/v2/detections"]
    assert [t for t, *_ in det] == s.t_ns.tolist()
    j = 0
    for i, (_t, msg, _raw, _ty) in enumerate(det):
        assert _stamp(msg.header) == s.t_ns[i] and msg.header.frame_id == "base_link"
        assert len(msg.detections) == s.counts[i]
        for k, d in enumerate(msg.detections):
            assert d.id == str(k) and _stamp(d.header) == s.t_ns[i]
            (hyp,) = d.results
            lead = k == s.associated_box[i]
            assert hyp.hypothesis.class_id == (LEAD_CLASS if lead else OTHER_CLASS)
            assert hyp.hypothesis.score == (1.0 if lead else 0.0)
            c = d.bbox.center
            np.testing.assert_array_equal([c.position.x, c.position.y, c.position.z], s.box_center_m[j])
            np.testing.assert_array_equal([d.bbox.size.x, d.bbox.size.y, d.bbox.size.z], s.box_size_m[j])
            assert geo.wrap_angle(_yaw(c.orientation) - s.box_yaw_rad[j]) == pytest.approx(0.0, abs=1e-12)
            p = hyp.pose.pose.position
            np.testing.assert_array_equal([p.x, p.y, p.z], origin[j])
            cov = np.asarray(hyp.pose.covariance).reshape(6, 6)
            np.testing.assert_array_equal(cov[np.ix_([0, 1, 5], [0, 1, 5])], box_cov[j])
            assert cov[2, 2] == pytest.approx(1.0) and cov[3, 3] == pytest.approx(np.radians(5.0) ** 2)
            j += 1
    assert j == len(s.box_yaw_rad)


def test_markers_are_the_boxes_and_the_gate(written) -> None:
    path, s, *_ = written
    msgs = _anyreader(path)["/v2/detections/markers"]
    assert len(msgs) == len(s.t_ns)
    j = 0
    for i, (_t, msg, _raw, _ty) in enumerate(msgs):
        first, *rest = msg.markers
        assert first.action == 3  # DELETEALL: the previous revolution's boxes go
        cubes = [m for m in rest if m.type == 1]
        gates = [m for m in rest if m.ns == "v2v_gate"]
        assert len(cubes) == s.counts[i] and len(gates) == (0 if i == 1 else 1)
        for k, m in enumerate(cubes):
            assert m.id == k and m.header.frame_id == "base_link"
            assert m.ns == ("lead" if k == s.associated_box[i] else "vehicle")
            np.testing.assert_array_equal([m.scale.x, m.scale.y, m.scale.z], s.box_size_m[j])
            np.testing.assert_array_equal([m.pose.position.x, m.pose.position.y], s.box_center_m[j, :2])
            j += 1
        for g in gates:  # the ellipse {e: e^T P^-1 e = gate_d2}: its axes from P's eigenvalues
            w = np.linalg.eigvalsh(s.predicted_cov[i, :2, :2])
            np.testing.assert_allclose(sorted([g.scale.x, g.scale.y]), 2 * np.sqrt(w * s.gate_d2), rtol=1e-12)
            np.testing.assert_array_equal([g.pose.position.x, g.pose.position.y], s.predicted[i, :2])
            # the major axis (scale.x) lies along the eigenvector of the largest eigenvalue
            u = np.array([np.cos(_yaw(g.pose.orientation)), np.sin(_yaw(g.pose.orientation))])
            assert u @ s.predicted_cov[i, :2, :2] @ u == pytest.approx(w.max(), rel=1e-9)


def test_poses_read_back_as_written(written) -> None:
    path, s, origin, _box_cov, perceived, est = written
    msgs = _anyreader(path)
    assoc = np.flatnonzero(s.associated_box >= 0)
    rel = msgs["/v2/lead/relative_pose"]
    assert [t for t, *_ in rel] == s.t_ns[assoc].tolist()
    first = np.concatenate([[0], np.cumsum(s.counts)[:-1]])
    for (_t, msg, _raw, _ty), i in zip(rel, assoc, strict=True):
        p = msg.pose.pose.position
        np.testing.assert_array_equal([p.x, p.y], s.rel[i, :2])
        assert p.z == origin[first[i] + s.associated_box[i], 2]
        assert _yaw(msg.pose.pose.orientation) == pytest.approx(s.rel[i, 2], abs=1e-12)
        cov = np.asarray(msg.pose.covariance).reshape(6, 6)
        np.testing.assert_array_equal(cov[np.ix_([0, 1, 5], [0, 1, 5])], s.rel_cov[i])
    pred = msgs["/v2/lead/predicted_relative_pose"]
    assert [t for t, *_ in pred] == np.delete(s.t_ns, 1).tolist()
    per = msgs["/v2/perceived_pose"]
    assert [t for t, *_ in per] == perceived.t_ns.tolist()
    for k, (_t, msg, _raw, _ty) in enumerate(per):
        assert msg.header.frame_id == "map"
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        np.testing.assert_array_equal([p.x, p.y, p.z], perceived.p[k])
        np.testing.assert_array_equal([q.x, q.y, q.z, q.w], perceived.q[k])
        np.testing.assert_array_equal(np.asarray(msg.pose.covariance).reshape(6, 6), perceived.cov[k])
    tf = msgs["/tf"]
    assert len(tf) == len(est)
    for k, (_t, msg, _raw, _ty) in enumerate(tf):
        (tr,) = msg.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == ("map", "base_link")
        v = tr.transform.translation
        np.testing.assert_array_equal([v.x, v.y, v.z], est.p[k])


def test_rosbags_serializer_gives_the_same_bytes(written) -> None:
    """Every message as rosbags serializes what it deserialized: byte-identical to what the codec wrote."""
    from toolkit.ros.typestores import ros2_typestore

    store = ros2_typestore()
    msgs = _anyreader(written[0])
    for topic, rows in msgs.items():
        for _t, _msg, raw, msgtype in rows:
            again = store.serialize_cdr(store.deserialize_cdr(bytes(raw), msgtype), msgtype)
            assert bytes(again) == bytes(raw), topic


def test_mcap_reader_with_the_files_own_schemas(written) -> None:
    """mcap's reader; types registered from the schema texts the file carries (ros2msg, dependencies after
    `====` lines), not from the toolkit's typestore: the same values as AnyReader's."""
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    path, s, *_ = written
    store = get_typestore(Stores.EMPTY)
    decoded: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == sum(
            len(v) for v in _anyreader(path).values()
        )
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg"
            parts = schema.data.decode().split("=" * 80 + "\n")
            types = get_types_from_msg(parts[0], schema.name)
            for part in parts[1:]:
                head, _, text = part.partition("\n")
                types.update(get_types_from_msg(text, head.removeprefix("MSG: ")))
            store.register(types)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert channel.message_encoding == "cdr"
            decoded.setdefault(channel.topic, []).append(store.deserialize_cdr(message.data, schema.name))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["detect_run"] == {"input": "x.mcap"}
    det = decoded["/v2/detections"]
    assert [len(m.detections) for m in det] == s.counts.tolist()
    lead = [
        next(d.id for d in m.detections if d.results[0].hypothesis.class_id == "lead")
        for m in det
        if any(d.results[0].hypothesis.class_id == "lead" for d in m.detections)
    ]
    assert lead == [str(k) for k in s.associated_box[s.associated_box >= 0]]
    rel = decoded["/v2/lead/relative_pose"]
    np.testing.assert_array_equal(
        [[m.pose.pose.position.x, m.pose.pose.position.y] for m in rel], s.rel[s.associated_box >= 0, :2]
    )


def test_an_existing_output_is_kept_without_force(written, tmp_path: Path) -> None:
    _path, s, origin, box_cov, perceived, est = written
    enc = encode_detections(s, perceived, topics_for(2), origin, box_cov, est)
    out = tmp_path / "d.mcap"
    out.write_bytes(b"keep me")
    with pytest.raises(OutputExistsError):
        write_detections_mcap(out, enc)
    assert out.read_bytes() == b"keep me"
    write_detections_mcap(out, enc, force=True)
    assert len(_anyreader(out)["/v2/detections"]) == len(s.t_ns)
    assert [p.name for p in tmp_path.iterdir()] == ["d.mcap"]  # no temporary left


def test_without_per_box_origins_the_hypothesis_is_the_box_centre_of_unknown_covariance(written, tmp_path) -> None:
    _path, s, _origin, _box_cov, perceived, _est = written
    out = tmp_path / "bare.mcap"
    write_detections_mcap(out, encode_detections(s, perceived, topics_for(3)))
    msgs = _anyreader(out)
    assert "/tf" not in msgs and "/v3/detections" in msgs
    d = msgs["/v3/detections"][0][1].detections[0]
    p = d.results[0].pose.pose.position
    np.testing.assert_array_equal([p.x, p.y, p.z], s.box_center_m[0])
    assert np.asarray(d.results[0].pose.covariance).reshape(6, 6)[0, 0] == -1.0
