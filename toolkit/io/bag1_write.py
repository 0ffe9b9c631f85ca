"""A fast ROS 1 bag (format 2.0) writer for already serialized messages, in bulk or window by window.

rosbags' Writer costs one Python call per message (tens of seconds for a synthetic Ford scenario); here a
topic arrives as one (N, L) uint8 array of fixed-size messages and every record is built with numpy at once.
Layout (http://wiki.ros.org/Bags/Format/2.0): magic, a bag header record padded to 4096 bytes, chunks (the
connection records first seen in it, message data records in record-time order, then one index data record
per connection), then every connection record and one chunk info record per chunk. Compression: none, bz2, lz4.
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
from toolkit.io.opcodes import BAG_INDEX_ENTRY, BAG_MAGIC, Ros1Op

COMPRESSIONS = ("none", "bz2", "lz4")
DEFAULT_CHUNK_BYTES = 768 * 1024  # ROS 1 rosbag's default chunk threshold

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


def _connection_record(conn_id: int, t: RawTopic) -> bytes:
    head = _header([("op", Ros1Op.CONNECTION.field), ("conn", struct.pack("<I", conn_id)), ("topic", t.topic.encode())])
    fields = [
        ("topic", t.topic.encode()),
        ("type", t.msgtype.replace("/msg/", "/").encode()),  # the ROS 1 spelling
        ("md5sum", t.md5sum.encode()),
        ("message_definition", t.msgdef.encode()),
    ]
    if t.callerid is not None:
        fields.append(("callerid", t.callerid.encode()))
    if t.latching is not None:
        fields.append(("latching", str(t.latching).encode()))
    return head + _header(fields)  # the data: the connection's fields, length first as a header's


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


def _prefixes(conn: np.ndarray, record_ns: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """(n, 46) uint8: message data record headers {op, conn, time} and data lengths."""
    n = len(conn)
    pre = np.empty(n, dtype=_MSG_PREFIX_DTYPE)
    pre["hlen"] = 38
    pre["op_len"] = 4
    pre["op_key"] = b"op="
    pre["op"] = Ros1Op.MSG_DATA
    pre["conn_len"] = 9
    pre["conn_key"] = b"conn="
    pre["conn"] = conn
    pre["time_len"] = 13
    pre["time_key"] = b"time="
    pre["sec"] = record_ns // 1_000_000_000
    pre["nsec"] = record_ns % 1_000_000_000
    pre["dlen"] = lengths
    return pre.view(np.uint8).reshape(n, MSG_RECORD_OVERHEAD)


def _message_records(conn_id: int, record_ns: np.ndarray, data: np.ndarray) -> np.ndarray:
    """(N, 46 + L) uint8: the message data records of one connection, in input order."""
    n, size = data.shape
    out = np.empty((n, MSG_RECORD_OVERHEAD + size), dtype=np.uint8)
    out[:, :MSG_RECORD_OVERHEAD] = _prefixes(np.full(n, conn_id), record_ns, np.full(n, size))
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
    for t in topics:  # (duplicate topics: BagStreamWriter's check)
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
    chunks of about `chunk_bytes` uncompressed bytes and indexed per connection: one window of
    `BagStreamWriter`.
    """
    _validate(topics)
    conns = [Connection(t.topic, t.msgtype, t.msgdef, t.md5sum, t.callerid, t.latching) for t in topics]
    with BagStreamWriter(path, conns, compression=compression, chunk_bytes=chunk_bytes) as writer:
        writer.write([(i, np.asarray(t.record_ns, np.int64), t.data) for i, t in enumerate(topics)])


@dataclass(frozen=True)
class Connection:
    """One connection of a bag (what its connection record says)."""

    topic: str
    msgtype: str
    msgdef: str
    md5sum: str
    callerid: str | None = None
    latching: int | None = None


@dataclass
class _Window:
    """The messages of one write() call, sorted: where each one's data lives."""

    conn: np.ndarray  # (m,) connection id
    times: np.ndarray  # (m,) record time
    batch: np.ndarray  # (m,) index into data
    row: np.ndarray  # (m,) row in its batch
    size: np.ndarray  # (m,) record size (46 + payload)
    data: list  # per batch: (n, L) uint8 matrix or list of bytes


class BagStreamWriter:
    """Write a ROS 1 bag at `path` from windows of messages in record-time order (see the module doc)."""

    def __init__(
        self,
        path: str | Path,
        connections: Sequence[Connection],
        *,
        compression: str = "none",
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ConfigError(f"unknown bag compression {compression!r}; use one of {', '.join(COMPRESSIONS)}")
        if chunk_bytes < 1024:
            raise ConfigError(f"chunk size {chunk_bytes} is too small; use at least 1024 bytes")
        names = [c.topic for c in connections]
        if len(set(names)) != len(names):
            raise ConfigError(f"duplicate topics in bag: {names}")
        self._conns = list(connections)
        self._conn_records = [_connection_record(i, c) for i, c in enumerate(self._conns)]
        self._compress = _compressor(compression)
        self._compression = compression
        self._chunk_bytes = chunk_bytes
        self._seen: set[int] = set()
        self._chunk_infos: list[tuple[int, int, int, list[tuple[int, int]]]] = []
        self._offset = 0  # byte offset of the next message record in the message stream
        self._last_ns = -1
        self._pending: list[tuple[_Window, int, int]] = []  # slices of windows forming the open chunk
        self._pending_chunk = -1
        self._f = open(path, "wb")  # closed by close()
        self._f.write(BAG_MAGIC)
        self._f.write(_bag_header(0, 0, 0))

    def __enter__(self) -> BagStreamWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._f.close()

    def write(self, batches: Sequence[tuple[int, np.ndarray, np.ndarray | list[bytes]]]) -> None:
        """Append messages: batches of (connection id, record_ns (n,), data: (n, L) uint8 or n bytes objects).

        Every record time must be at least the latest one already written.
        """
        conn, times, batch, row, size, data = [], [], [], [], [], []
        for b, (c, rec, payload) in enumerate(batches):
            rec = np.asarray(rec, np.int64)
            n = len(rec)
            if n == 0:
                data.append(payload)
                continue
            if isinstance(payload, np.ndarray):
                if payload.ndim != 2 or payload.dtype != np.uint8 or payload.shape[0] != n:
                    raise ConfigError(f"connection {c}: data must be an ({n}, L) uint8 array")
                records = _message_records(c, rec, payload)
                size.append(np.full(n, records.shape[1], np.int64))
            else:
                if len(payload) != n:
                    raise ConfigError(f"connection {c}: {n} record times for {len(payload)} messages")
                lens = np.array([len(p) for p in payload], np.int64)
                pre = _prefixes(np.full(n, c), rec, lens)
                records = [pre[i].tobytes() + bytes(payload[i]) for i in range(n)]
                size.append(lens + MSG_RECORD_OVERHEAD)
            data.append(records)
            conn.append(np.full(n, c, np.int64))
            times.append(rec)
            batch.append(np.full(n, b, np.int64))
            row.append(np.arange(n, dtype=np.int64))
        if not conn:
            return
        conn_a, times_a = np.concatenate(conn), np.concatenate(times)
        if times_a.min() < self._last_ns:
            raise ConfigError("bag stream: a message's record time precedes one already written")
        if times_a.min() < 0 or times_a.max() >= 2**32 * 1_000_000_000:
            raise ConfigError("bag stream: record times outside the ROS 1 time range")
        order = np.lexsort((conn_a, times_a))
        w = _Window(
            conn_a[order],
            times_a[order],
            np.concatenate(batch)[order],
            np.concatenate(row)[order],
            np.concatenate(size)[order],
            data,
        )
        self._last_ns = int(w.times[-1])
        end = self._offset + np.cumsum(w.size)
        start = end - w.size
        chunk_of = start // self._chunk_bytes
        self._offset = int(end[-1])
        cuts = np.concatenate([[0], np.flatnonzero(np.diff(chunk_of)) + 1, [len(chunk_of)]])
        for a, b in itertools.pairwise(cuts):
            k = int(chunk_of[a])
            if k != self._pending_chunk:
                self._flush()
                self._pending_chunk = k
            self._pending.append((w, int(a), int(b)))

    def _flush(self) -> None:
        if not self._pending:
            return
        parts = self._pending
        self._pending = []
        c_conn = np.concatenate([w.conn[a:b] for w, a, b in parts])
        c_times = np.concatenate([w.times[a:b] for w, a, b in parts])
        c_size = np.concatenate([w.size[a:b] for w, a, b in parts])
        present = np.unique(c_conn)
        prefix = b"".join(self._conn_records[c] for c in present if c not in self._seen)
        self._seen.update(int(c) for c in present)
        base = len(prefix)
        local = base + np.cumsum(c_size) - c_size
        total = base + int(c_size.sum())
        buf = np.empty(total, dtype=np.uint8)
        buf[:base] = np.frombuffer(prefix, dtype=np.uint8)
        pos = 0
        for w, a, b in parts:
            offs = local[pos : pos + (b - a)]
            pos += b - a
            bat = w.batch[a:b]
            for bi in np.unique(bat):
                sel = bat == bi
                rows = w.row[a:b][sel]
                src = w.data[bi]
                o = offs[sel]
                if isinstance(src, np.ndarray):
                    width = src.shape[1]
                    idx = o[:, None] + np.arange(width, dtype=np.intp)
                    if rows[-1] - rows[0] + 1 == len(rows):
                        buf[idx] = src[rows[0] : rows[-1] + 1]
                    else:
                        buf[idx] = src[rows]
                else:
                    for r, off in zip(rows.tolist(), o.tolist(), strict=True):
                        rec = src[r]
                        buf[off : off + len(rec)] = np.frombuffer(rec, np.uint8)
        index_blocks = []
        counts = []
        for c in present:
            sel = c_conn == c
            offs = local[sel]
            t_c = c_times[sel]
            entries = np.empty(len(offs), dtype=BAG_INDEX_ENTRY)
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
        payload = self._compress(buf.tobytes())
        f = self._f
        chunk_pos = f.tell()
        f.write(
            _header(
                [
                    ("op", Ros1Op.CHUNK.field),
                    ("compression", self._compression.encode()),
                    ("size", struct.pack("<I", total)),
                ]
            )
        )
        f.write(struct.pack("<I", len(payload)))
        f.write(payload)
        f.write(b"".join(index_blocks))
        self._chunk_infos.append((chunk_pos, int(c_times[0]), int(c_times[-1]), counts))

    def close(self) -> None:
        """Flush the open chunk, write the index section and the final bag header."""
        if self._f.closed:
            return
        self._flush()
        f = self._f
        index_pos = f.tell()
        for rec in self._conn_records:
            f.write(rec)
        for chunk_pos, t_start, t_end, counts in self._chunk_infos:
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
        f.seek(len(BAG_MAGIC))
        f.write(_bag_header(index_pos, len(self._conns), len(self._chunk_infos)))
        f.close()
