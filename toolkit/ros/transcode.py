"""ROS 1 -> CDR for whole groups of messages of one shape: a byte plan of column copies and constants.

Both layouts come from toolkit.ros.layout for the same shape (the ROS 1 store plans the CDR form too:
Header.seq dropped); every field's bytes move from its ROS 1 offset to its CDR offset, the length and
count prefixes of the CDR form are constants, and the padding stays zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from toolkit.errors import InputError
from toolkit.ros.layout import CDR_LE_HEADER, Layout, plan, shape_of

_CDR_HEADER = np.frombuffer(CDR_LE_HEADER, dtype=np.uint8)


@dataclass
class Ros1ToCdr:
    """The byte plan of one shape of a message type (offsets in the CDR message include its header).

    `checks` are the (ROS 1 offset, value) of every string length and sequence count: a message of the same
    length that matches all of them has this shape. fields: path -> (ROS 1 offset, CDR offset, dtype, count);
    strings: path -> (ROS 1 offset of the characters, length); stamps: (ROS 1, CDR) offsets of every
    std_msgs/Header's stamp.sec.
    """

    ros1: Layout
    cdr: Layout
    copies: list[tuple[int, int, int]]
    consts: list[tuple[int, bytes]]
    checks: list[tuple[int, int]]
    fields: dict[str, tuple[int, int, str, int]]
    strings: dict[str, tuple[int, int]]
    stamps: list[tuple[int, int]]

    @property
    def in_len(self) -> int:
        return self.ros1.size

    @property
    def out_len(self) -> int:
        return self.cdr.size

    def matches(self, rows: np.ndarray) -> np.ndarray:
        """Which ROS 1 rows (n, in_len) have this shape."""
        ok = np.ones(len(rows), dtype=bool)
        for off, val in self.checks:
            ok &= rows[:, off : off + 4].view("<u4")[:, 0] == val
        return ok

    def encode(self, rows: np.ndarray) -> np.ndarray:
        """CDR bytes of ROS 1 `rows` (n, in_len) as an (n, out_len) matrix."""
        out = np.zeros((len(rows), self.out_len), dtype=np.uint8)
        out[:, :4] = _CDR_HEADER
        for i, o, n in self.copies:
            out[:, o : o + n] = rows[:, i : i + n]
        for o, b in self.consts:
            out[:, o : o + len(b)] = np.frombuffer(b, dtype=np.uint8)
        return out


def ros1_to_cdr_plan(store1: Any, msgtype: str, raw: bytes) -> Ros1ToCdr:
    """The plan for messages shaped like the ROS 1 message `raw` (store1: a ROS 1 typestore knowing msgtype)."""
    try:
        shape = shape_of(raw, msgtype, "ros1", store1)
    except (ValueError, KeyError) as err:
        raise InputError(f"a {msgtype} message does not match its definition ({err})") from None
    a = plan(msgtype, "ros1", shape, store1)
    b = plan(msgtype, "cdr", shape, store1)
    return _transcode_plan(a, b)


def _transcode_plan(a: Layout, b: Layout) -> Ros1ToCdr:
    copies: list[tuple[int, int, int]] = []
    fields: dict[str, tuple[int, int, str, int]] = {}
    for name in b.dtype.names:
        if name == "cdr_header" or name.endswith("#n"):
            continue
        dt, o = b.dtype.fields[name][:2]
        if name in b.strings:
            n = b.strings[name][1]
            if n:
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
    consts = [(o, int(v).to_bytes(4, "little")) for o, v in b.prefixes.values()]
    checks = [(o, v) for o, v in a.prefixes.values()]
    stamps = [(a.offset(f"{h}.stamp.sec"), b.offset(f"{h}.stamp.sec")) for h in b.headers]
    return Ros1ToCdr(a, b, [(i, o, n) for i, o, n in merged], consts, checks, fields, dict(a.strings), stamps)
