"""The one topic reader: whole topics of a ROS 1 bag or an MCAP (ROS 1 or CDR) as columnar arrays.

`open_topics(path)` reads the file's index (topics, types, time range, metadata); `require` raises
MissingTopicError carrying every topic present; `read` decodes the wanted topics from the serialized bytes
(toolkit.ros.columns), chunk by chunk, into one array per field, with log times and header stamps, per topic
in log-time order, ties in file order (as rosbags' and mcap's readers yield them).

`iter_message_batches(path, topics)` streams large topics (point clouds, LiDAR packets): only chunks whose
index lists a wanted channel are read, into one reused buffer, messages handed over as offsets into it.
"""

from __future__ import annotations

import contextlib
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from toolkit.errors import InputError, MissingTopicError
from toolkit.io import topic_fields as tf
from toolkit.io.bag1 import Bag1
from toolkit.io.opcodes import McapOp, message_index
from toolkit.io.reader import check_input
from toolkit.ros.columns import pack, starts_of
from toolkit.ros.typestores import norm_type

# message types that carry a pose (a tf topic needs the transform named: parent->child)
POSE_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
    "nav_msgs/msg/Odometry",
    "tf2_msgs/msg/TFMessage",
)
GPS_TYPE = "sensor_msgs/msg/NavSatFix"

Progress = Callable[[float], None]


def norm_topic(topic: str) -> str:
    """`odom` -> `/odom` (topics are matched with their leading slash)."""
    return topic if topic.startswith("/") else "/" + topic


@dataclass
class TopicArrays:
    """One topic's messages as whole-topic arrays (for a sequence type such as TFMessage: one row per element).

    fields: name -> (n, k) values (toolkit.io.topic_fields.GROUPS names: pose, pose_cov, twist, lla, ...);
    strings: "frame" (header.frame_id) and e.g. "child" -> (unique values, (n,) index into them);
    message: for a sequence type, the index of the message each row came from, else None.
    """

    topic: str
    msgtype: str
    encoding: str  # "ros1" or "cdr"
    log_t_ns: np.ndarray
    stamp_ns: np.ndarray
    fields: dict[str, np.ndarray]
    strings: dict[str, tuple[list[str], np.ndarray]]
    message: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.stamp_ns)

    def values(self, key: str) -> list[str]:
        """The string `key` ("frame", "child") of every row."""
        names, inv = self.strings[key]
        return [names[i] for i in inv]

    def one_string(self, key: str, what: str) -> str:
        """The one value of string `key` that every row carries ("" for none); InputError if they differ."""
        names, inv = self.strings[key]
        used = sorted({names[i] for i in np.unique(inv)}) if len(inv) else []
        if len(used) > 1:
            raise InputError(f"{self.topic}: messages carry several {what} values ({', '.join(used)}); split the topic")
        return used[0] if used else ""


@dataclass
class _Rows:
    """A topic's messages, copied out chunk by chunk and decoded once, as a whole topic, at the end."""

    topic: str
    msgtype: str
    encoding: str  # "ros1" or "cdr"
    skip: frozenset[str]
    payloads: list[np.ndarray] = field(default_factory=list)
    lengths: list[np.ndarray] = field(default_factory=list)
    log_t: list[np.ndarray] = field(default_factory=list)

    def add(self, buf: np.ndarray, off: np.ndarray, length: np.ndarray, log_t) -> None:
        """Keep n messages (payload i = buf[off[i] : off[i] + length[i]]) logged at log_t."""
        if len(off) and (np.min(off) < 0 or np.max(off + length) > len(buf)):
            raise InputError(f"{self.topic}: a message runs past the end of its data (truncated or corrupt file)")
        self.payloads.append(pack(buf, off, length))
        self.lengths.append(np.asarray(length, np.int64))
        self.log_t.append(np.asarray(log_t, np.int64))

    def finish(self) -> TopicArrays:
        """The topic's arrays, in log-time order (stable: ties keep the file's order)."""
        buf, length, log_t = (np.concatenate(p) for p in (self.payloads, self.lengths, self.log_t))
        off = starts_of(length)
        if len(log_t) > 1 and np.any(np.diff(log_t) < 0):  # messages out of log-time order
            order = np.argsort(log_t, kind="stable")
            off, length, log_t = off[order], length[order], log_t[order]
        cols = tf.decode(buf, off, length, self.msgtype, self.encoding, self.topic, self.skip)
        message = cols.pop("message", None)
        texts = {k: cols.pop(k) for k in [k for k, v in cols.items() if isinstance(v, tuple)]}
        stamp = cols.pop("stamp_ns")
        row_log_t = log_t if message is None else log_t[message]
        return TopicArrays(self.topic, self.msgtype, self.encoding, row_log_t, stamp, cols, texts, message)


class TopicSource:
    """An open bag or MCAP: its topics (normalized name -> type), time range and metadata; `read` decodes."""

    path: Path
    topics: dict[str, str]
    start_ns: int
    end_ns: int
    metadata: dict[str, dict[str, str]]

    def require(self, wanted: Iterable[str], what: str = "needed") -> None:
        """MissingTopicError if any of `wanted` is not in the file."""
        missing = tuple(t for t in wanted if norm_topic(t) not in self.topics)
        if missing:
            raise MissingTopicError(
                f"{self.path}: missing the {what} topic(s) {', '.join(missing)}; present: {self.present()}",
                missing,
                self.topics,
            )

    def present(self, types: Iterable[str] | None = None) -> str:
        """`topic (Type), ...` of the topics present (of the given types only, when given), or `none`."""
        keep = None if types is None else set(types)
        names = [f"{t} ({ty.split('/')[-1]})" for t, ty in sorted(self.topics.items()) if keep is None or ty in keep]
        return ", ".join(names) if names else "none"

    def read(
        self,
        wanted: Iterable[str],
        skip: dict[str, frozenset[str]] | None = None,
        progress: Progress | None = None,
    ) -> dict[str, TopicArrays]:
        """The wanted topics (present ones) that have messages, decoded; fields in skip[topic] are not copied."""
        raise NotImplementedError


def _kinds(path: Path, channels: Iterable[tuple[str, str, str]]) -> dict[str, tuple[str, str]]:
    """Normalized topic -> (type, "ros1" | "cdr") of (topic, type, encoding) channels; InputError for a topic of
    several types or of a type the decoder does not read."""
    kinds: dict[str, tuple[str, str]] = {}
    for topic, mt, enc in channels:
        prev = kinds.setdefault(norm_topic(topic), (mt, "cdr" if enc == "cdr" else "ros1"))
        if prev[0] != mt:
            raise InputError(f"{path}: topic {norm_topic(topic)} carries several types ({prev[0]}, {mt})")
    for topic, (mt, _e) in kinds.items():
        if not tf.can_decode(mt):
            raise InputError(f"{topic}: cannot decode {mt} messages")
    return kinds


class _BagSource(TopicSource):
    def __init__(self, path: Path) -> None:
        self.path = path
        self._bag = Bag1(path)
        self._bag.__enter__()
        self.topics = {norm_topic(c.topic): c.msgtype for c in self._bag.connections}
        self.start_ns, self.end_ns = self._bag.start_ns, self._bag.end_ns
        self.metadata = {}

    def close(self) -> None:
        self._bag.__exit__(None, None, None)

    def read(self, wanted, skip=None, progress=None):
        """Chunk by chunk: a chunk's data is still in the CPU caches while its records are located and decoded."""
        bag = self._bag
        want = {norm_topic(t) for t in wanted}
        conns = {c.id: c for c in bag.connections if norm_topic(c.topic) in want}
        _kinds(self.path, ((c.topic, c.msgtype, "ros1") for c in conns.values()))
        rows: dict[str, _Rows] = {}
        total = max(len(bag.chunks), 1)
        for k, (_info, chunk) in enumerate(bag.iter_chunks(set(conns))):
            for cid in np.unique(chunk.conn):
                c = conns[int(cid)]
                topic = norm_topic(c.topic)
                sel = np.flatnonzero(chunk.conn == cid)
                if topic not in rows:
                    rows[topic] = _Rows(topic, c.msgtype, "ros1", (skip or {}).get(topic, frozenset()))
                rows[topic].add(chunk.buf, chunk.data_off[sel], chunk.data_len[sel], chunk.t_ns[sel])
            if progress is not None:
                progress((k + 1) / total)
        return {t: r.finish() for t, r in rows.items()}


class _McapSource(TopicSource):
    def __init__(self, path: Path) -> None:
        from mcap.reader import make_reader

        self.path = path
        self._fh = open(path, "rb")
        try:
            self._reader = make_reader(self._fh, validate_crcs=True)
            summary = self._reader.get_summary()
            if summary is None:
                raise InputError(f"{path}: MCAP without a summary section (truncated?); is it complete?")
            self._summary = summary
            schema = {sid: norm_type(s.name) for sid, s in summary.schemas.items()}
            self._channels = {  # channel id -> (topic, type, encoding)
                cid: (ch.topic, schema.get(ch.schema_id, ""), ch.message_encoding)
                for cid, ch in summary.channels.items()
            }
            self.topics = {norm_topic(t): mt for t, mt, _e in self._channels.values()}
            st = summary.statistics
            self.start_ns, self.end_ns = (int(st.message_start_time), int(st.message_end_time)) if st else (0, 0)
            self.metadata = {md.name: dict(md.metadata) for md in self._reader.iter_metadata()}
        except BaseException as err:
            self._fh.close()
            if isinstance(err, InputError):
                raise
            raise _mcap_error(path, err) from None

    def close(self) -> None:
        self._fh.close()

    def read(self, wanted, skip=None, progress=None):
        want = {norm_topic(t) for t in wanted}
        chans = {cid: c for cid, c in self._channels.items() if norm_topic(c[0]) in want}
        kinds = _kinds(self.path, chans.values())
        rows = {t: _Rows(t, mt, e, (skip or {}).get(t, frozenset())) for t, (mt, e) in kinds.items()}
        try:
            if self._summary.chunk_indexes:
                self._read_indexed(chans, rows, progress)
            else:
                self._read_stream(chans, rows)
        except Exception as err:
            raise _read_failure(self.path, err) from None
        return {t: r.finish() for t, r in rows.items() if r.payloads}

    def _read_indexed(self, chans, rows, progress) -> None:
        """Through the chunk and message indexes: only the wanted messages are located in each decompressed
        chunk (vectorized), no record-by-record parsing."""
        fh = self._fh
        cis = sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        for k, ci in enumerate(cis):
            mine = sorted(cid for cid in chans if cid in ci.message_index_offsets)
            if mine:
                chunk = _read_chunk(fh, ci, self.path)
                for cid in mine:
                    found = _chunk_messages(fh, ci, cid, chunk)
                    if found is not None:
                        rows[norm_topic(chans[cid][0])].add(chunk, *found)
            if progress is not None:
                progress((k + 1) / len(cis))

    def _read_stream(self, chans, rows) -> None:
        """No chunk index: mcap's reader, every wanted message in log-time order."""
        names = tuple(rows)
        for b in _stream_batches(self._fh, sorted({c[0] for c in chans.values()}), names, validate_crcs=True):
            for i, topic in enumerate(names):
                sel = np.flatnonzero(b.topic == i)
                if sel.size:
                    rows[topic].add(b.buf, b.off[sel], b.length[sel], b.log_t_ns[sel])


def _chunk_messages(fh, ci, cid: int, chunk: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(payload offsets, lengths, log times) of channel `cid`'s messages in a decompressed chunk, in record order,
    from the chunk's message index (None without any); ValueError when the index does not match the records."""
    pairs = message_index(fh, ci.message_index_offsets[cid])
    if not len(pairs):
        return None
    off = pairs[:, 1].astype(np.int64)
    log_t = pairs[:, 0].astype(np.int64)
    if np.any(off[1:] < off[:-1]):  # record order in the chunk
        order = np.argsort(off, kind="stable")
        off, log_t = off[order], log_t[order]
    if off[-1] + 31 > len(chunk) or off[0] < 0 or np.any(chunk[off] != McapOp.MESSAGE):
        raise ValueError("message index entry does not point at a message record")
    rec_len = chunk[(off + 1)[:, None] + np.arange(8)].view("<u8")[:, 0].astype(np.int64)
    return off + 31, rec_len - 22, log_t


def _read_chunk(fh, ci, path: Path, into: ChunkBuffer | None = None) -> np.ndarray:
    """The decompressed records of one MCAP chunk, checked against the chunk's CRC (when it has one): a
    flipped byte is an InputError naming the chunk, never decoded into wrong values. `into`: the buffer to
    decompress zstd chunks into (the result is then a view of it, valid until its next use)."""
    fh.seek(ci.chunk_start_offset)
    head = fh.read(9 + 8 + 8 + 8 + 4 + 4)
    if len(head) < 41 or head[0] != McapOp.CHUNK:
        raise ValueError("chunk index offset does not point at a chunk")
    (crc,) = struct.unpack_from("<I", head, 33)
    clen = struct.unpack_from("<I", head, 37)[0]
    comp = bytes(fh.read(clen)).decode(errors="replace")
    (rec_len,) = struct.unpack("<Q", fh.read(8))
    data = fh.read(rec_len)
    where = f"{path}: MCAP chunk at byte {ci.chunk_start_offset}"
    if len(data) != rec_len:
        raise InputError(f"{where} is cut short ({len(data)} of {rec_len} bytes); the file is truncated")
    try:
        if comp == "":
            out = data
        elif comp == "zstd" and into is not None:
            out = _zstd_into(data, into, ci.uncompressed_size)
        elif comp == "zstd":
            import zstandard

            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=ci.uncompressed_size)
        elif comp == "lz4":
            import lz4.frame

            out = lz4.frame.decompress(data)
        else:
            raise InputError(f"{where}: unsupported chunk compression {comp!r}")
    except InputError:
        raise
    except Exception as err:  # zstandard.ZstdError, lz4's RuntimeError: corrupt compressed data
        raise InputError(f"{where} does not decompress ({type(err).__name__}: {err}); the file is corrupt") from None
    if len(out) != ci.uncompressed_size:
        raise InputError(f"{where} holds {len(out)} bytes, its index says {ci.uncompressed_size}; the file is corrupt")
    if crc and zlib.crc32(out) != crc:
        raise InputError(f"{where} fails its CRC check (a changed byte); the file is corrupt: copy or convert it again")
    return np.frombuffer(out, dtype=np.uint8)


class ChunkBuffer:
    """One reusable decompression buffer: `view(size)` is its first `size` bytes (a new, larger one when it is
    smaller: views of the old stay valid)."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def view(self, size: int) -> memoryview:
        if len(self._buf) < size:
            self._buf = bytearray(size + size // 8)
        return memoryview(self._buf)[:size]


def _zstd_into(data: bytes, into: ChunkBuffer, size: int) -> memoryview:
    """zstd frame(s) `data` decompressed into the reused buffer: the bytes it holds, `size` at most (fewer when
    the data is short, for the caller's size check); ValueError when it holds more."""
    import zstandard

    view = into.view(size)
    done = 0
    with zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True) as reader:
        while done < size:
            got = reader.readinto(view[done:])
            if not got:
                break
            done += got
        if done == size and reader.read(1):
            raise ValueError(f"the chunk holds more than the {size} bytes its index says")
    return view[:done]


@dataclass(frozen=True)
class MessageBatch:
    """Messages of the wanted topics in log-time order (ties in file order), as offsets into `buf`: valid until
    the iterator moves on (the buffer is reused)."""

    buf: np.ndarray  # uint8, decompressed records
    topics: tuple[str, ...]  # the wanted topics present, in the order `topic` indexes
    topic: np.ndarray  # (n,) int64 index into `topics`
    off: np.ndarray  # (n,) int64 payload offset in buf
    length: np.ndarray  # (n,) int64 payload bytes
    log_t_ns: np.ndarray  # (n,) int64

    def __len__(self) -> int:
        return len(self.off)


def iter_message_batches(path: str | os.PathLike[str], topics: Iterable[str], summary=None) -> Iterator[MessageBatch]:
    """The messages of `topics` in an MCAP, batch by batch in log-time order: one batch per chunk that holds any
    of them (the chunk indexes say which; the others are never read), chunks whose time ranges overlap read
    together so the order holds across them; a file without chunk indexes in batches of mcap's reader. Chunks are
    CRC-checked; InputError naming the file on a damaged or unreadable one. `summary`: the file's mcap Summary when
    the caller has it (parsing it again costs ~0.1 s on a large file), else read here."""
    from mcap.reader import make_reader

    p = check_input(path)
    want = {norm_topic(t) for t in topics}
    try:
        with open(p, "rb") as raw, _MappedFile(raw) as fh:
            summary = make_reader(raw).get_summary() if summary is None else summary
            if summary is None:
                raise InputError(f"{p}: MCAP without a summary section (truncated?); is it complete?")
            chans = {cid: norm_topic(c.topic) for cid, c in summary.channels.items() if norm_topic(c.topic) in want}
            names = tuple(sorted(set(chans.values())))
            index = {t: i for i, t in enumerate(names)}
            if not summary.chunk_indexes:
                topics = sorted({summary.channels[cid].topic for cid in chans})
                yield from _stream_batches(raw, topics, names)
                return
            cis = [ci for ci in summary.chunk_indexes if any(cid in ci.message_index_offsets for cid in chans)]
            cis.sort(key=lambda c: (c.message_start_time, c.chunk_start_offset))
            into = ChunkBuffer()
            for group in _overlapping(cis):
                yield _batch(fh, group, chans, names, index, p, into)
    except GeneratorExit:  # closed early (first: at interpreter exit the module's names may be gone)
        raise
    except Exception as err:
        raise _read_failure(p, err) from None


class _MappedFile:
    """A file read through a memory map: `read` gives views of the mapped bytes (no copy), for the compressed
    chunks and the message indexes; the map closes with the last view gone (or when collected)."""

    def __init__(self, fh) -> None:
        import mmap

        size = os.fstat(fh.fileno()).st_size
        self._map = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else None
        self._view = memoryview(self._map) if self._map is not None else memoryview(b"")
        self._pos = 0

    def seek(self, pos: int) -> None:
        self._pos = pos

    def read(self, n: int) -> memoryview:
        out = self._view[self._pos : self._pos + n]
        self._pos += len(out)
        return out

    def __enter__(self) -> _MappedFile:
        return self

    def __exit__(self, *exc) -> None:
        self._view.release()
        if self._map is not None:
            try:  # (no contextlib here: this may run at interpreter exit, when a generator is collected)
                self._map.close()
            except BufferError:  # a view still held (an exception's frame): closed when collected
                pass


def _overlapping(cis: list) -> Iterator[list]:
    """Runs of chunks (sorted by start time) whose log-time ranges overlap, one run at a time."""
    group: list = []
    end = -1
    for ci in cis:
        if group and ci.message_start_time > end:
            yield group
            group = []
        group.append(ci)
        end = max(end, ci.message_end_time)
    if group:
        yield group


def _batch(fh, group: list, chans: dict, names: tuple, index: dict, path: Path, into: ChunkBuffer) -> MessageBatch:
    """The wanted messages of a run of chunks, sorted by log time (stable: ties in file order)."""
    group = sorted(group, key=lambda c: c.chunk_start_offset)  # file order for the ties
    parts, base = [], 0
    offs, lens, logs, tops = [], [], [], []
    for ci in group:
        chunk = _read_chunk(fh, ci, path, into if len(group) == 1 else None)
        parts.append(chunk)
        for cid in sorted(c for c in chans if c in ci.message_index_offsets):
            found = _chunk_messages(fh, ci, cid, chunk)
            if found is not None:
                offs.append(found[0] + base)
                lens.append(found[1])
                logs.append(found[2])
                tops.append(np.full(len(found[0]), index[chans[cid]], np.int64))
        base += len(chunk)
    chunk = parts[0] if len(parts) == 1 else np.concatenate(parts)
    if not offs:
        e = np.zeros(0, np.int64)
        return MessageBatch(chunk, names, e, e, e, e)
    off, length, log_t, topic = (np.concatenate(a) for a in (offs, lens, logs, tops))
    if np.any(off + length > len(chunk)) or np.any(length < 0):
        raise InputError(f"{path}: a message runs past the end of its chunk (truncated or corrupt file)")
    order = np.lexsort((off, log_t))  # log time, then file order
    return MessageBatch(chunk, names, topic[order], off[order], length[order], log_t[order])


def _stream_batches(
    fh, topics: list[str], names: tuple, validate_crcs: bool = False, batch_bytes: int = 1 << 26
) -> Iterator[MessageBatch]:
    """No chunk index: mcap's reader in log-time order, the messages of `topics` (channel topics as written)
    joined into batches of about `batch_bytes`, `topic` indexing `names` (the normalized topics)."""
    from mcap.reader import make_reader

    index = {t: i for i, t in enumerate(names)}
    fh.seek(0)
    blobs: list[bytes] = []
    tops: list[int] = []
    logs: list[int] = []
    size = 0

    def flush() -> MessageBatch:
        lens = np.fromiter((len(b) for b in blobs), np.int64, len(blobs))
        buf = np.frombuffer(b"".join(blobs), np.uint8)
        return MessageBatch(buf, names, np.asarray(tops, np.int64), starts_of(lens), lens, np.asarray(logs, np.int64))

    reader = make_reader(fh, validate_crcs=validate_crcs)
    for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
        blobs.append(message.data)
        tops.append(index[norm_topic(channel.topic)])
        logs.append(message.log_time)
        size += len(message.data)
        if size >= batch_bytes:
            yield flush()
            blobs, tops, logs, size = [], [], [], 0
    if blobs:
        yield flush()


def _mcap_error(path: Path, err: BaseException) -> InputError:
    return InputError(f"{path}: cannot read as MCAP ({type(err).__name__}: {err})")


def _read_failure(path: Path, err: Exception) -> Exception:
    """A low-level failure while reading an MCAP (mcap's own errors included) as an InputError naming the file;
    an InputError or any other exception as it is."""
    from mcap.exceptions import McapError

    low_level = (OSError, ValueError, KeyError, EOFError, AssertionError, struct.error, McapError)
    return _mcap_error(path, err) if isinstance(err, low_level) and not isinstance(err, InputError) else err


@contextlib.contextmanager
def open_topics(path: str | os.PathLike[str]) -> Iterator[TopicSource]:
    """The topics of a .bag or .mcap file, open for reading (InputError if missing, unreadable or another kind)."""
    p = check_input(path)
    src: TopicSource = _BagSource(p) if p.suffix.lower() == ".bag" else _McapSource(p)
    try:
        yield src
    finally:
        src.close()


def pose_columns(td: TopicArrays) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Header stamps, positions (n, 3), quaternions (n, 4) xyzw and pose covariances (n, 6, 6) or None of a
    pose topic (POSE_TYPES)."""
    pose = td.fields["pose"]
    cov = td.fields["pose_cov"].reshape(-1, 6, 6) if "pose_cov" in td.fields else None
    return td.stamp_ns, np.ascontiguousarray(pose[:, :3]), np.ascontiguousarray(pose[:, 3:7]), cov
