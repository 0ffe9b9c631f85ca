"""Generic ROS 1 bags -> one MCAP transcoder (`mcap convert`, fast, bounded memory), per the caller's `BagRules`.

The caller (the Ford policy: toolkit.ford.convert) says which topics go under which names, the clock offset
and frame changes. Messages of a connection that share a byte layout (checked per message) are converted
together as rows of a byte matrix (toolkit.ros.transcode's column copies, stamps shifted and frames changed
column-wise); large ones go through rosbags' ros1_to_cdr one at a time. Output chunks are time-ordered across
bags by a watermark merge over the bags' chunks sorted by (shifted) start time.
"""

from __future__ import annotations

import functools
import itertools
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numba
import numpy as np

from toolkit.errors import InputError
from toolkit.io import frames as fr
from toolkit.io.bag1 import Bag1, BagConnection, ChunkMessages
from toolkit.io.mcap_writer import copy_segments
from toolkit.ros.columns import starts_of
from toolkit.ros.layout import generic_path, list_fields
from toolkit.ros.transcode import Ros1ToCdr, is_frame_path, ros1_to_cdr_plan
from toolkit.ros.typestores import new_ros1_typestore, new_ros2_typestore

BIG_MESSAGE_BYTES = 256 * 1024  # larger payloads are converted one at a time (a byte matrix would not pay)
MAX_LAYOUTS_PER_CONNECTION = 1024
GROUP_BYTES = 16 * 1024 * 1024  # chunks read and converted together, in file bytes (memory stays bounded)
GROUP_CHUNKS = 256
# converted messages held back for time ordering are written anyway past this size (bags whose chunks overlap
# heavily in time): memory stays bounded, and MCAP readers order overlapping chunks themselves
MAX_PENDING_BYTES = 256 * 1024 * 1024


@dataclass(frozen=True)
class BagRules:
    """How one input bag is transcoded: which connections under which output topics, the clock shift, frames.

    offset_ns: subtracted from log times, and (CDR output) from header stamps; None: times as recorded.
    convert_frames: NED/FRD fields to ENU/FLU (toolkit.io.frames rules) in CDR output. derived: connection id
    -> (output topic, Derivation) (a connection may be both copied and derived from). statics: written once.
    frame_prefix: CDR output's frame ids become toolkit.io.frames.prefixed_frame's; "": as recorded.
    shift_times: msgtype -> generic paths of other Time fields shifted with the header stamps (CDR output),
    e.g. VelodyneScan's "packets[].stamp".
    """

    path: Path
    bag: Bag1
    wanted: dict[int, str]  # connection id -> output topic
    offset_ns: int | None = None
    convert_frames: bool = False
    derived: dict[int, tuple[str, Derivation]] = field(default_factory=dict)
    statics: list[StaticMessage] = field(default_factory=list)
    frame_prefix: str = ""
    shift_times: dict[str, tuple[str, ...]] = field(default_factory=dict)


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


def _resolve(layout: Ros1ToCdr, path: str, count: int) -> int | None:
    """CDR offset of `count` contiguous float64 at `path` (a vector/quaternion/array field), or None."""
    f = layout.fields.get(path) or layout.fields.get(path + ".x")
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
    rename: Callable[[str], str] | None = None  # new frame ids (CDR output), None: as recorded
    nested_frames: bool = False  # renamed frame ids besides a leading header's (one by one would miss them)
    extra_times: tuple[str, ...] = ()  # generic paths of Time fields shifted with the header stamps
    time_offsets: dict[int, np.ndarray] = field(default_factory=dict)  # id(layout) -> CDR offsets of every time

    @property
    def needs_layouts(self) -> bool:
        """Frames converted, nested frame ids renamed or extra times shifted: work only the CDR layouts do (the
        one-by-one fallback shifts and renames a leading header alone)."""
        return bool(self.frame_rules or self.extra_times or self.nested_frames)

    def times_at(self, layout: Ros1ToCdr) -> np.ndarray:
        """CDR offsets of the sec fields of every time this layout's messages shift (header stamps first)."""
        at = self.time_offsets.get(id(layout))
        if at is None:
            extra = {p + ".sec" for p in self.extra_times}
            more = [f[1] for name, f in layout.fields.items() if extra and generic_path(name) in extra]
            at = np.array([o for _, o in layout.stamps] + more, np.int64)
            self.time_offsets[id(layout)] = at
        return at


@dataclass
class _Batch:
    """Messages ready to write: GPS/log times, channels, and payloads pools[src[i]][off[i] : off[i] + length[i]].

    nbytes: the memory the batch stands for (what MAX_PENDING_BYTES counts).
    """

    t_ns: np.ndarray
    channel: np.ndarray
    pools: list[np.ndarray]
    src: np.ndarray
    off: np.ndarray
    length: np.ndarray
    nbytes: int

    @classmethod
    def of(cls, t_ns, channel, pool, off, length, nbytes=None) -> _Batch:
        """A batch of one pool (nbytes: the pool's size unless given)."""
        n = len(t_ns)
        return cls(t_ns, channel, [pool], np.zeros(n, np.int64), off, length, pool.size if nbytes is None else nbytes)

    def part(self, a: int, b: int, nbytes: int) -> _Batch:
        """Messages a..b-1 (views, same pools)."""
        return _Batch(self.t_ns[a:b], self.channel[a:b], self.pools, self.src[a:b], self.off[a:b], self.length[a:b],
                      nbytes)  # fmt: skip


def _shift_times(pool: np.ndarray, off: np.ndarray, at: np.ndarray, offset_ns: int, what: str) -> None:
    """The CDR times (int32 sec, uint32 nanosec) at pool[off[i] + at[k]] moved back by offset_ns (one compiled
    pass over the messages); InputError when one falls before time zero."""
    if len(off) and len(at):
        lo = _shift_times_kernel(pool, np.ascontiguousarray(off, np.int64), at, np.int64(offset_ns))
        if lo < 0:
            raise InputError(f"{what}: a header stamp falls before time zero on the GPS timeline; wrong /gps_time?")


@numba.njit(cache=True, nogil=True)
def _shift_times_kernel(pool, off, at, offset_ns):  # pragma: no cover - compiled
    lo = np.int64(0x7FFFFFFFFFFFFFFF)
    for i in range(off.shape[0]):
        for k in range(at.shape[0]):
            o = off[i] + at[k]
            sec = np.int64(0)
            nsec = np.int64(0)
            for b in range(4):
                sec |= np.int64(pool[o + b]) << (8 * b)
                nsec |= np.int64(pool[o + 4 + b]) << (8 * b)
            if sec >= 0x80000000:  # int32
                sec -= 0x100000000
            t = sec * 1_000_000_000 + nsec - offset_ns
            lo = min(lo, t)
            s2 = (t // 1_000_000_000) & 0xFFFFFFFF
            n2 = t % 1_000_000_000
            for b in range(4):
                pool[o + b] = (s2 >> (8 * b)) & 0xFF
                pool[o + 4 + b] = (n2 >> (8 * b)) & 0xFF
    return lo


def _convert_frames(mat: np.ndarray, layout: Ros1ToCdr, rules: list[tuple[str, str]]) -> None:
    world = None
    for pattern, kind in rules:
        count = fr.KIND_SIZE[kind]
        paths = [pattern]
        if "{k}" in pattern:  # every element the layout has: 0, 1, ...
            paths = []
            while _resolve(layout, p := pattern.replace("{k}", str(len(paths))), count) is not None:
                paths.append(p)
        for path in paths:
            off = _resolve(layout, path, count)
            if off is None:
                continue
            if kind == fr.VECTOR_BY_FRAME and world is None:
                world = _world_rows(mat, layout)
            cols = mat[:, off : off + 8 * count].view("<f8")  # (n, count) float64, writable
            cols[:] = fr.convert_field(kind, cols, world if world is not None else False)


def _world_rows(mat: np.ndarray, layout: Ros1ToCdr) -> np.ndarray:
    """Per CDR row: whether its header.frame_id names a world frame."""
    s = layout.cdr.strings.get("header.frame_id")
    if s is None or not s[1]:
        return np.zeros(len(mat), dtype=bool)
    off, n = s
    ids, inv = np.unique(mat[:, off : off + n], axis=0, return_inverse=True)
    flags = np.array([fr.is_world_frame(bytes(r).decode("utf-8", "replace")) for r in ids], dtype=bool)
    return flags[inv.ravel()]


# one group of messages of a connection and its way out: ("cdr", rows, layout) | ("copy", rows, width) |
# ("blob", rows, (sizes, bytes)) with rows the messages' indices in the chunk
_Group = tuple[str, np.ndarray, Any]


class _Converter:
    """Turns chunks of one bag into batches of output messages."""

    def __init__(
        self, path: Path, plans: dict[int, _ConnPlan], store1: Any, store2: Any,
        derived: dict[int, tuple[int, Derivation]], offset_ns: int | None,
    ) -> None:  # fmt: skip
        self.path = path
        self.plans = plans
        self.derived = derived
        self.store1 = store1  # ROS 1 definitions (Header with seq): to walk the ROS 1 bytes
        self.store2 = store2  # ROS 2 definitions: rosbags' ros1_to_cdr expects the destination store
        self.offset_ns = offset_ns  # log times are synced even when payloads are copied byte for byte (ros1)
        maxc = max([*plans, *self.derived]) + 1 if (plans or self.derived) else 1
        self.chan_of = np.zeros(maxc, dtype=np.int64)
        for cid, p in plans.items():
            self.chan_of[cid] = p.channel
        self.plan_ids = np.fromiter(plans, dtype=np.int64, count=len(plans))

    def convert_derived(self, cm: ChunkMessages) -> list[tuple[np.ndarray, _Batch]]:
        """The messages derived from this chunk's messages (BagRules.derived), each set with the index of the
        chunk every message comes from (see ChunkMessages.chunk)."""
        out = []
        t = cm.t_ns if self.offset_ns is None else cm.t_ns - self.offset_ns
        for cid, (channel, fn) in self.derived.items():
            idx = np.flatnonzero(cm.conn == cid)
            if not idx.size:
                continue
            pool, sizes = fn(cm.buf, cm.data_off[idx], cm.data_len[idx])
            off = starts_of(sizes)
            out.append((cm.chunk[idx], _Batch.of(t[idx], np.full(len(idx), channel, np.int64), pool, off, sizes)))
        return out

    def convert(self, cm: ChunkMessages) -> tuple[ChunkMessages, _Batch]:
        """The converted messages of the chunk(s) `cm` (in cm's order; the ChunkMessages of the copied ones)."""
        if self.derived:
            keep = np.isin(cm.conn, self.plan_ids)
            if not keep.all():
                cm = ChunkMessages(cm.buf, cm.conn[keep], cm.t_ns[keep], cm.data_off[keep], cm.data_len[keep],
                                   cm.chunk[keep], cm.chunk_bytes)  # fmt: skip
        t = cm.t_ns if self.offset_ns is None else cm.t_ns - self.offset_ns
        if t.size and t.min() < 0:
            raise InputError(f"{self.path}: a message falls before time zero on the GPS timeline; wrong /gps_time?")
        chan = self.chan_of[cm.conn]
        if not any(p.ros2 for p in self.plans.values()):
            return cm, _Batch.of(t, chan, cm.buf, cm.data_off, cm.data_len)
        groups: list[_Group] = []
        conn = cm.conn.astype(np.int64)
        for cid in np.unique(conn):
            plan = self.plans[int(cid)]
            idx = np.flatnonzero(conn == cid)
            lens = cm.data_len[idx]
            for L in np.unique(lens):
                groups.extend(self._plan_group(plan, cm, idx[lens == L], int(L)))
        # every group's bytes go straight to their place in one pool
        n = len(cm)
        off = np.zeros(n, dtype=np.int64)
        length = np.zeros(n, dtype=np.int64)
        base = 0
        for kind, rows, what in groups:
            if kind == "blob":
                sizes = what[0]
                off[rows] = base + starts_of(sizes)
                length[rows] = sizes
                base += int(sizes.sum())
            else:
                width = what.out_len if kind == "cdr" else what
                off[rows] = base + np.arange(len(rows), dtype=np.int64) * width
                length[rows] = width
                base += len(rows) * width
        pool = np.empty(base, np.uint8)
        for kind, rows, what in groups:
            plan = self.plans[int(cm.conn[rows[0]])]
            if kind == "blob":
                pool[off[rows[0]] : off[rows[0]] + what[1].size] = what[1]
            elif kind == "copy":
                copy_segments(pool, off[rows], cm.buf, cm.data_off[rows], length[rows])
            else:
                a = int(off[rows[0]])
                what.encode_into(cm.buf, cm.data_off[rows], pool, off[rows])
                mat = pool[a : a + len(rows) * what.out_len].reshape(len(rows), what.out_len)
                if plan.offset_ns is not None:
                    _shift_times(pool, off[rows], plan.times_at(what), plan.offset_ns, f"{self.path} {plan.conn.topic}")
                if plan.frame_rules:
                    _convert_frames(mat, what, plan.frame_rules)
        return cm, _Batch.of(t, chan, pool, off, length)

    def _plan_group(self, plan: _ConnPlan, cm: ChunkMessages, sub: np.ndarray, L: int) -> list[_Group]:
        """How the messages `sub` (all of payload length L) of one connection are converted."""
        if not plan.ros2:  # copied through byte for byte
            return [("copy", sub, L)]
        if L > BIG_MESSAGE_BYTES and not plan.needs_layouts:
            return [self._one_by_one(plan, cm, sub)]
        out: list[_Group] = []
        src = cm.data_off[sub]
        remaining = np.arange(len(sub))
        cache = plan.layouts.setdefault(L, [])
        for layout in cache:
            if not remaining.size:
                break
            m = layout.matches_at(cm.buf, src[remaining])
            if m.any():
                out.append(("cdr", sub[remaining[m]], layout))
                remaining = remaining[~m]
        while remaining.size:
            if plan.n_layouts >= MAX_LAYOUTS_PER_CONNECTION and not plan.needs_layouts:
                out.append(self._one_by_one(plan, cm, sub[remaining]))
                return out
            try:
                raw = cm.payload(int(sub[remaining[0]]))
                layout = ros1_to_cdr_plan(self.store1, plan.conn.msgtype, raw, plan.rename)
            except InputError as err:
                raise InputError(f"{self.path}: {plan.conn.topic}: {err}; the bag may be corrupt") from None
            if plan.n_layouts < MAX_LAYOUTS_PER_CONNECTION:
                cache.append(layout)
                plan.n_layouts += 1
            m = layout.matches_at(cm.buf, src[remaining])
            m[0] = True
            out.append(("cdr", sub[remaining[m]], layout))
            remaining = remaining[~m]
        return out

    def _one_by_one(self, plan: _ConnPlan, cm: ChunkMessages, sub: np.ndarray) -> _Group:
        """rosbags' ros1_to_cdr per message (big payloads); a leading header stamp is shifted in place, a leading
        header's frame_id renamed in the ROS 1 bytes (packed: no alignment to keep) before the conversion."""
        blobs = []
        for i in sub:
            raw = cm.payload(int(i))
            if plan.rename is not None and plan.header_first:
                raw = _renamed_header(raw, plan.rename)
            try:
                data = bytearray(self.store2.ros1_to_cdr(raw, plan.conn.msgtype))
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
        return ("blob", sub, (sizes, np.concatenate(blobs)))


def _renamed_header(raw: bytes, rename: Callable[[str], str]) -> bytes:
    """A ROS 1 message whose leading std_msgs/Header (seq, stamp, frame_id) has its frame_id renamed."""
    if len(raw) < 16:
        return raw  # too short for a header: the conversion reports it
    (n,) = struct.unpack_from("<I", raw, 12)
    old = raw[16 : 16 + n]
    new = rename(old.decode("utf-8", "surrogateescape")).encode("utf-8", "surrogateescape")
    return raw if new == old else raw[:12] + struct.pack("<I", len(new)) + new + raw[16 + n :]


# --------------------------------------------------------------------------------------------- the conversion


def _per_chunk(chunk: np.ndarray, b: _Batch, n_chunks: int, chunk_bytes: np.ndarray | None = None) -> list[_Batch]:
    """A converted batch of several chunks (chunk: each message's) split back into one batch per chunk (views,
    nothing copied); nbytes of each: its payload bytes, or the chunk's size when given (ROS 1 bytes copied)."""
    bounds = np.searchsorted(chunk, np.arange(n_chunks + 1)).tolist()
    ends = np.concatenate([[0], np.cumsum(b.length)])
    sizes = [int(ends[e] - ends[a]) for a, e in itertools.pairwise(bounds)] if chunk_bytes is None else chunk_bytes
    return [b.part(a, e, int(n)) for (a, e), n in zip(itertools.pairwise(bounds), sizes, strict=True)]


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
        if sum(b.nbytes for b in bs) > MAX_PENDING_BYTES:
            watermark_ns = None
        t = np.concatenate([b.t_ns for b in bs]) if len(bs) > 1 else bs[0].t_ns
        sel = np.ones(len(t), bool) if watermark_ns is None else t < watermark_ns
        if not sel.any():
            return
        if len(bs) == 1:
            pools, src, off, ch, length = bs[0].pools, bs[0].src, bs[0].off, bs[0].channel, bs[0].length
        else:
            pools, srcs = [], []
            for b in bs:
                srcs.append(b.src + len(pools))
                pools.extend(b.pools)
            src = np.concatenate(srcs)
            off = np.concatenate([b.off for b in bs])
            ch = np.concatenate([b.channel for b in bs])
            length = np.concatenate([b.length for b in bs])
        idx = np.flatnonzero(sel)
        order = idx[np.argsort(t[idx], kind="stable")]
        self.writer.write_gather(ch[order], t[order], pools, src[order], off[order], length[order])
        self.counts += np.bincount(ch[order], minlength=len(self.counts))[: len(self.counts)]
        rest = np.flatnonzero(~sel)
        self.pending = []
        if rest.size:  # the rest stays where it is; only the pools it still uses are kept
            used, inv = np.unique(src[rest], return_inverse=True)
            self.pending = [_Batch(t[rest], ch[rest], [pools[int(u)] for u in used], inv.reshape(-1).astype(np.int64),
                                   off[rest], length[rest], int(length[rest].sum()))]  # fmt: skip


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
    n_channels = max([0, *(max(ch.values()) for ch in per_bag_channels if ch)])
    merger = _Merger(writer, n_channels)
    for bi, rules in enumerate(bags):
        for st in rules.statics:
            ch = per_bag_channels[bi][st.topic]
            pool = np.frombuffer(st.payload, dtype=np.uint8)
            merger.add(_Batch.of(np.array([st.log_time_ns], np.int64), np.array([ch], np.int64), pool,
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
    k = 0
    while k < len(work):
        # several chunks are read and converted at once (the per-call work is paid once for all), then
        # written chunk by chunk as if converted one at a time (the same output, chunk for chunk)
        group = _next_group(work, k, bags)
        parts: dict[int, list[list[_Batch]]] = {}
        for bi in sorted({work[j][1] for j in group}):
            rules = bags[bi]
            mine = [j for j in group if work[j][1] == bi]
            cm = rules.bag.read_chunks([work[j][2] for j in mine], set(rules.wanted) | set(rules.derived))
            conv = converters[bi]
            kept, batch = conv.convert(cm)
            copied = not any(p.ros2 for p in conv.plans.values())
            per = [[b] for b in _per_chunk(kept.chunk, batch, len(mine), kept.chunk_bytes if copied else None)]
            for chunk, db in conv.convert_derived(cm):
                for i, b in enumerate(_per_chunk(chunk, db, len(mine))):
                    per[i].append(b)
            for i, j in enumerate(mine):
                parts[j] = per[i]
        for j in group:
            for b in parts.pop(j):
                merger.add(b)
            merger.emit(work[j + 1][0] if j + 1 < len(work) else None)
            done += work[j][2].message_count
            if progress is not None:
                progress(min(done, total), total)
        k = group[-1] + 1
    merger.emit(None)
    counts = merger.counts
    return [{topic: int(counts[ch]) for topic, ch in chans.items()} for chans in per_bag_channels]


def _nested_frames(store1: Any, msgtype: str) -> bool:
    """Whether a type has frame id strings besides a leading header's (TFMessage's transforms, Odometry's child)."""
    try:
        return any(is_frame_path(f.path) and f.path != "header.frame_id" for f in list_fields(msgtype, "ros1", store1))
    except KeyError:
        return False


def _next_group(work: list, k: int, bags: list[BagRules]) -> list[int]:
    """The work items from k on read together: up to GROUP_BYTES of chunks in the files (at least one)."""
    size = 0
    j = k
    while j < len(work) and (j == k or size < GROUP_BYTES) and j - k < GROUP_CHUNKS:
        size += bags[work[j][1]].bag.chunk_disk_bytes(work[j][2])
        j += 1
    return list(range(k, j))


def _made_channel(w: Any, store: Any, ros2: bool, topic: str, msgtype: str, meta: dict[str, str]) -> int:
    """The channel of messages the conversion makes (derived, static), its schema generated from the output store."""
    text, md5 = store.generate_msgdef(msgtype, ros_version=2 if ros2 else 1)
    meta = meta if ros2 else {**meta, "md5sum": md5}
    return w.channel_id(topic, msgtype, msgdef=text, metadata=meta, profile="ros2" if ros2 else "ros1")


def _open_channels(w: Any, plans: list[BagRules], s1: Any, s2: Any, ros2: bool, warnings: list[str]):
    converters = []
    per_bag: list[dict[str, int]] = []
    out_store = s2 if ros2 else s1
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
                frame_rules=fr.FRAME_RULES.get(c.msgtype, []) if (plan.convert_frames and conn_ros2) else [],
                header_first=bool(first and first[1] == (2, "std_msgs/msg/Header")),
                rename=functools.partial(fr.prefixed_frame, prefix=plan.frame_prefix)
                if (plan.frame_prefix and conn_ros2)
                else None,
                nested_frames=bool(plan.frame_prefix and conn_ros2 and _nested_frames(s1, c.msgtype)),
                extra_times=plan.shift_times.get(c.msgtype, ()) if conn_ros2 else (),
            )
        derived: dict[int, tuple[int, Derivation]] = {}
        for cid, (topic, fn) in plan.derived.items():
            c = next(c for c in plan.bag.connections if c.id == cid)
            meta = {"source_bag": plan.path.name, "source_topic": c.topic, "derived_from": c.msgtype}
            chans[topic] = _made_channel(w, out_store, ros2, topic, fn.msgtype, meta)
            derived[cid] = (chans[topic], fn)
        for st in plan.statics:
            chans[st.topic] = _made_channel(w, out_store, ros2, st.topic, st.msgtype, {"source_bag": plan.path.name})
        converters.append(_Converter(plan.path, cplans, s1, s2, derived, plan.offset_ns))
        per_bag.append(chans)
    return converters, per_bag
