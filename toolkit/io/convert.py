"""Ford ROS 1 bags (one per vehicle) -> one MCAP: namespaced, on the GPS timeline, NED/FRD -> ENU/FLU.

The Python equivalent of `mcap convert`, specialised for the Ford Multi-AV data and built for speed with
bounded memory. Bags are read one chunk at a time (toolkit.io.bag1); the messages of a connection that share
a byte layout (same length, same string lengths and sequence counts, checked per message) are converted
together as rows of a numpy byte matrix: ROS 1 -> CDR is a handful of column copies (ROS 2 Header has no
seq; CDR aligns each primitive relative to the end of the 4-byte encapsulation header), header stamps are
shifted onto GPS time column-wise, frame changes are vectorized (toolkit.io.frames), and whole zstd chunks
are built with numpy (McapWriter.write_batch). Large messages (images, scans) go through rosbags'
ros1_to_cdr one at a time. Output chunks are time-ordered across bags by a watermark merge over the bags'
chunks sorted by (clock-synced) start time.

Bags that are not Ford bags are copied generically: every topic, no clock sync, no frame change.
"""

from __future__ import annotations

import fnmatch
import os
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.errors import ConfigError, InputError
from toolkit.io import frames as fr
from toolkit.io.atomic import check_not_input, check_writable
from toolkit.io.bag1 import Bag1, BagConnection, ChunkMessages
from toolkit.io.clock import ClockOffset, estimate_offset
from toolkit.io.mcap_writer import copy_segments

BIG_MESSAGE_BYTES = 256 * 1024  # larger payloads are converted one at a time (a byte matrix would not pay)
MAX_LAYOUTS_PER_CONNECTION = 1024
GPS_TIME_TOPIC = "/gps_time"
CLOCK_SAMPLE_CHUNKS = 64
# converted messages held back for time ordering are written anyway past this size (bags whose chunks overlap
# heavily in time): memory stays bounded, and MCAP readers order overlapping chunks themselves
MAX_PENDING_BYTES = 256 * 1024 * 1024  # /gps_time is read from at most this many chunks spread over the bag
CDR_LE_HEADER = np.array([0, 1, 0, 0], dtype=np.uint8)

# --------------------------------------------------------------------------------------------- options / results


@dataclass(frozen=True)
class ConvertOptions:
    """What to convert and how. `frame`/`clock_sync` None means: the default for each bag's kind."""

    encoding: str = "ros2"
    frame: str | None = None
    clock_sync: bool | None = None
    topics: tuple[str, ...] = ()
    exclude: tuple[str, ...] = ()
    vehicles: dict[str, int] = field(default_factory=dict)
    namespaces: dict[str, str] = field(default_factory=dict)
    force: bool = False
    chunk_size: int = 4 * 1024 * 1024


@dataclass(frozen=True)
class BagReport:
    """What was done with one input bag."""

    path: Path
    kind: str  # "ford" or "generic"
    namespace: str
    vehicle: int | None
    clock: ClockOffset | None
    frame: str  # "enu" (converted) or "as-recorded"
    messages: int
    topics: dict[str, int]
    gps_start_ns: int | None
    gps_end_ns: int | None


@dataclass(frozen=True)
class ConvertResult:
    """The outcome of a conversion: per bag reports, per output topic counts, sizes and time."""

    output: Path
    encoding: str
    bags: list[BagReport]
    topic_counts: dict[str, int]
    messages: int
    input_bytes: int
    output_bytes: int
    seconds: float
    warnings: list[str]


# --------------------------------------------------------------------------------------------- typestores


def _fresh_stores() -> tuple[Any, Any]:
    """New ROS 1 (noetic + TFMessage) and ROS 2 (humble) typestores, private to one conversion."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from toolkit.ford.schema import TFMESSAGE_MSGDEF

    s1 = get_typestore(Stores.ROS1_NOETIC)
    s1.register(get_types_from_msg(TFMESSAGE_MSGDEF, "tf2_msgs/msg/TFMessage"))
    s2 = get_typestore(Stores.ROS2_HUMBLE)
    return s1, s2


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

_PRIM_SIZE = {
    "bool": 1,
    "byte": 1,
    "char": 1,
    "int8": 1,
    "uint8": 1,
    "int16": 2,
    "uint16": 2,
    "int32": 4,
    "uint32": 4,
    "float32": 4,
    "int64": 8,
    "uint64": 8,
    "float64": 8,
}
_PRIM_DTYPE = {
    "bool": "u1",
    "byte": "u1",
    "char": "u1",
    "int8": "i1",
    "uint8": "u1",
    "int16": "<i2",
    "uint16": "<u2",
    "int32": "<i4",
    "uint32": "<u4",
    "float32": "<f4",
    "int64": "<i8",
    "uint64": "<u8",
    "float64": "<f8",
}


@dataclass
class Layout:
    """The exact byte layout of a group of messages in ROS 1 and in CDR (offsets include the CDR header).

    `checks` are the (ROS 1 offset, value) of every string length and sequence count: a message of the same
    length that matches all of them has this layout.
    """

    in_len: int
    out_len: int
    copies: list[tuple[int, int, int]]
    consts: list[tuple[int, bytes]]
    checks: list[tuple[int, int]]
    fields: dict[str, tuple[int, int, str, int]]  # path -> (in offset, out offset, dtype, count)
    strings: dict[str, tuple[int, int]]  # path -> (in offset of the characters, length)
    stamps: list[tuple[int, int]]  # (in offset, out offset) of every std_msgs/Header stamp.sec

    def matches(self, rows: np.ndarray) -> np.ndarray:
        ok = np.ones(len(rows), dtype=bool)
        for off, val in self.checks:
            ok &= rows[:, off : off + 4].view("<u4")[:, 0] == val
        return ok

    def encode(self, rows: np.ndarray) -> np.ndarray:
        """CDR bytes of ROS 1 `rows` (n, in_len) as an (n, out_len) matrix."""
        out = np.zeros((len(rows), self.out_len), dtype=np.uint8)
        out[:, :4] = CDR_LE_HEADER
        for i, o, n in self.copies:
            out[:, o : o + n] = rows[:, i : i + n]
        for o, b in self.consts:
            out[:, o : o + len(b)] = np.frombuffer(b, dtype=np.uint8)
        return out


def plan_layout(store: Any, msgtype: str, raw: bytes) -> Layout:
    """Walk one ROS 1 message of `msgtype` and derive its ROS 1 and CDR layout."""
    st = {"ip": 0, "op": 0}
    copies: list[tuple[int, int, int]] = []
    consts: list[tuple[int, bytes]] = []
    checks: list[tuple[int, int]] = []
    fields: dict[str, tuple[int, int, str, int]] = {}
    strings: dict[str, tuple[int, int]] = {}
    headers: list[str] = []

    def u32() -> int:
        (v,) = struct.unpack_from("<I", raw, st["ip"])
        checks.append((st["ip"], v))
        st["ip"] += 4
        return v

    def align(a: int) -> None:
        st["op"] = (st["op"] + a - 1) & -a

    def prim(path: str, typ: str, n: int) -> None:
        size = _PRIM_SIZE[typ]
        if n:
            align(size)
        fields[path] = (st["ip"], st["op"] + 4, _PRIM_DTYPE[typ], n)
        if n:
            copies.append((st["ip"], st["op"] + 4, size * n))
        st["ip"] += size * n
        st["op"] += size * n

    def string(path: str) -> None:
        n = u32()
        align(4)
        consts.append((st["op"] + 4, struct.pack("<I", n + 1)))
        st["op"] += 4
        strings[path] = (st["ip"], n)
        if n:
            copies.append((st["ip"], st["op"] + 4, n))
        st["ip"] += n
        st["op"] += n + 1

    def elements(sub: tuple, n: int, path: str) -> None:
        kind, desc = sub
        if kind == 1 and desc[0] != "string":
            prim(path, desc[0], n)
        elif kind == 1:
            for k in range(n):
                string(f"{path}.{k}")
        else:
            for k in range(n):
                node(desc, f"{path}.{k}")

    def node(typename: str, path: str) -> None:
        if typename == "std_msgs/msg/Header":
            headers.append(path)
        walk(typename, path + ".")

    def walk(typename: str, prefix: str) -> None:
        for name, (kind, desc) in store.fielddefs[typename][1]:
            path = prefix + name
            if kind == 1:  # BASE
                if typename == "std_msgs/msg/Header" and name == "seq":
                    st["ip"] += 4  # ROS 2 headers have no seq
                elif desc[0] == "string":
                    string(path)
                else:
                    prim(path, desc[0], 1)
            elif kind == 2:  # NAME
                node(desc, path)
            elif kind == 3:  # ARRAY
                sub, n = desc
                elements(sub, n, path)
            else:  # SEQUENCE
                sub = desc[0]
                n = u32()
                align(4)
                consts.append((st["op"] + 4, struct.pack("<I", n)))
                st["op"] += 4
                elements(sub, n, path)

    try:
        walk(msgtype, "")
    except (struct.error, KeyError) as err:
        raise InputError(f"a {msgtype} message does not match its definition ({err})") from None
    if st["ip"] != len(raw):
        raise InputError(f"a {msgtype} message has {len(raw)} bytes, its definition accounts for {st['ip']}")
    merged: list[list[int]] = []
    for i, o, n in sorted(copies):
        if merged and merged[-1][0] + merged[-1][2] == i and merged[-1][1] + merged[-1][2] == o:
            merged[-1][2] += n
        else:
            merged.append([i, o, n])
    stamps = [(fields[f"{h}.stamp.sec"][0], fields[f"{h}.stamp.sec"][1]) for h in headers]
    return Layout(len(raw), st["op"] + 4, [tuple(m) for m in merged], consts, checks, fields, strings, stamps)  # type: ignore[arg-type]


def gather_rows(buf: np.ndarray, offsets: np.ndarray, width: int) -> np.ndarray:
    """(n, width) matrix of the byte runs buf[offsets[i]:+width]."""
    n = len(offsets)
    out = np.empty(n * width, dtype=np.uint8)
    copy_segments(out, np.arange(n, dtype=np.int64) * width, buf, offsets, np.full(n, width, dtype=np.int64))
    return out.reshape(n, width)


def f64_columns(mat: np.ndarray, out_off: int, count: int) -> np.ndarray:
    """An (n, count) float64 view into byte matrix columns starting at `out_off` (writable)."""
    return mat[:, out_off : out_off + 8 * count].view("<f8")


def _resolve(layout: Layout, path: str, count: int) -> int | None:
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
    layouts: dict[int, list[Layout]] = field(default_factory=dict)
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


def _shift_stamps(mat: np.ndarray, layout: Layout, offset_ns: int, what: str) -> None:
    for _, o in layout.stamps:
        sec = mat[:, o : o + 4].view("<i4")
        nsec = mat[:, o + 4 : o + 8].view("<u4")
        t = sec[:, 0].astype(np.int64) * 1_000_000_000 + nsec[:, 0].astype(np.int64) - offset_ns
        if t.size and t.min() < 0:
            raise InputError(f"{what}: a header stamp falls before time zero on the GPS timeline; wrong /gps_time?")
        sec[:, 0] = t // 1_000_000_000
        nsec[:, 0] = t % 1_000_000_000


def _convert_frames(mat: np.ndarray, rows: np.ndarray, layout: Layout, rules: list[tuple[str, str]]) -> None:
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


def _world_rows(rows: np.ndarray, layout: Layout) -> np.ndarray:
    s = layout.strings.get("header.frame_id")
    if s is None:
        return np.zeros(len(rows), dtype=bool)
    off, n = s
    ids, inv = np.unique(rows[:, off : off + n], axis=0, return_inverse=True)
    flags = np.array([fr.is_world_frame(bytes(r).decode("utf-8", "replace")) for r in ids], dtype=bool)
    return flags[inv.ravel()]


class _Converter:
    """Turns chunks of one bag into batches of output messages."""

    def __init__(self, path: Path, plans: dict[int, _ConnPlan], store1: Any, store2: Any) -> None:
        self.path = path
        self.plans = plans
        self.store1 = store1  # ROS 1 definitions (Header with seq): to walk the ROS 1 bytes
        self.store2 = store2  # ROS 2 definitions: rosbags' ros1_to_cdr expects the destination store
        self.offset_ns = next((p.offset_ns for p in plans.values() if p.offset_ns is not None), None)
        maxc = max(plans) + 1 if plans else 1
        self.chan_of = np.zeros(maxc, dtype=np.int64)
        for cid, p in plans.items():
            self.chan_of[cid] = p.channel

    def convert(self, cm: ChunkMessages) -> _Batch:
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
                layout = plan_layout(self.store1, plan.conn.msgtype, rows[remaining[0]].tobytes())
            except InputError as err:
                raise InputError(f"{self.path}: {plan.conn.topic}: {err}; the bag may be corrupt") from None
            if plan.n_layouts < MAX_LAYOUTS_PER_CONNECTION:
                cache.append(layout)
                plan.n_layouts += 1
            m = layout.matches(rows[remaining])
            m[0] = True
            yield sub[remaining[m]], self._encode(plan, layout, rows[remaining[m]]), layout.out_len
            remaining = remaining[~m]

    def _encode(self, plan: _ConnPlan, layout: Layout, rows: np.ndarray) -> np.ndarray:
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


# --------------------------------------------------------------------------------------------- bag analysis


@dataclass
class _BagPlan:
    path: Path
    bag: Bag1
    kind: str
    vehicle: int | None
    namespace: str
    clock: ClockOffset | None
    convert_frames: bool
    wanted: dict[int, str]  # connection id -> output topic
    size: int


def is_ford_bag(conns: Sequence[BagConnection]) -> bool:
    """Whether a bag has the Ford topics (at least two of them, with their Ford types)."""
    from toolkit.ford.schema import TOPIC_TYPES

    have = {(c.topic, c.msgtype) for c in conns}
    return sum((t, m) in have for t, m in TOPIC_TYPES.items()) >= 2


def _lookup(mapping: dict[str, Any], path: Path) -> Any:
    for key in (str(path), path.name, path.stem, str(path.resolve())):
        if key in mapping:
            return mapping[key]
    return None


def _selected(topic: str, out_topic: str, options: ConvertOptions) -> bool:
    def hit(pats: Sequence[str]) -> bool:
        return any(fnmatch.fnmatchcase(t, p) for p in pats for t in (topic, out_topic))

    if options.topics and not hit(options.topics):
        return False
    return not hit(options.exclude)


def read_gps_time(bag: Bag1, store1: Any, max_chunks: int = CLOCK_SAMPLE_CHUNKS) -> tuple[np.ndarray, np.ndarray]:
    """(host header stamps, GPS time_ref) of /gps_time messages from up to `max_chunks` chunks spread evenly."""
    ids = {c.id for c in bag.connections if c.topic == GPS_TIME_TOPIC}
    chunks = [c for c in bag.chunks if any(i in ids for i in c.counts)]
    if len(chunks) > max_chunks:
        pick = np.unique(np.linspace(0, len(chunks) - 1, max_chunks).round().astype(int))
        chunks = [chunks[i] for i in pick]
    host, gps = [], []
    msgtype = "sensor_msgs/msg/TimeReference"
    layouts: dict[int, Layout] = {}
    for info in chunks:
        cm = bag.read_chunk(info, ids)
        for L in np.unique(cm.data_len):
            sel = np.flatnonzero(cm.data_len == L)
            rows = gather_rows(cm.buf, cm.data_off[sel], int(L))
            remaining = np.arange(len(sel))
            while remaining.size:
                lay = layouts.get(int(L))
                if lay is None or not lay.matches(rows[remaining[:1]])[0]:
                    lay = plan_layout(store1, msgtype, rows[remaining[0]].tobytes())
                    layouts[int(L)] = lay
                m = lay.matches(rows[remaining])
                r = rows[remaining[m]]
                for dst, name in ((host, "header.stamp"), (gps, "time_ref")):
                    o = lay.fields[f"{name}.sec"][0]
                    sec = r[:, o : o + 4].view("<u4")[:, 0].astype(np.int64)
                    nsec = r[:, o + 4 : o + 8].view("<u4")[:, 0].astype(np.int64)
                    dst.append(sec * 1_000_000_000 + nsec)
                remaining = remaining[~m]
    if not host:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(host), np.concatenate(gps)


def _analyse(paths: Sequence[Path], options: ConvertOptions, store1: Any, warnings: list[str]) -> list[_BagPlan]:
    plans: list[_BagPlan] = []
    from toolkit.ford.schema import parse_log_name

    for path in paths:
        bag = Bag1(path)
        bag.open()
        kind = "ford" if is_ford_bag(bag.connections) else "generic"
        vehicle = _lookup(options.vehicles, path)
        if vehicle is None and kind == "ford":
            name = parse_log_name(path)
            vehicle = name.vehicle if name else None
        ns = _lookup(options.namespaces, path)
        if ns is None:
            if kind == "ford":
                if vehicle is None:
                    raise InputError(
                        f"{path}: cannot tell which vehicle this Ford bag is; name it like 2017-07-24-V1-Log1.bag "
                        f"or pass --vehicle {path.name}=1"
                    )
                ns = f"/v{int(vehicle)}"
            else:
                ns = f"/v{int(vehicle)}" if vehicle is not None else ""
        ns = "/" + ns.strip("/") if ns.strip("/") else ""
        clock = None
        sync = options.clock_sync
        if kind == "generic":
            if sync:
                raise ConfigError(
                    f"{path} is not a Ford bag (no Ford topics); clock sync needs /gps_time from a Ford bag"
                )
            if options.frame == "enu":
                raise ConfigError(f"{path} is not a Ford bag (no Ford topics); --frame enu applies to Ford bags only")
            warnings.append(
                f"{path.name} is not a Ford bag: copied generically (every topic as is, no clock sync, no frame change)"
            )
        elif sync is not False:
            counts = bag.counts_by_connection()
            if not any(c.topic == GPS_TIME_TOPIC and counts[c.id] for c in bag.connections):
                raise InputError(
                    f"{path}: no /gps_time messages, so its clock cannot be put on the GPS timeline "
                    "(pass --no-clock-sync to convert it on its own host clock)"
                )
            host, gps = read_gps_time(bag, store1)
            clock = estimate_offset(host, gps, name=str(path))
            if clock.spread_ns > 1e6 or clock.n_outliers > 0.1 * clock.n_samples:
                warnings.append(
                    f"{path.name}: the host-GPS offset is uncertain (spread {clock.spread_ns / 1e3:.0f} us, "
                    f"{clock.n_outliers} of {clock.n_samples} pairs rejected)"
                )
        convert_frames = kind == "ford" and options.encoding == "ros2" and options.frame in (None, "enu")
        wanted = {}
        for c in bag.connections:
            out = f"{ns}{c.topic}" if c.topic.startswith("/") else f"{ns}/{c.topic}"
            if _selected(c.topic, out, options):
                wanted[c.id] = out
        plans.append(_BagPlan(path, bag, kind, vehicle, ns, clock, convert_frames, wanted, path.stat().st_size))
    return plans


def _check_plans(plans: list[_BagPlan], warnings: list[str]) -> None:
    seen: dict[int, Path] = {}
    for p in plans:
        if p.kind != "ford" or p.vehicle is None:
            continue
        if p.vehicle in seen:
            raise InputError(
                f"{seen[p.vehicle].name} and {p.path.name} are both vehicle V{p.vehicle}; give one bag per vehicle "
                "(or set --vehicle BAG=N)"
            )
        seen[p.vehicle] = p.path
    synced = [p for p in plans if p.clock is not None and p.bag.chunks]
    if synced and any(p.clock is None for p in plans):
        warnings.append("some bags are on GPS time and some on their host clock; their times are not comparable")
    if len(synced) > 1:
        lo = max(p.bag.start_ns - p.clock.host_minus_gps_ns for p in synced)
        hi = min(p.bag.end_ns - p.clock.host_minus_gps_ns for p in synced)
        if lo >= hi:
            spans = ", ".join(
                f"{p.path.name} GPS {(p.bag.start_ns - p.clock.host_minus_gps_ns) / 1e9:.1f}-"
                f"{(p.bag.end_ns - p.clock.host_minus_gps_ns) / 1e9:.1f} s"
                for p in synced
            )
            raise InputError(f"the logs do not overlap in GPS time ({spans}); convert bags of the same drive together")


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


def convert(
    inputs: Sequence[str | os.PathLike[str]],
    output: str | os.PathLike[str],
    options: ConvertOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ConvertResult:
    """Convert ROS 1 bags to one MCAP file (see the module docstring); returns what was done."""
    from toolkit.io.mcap_writer import McapWriter

    options = options or ConvertOptions()
    t_start = time.perf_counter()
    if options.encoding not in ("ros2", "ros1"):
        raise ConfigError(f"unknown encoding {options.encoding!r}; use ros2 or ros1")
    if options.frame not in (None, "enu", "ned"):
        raise ConfigError(f"unknown frame {options.frame!r}; use enu or ned")
    if options.encoding == "ros1" and options.frame == "enu":
        raise ConfigError("--encoding ros1 copies the ROS 1 bytes losslessly; frame conversion needs --encoding ros2")
    out = Path(output)
    paths = [Path(p) for p in inputs]
    if not paths:
        raise ConfigError("no input bags given")
    for p in paths:
        if p.suffix != ".bag":
            raise InputError(f"{p}: expected a ROS 1 .bag file")
    if len({p.resolve() for p in paths}) != len(paths):
        raise InputError("the same bag is given twice")
    check_writable(out, options.force)
    check_not_input([out], paths)
    warnings: list[str] = []
    store1, store2 = _fresh_stores()
    plans: list[_BagPlan] = []
    try:
        plans = _analyse(paths, options, store1, warnings)
        _check_plans(plans, warnings)
        ros2 = options.encoding == "ros2"
        profile = "ros2" if ros2 else "ros1"
        with McapWriter(out, force=options.force, profile=profile, chunk_size=options.chunk_size, batched=True) as w:
            converters, per_bag_channels = _open_channels(w, plans, store1, store2, ros2, warnings)
            _write_metadata(w, plans, options)
            merger = _Merger(w, max((p.channel for cv in converters for p in cv.plans.values()), default=0))
            work = []
            for bi, plan in enumerate(plans):
                shift = plan.clock.host_minus_gps_ns if plan.clock else 0
                ids = set(plan.wanted)
                for info in plan.bag.chunks:
                    if any(c in ids for c in info.counts):
                        work.append((info.start_ns - shift, bi, info))
            work.sort(key=lambda x: (x[0], x[1], x[2].pos))
            total = sum(info.message_count for _, _, info in work)  # progress in messages read
            done = 0
            for k, (_, bi, info) in enumerate(work):
                plan = plans[bi]
                cm = plan.bag.read_chunk(info, set(plan.wanted))
                merger.add(converters[bi].convert(cm))
                merger.emit(work[k + 1][0] if k + 1 < len(work) else None)
                done += info.message_count
                if progress is not None:
                    progress(min(done, total), total)
            merger.emit(None)
            counts = merger.counts
    finally:
        for p in plans:
            p.bag.close()
    reports = []
    topic_counts: dict[str, int] = {}
    for bi, plan in enumerate(plans):
        tc = {topic: int(counts[ch]) for topic, ch in per_bag_channels[bi].items()}
        topic_counts.update(tc)
        off = plan.clock.host_minus_gps_ns if plan.clock else None
        reports.append(
            BagReport(
                plan.path,
                plan.kind,
                plan.namespace,
                plan.vehicle,
                plan.clock,
                "enu" if plan.convert_frames else "as-recorded",
                sum(tc.values()),
                tc,
                plan.bag.start_ns - off if off is not None else None,
                plan.bag.end_ns - off if off is not None else None,
            )
        )
    return ConvertResult(
        out,
        options.encoding,
        reports,
        topic_counts,
        int(sum(topic_counts.values())),
        sum(p.size for p in plans),
        out.stat().st_size,
        time.perf_counter() - t_start,
        warnings,
    )


def _open_channels(w: Any, plans: list[_BagPlan], s1: Any, s2: Any, ros2: bool, warnings: list[str]):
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
                offset_ns=plan.clock.host_minus_gps_ns if (plan.clock and conn_ros2) else None,
                frame_rules=fr.rules_for(c.msgtype) if (plan.convert_frames and conn_ros2) else [],
                header_first=bool(first and first[1] == (2, "std_msgs/msg/Header")),
            )
        conv = _Converter(plan.path, cplans, s1, s2)
        # log times are synced even when payloads are copied byte for byte (ros1)
        conv.offset_ns = plan.clock.host_minus_gps_ns if plan.clock else None
        converters.append(conv)
        per_bag.append(chans)
    return converters, per_bag


def _write_metadata(w: Any, plans: list[_BagPlan], options: ConvertOptions) -> None:
    from toolkit import __version__ as version

    ros2 = options.encoding == "ros2"
    w.metadata(
        "toolkit.convert",
        {
            "inputs": ",".join(p.path.name for p in plans),
            "encoding": options.encoding,
            "frame": "enu" if any(p.convert_frames for p in plans) else "as-recorded",
            "timeline": "gps" if any(p.clock for p in plans) else "host",
            "header_stamps": "gps" if ros2 and any(p.clock for p in plans) else "as-recorded",
            "toolkit_version": version,
        },
    )
    for p in plans:
        vals = {
            "bag": p.path.name,
            "kind": p.kind,
            "namespace": p.namespace,
            "vehicle": "" if p.vehicle is None else str(p.vehicle),
            "clock_sync": "yes" if p.clock else "no",
        }
        if p.clock:
            vals.update(p.clock.as_metadata())
            vals["timeline"] = "GPS time from /gps_time time_ref; log_time = record time - host_minus_gps_ns"
            vals["header_stamps"] = "shifted to GPS time" if ros2 else "host clock (ros1 bytes copied unchanged)"
        w.metadata(f"clock_sync{p.namespace or '/' + p.path.stem}", vals)
    frames_meta = fr.FRAME_METADATA_ENU if any(p.convert_frames for p in plans) else fr.FRAME_METADATA_NED
    w.metadata("frames", {**frames_meta, "bags": ",".join(p.path.name for p in plans if p.kind == "ford")})
