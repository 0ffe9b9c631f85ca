"""Columnar encode/decode of whole topics of any message type, in ROS 1 or CDR, vectorized over messages.

A topic is a dict of columns keyed by the generic field paths of `layout.list_fields`:
- a primitive: (N,) values; a fixed primitive array: (N, count); a string: (N,) numpy bytes (`S<k>`; trailing
  NULs are not representable), where N counts the items the field belongs to: messages at top level, or
  every element of the enclosing sequence of messages over the whole topic (`transforms[].header.frame_id`
  has one value per transform, in message order, then element order);
- a sequence: "<path>#n" (int64, one count per item); a sequence of primitives or strings also has
  "<path>": the elements of every item concatenated (uint8[] payloads are one flat uint8 array);
- a fixed array of messages has no count column (its elements follow the same rule).

Every step works on arrays over all messages (or all elements at one index of a sequence), so the cost
grows with the fields of the type and the longest sequence, not with the number of messages. When every
message of a topic has the same shape, toolkit.ros.records (one structured array) is faster still.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toolkit.errors import InputError
from toolkit.ros.layout import CDR_LE_HEADER, HEADER_TYPE, PRIMITIVE_DTYPES, generic_path, list_fields, plan, shape_of
from toolkit.ros.records import view_records
from toolkit.ros.typestores import typestore_for

_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4

Columns = dict[str, np.ndarray]


@dataclass(frozen=True)
class Payloads:
    """Serialized messages back to back: message i is buf[off[i] : off[i] + length[i]]."""

    buf: np.ndarray
    off: np.ndarray
    length: np.ndarray

    def __len__(self) -> int:
        return len(self.off)

    def message(self, i: int) -> bytes:
        """Message i's bytes."""
        return bytes(self.buf[self.off[i] : self.off[i] + self.length[i]])


def _fields(store: Any, typename: str) -> list:
    return store.fielddefs[typename][1]


def _align(pos: np.ndarray, base: np.ndarray, a: int, cdr: bool) -> np.ndarray:
    if not cdr or a == 1:
        return pos
    return base + (pos - base + a - 1) // a * a


def gather_rows(buf: np.ndarray, pos: np.ndarray, width: int) -> np.ndarray:
    """(m, width) matrix of the byte runs buf[pos[i] : pos[i] + width] (a window of `width` bytes at every byte
    of buf, read as one value each: one copy per row)."""
    if width == 0 or len(buf) < width:
        return buf[pos[:, None] + np.arange(width)]
    windows = np.ndarray((len(buf) - width + 1,), f"V{width}", buf, strides=(1,))
    return windows[pos].view(np.uint8).reshape(len(pos), width)


def pack(buf: np.ndarray, off: np.ndarray, length: np.ndarray) -> np.ndarray:
    """The messages buf[off[i] : off[i] + length[i]] copied back to back into one uint8 array."""
    buf = np.ascontiguousarray(buf, np.uint8)
    off = np.asarray(off, np.int64)
    length = np.asarray(length, np.int64)
    if len(length) and np.all(length == length[0]):
        return gather_rows(buf, off, int(length[0])).reshape(-1)
    return buf[_ragged_index(off, length)]


def starts_of(lengths: np.ndarray) -> np.ndarray:
    """Where each item starts when items of these lengths lie back to back (the exclusive cumsum, int64)."""
    out = np.zeros(len(lengths), np.int64)
    np.cumsum(lengths[:-1], out=out[1:])
    return out


def _ragged_index(start: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Concatenated ranges start[i] .. start[i] + count[i] (int64)."""
    total = int(count.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    return np.repeat(start - starts_of(count), count) + np.arange(total, dtype=np.int64)


def _strings_array(buf: np.ndarray, pos: np.ndarray, length: np.ndarray) -> np.ndarray:
    """(m,) `S<max>` array of the byte strings buf[pos[i] : pos[i] + length[i]]."""
    width = max(int(length.max()) if len(length) else 0, 1)
    mat = np.zeros((len(pos), width), np.uint8)
    mask = np.arange(width) < length[:, None]
    mat[mask] = buf[_ragged_index(pos, length)]
    return mat.view(f"S{width}").reshape(-1)


# --------------------------------------------------------------------------------------------- the walk


@dataclass(frozen=True)
class _Items:
    """What one step of the walk covers: items (messages, or elements of a sequence of messages) by their ids at
    `level`, where each message's body starts (CDR alignment), and its end (decoding) or index (encoding)."""

    ids: np.ndarray
    base: np.ndarray
    level: str = ""
    end: np.ndarray | None = None
    msg: np.ndarray | None = None

    def take(self, act: np.ndarray, level: str, ids: np.ndarray) -> _Items:
        end = None if self.end is None else self.end[act]
        return _Items(ids, self.base[act], level, end, None if self.msg is None else self.msg[act])


class _Walk:
    """One walk of a message type's field tree over all messages at once (the elements of sequences of messages
    index by index), the one both directions take: the decoder reads at each leaf, the encoder writes."""

    def __init__(self, msgtype: str, encoding: str, store: Any) -> None:
        self.msgtype = msgtype
        self.cdr = encoding == "cdr"
        self.store = store

    def walk(self, typename: str, prefix: str, it: _Items, pos: np.ndarray) -> np.ndarray:
        for name, (kind, desc) in _fields(self.store, typename):
            path = prefix + name
            if self.cdr and typename == HEADER_TYPE and name == "seq":
                continue  # a ROS 1 store's Header in CDR (see layout._walk_sizes)
            if kind == _NAME:
                pos = self.walk(desc, path + ".", it, pos)
                continue
            (skind, sdesc), count = ((kind, desc), None) if kind == _BASE else desc
            if kind == _SEQUENCE:
                count, pos = self.count(path, it, pos)
            if skind == _BASE and sdesc[0] != "string":
                pos = self.prim(path, it, pos, sdesc[0], count)
            elif kind == _BASE:
                pos = self.string(path, it, pos)
            else:  # a sequence or fixed array of strings or messages: element k of every item that has one
                counts = count if kind == _SEQUENCE else np.full(len(it.ids), count, np.int64)
                element = self.elements(path, it, None if kind == _SEQUENCE else count)
                pos = pos.copy()
                for k in range(int(counts.max()) if len(counts) else 0):
                    act = np.flatnonzero(counts > k)
                    sub = element(act, k)
                    if skind == _BASE:
                        pos[act] = self.string(path, sub, pos[act])
                    else:
                        pos[act] = self.walk(sdesc, path + "[].", sub, pos[act])
        return pos


# --------------------------------------------------------------------------------------------- decoding


@dataclass
class _Level:
    """Items of one sequence (or fixed array) of messages, numbered in the order the walk meets them."""

    parent: str | None
    parents: list[np.ndarray] = field(default_factory=list)
    ks: list[np.ndarray] = field(default_factory=list)
    n: int = 0

    def add(self, parent_ids: np.ndarray, k: int) -> np.ndarray:
        ids = np.arange(self.n, self.n + len(parent_ids), dtype=np.int64)
        self.n += len(parent_ids)
        self.parents.append(parent_ids)
        self.ks.append(np.full(len(parent_ids), k, np.int64))
        return ids


class _Decoder(_Walk):
    def __init__(self, buf: np.ndarray, msgtype: str, encoding: str, store: Any) -> None:
        super().__init__(msgtype, encoding, store)
        self.buf = buf
        self.levels: dict[str, _Level] = {}
        self.values: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}  # path -> (level, ids, values)
        self.ragged: dict[str, list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]] = {}  # (level, ids, pos, n)

    def check(self, pos: np.ndarray, end: np.ndarray) -> None:
        if np.any(pos > end):
            raise InputError(f"a {self.msgtype} message is shorter than its definition (truncated or wrong type)")

    def u32(self, pos: np.ndarray, it: _Items) -> tuple[np.ndarray, np.ndarray]:
        pos = _align(pos, it.base, 4, self.cdr)
        self.check(pos + 4, it.end)
        return gather_rows(self.buf, pos, 4).view("<u4")[:, 0].astype(np.int64), pos + 4

    def count(self, path: str, it: _Items, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        counts, pos = self.u32(pos, it)
        self.values.setdefault(path + "#n", []).append((it.level, it.ids, counts))
        return counts, pos

    def string(self, path: str, it: _Items, pos: np.ndarray) -> np.ndarray:
        v, pos = self.u32(pos, it)
        self.check(pos + v, it.end)
        self.ragged.setdefault(path, []).append((it.level, it.ids, pos, np.maximum(v - 1, 0) if self.cdr else v))
        return pos + v

    def prim(self, path: str, it: _Items, pos: np.ndarray, ros_type: str, count: Any) -> np.ndarray:
        dt = np.dtype(PRIMITIVE_DTYPES[ros_type])
        a = min(dt.itemsize, 8)
        if isinstance(count, np.ndarray):  # a sequence: values of every item concatenated
            pos = np.where(count > 0, _align(pos, it.base, a, self.cdr), pos)
            nbytes = count * dt.itemsize
            self.check(pos + nbytes, it.end)
            self.ragged.setdefault(path, []).append((it.level, it.ids, pos, nbytes))
            return pos + nbytes
        if count == 0:
            return pos
        width = dt.itemsize * (count or 1)
        pos = _align(pos, it.base, a, self.cdr)
        self.check(pos + width, it.end)
        vals = np.ascontiguousarray(gather_rows(self.buf, pos, width)).view(dt)
        self.values.setdefault(path, []).append((it.level, it.ids, vals if count else vals[:, 0]))
        return pos + width

    def elements(self, path: str, it: _Items, _n_fixed: int | None):
        lev = self.levels.setdefault(path, _Level(it.level))
        return lambda act, k: it.take(act, path, lev.add(it.ids[act], k))

    def final_order(self, n_messages: int) -> dict[str, np.ndarray]:
        """level -> final index of each walk-numbered item (message order, then element order)."""
        final = {"": np.arange(n_messages, dtype=np.int64)}
        for name, lev in self.levels.items():
            if lev.n == 0:
                final[name] = np.zeros(0, np.int64)
                continue
            parent = final[lev.parent][np.concatenate(lev.parents)]
            order = np.lexsort((np.concatenate(lev.ks), parent))
            f = np.empty(lev.n, np.int64)
            f[order] = np.arange(lev.n, dtype=np.int64)
            final[name] = f
        return final


def decode(
    buf: np.ndarray,
    off: np.ndarray,
    length: np.ndarray,
    msgtype: str,
    encoding: str,
    store: Any = None,
) -> Columns:
    """Columns (see the module docstring) of the serialized messages buf[off[i] : off[i] + length[i]]."""
    store = typestore_for(encoding) if store is None else store
    buf = np.ascontiguousarray(buf, np.uint8)
    off = np.asarray(off, np.int64)
    length = np.asarray(length, np.int64)
    fast = _decode_uniform(buf, off, length, msgtype, encoding, store)
    return fast if fast is not None else _decode_general(buf, off, length, msgtype, encoding, store)


def _decode_uniform(buf, off, length, msgtype: str, encoding: str, store: Any) -> Columns | None:
    """Columns of messages that all have the first one's shape, read through one records view; else None."""
    n = len(off)
    if n == 0 or np.any(length != length[0]):
        return None
    size = int(length[0])
    if np.array_equal(off, off[0] + np.arange(n, dtype=np.int64) * size):
        mat = buf[off[0] : off[0] + n * size].reshape(n, size)
    else:
        mat = gather_rows(buf, off, size)
    last = _LAST_SHAPE.get((msgtype, encoding, size, store))
    rec = None if last is None else view_records(_unpadded(mat, last[0]), last[0])  # equal prefixes: same shape
    if rec is None:
        try:
            shape = shape_of(mat[0], msgtype, encoding, store)
        except (ValueError, KeyError):
            return None
        last = _uniform_recipe(msgtype, encoding, shape, store)
        rec = view_records(_unpadded(mat, last[0]), last[0])
        if rec is None:
            return None
        _LAST_SHAPE[(msgtype, encoding, size, store)] = last
    recipe = last[1]
    out: Columns = {}
    for key, how, inst, dtype, shape_ in recipe:
        if how == "strings" and len(inst) == 1:
            out[key] = rec[inst[0]].astype(dtype) if inst[0] else np.zeros(n, dtype)
        elif how == "strings":
            out[key] = (
                np.stack([rec[p] if p else np.full(n, b"", "S1") for p in inst], axis=1).astype(dtype).reshape(-1)
                if inst
                else np.zeros(0, "S1")
            )
        elif how == "concat":  # primitive sequences: each message's instances' values, concatenated
            vals = np.concatenate([rec[p] for p in inst], axis=1).reshape(-1) if inst else np.zeros(0)
            out[key] = vals.astype(dtype, copy=False)
        elif not inst:
            out[key] = np.zeros((0, *shape_), dtype)
        elif len(inst) == 1:
            out[key] = rec[inst[0]].astype(dtype).reshape(-1, *shape_)
        else:
            out[key] = np.stack([rec[p] for p in inst], axis=1).astype(dtype, copy=False).reshape(-1, *shape_)
    return out


def _unpadded(mat: np.ndarray, lay: Any) -> np.ndarray:
    """Rows without the alignment padding (up to 7 bytes) a CDR writer may leave after the last field."""
    pad = mat.shape[1] - lay.size
    return mat[:, : lay.size] if lay.encoding == "cdr" and 0 < pad < 8 else mat


_LAST_SHAPE: dict[tuple, tuple] = {}  # (type, encoding, size, store) -> the last shape's _uniform_recipe


@functools.cache
def _uniform_recipe(msgtype: str, encoding: str, shape: tuple, store: Any) -> tuple[Any, tuple]:
    """The Layout of one shape and, per column, (key, how, record fields, dtype, shape) to read it from records."""
    lay = plan(msgtype, encoding, shape, store)
    groups = _instances(lay)
    names = set(lay.dtype.names)
    recipe: list[tuple] = []
    for f in list_fields(msgtype, encoding, store):
        if f.kind == "sequence":
            recipe.append((f.path + "#n", "stack", tuple(groups.get(f.path + "#n", [])), np.dtype(np.int64), ()))
        if f.ros_type == "string" and f.kind != "string":
            key = f.path + "[]"
        elif f.kind in ("sequence", "message_array") and f.dtype is None:
            continue
        else:
            key = f.path
        inst = groups.get(key, [])
        if f.ros_type == "string":
            width = max([lay.strings[p][1] for p in inst] + [1])
            recipe.append((f.path, "strings", tuple(p if p in names else "" for p in inst), np.dtype(f"S{width}"), ()))
        elif f.kind == "sequence":
            recipe.append((f.path, "concat", tuple(p for p in inst if p in names), np.dtype(f.dtype), ()))
        else:
            shape_ = (f.count,) if f.kind == "array" else ()
            recipe.append((f.path, "stack", tuple(inst), np.dtype(f.dtype), shape_))
    return lay, tuple(recipe)


def _decode_general(buf, off, length, msgtype: str, encoding: str, store: Any) -> Columns:
    """Columns of messages of any shapes: one walk over all messages at once."""
    end = off + length
    n = len(off)
    cdr = encoding == "cdr"
    if cdr and n:
        if np.any(end - off < 4):
            raise InputError(f"a {msgtype} message is shorter than its CDR header")
        if np.any(gather_rows(buf, off, 4) != np.frombuffer(CDR_LE_HEADER, np.uint8)):
            raise InputError(f"{msgtype}: only little-endian plain CDR is supported")
    base = off + 4 if cdr else off
    dec = _Decoder(buf, msgtype, encoding, store)
    pos = dec.walk(msgtype, "", _Items(np.arange(n, dtype=np.int64), base, end=end), base.copy())
    pad = end - pos  # CDR: up to 7 bytes of alignment padding may follow the last field
    if np.any((pad != 0) & ~(cdr & (pad > 0) & (pad < 8))):
        raise InputError(f"a {msgtype} message is longer than its definition (wrong type?)")
    final = dec.final_order(n)
    sizes = {name: lev.n for name, lev in dec.levels.items()}
    sizes[""] = n
    out: Columns = {}
    for f in list_fields(msgtype, encoding, store):
        size, ragged = sizes.get(f.within, 0), dec.ragged.get(f.path, [])
        if f.kind == "sequence":
            out[f.path + "#n"] = _place(dec.values.get(f.path + "#n", []), final, size, np.int64, ())
        if f.ros_type == "string":  # one string, or the elements of a sequence or array of them
            n_strings = size if f.kind == "string" else sizes.get(f.path, 0)
            out[f.path] = _strings_array(buf, *_ordered(ragged, final, n_strings))
        elif f.kind == "sequence" and f.dtype is not None:
            out[f.path] = buf[_ragged_index(*_ordered(ragged, final, size))].view(f.dtype)
        elif f.dtype is not None:
            shape = (f.count,) if f.kind == "array" else ()
            out[f.path] = _place(dec.values.get(f.path, []), final, size, np.dtype(f.dtype), shape)
    return out


def _place(pieces, final, size: int, dtype, shape: tuple) -> np.ndarray:
    out = np.zeros((size, *shape), dtype)
    for level, ids, vals in pieces:
        out[final[level][ids]] = vals
    return out


def _ordered(pieces, final, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions, byte counts) of the `size` ragged values of one field, in final order."""
    if not pieces:
        return np.zeros(size, np.int64), np.zeros(size, np.int64)
    idx = np.concatenate([final[lv][ids] for lv, ids, _p, _n in pieces])
    order = np.empty(size, np.int64)
    order[idx] = np.arange(len(idx))
    return np.concatenate([p for *_, p, _n in pieces])[order], np.concatenate([n for *_, n in pieces])[order]


# --------------------------------------------------------------------------------------------- encoding


def _as_bytes(values: Any) -> np.ndarray:
    """Strings (numpy bytes or str, or a sequence of str/bytes) as a numpy bytes array."""
    s = np.asarray(values)
    if s.dtype.kind == "U":
        return np.char.encode(s, "utf-8")
    if s.dtype.kind != "S":
        return np.array([v.encode() if isinstance(v, str) else bytes(v) for v in s], dtype="S")
    return s


class _Encoder(_Walk):
    def __init__(self, cols: Columns, msgtype: str, encoding: str, store: Any) -> None:
        super().__init__(msgtype, encoding, store)
        self.cols = cols
        self.ops: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (message, position, bytes (m, w))
        self.ragged_ops: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # (msg, pos, len, bytes)
        self.starts: dict[str, np.ndarray] = {}  # a sequence path -> first element index of each item

    def col(self, path: str) -> np.ndarray:
        try:
            return self.cols[path]
        except KeyError:
            raise KeyError(f"{self.msgtype}: no column {path!r}") from None

    def first(self, path: str) -> np.ndarray:
        """First element index of every item of the sequence at `path` (exclusive cumsum of its counts)."""
        if path not in self.starts:
            self.starts[path] = starts_of(np.asarray(self.col(path + "#n"), np.int64))
        return self.starts[path]

    def u32(self, pos: np.ndarray, it: _Items, values: np.ndarray) -> np.ndarray:
        pos = _align(pos, it.base, 4, self.cdr)
        self.ops.append((it.msg, pos, np.asarray(values, "<u4").reshape(-1, 1).view(np.uint8)))
        return pos + 4

    def count(self, path: str, it: _Items, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        counts = np.asarray(self.col(path + "#n"), np.int64)[it.ids]
        return counts, self.u32(pos, it, counts)

    def string(self, path: str, it: _Items, pos: np.ndarray) -> np.ndarray:
        s = _as_bytes(np.asarray(self.col(path))[it.ids])
        n = np.char.str_len(s).astype(np.int64) if len(s) else np.zeros(0, np.int64)
        pos = self.u32(pos, it, n + 1 if self.cdr else n)
        width = max(s.dtype.itemsize, 1)
        mat = np.ascontiguousarray(s).view(np.uint8).reshape(len(s), -1) if s.dtype.itemsize else np.zeros((len(s), 1))
        mask = np.arange(width) < n[:, None]
        self.ragged_ops.append((it.msg, pos, n, mat[mask].astype(np.uint8)))
        return pos + n + (1 if self.cdr else 0)

    def prim(self, path: str, it: _Items, pos: np.ndarray, ros_type: str, count: Any) -> np.ndarray:
        dt = np.dtype(PRIMITIVE_DTYPES[ros_type])
        a = min(dt.itemsize, 8)
        if isinstance(count, np.ndarray):  # a sequence: this item's slice of the flat values
            pos = np.where(count > 0, _align(pos, it.base, a, self.cdr), pos)
            vals = np.ascontiguousarray(np.asarray(self.col(path)), dtype=dt).view(np.uint8)
            first = self.first(path)[it.ids] * dt.itemsize
            nbytes = count * dt.itemsize
            self.ragged_ops.append((it.msg, pos, nbytes, vals[_ragged_index(first, nbytes)]))
            return pos + nbytes
        if count == 0:
            return pos
        width = dt.itemsize * (count or 1)
        pos = _align(pos, it.base, a, self.cdr)
        vals = np.ascontiguousarray(np.asarray(self.col(path))[it.ids], dtype=dt).reshape(len(it.ids), -1)
        self.ops.append((it.msg, pos, vals.view(np.uint8).reshape(len(it.ids), width)))
        return pos + width

    def elements(self, path: str, it: _Items, n_fixed: int | None):
        first = self.first(path)[it.ids] if n_fixed is None else it.ids * n_fixed
        return lambda act, k: it.take(act, path, first[act] + k)


def encode(cols: Columns, msgtype: str, encoding: str, n: int | None = None, store: Any = None) -> Payloads:
    """Serialize n messages of `msgtype` from columns (see the module docstring); n defaults to the length
    of the first top-level column."""
    store = typestore_for(encoding) if store is None else store
    if n is None:
        tops = [k for f in list_fields(msgtype, encoding, store) if not f.within for k in (f.path, f.path + "#n")]
        n = next((len(cols[k]) for k in tops if k in cols), 0)
    fast = _encode_uniform(cols, msgtype, encoding, n, store)
    return fast if fast is not None else _encode_general(cols, msgtype, encoding, np.arange(n, dtype=np.int64), store)


def _encode_general(cols: Columns, msgtype: str, encoding: str, msg: np.ndarray, store: Any) -> Payloads:
    """The walk: messages `msg` (indices into the top-level columns) serialized back to back."""
    enc = _Encoder(cols, msgtype, encoding, store)
    n = len(msg)
    start = np.full(n, 4 if enc.cdr else 0, np.int64)
    end = enc.walk(msgtype, "", _Items(msg, start, msg=np.arange(n, dtype=np.int64)), start.copy())
    off = starts_of(end)
    buf = np.zeros(int(end.sum()), np.uint8)
    if enc.cdr:
        buf[(off[:, None] + np.arange(4)).reshape(-1)] = np.tile(np.frombuffer(CDR_LE_HEADER, np.uint8), n)
    for m, pos, data in enc.ops:
        buf[(off[m] + pos)[:, None] + np.arange(data.shape[1])] = data
    for m, pos, nbytes, data in enc.ragged_ops:
        buf[_ragged_index(off[m] + pos, nbytes)] = data
    return Payloads(buf, off, end)


def _instances(lay: Any) -> dict[str, list[str]]:
    """list_fields path -> the Layout's unrolled instances of it, in wire order (string and sequence paths
    included even when empty; "#n" keys for the prefixes)."""
    groups: dict[str, list[str]] = {}
    for name in (*lay.dtype.names, *lay.strings, *(p + "#n" for p in lay.prefixes)):
        if name != "cdr_header":
            g = generic_path(name[:-2]) + "#n" if name.endswith("#n") else generic_path(name)
            if name not in groups.get(g, ()):
                groups.setdefault(g, []).append(name)
    return groups


def _encode_uniform(cols: Columns, msgtype: str, encoding: str, n: int, store: Any) -> Payloads | None:
    """Messages that all have one shape (equal counts and string lengths, item for item), built as records of
    one layout; else None."""
    if n == 0:
        return None
    fields = list_fields(msgtype, encoding, store)
    for f in fields:
        keys = [f.path + "#n"] if f.kind == "sequence" else []
        if f.ros_type == "string":
            keys.append(f.path)
        for key in keys:
            if key not in cols:
                return None
            v = np.char.str_len(_as_bytes(cols[key])) if key == f.path else np.asarray(cols[key])
            if v.size % n or (v.size and np.any(v.reshape(n, -1) != v.reshape(n, -1)[:1])):
                return None
    first = _encode_general(cols, msgtype, encoding, np.zeros(1, np.int64), store)
    lay, recipe = _uniform_recipe(msgtype, encoding, shape_of(first.message(0), msgtype, encoding, store), store)
    rec = np.empty(n, lay.dtype)
    rec.view(np.uint8).reshape(n, lay.size)[:] = first.buf[: lay.size]  # message 0 everywhere: constants, padding
    names = set(lay.dtype.names)
    for key, how, inst, _dtype, _shape in recipe:  # the decoder's recipe, backwards
        if key.endswith("#n"):
            continue
        col = _as_bytes(cols[key]) if how == "strings" else np.asarray(cols[key])
        if how == "concat":  # primitive sequences: each message's values concatenated
            per, a = col.reshape(n, -1), 0
            for p in inst:
                k = rec.dtype.fields[p][0].shape[0]
                rec[p] = per[:, a : a + k]
                a += k
            continue
        per = col.reshape(n, len(inst), *col.shape[1:])
        for i, p in enumerate(inst):
            if p in names:
                rec[p] = per[:, i]
    buf = rec.view(np.uint8).reshape(-1)
    return Payloads(buf, np.arange(n, dtype=np.int64) * lay.size, np.full(n, lay.size, np.int64))
