"""Generic ROS 1 bags -> one MCAP transcoder: topics renamed, clocks shifted, frames changed as the caller rules.

The Python equivalent of `mcap convert`, built for speed with bounded memory; which bags, which topics under
which names, which clock offset and whether to change frames is decided by the caller (the Ford policy lives
in toolkit.ford.convert) and handed over as one `BagRules` per bag. Bags are read one chunk at a time
(toolkit.io.bag1); the messages of a connection that share a byte layout (same length, same string lengths
and sequence counts, checked per message) are converted together as rows of a numpy byte matrix: ROS 1 ->
CDR is a handful of column copies (toolkit.ros.transcode: layouts from the typestore), header stamps are
shifted column-wise, frame changes are vectorized (toolkit.io.frames), and whole zstd chunks are built with
numpy (McapWriter.write_batch). Large messages (images, scans) go through rosbags' ros1_to_cdr one at a time.
Output chunks are time-ordered across bags by a watermark merge over the bags' chunks sorted by (shifted)
start time.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from toolkit.errors import InputError
from toolkit.io import frames as fr
from toolkit.io.bag1 import Bag1, BagConnection, ChunkMessages
from toolkit.io.mcap_writer import copy_segments
from toolkit.ros.transcode import Ros1ToCdr, ros1_to_cdr_plan
from toolkit.ros.typestores import new_ros1_typestore, new_ros2_typestore

BIG_MESSAGE_BYTES = 256 * 1024  # larger payloads are converted one at a time (a byte matrix would not pay)
MAX_LAYOUTS_PER_CONNECTION = 1024
# converted messages held back for time ordering are written anyway past this size (bags whose chunks overlap
# heavily in time): memory stays bounded, and MCAP readers order overlapping chunks themselves
MAX_PENDING_BYTES = 256 * 1024 * 1024


@dataclass(frozen=True)
class BagRules:
    """How one input bag is transcoded: which connections under which output topics, the clock shift, frames.

    offset_ns: subtracted from log times, and (CDR output) from header stamps; None: times as recorded.
    convert_frames: change NED/FRD fields to ENU/FLU (toolkit.io.frames rules) in CDR output.
    derived: connection id -> (output topic, Derivation): messages computed from the connection's (a
    connection may be both copied, via `wanted`, and derived from). statics: messages written once.
    """

    path: Path
    bag: Bag1
    wanted: dict[int, str]  # connection id -> output topic
    offset_ns: int | None = None
    convert_frames: bool = False
    derived: dict[int, tuple[str, Derivation]] = field(default_factory=dict)
    statics: list[StaticMessage] = field(default_factory=list)


class Derivation(Protocol):
    """Computes output messages (of `msgtype`, in the output encoding, stamps final) from a connection's ROS 1
    payloads buf[off[i] : off[i] + length[i]]; returns (payloads back to back, their sizes)."""

    msgtype: str

    def __call__(self, buf: np.ndarray, off: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class StaticMessage:
    """One message the caller adds to the output (e.g. /tf_static), payload already in the output encoding."""

    topic: str
    msgtype: str
    log_time_ns: int
    payload: bytes


# --------------------------------------------------------------------------------------------- typestores


def new_stores() -> tuple[Any, Any]:
    """New ROS 1 (noetic + TFMessage) and ROS 2 (humble) typestores, private to one conversion (the bags' own
    definitions of other types are registered into them)."""
    return new_ros1_typestore(extras=False), new_ros2_typestore(extras=False)


def _register_connection_types(s1: Any, s2: Any, conn: BagConnection, path: Path) -> None:
    """Make the bag's own definitions of types unknown to the stores available (custom messages)."""
    from rosbags.typesys import get_types_from_msg

    if conn.msgtype in s1.fielddefs and conn.msgtype in s2.fielddefs:
        return
    try:
        types = get_types_from_msg(conn.msgdef, conn.msgtype)
    except Exception as err:  # rosbags raises its own TypesysError and parser errors
        raise InputError(f"{path}: cannot parse the definition of {conn.msgtype} on {conn.topic}: {err}") from None
    for store in (s1, s2):
        new = {k: v for k, v in types.items() if k not in store.fielddefs}
        if new:
            store.register(new)


# --------------------------------------------------------------------------------------------- byte layouts


def gather_rows(buf: np.ndarray, offsets: np.ndarray, width: int) -> np.ndarray:
    """(n, width) matrix of the byte runs buf[offsets[i]:+width]."""
    n = len(offsets)
    out = np.empty(n * width, dtype=np.uint8)
    copy_segments(out, np.arange(n, dtype=np.int64) * width, buf, offsets, np.full(n, width, dtype=np.int64))
    return out.reshape(n, width)


def f64_columns(mat: np.ndarray, out_off: int, count: int) -> np.ndarray:
    """An (n, count) float64 view into byte matrix columns starting at `out_off` (writable)."""
    return mat[:, out_off : out_off + 8 * count].view("<f8")


def _resolve(layout: Ros1ToCdr, path: str, count: int) -> int | None:
    """CDR offset of `count` contiguous float64 at `path` (a vector/quaternion/array field), or None."""
    f = layout.fields.get(path)
    if f is None:
        f = layout.fields.get(path + ".x")
    if f is None:
        return None
    if path + ".x" in layout.fields:
        names = ["x", "y", "z", "w"][:count]
        offs = [layout.fields[f"{path}.{c}"][1] for c in names]
        if offs != [offs[0] + 8 * k for k in range(count)]:
            raise AssertionError(f"{path} is not contiguous")
    elif f[3] != count:
        return None
    return f[1]


# --------------------------------------------------------------------------------------------- per connection


@dataclass
class _ConnPlan:
    """How one input connection is converted."""

    conn: BagConnection
    channel: int
    out_topic: str
    ros2: bool
    offset_ns: int | None  # host - GPS, when clock-synced
    frame_rules: list[tuple[str, str]]
    layouts: dict[int, list[Ros1ToCdr]] = field(default_factory=dict)
    n_layouts: int = 0
    header_first: bool = False


@dataclass
class _Batch:
    """Converted messages ready to write: GPS/log times, channels and payloads in `pool`."""

    t_ns: np.ndarray
    channel: np.ndarray
    pool: np.ndarray
    off: np.ndarray
    length: np.ndarray


def _shift_stamps(mat: np.ndarray, layout: Ros1ToCdr, offset_ns: int, what: str) -> None:
    for _, o in layout.stamps:
        sec = mat[:, o : o + 4].view("<i4")
        nsec = mat[:, o + 4 : o + 8].view("<u4")
        t = sec[:, 0].astype(np.int64) * 1_000_000_000 + nsec[:, 0].astype(np.int64) - offset_ns
        if t.size and t.min() < 0:
            raise InputError(f"{what}: a header stamp falls before time zero on the GPS timeline; wrong /gps_time?")
        sec[:, 0] = t // 1_000_000_000
        nsec[:, 0] = t % 1_000_000_000


def _convert_frames(mat: np.ndarray, rows: np.ndarray, layout: Ros1ToCdr, rules: list[tuple[str, str]]) -> None:
    world = None
    for pattern, kind in rules:
        count = fr.KIND_SIZE[kind]
        paths = [pattern]
        if "{k}" in pattern:
            paths = []
            k = 0
            while (off := _resolve(layout, pattern.replace("{k}", str(k)), count)) is not None or k == 0:
                if off is None:
                    break
                paths.append(pattern.replace("{k}", str(k)))
                k += 1
        for path in paths:
            off = _resolve(layout, path, count)
            if off is None:
                continue
            if kind == fr.VECTOR_BY_FRAME and world is None:
                world = _world_rows(rows, layout)
            cols = f64_columns(mat, off, count)
            cols[:] = fr.convert_field(kind, cols, world if world is not None else False)


def _world_rows(rows: np.ndarray, layout: Ros1ToCdr) -> np.ndarray:
    s = layout.strings.get("header.frame_id")
    if s is None:
        return np.zeros(len(rows), dtype=bool)
    off, n = s
    ids, inv = np.unique(rows[:, off : off + n], axis=0, return_inverse=True)
    flags = np.array([fr.is_world_frame(bytes(r).decode("utf-8", "replace")) for r in ids], dtype=bool)
    return flags[inv.ravel()]


class _Converter:
    """Turns chunks of one bag into batches of output messages."""

    def __init__(
        self, path: Path, plans: dict[int, _ConnPlan], store1: Any, store2: Any,
        derived: dict[int, tuple[int, Derivation]] | None = None,
    ) -> None:  # fmt: skip
        self.path = path
        self.plans = plans
        self.derived = derived or {}
        self.store1 = store1  # ROS 1 definitions (Header with seq): to walk the ROS 1 bytes
        self.store2 = store2  # ROS 2 definitions: rosbags' ros1_to_cdr expects the destination store
        self.offset_ns = next((p.offset_ns for p in plans.values() if p.offset_ns is not None), None)
        maxc = max([*plans, *self.derived]) + 1 if (plans or self.derived) else 1
        self.chan_of = np.zeros(maxc, dtype=np.int64)
        for cid, p in plans.items():
            self.chan_of[cid] = p.channel

    def convert_derived(self, cm: ChunkMessages) -> list[_Batch]:
        """The messages derived from this chunk's messages (BagRules.derived)."""
        out = []
        t = cm.t_ns if self.offset_ns is None else cm.t_ns - self.offset_ns
        for cid, (channel, fn) in self.derived.items():
            idx = np.flatnonzero(cm.conn == cid)
            if not idx.size:
                continue
            pool, sizes = fn(cm.buf, cm.data_off[idx], cm.data_len[idx])
            off = np.zeros(len(sizes), dtype=np.int64)
            np.cumsum(sizes[:-1], out=off[1:])
            out.append(_Batch(t[idx], np.full(len(idx), channel, np.int64), pool, off, sizes))
        return out

    def convert(self, cm: ChunkMessages) -> _Batch:
        if self.derived:
            keep = np.isin(cm.conn, np.fromiter(self.plans, dtype=np.int64, count=len(self.plans)))
            if not keep.all():
                cm = ChunkMessages(cm.buf, cm.conn[keep], cm.t_ns[keep], cm.data_off[keep], cm.data_len[keep])
        t = cm.t_ns if self.offset_ns is None else cm.t_ns - self.offset_ns
        if t.size and t.min() < 0:
            raise InputError(f"{self.path}: a message falls before time zero on the GPS timeline; wrong /gps_time?")
        chan = self.chan_of[cm.conn]
        if not any(p.ros2 for p in self.plans.values()):
            return _Batch(t, chan, cm.buf, cm.data_off, cm.data_len)
        n = len(cm)
        off = np.zeros(n, dtype=np.int64)
        length = np.zeros(n, dtype=np.int64)
        pieces: list[np.ndarray] = []
        base = 0
        for cid in np.unique(cm.conn):
            plan = self.plans[int(cid)]
            idx = np.flatnonzero(cm.conn == cid)
            lens = cm.data_len[idx]
            for L in np.unique(lens):
                sub = idx[lens == L]
                for rows_idx, blob, width in self._convert_group(plan, cm, sub, int(L)):
                    pieces.append(blob)
                    if width is None:  # variable sizes: blob is (payloads concatenated), rows_idx carries sizes
                        sizes = rows_idx[1]
                        starts = np.zeros(len(sizes), dtype=np.int64)
                        np.cumsum(sizes[:-1], out=starts[1:])
                        off[rows_idx[0]] = base + starts
                        length[rows_idx[0]] = sizes
                    else:
                        off[rows_idx] = base + np.arange(len(rows_idx), dtype=np.int64) * width
                        length[rows_idx] = width
                    base += blob.size
        pool = np.concatenate(pieces) if pieces else np.zeros(0, np.uint8)
        return _Batch(t, chan, pool, off, length)

    def _convert_group(self, plan: _ConnPlan, cm: ChunkMessages, sub: np.ndarray, L: int):
        """Yield (rows, bytes, width) for messages `sub` (all of payload length L) of one connection."""
        if not plan.ros2:  # copied through byte for byte
            yield sub, gather_rows(cm.buf, cm.data_off[sub], L).ravel(), L
            return
        if L > BIG_MESSAGE_BYTES:
            yield self._one_by_one(plan, cm, sub)
            return
        rows = gather_rows(cm.buf, cm.data_off[sub], L)
        remaining = np.arange(len(sub))
        cache = plan.layouts.setdefault(L, [])
        for layout in cache:
            if not remaining.size:
                break
            m = layout.matches(rows[remaining])
            if m.any():
                yield sub[remaining[m]], self._encode(plan, layout, rows[remaining[m]]), layout.out_len
                remaining = remaining[~m]
        while remaining.size:
            if plan.n_layouts >= MAX_LAYOUTS_PER_CONNECTION and not plan.frame_rules:
                yield self._one_by_one(plan, cm, sub[remaining])
                return
            try:
                layout = ros1_to_cdr_plan(self.store1, plan.conn.msgtype, rows[remaining[0]].tobytes())
            except InputError as err:
                raise InputError(f"{self.path}: {plan.conn.topic}: {err}; the bag may be corrupt") from None
            if plan.n_layouts < MAX_LAYOUTS_PER_CONNECTION:
                cache.append(layout)
                plan.n_layouts += 1
            m = layout.matches(rows[remaining])
            m[0] = True
            yield sub[remaining[m]], self._encode(plan, layout, rows[remaining[m]]), layout.out_len
            remaining = remaining[~m]

    def _encode(self, plan: _ConnPlan, layout: Ros1ToCdr, rows: np.ndarray) -> np.ndarray:
        mat = layout.encode(rows)
        if plan.offset_ns is not None:
            _shift_stamps(mat, layout, plan.offset_ns, f"{self.path} {plan.conn.topic}")
        if plan.frame_rules:
            _convert_frames(mat, rows, layout, plan.frame_rules)
        return mat.ravel()

    def _one_by_one(self, plan: _ConnPlan, cm: ChunkMessages, sub: np.ndarray):
        """rosbags' ros1_to_cdr per message (big payloads); a leading header stamp is shifted in place."""
        blobs = []
        for i in sub:
            try:
                data = bytearray(self.store2.ros1_to_cdr(cm.payload(int(i)), plan.conn.msgtype))
            except Exception as err:  # rosbags' SerdeError, struct/index errors on corrupt bytes
                raise InputError(
                    f"{self.path}: {plan.conn.topic}: a message does not match its definition "
                    f"({type(err).__name__}: {err}); the bag may be corrupt"
                ) from None
            if plan.offset_ns is not None and plan.header_first:
                sec, nsec = struct.unpack_from("<iI", data, 4)
                t = sec * 1_000_000_000 + nsec - plan.offset_ns
                if t < 0:
                    raise InputError(f"{self.path} {plan.conn.topic}: a header stamp falls before time zero")
                struct.pack_into("<iI", data, 4, t // 1_000_000_000, t % 1_000_000_000)
            blobs.append(np.frombuffer(bytes(data), dtype=np.uint8))
        sizes = np.array([b.size for b in blobs], dtype=np.int64)
        return (sub, sizes), np.concatenate(blobs), None


# --------------------------------------------------------------------------------------------- the conversion


def _compact(b: _Batch, keep: np.ndarray) -> _Batch:
    """The kept messages of a batch with their payloads gathered into a fresh, tight pool."""
    off, length = b.off[keep], b.length[keep]
    total = int(length.sum())
    starts = np.zeros(len(length), dtype=np.int64)
    np.cumsum(length[:-1], out=starts[1:])
    pool = np.empty(total, dtype=np.uint8)
    copy_segments(pool, starts, b.pool, off, length)
    return _Batch(b.t_ns[keep], b.channel[keep], pool, starts, length)


class _Merger:
    """Holds converted batches until a watermark says no earlier message can still come, then writes them."""

    def __init__(self, writer: Any, n_channels: int) -> None:
        self.writer = writer
        self.pending: list[_Batch] = []
        self.counts = np.zeros(max(n_channels, 1) + 1, dtype=np.int64)

    def add(self, b: _Batch) -> None:
        if len(b.t_ns):
            self.pending.append(b)

    def emit(self, watermark_ns: int | None) -> None:
        if not self.pending:
            return
        bs = self.pending
        if sum(b.pool.size for b in bs) > MAX_PENDING_BYTES:
            watermark_ns = None
        t = np.concatenate([b.t_ns for b in bs])
        sel = np.ones(len(t), bool) if watermark_ns is None else t < watermark_ns
        if not sel.any():
            return
        if len(bs) == 1:
            pool, off = bs[0].pool, bs[0].off
        else:
            bases = np.cumsum([0] + [b.pool.size for b in bs[:-1]])
            pool = np.concatenate([b.pool for b in bs])
            off = np.concatenate([b.off + base for b, base in zip(bs, bases, strict=True)])
        ch = np.concatenate([b.channel for b in bs])
        length = np.concatenate([b.length for b in bs])
        idx = np.flatnonzero(sel)
        order = idx[np.argsort(t[idx], kind="stable")]
        self.writer.write_batch(ch[order], t[order], pool, off[order], length[order])
        self.counts += np.bincount(ch[order], minlength=len(self.counts))[: len(self.counts)]
        rest = np.flatnonzero(~sel)
        merged = _Batch(t, ch, pool, off, length)
        self.pending = [_compact(merged, rest)] if rest.size else []


def _schema_text(s1: Any, s2: Any, conn: BagConnection, path: Path, ros2: bool) -> str:
    if not ros2:
        return conn.msgdef
    if conn.msgtype in s1.fielddefs:
        _, md5 = s1.generate_msgdef(conn.msgtype, ros_version=1)
        if md5 != conn.md5sum:
            raise InputError(
                f"{path}: {conn.topic} carries {conn.msgtype} with md5 {conn.md5sum}, not the standard definition "
                f"({md5}); convert with --encoding ros1 to copy it losslessly"
            )
    if not _same_shape(s1, s2, conn.msgtype):
        raise InputError(
            f"{path}: {conn.topic}: {conn.msgtype} has other fields in ROS 2 than in ROS 1 (no lossless CDR form)"
        )
    return s2.generate_msgdef(conn.msgtype, ros_version=2)[0]


def _same_shape(s1: Any, s2: Any, typename: str) -> bool:
    """Whether a type has the same field structure in the ROS 1 and ROS 2 stores (names aside, Header seq aside)."""

    def shape(store: Any, t: str, depth: int = 0) -> tuple:
        if depth > 32:
            raise InputError(f"{t}: message definitions nest too deeply")
        out = []
        for name, (kind, desc) in store.fielddefs[t][1]:
            if t == "std_msgs/msg/Header" and name == "seq":
                continue
            out.append(node(store, kind, desc, depth))
        return tuple(out)

    def node(store: Any, kind: int, desc: Any, depth: int) -> tuple:
        if kind == 1:
            return ("base", desc[0])
        if kind == 2:
            return ("name", shape(store, desc, depth + 1))
        sub, n = desc
        return ("array" if kind == 3 else "seq", n if kind == 3 else 0, node(store, sub[0], sub[1], depth + 1))

    try:
        return shape(s1, typename) == shape(s2, typename)
    except KeyError:
        return False


def transcode(
    bags: list[BagRules],
    writer: Any,
    stores: tuple[Any, Any],
    ros2: bool,
    warnings: list[str],
    metadata: Callable[[Any], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, int]]:
    """Transcode the bags into an open McapWriter (batched); returns each bag's message count per output topic.

    stores: (ROS 1, ROS 2) typestores from new_stores(); ros2: CDR output (else the ROS 1 bytes are copied);
    metadata(writer) is called once the channels exist, before any message is written."""
    store1, store2 = stores
    converters, per_bag_channels = _open_channels(writer, bags, store1, store2, ros2, warnings)
    if metadata is not None:
        metadata(writer)
    n_channels = max([0, *per_bag_max(per_bag_channels)])
    merger = _Merger(writer, n_channels)
    for bi, rules in enumerate(bags):
        for st in rules.statics:
            ch = per_bag_channels[bi][st.topic]
            pool = np.frombuffer(st.payload, dtype=np.uint8)
            merger.add(_Batch(np.array([st.log_time_ns], np.int64), np.array([ch], np.int64), pool,
                              np.zeros(1, np.int64), np.array([pool.size], np.int64)))  # fmt: skip
    work = []
    for bi, rules in enumerate(bags):
        shift = rules.offset_ns or 0
        ids = set(rules.wanted) | set(rules.derived)
        for info in rules.bag.chunks:
            if any(c in ids for c in info.counts):
                work.append((info.start_ns - shift, bi, info))
    work.sort(key=lambda x: (x[0], x[1], x[2].pos))
    total = sum(info.message_count for _, _, info in work)  # progress in messages read
    done = 0
    for k, (_, bi, info) in enumerate(work):
        rules = bags[bi]
        cm = rules.bag.read_chunk(info, set(rules.wanted) | set(rules.derived))
        merger.add(converters[bi].convert(cm))
        for b in converters[bi].convert_derived(cm):
            merger.add(b)
        merger.emit(work[k + 1][0] if k + 1 < len(work) else None)
        done += info.message_count
        if progress is not None:
            progress(min(done, total), total)
    merger.emit(None)
    counts = merger.counts
    return [{topic: int(counts[ch]) for topic, ch in chans.items()} for chans in per_bag_channels]


def per_bag_max(per_bag: list[dict[str, int]]) -> list[int]:
    """The largest channel id of each bag's channels."""
    return [max(ch.values()) for ch in per_bag if ch]


def _open_channels(w: Any, plans: list[BagRules], s1: Any, s2: Any, ros2: bool, warnings: list[str]):
    converters = []
    per_bag: list[dict[str, int]] = []
    for plan in plans:
        cplans: dict[int, _ConnPlan] = {}
        chans: dict[str, int] = {}
        for c in plan.bag.connections:
            if c.id not in plan.wanted:
                continue
            conn_ros2 = ros2
            text = c.msgdef
            if ros2:
                try:
                    _register_connection_types(s1, s2, c, plan.path)
                    text = _schema_text(s1, s2, c, plan.path, ros2)
                except InputError as err:
                    conn_ros2 = False
                    warnings.append(f"{err}; {c.topic} is copied through as ROS 1 bytes (ros1msg) instead")
            meta = {"source_bag": plan.path.name, "source_topic": c.topic}
            if not conn_ros2:
                meta["md5sum"] = c.md5sum
                if c.callerid:
                    meta["callerid"] = c.callerid
            profile = "ros2" if conn_ros2 else "ros1"
            cid = w.channel_id(plan.wanted[c.id], c.msgtype, msgdef=text, metadata=meta, profile=profile)
            chans[plan.wanted[c.id]] = cid
            fdefs = s1.fielddefs.get(c.msgtype, ([], []))[1] if conn_ros2 else []
            first = fdefs[0] if fdefs else None
            cplans[c.id] = _ConnPlan(
                conn=c,
                channel=cid,
                out_topic=plan.wanted[c.id],
                ros2=conn_ros2,
                offset_ns=plan.offset_ns if conn_ros2 else None,
                frame_rules=fr.rules_for(c.msgtype) if (plan.convert_frames and conn_ros2) else [],
                header_first=bool(first and first[1] == (2, "std_msgs/msg/Header")),
            )
        derived: dict[int, tuple[int, Derivation]] = {}
        for cid, (topic, fn) in plan.derived.items():
            c = next(c for c in plan.bag.connections if c.id == cid)
            store = s2 if ros2 else s1
            text, md5 = store.generate_msgdef(fn.msgtype, ros_version=2 if ros2 else 1)
            meta = {"source_bag": plan.path.name, "source_topic": c.topic, "derived_from": c.msgtype}
            if not ros2:
                meta["md5sum"] = md5
            chans[topic] = w.channel_id(
                topic, fn.msgtype, msgdef=text, metadata=meta, profile="ros2" if ros2 else "ros1"
            )
            derived[cid] = (chans[topic], fn)
        for st in plan.statics:
            store = s2 if ros2 else s1
            text, md5 = store.generate_msgdef(st.msgtype, ros_version=2 if ros2 else 1)
            meta = {"source_bag": plan.path.name} if ros2 else {"source_bag": plan.path.name, "md5sum": md5}
            chans[st.topic] = w.channel_id(st.topic, st.msgtype, msgdef=text, metadata=meta,
                                           profile="ros2" if ros2 else "ros1")  # fmt: skip
        conv = _Converter(plan.path, cplans, s1, s2, derived)
        # log times are synced even when payloads are copied byte for byte (ros1)
        conv.offset_ns = plan.offset_ns
        converters.append(conv)
        per_bag.append(chans)
    return converters, per_bag
