"""Whole topics of one layout as numpy structured arrays: the bytes of record i are message i.

The fast path of every reader and writer: with every message of a topic sharing one shape (constant frame
ids, fixed counts), building n messages is filling n records column by column, and reading them is one
view of their concatenated bytes.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from toolkit.ros.layout import CDR_LE_HEADER, Layout, plan


def fill_constants(rec: np.ndarray, layout: Layout, strings: Mapping[str, str | bytes] | None = None) -> None:
    """Write the CDR header, every length/count prefix and the given string values into records."""
    strings = strings or {}
    if layout.encoding == "cdr":
        rec["cdr_header"] = np.frombuffer(CDR_LE_HEADER, dtype=np.uint8)
    for path, (_off, value) in layout.prefixes.items():
        rec[path + "#n"] = value
    for path, (_off, n) in layout.strings.items():
        v = strings.get(path, b"")
        b = v.encode() if isinstance(v, str) else bytes(v)
        if len(b) != n:
            raise ValueError(f"{layout.msgtype}: string {path} has {len(b)} bytes, the layout {n}")
        if path in layout.dtype.names:
            rec[path] = b


def new_records(
    layout: Layout,
    n: int,
    strings: Mapping[str, str | bytes] | None = None,
    buffer: np.ndarray | None = None,
) -> np.ndarray:
    """(n,) records of `layout`: every byte written, from one template record (zero padding, constants filled as
    in fill_constants); the values are the caller's to fill.

    buffer: a uint8 array of n * layout.size bytes to build them in (e.g. a slice of one buffer for every topic
    of a file), else a new one; `rec.view(np.uint8)` is then the messages back to back."""
    if buffer is None:
        buffer = np.empty(n * layout.size, dtype=np.uint8)
    if buffer.dtype != np.uint8 or buffer.shape != (n * layout.size,):
        raise ValueError(f"buffer: need {n * layout.size} uint8, got {buffer.shape} {buffer.dtype}")
    template = np.zeros(1, dtype=layout.dtype)
    fill_constants(template, layout, strings)
    if n:
        buffer.reshape(n, layout.size)[:] = template.view(np.uint8)
    return buffer.view(layout.dtype)


def records_for(
    msgtype: str,
    encoding: str,
    n: int,
    sizes: Mapping[str, int | str | bytes] | None = None,
    store: Any = None,
    buffer: np.ndarray | None = None,
) -> tuple[np.ndarray, Layout]:
    """(records, layout) of n messages whose strings have these values (and sequences these counts): see new_records."""
    sizes = sizes or {}
    layout = plan(msgtype, encoding, sizes, store)
    strings = {k: v for k, v in sizes.items() if isinstance(v, str | bytes)}
    return new_records(layout, n, strings, buffer), layout


def set_time(rec: np.ndarray, path: str, t_ns: np.ndarray) -> None:
    """A time field (`<path>.sec`, `<path>.nanosec`) from int64 ns (floor division: nanosec stays >= 0)."""
    t = np.asarray(t_ns, dtype=np.int64)
    sec = np.floor_divide(t, 1_000_000_000)
    rec[f"{path}.sec"] = sec
    rec[f"{path}.nanosec"] = t - sec * 1_000_000_000


def time_ns(rec: np.ndarray, path: str) -> np.ndarray:
    """A time field as int64 ns."""
    return rec[f"{path}.sec"].astype(np.int64) * 1_000_000_000 + rec[f"{path}.nanosec"].astype(np.int64)


def set_stamps(rec: np.ndarray, t_ns: np.ndarray, header: str = "header") -> None:
    """A Header's stamp from int64 ns."""
    set_time(rec, f"{header}.stamp", t_ns)


def stamps_ns(rec: np.ndarray, header: str = "header") -> np.ndarray:
    """A Header's stamps as int64 ns."""
    return time_ns(rec, f"{header}.stamp")


def rows(rec: np.ndarray) -> np.ndarray:
    """(n, size) uint8 view of records: row i is message i's serialized bytes."""
    return rec.view(np.uint8).reshape(len(rec), rec.dtype.itemsize)


def view_records(payloads: np.ndarray, layout: Layout) -> np.ndarray | None:
    """Records viewed from an (n, layout.size) uint8 matrix of messages, or None when any message's
    prefixes (string lengths, sequence counts) differ from the layout's (another shape)."""
    if payloads.ndim != 2 or payloads.shape[1] != layout.size:
        return None
    if not matching_rows(payloads, layout).all():
        return None
    rec = np.ascontiguousarray(payloads).view(layout.dtype).reshape(-1)
    if layout.encoding == "cdr" and len(rec) and np.any(rec["cdr_header"] != np.frombuffer(CDR_LE_HEADER, np.uint8)):
        return None
    return rec


def _axes(k: int) -> str:
    if k not in (3, 4):
        raise ValueError(f"a vector has 3 (x, y, z) or 4 (x, y, z, w) components, not {k}")
    return "xyzw"[:k]


def _vector_view(rec: np.ndarray, path: str, k: int) -> np.ndarray | None:
    """An (n, k) view of `<path>.x/.y/...` when they are k contiguous values of one dtype, else None."""
    fields = rec.dtype.fields
    names = [f"{path}.{a}" for a in _axes(k)]
    dt, off = fields[names[0]][:2]
    if dt.subdtype is not None or any(
        fields[nm][0] != dt or fields[nm][1] != off + i * dt.itemsize for i, nm in enumerate(names)
    ):
        return None
    one = np.dtype({"names": ["v"], "formats": [(dt, (k,))], "offsets": [off], "itemsize": rec.dtype.itemsize})
    return rec.view(one)["v"]


def set_vector(rec: np.ndarray, path: str, values: np.ndarray) -> None:
    """Fill `<path>.x/.y/.z` (and `.w` for 4 columns: a quaternion) from an (n, 3|4) array."""
    v = np.asarray(values)
    view = _vector_view(rec, path, v.shape[1])
    if view is not None:
        view[:] = v
        return
    for i, a in enumerate(_axes(v.shape[1])):
        rec[f"{path}.{a}"] = v[:, i]


def matching_rows(payloads: np.ndarray, layout: Layout) -> np.ndarray:
    """Which rows of an (n, layout.size) uint8 matrix of messages have the layout's prefixes (its shape)."""
    ok = np.ones(len(payloads), dtype=bool)
    for off, value in layout.prefixes.values():
        ok &= payloads[:, off : off + 4].view("<u4")[:, 0] == value
    return ok
