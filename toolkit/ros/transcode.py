"""ROS 1 -> CDR for whole groups of messages of one shape: a byte plan of column copies and constants.

Both layouts come from toolkit.ros.layout for the same shape (the ROS 1 store plans the CDR form too:
Header.seq dropped); every field's bytes move from its ROS 1 offset to its CDR offset, the length and
count prefixes of the CDR form are constants, and the padding stays zero.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np

from toolkit.errors import InputError
from toolkit.ros.layout import CDR_LE_HEADER, Layout, plan, shape_of
from toolkit.ros.memcpy import memcpy

_CDR_HEADER = np.frombuffer(CDR_LE_HEADER, dtype=np.uint8)


@dataclass
class Ros1ToCdr:
    """The byte plan of one shape of a message type (offsets in the CDR message include its header).

    fields: path -> (ROS 1 offset, CDR offset, dtype, count); stamps: (ROS 1, CDR) offsets of every
    std_msgs/Header's stamp.sec; segments: (k, 4) int64 rows (from_ros1, source offset, CDR offset, bytes)
    covering the CDR form; template: (out_len,) uint8, the CDR header, the prefixes and zero padding; texts:
    (ROS 1 offset, bytes) of strings whose content is part of the shape (renamed frame ids, whose new value is a
    constant of the template).
    """

    ros1: Layout
    cdr: Layout
    fields: dict[str, tuple[int, int, str, int]]
    stamps: list[tuple[int, int]]
    segments: np.ndarray
    template: np.ndarray
    texts: list[tuple[int, bytes]] = field(default_factory=list)

    @property
    def in_len(self) -> int:
        return self.ros1.size

    @property
    def out_len(self) -> int:
        return self.cdr.size

    def matches_at(self, buf: np.ndarray, src_off: np.ndarray) -> np.ndarray:
        """Which ROS 1 messages starting at buf[src_off] (all in_len long) have this shape: their string lengths
        and sequence counts are the layout's (records.matching_rows for rows of a matrix)."""
        ok = prefixes_match_at(buf, src_off, self.ros1)
        for off, text in self.texts:
            if text:
                at = np.asarray(src_off, np.int64)[:, None] + off + np.arange(len(text))
                ok &= (buf[at] == np.frombuffer(text, np.uint8)).all(axis=1)
        return ok

    def encode(self, rows: np.ndarray) -> np.ndarray:
        """CDR bytes of ROS 1 `rows` (n, in_len) as an (n, out_len) matrix."""
        rows = np.ascontiguousarray(rows, dtype=np.uint8)
        out = np.empty((len(rows), self.out_len), dtype=np.uint8)
        k = np.arange(len(rows), dtype=np.int64)
        self.encode_into(rows.reshape(-1), k * self.in_len, out.reshape(-1), k * self.out_len)
        return out

    def encode_into(self, buf: np.ndarray, src_off: np.ndarray, dst: np.ndarray, dst_off: np.ndarray) -> None:
        """CDR bytes of the ROS 1 messages at buf[src_off[i]:+in_len] written to dst[dst_off[i]:+out_len]
        (one compiled pass over every message: no per-field numpy call, no intermediate matrix)."""
        if len(src_off):
            _transcode(buf, np.ascontiguousarray(src_off, np.int64), dst, np.ascontiguousarray(dst_off, np.int64),
                       self.segments, self.template)  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _transcode(buf, src_off, dst, dst_off, segments, template):  # pragma: no cover - compiled
    for i in range(src_off.shape[0]):
        s = src_off[i]
        d = dst_off[i]
        for k in range(segments.shape[0]):
            n = segments[k, 3]
            o = d + segments[k, 2]
            if segments[k, 0]:
                memcpy(dst, o, buf, s + segments[k, 1], n)
            else:
                memcpy(dst, o, template, segments[k, 1], n)


@numba.njit(cache=True, nogil=True)
def u32le(buf, o):  # pragma: no cover - compiled
    """The little-endian uint32 at byte o of a uint8 array, as int64 (for compiled loops)."""
    return np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8) | (np.int64(buf[o + 2]) << 16) | (np.int64(buf[o + 3]) << 24)


@numba.njit(cache=True, nogil=True)
def _u32_at_kernel(buf, offsets, out):  # pragma: no cover - compiled
    for i in range(offsets.shape[0]):
        out[i] = u32le(buf, offsets[i])


def u32_at(buf: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Little-endian uint32 values at byte `offsets` of a uint8 buffer, as int64 (one compiled loop;
    InputError when an offset lies outside the buffer)."""
    offsets = np.ascontiguousarray(offsets, np.int64)
    if offsets.size and (offsets.min() < 0 or offsets.max() + 4 > len(buf)):
        raise InputError("a message runs past its buffer")
    out = np.empty(len(offsets), np.int64)
    _u32_at_kernel(buf, offsets, out)
    return out


def prefixes_match_at(buf: np.ndarray, src_off: np.ndarray, layout: Layout) -> np.ndarray:
    """Which messages starting at buf[src_off] have the layout's string lengths and sequence counts (its shape)."""
    ok = np.ones(len(src_off), dtype=bool)
    for off, val in layout.prefixes.values():
        ok &= u32_at(buf, src_off + off) == val
    return ok


def is_frame_path(path: str) -> bool:
    """Whether a string field holds a tf frame id (`header.frame_id`, `child_frame_id`, `transforms.0....`)."""
    name = path.rsplit(".", 1)[-1]
    return name == "frame_id" or name.endswith("_frame_id")


def ros1_to_cdr_plan(store1: Any, msgtype: str, raw: bytes, rename: Callable[[str], str] | None = None) -> Ros1ToCdr:
    """The plan for messages shaped like the ROS 1 message `raw` (store1: a ROS 1 typestore knowing msgtype).

    rename: a new value for each frame id string (is_frame_path); the plan then matches messages with the same
    frame ids as `raw` only, and writes the renamed ones as constants."""
    try:
        shape = shape_of(raw, msgtype, "ros1", store1)
    except (ValueError, KeyError) as err:
        raise InputError(f"a {msgtype} message does not match its definition ({err})") from None
    a = plan(msgtype, "ros1", shape, store1)
    renamed: dict[str, tuple[bytes, bytes]] = {}
    if rename is not None:
        for path, (o, n) in a.strings.items():
            if is_frame_path(path):
                old = bytes(raw[o : o + n])
                renamed[path] = (old, rename(old.decode("utf-8", "surrogateescape")).encode("utf-8", "surrogateescape"))
    if not renamed:
        return _transcode_plan(a, plan(msgtype, "cdr", shape, store1))
    # the CDR shape: the same sizes in wire order (one prefix each), the renamed strings at their new lengths
    shape_b = tuple(len(renamed[p][1]) if p in renamed else v for p, (_o, v) in a.prefixes.items())
    return _transcode_plan(a, plan(msgtype, "cdr", shape_b, store1), renamed)


def _transcode_plan(a: Layout, b: Layout, renamed: dict[str, tuple[bytes, bytes]] | None = None) -> Ros1ToCdr:
    renamed = renamed or {}
    copies: list[tuple[int, int, int]] = []
    fields: dict[str, tuple[int, int, str, int]] = {}
    for name in b.dtype.names:
        if name == "cdr_header" or name.endswith("#n"):
            continue
        dt, o = b.dtype.fields[name][:2]
        if name in b.strings:
            n = b.strings[name][1]
            if n and name not in renamed:
                copies.append((a.strings[name][0], o, n))
            continue
        i = a.dtype.fields[name][1]
        base, shape = dt.subdtype if dt.subdtype else (dt, ())
        count = int(np.prod(shape)) if shape else 1
        fields[name] = (i, o, base.str if base.itemsize > 1 else base.str[1:], count)
        copies.append((i, o, dt.itemsize))
    merged: list[list[int]] = []
    for i, o, n in sorted(copies):
        if merged and merged[-1][0] + merged[-1][2] == i and merged[-1][1] + merged[-1][2] == o:
            merged[-1][2] += n
        else:
            merged.append([i, o, n])
    stamps = [(a.offset(f"{h}.stamp.sec"), b.offset(f"{h}.stamp.sec")) for h in b.headers]
    template = np.zeros(b.size, dtype=np.uint8)
    template[:4] = _CDR_HEADER
    for o, v in b.prefixes.values():
        template[o : o + 4] = np.frombuffer(int(v).to_bytes(4, "little"), dtype=np.uint8)
    for name, (_old, new) in renamed.items():
        o = b.strings[name][0]  # where the characters start
        template[o : o + len(new)] = np.frombuffer(new, dtype=np.uint8)
    segments = []
    pos = 0
    for i, o, n in sorted(merged, key=lambda c: c[1]):
        if o > pos:
            segments.append((0, pos, pos, o - pos))
        segments.append((1, i, o, n))
        pos = o + n
    if pos < b.size:
        segments.append((0, pos, pos, b.size - pos))
    texts = [(a.strings[p][0], old) for p, (old, _new) in renamed.items()]
    return Ros1ToCdr(a, b, fields, stamps, np.array(segments, dtype=np.int64).reshape(-1, 4), template, texts)
