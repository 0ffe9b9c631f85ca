"""MCAP output with ROS 2 (cdr + ros2msg) or ROS 1 (ros1msg) channels, zstd chunks, written atomically."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Any

import numba
import numpy as np

from toolkit.errors import InputError, write_error
from toolkit.io.atomic import atomic_output
from toolkit.io.opcodes import McapOp
from toolkit.ros.columns import starts_of
from toolkit.ros.memcpy import memcpy


class McapWriter:
    """Write messages to an MCAP file: `with McapWriter(path) as w: w.write(topic, msgtype, t_ns, msg)`.

    The file appears under `path` only when the block finishes without an exception. ROS 2 messages
    are serialized with rosbags' typestore; the write_* methods of batched mode take serialized bytes.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        force: bool = True,
        profile: str = "ros2",
        chunk_size: int = 4 * 1024 * 1024,
        typestore: Any = None,
        batched: bool = False,
        checksum_in_caller: bool = False,
        name: str | os.PathLike[str] | None = None,
    ) -> None:
        if profile not in ("ros1", "ros2"):
            raise InputError(f"unknown MCAP profile {profile!r}; use ros1 or ros2")
        self.path = Path(path)
        self.name = Path(name) if name is not None else self.path  # named in messages (`path` may be a temp)
        self.force = force
        self.profile = profile
        self.chunk_size = chunk_size
        self._typestore = typestore
        # batched: schemas/channels/metadata go straight to the data section and messages arrive through
        # `write_batch`, which builds whole zstd chunks with numpy (BatchChunker below)
        self.batched = batched
        # batched: compute a chunk's CRC in the thread that waits for its compression (when that thread has
        # nothing else to do meanwhile, e.g. one batch written at the end) instead of after it in the worker
        self.checksum_in_caller = checksum_in_caller
        self._batch = None
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._ctx = None
        self._file = None
        self._writer = None

    @property
    def typestore(self):
        if self._typestore is None:
            from toolkit.ros.typestores import ros1_typestore, ros2_typestore

            self._typestore = ros2_typestore() if self.profile == "ros2" else ros1_typestore()
        return self._typestore

    def __enter__(self) -> McapWriter:
        from mcap.writer import CompressionType, Writer

        self._ctx = atomic_output(self.path, force=self.force)
        tmp = self._ctx.__enter__()
        try:
            self._file = open(tmp, "wb")
            self._writer = Writer(
                self._file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD, use_chunking=not self.batched
            )
            self._writer.start(profile=self.profile, library="toolkit")
        except BaseException as err:
            if self._file is not None:
                self._file.close()
            self._ctx.__exit__(type(err), err, err.__traceback__)
            raise
        if self.batched:
            self._batch = BatchChunker(self._writer, self.chunk_size, checksum_in_caller=self.checksum_in_caller)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # the file is published only when the block, the last chunks, the summary and the close all succeeded;
        # any failure on the way (a full disk) hands that exception to the atomic context, which discards it
        try:
            try:
                if exc_type is None:
                    if self._batch is not None:
                        self._batch.close()
                    self._writer.finish()
            finally:
                if self._batch is not None:
                    self._batch.shutdown()
                self._file.close()
        except BaseException as err:
            self._ctx.__exit__(type(err), err, err.__traceback__)
            if isinstance(err, OSError) and exc_type is None:
                raise write_error(err, self.name) from err
            raise
        self._ctx.__exit__(exc_type, exc, tb)
        if isinstance(exc, OSError) and exc.errno is not None:  # a write in the block failed (a full disk)
            raise write_error(exc, self.name) from exc

    def schema_id(self, msgtype: str, msgdef: str | None = None, profile: str | None = None) -> int:
        """Register (once) the schema of `msgtype` (rosbags name, e.g. `nav_msgs/msg/Odometry`).

        `profile` ("ros1"/"ros2", default the file's) lets one channel keep another encoding, e.g. ROS 1
        bytes copied through into a ROS 2 file when a type cannot be converted.
        """
        profile = profile or self.profile
        key = msgtype if profile == self.profile else f"{profile}:{msgtype}"
        sid = self._schemas.get(key)
        if sid is None:
            if msgdef is None:
                msgdef = self.typestore.generate_msgdef(msgtype, ros_version=2 if profile == "ros2" else 1)[0]
            encoding = "ros2msg" if profile == "ros2" else "ros1msg"
            name = msgtype.replace("/msg/", "/") if profile == "ros1" else msgtype
            sid = self._writer.register_schema(name=name, encoding=encoding, data=msgdef.encode())
            self._schemas[key] = sid
        return sid

    def channel_id(
        self,
        topic: str,
        msgtype: str,
        msgdef: str | None = None,
        metadata: dict[str, str] | None = None,
        profile: str | None = None,
    ) -> int:
        """Register (once) the channel of `topic` carrying `msgtype` (encoded per `profile`, default the file's)."""
        key = (topic, msgtype)
        cid = self._channels.get(key)
        if cid is None:
            profile = profile or self.profile
            sid = self.schema_id(msgtype, msgdef, profile)
            encoding = "cdr" if profile == "ros2" else "ros1"
            cid = self._writer.register_channel(
                topic=topic, message_encoding=encoding, schema_id=sid, metadata=metadata or {}
            )
            self._channels[key] = cid
        return cid

    def write(self, topic: str, msgtype: str, t_ns: int, msg: Any) -> None:
        """Serialize a rosbags message object and write it with log and publish time `t_ns`."""
        cid = self.channel_id(topic, msgtype)
        if self.profile == "ros2":
            data = self.typestore.serialize_cdr(msg, msgtype)
        else:
            data = self.typestore.serialize_ros1(msg, msgtype)
        self._writer.add_message(cid, log_time=int(t_ns), data=bytes(data), publish_time=int(t_ns))

    def metadata(self, name: str, values: dict[str, str]) -> None:
        """An MCAP metadata record (string to string map)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def _chunker(self, what: str) -> BatchChunker:
        if self._batch is None:
            raise RuntimeError(f"{what} needs McapWriter(..., batched=True)")
        return self._batch

    def write_batch(self, channel_ids, log_time_ns, data, offsets, lengths) -> None:
        """Many already-serialized messages at once (batched mode): numpy arrays of channel ids, log times
        (also the publish times) and offsets/lengths of each payload in the uint8 array `data`.

        Messages are appended to zstd chunks of about `chunk_size` bytes in the order given; pass them sorted
        by log time for a time-ordered file.
        """
        source = np.zeros(len(log_time_ns), np.int64)
        self._chunker("write_batch").add_gather(channel_ids, log_time_ns, [data], source, offsets, lengths)

    def write_gather(self, channel_ids, log_time_ns, pools, source, offsets, lengths) -> None:
        """Like write_batch, with message i's payload in pools[source[i]] (several arrays, nothing concatenated)."""
        self._chunker("write_gather").add_gather(channel_ids, log_time_ns, pools, source, offsets, lengths)

    def write_records(self, channel_ids, log_time_ns, records, starts) -> None:
        """Like write_batch, with the MCAP Message records already built (uint8 `records`, e.g. from
        `fixed_records`, record i starting at starts[i]); the file is the same as write_batch's."""
        self._chunker("write_records").add_records(channel_ids, log_time_ns, records, starts)

    def write_in_time_order(self, channel_ids, log_time_ns, data, offsets, lengths) -> None:
        """write_batch of messages in any order: sorted by log time (stable: ties keep the order given, e.g.
        topic after topic) and cut into batches of about `chunk_size` bytes, one chunk each."""
        t = np.asarray(log_time_ns, np.int64)
        if len(t) == 0:
            return
        order = np.argsort(t, kind="stable")
        ch, off, ln = np.asarray(channel_ids)[order], np.asarray(offsets)[order], np.asarray(lengths)[order]
        cum = np.cumsum(ln)
        cuts = np.searchsorted(
            cum, np.arange(self.chunk_size, int(cum[-1]) + self.chunk_size, self.chunk_size), side="right"
        )
        lo = 0
        for hi in [*np.unique(np.clip(cuts, 1, len(order))).tolist(), len(order)]:
            if hi > lo:
                self.write_batch(ch[lo:hi], t[order[lo:hi]], data, off[lo:hi], ln[lo:hi])
                lo = hi


# ----------------------------------------------------------------------------- batched chunks (additive)

_MSG_HEADER = np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("lt", "<u8"), ("pt", "<u8")])


@numba.njit(cache=True, nogil=True)
def _copy_segments(dst, dst_off, src, src_off, length):  # pragma: no cover - compiled
    for i in range(length.shape[0]):
        memcpy(dst, dst_off[i], src, src_off[i], length[i])


def copy_segments(dst: np.ndarray, dst_off: np.ndarray, src: np.ndarray, src_off: np.ndarray, length: np.ndarray):
    """dst[dst_off[i]:+length[i]] = src[src_off[i]:+length[i]] for every i (uint8 arrays; compiled memcpys)."""
    if len(length):
        _copy_segments(
            dst,
            np.ascontiguousarray(dst_off, dtype=np.int64),
            np.ascontiguousarray(src, dtype=np.uint8),
            np.ascontiguousarray(src_off, dtype=np.int64),
            np.ascontiguousarray(length, dtype=np.int64),
        )


@numba.njit(cache=True, nogil=True)
def _put_headers(dst, starts, ch, t, lengths):  # pragma: no cover - compiled
    """The 31-byte MCAP Message record header of message i at dst[starts[i]]: op, record length, channel,
    sequence 0, log time, publish time (= log time), little-endian."""
    for i in range(starts.shape[0]):
        o = starts[i]
        dst[o] = 5  # McapOp.MESSAGE
        v = lengths[i] + 22
        for k in range(8):
            dst[o + 1 + k] = (v >> (8 * k)) & 0xFF
        c = ch[i]
        dst[o + 9] = c & 0xFF
        dst[o + 10] = (c >> 8) & 0xFF
        for k in range(4):
            dst[o + 11 + k] = 0
        v = t[i]
        for k in range(8):
            b = (v >> (8 * k)) & 0xFF
            dst[o + 15 + k] = b
            dst[o + 23 + k] = b


def fixed_records(channel_ids, log_time_ns, widths) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """MCAP Message records of n rows of k fixed-size messages (message j of row i: channel channel_ids[j],
    widths[j] bytes, times log_time_ns[i]): (records (n, W) uint8, the k payload views (n, widths[j]) the
    caller fills in place, each record's start offset (n * k,)), laid out row after row."""
    t = np.asarray(log_time_ns, np.int64)
    n = len(t)
    hw = _MSG_HEADER.itemsize
    recs = np.empty((n, sum(hw + int(w) for w in widths)), np.uint8)
    views = []
    offsets = []
    pos = 0
    hdr = np.empty(n, dtype=_MSG_HEADER)
    for cid, w in zip(channel_ids, widths, strict=True):
        hdr["op"] = McapOp.MESSAGE
        hdr["len"] = int(w) + 22
        hdr["ch"] = cid
        hdr["seq"] = 0
        hdr["lt"] = t
        hdr["pt"] = t
        recs[:, pos : pos + hw] = hdr.view(np.uint8).reshape(n, hw)
        views.append(recs[:, pos + hw : pos + hw + int(w)])
        offsets.append(pos)
        pos += hw + int(w)
    starts = (np.arange(n, dtype=np.int64)[:, None] * recs.shape[1] + np.array(offsets, np.int64)).reshape(-1)
    return recs, views, starts


# mcap.writer.Writer's private attributes the batched path uses (mcap 1.6; tests/test_mcap_contract.py checks them):
# __stream (tell, write), __chunk_indices (list of ChunkIndex), __statistics (Statistics), __flush()
PRIVATE_WRITER_ATTRS = ("stream", "chunk_indices", "statistics", "flush")


class BatchChunker:
    """Writes numpy-built zstd chunks (with message indexes) into an unchunked mcap Writer and keeps its
    summary (chunk indexes, statistics) up to date, so the file is a normal indexed MCAP."""

    def __init__(self, writer: Any, chunk_size: int, level: int = 1, checksum_in_caller: bool = False) -> None:
        import zstandard

        for attr in PRIVATE_WRITER_ATTRS:
            if not hasattr(writer, f"_Writer__{attr}"):
                raise RuntimeError(f"this mcap version has no Writer.__{attr}; batched writing is unavailable")
        self.writer = writer
        self.chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=level)
        self._parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # starts, channels, log times
        self._size = 0
        self._buf: np.ndarray | None = None  # the chunk being filled (message records back to back)
        self._spare: np.ndarray | None = None
        self._crc_in_caller = checksum_in_caller
        self._pool = None
        self._job = None

    def add_gather(self, channel_ids, log_time_ns, pools, source, offsets, lengths) -> None:
        """Message records built straight into the chunk being filled: headers by one compiled pass, payloads
        copied from pools[source[i]][offsets[i]:+lengths[i]] (one compiled copy per pool)."""
        n = len(log_time_ns)
        if n == 0:
            return
        lengths = np.ascontiguousarray(lengths, dtype=np.int64)
        t = np.ascontiguousarray(log_time_ns, dtype=np.int64)
        ch = np.ascontiguousarray(channel_ids, dtype=np.int64)
        rec_len = lengths + _MSG_HEADER.itemsize
        starts = starts_of(rec_len) + self._size
        buf = self._room(int(rec_len.sum()))
        _put_headers(buf, starts, ch, t, lengths)
        body = starts + _MSG_HEADER.itemsize
        offsets = np.asarray(offsets, dtype=np.int64)
        if len(pools) == 1:
            copy_segments(buf, body, pools[0], offsets, lengths)
        else:
            source = np.asarray(source, dtype=np.int64)
            for k, pool in enumerate(pools):
                sel = np.flatnonzero(source == k)
                if sel.size:
                    copy_segments(buf, body[sel], pool, offsets[sel], lengths[sel])
        self._commit(starts, ch, t, int(rec_len.sum()))

    def add_records(self, channel_ids, log_time_ns, recs, starts) -> None:
        if len(log_time_ns) == 0:
            return
        recs = np.asarray(recs, np.uint8).reshape(-1)
        buf = self._room(len(recs))
        buf[self._size : self._size + len(recs)] = recs
        self._commit(np.asarray(starts, np.int64) + self._size, channel_ids, log_time_ns, len(recs))

    def _room(self, nbytes: int) -> np.ndarray:
        """The chunk buffer, with room for nbytes more (a spare buffer reused, grown when short)."""
        need = self._size + nbytes
        if self._buf is None:
            self._buf = self._spare if self._spare is not None and len(self._spare) >= need else None
            self._spare = None
            if self._buf is None:
                self._buf = np.empty(max(need, 2 * self.chunk_size, 1 << 20), np.uint8)
        elif need > len(self._buf):
            grown = np.empty(max(need, 2 * len(self._buf)), np.uint8)
            grown[: self._size] = self._buf[: self._size]
            self._buf = grown
        return self._buf

    def _commit(self, starts, channel_ids, log_time_ns, nbytes: int) -> None:
        self._parts.append((starts, np.asarray(channel_ids, np.uint16), np.asarray(log_time_ns, np.int64)))
        self._size += nbytes
        if self._size >= self.chunk_size:
            self.flush()

    def flush(self) -> None:
        """Close the chunk being filled: its compression runs in a worker thread while the caller goes on
        converting; the previous chunk is written first, so chunks stay in order."""
        if not self._parts:
            return
        if len(self._parts) == 1:
            starts, ch, t = self._parts[0]
        else:
            starts = np.concatenate([p[0] for p in self._parts])
            ch = np.concatenate([p[1] for p in self._parts])
            t = np.concatenate([p[2] for p in self._parts])
        buf, raw = self._buf, self._buf[: self._size]  # zstd and crc32 read its buffer: no bytes copy
        self._parts, self._size, self._buf = [], 0, None
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-zstd")
        # compression in the worker (it releases the GIL), the checksum too unless the caller computes it
        # while waiting (_drain)
        if self._crc_in_caller:
            future = self._pool.submit(self._zstd.compress, raw)
        else:
            future = self._pool.submit(lambda: (self._zstd.compress(raw), zlib.crc32(raw)))
        self._drain()
        self._job = (future, raw, starts, ch, t, buf)

    def close(self) -> None:
        """Write everything still buffered or being compressed."""
        self.flush()
        self._drain()
        self.shutdown()

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _drain(self) -> None:
        if self._job is not None:
            job, self._job = self._job, None
            future, raw, starts, ch, t, buf = job
            if self._crc_in_caller:
                crc = zlib.crc32(raw)
                comp = future.result()
            else:
                comp, crc = future.result()
            self._write_chunk(comp, len(raw), crc, starts, ch, t)
            self._spare = buf  # free again: the next chunk is built in it

    def _write_chunk(self, comp: bytes, raw_len: int, crc: int, starts, ch, t) -> None:
        from mcap.records import ChunkIndex

        t0, t1 = int(t.min()), int(t.max())
        body = struct.pack("<QQQI", t0, t1, raw_len, crc) + struct.pack("<I", 4) + b"zstd"
        body += struct.pack("<Q", len(comp))
        w = self.writer
        w._Writer__flush()
        stream = w._Writer__stream
        chunk_start = stream.tell()
        stream.write(struct.pack("<BQ", McapOp.CHUNK, len(body) + len(comp)))
        stream.write(body)
        stream.write(comp)
        chunk_len = stream.tell() - chunk_start
        index_start = stream.tell()
        index_offsets: dict[int, int] = {}
        st = w._Writer__statistics
        for cid in np.unique(ch):
            sel = ch == cid
            pairs = np.empty((int(sel.sum()), 2), dtype="<u8")
            pairs[:, 0] = t[sel]
            pairs[:, 1] = starts[sel]
            index_offsets[int(cid)] = stream.tell()
            stream.write(struct.pack("<BQHI", McapOp.MESSAGE_INDEX, 6 + pairs.nbytes, int(cid), pairs.nbytes))
            stream.write(pairs.tobytes())
            st.channel_message_counts[int(cid)] += len(pairs)
        w._Writer__chunk_indices.append(
            ChunkIndex(
                message_start_time=t0,
                message_end_time=t1,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_len,
                message_index_offsets=index_offsets,
                message_index_length=stream.tell() - index_start,
                compression="zstd",
                compressed_size=len(comp),
                uncompressed_size=raw_len,
            )
        )
        st.message_start_time = t0 if st.message_count == 0 else min(st.message_start_time, t0)
        st.message_end_time = max(st.message_end_time, t1)
        st.message_count += len(t)
        st.chunk_count += 1
