"""toolkit.ros against rosbags' serializers: byte-identical in both directions, ROS 1 and CDR.

Messages are random (seeded) instances built from the typestores' own field definitions, with strings
of different lengths and sequences of different counts per message; the expected columns are read off
the message objects by a plain recursive walk, independent of the codec.
"""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.ros import columns as rc
from toolkit.ros import layout as rl
from toolkit.ros import records as rr
from toolkit.ros.transcode import ros1_to_cdr_plan
from toolkit.ros.typestores import new_ros1_typestore, ros1_typestore, ros2_typestore, typestore_for

_ROS1_WITH_VISION = new_ros1_typestore(vision=True)


def _store(encoding: str):
    """The shared store of the encoding (ROS 1: a private one that also has the Humble vision_msgs types)."""
    return _ROS1_WITH_VISION if encoding == "ros1" else typestore_for("cdr")


TYPES = [
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/msg/Odometry",
    "tf2_msgs/msg/TFMessage",
    "sensor_msgs/msg/Imu",
    "sensor_msgs/msg/NavSatFix",
    "sensor_msgs/msg/TimeReference",
    "geometry_msgs/msg/Vector3Stamped",
    "velodyne_msgs/msg/VelodyneScan",
    "sensor_msgs/msg/PointCloud2",
    "vision_msgs/msg/Detection3DArray",
]
ENCODINGS = ["ros1", "cdr"]
_INT_RANGES = {
    "int8": (-128, 127),
    "uint8": (0, 255),
    "byte": (0, 255),
    "char": (0, 255),
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
    "int64": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1),
}


def _random_value(rng: np.random.Generator, ros_type: str):
    if ros_type == "bool":
        return bool(rng.integers(2))
    if ros_type in ("float32", "float64"):
        v = rng.normal() * 1e3
        return float(np.float32(v)) if ros_type == "float32" else float(v)
    if ros_type == "string":
        n = int(rng.integers(0, 9))
        return "".join(chr(c) for c in rng.integers(ord("a"), ord("z") + 1, n))
    lo, hi = _INT_RANGES[ros_type]
    return int(rng.integers(lo, hi, endpoint=True, dtype=np.int64 if hi < 2**63 else np.uint64))


def random_message(store, typename: str, rng: np.random.Generator, depth: int = 0, empty: bool = False):
    """A random instance of `typename`: strings of 0-8 letters, sequences of 0-3 elements (uint8[] up to 40);
    `empty`: every sequence empty."""
    kwargs = {}
    for name, (kind, desc) in store.fielddefs[typename][1]:
        if kind == 1:
            kwargs[name] = _random_value(rng, desc[0])
        elif kind == 2:
            kwargs[name] = random_message(store, desc, rng, depth + 1, empty)
        else:
            (skind, sdesc), n = desc
            if kind == 4:
                n = 0 if empty else int(rng.integers(0, 41 if sdesc == ("uint8", 0) else 4))
            if skind == 1 and sdesc[0] != "string":
                dt = rl.PRIMITIVE_DTYPES[sdesc[0]]
                kwargs[name] = np.array([_random_value(rng, sdesc[0]) for _ in range(n)], dtype=dt)
            elif skind == 1:
                kwargs[name] = [_random_value(rng, "string") for _ in range(n)]
            else:
                kwargs[name] = [random_message(store, sdesc, rng, depth + 1, empty) for _ in range(n)]
    return store.types[typename](**kwargs)


def expected_columns(store, typename: str, msgs: list) -> dict[str, list]:
    """Columns as the codec defines them, read from message objects one by one."""
    cols: dict[str, list] = {}

    def walk(t: str, obj, prefix: str) -> None:
        for name, (kind, desc) in store.fielddefs[t][1]:
            path = prefix + name
            v = getattr(obj, name)
            if kind == 1:
                cols.setdefault(path, []).append(v.encode() if isinstance(v, str) else v)
            elif kind == 2:
                walk(desc, v, path + ".")
            else:
                (skind, sdesc), _n = desc
                if kind == 4:
                    cols.setdefault(path + "#n", []).append(len(v))
                if skind == 1 and sdesc[0] != "string":
                    if kind == 4:
                        cols.setdefault(path, []).extend(np.asarray(v).tolist())
                    else:
                        cols.setdefault(path, []).append(np.asarray(v).tolist())
                elif skind == 1:
                    cols.setdefault(path, []).extend(s.encode() for s in v)
                else:
                    for e in v:
                        walk(sdesc, e, path + "[].")

    for m in msgs:
        walk(typename, m, "")
    return cols


def _serialize(store, encoding: str, msg, typename: str) -> bytes:
    fn = store.serialize_ros1 if encoding == "ros1" else store.serialize_cdr
    return bytes(fn(msg, typename))


def _payloads(blobs: list[bytes]) -> rc.Payloads:
    length = np.array([len(b) for b in blobs], np.int64)
    off = np.zeros(len(blobs), np.int64)
    np.cumsum(length[:-1], out=off[1:])
    return rc.Payloads(np.frombuffer(b"".join(blobs), np.uint8).copy(), off, length)


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("typename", TYPES)
def test_columns_round_trip_byte_identical_to_rosbags(typename, encoding):
    store = _store(encoding)
    rng = np.random.default_rng([7, TYPES.index(typename), ENCODINGS.index(encoding)])
    msgs = [random_message(store, typename, rng) for _ in range(12)]
    msgs.insert(3, random_message(store, typename, rng, empty=True))
    blobs = [_serialize(store, encoding, m, typename) for m in msgs]
    p = _payloads(blobs)

    cols = rc.decode(p.buf, p.off, p.length, typename, encoding, store)
    want = expected_columns(store, typename, msgs)
    assert set(want) <= set(cols), set(want) - set(cols)
    for key, vals in want.items():
        got = cols[key]
        if got.dtype.kind == "S":
            assert got.tolist() == vals, key
        else:
            np.testing.assert_array_equal(got, np.array(vals, dtype=got.dtype).reshape(got.shape), err_msg=key)

    out = rc.encode(cols, typename, encoding, n=len(msgs), store=store)
    assert [out.message(i) for i in range(len(msgs))] == blobs
    # rosbags reads back what we wrote, field for field
    de = store.deserialize_ros1 if encoding == "ros1" else store.deserialize_cdr
    again = [de(out.message(i), typename) for i in range(len(msgs))]
    assert expected_columns(store, typename, again).keys() == want.keys()
    for key, vals in expected_columns(store, typename, again).items():
        np.testing.assert_array_equal(np.array(vals), np.array(want[key]), err_msg=key)


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("typename", TYPES)
def test_fixed_layout_records_match_rosbags(typename, encoding):
    """plan() from a message's shape: its records view parses rosbags' bytes, and rebuilt records are identical."""
    store = _store(encoding)
    rng = np.random.default_rng([11, TYPES.index(typename), ENCODINGS.index(encoding)])
    msg = random_message(store, typename, rng)
    raw = _serialize(store, encoding, msg, typename)
    shape = rl.shape_of(raw, typename, encoding, store)
    lay = rl.plan(typename, encoding, shape, store)
    assert lay.size == len(raw)
    mat = np.frombuffer(raw * 3, np.uint8).reshape(3, -1)
    rec = rr.view_records(mat, lay)
    assert rec is not None
    strings = {p: bytes(mat[0, o : o + n]) for p, (o, n) in lay.strings.items()}
    new = rr.new_records(lay, 3, strings)
    for name in lay.dtype.names:
        if "#n" not in name and name not in lay.strings and name != "cdr_header":
            new[name] = rec[name]
    assert bytes(rr.rows(new)[2]) == raw
    if lay.headers:
        ref = msg.header.stamp if lay.headers[0] == "header" else None
        if ref is not None:
            assert rr.stamps_ns(rec).tolist() == [ref.sec * 1_000_000_000 + ref.nanosec] * 3


def test_records_reject_another_shape():
    lay = rl.plan("geometry_msgs/msg/PoseStamped", "cdr", {"header.frame_id": "map"})
    store = typestore_for("cdr")
    msg = random_message(store, "geometry_msgs/msg/PoseStamped", np.random.default_rng(1))
    msg.header.frame_id = "odo"  # same length: accepted
    raw = _serialize(store, "cdr", msg, "geometry_msgs/msg/PoseStamped")
    assert rr.view_records(np.frombuffer(raw, np.uint8).reshape(1, -1), lay) is not None
    msg.header.frame_id = "a_longer_frame"
    raw = _serialize(store, "cdr", msg, "geometry_msgs/msg/PoseStamped")
    assert rr.view_records(np.frombuffer(raw, np.uint8).reshape(1, -1), lay) is None


def test_typestores_know_the_extra_types_with_published_md5s():
    store = ros1_typestore()
    assert store.generate_msgdef("velodyne_msgs/msg/VelodynePacket")[1] == "ae4f90a23256f44e82baa08dd45c3456"
    assert store.generate_msgdef("velodyne_msgs/msg/VelodyneScan")[1] == "50804fc9533a0e579e6322c04ae70566"
    assert store.generate_msgdef("tf2_msgs/msg/TFMessage")[1] == "94810edda583a504dfda3829e70d7eec"
    assert "vision_msgs/msg/Detection3DArray" in typestore_for("cdr").fielddefs
    assert "vision_msgs/msg/Detection3DArray" not in store.fielddefs  # ROS 1 bags bring their own (0.x) definition


def test_list_fields_alignment_and_paths():
    f = {x.path: x for x in rl.list_fields("tf2_msgs/msg/TFMessage", "cdr")}
    assert f["transforms"].kind == "sequence" and f["transforms"].ros_type == "geometry_msgs/msg/TransformStamped"
    x = f["transforms[].transform.translation.x"]
    assert (x.kind, x.dtype, x.count, x.align, x.within) == ("primitive", "<f8", 1, 8, "transforms")
    r1 = {x.path: x for x in rl.list_fields("velodyne_msgs/msg/VelodyneScan", "ros1")}
    assert list(r1)[:4] == ["header.seq", "header.stamp.sec", "header.stamp.nanosec", "header.frame_id"]
    d = r1["packets[].data"]
    assert (d.kind, d.dtype, d.count, d.align) == ("array", "u1", 1206, 1)


def test_truncated_message_is_an_input_error():
    from toolkit.errors import InputError

    store = typestore_for("ros1")
    msg = random_message(store, "nav_msgs/msg/Odometry", np.random.default_rng(3))
    raw = _serialize(store, "ros1", msg, "nav_msgs/msg/Odometry")[:-5]
    p = _payloads([raw])
    with pytest.raises(InputError, match="shorter"):
        rc.decode(p.buf, p.off, p.length, "nav_msgs/msg/Odometry", "ros1")


@pytest.mark.parametrize("typename", TYPES)
def test_ros1_to_cdr_plan_matches_rosbags(typename):
    """The transcoder's byte plan (layouts of both forms from one ROS 1 store) equals rosbags' ros1_to_cdr."""
    s1, s2 = _store("ros1"), typestore_for("cdr")
    rng = np.random.default_rng([13, TYPES.index(typename)])
    for _ in range(4):
        raw = _serialize(s1, "ros1", random_message(s1, typename, rng), typename)
        tp = ros1_to_cdr_plan(s1, typename, raw)
        rows = np.frombuffer(raw * 2, np.uint8).reshape(2, -1)
        assert rr.matching_rows(rows, tp.ros1).all() and tp.matches_at(rows.reshape(-1), np.array([0, len(raw)])).all()
        want = bytes(s2.ros1_to_cdr(raw, typename))
        assert bytes(tp.encode(rows)[1]) == want
        # the CDR layout planned on the ROS 1 store is the one planned on the ROS 2 store
        shape = rl.shape_of(raw, typename, "ros1", s1)
        assert tp.cdr.dtype == rl.plan(typename, "cdr", shape, s2).dtype
        cols = rc.decode(np.frombuffer(want, np.uint8), [0], [len(want)], typename, "cdr", s1)
        assert rc.encode(cols, typename, "cdr", n=1, store=s1).message(0) == want


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("typename", TYPES)
def test_topic_with_every_sequence_empty(typename, encoding):
    store = _store(encoding)
    rng = np.random.default_rng([17, TYPES.index(typename)])
    blobs = [_serialize(store, encoding, random_message(store, typename, rng, empty=True), typename) for _ in range(3)]
    p = _payloads(blobs)
    cols = rc.decode(p.buf, p.off, p.length, typename, encoding, store)
    assert all(len(v) == 0 for k, v in cols.items() if "[]" in k)
    out = rc.encode(cols, typename, encoding, n=3, store=store)
    assert [out.message(i) for i in range(3)] == blobs


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("typename", TYPES)
def test_uniform_topic_fast_path_equals_the_general_walk(typename, encoding):
    """A topic whose messages share one shape is read through one records view: same columns as the walk."""
    store = _store(encoding)
    rng = np.random.default_rng([19, TYPES.index(typename)])
    msg = random_message(store, typename, rng)
    blobs = [_serialize(store, encoding, msg, typename)] * 4
    p = _payloads(blobs)
    assert rc._decode_uniform(p.buf, p.off, p.length, typename, encoding, store) is not None
    fast = rc.decode(p.buf, p.off, p.length, typename, encoding, store)
    slow = rc._decode_general(p.buf, p.off, p.length, typename, encoding, store)
    assert fast.keys() == slow.keys()
    for k in slow:
        assert fast[k].dtype == slow[k].dtype and fast[k].shape == slow[k].shape, k
        np.testing.assert_array_equal(fast[k], slow[k], err_msg=k)
    assert rc._encode_uniform(fast, typename, encoding, 4, store) is not None
    assert [rc.encode(fast, typename, encoding, store=store).message(i) for i in range(4)] == blobs
    walk = rc._encode_general(fast, typename, encoding, np.arange(4), store)
    assert [walk.message(i) for i in range(4)] == blobs


def test_memcpy_copies_the_byte_range_inside_compiled_code():
    from numba import njit

    from toolkit.ros.memcpy import memcpy

    @njit
    def copy(dst, d, src, s, n):
        memcpy(dst, d, src, s, n)

    src = np.arange(10, dtype=np.uint8)
    dst = np.zeros(8, np.uint8)
    copy(dst, 2, src, 5, 4)
    np.testing.assert_array_equal(dst, [0, 0, 5, 6, 7, 8, 0, 0])


@pytest.mark.parametrize("msgtype", ["geometry_msgs/msg/PoseStamped", "tf2_msgs/msg/TFMessage"])
def test_cdr_alignment_padding_after_the_last_field_is_read_past(msgtype):
    """Some ROS 2 writers pad a CDR message to a multiple of 4 or 8 bytes; ROS 1 has no padding."""
    from toolkit.errors import InputError

    store = ros2_typestore()
    frames = ["map", "odom_frame"]  # two shapes (general walk) and one (records view)
    for names in (frames, frames[:1] * 2):
        msgs = [_tf_or_pose(store, msgtype, name, i) for i, name in enumerate(names)]
        blobs = [bytes(store.serialize_cdr(m, msgtype)) for m in msgs]
        padded = [b + bytes(4) for b in blobs]
        want = rc.decode(*_packed(blobs), msgtype, "cdr")
        got = rc.decode(*_packed(padded), msgtype, "cdr")
        assert want.keys() == got.keys()
        for k in want:
            np.testing.assert_array_equal(got[k], want[k])
    store1 = ros1_typestore()
    raw = [bytes(store1.serialize_ros1(_tf_or_pose(store1, msgtype, "map", 0), msgtype)) + bytes(4)]
    with pytest.raises(InputError, match="longer than its definition"):
        rc.decode(*_packed(raw), msgtype, "ros1")


def _packed(blobs: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lens = np.array([len(b) for b in blobs], np.int64)
    return np.frombuffer(b"".join(blobs), np.uint8), np.concatenate([[0], np.cumsum(lens)[:-1]]), lens


def _tf_or_pose(store, msgtype: str, frame: str, i: int):
    T = store.types
    stamp = T["builtin_interfaces/msg/Time"](sec=i, nanosec=7)
    seq = {"seq": i} if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__ else {}
    header = T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **seq)
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=1.0 + i, y=2.0, z=3.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return T[msgtype](header=header, pose=pose)
    tr = T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=1.0 + i, y=2.0, z=3.0), rotation=pose.orientation
    )
    return T[msgtype](
        transforms=[T["geometry_msgs/msg/TransformStamped"](header=header, child_frame_id="b", transform=tr)]
    )
