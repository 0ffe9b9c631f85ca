"""Byte layouts of ROS messages, derived from a typestore's field definitions, in ROS 1 or CDR.

Two views of a message type:
- `list_fields`: its flattened fields (path, kind, ROS type, numpy dtype, count, alignment), the same for
  every message; sequence elements are spelled `name[]` (`transforms[].header.frame_id`).
- `plan`: the exact layout of messages whose strings and sequences have given sizes (a `shape`): a numpy
  structured dtype whose bytes are the serialized message, CDR encapsulation header included. Once the
  string lengths and sequence counts are known, every message type is fixed-size, so whole topics are
  built or read as one structured array. Sequence elements are unrolled here (`transforms.0.header...`).

Wire rules: ROS 1 is packed little-endian, strings are a u32 byte count and the bytes, Header has `seq`.
CDR (ROS 2, XCDR1 little-endian) starts with a 4-byte encapsulation header; each primitive is aligned to
its size (at most 8) relative to the end of that header; strings are a u32 count that includes a NUL
terminator, then the bytes and the NUL; sequences are a u32 count (aligned to 4) and the elements.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from toolkit.ros.typestores import typestore_for

CDR_LE_HEADER = b"\x00\x01\x00\x00"  # CDR encapsulation: little-endian plain CDR, no options
ENCODINGS = ("ros1", "cdr")
HEADER_TYPE = "std_msgs/msg/Header"

# rosbags Nodetype values
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4

PRIMITIVE_DTYPES: dict[str, str] = {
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

Shape = tuple[int, ...]


@dataclass(frozen=True)
class FlatField:
    """One field of a message type, flattened.

    kind: "primitive" (one value), "array" (fixed count of primitives), "string", "sequence" (a u32 count
    then the elements; of primitives, strings or messages), "message_array" (fixed count of messages).
    ros_type: the value's (element's) ROS type: "float64", "string", "geometry_msgs/msg/TransformStamped".
    dtype: numpy dtype of one value for primitives (else None); count: values of a primitive or fixed array
    (None for strings and sequences); align: alignment of the field's first byte in this encoding (a
    sequence's or string's u32 prefix; 1 everywhere in ROS 1); elem_align: alignment of the values of a
    primitive, fixed array or primitive sequence (1 for strings and messages). within: path of the innermost
    sequence/array of messages holding it ("" at top).
    """

    path: str
    kind: str
    ros_type: str
    dtype: str | None
    count: int | None
    align: int
    elem_align: int
    within: str


def _size(ros_type: str) -> int:
    return np.dtype(PRIMITIVE_DTYPES[ros_type]).itemsize


def _store_for(encoding: str, store: Any) -> Any:
    """`store`, else the shared typestore of the encoding; ValueError for an unknown encoding."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r}; use ros1 or cdr")
    return typestore_for(encoding) if store is None else store


def list_fields(msgtype: str, encoding: str, store: Any = None) -> list[FlatField]:
    """The flattened fields of `msgtype` in wire order (see FlatField), for "ros1" or "cdr"."""
    store = _store_for(encoding, store)
    return list(_list_fields(msgtype, encoding, store))


@lru_cache(maxsize=256)
def _list_fields(msgtype: str, encoding: str, store: Any) -> tuple[FlatField, ...]:
    cdr = encoding == "cdr"
    out: list[FlatField] = []

    def al(n: int) -> int:
        return min(n, 8) if cdr else 1

    def walk(typename: str, prefix: str, within: str, depth: int) -> None:
        if depth > 32:
            raise ValueError(f"{msgtype}: message definitions nest too deeply")
        for name, (kind, desc) in store.fielddefs[typename][1]:
            path = prefix + name
            if cdr and typename == HEADER_TYPE and name == "seq":
                continue  # a ROS 1 store's Header in CDR (see _walk_sizes)
            if kind == _BASE:
                t = desc[0]
                if t == "string":
                    out.append(FlatField(path, "string", t, None, None, al(4), 1, within))
                else:
                    out.append(
                        FlatField(path, "primitive", t, PRIMITIVE_DTYPES[t], 1, al(_size(t)), al(_size(t)), within)
                    )
            elif kind == _NAME:
                walk(desc, path + ".", within, depth + 1)
            else:
                (skind, sdesc), n = desc
                seq = kind == _SEQUENCE
                count = None if seq else n
                if skind == _BASE:
                    t = sdesc[0]
                    k = "sequence" if seq else "array"
                    ea = al(4) if t == "string" else al(_size(t))
                    dt = None if t == "string" else PRIMITIVE_DTYPES[t]
                    out.append(FlatField(path, k, t, dt, count, al(4) if seq else ea, ea, within))
                else:
                    out.append(FlatField(path, "sequence" if seq else "message_array", sdesc, None, count,
                                         al(4) if seq else 1, 1, within))  # fmt: skip
                    walk(sdesc, path + "[].", path, depth + 1)

    walk(msgtype, "", "", 0)
    return tuple(out)


@dataclass(frozen=True)
class Layout:
    """The byte layout of messages of one type and shape (string lengths and sequence counts).

    dtype: a structured dtype whose bytes are exactly the serialized message (CDR: starting with the
    encapsulation header, field "cdr_header"); one field per primitive / fixed array / primitive
    sequence, named by its path with sequence elements unrolled (`transforms.0.transform.translation.x`),
    one `S<k>` field per non-empty string (its bytes; CDR: k counts the NUL), and one "<path>#n" (<u4)
    per string length / sequence count prefix. Padding is zero in records made with np.zeros.
    strings: path -> (offset of the bytes, length without NUL). prefixes: path -> (offset, value on the
    wire) of every u32 prefix, in wire order (CDR string values count the NUL). headers: paths of the
    std_msgs/Header fields ("header", "transforms.0.header"), in wire order.
    """

    msgtype: str
    encoding: str
    shape: Shape
    dtype: np.dtype
    strings: dict[str, tuple[int, int]]
    prefixes: dict[str, tuple[int, int]]
    headers: tuple[str, ...]

    @property
    def size(self) -> int:
        """Bytes of one message (CDR header included)."""
        return self.dtype.itemsize

    def offset(self, path: str) -> int:
        """Byte offset of a field (a primitive/array path, a string's bytes, or "<path>#n")."""
        return self.dtype.fields[path][1]


def _walk_sizes(msgtype: str, encoding: str, store: Any, size_of: Any) -> Iterator[tuple[str, str, str, int]]:
    """(path, kind, ros_type, count) of every leaf of one message, unrolled, in wire order.

    kind: "prim" (one value), "array" (count values: a fixed array or sequence of primitives), "string" (count
    bytes), "seq" (a sequence's count prefix), "header" (a std_msgs/Header's path; no bytes). size_of(path,
    kind) -> the string's byte length or the sequence's element count. In CDR a ROS 1 store's Header.seq is
    skipped (ROS 2 headers have none; as rosbags' ros1_to_cdr does), so a ROS 1 store plans the CDR form too."""
    drop_seq = encoding == "cdr"

    def walk(typename: str, prefix: str, depth: int) -> Iterator[tuple[str, str, str, int]]:
        if depth > 32:
            raise ValueError(f"{msgtype}: message definitions nest too deeply")
        for name, (kind, desc) in store.fielddefs[typename][1]:
            path = prefix + name
            if drop_seq and typename == HEADER_TYPE and name == "seq":
                continue
            if kind == _BASE:
                if desc[0] == "string":
                    yield path, "string", "string", size_of(path, "string")
                else:
                    yield path, "prim", desc[0], 1
            elif kind == _NAME:
                if desc == HEADER_TYPE:
                    yield path, "header", desc, 0
                yield from walk(desc, path + ".", depth + 1)
            else:
                (skind, sdesc), n = desc
                if kind == _SEQUENCE:
                    n = size_of(path, "seq")
                    yield path, "seq", str(sdesc if skind == _NAME else sdesc[0]), n
                if skind == _BASE and sdesc[0] != "string":
                    yield path, "array", sdesc[0], n
                elif skind == _BASE:
                    for k in range(n):
                        yield f"{path}.{k}", "string", "string", size_of(f"{path}.{k}", "string")
                else:
                    for k in range(n):
                        if sdesc == HEADER_TYPE:
                            yield f"{path}.{k}", "header", sdesc, 0
                        yield from walk(sdesc, f"{path}.{k}.", depth + 1)

    yield from walk(msgtype, "", 0)


def plan(
    msgtype: str,
    encoding: str,
    sizes: Mapping[str, int | str | bytes] | Shape = (),
    store: Any = None,
) -> Layout:
    """The layout of `msgtype` messages ("ros1" or "cdr") with these string lengths and sequence counts.

    sizes: a mapping path -> string value (str/bytes) or byte length (int, without NUL) for strings, element
    count for sequences (unrolled paths: "transforms", "transforms.0.child_frame_id"; missing ones are
    empty), or a Shape tuple (the sizes in wire order, as `shape_of` reads them from a message)."""
    store = _store_for(encoding, store)
    if isinstance(sizes, tuple):
        return _plan(msgtype, encoding, tuple(int(v) for v in sizes), store)
    return _plan(msgtype, encoding, _shape_from_sizes(msgtype, sizes, store), store)


def _shape_from_sizes(msgtype: str, sizes: Mapping[str, int | str | bytes], store: Any) -> Shape:
    """The Shape (sizes in wire order) of messages with these string values/lengths and sequence counts."""

    def size_of(path: str, kind: str) -> int:
        v = sizes.get(path, 0)
        if isinstance(v, str):
            return len(v.encode())
        if isinstance(v, bytes):
            return len(v)
        return int(v)

    return tuple(c for _p, k, _t, c in _walk_sizes(msgtype, "ros1", store, size_of) if k in ("string", "seq"))


@lru_cache(maxsize=4096)
def _plan(msgtype: str, encoding: str, shape: Shape, store: Any) -> Layout:
    cdr = encoding == "cdr"
    it = iter(shape)

    def size_of(path: str, kind: str) -> int:
        try:
            return next(it)
        except StopIteration:
            raise ValueError(f"{msgtype}: the shape {shape} is too short") from None

    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    strings: dict[str, tuple[int, int]] = {}
    prefixes: dict[str, tuple[int, int]] = {}
    headers: list[str] = []
    base = 4 if cdr else 0
    off = base
    if cdr:
        names.append("cdr_header")
        formats.append(("u1", (4,)))
        offsets.append(0)

    def align(a: int) -> None:
        nonlocal off
        if cdr:
            off = base + (off - base + a - 1) // a * a

    def add(name: str, fmt: Any, size: int) -> None:
        nonlocal off
        names.append(name)
        formats.append(fmt)
        offsets.append(off)
        off += size

    for path, kind, ros_type, count in _walk_sizes(msgtype, encoding, store, size_of):
        if kind == "header":
            headers.append(path)
        elif kind in ("prim", "array"):
            if count == 0:
                continue
            dt = PRIMITIVE_DTYPES[ros_type]
            sz = _size(ros_type)
            align(min(sz, 8))
            add(path, (dt, (count,)) if kind == "array" else dt, sz * count)
        elif kind == "string":
            align(4)
            stored = count + 1 if cdr else count
            prefixes[path] = (off, stored)
            add(path + "#n", "<u4", 4)
            strings[path] = (off, count)
            if stored:
                add(path, f"S{stored}", stored)
        else:  # seq
            align(4)
            prefixes[path] = (off, count)
            add(path + "#n", "<u4", 4)
    if next(it, None) is not None:
        raise ValueError(f"{msgtype}: the shape {shape} is too long")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": off})
    return Layout(msgtype, encoding, shape, dtype, strings, prefixes, tuple(headers))


def generic_path(path: str) -> str:
    """An unrolled Layout path -> its list_fields path: `transforms.0.header.frame_id` ->
    `transforms[].header.frame_id`."""
    parts = path.split(".")
    out: list[str] = []
    for p in parts:
        if p.isdigit() and out:
            out[-1] += "[]"
        else:
            out.append(p)
    return ".".join(out)


def shape_of(raw: bytes | np.ndarray, msgtype: str, encoding: str, store: Any = None) -> Shape:
    """The Shape (string byte lengths and sequence counts in wire order) of one serialized message."""
    store = _store_for(encoding, store)
    cdr = encoding == "cdr"
    buf = bytes(raw)
    base = 4 if cdr else 0
    pos = base
    out: list[int] = []

    def u32() -> int:
        nonlocal pos
        if cdr:
            pos = base + (pos - base + 3) // 4 * 4
        if pos + 4 > len(buf):
            raise ValueError(f"a {msgtype} message is shorter than its definition")
        v = int.from_bytes(buf[pos : pos + 4], "little")
        pos += 4
        return v

    def size_of(path: str, kind: str) -> int:
        nonlocal pos
        v = u32()
        if kind == "string":
            n = v - 1 if cdr and v else v
            pos += v
            out.append(n)
            return n
        out.append(v)
        return v

    for _path, kind, ros_type, count in _walk_sizes(msgtype, encoding, store, size_of):
        if kind in ("prim", "array") and count:
            sz = _size(ros_type)
            if cdr:
                pos = base + (pos - base + min(sz, 8) - 1) // min(sz, 8) * min(sz, 8)
            pos += sz * count
        if pos > len(buf):
            raise ValueError(f"a {msgtype} message is shorter than its definition")
    if pos != len(buf) and not (cdr and len(buf) - pos < 8 and not any(buf[pos:])):
        raise ValueError(f"a {msgtype} message has {len(buf)} bytes, its definition accounts for {pos}")
    return tuple(out)
