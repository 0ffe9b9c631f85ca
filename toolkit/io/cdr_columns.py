"""Columnar (de)serialization of the few fixed-layout ROS messages the pipeline moves in bulk.

Per-message serialization through rosbags' typestore costs 3-10 us a message; a fuse recording has
hundreds of thousands. Every message of one topic here has the same layout (the frame ids do not
change), so a whole topic is one numpy structured array: built column by column and cut into
per-message byte strings (encode), or parsed from concatenated payloads (decode). Layouts follow
the ROS 2 CDR rules (little-endian encapsulation header, alignment relative to its end, strings
with a length that counts the NUL) or ROS 1 (no alignment, `seq` in the header, no NUL).

Tests check byte equality against rosbags' serializer for every message type here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CDR_LE_HEADER = b"\x00\x01\x00\x00"

# message type -> field list; ("header",) expands to the std_msgs/Header, ("str", name) a string,
# (name, dtype, count) a (fixed array of) number(s). Nested structs are flattened, with alignment.
_HEADER = ("header",)
_POSE = [("px", "f8", 1), ("py", "f8", 1), ("pz", "f8", 1), ("qx", "f8", 1), ("qy", "f8", 1), ("qz", "f8", 1)]
_POSE += [("qw", "f8", 1)]
LAYOUTS: dict[str, list[tuple]] = {
    "geometry_msgs/msg/PoseStamped": [_HEADER, *_POSE],
    "geometry_msgs/msg/PoseWithCovarianceStamped": [_HEADER, *_POSE, ("pose_cov", "f8", 36)],
    "nav_msgs/msg/Odometry": [
        _HEADER,
        ("str", "child_frame_id"),
        *_POSE,
        ("pose_cov", "f8", 36),
        ("vx", "f8", 1),
        ("vy", "f8", 1),
        ("vz", "f8", 1),
        ("wx", "f8", 1),
        ("wy", "f8", 1),
        ("wz", "f8", 1),
        ("twist_cov", "f8", 36),
    ],
    # exactly one transform per message
    "tf2_msgs/msg/TFMessage": [
        ("n_transforms", "u4", 1),
        _HEADER,
        ("str", "child_frame_id"),
        ("tx", "f8", 1),
        ("ty", "f8", 1),
        ("tz", "f8", 1),
        ("qx", "f8", 1),
        ("qy", "f8", 1),
        ("qz", "f8", 1),
        ("qw", "f8", 1),
    ],
    "sensor_msgs/msg/NavSatFix": [
        _HEADER,
        ("status", "i1", 1),
        ("service", "u2", 1),
        ("lat", "f8", 1),
        ("lon", "f8", 1),
        ("alt", "f8", 1),
        ("pos_cov", "f8", 9),
        ("cov_type", "u1", 1),
    ],
}


@dataclass(frozen=True)
class Layout:
    """A numpy structured dtype for one message type with given string lengths."""

    dtype: np.dtype
    strings: dict[str, tuple[int, int]]  # string field -> (offset of its chars, stored length)
    prefix: bytes  # CDR encapsulation header or b""


def _align(off: int, n: int, ros1: bool) -> int:
    return off if ros1 else (off + n - 1) // n * n


def build_layout(msgtype: str, strings: dict[str, str | int], ros1: bool = False) -> Layout:
    """The layout of `msgtype` whose string fields ("frame_id", "child_frame_id") have these values or
    lengths (in characters, without the NUL)."""
    spec = LAYOUTS[msgtype]
    names: list[str] = []
    formats: list = []
    offsets: list[int] = []
    str_pos: dict[str, tuple[int, int]] = {}
    off = 0

    def add(name: str, fmt: str, count: int) -> None:
        nonlocal off
        size = np.dtype(fmt).itemsize
        off = _align(off, size, ros1)
        names.append(name)
        formats.append((fmt, (count,)) if count > 1 else fmt)
        offsets.append(off)
        off += size * count

    def add_str(name: str) -> None:
        nonlocal off
        v = strings.get(name, "")
        n = v if isinstance(v, int) else len(v.encode())
        stored = n if ros1 else n + 1
        add(f"{name}_len", "<u4", 1)
        str_pos[name] = (off, stored)
        if stored:
            names.append(name)
            formats.append(f"S{stored}")
            offsets.append(off)
        off += stored

    for item in spec:
        if item == _HEADER:
            if ros1:
                add("seq", "<u4", 1)
                add("sec", "<u4", 1)
                add("nanosec", "<u4", 1)
            else:
                add("sec", "<i4", 1)
                add("nanosec", "<u4", 1)
            add_str("frame_id")
        elif item[0] == "str":
            add_str(item[1])
        else:
            name, fmt, count = item
            add(name, "<" + fmt if fmt not in ("i1", "u1") else fmt, count)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": off})
    return Layout(dtype, str_pos, b"" if ros1 else CDR_LE_HEADER)


def new_records(msgtype: str, n: int, strings: dict[str, str], ros1: bool = False) -> tuple[np.ndarray, Layout]:
    """(n,) zeroed records of `msgtype` with the string fields and their lengths filled in."""
    lay = build_layout(msgtype, strings, ros1)
    rec = np.zeros(n, dtype=lay.dtype)
    for name, (_off, stored) in lay.strings.items():
        rec[f"{name}_len"] = stored
        if stored:
            rec[name] = strings.get(name, "").encode()
    if "n_transforms" in lay.dtype.names:
        rec["n_transforms"] = 1
    return rec, lay


def new_messages(
    msgtype: str, n: int, strings: dict[str, str], buffer: np.ndarray | None = None
) -> tuple[np.ndarray, Layout]:
    """Like `new_records` (ROS 2), but each record starts with the CDR encapsulation header (field `cdr_header`),
    so the records' raw bytes are the serialized messages back to back: `rec.view(np.uint8)`, no copy.

    `buffer`: a zeroed uint8 array of n * (4 + itemsize) bytes to build them in (e.g. a slice of one buffer for
    every topic of a file), else a new one."""
    lay = build_layout(msgtype, strings, False)
    pre = len(lay.prefix)
    fields = lay.dtype.fields
    names = ["cdr_header", *lay.dtype.names]
    formats = [("u1", (pre,)), *(fields[k][0] for k in lay.dtype.names)]
    offsets = [0, *(fields[k][1] + pre for k in lay.dtype.names)]
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": pre + lay.dtype.itemsize})
    if buffer is None:
        buffer = np.zeros(n * dtype.itemsize, dtype=np.uint8)
    if buffer.dtype != np.uint8 or buffer.shape != (n * dtype.itemsize,):
        raise ValueError(f"buffer: need {n * dtype.itemsize} uint8, got {buffer.shape} {buffer.dtype}")
    rec = buffer.view(dtype)
    rec["cdr_header"] = np.frombuffer(lay.prefix, dtype=np.uint8)
    for name, (_off, stored) in lay.strings.items():
        rec[f"{name}_len"] = stored
        if stored:
            rec[name] = strings.get(name, "").encode()
    if "n_transforms" in lay.dtype.names:
        rec["n_transforms"] = 1
    return rec, lay


def set_stamps(rec: np.ndarray, t_ns: np.ndarray) -> None:
    """Header stamps (sec, nanosec) from int64 ns."""
    t = np.asarray(t_ns, dtype=np.int64)
    rec["sec"] = np.floor_divide(t, 1_000_000_000)
    rec["nanosec"] = t - np.floor_divide(t, 1_000_000_000) * 1_000_000_000


def to_payloads(rec: np.ndarray, lay: Layout) -> list[bytes]:
    """One serialized message (bytes) per record."""
    raw = rec.tobytes()
    size = lay.dtype.itemsize
    pre = lay.prefix
    return [pre + raw[i : i + size] for i in range(0, len(raw), size)]


def _string_length_fields(msgtype: str) -> list[str]:
    out = []
    for item in LAYOUTS[msgtype]:
        if item == _HEADER:
            out.append("frame_id")
        elif item[0] == "str":
            out.append(item[1])
    return out


def decode(
    msgtype: str, payloads: list[bytes] | np.ndarray, ros1: bool = False
) -> tuple[np.ndarray, dict[str, str]] | None:
    """Records parsed from serialized messages of one topic (a list of bytes, or an (n, L) uint8 array of
    equal-length messages), or None when they do not share one layout (different string lengths); the
    caller then falls back to per-message deserialization.

    Returns (records, string values of the first message)."""
    if msgtype not in LAYOUTS or len(payloads) == 0:
        return None
    first = bytes(payloads[0])
    pre = 0 if ros1 else 4
    if not ros1 and first[:4] != CDR_LE_HEADER:
        return None
    # Read the string lengths of the first message one after another to fix the layout.
    lengths: dict[str, int] = {}
    for name in _string_length_fields(msgtype):
        lay = build_layout(msgtype, lengths, ros1)
        off, _ = (lay.dtype.fields[f"{name}_len"][1], None)
        n = int.from_bytes(first[pre + off : pre + off + 4], "little")
        lengths[name] = n if ros1 else max(n - 1, 0)
    lay = build_layout(msgtype, lengths, ros1)
    size = lay.dtype.itemsize
    total = pre + size
    if isinstance(payloads, np.ndarray):
        if payloads.ndim != 2 or payloads.shape[1] != total:
            return None
        arr = payloads[:, pre:]
    else:
        if any(len(p) != total for p in payloads):
            return None
        arr = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(len(payloads), total)[:, pre:]
    rec = np.ascontiguousarray(arr).view(lay.dtype).reshape(-1)
    for name, (_off, stored) in lay.strings.items():
        if np.any(rec[f"{name}_len"] != stored):
            return None
    if "n_transforms" in lay.dtype.names and np.any(rec["n_transforms"] != 1):
        return None
    strings = {}
    for name, (off, stored) in lay.strings.items():
        s = first[pre + off : pre + off + stored]
        strings[name] = s.rstrip(b"\x00").decode(errors="replace")
    return rec, strings


def stamps_ns(rec: np.ndarray) -> np.ndarray:
    """Header stamps as int64 ns."""
    return rec["sec"].astype(np.int64) * 1_000_000_000 + rec["nanosec"].astype(np.int64)
