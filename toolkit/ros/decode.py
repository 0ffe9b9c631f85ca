"""Whole-topic decoding of serialized ROS messages (ROS 1 or CDR) in one compiled, bounds-checked pass.

A message type is a std_msgs/Header followed by strings and fixed-size values, laid out as the typestore
defines it (toolkit.ros.layout); runs of values get reader names (GROUPS: "pose" is position and
orientation, 7 float64). Every message's values are copied straight from the serialized bytes into one
(n, k) array per run; a message whose strings or values run past its end is an InputError.
`decode_sequence` reads a message that is a sequence of such messages (tf2_msgs/TFMessage's transforms).
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic
from rosbags.typesys.base import TypesysError

from toolkit.errors import InputError
from toolkit.ros.layout import list_fields

# reader names for runs of values: type -> name -> (path of the first value, number of values); the layout
# itself (order, types, alignment, strings) comes from the typestore (toolkit.ros.layout.list_fields)
_POSE = {"pose": ("pose.position.x", 7)}
_POSE_COV = {"pose": ("pose.pose.position.x", 7), "pose_cov": ("pose.covariance", 36)}
_TWIST_COV = {"twist": ("twist.twist.linear.x", 6), "twist_cov": ("twist.covariance", 36)}
GROUPS: dict[str, dict[str, tuple[str, int]]] = {
    "geometry_msgs/msg/PoseStamped": _POSE,
    "geometry_msgs/msg/PoseWithCovarianceStamped": _POSE_COV,
    "geometry_msgs/msg/TransformStamped": {"pose": ("transform.translation.x", 7)},
    "nav_msgs/msg/Odometry": {**_POSE_COV, **_TWIST_COV},
    "geometry_msgs/msg/TwistWithCovarianceStamped": _TWIST_COV,
    "geometry_msgs/msg/TwistStamped": {"twist": ("twist.linear.x", 6)},
    "sensor_msgs/msg/Imu": {
        "orientation": ("orientation.x", 4),
        "orientation_cov": ("orientation_covariance", 9),
        "angular_velocity": ("angular_velocity.x", 3),
        "angular_velocity_cov": ("angular_velocity_covariance", 9),
        "linear_acceleration": ("linear_acceleration.x", 3),
        "linear_acceleration_cov": ("linear_acceleration_covariance", 9),
    },
    "sensor_msgs/msg/NavSatFix": {
        "status": ("status.status", 1),
        "service": ("status.service", 1),
        "lla": ("latitude", 3),
        "position_cov": ("position_covariance", 9),
        "position_cov_type": ("position_covariance_type", 1),
    },
}
STRING_NAMES = {"child_frame_id": "child"}  # header.frame_id is "frame"
_HEADER = ("header.seq", "header.stamp.sec", "header.stamp.nanosec")


@functools.cache
def layout_items(msgtype: str, encoding: str) -> tuple[tuple, ...]:
    """The items after the header of a message type: ("s", name) a string, (name, dtype, k, align) a run of
    k values (GROUPS names, else the field's path). ValueError for a type that does not start with a
    std_msgs/Header or holds sequences (see `sequence_element`)."""
    flat = list_fields(msgtype, encoding)
    paths = [f.path for f in flat]
    head = [p for p in paths[:4] if p in _HEADER]
    if head != [p for p in _HEADER if encoding == "ros1" or p != "header.seq"] or paths[len(head)] != "header.frame_id":
        raise ValueError(f"{msgtype}: does not start with a std_msgs/Header")
    starts = {first: (name, k) for name, (first, k) in GROUPS.get(msgtype, {}).items()}
    items: list[tuple] = []
    i = len(head) + 1
    while i < len(flat):
        f = flat[i]
        if f.kind == "string":
            items.append(("s", STRING_NAMES.get(f.path, f.path)))
            i += 1
            continue
        if f.kind not in ("primitive", "array"):
            raise ValueError(f"{msgtype}: {f.path} is a {f.kind}")
        name, k = starts.get(f.path, (f.path, f.count))
        got = 0
        while got < k:  # a run of values of one type: no padding between them
            g = flat[i]
            if g.kind not in ("primitive", "array") or g.dtype != f.dtype:
                raise ValueError(f"{msgtype}: {name} is not {k} values of one type")
            got += g.count
            i += 1
        items.append((name, np.dtype(f.dtype), k, f.align))
    return tuple(items)


@functools.cache
def sequence_element(msgtype: str) -> str | None:
    """The element type of a message that is one sequence of messages and nothing else (tf2_msgs/TFMessage)."""
    flat = list_fields(msgtype, "cdr")
    seq = flat[0]
    if seq.kind != "sequence" or "/" not in seq.ros_type or any(f.within != seq.path for f in flat[1:]):
        return None
    return seq.ros_type


def can_decode(msgtype: str) -> bool:
    """Whether `decode` (or, for a sequence, `decode_sequence`) reads this message type."""
    try:
        elem = sequence_element(msgtype)
        layout_items(elem or msgtype, "cdr")
    except (ValueError, KeyError, TypesysError):
        return False
    return True


def fields(msgtype: str, skip: frozenset[str] = frozenset()) -> list[tuple[str, np.dtype, int]]:
    """(name, dtype, count) of the runs of values of `msgtype` that are copied out (not in `skip`)."""
    return [(it[0], it[1], it[2]) for it in layout_items(msgtype, "cdr") if it[0] != "s" and it[0] not in skip]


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


def gather_rows(buf: np.ndarray, start: np.ndarray, nbytes: int) -> np.ndarray:
    """(n, nbytes) uint8: buf[start[i] : start[i] + nbytes] for every i (compiled copy, no index arrays)."""
    return _gather_impl(buf, np.ascontiguousarray(start, np.int64), int(nbytes))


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


def strings(buf: np.ndarray, pos: np.ndarray, length: np.ndarray) -> tuple[list[str], np.ndarray]:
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
        rows = gather_rows(buf, pos[sel], int(L))
        if np.all(rows == rows[0]):  # one string for all of them, no sort needed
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
def _decode_impl(buf, head, base, end, cdr, nbytes, align, keep, outs, stamp, str_pos, str_len, stop):
    """One pass over n messages of a fixed layout: stamps, string positions, the kept fields' bytes.

    head[i]: where message i's header stamp starts; base[i]: the origin of its CDR alignment; nbytes[j]:
    item j's size (0: a string), align[j] its CDR alignment (a power of 2); keep[j]: index into `outs` of
    field j's (n, nbytes[j]) uint8 output, or -1. Every read is checked against the message's end first, in
    the order the fields come; stop[i] gets where message i's items end. Returns (step, kind) of the
    earliest failing check over all messages (kind 1: too short, 2: a string runs past the message), or
    (-1, 0).
    """
    n = head.shape[0]
    limit = buf.shape[0]
    bad_step = np.int64(1) << 62
    bad_kind = 0
    for i in range(n):
        e = min(end[i], limit)
        b = base[i]
        cur = head[i]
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
            for j in range(-1, nbytes.shape[0]):
                k = 0 if j < 0 else nbytes[j]  # j = -1: header.frame_id
                if k == 0:
                    if cdr:
                        cur = b + ((cur - b + 3) // 4) * 4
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
                    a = align[j]
                    if cdr and a > 1:
                        cur = b + ((cur - b + a - 1) // a) * a
                    if cur + k > e:
                        fail = 1
                        break
                    step += 1
                    if keep[j] >= 0:
                        _memcpy(outs[keep[j]], i * k, buf, cur, k)
                    cur += k
        stop[i] = cur
        if fail and step < bad_step:
            bad_step = step
            bad_kind = fail
    return (bad_step, bad_kind) if bad_kind else (-1, 0)


@functools.cache
def _plan(msgtype: str, encoding: str, skip: frozenset[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, list, int]:
    """The compiled pass's item tables for a message type: sizes, alignments, output slots, kept fields, strings."""
    layout = layout_items(msgtype, encoding)
    nbytes = np.array([0 if it[0] == "s" else it[1].itemsize * it[2] for it in layout], np.int64)
    align = np.array([1 if it[0] == "s" else it[3] for it in layout], np.int64)
    kept = [(j, it[0], it[1], it[2]) for j, it in enumerate(layout) if it[0] != "s" and it[0] not in skip]
    keep = np.full(len(layout), -1, np.int64)
    for slot, (j, _name, _dt, _k) in enumerate(kept):
        keep[j] = slot
    return nbytes, align, keep, kept, 1 + sum(1 for it in layout if it[0] == "s")


def _run(buf, head, base, end, msgtype, encoding, topic, skip, dest) -> tuple[dict, np.ndarray]:
    """decode() on messages whose header stamps start at `head`; also returns where each message's items end."""
    layout = layout_items(msgtype, encoding)
    n = len(head)
    cdr = encoding == "cdr"
    nbytes, align, keep, kept, n_str = _plan(msgtype, encoding, frozenset(skip))
    outs = [np.empty((n, dt.itemsize * k), np.uint8) if dest is None else dest[name] for _j, name, dt, k in kept]
    stamp = np.empty(n, np.int64) if dest is None else dest["stamp_ns"]
    str_pos = np.zeros((n, n_str), np.int64)
    str_len = np.zeros((n, n_str), np.int64)
    stop = np.empty(n, np.int64)
    if n:
        dummy = (np.zeros((0, 8), np.uint8),)  # numba needs a typed tuple even with no kept field
        _step, kind = _decode_impl(
            buf, head, base, end, cdr, nbytes, align, keep, tuple(outs) or dummy, stamp, str_pos, str_len, stop
        )
        if kind == 2:
            raise InputError(f"{topic}: a string runs past its message (truncated or wrong type)")
        if kind:
            raise InputError(f"{topic}: a message is shorter than a {msgtype} (truncated or wrong type)")
    out: dict = {"stamp_ns": stamp, "frame": strings(buf, str_pos[:, 0], str_len[:, 0])}
    s = 1
    for item in layout:
        if item[0] == "s":
            out[item[1]] = strings(buf, str_pos[:, s], str_len[:, s])
            s += 1
    for slot, (_j, name, dt, k) in enumerate(kept):
        out[name] = outs[slot].view(dt).reshape(n, k)
    return out, stop


def _check_endianness(buf: np.ndarray, off: np.ndarray, encoding: str, topic: str) -> None:
    if encoding == "cdr" and len(off) and np.any(buf[off + 1] != 1):
        raise InputError(f"{topic}: big-endian CDR is not supported")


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

    Returns stamp_ns (n,), frame / child (unique strings, per-message index), and one (n, k) array per
    field; fields named in `skip` are not copied out (the messages' lengths are still checked against
    them). `dest` (optional) holds the arrays to write into: stamp_ns (n,) int64 and, per field,
    (n, itemsize k) uint8 (rows of a whole topic's arrays: no concatenation afterwards).
    """
    buf = np.ascontiguousarray(buf, np.uint8)
    off = np.ascontiguousarray(off, np.int64)
    end = off + np.asarray(length, np.int64)
    _check_endianness(buf, off, encoding, topic)
    base = off + 4 if encoding == "cdr" else off
    head = off + 4  # CDR: after the encapsulation header; ROS 1: after the header's seq
    return _run(buf, head, base, end, msgtype, encoding, topic, skip, dest)[0]


def decode_sequence(
    buf: np.ndarray, off: np.ndarray, length: np.ndarray, msgtype: str, encoding: str, topic: str
) -> dict:
    """The elements of n messages that are one sequence of messages (sequence_element): decode()'s fields
    per element, in message order, plus `message` (n_elements,) int64, the message each came from."""
    elem = sequence_element(msgtype)
    if elem is None:
        raise ValueError(f"{msgtype} is not a sequence of messages")
    buf = np.ascontiguousarray(buf, np.uint8)
    off = np.ascontiguousarray(off, np.int64)
    end = off + np.asarray(length, np.int64)
    cdr = encoding == "cdr"
    _check_endianness(buf, off, encoding, topic)
    base = off + 4 if cdr else off
    if np.any(base + 4 > np.minimum(end, len(buf))):
        raise InputError(f"{topic}: a message is shorter than a {msgtype} (truncated or wrong type)")
    count = uint_at(buf, base, 4)
    pos = base + 4  # the first element's header
    idx = np.arange(len(off), dtype=np.int64)
    parts: list[dict] = []
    msg_of: list[np.ndarray] = []
    k = 0
    while len(idx):
        sel = count[idx] > k
        idx, pos = idx[sel], pos[sel]
        if not len(idx):
            break
        b = base[idx]
        if cdr:
            pos = b + ((pos - b + 3) // 4) * 4
        head = pos if cdr else pos + 4  # ROS 1: the header's seq comes first
        out, pos = _run(buf, head, b, end[idx], elem, encoding, topic, frozenset(), None)
        parts.append(out)
        msg_of.append(idx)
        k += 1
    message = np.concatenate(msg_of) if msg_of else np.zeros(0, np.int64)
    order = np.argsort(message, kind="stable")  # message by message, each message's elements in order
    merged: dict = {"message": message[order]}
    if not parts:
        merged["stamp_ns"] = np.zeros(0, np.int64)
        merged["frame"] = merged["child"] = ([], np.zeros(0, np.int64))
        for name, dt, c in fields(elem):
            merged[name] = np.zeros((0, c), dt)
        return merged
    for key, val in parts[0].items():
        if isinstance(val, tuple):
            merged[key] = merge_strings([p[key] for p in parts], order)
        else:
            merged[key] = np.concatenate([p[key] for p in parts])[order]
    return merged


def uint_at(buf: np.ndarray, pos: np.ndarray, nbytes: int) -> np.ndarray:
    """Little-endian unsigned integers of 4 or 8 bytes at `pos` of a uint8 buffer, as int64."""
    return gather_rows(buf, pos, nbytes).view("<u4" if nbytes == 4 else "<u8")[:, 0].astype(np.int64)


def merge_strings(
    parts: list[tuple[list[str], np.ndarray]], order: np.ndarray | None = None
) -> tuple[list[str], np.ndarray]:
    """Several (unique names, per-row index) string columns as one, rows reordered by `order` when given."""
    if len(parts) == 1 and order is None:
        return parts[0]
    index: dict[str, int] = {}
    invs = []
    for local, inv in parts:
        remap = np.array([index.setdefault(s, len(index)) for s in local], np.int64)
        invs.append(remap[inv] if len(inv) else inv)
    cat = np.concatenate(invs) if invs else np.zeros(0, np.int64)
    return list(index), cat if order is None else cat[order]
