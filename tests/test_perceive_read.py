"""The LiDAR stage's reading on real files: a 1 s `synth --lidar blue,green` drive converted with its packets and
with its point clouds. The revolutions `iter_sensor_revolutions` reads straight from the chunk bytes are checked
bit for bit against the usual way, computed here: mcap's reader, rosbags' message objects, the numpy reference
decoder (toolkit.lidar.hdl32e) or a PointCloud2 field view, and numpy's float32 `p @ R.T + t`. The batch reader
against mcap's own `iter_messages(log_time_order=True)` on files with overlapping chunks and without chunk
indexes (written here with mcap's writer), and damaged chunks and packets as one-line InputErrors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from toolkit import geometry as geo
from toolkit.errors import InputError
from toolkit.io.topics import iter_message_batches
from toolkit.lidar import hdl32e
from toolkit.lidar.decode import cloud_to_body
from toolkit.perceive.revolutions import iter_sensor_revolutions


@pytest.fixture(scope="module")
def converted(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from toolkit.ford.convert import ConvertOptions, convert
    from toolkit.ford.synth import write_ford_bags

    folder = tmp_path_factory.mktemp("read")
    res = write_ford_bags(folder / "bags", duration_s=1.0, seed=3, lidar=("blue", "green"), lidar_vehicles=(2,))
    out = {}
    for form in ("packets", "points"):
        out[form] = folder / f"{form}.mcap"
        convert(sorted(res.bags.values()), out[form], ConvertOptions(lidar=form))
    return out


def _usual_way(path: Path) -> list[tuple[str, int, np.ndarray, np.ndarray, np.ndarray]]:
    """(frame, stamp, body xyz, intensity, t_rel) of every follower LiDAR message, the usual Python way."""
    from mcap.reader import make_reader

    from toolkit.ros.typestores import ros2_typestore

    store = ros2_typestore()
    out = []
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        lidar = sorted(t for t, ty in types.items() if t.startswith("/v2/lidar_"))
        (tf,) = (store.deserialize_cdr(m.data, "tf2_msgs/msg/TFMessage") for _s, _c, m in reader.iter_messages(
            ["/v2/tf_static"]))  # fmt: skip
        ext = {}
        for t in tf.transforms:
            tr, q = t.transform.translation, t.transform.rotation
            ext[t.child_frame_id] = (geo.quat_to_matrix(np.array([q.x, q.y, q.z, q.w])), np.array([tr.x, tr.y, tr.z]))
        for _s, ch, m in reader.iter_messages(lidar, log_time_order=True):
            msg = store.deserialize_cdr(m.data, types[ch.topic])
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            if types[ch.topic].endswith("VelodyneScan"):
                pk = np.stack([p.data for p in msg.packets])
                pts = hdl32e.packet_points(hdl32e.decode_packets(pk))
                pk_ns = np.array([p.stamp.sec * 1_000_000_000 + p.stamp.nanosec for p in msg.packets])
                t_rel = ((pk_ns[pts.packet] - pk_ns[-1]) * 1e-9 + pts.time_offset_us * 1e-6).astype(np.float32)
                xyz, inten = pts.xyz_m.astype(np.float32), pts.intensity.astype(np.float32)
            else:
                names = [f.name for f in msg.fields]
                dtype = np.dtype({"names": names, "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                                  "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})  # fmt: skip
                rec = msg.data.view(dtype)
                xyz = np.column_stack([rec["x"], rec["y"], rec["z"]])
                inten, t_rel = rec["intensity"].copy(), rec["time"] - rec["time"].max()
            r, t = ext[msg.header.frame_id]
            body = xyz @ r.T.astype(np.float32) + t.astype(np.float32)
            out.append((msg.header.frame_id.rsplit("/", 1)[-1], stamp, body, inten, t_rel))  # `v2/lidar_blue`
    return out


@pytest.mark.parametrize("form", ["packets", "points"])
def test_revolutions_are_bit_identical_to_the_usual_way(converted: dict[str, Path], form: str) -> None:
    ref = _usual_way(converted[form])
    got = list(iter_sensor_revolutions(converted[form], 2, 0, 2**62))
    assert len(got) == len(ref) >= 14 and {g.frame for g in got} == {"lidar_blue", "lidar_green"}
    for g, (frame, stamp, xyz, inten, t_rel) in zip(got, ref, strict=True):
        assert (g.frame, g.t_ns) == (frame, stamp) and len(g.xyz_m) > 10_000
        assert g.xyz_m.dtype == g.intensity.dtype == g.t_rel_s.dtype == np.float32
        np.testing.assert_array_equal(g.xyz_m, xyz)  # bit for bit, not merely close
        np.testing.assert_array_equal(g.intensity, inten)
        np.testing.assert_array_equal(g.t_rel_s, t_rel)


def test_a_window_and_every_nth_revolution(converted: dict[str, Path]) -> None:
    every = list(iter_sensor_revolutions(converted["packets"], 2, 0, 2**62))
    stamps = sorted(r.t_ns for r in every)
    t0, t1 = stamps[3], stamps[-4]
    window = list(iter_sensor_revolutions(converted["packets"], 2, t0, t1, ("green",), every_n=2))
    per = [r for r in every if r.frame == "lidar_green"]
    expect = [r for k, r in enumerate(per) if k % 2 == 0 and t0 <= r.t_ns <= t1]
    assert [r.t_ns for r in window] == [r.t_ns for r in expect] and len(expect) >= 2
    np.testing.assert_array_equal(window[0].xyz_m, expect[0].xyz_m)


def test_the_body_frame_move_is_numpys_float32_matmul() -> None:
    """The compiled `R p + t` against numpy's float32 `p @ R.T + t` (BLAS sgemm), bit for bit, over random
    rotations (from two points on: numpy multiplies a single row by gemv, which sums in another order)."""
    rng = np.random.default_rng(4)
    for n in (2, 3, 7, 40_000):
        xyz = (rng.standard_normal((n, 3)) * 40).astype(np.float32)
        q = rng.standard_normal(4)
        r = geo.quat_to_matrix(q / np.linalg.norm(q)).astype(np.float32)
        t = rng.standard_normal(3).astype(np.float32)
        none = np.zeros(0, np.float32)
        body = cloud_to_body(xyz[:, 0], xyz[:, 1], xyz[:, 2], none, none, r, t)[0]
        np.testing.assert_array_equal(body, xyz @ r.T + t)


def _write_mcap(path: Path, msgs: list[tuple[str, int, bytes]], chunked: bool, chunk_size: int = 1024) -> None:
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, use_chunking=chunked)
        w.start()
        sid = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        ids = {t: w.register_channel(t, "cdr", sid) for t in sorted({m[0] for m in msgs})}
        for topic, t_ns, data in msgs:
            w.add_message(ids[topic], t_ns, data, t_ns)
        w.finish()


@pytest.mark.parametrize("chunked", [True, False])
def test_batches_are_mcaps_log_time_order(tmp_path: Path, chunked: bool) -> None:
    """Messages written out of log-time order (so the small chunks overlap in time), ties between topics: the
    batches give mcap's order and bytes; a topic asked for but absent is no error."""
    from mcap.reader import make_reader

    rng = np.random.default_rng(5)
    msgs = []
    for k in range(300):
        t_ns = 1_000_000 * int(100 + k + rng.integers(-30, 30))  # jittered: chunks overlap, some stamps tie
        msgs.append((["/a", "/b", "/c"][k % 3], t_ns, rng.bytes(int(rng.integers(1, 200)))))
    path = tmp_path / "m.mcap"
    _write_mcap(path, msgs, chunked)
    with open(path, "rb") as fh:
        expect = [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(fh).iter_messages(["/a", "/c"],
                  log_time_order=True)]  # fmt: skip
    got = []
    for b in iter_message_batches(path, ["/a", "/c", "/absent"]):
        assert b.topics == ("/a", "/c")
        got += [(b.topics[b.topic[i]], int(b.log_t_ns[i]), bytes(b.buf[b.off[i] : b.off[i] + b.length[i]]))
                for i in range(len(b))]  # fmt: skip
    assert [g[:2] for g in got] == [e[:2] for e in expect] and len(got) == 200
    assert got == expect


def test_only_the_chunks_of_the_topics_are_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A topic in one chunk of many: one chunk decompressed, one batch."""
    import toolkit.io.topics as topics

    msgs = [("/big", k * 1000, bytes(600)) for k in range(40)] + [("/one", 40_000, b"x" * 10)]
    path = tmp_path / "m.mcap"
    _write_mcap(path, msgs, True)
    read = []
    real = topics._read_chunk
    monkeypatch.setattr(topics, "_read_chunk", lambda *a, **k: read.append(a[1]) or real(*a, **k))
    batches = list(iter_message_batches(path, ["/one"]))
    assert len(read) == 1 and len(batches) == 1 and bytes(batches[0].buf[batches[0].off[0] :][:10]) == b"x" * 10


def test_a_changed_byte_is_a_crc_error(converted: dict[str, Path], tmp_path: Path) -> None:
    from mcap.reader import make_reader

    src = converted["packets"]
    with open(src, "rb") as fh:
        ci = max(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.compressed_size)
    data = bytearray(src.read_bytes())
    data[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0x40  # inside the compressed records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(InputError, match="corrupt") as err:
        list(iter_sensor_revolutions(bad, 2, 0, 2**62))
    assert "\n" not in str(err.value) and str(bad) in str(err.value)


def test_a_packet_of_another_model_names_it(converted: dict[str, Path], tmp_path: Path) -> None:
    """An HDL-64E product id in one packet of a VelodyneScan (edited in an uncompressed copy): an InputError
    naming the topic and the id, as the reference decoder words it."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from toolkit.ros.typestores import ros2_typestore

    store = ros2_typestore()
    bad = tmp_path / "other.mcap"
    with open(converted["packets"], "rb") as fh, open(bad, "wb") as out:
        reader = make_reader(fh)
        summary = reader.get_summary()
        w = Writer(out, compression=CompressionType.NONE)
        w.start()
        sids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        cids = {c.id: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id]) for c in
                summary.channels.values()}  # fmt: skip
        edited = False
        for _s, c, m in reader.iter_messages(log_time_order=False):
            data = m.data
            if c.topic == "/v2/lidar_blue_scan" and not edited:  # rosbags' objects: edited, serialized again
                msg = store.deserialize_cdr(bytearray(data), "velodyne_msgs/msg/VelodyneScan")
                msg.packets[-1].data[hdl32e.PRODUCT_ID_OFFSET] = 0x22
                data, edited = bytes(store.serialize_cdr(msg, "velodyne_msgs/msg/VelodyneScan")), True
            w.add_message(cids[c.id], m.log_time, data, m.publish_time)
        w.finish()
    with pytest.raises(InputError) as err:
        list(iter_sensor_revolutions(bad, 2, 0, 2**62, ("blue",)))
    assert "/v2/lidar_blue_scan" in str(err.value) and "0x22" in str(err.value), str(err.value)


@pytest.mark.parametrize("merge", ["rig", "sensor"])
def test_the_merge_joins_the_recut_parts_as_the_joined_revolutions(converted: dict[str, Path], merge: str) -> None:
    """The merge of the re-cut parts (one copy) gives the clouds of the re-cut revolutions joined first."""
    from toolkit.perceive.revolutions import merge_revolutions, recut_revolutions, single_revolutions

    combine = merge_revolutions if merge == "rig" else single_revolutions
    revs = list(iter_sensor_revolutions(converted["packets"], 2, 0, 2**62))
    joined = list(combine(recut_revolutions(revs)))
    parts = list(combine(recut_revolutions(revs, joined=False)))
    assert len(joined) == len(parts) >= (5 if merge == "rig" else 10)
    for a, b in zip(joined, parts, strict=True):
        assert (a.t_ns, a.frames, a.counts) == (b.t_ns, b.frames, b.counts) and len(a) > 10_000
        np.testing.assert_array_equal(a.xyz_m, b.xyz_m)
        np.testing.assert_array_equal(a.t_rel_s, b.t_rel_s)


def test_a_cloud_out_of_firing_order_is_recut_the_same(converted: dict[str, Path]) -> None:
    """Points not in firing order (a user's PointCloud2): the re-cut selects by comparing times (a mask, not a
    slice) and keeps the same points of each re-cut revolution."""
    from dataclasses import replace

    from toolkit.perceive.revolutions import recut_revolutions

    rng = np.random.default_rng(6)
    revs = list(iter_sensor_revolutions(converted["points"], 2, 0, 2**62, ("blue",)))
    shuffled = []
    for r in revs:
        k = rng.permutation(len(r.t_rel_s))
        shuffled.append(replace(r, xyz_m=r.xyz_m[k], intensity=r.intensity[k], t_rel_s=r.t_rel_s[k]))
    for a, b in zip(recut_revolutions(revs), recut_revolutions(shuffled), strict=True):
        assert a.t_ns == b.t_ns and len(a.xyz_m) == len(b.xyz_m) > 10_000
        ka, kb = np.lexsort((a.xyz_m[:, 0], a.t_rel_s)), np.lexsort((b.xyz_m[:, 0], b.t_rel_s))
        np.testing.assert_array_equal(a.xyz_m[ka], b.xyz_m[kb])
        np.testing.assert_array_equal(a.t_rel_s[ka], b.t_rel_s[kb])
