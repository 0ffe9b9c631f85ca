"""The `toolkit localize` job: an offline robot_localization EKF node over a ROS 1 bag or an MCAP.

Reads the configured topics (their fixed-layout messages decoded straight from the serialized bytes
with vectorized numpy, ROS 1 or CDR), runs `run_ekf`, and writes `/odometry/filtered`
(nav_msgs/Odometry, full pose and twist covariance) and `/tf` (world_frame -> base_link) to an MCAP
with ROS 2 encoding, atomically.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from toolkit import geometry as geo
from toolkit.errors import ConfigError, InputError
from toolkit.filter.api import EkfConfig, EkfResult, SensorConfig, run_ekf
from toolkit.filter.sensors import ImuSeries, OdometrySeries, StaticTransform, TwistSeries
from toolkit.trajectory import Trajectory

# message layouts after the header: ("s", name) a string, (name, k) k float64 values
_LAYOUTS: dict[str, tuple] = {
    "geometry_msgs/msg/PoseWithCovarianceStamped": (("pose", 7), ("pose_cov", 36)),
    "geometry_msgs/msg/PoseStamped": (("pose", 7),),
    "nav_msgs/msg/Odometry": (("s", "child"), ("pose", 7), ("pose_cov", 36), ("twist", 6), ("twist_cov", 36)),
    "geometry_msgs/msg/TwistWithCovarianceStamped": (("twist", 6), ("twist_cov", 36)),
    "geometry_msgs/msg/TwistStamped": (("twist", 6),),
    "sensor_msgs/msg/Imu": (
        ("orientation", 4),
        ("orientation_cov", 9),
        ("angular_velocity", 3),
        ("angular_velocity_cov", 9),
        ("linear_acceleration", 3),
        ("linear_acceleration_cov", 9),
    ),
}
KIND_TYPES = {
    "pose": ("geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/PoseStamped"),
    "odom": ("nav_msgs/msg/Odometry",),
    "twist": ("geometry_msgs/msg/TwistWithCovarianceStamped", "geometry_msgs/msg/TwistStamped"),
    "imu": ("sensor_msgs/msg/Imu",),
}


def _norm_type(name: str) -> str:
    pkg, _, typ = name.partition("/")
    return name if "/msg/" in name else f"{pkg}/msg/{typ}"


def _norm_topic(topic: str) -> str:
    return topic if topic.startswith("/") else "/" + topic


# --------------------------------------------------------------------------- vectorized decoding


@intrinsic
def _memcpy(typingctx, dst, d, src, s, nbytes):
    """dst[d : d + nbytes] = src[s : s + nbytes] for uint8 arrays (an llvm.memcpy; no overlap)."""
    sig = types.void(dst, types.intp, src, types.intp, types.intp)

    def codegen(context, builder, signature, args):
        dst_v, d_v, src_v, s_v, n_v = args
        dp = context.make_array(signature.args[0])(context, builder, dst_v).data
        sp = context.make_array(signature.args[2])(context, builder, src_v).data
        cgutils.raw_memcpy(builder, builder.gep(dp, [d_v]), builder.gep(sp, [s_v]), n_v, 1)
        return context.get_dummy_value()

    return sig, codegen


@njit(cache=True, nogil=True)
def _gather_impl(buf: np.ndarray, start: np.ndarray, nbytes: int) -> np.ndarray:
    out = np.empty((start.shape[0], nbytes), np.uint8)
    for i in range(start.shape[0]):
        _memcpy(out, i * nbytes, buf, start[i], nbytes)
    return out


def _gather_rows(buf: np.ndarray, start: np.ndarray, nbytes: int) -> np.ndarray:
    """(n, nbytes) uint8: buf[start[i] : start[i] + nbytes] for every i (compiled copy, no index arrays)."""
    return _gather_impl(buf, np.ascontiguousarray(start, np.int64), int(nbytes))


def _u32(buf: np.ndarray, pos: np.ndarray) -> np.ndarray:
    return _gather_rows(buf, pos, 4).view("<u4")[:, 0].astype(np.int64)


@njit(cache=True, nogil=True)
def _all_same_string(buf: np.ndarray, pos: np.ndarray, length: np.ndarray) -> bool:
    """Whether every (pos, length) string equals the first (stops at the first difference)."""
    p0 = pos[0]
    n0 = length[0]
    for i in range(1, pos.shape[0]):
        if length[i] != n0:
            return False
        p = pos[i]
        for j in range(n0):
            if buf[p + j] != buf[p0 + j]:
                return False
    return True


def _strings(buf: np.ndarray, pos: np.ndarray, length: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Unique strings at (pos, length) per message and each message's index into them."""
    inv = np.zeros(len(pos), np.int64)
    names: list[str] = []
    if len(pos) == 0:
        return names, inv
    pos = np.ascontiguousarray(pos, np.int64)
    length = np.ascontiguousarray(length, np.int64)
    if _all_same_string(buf, pos, length):  # the usual case: one frame id per topic
        p, n = int(pos[0]), int(length[0])
        return [bytes(buf[p : p + n]).decode("utf-8", "replace").rstrip("\x00")], inv
    single = length.min() == length.max()
    for L in length[:1] if single else np.unique(length):
        sel = np.arange(len(pos)) if single else np.flatnonzero(length == L)
        rows = _gather_rows(buf, pos[sel], int(L))
        if np.all(rows == rows[0]):  # the usual case: one frame id per topic, no sort needed
            uniq, back = rows[:1], np.zeros(len(sel), np.int64)
        else:
            uniq, back = np.unique(rows, axis=0, return_inverse=True)
        base = len(names)
        names += [bytes(u).decode("utf-8", "replace").rstrip("\x00") for u in uniq]
        inv[sel] = base + back.reshape(-1)
    return names, inv


@njit(cache=True, inline="always")
def _u32_at(buf: np.ndarray, p: int) -> int:
    return buf[p] | (buf[p + 1] << 8) | (buf[p + 2] << 16) | (np.int64(buf[p + 3]) << 24)


@njit(cache=True, nogil=True)
def _decode_impl(buf, off, end, cdr, items, keep, outs, stamp, str_pos, str_len) -> tuple[int, int]:
    """One pass over n messages of a fixed layout: stamps, string positions, the kept fields' bytes.

    items: per layout item 0 (a string) or k (k float64 values); keep[j]: index into `outs` of field j's
    (n, 8 k) uint8 output, or -1. Every read is checked against the message's end first, in the order
    the fields come; returns (step, kind) of the earliest failing check over all messages (kind 1: too
    short, 2: a string runs past the message), or (-1, 0).
    """
    n = off.shape[0]
    limit = buf.shape[0]
    bad_step = np.int64(1) << 62
    bad_kind = 0
    for i in range(n):
        e = min(end[i], limit)
        base = off[i] + 4 if cdr else off[i]
        cur = off[i] + 4  # CDR: after the encapsulation header; ROS 1: after the header's seq
        step = 0
        fail = 0
        if cur + 8 > e:
            fail = 1
        else:
            sec = _u32_at(buf, cur)
            if cdr and sec >= 2**31:
                sec -= 2**32
            stamp[i] = sec * 1_000_000_000 + _u32_at(buf, cur + 4)
            cur += 8
            step += 1
            s = 0
            for j in range(-1, items.shape[0]):
                k = 0 if j < 0 else items[j]  # j = -1: header.frame_id
                if k == 0:
                    if cdr:
                        cur = base + ((cur - base + 3) // 4) * 4
                    if cur + 4 > e:
                        fail = 1
                        break
                    ln = _u32_at(buf, cur)
                    cur += 4
                    step += 1
                    if cur > e:
                        fail = 1
                        break
                    step += 1
                    if cur + ln > e:
                        fail = 2
                        break
                    step += 1
                    str_pos[i, s] = cur
                    str_len[i, s] = ln
                    s += 1
                    cur += ln
                else:
                    if cdr:
                        cur = base + ((cur - base + 7) // 8) * 8
                    if cur + 8 * k > e:
                        fail = 1
                        break
                    step += 1
                    if keep[j] >= 0:
                        _memcpy(outs[keep[j]], i * 8 * k, buf, cur, 8 * k)
                    cur += 8 * k
        if fail and step < bad_step:
            bad_step = step
            bad_kind = fail
    return (bad_step, bad_kind) if bad_kind else (-1, 0)


def decode(
    buf: np.ndarray,
    off: np.ndarray,
    length: np.ndarray,
    msgtype: str,
    encoding: str,
    topic: str,
    skip: frozenset[str] = frozenset(),
    dest: dict[str, np.ndarray] | None = None,
) -> dict:
    """Fields of n serialized messages (payload i = buf[off[i]:off[i]+length[i]]), all at once (one
    compiled pass, bounds-checked per message).

    Returns stamp_ns (n,), frame / child (per-message strings), and one (n, k) float64 array per field;
    fields named in `skip` are not copied out (the messages' lengths are still checked against them).
    `dest` (optional) holds the arrays to write into: stamp_ns (n,) int64 and, per field, (n, 8 k) uint8
    (rows of a whole topic's arrays: no concatenation afterwards).
    """
    layout = _LAYOUTS[msgtype]
    n = len(off)
    off = np.ascontiguousarray(off, np.int64)
    end = off + np.asarray(length, np.int64)
    cdr = encoding == "cdr"
    if cdr and n and np.any(buf[off + 1] != 1):
        raise InputError(f"{topic}: big-endian CDR is not supported")
    items = np.array([0 if it[0] == "s" else it[1] for it in layout], np.int64)
    fields = [(j, it[0], it[1]) for j, it in enumerate(layout) if it[0] != "s" and it[0] not in skip]
    keep = np.full(len(layout), -1, np.int64)
    outs = []
    for slot, (j, name, k) in enumerate(fields):
        keep[j] = slot
        outs.append(np.empty((n, 8 * k), np.uint8) if dest is None else dest[name])
    n_str = 1 + sum(1 for it in layout if it[0] == "s")
    stamp = np.empty(n, np.int64) if dest is None else dest["stamp_ns"]
    str_pos = np.zeros((n, n_str), np.int64)
    str_len = np.zeros((n, n_str), np.int64)
    if n:
        dummy = (np.zeros((0, 8), np.uint8),)  # numba needs a typed tuple even with no kept field
        _step, kind = _decode_impl(
            np.ascontiguousarray(buf, np.uint8), off, end, cdr, items, keep, tuple(outs) or dummy, stamp, str_pos,
            str_len,
        )  # fmt: skip
        if kind == 2:
            raise InputError(f"{topic}: a string runs past its message (truncated or wrong type)")
        if kind:
            raise InputError(f"{topic}: a message is shorter than a {msgtype} (truncated or wrong type)")
    out: dict = {"stamp_ns": stamp, "frame": _strings(buf, str_pos[:, 0], str_len[:, 0])}
    s = 1
    for item in layout:
        if item[0] == "s":
            out[item[1]] = _strings(buf, str_pos[:, s], str_len[:, s])
            s += 1
    for slot, (_j, name, k) in enumerate(fields):
        out[name] = outs[slot].view("<f8").reshape(n, k)
    return out


# --------------------------------------------------------------------------- reading inputs


@dataclass
class TopicData:
    msgtype: str
    encoding: str
    log_t: list[np.ndarray] = field(default_factory=list)
    parts: list[dict] = field(default_factory=list)
    whole: dict | None = None  # stamp_ns and the fields of every part, when decoded into one array each


def _kept_fields(msgtype: str, skip: frozenset[str]) -> list[tuple[str, int]]:
    return [(it[0], it[1]) for it in _LAYOUTS[msgtype] if it[0] != "s" and it[0] not in skip]


class _TopicRows:
    """A topic's stamps and fields for `capacity` messages (the bag index's count), filled part by part."""

    def __init__(self, msgtype: str, skip: frozenset[str], capacity: int) -> None:
        self.msgtype = msgtype
        self.fields = _kept_fields(msgtype, skip) if msgtype in _LAYOUTS else []
        self.arrays = {"stamp_ns": np.empty(capacity, np.int64)}
        self.arrays.update({name: np.empty((capacity, 8 * k), np.uint8) for name, k in self.fields})
        self.capacity = capacity
        self.filled = 0
        self.ok = msgtype in _LAYOUTS

    def rows(self, msgtype: str, n: int) -> dict[str, np.ndarray] | None:
        """Where the next n messages go, or None (and no whole arrays) when they do not fit."""
        if not self.ok or msgtype != self.msgtype or self.filled + n > self.capacity:
            self.ok = False
            return None
        a, b = self.filled, self.filled + n
        self.filled = b
        return {k: v[a:b] for k, v in self.arrays.items()}

    def whole(self) -> dict | None:
        if not self.ok:
            return None
        n = self.filled
        out = {"stamp_ns": self.arrays["stamp_ns"][:n]}
        out.update({name: self.arrays[name][:n].view("<f8").reshape(n, k) for name, k in self.fields})
        return out


def _merge_strings(parts: list[dict], key: str) -> tuple[list[str], np.ndarray]:
    names: list[str] = []
    index: dict[str, int] = {}
    invs = []
    for p in parts:
        local, inv = p[key]
        remap = np.array([index.setdefault(s, len(index)) for s in local], np.int64)
        invs.append(remap[inv] if len(inv) else inv)
    names = list(index)
    return names, (np.concatenate(invs) if invs else np.zeros(0, np.int64))


@dataclass(frozen=True)
class InputSummary:
    topics: dict[str, str]  # topic -> type
    start_ns: int
    end_ns: int


def _read_bag(
    path: Path,
    wanted: dict[str, str],
    progress: Callable[[float], None] | None,
    skip: dict[str, frozenset[str]] | None = None,
):
    """The wanted topics' messages decoded chunk by chunk (a chunk's data is still in the CPU caches
    while its records are located and decoded); fields in skip[topic] are not copied out."""
    from toolkit.io.bag1 import Bag1

    data: dict[str, TopicData] = {}
    with Bag1(path) as bag:
        topics = {_norm_topic(c.topic): c.msgtype for c in bag.connections}
        _check_topics(path, wanted, topics)
        conns = {c.id: c for c in bag.connections if _norm_topic(c.topic) in wanted}
        capacity: dict[str, int] = {}
        for info in bag.chunks:
            for cid, count in info.counts.items():
                if cid in conns:
                    key = _norm_topic(conns[cid].topic)
                    capacity[key] = capacity.get(key, 0) + count
        rows: dict[str, _TopicRows] = {}
        total = max(len(bag.chunks), 1)
        for k, (_info, chunk) in enumerate(bag.iter_chunks(set(conns))):
            for cid in np.unique(chunk.conn):
                c = conns[int(cid)]
                topic = _norm_topic(c.topic)
                sel = np.flatnonzero(chunk.conn == cid)
                td = data.setdefault(topic, TopicData(c.msgtype, "ros1"))
                td.log_t.append(chunk.t_ns[sel])
                fields = (skip or {}).get(topic, frozenset())
                if topic not in rows:
                    rows[topic] = _TopicRows(c.msgtype, fields, capacity.get(topic, 0))
                dest = rows[topic].rows(c.msgtype, len(sel))
                td.parts.append(
                    decode(
                        chunk.buf, chunk.data_off[sel], chunk.data_len[sel], c.msgtype, "ros1", c.topic, fields, dest
                    )
                )
            if progress is not None:
                progress((k + 1) / total)
        for topic, td in data.items():
            td.whole = rows[topic].whole()
        summary = InputSummary(topics, bag.start_ns, bag.end_ns)
    return data, summary


def _read_mcap(
    path: Path,
    wanted: dict[str, str],
    progress: Callable[[float], None] | None,
    skip: dict[str, frozenset[str]] | None = None,
):
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    data: dict[str, TopicData] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise InputError(f"{path}: MCAP has no summary section (truncated?); cannot index it")
            topics = {}
            real: dict[str, str] = {}
            for ch in summary.channels.values():
                sch = summary.schemas.get(ch.schema_id)
                topics[_norm_topic(ch.topic)] = _norm_type(sch.name) if sch is not None else ""
                real[_norm_topic(ch.topic)] = ch.topic
            _check_topics(path, wanted, topics)
            st = summary.statistics
            start, end = (st.message_start_time, st.message_end_time) if st else (0, 0)
            chunks: dict[str, list[bytes]] = {t: [] for t in wanted}
            logs: dict[str, list[int]] = {t: [] for t in wanted}
            enc: dict[str, str] = {}
            count = 0
            total = max(st.message_count if st else 1, 1)
            for _schema, channel, message in reader.iter_messages(topics=[real[t] for t in wanted]):
                key = _norm_topic(channel.topic)
                chunks[key].append(message.data)
                logs[key].append(message.log_time)
                enc[key] = channel.message_encoding
                count += 1
                if progress is not None and count % 20000 == 0:
                    progress(count / total)
    except (McapError, OSError, ValueError, KeyError, EOFError, AssertionError) as err:
        raise InputError(f"{path}: cannot read the MCAP ({type(err).__name__}: {err})") from None
    for topic, blobs in chunks.items():
        if not blobs:
            continue
        lens = np.fromiter((len(b) for b in blobs), np.int64, len(blobs))
        offs = np.concatenate([[0], np.cumsum(lens)[:-1]])
        buf = np.frombuffer(b"".join(blobs), np.uint8)
        encoding = "cdr" if enc[topic] == "cdr" else "ros1"
        td = TopicData(topics[topic], encoding)
        td.log_t.append(np.asarray(logs[topic], np.int64))
        td.parts.append(decode(buf, offs, lens, topics[topic], encoding, topic, (skip or {}).get(topic, frozenset())))
        data[topic] = td
    return data, InputSummary(topics, int(start), int(end))


def _check_topics(path: Path, wanted: dict[str, str], topics: dict[str, str]) -> None:
    missing = [f"{t} ({who})" for t, who in wanted.items() if t not in topics]
    if missing:
        present = ", ".join(sorted(topics)) or "none"
        raise InputError(
            f"{path}: params reference topics missing from the input: {', '.join(missing)}; topics present: {present}"
        )


def _static_transforms(path: Path, topics: dict[str, str]) -> list[StaticTransform]:
    if "/tf_static" not in topics:
        return []
    from toolkit.io.reader import iter_messages

    out = []
    for m in iter_messages(path, ["/tf_static", "tf_static"]):
        for tr in getattr(m.msg, "transforms", []):
            t = tr.transform
            out.append(
                StaticTransform(
                    tr.header.frame_id,
                    tr.child_frame_id,
                    (t.translation.x, t.translation.y, t.translation.z),
                    (t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w),
                )
            )
    return out


def _one_frame(names: list[str], inv: np.ndarray, topic: str, what: str) -> str:
    used = sorted({names[i] for i in np.unique(inv)}) if len(inv) else []
    if len(used) > 1:
        raise InputError(f"{topic}: messages carry several {what} values ({', '.join(used)}); split the topic")
    return used[0] if used else ""


def _skipped_fields(sensors: list[SensorConfig]) -> frozenset[str]:
    """Message fields no stream of these sensors (on one topic) reads: odometry pose or twist left out of
    the update vector (odom_streams builds no stream from it)."""
    out = None
    for s in sensors:
        skip = set()
        if s.kind == "odom":
            upd = np.asarray(s.update_vector, bool)
            if not upd[:6].any():
                skip |= {"pose", "pose_cov"}
            if not upd[6:12].any():
                skip |= {"twist", "twist_cov"}
        out = skip if out is None else out & skip
    return frozenset(out or ())


def _series(sensor: SensorConfig, td: TopicData, topic: str):
    """The sensor's input series from decoded topic data (stamps in record order)."""
    log_t = td.log_t[0] if len(td.log_t) == 1 else np.concatenate(td.log_t)
    skip = {"frame", "child"}
    if sensor.kind == "odom" and not np.any(np.asarray(sensor.update_vector, bool)[:6]):
        skip.add("pose_cov")  # no pose stream: odom_streams never reads the pose covariance
    keys = [k for k in td.parts[0] if k not in skip]
    if td.whole is not None:  # decoded into one array per field already (bags): no concatenation copies
        cat = {k: td.whole[k] for k in keys}
    elif len(td.parts) == 1:  # one decoded part (an MCAP topic)
        cat = {k: td.parts[0][k] for k in keys}
    else:
        cat = {k: np.concatenate([p[k] for p in td.parts]) for k in keys}
    frame = _one_frame(*_merge_strings(td.parts, "frame"), topic, "frame_id")
    t = cat["stamp_ns"]
    n = len(t)
    if sensor.kind == "odom":  # fields left undecoded (_skipped_fields): never read, stand-ins without copies
        cat.setdefault("pose", np.broadcast_to(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), (n, 7)))
        cat.setdefault("twist", np.broadcast_to(np.zeros(6), (n, 6)))
        cat.setdefault("twist_cov", np.broadcast_to(np.zeros(36), (n, 36)))
    if sensor.kind == "pose":
        cov = cat["pose_cov"].reshape(n, 6, 6) if "pose_cov" in cat else None
        pose = cat["pose"]
        return Trajectory(t, pose[:, :3], pose[:, 3:7], cov, frame=frame, log_t_ns=log_t)
    if sensor.kind == "twist":
        tw = cat["twist"]
        cov = cat["twist_cov"].reshape(n, 6, 6) if "twist_cov" in cat else None
        return TwistSeries(t, tw[:, :3], tw[:, 3:], cov, frame, log_t)
    if sensor.kind == "odom":
        child = _one_frame(*_merge_strings(td.parts, "child"), topic, "child_frame_id")
        pose = cat["pose"]
        pose_cov = cat["pose_cov"].reshape(n, 6, 6) if "pose_cov" in cat else None
        traj = Trajectory(t, pose[:, :3], pose[:, 3:7], pose_cov, frame=frame, child_frame=child)
        tw = cat["twist"]
        twist = TwistSeries(t, tw[:, :3], tw[:, 3:], cat["twist_cov"].reshape(n, 6, 6), child, log_t)
        return OdometrySeries(traj, twist, log_t)
    return ImuSeries(
        t,
        cat["orientation"],
        cat["orientation_cov"].reshape(n, 3, 3),
        cat["angular_velocity"],
        cat["angular_velocity_cov"].reshape(n, 3, 3),
        cat["linear_acceleration"],
        cat["linear_acceleration_cov"].reshape(n, 3, 3),
        frame,
        log_t,
    )


# --------------------------------------------------------------------------- output encoding (CDR)


def _cdr_string_bytes(s: str, pos: int) -> tuple[bytes, int]:
    """A CDR string at relative position `pos` (aligned to 4 first): bytes and the new position."""
    pad = (-pos) % 4
    raw = s.encode() + b"\x00"
    return b"\x00" * pad + len(raw).to_bytes(4, "little") + raw, pos + pad + 4 + len(raw)


def _cdr_template(frame: str, child: str, n_doubles: int, prefix: bytes = b"") -> tuple[bytes, int, int]:
    """Encapsulation + prefix + stamp + frame + child, aligned for doubles: (bytes, stamp_pos, double_pos)."""
    body = bytearray(prefix)
    stamp_pos = 4 + len(body)
    body += b"\x00" * 8
    s, pos = _cdr_string_bytes(frame, len(body))
    body += s
    s, pos = _cdr_string_bytes(child, pos)
    body += s
    pad = (-pos) % 8
    body += b"\x00" * pad
    head = b"\x00\x01\x00\x00" + bytes(body)
    return head, stamp_pos, len(head)


def encode_odometry_cdr(
    t_ns: np.ndarray,
    state: np.ndarray,
    q: np.ndarray,
    pose_cov: np.ndarray,
    twist_cov: np.ndarray,
    frame: str,
    child: str,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """(n, size) uint8: nav_msgs/msg/Odometry CDR messages, all built at once (into `out` when given: every
    byte of it is written)."""
    head, sp, dp = _cdr_template(frame, child, 85)
    n = len(t_ns)
    arr = np.zeros((n, dp + 85 * 8), np.uint8) if out is None else out
    arr[:, :dp] = np.frombuffer(head, np.uint8)
    _fill_stamp(arr, sp, t_ns)
    d = np.empty((n, 85))
    d[:, 0:3] = state[:, 0:3]
    d[:, 3:7] = q
    d[:, 7:43] = pose_cov.reshape(n, 36)
    d[:, 43:49] = state[:, 6:12]
    d[:, 49:85] = twist_cov.reshape(n, 36)
    arr[:, dp:] = d.view(np.uint8).reshape(n, -1)
    return arr


def encode_tf_cdr(
    t_ns: np.ndarray, p: np.ndarray, q: np.ndarray, frame: str, child: str, out: np.ndarray | None = None
) -> np.ndarray:
    """(n, size) uint8: tf2_msgs/msg/TFMessage CDR messages with one transform each (into `out` when given)."""
    head, sp, dp = _cdr_template(frame, child, 7, prefix=(1).to_bytes(4, "little"))
    n = len(t_ns)
    arr = np.zeros((n, dp + 56), np.uint8) if out is None else out
    arr[:, :dp] = np.frombuffer(head, np.uint8)
    _fill_stamp(arr, sp, t_ns)
    d = np.concatenate([p, q], axis=1)
    arr[:, dp:] = np.ascontiguousarray(d).view(np.uint8).reshape(n, -1)
    return arr


def _fill_stamp(arr: np.ndarray, pos: int, t_ns: np.ndarray) -> None:
    t = np.asarray(t_ns, np.int64)
    sec = np.floor_divide(t, 1_000_000_000).astype("<i4")
    nsec = np.mod(t, 1_000_000_000).astype("<u4")
    arr[:, pos : pos + 4] = sec.view(np.uint8).reshape(-1, 4)
    arr[:, pos + 4 : pos + 8] = nsec.view(np.uint8).reshape(-1, 4)


def _write_output(w, t_ns, state, q, pose_cov, twist_cov, frame, child, publish_tf: bool, topic_out: str) -> None:
    """The published states as Odometry (and, with publish_tf, odom->base_link TFMessage) records, one batch:
    odometry_i, tf_i interleaved, encoded straight into the MCAP records (zstd chunks written at once)."""
    from toolkit.io.mcap_writer import fixed_records

    n = len(t_ns)
    chans = [w.channel_id(topic_out, "nav_msgs/msg/Odometry")]
    widths = [_cdr_template(frame, child, 85)[2] + 85 * 8]
    if publish_tf:
        chans.append(w.channel_id("/tf", "tf2_msgs/msg/TFMessage"))
        widths.append(_cdr_template(frame, child, 7, prefix=(1).to_bytes(4, "little"))[2] + 56)
    recs, views, starts = fixed_records(chans, t_ns, widths)
    encode_odometry_cdr(t_ns, state, q, pose_cov, twist_cov, frame, child, out=views[0])
    if publish_tf:
        encode_tf_cdr(t_ns, state[:, :3], q, frame, child, out=views[1])
    k = len(chans)
    w.write_records(np.tile(np.array(chans, np.int64), n), np.repeat(np.asarray(t_ns, np.int64), k), recs, starts)


# --------------------------------------------------------------------------- the job


@dataclass(frozen=True)
class LocalizeSummary:
    """What `localize` did, for printing."""

    result: EkfResult
    input_duration_s: float
    wall_s: float
    n_messages: int
    output: Path
    warnings: tuple[str, ...] = ()

    @property
    def speedup(self) -> float:
        return self.input_duration_s / self.wall_s if self.wall_s > 0 else math.inf

    def lines(self) -> list[str]:
        r = self.result
        out = []
        names = list(r.fused)
        w = max([len(n) for n in names] + [6])
        out.append(f"{'stream':<{w}}  {'fused':>8} {'rejected':>8} {'nonfinite':>9} {'old stamp':>9}")
        for n in names:
            out.append(
                f"{n:<{w}}  {r.fused[n]:>8} {r.rejected[n]:>8} {r.dropped_nonfinite[n]:>9} {r.old_stamp.get(n, 0):>9}"
            )
        if len(r.state):
            x = r.state[-1]
            sig = np.sqrt(np.clip(np.diagonal(r.trajectory.cov[-1]), 0.0, None))
            out.append(
                f"final pose @ {r.trajectory.t_ns[-1] * 1e-9:.3f} s: "
                f"x {x[0]:.3f} ± {sig[0]:.3f} m, y {x[1]:.3f} ± {sig[1]:.3f} m, z {x[2]:.3f} ± {sig[2]:.3f} m, "
                f"roll {math.degrees(x[3]):.2f} ± {math.degrees(sig[3]):.2f}°, "
                f"pitch {math.degrees(x[4]):.2f} ± {math.degrees(sig[4]):.2f}°, "
                f"yaw {math.degrees(x[5]):.2f} ± {math.degrees(sig[5]):.2f}°"
            )
        out.append(
            f"{len(r.state)} states published to {self.output} from {self.n_messages} messages; "
            f"{self.input_duration_s:.1f} s of data in {self.wall_s:.3f} s wall ({self.speedup:,.0f}x real time)"
        )
        return out


def parse_tf_arg(text: str) -> StaticTransform:
    """`x y z yaw pitch roll parent child` (or `x y z qx qy qz qw parent child`), as static_transform_publisher."""
    parts = text.split()
    try:
        if len(parts) == 8:
            x, y, z, yaw, pitch, roll = (float(v) for v in parts[:6])
            return StaticTransform.from_xyz_ypr(x, y, z, yaw, pitch, roll, parts[6], parts[7])
        if len(parts) == 9:
            x, y, z, qx, qy, qz, qw = (float(v) for v in parts[:7])
            q = np.array([qx, qy, qz, qw])
            if not np.linalg.norm(q) > 0:
                raise ValueError("zero quaternion")
            q = q / np.linalg.norm(q)
            return StaticTransform(parts[7], parts[8], (x, y, z), tuple(float(v) for v in q))
    except ValueError:
        pass
    raise ConfigError(
        f"--tf {text!r}: expected 'x y z yaw pitch roll parent child' (radians) or 'x y z qx qy qz qw parent child'"
    )


def localize(
    input_path: str | Path,
    config: EkfConfig,
    output: str | Path,
    force: bool = False,
    extra_transforms: tuple[StaticTransform, ...] = (),
    topic_out: str = "/odometry/filtered",
    progress: Callable[[float], None] | None = None,
    warnings: tuple[str, ...] = (),
    timings: dict[str, float] | None = None,
) -> LocalizeSummary:
    """Run the EKF over `input_path` and write the estimate to `output` (MCAP, ROS 2). Atomic.

    `timings`, when given, receives the wall seconds of "read" (decoding the input), "prepare",
    "filter" (see run_ekf) and "write" (encoding and writing the MCAP).
    """
    from toolkit.io.atomic import check_not_input, check_writable
    from toolkit.io.mcap_writer import McapWriter
    from toolkit.io.reader import check_input

    t_start = time.perf_counter()
    path = check_input(input_path)
    out = Path(output)
    check_writable(out, force)
    check_not_input([out], [path])
    if not config.sensors:
        raise ConfigError("the parameters configure no sensor (odom0, pose0, twist0, imu0)")
    wanted: dict[str, str] = {}
    for s in config.sensors:
        wanted.setdefault(_norm_topic(s.topic), s.name)
    skip = {t: _skipped_fields([s for s in config.sensors if _norm_topic(s.topic) == t]) for t in wanted}
    if path.suffix == ".bag":
        data, summary = _read_bag(path, wanted, progress, skip)
    else:
        data, summary = _read_mcap(path, wanted, progress, skip)
    for s in config.sensors:
        topic = _norm_topic(s.topic)
        typ = summary.topics[topic]
        if typ not in KIND_TYPES[s.kind]:
            raise InputError(
                f"{topic} ({s.name}) carries {typ}; a {s.kind} input needs {' or '.join(KIND_TYPES[s.kind])}"
            )
    empty = [f"{_norm_topic(s.topic)} ({s.name})" for s in config.sensors if _norm_topic(s.topic) not in data]
    if empty:
        raise InputError(f"{path}: no messages on {', '.join(empty)}")
    inputs = {s.name: _series(s, data[_norm_topic(s.topic)], _norm_topic(s.topic)) for s in config.sensors}
    ranges = {s.name: (int(inputs[s.name].t_ns.min()), int(inputs[s.name].t_ns.max())) for s in config.sensors}
    lo = max(r[0] for r in ranges.values())
    hi = min(r[1] for r in ranges.values())
    if lo > hi:
        detail = ", ".join(f"{k} {a * 1e-9:.3f}-{b * 1e-9:.3f} s" for k, (a, b) in ranges.items())
        raise InputError(f"{path}: the inputs do not overlap in time ({detail}); nothing to fuse together")
    statics = tuple(_static_transforms(path, summary.topics)) + tuple(extra_transforms)
    cfg = replace(config, static_transforms=tuple(config.static_transforms) + statics)
    stages: dict[str, float] = {"read": time.perf_counter() - t_start}
    writer: list = []  # the open McapWriter, once the filter's output is there
    hook: dict[str, float] = {}

    def start_writing(o) -> None:
        # called as soon as the compiled run ends: the output's zstd compression (worker thread, GIL
        # released) then runs while run_ekf assembles its result
        th = time.perf_counter()
        if len(o.state) == 0:
            raise InputError(f"{path}: the filter published no state (no usable measurement)")
        st = o.state
        q = geo.quat_from_rpy(st[:, 3], st[:, 4], st[:, 5])  # as EkfResult.trajectory.q
        w = McapWriter(out, force=force, batched=True, checksum_in_caller=True)
        w.__enter__()
        writer.append(w)
        _write_output(w, o.t_ns, st, q, o.pose_cov, o.twist_cov, cfg.world, cfg.child_frame, cfg.publish_tf, topic_out)
        w.metadata(
            "toolkit.localize",
            {"input": str(path), "world_frame": cfg.world, "base_link_frame": cfg.child_frame, "mode": cfg.mode},
        )
        hook["s"] = time.perf_counter() - th

    try:
        result = run_ekf(cfg, inputs, stages, on_output=start_writing)
    except BaseException as err:
        if writer:  # the partial output is deleted
            writer[0].__exit__(type(err), err, err.__traceback__)
        raise
    t_write = time.perf_counter()
    writer[0].__exit__(None, None, None)
    n_msgs = sum(len(v) for v in inputs.values())
    wall = time.perf_counter() - t_start
    stages["write"] = time.perf_counter() - t_write + hook.get("s", 0.0)
    if timings is not None:
        timings.update(stages)
    dur = max(summary.end_ns - summary.start_ns, 0) * 1e-9
    return LocalizeSummary(result, dur, wall, n_msgs, out, tuple(warnings))
