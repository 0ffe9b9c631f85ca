"""Fast, bounded-memory ROS 1 bag (v2.0) reading: one chunk at a time, message records located with numpy.

rosbags' `rosbag1.Reader` loads the whole message index at open (memory grows with the bag) and parses
every record header in Python. This reader keeps only connections and chunk infos resident, reads a
chunk and its index records on demand, and finds each message's payload with vectorized index math.
Every low-level failure is re-raised as InputError naming the file (the rosbags convention).
"""

from __future__ import annotations

import bz2
import itertools
import os
import re
import struct
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from toolkit.errors import InputError
from toolkit.io.opcodes import BAG_MAGIC, Ros1Op
from toolkit.io.reader import check_input
from toolkit.ros.columns import starts_of
from toolkit.ros.transcode import u32_at, u32le
from toolkit.ros.typestores import norm_type

_READ_ERRORS = (
    InputError,
    AssertionError,
    KeyError,
    RuntimeError,
    ValueError,
    IndexError,
    EOFError,
    OSError,
    struct.error,
    UnicodeDecodeError,
)


@dataclass(frozen=True)
class BagConnection:
    """A bag connection: id, topic, rosbags type name (`pkg/msg/Type`), md5, full ROS 1 definition."""

    id: int
    topic: str
    msgtype: str
    md5sum: str
    msgdef: str
    callerid: str | None = None
    latching: str | None = None


@dataclass(frozen=True)
class BagChunkInfo:
    """Where a chunk is, its record-time range [start_ns, end_ns] and messages per connection."""

    pos: int
    start_ns: int
    end_ns: int
    counts: dict[int, int]

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())


@dataclass
class ChunkMessages:
    """The messages of one chunk (of the requested connections), sorted by record time.

    `buf` is the decompressed chunk; message i's ROS 1 payload is buf[data_off[i] : data_off[i] + data_len[i]].
    Read by `Bag1.read_chunks`, `buf` holds several chunks back to back: `chunk[i]` is the position of message
    i's chunk in the list read (messages are ordered by chunk, then time) and `chunk_bytes[j]` is chunk j's
    decompressed size.
    """

    buf: np.ndarray
    conn: np.ndarray
    t_ns: np.ndarray
    data_off: np.ndarray
    data_len: np.ndarray
    chunk: np.ndarray
    chunk_bytes: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    def payload(self, i: int) -> bytes:
        o = int(self.data_off[i])
        return self.buf[o : o + int(self.data_len[i])].tobytes()


def _parse_header(blob: bytes) -> dict[str, bytes]:
    fields: dict[str, bytes] = {}
    pos = 0
    while pos < len(blob):
        (size,) = struct.unpack_from("<I", blob, pos)
        pos += 4
        if pos + size > len(blob):
            raise InputError("record header field runs past the header")
        name, sep, value = blob[pos : pos + size].partition(b"=")
        if not sep:
            raise InputError("record header field without '='")
        fields[name.decode()] = value
        pos += size
    return fields


def _time_ns(v: bytes) -> int:
    sec, nsec = struct.unpack("<II", v)
    return sec * 1_000_000_000 + nsec


def _decompress(kind: str, data: bytes) -> bytes:
    if kind == "none":
        return data
    if kind == "bz2":
        return bz2.decompress(data)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise InputError(f"unsupported chunk compression {kind!r}")


@numba.njit(cache=True, nogil=True)
def _locate_kernel(buf, rec, conn, hlen0, op_pos, conn_pos, op_msg, data_off, data_len, ok) -> None:  # pragma: no cover
    """Bag1._locate's pass over the records (rec[i] + 4 <= len(buf) for all i): payload offset and length of each
    one whose header has the first one's layout, op and connection (ok), the others left to the slow path."""
    n = buf.shape[0]
    for i in range(rec.shape[0]):
        r = rec[i]
        h = u32le(buf, r)
        data_off[i] = r + 8 + h
        good = h == hlen0 and r + 8 + h <= n and buf[r + 4 + op_pos] == op_msg
        good = good and u32le(buf, r + 4 + conn_pos) == np.int64(conn[i])
        ok[i] = good
        data_len[i] = u32le(buf, r + 4 + h) if good else 0


@numba.njit(cache=True, nogil=True)
def _index_records_kernel(blob, conn, count, data_off) -> int:  # pragma: no cover - compiled
    """Parse len(conn) index data records (op 0x04: header fields op, ver, conn, count; then count entries of
    12 bytes) back to back in blob: each one's connection, entry count and entries' offset. 0, or an error code
    (_INDEX_ERRORS)."""
    n = blob.shape[0]
    pos = 0
    for k in range(conn.shape[0]):
        if pos + 4 > n:
            return 1
        hlen = u32le(blob, pos)
        h = pos + 4
        end = h + hlen
        if end + 4 > n:
            return 1
        op = -1
        c = -1
        m = -1
        while h < end:
            if h + 4 > end:
                return 1
            flen = u32le(blob, h)
            f = h + 4
            if f + flen > end:
                return 1
            eq = -1
            for q in range(f, f + flen):
                if blob[q] == 61:  # '='
                    eq = q
                    break
            if eq < 0:
                return 1
            name_len = eq - f
            v = eq + 1
            if name_len == 2 and blob[f] == 111 and blob[f + 1] == 112 and flen == 4:  # op
                op = np.int64(blob[v])
            elif name_len == 4 and blob[f] == 99 and blob[f + 1] == 111 and blob[f + 2] == 110 and flen == 9:
                c = u32le(blob, v)  # conn
            elif name_len == 5 and blob[f] == 99 and blob[f + 1] == 111 and blob[f + 2] == 117 and flen == 10:
                m = u32le(blob, v)  # count
            h = f + flen
        if op != 4:
            return 2
        if c < 0 or m < 0:
            return 3
        dlen = u32le(blob, end)
        if dlen < 12 * m or end + 4 + dlen > n:
            return 1
        conn[k] = c
        count[k] = m
        data_off[k] = end + 4
        pos = end + 4 + dlen
    return 0


_INDEX_ERRORS = {
    1: "an index data record runs past its end",
    2: "expected an index data record after the chunk",
    3: "an index data record lacks its conn or count field",
}


class Bag1:
    """A ROS 1 bag opened for chunk-wise reading: `with Bag1(path) as bag: for c in bag.iter_chunks(): ...`."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.connections: list[BagConnection] = []
        self.chunks: list[BagChunkInfo] = []
        self.compressions: set[str] = set()
        self._extent: dict[int, int] = {}
        self._f = None

    # ------------------------------------------------------------------ open / close

    def __enter__(self) -> Bag1:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _fail(self, what: str, err: BaseException | None = None) -> InputError:
        detail = f" ({type(err).__name__}: {err})" if err is not None and not isinstance(err, InputError) else ""
        if isinstance(err, InputError):
            detail = f" ({err})"
        return InputError(f"{self.path}: {what}{detail}; is the bag complete and valid? (try `rosbag reindex`)")

    def open(self) -> None:
        check_input(self.path, (), ".bag file")
        try:
            self._f = open(self.path, "rb")
            self._read_index()
        except _READ_ERRORS as err:
            self.close()
            raise self._fail("cannot read the bag index", err) from None

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def _read_exact(self, n: int) -> bytes:
        data = self._f.read(n)
        if len(data) != n:
            raise InputError(f"file ends early (wanted {n} bytes, got {len(data)})")
        return data

    def _read_record(self) -> tuple[dict[str, bytes], bytes]:
        (hlen,) = struct.unpack("<I", self._read_exact(4))
        header = _parse_header(self._read_exact(hlen))
        (dlen,) = struct.unpack("<I", self._read_exact(4))
        return header, self._read_exact(dlen)

    def _read_index(self) -> None:
        magic = self._f.readline()
        if magic != BAG_MAGIC:
            m = re.match(rb"#ROSBAG V(\d+\.\d+)", magic)
            raise InputError(f"not a ROS 1 bag v2.0 (version {m.group(1).decode()})" if m else "not a ROS 1 bag")
        header, _ = self._read_record()
        if header.get("op") != Ros1Op.BAG_HEADER.field:
            raise InputError("first record is not a bag header")
        (index_pos,) = struct.unpack("<Q", header["index_pos"])
        (conn_count,) = struct.unpack("<I", header["conn_count"])
        (chunk_count,) = struct.unpack("<I", header["chunk_count"])
        if header.get("encryptor"):
            raise InputError("encrypted bags are not supported")
        if index_pos == 0:
            raise InputError("bag is not indexed (recording interrupted?)")
        size = os.fstat(self._f.fileno()).st_size
        if index_pos >= size:
            raise InputError(f"index position {index_pos} lies past the end of the file ({size} bytes): truncated")
        self._f.seek(index_pos)
        for _ in range(conn_count):
            h, data = self._read_record()
            if h.get("op") != Ros1Op.CONNECTION.field:
                raise InputError("expected a connection record in the index")
            (cid,) = struct.unpack("<I", h["conn"])
            ch = _parse_header(data)
            self.connections.append(
                BagConnection(
                    id=cid,
                    topic=h["topic"].decode(),
                    msgtype=norm_type(ch["type"].decode()),
                    md5sum=ch["md5sum"].decode(),
                    msgdef=ch["message_definition"].decode(),
                    callerid=ch["callerid"].decode() if "callerid" in ch else None,
                    latching=ch["latching"].decode() if "latching" in ch else None,
                )
            )
        for _ in range(chunk_count):
            h, data = self._read_record()
            if h.get("op") != Ros1Op.CHUNK_INFO.field:
                raise InputError("expected a chunk info record in the index")
            (pos,) = struct.unpack("<Q", h["chunk_pos"])
            (count,) = struct.unpack("<I", h["count"])
            if pos >= index_pos:
                raise InputError("chunk position past the index")
            pairs = np.frombuffer(data, dtype="<u4", count=2 * count).reshape(count, 2)
            counts = {int(c): int(n) for c, n in pairs}
            self.chunks.append(BagChunkInfo(pos, _time_ns(h["start_time"]), _time_ns(h["end_time"]), counts))
        ends = [*sorted(c.pos for c in self.chunks), index_pos]
        self._extent = {a: b - a for a, b in itertools.pairwise(ends)}
        self.chunks.sort(key=lambda c: (c.start_ns, c.pos))
        known = {c.id for c in self.connections}
        for c in self.chunks:
            if not set(c.counts) <= known:
                raise InputError("chunk refers to an unknown connection")

    # ------------------------------------------------------------------ summary

    @property
    def message_count(self) -> int:
        return sum(c.message_count for c in self.chunks)

    @property
    def start_ns(self) -> int:
        return min((c.start_ns for c in self.chunks if c.counts), default=0)

    @property
    def end_ns(self) -> int:
        return max((c.end_ns for c in self.chunks if c.counts), default=0)

    def counts_by_connection(self) -> dict[int, int]:
        out: dict[int, int] = {c.id: 0 for c in self.connections}
        for ch in self.chunks:
            for cid, n in ch.counts.items():
                out[cid] += n
        return out

    # ------------------------------------------------------------------ chunks

    def read_chunk(self, info: BagChunkInfo, conns: Collection[int] | None = None) -> ChunkMessages:
        """The messages of `conns` (all when None) in one chunk, sorted by record time."""
        return self.read_chunks([info], conns)

    def chunk_disk_bytes(self, info: BagChunkInfo) -> int:
        """Bytes the chunk takes in the file (its record and its index records)."""
        return self._extent.get(info.pos, 0)

    def read_chunks(self, infos: Sequence[BagChunkInfo], conns: Collection[int] | None = None) -> ChunkMessages:
        """The messages of `conns` (all when None) in several chunks, read into one buffer (uncompressed chunks
        straight from the file, no copy): what read_chunk gives for each, back to back (see ChunkMessages)."""
        cap = max(sum(self.chunk_disk_bytes(i) for i in infos), 1)
        buf = np.empty(cap, np.uint8)
        used = 0
        parts = [(np.zeros(0, np.uint32), *[np.zeros(0, np.int64)] * 4)]  # conn, t_ns, data_off, data_len, chunk
        sizes = []
        for j, info in enumerate(infos):
            try:
                buf, size, entries = self._read_chunk_into(info, conns, buf, used)
                if entries is not None:  # the chunk's messages by record time
                    order = np.argsort(entries[1], kind="stable")
                    conn, t_ns, rec = (a[order] for a in entries)
                    data_off, data_len = self._locate(buf[used : used + size], rec, conn)
                    parts.append((conn, t_ns, data_off + used, data_len, np.full(len(conn), j, np.int64)))
            except _READ_ERRORS as err:
                raise self._fail(f"chunk at byte {info.pos} is unreadable", err) from None
            sizes.append(size)
            used += size
        conn, t_ns, data_off, data_len, chunk = (np.concatenate(p) for p in zip(*parts, strict=True))
        return ChunkMessages(buf[:used], conn, t_ns, data_off, data_len, chunk, np.array(sizes, np.int64))

    def _read_chunk_into(self, info: BagChunkInfo, conns, buf: np.ndarray, used: int):
        """Read one chunk's data into buf[used:] (grown when short) and its index records; returns
        (buf, decompressed size, [(connection, index entries)] of the wanted connections)."""
        h, hlen, dlen = self._chunk_header(info)
        kind = h["compression"].decode()
        (size,) = struct.unpack("<I", h["size"])
        self.compressions.add(kind)
        if used + size > len(buf):
            grown = np.empty(max(2 * len(buf), used + size), np.uint8)
            grown[:used] = buf[:used]
            buf = grown
        if kind == "none":
            if dlen != size:
                raise InputError(f"uncompressed chunk of {dlen} bytes, header says {size}")
            got = self._f.readinto(memoryview(buf)[used : used + size])
            while got < size:
                more = self._f.readinto(memoryview(buf)[used + got : used + size])
                if not more:
                    raise InputError(f"file ends early (wanted {size} bytes, got {got})")
                got += more
        else:
            data = _decompress(kind, self._read_exact(dlen))
            if len(data) != size:
                raise InputError(f"chunk decompresses to {len(data)} bytes, header says {size}")
            buf[used : used + size] = np.frombuffer(data, np.uint8)
        tail = self.chunk_disk_bytes(info) - (4 + hlen + 4 + dlen)
        entries = self._index_entries(tail, len(info.counts), conns)
        return buf, size, entries

    def _chunk_header(self, info: BagChunkInfo) -> tuple[dict[str, bytes], int, int]:
        """A chunk record's header fields, header length and data length; the file is then at the chunk's data."""
        self._f.seek(info.pos)
        (hlen,) = struct.unpack("<I", self._read_exact(4))
        h = _parse_header(self._read_exact(hlen))
        if h.get("op") != Ros1Op.CHUNK.field:
            raise InputError("expected a chunk record")
        (dlen,) = struct.unpack("<I", self._read_exact(4))
        return h, hlen, dlen

    def _index_entries(self, tail: int, n_records: int, conns) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(connection, record time ns, record offset) of the wanted messages in the index data records that
        follow a chunk (read as one block of `tail` bytes, parsed by one compiled pass), None when none."""
        blob = np.frombuffer(self._read_exact(tail), np.uint8) if tail > 0 else np.zeros(0, np.uint8)
        conn = np.empty(n_records, np.int64)
        count = np.empty(n_records, np.int64)
        data_off = np.empty(n_records, np.int64)
        status = _index_records_kernel(blob, conn, count, data_off)
        if status:
            raise InputError(_INDEX_ERRORS[status])
        keep = np.ones(n_records, bool) if conns is None else np.isin(conn, np.fromiter(conns, np.int64))
        conn, count, data_off = conn[keep], count[keep], data_off[keep]
        total = int(count.sum())
        if not total:
            return None
        k = np.arange(total, dtype=np.int64) - np.repeat(starts_of(count), count)
        at = np.repeat(data_off, count) + 12 * k
        t_ns = u32_at(blob, at) * 1_000_000_000 + u32_at(blob, at + 4)
        return np.repeat(conn, count).astype(np.uint32), t_ns, u32_at(blob, at + 8)

    def _locate(self, buf: np.ndarray, rec: np.ndarray, conn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Payload offsets and lengths of the message records starting at `rec`: one compiled pass for the records
        whose header has the first one's layout, record by record for the others (connection records first)."""
        n = len(buf)
        if rec.size and (rec.min() < 0 or rec.max() + 4 > n):
            raise InputError("index offset outside the chunk")
        first = int(rec[0])
        hlen0 = int(u32_at(buf, rec[:1])[0])
        if first + 4 + hlen0 > n:
            raise InputError("record header runs past the chunk")
        blob = buf[first + 4 : first + 4 + hlen0].tobytes()
        ok = np.zeros(len(rec), bool)
        data_off = np.zeros(len(rec), np.int64)
        data_len = np.zeros(len(rec), np.int64)
        op_pos, conn_pos = blob.find(b"op=") + 3, blob.find(b"conn=") + 5
        if _parse_header(blob).get("op") == Ros1Op.MSG_DATA.field and op_pos < len(blob) and conn_pos + 4 <= len(blob):
            _locate_kernel(buf, rec, conn, hlen0, op_pos, conn_pos, int(Ros1Op.MSG_DATA), data_off, data_len, ok)
        for i in np.flatnonzero(~ok):
            data_off[i], data_len[i] = self._locate_one(buf, int(rec[i]))
        if data_len.size and int((data_off + data_len).max()) > n:
            raise InputError("message data runs past the chunk")
        return data_off, data_len

    @staticmethod
    def _locate_one(buf: np.ndarray, pos: int) -> tuple[int, int]:
        raw = buf.data
        while True:
            (hlen,) = struct.unpack_from("<I", raw, pos)
            fields = _parse_header(bytes(raw[pos + 4 : pos + 4 + hlen]))
            (dlen,) = struct.unpack_from("<I", raw, pos + 4 + hlen)
            if fields.get("op") == Ros1Op.MSG_DATA.field:
                return pos + 8 + hlen, dlen
            if fields.get("op") != Ros1Op.CONNECTION.field:
                raise InputError("index points at a record that is not message data")
            pos += 8 + hlen + dlen

    def chunk_compression(self, info: BagChunkInfo) -> str:
        """The compression of one chunk (`none`, `bz2`, `lz4`), from its header only."""
        try:
            return self._chunk_header(info)[0]["compression"].decode()
        except _READ_ERRORS as err:
            raise self._fail(f"chunk at byte {info.pos} is unreadable", err) from None

    def index_summary(self) -> dict[int, tuple[int, int, int]]:
        """connection id -> (count, first, last record time ns), from the index records only (no decompression)."""
        try:
            return self._index_summary()
        except _READ_ERRORS as err:
            raise self._fail("cannot read the message index", err) from None

    def _index_summary(self) -> dict[int, tuple[int, int, int]]:
        acc: dict[int, tuple[int, int, int]] = {}
        for info in self.chunks:
            _h, hlen, dlen = self._chunk_header(info)
            self._f.seek(dlen, os.SEEK_CUR)
            entries = self._index_entries(self.chunk_disk_bytes(info) - (8 + hlen + dlen), len(info.counts), None)
            conn, t, _rec = entries if entries is not None else (np.zeros(0, np.uint32), None, None)
            for cid in np.unique(conn).tolist():
                tc = t[conn == cid]
                n, lo, hi = acc.get(cid, (0, int(tc.min()), int(tc.max())))
                acc[cid] = (n + len(tc), min(lo, int(tc.min())), max(hi, int(tc.max())))
        return acc

    def iter_chunks(self, conns: Collection[int] | None = None) -> Iterator[tuple[BagChunkInfo, ChunkMessages]]:
        """Every chunk holding messages of `conns` (all when None), in start-time order."""
        for info in self.chunks:
            if conns is not None and not any(c in conns for c in info.counts):
                continue
            yield info, self.read_chunk(info, conns)
