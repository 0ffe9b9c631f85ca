"""A fast ROS 1 bag (format 2.0) writer for messages that are already serialized, in bulk.

rosbags' Writer handles one message per Python call; for the ~800k messages of a synthetic
Ford scenario that costs tens of seconds. Here each topic arrives as one (N, L) uint8 array of
fixed-size serialized messages (fixed layouts are the rule for the Ford topics, whose frame ids
are constant), so every record header, chunk and index is built with numpy at once.

File layout (http://wiki.ros.org/Bags/Format/2.0): magic, a bag header record padded to 4096
bytes, chunks (each: a chunk record holding connection records for connections that first
appear in it and message data records in record-time order, then one index data record per
connection in the chunk), then the index section: every connection record and one chunk info
record per chunk. Chunks are uncompressed by default; bz2 and lz4 are supported.
"""

from __future__ import annotations

import bz2
import itertools
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolkit.errors import ConfigError
from toolkit.io.opcodes import Ros1Op

COMPRESSIONS = ("none", "bz2", "lz4")
DEFAULT_CHUNK_BYTES = 768 * 1024  # ROS 1 rosbag's default chunk threshold

MAGIC = b"#ROSBAG V2.0\n"
BAG_HEADER_BYTES = 4096  # the bag header record is padded so it can be rewritten in place


@dataclass(frozen=True)
class RawTopic:
    """One connection of a bag and all its messages, serialized (ROS 1 wire format), fixed size.

    `record_ns` are the bag (record) times, int64 ns; `data` is (N, L) uint8, row i the bytes of
    message i. `msgtype` is the rosbags name (`geometry_msgs/msg/PoseStamped`).
    """

    topic: str
    msgtype: str
    msgdef: str
    md5sum: str
    record_ns: np.ndarray
    data: np.ndarray
    callerid: str | None = None
    latching: int | None = None


def _field(name: str, value: bytes) -> bytes:
    kv = name.encode() + b"=" + value
    return struct.pack("<I", len(kv)) + kv


def _header(fields: Sequence[tuple[str, bytes]]) -> bytes:
    body = b"".join(_field(k, v) for k, v in fields)
    return struct.pack("<I", len(body)) + body


def _time(ns: int) -> bytes:
    return struct.pack("<II", ns // 1_000_000_000, ns % 1_000_000_000)


def _ros1_type_name(msgtype: str) -> str:
    """`geometry_msgs/msg/PoseStamped` -> `geometry_msgs/PoseStamped` (ROS 1 spelling)."""
    parts = msgtype.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return f"{parts[0]}/{parts[2]}"
    return msgtype


def _connection_record(conn_id: int, t: RawTopic) -> bytes:
    head = _header([("op", Ros1Op.CONNECTION.field), ("conn", struct.pack("<I", conn_id)), ("topic", t.topic.encode())])
    fields = [
        ("topic", t.topic.encode()),
        ("type", _ros1_type_name(t.msgtype).encode()),
        ("md5sum", t.md5sum.encode()),
        ("message_definition", t.msgdef.encode()),
    ]
    if t.callerid is not None:
        fields.append(("callerid", t.callerid.encode()))
    if t.latching is not None:
        fields.append(("latching", str(t.latching).encode()))
    data = b"".join(_field(k, v) for k, v in fields)
    return head + struct.pack("<I", len(data)) + data


def _bag_header(index_pos: int, conn_count: int, chunk_count: int) -> bytes:
    head = _header(
        [
            ("op", Ros1Op.BAG_HEADER.field),
            ("index_pos", struct.pack("<Q", index_pos)),
            ("conn_count", struct.pack("<I", conn_count)),
            ("chunk_count", struct.pack("<I", chunk_count)),
        ]
    )
    pad = BAG_HEADER_BYTES - len(head) - 4
    return head + struct.pack("<I", pad) + b" " * pad


# A message data record: header {op, conn, time} (38 bytes after its length), data length, data.
_MSG_PREFIX_DTYPE = np.dtype(
    [
        ("hlen", "<u4"),
        ("op_len", "<u4"),
        ("op_key", "S3"),
        ("op", "u1"),
        ("conn_len", "<u4"),
        ("conn_key", "S5"),
        ("conn", "<u4"),
        ("time_len", "<u4"),
        ("time_key", "S5"),
        ("sec", "<u4"),
        ("nsec", "<u4"),
        ("dlen", "<u4"),
    ]
)
MSG_RECORD_OVERHEAD = _MSG_PREFIX_DTYPE.itemsize  # 46 bytes

_INDEX_ENTRY_DTYPE = np.dtype([("sec", "<u4"), ("nsec", "<u4"), ("offset", "<u4")])


def _message_records(conn_id: int, record_ns: np.ndarray, data: np.ndarray) -> np.ndarray:
    """(N, 46 + L) uint8: the message data records of one connection, in input order."""
    n, size = data.shape
    pre = np.empty(n, dtype=_MSG_PREFIX_DTYPE)
    pre["hlen"] = 38
    pre["op_len"] = 4
    pre["op_key"] = b"op="
    pre["op"] = Ros1Op.MSG_DATA
    pre["conn_len"] = 9
    pre["conn_key"] = b"conn="
    pre["conn"] = conn_id
    pre["time_len"] = 13
    pre["time_key"] = b"time="
    pre["sec"] = record_ns // 1_000_000_000
    pre["nsec"] = record_ns % 1_000_000_000
    pre["dlen"] = size
    out = np.empty((n, MSG_RECORD_OVERHEAD + size), dtype=np.uint8)
    out[:, :MSG_RECORD_OVERHEAD] = pre.view(np.uint8).reshape(n, MSG_RECORD_OVERHEAD)
    out[:, MSG_RECORD_OVERHEAD:] = data
    return out


def _compressor(compression: str):
    if compression == "none":
        return lambda b: b
    if compression == "bz2":
        return lambda b: bz2.compress(b, 9)
    import lz4.frame

    return lambda b: lz4.frame.compress(b, 0)


def _validate(topics: Sequence[RawTopic]) -> None:
    names = [t.topic for t in topics]
    if len(set(names)) != len(names):
        raise ConfigError(f"duplicate topics in bag: {names}")
    for t in topics:
        rec = np.asarray(t.record_ns)
        if t.data.ndim != 2 or t.data.dtype != np.uint8:
            raise ConfigError(f"{t.topic}: data must be an (N, L) uint8 array, got {t.data.dtype} {t.data.shape}")
        if rec.shape != (t.data.shape[0],):
            raise ConfigError(f"{t.topic}: {rec.shape[0]} record times for {t.data.shape[0]} messages")
        if rec.size and (rec.min() < 0 or rec.max() >= 2**32 * 1_000_000_000):
            raise ConfigError(f"{t.topic}: record times outside the ROS 1 time range")


def write_bag(
    path: str | Path,
    topics: Sequence[RawTopic],
    *,
    compression: str = "none",
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
) -> None:
    """Write `topics` as a ROS 1 bag at `path` (overwriting; callers make it atomic).

    Messages of all topics are merged in record-time order (ties keep topic order), cut into
    chunks of about `chunk_bytes` uncompressed bytes and indexed per connection.
    """
    if compression not in COMPRESSIONS:
        raise ConfigError(f"unknown bag compression {compression!r}; use one of {', '.join(COMPRESSIONS)}")
    if chunk_bytes < 1024:
        raise ConfigError(f"chunk size {chunk_bytes} is too small; use at least 1024 bytes")
    _validate(topics)
    compress = _compressor(compression)

    records = [_message_records(i, np.asarray(t.record_ns, np.int64), t.data) for i, t in enumerate(topics)]
    sizes = np.array([r.shape[1] for r in records], dtype=np.int64)
    times = np.concatenate([np.asarray(t.record_ns, np.int64) for t in topics])
    conn = np.concatenate([np.full(len(r), i, dtype=np.int64) for i, r in enumerate(records)])
    row = np.concatenate([np.arange(len(r), dtype=np.int64) for r in records])
    order = np.lexsort((conn, times))  # by time, then topic
    times, conn, row = times[order], conn[order], row[order]
    rec_size = sizes[conn]
    end = np.cumsum(rec_size)
    start = end - rec_size
    # Chunk k holds the messages whose record starts in [k * chunk_bytes, (k + 1) * chunk_bytes).
    chunk_of = start // chunk_bytes
    bounds = np.flatnonzero(np.diff(chunk_of)) + 1
    cuts = np.concatenate([[0], bounds, [len(times)]]).astype(np.int64)

    conn_records = [_connection_record(i, t) for i, t in enumerate(topics)]
    seen: set[int] = set()
    chunk_infos: list[tuple[int, int, int, list[tuple[int, int]]]] = []
    with open(path, "wb") as f:
        f.write(MAGIC)
        f.write(_bag_header(0, 0, 0))
        for a, b in itertools.pairwise(cuts):
            if a == b:
                continue
            c_conn = conn[a:b]
            present = np.unique(c_conn)
            prefix = b"".join(conn_records[c] for c in present if c not in seen)
            seen.update(int(c) for c in present)
            base = len(prefix)
            local = start[a:b] - start[a] + base
            total = base + int(end[b - 1] - start[a])
            buf = np.empty(total, dtype=np.uint8)
            buf[:base] = np.frombuffer(prefix, dtype=np.uint8)
            index_blocks = []
            counts = []
            for c in present:
                sel = c_conn == c
                offs = local[sel]
                rows = row[a:b][sel]
                width = int(sizes[c])
                idx = offs[:, None] + np.arange(width, dtype=np.intp)
                if rows[-1] - rows[0] + 1 == len(rows):  # the usual case: a run of consecutive messages
                    buf[idx] = records[c][rows[0] : rows[-1] + 1]
                else:
                    buf[idx] = records[c][rows]
                t_c = times[a:b][sel]
                entries = np.empty(len(offs), dtype=_INDEX_ENTRY_DTYPE)
                entries["sec"] = t_c // 1_000_000_000
                entries["nsec"] = t_c % 1_000_000_000
                entries["offset"] = offs
                head = _header(
                    [
                        ("op", Ros1Op.INDEX_DATA.field),
                        ("ver", struct.pack("<I", 1)),
                        ("conn", struct.pack("<I", int(c))),
                        ("count", struct.pack("<I", len(offs))),
                    ]
                )
                index_blocks.append(head + struct.pack("<I", entries.nbytes) + entries.tobytes())
                counts.append((int(c), len(offs)))
            payload = compress(buf.tobytes())
            chunk_pos = f.tell()
            f.write(
                _header(
                    [
                        ("op", Ros1Op.CHUNK.field),
                        ("compression", compression.encode()),
                        ("size", struct.pack("<I", total)),
                    ]
                )
            )
            f.write(struct.pack("<I", len(payload)))
            f.write(payload)
            f.write(b"".join(index_blocks))
            chunk_infos.append((chunk_pos, int(times[a]), int(times[b - 1]), counts))

        index_pos = f.tell()
        for rec in conn_records:
            f.write(rec)
        for chunk_pos, t_start, t_end, counts in chunk_infos:
            f.write(
                _header(
                    [
                        ("op", Ros1Op.CHUNK_INFO.field),
                        ("ver", struct.pack("<I", 1)),
                        ("chunk_pos", struct.pack("<Q", chunk_pos)),
                        ("start_time", _time(t_start)),
                        ("end_time", _time(t_end)),
                        ("count", struct.pack("<I", len(counts))),
                    ]
                )
            )
            f.write(struct.pack("<I", 8 * len(counts)))
            f.write(b"".join(struct.pack("<II", c, n) for c, n in counts))
        f.seek(len(MAGIC))
        f.write(_bag_header(index_pos, len(topics), len(chunk_infos)))
